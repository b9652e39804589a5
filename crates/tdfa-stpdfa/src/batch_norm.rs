//! BatchNorm over the channels of `[N, C, H, W]` in training as one CPU op
//! with its own backward. candle-nn 0.11.1's `forward_train` composes it
//! from six full-size results (a transposed copy, subtract, square,
//! divide, scale, shift), each kept by the autograd graph until the
//! backward ends: at `paper`'s first stage (15 maps of 128 x 108 x 124,
//! 103 MB a tensor) about 600 MB a BatchNorm by that count. Measured: a
//! `paper` training step's peak went from 21.6 to 18.3 GB with this op
//! (docs/benchmarks.md). This one keeps its input (which the
//! convolution before it keeps anyway) and its output; the batch
//! statistics are one pass before it, the running ones move as
//! candle-nn's do (tested equal, with the gradients).

use std::sync::Arc;

use candle::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, Var, WithDType};
use candle_nn::BatchNorm;
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float, on_float_tensors};
use crate::error::{Error, Result};

const OP: &str = "batch-norm-train";

/// Per channel: the batch mean and `1 / sqrt(var + eps)` (biased variance).
struct FusedBatchNorm {
    mean: Arc<Vec<f64>>,
    rstd: Arc<Vec<f64>>,
    /// `(N, C, H W)`.
    dims: (usize, usize, usize),
    /// A ReLU after it (the graph then keeps one result, not two).
    relu: bool,
}

/// Per channel of `x` `[N, C, P]`: the mean and the biased variance, in f64.
fn channel_stats<T: WithDType>(x: &[T], (n, c, p): (usize, usize, usize)) -> Vec<(f64, f64)> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut s, mut s2) = (0.0f64, 0.0f64);
            for img in 0..n {
                for v in &x[(img * c + ch) * p..][..p] {
                    let v = v.to_f64();
                    s += v;
                    s2 += v * v;
                }
            }
            let m = (n * p) as f64;
            let mean = s / m;
            // Two passes would be steadier; the sums are f64 over at most
            // millions of f32 values of unit scale, and the variance is
            // clamped at zero.
            (mean, (s2 / m - mean * mean).max(0.0))
        })
        .collect()
}

fn forward<T: WithDType>(op: &FusedBatchNorm, x: &[T], g: &[T], b: &[T]) -> Vec<T> {
    let (_, c, p) = op.dims;
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(p)
        .zip(x.par_chunks(p))
        .enumerate()
        .for_each(|(nc, (o, x))| {
            let ch = nc % c;
            let k = op.rstd[ch] * g[ch].to_f64();
            let shift = b[ch].to_f64() - op.mean[ch] * k;
            for (o, x) in o.iter_mut().zip(x) {
                let y = x.to_f64() * k + shift;
                *o = T::from_f64(if op.relu { y.max(0.0) } else { y });
            }
        });
    out
}

/// `(dx, dg, db)`: `db = sum dy`, `dg = sum dy xhat` per channel, and
/// `dx = g rstd (dy - db / M - xhat dg / M)`, `M = N H W`.
fn backward<T: WithDType>(
    op: &FusedBatchNorm,
    x: &[T],
    g: &[T],
    dy: &[T],
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (n, c, p) = op.dims;
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mean, rstd) = (op.mean[ch], op.rstd[ch]);
            let (mut db, mut dg) = (0.0f64, 0.0f64);
            for img in 0..n {
                let at = (img * c + ch) * p;
                for (x, dy) in x[at..at + p].iter().zip(&dy[at..at + p]) {
                    let d = dy.to_f64();
                    db += d;
                    dg += d * (x.to_f64() - mean) * rstd;
                }
            }
            (db, dg)
        })
        .collect();
    let m = (n * p) as f64;
    let mut dx = vec![T::zero(); x.len()];
    dx.par_chunks_mut(p)
        .zip(x.par_chunks(p).zip(dy.par_chunks(p)))
        .enumerate()
        .for_each(|(nc, (dx, (x, dy)))| {
            let ch = nc % c;
            let (mean, rstd) = (op.mean[ch], op.rstd[ch]);
            let (db, dg) = (sums[ch].0 / m, sums[ch].1 / m);
            let k = g[ch].to_f64() * rstd;
            for ((dx, x), dy) in dx.iter_mut().zip(x).zip(dy) {
                let xhat = (x.to_f64() - mean) * rstd;
                *dx = T::from_f64(k * (dy.to_f64() - db - xhat * dg));
            }
        });
    let cast = |f: fn(&(f64, f64)) -> f64| sums.iter().map(|s| T::from_f64(f(s))).collect();
    (dx, cast(|s| s.1), cast(|s| s.0))
}

