//! Generalised mean pooling as one fused CPU op with its own backward,
//! beside the composition of candle ops that any backend runs.
//!
//! `gem(x)[b, c] = (mean_n max(x[b, n, c], eps)^p)^(1/p)`, differentiable
//! in `x` and in the exponent `p`. The composed form (clamp, log, scale,
//! exp, mean, log, scale, exp) makes eight passes over the `paper` head's
//! `[1, 53568, 256]` tokens; the kernel makes one (two in the backward).

use candle::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{View, contiguous, exp_f32, ln_f32, on_float, on_float_tensors};
use crate::error::{Error, Result};
use crate::ffn::{grads_by_blocks, mlp, packed, two_layer_grads, two_layer_rows, unpack};

/// Rows of tokens a rayon task sums.
const CHUNK: usize = 512;

struct Gem {
    eps: f64,
    dims: (usize, usize, usize),
}

/// The element types of the kernel. f32 runs on [`ln_f32`] and
/// [`exp_f32`], vectorised (AVX-512 where there is one): `f32::ln` and
/// `f32::exp` are calls, one element at a time. f64 uses the library's.
trait Real: WithDType {
    /// Adds, per channel, `max(x, eps)^p` of every row of `block`
    /// (`[rows, c]`) to `s0`, and with `logs` `max(x, eps)^p ln max(x,
    /// eps)` to `s1`.
    fn accumulate(block: &[Self], eps: f64, p: f64, s0: &mut [f64], s1: &mut [f64], logs: bool);

    /// `out[i] = k[i % c] x[i]^(p - 1)` where `x[i] > eps`, else 0, for
    /// rows of `c = k.len()`.
    fn scaled_pow(x: &[Self], k: &[f64], eps: f64, p: f64, out: &mut [Self]);
}

impl Real for f32 {
    fn accumulate(block: &[f32], eps: f64, p: f64, s0: &mut [f64], s1: &mut [f64], logs: bool) {
        struct Op<'a>(&'a [f32], f32, f32, &'a mut [f64], &'a mut [f64], bool);
        impl pulp::WithSimd for Op<'_> {
            type Output = ();
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                accumulate_f32(self.0, self.1, self.2, self.3, self.4, self.5);
            }
        }
        pulp::Arch::new().dispatch(Op(block, eps as f32, p as f32, s0, s1, logs));
    }

    fn scaled_pow(x: &[f32], k: &[f64], eps: f64, p: f64, out: &mut [f32]) {
        struct Op<'a>(&'a [f32], &'a [f32], f32, f32, &'a mut [f32]);
        impl pulp::WithSimd for Op<'_> {
            type Output = ();
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                scaled_pow_f32(self.0, self.1, self.2, self.3, self.4);
            }
        }
        let k: Vec<f32> = k.iter().map(|&v| v as f32).collect();
        pulp::Arch::new().dispatch(Op(x, &k, eps as f32, (p - 1.0) as f32, out));
    }
}

/// [`Real::accumulate`] for f32, inlined into the dispatched code: the
/// terms of [`ROW_GROUP`] rows summed in f32, each group's sums added to
/// the f64 totals (the sums with logs of a `tiny` training head's 5 x
/// 13 392 x 256 tokens, a one-off timing: 27 ms with an f64 addition an
/// element, 16-18 ms so).
#[inline(always)]
fn accumulate_f32(block: &[f32], eps: f32, p: f32, s0: &mut [f64], s1: &mut [f64], logs: bool) {
    let c = s0.len();
    let (mut t0, mut t1) = (vec![0f32; c], vec![0f32; c]);
    for group in block.chunks(ROW_GROUP * c) {
        t0.iter_mut().for_each(|t| *t = 0.0);
        t1.iter_mut().for_each(|t| *t = 0.0);
        for row in group.chunks_exact(c) {
            if logs {
                for ((a, b), &v) in t0.iter_mut().zip(t1.iter_mut()).zip(row) {
                    let l = ln_f32(v.max(eps));
                    let e = exp_f32(p * l);
                    *a += e;
                    *b += e * l;
                }
            } else {
                for (a, &v) in t0.iter_mut().zip(row) {
                    *a += exp_f32(p * ln_f32(v.max(eps)));
                }
            }
        }
        s0.iter_mut()
            .zip(&t0)
            .for_each(|(s, &t)| *s += f64::from(t));
        if logs {
            s1.iter_mut()
                .zip(&t1)
                .for_each(|(s, &t)| *s += f64::from(t));
        }
    }
}

