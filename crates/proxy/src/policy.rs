//! The correction policy: which tools of a frame are corrected, what each outcome is counted as,
//! and the one computation that turns a measured pose into its correction ([`correct_tool`]). The
//! relay calls it from the rewriter's callback only (the wire and both log records come from that
//! one call); offline correction (`emcal correct`) calls it through [`correct_record`] on logged
//! frames, so the two agree bit for bit.

use emcal_log::{FrameRecord, Reason, ToolSample, ToolStatus};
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
    /// Passed raw: the sensor axis lies outside the calibrated axes.
    pub outside_orientations: u64,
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

/// What the correction did to one ok tool's pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ToolOutcome {
    /// Corrected: the pose was replaced.
    Corrected,
    /// Passed raw for this reason.
    Raw(Reason),
}

impl ToolOutcome {
    /// Counts the outcome in `stats`.
    pub fn count(self, stats: &mut CorrectStats) {
        match self {
            ToolOutcome::Corrected => stats.corrected += 1,
            ToolOutcome::Raw(Reason::OutsideBox) => stats.outside_box += 1,
            ToolOutcome::Raw(Reason::BoundExceeded) => stats.bound_exceeded += 1,
            ToolOutcome::Raw(Reason::NotSelected) => stats.not_selected += 1,
            ToolOutcome::Raw(Reason::OutsideOrientations) => stats.outside_orientations += 1,
            ToolOutcome::Raw(_) => stats.not_ok += 1,
        }
    }

    /// `tool` marked with this outcome; a corrected one takes the pose `q`, `t`.
    pub fn apply(self, tool: ToolSample, q: [f64; 4], t: [f64; 3]) -> ToolSample {
        match self {
            ToolOutcome::Corrected => ToolSample { q, t, ..tool }.with_correction(true, None),
            ToolOutcome::Raw(reason) => tool.with_correction(false, Some(reason)),
        }
    }
}

/// The one computation that corrects a pose (quaternion scalar first, mm), for the wire and the
/// log alike: `q`, `t` are replaced only when the outcome is [`ToolOutcome::Corrected`] (the
/// quaternion kept in the hemisphere of the measured one). The tool is assumed ok.
pub fn correct_tool(
    corrector: &Corrector,
    selection: &Selection,
    handle: u8,
    q: &mut [f64; 4],
    t: &mut [f64; 3],
) -> ToolOutcome {
    if !selection.selects(handle) {
        return ToolOutcome::Raw(Reason::NotSelected);
    }
    let Ok(pose) = pose_from_ndi(*q, *t) else {
        // A pose the device marked ok but that is not a rigid transform: pass it raw.
        return ToolOutcome::Raw(Reason::NotOk);
    };
    let (corrected, outcome) = corrector.correct(&pose);
    match outcome {
        Outcome::Corrected => {
            let (nq, nt) = pose_to_ndi(&corrected);
            *q = same_hemisphere(nq, *q);
            *t = nt;
            ToolOutcome::Corrected
        }
        Outcome::OutsideBox => ToolOutcome::Raw(Reason::OutsideBox),
        Outcome::BoundExceeded => ToolOutcome::Raw(Reason::BoundExceeded),
        Outcome::OutsideOrientations => ToolOutcome::Raw(Reason::OutsideOrientations),
        // Outcome::Invalid: not a usable pose.
        _ => ToolOutcome::Raw(Reason::NotOk),
    }
}

/// Corrects one raw frame offline (`emcal correct`): the same tools in the same order, each with
/// its outcome, by [`correct_tool`]. Allocation-free.
pub fn correct_record(
    raw: &FrameRecord,
    corrector: &Corrector,
    selection: &Selection,
    stats: &mut CorrectStats,
) -> FrameRecord {
    mark_record(raw, stats, |tool| {
        let (mut q, mut t) = (tool.q, tool.t);
        let outcome = correct_tool(corrector, selection, tool.handle, &mut q, &mut t);
        (outcome, q, t)
    })
}

/// The corrected record of `raw`: a tool that is not ok passes raw ([`Reason::NotOk`]); each ok
/// tool takes the outcome and pose `ok_tool` gives for it, in order. Every outcome is counted.
pub fn mark_record<F>(raw: &FrameRecord, stats: &mut CorrectStats, mut ok_tool: F) -> FrameRecord
where
    F: FnMut(&ToolSample) -> (ToolOutcome, [f64; 4], [f64; 3]),
{
    let mut out = *raw;
    stats.frames += 1;
    for tool in out.tools_mut() {
        let (outcome, q, t) = if tool.status == ToolStatus::Ok {
            ok_tool(tool)
        } else {
            (ToolOutcome::Raw(Reason::NotOk), tool.q, tool.t)
        };
        *tool = outcome.apply(*tool, q, t);
        outcome.count(stats);
    }
    out
}
