//! Interpolation of a pose track at arbitrary times (linear in position, SLERP in rotation) and
//! the pairing of EM frames with the reference at a candidate latency (`method.md` "Latency",
//! `interfaces.md` conventions).

use crate::registration::PosePair;
use crate::{Pose, Stamped};

/// The longest reference gap interpolated across by default: 0.5 s (`interfaces.md`, `emcal fit`).
pub const DEFAULT_MAX_GAP_NS: i64 = 500_000_000;

/// The pose of `track` (sorted by `t_ns`) at time `t_ns`: linear in position and SLERP in rotation
/// between the two neighbouring samples.
///
/// Returns `None` before the first or after the last sample (never extrapolates), when the two
/// neighbours are more than `max_gap_ns` apart, and when they are 180° apart (no unique SLERP).
/// A sample exactly at `t_ns` is returned as it is.
pub fn interpolate(track: &[Stamped], t_ns: i64, max_gap_ns: i64) -> Option<Pose> {
    let i = track.partition_point(|s| s.t_ns < t_ns);
    let hi = track.get(i)?;
    if hi.t_ns == t_ns {
        return Some(hi.pose);
    }
    let lo = track.get(i.checked_sub(1)?)?;
    let gap = hi.t_ns.checked_sub(lo.t_ns)?;
    if gap <= 0 || gap > max_gap_ns {
        return None;
    }
    let frac = (t_ns - lo.t_ns) as f64 / gap as f64;
    let rotation = lo.pose.rotation.try_slerp(&hi.pose.rotation, frac, 1e-9)?;
    let translation = lo
        .pose
        .translation
        .vector
        .lerp(&hi.pose.translation.vector, frac);
    Some(Pose::from_parts(translation.into(), rotation))
}

/// One recording session (one log file): EM frames and reference frames on the host clock.
/// Pairing never crosses sessions.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Session {
    /// EM sensor poses `F_m`, sorted by `t_ns`.
    pub em: Vec<Stamped>,
    /// Reference poses `F_OT`, sorted by `t_ns`.
    pub reference: Vec<Stamped>,
}

impl Session {
    /// A session from two tracks, sorting each by time (stable, so equal stamps keep their order).
    pub fn new(mut em: Vec<Stamped>, mut reference: Vec<Stamped>) -> Self {
        em.sort_by_key(|s| s.t_ns);
        reference.sort_by_key(|s| s.t_ns);
        Session { em, reference }
    }
}

/// Pairs every EM frame logged at `t` with the reference interpolated at `t − latency`
/// (`latency_ms > 0`: the EM tracker lags), session by session. Frames whose reference time falls
/// outside the reference track or inside a gap longer than `max_gap_ns` are left out.
///
/// Returns `(session index, EM frame index in that session, pair)`, in session then time order.
pub fn pair_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    max_gap_ns: i64,
) -> Vec<(usize, usize, PosePair)> {
    let tau_ns = (latency_ms * 1e6).round() as i64;
    let mut out = Vec::new();
    for (s, session) in sessions.iter().enumerate() {
        for (i, em) in session.em.iter().enumerate() {
            let Some(t_ref) = em.t_ns.checked_sub(tau_ns) else {
                continue;
            };
            if let Some(reference) = interpolate(&session.reference, t_ref, max_gap_ns) {
                out.push((
                    s,
                    i,
                    PosePair {
                        em: em.pose,
                        reference,
                    },
                ));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn st(t_ns: i64, x: f64, angle: f64) -> Stamped {
        Stamped {
            t_ns,
            pose: Pose::from_parts(
                Vector3::new(x, 2.0 * x, -250.0).into(),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, angle)),
            ),
        }
    }

    #[test]
    fn linear_and_slerp_between_samples() {
        let track = [st(0, 0.0, 0.0), st(100, 10.0, 1.0), st(200, 30.0, 1.5)];
        let p = interpolate(&track, 25, 1000).unwrap();
        assert!((p.translation.vector - Vector3::new(2.5, 5.0, -250.0)).norm() < 1e-12);
        assert!((p.rotation.angle() - 0.25).abs() < 1e-12);
        let p = interpolate(&track, 150, 1000).unwrap();
        assert!((p.translation.x - 20.0).abs() < 1e-12);
        assert!((p.rotation.angle() - 1.25).abs() < 1e-12);
        assert_eq!(interpolate(&track, 100, 1000).unwrap(), track[1].pose);
    }

    #[test]
    fn never_extrapolates_nor_crosses_long_gaps() {
        let track = [st(0, 0.0, 0.0), st(100, 1.0, 0.1), st(800, 2.0, 0.2)];
        assert!(interpolate(&track, -1, 1000).is_none());
        assert!(interpolate(&track, 801, 1000).is_none());
        assert!(interpolate(&track, 0, 1000).is_some());
        assert!(interpolate(&track, 800, 1000).is_some());
        // The 700 ns gap is crossed only when allowed.
        assert!(interpolate(&track, 400, 1000).is_some());
        assert!(interpolate(&track, 400, 699).is_none());
        assert!(interpolate(&track, 50, 699).is_some());
        assert!(interpolate(&[], 0, 1000).is_none());
    }

    #[test]
    fn pairing_never_crosses_sessions() {
        // Session 0 has EM frames over 0..10 s but reference only over 0..5 s; session 1 has the
        // reference over 5..10 s. EM frames of session 0 after 5 s must stay unpaired.
        let s = 1_000_000_000;
        let em0: Vec<_> = (0..10).map(|i| st(i * s + s / 2, i as f64, 0.0)).collect();
        let ref0: Vec<_> = (0..=5).map(|i| st(i * s, i as f64, 0.0)).collect();
        let ref1: Vec<_> = (5..=10).map(|i| st(i * s, i as f64, 0.0)).collect();
        let sessions = [
            Session::new(em0, ref0),
            Session::new(vec![st(7 * s, 0.0, 0.0)], ref1),
        ];
        let pairs = pair_at_latency(&sessions, 0.0, 2 * s);
        let of0: Vec<usize> = pairs.iter().filter(|p| p.0 == 0).map(|p| p.1).collect();
        assert_eq!(of0, vec![0, 1, 2, 3, 4]);
        assert_eq!(pairs.iter().filter(|p| p.0 == 1).count(), 1);
        // With 400 ms latency the reference is read 0.4 s earlier: frame at 0.5 s reads 0.1 s.
        let pairs = pair_at_latency(&sessions, 400.0, 2 * s);
        let first = pairs.first().unwrap();
        assert!((first.2.reference.translation.x - 0.1).abs() < 1e-9);
    }
}
