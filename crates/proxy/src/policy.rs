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
    /// Partially corrected (also in `corrected`): just outside the box or past the safety bound,
    /// where the correction fades out (`"tapered": true`).
    pub tapered: u64,
}

/// Which tools to correct, and how each is corrected ([`Selection::kind`]).
///
/// A handle the calibration names has the kind the calibration gives it. Any other handle is taken
/// for a 5DOF sensor when its indicator value is exactly 0 (the NDI protocol: a 5DOF sensor always
/// reports 0; a 6DOF sensor reports the RMS error of its fit, which is not), so a 5DOF needle that
/// was not on the calibration body keeps its reported roll instead of taking a rotation correction
/// that means nothing for it. Its axis is corrected only when the calibration's rotation errors
/// are in the tracker's frame (every sensor it names is 5DOF); a 6DOF sensor's are in that sensor's
/// own frame and do not carry over to another tool's axis, so then its position alone is.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    tools: Vec<u8>,
    five_dof: Vec<u8>,
    six_dof: Vec<u8>,
    axis_for_unnamed: bool,
}

/// How one tool's pose is corrected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ToolKind {
    /// The whole pose ([`Corrector::correct`]).
    SixDof,
    /// Position and axis, the reported roll kept ([`Corrector::correct_5dof`]).
    FiveDof,
    /// A 5DOF sensor whose axis the calibration's rotation errors do not apply to: position
    /// alone ([`Corrector::correct_position`]).
    FiveDofPosition,
}

impl Selection {
    /// Every tool (empty list) or only these; no handle named (kinds by indicator value).
    pub fn new(tools: Vec<u8>) -> Self {
        Selection {
            tools,
            ..Selection::default()
        }
    }

    /// The same selection with these handles named 5DOF sensors (position and axis corrected, the
    /// reported roll kept: [`Corrector::correct_5dof`]).
    pub fn with_five_dof(mut self, handles: Vec<u8>) -> Self {
        self.five_dof = handles;
        self
    }

    /// The same selection with these handles named 6DOF sensors (whatever their indicator).
    pub fn with_six_dof(mut self, handles: Vec<u8>) -> Self {
        self.six_dof = handles;
        self
    }

    /// The same selection with the axis of unnamed 5DOF sensors corrected (`true`: the
    /// calibration's rotation errors are in the tracker's frame) or not (their position alone).
    pub fn with_axis_for_unnamed(mut self, axis: bool) -> Self {
        self.axis_for_unnamed = axis;
        self
    }

    /// Whether `handle` is to be corrected.
    pub fn selects(&self, handle: u8) -> bool {
        self.tools.is_empty() || self.tools.contains(&handle)
    }

    /// How `handle`, reporting `indicator`, is corrected: as the calibration names it, else as a
    /// 5DOF sensor when its indicator is exactly 0, else as a 6DOF one.
    pub fn kind(&self, handle: u8, indicator: f64) -> ToolKind {
        if self.five_dof.contains(&handle) {
            ToolKind::FiveDof
        } else if self.six_dof.contains(&handle) || indicator != 0.0 {
            ToolKind::SixDof
        } else if self.axis_for_unnamed {
            ToolKind::FiveDof
        } else {
            ToolKind::FiveDofPosition
        }
    }
}

/// What the correction did to one ok tool's pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ToolOutcome {
    /// Corrected: the pose was replaced.
    Corrected,
    /// Partially corrected (the correction fades out beyond the box or the bound): the pose was
    /// replaced; logged `corrected` and `tapered`, without a reason.
    Tapered,
    /// Passed raw for this reason.
    Raw(Reason),
}

impl ToolOutcome {
    /// Whether the pose was replaced ([`ToolOutcome::Corrected`] or [`ToolOutcome::Tapered`]).
    pub fn moves_pose(self) -> bool {
        matches!(self, ToolOutcome::Corrected | ToolOutcome::Tapered)
    }

    /// Counts the outcome in `stats`.
    pub fn count(self, stats: &mut CorrectStats) {
        match self {
            ToolOutcome::Corrected => stats.corrected += 1,
            ToolOutcome::Tapered => {
                stats.corrected += 1;
                stats.tapered += 1;
            }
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
            ToolOutcome::Tapered => ToolSample { q, t, ..tool }.tapered(),
            ToolOutcome::Raw(reason) => tool.with_correction(false, Some(reason)),
        }
    }
}

