//! `tdfa train` and `tdfa eval`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use tdfa::data::{Dataset, Sequence, TupleConfig};
use tdfa::{
    Augment, DescribePath, Describer, FitData, Loss, LrScale, ModelConfig, TrainConfig, Trainer,
};

/// The dataset's sequences, in manifest order.
pub(crate) fn load(dataset: &Path) -> Result<(Dataset, Vec<Sequence>)> {
    let ds = crate::dataset::open(dataset, "--dataset")?;
    let seqs = ds
        .manifest()
        .sequences
        .iter()
        .map(|s| ds.read_sequence(&s.name))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((ds, seqs))
}

/// The positions (in manifest order) of the sequences the manifest
/// trains on; an error when it names none.
pub(crate) fn training(ds: &Dataset) -> Result<Vec<usize>> {
    let m = ds.manifest();
    let train: Vec<usize> = m
        .train
        .iter()
        .filter_map(|t| m.sequences.iter().position(|s| &s.name == t))
        .collect();
    if train.is_empty() {
        bail!(
            "{}: the manifest names no training sequence",
            ds.root().display()
        );
    }
    Ok(train)
}

/// The trainer of run folder `dir` (continued from its `latest`
/// checkpoint with `resume`, else fresh from `model`) and its
/// `train.jsonl`, opened for appending.
pub(crate) fn open_run(
    dir: &Path,
    resume: bool,
    model: impl FnOnce() -> Result<ModelConfig>,
    cfg: TrainConfig,
    seqs: &[Sequence],
    train: &[usize],
) -> Result<(Trainer, std::fs::File)> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let trainer = if resume {
        Trainer::resume(dir, "latest", cfg, seqs, train)
            .with_context(|| format!("resuming from {}", dir.display()))?
    } else {
        Trainer::new(model()?, cfg, seqs, train)?
    };
    let log_path = dir.join("train.jsonl");
    if resume {
        let dropped = trim_log(&log_path, trainer.steps())?;
        if dropped > 0 {
            eprintln!(
                "{}: {dropped} lines logged after the checkpoint (step {}) dropped: the run resumes from there",
                log_path.display(),
                trainer.steps()
            );
        }
    }
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    Ok((trainer, log))
}

/// A run's `train.jsonl` whole, `None` when there is none.
pub(crate) fn read_log(path: &Path) -> Result<Option<String>> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(Some(t)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", path.display())),
    }
}

/// Keeps the records of `train.jsonl` that the checkpoint at `step` holds:
/// a run killed after its last checkpoint logged steps (and perhaps half
/// a line) that the resumed run takes again, so that without this a log
/// would hold them twice. Step records after `step`, epoch records of
/// epochs not complete by then, and lines that are not a JSON record are
/// dropped; the file is rewritten atomically. Returns the lines dropped.
fn trim_log(path: &Path, step: usize) -> Result<usize> {
    let Some(text) = read_log(path)? else {
        return Ok(0);
    };
    let mut kept = String::with_capacity(text.len());
    let mut dropped = 0;
    // The epoch records whose epochs ended by `step`: as many as there are
    // epoch records before the first step record past `step`.
    let mut past = false;
    for line in text.lines() {
        let record: Option<serde_json::Value> = serde_json::from_str(line).ok();
        let keep = match record.as_ref().and_then(|r| r.get("kind")?.as_str()) {
            Some("step") => {
                let s = record
                    .as_ref()
                    .and_then(|r| r.get("step")?.as_u64())
                    .map_or(usize::MAX, |s| s as usize);
                past |= s > step;
                s <= step
            }
            Some(_) => !past,
            None => false,
        };
        if keep {
            kept.push_str(line);
            kept.push('\n');
        } else {
            dropped += 1;
        }
    }
    if dropped > 0 {
        tdfa::data::fsutil::write_atomic(path, kept.as_bytes())
            .with_context(|| format!("rewriting {}", path.display()))?;
    }
    Ok(dropped)
}

/// A model config from a TOML file or a preset name.
pub(crate) fn model_config(config: &str) -> Result<ModelConfig> {
    if let Some(cfg) = ModelConfig::preset(config) {
        return Ok(cfg);
    }
    let text = std::fs::read_to_string(config).with_context(|| format!("reading {config}"))?;
    ModelConfig::from_toml(&text).with_context(|| format!("in {config}"))
}

