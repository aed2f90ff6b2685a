//! Interpolation of a pose track at arbitrary times and the pairing of EM frames with the
//! reference at a candidate latency (`method.md` "Latency", `interfaces.md` conventions).
//!
//! # The interpolant (issue 8, "a truth that knows its own uncertainty")
//! Between the two samples around `t` the pose is a local cubic: the Newton polynomial through those
//! two and one more sample on each side (when they exist and are usable), in position and in the
//! rotation vector relative to the earlier neighbour (`R = R_lo · exp(v(t))`). It is exact on cubic
//! motion and on rotation at a constant rate; with only the two neighbours it is linear + SLERP,
//! the method it replaces. An outer sample is used only when its spacing obeys the same gap rule
//! and is at least half the central spacing (a near-coincident sample would amplify noise).
//!
//! # Gaps
//! A [`GapLimit`] refuses an interval longer than `max_ns` (0.5 s, `interfaces.md`) or longer than
//! `max_periods` (4 by default) times the local reference period (the median of the up to four
//! spacings around it). A plain `i64` converts to an absolute limit alone.
//!
//! # Uncertainty
//! [`Interpolated`] carries the velocity and acceleration at `t` and an estimate of the
//! interpolation error (the magnitude of the cubic's last Newton term, which bounds the error of the
//! quadratic and so over-states the cubic's). [`pair_with_variances`] turns them into a per-frame
//! variance of the truth, `σ² + |v|²σ_t² + ε²`, for weighted fits.

use nalgebra::{UnitQuaternion, Vector3, Vector6};

use crate::registration::{PosePair, rotation_log};
use crate::{Pose, Stamped};

/// The longest reference gap interpolated across by default: 0.5 s (`interfaces.md`, `emcal fit`).
pub const DEFAULT_MAX_GAP_NS: i64 = 500_000_000;

/// The longest reference gap interpolated across by default, in local reference periods.
pub const DEFAULT_MAX_GAP_PERIODS: f64 = 4.0;

/// Which reference gaps are interpolated across (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GapLimit {
    /// The longest interval, ns.
    pub max_ns: i64,
    /// The longest interval in local reference periods (`f64::INFINITY`: no such limit).
    pub max_periods: f64,
}

impl GapLimit {
    /// 0.5 s and 4 reference periods.
    pub const DEFAULT: GapLimit = GapLimit {
        max_ns: DEFAULT_MAX_GAP_NS,
        max_periods: DEFAULT_MAX_GAP_PERIODS,
    };

    /// Both limits.
    pub const fn new(max_ns: i64, max_periods: f64) -> GapLimit {
        GapLimit {
            max_ns,
            max_periods,
        }
    }
}

impl Default for GapLimit {
    fn default() -> Self {
        GapLimit::DEFAULT
    }
}

impl From<i64> for GapLimit {
    /// An absolute limit only.
    fn from(max_ns: i64) -> GapLimit {
        GapLimit::new(max_ns, f64::INFINITY)
    }
}

/// An interpolated pose with its kinematics at that time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interpolated {
    /// The pose.
    pub pose: Pose,
    /// Velocity of the position, mm/s (zero when only one sample is at `t`).
    pub velocity: Vector3<f64>,
    /// Acceleration of the position, mm/s² (zero with fewer than three samples).
    pub acceleration: Vector3<f64>,
    /// Estimated interpolation error of the position, mm (zero with fewer than three samples).
    pub error_mm: f64,
    /// The local reference period, s (the central spacing when nothing else is known).
    pub period_s: f64,
}

/// The pose of `track` (sorted by `t_ns`) at time `t_ns` (see the module doc for the method).
///
/// Returns `None` before the first or after the last sample (never extrapolates), inside a gap that
/// `gap` refuses, and when the two neighbours are 180° apart (no unique rotation between them). A
/// sample exactly at `t_ns` is returned as it is.
pub fn interpolate(track: &[Stamped], t_ns: i64, gap: impl Into<GapLimit>) -> Option<Pose> {
    interpolate_kinematics(track, t_ns, gap).map(|i| i.pose)
}

