//! [`TdfaNet`]: the whole model wired from the crates, and its config.

use std::borrow::Borrow;
use std::collections::HashMap;

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use tdfa_align::{AlignConfig, Aligner, FrameOffset, Grid, MotionSample, Trajectory};
use tdfa_bev::{BevConfig, PillarFeatureNet};
use tdfa_peers::{AutoPlaceConfig, MinkLoc3dConfig, Peer, PeerConfig, SeqOtConfig};
use tdfa_radar::{
    ChaCha8Rng, EgoVelocityConfig, EgoVelocityEstimator, RadarScan, remove_dynamic_points,
};
use tdfa_retrieval::Whitening;
use tdfa_stpdfa::{Stpdfa, StpdfaConfig};

use crate::{Error, Result};

/// The model: which of the paper's components run, and each crate's
/// configuration. Every key is documented in `configs/*.toml`; unknown keys
/// are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Scans per window, `K` (the newest and K - 1 older).
    pub frames: usize,
    /// Dynamic point removal (Table II's DPR).
    pub dpr: bool,
    /// The RANSAC inlier threshold of the ego-velocity (m/s).
    pub dpr_threshold_mps: f64,
    /// Trajectory-guided feature alignment (Table II's FA).
    pub alignment: bool,
    /// The BEV encoder.
    pub bev: BevConfig,
    /// The alignment.
    pub align: AlignConfig,
    /// Beyond the paper, off by default: the alignment translates each of
    /// the pyramid's levels `l` by the trajectory's offset over `2^l`
    /// instead of the BEV map before the pyramid, so that each scan's
    /// pyramid depends on that scan alone. Streaming's cached pyramid
    /// ([`TdfaNet::describe_cached`], the pyramid once per scan rather
    /// than K times) is then this model's exact path. Translation only
    /// (`align.use_yaw_rate` off); without the pyramid it is the map's
    /// alignment. Absent in a config written before it: off (and written
    /// only when on, so that other configs read as before).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub align_levels: bool,
    /// The aggregator and the head (its `pyramid` and `deformable` are
    /// Table II's TSP and DA).
    pub stpdfa: StpdfaConfig,
    /// Learned whitening of the descriptors (beyond the paper); absent in
    /// a config written before it: off.
    #[serde(default)]
    pub whitening: WhiteningConfig,
    /// The network between the front end and the descriptor. Absent:
    /// TDFANet (`bev`, the alignment, `stpdfa`). An `[autoplace]` table:
    /// Table I's AutoPlace* (tdfa-peers) on the same front end (DPR, the
    /// ego-velocity), the same training and evaluation; it takes the
    /// front end's scans as they are (`alignment` must be off: its LSTM
    /// sees the window unaligned, as AutoPlace's does), and `bev` and
    /// `stpdfa` go unused.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub autoplace: Option<AutoPlaceConfig>,
    /// A `[seqot]` table: Table I's SeqOT* instead, the same way
    /// (alignment off: it sees the window unaligned, as SeqOT does).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seqot: Option<SeqOtConfig>,
    /// A `[minkloc3d]` table: Table I's MinkLoc3D instead, the same way; a
    /// single-scan method, it describes each window by its newest scan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub minkloc3d: Option<MinkLoc3dConfig>,
}

/// Learned whitening ([`tdfa_retrieval::Whitening`]): fitted by the
/// trainer on the training frames' descriptors after every epoch, kept in
/// the checkpoint, and applied to every descriptor in evaluation (not in
/// the training loss). Beyond the paper.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WhiteningConfig {
    /// Whether the trainer fits it.
    pub fit: bool,
    /// The eigenvalues' shrinkage towards the largest (at least 0).
    pub shrinkage: f64,
    /// The fit describes at most this many training windows, evenly
    /// spread over them, so that its cost at each epoch's end does not
    /// grow with the training set (13 towns' 15 600 windows took over 8
    /// minutes an epoch). Configs written before it take the default.
    #[serde(default = "default_whitening_windows")]
    pub max_windows: usize,
}

