//! [`Trainer`]: the paper's training (lazy quadruplet loss on tuples, Adam,
//! exponential learning-rate decay per epoch), reproducible from its seed
//! and resumable from a checkpoint to the bit.

use std::path::{Path, PathBuf};

use candle::{DType, Device};
use candle_nn::VarMap;
use tdfa_data::{Sequence, SequencePoses, Tuple, TupleConfig, TupleSampler};
use tdfa_radar::ChaCha8Rng;
use tdfa_radar::random::{scan_rng, uniform, uniform_index, uniform01};
use tdfa_radar::{RadarScan, RigidTransform};
use tdfa_retrieval::{Report, Whitening};

use crate::checkpoint::{self, CheckpointMeta, RngState, ValidationSplit};
use crate::eval::{EvalPlan, descriptor_report};
use crate::inference::{describe_frames, front_ends, windows};
use crate::init::seeded_var_builder;
use crate::model::{FrontEnd, ModelConfig, TdfaNet, in_batch_loss, lazy_quadruplet_loss};
use crate::optim::{Adam, AdamConfig};
use crate::progress::{NoProgress, Progress};
use crate::{Error, Result};

/// How to train (DESIGN.md's defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// Steps (tuples, batch 1) in an epoch.
    pub steps_per_epoch: usize,
    /// The first learning rate.
    pub lr: f64,
    /// The learning rate's factor per epoch.
    pub lr_decay: f64,
    /// Lazy quadruplet margins.
    pub alpha: f64,
    /// Lazy quadruplet margins.
    pub beta: f64,
    /// Seeds tuple sampling, dropout and the front end's RANSAC.
    pub seed: u64,
    /// Tuple shape and the protocol's radii.
    pub tuple: TupleConfig,
    /// Hard-negative mining: every this many epochs (at the epoch's start,
    /// or with `whitening.fit` at the previous epoch's end, in the
    /// whitening's pass) the training frames are described with the
    /// current weights (at
    /// most `mining_windows` of them), and each tuple's negatives are the
    /// nearest of `tuple.mining_pool` drawn candidates; with
    /// [`Loss::InBatch`] each place of a batch after the first is the
    /// nearest of such a pool to the places taken
    /// ([`tdfa_data::TupleSampler::sample_pairs_mined`]). `None`: random
    /// negatives.
    pub mining_every_epochs: Option<usize>,
    /// The most training frames a mining refresh describes: an even
    /// spread, shifted at each refresh so that every frame takes its
    /// turn. A mined tuple's query is one of them, and candidates without
    /// a descriptor rank last. So the refresh costs the same however
    /// many towns train.
    pub mining_windows: usize,
    /// Random rigid transforms and point dropout of the training windows
    /// (off by default).
    pub augment: Augment,
    /// What a step optimises: the paper's loss on one tuple (the
    /// default), or the in-batch loss on several places.
    pub loss: Loss,
    /// Learning rates of their own: each entry multiplies `lr` (and the
    /// weight decay with it) for the variables whose names contain its
    /// pattern, as a PyTorch parameter group with its own `lr`; where
    /// two entries match a variable the later wins. Empty (the default):
    /// every variable at `lr`. [`SAMPLING_OFFSETS`] at 0.1 is Deformable
    /// DETR's `lr_linear_proj_mult` (the paper is silent); a scale of 0
    /// freezes the variables at their initialisation.
    pub lr_scales: Vec<LrScale>,
}

/// The loss a training step optimises.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Loss {
    /// The paper's lazy quadruplet loss (eq. 12) on one tuple a step: the
    /// config's `tuple` shape, margins `alpha` and `beta`, negatives
    /// random or mined.
    #[default]
    LazyQuadruplet,
    /// Beyond the paper: `places` (query, positive) pairs a step
    /// ([`tdfa_data::TupleSampler::sample_pairs`]), every other window of
    /// the batch a negative, [`crate::model::in_batch_loss`] at
    /// `temperature`. A step describes `2 places` windows.
    InBatch {
        /// Places a step (at least 2).
        places: usize,
        /// The softmax temperature on cosine similarities.
        temperature: f64,
    },
}

/// Training-time augmentation, beyond the paper (which is silent on it):
/// each window of a tuple gets its own draw, the same for its K scans,
/// so that a query and its positives are seen from slightly different
/// poses, as another lane or another drive would see them. The scans'
/// points are turned about z and shifted, each point kept with
/// probability `1 - drop`, and the ego-velocity turned with the points
/// (so the alignment's trajectory turns with them). All zero: off, and no
/// draw is made (a run without it is unchanged).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Augment {
    /// The turn about z, uniform in +-`yaw_deg` degrees.
    pub yaw_deg: f64,
    /// The shift in x and in y, each uniform in +-`shift_m` metres.
    pub shift_m: f64,
    /// The probability that a point is dropped.
    pub drop: f64,
}

impl Augment {
    /// Whether it changes anything.
    pub fn is_off(&self) -> bool {
        self.yaw_deg == 0.0 && self.shift_m == 0.0 && self.drop == 0.0
    }

    /// Checks the ranges: a turn in [0, 180] degrees, a finite
    /// non-negative shift, a drop probability in [0, 1).
    pub fn validate(&self) -> Result<()> {
        let valid = (0.0..=180.0).contains(&self.yaw_deg)
            && self.shift_m.is_finite()
            && self.shift_m >= 0.0
            && (0.0..1.0).contains(&self.drop);
        if !valid {
            return Err(Error::Config(format!(
                "augmentation needs yaw_deg in [0, 180], shift_m >= 0 and drop in [0, 1): {self:?}"
            )));
        }
        Ok(())
    }

