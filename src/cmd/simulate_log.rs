//! `emcal simulate-log` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal simulate-log`.
#[derive(Debug, clap::Args)]
pub struct SimulateLogArgs {}

/// Runs `emcal simulate-log`.
pub fn run(_args: SimulateLogArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal simulate-log` is not implemented yet")
}
