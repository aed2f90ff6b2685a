//! Helpers of the offline-pipeline tests (`fit`, `correct`, `eval`): running the built binary,
//! simulating a scenario once per test run, and scoring corrected logs against the simulator's truth.

#![allow(dead_code)] // each test file uses its own subset

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::{Arc, Mutex, OnceLock};

use emcal_log::{AURORA_CORRECTED, AURORA_FRAMES, TRUTH_AURORA, ToolStatus};
use emcal_math::score::score_with_alignment;
use emcal_math::{Pose, TruthScore, pose::pose_from_ndi, score_against_truth};

/// The repository root.
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A test data file.
pub fn data(name: &str) -> PathBuf {
    root().join("tests/data").join(name)
}

/// Runs the built `emcal` with `args` and returns its output.
pub fn emcal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_emcal"))
        .args(args)
        .output()
        .expect("spawn emcal")
}

/// Runs `emcal` and asserts success; returns stdout.
pub fn emcal_ok(args: &[&str]) -> String {
    let out = emcal(args);
    assert!(
        out.status.success(),
        "emcal {args:?} failed ({}):\nstdout: {}\nstderr: {}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("utf-8 stdout")
}

/// Runs `emcal`, asserts failure with exit code 1, a one-line error on stderr that contains every
/// `needle`, and returns stderr.
pub fn emcal_fails(args: &[&str], needles: &[&str]) -> String {
    let out = emcal(args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        out.status.code(),
        Some(1),
        "emcal {args:?} should fail with 1; stderr: {stderr}"
    );
    let line = stderr
        .lines()
        .find(|l| l.starts_with("emcal: error:"))
        .unwrap_or_else(|| panic!("no error line in: {stderr}"));
    for n in needles {
        assert!(line.contains(n), "error line lacks {n:?}: {line}");
    }
    stderr
}

/// Runs `emcal ... --json` and parses stdout.
pub fn emcal_json(args: &[&str]) -> serde_json::Value {
    let stdout = emcal_ok(args);
    serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("bad JSON ({e}): {stdout}"))
}

/// Fits the session in `dir` (`calibration.mcap`, `registration.mcap`) into `dir/calib` with
/// `flags` and corrects its `validation.mcap` into `dir/corrected`; returns the fit report
/// (`fit --json`).
pub fn fit_and_correct_in(
    dir: &Path,
    calib: &str,
    corrected: &str,
    flags: &[&str],
) -> serde_json::Value {
    let f = |name: &str| dir.join(name).to_str().expect("utf-8 path").to_owned();
    let (calib, cal, reg) = (f(calib), f("calibration.mcap"), f("registration.mcap"));
    let mut args = vec![
        "fit",
        &cal,
        "--registration",
        &reg,
        "--out",
        &calib,
        "--json",
    ];
    args.extend_from_slice(flags);
    let fit = emcal_json(&args);
    let (validation, corrected) = (f("validation.mcap"), f(corrected));
    emcal_ok(&[
        "correct",
        &validation,
        "--calib",
        &calib,
        "--out",
        &corrected,
    ]);
    fit
}

/// A simulated scenario's output directory (kept for the whole test run).
#[derive(Debug)]
pub struct Simulated {
    /// The temp dir (kept alive).
    _dir: tempfile::TempDir,
    /// `DIR` of `simulate-log --out DIR`.
    pub path: PathBuf,
}

impl Simulated {
    /// A file in the directory.
    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// A file's path as a string.
    pub fn arg(&self, name: &str) -> String {
        self.file(name).display().to_string()
    }
}

/// One scenario's simulation, made by the first caller.
type Cell = Arc<OnceLock<Arc<Simulated>>>;

/// Simulates `tests/data/scenarios/<name>.toml` once per test run (later callers wait and share).
pub fn simulated(name: &str) -> Arc<Simulated> {
    static CACHE: OnceLock<Mutex<HashMap<String, Cell>>> = OnceLock::new();
    let cell = {
        let mut map = CACHE.get_or_init(Default::default).lock().expect("cache");
        map.entry(name.to_string()).or_default().clone()
    };
    cell.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join(name);
        let scenario = data(&format!("scenarios/{name}.toml"));
        emcal_ok(&[
            "simulate-log",
            "--out",
            out.to_str().expect("utf-8 path"),
            "--scenario",
            scenario.to_str().expect("utf-8 path"),
        ]);
        Arc::new(Simulated {
            _dir: dir,
            path: out,
        })
    })
    .clone()
}

/// The poses of `handle` on a frame topic, by `log_time` (first arrival), `ok` tools only.
pub fn poses(path: &Path, topic: &str, handle: u8) -> Vec<(u64, Pose)> {
    let frames = emcal_log::read_frames(path, topic).expect("read frames");
    frames
        .frames
        .iter()
        .filter_map(|(t, f)| {
            let tool = f
                .tools
                .iter()
                .find(|x| x.handle == handle && x.status == ToolStatus::Ok)?;
            Some((*t, pose_from_ndi(tool.q?, tool.t?).ok()?))
        })
        .collect()
}

/// The poses of `topic` in `log` and their truth (`/truth/aurora`, same `log_time`).
fn with_truth(log: &Path, topic: &str, handle: u8) -> (Vec<Pose>, Vec<Pose>) {
    let measured = poses(log, topic, handle);
    let truth: HashMap<u64, Pose> = poses(log, TRUTH_AURORA, handle).into_iter().collect();
    let (est, tru): (Vec<Pose>, Vec<Pose>) = measured
        .iter()
        .filter_map(|(t, p)| truth.get(t).map(|q| (*p, *q)))
        .unzip();
    assert!(
        est.len() > 100,
        "only {} frames matched the truth",
        est.len()
    );
    (est, tru)
}

/// Scores the poses of `topic` in `log` against `/truth/aurora` (same `log_time`) as method.md says:
/// positions after the best rigid alignment, orientations after it and the best constant
/// sensor-side rotation (`emcal_math::score_against_truth`).
pub fn score_topic(log: &Path, topic: &str, handle: u8) -> TruthScore {
    let (est, tru) = with_truth(log, topic, handle);
    score_against_truth(&est, &tru).expect("score")
}

/// Scores the raw frames of a log against its truth under their own alignment (the noise floor of
/// a distortion-free log; for a distorted log this alignment absorbs the field's rigid part).
pub fn score_raw(log: &Path, handle: u8) -> TruthScore {
    score_topic(log, AURORA_FRAMES, handle)
}

/// Scores the corrected frames of a log against its truth.
pub fn score_corrected(log: &Path, handle: u8) -> TruthScore {
    score_topic(log, AURORA_CORRECTED, handle)
}

/// `(raw, corrected)` of a corrected log: the corrected frames scored against the truth, and the
/// raw frames of the same log scored under the corrected frames' alignment
/// (`score_with_alignment`), so that before and after are measured in the same coordinates (those
/// of the calibration's registration, where `emcal eval` measures too).
pub fn score_before_after(log: &Path, handle: u8) -> (TruthScore, TruthScore) {
    let corrected = score_corrected(log, handle);
    let (est, tru) = with_truth(log, AURORA_FRAMES, handle);
    let raw = score_with_alignment(
        &est,
        &tru,
        &corrected.alignment,
        &corrected.rotation_alignment,
    )
    .expect("score raw");
    (raw, corrected)
}

/// A number from a JSON value, with a clear panic.
pub fn num(v: &serde_json::Value, what: &str) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"))
}