fn spacing(track: &[Stamped], a: usize) -> Option<i64> {
    let lo = track.get(a)?;
    let hi = track.get(a + 1)?;
    hi.t_ns.checked_sub(lo.t_ns)
}

/// The median of the spacings around interval `i − 1 .. i` (not counting it), ns. (On the stack:
/// this runs for every interpolation.)
fn local_period(track: &[Stamped], i: usize) -> Option<f64> {
    let mut around = [0i64; 4];
    let mut m = 0;
    for a in [i.checked_sub(3), i.checked_sub(2), Some(i), Some(i + 1)]
        .into_iter()
        .flatten()
    {
        if let Some(d) = spacing(track, a).filter(|&d| d > 0)
            && let Some(slot) = around.get_mut(m)
        {
            *slot = d;
            m += 1;
        }
    }
    if m == 0 {
        return None;
    }
    let around = around.get_mut(..m)?;
    around.sort_unstable();
    Some(if m % 2 == 1 {
        around[m / 2] as f64
    } else {
        0.5 * (around[m / 2 - 1] + around[m / 2]) as f64
    })
}

fn allowed(d: i64, gap: &GapLimit, period: Option<f64>) -> bool {
    d > 0 && d <= gap.max_ns && period.is_none_or(|h| d as f64 <= gap.max_periods * h)
}

/// [`interpolate`] with the velocity, acceleration, error estimate and period at `t_ns`.
pub fn interpolate_kinematics(
    track: &[Stamped],
    t_ns: i64,
    gap: impl Into<GapLimit>,
) -> Option<Interpolated> {
    let gap = gap.into();
    let i = track.partition_point(|s| s.t_ns < t_ns);
    let hi = track.get(i)?;
    let lo_index = i.checked_sub(1);
    if hi.t_ns == t_ns {
        // On a sample: its pose, with the kinematics of the interval that ends there if usable.
        let period = lo_index.and_then(|_| local_period(track, i)).unwrap_or(0.0);
        let k = lo_index
            .and_then(|_| interpolate_between(track, i, t_ns, &gap))
            .map(|k| Interpolated { pose: hi.pose, ..k });
        return Some(k.unwrap_or(Interpolated {
            pose: hi.pose,
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            error_mm: 0.0,
            period_s: period * 1e-9,
        }));
    }
    lo_index?;
    interpolate_between(track, i, t_ns, &gap)
}

/// The local cubic over interval `i − 1 .. i` evaluated at `t_ns`.
fn interpolate_between(
    track: &[Stamped],
    i: usize,
    t_ns: i64,
    gap: &GapLimit,
) -> Option<Interpolated> {
    LocalCubic::new(track, i, gap).map(|c| c.at(t_ns))
}

/// The local cubic of one reference interval (its nodes, relative to the interval's earlier
/// sample), kept to be evaluated again at other times within it: a latency search evaluates the
/// same frames at many candidates, and over a pass most of them stay in their interval
/// ([`pose_in`]). Evaluated at a time, it gives exactly what [`interpolate_kinematics`] gives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct LocalCubic {
    /// The interval's ends, ns.
    lo_t: i64,
    hi_t: i64,
    /// The later sample's pose (a time on it gives it as it is).
    hi_pose: Pose,
    /// The earlier sample's rotation, which the nodes' rotation vectors are relative to.
    q_lo: UnitQuaternion<f64>,
    /// The nodes `(u, [position, rotation vector])`, the first `n` of them.
    nodes: [(f64, Vector6<f64>); 4],
    n: usize,
    /// The local reference period, ns, when known.
    period: Option<f64>,
}

