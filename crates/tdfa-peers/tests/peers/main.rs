//! Integration tests of tdfa-peers: each peer's input, gradients and an
//! overfitting run; the sparse convolution against a dense one; the
//! RCS-histogram re-ranking.

#![allow(clippy::unwrap_used)]

mod autoplace;
mod minkloc;
mod pool;
mod rcs;
mod seqot;
mod sparse;

use candle::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
use tdfa_radar::{RadarPoint, RadarScan};

/// A xorshift stream of values in [0, 1).
pub struct Stream(u64);

impl Stream {
    /// The stream from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// The next value.
    pub fn draw(&mut self) -> f32 {
        let s = &mut self.0;
        *s ^= *s << 13;
        *s ^= *s >> 7;
        *s ^= *s << 17;
        ((*s >> 11) as f64 / (1u64 << 53) as f64) as f32
    }
}

/// A static scene of `n` scatterers `(x, y, rcs)` ahead of the radar.
pub fn scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut s = Stream::new(seed);
    (0..n)
        .map(|_| {
            [
                2.0 + 58.0 * s.draw(),
                -30.0 + 60.0 * s.draw(),
                -10.0 + 40.0 * s.draw(),
            ]
        })
        .collect()
}

/// The scan of `scene` from `ahead_m` further forward, each point kept
/// with probability `keep` and moved by up to `jitter_m`.
pub fn scan_of(scene: &[[f32; 3]], ahead_m: f32, keep: f32, jitter_m: f32, seed: u64) -> RadarScan {
    let mut s = Stream::new(seed);
    let points: Vec<RadarPoint> = scene
        .iter()
        .filter_map(|&[x, y, rcs]| {
            let (dx, dy, k) = (s.draw() - 0.5, s.draw() - 0.5, s.draw());
            (k < keep).then_some(RadarPoint {
                x: x - ahead_m + 2.0 * jitter_m * dx,
                y: y + 2.0 * jitter_m * dy,
                z: 0.5,
                v_r: 0.0,
                rcs,
            })
        })
        .collect();
    RadarScan::from_points(&points, f64::from(ahead_m))
}

