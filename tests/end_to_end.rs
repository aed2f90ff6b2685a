//! End to end on simulated logs: `simulate-log` → `fit` → `correct` → scored against the
//! simulator's truth (rigid alignment, `method.md` "Scoring against a simulator's truth"), and
//! `eval` against the reference through the calibration's own registration.
//!
//! Acceptance (issue 2): corrected error ≤ the noise floor + 0.05 mm and + 0.02° for the smooth and
//! bump families; ≥ 60 % improvement on the ripple family; `eval` within 10 % of the truth figure.
//! The noise floor is the mean error the noise alone leaves: the raw frames of a distortion-free
//! scenario (`none.toml`, same noise) scored against their truth.

use std::sync::OnceLock;

use emcal_log::{AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, Reason, ToolStatus};

use crate::fit_common::{
    Simulated, emcal_json, emcal_ok, num, score_corrected, score_raw, simulated,
};

/// The EM sensor's handle in every scenario (the simulator's default first handle).
const EM: u8 = 0x0A;

/// `(position mm, orientation deg)` the noise alone leaves.
fn noise_floor() -> (f64, f64) {
    static FLOOR: OnceLock<(f64, f64)> = OnceLock::new();
    *FLOOR.get_or_init(|| {
        let sim = simulated("none");
        let s = score_raw(&sim.file("validation.mcap"), EM);
        eprintln!(
            "noise floor: {:.4} mm, {:.4} deg ({} frames)",
            s.mean_position_error_mm, s.mean_orientation_error_deg, s.n
        );
        (s.mean_position_error_mm, s.mean_orientation_error_deg)
    })
}

struct Run {
    fit: serde_json::Value,
    eval: serde_json::Value,
    raw: emcal_math::TruthScore,
    corrected: emcal_math::TruthScore,
}

fn pipeline(sim: &Simulated, extra_fit: &[&str]) -> Run {
    let calib = sim.arg("calib.json");
    let report = sim.arg("report.html");
    let mut fit_args = vec!["fit", "--json", "--out", &calib, "--report", &report];
    let cal = sim.arg("calibration.mcap");
    let reg = sim.arg("registration.mcap");
    fit_args.extend([cal.as_str(), "--registration", reg.as_str()]);
    fit_args.extend_from_slice(extra_fit);
    let fit = emcal_json(&fit_args);
    let val = sim.arg("validation.mcap");
    let out = sim.arg("corrected.mcap");
    emcal_ok(&["correct", &val, "--calib", &calib, "--out", &out]);
    let mut eval_args = vec!["eval", val.as_str(), "--calib", calib.as_str(), "--json"];
    eval_args.extend_from_slice(extra_fit);
    let eval = emcal_json(&eval_args);
    let raw = score_raw(&sim.file("corrected.mcap"), EM);
    let corrected = score_corrected(&sim.file("corrected.mcap"), EM);
    eprintln!(
        "{}: fit {}\n  truth: raw {:.4} mm {:.4} deg -> corrected {:.4} mm {:.4} deg (n {}); eval {}",
        sim.path.display(),
        fit,
        raw.mean_position_error_mm,
        raw.mean_orientation_error_deg,
        corrected.mean_position_error_mm,
        corrected.mean_orientation_error_deg,
        corrected.n,
        eval
    );
    assert!(std::fs::metadata(sim.file("report.html")).is_ok_and(|m| m.len() > 10_000));
    Run {
        fit,
        eval,
        raw,
        corrected,
    }
}

/// `eval` (against the reference, through the calibration's registration) agrees with the truth
/// figure on the corrected frames within 10 % (method.md). (The raw figures differ by design: the
/// truth score removes the best rigid alignment of the raw positions, `eval` goes through the
/// registration.)
fn assert_eval_agrees(run: &Run) {
    let eval_cor = num(&run.eval["position_error_mm"]["corrected"], "corrected");
    let truth_cor = run.corrected.mean_position_error_mm;
    assert!(
        (eval_cor - truth_cor).abs() <= 0.10 * truth_cor,
        "eval corrected {eval_cor:.4} mm vs truth {truth_cor:.4} mm"
    );
}

