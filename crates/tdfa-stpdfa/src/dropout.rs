//! Inverted dropout as one CPU op whose mask is kept as bits, and the
//! mask's ReLU-and-dropout kernels for the FFN's hidden layer
//! (`ffn.rs`).
//!
//! The composed form (`x * mask`) keeps a mask tensor of `x`'s size in the
//! graph, and candle's backward of the product computes the mask's
//! gradient too and keeps it to the end (the mask is an untracked leaf):
//! with the FFN's dropouts at level 0 that was gigabytes a training step.
//! Here the graph keeps the output and one bit an element.

use candle::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::Rng;
use rayon::prelude::*;

use crate::cpu::{contiguous, on_float, on_float_tensors};
use crate::error::Result;

const OP: &str = "dropout";

/// Elements per rayon task (a multiple of 64: whole mask words).
const CHUNK: usize = 1 << 16;

/// Mask words a rayon task draws (65 536 elements).
const DRAW_WORDS: usize = 1024;

/// A drawn keep mask and its scale.
pub(crate) struct Mask {
    /// Bit `i % 64` of word `i / 64`: element `i` is kept.
    keep: Vec<u64>,
    /// `1 / (1 - p)`.
    scale: f64,
}

impl Mask {
    /// The mask of `n` elements for dropout probability `p`, one
    /// `next_u32` of `rng` an element in order (kept when it falls below
    /// `(1 - p) 2^32`).
    ///
    /// Element `i` takes the stream's word `start + i`, so rayon tasks
    /// draw blocks of [`DRAW_WORDS`] mask words each from a copy of `rng`
    /// set to their first element's word, and `rng` is left past the last:
    /// the mask and the stream after it are the sequential draw's whatever
    /// the thread count (tested).
    pub(crate) fn draw(n: usize, p: f32, rng: &mut ChaCha8Rng) -> Self {
        let keep = 1.0 - f64::from(p);
        let threshold = (keep * 4_294_967_296.0) as u64;
        let mut words = vec![0u64; n.div_ceil(64)];
        let (start, base) = (rng.get_word_pos(), rng.clone());
        words
            .par_chunks_mut(DRAW_WORDS)
            .enumerate()
            .for_each(|(k, ws)| {
                let first = k * DRAW_WORDS * 64;
                let mut r = base.clone();
                r.set_word_pos(start + first as u128);
                for (j, w) in ws.iter_mut().enumerate() {
                    let bits = (n - first - j * 64).min(64);
                    for b in 0..bits {
                        if u64::from(r.next_u32()) < threshold {
                            *w |= 1 << b;
                        }
                    }
                }
            });
        rng.set_word_pos(start + n as u128);
        Self {
            keep: words,
            scale: 1.0 / keep,
        }
    }

    /// Element `i`'s factor: the scale where kept, else 0.
    pub(crate) fn factor<T: WithDType>(&self, i: usize) -> T {
        if self.kept(i) {
            T::from_f64(self.scale)
        } else {
            T::zero()
        }
    }

    fn kept(&self, i: usize) -> bool {
        self.keep
            .get(i / 64)
            .is_some_and(|w| (w >> (i % 64)) & 1 == 1)
    }

    /// `relu(x) * mask` (or `x * mask`) composed from candle's ops, with
    /// the mask as a tensor: the path off the CPU.
    pub(crate) fn apply_composed(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        let factors: Vec<f32> = (0..x.elem_count())
            .map(|i| if self.kept(i) { self.scale as f32 } else { 0.0 })
            .collect();
        let factors = Tensor::from_vec(factors, x.shape(), x.device())?.to_dtype(x.dtype())?;
        let x = if relu { x.relu()? } else { x.clone() };
        Ok(x.mul(&factors)?)
    }
}

/// `y = dropout(relu(y))` in place, or the ReLU alone without a mask, for
/// the mask's elements `at..` (a block of rows of a larger layer): on the
/// calling thread inside a rayon task (one block of many), else in
/// [`CHUNK`]-element tasks (a whole layer), as `cpu::matmul_into` splits.
pub(crate) fn relu_dropout_at<T: WithDType>(y: &mut [T], mask: Option<&Mask>, at: usize) {
    if y.len() > CHUNK && rayon::current_thread_index().is_none() {
        y.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, y)| relu_dropout_at(y, mask, at + c * CHUNK));
        return;
    }
    let scale = T::from_f64(mask.map_or(1.0, |m| m.scale));
    for (k, y) in y.iter_mut().enumerate() {
        let kept = mask.is_none_or(|m| m.kept(at + k));
        // A select, not a conditional store, so that it vectorises.
        *y = if *y > T::zero() && kept {
            *y * scale
        } else {
            T::zero()
        };
    }
}

