//! The `tdfa` command.
//!
//! ```text
//! tdfa simulate --preset demo --out DIR     # write a simulated dataset
//! tdfa render --dataset DIR --sequence 1-1 --out view.png [--scan K]
//! ```

mod alloc;
mod bench;
mod closures;
mod dataset;
mod ego;
mod experiment;
mod inspect;
mod map;
mod progress;
mod render;
mod train;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use tdfa::sim::SimConfig;

// mimalloc keeps freed memory for reuse; glibc's malloc returns blocks of
// the size of BEV maps to the system and pays a page fault per 4 KiB the
// next time (docs/benchmarks.md, "Allocation").
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "tdfa",
    version,
    about = "Place recognition from sequential 4D radar scans (TDFANet)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a dataset of 4D radar traversals (tiny, demo, paper;
    /// train: a world of training-only towns to merge beside another;
    /// validation: towns whose revisits join the validation split).
    ///
    /// Example: tdfa simulate --preset train --towns 24 --out target/train-world
    Simulate {
        /// The preset: tiny, demo, paper, train or validation.
        #[arg(long, default_value = "demo")]
        preset: String,
        /// With `--preset train` or `validation`: how many towns
        /// (default 12 and 4).
        #[arg(long)]
        towns: Option<u32>,
        /// The dataset folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Override the preset's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override how far ahead a road user in the ego's lane is not
        /// seen (`traffic.ego_clearance_m`, m). 0 turns the rule off (its
        /// check is then false for every road user): the presets' worlds
        /// as simulated before it (d30f207).
        #[arg(long, value_name = "M")]
        ego_clearance_m: Option<f64>,
        /// Simulate the held-out world of `tdfa experiment --held-out`
        /// instead: the seed (the preset's or `--seed`) moved by
        /// 1 000 003, twice the appearance change and the traffic. With
        /// `--seed` the preset's plus S, the held-out world of
        /// `--seed S`.
        #[arg(long)]
        held_out: bool,
    },
    /// Render a top view of a sequence: its points as a map, the route, and
    /// one scan coloured by Doppler.
    Render {
        /// The dataset folder.
        #[arg(long)]
        dataset: PathBuf,
        /// The sequence, e.g. 1-1.
        #[arg(long)]
        sequence: String,
        /// The scan to colour (default: the middle one).
        #[arg(long)]
        scan: Option<usize>,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// Width and height of the picture in pixels.
        #[arg(long, default_value_t = 1200)]
        size: u32,
        /// Draw this traversal's loop closures instead of a scan: the JSON
        /// lines of `tdfa map query --verify --json --sequence S` (S the
        /// `--sequence` here), each query's best candidate as a line to
        /// its place, accepted and right, accepted and false (by the
        /// poses) and rejected in three colours, with a legend and a scale
        /// bar.
        #[arg(long, value_name = "FILE")]
        closures: Option<PathBuf>,
    },
    /// Train TDFANet on a dataset's training sequences, validating after
    /// each epoch; checkpoints `latest` and `best` and `train.jsonl` go to
    /// the output folder.
    ///
    /// Example: tdfa train --dataset target/demo --config configs/tiny.toml --out target/run --epochs 2
    Train(train::TrainArgs),
    /// The whole job on the built-in world: simulate it (or reuse it from
    /// `--out`), train the model and its plain variant (all components
    /// off) for a fixed number of steps (or continue their checkpoints),
    /// score both and ScanContext on the same queries, print the table and
    /// write report.md and summary.json.
    ///
    /// Example: tdfa demo --out target/demo-run
    Demo {
        #[command(flatten)]
        run: experiment::DemoArgs,
    },
    /// Reproduce one of the paper's tables on a simulated world: every
    /// variant trained with the same seed and budget (or continued from
    /// `--out`), scored per sequence and on "All" by the same queries;
    /// report.md and summary.json in `<out>/<name>/` (default out
    /// target/experiments: the two tables share its world and runs).
    /// `ablation` is Table II (plain, -DPR, -DPR-FA, -DPR-FA-TSP, the full
    /// model); `baselines` is Table I (ScanContext, the peers MinkLoc3D,
    /// AutoPlace* and SeqOT*, a single-scan model, the plain sequential
    /// variant, the full model).
    ///
    /// Example: tdfa experiment ablation --epochs 6 --steps-per-epoch 100
    Experiment {
        /// ablation or baselines.
        name: String,
        #[command(flatten)]
        run: experiment::DemoArgs,
    },
    /// The radar's ego-velocity per scan (RANSAC, least-squares refit),
    /// from radar files or every scan of a dataset; with --smooth, also
    /// smoothed over each dataset sequence.
    ///
    /// Example: tdfa ego-velocity --format vod --json radar/training/velodyne/00549.bin
    EgoVelocity(ego::EgoArgs),
    /// Describe every window of a dataset's sequences with a trained
    /// checkpoint: a safetensors file with `descriptors` [n, d], `scan`
    /// [n] and `position` [n, 3].
    ///
    /// Example: tdfa describe --dataset target/demo --run target/run --sequence 1-1 --out 1-1.safetensors
    Describe {
        #[command(flatten)]
        source: map::Source,
        /// The safetensors file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Build or query a map: a descriptor index of some sequences with the
    /// place of every entry.
    Map {
        #[command(subcommand)]
        command: MapCommand,
    },
    /// Time the model for `tiny` and `paper`, and Table I's peers at both
    /// sizes (`seqot-tiny`, ...): inference per window, streaming through
    /// the PlaceRecognizer, one training step (query, 1 positive, 2
    /// negatives, 1 other), each case in its own process with its peak
    /// resident memory and the model's parameters; a table, and JSON lines
    /// to `--out`.
    ///
    /// Example: tdfa bench --preset tiny --runs 5
    Bench(bench::BenchArgs),
    /// Evaluate a checkpoint by the protocol: Recall@1/5/10 per query
    /// sequence and "All".
    ///
    /// Example: tdfa eval --dataset target/demo --run target/run --json
    Eval(train::EvalArgs),
    /// Fit the learned whitening (beyond the paper) on the training
    /// frames' descriptors of a trained checkpoint and save the checkpoint
    /// with it under another name, weights-only (for inference, as
    /// `tdfa export` writes); eval, describe and map then apply it.
    ///
    /// Example: tdfa whiten --dataset target/demo --run target/run --checkpoint best
    Whiten(train::WhitenArgs),
    /// Write a checkpoint again for inference: its weights and whitening,
    /// without the optimiser's moments and the mining cache (a run's
    /// `best` is saved so already; `latest` keeps them for `--resume`).
    ///
    /// Example: tdfa export --run models/tiny-towns --checkpoint best
    Export(train::ExportArgs),
    /// Where a trained checkpoint's deformable attention samples against
    /// its initialisation: per DFA layer the offsets' bias's move from the
    /// fresh ring (median, max, the mean shift common to the points) and
    /// how far the points move with the query, in cells of each level;
    /// with the run's train.jsonl, the learning rates summed (an Adam step
    /// moves a variable by about its rate at most).
    ///
    /// Example: tdfa inspect --run models/tiny-towns --checkpoint latest
    Inspect(inspect::InspectArgs),
    /// Check a dataset before training, or merge datasets converted apart.
    ///
    /// Example: tdfa dataset check target/demo
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Read a dataset whole and check it against the format and the
    /// protocol; print per sequence its role, scans, time span, path
    /// length, windows and the queries with a database scan within 5 m.
    /// Exit 1 on any problem.
    ///
    /// Example: tdfa dataset check target/demo
    Check(dataset::CheckArgs),
    /// Merge datasets converted separately into a new one (files copied,
    /// roles kept, the manifest last).
    ///
    /// Example: tdfa dataset merge merged/ place1/ place2/ --renumber-scenarios
    Merge(dataset::MergeArgs),
    /// How well the model's trajectory-guided alignment lines each
    /// window's oldest frame up with its newest, against the dataset's
    /// poses: the median and 95th percentile of the newest frame's static
    /// points' misplacement, unaligned, aligned (from the estimated
    /// ego-velocities) and by the true translation alone, over all windows
    /// and over the turning ones (docs/ARCHITECTURE.md, tdfa::alignment).
    ///
    /// Example: tdfa dataset alignment target/demo --sequence 1-1
    Alignment(dataset::AlignmentArgs),
}

