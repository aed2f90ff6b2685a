//! emcal's registration against OpenCV's hand-eye and robot-world/hand-eye solvers
//! (`tests/python/opencv_registration.py`), on identical seeded noisy poses at 30, 100 and 300
//! poses: emcal's rotation and translation errors of F_A and F_B versus truth must be at least as
//! good as the best OpenCV method's at each size (5 % slack plus 1e-3 mm / 1e-4° for ties).
//!
//! Errors are averaged over 8 seeded trials per size: a single trial compares one random draw of
//! each estimator's error, and the smallest of seven such draws per metric beats any one estimator
//! by luck about as often as not. The mean over trials compares the estimators themselves.
//!
//! Needs Python with OpenCV: `EMCAL_PYTHON=$(bash .ci/python-env) cargo test --test tests
//! registration_opencv`. Without it the test fails (it never skips).

use std::path::Path;
use std::process::Command;

use emcal_math::{Pose, PoseJson, PosePair, RegistrationOptions, register};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

/// Standard normal by Box-Muller (the root package has no rand_distr).
fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(Quaternion::new(
        gauss(rng),
        gauss(rng),
        gauss(rng),
        gauss(rng),
    ))
}

fn noisy(pose: &Pose, mm: f64, deg: f64, rng: &mut ChaCha8Rng) -> Pose {
    let dp = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * mm;
    let dr = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * deg.to_radians();
    Pose::from_parts(
        (pose.translation.vector + dp).into(),
        pose.rotation * UnitQuaternion::from_scaled_axis(dr),
    )
}

struct Data {
    f_a: Pose,
    f_b: Pose,
    pairs: Vec<PosePair>,
}

/// Random F_A, F_B; sensor poses in a 200 mm cube around (0, 0, −250) mm with rotations of ±40°;
/// noise EM 0.06 mm / 0.02°, optical 0.03 mm / 0.01° per axis (or none).
fn generate(n: usize, seed: u64, noise: bool) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let f_a = Pose::from_parts(
        Vector3::new(
            rng.random_range(-500.0..500.0),
            rng.random_range(-500.0..500.0),
            rng.random_range(-2000.0..-500.0),
        )
        .into(),
        random_rotation(&mut rng),
    );
    let f_b = Pose::from_parts(
        Vector3::new(
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
        )
        .into(),
        random_rotation(&mut rng),
    );
    let base = random_rotation(&mut rng);
    let lim = 40f64.to_radians();
    let k = if noise { 1.0 } else { 0.0 };
    let pairs = (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            let r = Vector3::new(
                rng.random_range(-lim..lim),
                rng.random_range(-lim..lim),
                rng.random_range(-lim..lim),
            );
            let em = Pose::from_parts(p.into(), base * UnitQuaternion::from_scaled_axis(r));
            let reference = f_a * em * f_b.inverse();
            PosePair {
                em: noisy(&em, 0.06 * k, 0.02 * k, &mut rng),
                reference: noisy(&reference, 0.03 * k, 0.01 * k, &mut rng),
            }
        })
        .collect();
    Data { f_a, f_b, pairs }
}

/// `[F_A rotation °, F_A translation mm, F_B rotation °, F_B translation mm]` errors.
fn errors(f_a: &Pose, f_b: &Pose, data: &Data) -> [f64; 4] {
    [
        f_a.rotation.angle_to(&data.f_a.rotation).to_degrees(),
        (f_a.translation.vector - data.f_a.translation.vector).norm(),
        f_b.rotation.angle_to(&data.f_b.rotation).to_degrees(),
        (f_b.translation.vector - data.f_b.translation.vector).norm(),
    ]
}

fn pose_json(p: &Pose) -> Value {
    let j = PoseJson::from(p);
    json!({"q": j.q, "t": j.t})
}

fn parse_pose(v: &Value) -> Pose {
    let arr = |key: &str| -> Vec<f64> {
        v[key]
            .as_array()
            .unwrap_or_else(|| panic!("pose without {key}: {v}"))
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect()
    };
    let (q, t) = (arr("q"), arr("t"));
    PoseJson {
        q: [q[0], q[1], q[2], q[3]],
        t: [t[0], t[1], t[2]],
    }
    .to_pose()
    .expect("valid pose from OpenCV")
}

