//! `tdfa demo`: the whole job on the built-in world. Simulate it (or reuse
//! it), train the model and the plain variant for a fixed budget of steps
//! (or reuse their checkpoints), score both and ScanContext on the same
//! queries, print the table and write the report.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use tdfa::baselines::ScanContextConfig;
use tdfa::data::{Dataset, Radii};
use tdfa::eval::{EvalPlan, scancontext_report};
use tdfa::radar::{EgoVelocityEstimator, RadarScan, remove_dynamic_points, scan_rng};
use tdfa::retrieval::Report;
use tdfa::sim::SimConfig;
use tdfa::{DescribePath, Describer, FitData, ModelConfig, checkpoint};

use crate::progress::Bars;
use crate::train::{RecipeArgs, load, model_config, open_run, training};

/// What `tdfa demo` and `tdfa experiment` take.
#[derive(Debug, Clone, clap::Args)]
pub(crate) struct DemoArgs {
    /// The output folder: dataset/ and runs/ in it; report.md,
    /// summary.json and reports/ in it for the demo, in <out>/ablation/ or
    /// <out>/baselines/ for a table. Default target/demo-run, or
    /// target/experiments for both tables (the second reuses the plain and
    /// full models the first trained).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// The simulated world: tiny, demo or paper.
    #[arg(long, default_value = "demo")]
    pub(crate) world: String,
    /// The model: a config file or a preset name (tiny, paper).
    #[arg(long, default_value = "tiny")]
    pub(crate) model: String,
    /// Epochs of training (the learning rate decays per epoch).
    #[arg(long, default_value_t = 2)]
    pub(crate) epochs: usize,
    /// Steps (tuples) per epoch.
    #[arg(long, default_value_t = 25)]
    pub(crate) steps_per_epoch: usize,
    /// Seed of the world (added to the preset's), the initialisation and
    /// the sampling.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Evaluate every n-th query of each set (the databases whole).
    #[arg(long, default_value_t = 4)]
    pub(crate) query_stride: usize,
    /// Also score every model on a held-out world: another seed, twice the
    /// appearance change and the traffic (its report in `held-out/` beside
    /// the main one).
    #[arg(long)]
    pub(crate) held_out: bool,
    /// The demo and `baselines` also score the shipped model: the `best`
    /// checkpoint of this run folder (trained on many other towns,
    /// docs/results.md), its row first, on the held-out world too; skipped
    /// with a message when it is not there.
    #[arg(long, default_value = SHIPPED_MODEL)]
    pub(crate) shipped: PathBuf,
    /// Every trained row's recipe (the same for all rows of a table). With
    /// one other than the paper's, the runs go to `runs/<recipe>/` and a
    /// table's report to `<out>/<table>-<recipe>/`, beside those of the
    /// paper's recipe on the same world.
    #[command(flatten)]
    pub(crate) recipe: RecipeArgs,
}

/// Where the repository keeps its shipped model (a run folder), relative
/// to the repository root.
pub(crate) const SHIPPED_MODEL: &str = "models/tiny-towns";

/// The "All" row of a report: (R@1, R@5, R@10, queries).
fn all_row(report: &Report) -> (f64, f64, f64, usize) {
    let set = report
        .sets
        .iter()
        .find(|s| s.name == "All")
        .or(report.sets.last());
    set.map_or((0.0, 0.0, 0.0, 0), |s| {
        let at = |n: usize| s.evaluation.recall.get(n - 1).copied().unwrap_or(0.0);
        (at(1), at(5), at(10), s.evaluation.queries)
    })
}

/// The held-out check's world: the same preset with another seed and
/// stronger appearance change ([`held_out_world`]).
fn held_out_config(world: &str, seed: u64) -> Result<SimConfig> {
    let Some(mut cfg) = SimConfig::preset(world) else {
        bail!("unknown world `{world}` (tiny, demo, paper)");
    };
    cfg.seed = cfg.seed.wrapping_add(seed);
    Ok(held_out_world(cfg))
}

