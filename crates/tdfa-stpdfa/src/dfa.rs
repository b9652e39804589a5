//! Deformable feature aggregation layers (paper eq. 6-9).

use candle::{D, Device, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use rand_chacha::ChaCha8Rng;

use crate::config::StpdfaConfig;
use crate::dropout::dropout_add;
use crate::error::{Error, Result};
use crate::ffn::ffn_residual;
use crate::nn::{
    LayerNorm, apply_linear, init_if_fresh, linear_identity, linear_part, linear_part_onto,
    linear_xavier,
};
use crate::op::{OpPath, sample_tokens};
use crate::softmax::softmax_groups;
use crate::upsample::upsample_tokens;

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
/// `2 pi h / heads`, scaled to the unit square's edge, point `p` at `(p +
/// 1) reach / points` times that (Deformable DETR's `reach` is `points`:
/// the points 1 to `points` cells out); `(row, column)` order.
fn ring(heads: usize, points: usize, reach: f64) -> Vec<f32> {
    let mut v = Vec::with_capacity(heads * points * 2);
    for h in 0..heads {
        let theta = std::f64::consts::TAU * h as f64 / heads as f64;
        let (s, c) = theta.sin_cos();
        let m = c.abs().max(s.abs());
        for p in 0..points {
            let k = (p + 1) as f64 * reach / points as f64 / m;
            v.push((c * k) as f32);
            v.push((s * k) as f32);
        }
    }
    v
}

/// The sampling offsets that a fresh [`DeformableAttention`] of `cfg`
/// starts with (its offsets' bias, the ring of directions): `heads x
/// points` pairs, `(row, column)` in cells of the layer's level.
pub fn initial_offsets(cfg: &StpdfaConfig) -> Vec<f32> {
    ring(cfg.heads, cfg.points, cfg.initial_reach())
}

/// Where one sampling point of a trained [`DeformableAttention`] stands
/// against its initialisation, in cells of its level.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PointDrift {
    /// The head.
    pub head: usize,
    /// The point within the head.
    pub point: usize,
    /// Its initial offset, `(row, column)` ([`initial_offsets`]).
    pub initial: [f32; 2],
    /// The offsets' bias now: where it samples for a zero query.
    pub bias: [f32; 2],
    /// How far the bias has moved: `|bias - initial|`.
    pub drift: f32,
    /// The Frobenius norm of the point's two rows of the offsets' weight:
    /// the rms of its move with the query, for a query of unit rms per
    /// channel in no preferred direction (`E|W q|^2 = |W|_F^2` where
    /// `E[q q^T] = I`). Zero at the initialisation.
    pub query_gain: f32,
}

