//! Command-line definition (clap derive). One variant per subcommand; each subcommand's flags live
//! in its own `Args` struct in `cmd/<name>.rs`, and the argument groups several commands share
//! here (flattened with `#[command(flatten)]`).

use clap::{Parser, Subcommand};
use emcal_calib::{ModelChoice, PairingChoice, parse_handle};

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
    /// Write synthetic logs with their ground truth.
    SimulateLog(crate::cmd::simulate_log::SimulateLogArgs),
}

/// The tool-pairing flags (`fit`, `eval`).
#[derive(Clone, Copy, Debug, Default, clap::Args)]
pub struct PairingArgs {
    /// EM sensor port handle on /aurora/frames (two hex digits, e.g. 0A). Default: auto-paired.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub em_tool: Option<u8>,
    /// Reference body on the calibration object, on /reference/frames (hex). Default: auto-paired.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_tool: Option<u8>,
    /// Reference body fixed to the field generator (hex): F_OT = T_base⁻¹ · T_tool.
    #[arg(long, value_name = "HANDLE", value_parser = parse_handle)]
    pub ref_base: Option<u8>,
}

impl From<PairingArgs> for PairingChoice {
    fn from(a: PairingArgs) -> PairingChoice {
        PairingChoice {
            em_tool: a.em_tool,
            ref_tool: a.ref_tool,
            ref_base: a.ref_base,
        }
    }
}

/// The error-model flag (`fit`, `demo`).
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct ModelArgs {
    /// The error model: bernstein:N (N = 1..8), kdtree, kdtree:key=value,..., or auto (chosen by
    /// 5-fold cross-validation with contiguous time blocks).
    #[arg(long, default_value = "auto", value_name = "M", value_parser = parse_model)]
    pub model: ModelChoice,
}

fn parse_model(s: &str) -> Result<ModelChoice, String> {
    s.parse()
}

/// The `--json` flag (`fit`, `eval`, `correct`, `demo`).
#[derive(Clone, Copy, Debug, clap::Args)]
pub struct JsonArgs {
    /// Print the results as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

impl JsonArgs {
    /// Prints `value` as pretty JSON on stdout, keys in the order of a JSON object
    /// (`serde_json::Value`: sorted), as every `--json` of emcal has printed them.
    pub fn print<T: serde::Serialize>(value: &T) -> anyhow::Result<()> {
        let v = serde_json::to_value(value)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        Ok(())
    }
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