/// `cfg` made the held-out check's world (also `tdfa simulate
/// --held-out`): its seed moved by 1 000 003, twice the vegetation
/// change, the moved parked cars and the temporary objects (up to all of
/// them), and twice the traffic.
pub(crate) fn held_out_world(mut cfg: SimConfig) -> SimConfig {
    cfg.seed = cfg.seed.wrapping_add(1_000_003);
    cfg.world.vegetation_change = (2.0 * cfg.world.vegetation_change).min(1.0);
    cfg.world.parked_car_change = (2.0 * cfg.world.parked_car_change).min(1.0);
    cfg.world.temporary_objects = (2.0 * cfg.world.temporary_objects).min(1.0);
    cfg.traffic.cars_per_km *= 2.0;
    cfg.traffic.cyclists_per_km *= 2.0;
    cfg.traffic.pedestrians_per_km *= 2.0;
    cfg
}

/// The dataset in `dir`, simulated from `world` when `dir` holds none.
fn world(dir: &Path, world: &str, seed: u64) -> Result<()> {
    let Some(mut cfg) = SimConfig::preset(world) else {
        bail!("unknown world `{world}` (tiny, demo, paper)");
    };
    cfg.seed = cfg.seed.wrapping_add(seed);
    simulated(dir, world, &cfg)
}

/// The dataset in `dir`, simulated from `cfg` when `dir` holds none.
fn simulated(dir: &Path, world: &str, cfg: &SimConfig) -> Result<()> {
    if dir.join("manifest.toml").exists() {
        let ds = Dataset::open(dir).with_context(|| format!("opening {}", dir.display()))?;
        if ds.manifest().name != world {
            bail!(
                "{} holds the `{}` world, not `{world}`: give another --out",
                dir.display(),
                ds.manifest().name
            );
        }
        crate::emit(format_args!("world: reusing {}", dir.display()))?;
        return Ok(());
    }
    let started = Instant::now();
    let ds = tdfa::write_simulated_dataset(cfg, dir)
        .with_context(|| format!("writing {}", dir.display()))?;
    let scans: usize = ds.manifest().sequences.iter().map(|s| s.scans).sum();
    crate::emit(format_args!(
        "world: simulated `{world}` (seed {}) into {} ({} sequences, {scans} scans) in {:.1} s",
        cfg.seed,
        dir.display(),
        ds.manifest().sequences.len(),
        started.elapsed().as_secs_f64()
    ))?;
    Ok(())
}

/// What an experiment compares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Experiment {
    /// The model, its plain variant, ScanContext.
    Demo,
    /// Table II: plain, +DPR, +DPR+FA, +DPR+FA+TSP, the full model.
    Ablation,
    /// Table I: ScanContext, the peers (MinkLoc3D, AutoPlace*, SeqOT*), a
    /// single-scan model (K = 1), the plain sequential variant, the full
    /// model.
    Baselines,
}

impl Experiment {
    /// Where its outputs go without `--out`: the two tables share one
    /// folder (world, held-out world, runs), so the second reuses the plain
    /// and full models the first trained.
    fn default_out(self) -> PathBuf {
        PathBuf::from(match self {
            Self::Demo => "target/demo-run",
            Self::Ablation | Self::Baselines => "target/experiments",
        })
    }

    /// Where its report goes in the output folder: the folder itself for
    /// the demo, `<out>/<name>/` for a table (the two share the folder).
    fn report_dir(self, out: &Path, recipe: Option<&str>) -> PathBuf {
        let table = |name: &str| match recipe {
            Some(r) => out.join(format!("{name}-{r}")),
            None => out.join(name),
        };
        match self {
            Self::Demo => out.to_path_buf(),
            Self::Ablation => table("ablation"),
            Self::Baselines => table("baselines"),
        }
    }

    /// By name: demo, ablation, baselines.
    pub(crate) fn named(name: &str) -> Result<Self> {
        Ok(match name {
            "demo" => Self::Demo,
            "ablation" => Self::Ablation,
            "baselines" => Self::Baselines,
            other => bail!("unknown experiment `{other}` (ablation, baselines, demo)"),
        })
    }

