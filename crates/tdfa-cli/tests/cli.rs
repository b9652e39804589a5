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
    // `tiny` on half the range, so that the test is quick.
    let config = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../configs/tiny.toml"
    ))
    .expect("configs/tiny.toml")
    .replace("x_range_m = [0.0, 69.12]", "x_range_m = [0.0, 34.56]")
    .replace("y_range_m = [-39.68, 39.68]", "y_range_m = [-19.84, 19.84]");
    let cfg_path = dir.path().join("small.toml");
    std::fs::write(&cfg_path, &config).expect("write config");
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