impl LocalCubic {
    /// The local cubic over interval `i − 1 .. i`, or `None` where [`interpolate_kinematics`]
    /// refuses to interpolate in it (a gap, a half turn).
    fn new(track: &[Stamped], i: usize, gap: &GapLimit) -> Option<LocalCubic> {
        let lo = track.get(i.checked_sub(1)?)?;
        let hi = track.get(i)?;
        let d = hi.t_ns.checked_sub(lo.t_ns)?;
        let period = local_period(track, i);
        if !allowed(d, gap, period) {
            return None;
        }
        let outer_ok = |a: Option<usize>| {
            a.and_then(|a| spacing(track, a))
                .is_some_and(|s| allowed(s, gap, period) && 2 * s >= d)
        };
        // At most four nodes, on the stack (this runs for every interpolation).
        let mut idx = [0usize; 4];
        let mut n_idx = 0;
        let mut push = |j: usize| {
            if let Some(slot) = idx.get_mut(n_idx) {
                *slot = j;
                n_idx += 1;
            }
        };
        if outer_ok(i.checked_sub(2)) {
            push(i - 2);
        }
        push(i - 1);
        push(i);
        if outer_ok(Some(i)) {
            push(i + 1);
        }
        // Rotations relative to the earlier neighbour, in one hemisphere.
        let q_lo = lo.pose.rotation;
        let q_lo_inv = q_lo.inverse();
        let mut nodes = [(0.0, Vector6::zeros()); 4];
        let mut n = 0;
        for &j in idx.get(..n_idx)? {
            let s = track.get(j)?;
            let rel = q_lo_inv * s.pose.rotation;
            let mut q = *rel.quaternion();
            if q.w < 0.0 {
                q = -q;
            }
            let rel = UnitQuaternion::new_unchecked(q);
            // (The angle only when the rotation passes a quarter turn, `w < |v|`: a half turn
            // cannot be nearer.)
            let near_half_turn = q.w < q.imag().norm() && std::f64::consts::PI - rel.angle() < 1e-9;
            if near_half_turn {
                if j == i {
                    return None;
                }
                continue;
            }
            let v = rotation_log(&rel);
            let p = s.pose.translation.vector;
            let u = (s.t_ns - lo.t_ns) as f64 / d as f64;
            if let Some(slot) = nodes.get_mut(n) {
                *slot = (u, Vector6::new(p.x, p.y, p.z, v.x, v.y, v.z));
                n += 1;
            }
        }
        (n > 0).then_some(LocalCubic {
            lo_t: lo.t_ns,
            hi_t: hi.t_ns,
            hi_pose: hi.pose,
            q_lo,
            nodes,
            n,
            period,
        })
    }

    /// Whether `t_ns` lies in the interval (after its earlier sample, up to its later one).
    fn covers(&self, t_ns: i64) -> bool {
        self.lo_t < t_ns && t_ns <= self.hi_t
    }

    /// The cubic and its kinematics at `t_ns`.
    fn at(&self, t_ns: i64) -> Interpolated {
        let d = self.hi_t - self.lo_t;
        let nodes = &self.nodes[..self.n.min(4)];
        let u = (t_ns - self.lo_t) as f64 / d as f64;
        let (value, d1, d2, last) = newton(nodes, u);
        let h = d as f64 * 1e-9;
        let translation = Vector3::new(value[0], value[1], value[2]);
        let rotation = self.q_lo
            * UnitQuaternion::from_scaled_axis(Vector3::new(value[3], value[4], value[5]));
        Interpolated {
            pose: Pose::from_parts(translation.into(), rotation),
            velocity: Vector3::new(d1[0], d1[1], d1[2]) / h,
            acceleration: Vector3::new(d2[0], d2[1], d2[2]) / (h * h),
            error_mm: last,
            period_s: self.period.unwrap_or(d as f64) * 1e-9,
        }
    }

    /// The pose at `t_ns` in the interval, as [`interpolate`] gives it (the later sample's own
    /// pose on it).
    fn pose_at(&self, t_ns: i64) -> Pose {
        if t_ns == self.hi_t {
            self.hi_pose
        } else {
            self.at(t_ns).pose
        }
    }
}