    /// The methods: a name, a run folder, a model (`None`: ScanContext).
    fn variants(
        self,
        full: &ModelConfig,
        label: &str,
    ) -> Vec<(String, String, Option<ModelConfig>)> {
        let v =
            |name: &str, slug: &str, m: ModelConfig| (name.to_string(), slug.to_string(), Some(m));
        let plain = full.clone().plain();
        let with = |f: &dyn Fn(&mut ModelConfig)| {
            let mut m = plain.clone();
            f(&mut m);
            m
        };
        let single = {
            let mut m = full.clone();
            m.frames = 1;
            m
        };
        // Table I's peers: the same front end and window, their sizes the
        // peer's preset of the model's preset name (else `tiny`'s).
        let peers: Vec<_> = tdfa::peers::PEERS
            .iter()
            .filter_map(|name| tdfa::peers::PeerConfig::preset_or_tiny(name, label))
            .map(|sizes| {
                let cfg = full.clone().with_peer(sizes);
                v(&format!("{} ({label})", cfg.method()), cfg.network(), cfg)
            })
            .collect();
        let sc = ("ScanContext".to_string(), String::new(), None);
        match self {
            Self::Demo => vec![
                v(&format!("TDFANet ({label})"), "tdfanet", full.clone()),
                v(&format!("plain TDFANet ({label})"), "plain", plain),
                sc,
            ],
            Self::Ablation => vec![
                v("TDFANet (plain)", "plain", plain.clone()),
                v("TDFANet-DPR", "dpr", with(&|m| m.dpr = true)),
                v(
                    "TDFANet-DPR-FA",
                    "dpr-fa",
                    with(&|m| {
                        m.dpr = true;
                        m.alignment = true;
                    }),
                ),
                v(
                    "TDFANet-DPR-FA-TSP",
                    "dpr-fa-tsp",
                    with(&|m| {
                        m.dpr = true;
                        m.alignment = true;
                        m.stpdfa.pyramid = true;
                    }),
                ),
                v("TDFANet-DPR-FA-TSP-DA", "tdfanet", full.clone()),
            ],
            Self::Baselines => [
                vec![sc],
                peers,
                vec![
                    v(&format!("TDFANet, one scan ({label})"), "single", single),
                    v(&format!("plain sequential ({label})"), "plain", plain),
                    v(&format!("TDFANet ({label})"), "tdfanet", full.clone()),
                ],
            ]
            .concat(),
        }
    }
}

/// The static points of every scan (DPR with tdfa-radar's defaults, seeded
/// per scan), for ScanContext: what TDFANet's DPR gives the model.
fn static_scans(seqs: &[tdfa::data::Sequence], seed: u64) -> Result<Vec<Vec<RadarScan>>> {
    use rayon::prelude::*;
    let est = EgoVelocityEstimator::new(Default::default())?;
    Ok(seqs
        .iter()
        .enumerate()
        .map(|(s, seq)| {
            seq.scans
                .par_iter()
                .enumerate()
                .map(|(k, scan)| {
                    let mut rng = scan_rng(seed ^ (s as u64 + 1).wrapping_mul(0x5c5c), k);
                    remove_dynamic_points(scan, &est, &mut rng)
                        .map_or_else(|_| scan.clone(), |d| d.static_scan)
                })
                .collect()
        })
        .collect())
}

