//! What the crate's CPU kernels share.

use candle::{CpuStorage, Layout, WithDType};

/// The contiguous `T` values of a kernel's input, or an error naming `op`.
pub fn contiguous<'a, T: WithDType>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &'static str,
) -> candle::Result<&'a [T]> {
    let data = s.as_slice::<T>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => Err(candle::Error::RequiresContiguous { op }),
    }
}

/// A custom op's forward for either float dtype: `$body` with `$t` the
/// storage's element type (f32 or f64), its `Vec` wrapped back into a
/// `CpuStorage`; any other dtype returns an error naming `$name`.
macro_rules! on_float {
    ($storage:expr, $name:expr, $t:ident => $body:expr) => {
        match $storage {
            candle::CpuStorage::F32(_) => {
                type $t = f32;
                candle::CpuStorage::F32($body)
            }
            candle::CpuStorage::F64(_) => {
                type $t = f64;
                candle::CpuStorage::F64($body)
            }
            _ => {
                return Err(candle::Error::Msg(format!("{} takes f32 or f64", $name)));
            }
        }
    };
}
pub(crate) use on_float;

/// The contiguous CPU slices of tensors of one element type `T`, in
/// order, from their storage guards (`Tensor::storage_and_layout`).
pub fn float_slices<'a, T: WithDType, G: std::ops::Deref<Target = candle::Storage>>(
    guards: &'a [(G, &Layout)],
    op: &'static str,
) -> candle::Result<Vec<&'a [T]>> {
    guards
        .iter()
        .map(|(storage, layout)| match &**storage {
            candle::Storage::Cpu(cpu) => contiguous(cpu, layout, op),
            _ => Err(candle::Error::Msg(format!("{op} runs on the CPU only"))),
        })
        .collect()
}

/// A custom op's backward (or any kernel on tensors) for either float
/// dtype: `$body` runs with `$t` the first tensor's element type and `$s`
/// the tensors' contiguous CPU slices in order (their storage read-locked
/// meanwhile); another dtype, device or layout is an error naming `$op`.
macro_rules! on_float_tensors {
    ($op:expr, [$($x:expr),+ $(,)?], $t:ident, $s:ident => $body:expr) => {{
        let tensors: &[&candle::Tensor] = &[$($x),+];
        let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
        match tensors[0].dtype() {
            candle::DType::F32 => {
                type $t = f32;
                let $s = $crate::cpu::float_slices::<f32, _>(&guards, $op)?;
                $body
            }
            candle::DType::F64 => {
                type $t = f64;
                let $s = $crate::cpu::float_slices::<f64, _>(&guards, $op)?;
                $body
            }
            other => {
                return Err(candle::Error::Msg(format!(
                    "{} takes f32 or f64, not {other:?}",
                    $op
                ))
                .into());
            }
        }
    }};
}
pub(crate) use on_float_tensors;

/// A strided matrix view into a slice: element `(i, j)` at
/// `off + i rs + j cs`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct View {
    pub(crate) off: usize,
    pub(crate) rs: usize,
    pub(crate) cs: usize,
}

impl View {
    pub(crate) fn new(off: usize, rs: usize, cs: usize) -> Self {
        Self { off, rs, cs }
    }

    /// Whether a `rows x cols` view lies inside a slice of `len`.
    fn fits(&self, rows: usize, cols: usize, len: usize) -> bool {
        (rows - 1)
            .checked_mul(self.rs)
            .zip((cols - 1).checked_mul(self.cs))
            .and_then(|(a, b)| a.checked_add(b)?.checked_add(self.off))
            .is_some_and(|last| last < len)
    }
}

