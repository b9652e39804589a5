//! What the crate's CPU kernels share.

use candle::{CpuStorage, Layout, WithDType};

/// The contiguous `T` values of a kernel's input, or an error naming `op`.
pub(crate) fn contiguous<'a, T: WithDType>(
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