/// Trains every model of `experiment` with the same seed and budget (or
/// continues the checkpoints in `--out`), scores each and ScanContext by
/// the same plan, and writes the report.
pub(crate) fn run(experiment: Experiment, a: &DemoArgs) -> Result<()> {
    let started = Instant::now();
    let shipped_model = match experiment {
        Experiment::Demo | Experiment::Baselines => load_shipped(a)?,
        Experiment::Ablation => None,
    };
    let out = a.out.clone().unwrap_or_else(|| experiment.default_out());
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let dataset = out.join("dataset");
    world(&dataset, &a.world, a.seed)?;
    let (ds, seqs) = load(&dataset)?;
    let train = training(&ds)?;
    let train_only = ds.manifest().train_only_scenarios.clone();
    let plan = EvalPlan::test_sets(&seqs, ds.manifest(), Radii::default(), a.query_stride);
    crate::emit(format_args!(
        "protocol: {} sets, {} queries (every {} of each set), {} frames described per model",
        plan.sets.len(),
        plan.queries(),
        a.query_stride.max(1),
        plan.frames.len()
    ))?;
    let full = model_config(&a.model)?;
    // A preset's name, or a config file's stem.
    let label = Path::new(&a.model)
        .file_stem()
        .map_or(a.model.clone(), |s| s.to_string_lossy().into_owned());
    let held = if a.held_out {
        let dir = out.join("held-out-dataset");
        simulated(&dir, &a.world, &held_out_config(&a.world, a.seed)?)?;
        let (hds, hseqs) = load(&dir)?;
        let hplan = EvalPlan::test_sets(&hseqs, hds.manifest(), Radii::default(), a.query_stride);
        Some((hseqs, hplan))
    } else {
        None
    };
    let recipe = a.recipe.label();
    // The paper recipe's runs in runs/, another recipe's in runs/<recipe>/.
    let runs = match &recipe {
        Some(r) => out.join("runs").join(r),
        None => out.join("runs"),
    };
    let mut held_reports: Vec<(String, Report, f64)> = Vec::new();
    let mut reports: Vec<(String, Report, f64)> = Vec::new();
    for (method, slug, model) in experiment.variants(&full, &label) {
        let t = Instant::now();
        let Some(model) = model else {
            let statics = static_scans(&seqs, a.seed)?;
            let sc = scancontext_report(&method, &plan, &statics, &ScanContextConfig::default())?;
            let (r1, r5, r10, _) = all_row(&sc);
            crate::emit(format_args!(
                "{method}: evaluated in {:.0} s; All: R@1 {r1:.1}, R@5 {r5:.1}, R@10 {r10:.1}",
                t.elapsed().as_secs_f64()
            ))?;
            if let Some((hseqs, hplan)) = &held {
                let t = Instant::now();
                let statics = static_scans(hseqs, a.seed)?;
                let hsc =
                    scancontext_report(&method, hplan, &statics, &ScanContextConfig::default())?;
                held_reports.push((method.clone(), hsc, t.elapsed().as_secs_f64()));
            }
            reports.push((method, sc, t.elapsed().as_secs_f64()));
            continue;
        };
        let dir = runs.join(&slug);
        let cfg = a.recipe.train_config(a.steps_per_epoch, a.seed);
        let resume = checkpoint::read_meta(&dir, "latest").is_ok();
        let (mut trainer, mut log) = open_run(&dir, resume, || Ok(model), cfg, &seqs, &train)?;
        let data = FitData {
            sequences: &seqs,
            train_only_scenarios: &train_only,
            validation: &ds.manifest().validation,
            validate: false,
            query_stride: a.query_stride,
        };
        let mut bars = Bars::new(&method);
        let before = trainer.steps();
        trainer.fit(a.epochs, &dir, &data, &mut log, &mut bars)?;
        let report = trainer.evaluate_plan(&plan, &method, &mut bars)?;
        let (r1, r5, r10, _) = all_row(&report);
        crate::emit(format_args!(
            "{method}: {} steps ({} in this run), trained and evaluated in {:.0} s; All: R@1 {r1:.1}, R@5 {r5:.1}, R@10 {r10:.1}",
            trainer.steps(),
            trainer.steps() - before,
            t.elapsed().as_secs_f64()
        ))?;
        if let Some(h) = &held {
            let model = Describer::from_checkpoint(&dir, "latest")?;
            held_reports.push(held_out(&model, h, &method, a.seed, &mut bars)?);
        }
        reports.push((method.clone(), report, t.elapsed().as_secs_f64()));
        if slug == "autoplace" {
            let model = Describer::from_checkpoint(&dir, "latest")?;
            let worlds = RerankWorlds {
                seqs: &seqs,
                manifest: ds.manifest(),
                plan: &plan,
                held: held.as_ref(),
            };
            if let Some((row, held_row)) =
                rcs_reranked_rows(&model, &method, &worlds, a.seed, a.query_stride, &mut bars)?
            {
                reports.push(row);
                held_reports.extend(held_row);
            }
        }
    }
    if let Some(model) = shipped_model {
        shipped(
            a,
            model,
            &seqs,
            &plan,
            held.as_ref(),
            &mut reports,
            &mut held_reports,
        )?;
    }
    let secs = started.elapsed().as_secs_f64();
    let report_dir = experiment.report_dir(&out, recipe.as_deref());
    write_outputs(experiment, a, &report_dir, &reports, secs)?;
    if held.is_some() {
        write_outputs(
            experiment,
            a,
            &report_dir.join("held-out"),
            &held_reports,
            secs,
        )?;
    }
    Ok(())
}

/// The re-ranking weights AutoPlace*'s row tries on the validation split.
const RCS_ALPHAS: [f64; 6] = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5];

/// A table's row: the method, its report, the seconds it took.
type Row = (String, Report, f64);

