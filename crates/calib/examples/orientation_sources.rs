//! Where an orientation-aware calibration's remaining error comes from (issue 9 §1): the model, or
//! the registration the samples were measured through.
//!
//! `cargo run --release -p emcal-calib --example orientation_sources -- DIR HANDLE SPEC [CALIB.json]`
//!
//! `DIR` holds `calibration.mcap`, `validation.mcap` (each with `/truth/aurora`) and `truth.json`
//! with the true `F_A` and `F_B` (emcal-sim's `f_a`, `f_b`; other_lab's `sensors[0].f_b` and an
//! `f_a` written beside it). `SPEC` is fitted (a plain fit, no joint registration) on the
//! calibration frames against their truth `T` and against `G·T·D`, where `G = F_A,est⁻¹·F_A` and
//! `D = F_B⁻¹·F_B,est` are the registration errors of `CALIB.json` (all of them, `D` alone, `D`'s
//! along-coil part alone, its across-coil part alone, `G` alone); each fit corrects the validation
//! frames, scored against the truth like the tests score (`score_against_truth`), and also with a
//! constant offset along the coil aligned. With `CALIB.json`, its own model is scored too.

use std::collections::HashMap;
use std::path::Path;

use emcal_log::{AURORA_FRAMES, TRUTH_AURORA, ToolStatus};
use emcal_math::calibration::Calibration;
use emcal_math::correction::{Corrector, SafetyBound};
use emcal_math::field::{ErrorField as _, ErrorSample, FitOptions, ModelSpec, error_of, fit_model};
use emcal_math::pose::pose_from_ndi;
use emcal_math::{Pose, score_against_truth};
use nalgebra::{Translation3, Vector3};

type Res<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// `(measured, truth)` of `handle` in `log`, matched by log time.
fn pairs(log: &Path, handle: u8) -> Res<Vec<(Pose, Pose)>> {
    let read = |topic: &str| -> Res<Vec<(u64, Pose)>> {
        let frames = emcal_log::read_frames(log, topic)?;
        Ok(frames
            .frames
            .iter()
            .filter_map(|(t, f)| {
                let tool = f
                    .tools
                    .iter()
                    .find(|x| x.handle == handle && x.status == ToolStatus::Ok)?;
                Some((*t, pose_from_ndi(tool.q?, tool.t?).ok()?))
            })
            .collect())
    };
    let truth: HashMap<u64, Pose> = read(TRUTH_AURORA)?.into_iter().collect();
    Ok(read(AURORA_FRAMES)?
        .into_iter()
        .filter_map(|(t, m)| truth.get(&t).map(|q| (m, *q)))
        .collect())
}

fn pose_of(v: &serde_json::Value) -> Res<Pose> {
    let f = |k: &str, n: usize| -> Res<Vec<f64>> {
        let a = v[k].as_array().ok_or("no array")?;
        let out: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
        if out.len() == n {
            Ok(out)
        } else {
            Err("bad length".into())
        }
    };
    let (q, t) = (f("q", 4)?, f("t", 3)?);
    Ok(pose_from_ndi([q[0], q[1], q[2], q[3]], [t[0], t[1], t[2]])?)
}

/// Mean position (mm) and orientation (deg) error of `est` against `truth`, and the same after a
/// constant offset along each pose's coil axis is aligned too; and that offset (mm).
fn score(est: &[Pose], truth: &[Pose]) -> Res<(f64, f64, f64, f64)> {
    let s = score_against_truth(est, truth)?;
    let mut c = 0.0;
    let mut moved = est.to_vec();
    for _ in 0..4 {
        let sc = score_against_truth(&moved, truth)?;
        let (mut num, mut den) = (0.0, 0.0);
        for (m, t) in moved.iter().zip(truth) {
            let b = sc.alignment.rotation * (m.rotation * Vector3::z());
            let r = (sc.alignment * m).translation.vector - t.translation.vector;
            num += r.dot(&b);
            den += b.dot(&b);
        }
        c += num / den;
        for (m, e) in moved.iter_mut().zip(est) {
            m.translation.vector = e.translation.vector - c * (e.rotation * Vector3::z());
        }
    }
    let a = score_against_truth(&moved, truth)?;
    Ok((
        s.mean_position_error_mm,
        s.mean_orientation_error_deg,
        a.mean_position_error_mm,
        c,
    ))
}

