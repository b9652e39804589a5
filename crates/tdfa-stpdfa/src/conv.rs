//! A 2-D convolution as im2col and one matrix product, with im2col and
//! its adjoint col2im as a pair of custom ops (each the other's backward),
//! so that the gradients are matmul's.
//!
//! Two reasons beside candle's `conv2d`: speed (candle's runs at about a
//! quarter of its matmul's rate here, CANDLE-NOTES.md) and a backward
//! that is right for every size: candle 0.11.1 derives the input
//! gradient's output padding from the height alone, so a stride-2 conv on
//! a map whose height and width differ in parity (6 x 5, say) fails its
//! backward with a shape error. Off the CPU the module uses candle's.

use std::sync::Arc;

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::cpu::contiguous;
use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    padding: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(
        dims: (usize, usize, usize, usize),
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (n, c, h, w) = dims;
        if h + 2 * padding < k || w + 2 * padding < k || stride == 0 {
            return Err(Error::Mismatch(format!(
                "a {k}x{k} kernel with stride {stride}, padding {padding} on {h} x {w}"
            )));
        }
        Ok(Self {
            n,
            c,
            h,
            w,
            k,
            stride,
            padding,
            ho: (h + 2 * padding - k) / stride + 1,
            wo: (w + 2 * padding - k) / stride + 1,
        })
    }

    /// Output rows `oi` whose tap `ki` lands on an input row, and that row
    /// for the first of them: `oi * stride + ki - padding` in `[0, h)`.
    #[inline]
    fn valid(&self, tap: usize, len_in: usize, len_out: usize) -> (usize, usize) {
        // o * s + tap >= padding  and  o * s + tap < len_in + padding
        let lo = if tap >= self.padding {
            0
        } else {
            (self.padding - tap).div_ceil(self.stride)
        };
        let hi = if len_in + self.padding > tap {
            (len_in + self.padding - tap)
                .div_ceil(self.stride)
                .min(len_out)
        } else {
            0
        };
        (lo, hi.max(lo))
    }
}

fn im2col<T: WithDType>(g: &Geometry, x: &[T]) -> Vec<T> {
    let (kk, plane_out) = (g.k * g.k, g.ho * g.wo);
    let mut cols = vec![T::zero(); g.n * g.c * kk * plane_out];
    cols.par_chunks_mut(kk * plane_out)
        .enumerate()
        .for_each(|(nc, dst)| {
            let src = &x[nc * g.h * g.w..(nc + 1) * g.h * g.w];
            for ki in 0..g.k {
                let (r_lo, r_hi) = g.valid(ki, g.h, g.ho);
                for kj in 0..g.k {
                    let (c_lo, c_hi) = g.valid(kj, g.w, g.wo);
                    let row =
                        &mut dst[(ki * g.k + kj) * plane_out..(ki * g.k + kj + 1) * plane_out];
                    for oi in r_lo..r_hi {
                        let ii = oi * g.stride + ki - g.padding;
                        let out = &mut row[oi * g.wo..(oi + 1) * g.wo];
                        let inp = &src[ii * g.w..(ii + 1) * g.w];
                        if g.stride == 1 {
                            let j0 = c_lo + kj - g.padding;
                            out[c_lo..c_hi].copy_from_slice(&inp[j0..j0 + (c_hi - c_lo)]);
                        } else {
                            for oj in c_lo..c_hi {
                                out[oj] = inp[oj * g.stride + kj - g.padding];
                            }
                        }
                    }
                }
            }
        });
    cols
}