    /// `window` under one draw from `rng`.
    pub fn apply(&self, window: &[FrontEnd], rng: &mut ChaCha8Rng) -> Result<Vec<FrontEnd>> {
        let yaw = uniform(rng, -self.yaw_deg, self.yaw_deg).to_radians();
        let (tx, ty) = (
            uniform(rng, -self.shift_m, self.shift_m),
            uniform(rng, -self.shift_m, self.shift_m),
        );
        let (s, c) = yaw.sin_cos();
        let turn =
            RigidTransform::new([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], [tx, ty, 0.0])?;
        window
            .iter()
            .map(|front| {
                let scan = &front.scan;
                let n = scan.len();
                let (mut x, mut y, mut z, mut v, mut rcs) = (
                    Vec::with_capacity(n),
                    Vec::with_capacity(n),
                    Vec::with_capacity(n),
                    Vec::with_capacity(n),
                    Vec::with_capacity(n),
                );
                for i in 0..n {
                    if self.drop > 0.0 && uniform01(rng) < self.drop {
                        continue;
                    }
                    let p = turn.transform_point([
                        f64::from(scan.x()[i]),
                        f64::from(scan.y()[i]),
                        f64::from(scan.z()[i]),
                    ]);
                    x.push(p[0] as f32);
                    y.push(p[1] as f32);
                    z.push(p[2] as f32);
                    v.push(scan.v_r()[i]);
                    rcs.push(scan.rcs()[i]);
                }
                let mut motion = front.motion;
                motion.velocity_mps = turn.rotate_vector(motion.velocity_mps);
                Ok(FrontEnd {
                    scan: RadarScan::new(x, y, z, v, rcs, scan.timestamp_secs())?,
                    motion,
                    status: front.status,
                })
            })
            .collect()
    }
}

/// The pattern of the deformable attention's sampling-offset projections
/// (their weights and biases) in the variables' names.
pub const SAMPLING_OFFSETS: &str = ".attention.offsets.";

/// One entry of [`TrainConfig::lr_scales`]: the variables whose names
/// contain `pattern` learn at `scale` times the learning rate.
#[derive(Debug, Clone, PartialEq)]
pub struct LrScale {
    /// A substring of the variables' names (`stpdfa.dfa0.attention.offsets.weight`).
    pub pattern: String,
    /// The factor on the learning rate (at least 0; 0 freezes).
    pub scale: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps_per_epoch: 500,
            lr: 8e-4,
            lr_decay: 0.9,
            alpha: 0.2,
            beta: 0.1,
            seed: 0,
            tuple: TupleConfig::default(),
            mining_every_epochs: None,
            mining_windows: 4096,
            augment: Augment::default(),
            loss: Loss::default(),
            lr_scales: Vec::new(),
        }
    }
}

/// The descriptors of some training frames (sampler indices `rows`, in
/// that order) at the start of `epoch`.
#[derive(Debug, Clone)]
struct MiningCache {
    epoch: usize,
    dim: usize,
    rows: Vec<usize>,
    descriptors: Vec<f32>,
    row: std::collections::HashMap<tdfa_data::FrameRef, usize>,
}

impl MiningCache {
    /// The cache of `descriptors`, one row of `dim` per frame of `frames`
    /// (the training frames at sampler indices `rows`).
    fn new(
        epoch: usize,
        dim: usize,
        rows: Vec<usize>,
        frames: &[tdfa_data::FrameRef],
        descriptors: Vec<f32>,
    ) -> Self {
        Self {
            epoch,
            dim,
            rows,
            descriptors,
            row: frames.iter().enumerate().map(|(k, f)| (*f, k)).collect(),
        }
    }
}

impl tdfa_data::NegativeMiner for MiningCache {
    /// Nearer in descriptor space is harder.
    fn hardness(&self, query: tdfa_data::FrameRef, candidate: tdfa_data::FrameRef) -> f64 {
        let (Some(&a), Some(&b)) = (self.row.get(&query), self.row.get(&candidate)) else {
            return f64::NEG_INFINITY;
        };
        let (a, b) = (
            &self.descriptors[a * self.dim..(a + 1) * self.dim],
            &self.descriptors[b * self.dim..(b + 1) * self.dim],
        );
        -a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x - y).powi(2))
            .sum::<f64>()
    }
}

/// What [`Trainer::fit`] validates on.
#[derive(Debug, Clone, Copy)]
pub struct FitData<'a> {
    /// The sequences the trainer was built with.
    pub sequences: &'a [Sequence],
    /// Scenarios never queried.
    pub train_only_scenarios: &'a [u32],
    /// The manifest's validation split: when it names sequences, each
    /// epoch is validated on their queries alone; when empty, on the
    /// test queries (every query sequence), which makes "best"
    /// optimistic. The epoch record says which (`validated_on`).
    pub validation: &'a [String],
    /// Whether to evaluate after each epoch.
    pub validate: bool,
    /// Every how many queries one is evaluated.
    pub query_stride: usize,
}

/// FNV-1a of `frames`' sequence names, poses and points (every field, in
/// order): what tells two splits of the same names over other data apart.
fn frames_fingerprint(sequences: &[Sequence], frames: &[tdfa_data::FrameRef]) -> u64 {
    use checkpoint::fnv1a64_extend as extend;
    let mut h = checkpoint::FNV1A64_OFFSET;
    let floats = |h: u64, v: &[f32]| v.iter().fold(h, |h, x| extend(h, &x.to_le_bytes()));
    for f in frames {
        let seq = &sequences[f.sequence];
        h = extend(h, seq.info.name.as_bytes());
        if let Some(pose) = seq.poses.get(f.scan) {
            for x in [pose.timestamp_secs]
                .iter()
                .chain(&pose.position)
                .chain(&pose.orientation)
            {
                h = extend(h, &x.to_le_bytes());
            }
        }
        if let Some(scan) = seq.scans.get(f.scan) {
            h = extend(h, &scan.timestamp_secs().to_le_bytes());
            for v in [scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs()] {
                h = floats(h, v);
            }
        }
    }
    h
}

/// Recall@1 of a validation report's "All" set (its one set where it has
/// no "All").
fn recall_at_1(report: &Report) -> Option<f64> {
    let all = report
        .sets
        .iter()
        .find(|s| s.name == "All")
        .or(report.sets.first());
    all.and_then(|s| s.evaluation.recall.first().copied())
}

