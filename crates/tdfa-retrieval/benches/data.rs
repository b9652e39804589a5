//! Synthetic 256-d descriptors for the retrieval tests and benchmarks,
//! shared by both (`#[path]`-included).
//!
//! `clustered`: places as clusters around random centres in all 256
//! dimensions: no low-dimensional structure, the worst case for a
//! projection. `structured`: clusters in a 24-dimensional latent space with
//! a decaying spectrum, mapped into 256-d plus a little isotropic noise, as
//! a trained network's descriptors are (correlated components, most variance
//! in a few tens of directions). Both are L2-normalised.

#![allow(dead_code)] // each includer uses what it needs

use tdfa_radar::random::{gaussian, scan_rng, uniform_index};

pub(crate) const DIM: usize = 256;

fn normalise(v: &[f64], out: &mut Vec<f32>) {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    out.extend(v.iter().map(|x| (x / norm) as f32));
}

pub(crate) fn clustered(n: usize, clusters: usize, spread: f64, seed: u64) -> Vec<f32> {
    let mut rng = scan_rng(seed, 0);
    let centres: Vec<Vec<f64>> = (0..clusters)
        .map(|_| (0..DIM).map(|_| gaussian(&mut rng)).collect())
        .collect();
    let mut out = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let c = &centres[uniform_index(&mut rng, clusters)];
        let v: Vec<f64> = c.iter().map(|x| x + spread * gaussian(&mut rng)).collect();
        normalise(&v, &mut out);
    }
    out
}

pub(crate) fn structured(n: usize, clusters: usize, seed: u64) -> Vec<f32> {
    const LATENT: usize = 24;
    let mut rng = scan_rng(seed, 1);
    let a: Vec<f64> = (0..DIM * LATENT).map(|_| gaussian(&mut rng)).collect();
    let scale: Vec<f64> = (0..LATENT).map(|j| 0.88f64.powi(j as i32)).collect();
    let centres: Vec<Vec<f64>> = (0..clusters)
        .map(|_| (0..LATENT).map(|j| scale[j] * gaussian(&mut rng)).collect())
        .collect();
    let mut out = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let c = &centres[uniform_index(&mut rng, clusters)];
        let z: Vec<f64> = (0..LATENT)
            .map(|j| c[j] + 0.25 * scale[j] * gaussian(&mut rng))
            .collect();
        let v: Vec<f64> = (0..DIM)
            .map(|r| {
                (0..LATENT).map(|j| a[r * LATENT + j] * z[j]).sum::<f64>()
                    + 0.03 * gaussian(&mut rng)
            })
            .collect();
        normalise(&v, &mut out);
    }
    out
}