/// A model config with the network `--model` names: `tdfanet` as the
/// config has it, or a peer of Table I on the same front end (`autoplace`,
/// `seqot`, `minkloc3d`), whose sizes are the config's table of that name,
/// else the peer's preset of the config's preset name, else `tiny`'s.
pub(crate) fn network_config(config: &str, model: &str) -> Result<ModelConfig> {
    let cfg = model_config(config)?;
    let given = cfg.network();
    match model {
        "tdfanet" if given != "tdfanet" => {
            bail!("--model tdfanet, but {config} has a [{given}] table: give --model {given}")
        }
        "tdfanet" => Ok(cfg),
        peer if peer == given => Ok(cfg),
        peer if tdfa::peers::PEERS.contains(&peer) => {
            if given != "tdfanet" {
                bail!("--model {peer}, but {config} has a [{given}] table");
            }
            let sizes = tdfa::peers::PeerConfig::preset_or_tiny(peer, config)
                .context("every peer has a tiny preset")?;
            Ok(cfg.with_peer(sizes))
        }
        other => bail!(
            "unknown --model `{other}` (tdfanet, {})",
            tdfa::peers::PEERS.join(", ")
        ),
    }
}

/// What `tdfa train` takes.
#[derive(clap::Args)]
pub(crate) struct TrainArgs {
    /// The dataset folder.
    #[arg(long)]
    pub(crate) dataset: PathBuf,
    /// A model config file, or a preset name (tiny, paper).
    #[arg(long, default_value = "tiny")]
    pub(crate) config: String,
    /// The network: tdfanet, or one of Table I's peers on the same front
    /// end, training and evaluation: minkloc3d, autoplace (AutoPlace*),
    /// seqot (SeqOT*); sizes from the config's table of that name or the
    /// peer's preset of --config's name.
    /// A resumed run keeps the network of its checkpoint.
    #[arg(long, default_value = "tdfanet")]
    pub(crate) model: String,
    /// The run folder.
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Epochs to complete.
    #[arg(long, default_value_t = 1)]
    pub(crate) epochs: usize,
    /// Steps (tuples) per epoch.
    #[arg(long, default_value_t = 200)]
    pub(crate) steps_per_epoch: usize,
    /// Seed of initialisation, sampling, dropout and RANSAC.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Continue the run in `--out` from its `latest` checkpoint.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Beyond the paper: from the resumed step on, translate each pyramid
    /// level instead of the BEV map (the config's `align_levels`), so that
    /// a run trained with the paper's alignment is fine-tuned on the path
    /// whose cached streaming is exact. A fresh run takes it from its
    /// config file.
    #[arg(long, requires = "resume")]
    pub(crate) align_levels: bool,
    /// Skip the validation after each epoch.
    #[arg(long)]
    pub(crate) no_validate: bool,
    /// Validate on every n-th query.
    #[arg(long, default_value_t = 5)]
    pub(crate) query_stride: usize,
    #[command(flatten)]
    pub(crate) recipe: RecipeArgs,
}

/// The training recipe beyond the budget and the seed: the loss, the
/// negatives and the augmentation. `tdfa train`, `tdfa demo` and `tdfa
/// experiment` take the same flags; their defaults are the paper's recipe
/// (the lazy quadruplet loss on one tuple a step, random negatives, no
/// augmentation).
#[derive(Debug, Clone, clap::Args)]
pub(crate) struct RecipeArgs {
    /// Hard-negative mining: describe the training frames every this
    /// many epochs and take the nearest of the drawn candidates as
    /// negatives; with `--loss in-batch`, each place of a batch after the
    /// first is the nearest of the drawn candidates to the places taken
    /// (default: random negatives).
    #[arg(long)]
    pub(crate) mine_every: Option<usize>,
    /// With `--mine-every`: the most training frames a refresh describes
    /// (an even spread, shifted each refresh), so that its cost does not
    /// grow with the training set.
    #[arg(long, default_value_t = 4096)]
    pub(crate) mine_windows: usize,
    /// Augmentation (beyond the paper): turn each training window about z
    /// by a uniform angle in +-this many degrees (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) augment_yaw_deg: f64,
    /// Augmentation: shift each training window in x and y by uniform
    /// offsets in +-this many metres (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) augment_shift_m: f64,
    /// Augmentation: drop each point of a training window with this
    /// probability (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub(crate) augment_drop: f64,
    /// The loss: `quadruplet` (the paper's lazy quadruplet on one tuple a
    /// step) or `in-batch` (beyond the paper: `--places` places a step,
    /// every other window of the batch a negative, InfoNCE).
    #[arg(long, value_enum, default_value_t = LossArg::Quadruplet)]
    pub(crate) loss: LossArg,
    /// Places a step with `--loss in-batch` (a step describes twice as many
    /// windows).
    #[arg(long, default_value_t = 8)]
    pub(crate) places: usize,
    /// The softmax temperature of `--loss in-batch`, on cosine similarities.
    #[arg(long, default_value_t = 0.1)]
    pub(crate) temperature: f64,
    /// Adam's learning rate at the first epoch (each epoch multiplies it by
    /// the recipe's decay); the default is every table's.
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    pub(crate) lr: f64,
    /// `PATTERN=SCALE`: the variables whose names contain PATTERN learn at
    /// SCALE times `--lr` (0 freezes them); repeatable, a later one wins
    /// where two match. `.attention.offsets.=0.1` is Deformable DETR's
    /// rate for the sampling offsets. None (the default) is every table's.
    #[arg(long = "lr-scale", value_name = "PATTERN=SCALE", value_parser = parse_lr_scale)]
    pub(crate) lr_scales: Vec<LrScale>,
}

