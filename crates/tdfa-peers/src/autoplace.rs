//! AutoPlace* (Cai et al., ICRA 2022), adapted to a 4D radar as TDFANet's
//! Table I does: each scan of a window (its dynamic points already
//! removed by the caller, as AutoPlace removes them by Doppler) becomes a
//! BEV image of 1 m cells; a VGG-style spatial encoder (four blocks of two
//! 3x3 convolutions with ReLU and a 2x2 max-pool) ends in a per-pixel L2
//! normalisation, a 2x2 max-pool and another; the flattened feature of
//! each scan feeds an LSTM over the K scans, whose last output,
//! L2-normalised, is the descriptor. The RCS-histogram re-ranking of its
//! top candidates is [`crate::rcs`].
//!
//! Adapted, and said so in the config: the image covers the radar's field
//! of view (72 x 80 cells forward and to each side, where AutoPlace's
//! nuScenes images were 200 x 200 around the car), its two channels are
//! occupancy and the strongest RCS of the cell (normalised over
//! `rcs_range_dbsm`), and the LSTM's width is the descriptor size of
//! TDFANet (256), so that both search the same index.

use candle::{Device, Tensor};
use candle_nn::rnn::{LSTM, LSTMConfig, LSTMState, RNN};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};
use tdfa_radar::RadarScan;
use tdfa_stpdfa::Conv;

use crate::error::{Error, Result, check_interval, check_positive};
use crate::pool::max_pool2d;

/// Channels of a scan's image: occupancy, then the cell's strongest RCS.
pub const IMAGE_CHANNELS: usize = 2;

/// AutoPlace*'s sizes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutoPlaceConfig {
    /// Scans per window K (the LSTM's steps).
    pub frames: usize,
    /// `[min, max)` forward range of the image (m, radar frame).
    pub x_range_m: [f32; 2],
    /// `[min, max)` lateral range of the image (m).
    pub y_range_m: [f32; 2],
    /// The image's cell size (m); AutoPlace's is 1.
    pub cell_m: f32,
    /// RCS (dBsm) mapped to 0 and 1 in the RCS channel, clamped outside.
    pub rcs_range_dbsm: [f32; 2],
    /// Output channels of the four encoder blocks (AutoPlace: 64, 128,
    /// 256, 256).
    pub channels: [usize; 4],
    /// The LSTM's width: the descriptor size.
    pub descriptor_dim: usize,
}

impl AutoPlaceConfig {
    /// AutoPlace's encoder widths over the radar's field of view.
    pub fn paper() -> Self {
        Self {
            frames: 3,
            x_range_m: [0.0, 72.0],
            y_range_m: [-40.0, 40.0],
            cell_m: 1.0,
            rcs_range_dbsm: [-20.0, 40.0],
            channels: [64, 128, 256, 256],
            descriptor_dim: 256,
        }
    }

    /// A quarter of the widths, for the CPU budget of TDFANet's `tiny`.
    pub fn tiny() -> Self {
        Self {
            channels: [16, 32, 64, 64],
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

    /// The image's rows (along x) and columns (along y).
    pub fn grid(&self) -> (usize, usize) {
        let cells = |r: [f32; 2]| ((r[1] - r[0]) / self.cell_m).round().max(0.0) as usize;
        (cells(self.x_range_m), cells(self.y_range_m))
    }

    /// The encoder's output grid: five 2x2 max-pools, each rounding down.
    pub fn feature_grid(&self) -> (usize, usize) {
        let (rows, cols) = self.grid();
        (rows >> 5, cols >> 5)
    }

    /// The flattened feature of one scan, the LSTM's input size.
    pub fn feature_dim(&self) -> usize {
        let (h, w) = self.feature_grid();
        self.channels[3] * h * w
    }

    /// Checks every value: a whole number of cells (to 1e-3 of one), an
    /// image large enough for the five pools, widths above zero.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, reason: String| Err(Error::InvalidConfig { key, reason });
        if self.frames == 0 {
            return bad("frames", "a window has at least one scan".into());
        }
        check_positive("cell_m", self.cell_m, "size")?;
        for (key, r) in [("x_range_m", self.x_range_m), ("y_range_m", self.y_range_m)] {
            check_interval(key, r)?;
            let cells = (r[1] - r[0]) / self.cell_m;
            if (cells - cells.round()).abs() > 1e-3 {
                return bad(key, format!("{cells} cells of {} m", self.cell_m));
            }
        }
        check_interval("rcs_range_dbsm", self.rcs_range_dbsm)?;
        if self.channels.contains(&0) || self.descriptor_dim == 0 {
            return bad("channels", "every width must be above zero".into());
        }
        let (h, w) = self.feature_grid();
        if h == 0 || w == 0 {
            return bad(
                "x_range_m",
                format!(
                    "a {:?} image is under 32 cells a side: nothing is left after five pools",
                    self.grid()
                ),
            );
        }
        Ok(())
    }
}

/// Where the points of one scan went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RasterReport {
    /// Points in the scan.
    pub points: usize,
    /// Points in some cell of the image.
    pub kept: usize,
    /// Points outside the image.
    pub outside: usize,
    /// Points with a NaN or infinite coordinate or RCS.
    pub non_finite: usize,
}

