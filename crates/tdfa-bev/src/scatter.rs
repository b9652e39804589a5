//! The scatter of pillar features to the BEV grid and its adjoint, the
//! gather, as a pair of candle custom ops (each the other's backward).
//!
//! The portable path is `index_add` on the flat map (any backend; its
//! backward is right, CANDLE-NOTES.md). On the CPU the custom op writes
//! straight into a freshly zeroed `[B, C, H, W]` buffer: `index_add` would
//! first copy a zero tensor of the whole map, which for `paper` is 13.7 MB
//! a scan of page faults and memory traffic to place a few hundred pillars.

use candle::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor, WithDType};

use crate::error::{Error, Result};

/// Where pillar features go: per pillar, its scan and its cell in that
/// scan's `H x W` grid.
#[derive(Debug, Clone)]
struct Placement {
    /// `scan * H * W + i * W + j` per pillar.
    cells: Vec<u32>,
    batch: usize,
    channels: usize,
    plane: usize,
    dims: (usize, usize),
}

impl Placement {
    /// Flat offset in `[B, C, H, W]` of channel 0 of pillar `k`; channel `c`
    /// is `c * plane` further.
    fn base(&self, k: usize) -> usize {
        let cell = self.cells[k] as usize;
        let (b, local) = (cell / self.plane, cell % self.plane);
        b * self.channels * self.plane + local
    }
}

fn contiguous<'a, T: WithDType>(
    s: &'a [T],
    l: &Layout,
    op: &'static str,
) -> candle::Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => Err(candle::Error::RequiresContiguous { op }),
    }
}

/// `[P, C]` pillar features to `[B, C, H, W]`.
struct Scatter(std::sync::Arc<Placement>);

/// `[B, C, H, W]` to `[P, C]`: the value at each pillar's cell.
struct Gather(std::sync::Arc<Placement>);

fn scatter<T: WithDType>(p: &Placement, src: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); p.batch * p.channels * p.plane];
    for k in 0..p.cells.len() {
        let base = p.base(k);
        for (c, &v) in src[k * p.channels..(k + 1) * p.channels].iter().enumerate() {
            out[base + c * p.plane] += v;
        }
    }
    out
}

fn gather<T: WithDType>(p: &Placement, src: &[T]) -> Vec<T> {
    let mut out = Vec::with_capacity(p.cells.len() * p.channels);
    for k in 0..p.cells.len() {
        let base = p.base(k);
        out.extend((0..p.channels).map(|c| src[base + c * p.plane]));
    }
    out
}

/// Runs `f32` or `f64` over the contiguous input.
fn dispatch(
    name: &'static str,
    s: &CpuStorage,
    l: &Layout,
    f32: impl Fn(&[f32]) -> Vec<f32>,
    f64: impl Fn(&[f64]) -> Vec<f64>,
) -> candle::Result<CpuStorage> {
    match s {
        CpuStorage::F32(v) => Ok(CpuStorage::F32(f32(contiguous(v, l, name)?))),
        CpuStorage::F64(v) => Ok(CpuStorage::F64(f64(contiguous(v, l, name)?))),
        _ => Err(candle::Error::Msg(format!("{name} takes f32 or f64"))),
    }
}

impl CustomOp1 for Scatter {
    fn name(&self) -> &'static str {
        "pillar-scatter"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let p = &self.0;
        let shape = Shape::from((p.batch, p.channels, p.dims.0, p.dims.1));
        let out = dispatch(self.name(), s, l, |v| scatter(p, v), |v| scatter(p, v))?;
        Ok((out, shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Gather(self.0.clone()))?))
    }
}

impl CustomOp1 for Gather {
    fn name(&self) -> &'static str {
        "pillar-gather"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle::Result<(CpuStorage, Shape)> {
        let p = &self.0;
        let shape = Shape::from((p.cells.len(), p.channels));
        let out = dispatch(self.name(), s, l, |v| gather(p, v), |v| gather(p, v))?;
        Ok((out, shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Scatter(self.0.clone()))?))
    }
}

/// How [`scatter_pillars`] writes the map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ScatterPath {
    /// The custom op on the CPU, `index_add` elsewhere.
    #[default]
    Auto,
    /// `index_add` on the flat map, on any backend: the reference.
    IndexAdd,
}

/// Writes pillar features `[P, C]` to their cells of a zero `[B, C, H, W]`
/// map; `cells[k] = scan * H * W + i * W + j`. Differentiable in the
/// features on both paths; two pillars of one cell add up.
pub fn scatter_pillars(
    features: &Tensor,
    cells: &[u32],
    batch: usize,
    grid: (usize, usize),
    path: ScatterPath,
) -> Result<Tensor> {
    let (h, w) = grid;
    let (p, c) = features.dims2()?;
    if p != cells.len() {
        return Err(Error::Mismatch(format!(
            "{p} pillar features for {} cells",
            cells.len()
        )));
    }
    let total = (batch * h * w) as u64;
    if let Some(bad) = cells.iter().find(|&&k| u64::from(k) >= total) {
        return Err(Error::Mismatch(format!(
            "pillar cell {bad} outside the batch's {total} cells"
        )));
    }
    let device = features.device();
    let custom = path == ScatterPath::Auto
        && device.is_cpu()
        && matches!(features.dtype(), DType::F32 | DType::F64);
    if custom {
        let placement = Placement {
            cells: cells.to_vec(),
            batch,
            channels: c,
            plane: h * w,
            dims: grid,
        };
        return Ok(features
            .contiguous()?
            .apply_op1(Scatter(std::sync::Arc::new(placement)))?);
    }
    // Flat index of (pillar, channel) in [B, C, H, W].
    let plane = h * w;
    let mut index = Vec::with_capacity(p * c);
    for &cell in cells {
        let cell = cell as usize;
        let base = (cell / plane) * c * plane + cell % plane;
        index.extend((0..c).map(|ch| (base + ch * plane) as u32));
    }
    if batch * c * plane > u32::MAX as usize {
        return Err(Error::Mismatch(format!(
            "a map of {} values is too large for index_add's u32 index",
            batch * c * plane
        )));
    }
    let index = Tensor::from_vec(index, p * c, device)?;
    let target = Tensor::zeros(batch * c * plane, features.dtype(), device)?;
    Ok(target
        .index_add(&index, &features.flatten_all()?, 0)?
        .reshape((batch, c, h, w))?)
}
