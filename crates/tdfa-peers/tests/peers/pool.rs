//! The max-pool against candle's values and against finite differences,
//! and what candle's own backward gets wrong (candle's pool is called
//! here on purpose: the workspace's clippy refuses it elsewhere).

#![allow(clippy::disallowed_methods)]

use candle::{Device, Tensor, Var};
use tdfa_peers::pool::max_pool2d;

use crate::Stream;

/// `[n, c, h, w]` values 0.01 apart in a random order (no ties).
fn random(dims: (usize, usize, usize, usize), seed: u64) -> Tensor {
    let mut s = Stream::new(seed);
    let len = dims.0 * dims.1 * dims.2 * dims.3;
    let mut v: Vec<f32> = (0..len).map(|i| i as f32 * 0.01 - 1.0).collect();
    for i in (1..len).rev() {
        let j = (s.draw() * (i + 1) as f32) as usize % (i + 1);
        v.swap(i, j);
    }
    Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
}

/// `sum(max_pool(x) * probe)`'s gradient by `pool`.
fn gradient(x: &Tensor, probe: &Tensor, pool: impl Fn(&Tensor) -> Tensor) -> Vec<f32> {
    let var = Var::from_tensor(x).unwrap();
    let loss = (pool(var.as_tensor()) * probe).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    grads
        .get(var.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

#[test]
fn values_are_candle_s_and_the_gradient_is_the_finite_differences() {
    for (dims, k) in [
        ((2, 3, 16, 7), (2, 1)),
        ((1, 2, 9, 11), (2, 2)),
        ((2, 1, 6, 6), (3, 2)),
    ] {
        let x = random(dims, 7);
        let ours = max_pool2d(&x, k).unwrap();
        let theirs = x.max_pool2d_with_stride(k, k).unwrap();
        assert_eq!(ours.dims(), theirs.dims());
        let diff = (&ours - &theirs).unwrap().abs().unwrap();
        assert_eq!(diff.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);

        let probe = random(ours.dims4().unwrap(), 8);
        let g = gradient(&x, &probe, |t| max_pool2d(t, k).unwrap());
        let base: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let eps = 1e-3f32;
        // The values are 0.01 apart: a nudge of 1e-3 moves no maximum, so
        // the loss is linear in each input there.
        for i in (0..base.len()).step_by(5) {
            let at = |d: f32| {
                let mut v = base.clone();
                v[i] += d;
                let x = Tensor::from_vec(v, dims, &Device::Cpu).unwrap();
                let y = max_pool2d(&x, k).unwrap();
                let y: Vec<f32> = (y * &probe)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1()
                    .unwrap();
                y.iter().map(|&v| f64::from(v)).sum::<f64>()
            };
            let numeric = (at(eps) - at(-eps)) / (2.0 * f64::from(eps));
            assert!(
                (numeric - f64::from(g[i])).abs() < 1e-3,
                "{dims:?} {k:?} input {i}: {numeric} against {}",
                g[i]
            );
        }
        // Each output's gradient reaches one input, whole.
        let total: f32 = g.iter().sum();
        let expected: f32 = probe.sum_all().unwrap().to_scalar().unwrap();
        assert!((total - expected).abs() < 1e-3, "{total} {expected}");
    }
}

#[test]
fn equal_values_give_the_first_the_gradient_where_candle_gives_each() {
    // Rows pooled in pairs: column 0 a window of equal values, column 1
    // one with a unique maximum.
    let x = Tensor::new(&[[[[1f32, 0.0], [1.0, 2.0]]]], &Device::Cpu).unwrap();
    let probe = Tensor::new(&[[[[1f32, 1.0]]]], &Device::Cpu).unwrap();
    let ours = gradient(&x, &probe, |t| max_pool2d(t, (2, 1)).unwrap());
    assert_eq!(ours, [1.0, 0.0, 0.0, 1.0]);
    // candle 0.11.1: `grad * share of maxima`, so the tie gives each
    // value the whole gradient and the unique maximum half of it. When
    // this fails, candle changed: re-measure before going back to it.
    let candle = gradient(&x, &probe, |t| {
        t.max_pool2d_with_stride((2, 1), (2, 1)).unwrap()
    });
    assert_eq!(candle, [1.0, 0.0, 1.0, 0.5]);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let x = random((1, 1, 4, 4), 1);
    assert!(max_pool2d(&x, (0, 2)).is_err());
    assert!(max_pool2d(&x.to_dtype(candle::DType::F64).unwrap(), (2, 2)).is_err());
    assert!(max_pool2d(&x.flatten_all().unwrap(), (2, 2)).is_err());
    // A kernel taller than the image leaves no output, and no gradient.
    let y = max_pool2d(&x, (5, 1)).unwrap();
    assert_eq!(y.dims(), &[1, 1, 0, 4]);
}
