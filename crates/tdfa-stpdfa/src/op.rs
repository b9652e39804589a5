//! The deformable attention sampling op (Deformable DETR, single scale):
//! for each query, head and sampling point, a bilinear sample of that
//! head's value map at a fractional location (zero outside), weighted by
//! an attention weight, summed over the points.
//!
//! - `value`: `[B, heads, H, W, Dh]`, stored head-major or token-major (a
//!   view of `[B, H, W, heads, Dh]`, which the kernel reads in place)
//! - `locations`: `[B, Q, heads, points, 2]`, `(row, column)` in cells of
//!   the value map (cell `(i, j)` itself is `[i, j]`)
//! - `weights`: `[B, Q, heads, points]`
//! - out: `[B, Q, heads, Dh]`
//!
//! Two implementations: [`OpPath::Reference`], from candle primitives
//! (`floor`, `index_select`, corner weights) and differentiated by
//! autograd, which any backend runs; and the CPU kernel, a candle custom op
//! with its own backward (gradients for the values, the locations and the
//! weights), parallel with rayon over queries (forward, location and
//! weight gradients) and over heads (value gradient, so that no two tasks
//! write one value), with no allocation per sample.

use candle::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{axpy, contiguous, on_float, on_float_tensors};
use crate::error::{Error, Result};

/// Which implementation [`deformable_sample`] runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OpPath {
    /// The CPU kernel on the CPU (f32, f64), the reference elsewhere.
    #[default]
    Auto,
    /// Candle primitives and autograd, on any backend.
    Reference,
}

/// The sizes of one call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Dims {
    /// Input items (`groups` blocks of `b / groups`).
    b: usize,
    /// Consecutive blocks of input items summed into one output item.
    groups: usize,
    q: usize,
    heads: usize,
    points: usize,
    h: usize,
    w: usize,
    dh: usize,
}

impl Dims {
    /// Output items and queries: `b / groups` times `q`.
    fn out_queries(&self) -> usize {
        self.b / self.groups * self.q
    }

    fn of(value: &Tensor, locations: &Tensor, weights: &Tensor) -> Result<Self> {
        let bad = || {
            Error::Mismatch(format!(
                "deformable sampling takes value [B, heads, H, W, Dh], locations [B, Q, heads, \
                 points, 2] and weights [B, Q, heads, points]; got {:?}, {:?}, {:?}",
                value.dims(),
                locations.dims(),
                weights.dims()
            ))
        };
        let (b, heads, h, w, dh) = value.dims5().map_err(|_| bad())?;
        let (lb, q, lh, points, two) = locations.dims5().map_err(|_| bad())?;
        let (wb, wq, wh, wp) = weights.dims4().map_err(|_| bad())?;
        if lb != b || lh != heads || two != 2 || (wb, wq, wh, wp) != (b, q, heads, points) {
            return Err(bad());
        }
        if value.dtype() != locations.dtype() || value.dtype() != weights.dtype() {
            return Err(Error::Mismatch(format!(
                "dtypes {:?}, {:?}, {:?} differ",
                value.dtype(),
                locations.dtype(),
                weights.dtype()
            )));
        }
        Ok(Self {
            b,
            groups: 1,
            q,
            heads,
            points,
            h,
            w,
            dh,
        })
    }
}

/// Samples the value maps at the locations and sums them with the weights.
pub fn deformable_sample(
    value: &Tensor,
    locations: &Tensor,
    weights: &Tensor,
    path: OpPath,
) -> Result<Tensor> {
    sample_op(value, locations, weights, path, None)
}

/// [`deformable_sample`] at `offsets` from each query's own cell, summed
/// over `groups` blocks of items: the queries are the value map's cells
/// (`Q = H W`, query `q` at `(q / W, q % W)`), so the locations are
/// `offsets + reference_points`; the `B = groups B'` items are `groups`
/// consecutive blocks of `B'` (frames, frame-major), and output item `b`
/// is the sum of the samples of items `b, B' + b, ...` (`[B', Q, heads,
/// Dh]`). The CPU kernel adds the cells and the sum itself: neither a
/// location tensor nor per-group outputs are built or kept for the
/// backward.
pub fn deformable_sample_from_cells(
    value: &Tensor,
    offsets: &Tensor,
    weights: &Tensor,
    groups: usize,
    path: OpPath,
) -> Result<Tensor> {
    sample_op(value, offsets, weights, path, Some(groups))
}

