//! The `emcal` command-line tool. `main` parses arguments, sets up diagnostics, dispatches to one
//! module per subcommand and maps the outcome to an exit code — nothing else.
//!
//! Exit codes: 0 success; 1 failure (bad input, device errors: one line on stderr); 2 usage error
//! (clap); 130 interrupted where a command stops on a signal before finishing its job.

use std::process::ExitCode;

use clap::Parser;

mod args;
mod cli;
mod cmd;
mod console;
mod io;
mod record;

fn main() -> ExitCode {
    let args = cli::Args::parse();
    init_tracing(args.verbose);
    match cmd::run(args.command) {
        Ok(code) => code,
        Err(err) => {
            // One clear line (the anyhow chain joined), then details at debug level.
            eprintln!("emcal: error: {err:#}");
            tracing::debug!("{err:?}");
            ExitCode::FAILURE
        }
    }
}

fn init_tracing(verbose: u8) {
    use tracing_subscriber::EnvFilter;
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}
