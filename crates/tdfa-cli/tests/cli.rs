//! The `tdfa` binary end to end: simulate a tiny dataset, render a picture.

use std::path::Path;
use std::process::Command;

#[test]
fn simulate_then_render_writes_a_dataset_and_a_png() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("tiny");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let out = Command::new(exe)
        .args(["simulate", "--preset", "tiny", "--out"])
        .arg(&data)
        .output()
        .expect("run tdfa simulate");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("2 sequences"));
    assert!(data.join("manifest.toml").is_file());

    let png = dir.path().join("view.png");
    let out = Command::new(exe)
        .args(["render", "--sequence", "1-2", "--size", "300", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(&png)
        .output()
        .expect("run tdfa render");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bytes = std::fs::read(&png).expect("png");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    // Errors are messages, not panics.
    let out = Command::new(exe)
        .args(["simulate", "--preset", "huge", "--out"])
        .arg(dir.path().join("x"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown preset"));
    let out = Command::new(exe)
        .args(["render", "--sequence", "7-7", "--dataset"])
        .arg(&data)
        .arg("--out")
        .arg(&png)
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("7-7"));

    // A training world of two towns, all of them training-only; --towns
    // is for that preset alone.
    let train = dir.path().join("train-world");
    let out = Command::new(exe)
        .args(["simulate", "--preset", "train", "--towns", "2", "--out"])
        .arg(&train)
        .output()
        .expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("6 sequences"));
    let manifest = std::fs::read_to_string(train.join("manifest.toml")).expect("manifest");
    let manifest: toml::Value = toml::from_str(&manifest).expect("a manifest");
    assert_eq!(
        manifest["train_only_scenarios"],
        toml::Value::Array(vec![1.into(), 2.into()])
    );
    assert_eq!(manifest["train"].as_array().map(Vec::len), Some(6));
    let out = Command::new(exe)
        .args(["simulate", "--preset", "demo", "--towns", "3", "--out"])
        .arg(dir.path().join("y"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("--towns is for --preset train or validation")
    );
}

#[test]
fn simulate_overrides_the_ego_clearance_and_writes_the_held_out_world() {
    let dir = tempfile::tempdir().expect("temp dir");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let simulate = |preset: &str, name: &str, extra: &[&str]| {
        let out_dir = dir.path().join(name);
        let out = Command::new(exe)
            .args(["simulate", "--preset", preset, "--out"])
            .arg(&out_dir)
            .args(extra)
            .output()
            .expect("run");
        (out, out_dir)
    };
    // The first sequence's scans of a run that must succeed.
    let scans = |(out, dir): (std::process::Output, std::path::PathBuf)| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::read(dir.join("sequences/1-1/scans.bin")).expect("scans")
    };
    let plain = scans(simulate("tiny", "plain", &[]));
    // The held-out world is another world: other scans.
    let held = scans(simulate("tiny", "held", &["--held-out"]));
    assert_ne!(plain, held);
    // The same seed as the held-out world's, without its changes: other
    // scans again (the appearance change and traffic are applied).
    let seed = (tiny_seed() + 1_000_003).to_string();
    let same_seed = scans(simulate("tiny", "seed", &["--seed", &seed]));
    assert_ne!(same_seed, held);
    // The clearance reaches the simulator: with the rule off, 1-1 of
    // the demo world (whose road users it hides near the ego's bumper,
    // d30f207) is other scans.
    assert_ne!(
        scans(simulate("demo", "demo", &[])),
        scans(simulate("demo", "demo-0", &["--ego-clearance-m", "0"]))
    );
    // A clearance is checked, and the error names its key.
    let (out, _) = simulate("tiny", "bad", &["--ego-clearance-m=-1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("traffic.ego_clearance_m"));
}

#[test]
fn a_closed_stdout_ends_a_command_quietly_after_its_work() {
    // `tdfa simulate ... | head -0`: a pipe whose reader is gone before
    // the first line (closed before the start, so no race with it).
    let closed_stdout = || {
        let (reader, writer) = std::io::pipe().expect("pipe");
        drop(reader);
        std::process::Stdio::from(writer)
    };
    let dir = tempfile::tempdir().expect("temp dir");
    let world = dir.path().join("world");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let runs: [Vec<&std::ffi::OsStr>; 2] = [
        vec![
            "simulate".as_ref(),
            "--preset".as_ref(),
            "tiny".as_ref(),
            "--out".as_ref(),
            world.as_os_str(),
        ],
        vec!["dataset".as_ref(), "check".as_ref(), world.as_os_str()],
    ];
    for args in runs {
        let out = Command::new(exe)
            .args(&args)
            .stdout(closed_stdout())
            .output()
            .expect("run");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    // The work was done: the world the first command wrote is whole.
    let (ok, _, err) = tdfa(&["dataset", "check", world.to_str().expect("utf-8")]);
    assert!(ok, "{err}");
}

/// The `tiny` preset's seed.
fn tiny_seed() -> u64 {
    tdfa::sim::SimConfig::preset("tiny").expect("tiny").seed
}

#[test]
fn train_then_eval_on_a_tiny_dataset_and_bad_inputs_are_errors_that_say_what() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("tiny");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let run = |args: &[&std::ffi::OsStr]| Command::new(exe).args(args).output().expect("run tdfa");
    let os = |s: &str| std::ffi::OsString::from(s);
    let out = run(&[
        &os("simulate"),
        &os("--preset"),
        &os("tiny"),
        &os("--out"),
        data.as_os_str(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cfg_path = small_config(dir.path());
    // `tiny` fits the learned whitening, so eval applies it.
    let config = std::fs::read_to_string(&cfg_path).expect("config");
    assert!(config.contains("fit = true"), "{config}");
    let runs = dir.path().join("run");
    let out = run(&[
        &os("train"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--config"),
        cfg_path.as_os_str(),
        &os("--out"),
        runs.as_os_str(),
        &os("--epochs"),
        &os("1"),
        &os("--steps-per-epoch"),
        &os("2"),
        &os("--no-validate"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("trained to step 2"));
    let log = std::fs::read_to_string(runs.join("train.jsonl")).expect("log");
    assert_eq!(log.lines().count(), 3, "two steps and an epoch");

    let out = run(&[
        &os("eval"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--run"),
        runs.as_os_str(),
        &os("--checkpoint"),
        &os("latest"),
        &os("--json"),
        &os("--misses"),
        dir.path().join("misses.jsonl").as_os_str(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    let sets: Vec<&str> = lines
        .iter()
        .map(|l| l["set"].as_str().expect("set"))
        .collect();
    assert_eq!(sets, ["1-2", "All"]);
    // The misses file holds each query that Recall@1 does not count, no
    // other: its count per set is the queries that Recall@1 leaves, and
    // each top-1 lies outside the positive radius (5 m).
    let misses: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join("misses.jsonl"))
        .expect("misses file")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    let stderr = String::from_utf8_lossy(&out.stderr);
    for l in &lines {
        let r1 = l["recall"]["1"].as_f64().expect("recall@1");
        assert!((0.0..=100.0).contains(&r1));
        let queries = l["queries"].as_u64().expect("queries");
        assert!(queries > 100);
        assert!(l["left_out"].is_u64() && l["max_f1"].is_f64());
        let set = l["set"].as_str().expect("set");
        let missed = misses.iter().filter(|m| m["set"] == set).count();
        let expected = (queries as f64 * (1.0 - r1 / 100.0)).round() as usize;
        assert_eq!(missed, expected, "{set}: {r1} of {queries}");
        assert!(
            stderr.contains(&format!("{set}: {missed} of {queries} queries missed, ")),
            "{stderr}"
        );
    }
    for m in &misses {
        assert_eq!(m["query"]["sequence"], "1-2", "{m}");
        assert_eq!(m["top1"]["sequence"], "1-1", "{m}");
        // One town: every top-1 has a distance, outside the radius.
        assert!(
            m["top1_distance_m"].as_f64().expect("distance") > 5.0,
            "{m}"
        );
        assert!(m["first_match_rank"].is_null() || m["first_match_rank"].as_u64() > Some(1));
        // The frame it should have found: a true match, within the
        // positive radius, in the database's sequence.
        assert_eq!(m["nearest_match"]["sequence"], "1-1", "{m}");
        let d = m["nearest_match_distance_m"].as_f64().expect("distance");
        assert!((0.0..=5.0).contains(&d), "{m}");
        for of in ["query", "top1", "nearest_match"] {
            assert!(m["static_points"][of].is_u64(), "{of}: {m}");
        }
    }
    assert!(
        stderr.contains("nearest true match with under a quarter of the query's static points"),
        "{stderr}"
    );
    for (flag, title) in [
        (None, "whitened"),
        (Some("--no-whitening"), "whitening left off"),
    ] {
        let mut args = vec![
            os("eval"),
            os("--dataset"),
            data.clone().into_os_string(),
            os("--run"),
            runs.clone().into_os_string(),
            os("--checkpoint"),
            os("latest"),
            os("--query-stride"),
            os("8"),
        ];
        args.extend(flag.map(os));
        let out = Command::new(exe).args(&args).output().expect("run tdfa");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && text.contains(&format!("latest, {title})")),
            "{text}"
        );
    }

    // `--validation` scores the validation split alone: an error where
    // the manifest has none, the towns of a validation world where it has.
    let (runs_s, val) = (
        runs.to_str().expect("a UTF-8 path"),
        dir.path().join("validation-world"),
    );
    let val_s = val.to_str().expect("a UTF-8 path");
    let eval_validation = |dataset: &str| {
        tdfa(&[
            "eval",
            "--validation",
            "--json",
            "--query-stride",
            "8",
            "--checkpoint",
            "latest",
            "--dataset",
            dataset,
            "--run",
            runs_s,
        ])
    };
    let (ok, _, stderr) = eval_validation(data.to_str().expect("a UTF-8 path"));
    assert!(!ok && stderr.contains("no validation split"), "{stderr}");
    let (ok, _, stderr) = tdfa(&[
        "simulate",
        "--preset",
        "validation",
        "--towns",
        "1",
        "--out",
        val_s,
    ]);
    assert!(ok, "{stderr}");
    let (ok, stdout, stderr) = eval_validation(val_s);
    assert!(ok, "{stderr}");
    let sets: Vec<String> = stdout
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
            v["set"].as_str().expect("set").to_string()
        })
        .collect();
    assert_eq!(sets, ["1-2", "All"]);

    // `tdfa whiten` saves a whitened copy under another name, never over
    // the original.
    let whiten = |extra: &[&str]| {
        Command::new(exe)
            .args(["whiten", "--checkpoint", "latest", "--dataset"])
            .arg(&data)
            .arg("--run")
            .arg(&runs)
            .args(extra)
            .output()
            .expect("run tdfa")
    };
    let out = whiten(&[]);
    assert!(
        out.status.success() && runs.join("latest-whitened.json").exists(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // It says how many frames the fit described: at most
    // `whitening.max_windows` of the training frames, here all of them.
    let said = String::from_utf8_lossy(&out.stdout);
    let counts: Vec<usize> = said
        .split(" on ")
        .nth(1)
        .and_then(|rest| rest.split(" training frames").next())
        .map(|s| s.split(" of its ").filter_map(|n| n.parse().ok()).collect())
        .unwrap_or_default();
    assert!(
        matches!(counts[..], [fitted, all] if fitted > 0 && fitted == all),
        "{said}"
    );
    let out = whiten(&["--as", "latest"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("would overwrite"));
    // With precise BatchNorm statistics first (on a few windows), under
    // its own name; no windows is an error.
    let out = whiten(&["--precise-bn", "8", "--as", "precise"]);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && runs.join("precise.json").exists(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        said.contains("recalibrated on 8 training windows"),
        "{said}"
    );
    assert!(
        !whiten(&["--precise-bn", "0", "--as", "none"])
            .status
            .success()
    );

    // `tdfa export` writes a checkpoint again without its moments:
    // smaller, scored the same; never over the `latest` a run resumes.
    let data_s = data.to_str().expect("a UTF-8 path");
    let (ok, said, stderr) = tdfa(&[
        "export",
        "--run",
        runs_s,
        "--checkpoint",
        "latest",
        "--as",
        "slim",
    ]);
    assert!(ok, "{stderr}");
    assert!(
        said.contains("exported `latest` (step 2)") && said.contains("whitening only"),
        "{said}"
    );
    let scored = |name: &str| {
        let (ok, out, err) = tdfa(&[
            "eval",
            "--dataset",
            data_s,
            "--run",
            runs_s,
            "--checkpoint",
            name,
            "--json",
            "--query-stride",
            "8",
        ]);
        assert!(ok, "{err}");
        out
    };
    assert_eq!(scored("slim"), scored("latest"));
    let (ok, _, stderr) = tdfa(&["export", "--run", runs_s, "--checkpoint", "latest"]);
    assert!(!ok);
    assert!(
        stderr.contains("would drop the optimiser moments"),
        "{stderr}"
    );

    // `tdfa inspect`: every DFA layer's points against the fresh ring,
    // within what Adam's two steps can move them (about lr a coordinate
    // a step), and the learning rates summed from the log.
    let (ok, said, stderr) = tdfa(&["inspect", "--run", runs_s, "--json"]);
    assert!(ok, "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&said).expect("one JSON object");
    assert_eq!(
        (r["checkpoint"].as_str(), r["step"].as_u64()),
        (Some("latest"), Some(2))
    );
    assert_eq!(r["initial_reach"].as_f64(), Some(0.5));
    let layers = r["layers"].as_array().expect("layers");
    let names: Vec<&str> = layers.iter().filter_map(|l| l["layer"].as_str()).collect();
    assert_eq!(
        names,
        [
            "stpdfa.dfa0.attention",
            "stpdfa.dfa1.attention",
            "stpdfa.dfa2.attention",
            "stpdfa.dfa3.attention"
        ]
    );
    let lr_sum = r["lr_sum"]["sum"].as_f64().expect("lr sum");
    assert_eq!(r["lr_sum"]["steps"].as_u64(), Some(2));
    let log_lrs: f64 = log
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["lr"].as_f64())
        .sum();
    assert!((lr_sum - log_lrs).abs() < 1e-12, "{lr_sum} {log_lrs}");
    let drift_max = r["drift_max"].as_f64().expect("drift");
    assert!(
        drift_max > 0.0 && drift_max <= 1.5 * std::f64::consts::SQRT_2 * lr_sum,
        "{drift_max} against the learning rates' sum {lr_sum}"
    );
    let points: Vec<&serde_json::Value> = layers.iter().map(|l| &l["points"]).collect();
    assert!(
        points
            .iter()
            .all(|l| l.as_array().map(Vec::len) == Some(16))
    );
    // Head 0 looks along +row, its points at 1/4 .. 4/4 of the reach.
    let p3 = &points[0][3];
    assert_eq!(
        (p3["head"].as_u64(), p3["point"].as_u64()),
        (Some(0), Some(3))
    );
    assert_eq!(p3["initial"][0].as_f64(), Some(0.5));
    let (ok, table, _) = tdfa(&["inspect", "--run", runs_s]);
    assert!(
        ok && table.contains("| stpdfa.dfa3.attention |") && table.contains("| all 64 points |"),
        "{table}"
    );
    let (ok, _, stderr) = tdfa(&["inspect", "--run", runs_s, "--checkpoint", "nine"]);
    assert!(!ok && stderr.contains("`nine`"), "{stderr}");

    // Descriptors of a sequence, a map of it, and the other looked up in it.
    let desc = dir.path().join("1-1.safetensors");
    let ok = |out: &std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let said = ok(&run(&[
        &os("describe"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--run"),
        runs.as_os_str(),
        &os("--sequence"),
        &os("1-1"),
        &os("--out"),
        desc.as_os_str(),
    ]));
    let bytes = std::fs::read(&desc).expect("descriptors");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let d = st.tensor("descriptors").expect("descriptors");
    let n = d.shape()[0];
    assert_eq!(d.shape(), [n, 256]);
    assert!(said.contains(&format!("{n} descriptors")), "{said}");
    assert_eq!(st.tensor("position").expect("position").shape(), [n, 3]);
    let map_dir = dir.path().join("map");
    ok(&run(&[
        &os("map"),
        &os("build"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--run"),
        runs.as_os_str(),
        &os("--sequence"),
        &os("1-1"),
        &os("--out"),
        map_dir.as_os_str(),
    ]));
    let lines = ok(&run(&[
        &os("map"),
        &os("query"),
        &os("--map"),
        map_dir.as_os_str(),
        &os("--dataset"),
        data.as_os_str(),
        &os("--sequence"),
        &os("1-2"),
        &os("--top"),
        &os("3"),
        &os("--json"),
    ]));
    let lines: Vec<serde_json::Value> = lines
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert!(lines.len() > 100);
    for l in &lines {
        assert_eq!(l["sequence"], "1-2");
        let m = l["matches"].as_array().expect("matches");
        assert_eq!(m.len(), 3);
        assert!(
            m.iter()
                .all(|m| m["sequence"] == "1-1" && m["distance"].as_f64().is_some())
        );
    }
    verified_map_query_writes_closures_and_a_g2o_graph(&data, &runs, dir.path());
    // A map whose index file is cut short is an error naming it.
    let index = map_dir.join("index.tdfaidx");
    let full = std::fs::read(&index).expect("index");
    std::fs::write(&index, &full[..full.len() / 2]).expect("write");
    let out = run(&[
        &os("map"),
        &os("query"),
        &os("--map"),
        map_dir.as_os_str(),
        &os("--dataset"),
        data.as_os_str(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("index.tdfaidx"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    // An unknown sequence.
    let out = run(&[
        &os("describe"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--run"),
        runs.as_os_str(),
        &os("--sequence"),
        &os("9-9"),
        &os("--out"),
        desc.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no sequence `9-9`"));

    // Bad inputs: an error naming the problem, a non-zero exit.
    // A config with an unknown key, and one with a wrong type.
    let bad_cfg = dir.path().join("bad.toml");
    for (text, says) in [
        (
            config.replace("frames = 3", "frames = 3\nframez = 2"),
            "framez",
        ),
        (config.replace("frames = 3", "frames = \"three\""), "frames"),
    ] {
        std::fs::write(&bad_cfg, text).expect("write");
        let out = run(&[
            &os("train"),
            &os("--dataset"),
            data.as_os_str(),
            &os("--config"),
            bad_cfg.as_os_str(),
            &os("--out"),
            dir.path().join("r2").as_os_str(),
        ]);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says) && err.contains("bad.toml"), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    }
    // A simulation preset that does not exist.
    let out = run(&[
        &os("simulate"),
        &os("--preset"),
        &os("huge"),
        &os("--out"),
        dir.path().join("s").as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown preset `huge`"));
    let out = run(&[
        &os("eval"),
        &os("--dataset"),
        dir.path().join("nowhere").as_os_str(),
        &os("--run"),
        runs.as_os_str(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nowhere"));
    // A corrupt checkpoint.
    let sidecar = runs.join("latest.json");
    std::fs::write(&sidecar, "{ not json").expect("write");
    let out = run(&[
        &os("eval"),
        &os("--dataset"),
        data.as_os_str(),
        &os("--run"),
        runs.as_os_str(),
        &os("--checkpoint"),
        &os("latest"),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("latest.json"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
}

/// `map build --verify` and `map query --verify --json --g2o --odometry`
/// on the tiny world with a (barely) trained run: the closures' fields,
/// the g2o file's lines, and the file loaded and optimised by GTSAM when a
/// Python with it is at hand (`TDFA_PYTHON`, else `python3`; `.ci/run`
/// installs it), skipped with a message otherwise.
fn verified_map_query_writes_closures_and_a_g2o_graph(
    data: &std::path::Path,
    runs: &std::path::Path,
    dir: &std::path::Path,
) {
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let run = |args: &[&std::ffi::OsStr]| Command::new(exe).args(args).output().expect("run tdfa");
    let os = |s: &str| std::ffi::OsString::from(s);
    let map_dir = dir.join("vmap");
    let build = |extra: &[&str]| {
        let mut args = vec![
            os("map"),
            os("build"),
            os("--dataset"),
            data.as_os_str().to_owned(),
            os("--run"),
            runs.as_os_str().to_owned(),
            os("--sequence"),
            os("1-1"),
            os("--out"),
            map_dir.as_os_str().to_owned(),
            os("--verify"),
        ];
        args.extend(extra.iter().map(|a| os(a)));
        let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        run(&refs)
    };
    // The tiny world trains on 1-1 alone: nothing to calibrate on.
    let out = build(&[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("give --min-score"), "{err}");
    let out = build(&["--min-score", "0"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(map_dir.join("points.safetensors").is_file());
    let g2o = dir.join("closures.g2o");
    let out = run(&[
        &os("map"),
        &os("query"),
        &os("--map"),
        map_dir.as_os_str(),
        &os("--dataset"),
        data.as_os_str(),
        &os("--sequence"),
        &os("1-2"),
        &os("--verify"),
        &os("--json"),
        &os("--g2o"),
        g2o.as_os_str(),
        &os("--odometry"),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let jsonl = dir.join("closures.jsonl");
    std::fs::write(&jsonl, &out.stdout).expect("write");
    let mut accepted = 0;
    for (k, l) in String::from_utf8_lossy(&out.stdout).lines().enumerate() {
        let l: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
        assert_eq!(l["scan"], k);
        let closures = l["closures"].as_array().expect("closures");
        // The first two scans have no window of their own.
        assert_eq!(closures.is_empty(), k < 2, "scan {k}");
        for c in closures {
            let p = &c["relative_pose"];
            for key in ["x", "y", "z", "yaw", "roll", "pitch"] {
                assert!(p[key].as_f64().is_some(), "{c}");
            }
            assert!(c["entry"].as_u64().is_some() && c["information"].is_array());
            if c["accepted"] == true {
                accepted += 1;
                assert!(c["rejection"].is_null());
            } else {
                assert!(c["rejection"].is_string(), "{c}");
            }
        }
    }
    // The closures drawn over the traversal, counted as they were read.
    let png = dir.join("closures.png");
    let render = |file: &std::path::Path| {
        run(&[
            &os("render"),
            &os("--dataset"),
            data.as_os_str(),
            &os("--sequence"),
            &os("1-2"),
            &os("--closures"),
            file.as_os_str(),
            &os("--out"),
            png.as_os_str(),
            &os("--size"),
            &os("400"),
        ])
    };
    let out = render(&jsonl);
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(std::fs::metadata(&png).expect("png").len() > 1000);
    let lines = std::fs::read_to_string(&jsonl)
        .expect("jsonl")
        .lines()
        .count();
    assert!(said.contains(&format!("{lines} queries of 1-2")), "{said}");
    // A file that is not the query's output: one line naming it.
    let bad = dir.join("bad.jsonl");
    std::fs::write(&bad, "{\"closures\": []}\nnot json\n").expect("write");
    let out = render(&bad);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.jsonl line 2"), "{err}");
    let text = std::fs::read_to_string(&g2o).expect("g2o");
    let edges = text.lines().filter(|l| l.starts_with("EDGE_SE2 ")).count();
    let vertices = text
        .lines()
        .filter(|l| l.starts_with("VERTEX_SE2 "))
        .count();
    // Every place and query scan, and the odometry between them.
    assert_eq!(text.lines().count(), edges + vertices);
    assert!(
        edges >= accepted + vertices - 2,
        "{edges} edges, {vertices} vertices"
    );
    assert!(
        text.lines()
            .filter(|l| l.starts_with("EDGE_SE2 "))
            .all(|l| l.split_whitespace().count() == 12)
    );
    let python = std::env::var("TDFA_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_gtsam = Command::new(&python)
        .args(["-c", "import gtsam"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_gtsam {
        eprintln!("skipping the GTSAM check: `{python}` has no gtsam (set TDFA_PYTHON)");
        return;
    }
    let script = r#"
import sys, gtsam
graph, initial = gtsam.readG2o(sys.argv[1], False)
keys = sorted(initial.keys())
graph.add(gtsam.PriorFactorPose2(keys[0], initial.atPose2(keys[0]),
          gtsam.noiseModel.Diagonal.Sigmas([1e-3, 1e-3, 1e-4])))
for k in keys:
    graph.add(gtsam.PriorFactorPose2(k, initial.atPose2(k),
              gtsam.noiseModel.Diagonal.Sigmas([100.0, 100.0, 10.0])))
before = graph.error(initial)
result = gtsam.LevenbergMarquardtOptimizer(graph, initial).optimize()
print(graph.size(), initial.size(), before, graph.error(result))
"#;
    let out = Command::new(&python)
        .args(["-c", script])
        .arg(&g2o)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let said = String::from_utf8_lossy(&out.stdout);
    let v: Vec<f64> = said
        .split_whitespace()
        .map(|x| x.parse().expect("a number"))
        .collect();
    eprintln!("GTSAM: {said}");
    // Every edge and two priors a vertex read back, and the optimiser
    // did not make it worse.
    assert_eq!(v[0] as usize, edges + 1 + vertices);
    assert_eq!(v[1] as usize, vertices);
    assert!(v[3].is_finite() && v[3] <= v[2] + 1e-6, "{said}");
}

/// `configs/tiny.toml` on half the range, so that a test is quick.
fn small_config(dir: &std::path::Path) -> std::path::PathBuf {
    let config = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../configs/tiny.toml"
    ))
    .expect("configs/tiny.toml")
    .replace("x_range_m = [0.0, 69.12]", "x_range_m = [0.0, 34.56]")
    .replace("y_range_m = [-39.68, 39.68]", "y_range_m = [-19.84, 19.84]");
    let path = dir.join("small.toml");
    std::fs::write(&path, &config).expect("write config");
    path
}

#[test]
fn demo_on_the_tiny_world_writes_a_summary_per_method_and_reuses_its_folder() {
    let dir = tempfile::tempdir().expect("temp dir");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let model = small_config(dir.path());
    let out_dir = dir.path().join("demo");
    let shipped = dir.path().join("shipped");
    let demo_with = |world: &str, shipped: &Path| {
        Command::new(exe)
            .args([
                "demo",
                "--world",
                world,
                "--epochs",
                "1",
                "--steps-per-epoch",
                "1",
            ])
            .args(["--query-stride", "8", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(&out_dir)
            .arg("--shipped")
            .arg(shipped)
            .output()
            .expect("run tdfa")
    };
    let demo = |world: &str| demo_with(world, &shipped);
    let out = demo("tiny");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("world: simulated `tiny`"), "{stdout}");
    // No shipped model in that folder: said, and left out.
    assert!(
        stdout.contains("shipped model: no `best` checkpoint"),
        "{stdout}"
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    let methods: Vec<&str> = summary
        .as_array()
        .expect("an array")
        .iter()
        .map(|m| m["method"].as_str().expect("method"))
        .collect();
    assert_eq!(
        methods,
        ["TDFANet (small)", "plain TDFANet (small)", "ScanContext"]
    );
    let queries: Vec<u64> = summary
        .as_array()
        .expect("an array")
        .iter()
        .map(|m| {
            for n in ["1", "5", "10"] {
                let r = m["recall"][n].as_f64().expect("recall");
                assert!((0.0..=100.0).contains(&r), "{m}");
            }
            m["queries"].as_u64().expect("queries")
        })
        .collect();
    assert!(
        queries[0] > 10 && queries.iter().all(|&q| q == queries[0]),
        "same queries: {queries:?}"
    );
    let report = std::fs::read_to_string(out_dir.join("report.md")).expect("report.md");
    assert!(report.contains("| ScanContext |"), "{report}");
    for f in [
        "tdfanet-small.json",
        "plain-tdfanet-small.json",
        "scancontext.json",
    ] {
        assert!(out_dir.join("reports").join(f).exists(), "{f}");
    }

    // Again: the world and the checkpoints are reused, nothing retrains.
    let out = demo("tiny");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("world: reusing"), "{stdout}");
    assert!(stdout.contains("1 steps (0 in this run)"), "{stdout}");

    // A run folder with a `best` checkpoint is scored as the shipped
    // model, its row first and named so.
    let run = out_dir.join("runs/tdfanet");
    std::fs::create_dir_all(&shipped).expect("mkdir");
    for entry in std::fs::read_dir(&run).expect("run folder") {
        let path = entry.expect("entry").path();
        let name = path
            .file_name()
            .expect("name")
            .to_string_lossy()
            .to_string();
        if name.starts_with("latest") {
            std::fs::copy(&path, shipped.join(&name)).expect("copy");
        }
    }
    std::fs::copy(run.join("latest.json"), shipped.join("best.json")).expect("copy");
    let out = demo("tiny");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    let first = summary[0]["method"].as_str().expect("method");
    assert_eq!(first, "TDFANet shipped (step 1)", "{summary}");
    assert_eq!(summary.as_array().expect("array").len(), 4);
    // A `best` that is there but does not read is an error, not a row
    // left out as if there were none.
    let bad = dir.path().join("bad-shipped");
    std::fs::create_dir_all(&bad).expect("mkdir");
    std::fs::write(bad.join("best.json"), "{").expect("write");
    let out = demo_with("tiny", &bad);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("reading the shipped model") && stderr.contains("best.json"),
        "{stderr}"
    );

    // Another world in the same folder, an unknown world: one-line errors.
    for (world, says) in [
        ("demo", "holds the `tiny` world"),
        ("atlantis", "unknown world"),
    ] {
        let other = Command::new(exe)
            .args(["demo", "--world", world, "--out"])
            .arg(if world == "demo" {
                out_dir.clone()
            } else {
                dir.path().join("x")
            })
            .output()
            .expect("run tdfa");
        assert!(!other.status.success());
        let err = String::from_utf8_lossy(&other.stderr);
        assert!(err.contains(says), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    }
}

#[test]
fn ego_velocity_prints_a_json_line_per_scan_and_bad_files_are_one_line_errors() {
    let dir = tempfile::tempdir().expect("temp dir");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let data = dir.path().join("tiny");
    let out = Command::new(exe)
        .args(["simulate", "--preset", "tiny", "--out"])
        .arg(&data)
        .output()
        .expect("run tdfa");
    assert!(out.status.success());
    let out = Command::new(exe)
        .args(["ego-velocity", "--json", "--sequence", "1-1", "--dataset"])
        .arg(&data)
        .output()
        .expect("run tdfa");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert!(lines.len() > 100);
    let ok: Vec<&serde_json::Value> = lines.iter().filter(|l| l["status"] == "ok").collect();
    assert!(ok.len() * 10 > lines.len() * 9, "most scans estimate");
    for l in &ok {
        // The simulated car drives forward at town speeds.
        let vx = l["vx"].as_f64().expect("vx");
        assert!(vx > 0.5 && vx < 25.0, "{l}");
        assert!(l["inliers"].as_u64() <= l["points"].as_u64());
        assert!(l["timestamp"].is_f64() && l["file"].as_str().expect("file").starts_with("1-1/"));
        assert_eq!(l["angle_noise_compensated"], false);
    }

    // With the sensor's angle noise the refit corrects for it; a malformed
    // flag is a one-line error.
    let out = Command::new(exe)
        .args(["ego-velocity", "--json", "--sequence", "1-1"])
        .args(["--angle-noise-deg", "1,2", "--dataset"])
        .arg(&data)
        .output()
        .expect("run tdfa");
    assert!(out.status.success());
    let corrected: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(corrected.len(), lines.len());
    let compensated = corrected
        .iter()
        .filter(|l| l["angle_noise_compensated"] == true)
        .count();
    assert!(compensated * 10 > corrected.len() * 9, "{compensated}");

    // Smoothed over the sequence, the velocities are nearer the simulator's
    // ground truth than each scan's own.
    let out = Command::new(exe)
        .args(["ego-velocity", "--json", "--sequence", "1-1"])
        .args(["--angle-noise-deg", "1,2", "--smooth", "--dataset"])
        .arg(&data)
        .output()
        .expect("run tdfa");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("1-1: smoothed"), "{stderr}");
    let smoothed: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(smoothed.len(), lines.len());
    let truth = tdfa::data::Dataset::open(&data)
        .and_then(|d| d.read_sequence("1-1"))
        .expect("read 1-1")
        .ego_velocity
        .expect("the simulator writes the ground truth");
    let (mut raw, mut track, mut n) = (0.0, 0.0, 0);
    for (l, t) in smoothed.iter().zip(&truth) {
        let s = &l["smoothed"];
        let event = s["event"].as_str().expect("every scan is tracked");
        assert!(
            ["started", "fused", "rejected", "predicted"].contains(&event),
            "{l}"
        );
        assert_eq!(s["std"].as_array().map(Vec::len), Some(3), "{l}");
        let err = |o: &serde_json::Value| {
            let v = ["vx", "vy", "vz"].map(|k| o[k].as_f64());
            v.iter()
                .zip(t)
                .map(|(a, b)| a.map(|a| (a - b).powi(2)))
                .sum::<Option<f64>>()
        };
        if let (Some(r), Some(s)) = (err(l), err(s)) {
            raw += r;
            track += s;
            n += 1;
        }
    }
    let (raw, track) = ((raw / n as f64).sqrt(), (track / n as f64).sqrt());
    assert!(n * 10 > smoothed.len() * 9, "{n} scans estimated");
    assert!(
        track < 0.8 * raw,
        "RMS error smoothed {track}, per scan {raw}"
    );
    // A real View-of-Delft scan when the shared data is there.
    // `../shared/data/real` beside the repository, or `$TDFA_REAL_DATA`.
    let real = std::env::var_os("TDFA_REAL_DATA").map_or_else(
        || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/real"),
        std::path::PathBuf::from,
    );
    let vod = real.join("vod-example/radar/training/velodyne/00549.bin");
    if vod.exists() {
        let out = Command::new(exe)
            .args(["ego-velocity", "--format", "vod", "--json"])
            .arg(&vod)
            .output()
            .expect("run tdfa");
        let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
        // The ground truth from v_r - v_r_compensated is [1.919, 0.030, -0.021].
        assert!(
            (line["vx"].as_f64().expect("vx") - 1.919).abs() < 0.05,
            "{line}"
        );
        assert_eq!(line["status"], "ok");
    } else {
        eprintln!(
            "skipping the View-of-Delft scan: {} is absent",
            vod.display()
        );
    }
    // An aiMotive frame in its sequence folder: the calibration gives the
    // radar no elevation field of view, so the fit is planar at about
    // 30 m/s forward with vz exactly 0.
    let aim = real.join("aimotive-highway-night/sensor/radar/F_LRR_C/F_LRR_C_0033643.json");
    if aim.exists() {
        let out = Command::new(exe)
            .args(["ego-velocity", "--format", "aimotive", "--json"])
            .arg(&aim)
            .output()
            .expect("run tdfa");
        let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
        assert_eq!(line["status"], "planar", "{line}");
        assert!(
            (line["vx"].as_f64().expect("vx") - 30.0).abs() < 1.0,
            "{line}"
        );
        assert_eq!(line["vz"].as_f64(), Some(0.0), "{line}");
    }

    // A missing file, a file of the wrong format, an unknown format, a
    // malformed or out-of-range angle noise.
    let short = dir.path().join("short.bin");
    std::fs::write(&short, [0u8; 30]).expect("write");
    let data = data.to_str().expect("utf-8");
    let noise = |v| {
        vec![
            "--sequence",
            "1-1",
            "--dataset",
            data,
            "--angle-noise-deg",
            v,
        ]
    };
    for (args, says) in [
        (vec!["--format", "vod", "missing.bin"], "missing.bin"),
        (
            vec!["--format", "vod", short.to_str().expect("utf-8")],
            "short.bin",
        ),
        (vec!["--format", "kitti", "x.bin"], "unknown format"),
        (vec![], "give radar files"),
        (noise("1"), "angle"),
        (noise("1,x"), "angle"),
        (noise("1,100"), "angle"),
        (
            vec!["--smooth", "--format", "vod", "x.bin"],
            "--smooth needs timed sequences",
        ),
        (
            vec!["--smooth", "--accel-std", "3,1", "--dataset", data],
            "--accel-std",
        ),
        (
            vec!["--smooth", "--accel-std", "3,1,-1", "--dataset", data],
            "--accel-std",
        ),
    ] {
        let out = Command::new(exe)
            .arg("ego-velocity")
            .args(&args)
            .output()
            .expect("run tdfa");
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(says), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    }
}

#[test]
fn the_experiments_train_and_score_every_variant_of_both_tables() {
    let dir = tempfile::tempdir().expect("temp dir");
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let model = small_config(dir.path());
    for (name, methods) in [
        (
            "ablation",
            &[
                "TDFANet (plain)",
                "TDFANet-DPR",
                "TDFANet-DPR-FA",
                "TDFANet-DPR-FA-TSP",
                "TDFANet-DPR-FA-TSP-DA",
            ][..],
        ),
        (
            "baselines",
            &[
                "TDFANet shipped (step 1)",
                "ScanContext",
                "MinkLoc3D (small)",
                "AutoPlace* (small)",
                "SeqOT* (small)",
                "TDFANet, one scan (small)",
                "plain sequential (small)",
                "TDFANet (small)",
            ][..],
        ),
    ] {
        // Both tables in one folder: the second reuses the world and the
        // plain and full runs, and each keeps its own report.
        let out_dir = dir.path().join("tables");
        // Table I also scores a shipped model (here the ablation's full
        // run as a `best`) first; the ablation does not.
        let shipped = dir.path().join("shipped");
        if name == "baselines" {
            let run = out_dir.join("runs/tdfanet");
            std::fs::create_dir_all(&shipped).expect("mkdir");
            for entry in std::fs::read_dir(&run).expect("run folder") {
                let path = entry.expect("entry").path();
                let file = path.file_name().expect("name").to_owned();
                if file.to_string_lossy().starts_with("latest") {
                    std::fs::copy(&path, shipped.join(&file)).expect("copy");
                }
            }
            std::fs::copy(run.join("latest.json"), shipped.join("best.json")).expect("copy");
        }
        let out = Command::new(exe)
            .args(["experiment", name, "--world", "tiny", "--epochs", "1"])
            .args(["--steps-per-epoch", "1", "--query-stride", "16", "--model"])
            .arg(&model)
            .arg("--out")
            .arg(&out_dir)
            .arg("--shipped")
            .arg(&shipped)
            .args(if name == "baselines" {
                &["--held-out"][..]
            } else {
                &[]
            })
            .output()
            .expect("run tdfa");
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report_dir = out_dir.join(name);
        let summary: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(report_dir.join("summary.json")).expect("summary.json"),
        )
        .expect("JSON");
        let got: Vec<&str> = summary
            .as_array()
            .expect("an array")
            .iter()
            .map(|m| m["method"].as_str().expect("method"))
            .collect();
        assert_eq!(got, methods, "{name}");
        let report = std::fs::read_to_string(report_dir.join("report.md")).expect("report.md");
        assert!(report.starts_with(&format!("# tdfa {name}")), "{report}");
        assert!(report.contains("| 1-2 |"), "per sequence: {report}");
        if name == "baselines" {
            // The held-out world: the same methods, scored again.
            let held: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(report_dir.join("held-out/summary.json"))
                    .expect("held-out/summary.json"),
            )
            .expect("JSON");
            assert_eq!(held.as_array().expect("an array").len(), methods.len());
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(stdout.contains("on the held-out world"), "{stdout}");
            // The tiny world has no validation split to pick AutoPlace*'s
            // re-ranking weight on, so that row is left out, and says so.
            assert!(
                stdout.contains("AutoPlace* (small) + RCS re-ranking: the dataset has no validation split to pick alpha on: skipped"),
                "{stdout}"
            );
            // The full model was trained by the ablation, and continued
            // (no step left to take), not trained again.
            assert!(
                stdout.contains("TDFANet (small): 1 steps (0 in this run)"),
                "{stdout}"
            );
            assert!(
                out_dir.join("ablation/report.md").exists(),
                "the ablation's report is kept"
            );
        }
    }
    // Another recipe on the same world: its runs and its report beside
    // the paper recipe's, trained afresh (not continued from those).
    let out_dir = dir.path().join("tables");
    let out = Command::new(exe)
        .args([
            "experiment",
            "baselines",
            "--world",
            "tiny",
            "--epochs",
            "1",
        ])
        .args(["--steps-per-epoch", "1", "--query-stride", "16", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(&out_dir)
        .arg("--shipped")
        .arg(dir.path().join("none"))
        .args(["--loss", "in-batch", "--places", "2"])
        .output()
        .expect("run tdfa");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "in-batch: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("TDFANet (small): 1 steps (1 in this run)"),
        "{stdout}"
    );
    let recipe = "in-batch-p2-t0.1";
    for slug in ["autoplace", "single", "plain", "tdfanet"] {
        let run = out_dir.join("runs").join(recipe).join(slug);
        assert!(run.join("latest.json").is_file(), "{}", run.display());
    }
    let report = std::fs::read_to_string(out_dir.join(format!("baselines-{recipe}/report.md")))
        .expect("the recipe's report.md");
    assert!(report.contains(&format!("recipe `{recipe}`")), "{report}");
    let paper = std::fs::read_to_string(out_dir.join("baselines/report.md")).expect("report.md");
    assert!(paper.contains("recipe `paper"), "{paper}");
    let out = Command::new(exe)
        .args(["experiment", "table3"])
        .output()
        .expect("run tdfa");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown experiment `table3`"));
}

#[test]
fn eval_with_an_experiments_seed_scores_its_runs_as_the_experiment_did() {
    // An experiment at seed 3 scores its runs with seed 3's front end
    // (the RANSAC draws); `tdfa eval --seed 3` on the same run gives the
    // same figures, so a table's row can be checked from its checkpoint.
    let dir = tempfile::tempdir().expect("temp dir");
    let model = small_config(dir.path());
    let out_dir = dir.path().join("tables");
    let s = |p: &std::path::Path| p.to_str().expect("utf-8").to_string();
    let (ok, _, err) = tdfa(&[
        "experiment",
        "ablation",
        "--world",
        "tiny",
        "--epochs",
        "1",
        "--steps-per-epoch",
        "1",
        "--query-stride",
        "16",
        "--seed",
        "3",
        "--model",
        &s(&model),
        "--out",
        &s(&out_dir),
    ]);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("ablation/reports/tdfanet-dpr.json"))
            .expect("the -DPR row's report"),
    )
    .expect("JSON");
    let want: Vec<(String, [f64; 3])> = report["sets"]
        .as_array()
        .expect("sets")
        .iter()
        .map(|set| {
            let r = &set["evaluation"]["recall"];
            let at = |n: usize| r[n - 1].as_f64().expect("recall");
            (
                set["name"].as_str().expect("name").to_string(),
                [at(1), at(5), at(10)],
            )
        })
        .collect();
    assert!(want.len() >= 2, "{report}");
    let (dataset, run) = (s(&out_dir.join("dataset")), s(&out_dir.join("runs/dpr")));
    let eval_args = |extra: &[&'static str]| {
        let mut args = vec!["eval", "--dataset", &dataset, "--run", &run];
        args.extend(["--checkpoint", "latest", "--query-stride", "16", "--json"]);
        args.extend(extra);
        args
    };
    let (ok, stdout, err) = tdfa(&eval_args(&["--seed", "3"]));
    assert!(ok, "{err}");
    let sets = |stdout: &str| -> Vec<(String, [f64; 3])> {
        stdout
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).expect("a JSON line");
                let at = |n: &str| v["recall"][n].as_f64().expect("recall");
                (
                    v["set"].as_str().expect("set").to_string(),
                    [at("1"), at("5"), at("10")],
                )
            })
            .collect()
    };
    assert_eq!(sets(&stdout), want);
    // The draws matter on this world (71.4 against 78.6 R@1 when this
    // test was written), so the equality above is the seed's doing.
    let (ok, stdout, err) = tdfa(&eval_args(&[]));
    assert!(ok, "{err}");
    assert_ne!(sets(&stdout), want, "seed 0 scored as seed 3 did");
}

#[test]
fn a_bench_case_prints_its_median_and_peak_memory() {
    let exe = env!("CARGO_BIN_EXE_tdfa");
    let out = Command::new(exe)
        .args([
            "bench",
            "--case",
            "inference",
            "--preset",
            "tiny",
            "--runs",
            "1",
        ])
        .output()
        .expect("run tdfa");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["case"], "inference");
    assert!(line["median_ms"].as_f64().expect("median") > 0.0);
    assert!(line["peak_rss_bytes"].as_u64().expect("peak RSS") > 1 << 20);
    // TDFANet `tiny`'s trainable parameters (docs/benchmarks.md).
    assert_eq!(line["parameters"], 664_689);
    let out = Command::new(exe)
        .args([
            "bench",
            "--case",
            "streaming-cached",
            "--preset",
            "tiny",
            "--runs",
            "2",
        ])
        .output()
        .expect("run tdfa");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON line");
    assert_eq!(line["case"], "streaming-cached");
    // Table I's peers have their cases too.
    for preset in ["minkloc3d-tiny", "autoplace-tiny", "seqot-tiny"] {
        let (ok, out, err) = tdfa(&[
            "bench",
            "--case",
            "inference",
            "--preset",
            preset,
            "--runs",
            "1",
        ]);
        assert!(ok, "{err}");
        let line: serde_json::Value = serde_json::from_str(&out).expect("one JSON line");
        assert_eq!(line["preset"], preset);
        assert!(line["parameters"].as_u64().expect("parameters") > 10_000);
    }
    let out = Command::new(exe)
        .args(["bench", "--case", "juggling", "--preset", "tiny"])
        .output()
        .expect("run tdfa");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown case `juggling`"));
}

/// The facade issue's check, gated: `TDFA_GATED_DEMO=1 cargo test
/// --release -p tdfa-cli --test cli gated` runs the README's `tdfa demo`
/// (the `demo` world, `tiny` with its default training) and asserts that
/// TDFANet's All Recall@1 is above ScanContext's on the same queries.
/// About 4 minutes on 2 cores alone (docs/results.md). `TDFA_GATED_DEMO_OUT`
/// names the output folder to keep (a temporary one otherwise).
#[test]
fn gated_tdfanet_beats_scancontext_in_the_demo() {
    if std::env::var_os("TDFA_GATED_DEMO").is_none() {
        eprintln!("skipped: set TDFA_GATED_DEMO=1 to run the demo and compare with ScanContext");
        return;
    }
    let tmp = tempfile::tempdir().expect("temp dir");
    let out_dir =
        std::env::var_os("TDFA_GATED_DEMO_OUT").map_or_else(|| tmp.path().join("demo"), Into::into);
    let out = Command::new(env!("CARGO_BIN_EXE_tdfa"))
        .arg("demo")
        .arg("--out")
        .arg(&out_dir)
        .output()
        .expect("run tdfa demo");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("JSON");
    let recall_of = |method: &str| {
        let m = summary
            .as_array()
            .expect("an array")
            .iter()
            .find(|m| m["method"] == method)
            .unwrap_or_else(|| panic!("no {method} in {summary}"));
        (
            m["recall"]["1"].as_f64().expect("recall"),
            m["queries"].as_u64().expect("queries"),
        )
    };
    let (tdfanet, queries) = recall_of("TDFANet (tiny)");
    let (scancontext, sc_queries) = recall_of("ScanContext");
    assert_eq!(queries, sc_queries, "the same queries");
    assert!(
        tdfanet > scancontext,
        "TDFANet {tdfanet} against ScanContext {scancontext} All Recall@1\n{stdout}"
    );
}

/// Runs `tdfa ARGS`; (success, stdout, stderr).
fn tdfa(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tdfa"))
        .args(args)
        .output()
        .expect("run tdfa");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn dataset_check_prints_the_demo_table_and_fails_on_a_query_without_a_database() {
    let dir = tempfile::tempdir().expect("temp dir");
    let demo = dir.path().join("demo");
    let demo = demo.to_str().expect("utf-8");
    let (ok, _, err) = tdfa(&["simulate", "--preset", "demo", "--out", demo]);
    assert!(ok, "{err}");
    let (ok, out, err) = tdfa(&["dataset", "check", demo]);
    assert!(ok, "{out}{err}");
    assert!(out.contains("| sequence | role | scans |"), "{out}");
    assert!(out.contains("| 1-1 | database | 406 |"), "{out}");
    assert!(out.contains("| 4-2 | train, train-only |"), "{out}");
    // Every demo query sequence has its queries within 5 m of a database scan.
    assert!(
        out.contains("| 1-2 | test query | 339 |") && out.contains("339 of 339 |"),
        "{out}"
    );
    // The validation town and the reversed traversals have their roles,
    // and the check has nothing to say of their directions.
    assert!(out.contains("| 5-2 | validation query |"), "{out}");
    assert!(out.contains("| 2-3 | reverse query |"), "{out}");
    assert!(!out.contains("no validation split"), "{out}");
    assert!(!out.contains("face the other way"), "{out}");

    // The alignment check: 1-1's oldest frames lined up to a small part of
    // the unaligned misplacement, in text and JSON.
    let (ok, out, err) = tdfa(&["dataset", "alignment", demo, "--sequence", "1-1"]);
    assert!(ok, "{out}{err}");
    assert!(
        out.starts_with("1-1: 404 windows (0 skipped), the oldest frame 2 scans back"),
        "{out}"
    );
    assert!(out.contains("  all (404 windows): unaligned "), "{out}");
    let (ok, out, err) = tdfa(&["dataset", "alignment", demo, "--sequence", "1-1", "--json"]);
    assert!(ok, "{out}{err}");
    let check: serde_json::Value = serde_json::from_str(out.trim()).expect("one JSON line");
    let median = |p: &str| check["all"][p]["median_m"].as_f64().expect("a median");
    assert!(median("aligned") < 0.1 * median("unaligned"), "{check}");
    let (ok, _, err) = tdfa(&["dataset", "alignment", demo, "--sequence", "9-9"]);
    assert!(!ok && err.contains("9-9"), "{err}");

    // A merge of a dataset with a folder that is none names it.
    let (ok, out, err) = tdfa(&[
        "dataset",
        "merge",
        dir.path().join("merged").to_str().expect("utf-8"),
        demo,
        dir.path().join("absent").to_str().expect("utf-8"),
    ]);
    assert!(!ok && err.contains("absent"), "{out}{err}");

    // A query sequence without its database: town 3's second traversal alone.
    let ds = tdfa::data::Dataset::open(demo).expect("demo");
    let mut m = ds.manifest().clone();
    m.train.clear();
    m.train_only_scenarios.clear();
    m.validation.clear();
    m.reverse.clear();
    let broken = dir.path().join("broken");
    let seq = ds.read_sequence("3-2").expect("3-2");
    tdfa::data::Dataset::write(&broken, m, &[seq]).expect("write");
    let (ok, out, err) = tdfa(&["dataset", "check", broken.to_str().expect("utf-8")]);
    assert!(!ok, "{out}{err}");
    let last = err.lines().last().unwrap_or("");
    assert!(
        last.starts_with("error:") && last.contains("scenario 3 has one traversal (3-2)"),
        "{err}"
    );

    // A dataset folder where files are expected, and a file where a
    // dataset is: each says which flag was meant.
    let (ok, _, err) = tdfa(&["ego-velocity", "--json", demo]);
    assert!(
        !ok && err.contains(&format!("pass it as --dataset {demo}")),
        "{err}"
    );
    let manifest = dir.path().join("demo/manifest.toml");
    let (ok, _, err) = tdfa(&[
        "ego-velocity",
        "--dataset",
        manifest.to_str().expect("utf-8"),
    ]);
    assert!(
        !ok && err.contains("is a file; --dataset takes a dataset folder"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
}

#[test]
fn a_resumed_run_logs_each_step_once() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("tiny");
    let data = data.to_str().expect("utf-8");
    let (ok, _, err) = tdfa(&["simulate", "--preset", "tiny", "--out", data]);
    assert!(ok, "{err}");
    let run = dir.path().join("run");
    let run_s = run.to_str().expect("utf-8");
    let train_with = |epochs: &str, resume: bool, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--dataset",
            data,
            "--out",
            run_s,
            "--epochs",
            epochs,
            "--steps-per-epoch",
            "2",
            "--no-validate",
        ];
        if resume {
            args.push("--resume");
        }
        args.extend_from_slice(extra);
        tdfa(&args)
    };
    let train = |epochs: &str, resume: bool| train_with(epochs, resume, &[]);
    let (ok, _, err) = train("1", false);
    assert!(ok, "{err}");
    // A run killed after its checkpoint (step 2) had logged steps 3 and 4
    // and half a line.
    let log = run.join("train.jsonl");
    let mut text = std::fs::read_to_string(&log).expect("log");
    text.push_str(
        "{\"epoch\":1,\"kind\":\"step\",\"loss\":0.3,\"lr\":0.0008,\"step\":3}\n{\"epoch\":1,\"kind\":\"step\",\"loss\":0.3,\"lr\":0.0008,\"step\":4}\n{\"epoch\":1,\"ki",
    );
    std::fs::write(&log, text).expect("write");
    let (ok, _, err) = train("2", true);
    assert!(ok, "{err}");
    assert!(
        err.contains("3 lines logged after the checkpoint (step 2) dropped"),
        "{err}"
    );
    let text = std::fs::read_to_string(&log).expect("log");
    let steps: Vec<u64> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a JSON line"))
        .filter(|r| r["kind"] == "step")
        .map(|r| r["step"].as_u64().expect("step"))
        .collect();
    assert_eq!(steps, [1, 2, 3, 4], "{text}");
    let epochs = text
        .lines()
        .filter(|l| l.contains("\"kind\":\"epoch\""))
        .count();
    assert_eq!(epochs, 2, "{text}");
    // Switched to per-level alignment from step 5 on: a fresh run takes it
    // from its config; the resumed one logs the switch once and saves it.
    let (ok, _, err) = train_with("3", false, &["--align-levels"]);
    assert!(!ok && err.contains("--resume"), "{err}");
    let (ok, _, err) = train_with("3", true, &["--align-levels"]);
    assert!(ok, "{err}");
    assert!(err.contains("from step 5 on"), "{err}");
    let latest = std::fs::read_to_string(run.join("latest.json")).expect("sidecar");
    assert!(latest.contains("align_levels = true"), "{latest}");
    let (ok, _, err) = train_with("4", true, &["--align-levels"]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&log).expect("log");
    let switches: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("\"kind\":\"align_levels\""))
        .collect();
    assert_eq!(
        switches,
        ["{\"kind\":\"align_levels\",\"step\":4}"],
        "{text}"
    );
}

/// Trains peer `model` 2 steps on `data` into `dir/model` by `tdfa train
/// --model`, checks its sidecar names the network and that `tdfa eval`
/// names the method; returns the run folder.
fn train_and_eval_peer(dir: &std::path::Path, data: &str, model: &str, method: &str) -> String {
    let run = dir.join(model).to_str().expect("utf-8").to_string();
    let (ok, out, err) = tdfa(&[
        "train",
        "--dataset",
        data,
        "--model",
        model,
        "--out",
        &run,
        "--epochs",
        "1",
        "--steps-per-epoch",
        "2",
        "--no-validate",
    ]);
    assert!(ok, "{out}{err}");
    assert!(out.contains("trained to step 2"), "{out}");
    let sidecar = std::fs::read_to_string(format!("{run}/latest.json")).expect("sidecar");
    assert!(sidecar.contains(&format!("[{model}]")), "{sidecar}");
    let (ok, out, err) = tdfa(&[
        "eval",
        "--dataset",
        data,
        "--run",
        &run,
        "--checkpoint",
        "latest",
        "--query-stride",
        "10",
    ]);
    assert!(ok, "{out}{err}");
    assert!(out.starts_with(&format!("## {method} (latest")), "{out}");
    assert!(out.contains("| All |"), "{out}");
    run
}

#[test]
fn train_model_autoplace_trains_the_peer_and_eval_names_it() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("tiny");
    let data = data.to_str().expect("utf-8");
    let (ok, _, err) = tdfa(&["simulate", "--preset", "tiny", "--out", data]);
    assert!(ok, "{err}");
    let run = train_and_eval_peer(dir.path(), data, "autoplace", "AutoPlace*");
    let run = run.as_str();
    let eval_rerank = |alpha: &str| {
        tdfa(&[
            "eval",
            "--dataset",
            data,
            "--run",
            run,
            "--checkpoint",
            "latest",
            "--query-stride",
            "10",
            "--rcs-rerank",
            alpha,
        ])
    };
    // A peer's network has no deformable attention to inspect.
    let (ok, _, err) = tdfa(&["inspect", "--run", run]);
    assert!(
        !ok && err.contains("no deformable attention (a peer's network)"),
        "{err}"
    );
    let (ok, out, err) = eval_rerank("0.1");
    assert!(ok, "{out}{err}");
    assert!(out.contains("RCS re-ranked (alpha 0.1)"), "{out}");
    let (ok, _, err) = eval_rerank("2");
    assert!(!ok && err.contains("alpha"), "{err}");
    // A network it does not have, and a TDFANet run asked of a config
    // with an [autoplace] table, say what to give instead.
    let other = dir.path().join("other");
    let other = other.to_str().expect("utf-8");
    let (ok, _, err) = tdfa(&[
        "train",
        "--dataset",
        data,
        "--model",
        "pptnet",
        "--out",
        other,
    ]);
    assert!(
        !ok && err.contains("unknown --model `pptnet` (tdfanet, minkloc3d, autoplace, seqot)"),
        "{err}"
    );
    let config = dir.path().join("autoplace.toml");
    let text = tdfa::ModelConfig::tiny()
        .with_peer(tdfa::peers::PeerConfig::AutoPlace(
            tdfa::peers::AutoPlaceConfig::tiny(),
        ))
        .to_toml()
        .expect("toml");
    std::fs::write(&config, text).expect("write config");
    let (ok, _, err) = tdfa(&[
        "train",
        "--dataset",
        data,
        "--config",
        config.to_str().expect("utf-8"),
        "--out",
        other,
    ]);
    assert!(!ok && err.contains("give --model autoplace"), "{err}");
}

#[test]
fn train_model_seqot_and_minkloc3d_train_the_peers_and_eval_names_them() {
    let dir = tempfile::tempdir().expect("temp dir");
    let data = dir.path().join("tiny");
    let data = data.to_str().expect("utf-8");
    let (ok, _, err) = tdfa(&["simulate", "--preset", "tiny", "--out", data]);
    assert!(ok, "{err}");
    for (model, method) in [("seqot", "SeqOT*"), ("minkloc3d", "MinkLoc3D")] {
        train_and_eval_peer(dir.path(), data, model, method);
    }
    // `--lr` sets the first learning rate; one that is not above zero is
    // refused before anything trains.
    let run = dir.path().join("lr");
    let run = run.to_str().expect("utf-8");
    let train = |lr: &str| {
        tdfa(&[
            "train",
            "--dataset",
            data,
            "--model",
            "minkloc3d",
            "--out",
            run,
            "--epochs",
            "1",
            "--steps-per-epoch",
            "1",
            "--no-validate",
            "--lr",
            lr,
        ])
    };
    let (ok, _, err) = train("0");
    assert!(!ok && err.contains("lr and lr_decay above zero"), "{err}");
    let (ok, out, err) = train("1e-4");
    assert!(ok && out.contains("trained to step 1"), "{out}{err}");
}
