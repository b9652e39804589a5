//! `cargo xtask convert`: public formats to a tdfa dataset. The parsing
//! lives in `tdfa_data::formats`; this drives it, attaches poses, prints
//! what it found and writes the dataset: one sequence from the flags, or
//! every sequence of a plan file (`crate::plan`) in parallel, into one
//! dataset with its roles. The manifest is written last, so a failed
//! conversion leaves no valid dataset behind (or, with `--append`, the
//! dataset as it was).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use tdfa_data::formats::ros::{RadarScans, RadarTopic, base_type};
use tdfa_data::formats::times::TIMES_FILE;
use tdfa_data::formats::{FieldMap, aimotive, mcap, pcd, poses, rosbag, vod};
use tdfa_data::{Dataset, MANIFEST_VERSION, Manifest, Pose, SensorInfo, Sequence, SequenceInfo};
use tdfa_radar::RadarScan;

/// The input formats.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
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
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum PoseFormat {
    /// `t x y z qx qy qz qw` a line.
    Tum,
    /// A row-major 3 x 4 a line, one per scan in order.
    Kitti,
    /// CSV with time, lat, lon, alt columns (heading from the motion).
    Gps,
}

/// Arguments of `convert`: one sequence from the flags, or every
/// sequence of a plan file.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// A plan file (TOML) that lists the sequences, their options and the
    /// dataset's roles; every sequence is converted into one dataset
    /// (docs/datasets.md, "A recording set in one command").
    #[arg(long, conflicts_with_all = ["from", "input", "sequence"])]
    plan: Option<PathBuf>,
    /// The input format.
    #[arg(long, value_enum, required_unless_present = "plan")]
    from: Option<From>,
    /// The input folder or file.
    #[arg(long, required_unless_present = "plan")]
    input: Option<PathBuf>,
    /// The dataset folder to write (a plan may name it as `out`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Add the sequence (or the plan's sequences) to the dataset in
    /// `--out`: its names must be new and its sensor the same.
    #[arg(long)]
    append: bool,
    /// The sequence name (`scenario-traversal`).
    #[arg(long)]
    sequence: Option<String>,
    #[command(flatten)]
    options: SeqOptions,
    #[command(flatten)]
    sensor: SensorArgs,
    /// Print what was found; write nothing.
    #[arg(long)]
    dry_run: bool,
}

/// The options of one sequence, as flags or as a plan's keys.
#[derive(clap::Args, Clone, Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SeqOptions {
    /// rosbag/mcap: the radar topic (found by type when the bag has one
    /// point-cloud topic); aimotive: the radar (F_LRR_C, B_LRR_C, ...).
    #[arg(long)]
    pub(crate) topic: Option<String>,
    /// rosbag/mcap: a std_msgs/Header topic whose stamps time the scans
    /// (matched by seq), for sensors that leave header.stamp at zero.
    #[arg(long)]
    pub(crate) time_topic: Option<String>,
    /// rosbag/mcap: a pose topic of the same recording (nav_msgs/Odometry,
    /// geometry_msgs/PoseStamped or PoseWithCovarianceStamped), interpolated
    /// at the scans' times like --poses.
    #[arg(long, conflicts_with = "poses")]
    pub(crate) pose_topic: Option<String>,
    /// The field (or channel) that holds the range rate, tried before the
    /// defaults (velocity, doppler, v_r, vel, radial_velocity).
    #[arg(long)]
    pub(crate) doppler_field: Option<String>,
    /// The field that holds the RCS, tried before the defaults (rcs,
    /// intensity, power, snr).
    #[arg(long)]
    pub(crate) rcs_field: Option<String>,
    /// A trajectory of the radar, interpolated at the scans' times; scans
    /// outside it are dropped and counted. Without it (and for formats
    /// without their own poses) every scan gets the identity pose.
    #[arg(long)]
    pub(crate) poses: Option<PathBuf>,
    /// The format of `--poses` (default tum).
    #[arg(long, value_enum)]
    pub(crate) poses_format: Option<PoseFormat>,
    /// pcd-dir/nuscenes: the scan times, one a line, the k-th line timing
    /// the k-th scan in the order of the numbers in the file names.
    /// Default: a `times.txt` in the scans' folder or the one above it;
    /// without one, the times come from the file names.
    #[arg(long)]
    pub(crate) times: Option<PathBuf>,
    /// The frame rate used where the input has no scan times (default 10).
    #[arg(long)]
    pub(crate) rate_hz: Option<f64>,
}

