//! `emcal proxy` (being built: see the issue that owns it).

use std::process::ExitCode;

/// Flags of `emcal proxy`.
#[derive(Debug, clap::Args)]
pub struct ProxyArgs {}

/// Runs `emcal proxy`.
pub fn run(_args: ProxyArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`emcal proxy` is not implemented yet")
}