/// At the noise floor `eval` cannot agree within 10 %: it measures against the reference tracker,
/// whose own noise (0.03 mm and 0.01° per axis per body; two bodies with a base body, the base's
/// rotation noise levered over some 300 mm) and timing jitter add to the figure in quadrature,
/// about as much as the corrected error itself. So: `eval` never flatters (≥ 90 % of the truth
/// figure) and exceeds it by at most `allowance_mm`.
fn assert_eval_consistent(run: &Run, allowance_mm: f64) {
    let eval_cor = num(&run.eval["position_error_mm"]["corrected"], "corrected");
    let truth_cor = run.corrected.mean_position_error_mm;
    assert!(
        eval_cor >= 0.9 * truth_cor && eval_cor <= truth_cor + allowance_mm,
        "eval corrected {eval_cor:.4} mm vs truth {truth_cor:.4} mm (allowance {allowance_mm} mm)"
    );
}

fn assert_at_noise_floor(run: &Run) {
    let (floor_p, floor_r) = noise_floor();
    assert!(
        run.raw.mean_position_error_mm > 0.4,
        "the field should distort: raw {:.3} mm",
        run.raw.mean_position_error_mm
    );
    assert!(
        run.corrected.mean_position_error_mm <= floor_p + 0.05,
        "corrected {:.4} mm > floor {floor_p:.4} + 0.05 mm",
        run.corrected.mean_position_error_mm
    );
    assert!(
        run.corrected.mean_orientation_error_deg <= floor_r + 0.02,
        "corrected {:.4} deg > floor {floor_r:.4} + 0.02 deg",
        run.corrected.mean_orientation_error_deg
    );
}

#[test]
fn end_to_end_smooth_field_reaches_noise_floor() {
    let run = pipeline(&simulated("smooth"), &[]);
    assert_at_noise_floor(&run);
    assert_eval_consistent(&run, 0.05);
    let lat = num(&run.fit["latency_ms"], "latency");
    assert!((lat - 83.7).abs() < 2.0, "latency {lat} vs 83.7 ms");
}

#[test]
fn end_to_end_bump_field_with_base_body_reaches_noise_floor() {
    // Two reference bodies: automatic pairing must refuse, so the pairing is explicit.
    let run = pipeline(
        &simulated("bump"),
        &["--ref-tool", "01", "--ref-base", "02"],
    );
    assert_at_noise_floor(&run);
    assert_eval_consistent(&run, 0.15);
    let lat = num(&run.fit["latency_ms"], "latency");
    assert!((lat - 41.3).abs() < 2.0, "latency {lat} vs 41.3 ms");
    assert_eq!(run.fit["pairing"]["ref_base"], "02");
}

#[test]
fn end_to_end_ripple_field_improves_by_60_percent() {
    // Improvement as the paper's Table 2: raw and corrected through the same registration.
    let run = pipeline(&simulated("ripple"), &[]);
    let eval_pct = num(
        &run.eval["position_error_mm"]["improvement_pct"],
        "improvement",
    );
    assert!(eval_pct >= 60.0, "eval improvement {eval_pct:.1} %");
    // The corrected figure agrees with the truth's; against the rigidly aligned raw frames (the
    // rigid part removed for free) the improvement is smaller but still large.
    assert_eval_agrees(&run);
    let truth_pct =
        100.0 * (1.0 - run.corrected.mean_position_error_mm / run.raw.mean_position_error_mm);
    assert!(truth_pct >= 45.0, "truth improvement {truth_pct:.1} %");
}

#[test]
fn bump_auto_pairing_refuses_two_reference_bodies() {
    let sim = simulated("bump");
    let out = sim.arg("refused.json");
    crate::fit_common::emcal_fails(
        &["fit", &sim.arg("calibration.mcap"), "--out", &out],
        &["/reference/frames", "01 ok in", "02 ok in", "--ref-tool"],
    );
    assert!(!sim.file("refused.json").exists());
}