/// `--lr-scale`'s `PATTERN=SCALE` (the pattern may hold `=`: the last
/// one splits).
fn parse_lr_scale(arg: &str) -> std::result::Result<LrScale, String> {
    let (pattern, scale) = arg
        .rsplit_once('=')
        .ok_or_else(|| format!("`{arg}` is not PATTERN=SCALE"))?;
    let scale: f64 = scale
        .parse()
        .map_err(|e| format!("`{scale}` in `{arg}` is not a number: {e}"))?;
    if pattern.is_empty() || !(scale.is_finite() && scale >= 0.0) {
        return Err(format!("`{arg}` needs a pattern and a scale of at least 0"));
    }
    Ok(LrScale {
        pattern: pattern.to_string(),
        scale,
    })
}

/// `--loss`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum LossArg {
    /// The paper's lazy quadruplet loss on one tuple a step.
    Quadruplet,
    /// Several places a step, in-batch negatives, InfoNCE.
    InBatch,
}

impl RecipeArgs {
    /// The loss these flags ask for.
    fn loss(&self) -> Loss {
        match self.loss {
            LossArg::Quadruplet => Loss::LazyQuadruplet,
            LossArg::InBatch => Loss::InBatch {
                places: self.places,
                temperature: self.temperature,
            },
        }
    }

    /// The training configuration of this recipe at `steps_per_epoch`
    /// steps an epoch from `seed`.
    pub(crate) fn train_config(&self, steps_per_epoch: usize, seed: u64) -> TrainConfig {
        TrainConfig {
            steps_per_epoch,
            seed,
            tuple: TupleConfig::tiny(),
            mining_every_epochs: self.mine_every,
            mining_windows: self.mine_windows,
            augment: Augment {
                yaw_deg: self.augment_yaw_deg,
                shift_m: self.augment_shift_m,
                drop: self.augment_drop,
            },
            loss: self.loss(),
            lr: self.lr,
            lr_scales: self.lr_scales.clone(),
            ..Default::default()
        }
    }

    /// A short name of the recipe for folder names, `None` for the
    /// paper's: `in-batch-p4-t0.1`, then `-mine1-w4096` with mining and
    /// `-yaw10-shift2-drop0.1` with augmentation (the flags that matter
    /// to the loss; the others at their defaults are left out).
    pub(crate) fn label(&self) -> Option<String> {
        let mut parts = Vec::new();
        if self.loss == LossArg::InBatch {
            parts.push(format!("in-batch-p{}-t{}", self.places, self.temperature));
        }
        if let Some(every) = self.mine_every {
            parts.push(format!("mine{every}-w{}", self.mine_windows));
        }
        if self.lr != TrainConfig::default().lr {
            parts.push(format!("lr{}", self.lr));
        }
        for LrScale { pattern, scale } in &self.lr_scales {
            let name: String = pattern
                .trim_matches('.')
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
                .collect();
            parts.push(format!("lr{scale}-{name}"));
        }
        if self.augment_yaw_deg != 0.0 || self.augment_shift_m != 0.0 || self.augment_drop != 0.0 {
            parts.push(format!(
                "yaw{}-shift{}-drop{}",
                self.augment_yaw_deg, self.augment_shift_m, self.augment_drop
            ));
        }
        (!parts.is_empty()).then(|| parts.join("-"))
    }
}

/// What `--run` (and `tdfa train --out`) takes, for error messages.
pub(crate) const RUN_FOLDER: &str =
    "a run folder (checkpoints and train.jsonl, from tdfa train --out)";

