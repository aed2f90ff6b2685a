//! `emcal record` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal record`.
#[derive(Debug, clap::Args)]
pub struct RecordArgs {}

/// Runs `emcal record`.
pub fn run(_args: RecordArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal record` is not implemented yet")
}
