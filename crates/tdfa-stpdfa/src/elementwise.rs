//! `relu(a + b)` as one CPU op with its own backward: the residual
//! blocks' last step. Composed, the autograd graph keeps the sum and the
//! ReLU's result (two full-size maps a block); here one.

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float, on_float_tensors};
use crate::error::Result;

const OP: &str = "add-relu";

/// Elements per rayon task.
const CHUNK: usize = 1 << 14;

struct AddRelu;

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        fn run<T: WithDType>(a: &[T], b: &[T]) -> Vec<T> {
            let mut out = vec![T::zero(); a.len()];
            out.par_chunks_mut(CHUNK)
                .zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK)))
                .for_each(|(o, (a, b))| {
                    for (o, (&a, &b)) in o.iter_mut().zip(a.iter().zip(b)) {
                        let s = a + b;
                        *o = if s > T::zero() { s } else { T::zero() };
                    }
                });
            out
        }
        if l1.shape() != l2.shape() {
            return Err(candle::Error::Msg(format!(
                "{OP} of {:?} and {:?}",
                l1.dims(),
                l2.dims()
            )));
        }
        let out =
            on_float!(s1, OP, T => run::<T>(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let (y, grad) = (y.contiguous()?, grad.contiguous()?);
        // Where the sum was positive, the output is: the gradient passes.
        let d = on_float_tensors!(OP, [&y, &grad], T, s => {
            let d: Vec<T> = s[0]
                .par_iter()
                .zip(s[1])
                .map(|(&y, &g)| if y.to_f64() > 0.0 { g } else { T::from_f64(0.0) })
                .collect();
            Tensor::from_vec(d, y.shape(), y.device())?
        });
        Ok((Some(d.clone()), Some(d)))
    }
}

/// `relu(a + b)` for two tensors of one shape: the op on the CPU (f32,
/// f64), candle's two ops elsewhere.
pub(crate) fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let cpu = a.device().is_cpu() && matches!(a.dtype(), DType::F32 | DType::F64);
    if !cpu || a.dims() != b.dims() {
        return Ok((a + b)?.relu()?);
    }
    Ok(a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};

    use super::add_relu;
    use crate::cpu::max_abs_diff;

    #[test]
    fn add_relu_equals_candles_ops_in_values_and_gradients() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-6)] {
            for dims in [vec![3, 4, 5, 6], vec![1], vec![2, 40_000]] {
                let rand = || {
                    let t = Tensor::rand(-1f64, 1.0, dims.as_slice(), dev).unwrap();
                    Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap()
                };
                let (a, b) = (rand(), rand());
                let ours = add_relu(&a, &b).unwrap();
                let theirs = (a.as_tensor() + b.as_tensor()).unwrap().relu().unwrap();
                assert!(max_abs_diff(&ours, &theirs) < tol);
                let probe = Tensor::rand(-1f64, 1.0, dims.as_slice(), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                for v in [&a, &b] {
                    let d = max_abs_diff(ga.get(v).unwrap(), gb.get(v).unwrap());
                    assert!(d < tol, "{dtype:?} {dims:?}: {d}");
                }
            }
        }
    }
}
