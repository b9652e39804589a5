//! `cargo xtask convert`: public formats to a tdfa dataset. The parsing
//! lives in `tdfa_data::formats`; this drives it, attaches poses, prints
//! what it found and writes the dataset.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use tdfa_data::formats::ros::{RadarScans, RadarTopic, base_type};
use tdfa_data::formats::{FieldMap, aimotive, mcap, pcd, poses, rosbag, vod};
use tdfa_data::{Dataset, MANIFEST_VERSION, Manifest, Pose, SensorInfo, Sequence, SequenceInfo};
use tdfa_radar::RadarScan;

/// The input formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum From {
    /// View-of-Delft `radar/training`-style folder (velodyne/, calib/, pose/).
    Vod,
    /// A ROS1 bag (v2.0; PointCloud2 or PointCloud with channels).
    Rosbag,
    /// A ROS2 bag as MCAP (cdr or ros1 messages).
    Mcap,
    /// A folder of PCD files (ascii, binary, binary_compressed).
    PcdDir,
    /// An aiMotive sequence folder (sensor/radar/<RADAR>/, dynamic/box/).
    Aimotive,
    /// A folder of nuScenes radar PCDs (range rate from vx, vy).
    Nuscenes,
}

/// Trajectory file formats for `--poses`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum PoseFormat {
    /// `t x y z qx qy qz qw` a line.
    Tum,
    /// A row-major 3 x 4 a line, one per scan in order.
    Kitti,
    /// CSV with time, lat, lon, alt columns (heading from the motion).
    Gps,
}

/// Arguments of `convert`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// The input format.
    #[arg(long, value_enum)]
    from: From,
    /// The input folder or file.
    #[arg(long)]
    input: PathBuf,
    /// The dataset folder to write.
    #[arg(long)]
    out: Option<PathBuf>,
    /// The sequence name (`scenario-traversal`).
    #[arg(long, default_value = "1-1")]
    sequence: String,
    /// rosbag/mcap: the radar topic (found by type when the bag has one
    /// point-cloud topic); aimotive: the radar (F_LRR_C, B_LRR_C, ...).
    #[arg(long)]
    topic: Option<String>,
    /// rosbag/mcap: a std_msgs/Header topic whose stamps time the scans
    /// (matched by seq), for sensors that leave header.stamp at zero.
    #[arg(long)]
    time_topic: Option<String>,
    /// rosbag/mcap: a pose topic of the same recording (nav_msgs/Odometry,
    /// geometry_msgs/PoseStamped or PoseWithCovarianceStamped), interpolated
    /// at the scans' times like --poses.
    #[arg(long, conflicts_with = "poses")]
    pose_topic: Option<String>,
    /// The field (or channel) that holds the range rate, tried before the
    /// defaults (velocity, doppler, v_r, vel, radial_velocity).
    #[arg(long)]
    doppler_field: Option<String>,
    /// The field that holds the RCS, tried before the defaults (rcs,
    /// intensity, power, snr).
    #[arg(long)]
    rcs_field: Option<String>,
    /// A trajectory of the radar, interpolated at the scans' times; scans
    /// outside it are dropped and counted. Without it (and for formats
    /// without their own poses) every scan gets the identity pose.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// The format of `--poses`.
    #[arg(long, value_enum, default_value = "tum")]
    poses_format: PoseFormat,
    /// The frame rate used where the input has no scan times.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Print what was found; write nothing.
    #[arg(long)]
    dry_run: bool,
}

fn scenario_traversal(name: &str) -> Result<(u32, u32)> {
    let parts: Vec<&str> = name.split('-').collect();
    match parts.as_slice() {
        [s, t] => Ok((
            s.parse()
                .with_context(|| format!("sequence `{name}`: scenario is not a number"))?,
            t.parse()
                .with_context(|| format!("sequence `{name}`: traversal is not a number"))?,
        )),
        _ => bail!("sequence `{name}` is not `scenario-traversal` (e.g. 1-1)"),
    }
}

fn field_map(args: &Args) -> FieldMap {
    if args.from == From::Nuscenes {
        // Raw (not ego-compensated) velocities: the estimator needs the
        // radar's own motion in the Doppler.
        return FieldMap::NuScenes {
            vx: "vx".into(),
            vy: "vy".into(),
        };
    }
    match FieldMap::default() {
        FieldMap::Named {
            mut doppler,
            mut rcs,
        } => {
            if let Some(d) = &args.doppler_field {
                doppler.insert(0, d.clone());
            }
            if let Some(r) = &args.rcs_field {
                rcs.insert(0, r.clone());
            }
            FieldMap::Named { doppler, rcs }
        }
        other => other,
    }
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if let Ok(style) =
        ProgressStyle::with_template(&format!("{what} {{bar:40}} {{pos}}/{{len}} ({{eta}})"))
    {
        bar.set_style(style);
    }
    bar
}

