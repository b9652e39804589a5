//! Integration tests of tdfa-align: the trajectory's numbers and signs, the
//! warp's paths against each other and against finite differences, and
//! the alignment of real BEV maps of simulated scans.

#![allow(clippy::unwrap_used)]

mod scenes;
mod trajectory;
mod warp;

use candle::{DType, Device, Tensor};

/// A map `[b, c, h, w]` of deterministic pseudo-random values in [-1, 1).
pub fn noise_map(dims: (usize, usize, usize, usize), seed: u64, dtype: DType) -> Tensor {
    let n = dims.0 * dims.1 * dims.2 * dims.3;
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let v: Vec<f64> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
        .unwrap()
        .to_dtype(dtype)
        .unwrap()
}

/// The values of a tensor as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// The largest absolute difference.
pub fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