/// The one computation that corrects a pose (quaternion scalar first, mm), for the wire and the
/// log alike: `q`, `t` are replaced only when the outcome is [`ToolOutcome::Corrected`] (the
/// quaternion kept in the hemisphere of the measured one), the way [`Selection::kind`] says for
/// its handle and `indicator` (a 5DOF tool's reported roll is always kept). The tool is assumed ok.
pub fn correct_tool(
    corrector: &Corrector,
    selection: &Selection,
    handle: u8,
    indicator: f64,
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
    let kind = selection.kind(handle, indicator);
    let (corrected, outcome) = match kind {
        ToolKind::SixDof => corrector.correct(&pose),
        ToolKind::FiveDof => corrector.correct_5dof(&pose),
        ToolKind::FiveDofPosition => corrector.correct_position(&pose),
    };
    match outcome {
        Outcome::Corrected | Outcome::Tapered => {
            let (nq, nt) = pose_to_ndi(&corrected);
            // Position alone: the reported quaternion as it came, to the bit.
            if kind != ToolKind::FiveDofPosition {
                *q = same_hemisphere(nq, *q);
            }
            *t = nt;
            if outcome == Outcome::Tapered {
                ToolOutcome::Tapered
            } else {
                ToolOutcome::Corrected
            }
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
        let outcome = correct_tool(corrector, selection, tool.handle, tool.rms, &mut q, &mut t);
        (outcome, q, t)
    })
}

/// The corrected record of `raw`: a tool that is not ok passes raw ([`Reason::NotOk`]); each ok
/// tool takes the outcome and pose `ok_tool` gives for it, in order. Every outcome is counted.
pub fn mark_record<F>(raw: &FrameRecord, stats: &mut CorrectStats, ok_tool: F) -> FrameRecord
where
    F: FnMut(&ToolSample) -> (ToolOutcome, [f64; 4], [f64; 3]),
{
    let mut out = FrameRecord::new(raw.log_time);
    mark_record_into(raw, &mut out, stats, ok_tool);
    out
}