/// The point-cloud topic: `--topic`, or the one topic of a point-cloud type.
fn pick_topic(args: &Args, topics: &[(String, String, u64)]) -> Result<String> {
    if let Some(t) = &args.topic {
        if !topics.iter().any(|(name, _, _)| name == t) {
            bail!("{}: no topic {t}", args.input.display());
        }
        return Ok(t.clone());
    }
    let clouds: Vec<&String> = topics
        .iter()
        .filter(|(_, ty, _)| {
            matches!(
                base_type(ty).as_str(),
                "sensor_msgs/PointCloud2" | "sensor_msgs/PointCloud"
            )
        })
        .map(|(t, _, _)| t)
        .collect();
    match clouds.as_slice() {
        [one] => Ok((*one).clone()),
        [] => bail!("{}: no point-cloud topic", args.input.display()),
        many => bail!(
            "{}: several point-cloud topics, pick one with --topic: {}",
            args.input.display(),
            many.iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn print_topics(topics: &[(String, String, u64)]) {
    for (t, ty, n) in topics {
        println!("  topic {t}: {ty}, {n} messages");
    }
}

fn radar_topic(args: &Args, topic: String) -> RadarTopic {
    RadarTopic {
        topic,
        time_topic: args.time_topic.clone(),
        field_map: field_map(args),
        pose_topic: args.pose_topic.clone(),
    }
}

fn report_ros(got: &RadarScans, topics: &[(String, String, u64)]) {
    println!(
        "  {}: fields {}; times from the trigger topic {}, header stamps {}, record times {} (fallback); {} trigger messages; {} scans reordered by time",
        got.msg_type,
        got.fields.join(" "),
        got.times.trigger,
        got.times.stamp,
        got.times.record,
        got.triggers,
        got.reordered
    );
    if got.times.record > 0 {
        let headers: Vec<&str> = topics
            .iter()
            .filter(|(_, ty, _)| base_type(ty).starts_with("std_msgs/Header"))
            .map(|(t, _, _)| t.as_str())
            .collect();
        if !headers.is_empty() {
            println!(
                "  note: {} scans have a zero header.stamp and were timed by the recorder; a trigger topic may time them: --time-topic {}",
                got.times.record,
                headers.join(" or ")
            );
        }
    }
}

/// Scans and (for formats that carry them) poses.
fn read_input(args: &Args, info: &SequenceInfo) -> Result<Input> {
    let input = &args.input;
    Ok(match args.from {
        From::Vod => {
            let seq = vod::read_sequence(input, info.clone(), args.rate_hz)
                .with_context(|| format!("reading {}", input.display()))?;
            let sensor = SensorInfo {
                name: "ZF FRGen21 (View-of-Delft)".into(),
                azimuth_fov_deg: 100.0,
                elevation_fov_deg: 20.0,
                max_range_m: 64.0,
            };
            (seq.scans, Some(seq.poses), sensor)
        }
        From::Rosbag => {
            let mut bag = rosbag::Bag::open(input)?;
            let s = bag.summary();
            let topics: Vec<(String, String, u64)> = bag
                .connections()
                .map(|c| (c.topic.clone(), c.msg_type.clone(), bag.message_count(c.id)))
                .collect();
            println!(
                "{}: ROS1 bag, {} chunks ({}), {}",
                input.display(),
                s.chunks,
                s.compression
                    .iter()
                    .map(|(k, v)| format!("{v} {k}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                if s.indexed { "indexed" } else { "no index" }
            );
            print_topics(&topics);
            let topic = radar_topic(args, pick_topic(args, &topics)?);
            let pb = bar(0, "reading");
            let got = rosbag::radar_scans_with_progress(&mut bag, &topic, |done, total| {
                if pb.length() != Some(total) {
                    pb.set_length(total);
                }
                pb.set_position(done);
            })?;
            pb.finish_and_clear();
            report_ros(&got, &topics);
            ros_input(args, got, &topic.topic)?
        }
        From::Mcap => {
            let summary =
                mcap::for_each_message(input, None, mcap::McapLimits::default(), |_| Ok(()))?;
            let topics: Vec<(String, String, u64)> = summary
                .channels
                .values()
                .map(|c| {
                    (
                        c.topic.clone(),
                        format!("{} ({})", c.schema_name, c.message_encoding),
                        summary.messages.get(&c.id).copied().unwrap_or(0),
                    )
                })
                .collect();
            println!("{}: MCAP, {} channels", input.display(), topics.len());
            print_topics(&topics);
            let types: Vec<(String, String, u64)> = summary
                .channels
                .values()
                .map(|c| (c.topic.clone(), c.schema_name.clone(), 0))
                .collect();
            let topic = radar_topic(args, pick_topic(args, &types)?);
            let len = std::fs::metadata(input)
                .with_context(|| format!("{}", input.display()))?
                .len();
            let pb = bar(len, "reading bytes");
            let file =
                std::fs::File::open(input).with_context(|| format!("{}", input.display()))?;
            let got = mcap::radar_scans_with_progress(
                input,
                std::io::BufReader::new(file),
                &topic,
                mcap::McapLimits::default(),
                |at| pb.set_position(at),
            )?;
            pb.finish_and_clear();
            report_ros(&got, &topics);
            ros_input(args, got, &topic.topic)?
        }
        From::PcdDir | From::Nuscenes => {
            let scans = pcd::read_dir(input, &field_map(args), args.rate_hz)?;
            println!("{}: {} PCD files", input.display(), scans.len());
            (
                scans,
                None,
                unknown_sensor(format!("{:?} radar", args.from)),
            )
        }
        From::Aimotive => {
            let radar = args.topic.as_deref().unwrap_or("F_LRR_C");
            let seq = aimotive::read_radar_sequence(input, radar, args.rate_hz)?;
            println!(
                "{}: aiMotive radar {radar}, {} frames (timed by box files {}, by frame number {}); elevations {}",
                input.display(),
                seq.scans.len(),
                seq.timed_by_boxes,
                seq.timed_by_number,
                match seq.elevation {
                    aimotive::Elevation::Measured => "measured",
                    aimotive::Elevation::Ignored =>
                        "ignored (no elevation field of view in the calibration)",
                }
            );
            let sensor = SensorInfo {
                name: format!("Smartmicro {radar} (aiMotive)"),
                azimuth_fov_deg: 120.0,
                elevation_fov_deg: if seq.elevation == aimotive::Elevation::Ignored {
                    0.0
                } else {
                    10.0
                },
                max_range_m: 250.0,
            };
            let scans = seq.scans;
            (scans, None, sensor)
        }
    })
}

/// A bag's scans, the `--pose-topic` trajectory (an error when the topic
/// had no pose) and a sensor named after the scans' frame or the topic.
fn ros_input(args: &Args, got: RadarScans, topic: &str) -> Result<Input> {
    let name = got
        .scans
        .first()
        .and_then(|s| s.sensor())
        .unwrap_or(topic)
        .to_string();
    let poses = match &args.pose_topic {
        None => None,
        Some(t) if got.poses.is_empty() => bail!("{}: no poses on {t}", args.input.display()),
        Some(t) => {
            println!("  {} poses on {t}", got.poses.len());
            Some(got.poses)
        }
    };
    Ok((got.scans, poses, unknown_sensor(name)))
}

/// A sensor description where the format gives none.
fn unknown_sensor(name: String) -> SensorInfo {
    SensorInfo {
        name,
        azimuth_fov_deg: 120.0,
        elevation_fov_deg: 30.0,
        max_range_m: 100.0,
    }
}

/// Scans, the input's own poses (if any) and the sensor.
type Input = (Vec<RadarScan>, Option<Vec<Pose>>, SensorInfo);

/// Poses for each scan: the input's own (one per scan for VoD; a pose
/// topic's trajectory, interpolated), `--poses` interpolated (scans outside
/// dropped), or identity. Returns the kept scans and their poses.
fn attach_poses(
    args: &Args,
    scans: Vec<RadarScan>,
    own: Option<Vec<Pose>>,
) -> Result<(Vec<RadarScan>, Vec<Pose>)> {
    if let (Some(t), Some(trajectory)) = (&args.pose_topic, &own) {
        return interpolate(scans, trajectory, t);
    }
    let Some(file) = &args.poses else {
        if let Some(p) = own {
            return Ok((scans, p));
        }
        println!(
            "  no poses: every scan gets the identity pose (pass --poses for place-recognition ground truth)"
        );
        let p = scans
            .iter()
            .map(|s| Pose::planar(s.timestamp_secs(), 0.0, 0.0, 0.0, 0.0))
            .collect();
        return Ok((scans, p));
    };
    let trajectory = match args.poses_format {
        PoseFormat::Tum => poses::read_tum(file)?,
        PoseFormat::Kitti => {
            let t: Vec<f64> = scans.iter().map(|s| s.timestamp_secs()).collect();
            let p = poses::read_kitti(file, Some(&t), args.rate_hz)?;
            if p.len() != scans.len() {
                bail!(
                    "{}: {} KITTI poses for {} scans (KITTI poses are one per scan)",
                    file.display(),
                    p.len(),
                    scans.len()
                );
            }
            p
        }
        PoseFormat::Gps => poses::poses_from_gps(&poses::read_gps_csv(file)?),
    };
    let mut sorted = trajectory;
    sorted.sort_by(|a, b| a.timestamp_secs.total_cmp(&b.timestamp_secs));
    interpolate(scans, &sorted, &file.display().to_string())
}

/// The pose of each scan from a trajectory sorted by time; scans outside
/// its span are dropped, counted and reported.
fn interpolate(
    scans: Vec<RadarScan>,
    sorted: &[Pose],
    source: &str,
) -> Result<(Vec<RadarScan>, Vec<Pose>)> {
    let mut kept = Vec::with_capacity(scans.len());
    let mut out = Vec::with_capacity(scans.len());
    let mut dropped = 0;
    for s in scans {
        match poses::pose_at(sorted, s.timestamp_secs()) {
            Some(p) => {
                kept.push(s);
                out.push(p);
            }
            None => dropped += 1,
        }
    }
    println!(
        "  poses from {source}: {} scans posed, {dropped} outside the trajectory's time span dropped",
        kept.len()
    );
    if kept.is_empty() {
        bail!("{source}: no scan lies within the trajectory's time span");
    }
    Ok((kept, out))
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let (scenario, traversal) = scenario_traversal(&args.sequence)?;
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0) {
        bail!("--rate-hz must be positive");
    }
    let info = SequenceInfo {
        name: args.sequence.clone(),
        scenario,
        traversal,
        scans: 0,
        ego_velocity: false,
        labels: false,
    };
    let (scans, own_poses, sensor) = read_input(args, &info)?;
    if scans.is_empty() {
        bail!("{}: no scans found", args.input.display());
    }
    let points: Vec<usize> = scans.iter().map(|s| s.len()).collect();
    let (t0, t1) = (
        scans.first().map_or(0.0, |s| s.timestamp_secs()),
        scans.last().map_or(0.0, |s| s.timestamp_secs()),
    );
    println!(
        "{}: {} scans, {}-{} points a scan, {} points in all, time {t0:.3}-{t1:.3} s ({:.2} s)",
        args.input.display(),
        scans.len(),
        points.iter().min().unwrap_or(&0),
        points.iter().max().unwrap_or(&0),
        points.iter().sum::<usize>(),
        t1 - t0
    );
    let (scans, poses) = attach_poses(args, scans, own_poses)?;
    if args.dry_run {
        return Ok(());
    }
    let Some(out) = &args.out else {
        bail!("--out is required unless --dry-run");
    };
    let manifest = Manifest {
        format_version: MANIFEST_VERSION,
        name: format!("{:?} from {}", args.from, args.input.display()).to_lowercase(),
        // VoD's sample frames are not consecutive: its times come from --rate-hz.
        frame_rate_hz: match args.from {
            From::Vod => args.rate_hz,
            _ => frame_rate(&scans).unwrap_or(args.rate_hz),
        },
        train: vec![],
        train_only_scenarios: vec![],
        sensor,
        sequences: vec![],
    };
    let seq = Sequence {
        info,
        scans,
        poses,
        ego_velocity: None,
        labels: None,
    };
    let ds = Dataset::write(out, manifest, &[seq])
        .with_context(|| format!("writing {}", out.display()))?;
    summarize(ds.root())
}

/// The median scan rate, from the times.
fn frame_rate(scans: &[RadarScan]) -> Option<f64> {
    let mut dt: Vec<f64> = scans
        .windows(2)
        .map(|w| w[1].timestamp_secs() - w[0].timestamp_secs())
        .filter(|d| *d > 0.0)
        .collect();
    dt.sort_by(f64::total_cmp);
    dt.get(dt.len() / 2).map(|d| 1.0 / d)
}

fn summarize(root: &Path) -> Result<()> {
    let ds = Dataset::open(root).with_context(|| format!("re-opening {}", root.display()))?;
    let m = ds.manifest();
    for s in &m.sequences {
        println!(
            "wrote {}: sequence {} with {} scans at {:.1} Hz",
            root.display(),
            s.name,
            s.scans,
            m.frame_rate_hz
        );
    }
    Ok(())
}