impl SensorArgs {
    /// Each field of `self`, or `other`'s where `self` has none.
    pub(crate) fn or(self, other: SensorArgs) -> SensorArgs {
        SensorArgs {
            name: self.name.or(other.name),
            azimuth_fov_deg: self.azimuth_fov_deg.or(other.azimuth_fov_deg),
            elevation_fov_deg: self.elevation_fov_deg.or(other.elevation_fov_deg),
            max_range_m: self.max_range_m.or(other.max_range_m),
        }
    }
}

impl SeqOptions {
    /// Each option of `self`, or `defaults`' where `self` has none.
    pub(crate) fn or(self, defaults: &SeqOptions) -> SeqOptions {
        let d = defaults.clone();
        SeqOptions {
            topic: self.topic.or(d.topic),
            time_topic: self.time_topic.or(d.time_topic),
            pose_topic: self.pose_topic.or(d.pose_topic),
            doppler_field: self.doppler_field.or(d.doppler_field),
            rcs_field: self.rcs_field.or(d.rcs_field),
            poses: self.poses.or(d.poses),
            poses_format: self.poses_format.or(d.poses_format),
            times: self.times.or(d.times),
            rate_hz: self.rate_hz.or(d.rate_hz),
        }
    }

    /// The file paths resolved (a plan's are relative to its folder).
    pub(crate) fn resolve(&mut self, f: impl Fn(&Path) -> PathBuf) {
        for p in [&mut self.poses, &mut self.times].into_iter().flatten() {
            *p = f(p);
        }
    }
}

/// The radar's description, where the format gives none or gives it
/// wrong: each flag replaces one field.
#[derive(clap::Args, Clone, Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SensorArgs {
    /// The sensor's name in the manifest.
    #[arg(long = "sensor-name")]
    pub(crate) name: Option<String>,
    /// The full azimuth field of view (degrees).
    #[arg(long = "sensor-fov-deg")]
    pub(crate) azimuth_fov_deg: Option<f64>,
    /// The full elevation field of view (degrees).
    #[arg(long = "sensor-elevation-fov-deg")]
    pub(crate) elevation_fov_deg: Option<f64>,
    /// The maximum range (metres).
    #[arg(long = "sensor-range-m")]
    pub(crate) max_range_m: Option<f64>,
}

/// One sequence to convert.
#[derive(Clone, Debug)]
pub(crate) struct Spec {
    pub(crate) name: String,
    pub(crate) from: From,
    pub(crate) input: PathBuf,
    pub(crate) options: SeqOptions,
}

impl Spec {
    fn rate_hz(&self) -> f64 {
        self.options.rate_hz.unwrap_or(10.0)
    }

    /// Its manifest entry before conversion (no scans yet).
    fn info(&self) -> Result<SequenceInfo> {
        let (scenario, traversal) = scenario_traversal(&self.name)?;
        Ok(SequenceInfo {
            name: self.name.clone(),
            scenario,
            traversal,
            scans: 0,
            ego_velocity: false,
            labels: false,
        })
    }
}

pub(crate) fn scenario_traversal(name: &str) -> Result<(u32, u32)> {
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

fn field_map(spec: &Spec) -> FieldMap {
    if spec.from == From::Nuscenes {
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
            if let Some(d) = &spec.options.doppler_field {
                doppler.insert(0, d.clone());
            }
            if let Some(r) = &spec.options.rcs_field {
                rcs.insert(0, r.clone());
            }
            FieldMap::Named { doppler, rcs }
        }
        other => other,
    }
}

fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    if let Ok(style) =
        ProgressStyle::with_template(&format!("{what} {{bar:40}} {{pos}}/{{len}} ({{eta}})"))
    {
        bar.set_style(style);
    }
    bar
}

