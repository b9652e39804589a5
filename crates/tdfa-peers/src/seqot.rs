//! SeqOT* (Ma et al., IEEE TIE 2022), adapted to a 4D radar as TDFANet's
//! Table I does: each scan of a window (its dynamic points removed by the
//! caller) becomes a range image over the radar's field of view (azimuth
//! across, elevation down; per pixel the nearest return's closeness
//! `1 - r / max_range` and its normalised RCS); OverlapTransformer's
//! encoder (convolutions that pool the elevation away and keep the
//! azimuth, then a transformer encoder layer over the azimuth columns)
//! gives each scan a row of column features; SeqOT's temporal transformer
//! runs over the K scans' columns together, and GeM with a learnable
//! exponent (after a per-column MLP to the descriptor size) pools them
//! into the L2-normalised descriptor.
//!
//! Adapted, and said so in the config: the image is the radar's 112 x 30
//! degrees at 1 x ~2 degree pixels (SeqOT's LiDAR images were 900 x 64
//! over 360 degrees), four convolution blocks instead of eleven, one
//! transformer layer of each kind, no dropout. Beyond SeqOT, the config's
//! `positional` (off in both presets) adds learned azimuth and frame
//! embeddings; measured, it does not pay (docs/results.md).

use candle::{D, Device, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};
use tdfa_radar::RadarScan;
use tdfa_stpdfa::{Conv, GemHead, LayerNorm, StpdfaConfig};

use crate::autoplace::{RasterReport, check_frames, image_batch, split_frames};
use crate::error::{Error, Result, check_interval, check_positive};
use crate::pool::max_pool2d;

/// Channels of a range image: closeness, then RCS.
pub const RANGE_CHANNELS: usize = 2;

/// SeqOT*'s sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeqOtConfig {
    /// Scans per window K (the temporal transformer's frames).
    pub frames: usize,
    /// Half the azimuth field of view (degrees): the image's columns span
    /// `[-half, half)`.
    pub azimuth_half_fov_deg: f32,
    /// Half the elevation field of view (degrees).
    pub elevation_half_fov_deg: f32,
    /// Columns (azimuth bins).
    pub azimuth_bins: usize,
    /// Rows (elevation bins): halved by each of the four blocks, the rest
    /// max-pooled.
    pub elevation_bins: usize,
    /// Ranges beyond this (m) are left out; closeness is `1 - r / max`.
    pub max_range_m: f32,
    /// RCS (dBsm) mapped to 0 and 1, clamped outside.
    pub rcs_range_dbsm: [f32; 2],
    /// Output channels of the four convolution blocks; the last is the
    /// transformers' width.
    pub channels: [usize; 4],
    /// Attention heads of both transformers (dividing `channels[3]`).
    pub heads: usize,
    /// The feed-forward layers' width as a multiple of `channels[3]`.
    pub ffn_ratio: usize,
    /// The descriptor size.
    pub descriptor_dim: usize,
    /// GeM's initial exponent (learned).
    pub gem_p: f64,
    /// Beyond SeqOT: learned embeddings of each column's azimuth (added
    /// before the spatial transformer) and of each frame (before the
    /// temporal one). Off (SeqOT's): the attention and GeM see a bag of
    /// columns, blind to where each column looks (yaw-invariant by design
    /// for a 360-degree LiDAR; a 112-degree radar has no wrap-around to be
    /// invariant to). On did not pay (docs/results.md).
    pub positional: bool,
}

impl SeqOtConfig {
    /// OverlapTransformer's widths (to 128) on the radar's range image.
    pub fn paper() -> Self {
        Self {
            frames: 3,
            azimuth_half_fov_deg: 56.0,
            elevation_half_fov_deg: 15.0,
            azimuth_bins: 112,
            elevation_bins: 16,
            max_range_m: 100.0,
            rcs_range_dbsm: [-20.0, 40.0],
            channels: [32, 64, 128, 128],
            heads: 4,
            ffn_ratio: 4,
            descriptor_dim: 256,
            gem_p: 3.0,
            positional: false,
        }
    }

