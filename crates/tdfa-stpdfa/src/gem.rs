//! Generalised mean pooling as one fused CPU op with its own backward,
//! beside the composition of candle ops that any backend runs.
//!
//! `gem(x)[b, c] = (mean_n max(x[b, n, c], eps)^p)^(1/p)`, differentiable
//! in `x` and in the exponent `p`. The composed form (clamp, log, scale,
//! exp, mean, log, scale, exp) makes eight passes over the `paper` head's
//! `[1, 53568, 256]` tokens; the kernel makes one (two in the backward).

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{View, contiguous, exp_f32, ln_f32, on_float, on_float_tensors};
use crate::error::{Error, Result};
use crate::ffn::two_layer_rows;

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
        let (s0, s1) = rows
            .par_chunks(CHUNK * c)
            .map(|block| {
                let (mut s0, mut s1) = (vec![0.0f64; c], vec![0.0f64; c]);
                T::accumulate(block, eps, p, &mut s0, &mut s1, logs);
                (s0, s1)
            })
            .reduce(
                || (vec![0.0; c], vec![0.0; c]),
                |(mut a0, mut a1), (b0, b1)| {
                    a0.iter_mut().zip(&b0).for_each(|(a, b)| *a += b);
                    a1.iter_mut().zip(&b1).for_each(|(a, b)| *a += b);
                    (a0, a1)
                },
            );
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

