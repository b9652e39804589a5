//! A linear layer on the CPU as one op: `y = x W^T + b` by one `gemm`
//! call onto rows that already hold the bias, with its own backward.
//!
//! candle-nn's `Linear` is a product and then a broadcast addition: two
//! passes, and two outputs of the full size that the autograd graph keeps
//! (the product's only as the addition's input). Here the graph keeps the
//! one output. The weight may be a view of columns of a wider matrix (a
//! linear of a concatenation applied block by block, [`crate::nn`]'s
//! `linear_part`): `gemm` reads it in place, and its gradient has the
//! view's shape.

use candle::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor, WithDType};

use crate::cpu::{View, contiguous, matmul_into, on_float, on_float_tensors};
use crate::dropout::{Mask, relu_dropout_grad, relu_dropout_in_place};

const OP: &str = "linear";

/// `[m, in] x [out, in]^T (+ [out])`, then a ReLU and a dropout when
/// `relu` (the FFN's first layer).
struct LinearOp {
    m: usize,
    inp: usize,
    out: usize,
    /// A ReLU after the product, and the dropout mask after it if any.
    relu: Option<Option<Mask>>,
}

/// A 2-D weight's view (any strides, as a narrow leaves them).
fn weight_view(l: &Layout, (out, inp): (usize, usize)) -> candle::Result<View> {
    match (l.dims(), l.stride()) {
        ([o, i], &[rs, cs]) if (*o, *i) == (out, inp) => Ok(View::new(l.start_offset(), rs, cs)),
        (dims, _) => Err(candle::Error::Msg(format!(
            "{OP}: a weight of {dims:?}, expected [{out}, {inp}]"
        ))),
    }
}

impl LinearOp {
    /// `x W^T`, onto `bias`'s rows when given.
    fn forward<T: WithDType>(
        &self,
        x: &[T],
        (w, wl): (&[T], &Layout),
        bias: Option<&[T]>,
    ) -> candle::Result<Vec<T>> {
        let (m, inp, out) = (self.m, self.inp, self.out);
        let wv = weight_view(wl, (out, inp))?;
        let mut y = match bias {
            Some(b) if b.len() == out => b.repeat(m),
            Some(b) => {
                return Err(candle::Error::Msg(format!(
                    "{OP}: a bias of {}, expected {out}",
                    b.len()
                )));
            }
            None => vec![T::zero(); m * out],
        };
        // `W^T`'s element (k, j) is `W`'s (j, k): the view's strides swapped.
        matmul_into(
            (m, out, inp),
            &mut y,
            View::new(0, out, 1),
            bias.is_some(),
            x,
            View::new(0, inp, 1),
            w,
            View::new(wv.off, wv.cs, wv.rs),
        )?;
        if let Some(mask) = &self.relu {
            relu_dropout_in_place(&mut y, mask.as_ref());
        }
        Ok(y)
    }

    /// The gradients of `x` (`g W`), of `W` (`g^T x`) and of the bias
    /// (`g`'s column sums) from the output's gradient `g`.
    fn backward<T: WithDType>(
        &self,
        x: &[T],
        w: &[T],
        wv: View,
        g: &[T],
    ) -> candle::Result<(Vec<T>, Vec<T>, Vec<T>)> {
        let (m, inp, out) = (self.m, self.inp, self.out);
        let mut dx = vec![T::zero(); m * inp];
        matmul_into(
            (m, inp, out),
            &mut dx,
            View::new(0, inp, 1),
            false,
            g,
            View::new(0, out, 1),
            w,
            wv,
        )?;
        let mut dw = vec![T::zero(); out * inp];
        matmul_into(
            (out, inp, m),
            &mut dw,
            View::new(0, inp, 1),
            false,
            g,
            View::new(0, 1, out),
            x,
            View::new(0, inp, 1),
        )?;
        let mut db = vec![0f64; out];
        for row in g.chunks_exact(out) {
            for (s, v) in db.iter_mut().zip(row) {
                *s += v.to_f64();
            }
        }
        Ok((dx, dw, db.into_iter().map(T::from_f64).collect()))
    }