/// Rows whose f32 terms [`accumulate_f32`] sums before the f64 totals
/// (a relative error of at most about `16 x 2^-24` on a group's sum).
const ROW_GROUP: usize = 16;

/// [`Real::scaled_pow`] for f32 with `pm1 = p - 1`, inlined into the
/// dispatched code.
#[inline(always)]
fn scaled_pow_f32(x: &[f32], k: &[f32], eps: f32, pm1: f32, out: &mut [f32]) {
    for (o, xs) in out.chunks_exact_mut(k.len()).zip(x.chunks_exact(k.len())) {
        for ((o, &v), &k) in o.iter_mut().zip(xs).zip(k) {
            let e = k * exp_f32(pm1 * ln_f32(v.max(eps)));
            *o = if v > eps { e } else { 0.0 };
        }
    }
}

impl Real for f64 {
    fn accumulate(block: &[f64], eps: f64, p: f64, s0: &mut [f64], s1: &mut [f64], logs: bool) {
        for row in block.chunks_exact(s0.len()) {
            for ((a, b), &v) in s0.iter_mut().zip(s1.iter_mut()).zip(row) {
                let l = v.max(eps).ln();
                let e = (p * l).exp();
                *a += e;
                if logs {
                    *b += e * l;
                }
            }
        }
    }

    fn scaled_pow(x: &[f64], k: &[f64], eps: f64, p: f64, out: &mut [f64]) {
        for (o, xs) in out.chunks_exact_mut(k.len()).zip(x.chunks_exact(k.len())) {
            for ((o, &v), &k) in o.iter_mut().zip(xs).zip(k) {
                if v > eps {
                    *o = k * v.powf(p - 1.0);
                }
            }
        }
    }
}

/// Two blocks' sums of `x^p` and `x^p ln x` added.
fn add_sums([mut a0, mut a1]: [Vec<f64>; 2], [b0, b1]: [Vec<f64>; 2]) -> [Vec<f64>; 2] {
    a0.iter_mut().zip(&b0).for_each(|(a, b)| *a += b);
    a1.iter_mut().zip(&b1).for_each(|(a, b)| *a += b);
    [a0, a1]
}

/// Per (item, channel), the sums of `x^p` and of `x^p ln x` over the rows.
fn sums<T: Real>(
    x: &[T],
    (b, n, c): (usize, usize, usize),
    p: f64,
    eps: f64,
    logs: bool,
) -> Vec<[f64; 2]> {
    let mut out = vec![[0.0; 2]; b * c];
    for (item, acc) in out.chunks_mut(c).enumerate() {
        let rows = &x[item * n * c..(item + 1) * n * c];
        let [s0, s1] = rows
            .par_chunks(CHUNK * c)
            .map(|block| {
                let (mut s0, mut s1) = (vec![0.0f64; c], vec![0.0f64; c]);
                T::accumulate(block, eps, p, &mut s0, &mut s1, logs);
                [s0, s1]
            })
            .reduce(|| [vec![0.0; c], vec![0.0; c]], add_sums);
        for ((a, s0), s1) in acc.iter_mut().zip(s0).zip(s1) {
            *a = [s0, s1];
        }
    }
    out
}

fn forward<T: Real>(g: &Gem, x: &[T], p: f64) -> Vec<T> {
    let n = g.dims.1 as f64;
    sums(x, g.dims, p, g.eps, false)
        .iter()
        .map(|s| T::from_f64(((s[0] / n).ln() / p).exp()))
        .collect()
}

