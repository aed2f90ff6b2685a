//! Command-line definition (clap derive). One variant per subcommand; each subcommand's flags live
//! in its own `Args` struct in `cmd/<name>.rs`, the argument groups several commands share in
//! `args.rs`.

use clap::{Parser, Subcommand};

/// emcal: calibrate an electromagnetic tracker against an optical reference and correct it live.
#[derive(Debug, Parser)]
#[command(name = "emcal", version, about, long_about = None)]
pub struct Args {
    /// More diagnostics on stderr (-v info, -vv debug, -vvv trace). `RUST_LOG` overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// The subcommand.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands (`interfaces.md`, "Command line").
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The whole pipeline on the built-in virtual Aurora: record, fit, proxy, before/after tables.
    Demo(crate::cmd::demo::DemoArgs),
    /// A virtual Aurora (and a virtual optical reference) on pseudo-terminals.
    Sim(crate::cmd::sim::SimArgs),
    /// The transparent correcting proxy between an Aurora and navigation software.
    Proxy(crate::cmd::proxy::ProxyArgs),
    /// Record a calibration session from one EM tracker and one optical reference.
    Record(crate::cmd::record::RecordArgs),
    /// Estimate latency and registration and fit the error field; write a calibration file.
    Fit(crate::cmd::fit::FitArgs),
    /// Correct a recorded log offline with a calibration file.
    Correct(crate::cmd::correct::CorrectArgs),
    /// The paper's Table 2 on a validation log: error before and after correction.
    Eval(crate::cmd::eval::EvalArgs),
    /// Whether a calibration still holds, from a short verification recording (per region).
    Check(crate::cmd::check::CheckArgs),
    /// Write synthetic logs with their ground truth.
    SimulateLog(crate::cmd::simulate_log::SimulateLogArgs),
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn cli_is_consistent() {
        Args::command().debug_assert();
    }
}