/// What the re-ranked AutoPlace* rows are scored on.
struct RerankWorlds<'a> {
    seqs: &'a [tdfa::data::Sequence],
    manifest: &'a tdfa::data::Manifest,
    plan: &'a EvalPlan,
    held: Option<&'a (Vec<tdfa::data::Sequence>, EvalPlan)>,
}

/// AutoPlace*'s rows with its RCS-histogram re-ranking: `alpha` picked
/// among [`RCS_ALPHAS`] by All Recall@1 on the validation split (the
/// smallest of a tie), then the test sets (and the held-out world) scored
/// with it. `None`, with a message, when the dataset has no validation
/// split: the test queries never pick it.
fn rcs_reranked_rows(
    model: &Describer,
    method: &str,
    w: &RerankWorlds<'_>,
    seed: u64,
    query_stride: usize,
    bars: &mut Bars,
) -> Result<Option<(Row, Option<Row>)>> {
    use tdfa::eval::rcs_reranked_report;
    use tdfa::peers::rcs::RcsRerankConfig;
    let t = Instant::now();
    let Some(validation) =
        EvalPlan::validation_sets(w.seqs, w.manifest, Radii::default(), query_stride)
    else {
        crate::emit(format_args!(
            "{method} + RCS re-ranking: the dataset has no validation split to pick alpha on: skipped"
        ))?;
        return Ok(None);
    };
    let dim = model.net().config().descriptor_dim();
    let (fronts, d) = model.describe_plan(w.seqs, &validation, seed, DescribePath::Exact, bars)?;
    let mut best = (f64::NEG_INFINITY, 0.0);
    for alpha in RCS_ALPHAS {
        let cfg = RcsRerankConfig {
            alpha,
            ..Default::default()
        };
        let r1 = all_row(&rcs_reranked_report(
            method,
            &validation,
            &d,
            dim,
            &fronts,
            &cfg,
        )?)
        .0;
        if r1 > best.0 {
            best = (r1, alpha);
        }
    }
    let cfg = RcsRerankConfig {
        alpha: best.1,
        ..Default::default()
    };
    let name = format!("{method} + RCS re-ranking (alpha {})", best.1);
    let score =
        |seqs: &[tdfa::data::Sequence], plan: &EvalPlan, bars: &mut Bars| -> Result<Report> {
            let (fronts, d) = model.describe_plan(seqs, plan, seed, DescribePath::Exact, bars)?;
            Ok(rcs_reranked_report(&name, plan, &d, dim, &fronts, &cfg)?)
        };
    let report = score(w.seqs, w.plan, bars)?;
    let (r1, r5, r10, _) = all_row(&report);
    crate::emit(format_args!(
        "{name}: alpha picked on the validation split (All R@1 {:.1} there) in {:.0} s; All: R@1 {r1:.1}, R@5 {r5:.1}, R@10 {r10:.1}",
        best.0,
        t.elapsed().as_secs_f64()
    ))?;
    let held = match w.held {
        Some((hseqs, hplan)) => {
            let t = Instant::now();
            let report = score(hseqs, hplan, bars)?;
            crate::emit(format_args!(
                "{name} on the held-out world: All R@1 {:.1}",
                all_row(&report).0
            ))?;
            Some((name.clone(), report, t.elapsed().as_secs_f64()))
        }
        None => None,
    };
    Ok(Some(((name, report, t.elapsed().as_secs_f64()), held)))
}

/// `model` scored on the held-out world `(sequences, plan)` as `method`,
/// its All Recall@1 printed: the report's row and seconds.
fn held_out(
    model: &Describer,
    (seqs, plan): &(Vec<tdfa::data::Sequence>, EvalPlan),
    method: &str,
    seed: u64,
    bars: &mut Bars,
) -> Result<(String, Report, f64)> {
    let t = Instant::now();
    let report = model.evaluate(seqs, plan, method, seed, DescribePath::Exact, bars)?;
    let (r1, _, _, _) = all_row(&report);
    crate::emit(format_args!(
        "{method} on the held-out world: All R@1 {r1:.1}"
    ))?;
    Ok((method.to_string(), report, t.elapsed().as_secs_f64()))
}

