//! The project's own chores, run as `cargo xtask <command>` (an alias in
//! `.cargo/config.toml`). One module per command as they arrive; for now
//! there is `help`.

use std::process::ExitCode;

const HELP: &str = "\
cargo xtask <command>

Commands:
  help    print this message

Planned: convert (public radar formats to a tdfa dataset), bench, experiment.
";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        None | Some("help" | "--help" | "-h") => {
            print!("{HELP}");
            ExitCode::SUCCESS
        }
        Some(other) => {
            eprintln!("unknown command `{other}`\n\n{HELP}");
            ExitCode::from(2)
        }
    }
}
