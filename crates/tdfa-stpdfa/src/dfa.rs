//! Deformable feature aggregation layers (paper eq. 6-9).

use candle::{D, Device, Tensor, Var};
use candle_nn::{Init, Linear, Module, VarBuilder};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::Rng;

use crate::config::StpdfaConfig;
use crate::error::Result;
use crate::nn::{LayerNorm, apply_linear, linear_xavier};
use crate::op::{OpPath, deformable_sample};

/// Deformable attention, single scale (Deformable DETR): from a query
/// `D`, per head and point an offset from the query's cell and a weight
/// (softmax over the points); the value map (a projection of the sampled
/// frame) read bilinearly there; heads concatenated and projected.
#[derive(Debug, Clone)]
pub struct DeformableAttention {
    value_proj: Linear,
    offsets: Linear,
    weights: Linear,
    output_proj: Linear,
    heads: usize,
    points: usize,
    path: OpPath,
}

/// Deformable DETR's initial offsets: head `h` looks along direction
/// `2 pi h / heads`, scaled to the unit square's edge, point `p` at `p + 1`
/// times that; `(row, column)` order.
fn ring(heads: usize, points: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(heads * points * 2);
    for h in 0..heads {
        let theta = std::f64::consts::TAU * h as f64 / heads as f64;
        let (s, c) = theta.sin_cos();
        let m = c.abs().max(s.abs());
        for p in 0..points {
            let k = (p + 1) as f64 / m;
            v.push((c * k) as f32);
            v.push((s * k) as f32);
        }
    }
    v
}

impl DeformableAttention {
    /// The layer for `channels`, initialised as Deformable DETR: offset and
    /// weight projections with zero weights, the offsets' bias the ring of
    /// directions, the weights' bias zero (uniform attention); Xavier value
    /// and output projections.
    pub fn new(channels: usize, cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let (heads, points) = (cfg.heads, cfg.points);
        let zero = |out: usize, vb: VarBuilder<'_>| -> Result<(Tensor, Tensor)> {
            Ok((
                vb.get_with_hints((out, channels), "weight", Init::Const(0.0))?,
                vb.get_with_hints(out, "bias", Init::Const(0.0))?,
            ))
        };
        let (ow, ob) = zero(heads * points * 2, vb.pp("offsets"))?;
        // Fresh variables (all zero) get the ring; loaded ones keep theirs.
        if ob.is_variable()
            && ob
                .abs()?
                .sum_all()?
                .to_dtype(candle::DType::F64)?
                .to_scalar::<f64>()?
                == 0.0
        {
            let init = Tensor::from_vec(ring(heads, points), heads * points * 2, ob.device())?
                .to_dtype(ob.dtype())?;
            Var::from_tensor(&ob)?.set(&init)?;
        }
        let (ww, wb) = zero(heads * points, vb.pp("weights"))?;
        Ok(Self {
            value_proj: linear_xavier(channels, channels, vb.pp("value_proj"))?,
            offsets: Linear::new(ow, Some(ob)),
            weights: Linear::new(ww, Some(wb)),
            output_proj: linear_xavier(channels, channels, vb.pp("output_proj"))?,
            heads,
            points,
            path: OpPath::Auto,
        })
    }

    /// The same layer with another op path (tests, benchmarks).
    pub fn with_path(mut self, path: OpPath) -> Self {
        self.path = path;
        self
    }

    /// `query` `[B, n, c]` attends to `source` `[B, n, c]`, both on an
    /// `h x w` grid (`n = h w`); `refs` is [`reference_points`].
    pub fn forward(
        &self,
        query: &Tensor,
        source: &Tensor,
        (h, w): (usize, usize),
        refs: &Tensor,
    ) -> Result<Tensor> {
        let (b, n, c) = query.dims3()?;
        let dh = c / self.heads;
        let value = apply_linear(&self.value_proj, source)?
            .reshape((b, n, self.heads, dh))?
            .transpose(1, 2)?
            .reshape((b, self.heads, h, w, dh))?;
        let loc = apply_linear(&self.offsets, query)?
            .reshape((b, n, self.heads, self.points, 2))?
            .broadcast_add(refs)?;
        let attn = apply_linear(&self.weights, query)?.reshape((b, n, self.heads, self.points))?;
        let attn = candle_nn::ops::softmax(&attn, D::Minus1)?;
        let out = deformable_sample(&value, &loc, &attn, self.path)?.reshape((b, n, c))?;
        apply_linear(&self.output_proj, &out)
    }
}

/// The cell of every query, `[1, h w, 1, 1, 2]` as `(row, column)`.
pub fn reference_points(h: usize, w: usize, like: &Tensor) -> Result<Tensor> {
    let dev: &Device = like.device();
    let v: Vec<f32> = (0..h * w)
        .flat_map(|k| [(k / w) as f32, (k % w) as f32])
        .collect();
    Ok(Tensor::from_vec(v, (1, h * w, 1, 1, 2), dev)?.to_dtype(like.dtype())?)
}

