//! Layers built from candle primitives whose gradients are all there
//! (CANDLE-NOTES.md: the fused LayerNorm has none, nor does
//! `upsample_bilinear2d`).

use candle::{D, DType, Device, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use rand_chacha::ChaCha8Rng;

use crate::dropout::Mask;
use crate::error::Result;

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

/// `lin` on the last dimension of `x` `[.., n_in]` as one 2-D product:
/// on the CPU the fused op ([`crate::linear`]: the product onto the bias,
/// one output kept by the graph), elsewhere candle's product and addition
/// (candle's `Linear` on a 3-D input broadcasts the weight to a batched
/// product, 1.7x slower at the head's `[1, 13392, 256]`: benches/stpdfa.rs,
/// `head`).
pub(crate) fn apply_linear(lin: &Linear, x: &Tensor) -> Result<Tensor> {
    linear(x, lin.weight(), lin.bias(), None)
}

/// `dropout(relu(lin(x)))`, the FFN's first layer, as one op on the CPU:
/// the graph keeps its output alone (the backward reads which elements
/// passed from it). Dropout with probability `p` and a mask from `rng` in
/// training; the ReLU alone without an `rng`.
pub(crate) fn linear_relu_dropout(
    lin: &Linear,
    x: &Tensor,
    p: f32,
    rng: Option<&mut ChaCha8Rng>,
) -> Result<Tensor> {
    let (n_in, n_out) = (x.dim(D::Minus1)?, lin.weight().dim(0)?);
    let mask = match rng {
        Some(rng) if p > 0.0 && n_in > 0 => Some(Mask::draw(x.elem_count() / n_in * n_out, p, rng)),
        _ => None,
    };
    linear(x, lin.weight(), lin.bias(), Some(mask))
}

/// `x weight^T + bias` on the last dimension of `x`, then a ReLU and
/// dropout if `relu` says so; `weight` may be a view of columns of a
/// wider matrix.
fn linear(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    relu: Option<Option<Mask>>,
) -> Result<Tensor> {
    let dims = x.dims();
    let flat = if dims.len() < 2 {
        x.unsqueeze(0)?
    } else {
        x.flatten_to(dims.len() - 2)?
    };
    let (y, relu) = match relu {
        // The op consumes the mask; the fallback below needs it back, so
        // the op is tried only where it applies.
        relu if crate::linear::applies(&flat, weight, bias) => {
            (crate::linear::linear_2d(&flat, weight, bias, relu)?, None)
        }
        relu => {
            let y = flat.matmul(&weight.t()?)?;
            let y = match bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            };
            (y, relu)
        }
    };
    let y = match relu {
        Some(Some(mask)) => mask.apply_composed(&y, true)?,
        Some(None) => y.relu()?,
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
    let width = x.dim(D::Minus1)?;
    let weight = lin.weight().narrow(1, start, width)?;
    linear(x, &weight, lin.bias().filter(|_| bias), None)
}

/// The `[n_out, n_in]` matrix of 1-D bilinear resampling with PyTorch's
/// `align_corners = False` (pixel centres at `i + 0.5`, edges clamped).
fn resample_matrix(n_in: usize, n_out: usize) -> Vec<f64> {
    let mut m = vec![0.0; n_out * n_in];
    let scale = n_in as f64 / n_out as f64;
    for o in 0..n_out {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let f = src - i0 as f64;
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
    // One copy from `[B, C, H, W]`; none from a map stored channels last
    // (the pyramid's levels in evaluation).
    Ok(x.permute((0, 2, 3, 1))?
        .contiguous()?
        .reshape((b, h * w, c))?)
}

/// Tokens `[B, H * W, C]` to `[B, C, H, W]`.
pub fn from_tokens(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, _, c) = x.dims3()?;
    Ok(x.transpose(1, 2)?.contiguous()?.reshape((b, c, h, w))?)
}
