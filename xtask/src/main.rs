//! The project's own chores, run as `cargo xtask <command>` (an alias in
//! `.cargo/config.toml`). One module per command.

mod convert;
mod plan;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "tdfa's chores")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a public radar recording into a tdfa dataset.
    Convert(convert::Args),
}

/// Writes one line of what a command did to stdout. A reader that has
/// gone (`cargo xtask convert ... | head`) is not an error: the work goes
/// on and ends as it would have, only unseen (`println!` would panic there
/// and leave a conversion half written). Any other failure to write is.
pub(crate) fn say(line: impl std::fmt::Display) -> Result<()> {
    use std::io::Write as _;
    match writeln!(std::io::stdout().lock(), "{line}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => Ok(r?),
    }
}

fn main() -> std::process::ExitCode {
    let result: Result<()> = match Cli::parse().command {
        Command::Convert(args) => convert::run(&args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // One line: the error and its causes, as the `tdfa` command prints them.
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
