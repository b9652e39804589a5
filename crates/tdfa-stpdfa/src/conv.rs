//! A 2-D convolution as a few matrix products over a channels-last,
//! row-phase-split copy of its input: no im2col.
//!
//! For stride `s` the zero-padded input is stored channels last and split
//! by rows into `s` phases: phase `py` holds the padded rows `s yq + py`
//! (`[N, H_q, W_r, C]`, `W_r` the padded width rounded up to a multiple
//! of `s`). Output pixel `(yo, xo)`'s tap `(ky, kx)` reads phase
//! `ky % s` at row `yo + ky / s`, pixel `s xo + kx`. The output is
//! computed on a grid `W_q = W_r / s` wide (the last `W_q - W_o` columns
//! of each row, and the rows between images, are computed and not used),
//! so that output column `j = (n H_q + yo) W_q + xo` reads its tap at
//! `j s C + kx C + ci` past the start of its kernel row's phase rows: the
//! `k` taps of a kernel row stack along the inner dimension, and one
//! product whose right factor is a strided view of the phases (no copy)
//! covers them. A `k x k` convolution is `k` products with an inner
//! dimension of `k C` at any stride, instead of one over a column matrix
//! `k^2` times the input's size (im2col). The output grid is channels
//! last too (`gemm` then reads the phases without packing them). The
//! weight gradient is the same products transposed, the input gradient
//! one product a tap, added into the phases.
//!
//! Two reasons beside candle's `conv2d`: speed (candle's runs at about a
//! quarter of its matmul's rate here, CANDLE-NOTES.md; this module's
//! first version, im2col and one product, at about half:
//! docs/benchmarks.md) and a backward that is right for every size:
//! candle 0.11.1 derives the input gradient's output padding from the
//! height alone, so a stride-2 conv on a map whose height and width differ
//! in parity (6 x 5, say) fails its backward with a shape error. Off the
//! CPU the module uses candle's.
//!
//! [`basic_block_eval`] chains a residual block's three convolutions in
//! these layouts in evaluation (BatchNorm folded): one transposition in
//! (row copies when the input is a block's output), and the output stays
//! channels last.

use candle::{CpuStorage, CustomOp2, DType, Layout, Shape, Tensor, WithDType};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use crate::cpu::{View, contiguous, matmul_into, on_float, on_float_tensors};
use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    cout: usize,
    k: usize,
    stride: usize,
    padding: usize,
    ho: usize,
    wo: usize,
    /// Rows a phase holds of each image.
    hq: usize,
    /// The output grid's width, in pixels.
    wq: usize,
}

impl Geometry {
    fn new(
        dims: (usize, usize, usize, usize),
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
    ) -> Result<Self> {
        let (n, c, h, w) = dims;
        if h + 2 * padding < k || w + 2 * padding < k || stride == 0 || k == 0 || c == 0 {
            return Err(Error::Mismatch(format!(
                "a {k}x{k} kernel with stride {stride}, padding {padding} on {c} x {h} x {w}"
            )));
        }
        Ok(Self {
            n,
            c,
            h,
            w,
            cout,
            k,
            stride,
            padding,
            ho: (h + 2 * padding - k) / stride + 1,
            wo: (w + 2 * padding - k) / stride + 1,
            hq: (h + 2 * padding).div_ceil(stride),
            wq: (w + 2 * padding).div_ceil(stride),
        })
    }

    /// The same with a larger phase and grid: `hq` rows a phase and image,
    /// `wq` grid pixels a row (at least the smallest that fit).
    fn with_grid(mut self, hq: usize, wq: usize) -> Result<Self> {
        if hq < self.hq || wq < self.wq {
            return Err(Error::Mismatch(format!(
                "a {hq} x {wq} grid for {} x {}",
                self.hq, self.wq
            )));
        }
        (self.hq, self.wq) = (hq, wq);
        Ok(self)
    }

    /// Row phases that some tap reads.
    fn sp(&self) -> usize {
        self.stride.min(self.k)
    }

    /// A phase row's length, in pixels (`W_q s`, at least the padded width).
    fn wr(&self) -> usize {
        self.wq * self.stride
    }

    /// One phase of every image.
    fn phase_len(&self) -> usize {
        self.n * self.hq * self.wr() * self.c
    }

