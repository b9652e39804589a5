//! Layers built from candle primitives whose gradients are all there
//! (CANDLE-NOTES.md: the fused LayerNorm has none, nor does
//! `upsample_bilinear2d`).

use candle::{D, DType, Device, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};

use crate::error::Result;
use crate::transpose::transpose_last;

/// LayerNorm over the last dimension: one fused op with its own backward
/// on the CPU (f32, f64), the composition of primitive ops elsewhere or
/// with [`LayerNorm::composed`] (the reference, tested equal).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
    composed: bool,
}

impl LayerNorm {
    /// `weight` 1 and `bias` 0, or the values in `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps,
            composed: false,
        })
    }

    /// The same layer by the composed primitive ops (the reference).
    pub fn composed(mut self) -> Self {
        self.composed = true;
        self
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle::Result<Tensor> {
        let fast = !self.composed
            && x.device().is_cpu()
            && matches!(x.dtype(), DType::F32 | DType::F64)
            && x.dtype() == self.weight.dtype();
        if fast {
            let c = self.weight.elem_count();
            if x.dims().last() != Some(&c) {
                return Err(candle::Error::Msg(format!(
                    "layer norm of {c} channels on {:?}",
                    x.dims()
                )));
            }
            return x.contiguous()?.apply_op3(
                &self.weight.contiguous()?,
                &self.bias.contiguous()?,
                crate::layer_norm::FusedLayerNorm { eps: self.eps },
            );
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// A linear layer with Xavier-uniform weights and zero bias (Deformable
/// DETR's value and output projections).
pub fn linear_xavier(inp: usize, out: usize, vb: VarBuilder<'_>) -> Result<Linear> {
    let a = (6.0 / (inp + out) as f64).sqrt();
    let w = vb.get_with_hints((out, inp), "weight", Init::Uniform { lo: -a, up: a })?;
    let b = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// Sets `t` to `init` (row-major) where it is a fresh variable, created
/// as zeros; a stored value (a loaded model), or anything that is not a
/// variable, is kept.
pub(crate) fn init_if_fresh(t: &Tensor, init: Vec<f32>) -> Result<()> {
    let fresh = t.is_variable()
        && t.abs()?
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            == 0.0;
    if fresh {
        let v = Tensor::from_vec(init, t.shape(), t.device())?.to_dtype(t.dtype())?;
        candle::Var::from_tensor(t)?.set(&v)?;
    }
    Ok(())
}

/// A linear layer from `inp` to `out` whose weight starts as the identity
/// on the input's first `out` columns and zero elsewhere, its bias zero
/// (fresh variables only, [`init_if_fresh`]).
pub(crate) fn linear_identity(inp: usize, out: usize, vb: VarBuilder<'_>) -> Result<Linear> {
    let mut eye = vec![0f32; out * inp];
    for i in 0..out.min(inp) {
        eye[i * inp + i] = 1.0;
    }
    let w = vb.get_with_hints((out, inp), "weight", Init::Const(0.0))?;
    init_if_fresh(&w, eye)?;
    let b = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
    Ok(Linear::new(w, Some(b)))
}

/// `lin` on the last dimension of `x` `[.., n_in]` as one 2-D product:
/// on the CPU the fused op ([`crate::linear`]: the product onto the bias,
/// one output kept by the graph), elsewhere candle's product and addition
/// (candle's `Linear` on a 3-D input broadcasts the weight to a batched
/// product, 1.7x slower at the head's `[1, 13392, 256]`: benches/stpdfa.rs,
/// `head`).
pub(crate) fn apply_linear(lin: &Linear, x: &Tensor) -> Result<Tensor> {
    linear(x, lin.weight(), lin.bias())
}

/// `x weight^T + bias` on the last dimension of `x`; `weight` may be a
/// view of columns of a wider matrix, and `bias` an addend of `x`'s shape
/// but the last dimension's, or of its last `k` dimensions, repeated over
/// the leading ones.
fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    if crate::linear::applies(x, weight, bias) {
        return Ok(crate::linear::linear_nd(x, weight, bias)?);
    }
    let dims = x.dims();
    let flat = if dims.len() < 2 {
        x.unsqueeze(0)?
    } else {
        x.flatten_to(dims.len() - 2)?
    };
    let y = flat.matmul(&weight.t()?)?;
    let y = match bias {
        // An addend: `[rows, out]`, repeated over blocks of rows.
        Some(b) if b.rank() > 1 => {
            let b = b.flatten_to(b.rank() - 2)?;
            let (rows, out) = b.dims2()?;
            let m = y.dim(0)?;
            y.reshape((m / rows.max(1), rows, out))?
                .broadcast_add(&b)?
                .reshape((m, out))?
        }
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    let mut out = dims.to_vec();
    if let (Some(last), Ok((_, n))) = (out.last_mut(), y.dims2()) {
        *last = n;
    }
    Ok(y.reshape(out)?)
}

/// `x` through the columns `start..start + x's width` of `lin`'s weight,
/// with the bias if `bias`: one part of `lin` applied to a concatenation,
/// without building it (`lin([a, b]) = part(a, 0, bias) + part(b, |a|)`).
pub(crate) fn linear_part(lin: &Linear, x: &Tensor, start: usize, bias: bool) -> Result<Tensor> {
    linear(x, &columns(lin, x, start)?, lin.bias().filter(|_| bias))
}

/// The columns of `lin`'s weight from `start` as wide as `x`'s last
/// dimension (a view).
fn columns(lin: &Linear, x: &Tensor, start: usize) -> Result<Tensor> {
    Ok(lin.weight().narrow(1, start, x.dim(D::Minus1)?)?)
}

/// [`linear_part`] onto `addend` (in place of the bias): `x` `[G B, n,
/// in]` gives `part(x) + addend` with `addend` `[B, n, out]` repeated over
/// the `G` blocks, the sum of a concatenation's column blocks in one op
/// (one output kept by the graph, where a product and a sum kept two).
pub(crate) fn linear_part_onto(
    lin: &Linear,
    x: &Tensor,
    start: usize,
    addend: &Tensor,
) -> Result<Tensor> {
    linear(x, &columns(lin, x, start)?, Some(addend))
}

/// The two taps of every output position of 1-D bilinear resampling from
/// `n_in` to `n_out` with PyTorch's `align_corners = False` (pixel centres
/// at `i + 0.5`, edges clamped): `(i0, i1, f)`, weights `1 - f` and `f`.
pub(crate) fn resample_taps(n_in: usize, n_out: usize) -> Vec<(usize, usize, f64)> {
    let scale = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| {
            let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n_in.saturating_sub(1));
            let i1 = (i0 + 1).min(n_in.saturating_sub(1));
            (i0, i1, src - i0 as f64)
        })
        .collect()
}

/// The `[n_out, n_in]` matrix of [`resample_taps`].
fn resample_matrix(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    for (o, (i0, i1, f)) in resample_taps(n_in, n_out).into_iter().enumerate() {
        m[o * n_in + i0] += 1.0 - f;
        m[o * n_in + i1] += f;
    }
    m
}

/// Bilinear resize of `[B, C, H, W]` to `(h, w)` as two matrix products,
/// so that the backward is matmul's.
pub fn upsample_bilinear(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, _, h_in, w_in) = x.dims4()?;
    let dev: &Device = x.device();
    let rw = Tensor::from_vec(resample_matrix(w_in, w), (w, w_in), dev)?
        .to_dtype(x.dtype())?
        .t()?;
    let rh = Tensor::from_vec(resample_matrix(h_in, h), (h, h_in), dev)?.to_dtype(x.dtype())?;
    let x = x.broadcast_matmul(&rw.contiguous()?)?;
    Ok(rh.broadcast_matmul(&x)?)
}

/// `[B, C, H, W]` to tokens `[B, H * W, C]`.
pub fn to_tokens(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    // None from a map stored channels last (the pyramid's levels in
    // evaluation); a tiled transpose from `[B, C, H, W]`.
    let cl = x.permute((0, 2, 3, 1))?;
    if cl.is_contiguous() || !x.is_contiguous() {
        return Ok(cl.contiguous()?.reshape((b, h * w, c))?);
    }
    transpose_last(&x.reshape((b, c, h * w))?)
}

/// Tokens `[B, H * W, C]` to `[B, C, H, W]`.
pub fn from_tokens(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, _, c) = x.dims3()?;
    Ok(x.transpose(1, 2)?.contiguous()?.reshape((b, c, h, w))?)
}
