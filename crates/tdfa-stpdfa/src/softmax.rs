//! Softmax over the last dimension as one CPU op with its own backward.
//! candle-nn's fused `softmax_last_dim` has no gradient (CANDLE-NOTES.md)
//! and its composition (max, subtract, exp, sum, divide) is five passes,
//! each kept by the autograd graph; this one serves inference and training
//! alike (tested equal to the composition in values and gradients).

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{contiguous, exp_f32, on_float, on_float_tensors};
use crate::error::Result;

const OP: &str = "softmax-last-dim";

/// Rows per rayon task.
const ROWS: usize = 1024;

struct SoftmaxLastDim {
    /// The last dimension's size.
    n: usize,
}

/// The element types of the forward kernel: f32 on [`exp_f32`] over
/// whole blocks in code dispatched by `pulp` (on the `paper` level 0's 3.4
/// million weights in groups of 4, a one-off timing: 10-11 ms with the
/// library's `exp` in f64, 6-8 ms so; allocating and filling an output of
/// that size alone took 3-7 ms), f64 on the library's.
trait Real: WithDType {
    /// Softmax of each row of `n` of `x` into `out`.
    fn rows(x: &[Self], n: usize, out: &mut [Self]);
}

impl Real for f32 {
    fn rows(x: &[f32], n: usize, out: &mut [f32]) {
        struct Op<'a>(&'a [f32], usize, &'a mut [f32]);
        impl pulp::WithSimd for Op<'_> {
            type Output = ();
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                let Op(x, n, out) = self;
                // Three passes, so that the exponentials, the costly part,
                // run over the whole block in the vector lanes (rows are
                // as short as the attention's 4 points).
                for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
                    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    o.iter_mut().zip(x).for_each(|(o, &x)| *o = x - max);
                }
                out.iter_mut().for_each(|o| *o = exp_f32(*o));
                for o in out.chunks_exact_mut(n) {
                    let inv = 1.0 / o.iter().sum::<f32>();
                    o.iter_mut().for_each(|o| *o *= inv);
                }
            }
        }
        pulp::Arch::new().dispatch(Op(x, n, out));
    }
}

impl Real for f64 {
    fn rows(x: &[f64], n: usize, out: &mut [f64]) {
        for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
            let max = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let mut sum = 0.0;
            for (o, &x) in o.iter_mut().zip(x) {
                *o = (x - max).exp();
                sum += *o;
            }
            o.iter_mut().for_each(|o| *o /= sum);
        }
    }
}

fn forward<T: Real>(x: &[T], n: usize) -> Vec<T> {
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(ROWS * n)
        .zip(x.par_chunks(ROWS * n))
        .for_each(|(o, x)| T::rows(x, n, o));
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