pub(crate) fn train(a: TrainArgs) -> Result<()> {
    crate::dataset::expect_folder(&a.out, "--out", RUN_FOLDER)?;
    let (ds, seqs) = load(&a.dataset)?;
    let train = training(&ds)?;
    let cfg = a.recipe.train_config(a.steps_per_epoch, a.seed);
    let model = || network_config(&a.config, &a.model);
    let (mut trainer, mut log) = open_run(&a.out, a.resume, model, cfg, &seqs, &train)?;
    if a.align_levels && !trainer.net().config().align_levels {
        trainer.set_align_levels(true).context("--align-levels")?;
        // The log says from which step the run describes another way.
        writeln!(
            log,
            "{}",
            serde_json::json!({"kind": "align_levels", "step": trainer.steps()})
        )?;
        eprintln!(
            "{}: from step {} on, each pyramid level is aligned instead of the BEV map",
            a.out.display(),
            trainer.steps() + 1
        );
    }
    let data = FitData {
        sequences: &seqs,
        train_only_scenarios: &ds.manifest().train_only_scenarios,
        validation: &ds.manifest().validation,
        validate: !a.no_validate,
        query_stride: a.query_stride,
    };
    let started = std::time::Instant::now();
    let mut bars = crate::progress::Bars::new("tdfa train");
    let best = trainer.fit(a.epochs, &a.out, &data, &mut log, &mut bars)?;
    log.flush()?;
    crate::emit(format_args!(
        "trained to step {} (epoch {}) in {:.1} s; best Recall@1 {}; checkpoints and train.jsonl in {}",
        trainer.steps(),
        trainer.epoch(),
        started.elapsed().as_secs_f64(),
        best.map_or("not validated".to_string(), |b| format!("{b:.1}")),
        a.out.display()
    ))?;
    Ok(())
}

/// A dataset and a checkpoint of a run on it (`tdfa eval`, `tdfa whiten`).
#[derive(clap::Args)]
pub(crate) struct RunOn {
    /// The dataset folder.
    #[arg(long)]
    pub(crate) dataset: PathBuf,
    /// The run folder with the checkpoint.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// The checkpoint: best or latest (or a name `tdfa whiten` saved).
    #[arg(long, default_value = "best")]
    pub(crate) checkpoint: String,
}

/// What `tdfa eval` takes.
#[derive(clap::Args)]
pub(crate) struct EvalArgs {
    #[command(flatten)]
    pub(crate) on: RunOn,
    /// One JSON object a line instead of a markdown table.
    #[arg(long)]
    pub(crate) json: bool,
    /// Describe by the cached streaming path (each scan's pyramid
    /// levels computed once and translated per level) instead of the
    /// exact one, to measure the recall it keeps.
    #[arg(long)]
    pub(crate) cached_pyramid: bool,
    /// Leave the checkpoint's learned whitening off (when it has one), to
    /// measure what it adds.
    #[arg(long)]
    pub(crate) no_whitening: bool,
    /// Evaluate every n-th query of each set (the databases whole).
    #[arg(long, default_value_t = 1)]
    pub(crate) query_stride: usize,
    /// Score the manifest's validation split (what picks a run's `best`)
    /// instead of the test sets, to compare checkpoints without touching
    /// the test queries.
    #[arg(long, conflicts_with = "verify")]
    pub(crate) validation: bool,
    /// Also score with geometric verification (both reports, and the
    /// accepted closures' pose errors).
    #[command(flatten)]
    pub(crate) verify: crate::closures::VerifyArgs,
    /// Write the queries missed at Recall@1 to this file (JSON lines:
    /// the set, the query's sequence, scan and pose, its top-1 and how far
    /// that is, the rank of its first true match) and a count per set of
    /// how far they missed to stderr, to find where a model fails.
    #[arg(long, value_name = "PATH", conflicts_with = "verify")]
    pub(crate) misses: Option<PathBuf>,
    /// Re-rank each query's top 25 as AutoPlace does: by `ALPHA` times the
    /// KL divergence of the newest scans' RCS histograms (1 dB bins over
    /// [-20, 40] dBsm, of the static points) plus `1 - ALPHA` times the
    /// descriptor distance. For AutoPlace* runs (any model takes it).
    #[arg(long, value_name = "ALPHA", conflicts_with_all = ["verify", "misses"])]
    pub(crate) rcs_rerank: Option<f64>,
    /// The front end's seed (the RANSAC ego-velocity's draws), as a run of
    /// this seed seeds it: `tdfa experiment --seed S` scores its runs with
    /// seed S's, so `--seed S` gives its figures again. The draws move a
    /// row's Recall@1 by about a point (docs/results.md, Table II).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
}

