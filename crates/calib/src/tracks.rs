//! Frames turned into time-stamped poses: the EM sensor's track and the reference body's track
//! of one log, and the sessions of the pipeline.
//!
//! Frames flagged out of volume or partially out of volume are never calibration data; with a
//! reference base body `F_OT = T_base⁻¹ · T_tool`, which needs both bodies in the same reference
//! frame.

use emcal_math::correction::{Corrector, Outcome};
use emcal_math::registration::SensorKind;
use emcal_math::{DEFAULT_MAX_GAP_PERIODS, GapLimit, Pose, Session, Stamped, pose::pose_from_ndi};

use crate::logs::{LogData, ToolObs};
use crate::pairing::Pairing;
use crate::{Error, MAX_GAP_NS, Result};

/// The reference gaps interpolated across: at most [`MAX_GAP_NS`] and at most
/// [`DEFAULT_MAX_GAP_PERIODS`] local reference periods ([`GapLimit`]).
pub const REFERENCE_GAP: GapLimit = GapLimit::new(MAX_GAP_NS, DEFAULT_MAX_GAP_PERIODS);

/// Counts of frames dropped while building tracks (for diagnostics and the report).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TrackStats {
    /// Frames with the tool present and ok.
    pub ok: usize,
    /// Of those, dropped for an out-of-volume flag.
    pub flagged: usize,
    /// Of those, dropped for an invalid pose (non-finite, bad quaternion).
    pub invalid: usize,
}

fn stamp(log_time: u64) -> i64 {
    i64::try_from(log_time).unwrap_or(i64::MAX)
}

fn obs_pose(t: &ToolObs) -> Option<Pose> {
    pose_from_ndi(t.q, t.t).ok()
}

/// The EM sensor's usable poses (ok, not flagged, valid), sorted by time.
pub fn em_track(log: &LogData, handle: u8) -> (Vec<Stamped>, TrackStats) {
    let mut stats = TrackStats::default();
    let mut track = Vec::with_capacity(log.em.len());
    for f in log.em.iter() {
        let Some(tool) = f.tool(handle).filter(|t| t.ok) else {
            continue;
        };
        stats.ok += 1;
        if tool.flagged {
            stats.flagged += 1;
            continue;
        }
        match obs_pose(tool) {
            Some(pose) => track.push(Stamped {
                t_ns: stamp(f.log_time),
                pose,
            }),
            None => stats.invalid += 1,
        }
    }
    track.sort_by_key(|s| s.t_ns);
    (track, stats)
}

/// The reference body's usable poses `F_OT` (relative to the base body when there is one), sorted.
pub fn reference_track(log: &LogData, tool: u8, base: Option<u8>) -> (Vec<Stamped>, TrackStats) {
    let mut stats = TrackStats::default();
    let mut track = Vec::with_capacity(log.reference.len());
    for f in log.reference.iter() {
        let Some(t) = f.tool(tool).filter(|t| t.ok) else {
            continue;
        };
        let b = match base {
            Some(h) => match f.tool(h).filter(|b| b.ok) {
                Some(b) => Some(b),
                None => continue,
            },
            None => None,
        };
        stats.ok += 1;
        if t.flagged || b.is_some_and(|b| b.flagged) {
            stats.flagged += 1;
            continue;
        }
        let pose = match (obs_pose(t), b.map(obs_pose)) {
            (Some(p), None) => Some(p),
            (Some(p), Some(Some(base_pose))) => Some(base_pose.inverse() * p),
            _ => None,
        };
        match pose {
            Some(pose) => track.push(Stamped {
                t_ns: stamp(f.log_time),
                pose,
            }),
            None => stats.invalid += 1,
        }
    }
    track.sort_by_key(|s| s.t_ns);
    (track, stats)
}

