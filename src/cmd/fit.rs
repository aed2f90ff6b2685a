//! `emcal fit` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal fit`.
#[derive(Debug, clap::Args)]
pub struct FitArgs {}

/// Runs `emcal fit`.
pub fn run(_args: FitArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal fit` is not implemented yet")
}