/// [`mark_record`] into `out` (its tools replaced; only `raw`'s tools are written, not a whole
/// record: the proxy reuses one per reply).
pub fn mark_record_into<F>(
    raw: &FrameRecord,
    out: &mut FrameRecord,
    stats: &mut CorrectStats,
    mut ok_tool: F,
) where
    F: FnMut(&ToolSample) -> (ToolOutcome, [f64; 4], [f64; 3]),
{
    out.log_time = raw.log_time;
    out.clear();
    stats.frames += 1;
    for tool in raw.tools() {
        let (outcome, q, t) = if tool.status == ToolStatus::Ok {
            ok_tool(tool)
        } else {
            (ToolOutcome::Raw(Reason::NotOk), tool.q, tool.t)
        };
        // `out` has room for every tool of `raw` (both hold MAX_TOOLS).
        let _ = out.push(outcome.apply(*tool, q, t));
        outcome.count(stats);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_math::field::{ErrorSample, FitOptions, ModelSpec, fit_model};
    use emcal_math::{Pose, SafetyBound};
    use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};

    /// A corrector with an orientation-aware model on a 200 mm cube, axes within ~30° of ẑ.
    fn axis_corrector() -> Corrector {
        let samples: Vec<ErrorSample> = (0..1500)
            .map(|i| {
                let u = |k: usize| ((i * k) % 101) as f64 / 100.0;
                let p = Point3::new(
                    200.0 * u(7) - 100.0,
                    200.0 * u(13) - 100.0,
                    -300.0 + 200.0 * u(31),
                );
                let tilt = UnitQuaternion::from_euler_angles(u(17) - 0.5, u(23) - 0.5, 0.0);
                let a = tilt * Vector3::z();
                let e = Vector3::new(0.4 * a.x + 0.01 * p.x, -0.3 * a.y, 0.5 * a.z);
                ErrorSample {
                    a,
                    ..ErrorSample::new(p, e, Vector3::new(0.01 * a.y, -0.02 * a.x, 0.003))
                }
            })
            .collect();
        let spec: ModelSpec = "bernstein:2+axis:1".parse().unwrap();
        let model = fit_model(&spec, &samples, &FitOptions::default()).unwrap();
        Corrector::new(model, SafetyBound::from_samples(&samples))
    }

    #[test]
    fn five_dof_tools_keep_their_roll_through_correct_tool() {
        let c = axis_corrector();
        let selection = Selection::new(Vec::new()).with_five_dof(vec![0x0B]);
        for i in 0..30 {
            let k = i as f64;
            let rot = UnitQuaternion::from_euler_angles(0.02 * k - 0.3, 0.3 - 0.015 * k, 0.2 * k);
            let raw = Pose::from_parts(Translation3::new(3.0 * k - 40.0, 20.0 - k, -210.0), rot);
            let (q0, t0) = pose_to_ndi(&raw);
            let (mut q5, mut t5) = (q0, t0);
            let (mut q6, mut t6) = (q0, t0);
            assert_eq!(
                correct_tool(&c, &selection, 0x0B, 0.0, &mut q5, &mut t5),
                ToolOutcome::Corrected
            );
            assert_eq!(
                correct_tool(&c, &selection, 0x0A, 0.05, &mut q6, &mut t6),
                ToolOutcome::Corrected
            );
            // Position as 6DOF; the axis turned by the 6DOF correction's rotation taken in the
            // tracker's frame (a 5DOF sensor's errors are in that frame); the rest as reported.
            assert_eq!(t5, t6);
            let (p5, p6) = (
                pose_from_ndi(q5, t5).unwrap(),
                pose_from_ndi(q6, t6).unwrap(),
            );
            let axis = |p: &Pose| p.rotation * Vector3::z();
            let undo = raw.rotation.inverse() * p6.rotation;
            assert!((axis(&p5) - undo * axis(&raw)).norm() < 1e-6);
            let swing = p5.rotation * raw.rotation.inverse();
            if let Some(s) = swing.axis() {
                assert!(
                    s.dot(&axis(&raw)).abs() < 1e-9,
                    "the 5DOF rewrite turned the roll"
                );
            }
            // Bit for bit what the corrector's 5DOF correction gives for the decoded pose.
            let (expected, _) = c.correct_5dof(&pose_from_ndi(q0, t0).unwrap());
            let (qe, te) = pose_to_ndi(&expected);
            assert_eq!(te, t5);
            assert_eq!(same_hemisphere(qe, q0), q5);
        }
    }

    #[test]
    fn a_handle_the_calibration_does_not_name_is_5dof_when_its_indicator_is_zero() {
        let s = Selection::new(Vec::new())
            .with_five_dof(vec![0x0B])
            .with_six_dof(vec![0x0A]);
        // Named: the calibration's kind, whatever the indicator.
        assert_eq!(s.kind(0x0B, 0.02), ToolKind::FiveDof);
        assert_eq!(s.kind(0x0A, 0.0), ToolKind::SixDof);
        // Not named: the NDI rule (5DOF sensors report an indicator of 0); its axis only when the
        // calibration's rotation errors are in the tracker's frame.
        assert_eq!(s.kind(0x0C, 0.0), ToolKind::FiveDofPosition);
        assert_eq!(s.kind(0x0C, 0.0001), ToolKind::SixDof);
        let tracker_frame = s.clone().with_axis_for_unnamed(true);
        assert_eq!(tracker_frame.kind(0x0C, 0.0), ToolKind::FiveDof);
        // And correct_tool follows it.
        let c = axis_corrector();
        let rot = UnitQuaternion::from_euler_angles(0.2, -0.1, 1.3);
        let raw = Pose::from_parts(Translation3::new(-10.0, 5.0, -220.0), rot);
        let (q0, t0) = pose_to_ndi(&raw);
        let run = |s: &Selection, handle: u8, indicator: f64| {
            let (mut q, mut t) = (q0, t0);
            assert_eq!(
                correct_tool(&c, s, handle, indicator, &mut q, &mut t),
                ToolOutcome::Corrected
            );
            (q, t)
        };
        let (named5, named6) = (run(&s, 0x0B, 0.0), run(&s, 0x0A, 0.05));
        assert_eq!(run(&tracker_frame, 0x0C, 0.0), named5);
        assert_eq!(run(&s, 0x0C, 0.05), named6);
        // Position alone: the corrected position, the measured rotation.
        let (q, t) = run(&s, 0x0C, 0.0);
        assert_eq!(t, named6.1);
        assert_eq!(q, q0);
    }
}
