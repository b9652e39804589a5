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
