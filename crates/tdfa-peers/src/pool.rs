//! Max-pooling with the right gradient. candle 0.11.1's `max_pool2d`
//! backward multiplies the output gradient by the *share* of the window
//! that holds the maximum (`grad * avg_pool(mask)`) where it should divide
//! by the count: a unique maximum of a 2 x 2 window gets a quarter of its
//! gradient, and a window of equal values (an empty stretch of a sparse
//! radar image after a ReLU with a positive bias) gives every one of its
//! cells the whole gradient (`tests/peers/pool.rs` pins both, 2 x 1). Through
//! SeqOT*'s four 2 x 1 pools its first layer's gradient was 1/16 of the
//! finite difference, and AutoPlace*'s about 1/250 through five 2 x 2
//! ones (the models' finite-difference tests, run against candle's
//! pool). [`max_pool2d`] is PyTorch's: each output's gradient goes to its
//! window's first maximum, whole. The workspace's `clippy.toml` refuses
//! candle's.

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

    /// `pick(plane, k)` for each output, `k` the index within its plane
    /// of the output's window's first maximum, plane by plane (`[N C, oh
    /// ow]`): the forward picks the value, the backward the index.
    fn per_window<T, F>(&self, x: &[f32], pick: F) -> Vec<T>
    where
        T: Copy + Default + Send,
        F: Fn(&[f32], usize) -> T + Sync,
    {
        let [n, c, h, w] = self.dims;
        let (kh, kw) = self.kernel;
        let (oh, ow) = self.out_hw();
        let mut out = vec![T::default(); n * c * oh * ow];
        if out.is_empty() {
            return out;
        }
        out.par_chunks_mut(oh * ow)
            .zip(x.par_chunks(h * w))
            .for_each(|(out, plane)| {
                for (o, slot) in out.iter_mut().enumerate() {
                    let (i0, j0) = ((o / ow) * kh, (o % ow) * kw);
                    let mut best = i0 * w + j0;
                    for i in i0..i0 + kh {
                        for k in i * w + j0..i * w + j0 + kw {
                            // `>`: the first of equal values wins; a NaN
                            // anywhere but first never does.
                            if plane[k] > plane[best] {
                                best = k;
                            }
                        }
                    }
                    *slot = pick(plane, best);
                }
            });
        out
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
        let maxima = self.per_window(x, |plane, k| plane[k]);
        Ok((CpuStorage::F32(maxima), Shape::from((n, c, oh, ow))))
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
        let at = self.per_window(x, |_, k| k as u32);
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