    /// The image and input row of phase-buffer row `r` (phase, image,
    /// phase row), or `None` where that row is padding.
    fn phase_row_source(&self, r: usize) -> Option<(usize, usize)> {
        let (py, img, yq) = (r / (self.n * self.hq), r / self.hq % self.n, r % self.hq);
        let yp = self.stride * yq + py;
        (yp >= self.padding && yp - self.padding < self.h).then(|| (img, yp - self.padding))
    }

    /// Where phase `py` starts in the phase buffer.
    fn phase_at(&self, py: usize) -> usize {
        py * self.phase_len()
    }

    /// Where kernel row `ky`'s taps of output column 0 start.
    fn row_input(&self, ky: usize) -> usize {
        self.phase_at(ky % self.stride) + ky / self.stride * self.wr() * self.c
    }

    /// The output grid's pixels: every image's `H_q x W_q`.
    fn grid_len(&self) -> usize {
        self.n * self.hq * self.wq
    }

    /// The grid columns the products compute (up to the last output pixel).
    fn cols(&self) -> usize {
        ((self.n - 1) * self.hq + self.ho - 1) * self.wq + self.wo
    }

    /// The phases' view for kernel row `ky`: `k C` rows (tap, channel),
    /// one column an output grid pixel.
    fn taps_view(&self, ky: usize) -> View {
        View::new(self.row_input(ky), 1, self.stride * self.c)
    }

    fn x_dims(&self) -> [usize; 4] {
        [self.n, self.c, self.h, self.w]
    }

    fn w_dims(&self) -> [usize; 4] {
        [self.cout, self.c, self.k, self.k]
    }

    fn y_dims(&self) -> [usize; 4] {
        [self.n, self.cout, self.ho, self.wo]
    }
}

/// Channels a transposition moves together (a 64-byte line of f32).
const BLOCK: usize = 16;

/// Writes channels-last rows from planes `x` `[N, C, H, W]`: `dst` is a
/// sequence of rows of `row_len` elements, pixel pitch `C`; `source(r)`
/// names row `r`'s image and plane row, or `None` for a row of zeros, and
/// the plane row's pixels land from pixel `x0` on. Nothing else is written.
fn rows_from_planes<T: WithDType>(
    x: &[T],
    (c, h, w): (usize, usize, usize),
    dst: &mut [T],
    row_len: usize,
    x0: usize,
    source: impl Fn(usize) -> Option<(usize, usize)> + Sync,
) {
    dst.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(r, row)| {
            let Some((img, y)) = source(r) else {
                return;
            };
            for c0 in (0..c).step_by(BLOCK) {
                let cb = BLOCK.min(c - c0);
                // `BLOCK` source rows read side by side, a cache line of
                // the destination written per pixel.
                let src: [&[T]; BLOCK] = std::array::from_fn(|i| {
                    let ci = c0 + i.min(cb - 1);
                    &x[((img * c + ci) * h + y) * w..][..w]
                });
                for xi in 0..w {
                    for (d, s) in row[(x0 + xi) * c + c0..][..cb].iter_mut().zip(&src) {
                        *d = s[xi];
                    }
                }
            }
        });
}

/// The planes `[N, C, H, W]` of channels-last rows: `row(img, y)` is
/// plane row `y`'s `W` pixels (pitch `C`), or `None` for zeros; `f` maps
/// each value with its channel.
fn planes_from_rows<'a, T: WithDType>(
    (n, c, h, w): (usize, usize, usize, usize),
    row: impl Fn(usize, usize) -> Option<&'a [T]> + Sync,
    f: impl Fn(T, usize) -> T + Sync,
) -> Vec<T> {
    let plane = h * w;
    let mut out = vec![T::zero(); n * c * plane];
    if plane == 0 {
        return out;
    }
    out.par_chunks_mut(c * plane)
        .enumerate()
        .for_each(|(img, dst_img)| {
            // A block of channels of one image is contiguous in the output.
            dst_img
                .par_chunks_mut(BLOCK * plane)
                .enumerate()
                .for_each(|(b, dst)| {
                    let (c0, cb) = (b * BLOCK, dst.len() / plane);
                    for y in 0..h {
                        let Some(src) = row(img, y) else { continue };
                        for xi in 0..w {
                            for (i, v) in src[xi * c + c0..][..cb].iter().enumerate() {
                                dst[i * plane + y * w + xi] = f(*v, c0 + i);
                            }
                        }
                    }
                });
        });
    out
}

