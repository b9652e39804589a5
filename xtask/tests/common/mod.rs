//! Helpers of the xtask tests.

#![allow(clippy::unwrap_used, dead_code)]

use std::process::Command;

/// Runs `cmd`; (success, stdout + stderr).
pub(crate) fn output(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// Runs `xtask convert ARGS`; (success, stdout + stderr).
pub(crate) fn convert(args: &[&str]) -> (bool, String) {
    output(
        Command::new(env!("CARGO_BIN_EXE_xtask"))
            .arg("convert")
            .args(args),
    )
}