impl CustomOp3 for FusedBatchNorm {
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
            self,
            contiguous(s1, l1, OP)?,
            contiguous(s2, l2, OP)?,
            contiguous(s3, l3, OP)?,
        ));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (grad, res) = (grad.contiguous()?, res.contiguous()?);
        let (dx, dg, db) = on_float_tensors!(OP, [x, g, &grad, &res], T, s => {
            // Through the ReLU: where the output is positive.
            let masked: Option<Vec<T>> = self.relu.then(|| {
                s[2].iter()
                    .zip(s[3])
                    .map(|(&d, &y)| if y.to_f64() > 0.0 { d } else { T::from_f64(0.0) })
                    .collect()
            });
            let (dx, dg, db) = backward::<T>(self, s[0], s[1], masked.as_deref().unwrap_or(s[2]));
            (
                Tensor::from_vec(dx, x.shape(), x.device())?,
                Tensor::from_vec(dg, g.shape(), x.device())?,
                Tensor::from_vec(db, g.shape(), x.device())?,
            )
        });
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// `bn` in training on `x` `[N, C, H, W]`: normalised by the batch's
/// statistics, the running ones moved by `momentum` (the new batch's
/// weight; the running variance takes the unbiased one), as candle-nn's
/// `BatchNorm::forward_train`; then a ReLU if `relu`. On the CPU (f32,
/// f64) with affine parameters one fused op; candle-nn's otherwise.
pub(crate) fn batch_norm_train(
    bn: &BatchNorm,
    momentum: f64,
    x: &Tensor,
    relu: bool,
) -> Result<Tensor> {
    let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
    let Some((gamma, beta)) = bn.weight_and_bias().filter(|_| cpu) else {
        let y = candle_nn::ModuleT::forward_t(bn, x, true)?;
        return Ok(if relu { y.relu()? } else { y });
    };
    let (n, c, h, w) = x.dims4()?;
    if gamma.dims() != [c] || n * h * w == 0 {
        return Err(Error::Mismatch(format!(
            "batch norm of {c} channels on {:?}",
            x.dims()
        )));
    }
    let x = x.contiguous()?;
    let dims = (n, c, h * w);
    let stats = on_float_tensors!(OP, [&x], T, s => channel_stats::<T>(s[0], dims));
    let m = (n * h * w) as f64;
    let unbiased = if m > 1.0 { m / (m - 1.0) } else { 1.0 };
    let dev = x.device();
    let as_tensor = |v: Vec<f64>| -> Result<Tensor> {
        Ok(Tensor::from_vec(v, c, dev)?.to_dtype(bn.running_mean().dtype())?)
    };
    let means: Vec<f64> = stats.iter().map(|s| s.0).collect();
    let mean = as_tensor(means.clone())?;
    let var = as_tensor(stats.iter().map(|s| s.1 * unbiased).collect())?;
    // The running statistics are variables inside `bn`: set in place.
    let running_mean = Var::from_tensor(bn.running_mean())?;
    let running_var = Var::from_tensor(bn.running_var())?;
    running_mean.set(&((running_mean.as_tensor() * (1.0 - momentum))? + (mean * momentum)?)?)?;
    running_var.set(&((running_var.as_tensor() * (1.0 - momentum))? + (var * momentum)?)?)?;
    let op = FusedBatchNorm {
        mean: Arc::new(means),
        rstd: Arc::new(
            stats
                .iter()
                .map(|s| 1.0 / (s.1 + bn.eps()).sqrt())
                .collect(),
        ),
        dims,
        relu,
    };
    Ok(x.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};
    use candle_nn::{BatchNormConfig, ModuleT, VarBuilder, VarMap};

    use super::batch_norm_train;

    use crate::cpu::max_abs_diff as max_diff;

    #[test]
    fn the_fused_training_batch_norm_equals_candles_in_values_statistics_and_gradients() {
        let dev = &Device::Cpu;
        let momentum = 0.1;
        let cfg = BatchNormConfig {
            eps: 1e-5,
            momentum,
            ..Default::default()
        };
        for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
            // With the ReLU too (against candle-nn's and candle's ReLU).
            for ((n, c, h, w), relu) in [
                ((3, 4, 5, 7), false),
                ((3, 4, 5, 7), true),
                ((1, 2, 1, 3), false),
                ((2, 3, 6, 6), true),
            ] {
                // Two BatchNorms with the same parameters: candle-nn's and ours.
                let make = || {
                    let vars = VarMap::new();
                    let vb = VarBuilder::from_varmap(&vars, dtype, dev);
                    let bn = candle_nn::batch_norm(c, cfg, vb).unwrap();
                    for (name, var) in vars.data().lock().unwrap().iter() {
                        let seed = name.len() as f64;
                        let v = Tensor::arange(0f64, c as f64, dev)
                            .unwrap()
                            .affine(0.3, seed * 0.1)
                            .unwrap()
                            .sin()
                            .unwrap()
                            .abs()
                            .unwrap();
                        var.set(&(v + 0.5).unwrap().to_dtype(dtype).unwrap())
                            .unwrap();
                    }
                    (vars, bn)
                };
                let ((vars_a, theirs), (vars_b, ours)) = (make(), make());
                let x0 = Tensor::rand(-1f64, 1.0, (n, c, h, w), dev)
                    .unwrap()
                    .affine(3.0, 1.0)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let (xa, xb) = (
                    Var::from_tensor(&x0).unwrap(),
                    Var::from_tensor(&x0).unwrap(),
                );
                let ya = theirs.forward_t(xa.as_tensor(), true).unwrap();
                let ya = if relu { ya.relu().unwrap() } else { ya };
                let yb = batch_norm_train(&ours, momentum, xb.as_tensor(), relu).unwrap();
                let what = format!("{dtype:?} {n}x{c}x{h}x{w} relu {relu}");
                assert!(max_diff(&ya, &yb) < tol, "values {what}");
                for stat in ["running_mean", "running_var"] {
                    let a = vars_a.data().lock().unwrap()[stat].as_tensor().clone();
                    let b = vars_b.data().lock().unwrap()[stat].as_tensor().clone();
                    assert!(max_diff(&a, &b) < tol, "{stat} {what}");
                }
                let probe = Tensor::rand(-1f64, 1.0, ya.dims(), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let ga = (&ya * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let gb = (&yb * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                assert!(
                    max_diff(
                        ga.get(xa.as_tensor()).unwrap(),
                        gb.get(xb.as_tensor()).unwrap()
                    ) < tol,
                    "dx {what}"
                );
                for p in ["weight", "bias"] {
                    let a = vars_a.data().lock().unwrap()[p].as_tensor().clone();
                    let b = vars_b.data().lock().unwrap()[p].as_tensor().clone();
                    assert!(
                        max_diff(ga.get(&a).unwrap(), gb.get(&b).unwrap()) < tol,
                        "d{p} {what}"
                    );
                }
            }
        }
    }
}