    /// A quarter of the widths, for the CPU budget of TDFANet's `tiny`.
    pub fn tiny() -> Self {
        Self {
            channels: [8, 16, 32, 32],
            ..Self::paper()
        }
    }

    /// A preset by name (`paper`, `tiny`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason: String| Err(Error::InvalidConfig { key, reason });
        if self.frames == 0 {
            return bad("frames", "a window has at least one scan".into());
        }
        for (key, v) in [
            ("azimuth_half_fov_deg", self.azimuth_half_fov_deg),
            ("elevation_half_fov_deg", self.elevation_half_fov_deg),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 180.0) {
                return bad(key, format!("{v} is not in (0, 180]"));
            }
        }
        check_positive("max_range_m", self.max_range_m, "range")?;
        check_interval("rcs_range_dbsm", self.rcs_range_dbsm)?;
        if self.azimuth_bins == 0 || self.azimuth_bins > 4096 {
            return bad("azimuth_bins", format!("{}: 1 to 4096", self.azimuth_bins));
        }
        if self.elevation_bins == 0 || self.elevation_bins > 1024 {
            return bad(
                "elevation_bins",
                format!("{}: 1 to 1024", self.elevation_bins),
            );
        }
        if self.channels.contains(&0) || self.descriptor_dim == 0 || self.ffn_ratio == 0 {
            return bad("channels", "every width must be above zero".into());
        }
        if self.heads == 0 || !self.channels[3].is_multiple_of(self.heads) {
            return bad(
                "heads",
                format!("{} heads do not divide {}", self.heads, self.channels[3]),
            );
        }
        check_positive("gem_p", self.gem_p, "exponent")
    }
}

/// Post-LN transformer encoder layer: multi-head self-attention, then a
/// ReLU feed-forward, each added back and normalised (PyTorch's
/// `TransformerEncoderLayer`, as OverlapTransformer and SeqOT use it).
#[derive(Debug, Clone)]
struct EncoderLayer {
    qkv: Linear,
    out: Linear,
    ln1: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ln2: LayerNorm,
    heads: usize,
}

impl EncoderLayer {
    fn new(c: usize, heads: usize, ffn: usize, vb: VarBuilder<'_>) -> Result<Self> {
        Ok(Self {
            qkv: tdfa_stpdfa::linear_xavier(c, 3 * c, vb.pp("qkv"))?,
            out: tdfa_stpdfa::linear_xavier(c, c, vb.pp("out"))?,
            ln1: LayerNorm::new(c, 1e-5, vb.pp("ln1"))?,
            fc1: candle_nn::linear(c, ffn, vb.pp("fc1"))?,
            fc2: candle_nn::linear(ffn, c, vb.pp("fc2"))?,
            ln2: LayerNorm::new(c, 1e-5, vb.pp("ln2"))?,
            heads,
        })
    }

    /// Tokens `[B, n, C]` to `[B, n, C]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let (h, dh) = (self.heads, c / self.heads);
        let qkv = self.qkv.forward(x)?.reshape((b, n, 3, h, dh))?;
        let part = |i: usize| -> candle::Result<Tensor> {
            qkv.narrow(2, i, 1)?
                .squeeze(2)?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, v) = (part(0)?, part(1)?, part(2)?);
        let scores = (q.matmul(&k.t()?)? / (dh as f64).sqrt())?;
        // The composed softmax (the fused one has no backward).
        let attention = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let mixed = attention
            .matmul(&v)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, n, c))?;
        let x = self.ln1.forward(&(x + self.out.forward(&mixed)?)?)?;
        let ffn = self.fc2.forward(&self.fc1.forward(&x)?.relu()?)?;
        Ok(self.ln2.forward(&(x + ffn)?)?)
    }
}

