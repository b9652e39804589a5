//! The aggregator: gradients to every variable, shapes, the layers' parts,
//! and an overfitting run.

use candle::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand_chacha::rand_core::SeedableRng;
use tdfa_stpdfa::{ChaCha8Rng, OpPath, Stpdfa, StpdfaConfig, upsample_bilinear};

use crate::{max_diff, uniform, values};

fn build(cfg: StpdfaConfig) -> (VarMap, Stpdfa) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = Stpdfa::new(cfg, vb).unwrap();
    (vars, net)
}

fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// Every variable but the BatchNorm statistics.
fn trainable(vars: &VarMap) -> Vec<Var> {
    let data = vars.data().lock().unwrap();
    data.iter()
        .filter(|(name, _)| !is_buffer(name))
        .map(|(_, v)| v.clone())
        .collect()
}

/// K = 3 sparse, non-negative maps like a PFN's.
fn window(b: usize, c: usize, h: usize, w: usize, seed: u64) -> Vec<Tensor> {
    (0..3)
        .map(|k| {
            let x = uniform(&[b, c, h, w], -3.0, 1.0, seed + k, DType::F32);
            x.relu().unwrap()
        })
        .collect()
}

#[test]
fn every_trainable_variable_gets_a_gradient() {
    for (pyramid, deformable, occupied, identity, regions, growth) in [
        (true, true, false, false, [1, 1], 2),
        (false, true, false, false, [1, 1], 2),
        (true, false, false, false, [1, 1], 2),
        (true, true, true, false, [1, 1], 2),
        (true, true, true, true, [1, 1], 2),
        (true, true, true, true, [2, 2], 2),
        (true, true, false, false, [1, 2], 2),
        (true, true, true, true, [1, 1], 1),
        (true, false, true, true, [1, 1], 1),
    ] {
        let cfg = StpdfaConfig {
            pyramid,
            deformable,
            gem_occupied_only: occupied,
            identity_init: identity,
            gem_regions: regions,
            level_growth: growth,
            ..StpdfaConfig::tiny()
        };
        let (vars, net) = build(cfg);
        // 24 x 20: level 2 is 6 x 5, where candle's own conv backward fails.
        let frames = window(2, 16, 24, 20, 1);
        let probe = uniform(&[2, 256], -1.0, 1.0, 9, DType::F32);
        let loss = || {
            let d = net
                .forward(&frames, Some(&mut ChaCha8Rng::seed_from_u64(1)))
                .unwrap();
            (&d * &probe).unwrap().sum_all().unwrap()
        };
        // At Deformable DETR's initialisation the offset and weight
        // projections have zero weights, so nothing flows back through them
        // to the query projections yet; one Adam step makes them non-zero.
        // With the identity initialisation the coarser levels' outputs
        // enter through zero blocks, one level further each step: three
        // steps reach level 3, a fourth what lies behind its zero offset
        // and weight projections.
        let trainable = trainable(&vars);
        let mut opt = AdamW::new(trainable, ParamsAdamW::default()).unwrap();
        for _ in 0..if identity { 4 } else { 1 } {
            opt.backward_step(&loss()).unwrap();
        }
        let grads = loss().backward().unwrap();
        let data = vars.data().lock().unwrap();
        let mut trainable = 0;
        for (name, v) in data.iter() {
            if is_buffer(name) {
                continue;
            }
            trainable += 1;
            let g = grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient ({pyramid}, {deformable})"));
            let max = g
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(max > 0.0, "{name}: zero gradient ({pyramid}, {deformable})");
        }
        assert!(trainable > 20, "{trainable} variables");
        if deformable {
            assert!(data.keys().any(|k| k.contains("attention.offsets.weight")));
        } else {
            assert!(!data.keys().any(|k| k.contains("attention")));
        }
    }
}

#[test]
fn k3_maps_give_a_unit_norm_256_d_descriptor_for_both_presets() {
    for (cfg, c, h, w) in [
        (StpdfaConfig::tiny(), 16, 108, 124),
        (StpdfaConfig::paper(), 64, 216, 248),
    ] {
        let (_vars, net) = build(cfg);
        let d = net.forward(&window(1, c, h, w, 3), None).unwrap();
        assert_eq!(d.dims(), &[1, 256]);
        let n: f64 = values(&d).iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-5, "norm {n}");
    }
}

#[test]
fn the_aggregator_runs_the_same_on_the_reference_op() {
    let (_vars, net) = build(StpdfaConfig::tiny());
    let frames = window(2, 16, 20, 18, 5);
    let fast = values(&net.forward(&frames, None).unwrap());
    let slow = values(
        &net.with_path(OpPath::Reference)
            .forward(&frames, None)
            .unwrap(),
    );
    assert!(max_diff(&fast, &slow) < 1e-5);
}

#[test]
fn upsampling_matches_pytorchs_bilinear_without_aligned_corners() {
    // F.interpolate([[0, 1], [2, 3]], size=(4, 4), mode="bilinear").
    let x = Tensor::new(&[0f32, 1.0, 2.0, 3.0], &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 2, 2))
        .unwrap();
    let up = values(&upsample_bilinear(&x, 4, 4).unwrap());
    let want = [
        0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75, 3.0,
    ];
    assert!(max_diff(&up, &want) < 1e-6, "{up:?}");
    // An odd size (tiny's 14 x 16 level 3 to 27 x 31) keeps constants.
    let ones = Tensor::ones((1, 2, 14, 16), DType::F32, &Device::Cpu).unwrap();
    let up = values(&upsample_bilinear(&ones, 27, 31).unwrap());
    assert!(up.iter().all(|v| (v - 1.0).abs() < 1e-6));
}