impl CustomOp2 for Gem {
    fn name(&self) -> &'static str {
        "gem"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let (b, _, c) = self.dims;
        let out = on_float!(s1, "gem", T => {
            let p = contiguous::<T>(s2, l2, "gem")?[0].to_f64();
            forward(self, contiguous::<T>(s1, l1, "gem")?, p)
        });
        Ok((out, Shape::from((b, c))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (gx, gp) = on_float_tensors!("gem", [x, p, &grad], T, s => {
            let (gx, gp) = backward::<T>(self, s[0], s[2], s[1][0].to_f64());
            (
                Tensor::from_vec(gx, x.shape(), x.device())?,
                Tensor::from_vec(vec![T::from_f64(gp)], 1, x.device())?,
            )
        });
        Ok((Some(gx), Some(gp.reshape(p.shape())?)))
    }
}

/// From the sums of `x^p` and `x^p ln x` over `n` rows per (item,
/// channel) and the output's gradient: the factor `k` of each (item,
/// channel) in `d/dx = k x^(p - 1)` (where `x > eps`), and the exponent's
/// gradient.
fn scales<T: WithDType>(s: &[[f64; 2]], grad: &[T], n: usize, p: f64) -> (Vec<f64>, f64) {
    let nf = n as f64;
    // Per (item, channel): m = mean x^p, out = m^(1/p);
    // d out / d x_i = m^(1/p - 1) x_i^(p - 1) / n where x_i > eps;
    // d out / d p = out (-ln m / p^2 + sum x^p ln x / (n m p)).
    let mut gp = 0.0;
    let scale = s
        .iter()
        .zip(grad)
        .map(|(s, g)| {
            let m = s[0] / nf;
            let out = (m.ln() / p).exp();
            let gk = g.to_f64();
            gp += gk * out * (-m.ln() / (p * p) + s[1] / (nf * m * p));
            gk * (m.ln() * (1.0 / p - 1.0)).exp() / nf
        })
        .collect();
    (scale, gp)
}

fn backward<T: Real>(g: &Gem, x: &[T], grad: &[T], p: f64) -> (Vec<T>, f64) {
    let (_, n, c) = g.dims;
    let (scale, gp) = scales(&sums(x, g.dims, p, g.eps, true), grad, n, p);
    let mut gx = vec![T::zero(); x.len()];
    for (item, (gx, xs)) in gx.chunks_mut(n * c).zip(x.chunks(n * c)).enumerate() {
        let k = &scale[item * c..(item + 1) * c];
        gx.par_chunks_mut(CHUNK * c)
            .zip(xs.par_chunks(CHUNK * c))
            .for_each(|(gx, xs)| T::scaled_pow(xs, k, g.eps, p, gx));
    }
    (gx, gp)
}

/// GeM over the tokens `[B, n, C]` with exponent `p` (a one-element
/// tensor): `[B, C]`. The fused kernel on the CPU (f32, f64), the composed
/// ops elsewhere or when `composed` is set (the reference).
pub fn gem(tokens: &Tensor, p: &Tensor, eps: f64, composed: bool) -> Result<Tensor> {
    let dims = tokens.dims3()?;
    if p.elem_count() != 1 || p.dtype() != tokens.dtype() {
        return Err(Error::Mismatch(format!(
            "GeM's exponent {:?} {:?} for tokens {:?}",
            p.dims(),
            p.dtype(),
            tokens.dtype()
        )));
    }
    let fast =
        !composed && tokens.device().is_cpu() && matches!(tokens.dtype(), DType::F32 | DType::F64);
    if fast {
        return Ok(tokens
            .contiguous()?
            .apply_op2(&p.contiguous()?, Gem { eps, dims })?);
    }
    let logs = tokens.clamp(eps, f64::INFINITY)?.log()?;
    let pooled = logs.broadcast_mul(p)?.exp()?.mean(1)?;
    Ok(pooled.log()?.broadcast_div(p)?.exp()?)
}

const MLP_GEM: &str = "mlp-gem";

/// GeM of the head's MLP, `gem(relu(x W1^T + b1) W2^T + b2)`, as one op.
/// The forward takes [`CHUNK`] rows a rayon task through both layers into
/// the task's GeM sums; in inference nothing else is kept, in training the
/// MLP's output is kept (not its hidden layer). The backward goes block
/// by block (`ffn.rs`'s [`grads_by_blocks`]): GeM's gradient of a block
/// of the kept output, then the MLP's gradients with the block's hidden
/// layer recomputed. Composed (the MLP op, then [`gem`]), GeM's backward
/// read the whole output twice and wrote its gradient, the MLP op's
/// backward read that gradient, and candle accumulated it through a zero
/// tensor of its size (each 68 MB in a `tiny` training step). Inputs:
/// `x` `[B, n, C]`, `p1 = [W1 | b1]`, and `p2` the flattened `[W2 | b2]`
/// with GeM's exponent appended.
struct MlpGem {
    dims: (usize, usize, usize),
    hid: usize,
    d: usize,
    eps: f64,
    /// Whether a gradient is tracked: the forward then also sums `x^p ln
    /// x` and keeps its sums for the backward.
    logs: bool,
    /// With `logs`: the forward's sums, and the MLP's output `[B n, d]`
    /// (which GeM's gradient needs; the hidden layer is recomputed).
    kept: std::sync::Mutex<Kept>,
}

/// What [`MlpGem`]'s forward keeps for the backward: the sums per (item,
/// channel) and the MLP's output.
type Kept = Option<(Vec<[f64; 2]>, CpuStorage)>;

impl MlpGem {
    /// The two layers' weight views and biases.
    fn layers<T: WithDType>(&self, p1: &[T], p2: &[T]) -> ((View, Vec<T>), (View, Vec<T>)) {
        let c = self.dims.2;
        (unpack(p1, self.hid, c), unpack(p2, self.d, self.hid))
    }

