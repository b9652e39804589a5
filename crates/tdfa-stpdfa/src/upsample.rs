//! Bilinear upsampling of tokens (`[B, h w, c]` on an `h x w` grid) as one
//! CPU op with its own backward: the DFA layers' `Upsample(A_{l+1})`.
//!
//! Composed ([`crate::upsample_bilinear`] between `from_tokens` and
//! `to_tokens`) it is two layout copies and two matrix products, four
//! results that the autograd graph keeps; here one, read and written in
//! the tokens' layout. Each output cell is four taps (PyTorch's
//! `align_corners = False`, as the composed form).

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{axpy, contiguous, on_float, on_float_tensors};
use crate::error::{Error, Result};
use crate::nn::{from_tokens, resample_taps, to_tokens, upsample_bilinear};

const OP: &str = "upsample-tokens";

struct Upsample {
    b: usize,
    c: usize,
    from: (usize, usize),
    to: (usize, usize),
    rows: Vec<(usize, usize, f64)>,
    cols: Vec<(usize, usize, f64)>,
}

/// The four taps of a 2-D cell from its row's and column's.
fn taps2(
    (r0, r1, fr): (usize, usize, f64),
    (c0, c1, fc): (usize, usize, f64),
) -> [(usize, usize, f64); 4] {
    [
        (r0, c0, (1.0 - fr) * (1.0 - fc)),
        (r0, c1, (1.0 - fr) * fc),
        (r1, c0, fr * (1.0 - fc)),
        (r1, c1, fr * fc),
    ]
}

impl Upsample {
    fn forward<T: WithDType>(&self, x: &[T]) -> Vec<T> {
        let ((hi, wi), (h, w), c) = (self.from, self.to, self.c);
        let mut out = vec![T::zero(); self.b * h * w * c];
        out.par_chunks_mut(w * c).enumerate().for_each(|(by, row)| {
            let (b, y) = (by / h, by % h);
            let item = &x[b * hi * wi * c..(b + 1) * hi * wi * c];
            for (xo, o) in row.chunks_exact_mut(c).enumerate() {
                for (r, col, k) in taps2(self.rows[y], self.cols[xo]) {
                    let at = (r * wi + col) * c;
                    axpy(o, T::from_f64(k), &item[at..at + c]);
                }
            }
        });
        out
    }

    /// The input's gradient: one task an (item, input row), gathering from
    /// the output rows that read that row.
    fn backward<T: WithDType>(&self, g: &[T]) -> Vec<T> {
        let ((hi, wi), (h, w), c) = (self.from, self.to, self.c);
        // For each input row, the output rows reading it and their weights.
        let mut readers: Vec<Vec<(usize, f64)>> = vec![Vec::new(); hi];
        for (y, &(r0, r1, f)) in self.rows.iter().enumerate() {
            readers[r0].push((y, 1.0 - f));
            readers[r1].push((y, f));
        }
        let mut dx = vec![T::zero(); self.b * hi * wi * c];
        dx.par_chunks_mut(wi * c).enumerate().for_each(|(br, row)| {
            let (b, r) = (br / hi, br % hi);
            for &(y, wy) in &readers[r] {
                let grow = &g[(b * h + y) * w * c..(b * h + y + 1) * w * c];
                for (xo, &(c0, c1, fc)) in self.cols.iter().enumerate() {
                    let go = &grow[xo * c..(xo + 1) * c];
                    axpy(
                        &mut row[c0 * c..(c0 + 1) * c],
                        T::from_f64(wy * (1.0 - fc)),
                        go,
                    );
                    axpy(&mut row[c1 * c..(c1 + 1) * c], T::from_f64(wy * fc), go);
                }
            }
        });
        dx
    }
}

impl CustomOp1 for Upsample {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let out = on_float!(s, OP, T => self.forward::<T>(contiguous(s, l, OP)?));
        Ok((out, Shape::from((self.b, self.to.0 * self.to.1, self.c))))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        let dx = on_float_tensors!(OP, [&grad], T, s => {
            Tensor::from_vec(self.backward::<T>(s[0]), x.shape(), x.device())?
        });
        Ok(Some(dx))
    }
}

/// Tokens `[B, hi wi, c]` on an `hi x wi` grid, bilinearly resized to `[B,
/// h w, c]` on `h x w` (the op on the CPU, f32 and f64; the composed
/// [`upsample_bilinear`] elsewhere).
pub(crate) fn upsample_tokens(
    x: &Tensor,
    (hi, wi): (usize, usize),
    (h, w): (usize, usize),
) -> Result<Tensor> {
    let (b, n, c) = x.dims3()?;
    if n != hi * wi || hi == 0 || wi == 0 {
        return Err(Error::Mismatch(format!("{n} tokens on a {hi} x {wi} grid")));
    }
    if !(x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64)) {
        return to_tokens(&upsample_bilinear(&from_tokens(x, hi, wi)?, h, w)?);
    }
    let op = Upsample {
        b,
        c,
        from: (hi, wi),
        to: (h, w),
        rows: resample_taps(hi, h),
        cols: resample_taps(wi, w),
    };
    Ok(x.contiguous()?.apply_op1(op)?)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};

    use super::upsample_tokens;
    use crate::cpu::max_abs_diff;
    use crate::nn::{from_tokens, to_tokens, upsample_bilinear};

    #[test]
    fn the_token_upsample_equals_the_composed_one_in_values_and_gradients() {
        let dev = &Device::Cpu;
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            for (b, c, from, to) in [
                (2, 3, (4, 5), (8, 10)),
                (1, 4, (3, 5), (7, 9)),
                (3, 2, (1, 1), (2, 3)),
                (1, 8, (27, 31), (54, 62)),
            ] {
                let x0 = Tensor::rand(-1f64, 1.0, (b, from.0 * from.1, c), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let (xa, xb) = (
                    Var::from_tensor(&x0).unwrap(),
                    Var::from_tensor(&x0).unwrap(),
                );
                let ours = upsample_tokens(&xa, from, to).unwrap();
                let map = from_tokens(&xb, from.0, from.1).unwrap();
                let theirs = to_tokens(&upsample_bilinear(&map, to.0, to.1).unwrap()).unwrap();
                assert_eq!(ours.dims(), theirs.dims());
                assert!(
                    max_abs_diff(&ours, &theirs) < tol,
                    "{dtype:?} {from:?} {to:?}"
                );
                let probe = Tensor::rand(-1f64, 1.0, ours.shape(), dev)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grad = |y: &Tensor, v: &Var| {
                    let g = (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                    g.get(v.as_tensor()).unwrap().clone()
                };
                let d = max_abs_diff(&grad(&ours, &xa), &grad(&theirs, &xb));
                assert!(d < tol, "gradient {dtype:?} {from:?} {to:?}: {d}");
            }
        }
        let x = Tensor::zeros((1, 7, 2), DType::F32, dev).unwrap();
        assert!(upsample_tokens(&x, (2, 3), (4, 6)).is_err());
    }
}