/// Whether `path` takes the CPU kernel for `value` (else the reference).
fn kernel_runs(value: &Tensor, path: OpPath) -> bool {
    path == OpPath::Auto
        && value.device().is_cpu()
        && matches!(value.dtype(), DType::F32 | DType::F64)
}

/// `from_cells`: the offsets' groups (see [`deformable_sample_from_cells`]).
fn sample_op(
    value: &Tensor,
    locations: &Tensor,
    weights: &Tensor,
    path: OpPath,
    from_cells: Option<usize>,
) -> Result<Tensor> {
    let mut dims = Dims::of(value, locations, weights)?;
    if let Some(groups) = from_cells {
        if dims.q != dims.h * dims.w {
            return Err(Error::Mismatch(format!(
                "offsets from the cells of {} queries on a {} x {} map",
                dims.q, dims.h, dims.w
            )));
        }
        if groups == 0 || !dims.b.is_multiple_of(groups) {
            return Err(Error::Mismatch(format!(
                "{} items in {groups} groups",
                dims.b
            )));
        }
        dims.groups = groups;
    }
    if kernel_runs(value, path) {
        // A value stored token-major (a view of `[B, H, W, heads, Dh]`, as
        // the value projection makes it) is read as it is, not copied.
        let token_major = value.permute((0, 2, 3, 1, 4))?;
        let (value, token_major) = if token_major.is_contiguous() {
            (token_major, true)
        } else {
            (value.contiguous()?, false)
        };
        Ok(value.apply_op3(
            &locations.contiguous()?,
            &weights.contiguous()?,
            DeformableSample {
                dims,
                token_major,
                from_cells: from_cells.is_some(),
                shape: Shape::from((dims.b / dims.groups, dims.q, dims.heads, dims.dh)),
            },
        )?)
    } else if let Some(groups) = from_cells {
        let refs = crate::dfa::reference_points(dims.h, dims.w, locations)?;
        let all = reference(value, &locations.broadcast_add(&refs)?, weights, dims)?;
        let (b, q, heads, dh) = all.dims4()?;
        Ok(all.reshape((groups, b / groups, q, heads, dh))?.sum(0)?)
    } else {
        reference(value, locations, weights, dims)
    }
}

/// The DFA layers' call on tokens as the projections make them, with no
/// reshape or permute nodes in the graph (each would cost the backward a
/// full-size copy): `value` `[G B, H W, heads Dh]` (token-major),
/// `offsets` `[G B, H W, heads points 2]` from the query cells, `weights`
/// `[G B, H W, heads points]`; the sum over the `frames = G` groups, `[B,
/// H W, heads Dh]`. [`deformable_sample_from_cells`] with those shapes
/// (the reference path runs it so).
pub(crate) fn sample_tokens(
    value: &Tensor,
    offsets: &Tensor,
    weights: &Tensor,
    (h, w, heads, points): (usize, usize, usize, usize),
    frames: usize,
    path: OpPath,
) -> Result<Tensor> {
    let (gb, n, c) = value.dims3()?;
    let bad = |what: &str| {
        Error::Mismatch(format!(
            "tokens: {what}; value {:?}, offsets {:?}, weights {:?} on {h} x {w}, {heads} heads, \
             {points} points, {frames} frames",
            value.dims(),
            offsets.dims(),
            weights.dims()
        ))
    };
    if n != h * w
        || heads == 0
        || !c.is_multiple_of(heads)
        || frames == 0
        || !gb.is_multiple_of(frames)
    {
        return Err(bad("sizes"));
    }
    let dh = c / heads;
    let dims = Dims {
        b: gb,
        groups: frames,
        q: n,
        heads,
        points,
        h,
        w,
        dh,
    };
    if !(kernel_runs(value, path) && value.is_contiguous()) {
        let v = value
            .reshape((gb, h, w, heads, dh))?
            .permute((0, 3, 1, 2, 4))?;
        let o = offsets.reshape((gb, n, heads, points, 2))?;
        let a = weights.reshape((gb, n, heads, points))?;
        return Ok(
            deformable_sample_from_cells(&v, &o, &a, frames, path)?.reshape((gb / frames, n, c))?,
        );
    }
    if offsets.dims() != [gb, n, heads * points * 2] || weights.dims() != [gb, n, heads * points] {
        return Err(bad("shapes"));
    }
    if value.dtype() != offsets.dtype() || value.dtype() != weights.dtype() {
        return Err(bad("dtypes"));
    }
    Ok(value.apply_op3(
        &offsets.contiguous()?,
        &weights.contiguous()?,
        DeformableSample {
            dims,
            token_major: true,
            from_cells: true,
            shape: Shape::from((gb / frames, n, c)),
        },
    )?)
}