pub(crate) fn eval(a: &EvalArgs) -> Result<()> {
    let (dataset, run, name) = (&a.on.dataset, &a.on.run, a.on.checkpoint.as_str());
    crate::dataset::expect_folder(run, "--run", RUN_FOLDER)?;
    let (ds, seqs) = load(dataset)?;
    let mut model = Describer::from_checkpoint(run, name)
        .with_context(|| format!("loading checkpoint `{name}` of {}", run.display()))?;
    let (path, label) = if a.cached_pyramid {
        (DescribePath::CachedPyramid, ", cached pyramid")
    } else {
        (DescribePath::Exact, "")
    };
    let whitening = match (model.net().whitening().is_some(), a.no_whitening) {
        (false, _) => "",
        (true, false) => ", whitened",
        (true, true) => {
            model.set_whitening(None)?;
            ", whitening left off"
        }
    };
    let (m, radii) = (ds.manifest(), tdfa::data::Radii::default());
    let (plan, split) = if a.validation {
        let Some(plan) = tdfa::eval::EvalPlan::validation_sets(&seqs, m, radii, a.query_stride)
        else {
            bail!(
                "{}: the manifest has no validation split (its `validation` list is empty)",
                dataset.display()
            );
        };
        (plan, ", validation split")
    } else {
        let plan = tdfa::eval::EvalPlan::test_sets(&seqs, m, radii, a.query_stride);
        (plan, "")
    };
    let title = format!(
        "{} ({name}{label}{whitening}) on {}{split}",
        model.net().config().method(),
        dataset.display()
    );
    let mut bars = crate::progress::Bars::new("tdfa eval");
    if a.verify.verify {
        return eval_verified(a, &model, &ds, &seqs, &plan, &title, path, &mut bars);
    }
    if let Some(alpha) = a.rcs_rerank {
        let cfg = tdfa::peers::rcs::RcsRerankConfig {
            alpha,
            ..Default::default()
        };
        cfg.validate().context("--rcs-rerank")?;
        let (fronts, d) = model.describe_plan(&seqs, &plan, a.seed, path, &mut bars)?;
        let title = format!("{title}, RCS re-ranked (alpha {alpha})");
        let dim = model.net().config().descriptor_dim();
        let report = tdfa::eval::rcs_reranked_report(&title, &plan, &d, dim, &fronts, &cfg)?;
        return print_report(&report, a.json);
    }
    let report = match &a.misses {
        None => model.evaluate(&seqs, &plan, &title, a.seed, path, &mut bars)?,
        Some(out) => {
            let (fronts, d) = model.describe_plan(&seqs, &plan, a.seed, path, &mut bars)?;
            let dim = model.net().config().descriptor_dim();
            let poses: Vec<&[tdfa::data::Pose]> = seqs.iter().map(|s| s.poses.as_slice()).collect();
            let (report, misses) =
                tdfa::eval::descriptor_report_with_misses(&title, &plan, &d, dim, &poses)?;
            write_misses(out, &plan, &misses, &seqs, &fronts)?;
            report
        }
    };
    print_report(&report, a.json)
}

/// A report as `tdfa eval` prints it: markdown, or a JSON line a set.
fn print_report(report: &tdfa::retrieval::Report, json: bool) -> Result<()> {
    if json {
        for set in &report.sets {
            let e = &set.evaluation;
            let at = |n: usize| e.recall.get(n - 1).copied().unwrap_or(0.0);
            let line = serde_json::json!({
                "set": set.name,
                "recall": {"1": at(1), "5": at(5), "10": at(10)},
                "queries": e.queries,
                "left_out": e.left_out,
                "max_f1": e.max_f1,
            });
            crate::emit(line)?;
        }
    } else {
        crate::emit_text(format_args!("{}", report.to_markdown()))?;
    }
    Ok(())
}

/// Consecutive missed queries that `tdfa eval --misses` counts as a
/// stretch of road.
const STRETCH: usize = 5;

