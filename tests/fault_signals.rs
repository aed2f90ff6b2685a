//! Finding 7 of the reliability issue (in part): SIGHUP ends the proxy like SIGTERM, with the
//! log finalised and the summary printed, not a process killed with its log unfinished.

use std::time::Duration;

use emcal_log::Event;

use crate::proxy_common::{read_log, start_proxy};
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
