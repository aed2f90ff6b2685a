//! One module per subcommand, each with `run(args) -> anyhow::Result<ExitCode>`.

use std::process::ExitCode;

use crate::cli::Command;

pub mod check;
pub mod correct;
pub mod demo;
pub mod eval;
pub mod fit;
pub mod proxy;
pub mod record;
pub mod sim;
pub mod simulate_log;

/// Dispatches a parsed command.
pub fn run(command: Command) -> anyhow::Result<ExitCode> {
    match command {
        Command::Demo(a) => demo::run(a),
        Command::Sim(a) => sim::run(a),
        Command::Proxy(a) => proxy::run(a),
        Command::Record(a) => record::run(a),
        Command::Fit(a) => fit::run(a),
        Command::Correct(a) => correct::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Check(a) => check::run(a),
        Command::SimulateLog(a) => simulate_log::run(a),
    }
}