    fn forward<T: Real>(&self, x: &[T], p1: &[T], p2: &[T]) -> candle::Result<Vec<T>> {
        let ((b, n, c), (hid, d)) = (self.dims, (self.hid, self.d));
        let p = p2[p2.len() - 1].to_f64();
        let ((v1, b1), (v2, b2)) = self.layers(p1, p2);
        let layers = [(p1, v1, &b1[..]), (p2, v2, &b2[..])];
        // In training the output is kept; in inference each block's is
        // dropped once summed.
        let mut y_all = vec![T::zero(); if self.logs { b * n * d } else { 0 }];
        let mut sums = Vec::with_capacity(b * d);
        let block = |blk: &[T], keep: Option<&mut [T]>| -> candle::Result<[Vec<f64>; 2]> {
            let y = two_layer_rows(blk, (c, hid, d), layers, 0, None)?;
            let (mut s0, mut s1) = (vec![0.0f64; d], vec![0.0f64; d]);
            T::accumulate(&y, self.eps, p, &mut s0, &mut s1, self.logs);
            if let Some(keep) = keep {
                keep.copy_from_slice(&y);
            }
            Ok([s0, s1])
        };
        let zero = || [vec![0.0; d], vec![0.0; d]];
        let add = |a, b| Ok(add_sums(a, b));
        for (item, rows) in x.chunks_exact(n * c).enumerate() {
            let blocks = rows.par_chunks(CHUNK * c);
            let [s0, s1] = if self.logs {
                let keep = &mut y_all[item * n * d..(item + 1) * n * d];
                blocks
                    .zip(keep.par_chunks_mut(CHUNK * d))
                    .map(|(blk, keep)| block(blk, Some(keep)))
                    .try_reduce(zero, add)?
            } else {
                blocks.map(|blk| block(blk, None)).try_reduce(zero, add)?
            };
            sums.extend(s0.into_iter().zip(s1).map(|(a, b)| [a, b]));
        }
        let out: Vec<T> = sums
            .iter()
            .map(|s| T::from_f64(((s[0] / n as f64).ln() / p).exp()))
            .collect();
        if self.logs {
            *self.lock()? = Some((sums, T::to_cpu_storage_owned(y_all)));
        }
        Ok(out)
    }