/// One step's record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepLog {
    /// Steps taken, this one included.
    pub step: usize,
    /// The epoch it belonged to.
    pub epoch: usize,
    /// Its learning rate.
    pub lr: f64,
    /// Its loss.
    pub loss: f32,
}

/// Trains a [`TdfaNet`] on the training sequences of a dataset.
pub struct Trainer {
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    vars: VarMap,
    net: TdfaNet,
    /// `net` over detached views of `vars`, for describing (mining,
    /// validation): no gradient graph.
    frozen: TdfaNet,
    adam: Adam,
    /// Per sequence, per scan.
    fronts: Vec<Vec<FrontEnd>>,
    sampler: TupleSampler,
    rng: ChaCha8Rng,
    step: usize,
    mining: Option<MiningCache>,
}

impl Trainer {
    /// A fresh model and optimiser; the front end (ego-velocity, DPR) of
    /// every scan is computed once, seeded per scan.
    pub fn new(
        model_cfg: ModelConfig,
        cfg: TrainConfig,
        sequences: &[Sequence],
        train: &[usize],
    ) -> Result<Self> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if cfg.steps_per_epoch == 0 || !positive(cfg.lr) || !positive(cfg.lr_decay) {
            return Err(Error::Config(format!(
                "training needs steps_per_epoch, lr and lr_decay above zero: {cfg:?}"
            )));
        }
        for LrScale { pattern, scale } in &cfg.lr_scales {
            if pattern.is_empty() || !(scale.is_finite() && *scale >= 0.0) {
                return Err(Error::Config(format!(
                    "a learning-rate scale needs a pattern and a factor of at least 0: `{pattern}` at {scale}"
                )));
            }
        }
        cfg.augment.validate()?;
        if let Loss::InBatch {
            places,
            temperature,
        } = cfg.loss
            && (places < 2 || !(temperature.is_finite() && temperature > 0.0))
        {
            return Err(Error::Config(format!(
                "the in-batch loss needs at least 2 places and a positive temperature: {:?}",
                cfg.loss
            )));
        }
        let vars = VarMap::new();
        let vb = seeded_var_builder(&vars, cfg.seed, DType::F32, &Device::Cpu);
        let net = TdfaNet::new(model_cfg.clone(), vb)?;
        let frozen = TdfaNet::frozen(model_cfg.clone(), &vars)?;
        let named: Vec<(String, candle::Var)> = {
            let data = vars
                .data()
                .lock()
                .map_err(|_| Error::Model("the variable map's lock is poisoned".into()))?;
            data.iter()
                .filter(|(k, _)| !tdfa_bev::is_buffer(k))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect()
        };
        let mut adam = Adam::new(
            named,
            AdamConfig {
                lr: cfg.lr,
                ..Default::default()
            },
        )?;
        for LrScale { pattern, scale } in &cfg.lr_scales {
            if adam.scale_lr(|name| name.contains(pattern.as_str()), *scale) == 0 {
                return Err(Error::Config(format!(
                    "the learning-rate scale's pattern `{pattern}` names no variable of this model"
                )));
            }
        }
        let fronts: Vec<Vec<FrontEnd>> = sequences
            .iter()
            .enumerate()
            .map(|(s, seq)| front_ends(&net, seq, s, cfg.seed))
            .collect();
        let poses: Vec<SequencePoses<'_>> = sequences.iter().map(Sequence::poses_view).collect();
        let sampler = TupleSampler::new(&poses, train, cfg.tuple);
        if sampler.is_empty() {
            return Err(Error::Model("no training frames".into()));
        }
        Ok(Self {
            rng: scan_rng(cfg.seed, usize::MAX),
            model_cfg,
            cfg,
            vars,
            net,
            frozen,
            adam,
            fronts,
            sampler,
            step: 0,
            mining: None,
        })
    }

    /// The model.
    pub fn net(&self) -> &TdfaNet {
        &self.net
    }

    /// The model as validation and mining describe with it: the same
    /// weights, no gradient graph, and the whitening fitted after the last
    /// epoch (with `whitening.fit`).
    pub fn net_for_describing(&self) -> &TdfaNet {
        &self.frozen
    }

    /// The front end of every scan, per sequence (the static points with
    /// DPR on).
    pub fn front_ends(&self) -> &[Vec<FrontEnd>] {
        &self.fronts
    }

    /// The model's variables.
    pub fn vars(&self) -> &VarMap {
        &self.vars
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// The epoch the next step belongs to.
    pub fn epoch(&self) -> usize {
        self.step / self.cfg.steps_per_epoch
    }

    /// The learning rate of the next step: `lr * lr_decay^epoch`.
    pub fn lr(&self) -> f64 {
        self.cfg.lr * self.cfg.lr_decay.powi(self.epoch() as i32)
    }

    /// With `whitening.fit` on, [`Self::fit_whitening`] with the config's
    /// shrinkage; at an epoch's end where the next epoch starts with a
    /// mining refresh, [`Self::fit_whitening_and_mine`] instead (the
    /// same weights would describe two samples of the training frames).
    fn refit_whitening(&mut self) -> Result<()> {
        if !self.model_cfg.whitening.fit {
            return Ok(());
        }
        if self.mining_due() {
            return self.fit_whitening_and_mine();
        }
        self.fit_whitening(self.model_cfg.whitening.shrinkage, &mut NoProgress)?;
        Ok(())
    }

    /// The whitening fitted on the training frames the mining cache of
    /// the next epoch describes (at most `whitening.max_windows` of those
    /// `mining_windows`, evenly spread), and that cache made from the same
    /// descriptors, whitened: one pass over the training frames at an
    /// epoch's end instead of one there and one at the next epoch's start.
    fn fit_whitening_and_mine(&mut self) -> Result<()> {
        self.frozen.set_whitening(None)?;
        let epoch = self.epoch();
        let rows = self.mining_rows(epoch);
        let frames = self.frames_at(&rows);
        let raw = describe_frames(&self.frozen, &self.fronts, &frames, 8, &mut NoProgress)?;
        let dim = self.model_cfg.descriptor_dim();
        let sample: Vec<f32> = spread(
            raw.chunks_exact(dim.max(1)).collect(),
            self.model_cfg.whitening.max_windows,
        )
        .concat();
        self.set_whitening_fitted_on(&sample, self.model_cfg.whitening.shrinkage)?;
        let n = raw.len() / dim.max(1);
        let whitened = self
            .frozen
            .whiten(&candle::Tensor::from_vec(raw, (n, dim), &Device::Cpu)?)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        self.mining = Some(MiningCache::new(epoch, dim, rows, &frames, whitened));
        Ok(())
    }

    /// Fits the whitening on the training frames' descriptors
    /// (unwhitened, with the current weights; at most
    /// `whitening.max_windows` of them, evenly spread) and sets it on the
    /// describing model, so that validation and [`Self::save`] use it.
    /// For a run trained without `whitening.fit`, `tdfa whiten` calls it
    /// once on a resumed checkpoint. Returns how many frames it described.
    pub fn fit_whitening(&mut self, shrinkage: f64, progress: &mut dyn Progress) -> Result<usize> {
        self.frozen.set_whitening(None)?;
        let frames = spread(self.training_frames(), self.model_cfg.whitening.max_windows);
        let descriptors = describe_frames(&self.frozen, &self.fronts, &frames, 8, progress)?;
        self.set_whitening_fitted_on(&descriptors, shrinkage)?;
        Ok(frames.len())
    }

    /// Switches the run's alignment path ([`TdfaNet::set_align_levels`])
    /// for the steps after this one, so that a run trained with the
    /// paper's map alignment can be fine-tuned on the per-level one, whose
    /// cached streaming path is exact. The checkpoints saved after it record
    /// it in their config; the whitening and the mining cache stay as they
    /// are until the epoch's end refits them.
    pub fn set_align_levels(&mut self, on: bool) -> Result<()> {
        self.net.set_align_levels(on)?;
        self.frozen.set_align_levels(on)?;
        self.model_cfg = self.net.config().clone();
        Ok(())
    }

    /// Precise BatchNorm statistics (beyond the paper; Wu and Johnson,
    /// "Rethinking 'Batch' in BatchNorm", 2021): every BatchNorm's running
    /// mean and variance (the pillar net's and the pyramid's) set to the
    /// average of its batch statistics over at most `max_windows` training
    /// windows (evenly spread, then shuffled from the run's seed so that a
    /// batch mixes places), `batch` windows a forward with the current
    /// weights, instead of the moving average that training leaves, which
    /// the last batches weigh most (momentum 0.1: about ten). Set on the describing model
    /// and saved with the weights; the whitening, fitted on descriptors of
    /// the old statistics, is dropped (fit it again after). Returns the
    /// windows used. TDFANet only: a peer's network is refused.
    pub fn recalibrate_batch_norm(
        &mut self,
        max_windows: usize,
        batch: usize,
        progress: &mut dyn Progress,
    ) -> Result<usize> {
        if self.model_cfg.peer().is_some() {
            return Err(Error::Config(format!(
                "recalibrating BatchNorm takes a TDFANet model, not {}",
                self.model_cfg.method()
            )));
        }
        if max_windows == 0 || batch == 0 {
            return Err(Error::Config(format!(
                "recalibrating BatchNorm needs windows and a batch above zero ({max_windows} windows, batch {batch})"
            )));
        }
        self.frozen.set_whitening(None)?;
        let mut frames = spread(self.training_frames(), max_windows);
        let mut rng = scan_rng(self.cfg.seed, usize::MAX - 1);
        for i in (1..frames.len()).rev() {
            frames.swap(i, uniform_index(&mut rng, i + 1));
        }
        progress.start("recalibrating", 0, frames.len());
        for (i, chunk) in frames.chunks(batch).enumerate() {
            // The new batch's weight 1 / (i + 1): after batch i the running
            // statistics are the mean of batches 0..=i.
            let mut cfg = self.model_cfg.clone();
            cfg.bev.bn_momentum = 1.0 / (i + 1) as f64;
            cfg.stpdfa.bn_momentum = cfg.bev.bn_momentum;
            // Detached weights, BatchNorm's statistics the variables
            // themselves: a training-mode forward moves them, no graph.
            let net = TdfaNet::frozen(cfg, &self.vars)?;
            net.describe(
                &windows(&self.fronts, self.model_cfg.frames, chunk)?,
                Some(&mut rng),
            )?;
            progress.advance(i * batch + chunk.len(), "");
        }
        progress.finish();
        Ok(frames.len())
    }

    /// Sets on the describing model the whitening fitted on `descriptors`
    /// (unwhitened, `[n, d]` row-major).
    fn set_whitening_fitted_on(&mut self, descriptors: &[f32], shrinkage: f64) -> Result<()> {
        let dim = self.model_cfg.descriptor_dim();
        let w = Whitening::fit(dim, descriptors, dim, shrinkage)
            .map_err(|e| Error::Model(format!("fitting the whitening: {e}")))?;
        self.frozen.set_whitening(Some(w))
    }

    /// How many training frames there are (what mining describes up to
    /// its `mining_windows`, and the whitening up to its `max_windows`).
    pub fn training_frame_count(&self) -> usize {
        self.sampler.len()
    }

    /// The training frames in the sampler's order.
    fn training_frames(&self) -> Vec<tdfa_data::FrameRef> {
        (0..self.sampler.len())
            .filter_map(|i| self.sampler.frame(i))
            .collect()
    }

    /// The sampler indices a mining cache made at `epoch` describes: at
    /// most `mining_windows`, evenly spread, shifted by the epoch.
    fn mining_rows(&self, epoch: usize) -> Vec<usize> {
        spread_turned(self.sampler.len(), self.cfg.mining_windows, epoch)
    }

    /// With mining on, describes the training frames of
    /// [`Self::mining_rows`] when the cache is missing or
    /// `mining_every_epochs` old.
    fn refresh_mining(&mut self) -> Result<()> {
        if !self.mining_due() {
            return Ok(());
        }
        let epoch = self.epoch();
        let rows = self.mining_rows(epoch);
        let frames = self.frames_at(&rows);
        let descriptors = describe_frames(&self.frozen, &self.fronts, &frames, 8, &mut NoProgress)?;
        let dim = self.model_cfg.descriptor_dim();
        self.mining = Some(MiningCache::new(epoch, dim, rows, &frames, descriptors));
        Ok(())
    }

    /// Whether mining is on and the epoch of the next step needs a new
    /// cache (there is none, or it is `mining_every_epochs` old).
    fn mining_due(&self) -> bool {
        let Some(every) = self.cfg.mining_every_epochs else {
            return false;
        };
        let epoch = self.epoch();
        self.mining
            .as_ref()
            .is_none_or(|c| epoch >= c.epoch + every.max(1))
    }

    /// The training frames at sampler indices `rows`.
    fn frames_at(&self, rows: &[usize]) -> Vec<tdfa_data::FrameRef> {
        rows.iter().filter_map(|&i| self.sampler.frame(i)).collect()
    }

    fn sample(&mut self) -> Result<Tuple> {
        self.refresh_mining()?;
        for _ in 0..100 {
            // A mined tuple's query has a descriptor in the cache.
            let i = match &self.mining {
                Some(m) => m.rows[uniform_index(&mut self.rng, m.rows.len())],
                None => uniform_index(&mut self.rng, self.sampler.len()),
            };
            let miner = self
                .mining
                .as_ref()
                .map(|m| m as &dyn tdfa_data::NegativeMiner);
            if let Some(t) = self.sampler.sample(i, &mut self.rng, miner) {
                return Ok(t);
            }
        }
        Err(Error::Model("100 draws found no complete tuple".into()))
    }

    /// The training descriptors `[frames, d]` of `frames`' windows, each
    /// augmented when augmentation is on.
    fn describe_training(&mut self, frames: &[tdfa_data::FrameRef]) -> Result<candle::Tensor> {
        let picked = windows(&self.fronts, self.model_cfg.frames, frames)?;
        if self.cfg.augment.is_off() {
            return self.net.describe(&picked, Some(&mut self.rng));
        }
        let augment = self.cfg.augment;
        let turned = picked
            .iter()
            .map(|w| augment.apply(w, &mut self.rng))
            .collect::<Result<Vec<_>>>()?;
        self.net.describe(&turned, Some(&mut self.rng))
    }

    /// This step's loss: on one sampled tuple, or on a batch of places.
    fn loss(&mut self) -> Result<candle::Tensor> {
        if let Loss::InBatch {
            places,
            temperature,
        } = self.cfg.loss
        {
            self.refresh_mining()?;
            let miner = self
                .mining
                .as_ref()
                .map(|m| (m as &dyn tdfa_data::NegativeMiner, m.rows.as_slice()));
            let pairs = (0..100)
                .find_map(|_| {
                    self.sampler
                        .sample_pairs_mined(places, &mut self.rng, miner)
                })
                .ok_or_else(|| {
                    Error::Model(format!(
                        "100 draws found no batch of {places} places {} m apart: the training frames cover too little ground for this many",
                        self.cfg.tuple.radii.negative_m
                    ))
                })?;
            // Queries first, then their positives in the same order.
            let frames: Vec<tdfa_data::FrameRef> = pairs
                .iter()
                .map(|p| p[0])
                .chain(pairs.iter().map(|p| p[1]))
                .collect();
            let d = self.describe_training(&frames)?;
            let b = pairs.len();
            return in_batch_loss(&d.narrow(0, 0, b)?, &d.narrow(0, b, b)?, temperature);
        }
        let tuple = self.sample()?;
        let frames: Vec<tdfa_data::FrameRef> = std::iter::once(tuple.query)
            .chain(tuple.positives.iter().copied())
            .chain(tuple.negatives.iter().copied())
            .chain(std::iter::once(tuple.other_negative))
            .collect();
        let d = self.describe_training(&frames)?;
        let (p, n) = (tuple.positives.len(), tuple.negatives.len());
        lazy_quadruplet_loss(
            &d.narrow(0, 0, 1)?,
            &d.narrow(0, 1, p)?,
            &d.narrow(0, 1 + p, n)?,
            &d.narrow(0, 1 + p + n, 1)?,
            self.cfg.alpha,
            self.cfg.beta,
        )
    }

    /// One step: on one sampled tuple, or on a batch of places
    /// ([`TrainConfig::loss`]).
    pub fn step(&mut self) -> Result<StepLog> {
        let loss = self.loss()?;
        let (epoch, lr) = (self.epoch(), self.lr());
        self.adam.set_lr(lr);
        self.adam.step(&loss.backward()?)?;
        self.step += 1;
        Ok(StepLog {
            step: self.step,
            epoch,
            lr,
            loss: loss.to_scalar::<f32>()?,
        })
    }

    /// Saves checkpoint `name` in `dir` with `metrics`.
    pub fn save(
        &self,
        dir: &Path,
        name: &str,
        metrics: std::collections::BTreeMap<String, f64>,
    ) -> Result<PathBuf> {
        self.save_validated(dir, name, metrics, None, false)
    }

    /// Saves checkpoint `name` in `dir` with `metrics` for inference
    /// only: the weights and the whitening, no optimiser moments, no
    /// mining cache ([`checkpoint::save_weights_only`]); what a run keeps
    /// as `best`.
    pub fn save_weights_only(
        &self,
        dir: &Path,
        name: &str,
        metrics: std::collections::BTreeMap<String, f64>,
    ) -> Result<PathBuf> {
        self.save_validated(dir, name, metrics, None, true)
    }

    /// [`Self::save`] (or [`Self::save_weights_only`], with
    /// `weights_only`), saying which split the metrics' `recall@1` was
    /// measured on.
    fn save_validated(
        &self,
        dir: &Path,
        name: &str,
        metrics: std::collections::BTreeMap<String, f64>,
        validation: Option<&ValidationSplit>,
        weights_only: bool,
    ) -> Result<PathBuf> {
        let meta = CheckpointMeta {
            config_toml: self.model_cfg.to_toml()?,
            epoch: self.epoch(),
            step: self.step,
            optimizer_steps: self.adam.steps(),
            rng: RngState::of(&self.rng),
            metrics,
            mining_epoch: self.mining.as_ref().map(|m| m.epoch),
            validation: validation.cloned(),
            weights_only: false,
        };
        let mut state = std::collections::BTreeMap::new();
        if let Some(w) = self.frozen.whitening() {
            checkpoint::insert_whitening(&mut state, w)?;
        }
        // A weights-only save leaves the cache out: no copy of it to make.
        if let (false, Some(m)) = (weights_only, &self.mining) {
            let n = m.descriptors.len() / m.dim.max(1);
            state.insert(
                "mining".to_string(),
                candle::Tensor::from_vec(m.descriptors.clone(), (n, m.dim), &Device::Cpu)?,
            );
        }
        if weights_only {
            checkpoint::save_weights_only(dir, name, &self.vars, &state, &meta)
        } else {
            checkpoint::save_with_state(dir, name, &self.vars, &self.adam, &state, &meta)
        }
    }

    /// A trainer that continues checkpoint `name` of `dir` exactly where it
    /// was saved (same weights, moments, step and RNG), on the same data.
    /// A weights-only checkpoint (a run's `best`) is an error: it has no
    /// moments to continue with ([`Self::from_weights`] loads it).
    pub fn resume(
        dir: &Path,
        name: &str,
        cfg: TrainConfig,
        sequences: &[Sequence],
        train: &[usize],
    ) -> Result<Self> {
        let loaded = checkpoint::load(dir, name, &Device::Cpu)?;
        if loaded.meta.weights_only {
            return Err(Error::Checkpoint(format!(
                "checkpoint `{name}` of {} holds the weights only (for inference: no optimiser moments, no mining cache); training continues from the run's `latest`",
                dir.display()
            )));
        }
        let mut trainer = Self::restored(&loaded, cfg, sequences, train, true)?;
        // A run that goes on without refitting drops a whitening it had:
        // the weights will move away from it.
        if trainer.model_cfg.whitening.fit {
            trainer
                .frozen
                .set_whitening(checkpoint::whitening_of(&loaded.state)?)?;
        }
        // A run resumed without mining ignores a cache it had.
        let mining = trainer.cfg.mining_every_epochs.is_some();
        if let (true, Some(epoch), Some(t)) =
            (mining, loaded.meta.mining_epoch, loaded.state.get("mining"))
        {
            let rows = trainer.mining_rows(epoch);
            let frames = trainer.frames_at(&rows);
            let (n, dim) = t.dims2()?;
            if n != frames.len() || dim != trainer.model_cfg.descriptor_dim() {
                return Err(Error::Checkpoint(format!(
                    "the mining cache is {n} x {dim}; on this data and mining_windows its epoch-{epoch} refresh describes {} training frames",
                    frames.len()
                )));
            }
            let descriptors = t.flatten_all()?.to_vec1::<f32>()?;
            trainer.mining = Some(MiningCache::new(epoch, dim, rows, &frames, descriptors));
        }
        Ok(trainer)
    }

    /// A trainer with the weights, step, RNG and whitening of checkpoint
    /// `name` of `dir` (weights-only or not) and fresh optimiser moments:
    /// for scoring a checkpoint or refitting its whitening (`tdfa
    /// whiten`). Training it would not continue the run (the moments start
    /// from zero): [`Self::resume`] does that.
    pub fn from_weights(
        dir: &Path,
        name: &str,
        cfg: TrainConfig,
        sequences: &[Sequence],
        train: &[usize],
    ) -> Result<Self> {
        let loaded = checkpoint::load(dir, name, &Device::Cpu)?;
        let mut trainer = Self::restored(&loaded, cfg, sequences, train, false)?;
        trainer
            .frozen
            .set_whitening(checkpoint::whitening_of(&loaded.state)?)?;
        Ok(trainer)
    }

    /// A trainer on `sequences` with `loaded`'s config, weights, step and
    /// RNG, and its optimiser moments with `moments`.
    fn restored(
        loaded: &checkpoint::Loaded,
        cfg: TrainConfig,
        sequences: &[Sequence],
        train: &[usize],
        moments: bool,
    ) -> Result<Self> {
        let mut trainer = Self::new(loaded.config()?, cfg, sequences, train)?;
        loaded.restore(&trainer.vars, moments.then_some(&mut trainer.adam))?;
        trainer.rng = loaded.meta.rng.restore()?;
        trainer.step = loaded.meta.step;
        Ok(trainer)
    }

    /// The model scored by `plan` (built on the sequences the trainer was
    /// built with, as [`Self::fit`]'s validation does): each frame is
    /// described once, whatever the number of sets it appears in.
    pub fn evaluate_plan(
        &self,
        plan: &EvalPlan,
        title: &str,
        progress: &mut dyn Progress,
    ) -> Result<Report> {
        self.evaluate_net(&self.frozen, plan, title, progress)
    }

    /// `net` scored by `plan` on this trainer's front ends.
    fn evaluate_net(
        &self,
        net: &TdfaNet,
        plan: &EvalPlan,
        title: &str,
        progress: &mut dyn Progress,
    ) -> Result<Report> {
        let all = describe_frames(net, &self.fronts, &plan.frames, 8, progress)?;
        descriptor_report(title, plan, &all, self.model_cfg.descriptor_dim())
    }

    /// Trains until `epochs` epochs are complete (continuing a resumed
    /// run where it stopped), writing one JSON object a line to `log`: a
    /// `step` record per step (step, epoch, lr, loss) and an `epoch` record
    /// per epoch (mean loss, the seconds its steps took (`train_secs`: of
    /// this process, so a resumed epoch counts from the resume) and its
    /// end's whitening and validation (`end_secs`), and, with `validate`,
    /// Recall@1 of the "All" set
    /// on every `query_stride`-th query of the validation split, or of the
    /// test queries where the dataset has none). After each epoch it saves the
    /// `latest` checkpoint in `dir`, and `best` when Recall@1 improved;
    /// each says which split it was validated on. A resumed run whose
    /// `best` was validated on another split (or stride, or on a split not
    /// recorded) scores that `best` again on this one first, rewrites its
    /// sidecar and logs a `best_validated_again` record, so that `best`
    /// is always the winner of one split.
    /// Steps and validation are reported to `progress` (phases
    /// `"training"`, in steps, and `"describing"`). `best` is saved
    /// weights-only ([`Self::save_weights_only`]).
    pub fn fit(
        &mut self,
        epochs: usize,
        dir: &Path,
        data: &FitData<'_>,
        log: &mut dyn std::io::Write,
        progress: &mut dyn Progress,
    ) -> Result<Option<f64>> {
        let io = |e: std::io::Error| Error::Checkpoint(format!("writing the training log: {e}"));
        let validation = data.validate.then(|| {
            let split = if data.validation.is_empty() {
                tdfa_data::Split::ALL_TESTS
            } else {
                tdfa_data::Split::Validation(data.validation)
            };
            let plan = EvalPlan::with_split(
                data.sequences,
                data.train_only_scenarios,
                split,
                self.cfg.tuple.radii,
                data.query_stride,
            );
            let key = ValidationSplit {
                sequences: data.validation.to_vec(),
                query_stride: data.query_stride,
                data_fnv1a64: Some(format!(
                    "{:016x}",
                    frames_fingerprint(data.sequences, &plan.frames)
                )),
            };
            (plan, key)
        });
        // A resumed run keeps the best it had, scored again where it was
        // chosen on another split.
        let mut best = match (&validation, checkpoint::read_meta(dir, "best")) {
            (_, Err(_)) => None,
            (Some((plan, key)), Ok(meta)) if meta.validation.as_ref() != Some(key) => {
                let recall = self.validate_best_again(dir, meta, plan, key, progress)?;
                let line = serde_json::json!({
                    "kind": "best_validated_again", "step": self.step,
                    "recall@1": recall, "validated_on": key.sequences,
                    "query_stride": key.query_stride,
                });
                writeln!(log, "{line}").map_err(io)?;
                recall
            }
            (_, Ok(meta)) => meta.metrics.get("recall@1").copied(),
        };
        let total = epochs * self.cfg.steps_per_epoch;
        while self.epoch() < epochs {
            let epoch = self.epoch();
            let mut losses = Vec::new();
            let started = std::time::Instant::now();
            progress.start("training", self.step, total);
            while self.epoch() == epoch {
                let s = self.step()?;
                progress.advance(s.step, &format!("epoch {} loss {:.4}", s.epoch, s.loss));
                losses.push(f64::from(s.loss));
                let line = serde_json::json!({
                    "kind": "step", "step": s.step, "epoch": s.epoch, "lr": s.lr, "loss": s.loss,
                });
                writeln!(log, "{line}").map_err(io)?;
            }
            progress.finish();
            let train_secs = started.elapsed().as_secs_f64();
            self.refit_whitening()?;
            let mean = losses.iter().sum::<f64>() / losses.len().max(1) as f64;
            let mut metrics = std::collections::BTreeMap::from([("loss".to_string(), mean)]);
            let recall = match &validation {
                Some((plan, _)) => {
                    recall_at_1(&self.evaluate_plan(plan, "validation", progress)?)
                }
                None => None,
            };
            if let Some(r) = recall {
                metrics.insert("recall@1".to_string(), r);
            }
            let validated_on = match (data.validate, data.validation.is_empty()) {
                (false, _) => serde_json::Value::Null,
                (true, true) => "test queries".into(),
                (true, false) => "validation split".into(),
            };
            let line = serde_json::json!({
                "kind": "epoch", "epoch": epoch, "loss": mean, "recall@1": recall,
                "validated_on": validated_on, "train_secs": train_secs,
                "end_secs": started.elapsed().as_secs_f64() - train_secs,
            });
            writeln!(log, "{line}").map_err(io)?;
            let key = validation.as_ref().map(|(_, key)| key);
            self.save_validated(dir, "latest", metrics.clone(), key, false)?;
            if let Some(r) = recall
                && best.is_none_or(|b| r > b)
            {
                best = Some(r);
                // For inference: training continues from `latest`.
                self.save_validated(dir, "best", metrics, key, true)?;
            }
        }
        Ok(best)
    }

    /// The `best` checkpoint of `dir` (whose sidecar says `meta`) scored
    /// on `plan`, the split `key`, with this trainer's front ends (as its
    /// own validation is), and its sidecar rewritten to say so: the
    /// Recall@1 that a later epoch must beat.
    fn validate_best_again(
        &self,
        dir: &Path,
        mut meta: CheckpointMeta,
        plan: &EvalPlan,
        key: &ValidationSplit,
        progress: &mut dyn Progress,
    ) -> Result<Option<f64>> {
        let best = crate::Describer::from_checkpoint(dir, "best")?;
        let recall = recall_at_1(&self.evaluate_net(best.net(), plan, "best", progress)?);
        match recall {
            Some(r) => meta.metrics.insert("recall@1".to_string(), r),
            None => meta.metrics.remove("recall@1"),
        };
        meta.validation = Some(key.clone());
        checkpoint::rewrite_meta(dir, "best", &meta)?;
        Ok(recall)
    }

    /// A hash of every variable's bytes, in name order (FNV-1a): equal
    /// hashes, equal weights.
    pub fn weights_hash(&self) -> Result<u64> {
        let data = self
            .vars
            .data()
            .lock()
            .map_err(|_| Error::Model("the variable map's lock is poisoned".into()))?;
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let mut bytes = Vec::new();
        for name in names {
            bytes.extend_from_slice(name.as_bytes());
            let v = data[name]
                .as_tensor()
                .flatten_all()?
                .to_dtype(DType::F32)?
                .to_vec1::<f32>()?;
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        Ok(checkpoint::fnv1a64(&bytes))
    }
}

/// At most `max` of the indices `0..n`, evenly spread and shifted by
/// `turn` within their stride (all of them when they fit), so that
/// successive turns cover every index.
fn spread_turned(n: usize, max: usize, turn: usize) -> Vec<usize> {
    if n <= max || max == 0 {
        return (0..n).collect();
    }
    // floor(k n / max) steps by at least floor(n / max): a shift below
    // that keeps the indices increasing and under n.
    let shift = turn % (n / max);
    (0..max).map(|k| k * n / max + shift).collect()
}

/// At most `max` of `items`, evenly spread (all of them when they fit).
fn spread<T>(items: Vec<T>, max: usize) -> Vec<T> {
    let n = items.len();
    if n <= max || max == 0 {
        return items;
    }
    // The k-th kept is item floor(k n / max): first to last, no repeats.
    let mut keep = (0..max).map(|k| k * n / max).peekable();
    items
        .into_iter()
        .enumerate()
        .filter_map(|(i, t)| {
            (keep.peek() == Some(&i)).then(|| {
                keep.next();
                t
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::{
        ModelConfig, NoProgress, TrainConfig, Trainer, TupleConfig, Whitening, describe_frames,
        spread, spread_turned,
    };

    #[test]
    fn an_epoch_end_with_mining_due_fits_the_whitening_on_the_cache_it_makes() {
        let seqs =
            crate::simulate_sequences(&crate::sim::SimConfig::tiny()).expect("the tiny world");
        let mut model = ModelConfig::tiny();
        model.bev.x_range_m = [0.0, 34.56];
        model.bev.y_range_m = [-19.84, 19.84];
        model.whitening.max_windows = 30;
        let cfg = TrainConfig {
            steps_per_epoch: 1,
            seed: 5,
            tuple: TupleConfig::tiny(),
            mining_every_epochs: Some(1),
            mining_windows: 40,
            ..Default::default()
        };
        let mut t = Trainer::new(model, cfg, &seqs, &[0]).expect("a trainer");
        t.step().expect("a step");
        assert_eq!(t.mining.as_ref().map(|m| m.epoch), Some(0));
        // Epoch 0's end: epoch 1 needs a cache, so the whitening's pass
        // makes it.
        t.refit_whitening().expect("the epoch's end");
        let (rows, cached) = {
            let m = t.mining.as_ref().expect("a cache");
            assert_eq!(m.epoch, 1);
            (m.rows.clone(), m.descriptors.clone())
        };
        assert_eq!(rows, t.mining_rows(1));
        assert_eq!(rows.len(), 40);
        // The cache is what describing its frames with that whitening gives.
        let frames = t.frames_at(&rows);
        let described = describe_frames(&t.frozen, &t.fronts, &frames, 8, &mut NoProgress)
            .expect("descriptors");
        let worst = described
            .iter()
            .zip(&cached)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert_eq!(described.len(), cached.len());
        assert!(worst < 1e-5, "{worst}");
        // The whitening is the fit on 30 of those frames, evenly spread.
        let fitted = t.frozen.whitening().expect("a whitening").clone();
        t.frozen.set_whitening(None).expect("cleared");
        let raw = describe_frames(
            &t.frozen,
            &t.fronts,
            &spread(frames, 30),
            8,
            &mut NoProgress,
        )
        .expect("descriptors");
        let again = Whitening::fit(256, &raw, 256, 1e-3).expect("a fit");
        assert_eq!(again.mean(), fitted.mean());
        assert_eq!(again.projection(), fitted.projection());
        t.frozen.set_whitening(Some(fitted)).expect("set");
        // The next step takes that cache, describing nothing again.
        t.step().expect("a step");
        let m = t.mining.as_ref().expect("a cache");
        assert_eq!((m.epoch, &m.descriptors), (1, &cached));
    }

    #[test]
    fn spread_turned_covers_every_index_over_its_turns() {
        assert_eq!(spread_turned(5, 10, 3), vec![0, 1, 2, 3, 4]);
        assert_eq!(spread_turned(10, 5, 0), vec![0, 2, 4, 6, 8]);
        assert_eq!(spread_turned(10, 5, 1), vec![1, 3, 5, 7, 9]);
        assert_eq!(spread_turned(10, 5, 2), spread_turned(10, 5, 0));
        let n = 15_600;
        let mut seen = vec![false; n];
        for turn in 0..3 {
            let rows = spread_turned(n, 4096, turn);
            assert_eq!(rows.len(), 4096);
            assert!(rows.windows(2).all(|w| w[0] < w[1]) && rows[4095] < n);
            for r in rows {
                seen[r] = true;
            }
        }
        // Three turns of a stride of 3 (n / max = 3.8) reach 3 of every
        // 3-4 indices.
        assert!(seen.iter().filter(|&&s| s).count() >= 3 * 4096);
    }

    #[test]
    fn spread_keeps_at_most_max_evenly_and_all_when_they_fit() {
        let v: Vec<usize> = (0..10).collect();
        assert_eq!(spread(v.clone(), 20), v);
        assert_eq!(spread(v.clone(), 10), v);
        assert_eq!(spread(v.clone(), 5), vec![0, 2, 4, 6, 8]);
        assert_eq!(spread(v.clone(), 3), vec![0, 3, 6]);
        let many: Vec<usize> = (0..15_600).collect();
        let kept = spread(many, 4096);
        assert_eq!(kept.len(), 4096);
        assert!(kept.windows(2).all(|w| w[0] < w[1] && w[1] - w[0] <= 4));
    }
}
