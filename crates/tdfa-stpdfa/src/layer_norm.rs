//! LayerNorm over the last dimension as one CPU op with its own backward,
//! beside the composition of candle primitives (mean, subtract, square,
//! mean, add, sqrt, divide, scale, shift: nine passes, each with its own
//! backward) that any backend runs and that the tests compare it with.
//! candle's fused `layer_norm` has no gradient (CANDLE-NOTES.md).

use candle::{CpuStorage, CustomOp3, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float, on_float_tensors};

const OP: &str = "layer-norm";

/// Rows per rayon task.
const ROWS: usize = 256;

pub(crate) struct FusedLayerNorm {
    pub(crate) eps: f64,
}

/// `(mean, 1 / sqrt(var + eps))` of a row, in f64.
fn stats<T: WithDType>(row: &[T], eps: f64) -> (f64, f64) {
    let n = row.len() as f64;
    let mean = row.iter().map(|v| v.to_f64()).sum::<f64>() / n;
    let var = row.iter().map(|v| (v.to_f64() - mean).powi(2)).sum::<f64>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

fn forward<T: WithDType>(x: &[T], w: &[T], b: &[T], eps: f64) -> Vec<T> {
    let c = w.len();
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(ROWS * c)
        .zip(x.par_chunks(ROWS * c))
        .for_each(|(o, x)| {
            for (o, x) in o.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
                let (mean, rstd) = stats(x, eps);
                for (((o, x), w), b) in o.iter_mut().zip(x).zip(w).zip(b) {
                    let xhat = (x.to_f64() - mean) * rstd;
                    *o = T::from_f64(xhat * w.to_f64() + b.to_f64());
                }
            }
        });
    out
}

/// `(dx, dw, db)`: `db = sum dy`, `dw = sum dy xhat`, and per row
/// `dx = rstd (w dy - mean(w dy) - xhat mean(w dy xhat))`.
fn backward<T: WithDType>(x: &[T], w: &[T], dy: &[T], eps: f64) -> (Vec<T>, Vec<T>, Vec<T>) {
    let c = w.len();
    let mut dx = vec![T::zero(); x.len()];
    let (dw, db) = dx
        .par_chunks_mut(ROWS * c)
        .zip(x.par_chunks(ROWS * c).zip(dy.par_chunks(ROWS * c)))
        .map(|(dx, (x, dy))| {
            let (mut dw, mut db) = (vec![0.0f64; c], vec![0.0f64; c]);
            let mut xhat = vec![0.0f64; c];
            for ((dx, x), dy) in dx
                .chunks_exact_mut(c)
                .zip(x.chunks_exact(c))
                .zip(dy.chunks_exact(c))
            {
                let (mean, rstd) = stats(x, eps);
                let (mut m1, mut m2) = (0.0, 0.0);
                for k in 0..c {
                    xhat[k] = (x[k].to_f64() - mean) * rstd;
                    let g = dy[k].to_f64();
                    let gw = g * w[k].to_f64();
                    db[k] += g;
                    dw[k] += g * xhat[k];
                    m1 += gw;
                    m2 += gw * xhat[k];
                }
                let (m1, m2) = (m1 / c as f64, m2 / c as f64);
                for k in 0..c {
                    let gw = dy[k].to_f64() * w[k].to_f64();
                    dx[k] = T::from_f64(rstd * (gw - m1 - xhat[k] * m2));
                }
            }
            (dw, db)
        })
        .reduce(
            || (vec![0.0; c], vec![0.0; c]),
            |(mut a, mut b), (c2, d)| {
                a.iter_mut().zip(&c2).for_each(|(a, c)| *a += c);
                b.iter_mut().zip(&d).for_each(|(b, d)| *b += d);
                (a, b)
            },
        );
    let cast = |v: Vec<f64>| v.into_iter().map(T::from_f64).collect();
    (dx, cast(dw), cast(db))
}

impl CustomOp3 for FusedLayerNorm {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let out = on_float!(s1, OP, T => forward::<T>(
            contiguous(s1, l1, OP)?,
            contiguous(s2, l2, OP)?,
            contiguous(s3, l3, OP)?,
            self.eps,
        ));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (dx, dw, db) = on_float_tensors!(OP, [x, w, &grad], T, s => {
            let (dx, dw, db) = backward::<T>(s[0], s[1], s[2], self.eps);
            (
                Tensor::from_vec(dx, x.shape(), x.device())?,
                Tensor::from_vec(dw, w.shape(), x.device())?,
                Tensor::from_vec(db, w.shape(), x.device())?,
            )
        });
        Ok((Some(dx), Some(dw), Some(db)))
    }
}