/// [`WhiteningConfig::max_windows`]'s default.
fn default_whitening_windows() -> usize {
    4096
}

impl Default for WhiteningConfig {
    fn default() -> Self {
        Self {
            fit: false,
            shrinkage: 1e-3,
            max_windows: default_whitening_windows(),
        }
    }
}

impl ModelConfig {
    /// DESIGN.md's `paper` preset.
    pub fn paper() -> Self {
        Self {
            frames: 3,
            dpr: true,
            dpr_threshold_mps: EgoVelocityConfig::default().inlier_threshold_mps,
            alignment: true,
            bev: BevConfig::paper(),
            align: AlignConfig::default(),
            align_levels: false,
            stpdfa: StpdfaConfig::paper(),
            whitening: WhiteningConfig::default(),
            autoplace: None,
            seqot: None,
            minkloc3d: None,
        }
    }

    /// DESIGN.md's `tiny` preset, for the CPU demo and the tests, with
    /// three additions beyond the paper that the demo world measured
    /// better (docs/results.md): GeM over the occupied cells and the
    /// identity initialisation (`StpdfaConfig::tiny`), and the learned
    /// whitening.
    pub fn tiny() -> Self {
        Self {
            bev: BevConfig::tiny(),
            stpdfa: StpdfaConfig::tiny(),
            whitening: WhiteningConfig {
                fit: true,
                ..WhiteningConfig::default()
            },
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

    /// This config's front end, whitening and window with `peer` as the
    /// network (alignment off, the peer's window this config's `frames`).
    pub fn with_peer(mut self, peer: PeerConfig) -> Self {
        self.alignment = false;
        self.autoplace = None;
        self.seqot = None;
        self.minkloc3d = None;
        match peer.with_frames(self.frames) {
            PeerConfig::AutoPlace(c) => self.autoplace = Some(c),
            PeerConfig::SeqOt(c) => self.seqot = Some(c),
            PeerConfig::MinkLoc3d(c) => self.minkloc3d = Some(c),
        }
        self
    }

    /// The peer that is the network, if one is (the first of the tables
    /// given; [`Self::validate`] refuses two).
    pub fn peer(&self) -> Option<PeerConfig> {
        self.peers().into_iter().next()
    }

    fn peers(&self) -> Vec<PeerConfig> {
        let mut peers = Vec::new();
        peers.extend(self.autoplace.clone().map(PeerConfig::AutoPlace));
        peers.extend(self.seqot.clone().map(PeerConfig::SeqOt));
        peers.extend(self.minkloc3d.clone().map(PeerConfig::MinkLoc3d));
        peers
    }

    /// The network's name: `tdfanet`, or the peer's (`autoplace`, `seqot`,
    /// `minkloc3d`).
    pub fn network(&self) -> &'static str {
        self.peer().map_or("tdfanet", |p| p.name())
    }

    /// The network's name in reports: `TDFANet`, `AutoPlace*`, `SeqOT*`,
    /// `MinkLoc3D`.
    pub fn method(&self) -> &'static str {
        self.peer().map_or("TDFANet", |p| p.method())
    }

    /// The descriptor's size.
    pub fn descriptor_dim(&self) -> usize {
        self.peer()
            .map_or(self.stpdfa.descriptor_dim, |p| p.descriptor_dim())
    }

    /// The plain variant of Table II: every component off.
    pub fn plain(mut self) -> Self {
        self.dpr = false;
        self.alignment = false;
        self.stpdfa.pyramid = false;
        self.stpdfa.deformable = false;
        self
    }