/// `tdfa eval --misses`: the queries missed at Recall@1 as JSON lines in
/// `out` (sequences by name), and per set on stderr how many
/// missed by how far: a top-1 inside the negative radius is a near miss
/// (one in another town has no distance), a first true match within the
/// top 5 is one a re-ranking could recover. Each line also has the
/// static points (what the BEV encoder sees after DPR) of the query's
/// scan, of its top-1 and of its nearest true match, from `fronts`
/// (per sequence and scan, as `Describer::describe_plan` gives them):
/// a nearest match that sees under a quarter of the query's points is a
/// database frame blinded (by a vehicle just ahead, say), which no
/// descriptor can match.
fn write_misses(
    out: &Path,
    plan: &tdfa::eval::EvalPlan,
    misses: &[tdfa::eval::Miss],
    seqs: &[Sequence],
    fronts: &[Vec<tdfa::FrontEnd>],
) -> Result<()> {
    let name = |i: usize| seqs.get(i).map_or("?", |s| s.info.name.as_str());
    let points = |[sequence, scan]: [usize; 2]| {
        fronts
            .get(sequence)
            .and_then(|f| f.get(scan))
            .map(|f| f.scan.len())
    };
    let blind = |m: &tdfa::eval::Miss| match (points(m.query), points(m.nearest_match)) {
        (Some(q), Some(t)) => 4 * t < q,
        _ => false,
    };
    let mut text = String::new();
    for m in misses {
        let line = serde_json::json!({
            "set": m.set,
            "query": {"sequence": name(m.query[0]), "scan": m.query[1], "index": m.index},
            "query_pose": {"x_m": m.query_pose[0], "y_m": m.query_pose[1], "yaw_deg": m.query_pose[2]},
            "top1": {"sequence": name(m.top1[0]), "scan": m.top1[1]},
            "top1_distance_m": m.top1_distance_m,
            "top1_heading_deg": m.top1_heading_deg,
            "first_match_rank": m.first_match_rank,
            "nearest_match": {"sequence": name(m.nearest_match[0]), "scan": m.nearest_match[1]},
            "nearest_match_distance_m": m.nearest_match_distance_m,
            "static_points": {
                "query": points(m.query),
                "top1": points(m.top1),
                "nearest_match": points(m.nearest_match),
            },
        });
        text.push_str(&line.to_string());
        text.push('\n');
    }
    tdfa::data::fsutil::write_atomic(out, text.as_bytes())
        .with_context(|| format!("writing {}", out.display()))?;
    let near = plan.radii.negative_m;
    for set in &plan.sets {
        let of: Vec<&tdfa::eval::Miss> = misses.iter().filter(|m| m.set == set.name).collect();
        let count = |f: &dyn Fn(&tdfa::eval::Miss) -> bool| of.iter().filter(|m| f(m)).count();
        let rank = |lo: usize, hi: usize| {
            count(&|m| m.first_match_rank.is_some_and(|r| (lo..=hi).contains(&r)))
        };
        // Misses in runs of STRETCH or more consecutive queries.
        let mut stretches = (0, 0);
        let mut k = 0;
        while k < of.len() {
            let mut end = k + 1;
            while end < of.len() && of[end].index == of[end - 1].index + 1 {
                end += 1;
            }
            if end - k >= STRETCH {
                stretches.0 += 1;
                stretches.1 += end - k;
            }
            k = end;
        }
        let far =
            |lo: f64, hi: f64| count(&|m| m.top1_distance_m.is_some_and(|d| d >= lo && d < hi));
        eprintln!(
            "{}: {} of {} queries missed, {} in {} stretches of {STRETCH}+ consecutive queries; top-1 within {near} m {}, {near}-40 m {}, further {}, another town {}, facing over 90 deg away {}; first true match ranked 2-5 {}, 6-{} {}, lower {}; nearest true match with under a quarter of the query's static points {}",
            set.name,
            of.len(),
            set.queries.len(),
            stretches.1,
            stretches.0,
            far(0.0, near),
            far(near, 40.0),
            far(40.0, f64::INFINITY),
            count(&|m| m.top1_distance_m.is_none()),
            count(&|m| m.top1_heading_deg.is_some_and(|h| h > 90.0)),
            rank(2, 5),
            tdfa::eval::MAX_N,
            rank(6, tdfa::eval::MAX_N),
            count(&|m| m.first_match_rank.is_none()),
            count(&blind),
        );
    }
    eprintln!("{} misses written to {}", misses.len(), out.display());
    Ok(())
}

