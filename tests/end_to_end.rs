//! End to end on simulated logs: `simulate-log` → `fit` → `correct` → scored against the
//! simulator's truth (rigid alignment, `method.md` "Scoring against a simulator's truth"), and
//! `eval` against the reference through the calibration's own registration.
//!
//! Acceptance (issue 2): corrected error ≤ the noise floor + 0.05 mm and + 0.02° for the smooth and
//! bump families; ≥ 60 % improvement on the ripple family; `eval` within 10 % of the truth figure.
//! The noise floor is the mean error the noise alone leaves: the raw frames of each scenario's
//! distortion-free twin (`none.toml` for `smooth.toml`, `none-bump.toml`, `none-ripple.toml`: same
//! seed, rig, noise and trajectories) scored against their truth. Raw frames of a distorted log are
//! scored under the corrected frames' alignment (their own would absorb the field's rigid part).
//! Every scenario has a fixed seed: the tests are deterministic.

use emcal_log::{AURORA_CORRECTED, AURORA_FRAMES, FOXGLOVE_CORRECTED, Reason, ToolStatus};

use crate::fit_common::{
    Simulated, emcal_json, emcal_ok, fit_and_correct_in, num, score_before_after, score_raw,
    simulated,
};

/// The EM sensor's handle in every scenario (the simulator's default first handle).
const EM: u8 = 0x0A;

struct Run {
    fit: serde_json::Value,
    eval: serde_json::Value,
    /// The raw frames scored under the corrected frames' alignment.
    raw: emcal_math::TruthScore,
    corrected: emcal_math::TruthScore,
    /// The raw frames scored under their own alignment (the noise floor of a distortion-free twin).
    raw_own: emcal_math::TruthScore,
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
    let (raw, corrected) = score_before_after(&sim.file("corrected.mcap"), EM);
    let raw_own = score_raw(&sim.file("corrected.mcap"), EM);
    eprintln!(
        "{}: model {}, latency {} ms\n  truth: raw {:.4} mm {:.4} deg (own alignment {:.4} mm \
         {:.4} deg) -> corrected {:.4} mm {:.4} deg (n {})\n  eval: raw {:.4} mm {:.4} deg -> \
         corrected {:.4} mm {:.4} deg (outside {})",
        sim.path.display(),
        fit["model"],
        fit["latency_ms"],
        raw.mean_position_error_mm,
        raw.mean_orientation_error_deg,
        raw_own.mean_position_error_mm,
        raw_own.mean_orientation_error_deg,
        corrected.mean_position_error_mm,
        corrected.mean_orientation_error_deg,
        corrected.n,
        eval["position_error_mm"]["original"],
        eval["orientation_error_deg"]["original"],
        eval["position_error_mm"]["corrected"],
        eval["orientation_error_deg"]["corrected"],
        eval["frames_outside"],
    );
    assert!(std::fs::metadata(sim.file("report.html")).is_ok_and(|m| m.len() > 10_000));
    assert_eq!(
        eval["frames_outside"], 0,
        "validation inside the calibrated box"
    );
    Run {
        fit,
        eval,
        raw,
        corrected,
        raw_own,
    }
}

/// `eval`'s `(original, corrected, improvement %)` position figures.
fn eval_position(run: &Run) -> (f64, f64, f64) {
    let p = &run.eval["position_error_mm"];
    (
        num(&p["original"], "original"),
        num(&p["corrected"], "corrected"),
        num(&p["improvement_pct"], "improvement"),
    )
}

