//! The `tdfa` binary end to end: simulate a tiny dataset, render a picture.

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
    let config = std::fs::read_to_string(&cfg_path).expect("config");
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
    for l in &lines {
        let r1 = l["recall"]["1"].as_f64().expect("recall@1");
        assert!((0.0..=100.0).contains(&r1));
        assert!(l["queries"].as_u64().expect("queries") > 100);
        assert!(l["left_out"].is_u64() && l["max_f1"].is_f64());
    }

    // Bad inputs: an error naming the problem, a non-zero exit.
    let bad_cfg = dir.path().join("bad.toml");
    std::fs::write(
        &bad_cfg,
        config.replace("frames = 3", "frames = 3\nframez = 2"),
    )
    .expect("write");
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
    assert!(err.contains("framez") && err.contains("bad.toml"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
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
    let demo = |world: &str| {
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
            .output()
            .expect("run tdfa")
    };
    let out = demo("tiny");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("world: simulated `tiny`"), "{stdout}");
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