/// [`interpolate`] through `cubic`, the local cubic of the interval this frame was last
/// interpolated in: evaluated again while `t_ns` stays in that interval, else made for the interval
/// of `t_ns` (and kept). The same pose as [`interpolate`], bit for bit.
pub(crate) fn pose_in(
    track: &[Stamped],
    t_ns: i64,
    gap: GapLimit,
    cubic: &mut Option<LocalCubic>,
) -> Option<Pose> {
    if let Some(c) = cubic.as_ref().filter(|c| c.covers(t_ns)) {
        return Some(c.pose_at(t_ns));
    }
    let i = track.partition_point(|s| s.t_ns < t_ns);
    *cubic = LocalCubic::new(track, i, &gap);
    match cubic {
        Some(c) if c.covers(t_ns) => Some(c.pose_at(t_ns)),
        _ => interpolate(track, t_ns, gap),
    }
}

/// The Newton interpolating polynomial through `nodes` at `u`: its value, first and second
/// derivatives, and the magnitude of its last term's position part (zero with fewer than three
/// nodes).
fn newton(
    nodes: &[(f64, Vector6<f64>)],
    u: f64,
) -> (Vector6<f64>, Vector6<f64>, Vector6<f64>, f64) {
    // At most four nodes (the local cubic): the coefficients live on the stack.
    let n = nodes.len().min(4);
    // Divided differences in place: coef[k] = f[u0..uk].
    let mut coef = [Vector6::zeros(); 4];
    for (c, node) in coef.iter_mut().zip(nodes) {
        *c = node.1;
    }
    for k in 1..n {
        for j in (k..n).rev() {
            let du = nodes[j].0 - nodes[j - k].0;
            coef[j] = (coef[j] - coef[j - 1]) / du;
        }
    }
    // Horner with derivatives: p = c_{n-1}; p = p·(u − u_k) + c_k, k descending.
    let (mut p, mut p1, mut p2) = (Vector6::zeros(), Vector6::zeros(), Vector6::zeros());
    for k in (0..n).rev() {
        let x = u - nodes[k].0;
        p2 = p2 * x + p1 * 2.0;
        p1 = p1 * x + p;
        p = p * x + coef[k];
    }
    let last = if n >= 3 {
        let prod: f64 = nodes[..n - 1].iter().map(|nd| u - nd.0).product();
        (coef[n - 1].fixed_rows::<3>(0) * prod).norm()
    } else {
        0.0
    };
    (p, p1, p2, last)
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
/// outside the reference track or inside a gap that `gap` refuses are left out.
///
/// Returns `(session index, EM frame index in that session, pair)`, in session then time order.
pub fn pair_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    gap: impl Into<GapLimit>,
) -> Vec<(usize, usize, PosePair)> {
    let mut out = Vec::with_capacity(em_frames(sessions));
    out.extend(
        paired(sessions, latency_ms, gap.into()).map(|(s, i, em, k)| {
            (
                s,
                i,
                PosePair {
                    em: em.pose,
                    reference: k.pose,
                },
            )
        }),
    );
    out
}

/// [`pair_at_latency`]'s pairs alone, in its order, without its indices (one vector of pairs, not
/// a vector of indexed pairs and its copy: at 120 000 frames 13 MB instead of 29 MB at once).
pub fn pose_pairs_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    gap: impl Into<GapLimit>,
) -> Vec<PosePair> {
    let mut out = Vec::with_capacity(em_frames(sessions));
    out.extend(
        paired(sessions, latency_ms, gap.into()).map(|(_, _, em, k)| PosePair {
            em: em.pose,
            reference: k.pose,
        }),
    );
    out
}

/// How many pairs [`pair_at_latency`] makes, without making them.
pub fn count_pairs_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    gap: impl Into<GapLimit>,
) -> usize {
    paired(sessions, latency_ms, gap.into()).count()
}

fn em_frames(sessions: &[Session]) -> usize {
    sessions.iter().map(|s| s.em.len()).sum()
}