    /// Parses a TOML config; an unknown key or a wrong type is an error
    /// that names it (with its line).
    pub fn from_toml(text: &str) -> Result<Self> {
        let cfg: Self = toml::from_str(text).map_err(|e| {
            // One line: the message, and the line it points at (which
            // names the key).
            let at = e.span().map(|span| {
                let start = span.start.min(text.len());
                let line = text[..start].matches('\n').count() + 1;
                let src = text.lines().nth(line - 1).unwrap_or("").trim();
                format!(" (line {line}: `{src}`)")
            });
            Error::Config(format!("{}{}", e.message().trim(), at.unwrap_or_default()))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::Config(e.to_string()))
    }

    /// Checks each part and that they fit together.
    pub fn validate(&self) -> Result<()> {
        if self.frames == 0 {
            return Err(Error::Config("`frames` must be at least 1".into()));
        }
        if !(self.dpr_threshold_mps.is_finite() && self.dpr_threshold_mps > 0.0) {
            return Err(Error::Config(format!(
                "`dpr_threshold_mps` = {} must be positive",
                self.dpr_threshold_mps
            )));
        }
        self.bev.validate()?;
        self.align.validate()?;
        self.stpdfa.validate()?;
        if self.align_levels && self.align.use_yaw_rate {
            return Err(Error::Config(
                "`align_levels` translates the pyramid's levels, and `align.use_yaw_rate` rotates: \
                 turn one off"
                    .into(),
            ));
        }
        if !(self.whitening.shrinkage.is_finite() && self.whitening.shrinkage >= 0.0) {
            return Err(Error::Config(format!(
                "`whitening.shrinkage` = {} must be at least 0",
                self.whitening.shrinkage
            )));
        }
        if self.whitening.max_windows < 2 {
            return Err(Error::Config(format!(
                "`whitening.max_windows` = {} must be at least 2",
                self.whitening.max_windows
            )));
        }
        let peers = self.peers();
        if peers.len() > 1 {
            return Err(Error::Config(format!(
                "one network at a time: [{}] are all given",
                peers
                    .iter()
                    .map(|p| p.name())
                    .collect::<Vec<_>>()
                    .join("], [")
            )));
        }
        if let Some(p) = peers.first() {
            p.validate()?;
            if let Some(frames) = p.frames()
                && frames != self.frames
            {
                return Err(Error::Config(format!(
                    "`{}.frames` = {frames} but `frames` = {}",
                    p.name(),
                    self.frames
                )));
            }
            if self.alignment {
                return Err(Error::Config(format!(
                    "{} takes its window unaligned: set `alignment = false`",
                    p.method()
                )));
            }
        }
        if self.bev.channels != self.stpdfa.channels {
            return Err(Error::Config(format!(
                "`bev.channels` = {} but `stpdfa.channels` = {}",
                self.bev.channels, self.stpdfa.channels
            )));
        }
        Ok(())
    }

    /// The BEV grid as the alignment sees it.
    pub fn grid(&self) -> Grid {
        let (rows, cols) = self.bev.grid();
        Grid {
            x_min_m: f64::from(self.bev.x_range_m[0]),
            y_min_m: f64::from(self.bev.y_range_m[0]),
            cell_m: self.bev.pillar_size_m.map(f64::from),
            rows,
            cols,
        }
    }
}

/// The network between the front end and the descriptor.
#[derive(Debug, Clone)]
enum Body {
    /// The BEV encoder and the aggregator.
    Tdfa {
        bev: PillarFeatureNet,
        aggregator: Stpdfa,
    },
    /// One of Table I's peers.
    Peer(Peer),
}

/// What became of a scan's ego-velocity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionStatus {
    /// Estimated.
    Estimated,
    /// The estimate failed (too few points, no consensus, degenerate
    /// geometry): the scan keeps all its points and counts as standing
    /// still for the alignment.
    Failed,
}

/// A scan after the front end (DPR and ego-velocity): what the BEV encoder
/// and the alignment take.
#[derive(Debug, Clone)]
pub struct FrontEnd {
    /// The points the BEV encoder sees (the static ones with DPR).
    pub scan: RadarScan,
    /// The ego-velocity and timestamp for the alignment.
    pub motion: MotionSample,
    /// Whether the velocity was estimated.
    pub status: MotionStatus,
}