/// Both tracks of one log, as a session; a log without a usable frame of either tool is refused.
pub fn session(log: &LogData, pairing: &Pairing) -> Result<Session> {
    let (em, em_stats) = em_track(log, pairing.em_tool);
    let (reference, ref_stats) = reference_track(log, pairing.ref_tool, pairing.ref_base);
    tracing::info!(
        path = %log.path.display(),
        em_ok = em_stats.ok, em_flagged = em_stats.flagged, em_invalid = em_stats.invalid,
        ref_ok = ref_stats.ok, ref_flagged = ref_stats.flagged, ref_invalid = ref_stats.invalid,
        "tracks"
    );
    for (track, what, handle, stats) in [
        (&em, "EM tool", pairing.em_tool, em_stats),
        (&reference, "reference tool", pairing.ref_tool, ref_stats),
    ] {
        if track.is_empty() {
            return Err(Error::NoUsableFrames {
                path: log.path.clone(),
                what,
                handle,
                ok: stats.ok,
                flagged: stats.flagged,
                invalid: stats.invalid,
            });
        }
    }
    Ok(Session { em, reference })
}

/// The sessions of some logs under a pairing.
pub fn sessions(logs: &[LogData], pairing: &Pairing) -> Result<Vec<Session>> {
    logs.iter().map(|log| session(log, pairing)).collect()
}

/// The sessions with every EM frame corrected; frames the corrector leaves raw (outside the box,
/// over the bound) are left out.
pub fn corrected_sessions(sessions: &[Session], corrector: &Corrector) -> Vec<Session> {
    corrected_sessions_as(sessions, corrector, SensorKind::SixDof)
}

/// [`corrected_sessions`] of a sensor of this kind: a 5DOF sensor's frames are corrected by
/// [`Corrector::correct_5dof`] (position and axis; the reported roll kept).
pub fn corrected_sessions_as(
    sessions: &[Session],
    corrector: &Corrector,
    kind: SensorKind,
) -> Vec<Session> {
    let correct = |pose: &Pose| match kind {
        SensorKind::SixDof => corrector.correct(pose),
        SensorKind::FiveDof => corrector.correct_5dof(pose),
    };
    sessions
        .iter()
        .map(|s| Session {
            em: s
                .em
                .iter()
                .filter_map(|f| match correct(&f.pose) {
                    (pose, Outcome::Corrected) => Some(Stamped { t_ns: f.t_ns, pose }),
                    _ => None,
                })
                .collect(),
            reference: s.reference.clone(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::logs::test_obs::{frames, tool};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn tracks_drop_flagged_and_invalid_and_sort() {
        let mut bad = tool(10, true);
        bad.q = [2.0, 0.0, 0.0, 0.0];
        let mut flagged = tool(10, true);
        flagged.flagged = true;
        let log = LogData {
            path: "x.mcap".into(),
            em: frames(vec![
                (30, vec![tool(10, true)]),
                (10, vec![tool(10, true)]),
                (20, vec![flagged]),
                (25, vec![bad]),
                (40, vec![tool(10, false)]),
            ]),
            ..Default::default()
        };
        let (track, stats) = em_track(&log, 10);
        assert_eq!(
            track.iter().map(|s| s.t_ns).collect::<Vec<_>>(),
            vec![10, 30]
        );
        assert_eq!(
            stats,
            TrackStats {
                ok: 4,
                flagged: 1,
                invalid: 1
            }
        );
    }

    #[test]
    fn reference_relative_to_base() {
        let base = Pose::from_parts(
            Translation3::new(10.0, -5.0, 100.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.5)),
        );
        let body = Pose::from_parts(
            Translation3::new(-20.0, 30.0, 50.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.3, 0.0, 0.0)),
        );
        let obs = |handle: u8, p: &Pose| {
            let (q, t) = emcal_math::pose::pose_to_ndi(p);
            ToolObs {
                handle,
                ok: true,
                flagged: false,
                q,
                t,
            }
        };
        let log = LogData {
            reference: frames(vec![
                (1, vec![obs(1, &base), obs(2, &body)]),
                (2, vec![obs(2, &body)]),
            ]),
            ..Default::default()
        };
        let (track, stats) = reference_track(&log, 2, Some(1));
        assert_eq!(track.len(), 1, "a frame without the base is skipped");
        assert_eq!(stats.ok, 1);
        let expected = base.inverse() * body;
        assert!((track[0].pose.translation.vector - expected.translation.vector).norm() < 1e-9);
        assert!(track[0].pose.rotation.angle_to(&expected.rotation) < 1e-9);
        let (plain, _) = reference_track(&log, 2, None);
        assert_eq!(plain.len(), 2);
    }
}