// Every EM frame whose reference time can be interpolated, with the interpolation: (session, EM
// frame index, EM frame, reference at its time).
fn paired(
    sessions: &[Session],
    latency_ms: f64,
    gap: GapLimit,
) -> impl Iterator<Item = (usize, usize, &Stamped, Interpolated)> + '_ {
    let tau_ns = (latency_ms * 1e6).round() as i64;
    sessions.iter().enumerate().flat_map(move |(s, session)| {
        session.em.iter().enumerate().filter_map(move |(i, em)| {
            let t_ref = em.t_ns.checked_sub(tau_ns)?;
            interpolate_kinematics(&session.reference, t_ref, gap).map(|k| (s, i, em, k))
        })
    })
}

/// The position noise of a track, mm (per axis), from its third differences over evenly spaced
/// runs of four samples: white noise of σ gives third differences of variance 20σ². Motion adds
/// to them, so the 25th percentile of their magnitudes is used (a track that is still at least
/// half the time reads its noise). `None` with fewer than eight usable runs.
pub fn track_noise_mm(track: &[Stamped]) -> Option<f64> {
    let mut mags = Vec::new();
    for w in track.windows(4) {
        let d: Vec<i64> = w.windows(2).map(|p| p[1].t_ns - p[0].t_ns).collect();
        let (lo, hi) = (d.iter().min()?, d.iter().max()?);
        if *lo <= 0 || 4 * (hi - lo) > *lo {
            continue;
        }
        let x = |k: usize| w[k].pose.translation.vector;
        let d3 = x(3) - 3.0 * x(2) + 3.0 * x(1) - x(0);
        mags.extend(d3.iter().map(|v| v.abs()));
    }
    if mags.len() < 24 {
        return None;
    }
    let k = mags.len() / 4;
    let (_, q, _) = mags.select_nth_unstable_by(k, f64::total_cmp);
    // The 25th percentile of |N(0, 1)| is 0.3186.
    Some(*q / 0.3186 / 20f64.sqrt())
}

/// What makes up the uncertainty of a frame's truth (see [`pair_with_variances`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthNoise {
    /// The combined position noise of the EM and reference frames, mm (`σ`).
    pub sigma_mm: f64,
    /// The residual timing error of a frame, s (`σ_t`).
    pub sigma_t_s: f64,
}

impl TruthNoise {
    /// `σ` from both tracks of every session ([`track_noise_mm`], EM and reference added in
    /// quadrature, the median over sessions; 0.05 mm when no track tells) and the given `σ_t`.
    pub fn estimate(sessions: &[Session], sigma_t_s: f64) -> TruthNoise {
        let mut per: Vec<f64> = sessions
            .iter()
            .filter_map(|s| {
                let em = track_noise_mm(&s.em)?;
                let re = track_noise_mm(&s.reference).unwrap_or(0.0);
                Some(em.hypot(re))
            })
            .collect();
        per.sort_by(f64::total_cmp);
        let sigma_mm = per.get(per.len() / 2).copied().unwrap_or(0.05).max(1e-3);
        TruthNoise {
            sigma_mm,
            sigma_t_s,
        }
    }
}

/// [`pair_at_latency`] with the variance of each pair's truth, mm²: `σ² + |v|²σ_t² + ε²` with the
/// reference's velocity `v` and interpolation error estimate `ε` at the frame's reference time
/// (issue 8), from the same interpolation as the pair's reference pose.
///
/// Returns `(session index, EM frame index in that session, pair, variance)`.
pub fn pair_with_variances(
    sessions: &[Session],
    latency_ms: f64,
    gap: impl Into<GapLimit>,
    noise: &TruthNoise,
) -> Vec<(usize, usize, PosePair, f64)> {
    let s2 = noise.sigma_mm * noise.sigma_mm;
    let mut out = Vec::with_capacity(em_frames(sessions));
    out.extend(
        paired(sessions, latency_ms, gap.into()).map(|(s, i, em, k)| {
            let vt = k.velocity.norm() * noise.sigma_t_s;
            let pair = PosePair {
                em: em.pose,
                reference: k.pose,
            };
            (s, i, pair, s2 + vt * vt + k.error_mm * k.error_mm)
        }),
    );
    out
}

