//! The wired model: configs, the front end, descriptors of simulated
//! windows, the loss, and gradients from the loss to every variable.

#![allow(clippy::unwrap_used)]

use candle::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use tdfa::{
    Error, FrontEnd, ModelConfig, MotionStatus, TdfaNet, in_batch_loss, lazy_quadruplet_loss,
};

fn repo(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

#[test]
fn the_config_files_are_the_presets() {
    for name in ["tiny", "paper"] {
        let text = std::fs::read_to_string(repo(&format!("configs/{name}.toml"))).unwrap();
        let preset = ModelConfig::preset(name).unwrap();
        assert_eq!(ModelConfig::from_toml(&text).unwrap(), preset);
        let back = ModelConfig::from_toml(&preset.to_toml().unwrap()).unwrap();
        assert_eq!(back, preset);
    }
}

#[test]
fn bad_configs_name_the_key() {
    let text = std::fs::read_to_string(repo("configs/tiny.toml")).unwrap();
    let msg = |t: &str| match ModelConfig::from_toml(t) {
        Err(Error::Config(m)) => m,
        other => panic!("expected a config error, got {other:?}"),
    };
    let unknown = text.replace("alignment = true", "alignment = true\nalignmnet = false");
    assert!(msg(&unknown).contains("alignmnet"), "{}", msg(&unknown));
    let wrong = text.replace("frames = 3", "frames = \"three\"");
    assert!(msg(&wrong).contains("frames"), "{}", msg(&wrong));
    let nested = text.replace("heads = 4", "heads = 4\nhedas = 2");
    assert!(msg(&nested).contains("hedas"), "{}", msg(&nested));
    let mismatch = text.replace("channels = 16\n# Deformable", "channels = 32\n# Deformable");
    assert!(msg(&mismatch).contains("channels"), "{}", msg(&mismatch));
    let growth = text.replace("level_growth = 2", "level_growth = 0");
    let err = ModelConfig::from_toml(&growth).unwrap_err().to_string();
    assert!(err.contains("level_growth"), "{err}");
}

#[test]
fn a_config_written_before_level_growth_identity_reach_and_whole_cells_has_their_defaults() {
    let text = std::fs::read_to_string(repo("configs/tiny.toml")).unwrap();
    let older = text
        .replace("level_growth = 2\n", "")
        .replace("identity_reach = 0.5\n", "")
        .replace("whole_cells = false\n", "");
    assert!(!older.contains("whole_cells"));
    assert_ne!(older, text);
    let cfg = ModelConfig::from_toml(&older).unwrap();
    assert_eq!(cfg, ModelConfig::tiny());
    assert_eq!(cfg.stpdfa.level_channels(3), 128);
}

fn net(cfg: ModelConfig) -> (VarMap, TdfaNet) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = TdfaNet::new(cfg, vb).unwrap();
    (vars, net)
}

/// The front end of the tiny world's first traversal.
fn front_ends(net: &TdfaNet) -> Vec<FrontEnd> {
    let mut cfg = tdfa::sim::SimConfig::tiny();
    cfg.scenarios[0].traversals.truncate(1);
    let seq = tdfa::sim::simulate(&cfg).unwrap().remove(0);
    seq.scans
        .iter()
        .enumerate()
        .map(|(k, s)| net.front_end(s, &mut tdfa::radar::scan_rng(1, k)))
        .collect()
}