/// AutoPlace*: the encoder and the LSTM. Variables `encoder.{b}.{l}.weight`
/// and `.bias` (block b, layer l), `lstm.*` (candle's LSTM names).
#[derive(Debug, Clone)]
pub struct AutoPlace {
    cfg: AutoPlaceConfig,
    layers: Vec<(Conv, Tensor)>,
    lstm: LSTM,
    device: Device,
}

/// The images `[N, C, H, W]` of `scans`, each written by `raster` into its
/// `C H W` values, with where each scan's points went: AutoPlace*'s BEV
/// images and SeqOT*'s range images alike.
pub(crate) fn image_batch<F>(
    scans: &[&RadarScan],
    (c, h, w): (usize, usize, usize),
    device: &Device,
    raster: F,
) -> Result<(Tensor, Vec<RasterReport>)>
where
    F: Fn(&RadarScan, &mut [f32]) -> Result<RasterReport>,
{
    let size = c * h * w;
    let mut data = vec![0f32; scans.len() * size];
    let reports = scans
        .iter()
        .zip(data.chunks_mut(size))
        .map(|(scan, out)| raster(scan, out))
        .collect::<Result<Vec<_>>>()?;
    let images = Tensor::from_vec(data, (scans.len(), c, h, w), device)?;
    Ok((images, reports))
}

/// Checks that frame-major `images` `[K B, ..]` hold K frames of B windows.
pub(crate) fn check_frames(images: &Tensor, k: usize, windows: usize) -> Result<()> {
    if images.dim(0)? != k * windows {
        return Err(Error::Mismatch(format!(
            "{} images for {windows} windows of {k} scans",
            images.dim(0)?
        )));
    }
    Ok(())
}

/// Frame-major features `[K B, ..]` split into the K frames' `[B, ..]`.
pub(crate) fn split_frames(features: &Tensor, k: usize, windows: usize) -> Result<Vec<Tensor>> {
    Ok((0..k)
        .map(|f| features.narrow(0, f * windows, windows))
        .collect::<candle::Result<Vec<_>>>()?)
}

/// `x / |x|` over dimension 1, with a floor under the norm as PyTorch's
/// `F.normalize` has (a zero vector stays zero, with a finite gradient).
pub(crate) fn l2_normalise(x: &Tensor) -> Result<Tensor> {
    let norm = (x.sqr()?.sum_keepdim(1)? + 1e-12)?.sqrt()?;
    Ok(x.broadcast_div(&norm)?)
}

impl AutoPlace {
    /// The model from `cfg`, its variables from `vb`.
    pub fn new(cfg: AutoPlaceConfig, vb: VarBuilder<'_>) -> Result<Self> {
        cfg.validate()?;
        let mut layers = Vec::with_capacity(8);
        let mut inp = IMAGE_CHANNELS;
        for (b, &out) in cfg.channels.iter().enumerate() {
            for l in 0..2 {
                let vb = vb.pp(format!("encoder.{b}.{l}"));
                let conv = Conv::new(inp, out, 3, 1, 1, vb.clone())?;
                let bias = vb.get_with_hints(out, "bias", Init::Const(0.0))?;
                layers.push((conv, bias));
                inp = out;
            }
        }
        let lstm = candle_nn::rnn::lstm(
            cfg.feature_dim(),
            cfg.descriptor_dim,
            LSTMConfig::default(),
            vb.pp("lstm"),
        )?;
        Ok(Self {
            device: vb.device().clone(),
            cfg,
            layers,
            lstm,
        })
    }

    /// Its configuration.
    pub fn config(&self) -> &AutoPlaceConfig {
        &self.cfg
    }