#[test]
fn a_few_hundred_adam_steps_overfit_a_handful_of_windows() {
    // Four places; each seen twice (the second a noisy copy). A triplet
    // loss pulls a place's two windows together and pushes the others away.
    let cfg = StpdfaConfig {
        dropout: 0.0,
        ..StpdfaConfig::tiny()
    };
    let (vars, net) = build(cfg);
    let (h, w) = (12, 12);
    let places: Vec<Vec<Tensor>> = (0..4).map(|p| window(1, 16, h, w, 100 * p)).collect();
    let noisy: Vec<Vec<Tensor>> = places
        .iter()
        .enumerate()
        .map(|(p, win)| {
            win.iter()
                .enumerate()
                .map(|(k, m)| {
                    let n = uniform(
                        m.dims(),
                        -0.3,
                        0.3,
                        7 + 10 * p as u64 + k as u64,
                        DType::F32,
                    );
                    (m + n).unwrap().relu().unwrap()
                })
                .collect()
        })
        .collect();
    // Each step: all eight windows in one batch.
    let batch: Vec<Tensor> = (0..3)
        .map(|k| {
            let items: Vec<&Tensor> = places.iter().chain(&noisy).map(|win| &win[k]).collect();
            Tensor::cat(&items, 0).unwrap()
        })
        .collect();
    let loss_of = |d: &Tensor| -> Tensor {
        let a = d.narrow(0, 0, 4).unwrap();
        let p = d.narrow(0, 4, 4).unwrap();
        let dist = |x: &Tensor, y: &Tensor| (x - y).unwrap().sqr().unwrap().sum(1).unwrap();
        let pos = dist(&a, &p);
        // The next place is each anchor's negative.
        let n = Tensor::cat(&[p.narrow(0, 1, 3).unwrap(), p.narrow(0, 0, 1).unwrap()], 0).unwrap();
        let neg = dist(&a, &n);
        ((pos - neg).unwrap() + 0.5)
            .unwrap()
            .relu()
            .unwrap()
            .mean_all()
            .unwrap()
    };
    let offsets_before = {
        let data = vars.data().lock().unwrap();
        data["dfa0.attention.offsets.weight"]
            .as_tensor()
            .copy()
            .unwrap()
    };
    let params = ParamsAdamW {
        lr: 2e-3,
        weight_decay: 0.0,
        ..Default::default()
    };
    let trainable = trainable(&vars);
    let mut opt = AdamW::new(trainable, params).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let first = loss_of(&net.forward(&batch, Some(&mut rng)).unwrap())
        .to_scalar::<f32>()
        .unwrap();
    let mut last = first;
    for _ in 0..150 {
        let loss = loss_of(&net.forward(&batch, Some(&mut rng)).unwrap());
        last = loss.to_scalar::<f32>().unwrap();
        opt.backward_step(&loss).unwrap();
    }
    eprintln!("triplet loss {first:.4} -> {last:.4}");
    assert!(first > 0.1, "{first}");
    assert!(last < first / 10.0, "loss {first} -> {last}");
    let data = vars.data().lock().unwrap();
    let after = data["dfa0.attention.offsets.weight"].as_tensor();
    let moved = values(&(after - &offsets_before).unwrap().abs().unwrap())
        .into_iter()
        .fold(0.0, f64::max);
    assert!(moved > 1e-4, "the offsets' weights moved by {moved}");
}