fn backward<T: Real>(g: &Gem, x: &[T], grad: &[T], p: f64) -> (Vec<T>, f64) {
    let (b, n, c) = g.dims;
    let nf = n as f64;
    let s = sums(x, g.dims, p, g.eps, true);
    // Per (item, channel): m = mean x^p, out = m^(1/p);
    // d out / d x_i = m^(1/p - 1) x_i^(p - 1) / n where x_i > eps;
    // d out / d p = out (-ln m / p^2 + sum x^p ln x / (n m p)).
    let mut scale = vec![0.0; b * c];
    let mut gp = 0.0;
    for k in 0..b * c {
        let m = s[k][0] / nf;
        let out = (m.ln() / p).exp();
        let gk = grad[k].to_f64();
        scale[k] = gk * (m.ln() * (1.0 / p - 1.0)).exp() / nf;
        gp += gk * out * (-m.ln() / (p * p) + s[k][1] / (nf * m * p));
    }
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

/// The descriptors of inference's head in one pass: per item of `x` `[B,
/// n, C]`, the L2-normalised GeM of `relu(x W1^T + b1) W2^T + b2`
/// (`[B, d]`), without the `[B, n, d]` output or the hidden layer: each
/// rayon task takes [`CHUNK`] rows through both layers (the products on
/// its own thread) into its GeM sums, the blocks [`sums`] takes. `None`
/// where it does not apply (a tensor whose gradient is tracked, another
/// device or dtype, a layer without a bias): the caller composes the ops.
pub(crate) fn gem_of_mlp(
    x: &Tensor,
    (fc1, fc2): (&candle_nn::Linear, &candle_nn::Linear),
    p: &Tensor,
    eps: f64,
) -> Result<Option<Tensor>> {
    let (Some(b1), Some(b2)) = (fc1.bias(), fc2.bias()) else {
        return Ok(None);
    };
    let (w1, w2) = (fc1.weight(), fc2.weight());
    let all = [x, w1, b1, w2, b2, p];
    let dtype = x.dtype();
    if !x.device().is_cpu()
        || !matches!(dtype, DType::F32 | DType::F64)
        || all.iter().any(|t| t.track_op() || t.dtype() != dtype)
    {
        return Ok(None);
    }
    let (b, n, c) = x.dims3()?;
    let (hid, d) = (w1.dim(0)?, w2.dim(0)?);
    if w1.dims() != [hid, c]
        || w2.dims() != [d, hid]
        || b1.elem_count() != hid
        || b2.elem_count() != d
        || p.elem_count() != 1
        || n == 0
    {
        return Err(Error::Mismatch(format!(
            "the head's layers {:?} and {:?} on tokens {:?}",
            w1.dims(),
            w2.dims(),
            x.dims()
        )));
    }
    let c_all: Vec<Tensor> = all
        .iter()
        .map(|t| t.contiguous())
        .collect::<candle::Result<_>>()?;
    let [x, w1, b1, w2, b2, p] = [0, 1, 2, 3, 4, 5].map(|i| &c_all[i]);
    let out = on_float_tensors!("gem_of_mlp", [x, w1, b1, w2, b2, p], T, s => {
        let layers = [(s[1], s[2]), (s[3], s[4])];
        let v = mlp_descriptors::<T>(s[0], (b, n, c), layers, (hid, d), s[5][0].to_f64(), eps)?;
        Tensor::from_vec(v, (b, d), x.device())?
    });
    Ok(Some(out))
}

/// [`gem_of_mlp`]'s kernel on contiguous slices: `layers` are `(W, b)`
/// of `[hid, c]` and `[d, hid]`.
fn mlp_descriptors<T: Real>(
    x: &[T],
    (b, n, c): (usize, usize, usize),
    [(w1, b1), (w2, b2)]: [(&[T], &[T]); 2],
    (hid, d): (usize, usize),
    p: f64,
    eps: f64,
) -> candle::Result<Vec<T>> {
    let mut out = Vec::with_capacity(b * d);
    for rows in x.chunks_exact(n * c) {
        let layers = [(w1, View::new(0, c, 1), b1), (w2, View::new(0, hid, 1), b2)];
        let block = |blk: &[T]| -> candle::Result<Vec<f64>> {
            let y = two_layer_rows(blk, (c, hid, d), layers, 0, None)?;
            let (mut s0, mut s1) = (vec![0.0f64; d], vec![0.0f64; d]);
            T::accumulate(&y, eps, p, &mut s0, &mut s1, false);
            Ok(s0)
        };
        let s0 = rows.par_chunks(CHUNK * c).map(block).try_reduce(
            || vec![0.0; d],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(a, b)| *a += b);
                Ok(a)
            },
        )?;
        let g: Vec<T> = s0
            .iter()
            .map(|s| T::from_f64(((s / n as f64).ln() / p).exp()))
            .collect();
        let norm = g
            .iter()
            .map(|v| v.to_f64() * v.to_f64())
            .sum::<f64>()
            .sqrt();
        out.extend(g.iter().map(|v| T::from_f64(v.to_f64() / norm)));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{D, DType, Device, Tensor, Var};
    use candle_nn::Linear;

    use super::{gem, gem_of_mlp};
    use crate::cpu::max_abs_diff;
    use crate::ffn::mlp;

    /// The one-pass head against the MLP op, the GeM op and the L2
    /// normalisation as tensors, over several blocks of rows and a ragged
    /// last one, in both float types; a tracked input takes the op path.
    #[test]
    fn the_one_pass_head_equals_the_mlp_then_gem() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 2e-6)] {
            for (b, n, c, hid, d) in [(2, 1300, 8, 32, 24), (1, 7, 3, 5, 4)] {
                let rand = |dims: &[usize]| {
                    Tensor::rand(-1f64, 1.0, dims, dev)
                        .unwrap()
                        .to_dtype(dtype)
                        .unwrap()
                };
                let x = rand(&[b, n, c]);
                let fc1 = Linear::new(rand(&[hid, c]), Some(rand(&[hid])));
                let fc2 = Linear::new(rand(&[d, hid]), Some(rand(&[d])));
                let p = Tensor::new(&[2.7f64], dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let ours = gem_of_mlp(&x, (&fc1, &fc2), &p, 1e-6).unwrap().unwrap();
                let g = gem(&mlp(&x, &fc1, &fc2).unwrap(), &p, 1e-6, false).unwrap();
                let norm = g
                    .sqr()
                    .unwrap()
                    .sum_keepdim(D::Minus1)
                    .unwrap()
                    .sqrt()
                    .unwrap();
                let theirs = g.broadcast_div(&norm).unwrap();
                assert_eq!(ours.dims(), &[b, d]);
                let diff = max_abs_diff(&ours, &theirs);
                assert!(diff < tol, "{dtype:?} {n}: {diff}");
                let tracked = Var::from_tensor(&x).unwrap();
                let none = gem_of_mlp(tracked.as_tensor(), (&fc1, &fc2), &p, 1e-6).unwrap();
                assert!(none.is_none());
            }
        }
    }
}
