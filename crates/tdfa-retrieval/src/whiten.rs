//! [`Whitening`]: learned PCA whitening of descriptors.
//!
//! A descriptor net trained briefly (or pooled over a mostly empty map)
//! puts most of its descriptors' length into one common direction and a
//! few strong ones, so that nearest neighbours are decided by the few.
//! Whitening, fitted once on training descriptors and applied to the
//! database and the queries alike, centres them, turns them onto their
//! principal axes and scales each axis to unit variance, then normalises:
//! the standard remedy in image retrieval (Radenovic et al., "Fine-tuning
//! CNN image retrieval with no human annotation", learned whitening). Not
//! in the TDFANet paper. The eigenvalues are shrunk towards the largest by
//! `shrinkage` so that axes of almost no variance are not blown up into
//! noise.

use faer::{Mat, Side};

use crate::error::{Error, Result};

/// Centre, principal axes (strongest first) and their variances of `rows`
/// of `data` (`n x dim`): what a PCA needs.
pub(crate) struct Principal {
    /// The rows' mean.
    pub(crate) mean: Vec<f64>,
    /// `dim` axes as columns of `dim x dim`, the strongest first.
    pub(crate) axes: Mat<f64>,
    /// The variance along each axis (scatter / rows), strongest first, at
    /// least 0.
    pub(crate) variances: Vec<f64>,
}

impl Principal {
    /// The PCA of the given rows of `data`; `None` when the
    /// eigen-decomposition fails.
    pub(crate) fn of_rows(dim: usize, data: &[f32], rows: &[usize]) -> Option<Self> {
        let count = rows.len().max(1) as f64;
        let mut mean = vec![0.0f64; dim];
        for &i in rows {
            for (m, v) in mean.iter_mut().zip(&data[i * dim..(i + 1) * dim]) {
                *m += f64::from(*v);
            }
        }
        for m in &mut mean {
            *m /= count;
        }
        let centred = Mat::<f64>::from_fn(rows.len(), dim, |r, c| {
            f64::from(data[rows[r] * dim + c]) - mean[c]
        });
        let scatter = centred.transpose() * &centred;
        let evd = scatter.self_adjoint_eigen(Side::Lower).ok()?;
        let (u, s) = (evd.U(), evd.S());
        // Eigenvalues ascend: reverse them so that the strongest lead.
        let axes = Mat::<f64>::from_fn(dim, dim, |r, c| u[(r, dim - 1 - c)]);
        let variances = (0..dim).map(|c| s[dim - 1 - c].max(0.0) / count).collect();
        Some(Self {
            mean,
            axes,
            variances,
        })
    }
}

/// A learned whitening: `y = normalise(P (x - mean))` with `P` the
/// principal axes (rows, strongest first) each divided by
/// `sqrt(variance + shrinkage * largest variance)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Whitening {
    dim: usize,
    mean: Vec<f32>,
    /// `out_dim x dim`, row-major.
    projection: Vec<f32>,
}

