//! The pillar feature net (Linear, BatchNorm, ReLU, max over the points) and
//! the scatter to a BEV pseudo-image.

use std::borrow::Borrow;

use candle::{DType, Device, Tensor, Var};
use candle_nn::{Init, Module, VarBuilder};
use tdfa_radar::RadarScan;

use crate::config::{BevConfig, POINT_FEATURES};
use crate::error::{Error, Result};
use crate::pillars::{PillarBatch, PillarReport, Pillarizer};
use crate::scatter::{ScatterPath, scatter_pillars};

/// Names of the variables that are statistics, not trained weights: an
/// optimiser must skip them.
pub const BUFFER_NAMES: [&str; 2] = ["running_mean", "running_var"];

/// Whether the variable named `name` (a full `VarMap` path) is a buffer.
pub fn is_buffer(name: &str) -> bool {
    BUFFER_NAMES
        .iter()
        .any(|b| name.rsplit('.').next() == Some(b))
}

/// BatchNorm over the channels of the real points only: padding enters
/// neither the batch statistics nor the running ones.
///
/// Training normalises by the batch's (biased) statistics and moves the
/// running mean and the running (unbiased) variance by `momentum`;
/// evaluation normalises by the running statistics (PyTorch's semantics).
#[derive(Debug, Clone)]
pub struct MaskedBatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    eps: f64,
    momentum: f64,
}

impl MaskedBatchNorm {
    /// `weight` 1, `bias` 0, running mean 0 and variance 1, or the values
    /// in `vb`.
    pub fn new(channels: usize, eps: f64, momentum: f64, vb: VarBuilder<'_>) -> Result<Self> {
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        let running_mean = vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?;
        let running_var = vb.get_with_hints(channels, "running_var", Init::Const(1.0))?;
        Ok(Self {
            weight,
            bias,
            running_mean: Var::from_tensor(&running_mean)?,
            running_var: Var::from_tensor(&running_var)?,
            eps,
            momentum,
        })
    }

    /// The running mean.
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running variance.
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    /// Normalises `x` `[N, C]`; `mask` `[N, 1]` marks the `valid` real rows.
    pub fn forward(&self, x: &Tensor, mask: &Tensor, valid: usize, train: bool) -> Result<Tensor> {
        let (mean, var) = if train && valid > 0 {
            let n = valid as f64;
            let mean = (x.broadcast_mul(mask)?.sum(0)? / n)?;
            let centred = x.broadcast_sub(&mean)?;
            let var = (centred.sqr()?.broadcast_mul(mask)?.sum(0)? / n)?;
            // Running statistics move outside the graph.
            let unbiased = if valid > 1 { n / (n - 1.0) } else { 1.0 };
            let m = self.momentum;
            let rm = ((self.running_mean.as_tensor() * (1.0 - m))? + (mean.detach() * m)?)?;
            let rv =
                ((self.running_var.as_tensor() * (1.0 - m))? + (var.detach() * (m * unbiased))?)?;
            self.running_mean.set(&rm)?;
            self.running_var.set(&rv)?;
            (mean, var)
        } else {
            (
                self.running_mean.as_tensor().detach(),
                self.running_var.as_tensor().detach(),
            )
        };
        let scale = (var + self.eps)?.sqrt()?.recip()?.mul(&self.weight)?;
        Ok(x.broadcast_sub(&mean)?
            .broadcast_mul(&scale)?
            .broadcast_add(&self.bias)?)
    }
}

/// The pillar feature net of PointPillars and its scatter to the BEV grid:
/// per point Linear(10 -> C, no bias), [`MaskedBatchNorm`], ReLU; the max
/// over a pillar's points (padding never wins: it is zeroed after the
/// ReLU); each pillar's C features written to its cell of a `[B, C, H, W]`
/// map by [`scatter_pillars`], zero where there is no pillar.
#[derive(Debug, Clone)]
pub struct PillarFeatureNet {
    pillarizer: Pillarizer,
    linear: candle_nn::Linear,
    norm: MaskedBatchNorm,
    device: Device,
    dtype: DType,
}