/// The point-cloud topic: `--topic`, or the one topic of a point-cloud type.
fn pick_topic(spec: &Spec, topics: &[(String, String, u64)]) -> Result<String> {
    if let Some(t) = &spec.options.topic {
        if !topics.iter().any(|(name, _, _)| name == t) {
            bail!("{}: no topic {t}", spec.input.display());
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
        [] => bail!("{}: no point-cloud topic", spec.input.display()),
        many => bail!(
            "{}: several point-cloud topics, pick one with --topic: {}",
            spec.input.display(),
            many.iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn print_topics(log: &mut Vec<String>, topics: &[(String, String, u64)]) {
    for (t, ty, n) in topics {
        log.push(format!("  topic {t}: {ty}, {n} messages"));
    }
}

fn radar_topic(spec: &Spec, topic: String) -> RadarTopic {
    RadarTopic {
        topic,
        time_topic: spec.options.time_topic.clone(),
        field_map: field_map(spec),
        pose_topic: spec.options.pose_topic.clone(),
    }
}

fn report_ros(log: &mut Vec<String>, got: &RadarScans, topics: &[(String, String, u64)]) {
    log.push(format!(
        "  {}: fields {}; times from the trigger topic {}, header stamps {}, record times {} (fallback); {} trigger messages; {} scans reordered by time",
        got.msg_type,
        got.fields.join(" "),
        got.times.trigger,
        got.times.stamp,
        got.times.record,
        got.triggers,
        got.reordered
    ));
    if got.times.record > 0 {
        let headers: Vec<&str> = topics
            .iter()
            .filter(|(_, ty, _)| base_type(ty).starts_with("std_msgs/Header"))
            .map(|(t, _, _)| t.as_str())
            .collect();
        if !headers.is_empty() {
            log.push(format!(
                "  note: {} scans have a zero header.stamp and were timed by the recorder; a trigger topic may time them: --time-topic {}",
                got.times.record,
                headers.join(" or ")
            ));
        }
    }
}

/// Scans and (for formats that carry them) poses.
fn read_input(
    spec: &Spec,
    info: &SequenceInfo,
    log: &mut Vec<String>,
    quiet: bool,
) -> Result<Input> {
    let input = &spec.input;
    Ok(match spec.from {
        From::Vod => {
            let seq = vod::read_sequence(input, info.clone(), spec.rate_hz())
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
            log.push(format!(
                "{}: ROS1 bag, {} chunks ({}), {}",
                input.display(),
                s.chunks,
                s.compression
                    .iter()
                    .map(|(k, v)| format!("{v} {k}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                if s.indexed { "indexed" } else { "no index" }
            ));
            print_topics(log, &topics);
            let topic = radar_topic(spec, pick_topic(spec, &topics)?);
            let pb = bar(0, "reading", quiet);
            let got = rosbag::radar_scans_with_progress(&mut bag, &topic, |done, total| {
                if pb.length() != Some(total) {
                    pb.set_length(total);
                }
                pb.set_position(done);
            })?;
            pb.finish_and_clear();
            report_ros(log, &got, &topics);
            ros_input(spec, got, &topic.topic, log)?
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
            log.push(format!(
                "{}: MCAP, {} channels",
                input.display(),
                topics.len()
            ));
            print_topics(log, &topics);
            let types: Vec<(String, String, u64)> = summary
                .channels
                .values()
                .map(|c| (c.topic.clone(), c.schema_name.clone(), 0))
                .collect();
            let topic = radar_topic(spec, pick_topic(spec, &types)?);
            let len = std::fs::metadata(input)
                .with_context(|| format!("{}", input.display()))?
                .len();
            let pb = bar(len, "reading bytes", quiet);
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
            report_ros(log, &got, &topics);
            ros_input(spec, got, &topic.topic, log)?
        }
        From::PcdDir | From::Nuscenes => {
            let map = field_map(spec);
            let scans = match times_file(spec) {
                Some((file, how)) => {
                    let scans =
                        pcd::read_dir_with_times(input, &map, &file).with_context(|| {
                            format!("timing the scans by {} ({how})", file.display())
                        })?;
                    log.push(format!(
                        "{}: {} PCD files, timed by {} ({how})",
                        input.display(),
                        scans.len(),
                        file.display()
                    ));
                    scans
                }
                None => {
                    let scans = pcd::read_dir(input, &map, spec.rate_hz())?;
                    log.push(format!(
                        "{}: {} PCD files, timed by the numbers in their names (no {TIMES_FILE} beside them; a frame number counts at {} Hz)",
                        input.display(),
                        scans.len(),
                        spec.rate_hz()
                    ));
                    scans
                }
            };
            (
                scans,
                None,
                unknown_sensor(format!("{:?} radar", spec.from)),
            )
        }
        From::Aimotive => {
            let radar = spec.options.topic.as_deref().unwrap_or("F_LRR_C");
            let seq = aimotive::read_radar_sequence(input, radar, spec.rate_hz())?;
            log.push(format!(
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
            ));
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
fn ros_input(spec: &Spec, got: RadarScans, topic: &str, log: &mut Vec<String>) -> Result<Input> {
    let name = got
        .scans
        .first()
        .and_then(|s| s.sensor())
        .unwrap_or(topic)
        .to_string();
    let poses = match &spec.options.pose_topic {
        None => None,
        Some(t) if got.poses.is_empty() => bail!("{}: no poses on {t}", spec.input.display()),
        Some(t) => {
            log.push(format!("  {} poses on {t}", got.poses.len()));
            Some(got.poses)
        }
    };
    Ok((got.scans, poses, unknown_sensor(name)))
}

/// The times file of a folder of numbered scans: `--times`, else a
/// `times.txt` in the folder or the one above it; with how it was found.
fn times_file(spec: &Spec) -> Option<(PathBuf, &'static str)> {
    if let Some(t) = &spec.options.times {
        return Some((t.clone(), "given"));
    }
    let here = spec.input.join(TIMES_FILE);
    if here.is_file() {
        return Some((here, "found beside the scans; --times FILE picks another"));
    }
    let above = spec.input.parent().map(|p| p.join(TIMES_FILE));
    above.filter(|p| p.is_file()).map(|p| {
        (
            p,
            "found beside the scans' folder; --times FILE picks another",
        )
    })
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
    spec: &Spec,
    scans: Vec<RadarScan>,
    own: Option<Vec<Pose>>,
    log: &mut Vec<String>,
) -> Result<(Vec<RadarScan>, Vec<Pose>)> {
    if let (Some(t), Some(trajectory)) = (&spec.options.pose_topic, &own) {
        return interpolate(scans, trajectory, t, log);
    }
    let Some(file) = &spec.options.poses else {
        if let Some(p) = own {
            return Ok((scans, p));
        }
        log.push(
            "  no poses: every scan gets the identity pose (pass --poses for place-recognition ground truth)"
                .to_string(),
        );
        let p = scans
            .iter()
            .map(|s| Pose::planar(s.timestamp_secs(), 0.0, 0.0, 0.0, 0.0))
            .collect();
        return Ok((scans, p));
    };
    let trajectory = match spec.options.poses_format.unwrap_or(PoseFormat::Tum) {
        PoseFormat::Tum => poses::read_tum(file)?,
        PoseFormat::Kitti => {
            let t: Vec<f64> = scans.iter().map(|s| s.timestamp_secs()).collect();
            let p = poses::read_kitti(file, Some(&t), spec.rate_hz())?;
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
    interpolate(scans, &sorted, &file.display().to_string(), log)
}

/// The pose of each scan from a trajectory sorted by time; scans outside
/// its span are dropped, counted and reported.
fn interpolate(
    scans: Vec<RadarScan>,
    sorted: &[Pose],
    source: &str,
    log: &mut Vec<String>,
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
    log.push(format!(
        "  poses from {source}: {} scans posed, {dropped} outside the trajectory's time span dropped",
        kept.len()
    ));
    if kept.is_empty() {
        bail!("{source}: no scan lies within the trajectory's time span");
    }
    Ok((kept, out))
}

/// A converted sequence: its manifest entry (its files written unless a
/// dry run), the format's sensor, what the readers said, and its figures.
struct Converted {
    info: SequenceInfo,
    sensor: SensorInfo,
    log: Vec<String>,
    frame_rate_hz: f64,
    scans: usize,
}

/// Reads one sequence, attaches its poses and (unless `out` is `None`)
/// writes its files under `out`.
fn convert_one(spec: &Spec, out: Option<&Path>, quiet: bool) -> Result<Converted> {
    let rate = spec.rate_hz();
    if !(rate.is_finite() && rate > 0.0) {
        bail!("the frame rate (--rate-hz) must be positive, not {rate}");
    }
    if spec.options.times.is_some() && !matches!(spec.from, From::PcdDir | From::Nuscenes) {
        bail!("--times applies to folders of numbered scans (pcd-dir, nuscenes)");
    }
    let info = spec.info()?;
    let mut log = Vec::new();
    let (scans, own_poses, sensor) = read_input(spec, &info, &mut log, quiet)?;
    if scans.is_empty() {
        bail!("{}: no scans found", spec.input.display());
    }
    let points: Vec<usize> = scans.iter().map(|s| s.len()).collect();
    let (t0, t1) = (
        scans.first().map_or(0.0, |s| s.timestamp_secs()),
        scans.last().map_or(0.0, |s| s.timestamp_secs()),
    );
    log.push(format!(
        "{}: {} scans, {}-{} points a scan, {} points in all, time {t0:.3}-{t1:.3} s ({:.2} s)",
        spec.input.display(),
        scans.len(),
        points.iter().min().unwrap_or(&0),
        points.iter().max().unwrap_or(&0),
        points.iter().sum::<usize>(),
        t1 - t0
    ));
    let (scans, poses) = attach_poses(spec, scans, own_poses, &mut log)?;
    // VoD's sample frames are not consecutive: its times come from --rate-hz.
    let frame_rate_hz = match spec.from {
        From::Vod => rate,
        _ => frame_rate(&scans).unwrap_or(rate),
    };
    let seq = Sequence {
        info,
        scans,
        poses,
        ego_velocity: None,
        labels: None,
    };
    let info = match out {
        Some(root) => Dataset::write_sequence(root, &seq)
            .with_context(|| format!("writing sequence {} in {}", spec.name, root.display()))?,
        None => seq.stored_info(),
    };
    Ok(Converted {
        scans: info.scans,
        info,
        sensor,
        log,
        frame_rate_hz,
    })
}

/// Where each field of the sensor came from.
struct SensorSource {
    format: bool,
    /// Appended: the fields the format does not know are the dataset's.
    inherited: bool,
    fields: [bool; 4],
}

/// The sensor after the flags' (or the plan's) replacements.
fn apply_sensor(mut sensor: SensorInfo, over: &SensorArgs) -> SensorInfo {
    if let Some(n) = &over.name {
        sensor.name = n.clone();
    }
    if let Some(v) = over.azimuth_fov_deg {
        sensor.azimuth_fov_deg = v;
    }
    if let Some(v) = over.elevation_fov_deg {
        sensor.elevation_fov_deg = v;
    }
    if let Some(v) = over.max_range_m {
        sensor.max_range_m = v;
    }
    sensor
}

fn check_sensor(over: &SensorArgs) -> Result<()> {
    for (flag, v) in [
        ("--sensor-fov-deg", over.azimuth_fov_deg),
        ("--sensor-elevation-fov-deg", over.elevation_fov_deg),
        ("--sensor-range-m", over.max_range_m),
    ] {
        if let Some(v) = v
            && !(v.is_finite() && v >= 0.0)
        {
            bail!("{flag} must be a non-negative number, not {v}");
        }
    }
    Ok(())
}

fn describe_sensor(s: &SensorInfo, src: &SensorSource) -> String {
    let tag = |set: bool| {
        if set {
            "set"
        } else if src.format {
            "the format's"
        } else if src.inherited {
            "the dataset's"
        } else {
            "guessed"
        }
    };
    let mut text = format!(
        "sensor `{}` ({}): azimuth field of view {} deg ({}), elevation {} deg ({}), range {} m ({})",
        s.name,
        tag(src.fields[0]),
        s.azimuth_fov_deg,
        tag(src.fields[1]),
        s.elevation_fov_deg,
        tag(src.fields[2]),
        s.max_range_m,
        tag(src.fields[3])
    );
    if !src.format && !src.inherited && src.fields.iter().any(|f| !f) {
        text.push_str(
            "; set them with --sensor-name, --sensor-fov-deg, --sensor-elevation-fov-deg, --sensor-range-m or a plan's [sensor]",
        );
    }
    text
}

/// What a run converts: the specs, the dataset's roles and options.
pub(crate) struct Job {
    pub(crate) specs: Vec<(Spec, String)>,
    pub(crate) name: String,
    pub(crate) out: Option<PathBuf>,
    pub(crate) train: Vec<String>,
    pub(crate) train_only_scenarios: Vec<u32>,
    pub(crate) validation: Vec<String>,
    pub(crate) reverse: Vec<String>,
    pub(crate) sensor: SensorArgs,
    /// The file whose roles these are, for errors.
    pub(crate) source: PathBuf,
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let job = match &args.plan {
        Some(plan) => crate::plan::read(plan, &args.sensor, &args.options)?,
        None => {
            let (Some(from), Some(input)) = (args.from, args.input.clone()) else {
                bail!("--from and --input are required without --plan");
            };
            let name = args.sequence.clone().unwrap_or_else(|| "1-1".into());
            let spec = Spec {
                name: name.clone(),
                from,
                input: input.clone(),
                options: args.options.clone(),
            };
            Job {
                specs: vec![(spec, format!("sequence {name}"))],
                name: format!("{from:?} from {}", input.display()).to_lowercase(),
                out: None,
                train: vec![],
                train_only_scenarios: vec![],
                validation: vec![],
                reverse: vec![],
                sensor: args.sensor.clone(),
                source: PathBuf::from("the command line"),
            }
        }
    };
    check_sensor(&job.sensor)?;
    let out = args.out.clone().or(job.out.clone());
    let out = match (&out, args.dry_run) {
        (Some(o), _) => Some(o.clone()),
        (None, true) => None,
        (None, false) => bail!("--out is required unless --dry-run"),
    };
    // The dataset appended to, checked before anything is read.
    let existing = match (&out, args.append) {
        (Some(o), true) => {
            Some(Dataset::open(o).with_context(|| format!("--append: opening {}", o.display()))?)
        }
        (Some(o), false) if o.join("manifest.toml").exists() => bail!(
            "{} already holds a dataset: --append adds sequences to it, or pick another --out",
            o.display()
        ),
        (None, true) => bail!("--append needs --out, the dataset to add to"),
        _ => None,
    };
    if let Some(ds) = &existing {
        for (spec, at) in &job.specs {
            if ds.manifest().sequence(&spec.name).is_ok() {
                bail!(
                    "{at}: {} already has a sequence {}: appended names must be new",
                    ds.root().display(),
                    spec.name
                );
            }
        }
    }
    // The manifest to write, less the converted sequences' counts: its
    // roles must name sequences that exist, checked before anything is read.
    let mut skeleton = match &existing {
        Some(ds) => ds.manifest().clone(),
        None => Manifest {
            format_version: MANIFEST_VERSION,
            name: job.name.clone(),
            frame_rate_hz: 10.0,
            train: vec![],
            train_only_scenarios: vec![],
            validation: vec![],
            reverse: vec![],
            sensor: unknown_sensor(String::new()),
            sequences: vec![],
        },
    };
    for (spec, at) in &job.specs {
        let info = spec.info().map_err(|e| anyhow::anyhow!("{at}: {e:#}"))?;
        skeleton.sequences.push(info);
    }
    add_roles(&mut skeleton, &job);
    skeleton.validate(&job.source)?;
    let write_to = if args.dry_run { None } else { out.as_deref() };
    let quiet = job.specs.len() > 1;
    let pb = bar(job.specs.len() as u64, "converting sequences", !quiet);
    let results: Vec<Result<Converted>> = job
        .specs
        .par_iter()
        .map(|(spec, at)| {
            let r = convert_one(spec, write_to, quiet).with_context(|| at.clone());
            pb.inc(1);
            r
        })
        .collect();
    pb.finish_and_clear();
    let written: Vec<String> = results
        .iter()
        .filter_map(|r| r.as_ref().ok())
        .map(|c| c.info.name.clone())
        .collect();
    let remove_written = || {
        if let Some(root) = write_to {
            for name in &written {
                // Best effort: the error that matters is the one returned.
                let _ = std::fs::remove_dir_all(root.join("sequences").join(name));
            }
        }
    };
    let mut converted = Vec::with_capacity(results.len());
    let mut failure = None;
    for r in results {
        match r {
            Ok(c) => converted.push(c),
            Err(e) if failure.is_none() => failure = Some(e),
            Err(_) => {}
        }
    }
    if let Some(e) = failure {
        remove_written();
        return Err(e);
    }
    for line in converted.iter().flat_map(|c| &c.log) {
        if let Err(e) = crate::say(line) {
            remove_written();
            return Err(e);
        }
    }
    // One sensor for the dataset: the format's (or a guess), with the
    // flags' or the plan's replacements; every sequence must agree.
    let source = SensorSource {
        format: job
            .specs
            .iter()
            .all(|(s, _)| matches!(s.from, From::Vod | From::Aimotive)),
        inherited: false,
        fields: [
            job.sensor.name.is_some(),
            job.sensor.azimuth_fov_deg.is_some(),
            job.sensor.elevation_fov_deg.is_some(),
            job.sensor.max_range_m.is_some(),
        ],
    };
    // Appended to a dataset, a format that knows no sensor takes the
    // dataset's rather than a guess.
    let inherited = existing.as_ref().filter(|_| !source.format);
    let source = SensorSource {
        inherited: inherited.is_some(),
        ..source
    };
    let sensors: Vec<SensorInfo> = converted
        .iter()
        .map(|c| {
            let base = inherited.map_or_else(|| c.sensor.clone(), |d| d.manifest().sensor.clone());
            apply_sensor(base, &job.sensor)
        })
        .collect();
    let sensor = sensors[0].clone();
    if let Some(k) = sensors.iter().position(|s| *s != sensor) {
        remove_written();
        bail!(
            "{}: sequences {} and {} have different sensors ({:?} and {:?}); a dataset has one: set the plan's [sensor]",
            job.source.display(),
            converted[0].info.name,
            converted[k].info.name,
            sensor,
            sensors[k]
        );
    }
    if let Some(ds) = &existing
        && ds.manifest().sensor != sensor
    {
        remove_written();
        bail!(
            "--append: the sequence's sensor {:?} differs from {}'s {:?} (the --sensor-* flags set it)",
            sensor,
            ds.root().display(),
            ds.manifest().sensor
        );
    }
    let infos: Vec<SequenceInfo> = converted.iter().map(|c| c.info.clone()).collect();
    // The skeleton checked before reading, with the converted sequences'
    // entries (their counts) and, for a new dataset, its rate and sensor.
    let mut manifest = skeleton;
    manifest
        .sequences
        .truncate(manifest.sequences.len() - job.specs.len());
    manifest.sequences.extend(infos);
    if existing.is_none() {
        manifest.frame_rate_hz = converted[0].frame_rate_hz;
        manifest.sensor = sensor.clone();
    }
    let scans: usize = converted.iter().map(|c| c.scans).sum();
    let Some(root) = write_to else {
        manifest
            .validate(&job.source)
            .with_context(|| "the dataset it would write")?;
        crate::say(format_args!(
            "dry run: {} sequences, {scans} scans; nothing written",
            converted.len()
        ))?;
        crate::say(describe_sensor(&sensor, &source))?;
        return Ok(());
    };
    let ds = match Dataset::commit(root, manifest) {
        Ok(ds) => ds,
        Err(e) => {
            remove_written();
            return Err(e).with_context(|| format!("writing {}", root.display()));
        }
    };
    summarize(
        &ds,
        &converted,
        &describe_sensor(&sensor, &source),
        args.append,
    )
}

/// The job's roles added to a manifest's.
fn add_roles(manifest: &mut Manifest, job: &Job) {
    manifest.train.extend(job.train.iter().cloned());
    manifest.validation.extend(job.validation.iter().cloned());
    manifest.reverse.extend(job.reverse.iter().cloned());
    for t in &job.train_only_scenarios {
        if !manifest.train_only_scenarios.contains(t) {
            manifest.train_only_scenarios.push(*t);
        }
    }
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

fn summarize(ds: &Dataset, converted: &[Converted], sensor: &str, append: bool) -> Result<()> {
    let m = ds.manifest();
    for c in converted {
        crate::say(format_args!(
            "wrote {}: sequence {} with {} scans at {:.1} Hz",
            ds.root().display(),
            c.info.name,
            c.scans,
            c.frame_rate_hz
        ))?;
    }
    let list = |v: &[String]| {
        if v.is_empty() {
            "none".to_string()
        } else {
            v.join(", ")
        }
    };
    crate::say(format_args!(
        "dataset {} ({}): {} sequences{}, {} scans; train: {}; validation: {}; reverse: {}; train-only scenarios: {}",
        ds.root().display(),
        m.name,
        m.sequences.len(),
        if append {
            format!(" ({} appended)", converted.len())
        } else {
            String::new()
        },
        m.sequences.iter().map(|s| s.scans).sum::<usize>(),
        list(&m.train),
        list(&m.validation),
        list(&m.reverse),
        if m.train_only_scenarios.is_empty() {
            "none".to_string()
        } else {
            m.train_only_scenarios
                .iter()
                .map(u32::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        }
    ))?;
    crate::say(sensor)
}