/// TDFANet: DPR (tdfa-radar), the pillar feature net (tdfa-bev), the
/// alignment (tdfa-align), the aggregator and head (tdfa-stpdfa).
/// Variables: `bev.*`, `stpdfa.*`. With [`ModelConfig::autoplace`] the
/// network after the same front end is AutoPlace* (variables
/// `autoplace.*`; SeqOT*'s `seqot.*`, MinkLoc3D's `minkloc3d.*`), trained,
/// whitened, evaluated and streamed the same way.
#[derive(Debug, Clone)]
pub struct TdfaNet {
    cfg: ModelConfig,
    estimator: EgoVelocityEstimator,
    body: Body,
    aligner: Aligner,
    device: Device,
    /// The learned whitening, with its mean `[1, d]` and transposed
    /// projection `[d, d']` as tensors.
    whitening: Option<(Whitening, Tensor, Tensor)>,
}

impl TdfaNet {
    /// The model for `cfg`, its variables from `vb`.
    pub fn new(cfg: ModelConfig, vb: VarBuilder<'_>) -> Result<Self> {
        cfg.validate()?;
        let estimator = EgoVelocityEstimator::new(EgoVelocityConfig {
            inlier_threshold_mps: cfg.dpr_threshold_mps,
            ..Default::default()
        })?;
        Ok(Self {
            estimator,
            body: match cfg.peer() {
                Some(p) => Body::Peer(Peer::new(&p, vb.pp(p.name()))?),
                None => Body::Tdfa {
                    bev: PillarFeatureNet::new(cfg.bev.clone(), vb.pp("bev"))?,
                    aggregator: Stpdfa::new(cfg.stpdfa.clone(), vb.pp("stpdfa"))?,
                },
            },
            aligner: Aligner::new(cfg.align.clone(), cfg.grid())?,
            device: vb.device().clone(),
            cfg,
            whitening: None,
        })
    }

    /// Sets (or with `None` clears) the whitening that evaluation applies
    /// to every descriptor; it must keep the descriptor's dimension.
    pub fn set_whitening(&mut self, whitening: Option<Whitening>) -> Result<()> {
        self.whitening = match whitening {
            None => None,
            Some(w) => {
                let d = self.cfg.descriptor_dim();
                if w.dim() != d || w.out_dim() != d {
                    return Err(Error::Model(format!(
                        "a whitening from {} to {} dimensions for a {d}-d model",
                        w.dim(),
                        w.out_dim()
                    )));
                }
                let mean = Tensor::from_slice(w.mean(), (1, d), &self.device)?;
                let projection =
                    Tensor::from_slice(w.projection(), (w.out_dim(), d), &self.device)?.t()?;
                Some((w, mean, projection))
            }
        };
        Ok(())
    }

    /// The whitening evaluation applies, if any.
    pub fn whitening(&self) -> Option<&Whitening> {
        self.whitening.as_ref().map(|(w, _, _)| w)
    }

    /// Descriptors `[B, d]` of this model without its whitening, whitened
    /// and normalised again as evaluation does (unchanged without one).
    pub fn whiten(&self, d: &Tensor) -> Result<Tensor> {
        self.finish(d.clone(), false)
    }

    /// Descriptors `[B, d]` whitened and normalised again, when there is a
    /// whitening and this is evaluation.
    fn finish(&self, d: Tensor, train: bool) -> Result<Tensor> {
        match &self.whitening {
            Some((_, mean, projection)) if !train => {
                let y = d.broadcast_sub(mean)?.matmul(projection)?;
                let norm = y
                    .sqr()?
                    .sum_keepdim(1)?
                    .sqrt()?
                    .clamp(1e-12, f64::INFINITY)?;
                Ok(y.broadcast_div(&norm)?)
            }
            _ => Ok(d),
        }
    }