    fn lock(&self) -> candle::Result<std::sync::MutexGuard<'_, Kept>> {
        self.kept
            .lock()
            .map_err(|_| candle::Error::Msg(format!("{MLP_GEM}: a poisoned lock")))
    }

    /// `[dx, dp1, dp2]` by [`grads_by_blocks`] over all rows: GeM's
    /// gradient of each block of the kept output (scaled by its item's
    /// factors), then the MLP's gradients there.
    fn backward<T: Real>(
        &self,
        x: &[T],
        p1: &[T],
        p2: &[T],
        grad: &[T],
    ) -> candle::Result<[Vec<T>; 3]> {
        let ((b, n, c), (hid, d)) = (self.dims, (self.hid, self.d));
        let p = p2[p2.len() - 1].to_f64();
        // Held through the backward, so that another backward of the same
        // graph finds it too.
        let kept = self.lock()?;
        let Some((sums, y)) = kept.as_ref().filter(|(s, _)| s.len() == grad.len()) else {
            return Err(candle::Error::Msg(format!(
                "{MLP_GEM}: a backward without its forward"
            )));
        };
        let y = y.as_slice::<T>()?;
        let (scale, gp) = scales(sums, grad, n, p);
        let ((v1, b1), (v2, b2)) = self.layers(p1, p2);
        let layers = [(p1, v1, &b1[..]), (p2, v2, &b2[..])];
        let [dx, dp1, mut dp2] = grads_by_blocks(b * n, c, |first, rows| {
            let xb = &x[first * c..(first + rows) * c];
            let mut gy = vec![T::zero(); rows * d];
            // The rows of each item the block holds, with its factors.
            let mut r = first;
            while r < first + rows {
                let item = r / n;
                let end = ((item + 1) * n).min(first + rows);
                let k = &scale[item * d..(item + 1) * d];
                T::scaled_pow(
                    &y[r * d..end * d],
                    k,
                    self.eps,
                    p,
                    &mut gy[(r - first) * d..(end - first) * d],
                );
                r = end;
            }
            two_layer_grads(xb, (c, hid, d), layers, &gy, (0, None), None)
        })?;
        dp2.push(T::from_f64(gp));
        Ok([dx, dp1, dp2])
    }
}

