//! Issue 8 on our simulator, through the CLI: device clocks instead of host arrival times, and fast
//! robot moves. Each case runs on two seeds, in short sessions.
//!
//! - Host arrival jitter (`calib/scenarios/jitter.toml`: a base delay, USB-serial bursts, rare
//!   20-60 ms stalls, queueing): the corrected validation error against the simulator's truth is
//!   within 0.01 mm and 0.005° of the same recording with clean times (the scenario without its
//!   `[arrival]` tables: the same frames, poses and noise), and the latency within 0.3 ms.
//! - Fast moves (`calib/scenarios/fast-moves.toml`: 0.25 s moves between points held 0.3 s): the
//!   corrected error is within the noise floor + 0.02 mm (the floor: the raw frames of a
//!   distortion-free twin scored under their own alignment).

use std::path::Path;

use crate::fit_common::{emcal_ok, fit_and_correct_in, num, root, score_before_after, score_raw};
use crate::util::other_lab_json;

const EM: u8 = 0x0A;

/// Short sessions appended to a scenario that has no such tables.
const SHORT_REGISTRATION: &str =
    "\n[registration]\nkind = \"static\"\nposes = 60\nhold_s = 0.4\nmove_s = 0.4\n";
const SHORT_SWEEPS: &str = "\n[calibration]\nkind = \"sweep\"\nduration_s = 40.0\n\n[validation]\nkind = \"sweep\"\nduration_s = 15.0\nextent_mm = 160.0\n";

struct Outcome {
    fit: serde_json::Value,
    corrected: emcal_math::TruthScore,
    raw_own: emcal_math::TruthScore,
}

/// Simulates `scenario` with `seed` in `dir`, fits, corrects the validation log and scores it.
fn run(dir: &Path, scenario: &str, seed: u64, fit_extra: &[&str]) -> Outcome {
    std::fs::create_dir_all(dir).expect("mkdir");
    let toml = dir.join("scenario.toml");
    std::fs::write(&toml, scenario).expect("write scenario");
    let f = |name: &str| dir.join(name).display().to_string();
    let seed = seed.to_string();
    emcal_ok(&[
        "simulate-log",
        "--out",
        &f(""),
        "--scenario",
        &f("scenario.toml"),
        "--seed",
        &seed,
    ]);
    let fit = fit_and_correct_in(dir, "calib.json", "corrected.mcap", fit_extra);
    let (_, corrected) = score_before_after(&dir.join("corrected.mcap"), EM);
    let raw_own = score_raw(&dir.join("corrected.mcap"), EM);
    Outcome {
        fit,
        corrected,
        raw_own,
    }
}

fn scenario(name: &str) -> String {
    std::fs::read_to_string(root().join("calib/scenarios").join(name)).expect("read scenario")
}

#[test]
fn timing_device_clocks_hide_host_arrival_jitter() {
    let jitter = scenario("jitter.toml");
    let (clean, _) = jitter
        .split_once("[arrival.em]")
        .expect("jitter.toml ends with its [arrival] tables");
    let dir = tempfile::tempdir().expect("tempdir");
    for seed in [8, 21] {
        let late = run(
            &dir.path().join(format!("late-{seed}")),
            &format!("{jitter}{SHORT_REGISTRATION}{SHORT_SWEEPS}"),
            seed,
            &[],
        );
        let clean = run(
            &dir.path().join(format!("clean-{seed}")),
            &format!("{clean}{SHORT_REGISTRATION}{SHORT_SWEEPS}"),
            seed,
            &[],
        );
        let (l, c) = (&late.corrected, &clean.corrected);
        let lat = |o: &Outcome| num(&o.fit["latency_ms"], "latency_ms");
        eprintln!(
            "seed {seed}: late {:.4} mm {:.4} deg latency {:.3} ms; clean {:.4} mm {:.4} deg \
             latency {:.3} ms; clock {}",
            l.mean_position_error_mm,
            l.mean_orientation_error_deg,
            lat(&late),
            c.mean_position_error_mm,
            c.mean_orientation_error_deg,
            lat(&clean),
            late.fit["clock"]
        );
        let em = &late.fit["clock"]["em"];
        assert!(num(&em["late_frames"], "late_frames") > 100.0, "{em}");
        assert!(
            (num(&em["drift_ppm"], "drift_ppm") - 30.0).abs() < 2.0,
            "{em}"
        );
        assert_eq!(em["segments"], 2, "one per log: {em}");
        assert!(
            (l.mean_position_error_mm - c.mean_position_error_mm).abs() < 0.01,
            "seed {seed}: {:.4} vs {:.4} mm",
            l.mean_position_error_mm,
            c.mean_position_error_mm
        );
        assert!(
            (l.mean_orientation_error_deg - c.mean_orientation_error_deg).abs() < 0.005,
            "seed {seed}: {:.4} vs {:.4} deg",
            l.mean_orientation_error_deg,
            c.mean_orientation_error_deg
        );
        assert!(
            (lat(&late) - lat(&clean)).abs() < 0.3,
            "seed {seed}: latency {} vs {} ms",
            lat(&late),
            lat(&clean)
        );
    }
}

