//! `tdfa ego-velocity`: the radar's ego-velocity per scan (RANSAC and the
//! least-squares refit of tdfa-radar), from radar files or a dataset.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use tdfa::data::formats::{aimotive, vod};
use tdfa::radar::{
    AngleNoise, EgoVelocity, EgoVelocityConfig, EgoVelocityEstimator, Error as RadarError,
    Observability, RadarScan, StartReason, TrackConfig, TrackEvent, TrackedVelocity, scan_rng,
    smooth_ego_velocities,
};

/// What `tdfa ego-velocity` takes.
#[derive(clap::Args)]
pub(crate) struct EgoArgs {
    /// Radar files of `--format`.
    pub(crate) files: Vec<PathBuf>,
    /// The files' format: vod (View-of-Delft `.bin`) or aimotive
    /// (a radar frame's JSON; its elevations are ignored where the
    /// sequence's calibration gives the radar no elevation field of view).
    #[arg(long, default_value = "vod")]
    pub(crate) format: String,
    /// A dataset folder instead of files.
    #[arg(long)]
    pub(crate) dataset: Option<PathBuf>,
    /// With --dataset: only this sequence.
    #[arg(long)]
    pub(crate) sequence: Option<String>,
    /// One JSON object a line: file, timestamp, vx, vy, vz, points,
    /// inliers, status, angle_noise_compensated.
    #[arg(long)]
    pub(crate) json: bool,
    /// Seed of RANSAC (per scan).
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// The radar's azimuth and elevation noise in degrees, `AZ,EL`: the
    /// refit then corrects for it (`EgoVelocityConfig::angle_noise`, the
    /// same for every point). Give the sensor's own figures: a wrong
    /// noise makes the estimate worse (docs/ARCHITECTURE.md, tdfa-radar).
    #[arg(long, value_name = "AZ,EL")]
    pub(crate) angle_noise_deg: Option<String>,
    /// With --angle-noise-deg: the Doppler noise (m/s) the refit's weights
    /// assume besides the angle part.
    #[arg(long, default_value_t = 0.05)]
    pub(crate) doppler_noise: f64,
    /// With --dataset: also smooth each sequence's estimates over time
    /// (tdfa-radar's Kalman filter and RTS smoother; `TrackConfig`'s
    /// defaults but for --accel-std); the lines gain the smoothed velocity
    /// and what the filter did with the scan, and each sequence's counts
    /// go to stderr.
    #[arg(long)]
    pub(crate) smooth: bool,
    /// With --smooth: the model's acceleration standard deviations in
    /// m/s^2 along the radar's forward, left and up axes, `FWD,LAT,UP`
    /// (`TrackConfig::accel_std_mps2`). Lower values smooth more and
    /// follow quick changes less.
    #[arg(long, value_name = "FWD,LAT,UP", default_value = "3,1,0.3")]
    pub(crate) accel_std: String,
}

/// `N` comma-separated numbers of a flag, e.g. `--accel-std 3,1,0.3`;
/// `shape` names them for the error (`FWD,LAT,UP in m/s^2`).
fn numbers<const N: usize>(flag: &str, shape: &str, text: &str) -> Result<[f64; N]> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != N {
        bail!("{flag} takes {shape}, got `{text}`");
    }
    let mut out = [0.0; N];
    for (o, v) in out.iter_mut().zip(parts) {
        *o = v
            .parse::<f64>()
            .with_context(|| format!("{flag}: `{v}` is not a number"))?;
    }
    Ok(out)
}

/// The sequence smoother's configuration from the flags.
fn track_config(a: &EgoArgs) -> Result<TrackConfig> {
    let cfg = TrackConfig {
        accel_std_mps2: numbers("--accel-std", "FWD,LAT,UP in m/s^2", &a.accel_std)?,
        ..Default::default()
    };
    cfg.validate()
        .context("--accel-std gives an invalid smoother configuration")?;
    Ok(cfg)
}