impl Whitening {
    /// Fits on `data`, `n x dim` row-major with `n >= 2`, keeping the
    /// `out_dim` strongest axes (`1..=dim`); `shrinkage` (at least 0; 1e-3
    /// is a good start) regularises the weakest.
    pub fn fit(dim: usize, data: &[f32], out_dim: usize, shrinkage: f64) -> Result<Self> {
        let invalid = |what: String| Err(Error::Invalid { what });
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return invalid(format!(
                "whitening data: {} values are no whole rows of {dim}",
                data.len()
            ));
        }
        let n = data.len() / dim;
        if n < 2 {
            return invalid(format!(
                "whitening data: {n} descriptors, at least 2 needed"
            ));
        }
        if out_dim == 0 || out_dim > dim {
            return invalid(format!("whitening to {out_dim} of {dim} dimensions"));
        }
        if !(shrinkage.is_finite() && shrinkage >= 0.0) {
            return invalid(format!("whitening shrinkage {shrinkage}"));
        }
        if let Some(k) = data.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                index: k / dim,
                component: k % dim,
            });
        }
        let rows: Vec<usize> = (0..n).collect();
        let pca = Principal::of_rows(dim, data, &rows).ok_or_else(|| Error::Invalid {
            what: "whitening: the eigen-decomposition failed".into(),
        })?;
        let largest = pca.variances[0];
        if largest <= 0.0 {
            return invalid("whitening data: the descriptors do not vary".into());
        }
        let mut projection = vec![0.0f32; out_dim * dim];
        for (r, row) in projection.chunks_exact_mut(dim).enumerate() {
            let scale = 1.0 / (pca.variances[r] + shrinkage * largest).sqrt();
            for (c, p) in row.iter_mut().enumerate() {
                *p = (pca.axes[(c, r)] * scale) as f32;
            }
        }
        Ok(Self {
            dim,
            mean: pca.mean.iter().map(|&m| m as f32).collect(),
            projection,
        })
    }

    /// A whitening from its parts (as [`Self::mean`] and
    /// [`Self::projection`] give them), checked.
    pub fn from_parts(mean: Vec<f32>, projection: Vec<f32>) -> Result<Self> {
        let dim = mean.len();
        if dim == 0 || projection.is_empty() || !projection.len().is_multiple_of(dim) {
            return Err(Error::Invalid {
                what: format!(
                    "whitening: a projection of {} values for a mean of {dim}",
                    projection.len()
                ),
            });
        }
        if let Some(k) = mean.iter().chain(&projection).position(|v| !v.is_finite()) {
            return Err(Error::Invalid {
                what: format!("whitening: value {k} is not finite"),
            });
        }
        Ok(Self {
            dim,
            mean,
            projection,
        })
    }

    /// The input dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The output dimension.
    pub fn out_dim(&self) -> usize {
        self.projection.len() / self.dim
    }

    /// The fitted mean (`dim`).
    pub fn mean(&self) -> &[f32] {
        &self.mean
    }

    /// The projection, `out_dim x dim` row-major.
    pub fn projection(&self) -> &[f32] {
        &self.projection
    }

    /// The whitened, unit-norm descriptors of `data` (`n x dim`), `n x
    /// out_dim`. A descriptor that whitens to zero stays zero.
    pub fn apply(&self, data: &[f32]) -> Result<Vec<f32>> {
        if !data.len().is_multiple_of(self.dim) {
            return Err(Error::Dimension {
                expected: self.dim,
                got: data.len() % self.dim,
            });
        }
        let out_dim = self.out_dim();
        let mut out = vec![0.0f32; data.len() / self.dim * out_dim];
        let mut centred = vec![0.0f32; self.dim];
        for (x, y) in data
            .chunks_exact(self.dim)
            .zip(out.chunks_exact_mut(out_dim))
        {
            for ((c, v), m) in centred.iter_mut().zip(x).zip(&self.mean) {
                *c = v - m;
            }
            for (o, row) in y.iter_mut().zip(self.projection.chunks_exact(self.dim)) {
                *o = row.iter().zip(&centred).map(|(p, c)| p * c).sum();
            }
            let norm = y.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm > 0.0 {
                y.iter_mut().for_each(|v| *v /= norm);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// Rows along a common vector plus a little spread on two axes, the
    /// first 10x the second.
    fn collapsed(n: usize) -> Vec<f32> {
        let mut data = Vec::with_capacity(n * 4);
        for i in 0..n {
            let a = ((i * 37 % 101) as f32 / 101.0 - 0.5) * 0.1;
            let b = ((i * 53 % 97) as f32 / 97.0 - 0.5) * 0.01;
            data.extend_from_slice(&[1.0 + a, 1.0 + b, 1.0, 1.0]);
        }
        data
    }

    #[test]
    fn whitened_training_descriptors_have_unit_spread_on_every_kept_axis() {
        let data = collapsed(200);
        let w = Whitening::fit(4, &data, 2, 0.0).unwrap();
        // Unnormalised projections: the identity covariance.
        let n = 200.0;
        let proj: Vec<[f64; 2]> = data
            .chunks_exact(4)
            .map(|x| {
                let mut y = [0.0; 2];
                for (r, yr) in y.iter_mut().enumerate() {
                    *yr = (0..4)
                        .map(|c| {
                            f64::from(w.projection()[r * 4 + c]) * f64::from(x[c] - w.mean()[c])
                        })
                        .sum();
                }
                y
            })
            .collect();
        for (i, j) in [(0, 0), (1, 1), (0, 1)] {
            let cov: f64 = proj.iter().map(|y| y[i] * y[j]).sum::<f64>() / n;
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((cov - want).abs() < 1e-3, "cov[{i}][{j}] = {cov}");
        }
        let out = w.apply(&data).unwrap();
        assert_eq!(out.len(), 200 * 2);
        for y in out.chunks_exact(2) {
            assert!(((y[0] * y[0] + y[1] * y[1]).sqrt() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let data = collapsed(10);
        assert!(Whitening::fit(4, &data[..7], 4, 1e-3).is_err());
        assert!(Whitening::fit(4, &data[..4], 4, 1e-3).is_err());
        assert!(Whitening::fit(4, &data, 5, 1e-3).is_err());
        assert!(Whitening::fit(4, &data, 0, 1e-3).is_err());
        assert!(Whitening::fit(4, &data, 4, -1.0).is_err());
        assert!(Whitening::fit(4, &[1.0; 40], 4, 1e-3).is_err(), "no spread");
        let mut nan = data.clone();
        nan[9] = f32::NAN;
        assert!(matches!(
            Whitening::fit(4, &nan, 4, 1e-3),
            Err(Error::NonFinite {
                index: 2,
                component: 1
            })
        ));
        let w = Whitening::fit(4, &data, 4, 1e-3).unwrap();
        assert!(w.apply(&data[..5]).is_err());
        let back = Whitening::from_parts(w.mean().to_vec(), w.projection().to_vec()).unwrap();
        assert_eq!(back, w);
        assert!(Whitening::from_parts(vec![0.0; 4], vec![0.0; 6]).is_err());
        assert!(Whitening::from_parts(vec![f32::NAN; 4], vec![0.0; 4]).is_err());
    }
}