#[test]
fn the_phase_conv_equals_candles_and_has_a_backward_for_every_size() {
    use tdfa_stpdfa::Conv;
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F64, &Device::Cpu);
    let mut compared_with_candle = 0;
    // (k, stride, padding, n, c_in, c_out, h, w): the pyramid's three
    // kinds, odd sizes, differing parities (where candle's own backward
    // fails), no padding, stride 3, a 5 x 5 kernel.
    for (i, &(k, stride, padding, n, cin, cout, h, w)) in [
        (3, 2, 1, 2, 3, 4, 12, 10),
        (3, 1, 1, 2, 3, 4, 7, 5),
        (1, 2, 0, 2, 3, 4, 9, 8),
        (3, 2, 1, 1, 3, 4, 6, 5),
        (3, 2, 1, 3, 2, 5, 7, 9),
        (3, 1, 0, 2, 2, 3, 5, 6),
        (3, 3, 1, 1, 2, 2, 10, 11),
        (5, 2, 2, 1, 2, 3, 9, 8),
        (3, 1, 1, 1, 4, 4, 1, 1),
    ]
    .iter()
    .enumerate()
    {
        let what = format!("{k}x{k} s{stride} p{padding} on {n}x{cin}x{h}x{w} to {cout}");
        let conv = Conv::new(cin, cout, k, stride, padding, vb.pp(format!("c{i}"))).unwrap();
        let weight = vars.data().lock().unwrap()[&format!("c{i}.weight")].clone();
        let x = Var::from_tensor(&uniform(&[n, cin, h, w], -1.0, 1.0, 4, DType::F64)).unwrap();
        let ours = conv.forward(x.as_tensor()).unwrap();
        let theirs = conv.forward_candle(x.as_tensor()).unwrap();
        assert_eq!(ours.dims(), theirs.dims(), "{what}");
        assert!(max_diff(&values(&ours), &values(&theirs)) < 1e-12, "{what}");
        let probe = uniform(ours.dims(), -1.0, 1.0, 5, DType::F64);
        let loss = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap();
        let g_ours = loss(&ours).backward().unwrap();
        let dx = values(g_ours.get(x.as_tensor()).unwrap());
        let dw = values(g_ours.get(weight.as_tensor()).unwrap());
        // candle's own backward, where it works.
        if let Ok(g_theirs) = loss(&theirs).backward() {
            let a = values(g_theirs.get(x.as_tensor()).unwrap());
            let b = values(g_theirs.get(weight.as_tensor()).unwrap());
            assert!(max_diff(&dx, &a) < 1e-12, "input gradient, {what}");
            assert!(max_diff(&dw, &b) < 1e-12, "weight gradient, {what}");
            compared_with_candle += 1;
        }
        // Finite differences of both gradients at a few entries.
        let fd = |base: &Tensor, e: usize, f: &dyn Fn(&Tensor) -> Tensor| {
            let at = |d: f64| {
                let mut v = values(base);
                v[e] += d;
                let t = Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap();
                loss(&f(&t)).to_scalar::<f64>().unwrap()
            };
            (at(1e-6) - at(-1e-6)) / 2e-6
        };
        for e in (0..dx.len()).step_by(7) {
            let numeric = fd(x.as_tensor(), e, &|t| conv.forward(t).unwrap());
            assert!(
                (numeric - dx[e]).abs() < 1e-7,
                "dx[{e}] {what}: {numeric} vs {}",
                dx[e]
            );
        }
        for e in (0..dw.len()).step_by(5) {
            let numeric = fd(weight.as_tensor(), e, &|t| {
                x.as_tensor().conv2d(t, padding, stride, 1, 1).unwrap()
            });
            assert!(
                (numeric - dw[e]).abs() < 1e-7,
                "dw[{e}] {what}: {numeric} vs {}",
                dw[e]
            );
        }
    }
    assert!(compared_with_candle >= 5, "{compared_with_candle} compared");
}

#[test]
fn the_phase_conv_in_f32_matches_candles_at_a_pyramid_shape() {
    use tdfa_stpdfa::Conv;
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let x = uniform(&[3, 16, 27, 31], -1.0, 1.0, 6, DType::F32);
    for (i, (k, stride, padding, cin, cout)) in
        [(3, 2, 1, 16, 32), (3, 1, 1, 16, 16), (1, 2, 0, 16, 32)]
            .into_iter()
            .enumerate()
    {
        let conv = Conv::new(cin, cout, k, stride, padding, vb.pp(format!("f{i}"))).unwrap();
        let ours = values(&conv.forward(&x).unwrap());
        let theirs = values(&conv.forward_candle(&x).unwrap());
        let scale = theirs.iter().fold(0.0, |m: f64, v| m.max(v.abs()));
        assert!(max_diff(&ours, &theirs) < 1e-5 * scale, "{k} {stride}");
    }
}

