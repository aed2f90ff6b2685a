//! Findings 10 (calibration trust), 9 (link hijack) and 8 (exclusive device) of the reliability
//! issue, through the binary: what the proxy refuses before it serves any client.

use std::time::Duration;

use crate::proxy_common::{
    SIM_SERIAL, assert_calibration_refused_unless_forced, start_proxy, write_calibration,
};
use crate::util::{emcal, run_with_timeout, start_sim};

const T: Duration = Duration::from_secs(20);

#[test]
fn a_log_path_that_is_a_symlink_is_refused_and_its_target_kept() {
    let dir = tempfile::tempdir().expect("tempdir");
    let target = dir.path().join("precious.txt");
    std::fs::write(&target, b"not a log").expect("write");
    let log = dir.path().join("log.mcap");
    std::os::unix::fs::symlink(&target, &log).expect("symlink");
    let mut cmd = emcal(&["proxy", "--device-timeout", "0", "--device"]);
    cmd.arg(dir.path().join("no-device"))
        .arg("--link")
        .arg(dir.path().join("link"))
        .arg("--log")
        .arg(&log);
    let out = run_with_timeout(cmd, T);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("symbolic link"), "{err}");
    assert_eq!(std::fs::read(&target).expect("read"), b"not a log");
}

#[test]
fn a_calibration_naming_no_device_is_refused_unless_forced() {
    assert_calibration_refused_unless_forced(None, &["names no device serial", "--force-device"]);
}

#[test]
fn a_second_proxy_cannot_open_the_device_of_a_running_one() {
    let dir = tempfile::tempdir().expect("tempdir");
    let calib = write_calibration(dir.path(), Some(SIM_SERIAL));
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let calib_arg = calib.to_str().expect("utf-8");
    let (proxy, _, _) = start_proxy(dir.path(), &device, &["--calib", calib_arg]);
    let mut cmd = emcal(&["proxy", "--device-timeout", "1", "--device"]);
    cmd.arg(&device).arg("--link").arg(dir.path().join("link2"));
    let out = run_with_timeout(cmd, T);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "the second proxy shared the device: {err}"
    );
    let (status, stderr) = proxy.terminate(T);
    assert!(status.success(), "{stderr}");
    sim.stop_ok();
}

#[test]
fn a_second_proxy_on_a_live_link_is_refused_and_the_link_kept() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (sim, device) = start_sim(dir.path(), None, &[]);
    let (proxy, link, _) = start_proxy(dir.path(), &device, &[]);
    let before = std::fs::read_link(&link).expect("link");
    let mut cmd = emcal(&["proxy", "--device-timeout", "1", "--device"]);
    cmd.arg(&device).arg("--link").arg(&link);
    let out = run_with_timeout(cmd, T);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("live pty"), "{err}");
    assert_eq!(std::fs::read_link(&link).expect("link kept"), before);
    let (status, stderr) = proxy.terminate(T);
    assert!(status.success(), "{stderr}");
    sim.stop_ok();
}
