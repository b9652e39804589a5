//! The pillar feature net: gradients, BatchNorm modes, masking, batches.

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use tdfa_bev::{BevConfig, PillarFeatureNet, is_buffer};
use tdfa_radar::RadarScan;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};

use crate::{assert_close, pt, scan};

fn net(cfg: BevConfig, dtype: DType) -> (VarMap, PillarFeatureNet) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, dtype, &Device::Cpu);
    let net = PillarFeatureNet::new(cfg, vb).unwrap();
    (vars, net)
}

fn scans() -> Vec<RadarScan> {
    (0..3)
        .map(|i| {
            let cfg = SyntheticScanConfig {
                points: 200 + 150 * i,
                ..Default::default()
            };
            synthetic_scan(&cfg, &mut tdfa_radar::scan_rng(7, i)).scan
        })
        .collect()
}

fn var(vars: &VarMap, name: &str) -> Tensor {
    vars.data().lock().unwrap()[name].as_tensor().clone()
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn every_trainable_variable_gets_a_gradient_from_the_map() {
    let (vars, net) = net(BevConfig::tiny(), DType::F32);
    let (map, reports) = net.encode(&scans(), true).unwrap();
    assert_eq!(map.dims(), &[3, 16, 108, 124]);
    assert!(reports.iter().all(|r| r.kept > 100));
    let grads = map.sum_all().unwrap().backward().unwrap();
    let data = vars.data().lock().unwrap();
    let mut trainable = 0;
    for (name, v) in data.iter() {
        if is_buffer(name) {
            assert!(grads.get(v.as_tensor()).is_none(), "{name} is a buffer");
            continue;
        }
        trainable += 1;
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let max = g
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(max > 0.0, "{name}: zero gradient");
    }
    assert_eq!(trainable, 3, "linear.weight, norm.weight, norm.bias");
}

/// x . W^T for every real point of a batch, computed here in f64.
fn linear_outputs(net: &PillarFeatureNet, vars: &VarMap, scans: &[RadarScan]) -> Vec<Vec<f64>> {
    let batch = net.pillarizer().pillarize_batch(scans).unwrap();
    let w: Vec<Vec<f32>> = var(vars, "linear.weight").to_vec2().unwrap();
    let mut out = Vec::new();
    for k in 0..batch.len() {
        for p in 0..batch.counts[k] as usize {
            let f = batch.point_features(k, p).unwrap();
            out.push(
                w.iter()
                    .map(|row| {
                        row.iter()
                            .zip(f)
                            .map(|(a, b)| f64::from(*a) * f64::from(*b))
                            .sum()
                    })
                    .collect(),
            );
        }
    }
    out
}

#[test]
fn batchnorm_updates_running_statistics_in_training_and_uses_them_in_evaluation() {
    let cfg = BevConfig::tiny();
    let (momentum, eps) = (cfg.bn_momentum, cfg.bn_eps);
    let (vars, net) = net(cfg, DType::F32);
    let scans = scans();
    let rows = linear_outputs(&net, &vars, &scans);
    let n = rows.len() as f64;
    let c = rows[0].len();
    let mean: Vec<f64> = (0..c)
        .map(|k| rows.iter().map(|r| r[k]).sum::<f64>() / n)
        .collect();
    let var_unbiased: Vec<f64> = (0..c)
        .map(|k| rows.iter().map(|r| (r[k] - mean[k]).powi(2)).sum::<f64>() / (n - 1.0))
        .collect();

    // Evaluation leaves the statistics alone.
    net.encode(&scans, false).unwrap();
    assert!(to_vec(net.norm().running_mean()).iter().all(|&v| v == 0.0));

    // One training step moves them by the momentum, over real points only.
    net.encode(&scans, true).unwrap();
    let rm = to_vec(net.norm().running_mean());
    let rv = to_vec(net.norm().running_var());
    let want_rm: Vec<f32> = mean.iter().map(|m| (momentum * m) as f32).collect();
    let want_rv: Vec<f32> = var_unbiased
        .iter()
        .map(|v| ((1.0 - momentum) + momentum * v) as f32)
        .collect();
    assert_close(&rm, &want_rm, 1e-4, "running mean");
    assert_close(&rv, &want_rv, 1e-3, "running var");
    assert_eq!(
        to_vec(&var(&vars, "norm.running_mean")),
        rm,
        "stored in the VarMap"
    );

    // Evaluation normalises by the running statistics: check one pillar.
    let batch = net.pillarizer().pillarize_batch(&scans).unwrap();
    let features = to_vec(&net.pillar_features(&batch, false).unwrap());
    let one = linear_outputs(&net, &vars, &scans[..1]);
    let count = batch.counts[0] as usize;
    for k in 0..c {
        let want = one[..count]
            .iter()
            .map(|r| ((r[k] - f64::from(rm[k])) / (f64::from(rv[k]) + eps).sqrt()).max(0.0))
            .fold(0.0, f64::max);
        let got = f64::from(features[k]);
        assert!((got - want).abs() < 1e-4, "channel {k}: {got} vs {want}");
    }
}

#[test]
fn padding_never_wins_the_max() {
    let (vars, net) = net(BevConfig::tiny(), DType::F32);
    // Every real point maps below zero; padding (a zero row) would give
    // the bias, 1, if it were not masked.
    {
        let data = vars.data().lock().unwrap();
        let w = data["linear.weight"].as_tensor();
        data["linear.weight"]
            .set(&w.ones_like().unwrap().neg().unwrap())
            .unwrap();
        let b = data["norm.bias"].as_tensor();
        data["norm.bias"].set(&b.ones_like().unwrap()).unwrap();
    }
    let s = scan(&[pt(10.0, 1.0, 0.5, 3.0, 5.0), pt(20.0, 2.0, 0.5, 3.0, 5.0)]);
    let batch = net.pillarizer().pillarize(&s).unwrap();
    let f = to_vec(&net.pillar_features(&batch, false).unwrap());
    assert_eq!(f.len(), 2 * 16);
    assert!(f.iter().all(|&v| v == 0.0), "{f:?}");
}

#[test]
fn a_repeated_point_passes_the_gradient_of_one() {
    // A pillar of one point, and of the same point twice (a recording
    // that repeats a point): the same feature, so the same gradient. A
    // reduce-max would give both copies the whole gradient, twice one's.
    let (vars, net) = net(BevConfig::tiny(), DType::F32);
    let a = pt(10.0, 1.0, 0.5, 3.0, 5.0);
    let b = pt(20.0, 2.0, 0.5, -1.0, 2.0);
    let grad = |points: &[tdfa_radar::RadarPoint]| {
        let batch = net.pillarizer().pillarize(&scan(points)).unwrap();
        assert_eq!(batch.len(), 2, "two pillars");
        // Evaluation: the BatchNorm's running statistics, so that the
        // repeat does not move the normalisation.
        let f = net.pillar_features(&batch, false).unwrap();
        let g = f.sum_all().unwrap().backward().unwrap();
        (
            to_vec(&f),
            to_vec(g.get(&var(&vars, "linear.weight")).unwrap()),
        )
    };
    let (f1, g1) = grad(&[a, b]);
    let (f2, g2) = grad(&[a, a, b]);
    assert_eq!(f1, f2, "the pillars' features");
    assert!(g1.iter().any(|&v| v != 0.0), "a gradient at all");
    assert_close(&g2, &g1, 1e-5, "linear.weight's gradient");
}

#[test]
fn a_mixed_batch_equals_its_scans_encoded_alone() {
    let (_vars, net) = net(BevConfig::tiny(), DType::F32);
    let mut scans = scans();
    scans.insert(1, scan(&[]));
    let (all, _) = net.encode(&scans, false).unwrap();
    for (b, s) in scans.iter().enumerate() {
        let (one, _) = net.encode(std::slice::from_ref(s), false).unwrap();
        assert_eq!(to_vec(&all.get(b).unwrap()), to_vec(&one), "scan {b}");
    }
    // Per-scan maps equal the batch's, in training (one BatchNorm batch) too.
    let (each, _) = net.encode_per_scan(&scans, false).unwrap();
    assert_eq!(each.len(), scans.len());
    for (b, one) in each.iter().enumerate() {
        assert_eq!(one.dims(), &[1, 16, 108, 124]);
        assert_eq!(to_vec(&all.get(b).unwrap()), to_vec(one), "scan {b}");
    }
    let (all_t, _) = net.encode(&scans, true).unwrap();
    let (each_t, _) = net.encode_per_scan(&scans, true).unwrap();
    for (b, one) in each_t.iter().enumerate() {
        assert_close(
            &to_vec(&all_t.get(b).unwrap()),
            &to_vec(one),
            1e-6,
            "training",
        );
    }
    // The empty scan's map is zero.
    assert!(to_vec(&all.get(1).unwrap()).iter().all(|&v| v == 0.0));
}

#[test]
fn the_map_holds_each_pillar_at_its_cell_and_zero_elsewhere() {
    let (_vars, net) = net(BevConfig::tiny(), DType::F32);
    let s = &scans()[0];
    let batch = net.pillarizer().pillarize(s).unwrap();
    let features = net.pillar_features(&batch, false).unwrap();
    let map = net.forward(&batch, false).unwrap();
    let (h, w) = batch.grid;
    let map = map.reshape((16, h * w)).unwrap().t().unwrap();
    let map: Vec<Vec<f32>> = map.to_vec2().unwrap();
    let features: Vec<Vec<f32>> = features.to_vec2().unwrap();
    let mut occupied = vec![false; h * w];
    for (k, f) in features.iter().enumerate() {
        let cell = batch.cells[k] as usize;
        occupied[cell] = true;
        assert_eq!(&map[cell], f, "pillar {k}");
    }
    for (cell, row) in map.iter().enumerate() {
        if !occupied[cell] {
            assert!(
                row.iter().all(|&v| v == 0.0),
                "cell {cell} without a pillar"
            );
        }
    }
}

#[test]
fn an_empty_batch_gives_zero_maps_and_keeps_the_statistics() {
    let (_vars, net) = net(BevConfig::tiny(), DType::F32);
    let (map, reports) = net
        .encode(&[scan(&[]), scan(&[pt(-5.0, 0.0, 0.0, 0.0, 0.0)])], true)
        .unwrap();
    assert_eq!(map.dims(), &[2, 16, 108, 124]);
    assert_eq!(reports[1].out_of_range, 1);
    assert!(to_vec(&map).iter().all(|&v| v == 0.0));
    assert!(to_vec(net.norm().running_mean()).iter().all(|&v| v == 0.0));
}

#[test]
fn the_net_runs_in_f64_and_for_the_paper_grid() {
    let (_vars, net64) = net(BevConfig::tiny(), DType::F64);
    let (map, _) = net64.encode(&scans()[..1], true).unwrap();
    assert_eq!(map.dtype(), DType::F64);
    let (_vars, paper) = net(BevConfig::paper(), DType::F32);
    let (map, _) = paper.encode(&scans()[..2], false).unwrap();
    assert_eq!(map.dims(), &[2, 64, 216, 248]);
}

#[test]
fn the_custom_scatter_equals_index_add_in_values_and_gradients() {
    use candle::Var;
    use tdfa_bev::{ScatterPath, scatter_pillars};
    for dtype in [DType::F32, DType::F64] {
        // Five pillars over two scans of a 3 x 4 grid; two share a cell.
        let cells = [0u32, 5, 11, 12 + 5, 5];
        let f = Var::from_tensor(
            &Tensor::arange(0.0, 15.0, &Device::Cpu)
                .unwrap()
                .reshape((5, 3))
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let weights = Tensor::arange(0.0, 72.0, &Device::Cpu)
            .unwrap()
            .reshape((2, 3, 3, 4))
            .unwrap()
            .to_dtype(dtype)
            .unwrap();
        let mut outs = Vec::new();
        for path in [ScatterPath::Auto, ScatterPath::IndexAdd] {
            let map = scatter_pillars(f.as_tensor(), &cells, 2, (3, 4), path).unwrap();
            assert_eq!(map.dims(), &[2, 3, 3, 4]);
            let loss = (&map * &weights).unwrap().sum_all().unwrap();
            let g = loss.backward().unwrap();
            outs.push((to_vec(&map), to_vec(g.get(f.as_tensor()).unwrap())));
        }
        assert_eq!(outs[0], outs[1], "{dtype:?}");
        let (map, grad) = &outs[0];
        // Pillar 1 and 4 share cell 5 of scan 0: channel c holds 3 + c + 12 + c.
        assert_eq!(map[5], 3.0 + 12.0);
        assert_eq!(map[12 + 5], 4.0 + 13.0);
        // Pillar 3 sits at cell 5 of scan 1.
        assert_eq!(map[36 + 5], 9.0);
        // The gradient of pillar k, channel c, is the weight at its place.
        assert_eq!(grad[3 * 3..3 * 3 + 3], [41.0, 53.0, 65.0]);
    }
}

#[test]
fn scatter_refuses_cells_outside_the_batch() {
    use tdfa_bev::{Error, ScatterPath, scatter_pillars};
    let f = Tensor::zeros((1, 2), DType::F32, &Device::Cpu).unwrap();
    let err = scatter_pillars(&f, &[12], 1, (3, 4), ScatterPath::Auto).unwrap_err();
    assert!(matches!(err, Error::Mismatch(_)), "{err}");
}

#[test]
fn the_map_gradients_match_finite_differences_in_f64() {
    // The training forward (the masked BatchNorm on batch statistics, the
    // ReLU, the max over each pillar's points, the scatter) against
    // central differences along a random direction per variable, the
    // variables set from a fixed seed off their initial values.
    let (vars, net) = net(BevConfig::tiny(), DType::F64);
    // Deterministic values in (lo, hi): a sine hash of the index and a salt.
    let uniform = |dims: &[usize], lo: f64, hi: f64, salt: f64| {
        let n: usize = dims.iter().product();
        let v: Vec<f64> = (0..n)
            .map(|i| {
                let h = ((i as f64 * 12.9898 + salt * 78.233).sin() * 43_758.545).fract();
                lo + (hi - lo) * (h + 1.0) / 2.0
            })
            .collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    };
    let mut names: Vec<String> = vars
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|k| !is_buffer(k))
        .cloned()
        .collect();
    names.sort();
    assert_eq!(names, ["linear.weight", "norm.bias", "norm.weight"]);
    for name in &names {
        let v = var(&vars, name);
        let new = match name.as_str() {
            "linear.weight" => uniform(v.dims(), -0.5, 0.5, 1.0),
            "norm.weight" => (uniform(v.dims(), -0.2, 0.2, 2.0) + 1.0).unwrap(),
            _ => uniform(v.dims(), -0.3, 0.3, 3.0),
        };
        vars.data().lock().unwrap()[name].set(&new).unwrap();
    }
    let scans = scans();
    let batch = net.pillarizer().pillarize_batch(&scans).unwrap();
    let dims = [3, 16, 108, 124];
    let probe = uniform(&dims, -1.0, 1.0, 4.0);
    let loss = || -> Tensor {
        let map = net.forward(&batch, true).unwrap();
        assert_eq!(map.dims(), dims);
        (&map * &probe).unwrap().sum_all().unwrap()
    };
    let grads = loss().backward().unwrap();
    let eps = 1e-7;
    for (k, name) in names.iter().enumerate() {
        let v = vars.data().lock().unwrap()[name].clone();
        let base = v.as_tensor().copy().unwrap();
        let dir = uniform(base.dims(), -1.0, 1.0, 5.0 + k as f64);
        let at = |s: f64| {
            v.set(&(&base + (&dir * s).unwrap()).unwrap()).unwrap();
            loss().to_scalar::<f64>().unwrap()
        };
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
        v.set(&base).unwrap();
        let g = grads.get(v.as_tensor()).unwrap();
        let analytic = (g * &dir)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        assert!(
            (numeric - analytic).abs() < 1e-5 * (1.0 + analytic.abs()),
            "{name}: finite differences {numeric:e}, backward {analytic:e}"
        );
        assert!(analytic.abs() > 1e-3, "{name}: {analytic:e}");
    }
}
