//! The warp of BEV maps: bilinear resampling, zero outside the map,
//! differentiable in the features.
//!
//! Three implementations, each checked against the others in the tests:
//! - [`sample_bilinear`]: the general sampler (per-cell source coordinates,
//!   four `index_select` gathers and their corner weights), the reference,
//!   on any backend; it also serves rotations.
//! - the composed translation: shifted copies from `narrow` and
//!   `pad_with_zeros`, blended by the fractional weights, rows then
//!   columns; on any backend.
//! - the CPU translation kernel: a candle custom op that reads four shifted
//!   rows per output row into the output with no per-cell index, one plane
//!   per rayon task. Its backward is the same op with the opposite shift,
//!   the exact adjoint of a bilinear translation with zero outside.

use std::sync::Arc;

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Which implementation [`translate`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WarpPath {
    /// The CPU kernel on the CPU (f32, f64), the composed path elsewhere.
    #[default]
    Auto,
    /// Shifted copies from tensor primitives, on any backend.
    Composed,
    /// [`sample_bilinear`] with per-cell coordinates: the reference.
    Reference,
}

/// A shift split into its integer part and blend weights: sampling at
/// `i + s` reads `i + base` with weight `w0` and `i + base + 1` with `w1`.
#[derive(Debug, Clone, Copy)]
struct Taps {
    base: isize,
    w0: f64,
    w1: f64,
}

impl Taps {
    fn new(s: f64) -> Self {
        let base = s.floor();
        let f = s - base;
        Self {
            base: base as isize,
            w0: 1.0 - f,
            w1: f,
        }
    }
}

/// Shifts too large to land on any map are clamped here (the result is zero
/// either way), so that the integer casts cannot overflow.
fn clamp_shift(s: f64, len: usize) -> f64 {
    let lim = len as f64 + 2.0;
    s.clamp(-lim, lim)
}

#[derive(Debug)]
struct Translate {
    /// Per batch item, `[rows, cols]` in cells.
    shifts: Arc<Vec<[f64; 2]>>,
}

fn translate_plane<T: WithDType>(src: &[T], out: &mut [T], h: usize, w: usize, s: [f64; 2]) {
    let (tr, tc) = (Taps::new(s[0]), Taps::new(s[1]));
    let cols = [(tc.base, tc.w0), (tc.base + 1, tc.w1)];
    for i in 0..h {
        let dst = &mut out[i * w..(i + 1) * w];
        for (dr, wr) in [(tr.base, tr.w0), (tr.base + 1, tr.w1)] {
            let r = i as isize + dr;
            if wr == 0.0 || r < 0 || r >= h as isize {
                continue;
            }
            let row = &src[r as usize * w..(r as usize + 1) * w];
            for (dc, wc) in cols {
                let weight = wr * wc;
                if weight == 0.0 {
                    continue;
                }
                // Output columns j with 0 <= j + dc < w.
                let lo = (-dc).clamp(0, w as isize) as usize;
                let hi = (w as isize - dc).clamp(0, w as isize) as usize;
                if lo >= hi {
                    continue;
                }
                let weight = T::from_f64(weight);
                let from = (lo as isize + dc) as usize;
                for (d, &v) in dst[lo..hi].iter_mut().zip(&row[from..from + (hi - lo)]) {
                    *d += weight * v;
                }
            }
        }
    }
}

impl Translate {
    fn run<T: WithDType>(&self, src: &[T], dims: &[usize]) -> Vec<T> {
        let (c, h, w) = (dims[1], dims[2], dims[3]);
        let plane = h * w;
        let mut out = vec![T::zero(); src.len()];
        if plane == 0 {
            return out;
        }
        out.par_chunks_mut(plane)
            .zip(src.par_chunks(plane))
            .enumerate()
            .for_each(|(k, (dst, src))| {
                let s = self.shifts[k / c];
                translate_plane(src, dst, h, w, [clamp_shift(s[0], h), clamp_shift(s[1], w)]);
            });
        out
    }
}

impl CustomOp1 for Translate {
    fn name(&self) -> &'static str {
        "bev-translate"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let dims = l.dims();
        let Some((a, b)) = l.contiguous_offsets() else {
            return Err(candle::Error::RequiresContiguous { op: self.name() });
        };
        let out = match s {
            CpuStorage::F32(v) => CpuStorage::F32(self.run(&v[a..b], dims)),
            CpuStorage::F64(v) => CpuStorage::F64(self.run(&v[a..b], dims)),
            _ => {
                return Err(candle::Error::Msg(format!(
                    "{} takes f32 or f64",
                    self.name()
                )));
            }
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        let back = Translate {
            shifts: Arc::new(self.shifts.iter().map(|s| [-s[0], -s[1]]).collect()),
        };
        Ok(Some(grad.contiguous()?.apply_op1(back)?))
    }
}

fn dims4(map: &Tensor) -> Result<(usize, usize, usize, usize)> {
    map.dims4()
        .map_err(|_| Error::Mismatch(format!("a BEV map is [B, C, H, W], not {:?}", map.dims())))
}

/// `F^a[b, c, i, j] = F[b, c, i + shifts[b][0], j + shifts[b][1]]`, sampled
/// bilinearly, zero outside: a map `[B, C, H, W]` translated by one shift
/// (in cells, rows then columns) per batch item.
pub fn translate(map: &Tensor, shifts: &[[f64; 2]], path: WarpPath) -> Result<Tensor> {
    let (b, _, h, w) = dims4(map)?;
    if shifts.len() != b {
        return Err(Error::Mismatch(format!(
            "{} shifts for a batch of {b}",
            shifts.len()
        )));
    }
    if let Some(s) = shifts
        .iter()
        .find(|s| !(s[0].is_finite() && s[1].is_finite()))
    {
        return Err(Error::Mismatch(format!("shift {s:?} is not finite")));
    }
    match path {
        WarpPath::Auto
            if map.device().is_cpu() && matches!(map.dtype(), DType::F32 | DType::F64) =>
        {
            Ok(map.contiguous()?.apply_op1(Translate {
                shifts: Arc::new(shifts.to_vec()),
            })?)
        }
        WarpPath::Auto | WarpPath::Composed => {
            let items = (0..b)
                .map(|k| translate_composed(&map.narrow(0, k, 1)?, shifts[k], h, w))
                .collect::<Result<Vec<_>>>()?;
            Ok(Tensor::cat(&items, 0)?)
        }
        WarpPath::Reference => {
            let coords: Vec<Vec<[f64; 2]>> = shifts
                .iter()
                .map(|s| {
                    (0..h * w)
                        .map(|c| [(c / w) as f64 + s[0], (c % w) as f64 + s[1]])
                        .collect()
                })
                .collect();
            sample_bilinear(map, &coords)
        }
    }
}

/// `out[i] = x[i + by]` along `dim`, zero where `i + by` is outside.
fn shift_int(x: &Tensor, dim: usize, by: isize, len: usize) -> Result<Tensor> {
    if by.unsigned_abs() >= len {
        return Ok(x.zeros_like()?);
    }
    let keep = len - by.unsigned_abs();
    Ok(if by >= 0 {
        x.narrow(dim, by as usize, keep)?
            .pad_with_zeros(dim, 0, by as usize)?
    } else {
        x.narrow(dim, 0, keep)?
            .pad_with_zeros(dim, by.unsigned_abs(), 0)?
    })
}

fn shift_frac(x: &Tensor, dim: usize, s: f64, len: usize) -> Result<Tensor> {
    let t = Taps::new(clamp_shift(s, len));
    let mut out = (shift_int(x, dim, t.base, len)? * t.w0)?;
    if t.w1 != 0.0 {
        out = (out + (shift_int(x, dim, t.base + 1, len)? * t.w1)?)?;
    }
    Ok(out)
}

fn translate_composed(map: &Tensor, s: [f64; 2], h: usize, w: usize) -> Result<Tensor> {
    let rows = shift_frac(map, 2, s[0], h)?;
    shift_frac(&rows, 3, s[1], w)
}

/// Samples a map `[B, C, H, W]` bilinearly at fractional cell coordinates:
/// `coords[b][i * W + j] = [u, v]` gives the source of output cell
/// `(i, j)` of item `b` (`[i, j]` itself is the identity). Corners outside
/// the map count as zero. Differentiable in the features (`index_select`'s
/// backward is `index_add`).
pub fn sample_bilinear(map: &Tensor, coords: &[Vec<[f64; 2]>]) -> Result<Tensor> {
    let (b, c, h, w) = dims4(map)?;
    if coords.len() != b || coords.iter().any(|c| c.len() != h * w) {
        return Err(Error::Mismatch(format!(
            "sampling coordinates for {} items, each [H * W] = {}",
            b,
            h * w
        )));
    }
    let device = map.device();
    let mut items = Vec::with_capacity(b);
    for (k, coords) in coords.iter().enumerate() {
        let flat = map.narrow(0, k, 1)?.reshape((c, h * w))?;
        let mut out: Option<Tensor> = None;
        for (du, dv) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let mut index = Vec::with_capacity(h * w);
            let mut weight = Vec::with_capacity(h * w);
            for &[u, v] in coords {
                let (u0, v0) = (u.floor(), v.floor());
                let (r, col) = (u0 + f64::from(du), v0 + f64::from(dv));
                let wu = if du == 0 { 1.0 - (u - u0) } else { u - u0 };
                let wv = if dv == 0 { 1.0 - (v - v0) } else { v - v0 };
                let inside = u.is_finite()
                    && v.is_finite()
                    && r >= 0.0
                    && r < h as f64
                    && col >= 0.0
                    && col < w as f64;
                if inside {
                    index.push((r as usize * w + col as usize) as u32);
                    weight.push(wu * wv);
                } else {
                    index.push(0);
                    weight.push(0.0);
                }
            }
            let index = Tensor::from_vec(index, h * w, device)?;
            let weight = Tensor::from_vec(weight, (1, h * w), device)?.to_dtype(map.dtype())?;
            let term = flat.index_select(&index, 1)?.broadcast_mul(&weight)?;
            out = Some(match out {
                None => term,
                Some(acc) => (acc + term)?,
            });
        }
        let out = out.ok_or_else(|| Error::Mismatch("no corners".into()))?;
        items.push(out.reshape((1, c, h, w))?);
    }
    Ok(Tensor::cat(&items, 0)?)
}
