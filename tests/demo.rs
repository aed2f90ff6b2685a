//! `emcal demo --json` (the live pipeline: sim on ptys, record, fit, proxy, client) on a short
//! scenario for two seeds: its Table 2 equals `emcal eval --json` on the demo's own validation log
//! and calibration, the client read exactly the proxy's corrections, and the figures are sane.

use std::path::Path;
use std::process::Output;
use std::time::Duration;

use crate::util::{emcal, run_with_timeout};

/// Short sessions (real time): registration 6 s, calibration 12 s, validation 12 s (inside the
/// calibrated cube). A 12 s sweep supports a linear model; higher degrees overfit it.
const SCENARIO: &str = r#"
[registration]
kind = "static"
poses = 8
hold_s = 0.4
move_s = 0.4

[calibration]
kind = "sweep"
duration_s = 12.0

[validation]
kind = "sweep"
duration_s = 12.0
extent_mm = 150.0
"#;

fn json_of(out: &Output, what: &str) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{what} failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{what} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

fn run_demo(dir: &Path, seed: u64) -> serde_json::Value {
    let scenario = dir.join("short.toml");
    std::fs::write(&scenario, SCENARIO).expect("scenario");
    let mut cmd = emcal(&["demo", "--json", "--model", "bernstein:1", "--seed"]);
    cmd.arg(seed.to_string())
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(dir.join("out"));
    json_of(
        &run_with_timeout(cmd, Duration::from_secs(240)),
        &format!("demo (seed {seed})"),
    )
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn check(demo: &serde_json::Value, seed: u64) {
    assert_eq!(demo["mode"], "live");
    assert_eq!(demo["seed"], seed);
    let files = &demo["files"];
    let validation = files["validation_log"].as_str().expect("validation log");
    let calib = files["calibration"].as_str().expect("calibration");
    for f in [
        "report",
        "proxy_log",
        "truth_log",
        "registration_log",
        "calibration_log",
    ] {
        let p = files[f].as_str().expect("path");
        assert!(Path::new(p).is_file(), "seed {seed}: {f} {p} missing");
    }

    // Table 2 through eval on the demo's own files: the same figures.
    let eval = json_of(
        &run_with_timeout(
            {
                let mut c = emcal(&["eval", validation, "--calib", calib, "--json"]);
                c.env_remove("RUST_LOG");
                c
            },
            Duration::from_secs(60),
        ),
        "eval",
    );
    let table = &demo["table2_eval"];
    for key in ["position_error_mm", "orientation_error_deg"] {
        for part in ["original", "corrected", "improvement_pct"] {
            let (a, b) = (num(&table[key][part]), num(&eval[key][part]));
            assert!(
                (a - b).abs() <= 1e-9 * a.abs().max(1.0),
                "seed {seed}: {key}.{part}: demo {a} vs eval {b}"
            );
        }
    }
    assert_eq!(table["frames"], eval["frames"], "seed {seed}");
    assert_eq!(
        table["frames_outside"], eval["frames_outside"],
        "seed {seed}"
    );
    let outside = &demo["outside_box"];
    assert_eq!(outside["frames"], eval["frames_outside"], "seed {seed}");
    assert_eq!(outside["of"], eval["frames"], "seed {seed}");
    let fraction = num(&outside["fraction"]);
    let expected = num(&eval["frames_outside"]) / num(&eval["frames"]);
    assert!(
        (fraction - expected).abs() < 1e-12,
        "seed {seed}: outside fraction {fraction} vs {expected}"
    );

    // Sane figures: enough validation frames, the correction helps against the reference, the
    // latency is found, Table 1 is a residual per axis.
    let frames = table["frames"].as_u64().expect("frames");
    assert!(frames > 150, "seed {seed}: {frames} validation frames");
    let before = num(&table["position_error_mm"]["original"]);
    let after = num(&table["position_error_mm"]["corrected"]);
    assert!(
        before > 0.5 && after < before,
        "seed {seed}: position {before} -> {after}"
    );
    let latency = num(&demo["latency"]["estimated_ms"]);
    let truth = num(&demo["latency"]["true_ms"]);
    assert!(
        (latency - truth).abs() < 5.0,
        "seed {seed}: latency {latency} vs {truth}"
    );
    let t1 = demo["table1_registration_residual_mm"]
        .as_array()
        .expect("table 1");
    assert_eq!(t1.len(), 3);
    assert!(t1.iter().all(|v| num(v) > 0.0 && num(v) < 10.0), "{t1:?}");
    let truth_table = &demo["table2_truth"];
    let n = truth_table["corrected_score"]["frames"]
        .as_u64()
        .expect("n");
    assert!(n + 10 >= frames, "seed {seed}: {n} frames scored vs truth");
    assert!(num(&truth_table["position_error_mm"]["original"]) > 0.0);

    // The client read through the proxy exactly what the proxy logged as corrected.
    let client = &demo["client"];
    let seen = client["frames"].as_u64().expect("client frames");
    assert!(seen > 150, "seed {seed}: client saw {seen} frames");
    assert_eq!(client["matched"], client["frames"], "seed {seed}: {client}");
}

#[test]
fn demo_json_matches_eval_on_its_own_files_for_two_seeds() {
    let dirs = [
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    ];
    let seeds = [3u64, 8];
    // The demo mostly waits for its real-time sessions: run both seeds side by side.
    let results: Vec<serde_json::Value> = std::thread::scope(|s| {
        let handles: Vec<_> = dirs
            .iter()
            .zip(seeds)
            .map(|(d, seed)| s.spawn(move || run_demo(d.path(), seed)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("demo thread"))
            .collect()
    });
    for (demo, seed) in results.iter().zip(seeds) {
        check(demo, seed);
    }
    // Different seeds, different labs.
    assert_ne!(
        results[0]["table2_eval"]["position_error_mm"]["original"],
        results[1]["table2_eval"]["position_error_mm"]["original"]
    );
}