/// The largest absolute value of `t`.
pub fn max_abs(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Two windows of 3 scans of two scenes, for the gradient tests.
pub fn two_windows() -> Vec<Vec<RadarScan>> {
    (0..2)
        .map(|w| {
            let s = scene(200, 10 + w);
            (0..3)
                .map(|k| scan_of(&s, k as f32, 0.9, 0.1, 100 * w + k))
                .collect()
        })
        .collect()
}

/// Asserts that the descriptors `d` `[B, d]` are unit rows and that a
/// loss of them gives every one of the `expected` variables of `vars` a
/// non-zero gradient.
pub fn assert_every_gradient(vars: &VarMap, d: &Tensor, expected: usize) {
    let norms: Vec<f32> = d.sqr().unwrap().sum(1).unwrap().to_vec1().unwrap();
    assert!(norms.iter().all(|n| (n - 1.0).abs() < 1e-4), "{norms:?}");
    let probe = Tensor::rand(-1f32, 1.0, d.dims(), &Device::Cpu).unwrap();
    let grads = (d * &probe).unwrap().sum_all().unwrap().backward().unwrap();
    let data = vars.data().lock().unwrap();
    assert_eq!(
        data.len(),
        expected,
        "{:?}",
        data.keys().collect::<Vec<_>>()
    );
    for (name, v) in data.iter() {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        assert!(max_abs(g) > 0.0, "{name}: zero gradient");
    }
}

/// Seeded values in [-1, 1) of `dims`.
pub fn uniform(dims: &[usize], seed: u64) -> Tensor {
    let mut s = Stream::new(seed);
    let v: Vec<f32> = (0..dims.iter().product())
        .map(|_| 2.0 * s.draw() - 1.0)
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// Asserts that the gradient of `sum(describe() * probe)` (a seeded
/// random probe) is the central difference of that loss along the
/// gradient itself, in each variable of `vars`, to 10 %: what "every
/// variable gets a gradient" cannot see, a gradient of the wrong size
/// (candle's max-pool's was a half per pool) or direction. The encoder's
/// biases are first moved to 0.1, off the ReLUs' kink that a zero bias
/// puts every empty pixel on.
pub fn assert_gradients_match_differences(vars: &VarMap, describe: &dyn Fn() -> Tensor) {
    let data = vars.data().lock().unwrap();
    for (name, v) in data.iter() {
        if name.starts_with("encoder") && name.ends_with("bias") {
            v.set(&(v.as_tensor() + 0.1).unwrap()).unwrap();
        }
    }
    let d = describe();
    let probe = uniform(d.dims(), 1);
    let loss = || -> f64 {
        let v: Vec<f32> = (describe() * &probe)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        v.iter().map(|&x| f64::from(x)).sum()
    };
    let grads = (d * &probe).unwrap().sum_all().unwrap().backward().unwrap();
    let mut bad = Vec::new();
    for (name, v) in data.iter() {
        let g = grads.get(v.as_tensor()).unwrap();
        let at = v.as_tensor().copy().unwrap();
        // The gradient scaled to entries of about 1: the analytic
        // derivative along it is its norm times sqrt(n).
        let n = at.elem_count() as f64;
        let norm = f64::from(
            g.sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
        )
        .sqrt();
        assert!(norm > 0.0, "{name}: zero gradient");
        let dir = (g * (n.sqrt() / norm)).unwrap();
        let analytic = norm * n.sqrt();
        let mean: f32 = at.abs().unwrap().mean_all().unwrap().to_scalar().unwrap();
        let eps = 1e-3 * f64::from(mean.max(1e-2));
        let moved = |by: f64| {
            v.set(&(&at + (&dir * by).unwrap()).unwrap()).unwrap();
            loss()
        };
        let numeric = (moved(eps) - moved(-eps)) / (2.0 * eps);
        v.set(&at).unwrap();
        if (analytic - numeric).abs() > 0.1 * analytic {
            bad.push(format!("{name}: {analytic} against {numeric}"));
        }
    }
    assert!(bad.is_empty(), "{bad:#?}");
}

/// Four places, each driven twice (the second drive drops a fifth of the
/// points and moves the rest by up to 0.3 m); `steps` Adam steps of an
/// InfoNCE loss over the batch must cut the loss to a twentieth and tell
/// every place's second drive by its first.
pub fn assert_overfits<F>(vars: &VarMap, describe: F, steps: usize, lr: f64)
where
    F: Fn(&[&[RadarScan]]) -> Tensor,
{
    let drive = |place: u64, second: bool| -> Vec<RadarScan> {
        let s = scene(150, place);
        let (keep, jitter) = if second { (0.8, 0.3) } else { (1.0, 0.0) };
        (0..3)
            .map(|k| {
                let seed = 1000 * place + 10 * u64::from(second) + k;
                scan_of(&s, k as f32, keep, jitter, seed)
            })
            .collect()
    };
    let first: Vec<Vec<RadarScan>> = (0..4).map(|p| drive(p, false)).collect();
    let second: Vec<Vec<RadarScan>> = (0..4).map(|p| drive(p, true)).collect();
    let a: Vec<&[RadarScan]> = first.iter().map(Vec::as_slice).collect();
    let b: Vec<&[RadarScan]> = second.iter().map(Vec::as_slice).collect();
    let loss = || {
        let logits = (describe(&a).matmul(&describe(&b).t().unwrap()).unwrap() / 0.1).unwrap();
        let targets = Tensor::new(&[0u32, 1, 2, 3], &Device::Cpu).unwrap();
        candle_nn::loss::cross_entropy(&logits, &targets).unwrap()
    };
    let mut opt = AdamW::new(
        vars.all_vars(),
        ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let start = loss().to_scalar::<f32>().unwrap();
    for _ in 0..steps {
        opt.backward_step(&loss()).unwrap();
    }
    let end = loss().to_scalar::<f32>().unwrap();
    assert!(end < 0.05 * start, "loss {start} -> {end}");
    let sim: Vec<Vec<f32>> = describe(&a)
        .matmul(&describe(&b).t().unwrap())
        .unwrap()
        .to_vec2()
        .unwrap();
    for (p, row) in sim.iter().enumerate() {
        let best = (0..4).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap();
        assert_eq!(best, p, "{sim:?}");
    }
}
