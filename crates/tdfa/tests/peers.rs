//! Table I's peers as the facade's network: their configs, training
//! through the same `Trainer`, a checkpoint that `Describer` loads, and
//! the streaming paths (each scan's feature kept) equal to the batch one.

#![allow(clippy::unwrap_used)]

use tdfa::data::Sequence;
use tdfa::peers::{AutoPlaceConfig, PeerConfig};
use tdfa::{Describer, ModelConfig, NoProgress, TrainConfig, Trainer};

fn sequences() -> Vec<Sequence> {
    tdfa::simulate_sequences(&tdfa::sim::SimConfig::tiny()).unwrap()
}

/// AutoPlace* on 64 x 64 cells after `tiny`'s front end.
fn autoplace() -> ModelConfig {
    ModelConfig::tiny().with_peer(PeerConfig::AutoPlace(AutoPlaceConfig {
        x_range_m: [0.0, 64.0],
        y_range_m: [-32.0, 32.0],
        ..AutoPlaceConfig::tiny()
    }))
}

#[test]
fn the_autoplace_config_round_trips_and_refuses_what_it_cannot_run() {
    let cfg = autoplace();
    assert_eq!((cfg.network(), cfg.method()), ("autoplace", "AutoPlace*"));
    assert!(!cfg.alignment);
    assert_eq!(cfg.descriptor_dim(), 256);
    let text = cfg.to_toml().unwrap();
    assert!(text.contains("[autoplace]"), "{text}");
    assert_eq!(ModelConfig::from_toml(&text).unwrap(), cfg);
    // TDFANet's config writes no [autoplace] table, as before it existed.
    let tdfa = ModelConfig::tiny().to_toml().unwrap();
    assert!(!tdfa.contains("autoplace"), "{tdfa}");
    assert_eq!(ModelConfig::tiny().network(), "tdfanet");
    let aligned = ModelConfig {
        alignment: true,
        ..autoplace()
    };
    let err = aligned.validate().unwrap_err();
    assert!(err.to_string().contains("alignment = false"), "{err}");
    let mut other_k = autoplace();
    other_k.frames = 4;
    let err = other_k.validate().unwrap_err();
    assert!(err.to_string().contains("`autoplace.frames` = 3"), "{err}");
    // Per-level alignment is TDFANet's pyramid's: a peer refuses the switch.
    let vars = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vars, candle::DType::F32, &candle::Device::Cpu);
    let mut net = tdfa::TdfaNet::new(cfg, vb).unwrap();
    let err = net.set_align_levels(true).unwrap_err();
    assert!(err.to_string().contains("AutoPlace*"), "{err}");
    assert!(!net.config().align_levels);
}

#[test]
fn the_peer_config_files_are_the_peers_tiny_presets() {
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    for name in tdfa::peers::PEERS {
        let path = repo.join(format!("configs/{name}-tiny.toml"));
        let text = std::fs::read_to_string(&path).unwrap();
        let cfg = ModelConfig::from_toml(&text).unwrap();
        let preset = ModelConfig::tiny().with_peer(PeerConfig::preset(name, "tiny").unwrap());
        assert_eq!(cfg, preset, "{}", path.display());
    }
}

#[test]
fn seqot_and_minkloc3d_configs_round_trip_and_one_network_is_given() {
    for (name, method) in [("seqot", "SeqOT*"), ("minkloc3d", "MinkLoc3D")] {
        let cfg = ModelConfig::tiny().with_peer(PeerConfig::preset(name, "tiny").unwrap());
        assert_eq!((cfg.network(), cfg.method()), (name, method));
        let text = cfg.to_toml().unwrap();
        assert!(text.contains(&format!("[{name}]")), "{text}");
        assert_eq!(ModelConfig::from_toml(&text).unwrap(), cfg);
    }
    // Two tables at once are refused; with_peer replaces the one before.
    let mut two = autoplace();
    two.seqot = PeerConfig::preset("seqot", "tiny").and_then(|p| match p {
        PeerConfig::SeqOt(c) => Some(c),
        _ => None,
    });
    let err = two.validate().unwrap_err();
    assert!(err.to_string().contains("one network at a time"), "{err}");
    let replaced = autoplace().with_peer(PeerConfig::preset("minkloc3d", "tiny").unwrap());
    assert!(replaced.autoplace.is_none() && replaced.validate().is_ok());
    // MinkLoc3D takes any window (it describes the newest scan).
    let mut five = replaced;
    five.frames = 5;
    assert!(five.validate().is_ok());
}

