//! The correction policy: which tools of a frame are corrected, what each outcome is counted as,
//! and the one computation that turns a measured pose into its correction. The relay calls
//! [`correct_pose`] from the rewriter for the wire and [`correct_record`] for the log; offline
//! correction (`emcal correct`) calls [`correct_record`] on logged frames.

use emcal_log::{FrameRecord, Reason, ToolStatus};
use emcal_math::correction::{Corrector, Outcome};
use emcal_math::pose::{pose_from_ndi, pose_to_ndi, same_hemisphere};

/// Counts of what the correction did, per tool sample.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CorrectStats {
    /// Raw messages read (= corrected messages written).
    pub frames: u64,
    /// Tool samples corrected.
    pub corrected: u64,
    /// Passed raw: outside the calibrated box.
    pub outside_box: u64,
    /// Passed raw: the correction exceeded the safety bound.
    pub bound_exceeded: u64,
    /// Passed raw: the tool was not ok.
    pub not_ok: u64,
    /// Passed raw: not selected by `--tools`.
    pub not_selected: u64,
}

/// Which tools to correct.
#[derive(Clone, Debug, Default)]
pub struct Selection(Vec<u8>);

impl Selection {
    /// Every tool (empty list) or only these.
    pub fn new(tools: Vec<u8>) -> Self {
        Selection(tools)
    }

    /// Whether `handle` is to be corrected.
    pub fn selects(&self, handle: u8) -> bool {
        self.0.is_empty() || self.0.contains(&handle)
    }
}

/// Corrects one raw frame: the same tools in the same order, each with its outcome. Allocation-free
/// (the proxy can call it per frame).
pub fn correct_record(
    raw: &FrameRecord,
    corrector: &Corrector,
    selection: &Selection,
    stats: &mut CorrectStats,
) -> FrameRecord {
    let mut out = *raw;
    stats.frames += 1;
    for tool in out.tools_mut() {
        if tool.status != ToolStatus::Ok {
            stats.not_ok += 1;
            *tool = tool.with_correction(false, Some(Reason::NotOk));
            continue;
        }
        if !selection.selects(tool.handle) {
            stats.not_selected += 1;
            *tool = tool.with_correction(false, Some(Reason::NotSelected));
            continue;
        }
        let Ok(pose) = pose_from_ndi(tool.q, tool.t) else {
            // A pose the device marked ok but that is not a rigid transform: pass it raw.
            stats.not_ok += 1;
            *tool = tool.with_correction(false, Some(Reason::NotOk));
            continue;
        };
        let (corrected, outcome) = corrector.correct(&pose);
        match outcome {
            Outcome::Corrected => {
                let (q, t) = pose_to_ndi(&corrected);
                tool.q = same_hemisphere(q, tool.q);
                tool.t = t;
                stats.corrected += 1;
                *tool = tool.with_correction(true, None);
            }
            Outcome::OutsideBox => {
                stats.outside_box += 1;
                *tool = tool.with_correction(false, Some(Reason::OutsideBox));
            }
            Outcome::BoundExceeded => {
                stats.bound_exceeded += 1;
                *tool = tool.with_correction(false, Some(Reason::BoundExceeded));
            }
            _ => {
                // Outcome::Invalid: not a usable pose.
                stats.not_ok += 1;
                *tool = tool.with_correction(false, Some(Reason::NotOk));
            }
        }
    }
    out
}

/// The correction of one tool's pose as the wire carries it; the same computation as
/// [`correct_record`], so the log and the bytes agree. Returns whether the pose changed.
pub fn correct_pose(
    corrector: Option<&Corrector>,
    tools: &[u8],
    handle: u8,
    q: &mut [f64; 4],
    t: &mut [f64; 3],
) -> bool {
    let Some(corrector) = corrector else {
        return false;
    };
    if !(tools.is_empty() || tools.contains(&handle)) {
        return false;
    }
    let Ok(pose) = pose_from_ndi(*q, *t) else {
        return false;
    };
    let (corrected, outcome) = corrector.correct(&pose);
    if outcome != Outcome::Corrected {
        return false;
    }
    let (nq, nt) = pose_to_ndi(&corrected);
    *q = same_hemisphere(nq, *q);
    *t = nt;
    true
}