#[test]
fn windows_of_simulated_scans_give_unit_descriptors() {
    let (_vars, model) = net(ModelConfig::tiny());
    let fronts = front_ends(&model);
    let estimated = fronts
        .iter()
        .filter(|f| f.status == MotionStatus::Estimated)
        .count();
    assert!(
        estimated * 10 >= fronts.len() * 9,
        "{estimated} of {}",
        fronts.len()
    );
    let windows: Vec<&[FrontEnd]> = [10, 50, 90].iter().map(|&t| &fronts[t - 2..=t]).collect();
    let d = model.describe(&windows, None).unwrap();
    assert_eq!(d.dims(), &[3, 256]);
    let norms: Vec<f32> = d
        .sqr()
        .unwrap()
        .sum(1)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-5), "{norms:?}");
    // One window alone gives the same descriptor in evaluation mode.
    let one = model.describe(&windows[1..2], None).unwrap();
    let diff = (one - d.narrow(0, 1, 1).unwrap()).unwrap();
    let diff = diff
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-5, "{diff}");
    // Streaming's path: each scan encoded alone, the window aggregated
    // from the kept maps, gives the same descriptor to the bit.
    let maps: Vec<_> = windows[1]
        .iter()
        .map(|f| model.encode(f).unwrap())
        .collect();
    let motions = vec![windows[1].iter().map(|f| f.motion).collect::<Vec<_>>()];
    let streamed = model.describe_maps(maps, &motions, None).unwrap();
    let one: Vec<f32> = model
        .describe(&windows[1..2], None)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(
        streamed.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        one
    );
    // The plain variant (Table II's first row) runs too.
    let (_vars, plain) = net(ModelConfig::tiny().plain());
    assert_eq!(plain.describe(&windows, None).unwrap().dims(), &[3, 256]);
    // A window of the wrong length is an error.
    assert!(model.describe(&[&fronts[0..2]], None).is_err());
}

#[test]
fn the_lazy_quadruplet_loss_matches_its_definition() {
    let dev = &Device::Cpu;
    let t = |v: &[f32], n: usize| Tensor::from_slice(v, (n, 2), dev).unwrap();
    let q = t(&[1.0, 0.0], 1);
    let pos = t(&[0.0, 1.0, 1.0, 0.1], 2); // squared distances 2, 0.01
    let neg = t(&[0.9, 0.0, -1.0, 0.0], 2); // 0.01, 4
    let other = t(&[0.9, 0.1], 1); // to the negatives: 0.01, 3.62
    let loss = lazy_quadruplet_loss(&q, &pos, &neg, &other, 0.2, 0.1).unwrap();
    // max(0.2 + 0.01 - 0.01, 0) + max(0.1 + 0.01 - 0.01, 0)
    let v = loss.to_scalar::<f32>().unwrap();
    assert!((v - 0.3).abs() < 1e-5, "{v}");
}

/// After four steps of `loss` (of the descriptors of the windows ending
/// at `at`), a non-zero gradient reaches every trainable variable.
fn every_variable_gets_a_gradient(
    cfg: ModelConfig,
    at: &[usize],
    loss: impl Fn(&Tensor) -> Tensor,
) {
    let (vars, model) = net(cfg);
    let fronts = front_ends(&model);
    let windows: Vec<&[FrontEnd]> = at.iter().map(|&t| &fronts[t - 2..=t]).collect();
    let mut rng = tdfa::radar::scan_rng(4, 0);
    let mut loss = || loss(&model.describe(&windows, Some(&mut rng)).unwrap());
    let trainable: Vec<Var> = {
        let data = vars.data().lock().unwrap();
        data.iter()
            .filter(|(name, _)| !tdfa::bev::is_buffer(name))
            .map(|(_, v)| v.clone())
            .collect()
    };
    // Steps first: Deformable DETR's zero-weight offsets pass no gradient
    // back until they have moved, and the identity initialisation's zero
    // blocks open one pyramid level a step (see tdfa-stpdfa's test).
    let params = ParamsAdamW {
        lr: 1e-3,
        weight_decay: 0.0,
        ..Default::default()
    };
    let mut opt = AdamW::new(trainable, params).unwrap();
    for _ in 0..4 {
        let l = loss();
        assert!(l.to_scalar::<f32>().unwrap() > 0.0);
        opt.backward_step(&l).unwrap();
    }
    let grads = loss().backward().unwrap();
    let data = vars.data().lock().unwrap();
    let mut missing = Vec::new();
    for (name, v) in data.iter() {
        if tdfa::bev::is_buffer(name) {
            continue;
        }
        let ok = grads.get(v.as_tensor()).is_some_and(|g| {
            g.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        });
        if !ok {
            missing.push(name.clone());
        }
    }
    assert!(missing.is_empty(), "no gradient: {missing:?}");
    assert!(data.keys().any(|k| k.starts_with("bev.")));
    assert!(data.keys().any(|k| k.starts_with("stpdfa.dfa0.attention")));
}