/// SeqOT*. Variables `encoder.{b}.weight` and `.bias` (block b),
/// `spatial.*` and `temporal.*` (the two transformer layers), `head.*`,
/// and with `positional` `azimuth_embedding` and `frame_embedding`.
#[derive(Debug, Clone)]
pub struct SeqOt {
    cfg: SeqOtConfig,
    convs: Vec<(Conv, Tensor)>,
    spatial: EncoderLayer,
    temporal: EncoderLayer,
    head: GemHead,
    /// The azimuth `[1, cols, C]` and frame `[K, 1, C]` embeddings.
    positions: Option<(Tensor, Tensor)>,
    device: Device,
}

impl SeqOt {
    /// The model from `cfg`, its variables from `vb`.
    pub fn new(cfg: SeqOtConfig, vb: VarBuilder<'_>) -> Result<Self> {
        cfg.validate()?;
        let mut convs = Vec::with_capacity(4);
        let mut inp = RANGE_CHANNELS;
        for (b, &out) in cfg.channels.iter().enumerate() {
            let vb = vb.pp(format!("encoder.{b}"));
            let conv = Conv::new(inp, out, 3, 1, 1, vb.clone())?;
            let bias = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
            convs.push((conv, bias));
            inp = out;
        }
        let c = cfg.channels[3];
        let ffn = c * cfg.ffn_ratio;
        let head_cfg = StpdfaConfig {
            descriptor_dim: cfg.descriptor_dim,
            gem_p: cfg.gem_p,
            gem_regions: [1, 1],
            ..StpdfaConfig::tiny()
        };
        let init = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let positions = if cfg.positional {
            Some((
                vb.get_with_hints((1, cfg.azimuth_bins, c), "azimuth_embedding", init)?,
                vb.get_with_hints((cfg.frames, 1, c), "frame_embedding", init)?,
            ))
        } else {
            None
        };
        Ok(Self {
            positions,
            spatial: EncoderLayer::new(c, cfg.heads, ffn, vb.pp("spatial"))?,
            temporal: EncoderLayer::new(c, cfg.heads, ffn, vb.pp("temporal"))?,
            head: GemHead::new(c, &head_cfg, vb.pp("head"))?,
            device: vb.device().clone(),
            convs,
            cfg,
        })
    }

    /// Its configuration.
    pub fn config(&self) -> &SeqOtConfig {
        &self.cfg
    }

    /// Writes one scan's range image `[2, rows, cols]` (row 0 the highest
    /// elevation, column 0 the leftmost azimuth) into `out`: per pixel the
    /// nearest return's closeness and its normalised RCS.
    pub fn range_image(&self, scan: &RadarScan, out: &mut [f32]) -> Result<RasterReport> {
        let cfg = &self.cfg;
        let (rows, cols) = (cfg.elevation_bins, cfg.azimuth_bins);
        if out.len() != RANGE_CHANNELS * rows * cols {
            return Err(Error::Mismatch(format!(
                "a range image buffer of {} values for {rows} x {cols}",
                out.len()
            )));
        }
        out.fill(0.0);
        let [lo, hi] = cfg.rcs_range_dbsm;
        let (az_half, el_half) = (
            cfg.azimuth_half_fov_deg.to_radians(),
            cfg.elevation_half_fov_deg.to_radians(),
        );
        let (closeness, rcs) = out.split_at_mut(rows * cols);
        let mut report = RasterReport {
            points: scan.len(),
            ..Default::default()
        };
        let points = scan.x().iter().zip(scan.y()).zip(scan.z()).zip(scan.rcs());
        for (((&x, &y), &z), &r) in points {
            if !(x.is_finite() && y.is_finite() && z.is_finite() && r.is_finite()) {
                report.non_finite += 1;
                continue;
            }
            let range = (x * x + y * y + z * z).sqrt();
            // Azimuth positive to the left (y), columns left to right.
            let az = y.atan2(x);
            let el = if range > 0.0 { (z / range).asin() } else { 0.0 };
            let col = ((az_half - az) / (2.0 * az_half) * cols as f32).floor();
            let row = ((el_half - el) / (2.0 * el_half) * rows as f32).floor();
            if range >= cfg.max_range_m
                || !(0.0..cols as f32).contains(&col)
                || !(0.0..rows as f32).contains(&row)
            {
                report.outside += 1;
                continue;
            }
            let pixel = row as usize * cols + col as usize;
            let near = 1.0 - range / cfg.max_range_m;
            if near > closeness[pixel] {
                closeness[pixel] = near;
                rcs[pixel] = (r.clamp(lo, hi) - lo) / (hi - lo);
            }
            report.kept += 1;
        }
        Ok(report)
    }

