//! Finding 12 of the reliability issue: no flag value panics the binary. Every numeric flag of
//! every subcommand is given values at and beyond the edges of its type (huge, negative, NaN,
//! infinite, overflowing); each run must end with a message and a non-panic exit code, never 101.

use std::time::Duration;

use crate::util::{emcal, run_with_timeout};

/// Values that break `Duration::from_secs_f64`, `as` casts and range checks.
const EXTREMES: [&str; 8] = [
    "1e20",
    "-1",
    "NaN",
    "inf",
    "-inf",
    "1e400",
    "18446744073709551616",
    "0",
];

/// `(subcommand args before the flag, flag)`: the other arguments name files that do not exist,
/// so a run that passes the flag's check ends at the first file it opens.
fn sweep() -> Vec<(Vec<&'static str>, &'static str)> {
    let proxy = vec![
        "proxy",
        "--device",
        "/nonexistent/dev",
        "--link",
        "/nonexistent/link",
    ];
    let record = vec![
        "record",
        "--device",
        "/nonexistent/dev",
        "--out",
        "/nonexistent/o.mcap",
    ];
    let fit = vec![
        "fit",
        "/nonexistent/in.mcap",
        "--out",
        "/nonexistent/c.json",
    ];
    vec![
        (proxy.clone(), "--device-timeout"),
        // `--device-timeout 0`: a run that accepts the rates ends at once without the device.
        (
            [proxy.as_slice(), &["--device-timeout", "0"]].concat(),
            "--device-bauds",
        ),
        (record.clone(), "--duration"),
        (record.clone(), "--poll-ms"),
        (record, "--baud"),
        (fit.clone(), "--latency-ms"),
        (fit, "--refine-rounds"),
        (
            vec!["simulate-log", "--out", "/nonexistent/s.mcap"],
            "--seed",
        ),
    ]
}

#[test]
fn no_flag_value_panics() {
    let mut failures = Vec::new();
    for (args, flag) in sweep() {
        for value in EXTREMES {
            let mut cmd = emcal(&args);
            // `--flag=value`: a leading '-' is the value, not another flag.
            cmd.arg(format!("{flag}={value}"));
            let out = run_with_timeout(cmd, Duration::from_secs(20));
            let err = String::from_utf8_lossy(&out.stderr);
            if out.status.code() == Some(101) || err.contains("panicked") {
                failures.push(format!("{args:?} {flag}={value}: {err}"));
            }
        }
    }
    assert!(failures.is_empty(), "panics:\n{}", failures.join("\n"));
}

#[test]
fn a_huge_device_timeout_is_refused_with_a_message() {
    let mut cmd = emcal(&[
        "proxy",
        "--device",
        "/nonexistent/dev",
        "--link",
        "/nonexistent/l",
    ]);
    cmd.arg("--device-timeout=1e20");
    let out = run_with_timeout(cmd, Duration::from_secs(20));
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--device-timeout") && err.contains("seconds"),
        "{err}"
    );
}