/// `x` `[N, C, H, W]` zero-padded, channels last, split into row phases:
/// `[sp, N, H_q, W_r, C]`.
fn to_phases<T: WithDType>(g: &Geometry, x: &[T]) -> Vec<T> {
    let mut out = vec![T::zero(); g.sp() * g.phase_len()];
    rows_from_planes(x, (g.c, g.h, g.w), &mut out, g.wr() * g.c, g.padding, |r| {
        g.phase_row_source(r)
    });
    out
}

/// [`to_phases`] of `x` stored channels last (`[N, H, W, C]`): row copies.
fn to_phases_from_channels_last<T: WithDType>(g: &Geometry, x: &[T]) -> Vec<T> {
    let (p, c, row) = (g.padding, g.c, g.w * g.c);
    let mut out = vec![T::zero(); g.sp() * g.phase_len()];
    out.par_chunks_mut(g.wr() * c)
        .enumerate()
        .for_each(|(r, dst)| {
            if let Some((img, y)) = g.phase_row_source(r) {
                dst[p * c..][..row].copy_from_slice(&x[(img * g.h + y) * row..][..row]);
            }
        });
    out
}

/// The adjoint of [`to_phases`]: `[N, C, H, W]` from the phases (padding
/// dropped; rows in no used phase get zero).
fn from_phases<T: WithDType>(g: &Geometry, ph: &[T]) -> Vec<T> {
    let (s, p, hq, wr, c) = (g.stride, g.padding, g.hq, g.wr(), g.c);
    planes_from_rows(
        (g.n, c, g.h, g.w),
        |img, y| {
            let (py, yq) = ((y + p) % s, (y + p) / s);
            (py < g.sp()).then(|| &ph[g.phase_at(py) + ((img * hq + yq) * wr + p) * c..][..g.w * c])
        },
        |v, _| v,
    )
}

/// `[N, C_out, H_o, W_o]` onto the output grid, channels last:
/// `[N H_q W_q, C_out]`, zero where no output pixel is.
fn to_grid<T: WithDType>(g: &Geometry, y: &[T]) -> Vec<T> {
    let hq = g.hq;
    let mut out = vec![T::zero(); g.grid_len() * g.cout];
    rows_from_planes(y, (g.cout, g.ho, g.wo), &mut out, g.wq * g.cout, 0, |r| {
        (r % hq < g.ho).then(|| (r / hq, r % hq))
    });
    out
}

/// The output pixels of grid row `(img, yo)`.
fn grid_row<'a, T>(g: &Geometry, grid: &'a [T], img: usize, yo: usize) -> &'a [T] {
    &grid[(img * g.hq + yo) * g.wq * g.cout..][..g.wo * g.cout]
}

/// The weights by kernel row: row `ky` is a `[C_out, k C]` block whose
/// column `kx C + ci` is `w[co, ci, ky, kx]`.
fn row_weights<T: WithDType>(g: &Geometry, w: &[T]) -> Vec<T> {
    let (c, k) = (g.c, g.k);
    let mut out = Vec::with_capacity(g.cout * c * k * k);
    for ky in 0..k {
        for co in 0..g.cout {
            for kx in 0..k {
                out.extend((0..c).map(|ci| w[((co * c + ci) * k + ky) * k + kx]));
            }
        }
    }
    out
}

/// The convolution onto its output grid (channels last) from the
/// phases, in `grid` from pixel `at` on, added to what is there or not.
fn grid_from_phases<T: WithDType>(
    g: &Geometry,
    ph: &[T],
    w: &[T],
    grid: &mut [T],
    at: usize,
    accumulate: bool,
) -> candle::Result<()> {
    let (wk, kc) = (row_weights(g, w), g.k * g.c);
    for ky in 0..g.k {
        matmul_into(
            (g.cout, g.cols(), kc),
            grid,
            View::new(at * g.cout, 1, g.cout),
            accumulate || ky > 0,
            &wk,
            View::new(ky * g.cout * kc, kc, 1),
            ph,
            g.taps_view(ky),
        )?;
    }
    Ok(())
}

fn forward<T: WithDType>(g: &Geometry, x: &[T], w: &[T]) -> candle::Result<Vec<T>> {
    if g.n == 0 {
        return Ok(Vec::new());
    }
    let mut grid = vec![T::zero(); g.grid_len() * g.cout];
    grid_from_phases(g, &to_phases(g, x), w, &mut grid, 0, false)?;
    Ok(planes_from_rows(
        (g.n, g.cout, g.ho, g.wo),
        |img, yo| Some(grid_row(g, &grid, img, yo)),
        |v, _| v,
    ))
}