fn python() -> String {
    let hint = "run `bash .ci/python-env` and set EMCAL_PYTHON to the interpreter it prints \
                (EMCAL_PYTHON=$(bash .ci/python-env) cargo test --test tests registration_opencv)";
    let py =
        std::env::var("EMCAL_PYTHON").unwrap_or_else(|_| panic!("EMCAL_PYTHON is not set: {hint}"));
    let ok = Command::new(&py)
        .args(["-c", "import cv2, numpy"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(ok, "`{py} -c 'import cv2'` failed: {hint}");
    py
}

/// Runs the OpenCV script once on several data sets; returns, per data set, each method's
/// (name, F_A, F_B).
fn opencv(py: &str, sets: &[&Data], dir: &Path, tag: &str) -> Vec<Vec<(String, Pose, Pose)>> {
    let input = dir.join(format!("pairs-{tag}.json"));
    let output = dir.join(format!("opencv-{tag}.json"));
    let datasets: Vec<Value> = sets
        .iter()
        .map(|data| {
            let pairs: Vec<Value> = data
                .pairs
                .iter()
                .map(|p| json!({"em": pose_json(&p.em), "reference": pose_json(&p.reference)}))
                .collect();
            json!({ "pairs": pairs })
        })
        .collect();
    std::fs::write(&input, json!({ "datasets": datasets }).to_string()).expect("write pairs");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/opencv_registration.py");
    let out = Command::new(py)
        .arg(&script)
        .arg(&input)
        .arg(&output)
        .output()
        .expect("run the OpenCV script");
    assert!(
        out.status.success(),
        "OpenCV script failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let result: Value =
        serde_json::from_str(&std::fs::read_to_string(&output).expect("read OpenCV output"))
            .expect("OpenCV output is JSON");
    let results = result["results"].as_array().expect("results array");
    assert_eq!(results.len(), sets.len());
    results
        .iter()
        .map(|r| {
            let methods = r["methods"].as_object().expect("methods object");
            assert_eq!(methods.len(), 7, "OpenCV methods failed: {}", r["failed"]);
            methods
                .iter()
                .map(|(name, m)| (name.clone(), parse_pose(&m["f_a"]), parse_pose(&m["f_b"])))
                .collect()
        })
        .collect()
}

#[test]
fn registration_opencv_mapping_is_exact_on_noise_free_data() {
    let py = python();
    let dir = tempfile::tempdir().expect("temp dir");
    let data = generate(30, 100, false);
    let results = opencv(&py, &[&data], dir.path(), "noise-free");
    for (name, f_a, f_b) in &results[0] {
        let e = errors(f_a, f_b, &data);
        assert!(
            e[0] < 1e-3 && e[2] < 1e-3 && e[1] < 1e-2 && e[3] < 1e-2,
            "{name} does not recover noise-free F_A, F_B (so the mapping is wrong): {e:?}"
        );
    }
    let reg = register(&data.pairs, &RegistrationOptions::default()).expect("emcal registers");
    let e = errors(&reg.f_a, &reg.f_b, &data);
    assert!(e.iter().all(|&v| v < 1e-8), "emcal noise-free: {e:?}");
}

/// Mean errors over `trials` seeded data sets of `n` poses: emcal against every OpenCV method.
fn compare_at(n: usize, trials: u64) {
    let py = python();
    let dir = tempfile::tempdir().expect("temp dir");
    let labels = ["F_A rot °", "F_A trans mm", "F_B rot °", "F_B trans mm"];
    let mut failures = Vec::new();
    {
        let sets: Vec<Data> = (0..trials)
            .map(|t| generate(n, 1000 * n as u64 + t, true))
            .collect();
        let mut ours = [0.0; 4];
        for data in &sets {
            let reg =
                register(&data.pairs, &RegistrationOptions::default()).expect("emcal registers");
            let e = errors(&reg.f_a, &reg.f_b, data);
            for i in 0..4 {
                ours[i] += e[i] / trials as f64;
            }
        }
        let refs: Vec<&Data> = sets.iter().collect();
        let results = opencv(&py, &refs, dir.path(), &n.to_string());
        let mut theirs: Vec<(String, [f64; 4])> = Vec::new();
        for (data, methods) in sets.iter().zip(&results) {
            for (name, f_a, f_b) in methods {
                let e = errors(f_a, f_b, data);
                let slot = match theirs.iter().position(|t| &t.0 == name) {
                    Some(k) => k,
                    None => {
                        theirs.push((name.clone(), [0.0; 4]));
                        theirs.len() - 1
                    }
                };
                for (acc, v) in theirs[slot].1.iter_mut().zip(e.iter()) {
                    *acc += v / trials as f64;
                }
            }
        }
        println!("n = {n} (mean over {trials} trials)");
        println!(
            "  {:<11} {:>12} {:>12} {:>12} {:>12}",
            "method", labels[0], labels[1], labels[2], labels[3]
        );
        println!(
            "  {:<11} {:>12.5} {:>12.5} {:>12.5} {:>12.5}",
            "emcal", ours[0], ours[1], ours[2], ours[3]
        );
        for (name, e) in &theirs {
            println!(
                "  {:<11} {:>12.5} {:>12.5} {:>12.5} {:>12.5}",
                name, e[0], e[1], e[2], e[3]
            );
        }
        for i in 0..4 {
            let best = theirs.iter().map(|t| t.1[i]).fold(f64::INFINITY, f64::min);
            let tie = if i % 2 == 0 { 1e-4 } else { 1e-3 };
            if ours[i] > 1.05 * best + tie {
                failures.push(format!(
                    "n = {n}: emcal {} error {:.5} > best OpenCV {best:.5}",
                    labels[i], ours[i]
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn registration_opencv_30_poses() {
    compare_at(30, 8);
}

#[test]
fn registration_opencv_100_poses() {
    compare_at(100, 8);
}

/// The slow one (about 15 s of CPU): OpenCV's hand-eye solvers use every pair of stations
/// (O(n²)), about 2 s per 300-pose data set. Fewer trials do not do: with 3, the per-metric
/// minimum over seven methods beats any single estimator by luck (seen: emcal 0.0024° vs 0.0022°).
#[test]
fn registration_opencv_300_poses() {
    compare_at(300, 8);
}