/// The estimator's configuration from the flags.
fn config(a: &EgoArgs) -> Result<EgoVelocityConfig> {
    let angle_noise = match &a.angle_noise_deg {
        None => None,
        Some(text) => {
            let [az, el] = numbers("--angle-noise-deg", "AZ,EL in degrees", text)?;
            Some(AngleNoise {
                azimuth_rad: az.to_radians(),
                elevation_rad: el.to_radians(),
                snr: None,
                doppler_mps: a.doppler_noise,
            })
        }
    };
    let cfg = EgoVelocityConfig {
        angle_noise,
        ..Default::default()
    };
    cfg.validate()
        .context("the flags give an invalid estimator configuration")?;
    Ok(cfg)
}

/// One scan's line.
struct Row {
    file: String,
    timestamp: f64,
    velocity: Option<[f64; 3]>,
    points: usize,
    inliers: usize,
    status: String,
    /// Whether the refit corrected for the angle noise.
    angle_noise_compensated: bool,
    /// With --smooth: the smoothed velocity.
    track: Option<TrackedVelocity>,
}

fn estimate(
    est: &EgoVelocityEstimator,
    file: String,
    scan: &RadarScan,
    seed: u64,
    k: usize,
) -> (Row, Option<EgoVelocity>) {
    let result = est.estimate(scan, &mut scan_rng(seed, k));
    let (velocity, inliers, status, compensated) = match &result {
        Ok(e) => {
            let status = match e.observability {
                Observability::Full => "ok",
                Observability::Planar { .. } => "planar",
            };
            (
                Some(e.velocity),
                e.inliers.len(),
                status.to_string(),
                e.angle_noise_compensated,
            )
        }
        Err(e) => {
            let status = match e {
                RadarError::TooFewPoints { .. } => "too_few_points",
                RadarError::NoConsensus { .. } => "no_consensus",
                RadarError::Degenerate { .. } => "degenerate",
                _ => "failed",
            };
            (None, 0, status.to_string(), false)
        }
    };
    let row = Row {
        file,
        timestamp: scan.timestamp_secs(),
        velocity,
        points: scan.len(),
        inliers,
        status,
        angle_noise_compensated: compensated,
        track: None,
    };
    (row, result.ok())
}

/// The name of what the filter did with a scan, for the output lines.
fn event_name(e: TrackEvent) -> &'static str {
    match e {
        TrackEvent::Started(StartReason::First) => "started",
        TrackEvent::Started(StartReason::Gap { .. }) => "restarted_after_gap",
        TrackEvent::Started(StartReason::Rejections { .. }) => "restarted_after_rejections",
        TrackEvent::Fused { .. } => "fused",
        TrackEvent::Rejected { .. } => "rejected",
        TrackEvent::Predicted => "predicted",
    }
}

fn read(format: &str, path: &Path) -> Result<RadarScan> {
    if path.is_dir() {
        if path.join("manifest.toml").is_file() {
            bail!(
                "{} is a dataset folder: pass it as --dataset {}",
                path.display(),
                path.display()
            );
        }
        bail!(
            "{} is a folder: give radar files (e.g. {}/*.bin) or a dataset as --dataset DIR",
            path.display(),
            path.display()
        );
    }
    Ok(match format {
        "vod" => vod::read_radar_bin(path, f64::NAN)?.scan,
        // Elevations are ignored for a radar whose calibration (found from
        // the frame's place in its sequence folder) gives it none.
        "aimotive" => {
            aimotive::read_radar_frame_with(path, f64::NAN, aimotive::elevation_for_frame(path)?)?
        }
        other => bail!("unknown format `{other}` (vod, aimotive)"),
    })
}