#[test]
fn timing_fast_moves_stay_at_the_noise_floor() {
    let fast = scenario("fast-moves.toml");
    let dir = tempfile::tempdir().expect("tempdir");
    for seed in [9, 22] {
        let run_fast = run(
            &dir.path().join(format!("fast-{seed}")),
            &format!("{fast}{SHORT_REGISTRATION}"),
            seed,
            &[],
        );
        let twin = run(
            &dir.path().join(format!("none-{seed}")),
            &format!("{fast}{SHORT_REGISTRATION}\n[field]\nfamily = \"none\"\n"),
            seed,
            &["--model", "bernstein:1"],
        );
        let floor = twin.raw_own.mean_position_error_mm;
        let got = run_fast.corrected.mean_position_error_mm;
        eprintln!(
            "seed {seed}: fast moves corrected {got:.4} mm (model {}), noise floor {floor:.4} mm",
            run_fast.fit["model"]
        );
        assert!(
            got <= floor + 0.02,
            "seed {seed}: {got:.4} mm, floor {floor:.4} mm"
        );
    }
}

/// The independent lab (`tests/python/other_lab.py`) with `flags`: simulate, fit, correct, score.
/// Returns `(fit --json, the lab's score of the corrected validation log, its truth.json)`.
fn other_lab(dir: &Path, flags: &[&str]) -> [serde_json::Value; 3] {
    std::fs::create_dir_all(dir).expect("mkdir");
    let d = dir.to_str().expect("utf-8 path");
    let mut args = vec!["simulate", d];
    args.extend_from_slice(flags);
    let truth = other_lab_json(&args);
    let fit = fit_and_correct_in(dir, "calib.json", "corrected.mcap", &[]);
    let corrected = dir.join("corrected.mcap");
    let score = other_lab_json(&["score", corrected.to_str().expect("utf-8 path")]);
    [fit, score, truth]
}

#[test]
fn timing_other_lab_device_clocks_hide_host_arrival_jitter() {
    let dir = tempfile::tempdir().expect("tempdir");
    for seed in ["7", "12"] {
        let [late_fit, late, _] = other_lab(
            &dir.path().join(format!("late-{seed}")),
            &["--seed", seed, "--drift", "--arrival"],
        );
        let [clean_fit, clean, _] = other_lab(
            &dir.path().join(format!("clean-{seed}")),
            &["--seed", seed, "--drift"],
        );
        let get = |v: &serde_json::Value, k: &str| num(&v["corrected"][k], k);
        let lat = |v: &serde_json::Value| num(&v["latency_ms"], "latency_ms");
        eprintln!(
            "other lab seed {seed}: late {late} latency {}; clean {clean} latency {}; clock {}",
            lat(&late_fit),
            lat(&clean_fit),
            late_fit["clock"]
        );
        assert!(num(&late_fit["clock"]["em"]["late_frames"], "late") > 300.0);
        for (k, tol) in [("position_mm", 0.01), ("orientation_deg", 0.005)] {
            assert!(
                (get(&late, k) - get(&clean, k)).abs() < tol,
                "seed {seed} {k}: {} vs {}",
                get(&late, k),
                get(&clean, k)
            );
        }
        assert!(
            (lat(&late_fit) - lat(&clean_fit)).abs() < 0.3,
            "seed {seed}: latency {} vs {} ms",
            lat(&late_fit),
            lat(&clean_fit)
        );
    }
}

/// The lab's fast moves: before the local-cubic reference interpolation and the per-frame truth
/// weights (issue 8 part 2) the corrected error was 0.156 mm against a floor of 0.128 mm (seed 7).
#[test]
fn timing_other_lab_fast_moves_stay_at_the_noise_floor() {
    let dir = tempfile::tempdir().expect("tempdir");
    for seed in ["7", "12"] {
        let [fit, score, truth] = other_lab(
            &dir.path().join(format!("fast-{seed}")),
            &["--seed", seed, "--fast"],
        );
        let floor = num(&truth["noise_floor_mm"], "noise_floor_mm");
        let got = num(&score["corrected"]["position_mm"], "position_mm");
        eprintln!(
            "other lab seed {seed}: fast moves corrected {got:.4} mm (model {}), floor {floor:.4} mm",
            fit["model"]
        );
        assert!(
            got <= floor + 0.02,
            "seed {seed}: {got:.4} mm, floor {floor:.4} mm"
        );
    }
}
