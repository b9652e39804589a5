//! A linear layer on the CPU as one op: `y = x W^T + b` by one `gemm`
//! call onto rows that already hold the bias, with its own backward. The
//! bias may be an addend of several rows, repeated over blocks of the
//! output's rows: `y = x W^T + A` for a tensor `A` (a projection's other
//! column block, computed once for several frames).
//!
//! candle-nn's `Linear` is a product and then a broadcast addition: two
//! passes, and two outputs of the full size that the autograd graph keeps
//! (the product's only as the addition's input). Here the graph keeps the
//! one output. The weight may be a view of columns of a wider matrix (a
//! linear of a concatenation applied block by block, [`crate::nn`]'s
//! `linear_part`): `gemm` reads it in place, and its gradient has the
//! view's shape.

use candle::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{View, contiguous, matmul_into, on_float, on_float_tensors};

const OP: &str = "linear";

/// `[m, in] x [out, in]^T (+ [rows, out], repeated over the `m / rows`
/// blocks of rows; a bias is `rows = 1`).
struct LinearOp {
    m: usize,
    inp: usize,
    out: usize,
    rows: usize,
    /// The output's shape: the input's with `out` last.
    shape: Shape,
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

/// `x W^T` for `x` `[m, inp]` (contiguous) and `W` `[out, inp]` (any
/// view `wv` into `w`), onto `bias` (`rows` rows of `out`, repeated over
/// the `m / rows` blocks of rows) when given: the forward of the linear op
/// and of the FFN's layers.
pub(crate) fn product<T: WithDType>(
    x: &[T],
    (m, inp, out): (usize, usize, usize),
    (w, wv): (&[T], View),
    bias: Option<(&[T], usize)>,
) -> candle::Result<Vec<T>> {
    let mut y = match bias {
        Some((b, rows)) if b.len() == rows * out && rows > 0 && m.is_multiple_of(rows) => {
            b.repeat(m / rows)
        }
        Some((b, _)) => {
            return Err(candle::Error::Msg(format!(
                "{OP}: an addend of {} for {m} rows of {out}",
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
    Ok(y)
}

/// The gradients of [`product`] from the output's gradient `g`: of `x`
/// (`g W`, onto `dx_onto` when given: a residual's gradient), of `W` (`g^T
/// x`, `[out, inp]`) and of the bias or addend (`g`'s blocks of `rows`
/// rows summed).
pub(crate) fn product_grads<T: WithDType>(
    x: &[T],
    (m, inp, out): (usize, usize, usize),
    (w, wv): (&[T], View),
    g: &[T],
    (rows, dx_onto): (usize, Option<&[T]>),
) -> candle::Result<(Vec<T>, Vec<T>, Vec<T>)> {
    let mut dx = match dx_onto {
        Some(d) => d.to_vec(),
        None => vec![T::zero(); m * inp],
    };
    matmul_into(
        (m, inp, out),
        &mut dx,
        View::new(0, inp, 1),
        dx_onto.is_some(),
        g,
        View::new(0, out, 1),
        w,
        wv,
    )?;
    Ok((
        dx,
        weight_grad(x, g, (m, inp, out))?,
        block_sums(g, rows * out),
    ))
}

/// Rows of a weight gradient's product a rayon task sums.
const DW_ROWS: usize = 8192;

/// `g^T x` (`[out, inp]`) for `g` `[m, out]` and `x` `[m, inp]`. Over
/// many rows, blocks of [`DW_ROWS`] rows are products of their own in
/// rayon tasks, summed in order (so the result does not depend on the
/// threads): one product with an inner dimension of `m` ran at 150-185
/// GFLOP/s here, the blocks at 235-245 (the head's second layer in
/// `tiny` training, `m` = 66 960, one-off timings).
fn weight_grad<T: WithDType>(
    x: &[T],
    g: &[T],
    (m, inp, out): (usize, usize, usize),
) -> candle::Result<Vec<T>> {
    let block = |first: usize, rows: usize| -> candle::Result<Vec<T>> {
        let mut dw = vec![T::zero(); out * inp];
        matmul_into(
            (out, inp, rows),
            &mut dw,
            View::new(0, inp, 1),
            false,
            &g[first * out..(first + rows) * out],
            View::new(0, 1, out),
            &x[first * inp..(first + rows) * inp],
            View::new(0, inp, 1),
        )?;
        Ok(dw)
    };
    if m < 2 * DW_ROWS {
        return block(0, m);
    }
    let parts = (0..m.div_ceil(DW_ROWS))
        .into_par_iter()
        .map(|b| block(b * DW_ROWS, DW_ROWS.min(m - b * DW_ROWS)))
        .collect::<candle::Result<Vec<_>>>()?;
    let mut parts = parts.into_iter();
    let mut dw = parts.next().unwrap_or_else(|| vec![T::zero(); out * inp]);
    for p in parts {
        dw.iter_mut().zip(&p).for_each(|(a, &b)| *a += b);
    }
    Ok(dw)
}

/// The sum of `g`'s consecutive blocks of `len`, in f64, over rayon tasks.
fn block_sums<T: WithDType>(g: &[T], len: usize) -> Vec<T> {
    /// Blocks per rayon task.
    const BLOCKS: usize = 1024;
    let add = |mut a: Vec<f64>, b: Vec<f64>| {
        a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        a
    };
    let sums = g
        .par_chunks(BLOCKS * len.max(1))
        .map(|chunk| {
            let mut s = vec![0f64; len];
            for block in chunk.chunks_exact(len.max(1)) {
                for (s, v) in s.iter_mut().zip(block) {
                    *s += v.to_f64();
                }
            }
            s
        })
        .reduce(|| vec![0f64; len], add);
    sums.into_iter().map(T::from_f64).collect()
}

impl LinearOp {
    /// The backward on tensors: `[dx, dW, db]`, `db` shaped as `b` (the
    /// bias or addend; `None`: a bias of `out`).
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        grad: &Tensor,
    ) -> candle::Result<[Tensor; 3]> {
        let (x, grad) = (x.contiguous()?, grad.contiguous()?);
        // The weight's whole storage and its view (which may skip columns).
        let (guard, wl) = w.storage_and_layout();
        let wv = weight_view(wl, (self.out, self.inp))?;
        let candle::Storage::Cpu(ws) = &*guard else {
            return Err(candle::Error::Msg(format!("{OP} runs on the CPU only")));
        };
        let dev = x.device();
        Ok(on_float_tensors!(OP, [&x, &grad], T, s => {
            let sizes = (self.m, self.inp, self.out);
            let (dx, dw, db) =
                product_grads::<T>(s[0], sizes, (ws.as_slice::<T>()?, wv), s[1], (self.rows, None))?;
            [
                Tensor::from_vec(dx, x.shape(), dev)?,
                Tensor::from_vec(dw, (self.out, self.inp), dev)?,
                match b {
                    Some(b) => Tensor::from_vec(db, b.shape(), dev)?,
                    None => Tensor::from_vec(db, self.out, dev)?,
                },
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
        let wv = weight_view(wl, (self.out, self.inp))?;
        let sizes = (self.m, self.inp, self.out);
        let y = on_float!(xs, OP, T => product::<T>(contiguous(xs, xl, OP)?, sizes, (ws.as_slice::<T>()?, wv), None)?);
        Ok((y, self.shape.clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, _] = self.grads(x, w, None, grad)?;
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
        let wv = weight_view(wl, (self.out, self.inp))?;
        let sizes = (self.m, self.inp, self.out);
        let y = on_float!(xs, OP, T => product::<T>(
            contiguous(xs, xl, OP)?,
            sizes,
            (ws.as_slice::<T>()?, wv),
            Some((contiguous(bs, bl, OP)?, self.rows)),
        )?);
        Ok((y, self.shape.clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let [dx, dw, db] = self.grads(x, w, Some(b), grad)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Whether [`linear_nd`] takes these operands: the CPU, f32 or f64
/// throughout, a non-empty product.
pub(crate) fn applies(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> bool {
    let inp = x.dims().last().copied().unwrap_or(0);
    x.device().is_cpu()
        && matches!(x.dtype(), candle::DType::F32 | candle::DType::F64)
        && weight.dtype() == x.dtype()
        && bias.is_none_or(|b| b.dtype() == x.dtype())
        && x.rank() >= 2
        && x.elem_count() > 0
        && weight
            .dims2()
            .is_ok_and(|(out, w_in)| out > 0 && w_in == inp)
}

/// `x W^T + b` on the last dimension of `x` `[.., in]` (its other
/// dimensions the rows; no reshape node in the graph) and `weight` `[out,
/// in]` (any strides) as one op on the CPU (f32, f64; see [`applies`]);
/// `bias` is `[out]` or an addend of `rows` rows of `out` (any shape that
/// ends in `out`) repeated over the `m / rows` blocks of rows.
pub(crate) fn linear_nd(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
) -> candle::Result<Tensor> {
    if !applies(x, weight, bias) {
        return Err(candle::Error::Msg(format!(
            "{OP} takes a non-empty product of f32 or f64 on the CPU: {:?} x {:?}",
            x.dims(),
            weight.dims()
        )));
    }
    let inp = x.dim(candle::D::Minus1)?;
    let m = x.elem_count() / inp;
    let out = weight.dim(0)?;
    let rows = bias.map_or(1, |b| b.elem_count() / out);
    if bias.is_some_and(|b| b.dim(candle::D::Minus1).ok() != Some(out) || !m.is_multiple_of(rows)) {
        return Err(candle::Error::Msg(format!(
            "{OP}: an addend of {:?} for {m} rows of {out}",
            bias.map(|b| b.dims().to_vec())
        )));
    }
    let mut shape = x.dims().to_vec();
    if let Some(last) = shape.last_mut() {
        *last = out;
    }
    let op = LinearOp {
        m,
        inp,
        out,
        rows,
        shape: Shape::from(shape),
    };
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

    use super::linear_nd;
    use crate::cpu::{max_abs_diff, max_rel_diff};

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
                // The weight gradient in blocks of rows.
                (2 * 8192 + 77, 3, 4, 1, 5, true),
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
                let ours = linear_nd(&x, &part, bias_t).unwrap();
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
                    // Relative to the gradient's size (sums over all rows).
                    let d = max_rel_diff(gb.get(v).unwrap(), ga.get(v).unwrap(), 1.0);
                    assert!(d < tol, "gradient, {dtype:?} {m} {inp} {out}: {d}");
                }
            }
        }
    }

    /// An addend of several rows repeated over blocks of the output (the
    /// attention's advanced queries: `Q`'s block once for every older
    /// frame) against candle's product and broadcast addition.
    #[test]
    fn an_addend_repeated_over_blocks_equals_the_broadcast_sum() {
        let dev = &Device::Cpu;
        for (groups, rows, inp, out) in [(1, 6, 4, 3), (3, 5, 8, 16), (2, 1, 3, 2)] {
            let rand =
                |d: &[usize]| Var::from_tensor(&Tensor::rand(-1f64, 1.0, d, dev).unwrap()).unwrap();
            let (x, w, a) = (
                rand(&[groups * rows, inp]),
                rand(&[out, inp]),
                rand(&[rows, out]),
            );
            let ours = linear_nd(&x, &w, Some(&a)).unwrap();
            let theirs = x
                .matmul(&w.t().unwrap())
                .unwrap()
                .reshape((groups, rows, out))
                .unwrap()
                .broadcast_add(&a)
                .unwrap()
                .reshape((groups * rows, out))
                .unwrap();
            assert!(max_abs_diff(&ours, &theirs) < 1e-12);
            let probe = Tensor::rand(-1f64, 1.0, (groups * rows, out), dev).unwrap();
            let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
            let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
            for v in [&x, &w, &a] {
                let d = max_abs_diff(gb.get(v).unwrap(), ga.get(v).unwrap());
                assert!(d < 1e-12, "gradient, {groups} x {rows}: {d}");
            }
        }
        // Rows that do not divide the output's are an error.
        let (x, w) = (
            Tensor::ones((5, 2), DType::F64, dev).unwrap(),
            Tensor::ones((3, 2), DType::F64, dev).unwrap(),
        );
        assert!(
            linear_nd(
                &x,
                &w,
                Some(&Tensor::ones((2, 3), DType::F64, dev).unwrap())
            )
            .is_err()
        );
    }
}
