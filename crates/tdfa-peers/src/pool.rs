//! Max-pooling with the right gradient. candle 0.11.1's `max_pool2d`
//! backward multiplies the output gradient by the *share* of the window
//! that holds the maximum (`grad * avg_pool(mask)`) where it should divide
//! by the count: a unique maximum of a 2 x 2 window gets a quarter of its
//! gradient, and a window of equal values (an empty stretch of a sparse
//! radar image after a ReLU with a positive bias) gives every one of its
//! cells the whole gradient. Four 2 x 1 pools left SeqOT*'s first layer
//! with a sixteenth of its gradient where a point was and the full one
//! where none was, measured by finite differences
//! (`tests/peers/pool.rs`). [`max_pool2d`] is PyTorch's: each output's
//! gradient goes to its window's first maximum, whole.

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use rayon::prelude::*;
use tdfa_stpdfa::kernel::{contiguous, float_slices};

use crate::error::{Error, Result};

const OP: &str = "tdfa-peers-max-pool2d";

/// A non-overlapping `(kh, kw)` max-pool of `[N, C, H, W]` (stride equal
/// to the kernel; a remainder of rows or columns is dropped, as candle's
/// and PyTorch's defaults do).
struct MaxPool {
    kernel: (usize, usize),
    dims: [usize; 4],
}

impl MaxPool {
    fn out_hw(&self) -> (usize, usize) {
        let [_, _, h, w] = self.dims;
        (h / self.kernel.0, w / self.kernel.1)
    }

    /// Each output's window's maximum, plane by plane (`[N C, oh ow]`):
    /// the value at [`Self::argmax`], in one pass.
    fn maxima(&self, x: &[f32]) -> Vec<f32> {
        let [_, _, h, w] = self.dims;
        let (kh, kw) = self.kernel;
        let (oh, ow) = self.out_hw();
        let mut out = vec![0f32; x.len() / (h * w).max(1) * oh * ow];
        if oh * ow == 0 {
            return out;
        }
        out.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(out, plane)| {
                for (i, row) in out.chunks_mut(ow).enumerate() {
                    let rows = &plane[i * kh * w..(i * kh + kh) * w];
                    for (j, slot) in row.iter_mut().enumerate() {
                        // Row-major over the window, `>`: the value of
                        // `argmax`'s first maximum.
                        let mut best = rows[j * kw];
                        for r in rows.chunks_exact(w) {
                            for &v in &r[j * kw..j * kw + kw] {
                                if v > best {
                                    best = v;
                                }
                            }
                        }
                        *slot = best;
                    }
                }
            });
        out
    }

    /// The index within a plane of the first maximum of each output's
    /// window, plane by plane (`[N C, oh ow]`).
    fn argmax(&self, x: &[f32]) -> Vec<u32> {
        let [_, _, h, w] = self.dims;
        let (kh, kw) = self.kernel;
        let (oh, ow) = self.out_hw();
        let mut at = vec![0u32; x.len() / (h * w).max(1) * oh * ow];
        if oh * ow == 0 {
            return at;
        }
        at.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(at, plane)| {
                for (o, slot) in at.iter_mut().enumerate() {
                    let (i0, j0) = ((o / ow) * kh, (o % ow) * kw);
                    let mut best = i0 * w + j0;
                    for i in i0..i0 + kh {
                        for j in j0..j0 + kw {
                            // `>`: the first of equal values wins; a NaN
                            // anywhere but first never does.
                            if plane[i * w + j] > plane[best] {
                                best = i * w + j;
                            }
                        }
                    }
                    *slot = best as u32;
                }
            });
        at
    }
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let x = contiguous::<f32>(s, l, OP)?;
        let (oh, ow) = self.out_hw();
        let [n, c, _, _] = self.dims;
        Ok((CpuStorage::F32(self.maxima(x)), Shape::from((n, c, oh, ow))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        let guards = [arg, &grad].map(|t| t.storage_and_layout());
        let slices = float_slices::<f32, _>(&guards, OP)?;
        let [x, g] = slices.as_slice() else {
            return Err(candle::Error::Msg(format!("{OP}: two tensors")));
        };
        let [_, _, h, w] = self.dims;
        let (oh, ow) = self.out_hw();
        let at = self.argmax(x);
        let mut gx = vec![0f32; x.len()];
        if oh * ow > 0 {
            gx.par_chunks_mut(h * w)
                .zip(at.par_chunks(oh * ow).zip(g.par_chunks(oh * ow)))
                .for_each(|(gx, (at, g))| {
                    // Windows do not overlap: each input has one output.
                    for (&a, &v) in at.iter().zip(g) {
                        gx[a as usize] = v;
                    }
                });
        }
        Ok(Some(Tensor::from_vec(gx, arg.shape(), arg.device())?))
    }
}

/// The `(kh, kw)` max-pool of `x` `[N, C, H, W]` (f32, CPU) with stride
/// `(kh, kw)`: `[N, C, H / kh, W / kw]`, the values of candle's
/// `max_pool2d_with_stride` and the gradient of PyTorch's (each output's
/// to its window's first maximum).
pub fn max_pool2d(x: &Tensor, (kh, kw): (usize, usize)) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if kh == 0 || kw == 0 {
        return Err(Error::Mismatch(format!("a max-pool of {kh} x {kw}")));
    }
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return Err(Error::Mismatch(format!(
            "the max-pool runs on the CPU in f32, not {:?} {:?}",
            x.device(),
            x.dtype()
        )));
    }
    let op = MaxPool {
        kernel: (kh, kw),
        dims: [n, c, h, w],
    };
    Ok(x.contiguous()?.apply_op1(op)?)
}