/// The input gradient of [`relu_dropout_at`] from its output `y`,
/// in place of the output's gradient `g`: an element passed (`y > 0`)
/// exactly when its input was positive and it was kept, so the mask itself
/// is not needed.
pub(crate) fn relu_dropout_grad<T: WithDType>(y: &[T], g: &mut [T], mask: Option<&Mask>) {
    let scale = T::from_f64(mask.map_or(1.0, |m| m.scale));
    g.par_chunks_mut(CHUNK)
        .zip(y.par_chunks(CHUNK))
        .for_each(|(g, y)| {
            for (g, &y) in g.iter_mut().zip(y) {
                *g = if y > T::zero() { *g * scale } else { T::zero() };
            }
        });
}

struct Dropout(Mask);

impl Dropout {
    /// `x` (the input, or the output's gradient) times the mask's factors
    /// (`scale` where kept, else 0), onto `residual` if given.
    fn apply<T: WithDType>(&self, x: &[T], residual: Option<&[T]>) -> Vec<T> {
        let scale = T::from_f64(self.0.scale);
        let mut out = match residual {
            Some(r) => r.to_vec(),
            None => vec![T::zero(); x.len()],
        };
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .enumerate()
            .for_each(|(c, (out, x))| {
                for (k, (o, &x)) in out.iter_mut().zip(x).enumerate() {
                    if self.0.kept(c * CHUNK + k) {
                        *o += x * scale;
                    }
                }
            });
        out
    }

    fn input_grad(&self, x: &Tensor, grad: &Tensor) -> candle::Result<Tensor> {
        let grad = grad.contiguous()?;
        if grad.elem_count() != x.elem_count() {
            return Err(candle::Error::Msg(format!(
                "{OP}: a gradient of {:?} for an input of {:?}",
                grad.dims(),
                x.dims()
            )));
        }
        Ok(on_float_tensors!(OP, [&grad], T, s => {
            Tensor::from_vec(self.apply::<T>(s[0], None), x.shape(), x.device())?
        }))
    }
}

impl CustomOp1 for Dropout {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let out = on_float!(s, OP, T => self.apply::<T>(contiguous(s, l, OP)?, None));
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        Ok(Some(self.input_grad(x, grad)?))
    }
}

/// Dropout onto a residual: `residual + dropout(x)`.
impl CustomOp2 for Dropout {
    fn name(&self) -> &'static str {
        OP
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            return Err(candle::Error::Msg(format!(
                "{OP}: a residual of {:?} for an input of {:?}",
                l2.dims(),
                l1.dims()
            )));
        }
        let out = on_float!(s1, OP, T => self.apply::<T>(
            contiguous(s1, l1, OP)?,
            Some(contiguous(s2, l2, OP)?),
        ));
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _residual: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(self.input_grad(x, grad)?), Some(grad.clone())))
    }
}

/// Inverted dropout of `x` with probability `p`, the mask drawn from
/// `rng` (candle's own dropout draws from an unseedable thread-local
/// generator, which would make training irreproducible); the identity
/// without an `rng` (evaluation) or with `p = 0`. On the CPU (f32, f64)
/// one op whose mask is bits; elsewhere the product with a mask tensor,
/// from the same draws.
pub fn dropout(x: &Tensor, p: f32, rng: Option<&mut ChaCha8Rng>) -> Result<Tensor> {
    masked(x, None, p, rng)
}