/// `eval` (against the reference, through the calibration's registration) agrees with the truth
/// figures within 10 % (issue 2), in the form that holds at any distortion size:
/// - the raw figures, far above any noise: `eval`'s original within 10 % of the truth's raw figure
///   (raw frames under the corrected frames' alignment, the coordinates `eval` measures in);
/// - the improvement percentages within 10 % of each other (relative);
/// - the corrected figures after subtracting each method's own noise floor, the same pipeline on
///   the scenario's distortion-free twin (same seed, rig, noise and trajectories) scored the same
///   way: `eval_corrected − eval_floor` within 10 % of the truth's corrected figure of
///   `truth_corrected − truth_floor`. Near the floor `eval` cannot agree with the truth directly:
///   it measures against the reference tracker, whose own noise (0.03 mm and 0.01° per axis and
///   body, the rotation noise levered over the sensor offset and, with a base body, over the base's
///   distance) and timing jitter add to its figure, 15-45 % of the floor in these scenarios. So
///   the test asks that `eval` reads the truth's corrected figure plus what the reference adds
///   (measured on the twin), within 10 % of the truth's figure. (10 % of the excess alone would
///   test the floors' sampling noise: the excesses are a few hundredths of a millimetre.)
fn assert_eval_agrees(run: &Run, twin: &Run) {
    let (e_raw, e_cor, e_pct) = eval_position(run);
    let (t_raw, t_cor) = (
        run.raw.mean_position_error_mm,
        run.corrected.mean_position_error_mm,
    );
    let t_pct = 100.0 * (1.0 - t_cor / t_raw);
    let (_, e_floor, _) = eval_position(twin);
    let t_floor = twin.corrected.mean_position_error_mm;
    let (e_ex, t_ex) = (e_cor - e_floor, t_cor - t_floor);
    eprintln!(
        "eval vs truth: raw {e_raw:.4} vs {t_raw:.4} mm; improvement {e_pct:.2} vs {t_pct:.2} %; \
         corrected {e_cor:.4} vs {t_cor:.4} mm, floors {e_floor:.4} vs {t_floor:.4} mm, excess \
         {e_ex:.4} vs {t_ex:.4} mm"
    );
    assert!(
        (e_raw - t_raw).abs() <= 0.10 * t_raw,
        "eval raw {e_raw:.4} mm vs truth {t_raw:.4} mm"
    );
    assert!(
        (e_pct - t_pct).abs() <= 0.10 * t_pct,
        "eval improvement {e_pct:.2} % vs truth {t_pct:.2} %"
    );
    assert!(
        (e_ex - t_ex).abs() <= 0.10 * t_cor,
        "eval excess over its floor {e_ex:.4} mm vs truth's {t_ex:.4} mm (corrected {e_cor:.4} vs \
         {t_cor:.4} mm, floors {e_floor:.4} vs {t_floor:.4} mm)"
    );
}

/// Corrected error ≤ the noise floor + 0.05 mm and + 0.02° (issue 2). The noise floor is the mean
/// error the noise alone leaves: the raw frames of the distortion-free twin scored against their
/// truth under their own alignment.
fn assert_at_noise_floor(run: &Run, twin: &Run) {
    let floor_p = twin.raw_own.mean_position_error_mm;
    let floor_r = twin.raw_own.mean_orientation_error_deg;
    eprintln!("noise floor {floor_p:.4} mm {floor_r:.4} deg");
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
    let twin = pipeline(&simulated("none"), &[]);
    assert_at_noise_floor(&run, &twin);
    assert_eval_agrees(&run, &twin);
    let lat = num(&run.fit["latency_ms"], "latency");
    assert!((lat - 83.7).abs() < 2.0, "latency {lat} vs 83.7 ms");
}

#[test]
fn end_to_end_bump_field_with_base_body_reaches_noise_floor() {
    // Two reference bodies: automatic pairing must refuse, so the pairing is explicit.
    let pairing = ["--ref-tool", "01", "--ref-base", "02"];
    let run = pipeline(&simulated("bump"), &pairing);
    let twin = pipeline(&simulated("none-bump"), &pairing);
    assert_at_noise_floor(&run, &twin);
    assert_eval_agrees(&run, &twin);
    let lat = num(&run.fit["latency_ms"], "latency");
    assert!((lat - 41.3).abs() < 2.0, "latency {lat} vs 41.3 ms");
    assert_eq!(run.fit["pairing"]["ref_base"], "02");
}