/// The shipped model of `a.shipped`, loaded when the experiment starts (a
/// checkpoint replaced while it runs does not enter its table), with its
/// step; `None` and a message when the folder holds no `best` checkpoint.
fn load_shipped(a: &DemoArgs) -> Result<Option<(Describer, usize)>> {
    // Absent, it is skipped; there but unreadable (corrupt, or written by
    // a newer build), it is an error, not a silent gap in the table.
    if !a.shipped.join("best.json").is_file() {
        crate::emit(format_args!(
            "shipped model: no `best` checkpoint in {} (run from the repository root, or give --shipped DIR): skipped",
            a.shipped.display()
        ))?;
        return Ok(None);
    }
    let meta = checkpoint::read_meta(&a.shipped, "best")
        .with_context(|| format!("reading the shipped model of {}", a.shipped.display()))?;
    let model = Describer::from_checkpoint(&a.shipped, "best")
        .with_context(|| format!("loading the shipped model of {}", a.shipped.display()))?;
    Ok(Some((model, meta.step)))
}

/// The shipped model (from [`load_shipped`]) scored by the demo's plan
/// (and the held-out world's), its rows first.
fn shipped(
    a: &DemoArgs,
    (model, step): (Describer, usize),
    seqs: &[tdfa::data::Sequence],
    plan: &EvalPlan,
    held: Option<&(Vec<tdfa::data::Sequence>, EvalPlan)>,
    reports: &mut Vec<(String, Report, f64)>,
    held_reports: &mut Vec<(String, Report, f64)>,
) -> Result<()> {
    let t = Instant::now();
    let method = format!("TDFANet shipped (step {step})");
    let mut bars = Bars::new(&method);
    let report = model.evaluate(seqs, plan, &method, a.seed, DescribePath::Exact, &mut bars)?;
    let (r1, r5, r10, _) = all_row(&report);
    crate::emit(format_args!(
        "{method}: {} evaluated in {:.0} s; All: R@1 {r1:.1}, R@5 {r5:.1}, R@10 {r10:.1}",
        a.shipped.display(),
        t.elapsed().as_secs_f64()
    ))?;
    if let Some(h) = held {
        held_reports.insert(0, held_out(&model, h, &method, a.seed, &mut bars)?);
    }
    reports.insert(0, (method, report, t.elapsed().as_secs_f64()));
    Ok(())
}