#[test]
fn the_loss_reaches_every_variable_of_the_model() {
    // A tuple: query, 2 positives (nearby windows), 2 negatives, 1 other.
    every_variable_gets_a_gradient(ModelConfig::tiny(), &[40, 41, 42, 120, 160, 200], |d| {
        let part = |a, n| d.narrow(0, a, n).unwrap();
        lazy_quadruplet_loss(&part(0, 1), &part(1, 2), &part(3, 2), &part(5, 1), 0.2, 0.1).unwrap()
    });
}

#[test]
fn the_in_batch_loss_reaches_every_variable_of_the_model() {
    // Three places, each a query and a nearby positive window; the model
    // as it ships, then with its pyramid's levels aligned.
    let mut levels = ModelConfig::tiny();
    levels.align_levels = true;
    for cfg in [ModelConfig::tiny(), levels] {
        every_variable_gets_a_gradient(cfg, &[40, 120, 200, 42, 122, 202], |d| {
            in_batch_loss(
                &d.narrow(0, 0, 3).unwrap(),
                &d.narrow(0, 3, 3).unwrap(),
                0.1,
            )
            .unwrap()
        });
    }
}

#[test]
fn the_in_batch_loss_matches_its_definition_and_its_gradient_finite_differences() {
    let dev = &Device::Cpu;
    let q = [[1.0, 0.0], [0.0, 1.0]];
    let p = [[1.0, 0.0], [0.6, 0.8]];
    let tau = 0.5;
    let lse = |v: [f64; 2]| (v[0].exp() + v[1].exp()).ln();
    let expect = |q: [[f64; 2]; 2]| {
        let s = |i: usize, j: usize| (q[i][0] * p[j][0] + q[i][1] * p[j][1]) / tau;
        let rows = lse([s(0, 0), s(0, 1)]) - s(0, 0) + lse([s(1, 0), s(1, 1)]) - s(1, 1);
        let cols = lse([s(0, 0), s(1, 0)]) - s(0, 0) + lse([s(0, 1), s(1, 1)]) - s(1, 1);
        (rows + cols) / 4.0
    };
    let qv = candle::Var::from_slice(&[1.0f64, 0.0, 0.0, 1.0], (2, 2), dev).unwrap();
    let pt = Tensor::from_slice(&[1.0f64, 0.0, 0.6, 0.8], (2, 2), dev).unwrap();
    let loss = in_batch_loss(qv.as_tensor(), &pt, tau).unwrap();
    let v = loss.to_scalar::<f64>().unwrap();
    assert!((v - expect(q)).abs() < 1e-12, "{v} {}", expect(q));
    let grad = loss.backward().unwrap();
    let g = grad.get(qv.as_tensor()).unwrap().flatten_all().unwrap();
    let g = g.to_vec1::<f64>().unwrap();
    for k in 0..4 {
        let (i, j) = (k / 2, k % 2);
        let h = 1e-6;
        let (mut up, mut down) = (q, q);
        up[i][j] += h;
        down[i][j] -= h;
        let fd = (expect(up) - expect(down)) / (2.0 * h);
        assert!(
            (g[k] - fd).abs() < 1e-7,
            "d/dq[{i}][{j}]: {} against {fd}",
            g[k]
        );
    }
}