/// `dL/dw` `[C_out, C, k, k]` from the input and `dL/dy`.
fn weight_grad<T: WithDType>(g: &Geometry, x: &[T], dy: &[T]) -> candle::Result<Vec<T>> {
    let (c, k) = (g.c, g.k);
    let mut dw = vec![T::zero(); g.cout * c * k * k];
    if g.n == 0 {
        return Ok(dw);
    }
    let (ph, grid) = (to_phases(g, x), to_grid(g, dy));
    let mut block = vec![T::zero(); g.cout * k * c];
    for ky in 0..k {
        matmul_into(
            (g.cout, k * c, g.cols()),
            &mut block,
            View::new(0, k * c, 1),
            false,
            &grid,
            View::new(0, 1, g.cout),
            &ph,
            View::new(g.row_input(ky), g.stride * c, 1),
        )?;
        for co in 0..g.cout {
            for kx in 0..k {
                for ci in 0..c {
                    dw[((co * c + ci) * k + ky) * k + kx] = block[(co * k + kx) * c + ci];
                }
            }
        }
    }
    Ok(dw)
}

/// `dL/dx` `[N, C, H, W]` from `dL/dy` and the weights: one product a
/// tap, added into the phases at the tap's offset.
fn input_grad<T: WithDType>(g: &Geometry, dy: &[T], w: &[T]) -> candle::Result<Vec<T>> {
    if g.n == 0 {
        return Ok(Vec::new());
    }
    let (c, k) = (g.c, g.k);
    let grid = to_grid(g, dy);
    let mut ph = vec![T::zero(); g.sp() * g.phase_len()];
    let mut tap = vec![T::zero(); g.cout * c];
    for ky in 0..k {
        for kx in 0..k {
            for co in 0..g.cout {
                for ci in 0..c {
                    tap[co * c + ci] = w[((co * c + ci) * k + ky) * k + kx];
                }
            }
            matmul_into(
                (g.cols(), c, g.cout),
                &mut ph,
                View::new(g.row_input(ky) + kx * c, g.stride * c, 1),
                true,
                &grid,
                View::new(0, g.cout, 1),
                &tap,
                View::new(0, c, 1),
            )?;
        }
    }
    Ok(from_phases(g, &ph))
}

/// Checks an argument's shape against the geometry's.
fn expect_dims(name: &str, l: &Layout, dims: &[usize]) -> candle::Result<()> {
    if l.dims() == dims {
        Ok(())
    } else {
        Err(candle::Error::Msg(format!(
            "{name}: expected {dims:?}, got {:?}",
            l.dims()
        )))
    }
}

/// The convolution's three kernels, each a custom op on two tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernel {
    /// `(x [N, C, H, W], w [C_out, C, k, k])` to `y [N, C_out, H_o, W_o]`.
    Forward,
    /// `(dL/dy, w)` to `dL/dx`.
    InputGrad,
    /// `(x, dL/dy)` to `dL/dw`.
    WeightGrad,
}

struct ConvOp(Geometry, Kernel);

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        match self.1 {
            Kernel::Forward => "conv2d-phases",
            Kernel::InputGrad => "conv2d-phases-input-grad",
            Kernel::WeightGrad => "conv2d-phases-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle::Result<(CpuStorage, Shape)> {
        let (g, name) = (&self.0, self.name());
        let (a, b, out) = match self.1 {
            Kernel::Forward => (g.x_dims(), g.w_dims(), g.y_dims()),
            Kernel::InputGrad => (g.y_dims(), g.w_dims(), g.x_dims()),
            Kernel::WeightGrad => (g.x_dims(), g.y_dims(), g.w_dims()),
        };
        expect_dims(name, l1, &a)?;
        expect_dims(name, l2, &b)?;
        let storage = on_float!(s1, name, T => {
            let (a, b): (&[T], &[T]) = (contiguous(s1, l1, name)?, contiguous(s2, l2, name)?);
            match self.1 {
                Kernel::Forward => forward(g, a, b)?,
                Kernel::InputGrad => input_grad(g, a, b)?,
                Kernel::WeightGrad => weight_grad(g, a, b)?,
            }
        });
        Ok((storage, Shape::from(out.to_vec())))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle::Result<(Option<Tensor>, Option<Tensor>)> {
        if self.1 != Kernel::Forward {
            return Err(candle::Error::BackwardNotSupported { op: self.name() });
        }
        let g = self.0;
        let grad = grad.contiguous()?;
        let dx = grad.apply_op2_no_bwd(&w.contiguous()?, &ConvOp(g, Kernel::InputGrad))?;
        let dw = x
            .contiguous()?
            .apply_op2_no_bwd(&grad, &ConvOp(g, Kernel::WeightGrad))?;
        Ok((Some(dx), Some(dw)))
    }
}