fn corrected(c: &Corrector, val: &[(Pose, Pose)]) -> (Vec<Pose>, Vec<Pose>) {
    val.iter().map(|(m, t)| (c.correct(m).0, *t)).unzip()
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    let [_, dir, handle, spec, rest @ ..] = args.as_slice() else {
        return Err("usage: DIR HANDLE SPEC [CALIB.json]".into());
    };
    let dir = Path::new(dir);
    let handle = u8::from_str_radix(handle, 16)?;
    let spec: ModelSpec = spec.parse()?;
    let cal = pairs(&dir.join("calibration.mcap"), handle)?;
    let val = pairs(&dir.join("validation.mcap"), handle)?;
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json"))?)?;
    let f_b = pose_of(if truth["f_b"].is_object() {
        &truth["f_b"]
    } else {
        &truth["sensors"][0]["f_b"]
    })?;
    let f_a = pose_of(&truth["f_a"]).ok();
    let (vm, vt): (Vec<Pose>, Vec<Pose>) = val.iter().copied().unzip();
    let raw = score(&vm, &vt)?;
    println!(
        "raw validation: {:.4} mm {:.4} deg ({} frames)",
        raw.0,
        raw.1,
        val.len()
    );
    // Fits spec on the calibration frames against truth' = g·T·d; scores the validation frames.
    let run = |name: &str, g: Pose, d: Pose| -> Res<()> {
        let samples: Vec<ErrorSample> =
            cal.iter().map(|(m, t)| error_of(m, &(g * t * d))).collect();
        let mut opts = FitOptions::default();
        if let Some(l) = std::env::var("SMOOTHING").ok().and_then(|v| v.parse().ok()) {
            opts = opts.with_smoothing(l);
        }
        let model = fit_model(&spec, &samples, &opts)?;
        let c = Corrector::new(model, SafetyBound::from_samples(&samples));
        let (e, t) = corrected(&c, &val);
        let s = score(&e, &t)?;
        println!(
            "{spec} vs {name}: {:.4} mm {:.4} deg; along-coil aligned {:.4} mm (offset {:.3} mm)",
            s.0, s.1, s.2, s.3
        );
        Ok(())
    };
    let id = Pose::identity();
    run("truth", id, id)?;
    let Some(path) = rest.first() else {
        return Ok(());
    };
    let calib: Calibration = serde_json::from_str(&std::fs::read_to_string(path)?)?;
    let reg_a = calib.registration.f_a.to_pose()?;
    let reg_b = calib.registration.f_b.to_pose()?;
    let d = f_b.inverse() * reg_b;
    let dv = d.translation.vector;
    println!(
        "F_B error (sensor frame, est - true): x {:.4} y {:.4} z {:.4} mm, rotation {:.4} deg",
        dv.x,
        dv.y,
        dv.z,
        d.rotation.angle().to_degrees()
    );
    let g = f_a.map(|f_a| reg_a.inverse() * f_a);
    if let Some(g) = g {
        println!(
            "F_A error: rotation {:.4} deg, translation {:.4} mm",
            g.rotation.angle().to_degrees(),
            g.translation.vector.norm()
        );
    }
    let t = |v: Vector3<f64>| Pose::from_parts(Translation3::from(v), d.rotation);
    run("truth through D", id, d)?;
    run(
        "truth through D's along-coil part",
        id,
        Pose::from_parts(Translation3::new(0.0, 0.0, dv.z), Default::default()),
    )?;
    run(
        "truth through D without its along-coil part",
        id,
        t(Vector3::new(dv.x, dv.y, 0.0)),
    )?;
    if let Some(g) = g {
        run("truth through G", g, id)?;
        run("truth through G and D", g, d)?;
    }
    let c = Corrector::new(calib.model.clone(), calib.safety_bound);
    let (e, t) = corrected(&c, &val);
    let s = score(&e, &t)?;
    println!(
        "the calibration's own {} : {:.4} mm {:.4} deg; along-coil aligned {:.4} mm (offset {:.3} mm)",
        calib.model.spec(),
        s.0,
        s.1,
        s.2,
        s.3
    );
    Ok(())
}