#[test]
fn the_cached_pyramid_path_equals_the_exact_one_where_it_should() {
    let max_diff = |a: &[f32], b: &[f32]| {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let vec = |t: candle::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Without the pyramid there is nothing to approximate: the walk over a
    // sequence (early scans, gaps, repeats) gives describe_frames' values.
    let mut cfg = ModelConfig::tiny();
    cfg.stpdfa.pyramid = false;
    let (_vars, flat) = net(cfg);
    let fronts = vec![front_ends(&flat)];
    let frames: Vec<tdfa::data::FrameRef> = [0, 1, 2, 3, 9, 10, 40, 41, 42, 90]
        .iter()
        .map(|&scan| tdfa::data::FrameRef { sequence: 0, scan })
        .collect();
    let exact = tdfa::describe_frames(&flat, &fronts, &frames, 4, &mut tdfa::NoProgress).unwrap();
    let cached =
        tdfa::describe_frames_cached(&flat, &fronts, &frames, &mut tdfa::NoProgress).unwrap();
    assert!(max_diff(&exact, &cached) < 1e-6);
    // With the pyramid and a car at rest (no shift), levels of the maps
    // are the levels of the aligned maps.
    let (_vars, full) = net(ModelConfig::tiny());
    let mut still: Vec<FrontEnd> = front_ends(&full)[20..23].to_vec();
    for f in &mut still {
        f.motion.velocity_mps = [0.0; 3];
    }
    let levels = levels_of(&full, &still);
    assert_eq!(levels[0].len(), 4);
    let motions = motions_of(&still);
    let cached = vec(full.describe_cached(&levels, &motions).unwrap());
    let exact = vec(full.describe(&[&still[..]], None).unwrap());
    assert!(
        max_diff(&exact, &cached) < 1e-5,
        "{}",
        max_diff(&exact, &cached)
    );
    // A window of the wrong length is an error.
    assert!(full.describe_cached(&levels[..2], &motions[..2]).is_err());
    // A moving car: the pyramid of aligned maps is not the aligned
    // pyramid, so the cached path only approximates the shipped model's;
    // with `align_levels` the cached path is the model's own. Random
    // initialisation (the identity one gives the coarser levels no say).
    let mut random = ModelConfig::tiny();
    random.stpdfa.identity_init = false;
    let (_vars, shipped) = net(random.clone());
    let window = &fronts[0][40..43];
    let approx = vec(shipped
        .describe_cached(&levels_of(&shipped, window), &motions_of(window))
        .unwrap());
    let moving = vec(shipped.describe(&[window], None).unwrap());
    let off = max_diff(&moving, &approx);
    assert!(off > 1e-3, "the approximation's error {off}");
    // The same weights switched to per-level alignment describe as their
    // cached path, and switched back as before.
    let mut switched = shipped.clone();
    switched.set_align_levels(true).unwrap();
    assert!(switched.config().align_levels);
    let on = vec(switched.describe(&[window], None).unwrap());
    assert!(max_diff(&on, &approx) < 1e-5, "{}", max_diff(&on, &approx));
    switched.set_align_levels(false).unwrap();
    let back = vec(switched.describe(&[window], None).unwrap());
    assert!(
        max_diff(&back, &moving) < 1e-6,
        "{}",
        max_diff(&back, &moving)
    );
    random.align_levels = true;
    let (_vars, levelled) = net(random);
    let exact =
        tdfa::describe_frames(&levelled, &fronts, &frames, 4, &mut tdfa::NoProgress).unwrap();
    let cached =
        tdfa::describe_frames_cached(&levelled, &fronts, &frames, &mut tdfa::NoProgress).unwrap();
    assert!(
        max_diff(&exact, &cached) < 1e-5,
        "{}",
        max_diff(&exact, &cached)
    );
    let mut rotating = ModelConfig::tiny();
    rotating.align_levels = true;
    rotating.align.use_yaw_rate = true;
    assert!(rotating.validate().is_err());
    // Nor can a model that rotates its frames be switched to it.
    rotating.align_levels = false;
    let (_vars, mut yawing) = net(rotating);
    assert!(yawing.set_align_levels(true).is_err());
    assert!(!yawing.config().align_levels);
}

fn levels_of(net: &TdfaNet, window: &[FrontEnd]) -> Vec<Vec<Tensor>> {
    window
        .iter()
        .map(|f| net.encode_levels(f).unwrap())
        .collect()
}

fn motions_of(window: &[FrontEnd]) -> Vec<tdfa::align::MotionSample> {
    window.iter().map(|f| f.motion).collect()
}

#[test]
fn a_frozen_net_describes_as_the_tracked_one_and_follows_its_variables() {
    let (vars, tracked) = net(ModelConfig::tiny());
    let frozen = TdfaNet::frozen(ModelConfig::tiny(), &vars).unwrap();
    let fronts = front_ends(&tracked);
    let windows: Vec<&[FrontEnd]> = [20, 60].iter().map(|&t| &fronts[t - 2..=t]).collect();
    #[allow(clippy::disallowed_methods)] // a comparison, no gradient
    let diff = |a: &Tensor, b: &Tensor| {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let (a, b) = (
        tracked.describe(&windows, None).unwrap(),
        frozen.describe(&windows, None).unwrap(),
    );
    // The tracked net takes the unchained pyramid.
    assert!(
        a.track_op() && !b.track_op(),
        "{} {}",
        a.track_op(),
        b.track_op()
    );
    assert!(diff(&a, &b) < 1e-5, "{}", diff(&a, &b));
    // A training forward (BatchNorm's running statistics move) and a step
    // on the variables show in the frozen net (shared storage).
    let mut rng = tdfa::radar::scan_rng(3, 0);
    let trained = tracked.describe(&windows, Some(&mut rng)).unwrap();
    let mut opt = AdamW::new(vars.all_vars(), ParamsAdamW::default()).unwrap();
    opt.backward_step(&trained.sum_all().unwrap()).unwrap();
    assert!(diff(&b, &frozen.describe(&windows, None).unwrap()) > 1e-4);
    let (a, b) = (
        tracked.describe(&windows, None).unwrap(),
        frozen.describe(&windows, None).unwrap(),
    );
    assert!(diff(&a, &b) < 1e-5, "after a step: {}", diff(&a, &b));
}

#[test]
fn a_net_loaded_from_a_checkpoint_tracks_nothing_and_describes_as_the_trained_one() {
    let (vars, tracked) = net(ModelConfig::tiny());
    let named: Vec<(String, Var)> = {
        let data = vars.data().lock().unwrap();
        data.iter()
            .filter(|(k, _)| !tdfa::bev::is_buffer(k))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    };
    let adam = tdfa::Adam::new(named, tdfa::AdamConfig::default()).unwrap();
    let meta = tdfa::checkpoint::CheckpointMeta {
        config_toml: ModelConfig::tiny().to_toml().unwrap(),
        epoch: 0,
        step: 0,
        optimizer_steps: 0,
        rng: tdfa::checkpoint::RngState::of(&tdfa::radar::scan_rng(0, 0)),
        metrics: Default::default(),
        mining_epoch: None,
        validation: None,
        weights_only: false,
    };
    let dir = tempfile::tempdir().unwrap();
    tdfa::checkpoint::save(dir.path(), "latest", &vars, &adam, &meta).unwrap();
    let loaded = tdfa::Describer::from_checkpoint(dir.path(), "latest").unwrap();
    let fronts = front_ends(&tracked);
    let windows: Vec<&[FrontEnd]> = [30].iter().map(|&t| &fronts[t - 2..=t]).collect();
    let (a, b) = (
        tracked.describe(&windows, None).unwrap(),
        loaded.net().describe(&windows, None).unwrap(),
    );
    assert!(!b.track_op());
    let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
}