fn reference(value: &Tensor, locations: &Tensor, weights: &Tensor, d: Dims) -> Result<Tensor> {
    let device = value.device();
    let dtype = value.dtype();
    let flat = value.reshape((d.b * d.heads * d.h * d.w, d.dh))?;
    let r = locations.narrow(4, 0, 1)?.squeeze(4)?;
    let c = locations.narrow(4, 1, 1)?.squeeze(4)?;
    // Index arithmetic in f64: exact for any map that fits in memory.
    let r0 = r.floor()?;
    let c0 = c.floor()?;
    let fr = (&r - &r0)?;
    let fc = (&c - &c0)?;
    let (r0, c0) = (r0.to_dtype(DType::F64)?, c0.to_dtype(DType::F64)?);
    // Offset of each (item, head) map in `flat`.
    let base: Vec<f64> = (0..d.b)
        .flat_map(|b| (0..d.heads).map(move |h| ((b * d.heads + h) * d.h * d.w) as f64))
        .collect();
    let base = Tensor::from_vec(base, (d.b, 1, d.heads, 1), device)?;
    let mut out: Option<Tensor> = None;
    for (dr, dc) in [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)] {
        let rr = (&r0 + dr)?;
        let cc = (&c0 + dc)?;
        let inside = rr
            .ge(0.0)?
            .mul(&rr.lt(d.h as f64)?)?
            .mul(&cc.ge(0.0)?)?
            .mul(&cc.lt(d.w as f64)?)?
            .to_dtype(dtype)?;
        let index = (rr.clamp(0.0, (d.h - 1) as f64)? * d.w as f64)?
            .add(&cc.clamp(0.0, (d.w - 1) as f64)?)?
            .broadcast_add(&base)?
            .flatten_all()?
            .to_dtype(DType::U32)?;
        let wr = if dr == 0.0 {
            fr.affine(-1.0, 1.0)?
        } else {
            fr.clone()
        };
        let wc = if dc == 0.0 {
            fc.affine(-1.0, 1.0)?
        } else {
            fc.clone()
        };
        let w = wr.mul(&wc)?.mul(&inside)?.mul(weights)?;
        let sampled = flat
            .index_select(&index, 0)?
            .reshape((d.b, d.q, d.heads, d.points, d.dh))?;
        let term = sampled.broadcast_mul(&w.unsqueeze(4)?)?.sum(3)?;
        out = Some(match out {
            None => term,
            Some(acc) => (acc + term)?,
        });
    }
    out.ok_or_else(|| Error::Mismatch("no corners".into()))
}

/// One bilinear corner: its flat index in a head's map, its weight and the
/// weight's derivatives along the row and the column.
#[derive(Debug, Clone, Copy, Default)]
struct Corner {
    idx: usize,
    w: f64,
    dr: f64,
    dc: f64,
}