#[test]
fn the_fused_gem_equals_the_composed_ops_in_values_and_gradients() {
    use tdfa_stpdfa::gem;
    for dtype in [DType::F32, DType::F64] {
        // Some tokens below eps: clamped, with no gradient.
        let x = Var::from_tensor(&uniform(&[2, 1100, 5], -0.2, 2.0, 3, dtype)).unwrap();
        let p = Var::from_tensor(
            &Tensor::new(&[2.7f64], &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let probe = uniform(&[2, 5], -1.0, 1.0, 4, dtype);
        let mut results = Vec::new();
        for composed in [false, true] {
            let out = gem(x.as_tensor(), p.as_tensor(), 1e-6, composed).unwrap();
            let grads = (&out * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            results.push([
                values(&out),
                values(grads.get(x.as_tensor()).unwrap()),
                values(grads.get(p.as_tensor()).unwrap()),
            ]);
        }
        let tol = if dtype == DType::F32 { 2e-5 } else { 1e-10 };
        for k in 0..3 {
            let d = max_diff(&results[0][k], &results[1][k]);
            assert!(d < tol, "{dtype:?} part {k}: {d:e}");
        }
        assert!(results[0][2][0].abs() > 1e-6, "p has a gradient");
    }
}

#[test]
fn the_folded_batchnorm_equals_the_unfolded_in_evaluation() {
    use candle_nn::ModuleT;
    use tdfa_stpdfa::BasicBlock;
    let cfg = StpdfaConfig::tiny();
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F64, &Device::Cpu);
    let block = BasicBlock::new(4, 8, &cfg, vb.pp("b")).unwrap();
    let x = uniform(&[2, 4, 9, 7], -1.0, 1.0, 2, DType::F64);
    // Move the running statistics away from 0 and 1 by training steps.
    for _ in 0..5 {
        block.forward(&x, true).unwrap();
    }
    let folded = values(&block.forward(&x, false).unwrap());
    // The same block evaluated by hand: conv, BatchNorm in eval mode.
    let bn = |name: &str, y: &Tensor| {
        let v = |k: &str| {
            vars.data().lock().unwrap()[&format!("b.{name}.{k}")]
                .as_tensor()
                .clone()
        };
        let b = candle_nn::BatchNorm::new(
            8,
            v("running_mean"),
            v("running_var"),
            v("weight"),
            v("bias"),
            cfg.bn_eps,
        )
        .unwrap();
        b.forward_t(y, false).unwrap()
    };
    let w = |name: &str| {
        vars.data().lock().unwrap()[&format!("b.{name}.weight")]
            .as_tensor()
            .clone()
    };
    let y = bn("bn1", &x.conv2d(&w("conv1"), 1, 2, 1, 1).unwrap())
        .relu()
        .unwrap();
    let y = bn("bn2", &y.conv2d(&w("conv2"), 1, 1, 1, 1).unwrap());
    let s = bn(
        "bn_shortcut",
        &x.conv2d(&w("shortcut"), 0, 2, 1, 1).unwrap(),
    );
    let plain = values(&(y + s).unwrap().relu().unwrap());
    assert!(max_diff(&folded, &plain) < 1e-12);
}

#[test]
fn training_forwards_are_reproducible_from_the_seed() {
    let (vars, net) = build(StpdfaConfig::tiny());
    let frames = window(1, 16, 20, 18, 4);
    // A twin with the same weights and statistics.
    let (vars2, twin) = build(StpdfaConfig::tiny());
    {
        let src = vars.data().lock().unwrap();
        let dst = vars2.data().lock().unwrap();
        for (k, v) in dst.iter() {
            v.set(src[k].as_tensor()).unwrap();
        }
    }
    let a = values(
        &net.forward(&frames, Some(&mut ChaCha8Rng::seed_from_u64(5)))
            .unwrap(),
    );
    let b = values(
        &twin
            .forward(&frames, Some(&mut ChaCha8Rng::seed_from_u64(5)))
            .unwrap(),
    );
    assert_eq!(a, b, "same weights, same seed: same bits");
    let c = values(
        &twin
            .forward(&frames, Some(&mut ChaCha8Rng::seed_from_u64(6)))
            .unwrap(),
    );
    assert_ne!(b, c, "another seed, other dropout masks");
}

#[test]
fn dropout_keeps_the_mean_and_follows_its_seed() {
    let x = Tensor::ones((1000, 100), DType::F32, &Device::Cpu).unwrap();
    let y = tdfa_stpdfa::dropout(&x, 0.5, Some(&mut ChaCha8Rng::seed_from_u64(3))).unwrap();
    let v = values(&y);
    assert!(v.iter().all(|&e| e == 0.0 || e == 2.0));
    let kept = v.iter().filter(|&&e| e == 2.0).count();
    assert!((kept as f64 / 1e5 - 0.5).abs() < 0.01, "{kept}");
    let z = tdfa_stpdfa::dropout(&x, 0.5, Some(&mut ChaCha8Rng::seed_from_u64(3))).unwrap();
    assert_eq!(values(&z), v, "same seed, same mask");
    assert_eq!(
        values(&tdfa_stpdfa::dropout(&x, 0.5, None).unwrap()),
        values(&x)
    );
}

#[test]
fn the_fused_layer_norm_equals_the_composed_ops_in_values_and_gradients() {
    use candle::Module;
    use tdfa_stpdfa::LayerNorm;
    for dtype in [DType::F32, DType::F64] {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, dtype, &Device::Cpu);
        let fused = LayerNorm::new(12, 1e-5, vb.pp("ln")).unwrap();
        // Weights and biases away from 1 and 0, rows of very different scale
        // (one nearly constant, as an empty BEV cell's token is).
        for (name, v) in vars.data().lock().unwrap().iter() {
            let seed = if name.ends_with("weight") { 1 } else { 2 };
            v.set(&uniform(&[12], 0.5, 1.5, seed, dtype)).unwrap();
        }
        let composed = fused.clone().composed();
        let mut x = values(&uniform(&[3, 700, 12], -2.0, 2.0, 3, dtype));
        for v in &mut x[..12] {
            *v = 0.25 + *v * 1e-4;
        }
        let x = Var::from_tensor(
            &Tensor::from_vec(x, (3, 700, 12), &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap(),
        )
        .unwrap();
        let probe = uniform(&[3, 700, 12], -1.0, 1.0, 4, dtype);
        let mut results = Vec::new();
        for ln in [&fused, &composed] {
            let out = ln.forward(x.as_tensor()).unwrap();
            let grads = (&out * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut parts = vec![values(&out), values(grads.get(x.as_tensor()).unwrap())];
            for (_, v) in vars.data().lock().unwrap().iter() {
                parts.push(values(grads.get(v.as_tensor()).unwrap()));
            }
            results.push(parts);
        }
        // f32: the composed ops round at every step (the near-constant row
        // amplifies it: 3e-5 measured); the fused op sums in f64.
        let tol = if dtype == DType::F32 { 1e-4 } else { 1e-9 };
        let diffs: Vec<f64> = (0..results[0].len())
            .map(|k| max_diff(&results[0][k], &results[1][k]))
            .collect();
        assert!(diffs.iter().all(|&d| d < tol), "{dtype:?}: {diffs:?}");
    }
}

/// `frames` (`[1, C, h, w]` each) in the top-left corner of an empty
/// `[1, C, h + dh, w + dw]` map.
fn padded(frames: &[Tensor], dh: usize, dw: usize) -> Vec<Tensor> {
    frames
        .iter()
        .map(|f| {
            f.pad_with_zeros(2, 0, dh)
                .unwrap()
                .pad_with_zeros(3, 0, dw)
                .unwrap()
        })
        .collect()
}

#[test]
fn gem_over_the_occupied_cells_ignores_the_empty_ones() {
    // Without the pyramid and the deformable sampling every op but GeM
    // works cell by cell, so empty cells added around a window change the
    // paper's GeM (over every cell) and leave the occupied-only one as it
    // was.
    let frames = window(1, 16, 10, 12, 21);
    let big = padded(&frames, 6, 4);
    for occupied in [false, true] {
        let cfg = StpdfaConfig {
            pyramid: false,
            deformable: false,
            gem_occupied_only: occupied,
            ..StpdfaConfig::tiny()
        };
        let (_vars, net) = build(cfg);
        let small = values(&net.forward(&frames, None).unwrap());
        let large = values(&net.forward(&big, None).unwrap());
        let diff = max_diff(&small, &large);
        if occupied {
            assert!(diff < 1e-5, "occupied-only GeM moved by {diff}");
        } else {
            assert!(diff > 1e-3, "every-cell GeM moved by only {diff}");
        }
    }
}

#[test]
fn gem_over_the_occupied_cells_is_per_window() {
    let cfg = StpdfaConfig {
        gem_occupied_only: true,
        ..StpdfaConfig::tiny()
    };
    let (_vars, net) = build(cfg);
    // Window 0 occupies the top half of its maps, window 1 is empty.
    let mut frames = window(2, 16, 24, 20, 31);
    let top = Tensor::cat(
        &[
            Tensor::ones((1, 1, 12, 20), DType::F32, &Device::Cpu).unwrap(),
            Tensor::zeros((1, 1, 12, 20), DType::F32, &Device::Cpu).unwrap(),
        ],
        2,
    )
    .unwrap();
    let mask = Tensor::cat(
        &[
            top,
            Tensor::zeros((1, 1, 24, 20), DType::F32, &Device::Cpu).unwrap(),
        ],
        0,
    )
    .unwrap();
    for f in &mut frames {
        *f = f.broadcast_mul(&mask).unwrap();
    }
    // The empty window falls back to every cell: still a unit vector.
    assert_unit_and_per_window(&net, &frames);
}

/// Each window of the batch `frames` gets the descriptor it gets alone,
/// a unit vector.
fn assert_unit_and_per_window(net: &Stpdfa, frames: &[Tensor]) {
    let b = frames[0].dim(0).unwrap();
    let both = values(&net.forward(frames, None).unwrap());
    for w in 0..b {
        let one: Vec<Tensor> = frames.iter().map(|f| f.narrow(0, w, 1).unwrap()).collect();
        let alone = values(&net.forward(&one, None).unwrap());
        assert!(max_diff(&both[w * 256..(w + 1) * 256], &alone) < 1e-5);
        let n: f64 = alone.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((n - 1.0).abs() < 1e-5, "window {w}: norm {n}");
    }
}

/// `frames` mirrored left to right (along y: the grid's columns).
fn mirrored(frames: &[Tensor]) -> Vec<Tensor> {
    frames
        .iter()
        .map(|f| {
            let w = f.dim(3).unwrap() as u32;
            let rev = Tensor::from_vec((0..w).rev().collect(), w as usize, &Device::Cpu).unwrap();
            f.index_select(&rev, 3).unwrap()
        })
        .collect()
}

#[test]
fn gem_per_region_tells_a_window_from_its_mirror_image() {
    // Without the pyramid and the deformable sampling every op but GeM
    // works cell by cell. So one GeM over the grid gives a window and its
    // mirror image (a street seen driving the other way) one descriptor,
    // and GeM per left and right half gives the mirror image the
    // window's two halves swapped.
    let frames = window(1, 16, 10, 12, 51);
    let mirror = mirrored(&frames);
    for (regions, occupied) in [([1, 1], true), ([1, 2], true), ([1, 2], false)] {
        let cfg = StpdfaConfig {
            pyramid: false,
            deformable: false,
            gem_occupied_only: occupied,
            gem_regions: regions,
            ..StpdfaConfig::tiny()
        };
        let (_vars, net) = build(cfg);
        let d = values(&net.forward(&frames, None).unwrap());
        let m = values(&net.forward(&mirror, None).unwrap());
        assert_eq!(d.len(), 256);
        if regions == [1, 1] {
            assert!(
                max_diff(&d, &m) < 1e-5,
                "one GeM moved by {}",
                max_diff(&d, &m)
            );
            continue;
        }
        let swapped: Vec<f64> = m[128..].iter().chain(&m[..128]).copied().collect();
        assert!(
            max_diff(&d, &swapped) < 1e-5,
            "{regions:?}: {}",
            max_diff(&d, &swapped)
        );
        assert!(max_diff(&d, &m) > 1e-3, "{regions:?}: the halves are alike");
    }
}

/// Trainable parameters (the BatchNorm statistics left out).
fn parameters(vars: &VarMap) -> usize {
    trainable(vars).iter().map(|v| v.elem_count()).sum()
}

#[test]
fn level_growth_one_keeps_every_level_at_c_channels() {
    let grown = StpdfaConfig::tiny();
    let flat = StpdfaConfig {
        level_growth: 1,
        ..StpdfaConfig::tiny()
    };
    let widths = |cfg: &StpdfaConfig| (0..4).map(|l| cfg.level_channels(l)).collect::<Vec<_>>();
    assert_eq!(widths(&grown), [16, 32, 64, 128]);
    assert_eq!(widths(&flat), [16; 4]);
    let (grown_vars, _) = build(grown);
    let (flat_vars, net) = build(flat);
    let frames = window(2, 16, 24, 20, 4);
    let levels = net
        .levels(&Tensor::cat(&frames, 0).unwrap(), false)
        .unwrap();
    let dims: Vec<_> = levels.iter().map(|l| l.dims().to_vec()).collect();
    assert_eq!(
        dims,
        [
            [6, 16, 24, 20],
            [6, 16, 12, 10],
            [6, 16, 6, 5],
            [6, 16, 3, 3]
        ]
    );
    assert_unit_and_per_window(&net, &frames);
    // Each stage of the flat pyramid: two 3x3 convolutions and a 1x1
    // shortcut of 16 -> 16 channels (no biases) and three BatchNorms'
    // scale and shift. The grown pyramid's stages are 16 -> 32 -> 64 ->
    // 128 wide; the DFA layers and FFNs shrink with them.
    let stage = 16 * 16 * (9 + 9 + 1) + 3 * 2 * 16;
    let pyramid = |vars: &VarMap| {
        let data = vars.data().lock().unwrap();
        data.iter()
            .filter(|(name, _)| name.starts_with("pyramid.") && !is_buffer(name))
            .map(|(_, v)| v.elem_count())
            .sum::<usize>()
    };
    assert_eq!(pyramid(&flat_vars), 3 * stage);
    let grown_stages: usize = [(16, 32), (32, 64), (64, 128)]
        .iter()
        .map(|&(i, o)| i * o * 9 + o * o * 9 + i * o + 3 * 2 * o)
        .sum();
    assert_eq!(pyramid(&grown_vars), grown_stages);
    assert!(parameters(&flat_vars) * 4 < parameters(&grown_vars));
}

#[test]
fn level_growth_is_bounded() {
    for (growth, channels) in [(0, 16), (5, 16), (4, 1 << 13)] {
        let cfg = StpdfaConfig {
            level_growth: growth,
            channels,
            heads: 4,
            ..StpdfaConfig::tiny()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("level_growth"), "{growth}, {channels}: {err}");
    }
    for growth in 1..=4 {
        let cfg = StpdfaConfig {
            level_growth: growth,
            ..StpdfaConfig::paper()
        };
        assert!(cfg.validate().is_ok(), "{growth}");
    }
}

#[test]
fn the_identity_reach_sets_the_fresh_ring_and_is_bounded() {
    let cfg = |reach: f64| StpdfaConfig {
        identity_reach: reach,
        ..StpdfaConfig::tiny()
    };
    let ring = |reach: f64| {
        let (vars, _) = build(cfg(reach));
        let data = vars.data().lock().unwrap();
        values(data["dfa0.attention.offsets.bias"].as_tensor())
    };
    // Head 0 looks along +row: its points at 1/4 .. 4/4 of the reach.
    let (half, tenth) = (ring(0.5), ring(0.1));
    let head0 = |r: &[f64]| (0..4).map(|p| r[2 * p]).collect::<Vec<_>>();
    for (got, want) in head0(&half).iter().zip([0.125, 0.25, 0.375, 0.5]) {
        assert!((got - want).abs() < 1e-6, "{:?}", head0(&half));
    }
    for (got, want) in head0(&tenth).iter().zip([0.025, 0.05, 0.075, 0.1]) {
        assert!((got - want).abs() < 1e-6, "{:?}", head0(&tenth));
    }
    assert!(ring(0.0).iter().all(|v| *v == 0.0));
    // The paper's initialisation ignores it.
    let paper = |reach: f64| {
        let (vars, _) = build(StpdfaConfig {
            identity_init: false,
            ..cfg(reach)
        });
        let data = vars.data().lock().unwrap();
        values(data["dfa0.attention.offsets.bias"].as_tensor())
    };
    assert_eq!(paper(0.1), paper(0.5));
    for bad in [-0.1, 4.5, f64::NAN, f64::INFINITY] {
        let err = cfg(bad).validate().unwrap_err().to_string();
        assert!(err.contains("identity_reach"), "{bad}: {err}");
    }
    assert!(cfg(4.0).validate().is_ok());
}

#[test]
fn gem_regions_must_divide_the_descriptor() {
    for regions in [[0, 1], [3, 1], [1, 0]] {
        let cfg = StpdfaConfig {
            gem_regions: regions,
            ..StpdfaConfig::tiny()
        };
        let err = cfg.validate().unwrap_err().to_string();
        assert!(err.contains("gem_regions"), "{regions:?}: {err}");
    }
    let cfg = StpdfaConfig {
        gem_regions: [2, 4],
        ..StpdfaConfig::tiny()
    };
    assert!(cfg.validate().is_ok());
}

#[test]
fn gem_regions_pool_an_empty_region_over_all_its_cells() {
    // A window whose right half is empty: the right region falls back to
    // all its cells, the descriptor stays a unit vector, and batching
    // does not change any window's.
    let cfg = StpdfaConfig {
        gem_regions: [2, 2],
        ..StpdfaConfig::tiny()
    };
    let (_vars, net) = build(cfg);
    let left = Tensor::cat(
        &[
            Tensor::zeros((1, 1, 24, 10), DType::F32, &Device::Cpu).unwrap(),
            Tensor::ones((1, 1, 24, 10), DType::F32, &Device::Cpu).unwrap(),
        ],
        3,
    )
    .unwrap();
    let mut frames = window(2, 16, 24, 20, 61);
    for f in &mut frames {
        *f = f.broadcast_mul(&left).unwrap();
    }
    assert_unit_and_per_window(&net, &frames);
}

/// Sets the variable `name` of `vars` to `f(its value)`.
fn set_var(vars: &VarMap, name: &str, f: impl Fn(&Tensor) -> Tensor) {
    let data = vars.data().lock().unwrap();
    let var = data.get(name).unwrap_or_else(|| panic!("no {name}"));
    var.set(&f(var.as_tensor())).unwrap();
}

#[test]
fn the_identity_initialisation_starts_as_the_aligned_sum() {
    // A fresh full model with `identity_init`, its sampling points moved
    // onto the query's own cell, is the variant without the pyramid and
    // the attention (the aligned maps summed) on the same variables: the
    // coarser levels start disconnected and the attention as the sum.
    let frames = window(2, 16, 24, 20, 41);
    let cfg = StpdfaConfig {
        identity_init: true,
        ..StpdfaConfig::tiny()
    };
    let (vars, full) = build(cfg.clone());
    let fresh = values(&full.forward(&frames, None).unwrap());
    // A fresh model of reach 0 starts at the cell itself: the sum on its
    // own variables.
    let zero_cfg = StpdfaConfig {
        identity_reach: 0.0,
        ..cfg.clone()
    };
    let (zero_vars, at_zero) = build(zero_cfg.clone());
    let at_zero = values(&at_zero.forward(&frames, None).unwrap());
    let zero_sum = Stpdfa::new(
        StpdfaConfig {
            pyramid: false,
            deformable: false,
            ..zero_cfg
        },
        VarBuilder::from_varmap(&zero_vars, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let zero_sum = values(&zero_sum.forward(&frames, None).unwrap());
    set_var(&vars, "dfa0.attention.offsets.bias", |t| {
        t.zeros_like().unwrap()
    });
    let at_the_cell = values(&full.forward(&frames, None).unwrap());
    let summed = Stpdfa::new(
        StpdfaConfig {
            pyramid: false,
            deformable: false,
            ..cfg.clone()
        },
        VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu),
    )
    .unwrap();
    let sum = values(&summed.forward(&frames, None).unwrap());
    let d = max_diff(&at_the_cell, &sum);
    assert!(d < 1e-5, "identity start against the sum: {d}");
    let d = max_diff(&at_zero, &zero_sum);
    assert!(d < 1e-5, "reach 0 against the sum: {d}");
    // Within half a cell of it, the fresh model is near the sum too...
    let near = max_diff(&fresh, &sum);
    assert!(near > 0.0 && near < 0.1, "fresh against the sum: {near}");
    // ...and whatever the pyramid's weights, the same.
    let pyramid: Vec<String> = vars
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|k| k.starts_with("pyramid.") && !is_buffer(k))
        .cloned()
        .collect();
    assert!(pyramid.len() > 10, "{pyramid:?}");
    for name in &pyramid {
        set_var(&vars, name, |t| (t + 0.5).unwrap());
    }
    let moved = values(&full.forward(&frames, None).unwrap());
    assert_eq!(moved, at_the_cell);
    // The paper's initialisation has neither property.
    let (paper_vars, paper) = build(StpdfaConfig {
        identity_init: false,
        ..cfg
    });
    let before = values(&paper.forward(&frames, None).unwrap());
    for name in &pyramid {
        set_var(&paper_vars, name, |t| (t + 0.5).unwrap());
    }
    let after = values(&paper.forward(&frames, None).unwrap());
    assert!(max_diff(&before, &after) > 1e-3);
}

#[test]
fn sampling_drift_is_zero_at_the_start_and_measures_a_move() {
    let cfg = StpdfaConfig::tiny();
    let (heads, points) = (cfg.heads, cfg.points);
    let (vars, _) = build(cfg.clone());
    let (w, b) = {
        let data = vars.data().lock().unwrap();
        (
            data["dfa1.attention.offsets.weight"].as_tensor().clone(),
            data["dfa1.attention.offsets.bias"].as_tensor().clone(),
        )
    };
    let ring = tdfa_stpdfa::initial_offsets(&cfg);
    assert_eq!(
        values(&b),
        ring.iter().map(|v| f64::from(*v)).collect::<Vec<_>>()
    );
    let fresh = tdfa_stpdfa::sampling_drift(&w, &b, &cfg).unwrap();
    assert_eq!(fresh.len(), heads * points);
    for (k, p) in fresh.iter().enumerate() {
        assert_eq!((p.head, p.point), (k / points, k % points));
        assert_eq!(p.bias, p.initial);
        assert_eq!((p.drift, p.query_gain), (0.0, 0.0));
    }
    // Point 2 of head 1: its bias moved by (0.3, -0.4), its two weight
    // rows given a 3 and a 4.
    let k = points + 2;
    let channels = w.dims()[1];
    let mut bv: Vec<f32> = b.to_vec1().unwrap();
    bv[2 * k] += 0.3;
    bv[2 * k + 1] -= 0.4;
    let mut wv = vec![0f32; w.elem_count()];
    wv[2 * k * channels] = 3.0;
    wv[(2 * k + 1) * channels + 5] = 4.0;
    let moved = tdfa_stpdfa::sampling_drift(
        &Tensor::from_vec(wv, w.dims(), &Device::Cpu).unwrap(),
        &Tensor::new(bv, &Device::Cpu).unwrap(),
        &cfg,
    )
    .unwrap();
    for (j, p) in moved.iter().enumerate() {
        if j == k {
            assert!((p.drift - 0.5).abs() < 1e-6, "{p:?}");
            assert!((p.query_gain - 5.0).abs() < 1e-6, "{p:?}");
            assert_eq!(p.initial, fresh[k].initial);
        } else {
            assert_eq!((p.drift, p.query_gain), (0.0, 0.0), "{j}");
        }
    }
    // Another layout than the config's is an error, not a misreading.
    let err = tdfa_stpdfa::sampling_drift(&w.narrow(0, 0, 30).unwrap(), &b, &cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains("4 heads of 4 points"), "{err}");
    let err = tdfa_stpdfa::sampling_drift(&b, &b, &cfg)
        .unwrap_err()
        .to_string();
    assert!(err.contains("not [rows, channels]"), "{err}");
    // The paper's initialisation: Deformable DETR's ring, 1 to `points`
    // cells out.
    let paper = StpdfaConfig {
        identity_init: false,
        ..cfg.clone()
    };
    assert_eq!(paper.initial_reach(), points as f64);
    assert_eq!(
        tdfa_stpdfa::initial_offsets(&paper)[2 * (points - 1)],
        points as f32
    );
    assert_eq!(cfg.initial_reach(), 0.5);
}

#[test]
fn the_aggregators_gradients_match_finite_differences_in_f64() {
    // The whole training forward (the pyramid's BatchNorms on batch
    // statistics, dropout from a fixed seed, the upsampling, the DFA
    // layers, GeM over the occupied cells, the head) against central
    // differences: for each variable, the derivative along a random
    // direction. Every variable is first moved off its initialisation,
    // so that no zero block hides a path.
    for (pyramid, deformable) in [(true, true), (true, false), (false, true)] {
        let cfg = StpdfaConfig {
            pyramid,
            deformable,
            ..StpdfaConfig::tiny()
        };
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F64, &Device::Cpu);
        let net = Stpdfa::new(cfg, vb).unwrap();
        let names: Vec<String> = {
            let data = vars.data().lock().unwrap();
            let mut names: Vec<String> = data.keys().filter(|k| !is_buffer(k)).cloned().collect();
            names.sort();
            names
        };
        // Every variable set from a fixed seed (candle's initialisation
        // is not seeded), away from the identity start so that no zero
        // block hides a path: matrices uniform in +-1/sqrt(fan-in), gains
        // near one, the rest small.
        for (i, name) in names.iter().enumerate() {
            set_var(&vars, name, |t| {
                let dims = t.dims();
                let s = 1000 + i as u64;
                if dims.len() > 1 {
                    let a = 1.0 / (dims[1..].iter().product::<usize>() as f64).sqrt();
                    uniform(dims, -a, a, s, DType::F64)
                } else if name.ends_with("gem_p") {
                    (uniform(dims, -0.5, 0.5, s, DType::F64) + 3.0).unwrap()
                } else if name.ends_with(".weight") {
                    (uniform(dims, -0.2, 0.2, s, DType::F64) + 1.0).unwrap()
                } else {
                    uniform(dims, -0.3, 0.3, s, DType::F64)
                }
            });
        }
        let frames: Vec<Tensor> = window(2, 16, 16, 12, 3)
            .iter()
            .map(|f| f.to_dtype(DType::F64).unwrap())
            .collect();
        let probe = uniform(&[2, 256], -1.0, 1.0, 9, DType::F64);
        let loss = || -> Tensor {
            let d = net
                .forward(&frames, Some(&mut ChaCha8Rng::seed_from_u64(1)))
                .unwrap();
            (&d * &probe).unwrap().sum_all().unwrap()
        };
        let grads = loss().backward().unwrap();
        // The values are the seed's, so the check is deterministic. A ReLU
        // or GeM's clamp can sit within a step of the point (at a step of
        // 1e-6 four seeds of ten failed; the one examined agreed at 1e-5
        // and 1e-7): then the central difference straddles the kink, and
        // the backward equals the one-sided difference on the smooth side.
        let eps = 1e-7;
        for (i, name) in names.iter().enumerate() {
            let var = vars.data().lock().unwrap()[name].clone();
            let base = var.as_tensor().copy().unwrap();
            let dir = uniform(base.dims(), -1.0, 1.0, 900 + i as u64, DType::F64);
            let at = |s: f64| {
                var.set(&(&base + (&dir * s).unwrap()).unwrap()).unwrap();
                loss().to_scalar::<f64>().unwrap()
            };
            let (minus, zero, plus) = (at(-eps), at(0.0), at(eps));
            var.set(&base).unwrap();
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let analytic = (g * &dir)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            let central = (plus - minus) / (2.0 * eps);
            let sides = [(plus - zero) / eps, (zero - minus) / eps];
            let close = |x: f64, tol: f64| (x - analytic).abs() < tol * (1.0 + analytic.abs());
            assert!(
                close(central, 1e-5) || sides.iter().any(|&d| close(d, 1e-5)),
                "{name} ({pyramid}, {deformable}): finite differences {central:e} (one-sided {:e}, {:e}), backward {analytic:e}",
                sides[0],
                sides[1]
            );
            assert!(analytic.abs() > 1e-6, "{name}: {analytic:e}");
        }
    }
}