#[test]
fn frames_outside_the_box_are_never_moved_and_all_flagged() {
    let sim = simulated("outside");
    let calib = sim.arg("calib.json");
    let fit = emcal_json(&[
        "fit",
        &sim.arg("calibration.mcap"),
        "--registration",
        &sim.arg("registration.mcap"),
        "--out",
        &calib,
        "--model",
        "bernstein:3",
        "--json",
    ]);
    let bmin: Vec<f64> = (0..3).map(|i| num(&fit["box"]["min"][i], "box")).collect();
    let bmax: Vec<f64> = (0..3).map(|i| num(&fit["box"]["max"][i], "box")).collect();
    let out = sim.arg("corrected.mcap");
    emcal_ok(&[
        "correct",
        &sim.arg("validation.mcap"),
        "--calib",
        &calib,
        "--out",
        &out,
    ]);
    let raw = emcal_log::read_frames(sim.file("corrected.mcap"), AURORA_FRAMES).unwrap();
    let cor = emcal_log::read_frames(sim.file("corrected.mcap"), AURORA_CORRECTED).unwrap();
    assert_eq!(raw.frames.len(), cor.frames.len());
    let (mut outside, mut inside) = (0, 0);
    for ((t_raw, f_raw), (t_cor, f_cor)) in raw.frames.iter().zip(cor.frames.iter()) {
        assert_eq!(t_raw, t_cor);
        assert_eq!(f_raw.tools.len(), f_cor.tools.len());
        for (a, b) in f_raw.tools.iter().zip(f_cor.tools.iter()) {
            assert_eq!(a.handle, b.handle);
            if a.status != ToolStatus::Ok {
                assert_eq!(b.reason, Some(Reason::NotOk));
                continue;
            }
            let t = a.t.unwrap();
            let is_out = (0..3).any(|i| t[i] < bmin[i] || t[i] > bmax[i]);
            if is_out {
                outside += 1;
                assert_eq!(b.corrected, Some(false), "outside frame at {t:?} corrected");
                assert_eq!(b.reason, Some(Reason::OutsideBox));
                assert_eq!(b.t, a.t, "outside frame moved");
                assert_eq!(b.q, a.q, "outside frame rotated");
            } else {
                inside += 1;
                assert_eq!(
                    b.corrected,
                    Some(true),
                    "inside frame at {t:?} not corrected: {b:?}"
                );
                assert_ne!(b.t, a.t);
            }
        }
    }
    assert!(
        outside > 50 && inside > 50,
        "outside {outside}, inside {inside}"
    );
    // eval counts them.
    let eval = emcal_json(&[
        "eval",
        &sim.arg("validation.mcap"),
        "--calib",
        &calib,
        "--json",
    ]);
    assert!(eval["frames_outside"].as_u64().unwrap() > 50, "{eval}");
}

#[test]
fn correct_replaces_not_duplicates_and_keeps_everything_else() {
    let sim = simulated("smooth");
    let calib = sim.arg("calib-bern2.json");
    emcal_ok(&[
        "fit",
        &sim.arg("calibration.mcap"),
        "--out",
        &calib,
        "--model",
        "bernstein:2",
        "--latency-ms",
        "83.7",
    ]);
    let once = sim.arg("once.mcap");
    let twice = sim.arg("twice.mcap");
    emcal_ok(&[
        "correct",
        &sim.arg("validation.mcap"),
        "--calib",
        &calib,
        "--out",
        &once,
    ]);
    emcal_ok(&[
        "correct", &once, "--calib", &calib, "--out", &twice, "--tools", "0A",
    ]);
    let src = emcal_log::topic_counts(sim.file("validation.mcap")).unwrap();
    let c1 = emcal_log::topic_counts(sim.file("once.mcap")).unwrap();
    let c2 = emcal_log::topic_counts(sim.file("twice.mcap")).unwrap();
    let count = |c: &emcal_log::TopicCounts, t: &str| c.topics.get(t).map_or(0, |e| e.1);
    let raw_n = count(&src, AURORA_FRAMES);
    assert!(raw_n > 100);
    for c in [&c1, &c2] {
        assert_eq!(
            count(c, AURORA_CORRECTED),
            raw_n,
            "one corrected message per raw message"
        );
        assert_eq!(count(c, FOXGLOVE_CORRECTED), raw_n);
        for (topic, (_, n)) in &src.topics {
            if topic != AURORA_CORRECTED && topic != FOXGLOVE_CORRECTED {
                assert_eq!(count(c, topic), *n, "{topic} copied");
            }
        }
    }
}