/// `tdfa eval --verify`: the threshold calibrated (or given), then the
/// test sets scored with and without verification.
#[allow(clippy::too_many_arguments)]
fn eval_verified(
    a: &EvalArgs,
    model: &Describer,
    ds: &tdfa::data::Dataset,
    seqs: &[tdfa::data::Sequence],
    plan: &tdfa::eval::EvalPlan,
    title: &str,
    path: DescribePath,
    bars: &mut crate::progress::Bars,
) -> Result<()> {
    let settings = a
        .verify
        .settings(model, ds, seqs, a.query_stride, a.seed, path, bars)?;
    let (verify, closures) = (settings.verify(), settings.closures());
    let calibration = &settings.calibration;
    let (plain, verified, sets) =
        model.evaluate_verified(seqs, plan, title, a.seed, path, &verify, &closures, bars)?;
    let errors = |s: &tdfa::eval::SetClosures| {
        let q = tdfa::eval::SetClosures::quantile;
        serde_json::json!({
            "accepted": s.accepted,
            "accepted_correct": s.accepted_correct,
            "accepted_pose_wrong": s.accepted_pose_wrong,
            "translation_m": {"median": q(&s.translation_error_m, 0.5), "p95": q(&s.translation_error_m, 0.95)},
            "yaw_deg": {"median": q(&s.yaw_error_deg, 0.5), "p95": q(&s.yaw_error_deg, 0.95)},
        })
    };
    if a.json {
        crate::emit(serde_json::json!({ "calibration": calibration }))?;
        for ((p, v), s) in plain.sets.iter().zip(&verified.sets).zip(&sets) {
            let line = |e: &tdfa::retrieval::Evaluation| {
                let at = |n: usize| e.recall.get(n - 1).copied().unwrap_or(0.0);
                serde_json::json!({
                    "recall": {"1": at(1), "5": at(5), "10": at(10)},
                    "recall_at_full_precision": e.recall_at_full_precision,
                    "max_f1": e.max_f1,
                })
            };
            crate::emit(serde_json::json!({
                "set": p.name,
                "queries": p.evaluation.queries,
                "left_out": p.evaluation.left_out,
                "plain": line(&p.evaluation),
                "verified": line(&v.evaluation),
                "closures": errors(s),
            }))?;
        }
    } else {
        crate::emit(format_args!("calibration: {calibration}\n"))?;
        crate::emit_text(format_args!(
            "{}\n{}",
            plain.to_markdown(),
            verified.to_markdown()
        ))?;
        crate::emit(format_args!(
            "\n| set | accepted | within 5 m | pose wrong | translation error median / p95 (m) | yaw error median / p95 (deg) |"
        ))?;
        crate::emit(format_args!("|---|---|---|---|---|---|"))?;
        let f = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |x| format!("{x:.3}"));
        for s in &sets {
            let q = tdfa::eval::SetClosures::quantile;
            crate::emit(format_args!(
                "| {} | {} | {} | {} | {} / {} | {} / {} |",
                s.name,
                s.accepted,
                s.accepted_correct,
                s.accepted_pose_wrong,
                f(q(&s.translation_error_m, 0.5)),
                f(q(&s.translation_error_m, 0.95)),
                f(q(&s.yaw_error_deg, 0.5)),
                f(q(&s.yaw_error_deg, 0.95)),
            ))?;
        }
    }
    Ok(())
}

/// What `tdfa whiten` takes.
#[derive(clap::Args)]
pub(crate) struct WhitenArgs {
    /// The dataset is the one the run trained on: its manifest's training
    /// sequences give the descriptors.
    #[command(flatten)]
    pub(crate) on: RunOn,
    /// The name to save it under (default: the checkpoint's name with
    /// `-whitened`), so that the original stays as it was.
    #[arg(long = "as")]
    pub(crate) save_as: Option<String>,
    /// The eigenvalues' shrinkage towards the largest.
    #[arg(long, default_value_t = 1e-3)]
    pub(crate) shrinkage: f64,
    /// Beyond the paper: first set every BatchNorm's running statistics
    /// to their mean over this many training windows (PreciseBN, 16
    /// windows a batch) in place of training's moving average, then fit
    /// the whitening on what that model describes.
    #[arg(long, value_name = "WINDOWS")]
    pub(crate) precise_bn: Option<usize>,
}

/// Windows a forward of `tdfa whiten --precise-bn`: twice a training
/// step's 4 places' query and positive.
const PRECISE_BN_BATCH: usize = 16;

