//! `cargo xtask convert --plan`: a recording set in the layout of KITTI-style
//! exports (per traversal a folder of numbered binary PCDs, `times.txt`
//! and a TUM trajectory) converted with one command into one dataset with
//! its roles, then trained one step and evaluated with the `tdfa` binary;
//! and every malformed input a one-line error that names the file and the
//! line, with no dataset left behind.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{convert, output};

use tdfa_data::formats::pcd::{PcdData, write_pcd};
use tdfa_data::{Dataset, Pose};
use tdfa_sim::{Direction, ScenarioSpec, SimConfig, TraversalSpec};

/// The `tdfa` binary of the same build, built first when this test runs
/// alone (`cargo test -p xtask`).
fn tdfa_exe() -> PathBuf {
    let exe = Path::new(env!("CARGO_BIN_EXE_xtask")).with_file_name("tdfa");
    if !exe.is_file() {
        let release = exe
            .parent()
            .and_then(Path::file_name)
            .is_some_and(|n| n == "release");
        let mut cmd = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        cmd.args(["build", "-p", "tdfa-cli", "--bin", "tdfa"]);
        if release {
            cmd.arg("--release");
        }
        assert!(cmd.status().unwrap().success(), "building tdfa");
    }
    exe
}

fn tdfa(args: &[&str]) -> (bool, String) {
    output(Command::new(tdfa_exe()).args(args))
}

/// Three places, two forward traversals each, from the simulator; every
/// third scan of the first 12 s kept (3.3 Hz), so that training and
/// evaluating stay quick.
fn world() -> Vec<tdfa_sim::SimSequence> {
    let mut cfg = SimConfig::tiny();
    cfg.scenarios = (1..=3)
        .map(|s| ScenarioSpec {
            scenario: s,
            traversals: (1..=2)
                .map(|t| TraversalSpec {
                    traversal: t,
                    direction: Direction::Forward,
                    epoch: t - 1,
                    change: 1.0,
                })
                .collect(),
            train_only: false,
        })
        .collect();
    let mut world = tdfa_sim::simulate(&cfg).unwrap();
    for s in &mut world {
        s.scans = s.scans.iter().step_by(3).take(40).cloned().collect();
        s.poses = s.poses.iter().step_by(3).take(40).copied().collect();
    }
    world
}

/// `rec/place{s}/run{t}/{radar/NNNNNN.pcd, times.txt, poses.txt}`. The
/// files are numbered from 1 without padding, so that name order is not
/// number order (`10.pcd` before `2.pcd`).
fn write_tree(root: &Path, world: &[tdfa_sim::SimSequence]) {
    for s in world {
        let run = root.join(format!("place{}/run{}", s.scenario, s.traversal));
        let radar = run.join("radar");
        std::fs::create_dir_all(&radar).unwrap();
        let mut times = String::new();
        let mut tum = String::from("# timestamp tx ty tz qx qy qz qw\n");
        for (k, (scan, p)) in s.scans.iter().zip(&s.poses).enumerate() {
            write_pcd(&radar.join(format!("{}.pcd", k + 1)), scan, PcdData::Binary).unwrap();
            times.push_str(&format!("{}\n", scan.timestamp_secs()));
            let pose = Pose::planar(p.timestamp_secs, p.x, p.y, 0.6, p.yaw);
            let [qx, qy, qz, qw] = pose.orientation;
            let [x, y, z] = pose.position;
            tum.push_str(&format!(
                "{} {x} {y} {z} {qx} {qy} {qz} {qw}\n",
                pose.timestamp_secs
            ));
        }
        std::fs::write(run.join("times.txt"), times).unwrap();
        std::fs::write(run.join("poses.txt"), tum).unwrap();
    }
}

/// The plan of docs/datasets.md's worked example, read from the doc, so
/// that the doc shows what this test converts.
fn plan_text() -> String {
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/datasets.md"))
            .unwrap();
    let marker = "<!-- The plan below is the one xtask/tests/plan.rs converts. -->\n```toml\n";
    let start = doc.find(marker).expect("the plan in docs/datasets.md") + marker.len();
    let len = doc[start..].find("```").unwrap();
    doc[start..start + len].to_string()
}

/// The worked example on disk: (its folder, the world, the plan's path,
/// the dataset's path, not yet written).
fn worked_example() -> (
    tempfile::TempDir,
    Vec<tdfa_sim::SimSequence>,
    PathBuf,
    PathBuf,
) {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let world = world();
    write_tree(&rec, &world);
    let plan = rec.join("plan.toml");
    std::fs::write(&plan, plan_text()).unwrap();
    let out = tmp.path().join("dataset");
    (tmp, world, plan, out)
}