/// The corners of `(r, c)` that lie on an `h x w` map (up to four).
#[inline]
fn corners(r: f64, c: f64, h: usize, w: usize, out: &mut [Corner; 4]) -> usize {
    // Also false for NaN.
    if !(r > -1.0 && r < h as f64 && c > -1.0 && c < w as f64) {
        return 0;
    }
    // The floors without a call (the baseline x86-64 target has no
    // rounding instruction): past the test above both lie in (-1, size),
    // where truncation is the floor except on (-1, 0).
    let floor = |v: f64| if v < 0.0 { -1 } else { v as isize };
    let (r0, c0) = (floor(r), floor(c));
    let (fr, fc) = (r - r0 as f64, c - c0 as f64);
    let mut n = 0;
    for (dr, dc) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        let (rr, cc) = (r0 + dr, c0 + dc);
        if rr < 0 || cc < 0 || rr >= h as isize || cc >= w as isize {
            continue;
        }
        let (wr, dwr) = if dr == 0 { (1.0 - fr, -1.0) } else { (fr, 1.0) };
        let (wc, dwc) = if dc == 0 { (1.0 - fc, -1.0) } else { (fc, 1.0) };
        out[n] = Corner {
            idx: rr as usize * w + cc as usize,
            w: wr * wc,
            dr: dwr * wc,
            dc: wr * dwc,
        };
        n += 1;
    }
    n
}

/// The op's name in errors.
const OP: &str = "deformable-sample";

struct DeformableSample {
    dims: Dims,
    /// The value argument is stored token-major: `[B, H, W, heads, Dh]`
    /// (the layout of the projection that produces it), else head-major.
    token_major: bool,
    /// The locations are offsets from each query's own cell (`Q = H W`,
    /// query `q` at `(q / W, q % W)`), added in the kernel.
    from_cells: bool,
    /// The output's shape (`[B, Q, heads, Dh]`, or `[B, Q, heads Dh]` for
    /// tokens).
    shape: Shape,
}

/// Where head `h` of item `b` starts in the value buffer and how far apart
/// its cells lie.
#[inline]
fn value_at(d: &Dims, token_major: bool, b: usize, h: usize) -> (usize, usize) {
    let plane = d.h * d.w * d.dh;
    if token_major {
        (b * d.heads * plane + h * d.dh, d.heads * d.dh)
    } else {
        ((b * d.heads + h) * plane, d.dh)
    }
}

/// What the locations of query `q`'s samples are offsets from: its own
/// cell with `from_cells`, else the origin. Computed once a query, not a
/// sample (two integer divisions).
#[inline]
fn cell_of(d: &Dims, from_cells: bool, q: usize) -> (f64, f64) {
    if from_cells {
        ((q / d.w) as f64, (q % d.w) as f64)
    } else {
        (0.0, 0.0)
    }
}

/// Sample `s`'s location (row, column) on the map.
#[inline]
fn location<T: WithDType>(loc: &[T], s: usize, cell: (f64, f64)) -> (f64, f64) {
    (
        loc[2 * s].to_f64() + cell.0,
        loc[2 * s + 1].to_f64() + cell.1,
    )
}

/// Sample `s`'s attention weight and its corners on the map, its location
/// an offset from `cell` ([`cell_of`] its query).
#[inline]
fn sample<T: WithDType>(
    d: &Dims,
    cell: (f64, f64),
    loc: &[T],
    attn: &[T],
    s: usize,
    cs: &mut [Corner; 4],
) -> (f64, usize) {
    let (r, c) = location(loc, s, cell);
    let n = corners(r, c, d.h, d.w, cs);
    (attn[s].to_f64(), n)
}

/// The forward's common case, a sample whose four corners all lie on the
/// map: its top-left cell and the four corners' weights times the
/// attention weight (row-major: `(r0, c0)`, `(r0, c0 + 1)`, `(r0 + 1,
/// c0)`, `(r0 + 1, c0 + 1)`). `None` at the map's edges (and for NaN),
/// which [`corners`] takes.
#[inline]
fn interior<T: WithDType>(
    d: &Dims,
    cell: (f64, f64),
    loc: &[T],
    attn: &[T],
    s: usize,
) -> Option<(usize, [T; 4])> {
    let (r, c) = location(loc, s, cell);
    if !(r >= 0.0 && c >= 0.0 && r < d.h as f64 - 1.0 && c < d.w as f64 - 1.0) {
        return None;
    }
    // Non-negative here, so truncation is the floor.
    let (r0, c0) = (r as usize, c as usize);
    let (fr, fc) = (r - r0 as f64, c - c0 as f64);
    let a = attn[s].to_f64();
    let (top, bottom) = (a * (1.0 - fr), a * fr);
    let w = [top * (1.0 - fc), top * fc, bottom * (1.0 - fc), bottom * fc];
    Some((r0 * d.w + c0, w.map(T::from_f64)))
}

