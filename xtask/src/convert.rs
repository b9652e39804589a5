//! `cargo xtask convert`: public formats to a tdfa dataset. The parsing
//! lives in `tdfa_data::formats`; this drives it and writes the dataset.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use tdfa_data::{Dataset, MANIFEST_VERSION, Manifest, SensorInfo, SequenceInfo};

/// Arguments of `convert`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// The input format. Supported so far: vod (View-of-Delft
    /// `radar/training`-style folder: velodyne/, calib/, pose/).
    #[arg(long)]
    from: String,
    /// The input folder or file.
    #[arg(long)]
    input: PathBuf,
    /// The dataset folder to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// The sequence name (`scenario-traversal`).
    #[arg(long, default_value = "1-1")]
    sequence: String,
    /// The frame rate used where the input has no scan times.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Print what was found; write nothing.
    #[arg(long)]
    dry_run: bool,
}

fn scenario_traversal(name: &str) -> (u32, u32) {
    let mut it = name.split('-').map(|p| p.parse::<u32>().unwrap_or(1));
    (it.next().unwrap_or(1), it.next().unwrap_or(1))
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let (scenario, traversal) = scenario_traversal(&args.sequence);
    let info = SequenceInfo {
        name: args.sequence.clone(),
        scenario,
        traversal,
        scans: 0,
        ego_velocity: false,
        labels: false,
    };
    let (seq, sensor) = match args.from.as_str() {
        "vod" => (
            tdfa_data::formats::vod::read_sequence(&args.input, info, args.rate_hz)
                .with_context(|| format!("reading {}", args.input.display()))?,
            SensorInfo {
                name: "ZF FRGen21 (View-of-Delft)".into(),
                azimuth_fov_deg: 100.0,
                elevation_fov_deg: 20.0,
                max_range_m: 64.0,
            },
        ),
        other => bail!("`--from {other}` is not supported yet (supported: vod)"),
    };
    let points: Vec<usize> = seq.scans.iter().map(|s| s.len()).collect();
    let (t0, t1) = (
        seq.scans.first().map_or(0.0, |s| s.timestamp_secs()),
        seq.scans.last().map_or(0.0, |s| s.timestamp_secs()),
    );
    println!(
        "{}: {} scans, {}-{} points a scan, {} points in all, time {t0:.2}-{t1:.2} s",
        args.input.display(),
        seq.scans.len(),
        points.iter().min().unwrap_or(&0),
        points.iter().max().unwrap_or(&0),
        points.iter().sum::<usize>()
    );
    if args.dry_run {
        return Ok(());
    }
    let Some(out) = &args.out else {
        bail!("--out is required unless --dry-run");
    };
    let manifest = Manifest {
        format_version: MANIFEST_VERSION,
        name: format!("{} from {}", args.from, args.input.display()),
        frame_rate_hz: args.rate_hz,
        train: vec![],
        train_only_scenarios: vec![],
        sensor,
        sequences: vec![],
    };
    let ds = Dataset::write(out, manifest, &[seq])
        .with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({} sequence)",
        ds.root().display(),
        ds.manifest().sequences.len()
    );
    Ok(())
}