#[test]
fn a_recording_tree_converts_trains_and_evaluates_in_one_command_each() {
    let (tmp, world, plan, out) = worked_example();
    let (ok, text) = convert(&[
        "--plan",
        plan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    // times.txt was found beside the scans' folder, and the summary says so.
    assert!(text.contains("found beside the scans' folder"), "{text}");
    assert!(
        text.contains("train: 3-1; validation: 3-2; reverse: none; train-only scenarios: 3"),
        "{text}"
    );
    assert!(
        text.contains("azimuth field of view 112 deg (set)"),
        "{text}"
    );

    let ds = Dataset::open(&out).unwrap();
    let m = ds.manifest();
    assert_eq!(m.name, "three places");
    assert_eq!(m.train, ["3-1"]);
    assert_eq!(m.validation, ["3-2"]);
    assert_eq!(m.train_only_scenarios, [3]);
    assert_eq!(m.sensor.name, "simulated 4D radar");
    let names: Vec<&str> = m.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["1-1", "1-2", "2-1", "2-2", "3-1", "3-2"]);
    for sim in &world {
        let seq = ds.read_sequence(&sim.name).unwrap();
        assert_eq!(seq.scans.len(), sim.scans.len(), "{}", sim.name);
        for (k, (got, want)) in seq.scans.iter().zip(&sim.scans).enumerate() {
            // The k-th line of times.txt times the k-th file by number.
            assert_eq!(
                got.timestamp_secs(),
                want.timestamp_secs(),
                "{} {k}",
                sim.name
            );
            assert_eq!(got.x(), want.x(), "{} {k}", sim.name);
            let p = &seq.poses[k];
            assert_eq!(p.timestamp_secs, want.timestamp_secs());
            assert!((p.position[0] - sim.poses[k].x).abs() < 1e-9);
            assert!((p.position[1] - sim.poses[k].y).abs() < 1e-9);
        }
    }

    // The dataset checks, and the README's commands train and evaluate it.
    let dir = out.to_str().unwrap();
    let (ok, text) = tdfa(&["dataset", "check", dir]);
    assert!(ok, "{text}");
    // The training town's held-out traversal validates; the other towns test.
    assert!(text.contains("| 3-1 | train, train-only |"), "{text}");
    assert!(text.contains("| 3-2 | validation query |"), "{text}");
    assert!(text.contains("| 1-2 | test query |"), "{text}");
    assert!(text.contains("| 2-1 | database |"), "{text}");
    let run = tmp.path().join("run");
    let run = run.to_str().unwrap();
    let (ok, text) = tdfa(&[
        "train",
        "--dataset",
        dir,
        "--config",
        "tiny",
        "--out",
        run,
        "--epochs",
        "1",
        "--steps-per-epoch",
        "1",
    ]);
    assert!(ok, "{text}");
    let log = std::fs::read_to_string(Path::new(run).join("train.jsonl")).unwrap();
    assert!(
        log.contains(r#""validated_on":"validation split""#),
        "{log}"
    );
    let (ok, text) = tdfa(&["eval", "--dataset", dir, "--run", run, "--json"]);
    assert!(ok, "{text}");
    let sets: Vec<String> = text
        .lines()
        .filter(|l| l.starts_with('{'))
        .filter_map(|l| l.split(r#""set":""#).nth(1))
        .map(|l| l.split('"').next().unwrap_or("").to_string())
        .collect();
    // The test sets never hold the training town (3) or its validation
    // traversal (3-2).
    assert_eq!(sets, ["1-2", "2-2", "All"], "{text}");
    assert!(!text.contains(r#""queries":0"#), "{text}");
}

#[test]
fn a_closed_stdout_still_converts_the_whole_set() {
    // `cargo xtask convert --plan ... | head -0`: the reader is gone before
    // the first line (closed before the start, so no race with it).
    let (_tmp, world, plan, out) = worked_example();
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let run = Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(["convert", "--plan", plan.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .stdout(writer)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(ds.manifest().sequences.len(), world.len());
    for sim in &world {
        let seq = ds.read_sequence(&sim.name).unwrap();
        assert_eq!(seq.scans.len(), sim.scans.len(), "{}", sim.name);
    }
}

/// The tree, a plan for it and the output folder, for the error cases.
struct Case {
    _tmp: tempfile::TempDir,
    rec: PathBuf,
    out: PathBuf,
}

fn case() -> Case {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("rec");
    let world = world();
    write_tree(&rec, &world[..2]);
    let out = tmp.path().join("dataset");
    Case {
        _tmp: tmp,
        rec,
        out,
    }
}

const TWO: &str = "[defaults]\nfrom = \"pcd-dir\"\n\n[[sequence]]\nname = \"1-1\"\ninput = \"place1/run1/radar\"\nposes = \"place1/run1/poses.txt\"\n\n[[sequence]]\nname = \"1-2\"\ninput = \"place1/run2/radar\"\nposes = \"place1/run2/poses.txt\"\n";

/// Converts `plan` (written into the tree); asserts a one-line failure
/// that contains every `want` and leaves no dataset.
fn fails(c: &Case, plan: &str, want: &[&str]) {
    let path = c.rec.join("plan.toml");
    std::fs::write(&path, plan).unwrap();
    let (ok, text) = convert(&[
        "--plan",
        path.to_str().unwrap(),
        "--out",
        c.out.to_str().unwrap(),
    ]);
    assert!(!ok, "{text}");
    let errors: Vec<&str> = text.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{text}");
    for w in want {
        assert!(errors[0].contains(w), "`{w}` not in: {text}");
    }
    assert!(!c.out.join("manifest.toml").exists(), "{text}");
    assert!(Dataset::open(&c.out).is_err());
}

#[test]
fn malformed_plans_and_inputs_are_one_line_errors_naming_the_file_and_line() {
    let c = case();
    // The plan itself.
    fails(&c, "name = \n", &["plan.toml", "line 1"]);
    fails(
        &c,
        &TWO.replace("poses = \"place1/run2", "posse = \"place1/run2"),
        &["plan.toml: line 9: sequence 1-2", "posse"],
    );
    fails(
        &c,
        &TWO.replace("name = \"1-2\"", "name = \"1-1\""),
        &["plan.toml: line 9: sequence 1-1", "taken"],
    );
    fails(
        &c,
        &TWO.replace("name = \"1-2\"", "name = \"one-two\""),
        &["line 9", "one-two"],
    );
    fails(
        &c,
        &TWO.replace("place1/run2/radar", "place9/run2/radar"),
        &["line 9: sequence 1-2", "place9/run2/radar does not exist"],
    );
    fails(
        &c,
        &format!("train = [\"4-1\"]\n{TWO}"),
        &["plan.toml", "train lists `4-1`"],
    );
    fails(
        &c,
        &format!("train = [\"1-1\"]\nvalidation = [\"1-1\"]\n{TWO}"),
        &["both train and validation"],
    );

    // times.txt with a missing line, then with a time that goes back.
    let times = c.rec.join("place1/run2/times.txt");
    let good = std::fs::read_to_string(&times).unwrap();
    let lines: Vec<&str> = good.lines().collect();
    std::fs::write(&times, lines[..lines.len() - 1].join("\n")).unwrap();
    fails(
        &c,
        TWO,
        &[
            "line 9: sequence 1-2",
            "times.txt",
            "times for",
            "PCD files",
        ],
    );
    let mut back: Vec<String> = lines.iter().map(|s| s.to_string()).collect();
    back.swap(4, 5);
    std::fs::write(&times, back.join("\n")).unwrap();
    fails(&c, TWO, &["times.txt", "line 6", "is not after"]);
    std::fs::write(&times, &good).unwrap();

    // A failure in one sequence leaves none of the others' files behind.
    assert!(!c.out.join("sequences/1-1").exists());

    // And the fixed plan converts.
    let path = c.rec.join("plan.toml");
    std::fs::write(&path, TWO).unwrap();
    let (ok, text) = convert(&[
        "--plan",
        path.to_str().unwrap(),
        "--out",
        c.out.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    // The PCD folder gives no sensor: the summary says the fields are guessed
    // and which flags set them.
    assert!(
        text.contains("(guessed)") && text.contains("--sensor-fov-deg"),
        "{text}"
    );
    // Converting again into the same folder is refused; --append adds.
    let (ok, text) = convert(&[
        "--plan",
        path.to_str().unwrap(),
        "--out",
        c.out.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("already holds a dataset"), "{text}");
}

#[test]
fn append_adds_a_new_sequence_with_the_same_sensor_and_refuses_others() {
    let c = case();
    let run = |name: &str, extra: &[&str]| {
        let input = c.rec.join(format!("place1/run{}/radar", &name[2..]));
        let poses = c.rec.join(format!("place1/run{}/poses.txt", &name[2..]));
        let mut args = vec![
            "--from",
            "pcd-dir",
            "--input",
            input.to_str().unwrap(),
            "--poses",
            poses.to_str().unwrap(),
            "--sequence",
            name,
            "--out",
            c.out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        convert(&args)
    };
    let (ok, text) = run("1-1", &["--sensor-fov-deg", "100"]);
    assert!(ok, "{text}");
    // Same name: refused before anything is read.
    let (ok, text) = run("1-1", &["--append", "--sensor-fov-deg", "100"]);
    assert!(!ok && text.contains("already has a sequence 1-1"), "{text}");
    // Another sensor: refused, and the dataset is as it was.
    let (ok, text) = run("1-2", &["--append", "--sensor-fov-deg", "90"]);
    assert!(!ok && text.contains("differs"), "{text}");
    let ds = Dataset::open(&c.out).unwrap();
    assert_eq!(ds.manifest().sequences.len(), 1);
    assert!(!c.out.join("sequences/1-2").exists());
    // A PCD folder knows no sensor: the appended sequence takes the dataset's.
    let (ok, text) = run("1-2", &["--append"]);
    assert!(ok, "{text}");
    assert!(text.contains("2 sequences (1 appended)"), "{text}");
    assert!(text.contains("100 deg (the dataset's)"), "{text}");
    let ds = Dataset::open(&c.out).unwrap();
    assert_eq!(ds.manifest().sequences.len(), 2);
    assert_eq!(ds.manifest().sensor.azimuth_fov_deg, 100.0);
    assert_eq!(
        ds.read_sequence("1-2").unwrap().scans.len(),
        ds.manifest().sequence("1-2").unwrap().scans
    );
}
