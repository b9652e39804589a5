//! Checkpoints: round trips, interrupted saves, corrupt files.

#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;

use candle::{DType, Device, Var};
use candle_nn::{VarBuilder, VarMap};
use rand_chacha::rand_core::Rng;
use tdfa::checkpoint::{self, CheckpointMeta, Interrupt, RngState};
use tdfa::{Adam, AdamConfig, ModelConfig, TdfaNet};

fn model(cfg: ModelConfig) -> (VarMap, TdfaNet, Adam) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = TdfaNet::new(cfg, vb).unwrap();
    let named: Vec<(String, Var)> = {
        let data = vars.data().lock().unwrap();
        data.iter()
            .filter(|(k, _)| !tdfa::bev::is_buffer(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    };
    let adam = Adam::new(named, AdamConfig::default()).unwrap();
    (vars, net, adam)
}

/// `tiny`'s variables and an optimiser one step on, so that the moments
/// are not zero.
fn stepped_model() -> (VarMap, Adam) {
    let (vars, _net, mut adam) = model(ModelConfig::tiny());
    let probe = {
        let data = vars.data().lock().unwrap();
        data["stpdfa.head.fc2.bias"].as_tensor().sum_all().unwrap()
    };
    adam.step(&probe.backward().unwrap()).unwrap();
    (vars, adam)
}

/// Every variable's bits, by name.
fn snapshot(vars: &VarMap) -> BTreeMap<String, Vec<u32>> {
    let data = vars.data().lock().unwrap();
    data.iter()
        .map(|(k, v)| {
            let bits = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (k.clone(), bits.iter().map(|f| f.to_bits()).collect())
        })
        .collect()
}

/// Moves every variable a little, as a training step would.
fn perturb(vars: &VarMap, by: f64) {
    let data = vars.data().lock().unwrap();
    for v in data.values() {
        v.set(&(v.as_tensor() + by).unwrap()).unwrap();
    }
}

fn meta(step: usize, rng: &tdfa::radar::ChaCha8Rng) -> CheckpointMeta {
    CheckpointMeta {
        config_toml: ModelConfig::tiny().to_toml().unwrap(),
        epoch: step / 10,
        step,
        optimizer_steps: 0,
        rng: RngState::of(rng),
        metrics: BTreeMap::from([("recall@1".to_string(), 42.5)]),
        mining_epoch: None,
        validation: None,
        weights_only: false,
    }
}

#[test]
fn a_checkpoint_round_trips_weights_moments_and_the_rng() {
    let dir = tempfile::tempdir().unwrap();
    let (vars, adam) = stepped_model();
    let mut rng = tdfa::radar::scan_rng(9, 0);
    rng.next_u64();
    let mut m = meta(7, &rng);
    m.optimizer_steps = adam.steps();
    checkpoint::save(dir.path(), "latest", &vars, &adam, &m).unwrap();

    let loaded = checkpoint::load(dir.path(), "latest", &Device::Cpu).unwrap();
    assert_eq!(loaded.meta, m);
    assert_eq!(loaded.config().unwrap(), ModelConfig::tiny());
    let (vars2, _net2, mut adam2) = model(ModelConfig::tiny());
    loaded.restore(&vars2, Some(&mut adam2)).unwrap();
    assert_eq!(snapshot(&vars), snapshot(&vars2));
    assert_eq!(adam2.steps(), 1);
    let (a, b) = (adam.state(), adam2.state());
    for (k, t) in &a {
        let d = (t - &b[k]).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0, "{k}");
    }
    // The generator continues where it was.
    let mut again = loaded.meta.rng.restore().unwrap();
    assert_eq!(again.next_u64(), rng.next_u64());
}

#[test]
fn an_interrupted_save_leaves_the_previous_checkpoint_loadable() {
    let dir = tempfile::tempdir().unwrap();
    let (vars, _net, adam) = model(ModelConfig::tiny());
    let rng = tdfa::radar::scan_rng(1, 0);
    checkpoint::save(dir.path(), "latest", &vars, &adam, &meta(10, &rng)).unwrap();
    let first = snapshot(&vars);
    perturb(&vars, 0.5);
    for (k, interrupt) in [Interrupt::Weights(1000), Interrupt::Sidecar(20)]
        .into_iter()
        .enumerate()
    {
        let err = checkpoint::save_interrupted(
            dir.path(),
            "latest",
            &vars,
            &adam,
            &meta(20 + k, &rng),
            Some(interrupt),
        );
        assert!(err.is_err(), "{interrupt:?} was injected");
        let loaded = checkpoint::load(dir.path(), "latest", &Device::Cpu).unwrap();
        assert_eq!(loaded.meta.step, 10, "{interrupt:?}");
        let (fresh, _n, _a) = model(ModelConfig::tiny());
        loaded.restore(&fresh, None).unwrap();
        assert_eq!(snapshot(&fresh), first, "{interrupt:?}");
    }
    // A completed save replaces it, and the old weights file goes.
    checkpoint::save(dir.path(), "latest", &vars, &adam, &meta(30, &rng)).unwrap();
    let loaded = checkpoint::load(dir.path(), "latest", &Device::Cpu).unwrap();
    assert_eq!(loaded.meta.step, 30);
    let weights: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".safetensors"))
        .collect();
    assert_eq!(
        weights,
        vec!["latest-step000000030.safetensors".to_string()]
    );
    let leftovers = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .count();
    assert_eq!(leftovers, 0, "the crashes' temporary files are cleaned up");
}

