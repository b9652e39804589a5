//! The last two dimensions of `[B, R, C]` swapped as one CPU op (its
//! backward the same op the other way): maps `[B, C, H W]` to tokens `[B,
//! H W, C]`. candle's strided copy takes an element at a time in the
//! destination's order, reading the source `H W` elements apart; at the
//! `paper` preset's level 0 (3 maps of 64 x 216 x 248) it took 28 ms,
//! here tiles of the destination stay in the cache while they fill.

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float};
use crate::error::Result;

const OP: &str = "transpose";

/// Columns of the source (rows of the destination) a rayon task fills.
const TILE: usize = 64;

struct Transpose {
    b: usize,
    rows: usize,
    cols: usize,
}

/// `dst[b][j][i] = src[b][i][j]` for `src` of items `[rows, cols]`.
fn transpose<T: WithDType>(src: &[T], (rows, cols): (usize, usize)) -> Vec<T> {
    let mut dst = vec![T::zero(); src.len()];
    for (d, s) in dst
        .chunks_exact_mut(rows * cols)
        .zip(src.chunks_exact(rows * cols))
    {
        d.par_chunks_mut(TILE * rows)
            .enumerate()
            .for_each(|(t, d)| {
                let j0 = t * TILE;
                for (i, s) in s.chunks_exact(cols).enumerate() {
                    for (jj, &v) in s[j0..j0 + d.len() / rows].iter().enumerate() {
                        d[jj * rows + i] = v;
                    }
                }
            });
    }
    dst
}

impl CustomOp1 for Transpose {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let dims = (self.rows, self.cols);
        let out = on_float!(s, OP, T => transpose::<T>(contiguous(s, l, OP)?, dims));
        Ok((out, Shape::from((self.b, self.cols, self.rows))))
    }

    fn bwd(&self, _x: &Tensor, _y: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let back = Transpose {
            b: self.b,
            rows: self.cols,
            cols: self.rows,
        };
        Ok(Some(grad.contiguous()?.apply_op1(back)?))
    }
}

/// `x` `[B, R, C]` as `[B, C, R]`, contiguous: the op on the CPU (f32,
/// f64), candle's transpose and copy elsewhere.
pub(crate) fn transpose_last(x: &Tensor) -> Result<Tensor> {
    let (b, rows, cols) = x.dims3()?;
    if x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64) {
        return Ok(x.contiguous()?.apply_op1(Transpose { b, rows, cols })?);
    }
    Ok(x.transpose(1, 2)?.contiguous()?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};

    use super::transpose_last;

    /// Against candle's transpose and copy, in values (exactly) and in
    /// the gradient, at sizes around the tile.
    #[test]
    fn the_tiled_transpose_equals_candles() {
        for dtype in [DType::F32, DType::F64] {
            for (b, rows, cols) in [(2, 3, 130), (1, 64, 64), (3, 1, 1), (1, 5, 7)] {
                let x0 = Tensor::rand(-1f64, 1.0, (b, rows, cols), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let x = Var::from_tensor(&x0).unwrap();
                let ours = transpose_last(x.as_tensor()).unwrap();
                let theirs = x.as_tensor().transpose(1, 2).unwrap().contiguous().unwrap();
                assert_eq!(ours.dims(), &[b, cols, rows]);
                let diff = crate::cpu::max_abs_diff(&ours, &theirs);
                assert!(diff == 0.0, "{dtype:?} {rows} {cols}: {diff}");
                let probe = Tensor::rand(-1f64, 1.0, (b, cols, rows), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward();
                let (ga, gb) = (grads(&ours).unwrap(), grads(&theirs).unwrap());
                let d = crate::cpu::max_abs_diff(ga.get(&x).unwrap(), gb.get(&x).unwrap());
                assert!(d == 0.0, "gradient {dtype:?} {rows} {cols}: {d}");
            }
        }
    }
}
