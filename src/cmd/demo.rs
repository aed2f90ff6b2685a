//! `emcal demo` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {}

/// Runs `emcal demo`.
pub fn run(_args: DemoArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal demo` is not implemented yet")
}
