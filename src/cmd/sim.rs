//! `emcal sim` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {}

/// Runs `emcal sim`.
pub fn run(_args: SimArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal sim` is not implemented yet")
}