impl PillarFeatureNet {
    /// The net for `cfg`, its variables from `vb` (`linear.weight`,
    /// `norm.{weight, bias, running_mean, running_var}`).
    pub fn new(cfg: BevConfig, vb: VarBuilder<'_>) -> Result<Self> {
        let pillarizer = Pillarizer::new(cfg)?;
        let c = pillarizer.config().channels;
        let linear = candle_nn::linear_no_bias(POINT_FEATURES, c, vb.pp("linear"))?;
        let norm = MaskedBatchNorm::new(
            c,
            pillarizer.config().bn_eps,
            pillarizer.config().bn_momentum,
            vb.pp("norm"),
        )?;
        Ok(Self {
            pillarizer,
            linear,
            norm,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// The pillarizer (and through it the configuration).
    pub fn pillarizer(&self) -> &Pillarizer {
        &self.pillarizer
    }

    /// The BatchNorm, for its running statistics.
    pub fn norm(&self) -> &MaskedBatchNorm {
        &self.norm
    }

    /// Channels of the map.
    pub fn channels(&self) -> usize {
        self.pillarizer.config().channels
    }

    /// Pillarizes and encodes a batch of scans of any sizes: the BEV maps
    /// `[B, C, H, W]` and, per scan, where its points went.
    pub fn encode<S: Borrow<RadarScan>>(
        &self,
        scans: &[S],
        train: bool,
    ) -> Result<(Tensor, Vec<PillarReport>)> {
        let batch = self.pillarizer.pillarize_batch(scans)?;
        let map = self.forward(&batch, train)?;
        Ok((map, batch.reports))
    }

    /// The feature of every pillar, `[P, C]`.
    ///
    /// Only the real points are computed: they are gathered from the padded
    /// `[P, M, 10]` layout into `[N, 10]`, mapped and normalised, and the
    /// max over each pillar is taken over a `[P, M', C]` layout whose
    /// `M'` is the fullest pillar's count, padded with a very negative
    /// value. Since ReLU is monotonic, `max relu(a) = relu(max a)`: the
    /// result equals the masked max over all `M` slots, and radar pillars
    /// (a point or two each) cost a fraction of the padded work.
    pub fn pillar_features(&self, batch: &PillarBatch, train: bool) -> Result<Tensor> {
        self.check(batch)?;
        let (p, m, c) = (batch.len(), batch.max_points, self.channels());
        if p == 0 {
            return Ok(Tensor::zeros((0, c), self.dtype, &self.device)?);
        }
        let n = batch.points();
        let widest = batch.counts.iter().copied().max().unwrap_or(0) as usize;
        let mut points = Vec::with_capacity(n * POINT_FEATURES);
        // Row of each (pillar, slot) in the point features; `n` is the
        // padding row.
        let mut slots = Vec::with_capacity(p * widest);
        for (k, &count) in batch.counts.iter().enumerate() {
            let count = count as usize;
            let at = k * m * POINT_FEATURES;
            slots.extend((0..count).map(|q| (points.len() / POINT_FEATURES + q) as u32));
            slots.extend(std::iter::repeat_n(n as u32, widest - count));
            points.extend_from_slice(&batch.features[at..at + count * POINT_FEATURES]);
        }
        let x =
            Tensor::from_vec(points, (n, POINT_FEATURES), &self.device)?.to_dtype(self.dtype)?;
        let ones = Tensor::ones((n, 1), self.dtype, &self.device)?;
        let x = self.linear.forward(&x)?;
        let x = self.norm.forward(&x, &ones, n, train)?;
        let pad = Tensor::full(-1e30f32, (1, c), &self.device)?.to_dtype(self.dtype)?;
        let slots = Tensor::from_vec(slots, p * widest, &self.device)?;
        let padded = Tensor::cat(&[&x, &pad], 0)?
            .index_select(&slots, 0)?
            .reshape((p, widest, c))?;
        // The max as the first maximum, gathered: two points tie when they
        // are the same point twice (a recording that repeats a point), and
        // candle's reduce-max would give each copy the whole gradient. The
        // padding never ties a point.
        let first = padded.detach().argmax_keepdim(1)?;
        let pooled = padded.gather(&first, 1)?.squeeze(1)?;
        Ok(pooled.relu()?)
    }

    /// The BEV maps `[B, C, H, W]` of a pillarized batch.
    pub fn forward(&self, batch: &PillarBatch, train: bool) -> Result<Tensor> {
        let features = self.pillar_features(batch, train)?;
        scatter_pillars(
            &features,
            &batch.cells,
            batch.batch_size(),
            batch.grid,
            ScatterPath::Auto,
        )
    }

    /// Like [`Self::encode`], but one `[1, C, H, W]` map per scan. The
    /// BatchNorm statistics still span the whole batch.
    ///
    /// Prefer it for windows of large grids: separate maps are smaller
    /// allocations (13.7 MB a `paper` map, against 41 MB for three in one
    /// tensor, past the 32 MB where glibc's malloc maps fresh pages on every
    /// call), and a streaming recogniser keeps each scan's map anyway.
    pub fn encode_per_scan<S: Borrow<RadarScan>>(
        &self,
        scans: &[S],
        train: bool,
    ) -> Result<(Vec<Tensor>, Vec<PillarReport>)> {
        let batch = self.pillarizer.pillarize_batch(scans)?;
        let maps = self.forward_per_scan(&batch, train)?;
        Ok((maps, batch.reports))
    }

    /// The BEV map `[1, C, H, W]` of each scan of a pillarized batch.
    pub fn forward_per_scan(&self, batch: &PillarBatch, train: bool) -> Result<Vec<Tensor>> {
        let features = self.pillar_features(batch, train)?;
        let (h, w) = batch.grid;
        let plane = (h * w) as u32;
        let mut maps = Vec::with_capacity(batch.batch_size());
        let mut start = 0;
        for b in 0..batch.batch_size() {
            let offset = b as u32 * plane;
            let len = batch.cells[start..]
                .iter()
                .take_while(|&&c| c / plane == b as u32)
                .count();
            let cells: Vec<u32> = batch.cells[start..start + len]
                .iter()
                .map(|c| c - offset)
                .collect();
            let f = features.narrow(0, start, len)?;
            maps.push(scatter_pillars(
                &f,
                &cells,
                1,
                batch.grid,
                ScatterPath::Auto,
            )?);
            start += len;
        }
        Ok(maps)
    }

    fn check(&self, batch: &PillarBatch) -> Result<()> {
        let want = (
            self.pillarizer.grid(),
            self.pillarizer.config().max_points_per_pillar,
        );
        if (batch.grid, batch.max_points) != want {
            return Err(Error::Mismatch(format!(
                "pillars of grid {:?} with {} points each, but the net is for {:?} with {}",
                batch.grid, batch.max_points, want.0, want.1
            )));
        }
        let p = batch.len();
        if batch.features.len() != p * batch.max_points * POINT_FEATURES
            || batch.mask.len() != p * batch.max_points
            || batch.counts.len() != p
        {
            return Err(Error::Mismatch("pillar arrays of different lengths".into()));
        }
        let cells = (batch.grid.0 * batch.grid.1 * batch.batch_size()) as u64;
        if let Some(bad) = batch.cells.iter().find(|&&c| u64::from(c) >= cells) {
            return Err(Error::Mismatch(format!(
                "pillar cell {bad} outside the batch's {cells} cells"
            )));
        }
        Ok(())
    }
}
