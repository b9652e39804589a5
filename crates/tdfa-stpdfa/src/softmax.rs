//! Softmax over the last dimension as one CPU op with its own backward.
//! candle-nn's fused `softmax_last_dim` has no gradient (CANDLE-NOTES.md)
//! and its composition (max, subtract, exp, sum, divide) is five passes,
//! each kept by the autograd graph; this one serves inference and training
//! alike (tested equal to the composition in values and gradients).

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float, on_float_tensors};
use crate::error::Result;

const OP: &str = "softmax-last-dim";

/// Rows per rayon task.
const ROWS: usize = 1024;

struct SoftmaxLastDim {
    /// The last dimension's size.
    n: usize,
}

fn forward<T: WithDType>(x: &[T], n: usize) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(ROWS * n)
        .zip(x.par_chunks(ROWS * n))
        .for_each(|(o, x)| {
            for (o, x) in o.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
                let max = x
                    .iter()
                    .map(|v| v.to_f64())
                    .fold(f64::NEG_INFINITY, f64::max);
                let mut sum = 0.0;
                for (o, x) in o.iter_mut().zip(x) {
                    let e = (x.to_f64() - max).exp();
                    sum += e;
                    *o = T::from_f64(e);
                }
                for o in o.iter_mut() {
                    *o = T::from_f64(o.to_f64() / sum);
                }
            }
        });
    out
}

/// `dx = y (dy - sum(dy y))` per row.
fn backward<T: WithDType>(y: &[T], dy: &[T], n: usize) -> Vec<T> {
    let mut dx = vec![T::zero(); y.len()];
    dx.par_chunks_mut(ROWS * n)
        .zip(y.par_chunks(ROWS * n).zip(dy.par_chunks(ROWS * n)))
        .for_each(|(dx, (y, dy))| {
            for ((dx, y), dy) in dx
                .chunks_exact_mut(n)
                .zip(y.chunks_exact(n))
                .zip(dy.chunks_exact(n))
            {
                let dot: f64 = y.iter().zip(dy).map(|(y, g)| y.to_f64() * g.to_f64()).sum();
                for ((dx, y), g) in dx.iter_mut().zip(y).zip(dy) {
                    *dx = T::from_f64(y.to_f64() * (g.to_f64() - dot));
                }
            }
        });
    dx
}

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let out = on_float!(s, OP, T => forward::<T>(contiguous(s, l, OP)?, self.n));
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let (y, grad) = (y.contiguous()?, grad.contiguous()?);
        let dx = on_float_tensors!(OP, [&y, &grad], T, s => {
            Tensor::from_vec(backward::<T>(s[0], s[1], self.n), y.shape(), y.device())?
        });
        Ok(Some(dx))
    }
}

/// Softmax over consecutive groups of `n` in the last dimension (the
/// attention's points of each head, without a reshape node): the fused op
/// on the CPU (f32, f64), candle-nn's composition elsewhere.
pub(crate) fn softmax_groups(x: &Tensor, n: usize) -> Result<Tensor> {
    let last = x.dim(candle::D::Minus1)?;
    if n == 0 || !last.is_multiple_of(n) {
        return Err(crate::error::Error::Mismatch(format!(
            "softmax over groups of {n} in a last dimension of {last}"
        )));
    }
    let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
    if !cpu {
        let mut dims = x.dims().to_vec();
        dims.pop();
        dims.extend([last / n, n]);
        let y = candle_nn::ops::softmax(&x.reshape(dims)?, candle::D::Minus1)?;
        return Ok(y.reshape(x.shape())?);
    }
    Ok(x.contiguous()?.apply_op1(SoftmaxLastDim { n })?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{D, DType, Device, Tensor, Var};

    use super::softmax_groups;
    use crate::cpu::max_abs_diff;

    #[test]
    fn the_fused_softmax_equals_the_composition_in_values_and_gradients() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-6)] {
            for dims in [vec![2, 7, 3, 4], vec![5, 1], vec![3, 2049]] {
                let x0 = Tensor::rand(-8f64, 8.0, dims.as_slice(), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let (a, b) = (
                    Var::from_tensor(&x0).unwrap(),
                    Var::from_tensor(&x0).unwrap(),
                );
                let last = *dims.last().unwrap();
                let ours = softmax_groups(a.as_tensor(), last).unwrap();
                let theirs = candle_nn::ops::softmax(b.as_tensor(), D::Minus1).unwrap();
                assert!(max_abs_diff(&ours, &theirs) < tol, "{dtype:?} {dims:?}");
                let probe = Tensor::rand(-1f64, 1.0, dims.as_slice(), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let ga = (&ours * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let gb = (&theirs * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let d = max_abs_diff(
                    ga.get(a.as_tensor()).unwrap(),
                    gb.get(b.as_tensor()).unwrap(),
                );
                assert!(d < tol, "gradient {dtype:?} {dims:?}: {d}");
            }
        }
    }

    #[test]
    fn softmax_over_groups_equals_the_softmax_of_the_reshaped_tensor() {
        let x = Tensor::rand(-4f64, 4.0, (3, 5, 12), &Device::Cpu).unwrap();
        let ours = softmax_groups(&x, 4).unwrap();
        let theirs = candle_nn::ops::softmax(&x.reshape((3, 5, 3, 4)).unwrap(), D::Minus1)
            .unwrap()
            .reshape((3, 5, 12))
            .unwrap();
        assert!(max_abs_diff(&ours, &theirs) < 1e-12);
        assert!(softmax_groups(&x, 5).is_err());
    }
}