    /// The model over detached views of `vars` (they share their storage,
    /// so an optimiser step on `vars` shows here, and so do BatchNorm's
    /// running statistics, kept as the same variables): nothing is tracked, so
    /// inference keeps no gradient graph and takes the path that only
    /// inference may (the pyramid's chained blocks).
    /// For describing with the weights that a trainer holds.
    pub fn frozen(cfg: ModelConfig, vars: &VarMap) -> Result<Self> {
        let (tensors, device) = {
            let data = vars
                .data()
                .lock()
                .map_err(|_| Error::Model("the variable map's lock is poisoned".into()))?;
            let device = data
                .values()
                .next()
                .map_or(Device::Cpu, |v| v.device().clone());
            // BatchNorm's running statistics stay the variables themselves:
            // the layers hold them as variables (a tensor that is not one
            // would be copied into a new one, and no longer follow).
            let tensors: HashMap<String, Tensor> = data
                .iter()
                .map(|(k, v)| {
                    let t = if tdfa_bev::is_buffer(k) {
                        v.as_tensor().clone()
                    } else {
                        v.as_tensor().detach()
                    };
                    (k.clone(), t)
                })
                .collect();
            (tensors, device)
        };
        Self::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, &device))
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// Switches where the alignment translates the older frames: the BEV
    /// map before the pyramid (the paper's) or each pyramid level
    /// ([`ModelConfig::align_levels`], the cached streaming path's). The
    /// weights are the same, the computation another, so that a model
    /// trained on one path can be evaluated or trained on the other. The
    /// whitening, fitted on the other path's descriptors, is kept: fit it
    /// again. A peer, which has no pyramid, is refused.
    pub fn set_align_levels(&mut self, on: bool) -> Result<()> {
        if let Body::Peer(_) = self.body {
            return Err(Error::Config(format!(
                "`align_levels` translates TDFANet's pyramid levels, and this is {}",
                self.cfg.method()
            )));
        }
        let mut cfg = self.cfg.clone();
        cfg.align_levels = on;
        cfg.validate()?;
        self.cfg = cfg;
        Ok(())
    }

    /// The device the model runs on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The front end of one scan: its ego-velocity, and its static points
    /// when DPR is on. A failed estimate is a counted fallback
    /// ([`MotionStatus::Failed`]), never an error.
    pub fn front_end(&self, scan: &RadarScan, rng: &mut ChaCha8Rng) -> FrontEnd {
        let timestamp = scan.timestamp_secs();
        let timestamp_secs = timestamp.is_finite().then_some(timestamp);
        match remove_dynamic_points(scan, &self.estimator, rng) {
            Ok(dpr) => FrontEnd {
                scan: if self.cfg.dpr {
                    dpr.static_scan
                } else {
                    scan.clone()
                },
                motion: MotionSample {
                    velocity_mps: dpr.ego_velocity.velocity,
                    timestamp_secs,
                    yaw_rate_rps: None,
                },
                status: MotionStatus::Estimated,
            },
            Err(_) => FrontEnd {
                scan: scan.clone(),
                motion: MotionSample {
                    velocity_mps: [0.0; 3],
                    timestamp_secs,
                    yaw_rate_rps: None,
                },
                status: MotionStatus::Failed,
            },
        }
    }

    /// The alignment: its configuration and grid, and the shift its warp
    /// applies for an offset ([`Aligner::applied_shift`]).
    pub fn aligner(&self) -> &Aligner {
        &self.aligner
    }

    /// The trajectory of one window's motion samples, oldest first: where
    /// the alignment samples each older frame (whether or not alignment is
    /// on in the config).
    pub fn trajectory(&self, motions: &[MotionSample]) -> Result<Trajectory> {
        Ok(self.aligner.trajectory(motions)?)
    }

    /// The descriptors `[B, d]` of B windows of front-end scans, each
    /// oldest first with `frames` scans. The BEV maps of all B K scans are
    /// one BatchNorm batch; with alignment on, each older frame is warped
    /// by its window's trajectory. Training is `rng` (batch statistics,
    /// dropout masks drawn from it); `None` is evaluation.
    pub fn describe<W: Borrow<[FrontEnd]>>(
        &self,
        windows: &[W],
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor> {
        let train = rng.is_some();
        let k = self.cfg.frames;
        if windows.is_empty() || windows.iter().any(|w| w.borrow().len() != k) {
            return Err(Error::Model(format!(
                "windows of {:?} scans, the model takes {k}",
                windows.iter().map(|w| w.borrow().len()).collect::<Vec<_>>()
            )));
        }
        // Frame-major order: all windows' frame 0, then frame 1, ...
        let scans: Vec<&RadarScan> = (0..k)
            .flat_map(|f| windows.iter().map(move |w| &w.borrow()[f].scan))
            .collect();
        let b = windows.len();
        let bev = match &self.body {
            Body::Peer(net) => {
                return self.finish(net.describe_scans(&scans, b)?, train);
            }
            Body::Tdfa { bev, .. } => bev,
        };
        let (maps, _) = bev.encode_per_scan(&scans, train)?;
        let mut frames = Vec::with_capacity(k);
        for f in 0..k {
            let items = &maps[f * b..(f + 1) * b];
            // One window (evaluation) needs no copy.
            frames.push(match items {
                [one] => one.clone(),
                _ => Tensor::cat(items, 0)?,
            });
        }
        let motions: Vec<Vec<MotionSample>> = windows
            .iter()
            .map(|w| w.borrow().iter().map(|s| s.motion).collect())
            .collect();
        self.describe_maps(frames, &motions, rng)
    }

    /// The BEV map `[1, C, H, W]` of one front-end scan in evaluation
    /// mode: what streaming computes once per scan and keeps for the next
    /// K - 1 windows (in evaluation a scan's map does not depend on the
    /// others in its batch).
    /// With a peer, the scan's feature instead ([`Peer::encode`]).
    pub fn encode(&self, front: &FrontEnd) -> Result<Tensor> {
        match &self.body {
            Body::Peer(net) => Ok(net.encode(&front.scan)?),
            Body::Tdfa { bev, .. } => {
                let (mut maps, _) = bev.encode_per_scan(&[&front.scan], false)?;
                maps.pop()
                    .ok_or_else(|| Error::Model("the BEV encoder returned no map".into()))
            }
        }
    }

    /// The pyramid levels `[1, C_l, H_l, W_l]` of one front-end scan's BEV
    /// map, unaligned, in evaluation mode: what the cached streaming path
    /// keeps per scan (just the map when the pyramid is off).
    pub fn encode_levels(&self, front: &FrontEnd) -> Result<Vec<Tensor>> {
        let map = self.encode(front)?;
        match &self.body {
            Body::Peer(_) => Ok(vec![map]),
            Body::Tdfa { aggregator, .. } => Ok(aggregator.levels(&map, false)?),
        }
    }

    /// One window's descriptor `[1, d]` from its scans' cached levels
    /// (`levels[f]` from [`Self::encode_levels`], oldest first): each older
    /// frame's level `l` is translated by its offset divided by `2^l`
    /// instead of re-running the pyramid on the aligned map. For a model
    /// of `align_levels` that is [`Self::describe`]'s own path; otherwise
    /// an approximation of it (a stride-2 pyramid is not shift-equivariant),
    /// so the recall it keeps is measured (docs/results.md, "Streaming"); a
    /// trajectory with rotation is an error.
    pub fn describe_cached(
        &self,
        levels: &[Vec<Tensor>],
        motions: &[MotionSample],
    ) -> Result<Tensor> {
        let k = self.cfg.frames;
        if levels.len() != k || motions.len() != k {
            return Err(Error::Model(format!(
                "{} frames of levels and {} motion samples, the model takes {k}",
                levels.len(),
                motions.len()
            )));
        }
        let aggregator = match &self.body {
            Body::Peer(net) => {
                let frames = levels
                    .iter()
                    .map(|lv| {
                        lv.first()
                            .cloned()
                            .ok_or_else(|| Error::Model("a frame without its feature".into()))
                    })
                    .collect::<Result<Vec<_>>>()?;
                return self.finish(net.describe_features(&frames)?, false);
            }
            Body::Tdfa { aggregator, .. } => aggregator,
        };
        let trajectory = if self.cfg.alignment && k > 1 {
            Some(self.trajectory(motions)?)
        } else {
            None
        };
        let per_level = self.join_levels(levels, trajectory.as_slice())?;
        self.finish(aggregator.forward_levels(&per_level, k, None)?, false)
    }

    /// The levels of K frames joined for the aggregator: `frames[f][l]` is
    /// frame `f`'s level `l`, `[B, C_l, H_l, W_l]`, oldest first; with
    /// `trajectories` (window `b`'s at `b`; empty: unaligned) each older
    /// frame's level `l` is translated by its offset over `2^l`. Returns
    /// each level's K frames frame-major, `[K B, C_l, H_l, W_l]`.
    fn join_levels(
        &self,
        frames: &[Vec<Tensor>],
        trajectories: &[Trajectory],
    ) -> Result<Vec<Tensor>> {
        let (k, n_levels) = (frames.len(), frames.first().map_or(0, Vec::len));
        // Each older frame's offsets, once for all its levels.
        let offsets: Vec<Vec<FrameOffset>> = if trajectories.is_empty() {
            Vec::new()
        } else {
            (0..k.saturating_sub(1))
                .map(|f| frame_offsets(trajectories, f))
                .collect()
        };
        (0..n_levels)
            .map(|l| {
                let level = frames
                    .iter()
                    .enumerate()
                    .map(|(f, lv)| {
                        let t = lv.get(l).ok_or_else(|| {
                            Error::Model(format!(
                                "frame {f} has {} levels, not {n_levels}",
                                lv.len()
                            ))
                        })?;
                        match offsets.get(f) {
                            Some(o) => Ok(self.aligner.warp_level(t, o, l as u32)?),
                            None => Ok(t.clone()),
                        }
                    })
                    .collect::<Result<Vec<Tensor>>>()?;
                Ok(Tensor::cat(&level, 0)?)
            })
            .collect()
    }

    /// The second half of [`Self::describe`]: `frames[f]` is frame `f`'s
    /// BEV maps `[B, C, H, W]` of B windows (oldest first), `motions[b]`
    /// window b's K motion samples; with alignment on, the older frames are
    /// warped by each window's trajectory, then aggregated.
    pub fn describe_maps(
        &self,
        mut frames: Vec<Tensor>,
        motions: &[Vec<MotionSample>],
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Tensor> {
        let k = self.cfg.frames;
        if frames.len() != k || motions.iter().any(|m| m.len() != k) {
            return Err(Error::Model(format!(
                "{} frames and motions of {:?} samples, the model takes {k}",
                frames.len(),
                motions.iter().map(Vec::len).collect::<Vec<_>>()
            )));
        }
        let train = rng.is_some();
        if self.cfg.alignment && k > 1 {
            let trajectories = motions
                .iter()
                .map(|m| self.trajectory(m))
                .collect::<Result<Vec<_>>>()?;
            if let (true, Body::Tdfa { aggregator, .. }) = (self.cfg.align_levels, &self.body) {
                // Each scan's levels (one BatchNorm batch, as the maps'
                // pyramid), then the older frames' translated: the
                // cached path's computation.
                let levels = aggregator.levels(&Tensor::cat(&frames, 0)?, train)?;
                let b = motions.len();
                let per_frame = (0..k)
                    .map(|f| levels.iter().map(|lv| lv.narrow(0, f * b, b)).collect())
                    .collect::<candle::Result<Vec<Vec<Tensor>>>>()?;
                let joined = self.join_levels(&per_frame, &trajectories)?;
                return self.finish(aggregator.forward_levels(&joined, k, rng)?, train);
            }
            for (f, frame) in frames.iter_mut().enumerate().take(k - 1) {
                *frame = self.aligner.warp(frame, &frame_offsets(&trajectories, f))?;
            }
        }
        match &self.body {
            Body::Peer(net) => self.finish(net.describe_features(&frames)?, train),
            Body::Tdfa { aggregator, .. } => self.finish(aggregator.forward(&frames, rng)?, train),
        }
    }
}

/// Frame `f`'s offset in each window's trajectory (window-major, as a
/// frame's batch holds the windows).
fn frame_offsets(trajectories: &[Trajectory], f: usize) -> Vec<FrameOffset> {
    trajectories.iter().map(|t| t.offsets[f]).collect()
}

/// The lazy quadruplet loss (paper eq. 12, PointNetVLAD's form) of one
/// tuple, with squared L2 distances of unit descriptors: the best (closest)
/// positive `p`; `max_j [alpha + d(q, p) - d(q, n_j)]_+` over the negatives
/// plus `max_j [beta + d(q, p) - d(o, n_j)]_+` with the other negative `o`.
/// `query` `[1, d]`, `positives` `[P, d]`, `negatives` `[N, d]`, `other`
/// `[1, d]`.
// Its reduce-max and -min: the hinges tie at zero, where the ReLU passes
// no gradient, and two windows' distances tie only when their
// descriptors are equal.
#[allow(clippy::disallowed_methods)]
pub fn lazy_quadruplet_loss(
    query: &Tensor,
    positives: &Tensor,
    negatives: &Tensor,
    other: &Tensor,
    alpha: f64,
    beta: f64,
) -> Result<Tensor> {
    let dist =
        |a: &Tensor, b: &Tensor| -> candle::Result<Tensor> { a.broadcast_sub(b)?.sqr()?.sum(1) };
    let pos = dist(query, positives)?.min(0)?;
    let neg = dist(query, negatives)?;
    let other_neg = dist(other, negatives)?;
    let first = ((neg.neg()?.broadcast_add(&pos)? + alpha)?.relu()?).max(0)?;
    let second = ((other_neg.neg()?.broadcast_add(&pos)? + beta)?.relu()?).max(0)?;
    Ok((first + second)?)
}

/// The in-batch loss (beyond the paper; symmetric InfoNCE, as CLIP and
/// contrastive place recognition use it): row `i` of `queries` `[B, d]`
/// and row `i` of `positives` `[B, d]` show one place, every other row a
/// place beyond the negative radius. With cosine similarities `s_ij =
/// q_i . p_j / temperature` of unit descriptors, the mean over rows and
/// over columns of `logsumexp_j s_ij - s_ii`: one window computed serves
/// `2B - 1` pairs.
pub fn in_batch_loss(queries: &Tensor, positives: &Tensor, temperature: f64) -> Result<Tensor> {
    let logits = (queries.matmul(&positives.t()?)? / temperature)?;
    let b = logits.dim(0)?;
    let diagonal = ((queries * positives)?.sum(1)? / temperature)?;
    // logsumexp with the (constant) row maximum taken out, from primitive
    // ops that all have a backward.
    let logsumexp = |x: &Tensor| -> candle::Result<Tensor> {
        #[allow(clippy::disallowed_methods)] // detached: no gradient
        let m = x.max_keepdim(1)?.detach();
        x.broadcast_sub(&m)?
            .exp()?
            .sum_keepdim(1)?
            .log()?
            .add(&m)?
            .squeeze(1)
    };
    let rows = (logsumexp(&logits)? - &diagonal)?;
    let columns = (logsumexp(&logits.t()?.contiguous()?)? - &diagonal)?;
    Ok(((rows + columns)?.sum_all()? / (2 * b) as f64)?)
}