pub(crate) fn whiten(a: &WhitenArgs) -> Result<()> {
    let (run, name) = (&a.on.run, a.on.checkpoint.as_str());
    crate::dataset::expect_folder(run, "--run", RUN_FOLDER)?;
    let (ds, seqs) = load(&a.on.dataset)?;
    let train = training(&ds)?;
    let save_as = a
        .save_as
        .clone()
        .unwrap_or_else(|| format!("{name}-whitened"));
    if save_as == name {
        bail!("--as `{save_as}` would overwrite the checkpoint it whitens");
    }
    let meta = tdfa::checkpoint::read_meta(run, name)
        .with_context(|| format!("reading checkpoint `{name}` of {}", run.display()))?;
    let cfg = TrainConfig {
        tuple: TupleConfig::tiny(),
        ..Default::default()
    };
    let mut trainer = Trainer::from_weights(run, name, cfg, &seqs, &train)
        .with_context(|| format!("loading checkpoint `{name}` of {}", run.display()))?;
    let mut bars = crate::progress::Bars::new("tdfa whiten");
    if let Some(windows) = a.precise_bn {
        let used = trainer.recalibrate_batch_norm(windows, PRECISE_BN_BATCH, &mut bars)?;
        crate::emit(format_args!(
            "BatchNorm statistics of checkpoint `{name}` recalibrated on {used} training windows"
        ))?;
    }
    let fitted = trainer.fit_whitening(a.shrinkage, &mut bars)?;
    let path = trainer.save_weights_only(run, &save_as, meta.metrics)?;
    crate::emit(format_args!(
        "whitened checkpoint `{name}` (step {}) on {fitted} of its {} training frames (`whitening.max_windows`, evenly spread): {}",
        meta.step,
        trainer.training_frame_count(),
        path.display()
    ))?;
    Ok(())
}

/// What `tdfa export` takes.
#[derive(clap::Args)]
pub(crate) struct ExportArgs {
    /// The run folder with the checkpoint.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// The checkpoint: best or latest (or a name `tdfa whiten` saved).
    #[arg(long, default_value = "best")]
    pub(crate) checkpoint: String,
    /// The name to save it under (default: the checkpoint's own, which it
    /// replaces).
    #[arg(long = "as")]
    pub(crate) save_as: Option<String>,
    /// The folder to write it in (default: the run folder).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
}

pub(crate) fn export(a: &ExportArgs) -> Result<()> {
    let name = a.checkpoint.as_str();
    crate::dataset::expect_folder(&a.run, "--run", RUN_FOLDER)?;
    let out = a.out.clone().unwrap_or_else(|| a.run.clone());
    let save_as = a.save_as.clone().unwrap_or_else(|| name.to_string());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    // `latest` is what `--resume` continues: replacing it by its weights
    // would end the run.
    let same_folder = std::fs::canonicalize(&out).ok() == std::fs::canonicalize(&a.run).ok();
    if save_as == "latest" && same_folder {
        bail!(
            "exporting over `latest` of {} would drop the optimiser moments `tdfa train --resume` continues from; give --as NAME or --out DIR",
            a.run.display()
        );
    }
    let before = tdfa::checkpoint::weights_bytes(&a.run, name)
        .with_context(|| format!("reading checkpoint `{name}` of {}", a.run.display()))?;
    let path = tdfa::checkpoint::export_weights_only(&a.run, name, &out, &save_as)
        .with_context(|| format!("exporting checkpoint `{name}` of {}", a.run.display()))?;
    let meta = tdfa::checkpoint::read_meta(&out, &save_as)?;
    let after = tdfa::checkpoint::weights_bytes(&out, &save_as)?;
    crate::emit(format_args!(
        "exported `{name}` (step {}) of {} as `{save_as}`, weights and whitening only: {:.1} MB, was {:.1} MB: {}",
        meta.step,
        a.run.display(),
        after as f64 / 1e6,
        before as f64 / 1e6,
        path.display()
    ))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::parse_lr_scale;

    #[test]
    fn lr_scales_parse_and_bad_ones_say_why() {
        let s = parse_lr_scale(".attention.offsets.=0.1").unwrap();
        assert_eq!((s.pattern.as_str(), s.scale), (".attention.offsets.", 0.1));
        // The last `=` splits.
        let s = parse_lr_scale("a=b=0").unwrap();
        assert_eq!((s.pattern.as_str(), s.scale), ("a=b", 0.0));
        for (arg, says) in [
            ("offsets", "PATTERN=SCALE"),
            ("offsets=fast", "not a number"),
            ("=0.5", "a pattern"),
            ("offsets=-1", "at least 0"),
            ("offsets=inf", "at least 0"),
            ("offsets=NaN", "at least 0"),
        ] {
            let err = parse_lr_scale(arg).unwrap_err();
            assert!(err.contains(says), "{arg}: {err}");
        }
    }
}