fn col2im<T: WithDType>(g: &Geometry, cols: &[T]) -> Vec<T> {
    let (kk, plane_out) = (g.k * g.k, g.ho * g.wo);
    let mut x = vec![T::zero(); g.n * g.c * g.h * g.w];
    x.par_chunks_mut(g.h * g.w)
        .enumerate()
        .for_each(|(nc, dst)| {
            let src = &cols[nc * kk * plane_out..(nc + 1) * kk * plane_out];
            for ki in 0..g.k {
                let (r_lo, r_hi) = g.valid(ki, g.h, g.ho);
                for kj in 0..g.k {
                    let (c_lo, c_hi) = g.valid(kj, g.w, g.wo);
                    let row = &src[(ki * g.k + kj) * plane_out..(ki * g.k + kj + 1) * plane_out];
                    for oi in r_lo..r_hi {
                        let ii = oi * g.stride + ki - g.padding;
                        let inp = &row[oi * g.wo..(oi + 1) * g.wo];
                        let out = &mut dst[ii * g.w..(ii + 1) * g.w];
                        for oj in c_lo..c_hi {
                            out[oj * g.stride + kj - g.padding] += inp[oj];
                        }
                    }
                }
            }
        });
    x
}

fn run(
    name: &'static str,
    s: &CpuStorage,
    l: &Layout,
    f32: impl Fn(&[f32]) -> Vec<f32>,
    f64: impl Fn(&[f64]) -> Vec<f64>,
) -> candle::Result<CpuStorage> {
    match s {
        CpuStorage::F32(_) => Ok(CpuStorage::F32(f32(contiguous(s, l, name)?))),
        CpuStorage::F64(_) => Ok(CpuStorage::F64(f64(contiguous(s, l, name)?))),
        _ => Err(candle::Error::Msg(format!("{name} takes f32 or f64"))),
    }
}

/// `[N, C, H, W]` to `[N, C k k, Ho Wo]`.
struct Im2Col(Arc<Geometry>);
/// `[N, C k k, Ho Wo]` to `[N, C, H, W]`, summing overlaps.
struct Col2Im(Arc<Geometry>);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let g = &*self.0;
        let out = run(self.name(), s, l, |v| im2col(g, v), |v| im2col(g, v))?;
        Ok((out, Shape::from((g.n, g.c * g.k * g.k, g.ho * g.wo))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Col2Im(self.0.clone()))?))
    }
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let g = &*self.0;
        let out = run(self.name(), s, l, |v| col2im(g, v), |v| col2im(g, v))?;
        Ok((out, Shape::from((g.n, g.c, g.h, g.w))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Im2Col(self.0.clone()))?))
    }
}

/// A square convolution without bias, `weight` `[C_out, C_in, k, k]`
/// (candle's layout and name, Kaiming-normal initialised).
#[derive(Debug, Clone)]
pub struct Conv {
    weight: Tensor,
    k: usize,
    stride: usize,
    padding: usize,
}

impl Conv {
    /// A `k x k` convolution from `inp` to `out` channels.
    pub fn new(
        inp: usize,
        out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder<'_>,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out, inp, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        Ok(Self {
            weight,
            k,
            stride,
            padding,
        })
    }

    /// The convolution of `x` `[N, C_in, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_affine(x, None)
    }

    /// The convolution followed by a per-output-channel `scale` and
    /// `shift` (`[C_out]` each), folded into the weights and one addition:
    /// a BatchNorm in evaluation mode costs one pass instead of four.
    pub fn forward_affine(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
        let g = Geometry::new(x.dims4()?, self.k, self.stride, self.padding)?;
        let cout = self.weight.dim(0)?;
        let weight = match affine {
            Some((scale, _)) => self
                .weight
                .broadcast_mul(&scale.reshape((cout, 1, 1, 1))?)?,
            None => self.weight.clone(),
        };
        let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
        if !cpu {
            let y = x.conv2d(&weight, self.padding, self.stride, 1, 1)?;
            return Ok(match affine {
                Some((_, shift)) => y.broadcast_add(&shift.reshape((1, cout, 1, 1))?)?,
                None => y,
            });
        }
        let cols = x.contiguous()?.apply_op1(Im2Col(Arc::new(g)))?;
        let y = weight
            .reshape((cout, g.c * g.k * g.k))?
            .broadcast_matmul(&cols)?;
        let y = match affine {
            Some((_, shift)) => y.broadcast_add(&shift.reshape((1, cout, 1))?)?,
            None => y,
        };
        Ok(y.reshape((g.n, cout, g.ho, g.wo))?)
    }

    /// The same convolution through candle's `conv2d` (the reference).
    pub fn forward_candle(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?)
    }
}
