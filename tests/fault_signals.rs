//! Finding 7 of the reliability issue (in part): SIGHUP ends the proxy like SIGTERM, with the
//! log finalised and the summary printed, not a process killed with its log unfinished.

use std::time::Duration;

use emcal_log::Event;

use crate::proxy_common::{RawClient, read_log, start_proxy};
use crate::util::start_sim;

#[test]
fn sighup_finalises_the_log_like_sigterm() {
    let t = Duration::from_secs(20);
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let (proxy, _, log_path) = start_proxy(dir.path(), &device, &[]);
    let (status, stderr) = proxy.signal(nix::sys::signal::Signal::SIGHUP, t);
    assert!(status.success(), "{status:?}: {stderr}");
    let log = read_log(&log_path);
    assert!(
        log.events
            .iter()
            .any(|e| matches!(e, Event::SessionStopped)),
        "{:?}",
        log.events
    );
    sim.stop_ok();
}

/// Waits until the file at `path` holds `needle` (or panics after `timeout`).
fn wait_for_text(path: &std::path::Path, needle: &str, timeout: Duration) -> String {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.contains(needle) {
            return text;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "no {needle:?} within {timeout:?} in {}: {text}",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Finding 7: the log's disk is full (`/dev/full`). The proxy warns on stderr while it runs
/// (the writer fails at its first chunk, within a second), keeps forwarding, and at exit prints
/// the summary and then fails with the reason (exit 1).
#[test]
fn a_failing_log_writer_warns_at_once_keeps_forwarding_and_reports_at_exit() {
    let t = Duration::from_secs(20);
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let link = dir.path().join("link");
    let out_path = dir.path().join("stdout.txt");
    let err_path = dir.path().join("stderr.txt");
    let mut cmd = std::process::Command::new("sh");
    cmd.arg("-c")
        .arg(r#"exec "$0" -v proxy --device "$1" --link "$2" --log /dev/full >"$3" 2>"$4""#)
        .arg(crate::util::emcal_bin())
        .arg(&device)
        .arg(&link)
        .arg(&out_path)
        .arg(&err_path);
    let proxy = crate::util::Running::spawn(cmd);
    wait_for_text(&out_path, &format!("ready {}", link.display()), t);
    let mut c = RawClient::open(&link);
    let deadline = std::time::Instant::now() + t;
    loop {
        assert_eq!(c.ask("INIT:"), "OKAYA896\r");
        let err = std::fs::read_to_string(&err_path).unwrap_or_default();
        if err.contains("the log writer stopped") {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "no warning: {err}");
    }
    for _ in 0..5 {
        assert_eq!(c.ask("INIT:"), "OKAYA896\r", "forwarding goes on");
    }
    drop(c);
    let (status, _) = proxy.terminate(t);
    assert_eq!(status.code(), Some(1), "the log is incomplete: {status:?}");
    let out = std::fs::read_to_string(&out_path).expect("stdout");
    assert!(out.contains("log records:"), "summary printed: {out}");
    let err = std::fs::read_to_string(&err_path).expect("stderr");
    assert!(err.contains("the log is incomplete"), "{err}");
    sim.stop_ok();
}