    /// The range images `[N, 2, rows, cols]` of `scans`, with where each
    /// scan's points went.
    pub fn images(&self, scans: &[&RadarScan]) -> Result<(Tensor, Vec<RasterReport>)> {
        let shape = (
            RANGE_CHANNELS,
            self.cfg.elevation_bins,
            self.cfg.azimuth_bins,
        );
        image_batch(scans, shape, &self.device, |s, out| {
            self.range_image(s, out)
        })
    }

    /// Each image's column features `[N, cols, C]`: the four blocks (3x3
    /// convolution, ReLU, a 2x1 max-pool over the elevation), the
    /// remaining rows max-pooled, the spatial transformer over the
    /// columns.
    pub fn encode(&self, images: &Tensor) -> Result<Tensor> {
        let mut x = images.clone();
        for (conv, bias) in &self.convs {
            let c = bias.dim(0)?;
            x = conv
                .forward(&x)?
                .broadcast_add(&bias.reshape((1, c, 1, 1))?)?
                .relu()?;
            if x.dim(2)? >= 2 {
                x = max_pool2d(&x, (2, 1))?;
            }
        }
        // The rows left (one at 16 elevation bins) pooled by the same op,
        // not candle's reduce-max, whose backward gives each tied maximum
        // (an empty stretch of the image) the whole gradient. [N, C, rows,
        // cols] -> [N, cols, C].
        let rows = x.dim(2)?;
        let mut columns = max_pool2d(&x, (rows, 1))?
            .squeeze(2)?
            .transpose(1, 2)?
            .contiguous()?;
        if let Some((azimuth, _)) = &self.positions {
            columns = columns.broadcast_add(azimuth)?;
        }
        self.spatial.forward(&columns)
    }

    /// The descriptors `[B, descriptor_dim]` from each frame's column
    /// features (`[B, cols, C]` from [`Self::encode`], oldest first): the
    /// temporal transformer over all K frames' columns, the head's MLP and
    /// GeM, L2.
    pub fn describe_features(&self, frames: &[Tensor]) -> Result<Tensor> {
        let k = self.cfg.frames;
        if frames.len() != k {
            return Err(Error::Mismatch(format!(
                "{} frames' features, the model takes {k}",
                frames.len()
            )));
        }
        let tokens = match &self.positions {
            Some((_, frame)) => {
                let placed = frames
                    .iter()
                    .enumerate()
                    .map(|(f, x)| x.broadcast_add(&frame.get(f)?))
                    .collect::<candle::Result<Vec<_>>>()?;
                Tensor::cat(&placed, 1)?
            }
            None => Tensor::cat(frames, 1)?,
        };
        Ok(self.head.forward(&self.temporal.forward(&tokens)?)?)
    }

    /// The descriptors `[B, descriptor_dim]` of B windows' images, given
    /// frame-major (`[K B, 2, rows, cols]`: every window's oldest scan
    /// first).
    pub fn describe_images(&self, images: &Tensor, windows: usize) -> Result<Tensor> {
        check_frames(images, self.cfg.frames, windows)?;
        let features = self.encode(images)?;
        self.describe_features(&split_frames(&features, self.cfg.frames, windows)?)
    }
}
