//! The demo's scores against the simulator's truth, and the check that the client read through
//! the proxy what the proxy logged.

use std::collections::HashMap;
use std::path::Path;

use anyhow::Context as _;
use emcal_calib::Handle;
use emcal_log::{AURORA_CORRECTED, AURORA_FRAMES, FrameRecord, TRUTH_AURORA, ToolStatus};
use emcal_math::pose::pose_from_ndi;
use emcal_math::score::score_with_alignment;
use emcal_math::{Pose, TruthScore, score_against_truth};
use serde::Serialize;

use super::tables::improvement;

/// Scores the raw (`/aurora/frames`) and corrected (`/aurora/corrected`) frames of `handle` in
/// `log` against `/truth/aurora` of `truth_log`, frame by frame: a tool is matched with the truth
/// of the same (handle, frame number) logged within a second of it (the same log, or the
/// simulator's truth log of the same run). The corrected poses get their best rigid alignment
/// (`method.md`, "Scoring against a simulator's truth"); the raw poses of the same frames are
/// scored under that same alignment, so that both sit in the same coordinates.
pub fn score_log(
    log: &Path,
    truth_log: &Path,
    handle: u8,
) -> anyhow::Result<(TruthScore, TruthScore)> {
    let read = |path: &Path, topic: &str| -> anyhow::Result<HashMap<u32, (u64, Pose)>> {
        let frames = emcal_log::read_frames(path, topic)
            .with_context(|| format!("reading {topic} of {}", path.display()))?;
        Ok(frames
            .frames
            .iter()
            .filter_map(|(t, f)| {
                let tool = f
                    .tools
                    .iter()
                    .find(|x| x.handle == handle && x.status == ToolStatus::Ok)?;
                Some((tool.frame?, (*t, pose_from_ndi(tool.q?, tool.t?).ok()?)))
            })
            .collect())
    };
    let truth = read(truth_log, TRUTH_AURORA)?;
    let raw = read(log, AURORA_FRAMES)?;
    let corrected = read(log, AURORA_CORRECTED)?;
    let mut keys: Vec<u32> = corrected
        .iter()
        .filter(|(f, (t, _))| {
            raw.contains_key(f)
                && truth
                    .get(f)
                    .is_some_and(|(tt, _)| t.abs_diff(*tt) < 1_000_000_000)
        })
        .map(|(f, _)| *f)
        .collect();
    keys.sort_unstable();
    let pick = |m: &HashMap<u32, (u64, Pose)>| -> Vec<Pose> {
        keys.iter().filter_map(|k| m.get(k).map(|v| v.1)).collect()
    };
    let (tru, est_raw, est_cor) = (pick(&truth), pick(&raw), pick(&corrected));
    let what = || {
        format!(
            "scoring {} of {} against {TRUTH_AURORA} of {}",
            Handle(handle),
            log.display(),
            truth_log.display()
        )
    };
    let cor = score_against_truth(&est_cor, &tru).with_context(what)?;
    let raw = score_with_alignment(&est_raw, &tru, &cor.alignment, &cor.rotation_alignment)
        .with_context(what)?;
    Ok((raw, cor))
}

/// Compares what the client read through the proxy with the proxy's `/aurora/corrected`: frames
/// compared, frames equal (to float32), largest position difference (mm).
pub(super) fn client_check(
    client: &[FrameRecord],
    proxy_log: &Path,
) -> anyhow::Result<(usize, usize, f64)> {
    let corrected = emcal_log::read_frames(proxy_log, AURORA_CORRECTED)
        .with_context(|| format!("reading {AURORA_CORRECTED} of {}", proxy_log.display()))?;
    let mut by_frame = HashMap::new();
    for (_, f) in &corrected.frames {
        for t in &f.tools {
            if let (Some(frame), Some(p)) = (t.frame, t.t) {
                by_frame.insert((t.handle, frame), (p, t.q));
            }
        }
    }
    let (mut n, mut equal, mut max) = (0usize, 0usize, 0f64);
    for rec in client {
        for t in rec.tools() {
            if t.status != ToolStatus::Ok {
                continue;
            }
            let Some(frame) = t.frame else { continue };
            n += 1;
            let Some((p, q)) = by_frame.get(&(t.handle, frame)) else {
                continue;
            };
            let d = ((t.t[0] - p[0]).powi(2) + (t.t[1] - p[1]).powi(2) + (t.t[2] - p[2]).powi(2))
                .sqrt();
            let dq = q.map_or(f64::INFINITY, |q| {
                q.iter()
                    .zip(t.q)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            });
            max = max.max(d);
            // float32 of a few hundred mm: ~3e-5 mm; a quaternion component: ~6e-8.
            if d < 1e-3 && dq < 1e-6 {
                equal += 1;
            }
        }
    }
    Ok((n, equal, max))
}

/// Alignment of a score, as the device writes poses.
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct Alignment {
    q: [f64; 4],
    t: [f64; 3],
}

/// One score against the truth.
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct ScoreJson {
    pub(super) position_error_mm: f64,
    pub(super) orientation_error_deg: f64,
    pub(super) frames: usize,
    alignment: Alignment,
}

impl From<&TruthScore> for ScoreJson {
    fn from(s: &TruthScore) -> ScoreJson {
        let (q, t) = emcal_math::pose::pose_to_ndi(&s.alignment);
        ScoreJson {
            position_error_mm: s.mean_position_error_mm,
            orientation_error_deg: s.mean_orientation_error_deg,
            frames: s.n,
            alignment: Alignment { q, t },
        }
    }
}

/// Mean error before and after correction.
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct Row {
    pub(super) original: f64,
    pub(super) corrected: f64,
    improvement_pct: f64,
}

impl Row {
    fn new(original: f64, corrected: f64) -> Row {
        Row {
            original,
            corrected,
            improvement_pct: improvement(original, corrected),
        }
    }
}

/// Table 2 against the simulator's truth.
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct TruthTable {
    pub(super) position_error_mm: Row,
    pub(super) orientation_error_deg: Row,
    raw_score: ScoreJson,
    pub(super) corrected_score: ScoreJson,
}

impl TruthTable {
    /// The table of a raw and a corrected score.
    pub(super) fn new(raw: &TruthScore, cor: &TruthScore) -> TruthTable {
        TruthTable {
            position_error_mm: Row::new(raw.mean_position_error_mm, cor.mean_position_error_mm),
            orientation_error_deg: Row::new(
                raw.mean_orientation_error_deg,
                cor.mean_orientation_error_deg,
            ),
            raw_score: raw.into(),
            corrected_score: cor.into(),
        }
    }
}