/// One DFA layer at one level.
#[derive(Debug, Clone)]
pub struct DfaLayer {
    /// `Linear([F_t,l, Upsample(A_{l+1})])`, absent at the top layer.
    query_proj: Option<Linear>,
    /// `Linear([Q_l, F^a_{t-k,l}])` (shared by the older frames) and the
    /// attention; absent when deformable attention is off.
    attention: Option<(Linear, DeformableAttention)>,
    norm1: LayerNorm,
    ffn1: Linear,
    ffn2: Linear,
    norm2: LayerNorm,
    dropout: f32,
}

impl DfaLayer {
    /// The layer for `channels`; `coarser` is the previous layer's channel
    /// count (none for the first layer).
    pub fn new(
        channels: usize,
        coarser: Option<usize>,
        cfg: &StpdfaConfig,
        vb: VarBuilder<'_>,
    ) -> Result<Self> {
        let query_proj = coarser
            .map(|cc| candle_nn::linear(channels + cc, channels, vb.pp("query_proj")))
            .transpose()?;
        let attention = if cfg.deformable {
            Some((
                candle_nn::linear(2 * channels, channels, vb.pp("advanced_proj"))?,
                DeformableAttention::new(channels, cfg, vb.pp("attention"))?,
            ))
        } else {
            None
        };
        let hidden = channels * cfg.ffn_ratio;
        Ok(Self {
            query_proj,
            attention,
            norm1: LayerNorm::new(channels, cfg.ln_eps, vb.pp("norm1"))?,
            ffn1: candle_nn::linear(channels, hidden, vb.pp("ffn1"))?,
            ffn2: candle_nn::linear(hidden, channels, vb.pp("ffn2"))?,
            norm2: LayerNorm::new(channels, cfg.ln_eps, vb.pp("norm2"))?,
            dropout: cfg.dropout,
        })
    }

    /// The op path of the layer's attention.
    pub fn set_path(&mut self, path: OpPath) {
        if let Some((proj, a)) = self.attention.take() {
            self.attention = Some((proj, a.with_path(path)));
        }
    }

    /// Eq. 6-9 and the post-LN block: `current` is `F_{t,l}` and `older`
    /// the `F^a_{t-k,l}`, tokens `[B, n, c]`; `coarser` the previous
    /// layer's output already resampled to this grid. Training is `rng`:
    /// dropout draws its masks from it; `None` is evaluation.
    pub fn forward(
        &self,
        current: &Tensor,
        older: &[Tensor],
        coarser: Option<&Tensor>,
        hw: (usize, usize),
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor> {
        let query = match (&self.query_proj, coarser) {
            (Some(proj), Some(a)) => apply_linear(proj, &Tensor::cat(&[current, a], 2)?)?,
            _ => current.clone(),
        };
        let refs = reference_points(hw.0, hw.1, &query)?;
        let mut sum: Option<Tensor> = None;
        for frame in older {
            let m = match &self.attention {
                Some((advanced_proj, attention)) => {
                    let d = apply_linear(advanced_proj, &Tensor::cat(&[&query, frame], 2)?)?;
                    attention.forward(&d, frame, hw, &refs)?
                }
                None => frame.clone(),
            };
            sum = Some(match sum {
                None => m,
                Some(s) => (s + m)?,
            });
        }
        let x = match sum {
            Some(s) => (dropout(&s, self.dropout, rng.as_deref_mut())? + &query)?,
            None => query,
        };
        let x = self.norm1.forward(&x)?;
        let ffn = apply_linear(&self.ffn1, &x)?.relu()?;
        let ffn = apply_linear(
            &self.ffn2,
            &dropout(&ffn, self.dropout, rng.as_deref_mut())?,
        )?;
        let ffn = dropout(&ffn, self.dropout, rng)?;
        Ok(self.norm2.forward(&(x + ffn)?)?)
    }
}

/// Inverted dropout with a mask drawn from `rng` (candle's own dropout
/// draws from an unseedable thread-local generator, which would make
/// training irreproducible); the identity without an `rng` or with `p = 0`.
pub fn dropout(x: &Tensor, p: f32, rng: Option<&mut ChaCha8Rng>) -> Result<Tensor> {
    let Some(rng) = rng else {
        return Ok(x.clone());
    };
    if p <= 0.0 {
        return Ok(x.clone());
    }
    let keep = 1.0 - f64::from(p);
    // Keep when a uniform u32 falls below keep * 2^32.
    let threshold = (keep * 4_294_967_296.0) as u64;
    let scale = (1.0 / keep) as f32;
    let mask: Vec<f32> = (0..x.elem_count())
        .map(|_| {
            if u64::from(rng.next_u32()) < threshold {
                scale
            } else {
                0.0
            }
        })
        .collect();
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
    Ok(x.mul(&mask)?)
}