#[derive(Subcommand)]
enum MapCommand {
    /// Describe sequences into a map folder (index.tdfaidx, map.json).
    ///
    /// Example: tdfa map build --dataset target/demo --run target/run --sequence 1-1 --out target/map-1
    Build {
        #[command(flatten)]
        source: map::Source,
        /// Keep each place's window points and calibrate a threshold, so
        /// that `map query --verify` can verify against them.
        #[command(flatten)]
        verify: closures::VerifyArgs,
        /// The map folder to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Look up every window of sequences in a map: the nearest places, with
    /// descriptor distances (the model is the one the map was built with).
    ///
    /// Example: tdfa map query --map target/map-1 --dataset target/demo --sequence 1-2 --json
    Query {
        /// The map folder.
        #[arg(long)]
        map: PathBuf,
        /// The dataset folder of the query sequences.
        #[arg(long)]
        dataset: PathBuf,
        /// A query sequence (repeat it; default: every sequence).
        #[arg(long = "sequence")]
        sequences: Vec<String>,
        #[command(flatten)]
        options: map::QueryOptions,
    },
}

/// Runs the command; an error is printed as one line (its causes joined
/// by ": ") with a non-zero exit code.
fn main() -> std::process::ExitCode {
    alloc::tune();
    match run(Cli::parse().command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // `tdfa ... --json | head`: the reader has what it wanted.
        Err(e) if is_broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Writes one line to stdout, an error (not a panic) when stdout is gone.
pub(crate) fn emit(line: impl std::fmt::Display) -> Result<()> {
    emit_text(format_args!("{line}\n"))
}

/// Writes `text` to stdout as it is, an error (not `print!`'s panic) when
/// stdout is gone: `tdfa simulate ... | head` exits quietly.
pub(crate) fn emit_text(text: impl std::fmt::Display) -> Result<()> {
    use std::io::Write as _;
    write!(std::io::stdout().lock(), "{text}")?;
    Ok(())
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Train(a) => train::train(a),
        Command::Eval(a) => train::eval(&a),
        Command::Whiten(a) => train::whiten(&a),
        Command::Export(a) => train::export(&a),
        Command::Inspect(a) => inspect::inspect(&a),
        Command::EgoVelocity(a) => ego::ego_velocity(&a),
        Command::Describe { source, out } => map::describe(&source, &out),
        Command::Map { command } => match command {
            MapCommand::Build {
                source,
                verify,
                out,
            } => map::build(&source, &verify, &out),
            MapCommand::Query {
                map,
                dataset,
                sequences,
                options,
            } => map::query(&map, &dataset, &sequences, &options),
        },
        Command::Bench(a) => bench::bench(&a),
        Command::Dataset { command } => match command {
            DatasetCommand::Check(a) => dataset::check_cmd(&a),
            DatasetCommand::Merge(a) => dataset::merge_cmd(&a),
            DatasetCommand::Alignment(a) => dataset::alignment_cmd(&a),
        },
        Command::Demo { run } => experiment::run(experiment::Experiment::Demo, &run),
        Command::Experiment { name, run } => {
            let which = experiment::Experiment::named(&name)?;
            experiment::run(which, &run)
        }
        Command::Simulate {
            preset,
            towns,
            out,
            seed,
            ego_clearance_m,
            held_out,
        } => {
            let Some(mut cfg) = SimConfig::preset(&preset) else {
                bail!("unknown preset `{preset}` (tiny, demo, paper, train, validation)");
            };
            match (towns, preset.as_str()) {
                (None, _) => {}
                (Some(0), _) => bail!("--towns must be at least 1"),
                (Some(n), "train") => cfg = SimConfig::train_world(n),
                (Some(n), "validation") => cfg = SimConfig::validation_world(n),
                (Some(_), _) => {
                    bail!(
                        "--towns is for --preset train or validation (`{preset}` has its own towns)"
                    )
                }
            }
            if let Some(seed) = seed {
                cfg.seed = seed;
            }
            if let Some(m) = ego_clearance_m {
                cfg.traffic.ego_clearance_m = m;
            }
            if held_out {
                cfg = experiment::held_out_world(cfg);
            }
            let started = Instant::now();
            let ds = tdfa::write_simulated_dataset(&cfg, &out)
                .with_context(|| format!("writing {}", out.display()))?;
            let m = ds.manifest();
            let scans: usize = m.sequences.iter().map(|s| s.scans).sum();
            crate::emit(format_args!(
                "wrote {}: preset {preset}, {} sequences, {scans} scans in {:.1} s",
                out.display(),
                m.sequences.len(),
                started.elapsed().as_secs_f64()
            ))?;
            for s in &m.sequences {
                crate::emit(format_args!("  {}: {} scans", s.name, s.scans))?;
            }
            Ok(())
        }
        Command::Render {
            dataset,
            sequence,
            scan,
            out,
            size,
            closures,
        } => {
            let ds = dataset::open(&dataset, "--dataset")?;
            let seq = ds.read_sequence(&sequence)?;
            if let Some(file) = closures {
                let queries = render::read_closures(&file)?;
                let c = render::closures_view(&seq, &queries, &out, size.clamp(300, 8000))?;
                crate::emit(format_args!(
                    "wrote {}: {} queries of {sequence}, {} closures accepted and right, {} accepted and false, {} rejected",
                    out.display(),
                    queries.len(),
                    c.right,
                    c.wrong,
                    c.rejected
                ))?;
                return Ok(());
            }
            let k = scan.unwrap_or(seq.scans.len() / 2);
            if k >= seq.scans.len() {
                bail!(
                    "sequence {sequence} has {} scans, no scan {k}",
                    seq.scans.len()
                );
            }
            let size = size.clamp(200, 8000);
            let img = render::top_view(&seq, k, size);
            render::write_png(&out, &img, size)?;
            crate::emit(format_args!(
                "wrote {}: sequence {sequence}, scan {k} of {} ({} points)",
                out.display(),
                seq.scans.len(),
                seq.scans[k].len()
            ))?;
            Ok(())
        }
    }
}
