//! `emcal eval` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {}

/// Runs `emcal eval`.
pub fn run(_args: EvalArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal eval` is not implemented yet")
}