/// Trains `cfg` 4 steps, checks its variables are `prefix.*` (`vars` of
/// them), loads the checkpoint, and compares the cached streaming path
/// with the exact one; returns the loaded model and the sequences.
fn trains_saves_loads_and_streams(
    cfg: ModelConfig,
    prefix: &str,
    vars: usize,
) -> (Describer, Vec<Sequence>) {
    let seqs = sequences();
    let dir = tempfile::tempdir().unwrap();
    let train = TrainConfig {
        steps_per_epoch: 4,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(cfg, train, &seqs, &[0]).unwrap();
    let before = trainer.weights_hash().unwrap();
    let data = tdfa::FitData {
        sequences: &seqs,
        train_only_scenarios: &[],
        validation: &[],
        validate: true,
        query_stride: 10,
    };
    let best = trainer
        .fit(1, dir.path(), &data, &mut Vec::new(), &mut NoProgress)
        .unwrap();
    assert!(best.is_some());
    assert_ne!(trainer.weights_hash().unwrap(), before);
    // Only the peer's variables: no BEV encoder or aggregator beside it.
    {
        let names = trainer.vars().data().lock().unwrap();
        assert_eq!(names.len(), vars);
        assert!(
            names.keys().all(|k| k.starts_with(&format!("{prefix}."))),
            "{:?}",
            names.keys()
        );
    }
    let meta = tdfa::checkpoint::read_meta(dir.path(), "latest").unwrap();
    assert!(meta.config_toml.contains(&format!("[{prefix}]")));

    let model = Describer::from_checkpoint(dir.path(), "latest").unwrap();
    assert_eq!(model.net().config().network(), prefix);
    let net = model.net();
    let fronts: Vec<_> = seqs
        .iter()
        .enumerate()
        .map(|(i, s)| tdfa::front_ends(net, s, i, 0))
        .collect();
    let frames: Vec<tdfa::data::FrameRef> = (2..60)
        .step_by(7)
        .map(|scan| tdfa::data::FrameRef { sequence: 1, scan })
        .collect();
    let exact = tdfa::describe_frames(net, &fronts, &frames, 4, &mut NoProgress).unwrap();
    let cached = tdfa::describe_frames_cached(net, &fronts, &frames, &mut NoProgress).unwrap();
    assert_eq!(exact.len(), frames.len() * 256);
    let diff = exact
        .iter()
        .zip(&cached)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(diff < 1e-5, "{diff}");
    (model, seqs)
}

#[test]
fn seqot_and_minkloc3d_train_save_load_and_stream_like_tdfanet() {
    let peer = |name| ModelConfig::tiny().with_peer(PeerConfig::preset(name, "tiny").unwrap());
    trains_saves_loads_and_streams(peer("seqot"), "seqot", 37);
    trains_saves_loads_and_streams(peer("minkloc3d"), "minkloc3d", 29);
}

#[test]
fn autoplace_trains_saves_loads_and_streams_like_tdfanet() {
    let (model, seqs) = trains_saves_loads_and_streams(autoplace(), "autoplace", 20);

    // AutoPlace's RCS re-ranking: at alpha 0 the descriptor order (the
    // report is the plain one's); at 1 the RCS histograms alone order the
    // top 25, which changes what comes first; a frame without its front
    // end is an error.
    use tdfa::eval::{EvalPlan, descriptor_report, rcs_reranked_report};
    use tdfa::peers::rcs::RcsRerankConfig;
    let plan = EvalPlan::new(&seqs, &[], tdfa::data::Radii::default(), 5);
    let (fronts, d) = model
        .describe_plan(&seqs, &plan, 0, tdfa::DescribePath::Exact, &mut NoProgress)
        .unwrap();
    let plain = descriptor_report("plain", &plan, &d, 256).unwrap();
    let at = |alpha: f64| {
        let cfg = RcsRerankConfig {
            alpha,
            ..Default::default()
        };
        rcs_reranked_report("rcs", &plan, &d, 256, &fronts, &cfg).unwrap()
    };
    let recall = |r: &tdfa::retrieval::Report| r.sets.last().unwrap().evaluation.recall.clone();
    assert_eq!(recall(&at(0.0)), recall(&plain));
    assert_ne!(recall(&at(1.0))[0], recall(&plain)[0]);
    // Recall@25 is the same set of candidates, re-ordered.
    assert_eq!(recall(&at(1.0))[24], recall(&plain)[24]);
    let err = rcs_reranked_report(
        "rcs",
        &plan,
        &d,
        256,
        &fronts[..1],
        &RcsRerankConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("no front end for frame"), "{err}");
}