/// `o += sum_k w_k v_k` over an interior sample's four corners (the cell
/// `idx` and its right, lower and lower-right neighbours), values of a
/// head at `base` with cells `step` apart on a map `d.w` wide.
#[inline]
fn four_taps<T: WithDType>(
    o: &mut [T],
    value: &[T],
    (base, step, w): (usize, usize, usize),
    (idx, k): (usize, [T; 4]),
) {
    let dh = o.len();
    let at = base + idx * step;
    let row = w * step;
    let (v00, v01) = (&value[at..at + dh], &value[at + step..at + step + dh]);
    let (v10, v11) = (
        &value[at + row..at + row + dh],
        &value[at + row + step..at + row + step + dh],
    );
    for ((((o, &a), &b), &c), &e) in o.iter_mut().zip(v00).zip(v01).zip(v10).zip(v11) {
        *o += k[0] * a + k[1] * b + k[2] * c + k[3] * e;
    }
}

fn forward<T: WithDType>(
    d: Dims,
    (token_major, from_cells): (bool, bool),
    value: &[T],
    loc: &[T],
    attn: &[T],
) -> Vec<T> {
    let outs = d.out_queries();
    let mut out = vec![T::zero(); outs * d.heads * d.dh];
    out.par_chunks_mut(d.heads * d.dh)
        .enumerate()
        .for_each(|(bq_out, o)| {
            let mut cs = [Corner::default(); 4];
            // The same query of every group's item, summed.
            for bq in (0..d.groups).map(|g| g * outs + bq_out) {
                let (b, cell) = (bq / d.q, cell_of(&d, from_cells, bq % d.q));
                for h in 0..d.heads {
                    let (base, step) = value_at(&d, token_major, b, h);
                    let o = &mut o[h * d.dh..(h + 1) * d.dh];
                    for p in 0..d.points {
                        let s = (bq * d.heads + h) * d.points + p;
                        if let Some(taps) = interior(&d, cell, loc, attn, s) {
                            four_taps(o, value, (base, step, d.w), taps);
                            continue;
                        }
                        let (a, n) = sample(&d, cell, loc, attn, s, &mut cs);
                        for c in &cs[..n] {
                            let at = base + c.idx * step;
                            axpy(o, T::from_f64(a * c.w), &value[at..at + d.dh]);
                        }
                    }
                }
            }
        });
    out
}

#[inline]
fn dot<T: WithDType>(a: &[T], b: &[T]) -> f64 {
    let mut s = T::zero();
    for (&x, &y) in a.iter().zip(b) {
        s += x * y;
    }
    s.to_f64()
}

/// Gradients for the locations and the weights, per query.
fn backward_samples<T: WithDType>(
    d: Dims,
    (token_major, from_cells): (bool, bool),
    value: &[T],
    loc: &[T],
    attn: &[T],
    grad: &[T],
) -> (Vec<T>, Vec<T>) {
    let per_q = d.heads * d.points;
    let mut g_loc = vec![T::zero(); d.b * d.q * per_q * 2];
    let mut g_attn = vec![T::zero(); d.b * d.q * per_q];
    g_loc
        .par_chunks_mut(per_q * 2)
        .zip(g_attn.par_chunks_mut(per_q))
        .enumerate()
        .for_each(|(bq, (gl, ga))| {
            let (b, cell) = (bq / d.q, cell_of(&d, from_cells, bq % d.q));
            // The output query this input query was summed into.
            let bq_out = bq % d.out_queries();
            let mut cs = [Corner::default(); 4];
            for h in 0..d.heads {
                let (base, step) = value_at(&d, token_major, b, h);
                let g = &grad[(bq_out * d.heads + h) * d.dh..(bq_out * d.heads + h + 1) * d.dh];
                for p in 0..d.points {
                    let s = (bq * d.heads + h) * d.points + p;
                    let (a, n) = sample(&d, cell, loc, attn, s, &mut cs);
                    let (mut sa, mut sr, mut sc) = (0.0, 0.0, 0.0);
                    for c in &cs[..n] {
                        let at = base + c.idx * step;
                        let x = dot(&value[at..at + d.dh], g);
                        sa += c.w * x;
                        sr += c.dr * x;
                        sc += c.dc * x;
                    }
                    let k = h * d.points + p;
                    ga[k] = T::from_f64(sa);
                    gl[2 * k] = T::from_f64(a * sr);
                    gl[2 * k + 1] = T::from_f64(a * sc);
                }
            }
        });
    (g_loc, g_attn)
}