/// A residual block in evaluation, its BatchNorms folded into weights and
/// biases: `relu(conv2(relu(conv1(x) + b1)) + b2 + shortcut(x) + bs)`,
/// `conv1` 3 x 3 stride 2, `conv2` 3 x 3 stride 1, `shortcut` 1 x 1
/// stride 2 (`[C_out, C_in, 1, 1]`). Tensors on the CPU, of `x`'s dtype
/// (f32 or f64), the weights contiguous.
///
/// The result is `[N, C_out, H_o, W_o]` stored channels last (a permuted
/// view of `[N, H_o, W_o, C_out]`): the DFA layers' tokens are that layout
/// (`to_tokens` then copies nothing), and so is the next block's input,
/// which this function reads by rows when it comes so stored.
pub(crate) fn basic_block_eval(
    x: &Tensor,
    conv1: (&Tensor, &Tensor),
    conv2: (&Tensor, &Tensor),
    shortcut: (&Tensor, &Tensor),
) -> Result<Tensor> {
    let cout = conv1.0.dim(0)?;
    let g1 = Geometry::new(x.dims4()?, cout, 3, 2, 1)?;
    let g2 = Geometry::new((g1.n, cout, g1.ho, g1.wo), cout, 3, 1, 1)?;
    // `x` as stored: channels last (a block's output) or contiguous.
    let channels_last = x.permute((0, 2, 3, 1))?;
    let (x, cl) = if channels_last.is_contiguous() {
        (channels_last, true)
    } else {
        (x.contiguous()?, false)
    };
    let tensors = [
        &x, conv1.0, conv1.1, conv2.0, conv2.1, shortcut.0, shortcut.1,
    ];
    let x_dims = if cl {
        [g1.n, g1.h, g1.w, g1.c]
    } else {
        g1.x_dims()
    };
    let expected: [&[usize]; 7] = [
        &x_dims,
        &g1.w_dims(),
        &[cout],
        &g2.w_dims(),
        &[cout],
        &[cout, g1.c, 1, 1],
        &[cout],
    ];
    for (t, dims) in tensors.iter().zip(expected) {
        if t.dims() != dims || t.dtype() != x.dtype() {
            return Err(Error::Mismatch(format!(
                "residual block: {:?} {:?} where {dims:?} {:?} was expected",
                t.dims(),
                t.dtype(),
                x.dtype()
            )));
        }
    }
    let out = on_float_tensors!(
        "residual block",
        [&x, conv1.0, conv1.1, conv2.0, conv2.1, shortcut.0, shortcut.1],
        T,
        s => {
        Tensor::from_vec(block_eval::<T>(&g1, &g2, &s, cl)?, (g2.n, g2.ho, g2.wo, g2.cout), x.device())?
    });
    Ok(out.permute((0, 3, 1, 2))?)
}