#[test]
fn end_to_end_ripple_field_improves_by_60_percent() {
    // Improvement as the paper's Table 2: raw and corrected in the same coordinates, by the truth
    // (raw frames under the corrected frames' alignment) and by `eval` (both through the
    // calibration's registration).
    let run = pipeline(&simulated("ripple"), &[]);
    let twin = pipeline(&simulated("none-ripple"), &[]);
    let truth_pct =
        100.0 * (1.0 - run.corrected.mean_position_error_mm / run.raw.mean_position_error_mm);
    assert!(truth_pct >= 60.0, "truth improvement {truth_pct:.1} %");
    let (_, _, eval_pct) = eval_position(&run);
    assert!(eval_pct >= 60.0, "eval improvement {eval_pct:.1} %");
    assert_eval_agrees(&run, &twin);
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
/// Beyond the taper's margin outside the box (reliability 11) frames are never moved; inside the
/// margin they are moved partially (`"tapered": true`, no reason) or not at all.
fn frames_outside_the_box_are_never_moved_and_all_flagged() {
    let sim = simulated("outside");
    let fit = fit_and_correct_in(
        &sim.path,
        "calib.json",
        "corrected.mcap",
        &["--model", "bernstein:3"],
    );
    let bmin: Vec<f64> = (0..3).map(|i| num(&fit["box"]["min"][i], "box")).collect();
    let bmax: Vec<f64> = (0..3).map(|i| num(&fit["box"]["max"][i], "box")).collect();
    let raw = emcal_log::read_frames(sim.file("corrected.mcap"), AURORA_FRAMES).unwrap();
    let cor = emcal_log::read_frames(sim.file("corrected.mcap"), AURORA_CORRECTED).unwrap();
    assert_eq!(raw.frames.len(), cor.frames.len());
    let (mut outside, mut inside, mut tapered) = (0, 0, 0);
    let margin = |i: usize| emcal_math::correction::EDGE_TAPER_MM.min(0.1 * (bmax[i] - bmin[i]));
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
            let in_margin =
                (0..3).all(|i| t[i] > bmin[i] - margin(i) && t[i] < bmax[i] + margin(i));
            if is_out && in_margin && b.tapered {
                assert_eq!(b.reason, None, "a tapered tool has no reason");
                tapered += 1;
                assert_eq!(b.corrected, Some(true));
                assert_ne!(b.t, a.t, "a tapered frame is moved");
            } else if is_out {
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
        outside > 50 && inside > 50 && tapered > 0,
        "outside {outside}, inside {inside}, tapered {tapered}"
    );
    // eval counts them.
    let eval = emcal_json(&[
        "eval",
        &sim.arg("validation.mcap"),
        "--calib",
        &sim.arg("calib.json"),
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

/// A handle the calibration does not name is corrected as 5DOF when its indicator value is 0
/// (issue 9: a 5DOF needle in the field a 6DOF sensor calibrated): its position is corrected, and
/// its rotation kept as reported, roll and axis, since the calibration's rotation errors were
/// fitted in the 6DOF sensor's own frame and do not carry over to another tool's axis (turning
/// the axis by them made it worse here: 0.257° → 0.315°). The calibration's own 6DOF sensor takes
/// the whole correction.
#[test]
fn unnamed_5dof_handles_keep_their_rotation_and_are_corrected_by_position() {
    let sim = simulated("mixed-tools");
    let run = pipeline(&sim, &["--em-tool", "0A"]);
    assert!(run.corrected.mean_position_error_mm < 0.5 * run.raw.mean_position_error_mm);
    let log = sim.file("corrected.mcap");
    let raw = emcal_log::read_frames(&log, AURORA_FRAMES).expect("raw");
    let corrected = emcal_log::read_frames(&log, AURORA_CORRECTED).expect("corrected");
    let mut moved = 0;
    for ((_, r), (_, c)) in raw.frames.iter().zip(&corrected.frames) {
        for (a, b) in r.tools.iter().zip(&c.tools) {
            if a.status != ToolStatus::Ok || a.handle == EM || b.corrected != Some(true) {
                continue;
            }
            assert_eq!(a.rms, Some(0.0), "the simulator's 5DOF sensors report 0");
            assert_eq!(
                a.q, b.q,
                "{:02X}: the rotation passes as reported",
                a.handle
            );
            assert_ne!(a.t, b.t, "{:02X}: position not corrected", a.handle);
            moved += 1;
        }
    }
    assert!(moved > 500, "{moved} 5DOF poses corrected");
    // Their positions improve against the truth like the calibrated sensor's.
    for handle in [0x0B, 0x0C] {
        let (raw, corrected) = score_before_after(&log, handle);
        eprintln!(
            "{handle:02X}: raw {:.4} mm -> corrected {:.4} mm",
            raw.mean_position_error_mm, corrected.mean_position_error_mm
        );
        assert!(corrected.mean_position_error_mm < 0.5 * raw.mean_position_error_mm);
    }
}