#[test]
fn corrupt_or_missing_checkpoints_are_errors_that_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (vars, _net, adam) = model(ModelConfig::tiny());
    let rng = tdfa::radar::scan_rng(1, 0);
    checkpoint::save(dir.path(), "best", &vars, &adam, &meta(5, &rng)).unwrap();
    let err = |name: &str| {
        checkpoint::load(dir.path(), name, &Device::Cpu)
            .unwrap_err()
            .to_string()
    };
    assert!(
        err("nothing").contains("nothing.json"),
        "{}",
        err("nothing")
    );
    // A flipped byte in the weights.
    let weights = dir.path().join("best-step000000005.safetensors");
    let mut bytes = std::fs::read(&weights).unwrap();
    let at = bytes.len() / 2;
    bytes[at] ^= 0x40;
    std::fs::write(&weights, &bytes).unwrap();
    let e = err("best");
    assert!(
        e.contains("best-step000000005.safetensors") && e.contains("corrupt"),
        "{e}"
    );
    // A cut sidecar.
    let sidecar = dir.path().join("best.json");
    let text = std::fs::read(&sidecar).unwrap();
    std::fs::write(&sidecar, &text[..text.len() / 2]).unwrap();
    assert!(err("best").contains("best.json"), "{}", err("best"));
    // A sidecar of a newer format, with a field this build does not know:
    // refused by its version, not by the field.
    checkpoint::save(dir.path(), "newer", &vars, &adam, &meta(5, &rng)).unwrap();
    let sidecar = dir.path().join("newer.json");
    let mut json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&sidecar).unwrap()).unwrap();
    json["version"] = serde_json::json!(checkpoint::CHECKPOINT_VERSION + 1);
    json["meta"]["a_field_of_the_future"] = serde_json::json!(true);
    std::fs::write(&sidecar, serde_json::to_vec(&json).unwrap()).unwrap();
    let e = err("newer");
    assert!(
        e.contains("newer.json") && e.contains("written by a newer build"),
        "{e}"
    );
    // Weights for another model do not restore into this one.
    let (vars, _net, adam) = model(ModelConfig::tiny());
    checkpoint::save(dir.path(), "tiny", &vars, &adam, &meta(1, &rng)).unwrap();
    let loaded = checkpoint::load(dir.path(), "tiny", &Device::Cpu).unwrap();
    let (paper, _n, _a) = model(ModelConfig::paper());
    let e = loaded.restore(&paper, None).unwrap_err().to_string();
    assert!(e.contains("bev.linear.weight") || e.contains("is ["), "{e}");
}

#[test]
fn a_checkpoint_exported_in_place_keeps_its_weights_and_whitening_and_drops_the_rest() {
    let dir = tempfile::tempdir().unwrap();
    let (vars, adam) = stepped_model();
    let rng = tdfa::radar::scan_rng(3, 0);
    let mut m = meta(9, &rng);
    m.optimizer_steps = adam.steps();
    m.mining_epoch = Some(1);
    let d = 4;
    let state = BTreeMap::from([
        (
            "whitening.mean".to_string(),
            candle::Tensor::ones(d, DType::F32, &Device::Cpu).unwrap(),
        ),
        (
            "whitening.projection".to_string(),
            candle::Tensor::eye(d, DType::F32, &Device::Cpu).unwrap(),
        ),
        (
            "mining".to_string(),
            candle::Tensor::zeros((64, 256), DType::F32, &Device::Cpu).unwrap(),
        ),
    ]);
    checkpoint::save_with_state(dir.path(), "best", &vars, &adam, &state, &m).unwrap();
    let full = checkpoint::weights_bytes(dir.path(), "best").unwrap();
    let path = checkpoint::export_weights_only(dir.path(), "best", dir.path(), "best").unwrap();
    assert_eq!(path, dir.path().join("best.json"));
    let loaded = checkpoint::load(dir.path(), "best", &Device::Cpu).unwrap();
    // The same variables, bit for bit; the whitening; nothing else.
    let (other, _net, _adam) = model(ModelConfig::tiny());
    perturb(&other, 0.5);
    loaded.restore(&other, None).unwrap();
    assert_eq!(snapshot(&other), snapshot(&vars));
    assert!(loaded.optimizer.is_empty(), "no moments");
    assert_eq!(
        loaded.state.keys().collect::<Vec<_>>(),
        ["whitening.mean", "whitening.projection"]
    );
    assert_eq!(
        loaded.state["whitening.projection"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap(),
        state["whitening.projection"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    );
    // The sidecar says so and keeps the rest of what it said.
    assert!(loaded.meta.weights_only);
    assert_eq!(loaded.meta.mining_epoch, None);
    assert_eq!(
        CheckpointMeta {
            weights_only: false,
            mining_epoch: Some(1),
            ..loaded.meta.clone()
        },
        m
    );
    // Smaller, and the full file it replaced is gone.
    let slim = checkpoint::weights_bytes(dir.path(), "best").unwrap();
    assert!(slim < full, "{slim} of {full} bytes");
    let files: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|f| f.ends_with(".safetensors"))
        .collect();
    assert_eq!(files, ["best-step000000009-weights.safetensors"]);
    // Exporting it again (already weights-only) changes nothing.
    let bytes = std::fs::read(dir.path().join(&files[0])).unwrap();
    checkpoint::export_weights_only(dir.path(), "best", dir.path(), "best").unwrap();
    assert_eq!(std::fs::read(dir.path().join(&files[0])).unwrap(), bytes);
}
