//! The demo's child processes (`emcal sim`, `emcal proxy`): stdout lines collected, stderr kept
//! for the error message, stopped on drop.

use std::io::{BufRead, BufReader, Read as _};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use anyhow::{Context as _, bail};
use crossbeam_channel::Receiver;

use super::{child_error, emcal_exe};

/// A child `emcal` process whose stdout lines are collected; stopped on drop (SIGTERM, then
/// SIGKILL), so that it never outlives the demo.
pub(super) struct ChildProc {
    name: &'static str,
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
    stderr: Arc<Mutex<Vec<u8>>>,
    stderr_thread: Option<thread::JoinHandle<()>>,
}

impl ChildProc {
    pub(super) fn spawn(
        name: &'static str,
        args: &[&std::ffi::OsStr],
    ) -> anyhow::Result<ChildProc> {
        let mut child = Command::new(emcal_exe()?)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting emcal {name}"))?;
        let (tx, lines) = crossbeam_channel::unbounded();
        if let Some(stdout) = child.stdout.take() {
            thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { break };
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            });
        }
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let stderr_thread = child.stderr.take().map(|mut pipe| {
            let sink = Arc::clone(&stderr);
            thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = pipe.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    if let (Ok(mut s), Some(chunk)) = (sink.lock(), buf.get(..n)) {
                        s.extend_from_slice(chunk);
                    }
                }
            })
        });
        Ok(ChildProc {
            name,
            child,
            lines,
            seen: Vec::new(),
            stderr,
            stderr_thread,
        })
    }

    fn stderr_text(&self) -> String {
        self.stderr
            .lock()
            .map(|s| String::from_utf8_lossy(&s).into_owned())
            .unwrap_or_default()
    }

    /// Waits for the stdout line `ready <link>`.
    pub(super) fn wait_ready(
        &mut self,
        link: &Path,
        timeout: Duration,
        stop: &AtomicBool,
    ) -> anyhow::Result<()> {
        let want = format!("ready {}", link.display());
        let deadline = Instant::now() + timeout;
        while !self.seen.contains(&want) {
            if stop.load(Ordering::SeqCst) {
                bail!("interrupted");
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                // Let the stderr reader catch up.
                thread::sleep(Duration::from_millis(50));
                bail!(
                    "emcal {} exited ({status}) before it was ready: {}",
                    self.name,
                    child_error(&self.stderr_text(), self.name)
                );
            }
            if Instant::now() >= deadline {
                bail!(
                    "emcal {} was not ready within {:.0} s",
                    self.name,
                    timeout.as_secs_f64()
                );
            }
            if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(50)) {
                self.seen.push(line);
            }
        }
        Ok(())
    }

    /// SIGTERM, wait up to `timeout`, then SIGKILL. Returns the exit status and stderr.
    fn stop(&mut self, timeout: Duration) -> anyhow::Result<(ExitStatus, String)> {
        if matches!(self.child.try_wait(), Ok(None)) {
            if let Ok(pid) = i32::try_from(self.child.id()) {
                let _ = nix::sys::signal::kill(
                    nix::unistd::Pid::from_raw(pid),
                    nix::sys::signal::Signal::SIGTERM,
                );
            }
            let deadline = Instant::now() + timeout;
            while matches!(self.child.try_wait(), Ok(None)) && Instant::now() < deadline {
                thread::sleep(Duration::from_millis(20));
            }
            if matches!(self.child.try_wait(), Ok(None)) {
                tracing::warn!("emcal {} did not stop on SIGTERM; killing it", self.name);
                let _ = self.child.kill();
            }
        }
        let status = self
            .child
            .wait()
            .with_context(|| format!("waiting for emcal {}", self.name))?;
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
        Ok((status, self.stderr_text()))
    }

    /// Stops the child and requires a clean exit (its logs are then finalised).
    pub(super) fn stop_ok(&mut self) -> anyhow::Result<String> {
        let (status, stderr) = self.stop(Duration::from_secs(10))?;
        if !status.success() {
            bail!(
                "emcal {} exited with {status}: {}",
                self.name,
                child_error(&stderr, self.name)
            );
        }
        Ok(stderr)
    }
}

impl Drop for ChildProc {
    fn drop(&mut self) {
        let _ = self.stop(Duration::from_secs(3));
    }
}