    /// The backward on tensors: `[dx, dW, db]` (`y` the output).
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<[Tensor; 3]> {
        let (x, grad, y) = (x.contiguous()?, grad.contiguous()?, y.contiguous()?);
        // The weight's whole storage and its view (which may skip columns).
        let (guard, wl) = w.storage_and_layout();
        let wv = weight_view(wl, (self.out, self.inp))?;
        let candle::Storage::Cpu(ws) = &*guard else {
            return Err(candle::Error::Msg(format!("{OP} runs on the CPU only")));
        };
        let dev = x.device();
        Ok(on_float_tensors!(OP, [&x, &grad, &y], T, s => {
            // Through the ReLU and the dropout first, from the output.
            let through = self.relu.as_ref().map(|m| relu_dropout_grad(s[2], s[1], m.as_ref()));
            let g = through.as_deref().unwrap_or(s[1]);
            let (dx, dw, db) = self.backward::<T>(s[0], ws.as_slice::<T>()?, wv, g)?;
            [
                Tensor::from_vec(dx, x.shape(), dev)?,
                Tensor::from_vec(dw, (self.out, self.inp), dev)?,
                Tensor::from_vec(db, self.out, dev)?,
            ]
        }))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let y = on_float!(xs, OP, T => self.forward::<T>(contiguous(xs, xl, OP)?, (ws.as_slice::<T>()?, wl), None)?);
        Ok((y, Shape::from((self.m, self.out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, _] = self.grads(x, w, y, grad)?;
        Ok((Some(dx), Some(dw)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let y = on_float!(xs, OP, T => self.forward::<T>(
            contiguous(xs, xl, OP)?,
            (ws.as_slice::<T>()?, wl),
            Some(contiguous(bs, bl, OP)?),
        )?);
        Ok((y, Shape::from((self.m, self.out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, db] = self.grads(x, w, y, grad)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Whether [`linear_2d`] takes these operands: the CPU, f32 or f64
/// throughout, a non-empty 2-D product.
pub(crate) fn applies(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> bool {
    let sizes = x.dims2().ok().zip(weight.dims2().ok());
    x.device().is_cpu()
        && matches!(x.dtype(), candle::DType::F32 | candle::DType::F64)
        && weight.dtype() == x.dtype()
        && bias.is_none_or(|b| b.dtype() == x.dtype())
        && sizes.is_some_and(|((m, inp), (out, _))| m > 0 && inp > 0 && out > 0)
}

/// `x W^T + b` for `x` `[m, in]` and `weight` `[out, in]` (any strides)
/// as one op on the CPU (f32, f64; see [`applies`]), then `relu`'s ReLU
/// and dropout mask if given.
pub(crate) fn linear_2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    relu: Option<Option<Mask>>,
) -> candle::Result<Tensor> {
    if !applies(x, weight, bias) {
        return Err(candle::Error::Msg(format!(
            "{OP} takes a non-empty product of f32 or f64 on the CPU: {:?} x {:?}",
            x.dims(),
            weight.dims()
        )));
    }
    let (m, inp) = x.dims2()?;
    let out = weight.dim(0)?;
    let op = LinearOp { m, inp, out, relu };
    let x = x.contiguous()?;
    match bias {
        Some(b) => x.apply_op3(weight, &b.contiguous()?, op),
        None => x.apply_op2(weight, op),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};

    use super::linear_2d;
    use crate::cpu::max_abs_diff;

    /// Against candle's product and broadcast addition, in values and in
    /// the gradients of the input, the weight (a column view of a wider
    /// matrix, as `linear_part` takes it) and the bias.
    #[test]
    fn the_fused_linear_equals_candles_in_values_and_gradients() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-4)] {
            for (m, inp, out, start, wide, bias) in [
                (7, 5, 3, 0, 5, true),
                (33, 8, 16, 3, 13, true),
                (1, 1, 1, 0, 1, false),
                (300, 64, 32, 64, 128, true),
                (20, 6, 9, 2, 11, false),
            ] {
                let rand = |d: &[usize]| {
                    Var::from_tensor(
                        &Tensor::rand(-1f64, 1.0, d, dev)
                            .unwrap()
                            .to_dtype(dtype)
                            .unwrap(),
                    )
                    .unwrap()
                };
                let (x, w, b) = (rand(&[m, inp]), rand(&[out, wide]), rand(&[out]));
                let part = w.narrow(1, start, inp).unwrap();
                let bias_t = bias.then(|| b.as_tensor());
                let ours = linear_2d(&x, &part, bias_t, None).unwrap();
                let mut theirs = x.matmul(&part.t().unwrap()).unwrap();
                if bias {
                    theirs = theirs.broadcast_add(b.as_tensor()).unwrap();
                }
                assert!(max_abs_diff(&ours, &theirs) < tol, "{m} {inp} {out}");
                let probe = Tensor::rand(-1f64, 1.0, (m, out), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                let mut vars = vec![&x, &w];
                if bias {
                    vars.push(&b);
                }
                for v in vars {
                    let d = max_abs_diff(gb.get(v).unwrap(), ga.get(v).unwrap());
                    assert!(d < tol, "gradient, {dtype:?} {m} {inp} {out}: {d}");
                }
            }
        }
    }

    /// The FFN's first layer (`nn::linear_relu_dropout`, one op) against
    /// candle's product, addition, ReLU and the mask as a tensor, in
    /// training (dropout) and in evaluation (the ReLU alone).
    #[test]
    fn the_fused_relu_and_dropout_equal_the_composed_ops() {
        use rand_chacha::ChaCha8Rng;
        use rand_chacha::rand_core::SeedableRng;

        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-4)] {
            for (m, inp, out, train) in [(9, 4, 16, true), (70, 8, 32, true), (5, 3, 7, false)] {
                let rand = |d: &[usize]| {
                    let t = Tensor::rand(-1f64, 1.0, d, dev).unwrap();
                    Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap()
                };
                let (x, w, b) = (rand(&[2, m, inp]), rand(&[out, inp]), rand(&[out]));
                let lin =
                    candle_nn::Linear::new(w.as_tensor().clone(), Some(b.as_tensor().clone()));
                let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(3), ChaCha8Rng::seed_from_u64(3));
                let ours = crate::nn::linear_relu_dropout(&lin, &x, 0.3, train.then_some(&mut ra))
                    .unwrap();
                let pre = x
                    .broadcast_matmul(&w.t().unwrap())
                    .unwrap()
                    .broadcast_add(&b)
                    .unwrap();
                let theirs = if train {
                    crate::dropout::tests::composed(&pre, 0.3, true, &mut rb)
                } else {
                    pre.relu().unwrap()
                };
                assert_eq!(ours.dims(), &[2, m, out]);
                assert!(max_abs_diff(&ours, &theirs) < tol, "{dtype:?} {m} {train}");
                let probe = Tensor::rand(-1f64, 1.0, (2, m, out), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                for v in [&x, &w, &b] {
                    let d = max_abs_diff(gb.get(v).unwrap(), ga.get(v).unwrap());
                    assert!(d < tol, "gradient, {dtype:?} {m} {train}: {d}");
                }
            }
        }
    }
}