/// Weights `1 / variance`, normalised to mean 1 (non-finite or non-positive variances weigh as
/// the mean).
pub fn normalised_weights(variances: &[f64]) -> Vec<f64> {
    let raw: Vec<f64> = variances
        .iter()
        .map(|&v| {
            if v.is_finite() && v > 0.0 {
                1.0 / v
            } else {
                f64::NAN
            }
        })
        .collect();
    let good: Vec<f64> = raw.iter().copied().filter(|w| w.is_finite()).collect();
    let mean = if good.is_empty() {
        1.0
    } else {
        good.iter().sum::<f64>() / good.len() as f64
    };
    raw.iter()
        .map(|&w| if w.is_finite() { w / mean } else { 1.0 })
        .collect()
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

    fn track_of(
        times: &[i64],
        mut f: impl FnMut(f64) -> (Vector3<f64>, Vector3<f64>),
    ) -> Vec<Stamped> {
        times
            .iter()
            .map(|&t| {
                let (p, r) = f(t as f64 * 1e-9);
                Stamped {
                    t_ns: t,
                    pose: Pose::from_parts(p.into(), UnitQuaternion::from_scaled_axis(r)),
                }
            })
            .collect()
    }

    #[test]
    fn linear_and_slerp_between_two_samples() {
        let track = [st(0, 0.0, 0.0), st(100, 10.0, 1.0)];
        let p = interpolate(&track, 25, 1000).unwrap();
        assert!((p.translation.vector - Vector3::new(2.5, 5.0, -250.0)).norm() < 1e-12);
        assert!((p.rotation.angle() - 0.25).abs() < 1e-12);
        assert_eq!(interpolate(&track, 100, 1000).unwrap(), track[1].pose);
        // Linear motion at a constant turn rate stays exact with every neighbour in use.
        let track: Vec<_> = (0..6)
            .map(|i| st(100 * i, 10.0 * i as f64, 0.3 * i as f64))
            .collect();
        let p = interpolate(&track, 250, 1000).unwrap();
        assert!((p.translation.x - 25.0).abs() < 1e-9);
        assert!((p.rotation.angle() - 0.75).abs() < 1e-9);
    }

    #[test]
    fn exact_on_cubic_motion_on_uneven_times() {
        let times = [
            0, 9_000_000, 20_000_000, 31_000_000, 40_000_000, 52_000_000, 61_000_000,
        ];
        let cubic = |t: f64| {
            let p = Vector3::new(
                3.0 + 400.0 * t - 9000.0 * t * t + 2.0e5 * t * t * t,
                -5.0 * t + 1.0e4 * t * t,
                -200.0 + 7.0e4 * t * t * t,
            );
            (p, Vector3::new(0.2, -0.1, 0.4) * (1.0 + 10.0 * t))
        };
        let track = track_of(&times, cubic);
        for t in [10_000_000i64, 25_000_000, 39_999_999, 45_000_000] {
            let k = interpolate_kinematics(&track, t, GapLimit::DEFAULT).unwrap();
            let (p, r) = cubic(t as f64 * 1e-9);
            assert!((k.pose.translation.vector - p).norm() < 1e-9, "t {t}");
            let want = UnitQuaternion::from_scaled_axis(r);
            assert!(k.pose.rotation.angle_to(&want) < 1e-9, "t {t}");
            let ts = t as f64 * 1e-9;
            let v = Vector3::new(
                400.0 - 18000.0 * ts + 6.0e5 * ts * ts,
                -5.0 + 2.0e4 * ts,
                2.1e5 * ts * ts,
            );
            assert!(
                (k.velocity - v).norm() < 1e-6 * v.norm().max(1.0),
                "t {t}: {}",
                k.velocity
            );
        }
    }

    #[test]
    fn better_than_linear_on_a_fast_sinusoid() {
        // 3 Hz, 40 mm amplitude, sampled at 60 Hz with a little timing unevenness.
        let times: Vec<i64> = (0..120)
            .map(|i| i * 16_666_667 + (i % 3) * 700_000)
            .collect();
        let f = |t: f64| {
            let w = 2.0 * std::f64::consts::PI * 3.0;
            (
                Vector3::new(40.0 * (w * t).sin(), 0.0, -200.0),
                Vector3::new(0.0, 0.0, 0.5 * (w * t).cos()),
            )
        };
        let track = track_of(&times, f);
        let (mut cubic, mut linear, mut cubic_r, mut linear_r) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for k in 0..1000 {
            let t = 50_000_000 + k * 1_700_000;
            let (p, r) = f(t as f64 * 1e-9);
            let want = UnitQuaternion::from_scaled_axis(r);
            let c = interpolate(&track, t, GapLimit::DEFAULT).unwrap();
            let i = track.partition_point(|s| s.t_ns < t);
            let l = interpolate(&track[i - 1..=i], t, GapLimit::DEFAULT).unwrap();
            cubic = cubic.max((c.translation.vector - p).norm());
            linear = linear.max((l.translation.vector - p).norm());
            cubic_r = cubic_r.max(c.rotation.angle_to(&want));
            linear_r = linear_r.max(l.rotation.angle_to(&want));
        }
        assert!(cubic < 0.1 * linear, "cubic {cubic} mm, linear {linear} mm");
        assert!(
            cubic_r < 0.1 * linear_r,
            "cubic {cubic_r}, linear {linear_r} rad"
        );
    }

    #[test]
    fn refuses_gaps_of_more_than_four_periods() {
        // 25 ms periods with a gap of 110 ms (4.4 periods) then one of 90 ms (3.6 periods).
        let mut times: Vec<i64> = (0..6).map(|i| i * 25_000_000).collect();
        times.push(times[5] + 110_000_000);
        for i in 1..6 {
            times.push(times[6] + i * 25_000_000);
        }
        let last = *times.last().unwrap();
        times.push(last + 90_000_000);
        for i in 1..6 {
            times.push(last + 90_000_000 + i * 25_000_000);
        }
        let track = track_of(&times, |t| {
            (Vector3::new(100.0 * t, 0.0, 0.0), Vector3::zeros())
        });
        let in_first = times[5] + 50_000_000;
        assert!(interpolate(&track, in_first, GapLimit::DEFAULT).is_none());
        assert!(interpolate(&track, in_first, DEFAULT_MAX_GAP_NS).is_some());
        assert!(interpolate(&track, in_first, GapLimit::new(DEFAULT_MAX_GAP_NS, 5.0)).is_some());
        let in_second = last + 45_000_000;
        let p = interpolate(&track, in_second, GapLimit::DEFAULT).unwrap();
        assert!((p.translation.x - 100.0 * in_second as f64 * 1e-9).abs() < 1e-9);
        // Samples beside a refused gap still interpolate, from their own side only.
        assert!(interpolate(&track, times[5] - 1_000_000, GapLimit::DEFAULT).is_some());
        assert!(interpolate(&track, times[6] + 1_000_000, GapLimit::DEFAULT).is_some());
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
        // Two samples half a turn apart have no unique rotation between them.
        let half = [st(0, 0.0, 0.0), st(100, 1.0, std::f64::consts::PI)];
        assert!(interpolate(&half, 50, 1000).is_none());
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
        // The pairs alone and their count are the indexed pairs', at any latency.
        for latency_ms in [0.0, 400.0, 900.0] {
            let indexed: Vec<PosePair> = pair_at_latency(&sessions, latency_ms, 2 * s)
                .into_iter()
                .map(|p| p.2)
                .collect();
            assert_eq!(pose_pairs_at_latency(&sessions, latency_ms, 2 * s), indexed);
            assert_eq!(
                count_pairs_at_latency(&sessions, latency_ms, 2 * s),
                indexed.len()
            );
        }
    }

    #[test]
    fn truth_is_less_certain_where_the_reference_moves_fast() {
        // Still for 1 s, then a fast sinusoid; white noise of 0.05 mm on every axis.
        let mut rng = 12345u64;
        let mut noise = || {
            // A small LCG and Box-Muller, enough for a test.
            let mut u = || {
                rng = rng
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((rng >> 11) as f64 + 0.5) / (1u64 << 53) as f64
            };
            let (a, b) = (u(), u());
            (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
        };
        let mut at = |t: f64| {
            let x = if t < 1.0 {
                0.0
            } else {
                40.0 * (18.0 * (t - 1.0)).sin()
            };
            let n = Vector3::new(noise(), noise(), noise()) * 0.05;
            (Vector3::new(x, 0.0, -200.0) + n, Vector3::zeros())
        };
        let times: Vec<i64> = (0..120).map(|i| i * 16_666_667).collect();
        let reference = track_of(&times, &mut at);
        let em_times: Vec<i64> = (1..80).map(|i| i * 25_000_000).collect();
        let em = track_of(&em_times, &mut at);
        let sigma = track_noise_mm(&reference).unwrap();
        assert!((sigma - 0.05).abs() < 0.02, "sigma {sigma}");
        let sessions = [Session::new(em, reference)];
        let noise = TruthNoise::estimate(&sessions, 1e-4);
        let pairs = pair_with_variances(&sessions, 0.0, GapLimit::DEFAULT, &noise);
        let plain = pair_at_latency(&sessions, 0.0, GapLimit::DEFAULT);
        assert_eq!(plain.len(), pairs.len());
        assert!(plain.iter().zip(&pairs).all(|(a, b)| a.2 == b.2));
        let var: Vec<f64> = pairs.iter().map(|p| p.3).collect();
        let w = normalised_weights(&var);
        let mean = w.iter().sum::<f64>() / w.len() as f64;
        assert!((mean - 1.0).abs() < 1e-12);
        let still: Vec<f64> = (0..pairs.len())
            .filter(|&k| em_times[pairs[k].1] < 900_000_000)
            .map(|k| w[k])
            .collect();
        let fast: Vec<f64> = (0..pairs.len())
            .filter(|&k| em_times[pairs[k].1] > 1_100_000_000)
            .map(|k| w[k])
            .collect();
        let avg = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        assert!(
            avg(&still) > 1.5 * avg(&fast),
            "still {} fast {}",
            avg(&still),
            avg(&fast)
        );
    }

    #[test]
    fn the_kept_cubic_gives_what_interpolate_gives() {
        // Irregular spacing, a gap longer than the limit, a repeated stamp, fast rotation.
        let mut times: Vec<i64> = (0..40)
            .map(|k| k * 16_000_000 + (k % 3) * 1_500_000)
            .collect();
        times.extend((0..20).map(|k| 1_400_000_000 + k * 17_000_000));
        times.push(*times.last().unwrap());
        times.extend((1..10).map(|k| 1_800_000_000 + k * 15_000_000));
        let track = track_of(&times, |s| {
            (
                Vector3::new(
                    80.0 * (7.0 * s).sin(),
                    30.0 * s,
                    -250.0 + 10.0 * (3.0 * s).cos(),
                ),
                Vector3::new(0.4 * (5.0 * s).sin(), 2.9 * s, 0.3),
            )
        });
        let gap = GapLimit::DEFAULT;
        let mut cubic = None;
        // Forward, backward and jumping, with the cache kept across all of them (as a latency
        // pass keeps it across candidates), on samples and between them.
        let mut ts: Vec<i64> = (-2..420).map(|k| k * 5_123_457).collect();
        ts.extend((0..420).rev().map(|k| k * 5_123_457 + 777));
        ts.extend(times.iter().copied());
        ts.extend([
            1_000_000_000,
            16_000_000,
            1_700_000_000,
            1_401_000_000,
            3_000_000_000,
        ]);
        let mut kept = 0;
        for &t in &ts {
            let was = cubic;
            let got = pose_in(&track, t, gap, &mut cubic);
            assert_eq!(got, interpolate(&track, t, gap), "at {t} ns");
            kept += usize::from(was.is_some() && was == cubic && got.is_some());
        }
        assert!(kept > 200, "the cubic was kept {kept} times");
    }
}