/// [`basic_block_eval`] on slices: `s` is `[x, w1, b1, w2, b2, ws, bs]`,
/// `x` channels last if `cl`; the result channels last.
///
/// `conv1`'s grid is laid out as `conv2`'s phases shifted by one row and
/// one pixel (both `H_o + 2` rows of `W_o + 2` pixels an image), so that
/// `conv1` writes `conv2`'s input in place: one pass adds `b1`, applies
/// the ReLU and zeroes what is padding there (`conv1`'s unused grid
/// pixels land exactly on it). The shortcut reads `conv1`'s phases (its
/// samples, the input's even rows and columns, are the padded input's
/// odd ones: phase 1 from pixel 1) and writes the grid that `conv2` then
/// adds to (the two grids are alike).
fn block_eval<T: WithDType>(
    g1: &Geometry,
    g2: &Geometry,
    s: &[&[T]],
    cl: bool,
) -> candle::Result<Vec<T>> {
    let &[x, w1, b1, w2, b2, ws, bs] = s else {
        return Err(candle::Error::Msg("residual block: seven slices".into()));
    };
    let (cout, c) = (g1.cout, g1.c);
    if g1.n == 0 {
        return Ok(Vec::new());
    }
    let (hq, wq) = (g2.hq, g2.wq);
    let g1 = g1
        .with_grid(hq, wq)
        .map_err(|e| candle::Error::Msg(e.to_string()))?;
    let ph1 = if cl {
        to_phases_from_channels_last(&g1, x)
    } else {
        to_phases(&g1, x)
    };
    let mut ph2 = vec![T::zero(); g2.phase_len()];
    grid_from_phases(&g1, &ph1, w1, &mut ph2, wq + 1, false)?;
    ph2.par_chunks_mut(wq * cout)
        .enumerate()
        .for_each(|(r, row)| {
            let yq = r % hq;
            for (xq, px) in row.chunks_mut(cout).enumerate() {
                if (1..=g2.h).contains(&yq) && (1..=g2.w).contains(&xq) {
                    for (v, b) in px.iter_mut().zip(b1) {
                        let y = *v + *b;
                        *v = if y > T::zero() { y } else { T::zero() };
                    }
                } else {
                    px.fill(T::zero());
                }
            }
        });
    let mut grid = vec![T::zero(); g2.grid_len() * cout];
    matmul_into(
        (cout, g1.cols(), c),
        &mut grid,
        View::new(0, 1, cout),
        false,
        ws,
        View::new(0, c, 1),
        &ph1,
        View::new(g1.phase_at(1) + c, 1, 2 * c),
    )?;
    drop(ph1);
    grid_from_phases(g2, &ph2, w2, &mut grid, 0, true)?;
    drop(ph2);
    let row = g2.wo * cout;
    let mut out = vec![T::zero(); g2.n * g2.ho * row];
    out.par_chunks_mut(row).enumerate().for_each(|(r, dst)| {
        let src = grid_row(g2, &grid, r / g2.ho, r % g2.ho);
        for (px, sp) in dst.chunks_mut(cout).zip(src.chunks(cout)) {
            for (((d, v), a), b) in px.iter_mut().zip(sp).zip(b2).zip(bs) {
                let y = *v + *a + *b;
                *d = if y > T::zero() { y } else { T::zero() };
            }
        }
    });
    Ok(out)
}
/// A square convolution without bias, `weight` `[C_out, C_in, k, k]`
/// (candle's layout and name, Kaiming-normal initialised).
#[derive(Debug, Clone)]
pub struct Conv {
    weight: Tensor,
    k: usize,
    stride: usize,
    padding: usize,
}

impl Conv {
    /// A `k x k` convolution from `inp` to `out` channels.
    pub fn new(
        inp: usize,
        out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder<'_>,
    ) -> Result<Self> {
        let weight = vb.get_with_hints(
            (out, inp, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        Ok(Self {
            weight,
            k,
            stride,
            padding,
        })
    }

    /// The convolution of `x` `[N, C_in, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_affine(x, None)
    }

    /// The convolution followed by a per-output-channel `scale` and
    /// `shift` (`[C_out]` each), folded into the weights and one addition:
    /// a BatchNorm in evaluation mode costs one pass instead of four.
    pub fn forward_affine(&self, x: &Tensor, affine: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
        let cout = self.weight.dim(0)?;
        let g = Geometry::new(x.dims4()?, cout, self.k, self.stride, self.padding)?;
        let weight = match affine {
            Some((scale, _)) => self.scaled_weight(scale)?,
            None => self.weight.clone(),
        };
        let cpu = x.device().is_cpu() && matches!(x.dtype(), DType::F32 | DType::F64);
        if !cpu {
            let y = x.conv2d(&weight, self.padding, self.stride, 1, 1)?;
            return Ok(match affine {
                Some((_, shift)) => y.broadcast_add(&shift.reshape((1, cout, 1, 1))?)?,
                None => y,
            });
        }
        let y = x
            .contiguous()?
            .apply_op2(&weight.contiguous()?, ConvOp(g, Kernel::Forward))?;
        Ok(match affine {
            Some((_, shift)) => y.broadcast_add(&shift.reshape((1, cout, 1, 1))?)?,
            None => y,
        })
    }

    /// The weights times a per-output-channel `scale` (`[C_out]`),
    /// contiguous.
    pub(crate) fn scaled_weight(&self, scale: &Tensor) -> Result<Tensor> {
        let cout = self.weight.dim(0)?;
        Ok(self
            .weight
            .broadcast_mul(&scale.reshape((cout, 1, 1, 1))?)?
            .contiguous()?)
    }

    /// The same convolution through candle's `conv2d` (the reference).
    pub fn forward_candle(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?)
    }
}