/// The table, `report.md`, `reports/*.json` and `summary.json`.
fn write_outputs(
    experiment: Experiment,
    a: &DemoArgs,
    out: &Path,
    reports: &[(String, Report, f64)],
    secs: f64,
) -> Result<()> {
    let mut table = String::new();
    let names: Vec<&str> = reports
        .first()
        .map(|(_, r, _)| {
            r.sets
                .iter()
                .map(|s| s.name.as_str())
                .filter(|n| *n != "All")
                .collect()
        })
        .unwrap_or_default();
    let _ = writeln!(
        table,
        "| method | All R@1 | All R@5 | All R@10 | {} |",
        names
            .iter()
            .map(|n| format!("{n} R@1"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(table, "|---|---|---|---|{}", "---|".repeat(names.len()));
    let mut summary = Vec::new();
    for (method, report, _) in reports {
        let (r1, r5, r10, queries) = all_row(report);
        let per_set: Vec<String> = report
            .sets
            .iter()
            .filter(|s| s.name != "All")
            .map(|s| format!("{:.1}", s.evaluation.recall.first().copied().unwrap_or(0.0)))
            .collect();
        let _ = writeln!(
            table,
            "| {method} | {r1:.1} | {r5:.1} | {r10:.1} | {} |",
            per_set.join(" | ")
        );
        summary.push(serde_json::json!({
            "method": method,
            "recall": {"1": r1, "5": r5, "10": r10},
            "queries": queries,
        }));
    }
    crate::emit(format_args!("\n{table}"))?;
    let mut md = format!(
        "# tdfa {}\n\nWorld `{}`, model `{}`, recipe `{}`, {} epochs of {} steps, seed {}, every {} query; {:.0} s in all.\n\n{table}\n",
        format!("{experiment:?}").to_lowercase(),
        a.world,
        a.model,
        a.recipe
            .label()
            .as_deref()
            .unwrap_or("paper (lazy quadruplet, random negatives)"),
        a.epochs,
        a.steps_per_epoch,
        a.seed,
        a.query_stride.max(1),
        secs
    );
    let dir = out.join("reports");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    for (method, report, method_secs) in reports {
        let _ = write!(md, "\n{}\n({method_secs:.0} s)\n", report.to_markdown());
        let slug = method
            .split(|c: char| !c.is_ascii_alphanumeric())
            .filter(|w| !w.is_empty())
            .collect::<Vec<_>>()
            .join("-")
            .to_ascii_lowercase();
        let path = dir.join(format!("{slug}.json"));
        tdfa::data::fsutil::write_atomic(&path, report.to_json().as_bytes())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let report_path = out.join("report.md");
    tdfa::data::fsutil::write_atomic(&report_path, md.as_bytes())
        .with_context(|| format!("writing {}", report_path.display()))?;
    let summary_path = out.join("summary.json");
    let text = serde_json::to_string_pretty(&summary)?;
    tdfa::data::fsutil::write_atomic(&summary_path, text.as_bytes())
        .with_context(|| format!("writing {}", summary_path.display()))?;
    crate::emit(format_args!(
        "report: {} (summary.json beside it); {secs:.0} s in all",
        report_path.display()
    ))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn autoplace_s_rerank_weight_is_the_validation_split_s_best() {
        // The tiny world with its revisit as the validation split, and a
        // two-step AutoPlace* run on its first traversal.
        let sim = SimConfig::preset("tiny").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        tdfa::write_simulated_dataset(&sim, &data).unwrap();
        let ds = Dataset::open(&data).unwrap();
        let mut manifest = ds.manifest().clone();
        manifest.validation = vec!["1-2".into()];
        let (_, seqs) = load(&data).unwrap();
        let model_cfg = tdfa::ModelConfig::tiny().with_peer(tdfa::peers::PeerConfig::AutoPlace(
            tdfa::peers::AutoPlaceConfig {
                x_range_m: [0.0, 64.0],
                y_range_m: [-32.0, 32.0],
                ..tdfa::peers::AutoPlaceConfig::tiny()
            },
        ));
        let train_cfg = tdfa::TrainConfig {
            steps_per_epoch: 2,
            ..Default::default()
        };
        let run = dir.path().join("run");
        let mut trainer = tdfa::Trainer::new(model_cfg, train_cfg, &seqs, &[0]).unwrap();
        trainer.step().unwrap();
        trainer
            .save(&run, "latest", std::collections::BTreeMap::new())
            .unwrap();
        let model = Describer::from_checkpoint(&run, "latest").unwrap();
        let plan = EvalPlan::test_sets(&seqs, &manifest, Radii::default(), 8);
        let worlds = RerankWorlds {
            seqs: &seqs,
            manifest: &manifest,
            plan: &plan,
            held: None,
        };
        let mut bars = Bars::new("test");
        let ((name, report, _), held) =
            rcs_reranked_rows(&model, "AutoPlace*", &worlds, 0, 8, &mut bars)
                .unwrap()
                .unwrap();
        assert!(held.is_none());
        let alpha: f64 = name
            .strip_prefix("AutoPlace* + RCS re-ranking (alpha ")
            .and_then(|r| r.strip_suffix(')'))
            .unwrap()
            .parse()
            .unwrap();
        // Each weight scored on the validation split by hand: the row's is
        // the first of the best.
        let validation = EvalPlan::validation_sets(&seqs, &manifest, Radii::default(), 8).unwrap();
        let (fronts, d) = model
            .describe_plan(&seqs, &validation, 0, DescribePath::Exact, &mut bars)
            .unwrap();
        let r1: Vec<f64> = RCS_ALPHAS
            .iter()
            .map(|&alpha| {
                let cfg = tdfa::peers::rcs::RcsRerankConfig {
                    alpha,
                    ..Default::default()
                };
                all_row(
                    &tdfa::eval::rcs_reranked_report("v", &validation, &d, 256, &fronts, &cfg)
                        .unwrap(),
                )
                .0
            })
            .collect();
        let best = r1.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let first = RCS_ALPHAS[r1.iter().position(|&r| r == best).unwrap()];
        assert_eq!(alpha, first, "{r1:?}");
        assert_eq!(report.title, name);
        // Without a validation split there is no row.
        let mut none = manifest.clone();
        none.validation.clear();
        let worlds = RerankWorlds {
            manifest: &none,
            ..worlds
        };
        assert!(
            rcs_reranked_rows(&model, "AutoPlace*", &worlds, 0, 8, &mut bars)
                .unwrap()
                .is_none()
        );
    }
}
