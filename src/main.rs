//! The `emcal` command-line tool. `main` sets the allocator's arena limit, parses arguments, sets
//! up diagnostics, dispatches to one module per subcommand and maps the outcome to an exit code —
//! nothing else.
//!
//! Exit codes: 0 success; 1 failure (bad input, device errors: one line on stderr); 2 usage error
//! (clap); 130 interrupted where a command stops on a signal before finishing its job.

use std::process::ExitCode;

use clap::Parser;

mod args;
mod cli;
mod cmd;
mod console;
mod io;
mod record;

fn main() -> ExitCode {
    one_malloc_arena();
    let args = cli::Args::parse();
    init_tracing(args.verbose);
    match cmd::run(args.command) {
        Ok(code) => code,
        Err(err) => {
            // One clear line (the anyhow chain joined), then details at debug level.
            eprintln!("emcal: error: {err:#}");
            tracing::debug!("{err:?}");
            ExitCode::FAILURE
        }
    }
}

fn init_tracing(verbose: u8) {
    use tracing_subscriber::EnvFilter;
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

/// glibc's allocator gives each thread that meets a locked arena its own arena; memory freed into
/// one is not reused by the others, so the fit's `rayon` workers and the main thread each keep
/// their own high-water mark (the 100 000-frame fit: peak RSS 132 088-146 788 KB, against
/// 113 832 KB with one arena, docs/performance.md). One arena for the whole process: the proxy's per-frame path
/// allocates nothing, and the fit's threads allocate in large blocks, so the shared lock costs
/// nothing measurable.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn one_malloc_arena() {
    // SAFETY: `mallopt` only sets an allocator parameter; called first in `main`, before any
    // thread exists. Its result (0 when refused) changes nothing but the memory use.
    unsafe {
        nix::libc::mallopt(nix::libc::M_ARENA_MAX, 1);
    }
}

/// Other platforms' allocators keep their defaults.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn one_malloc_arena() {}