/// `dst (+)= lhs rhs` (`m x k` times `k x n`) for strided views, through
/// `gemm` (its AVX-512 kernels where the processor has them). Every view
/// is checked to lie inside its slice and `dst`'s elements to be
/// distinct, so a wrong geometry is an error, never a wild access.
// `gemm` takes raw pointers and strides; a strided view that overlaps
// itself (the taps of neighbouring output pixels share inputs) has no safe
// form in candle or faer's `MatRef` at `gemm`'s speed (faer's safe
// overlapping view ran at 174 against 248 GFLOP/s here). Soundness is
// argued at the call.
#[allow(unsafe_code)]
// Three operands, each a slice and its view, and the sizes.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_into<T: WithDType>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    d: View,
    accumulate: bool,
    lhs: &[T],
    l: View,
    rhs: &[T],
    r: View,
) -> candle::Result<()> {
    if m == 0 || n == 0 || k == 0 {
        return Err(candle::Error::Msg(format!("product of {m} x {k} x {n}")));
    }
    let distinct = (d.cs == 1 && d.rs >= n) || (d.rs == 1 && d.cs >= m);
    if !(distinct && d.fits(m, n, dst.len()) && l.fits(m, k, lhs.len()) && r.fits(k, n, rhs.len()))
    {
        return Err(candle::Error::Msg(format!(
            "product views out of bounds: {m} x {k} x {n}, {d:?} of {}, {l:?} of {}, {r:?} of {}",
            dst.len(),
            lhs.len(),
            rhs.len()
        )));
    }
    // Inside a rayon task (one of several products in parallel) the
    // product runs on the task's thread.
    let threads = rayon::current_num_threads();
    let parallelism = if threads > 1 && rayon::current_thread_index().is_none() {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    let one = T::from_f64(1.0);
    // SAFETY: every element that each view addresses lies inside its
    // slice (checked above, without overflow), the elements of `dst` are
    // distinct (its rows or its columns are contiguous and do not
    // overlap), and `dst` is borrowed mutably, so it aliases neither
    // operand. `T` is f32 or f64 (the callers dispatch on the dtype),
    // which `gemm` supports.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(d.off),
            d.cs as isize,
            d.rs as isize,
            accumulate,
            lhs.as_ptr().add(l.off),
            l.cs as isize,
            l.rs as isize,
            rhs.as_ptr().add(r.off),
            r.cs as isize,
            r.rs as isize,
            one,
            one,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

/// `y += k x`.
#[inline]
pub(crate) fn axpy<T: WithDType>(y: &mut [T], k: T, x: &[T]) {
    for (y, &x) in y.iter_mut().zip(x) {
        *y += k * x;
    }
}

/// `ln x` for positive normal `x` in f32 without a branch or a call, so
/// that loops of it vectorise (in code dispatched by `pulp`) (Cephes' `logf`: the exponent apart, a
/// degree-9 polynomial on the mantissa in `[sqrt(1/2), sqrt(2))`; within
/// 2 ulp of `f32::ln`, tested).
#[inline(always)]
pub(crate) fn ln_f32(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 126;
    // The mantissa in [0.5, 1).
    let m = f32::from_bits((bits & 0x807f_ffff) | 0x3f00_0000);
    let small = m < std::f32::consts::FRAC_1_SQRT_2;
    e -= i32::from(small);
    let m = if small { m + m - 1.0 } else { m - 1.0 };
    let e = e as f32;
    let z = m * m;
    let mut y = 7.037_683_6e-2_f32;
    for c in [
        -1.151_461e-1,
        1.167_699_9e-1,
        -1.242_014_1e-1,
        1.424_932_3e-1,
        -1.666_805_8e-1,
        2.000_071_4e-1,
        -2.499_999_4e-1,
        3.333_333e-1,
    ] {
        y = y * m + c;
    }
    y = y * m * z;
    y += e * -2.121_944_4e-4;
    y += -0.5 * z;
    m + y + e * 0.693_359_4
}

/// `e^x` in f32 without a branch or a call (Cephes' `expf`: `2^n` apart,
/// a degree-6 polynomial on `[-ln 2 / 2, ln 2 / 2]`; inputs clamped to
/// the normal range; within 2 ulp of `f32::exp`, tested).
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let mut y = 1.987_569_1e-4_f32;
    for c in [
        1.398_2e-3,
        8.333_452e-3,
        4.166_579_6e-2,
        1.666_666_5e-1,
        5e-1,
    ] {
        y = y * r + c;
    }
    let y = y * z + r + 1.0;
    // 2^n from the bits of n + 1.5 * 2^23 (n sits in the low mantissa
    // bits): no float-to-integer conversion, which would not vectorise.
    let two_n = (n + 12_582_912.0).to_bits().wrapping_sub(0x4b40_0000 - 127) << 23;
    y * f32::from_bits(two_n)
}

/// [`max_abs_diff`] over the largest magnitude of `want` (at least
/// `floor`): for gradients that sum over many rows.
#[cfg(test)]
pub(crate) fn max_rel_diff(want: &candle::Tensor, got: &candle::Tensor, floor: f64) -> f64 {
    let size = want
        .abs()
        .and_then(|a| {
            a.max_all()?
                .to_dtype(candle::DType::F64)?
                .to_scalar::<f64>()
        })
        .unwrap_or(f64::NAN);
    max_abs_diff(want, got) / size.max(floor)
}

/// The largest absolute difference of two tensors of one shape, in f64
/// (the unit tests' comparison).
#[cfg(test)]
#[allow(clippy::disallowed_methods)] // a comparison, no gradient
pub(crate) fn max_abs_diff(a: &candle::Tensor, b: &candle::Tensor) -> f64 {
    (a - b)
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_dtype(candle::DType::F64))
        .and_then(|d| d.to_scalar::<f64>())
        .unwrap_or(f64::INFINITY)
}

#[cfg(test)]
mod tests {
    use super::{exp_f32, ln_f32};

    fn ulps(a: f32, b: f32) -> u32 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn the_fast_ln_and_exp_are_within_two_ulp() {
        let mut worst = (0, 0);
        // Every 97th f32 from 1e-30 to 1e30 for ln; exp on [-87, 88].
        let (lo, hi) = (1e-30f32.to_bits(), 1e30f32.to_bits());
        for bits in (lo..hi).step_by(97) {
            let x = f32::from_bits(bits);
            worst.0 = worst.0.max(ulps(ln_f32(x), x.ln()));
        }
        for k in 0..=1_750_000 {
            let x = -87.0 + k as f32 * 1e-4;
            worst.1 = worst.1.max(ulps(exp_f32(x), x.exp()));
        }
        assert!(worst.0 <= 2 && worst.1 <= 2, "ulps (ln, exp): {worst:?}");
    }
}