/// The gradient for the values, one (item, head) map per task.
fn backward_values<T: WithDType>(
    d: Dims,
    from_cells: bool,
    loc: &[T],
    attn: &[T],
    grad: &[T],
) -> Vec<T> {
    let plane = d.h * d.w * d.dh;
    let mut g_value = vec![T::zero(); d.b * d.heads * plane];
    g_value
        .par_chunks_mut(plane)
        .enumerate()
        .for_each(|(bh, gv)| {
            let (b, h) = (bh / d.heads, bh % d.heads);
            let mut cs = [Corner::default(); 4];
            for q in 0..d.q {
                let (bq, cell) = (b * d.q + q, cell_of(&d, from_cells, q));
                let bq_out = bq % d.out_queries();
                let g = &grad[(bq_out * d.heads + h) * d.dh..(bq_out * d.heads + h + 1) * d.dh];
                for p in 0..d.points {
                    let s = (bq * d.heads + h) * d.points + p;
                    let (a, n) = sample(&d, cell, loc, attn, s, &mut cs);
                    for c in &cs[..n] {
                        axpy(
                            &mut gv[c.idx * d.dh..(c.idx + 1) * d.dh],
                            T::from_f64(a * c.w),
                            g,
                        );
                    }
                }
            }
        });
    g_value
}

impl CustomOp3 for DeformableSample {
    fn name(&self) -> &'static str {
        "deformable-sample"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let d = self.dims;
        let shape = self.shape.clone();
        let out = on_float!(s1, OP, T => forward::<T>(
            d,
            (self.token_major, self.from_cells),
            contiguous(s1, l1, OP)?,
            contiguous(s2, l2, OP)?,
            contiguous(s3, l3, OP)?,
        ));
        Ok((out, shape))
    }

    fn bwd(
        &self,
        value: &Tensor,
        locations: &Tensor,
        weights: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims;
        let grad = grad.contiguous()?;
        let device = value.device();
        let (gl, ga, gv) = on_float_tensors!(OP, [value, locations, weights, &grad], T, s => {
            let (v, l, a, g): (&[T], _, _, _) = (s[0], s[1], s[2], s[3]);
            let (gl, ga) = backward_samples(d, (self.token_major, self.from_cells), v, l, a, g);
            (
                Tensor::from_vec(gl, locations.shape(), device)?,
                Tensor::from_vec(ga, weights.shape(), device)?,
                Tensor::from_vec(backward_values(d, self.from_cells, l, a, g), (d.b, d.heads, d.h, d.w, d.dh), device)?,
            )
        });
        // The value gradient is computed head-major (one task a map) and
        // laid out as the argument is.
        let gv = if self.token_major {
            gv.permute((0, 2, 3, 1, 4))?.contiguous()?
        } else {
            gv
        };
        // In the argument's own shape (tokens `[B, H W, heads Dh]` too).
        let gv = gv.reshape(value.shape())?;
        Ok((Some(gv), Some(gl), Some(ga)))
    }
}

/// The reference op as a function of its shapes, for benchmarks and tests
/// that want it on the CPU too.
pub fn deformable_sample_reference(
    value: &Tensor,
    locations: &Tensor,
    weights: &Tensor,
) -> Result<Tensor> {
    deformable_sample(value, locations, weights, OpPath::Reference)
}
