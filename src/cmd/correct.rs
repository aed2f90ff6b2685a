//! `emcal correct` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal correct`.
#[derive(Debug, clap::Args)]
pub struct CorrectArgs {}

/// Runs `emcal correct`.
pub fn run(_args: CorrectArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal correct` is not implemented yet")
}
