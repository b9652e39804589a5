//! Generalised mean pooling as one fused CPU op with its own backward,
//! beside the composition of candle ops that any backend runs.
//!
//! `gem(x)[b, c] = (mean_n max(x[b, n, c], eps)^p)^(1/p)`, differentiable
//! in `x` and in the exponent `p`. The composed form (clamp, log, scale,
//! exp, mean, log, scale, exp) makes eight passes over the `paper` head's
//! `[1, 53568, 256]` tokens; the kernel makes one (two in the backward).

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Storage, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::contiguous;
use crate::error::{Error, Result};

/// Rows of tokens a rayon task sums.
const CHUNK: usize = 512;

struct Gem {
    eps: f64,
    dims: (usize, usize, usize),
}

/// `ln max(v, eps)` and `max(v, eps)^p` in the element's own precision
/// (the sums are f64): f32's `ln` and `exp` are about twice f64's speed.
trait Real: WithDType {
    fn ln_pow(self, eps: f64, p: f64) -> (f64, f64);
}

impl Real for f32 {
    #[inline]
    fn ln_pow(self, eps: f64, p: f64) -> (f64, f64) {
        let l = self.max(eps as f32).ln();
        (f64::from(l), f64::from((p as f32 * l).exp()))
    }
}

impl Real for f64 {
    #[inline]
    fn ln_pow(self, eps: f64, p: f64) -> (f64, f64) {
        let l = self.max(eps).ln();
        (l, (p * l).exp())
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
        let partial = rows
            .par_chunks(CHUNK * c)
            .map(|block| {
                let mut s = vec![[0.0f64; 2]; c];
                for row in block.chunks(c) {
                    for (s, &v) in s.iter_mut().zip(row) {
                        let (l, e) = v.ln_pow(eps, p);
                        s[0] += e;
                        if logs {
                            s[1] += e * l;
                        }
                    }
                }
                s
            })
            .reduce(
                || vec![[0.0; 2]; c],
                |mut a, b| {
                    for (a, b) in a.iter_mut().zip(&b) {
                        a[0] += b[0];
                        a[1] += b[1];
                    }
                    a
                },
            );
        acc.copy_from_slice(&partial);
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
        let out = match s1 {
            CpuStorage::F32(_) => {
                let p = f64::from(contiguous::<f32>(s2, l2, "gem")?[0]);
                CpuStorage::F32(forward(self, contiguous::<f32>(s1, l1, "gem")?, p))
            }
            CpuStorage::F64(_) => {
                let p = contiguous::<f64>(s2, l2, "gem")?[0];
                CpuStorage::F64(forward(self, contiguous::<f64>(s1, l1, "gem")?, p))
            }
            _ => return Err(candle::Error::Msg("gem takes f32 or f64".into())),
        };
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
        let (sx, lx) = x.storage_and_layout();
        let (sp, lp) = p.storage_and_layout();
        let (sg, lg) = grad.storage_and_layout();
        let (Storage::Cpu(sx), Storage::Cpu(sp), Storage::Cpu(sg)) = (&*sx, &*sp, &*sg) else {
            return Err(candle::Error::Msg("gem backward on the CPU only".into()));
        };
        macro_rules! run {
            ($t:ty) => {{
                let (xs, gs) = (
                    contiguous::<$t>(sx, lx, "gem")?,
                    contiguous::<$t>(sg, lg, "gem")?,
                );
                let p = contiguous::<$t>(sp, lp, "gem")?[0].to_f64();
                let (gx, gp) = backward(self, xs, gs, p);
                (
                    Tensor::from_vec(gx, x.shape(), x.device())?,
                    Tensor::from_vec(vec![<$t>::from_f64(gp)], 1, x.device())?,
                )
            }};
        }
        let (gx, gp) = match x.dtype() {
            DType::F32 => run!(f32),
            DType::F64 => run!(f64),
            _ => return Err(candle::Error::Msg("gem takes f32 or f64".into())),
        };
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
    gx.par_chunks_mut(c)
        .zip(x.par_chunks(c))
        .enumerate()
        .for_each(|(row, (gx, xs))| {
            let item = row / n;
            for ((o, &v), &k) in gx.iter_mut().zip(xs).zip(&scale[item * c..(item + 1) * c]) {
                if v.to_f64() > g.eps {
                    // x^(p - 1) = x^p / x.
                    let (_, e) = v.ln_pow(g.eps, p);
                    *o = T::from_f64(k * e / v.to_f64());
                }
            }
        });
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