    /// Writes one scan's image, `[2, H, W]` row-major, into `out` (zeroed
    /// first): occupancy, then the strongest normalised RCS of the cell.
    pub fn raster(&self, scan: &RadarScan, out: &mut [f32]) -> Result<RasterReport> {
        let (rows, cols) = self.cfg.grid();
        if out.len() != IMAGE_CHANNELS * rows * cols {
            return Err(Error::Mismatch(format!(
                "an image buffer of {} values for a {rows} x {cols} image",
                out.len()
            )));
        }
        out.fill(0.0);
        let [x0, _] = self.cfg.x_range_m;
        let [y0, _] = self.cfg.y_range_m;
        let [lo, hi] = self.cfg.rcs_range_dbsm;
        let (occupancy, rcs) = out.split_at_mut(rows * cols);
        let mut report = RasterReport {
            points: scan.len(),
            ..Default::default()
        };
        for (((&x, &y), &z), &r) in scan.x().iter().zip(scan.y()).zip(scan.z()).zip(scan.rcs()) {
            if !(x.is_finite() && y.is_finite() && z.is_finite() && r.is_finite()) {
                report.non_finite += 1;
                continue;
            }
            let i = ((x - x0) / self.cfg.cell_m).floor();
            let j = ((y - y0) / self.cfg.cell_m).floor();
            if !(0.0..rows as f32).contains(&i) || !(0.0..cols as f32).contains(&j) {
                report.outside += 1;
                continue;
            }
            let cell = i as usize * cols + j as usize;
            occupancy[cell] = 1.0;
            rcs[cell] = rcs[cell].max((r.clamp(lo, hi) - lo) / (hi - lo));
            report.kept += 1;
        }
        Ok(report)
    }

    /// The images `[N, 2, H, W]` of `scans`, with where each scan's
    /// points went.
    pub fn images(&self, scans: &[&RadarScan]) -> Result<(Tensor, Vec<RasterReport>)> {
        let (rows, cols) = self.cfg.grid();
        let shape = (IMAGE_CHANNELS, rows, cols);
        image_batch(scans, shape, &self.device, |s, out| self.raster(s, out))
    }

    /// Each image's feature `[N, feature_dim]`: the encoder, the per-pixel
    /// L2 normalisation, the last 2x2 pool and the normalisation again,
    /// flattened.
    pub fn encode(&self, images: &Tensor) -> Result<Tensor> {
        let mut x = images.clone();
        for (k, (conv, bias)) in self.layers.iter().enumerate() {
            let c = bias.dim(0)?;
            x = conv
                .forward(&x)?
                .broadcast_add(&bias.reshape((1, c, 1, 1))?)?
                .relu()?;
            if k % 2 == 1 {
                x = max_pool2d(&x, (2, 2))?;
            }
        }
        let x = l2_normalise(&max_pool2d(&l2_normalise(&x)?, (2, 2))?)?;
        Ok(x.flatten_from(1)?)
    }

    /// The descriptors `[B, descriptor_dim]` of B windows' images, given
    /// frame-major (`[K B, 2, H, W]`: every window's oldest scan first):
    /// the LSTM over each window's K features, its last output normalised.
    pub fn describe_images(&self, images: &Tensor, windows: usize) -> Result<Tensor> {
        check_frames(images, self.cfg.frames, windows)?;
        let features = self.encode(images)?;
        self.describe_features(&split_frames(&features, self.cfg.frames, windows)?)
    }

    /// The descriptors `[B, descriptor_dim]` from each frame's features
    /// (`[B, feature_dim]` from [`Self::encode`], oldest first): what a
    /// streaming caller that keeps each scan's feature runs per window.
    pub fn describe_features(&self, frames: &[Tensor]) -> Result<Tensor> {
        let k = self.cfg.frames;
        if frames.len() != k {
            return Err(Error::Mismatch(format!(
                "{} frames' features, the model takes {k}",
                frames.len()
            )));
        }
        let mut state: LSTMState = self.lstm.zero_state(frames[0].dim(0)?)?;
        for step in frames {
            state = self.lstm.step(step, &state)?;
        }
        l2_normalise(state.h())
    }

    /// The descriptors `[B, descriptor_dim]` of B windows of scans, each
    /// oldest first with K scans, and where each scan's points went
    /// (window by window, oldest first).
    pub fn describe(&self, windows: &[&[RadarScan]]) -> Result<(Tensor, Vec<RasterReport>)> {
        let k = self.cfg.frames;
        if windows.is_empty() || windows.iter().any(|w| w.len() != k) {
            return Err(Error::Mismatch(format!(
                "windows of {:?} scans, the model takes {k}",
                windows.iter().map(|w| w.len()).collect::<Vec<_>>()
            )));
        }
        let scans: Vec<&RadarScan> = (0..k)
            .flat_map(|f| windows.iter().map(move |w| &w[f]))
            .collect();
        let (images, frame_major) = self.images(&scans)?;
        let b = windows.len();
        let reports = (0..b)
            .flat_map(|w| (0..k).map(move |f| (w, f)))
            .map(|(w, f)| frame_major[f * b + w])
            .collect();
        Ok((self.describe_images(&images, b)?, reports))
    }
}