/// Every sampling point's [`PointDrift`] from a layer's offsets projection
/// (`weight` `[heads points 2, channels]`, `bias` `[heads points 2]`, as
/// a checkpoint holds `...attention.offsets.{weight,bias}`), against the
/// initialisation of `cfg`. Errors when the shapes are not `cfg`'s.
pub fn sampling_drift(
    weight: &Tensor,
    bias: &Tensor,
    cfg: &StpdfaConfig,
) -> Result<Vec<PointDrift>> {
    let (heads, points) = (cfg.heads, cfg.points);
    let rows = heads * points * 2;
    let (w_rows, channels) = weight.dims2().map_err(|_| {
        Error::Mismatch(format!(
            "an offsets weight is {:?}, not [rows, channels]",
            weight.dims()
        ))
    })?;
    if w_rows != rows || bias.dims() != [rows] {
        return Err(Error::Mismatch(format!(
            "offsets weight {:?} and bias {:?}: {heads} heads of {points} points need [{rows}, channels] and [{rows}]",
            weight.dims(),
            bias.dims()
        )));
    }
    let w: Vec<f32> = weight
        .to_dtype(candle::DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let b: Vec<f32> = bias.to_dtype(candle::DType::F32)?.to_vec1()?;
    let init = initial_offsets(cfg);
    Ok((0..heads * points)
        .map(|k| {
            let at = |v: &[f32]| [v[2 * k], v[2 * k + 1]];
            let (bias, initial) = (at(&b), at(&init));
            let gain2: f32 = w[2 * k * channels..(2 * k + 2) * channels]
                .iter()
                .map(|x| x * x)
                .sum();
            PointDrift {
                head: k / points,
                point: k % points,
                initial,
                bias,
                drift: (bias[0] - initial[0]).hypot(bias[1] - initial[1]),
                query_gain: gain2.sqrt(),
            }
        })
        .collect())
}

impl DeformableAttention {
    /// The layer for `channels`, initialised as Deformable DETR: offset and
    /// weight projections with zero weights, the offsets' bias the ring of
    /// directions, the weights' bias zero (uniform attention); Xavier value
    /// and output projections. With `identity_init` the value and output
    /// projections start as the identity and the ring within
    /// `identity_reach` cells (half a cell by default), so that the layer
    /// starts near the sum of the frames' own cells (at it for a reach of
    /// 0).
    pub fn new(channels: usize, cfg: &StpdfaConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let (heads, points) = (cfg.heads, cfg.points);
        let zero = |out: usize, vb: VarBuilder<'_>| -> Result<(Tensor, Tensor)> {
            Ok((
                vb.get_with_hints((out, channels), "weight", Init::Const(0.0))?,
                vb.get_with_hints(out, "bias", Init::Const(0.0))?,
            ))
        };
        let (ow, ob) = zero(heads * points * 2, vb.pp("offsets"))?;
        // Fresh variables get the ring; loaded ones keep theirs.
        init_if_fresh(&ob, initial_offsets(cfg))?;
        let (ww, wb) = zero(heads * points, vb.pp("weights"))?;
        let projection = |vb: VarBuilder<'_>| {
            if cfg.identity_init {
                linear_identity(channels, channels, vb)
            } else {
                linear_xavier(channels, channels, vb)
            }
        };
        Ok(Self {
            value_proj: projection(vb.pp("value_proj"))?,
            offsets: Linear::new(ow, Some(ob)),
            weights: Linear::new(ww, Some(wb)),
            output_proj: projection(vb.pp("output_proj"))?,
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

    /// `query` `[G B, n, c]` attends to `source` `[G B, n, c]`, both on
    /// an `h x w` grid (`n = h w`) and both `G` frames of `B` items
    /// (frame-major); the sampling offsets are from each query's cell
    /// ([`reference_points`]). Returns the sum over the frames, `[B, n,
    /// c]`: the op sums the frames' samples, and the output projection,
    /// linear, runs once on that sum with its bias once a frame.
    pub fn forward(
        &self,
        query: &Tensor,
        source: &Tensor,
        (h, w): (usize, usize),
        frames: usize,
    ) -> Result<Tensor> {
        // Tokens as the projections make them: no reshape node between
        // them and the ops (the op reads the value map token-major, the
        // softmax runs over each head's points).
        let value = apply_linear(&self.value_proj, source)?;
        let offsets = apply_linear(&self.offsets, query)?;
        let attn = softmax_groups(&apply_linear(&self.weights, query)?, self.points)?;
        let out = sample_tokens(
            &value,
            &offsets,
            &attn,
            (h, w, self.heads, self.points),
            frames,
            self.path,
        )?;
        let bias = self
            .output_proj
            .bias()
            .map(|b| b.affine(frames as f64, 0.0))
            .transpose()?;
        apply_linear(&Linear::new(self.output_proj.weight().clone(), bias), &out)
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
            .map(|cc| {
                let vb = vb.pp("query_proj");
                if cfg.identity_init {
                    linear_identity(channels + cc, channels, vb)
                } else {
                    Ok(candle_nn::linear(channels + cc, channels, vb)?)
                }
            })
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

    /// Eq. 6-9 and the post-LN block: `current` is `F_{t,l}`, tokens
    /// `[B, n, c]` on the `hw` grid, and `older` the `F^a_{t-k,l}`, the
    /// K - 1 older frames' tokens as one `[(K - 1) B, n, c]`, frame-major
    /// (none for a window of one scan); `coarser` the previous layer's
    /// output, tokens on its own (coarser) grid. Training is `rng`:
    /// dropout draws its masks from it; `None` is evaluation.
    ///
    /// The concatenations of eq. 7 and 8 are never built: a linear of a
    /// concatenation is the sum of its column blocks' products, so
    /// `Q_l = W_F F_{t,l} + Upsample(W_A A_{l+1}) + b` (the projection,
    /// per cell, commutes with the bilinear upsampling, whose weights sum
    /// to one: it runs on the coarser grid, and half the channels are
    /// upsampled), and `Q_l`'s part of `D_{t-k,l}` is computed once for
    /// all older frames. The older frames go through the attention as one
    /// batch, and the sum of eq. 9 is the sampling op's.
    pub fn forward(
        &self,
        current: &Tensor,
        older: Option<&Tensor>,
        coarser: Option<(&Tensor, (usize, usize))>,
        hw: (usize, usize),
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor> {
        let query = self.query(current, coarser, hw)?;
        let (b, n, c) = query.dims3()?;
        let sum = match older {
            None => None,
            Some(older) => {
                let frames = older.dim(0)? / b.max(1);
                if frames == 0 || older.dims() != [frames * b, n, c] {
                    return Err(crate::error::Error::Mismatch(format!(
                        "older frames of {:?} for a current frame of {:?}",
                        older.dims(),
                        query.dims()
                    )));
                }
                Some(match &self.attention {
                    Some((proj, attention)) => {
                        let d = advanced(proj, &query, older)?;
                        attention.forward(&d, older, hw, frames)?
                    }
                    None => older.reshape((frames, b, n, c))?.sum(0)?,
                })
            }
        };
        let x = match sum {
            Some(s) => dropout_add(&s, &query, self.dropout, rng.as_deref_mut())?,
            None => query,
        };
        let x = self.norm1.forward(&x)?;
        // The FFN and its residual as one op (its hidden layer recomputed
        // in the backward rather than kept).
        let x = ffn_residual(&x, &self.ffn1, &self.ffn2, self.dropout, rng)?;
        Ok(self.norm2.forward(&x)?)
    }
}

impl DfaLayer {
    /// `Q_l` (eq. 7): `W_F F_{t,l} + Upsample(W_A A_{l+1}) + b`.
    fn query(
        &self,
        current: &Tensor,
        coarser: Option<(&Tensor, (usize, usize))>,
        (h, w): (usize, usize),
    ) -> Result<Tensor> {
        Ok(match (&self.query_proj, coarser) {
            (Some(proj), Some((a, (ah, aw)))) => {
                // The bias on the coarser grid: the upsampling's weights
                // sum to one, so it passes through unchanged.
                let a = linear_part(proj, a, current.dim(D::Minus1)?, true)?;
                let up = upsample_tokens(&a, (ah, aw), (h, w))?;
                linear_part_onto(proj, current, 0, &up)?
            }
            _ => current.clone(),
        })
    }
}

/// `D_{t-k,l}` (eq. 8) of the older frames `[(K - 1) B, n, c]` by the
/// attention's `proj`: `Q_l`'s block once, onto which each frame's goes.
fn advanced(proj: &Linear, query: &Tensor, older: &Tensor) -> Result<Tensor> {
    let from_query = linear_part(proj, query, 0, true)?;
    linear_part_onto(proj, older, query.dim(D::Minus1)?, &from_query)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use candle::{DType, Device, Tensor};
    use candle_nn::{VarBuilder, VarMap};

    use super::DfaLayer;
    use crate::config::StpdfaConfig;
    use crate::nn::{apply_linear, from_tokens, to_tokens, upsample_bilinear};

    /// Eq. 7 and 8 as written: the concatenations built, the coarser
    /// output upsampled before the projection.
    fn queries_concatenated(
        layer: &DfaLayer,
        current: &Tensor,
        frame: &Tensor,
        (a, (ah, aw)): (&Tensor, (usize, usize)),
        (h, w): (usize, usize),
    ) -> (Tensor, Tensor) {
        let up = to_tokens(&upsample_bilinear(&from_tokens(a, ah, aw).unwrap(), h, w).unwrap());
        let cat = Tensor::cat(&[current, &up.unwrap()], 2).unwrap();
        let q = apply_linear(layer.query_proj.as_ref().unwrap(), &cat).unwrap();
        let (advanced, _) = layer.attention.as_ref().unwrap();
        let d = apply_linear(advanced, &Tensor::cat(&[&q, frame], 2).unwrap()).unwrap();
        (q, d)
    }

    #[test]
    fn the_split_projections_equal_the_concatenated_ones() {
        let cfg = StpdfaConfig::preset("tiny").unwrap();
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F64, &Device::Cpu);
        let (c, cc, (h, w), (ah, aw)) = (8, 16, (7, 9), (4, 5));
        let layer = DfaLayer::new(c, Some(cc), &cfg, vb).unwrap();
        let rand =
            |n: usize, ch: usize| Tensor::rand(-1f64, 1.0, (2, n, ch), &Device::Cpu).unwrap();
        let (current, frame, a) = (rand(h * w, c), rand(h * w, c), rand(ah * aw, cc));
        let (q_want, d_want) =
            queries_concatenated(&layer, &current, &frame, (&a, (ah, aw)), (h, w));
        let q = layer.query(&current, Some((&a, (ah, aw))), (h, w)).unwrap();
        let (proj, _) = layer.attention.as_ref().unwrap();
        let d = super::advanced(proj, &q, &frame).unwrap();
        for (got, want) in [(&q, &q_want), (&d, &d_want)] {
            let diff = crate::cpu::max_abs_diff(got, want);
            assert!(diff < 1e-12, "{diff}");
        }
    }

    /// The attention over the older frames as one batch (the op's sum,
    /// the output projection once with its bias once a frame) against
    /// eq. 9 term by term: each frame through candle's linears, absolute
    /// locations, the reference op and its own output projection, summed;
    /// in values and in the gradients of every variable.
    #[test]
    fn the_batched_frames_equal_the_sum_of_each_frames_attention() {
        use crate::op::{OpPath, deformable_sample};
        use candle_nn::Module;

        let cfg = StpdfaConfig::preset("tiny").unwrap();
        let dev = &Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F64, dev);
        let (c, (h, w), b, frames) = (16, (5, 6), 2, 2);
        let layer = DfaLayer::new(c, None, &cfg, vb).unwrap();
        // Offsets and weights away from their zero initialisation.
        for (name, var) in vars.data().lock().unwrap().iter() {
            let v = Tensor::rand(-0.3f64, 0.3, var.shape(), dev).unwrap();
            if name.contains("offsets") || name.contains("weights") || name.contains("bias") {
                var.set(&v).unwrap();
            }
        }
        let (_, attention) = layer.attention.as_ref().unwrap();
        let n = h * w;
        let d = Tensor::rand(-1f64, 1.0, (frames * b, n, c), dev).unwrap();
        let older = Tensor::rand(-1f64, 1.0, (frames * b, n, c), dev).unwrap();
        let ours = attention.forward(&d, &older, (h, w), frames).unwrap();
        let refs = super::reference_points(h, w, &d).unwrap();
        let (heads, points) = (cfg.heads, cfg.points);
        let mut theirs: Option<Tensor> = None;
        for f in 0..frames {
            let (df, of) = (
                d.narrow(0, f * b, b).unwrap(),
                older.narrow(0, f * b, b).unwrap(),
            );
            let value = attention.value_proj.forward(&of).unwrap();
            let value = value.reshape((b, h, w, heads, c / heads)).unwrap();
            let value = value.permute((0, 3, 1, 2, 4)).unwrap();
            let loc = attention.offsets.forward(&df).unwrap();
            let loc = loc.reshape((b, n, heads, points, 2)).unwrap();
            let loc = loc.broadcast_add(&refs).unwrap();
            let attn = attention.weights.forward(&df).unwrap();
            let attn = attn.reshape((b, n, heads, points)).unwrap();
            let attn = candle_nn::ops::softmax(&attn, candle::D::Minus1).unwrap();
            let out = deformable_sample(&value, &loc, &attn, OpPath::Reference).unwrap();
            let m = attention
                .output_proj
                .forward(&out.reshape((b, n, c)).unwrap())
                .unwrap();
            theirs = Some(match theirs {
                None => m,
                Some(s) => (s + m).unwrap(),
            });
        }
        let theirs = theirs.unwrap();
        assert_eq!(ours.dims(), &[b, n, c]);
        let diff = crate::cpu::max_abs_diff(&ours, &theirs);
        assert!(diff < 1e-12, "{diff}");
        let probe = Tensor::rand(-1f64, 1.0, (b, n, c), dev).unwrap();
        let grads = |y: &Tensor| (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let (ga, gb) = (grads(&ours), grads(&theirs));
        let mut checked = 0;
        for (name, var) in vars.data().lock().unwrap().iter() {
            if !name.starts_with("attention.") {
                continue;
            }
            checked += 1;
            let (a, b) = (ga.get(var.as_tensor()), gb.get(var.as_tensor()));
            let diff = crate::cpu::max_abs_diff(a.unwrap(), b.unwrap());
            assert!(diff < 1e-12, "{name}: {diff}");
        }
        // The four projections' weights and biases.
        assert_eq!(checked, 8);
    }
}
