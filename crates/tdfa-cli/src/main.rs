//! The `tdfa` command.
//!
//! ```text
//! tdfa simulate --preset demo --out DIR     # write a simulated dataset
//! tdfa render --dataset DIR --sequence 1-1 --out view.png [--scan K]
//! ```

mod demo;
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
    /// Simulate a dataset of 4D radar traversals (tiny, demo or paper).
    Simulate {
        /// The preset: tiny, demo or paper.
        #[arg(long, default_value = "demo")]
        preset: String,
        /// The dataset folder to write.
        #[arg(long)]
        out: PathBuf,
        /// Override the preset's seed.
        #[arg(long)]
        seed: Option<u64>,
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
    },
    /// Train TDFANet on a dataset's training sequences, validating after
    /// each epoch; checkpoints `latest` and `best` and `train.jsonl` go to
    /// the output folder.
    ///
    /// Example: tdfa train --dataset target/demo --config configs/tiny.toml --out target/run --epochs 2
    Train {
        /// The dataset folder.
        #[arg(long)]
        dataset: PathBuf,
        /// A model config file, or a preset name (tiny, paper).
        #[arg(long, default_value = "tiny")]
        config: String,
        /// The run folder.
        #[arg(long)]
        out: PathBuf,
        /// Epochs to complete.
        #[arg(long, default_value_t = 1)]
        epochs: usize,
        /// Steps (tuples) per epoch.
        #[arg(long, default_value_t = 200)]
        steps_per_epoch: usize,
        /// Seed of initialisation, sampling, dropout and RANSAC.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Continue the run in `--out` from its `latest` checkpoint.
        #[arg(long)]
        resume: bool,
        /// Skip the validation after each epoch.
        #[arg(long)]
        no_validate: bool,
        /// Validate on every n-th query.
        #[arg(long, default_value_t = 5)]
        query_stride: usize,
    },
    /// The whole job on the built-in world: simulate it (or reuse it from
    /// `--out`), train the model and its plain variant (all components
    /// off) for a fixed number of steps (or continue their checkpoints),
    /// score both and ScanContext on the same queries, print the table and
    /// write report.md and summary.json.
    ///
    /// Example: tdfa demo --out target/demo-run
    Demo {
        /// The output folder (dataset/, runs/, reports/, report.md,
        /// summary.json).
        #[arg(long, default_value = "target/demo-run")]
        out: PathBuf,
        /// The simulated world: tiny, demo or paper.
        #[arg(long, default_value = "demo")]
        world: String,
        /// The model: a config file or a preset name (tiny, paper).
        #[arg(long, default_value = "tiny")]
        model: String,
        /// Epochs of training (the learning rate decays per epoch).
        #[arg(long, default_value_t = 3)]
        epochs: usize,
        /// Steps (tuples) per epoch.
        #[arg(long, default_value_t = 40)]
        steps_per_epoch: usize,
        /// Seed of the world (added to the preset's), the initialisation
        /// and the sampling.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Evaluate every n-th query of each set (the databases whole).
        #[arg(long, default_value_t = 4)]
        query_stride: usize,
    },
    /// Evaluate a checkpoint by the protocol: Recall@1/5/10 per query
    /// sequence and "All".
    ///
    /// Example: tdfa eval --dataset target/demo --run target/run --json
    Eval {
        /// The dataset folder.
        #[arg(long)]
        dataset: PathBuf,
        /// The run folder with the checkpoint.
        #[arg(long)]
        run: PathBuf,
        /// The checkpoint: best or latest.
        #[arg(long, default_value = "best")]
        checkpoint: String,
        /// One JSON object a line instead of a markdown table.
        #[arg(long)]
        json: bool,
    },
}

/// Runs the command; an error is printed as one line (its causes joined
/// by ": ") with a non-zero exit code.
fn main() -> std::process::ExitCode {
    match run(Cli::parse().command) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Train {
            dataset,
            config,
            out,
            epochs,
            steps_per_epoch,
            seed,
            resume,
            no_validate,
            query_stride,
        } => train::train(train::TrainArgs {
            dataset,
            config,
            out,
            epochs,
            steps_per_epoch,
            seed,
            resume,
            validate: !no_validate,
            query_stride,
        }),
        Command::Eval {
            dataset,
            run,
            checkpoint,
            json,
        } => train::eval(&dataset, &run, &checkpoint, json),
        Command::Demo {
            out,
            world,
            model,
            epochs,
            steps_per_epoch,
            seed,
            query_stride,
        } => demo::demo(&demo::DemoArgs {
            out,
            world,
            model,
            epochs,
            steps_per_epoch,
            seed,
            query_stride,
        }),
        Command::Simulate { preset, out, seed } => {
            let Some(mut cfg) = SimConfig::preset(&preset) else {
                bail!("unknown preset `{preset}` (tiny, demo, paper)");
            };
            if let Some(seed) = seed {
                cfg.seed = seed;
            }
            let started = Instant::now();
            let ds = tdfa::write_simulated_dataset(&cfg, &out)
                .with_context(|| format!("writing {}", out.display()))?;
            let m = ds.manifest();
            let scans: usize = m.sequences.iter().map(|s| s.scans).sum();
            println!(
                "wrote {}: preset {preset}, {} sequences, {scans} scans in {:.1} s",
                out.display(),
                m.sequences.len(),
                started.elapsed().as_secs_f64()
            );
            for s in &m.sequences {
                println!("  {}: {} scans", s.name, s.scans);
            }
            Ok(())
        }
        Command::Render {
            dataset,
            sequence,
            scan,
            out,
            size,
        } => {
            let ds = tdfa::data::Dataset::open(&dataset)?;
            let seq = ds.read_sequence(&sequence)?;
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
            println!(
                "wrote {}: sequence {sequence}, scan {k} of {} ({} points)",
                out.display(),
                seq.scans.len(),
                seq.scans[k].len()
            );
            Ok(())
        }
    }
}