pub(crate) fn ego_velocity(a: &EgoArgs) -> Result<()> {
    let est = EgoVelocityEstimator::new(config(a)?)?;
    let track_config = track_config(a)?;
    let mut rows = Vec::new();
    match (&a.dataset, a.files.is_empty()) {
        (Some(_), false) => bail!("give radar files or --dataset, not both"),
        (None, true) => bail!("give radar files (with --format) or --dataset DIR"),
        (None, false) => {
            if a.smooth {
                bail!(
                    "--smooth needs timed sequences: give --dataset DIR (`cargo xtask convert` makes one from a recording)"
                );
            }
            for (k, path) in a.files.iter().enumerate() {
                let scan = read(&a.format, path)?;
                rows.push(estimate(&est, path.display().to_string(), &scan, a.seed, k).0);
            }
        }
        (Some(dir), true) => {
            let ds = crate::dataset::open(dir, "--dataset")?;
            let names: Vec<String> = match &a.sequence {
                Some(s) => vec![s.clone()],
                None => ds
                    .manifest()
                    .sequences
                    .iter()
                    .map(|s| s.name.clone())
                    .collect(),
            };
            for name in names {
                let seq = ds.read_sequence(&name)?;
                let first = rows.len();
                let mut estimates = Vec::with_capacity(seq.scans.len());
                for (k, scan) in seq.scans.iter().enumerate() {
                    let (row, e) = estimate(&est, format!("{name}/{k}"), scan, a.seed, k);
                    rows.push(row);
                    estimates.push((scan.timestamp_secs(), e));
                }
                if a.smooth {
                    let track = smooth_ego_velocities(
                        &track_config,
                        estimates.iter().map(|(t, e)| (*t, e.as_ref())),
                    )
                    .with_context(|| format!("smoothing sequence {name}"))?;
                    for (row, step) in rows[first..].iter_mut().zip(track.steps) {
                        row.track = step;
                    }
                    let c = track.counts;
                    eprintln!(
                        "{name}: smoothed {} scans: fused {}, tracks started {}, outside the gate {}, predicted without an estimate {}, untracked {}",
                        estimates.len(),
                        c.fused,
                        c.started,
                        c.rejected,
                        c.predicted,
                        c.untracked
                    );
                }
            }
        }
    }
    for r in &rows {
        let [vx, vy, vz] = r.velocity.map_or([None; 3], |v| v.map(Some));
        if a.json {
            let mut line = serde_json::json!({
                "file": r.file,
                "timestamp": r.timestamp.is_finite().then_some(r.timestamp),
                "vx": vx, "vy": vy, "vz": vz,
                "points": r.points,
                "inliers": r.inliers,
                "status": r.status,
                "angle_noise_compensated": r.angle_noise_compensated,
            });
            if a.smooth {
                line["smoothed"] = r.track.map_or(serde_json::Value::Null, |t| {
                    let [vx, vy, vz] = t.velocity;
                    let std = [0, 1, 2].map(|k| t.covariance[k][k].sqrt());
                    serde_json::json!({
                        "vx": vx, "vy": vy, "vz": vz,
                        "std": std,
                        "event": event_name(t.event),
                    })
                });
            }
            crate::emit(line)?;
        } else {
            let v = |c: Option<f64>| c.map_or("-".to_string(), |c| format!("{c:.3}"));
            let smoothed = match (a.smooth, r.track) {
                (false, _) => String::new(),
                (true, None) => "; smoothed: untracked".to_string(),
                (true, Some(t)) => format!(
                    "; smoothed [{:.3}, {:.3}, {:.3}] m/s, {}",
                    t.velocity[0],
                    t.velocity[1],
                    t.velocity[2],
                    event_name(t.event)
                ),
            };
            crate::emit(format_args!(
                "{}: v = [{}, {}, {}] m/s, {} of {} points inliers, {}{smoothed}",
                r.file,
                v(vx),
                v(vy),
                v(vz),
                r.inliers,
                r.points,
                r.status
            ))?;
        }
    }
    Ok(())
}