/// `residual + dropout(x)` (a residual block's sum), as [`dropout`] and
/// from the same draws; on the CPU one op, so that the graph keeps the
/// sum alone.
pub(crate) fn dropout_add(
    x: &Tensor,
    residual: &Tensor,
    p: f32,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Tensor> {
    masked(x, Some(residual), p, rng)
}

fn masked(
    x: &Tensor,
    residual: Option<&Tensor>,
    p: f32,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Tensor> {
    let rng = match rng {
        Some(rng) if p > 0.0 => rng,
        _ => {
            return Ok(match residual {
                Some(r) => (x + r)?,
                None => x.clone(),
            });
        }
    };
    let mask = Mask::draw(x.elem_count(), p, rng);
    if !(x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64)) {
        let y = mask.apply_composed(x, false)?;
        return Ok(match residual {
            Some(r) => (y + r)?,
            None => y,
        });
    }
    let x = x.contiguous()?;
    Ok(match residual {
        Some(r) => x.apply_op2(&r.contiguous()?, Dropout(mask))?,
        None => x.apply_op1(Dropout(mask))?,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor, Var};
    use rand_chacha::ChaCha8Rng;
    use rand_chacha::rand_core::{Rng, SeedableRng};

    use super::{Mask, dropout, dropout_add};
    use crate::cpu::max_abs_diff;

    /// The blocks drawn in parallel give the sequential draw's mask, over
    /// several blocks and a ragged last word, and leave the stream where
    /// the sequential draw does.
    #[test]
    fn the_parallel_draw_equals_the_sequential_one() {
        let n = 3 * 65_536 + 1_001;
        let (mut a, mut b) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
        a.next_u32();
        b.next_u32();
        let mask = Mask::draw(n, 0.3, &mut a);
        let threshold = ((1.0 - f64::from(0.3f32)) * 4_294_967_296.0) as u64;
        for i in 0..n {
            assert_eq!(
                mask.kept(i),
                u64::from(b.next_u32()) < threshold,
                "element {i}"
            );
        }
        assert!(!mask.kept(n) && mask.keep.len() == n.div_ceil(64));
        assert_eq!(a.next_u32(), b.next_u32());
    }

    /// The composed form: `relu(x)` (or `x`) times the mask as a tensor,
    /// from the same draws as the op's.
    pub(crate) fn composed(x: &Tensor, p: f32, relu: bool, rng: &mut ChaCha8Rng) -> Tensor {
        let keep = 1.0 - f64::from(p);
        let threshold = (keep * 4_294_967_296.0) as u64;
        let mask: Vec<f64> = (0..x.elem_count())
            .map(|_| {
                if u64::from(rng.next_u32()) < threshold {
                    1.0 / keep
                } else {
                    0.0
                }
            })
            .collect();
        let mask = Tensor::from_vec(mask, x.shape(), x.device())
            .unwrap()
            .to_dtype(x.dtype())
            .unwrap();
        let x = if relu { x.relu().unwrap() } else { x.clone() };
        x.mul(&mask).unwrap()
    }

    #[test]
    fn the_bit_mask_op_equals_the_composed_dropout_in_values_and_gradients() {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-6)] {
            // Sizes around the mask's words and the rayon chunks.
            for (n, p) in [
                (1, 0.5),
                (63, 0.1),
                (64, 0.3),
                (65, 0.9),
                ((1 << 16) + 7, 0.1),
                (3 * (1 << 16), 0.25),
            ] {
                let x0 = Tensor::rand(-1f64, 1.0, (n,), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let (a, b) = (
                    Var::from_tensor(&x0).unwrap(),
                    Var::from_tensor(&x0).unwrap(),
                );
                let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(7), ChaCha8Rng::seed_from_u64(7));
                let ours = dropout(a.as_tensor(), p, Some(&mut ra)).unwrap();
                let theirs = composed(b.as_tensor(), p, false, &mut rb);
                assert!(max_abs_diff(&ours, &theirs) < tol, "{dtype:?} {n}");
                // Both generators moved on by the same draws.
                assert_eq!(ra.next_u64(), rb.next_u64());
                let probe = Tensor::rand(-1f64, 1.0, (n,), &Device::Cpu)
                    .unwrap()
                    .to_dtype(dtype)
                    .unwrap();
                let grad = |y: &Tensor, v: &Var| {
                    let g = (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
                    g.get(v.as_tensor()).unwrap().clone()
                };
                let d = max_abs_diff(&grad(&ours, &a), &grad(&theirs, &b));
                assert!(d < tol, "gradient {dtype:?} {n}: {d}");
                // Onto a residual: the same mask, and the residual's
                // gradient the output's.
                let r = Var::from_tensor(&probe.affine(0.5, 0.1).unwrap()).unwrap();
                let (mut ra, mut rb) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
                let ours = dropout_add(a.as_tensor(), &r, p, Some(&mut ra)).unwrap();
                let theirs = (composed(b.as_tensor(), p, false, &mut rb) + r.as_tensor()).unwrap();
                assert!(
                    max_abs_diff(&ours, &theirs) < tol,
                    "{dtype:?} {n} + residual"
                );
                let d = max_abs_diff(&grad(&ours, &a), &grad(&theirs, &b));
                assert!(d < tol, "gradient {dtype:?} {n} + residual: {d}");
                let d = max_abs_diff(&grad(&ours, &r), &probe);
                assert!(d < tol, "residual's gradient {dtype:?} {n}: {d}");
            }
        }
    }

    #[test]
    fn evaluation_and_zero_probability_are_the_identity() {
        let x = Tensor::rand(-1f32, 1.0, (5, 7), &Device::Cpu).unwrap();
        assert_eq!(max_abs_diff(&dropout(&x, 0.1, None).unwrap(), &x), 0.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let z = dropout(&x, 0.0, Some(&mut rng)).unwrap();
        assert_eq!(max_abs_diff(&z, &x), 0.0);
    }
}