impl CustomOp3 for MlpGem {
    fn name(&self) -> &'static str {
        MLP_GEM
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let out = on_float!(xs, MLP_GEM, T => self.forward::<T>(
            contiguous(xs, xl, MLP_GEM)?,
            contiguous(s1, l1, MLP_GEM)?,
            contiguous(s2, l2, MLP_GEM)?,
        )?);
        Ok((out, Shape::from((self.dims.0, self.d))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p1: &Tensor,
        p2: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dev = x.device();
        let [dx, dp1, dp2] = on_float_tensors!(MLP_GEM, [x, p1, p2, &grad], T, s => {
            let [dx, dp1, dp2] = self.backward::<T>(s[0], s[1], s[2], s[3])?;
            [
                Tensor::from_vec(dx, x.shape(), dev)?,
                Tensor::from_vec(dp1, p1.shape(), dev)?,
                Tensor::from_vec(dp2, p2.shape(), dev)?,
            ]
        });
        Ok((Some(dx), Some(dp1), Some(dp2)))
    }
}

/// GeM (exponent `p`, a one-element tensor) over the tokens of the head's
/// MLP `fc2(relu(fc1(x)))` for `x` `[B, n, C]`: `[B, d]`. One op on the
/// CPU (f32, f64), [`MlpGem`]; candle's ops (the MLP op, then [`gem`])
/// elsewhere.
pub(crate) fn gem_of_mlp(
    x: &Tensor,
    (fc1, fc2): (&candle_nn::Linear, &candle_nn::Linear),
    p: &Tensor,
    eps: f64,
) -> Result<Tensor> {
    let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
    if !cpu || p.dtype() != x.dtype() {
        return gem(&mlp(x, fc1, fc2)?, p, eps, false);
    }
    let (b, n, c) = x.dims3()?;
    let (hid, d) = (fc1.weight().dim(0)?, fc2.weight().dim(0)?);
    if fc1.weight().dims() != [hid, c]
        || fc2.weight().dims() != [d, hid]
        || p.elem_count() != 1
        || n == 0
    {
        return Err(Error::Mismatch(format!(
            "the head's layers {:?} and {:?} on tokens {:?}",
            fc1.weight().dims(),
            fc2.weight().dims(),
            x.dims()
        )));
    }
    let p2 = Tensor::cat(&[&packed(fc2)?.flatten_all()?, &p.flatten_all()?], 0)?;
    let logs = [x, fc1.weight(), fc2.weight(), p]
        .iter()
        .any(|t| t.track_op())
        || fc1.bias().is_some_and(Tensor::track_op)
        || fc2.bias().is_some_and(Tensor::track_op);
    let op = MlpGem {
        dims: (b, n, c),
        hid,
        d,
        eps,
        logs,
        kept: std::sync::Mutex::new(None),
    };
    Ok(x.contiguous()?.apply_op3(&packed(fc1)?, &p2, op)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};
    use candle_nn::Linear;

    use super::{gem, gem_of_mlp};
    use crate::cpu::{max_abs_diff, max_rel_diff};
    use crate::ffn::mlp;

    /// The one-op head against the MLP op then the GeM op (each tested
    /// against candle's ops) in values and in the gradients of the
    /// tokens, both layers and the exponent, over several blocks of rows,
    /// the block-by-block backward (n >= 4096) and a ragged last block.
    #[test]
    fn the_one_op_head_equals_the_mlp_then_gem() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
            for (b, n, c, hid, d) in [(2, 1300, 8, 32, 24), (1, 7, 3, 5, 4), (2, 4200, 3, 6, 5)] {
                let rand = |dims: &[usize]| {
                    let t = Tensor::rand(-1f64, 1.0, dims, dev).unwrap();
                    Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap()
                };
                let x = rand(&[b, n, c]);
                let (w1, b1, w2, b2) = (rand(&[hid, c]), rand(&[hid]), rand(&[d, hid]), rand(&[d]));
                let fc1 = Linear::new(w1.as_tensor().clone(), Some(b1.as_tensor().clone()));
                let fc2 = Linear::new(w2.as_tensor().clone(), Some(b2.as_tensor().clone()));
                let p0 = Tensor::new(&[2.7f64], dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let p = Var::from_tensor(&p0).unwrap();
                let ours = gem_of_mlp(&x, (&fc1, &fc2), &p, 1e-6).unwrap();
                let theirs = gem(&mlp(&x, &fc1, &fc2).unwrap(), &p, 1e-6, false).unwrap();
                assert_eq!(ours.dims(), &[b, d]);
                let diff = max_abs_diff(&ours, &theirs);
                assert!(diff < tol, "{dtype:?} {n}: {diff}");
                let probe = Tensor::rand(-1f64, 1.0, (b, d), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                for (name, v) in [
                    ("x", &x),
                    ("w1", &w1),
                    ("b1", &b1),
                    ("w2", &w2),
                    ("b2", &b2),
                    ("p", &p),
                ] {
                    let diff = max_rel_diff(gb.get(v).unwrap(), ga.get(v).unwrap(), 1e-3);
                    assert!(diff < tol, "gradient of {name}, {dtype:?} {n}: {diff}");
                }
            }
        }
    }
}
