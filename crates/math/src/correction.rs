//! Live correction of EM poses by a fitted error field (`method.md` [32-33]).
//!
//! For a measured pose `(R, p)` and predicted errors `ê(p)`, `r̂(p)`, the corrected pose is
//! `p_c = p − ê(p)`, `R_c = R · exp(−r̂(p))` (undoing `R = R*·R_err`). The corrected quaternion keeps
//! the sign hemisphere of the raw one, so downstream filters see no sign flips. With an
//! orientation-aware model the predicted errors are `ê(p, a)`, `r̂(p, a)` at the measured sensor
//! axis `a = R·ẑ`.
//!
//! Safety: emcal never extrapolates. A position outside the model's box is passed unchanged
//! ([`Outcome::OutsideBox`]) unless clamping was asked for; a correction larger than the
//! [`SafetyBound`] is not applied ([`Outcome::BoundExceeded`]); with an orientation-aware model, a
//! sensor axis outside the cone of fitted axes is passed unchanged too
//! ([`Outcome::OutsideOrientations`], never clamped). Uncorrected poses are returned
//! bit-identical.
//!
//! Continuity (on by default, [`Corrector::edge_taper_mm`]): where the correction stops it would
//! jump from the whole correction to none, and a tool crossing the box's face or the bound would
//! jump by it. So the correction is faded *outside* what the fit covers, never inside: full inside
//! the box and below the bound (bit for bit as without the taper); beyond a face, the model at the
//! nearest point of the box, scaled down smoothly to zero over [`Corrector::edge_taper_mm`] outside
//! each face (at most a tenth of the box's width on that axis; [`outer_taper`]); beyond the bound
//! `B`, a correction of size `2B − |ê|` (position and orientation each, the smaller scale of the
//! two), so the output is continuous and reaches no correction at `2B` ([`bound_scale`]). Frames so
//! treated are [`Outcome::Tapered`] (`"tapered": true` in the log, no reason). With clamping there is no
//! face; the bound's rule still applies. The per-frame path ([`Corrector::correct`],
//! [`Corrector::correct_ndi`]) allocates nothing (tested with a counting allocator).

use nalgebra::{Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::Pose;
use crate::field::{Aabb, ErrorField, ErrorSample, Model};
use crate::pose::same_hemisphere;

/// How much larger than the [`BOUND_PERCENTILE`] of the errors seen in the fit data a correction
/// may be: factor.
pub const BOUND_FACTOR: f64 = 1.5;
/// The percentile of the fit data's error magnitudes the bound starts from (not the largest: one
/// bad frame must not widen it).
pub const BOUND_PERCENTILE: f64 = 99.5;
/// Added to the position bound (mm), so that a nearly error-free fit still corrects its noise.
pub const BOUND_MARGIN_MM: f64 = 1.0;
/// Added to the orientation bound (degrees).
pub const BOUND_MARGIN_DEG: f64 = 0.5;

/// Default of [`Corrector::edge_taper_mm`]: beyond a face of the box the correction fades to
/// zero over this distance, mm.
pub const EDGE_TAPER_MM: f64 = 10.0;

/// `3s² − 2s³` of `s` clamped to `[0, 1]`: 0 at 0, 1 at 1, flat at both ends.
fn smoothstep(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

/// The weight in `[0, 1]` of the correction at `p` for `bounds`: 1 inside the box, falling
/// smoothly (C¹) to 0 at `margin_mm` outside each face; the margin is at most a tenth of the box's
/// width on each axis. 0 outside the box for a margin of 0 (or NaN).
pub fn outer_taper(bounds: &Aabb, p: &Point3<f64>, margin_mm: f64) -> f64 {
    let w = bounds.widths();
    (0..3).fold(1.0, |acc, i| {
        let beyond = (bounds.min[i] - p[i]).max(p[i] - bounds.max[i]);
        if beyond <= 0.0 {
            return acc;
        }
        let m = margin_mm.min(0.1 * w[i]);
        if m.is_nan() || m <= 0.0 {
            return 0.0;
        }
        acc * smoothstep(1.0 - beyond / m)
    })
}

/// The scale in `[0, 1]` of a predicted error `[e; r]` (mm, rad) under `bound` `B`: 1 up to `B`;
/// beyond it `(2B − |e|) / |e|`, so the correction applied is `2B − |e|` (continuous at `B`, zero
/// at `2B` and beyond); the smaller of the position and orientation scales.
pub fn bound_scale(bound: &SafetyBound, pred: &[f64; 6]) -> f64 {
    let e = Vector3::new(pred[0], pred[1], pred[2]).norm();
    let r = Vector3::new(pred[3], pred[4], pred[5]).norm().to_degrees();
    let of = |v: f64, b: f64| {
        if v <= b {
            1.0
        } else if v.is_finite() {
            ((2.0 * b - v) / v).max(0.0)
        } else {
            0.0
        }
    };
    of(e, bound.position_mm).min(of(r, bound.orientation_deg))
}

/// Rotation vectors shorter than this (rad) take [`rotation_of`]'s series.
const SERIES_MAX_ANGLE: f64 = 0.1;

/// `UnitQuaternion::from_scaled_axis(v)`: `[cos(θ/2), sin(θ/2)·v/θ]`, `θ = |v|`. A correction's
/// rotation is small (under the safety bound, a few degrees), where the half angle's cosine and
/// `sin(θ/2)/θ` come from their series to f64 precision (the first term left out is below 1e-19 of
/// the result for `θ < SERIES_MAX_ANGLE`) instead of two libm calls and a square root; larger
/// angles take nalgebra's path. Allocation-free.
#[inline]
fn rotation_of(v: Vector3<f64>) -> UnitQuaternion<f64> {
    let t2 = v.norm_squared();
    if t2 < SERIES_MAX_ANGLE * SERIES_MAX_ANGLE {
        // h = θ/2: cos h and sin(h)/(2h) by Horner in h².
        let h2 = 0.25 * t2;
        let c = 1.0 - h2 / 2.0 * (1.0 - h2 / 12.0 * (1.0 - h2 / 30.0 * (1.0 - h2 / 56.0)));
        let s = 0.5 * (1.0 - h2 / 6.0 * (1.0 - h2 / 20.0 * (1.0 - h2 / 42.0 * (1.0 - h2 / 72.0))));
        UnitQuaternion::new_unchecked(Quaternion::new(c, s * v.x, s * v.y, s * v.z))
    } else {
        // Large, infinite or NaN: nalgebra's path (NaN never reaches here from a correction).
        UnitQuaternion::from_scaled_axis(v)
    }
}

/// The largest correction the proxy applies (magnitudes of `ê` in mm and of `r̂` in degrees).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyBound {
    /// Largest position correction `|ê(p)|` applied, mm.
    pub position_mm: f64,
    /// Largest rotation correction `|r̂(p)|` applied, degrees.
    pub orientation_deg: f64,
}

impl SafetyBound {
    /// The bound derived from fit data: `BOUND_FACTOR ×` the [`BOUND_PERCENTILE`] of the error
    /// magnitudes seen (nearest rank, over the finite samples), plus [`BOUND_MARGIN_MM`] /
    /// [`BOUND_MARGIN_DEG`]. A model asking for more than nearly anything in its own data (plus
    /// half again) is extrapolating wildly: the frame is better left raw. With fewer than 200
    /// samples the percentile is the largest.
    pub fn from_samples(samples: &[ErrorSample]) -> SafetyBound {
        let (mut p, mut o): (Vec<f64>, Vec<f64>) = samples
            .iter()
            .filter(|s| s.is_finite())
            .map(|s| (s.e.norm(), s.r.norm().to_degrees()))
            .unzip();
        SafetyBound {
            position_mm: BOUND_FACTOR * percentile(&mut p, BOUND_PERCENTILE) + BOUND_MARGIN_MM,
            orientation_deg: BOUND_FACTOR * percentile(&mut o, BOUND_PERCENTILE) + BOUND_MARGIN_DEG,
        }
    }

    /// Whether a predicted error `[e; r]` (mm, rad) lies within the bound: `|e| ≤ position_mm`
    /// and `|r|` in degrees `≤ orientation_deg`, exactly as those norms compare; their square roots
    /// are taken only for a norm within a relative 10⁻⁹ of its bound (`norm_within`).
    #[inline]
    pub fn allows(&self, pred: &[f64; 6]) -> bool {
        let e2 = pred[0] * pred[0] + pred[1] * pred[1] + pred[2] * pred[2];
        let r2 = pred[3] * pred[3] + pred[4] * pred[4] + pred[5] * pred[5];
        norm_within(e2, self.position_mm, self.position_mm, |e| e)
            && norm_within(
                r2,
                self.orientation_deg,
                self.orientation_deg.to_radians(),
                f64::to_degrees,
            )
    }
}

/// Whether `unit(√n2) ≤ b`, with the bits of that comparison, for a squared norm `n2`: `b_own`
/// is `b` in the norm's own unit (`unit` the conversion to `b`'s: the identity or
/// `to_degrees`, monotone and within a few units in the last place of a multiplication by
/// `b / b_own`). Far from the bound (`n2` beyond a relative 10⁻⁹ of `b_own²`, which rounding
/// cannot cross) the squares decide; near it, or for a bound whose square is not a normal
/// number (negative, NaN, tiny, overflowing), the square root is taken and compared.
#[inline]
fn norm_within(n2: f64, b: f64, b_own: f64, unit: impl Fn(f64) -> f64) -> bool {
    const MARGIN: f64 = 1e-9;
    let b2 = b_own * b_own;
    if b_own >= 0.0 && b2.is_normal() {
        if n2 < b2 * (1.0 - MARGIN) {
            return true;
        }
        if n2 > b2 * (1.0 + MARGIN) {
            return false;
        }
    }
    unit(n2.sqrt()) <= b
}

/// The nearest-rank `pct` percentile of `v` (reordered); 0 when empty.
fn percentile(v: &mut [f64], pct: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let rank = ((pct / 100.0) * v.len() as f64).ceil() as usize;
    let k = rank.clamp(1, v.len()) - 1;
    let (_, x, _) = v.select_nth_unstable_by(k, f64::total_cmp);
    *x
}

/// What [`Corrector::correct`] did with a pose.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Outcome {
    /// The pose was corrected.
    Corrected,
    /// The position lies outside the model's box; the pose is unchanged.
    OutsideBox,
    /// The model asked for more than the safety bound; the pose is unchanged.
    BoundExceeded,
    /// The sensor axis lies outside the cone of axes an orientation-aware model was fitted on;
    /// the pose is unchanged.
    OutsideOrientations,
    /// The raw pose was not a pose (non-finite numbers, zero quaternion); unchanged. Report it as
    /// `not_ok`.
    Invalid,
    /// Partially corrected (`"tapered": true` in the log): outside the box within the taper's margin, or a
    /// correction past the safety bound below twice it; the pose moved by part of the correction,
    /// so that it stays continuous where the correction stops (see the module docs).
    Tapered,
}

impl Outcome {
    /// Whether the pose was moved ([`Outcome::Corrected`] or [`Outcome::Tapered`]).
    pub fn moves_pose(self) -> bool {
        matches!(self, Outcome::Corrected | Outcome::Tapered)
    }
}

/// Applies a fitted error field to poses.
#[derive(Clone, Debug, PartialEq)]
pub struct Corrector {
    /// The error field.
    pub model: Model,
    /// The largest correction applied.
    pub bound: SafetyBound,
    /// Outside the box, correct with the field at the nearest point of the box instead of passing
    /// the pose unchanged.
    pub clamp_outside: bool,
    /// Distance outside the box's faces over which the correction fades to zero ([`outer_taper`],
    /// mm), also turning on the bound's continuous cap ([`bound_scale`]); [`EDGE_TAPER_MM`] by
    /// default; 0 turns both off (a pose outside the box or past the bound passes raw, and the
    /// output jumps there by the whole correction). Inside the box and below the bound it
    /// changes nothing.
    pub edge_taper_mm: f64,
}

impl Corrector {
    /// A corrector that passes poses outside the box unchanged.
    pub fn new(model: Model, bound: SafetyBound) -> Corrector {
        Corrector {
            model,
            bound,
            clamp_outside: false,
            edge_taper_mm: EDGE_TAPER_MM,
        }
    }

    /// Sets [`Corrector::edge_taper_mm`] (0: no taper).
    pub fn with_edge_taper(mut self, margin_mm: f64) -> Corrector {
        self.edge_taper_mm = margin_mm;
        self
    }

    /// Sets [`Corrector::clamp_outside`].
    pub fn with_clamp_outside(mut self, clamp: bool) -> Corrector {
        self.clamp_outside = clamp;
        self
    }

    /// The predicted error to apply at `p` for a sensor of rotation `rotation` (its axis
    /// `rotation·ẑ` is read only by orientation-aware models) and whether it is whole
    /// ([`Outcome::Corrected`]) or tapered ([`Outcome::Tapered`]), or why none is applied.
    #[inline]
    fn prediction(
        &self,
        p: &Point3<f64>,
        rotation: &UnitQuaternion<f64>,
    ) -> Result<([f64; 6], Outcome), Outcome> {
        // Inside the box is finite (a NaN or infinite coordinate is never inside).
        let inside = self.model.bounds().contains(p);
        if !inside && !p.iter().all(|v| v.is_finite()) {
            return Err(Outcome::Invalid);
        }
        let taper = !self.edge_taper_mm.is_nan() && self.edge_taper_mm > 0.0;
        let edge = if inside || self.clamp_outside {
            1.0
        } else if taper {
            outer_taper(self.model.bounds(), p, self.edge_taper_mm)
        } else {
            0.0
        };
        if edge <= 0.0 {
            return Err(Outcome::OutsideBox);
        }
        let pred = match self.model.axes() {
            None if inside => self.model.eval_unbounded(p),
            None => self.model.eval_clamped(p),
            Some(cone) => {
                let a = rotation * Vector3::z();
                if !cone.contains(&a) {
                    return Err(Outcome::OutsideOrientations);
                }
                let at = if inside {
                    *p
                } else {
                    self.model.bounds().clamp(p)
                };
                self.model.eval_unbounded_axis(&at, &a)
            }
        };
        let scale = if self.bound.allows(&pred) {
            1.0
        } else if taper {
            bound_scale(&self.bound, &pred)
        } else {
            0.0
        };
        if scale <= 0.0 {
            return Err(Outcome::BoundExceeded);
        }
        let w = edge * scale;
        Ok(if w < 1.0 {
            (pred.map(|v| v * w), Outcome::Tapered)
        } else {
            (pred, Outcome::Corrected)
        })
    }

    /// Corrects a pose: `p − ê(p)`, `R · exp(−r̂(p))`. Uncorrected poses come back unchanged.
    /// Allocation-free.
    pub fn correct(&self, pose: &Pose) -> (Pose, Outcome) {
        let p = Point3::from(pose.translation.vector);
        match self.prediction(&p, &pose.rotation) {
            Ok((pred, outcome)) => {
                let t = pose.translation.vector - Vector3::new(pred[0], pred[1], pred[2]);
                let dr = rotation_of(-Vector3::new(pred[3], pred[4], pred[5]));
                (
                    Pose::from_parts(Translation3::from(t), pose.rotation * dr),
                    outcome,
                )
            }
            Err(outcome) => (*pose, outcome),
        }
    }

    /// Corrects a pose in the NDI convention (`q = [w, x, y, z]`, `t` mm). The corrected quaternion
    /// lies in the hemisphere of the raw one. Uncorrected poses come back bit-identical.
    /// Allocation-free.
    pub fn correct_ndi(&self, q: [f64; 4], t: [f64; 3]) -> ([f64; 4], [f64; 3], Outcome) {
        let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
        let norm = raw.norm();
        if !(norm.is_finite() && norm > 1e-6) {
            return (q, t, Outcome::Invalid);
        }
        let unit = UnitQuaternion::new_unchecked(raw / norm);
        match self.prediction(&Point3::new(t[0], t[1], t[2]), &unit) {
            Ok((pred, outcome)) => {
                let dr = rotation_of(-Vector3::new(pred[3], pred[4], pred[5]));
                let c = unit * dr;
                let cq = same_hemisphere([c.w, c.i, c.j, c.k], q);
                (
                    cq,
                    [t[0] - pred[0], t[1] - pred[1], t[2] - pred[2]],
                    outcome,
                )
            }
            Err(outcome) => (q, t, outcome),
        }
    }

    /// Corrects a 5DOF sensor's pose (issue 9): the device measures its position and coil axis
    /// `a = R·ẑ`, not its roll about that axis. The position is corrected as by
    /// [`Corrector::correct`]; the rotation becomes `S · R`, with `S` the smallest rotation taking
    /// the measured axis to the corrected one, `exp(−r̂)·a` (the model's rotation error applied in
    /// the tracker's frame, the frame in which a 5DOF sensor's errors are fitted,
    /// [`crate::registration::five_dof::axis_error_sample`]: `r̂` reads the position and the axis
    /// alone, not the arbitrary reported roll), so the reported roll is left as it was (`S` turns
    /// about an axis perpendicular to `a`). Uncorrected poses come back unchanged.
    /// Allocation-free.
    pub fn correct_5dof(&self, pose: &Pose) -> (Pose, Outcome) {
        let (corrected, outcome) = self.correct(pose);
        if !outcome.moves_pose() {
            return (corrected, outcome);
        }
        let measured = pose.rotation * Vector3::z();
        // exp(−r̂) = Rᵀ·(R·exp(−r̂)), applied in the tracker's frame.
        let target = (pose.rotation.inverse() * corrected.rotation) * measured;
        let swing = UnitQuaternion::rotation_between(&measured, &target)
            .unwrap_or_else(UnitQuaternion::identity);
        (
            Pose::from_parts(corrected.translation, swing * pose.rotation),
            outcome,
        )
    }

    /// Corrects the position alone ([`Corrector::correct`]'s), the rotation kept as measured: for a
    /// 5DOF sensor whose axis the model's rotation errors cannot be applied to (they were fitted
    /// in another sensor's frame). Uncorrected poses come back unchanged. Allocation-free.
    pub fn correct_position(&self, pose: &Pose) -> (Pose, Outcome) {
        let (corrected, outcome) = self.correct(pose);
        if !outcome.moves_pose() {
            return (corrected, outcome);
        }
        (
            Pose::from_parts(corrected.translation, pose.rotation),
            outcome,
        )
    }

    /// [`Corrector::correct_ndi`] for single-precision poses (BX replies). Computed in `f64`.
    pub fn correct_ndi_f32(&self, q: [f32; 4], t: [f32; 3]) -> ([f32; 4], [f32; 3], Outcome) {
        let (cq, ct, outcome) = self.correct_ndi(q.map(f64::from), t.map(f64::from));
        if outcome.moves_pose() {
            (cq.map(|v| v as f32), ct.map(|v| v as f32), outcome)
        } else {
            (q, t, outcome)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{axis_samples, oriented, samples, smooth};
    use crate::field::{FitOptions, ModelSpec, fit_model};
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    struct Counting;
    thread_local! {
        static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
    }
    // SAFETY: forwards to the system allocator; only counts (per thread) on the side.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            ALLOCATIONS.with(|a| a.set(a.get() + 1));
            // SAFETY: same contract as ours.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as ours.
            unsafe { System.dealloc(ptr, layout) }
        }
    }
    #[global_allocator]
    static GLOBAL: Counting = Counting;

    fn allocations() -> usize {
        ALLOCATIONS.with(|a| a.get())
    }

    fn corrector(spec: &str) -> (Corrector, Vec<ErrorSample>) {
        let s = samples(1500, 31, 0.0, smooth);
        let model = fit_model(
            &spec.parse::<ModelSpec>().unwrap(),
            &s,
            &FitOptions::default(),
        )
        .unwrap();
        (Corrector::new(model, SafetyBound::from_samples(&s)), s)
    }

    fn pose(q: UnitQuaternion<f64>, t: Vector3<f64>) -> Pose {
        Pose::from_parts(Translation3::from(t), q)
    }

    #[test]
    fn small_rotations_match_nalgebra() {
        for &(x, y, z) in &[
            (0.0, 0.0, 0.0),
            (1e-9, -2e-9, 0.0),
            (1e-4, 3e-4, -2e-4),
            (0.01, -0.02, 0.005),
            (0.05, 0.06, -0.05),
            (0.0999, 0.0, 0.0),
            (0.1, 0.0, 0.0),
            (0.5, -0.3, 0.2),
        ] {
            let v = Vector3::new(x, y, z);
            let (a, b) = (rotation_of(v), UnitQuaternion::from_scaled_axis(v));
            for (p, q) in a.coords.iter().zip(b.coords.iter()) {
                assert!((p - q).abs() <= 4.0 * f64::EPSILON, "{v:?}: {a:?} vs {b:?}");
            }
            assert!((a.norm() - 1.0).abs() <= 4.0 * f64::EPSILON);
        }
    }

    #[test]
    fn correction_undoes_the_exact_field() {
        let (c, _) = corrector("bernstein:6");
        let f = |p: &Vector3<f64>| smooth(&Point3::from(*p));
        for (i, truth_t) in [
            Vector3::new(10.0, -20.0, -180.0),
            Vector3::new(-60.0, 40.0, -250.0),
        ]
        .iter()
        .enumerate()
        {
            let truth_r = UnitQuaternion::from_euler_angles(0.2 * i as f64, -0.4, 1.1);
            // The measured frame: p = p* + e(p*), R = R* · exp(r(p*)).
            let e = f(truth_t);
            let meas_t = truth_t + Vector3::new(e[0], e[1], e[2]);
            let meas_r = truth_r * UnitQuaternion::from_scaled_axis(Vector3::new(e[3], e[4], e[5]));
            let (corr, outcome) = c.correct(&pose(meas_r, meas_t));
            assert_eq!(outcome, Outcome::Corrected);
            // The field is evaluated at p, not p*: the error is the field's change over |e|,
            // estimated numerically with a central difference along e.
            let e_vec = Vector3::new(e[0], e[1], e[2]);
            let h = 1e-3;
            let dir = e_vec.normalize();
            let ep = f(&(truth_t + dir * h));
            let em = f(&(truth_t - dir * h));
            let grad = Vector3::new(ep[0] - em[0], ep[1] - em[1], ep[2] - em[2]) / (2.0 * h);
            let expected = grad.norm() * e_vec.norm();
            let got = (corr.translation.vector - truth_t).norm();
            assert!(
                got <= 1.5 * expected + 0.02,
                "position off by {got}, field variation {expected}"
            );
            assert!(
                got < 0.5 * e_vec.norm(),
                "no better than uncorrected: {got} vs {}",
                e_vec.norm()
            );
            let rot_err = (truth_r.inverse() * corr.rotation).angle().to_degrees();
            let raw_err = (truth_r.inverse() * meas_r).angle().to_degrees();
            assert!(
                rot_err < 0.2 * raw_err + 0.005,
                "rotation {rot_err}° vs raw {raw_err}°"
            );
        }
    }

    /// Corrected poses and their outcomes along a straight path of `n` steps.
    fn walk(c: &Corrector, from: Vector3<f64>, to: Vector3<f64>, n: usize) -> Vec<(Pose, Outcome)> {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.9);
        (0..=n)
            .map(|i| {
                let t = from + (to - from) * (i as f64 / n as f64);
                c.correct(&pose(q, t))
            })
            .collect()
    }

    /// Corrected positions (mm) and orientations along a straight path of `n` steps.
    fn path(c: &Corrector, from: Vector3<f64>, to: Vector3<f64>, n: usize) -> Vec<Pose> {
        walk(c, from, to, n).into_iter().map(|(p, _)| p).collect()
    }

    /// Largest step between consecutive poses: (mm, degrees).
    fn max_step(poses: &[Pose]) -> (f64, f64) {
        poses.windows(2).fold((0.0f64, 0.0f64), |(dt, dr), w| {
            let t = (w[1].translation.vector - w[0].translation.vector).norm();
            let r = w[0].rotation.angle_to(&w[1].rotation).to_degrees();
            (dt.max(t), dr.max(r))
        })
    }

    /// Outcomes along the same path as [`path`].
    fn outcomes(c: &Corrector, from: Vector3<f64>, to: Vector3<f64>, n: usize) -> Vec<Outcome> {
        walk(c, from, to, n).into_iter().map(|(_, o)| o).collect()
    }

    #[test]
    fn crossing_a_box_face_does_not_jump() {
        let (c, _) = corrector("bernstein:3");
        assert_eq!(c.edge_taper_mm, EDGE_TAPER_MM, "on by default");
        let b = *c.model.bounds();
        let step = 0.05;
        for axis in 0..3 {
            for dir in [-1.0, 1.0] {
                let face = if dir > 0.0 { b.max[axis] } else { b.min[axis] };
                let mut from = Vector3::new(0.0, 0.0, -200.0);
                let mut to = from;
                from[axis] = face - dir * 30.0;
                to[axis] = face + dir * 30.0;
                let n = (60.0 / step) as usize;
                let (dt, dr) = max_step(&path(&c, from, to, n));
                assert!(dt < 0.1, "axis {axis} {dir}: a step of {dt} mm");
                assert!(dr < 0.005, "axis {axis} {dir}: a step of {dr}°");
                let o = outcomes(&c, from, to, n);
                assert_eq!(o[0], Outcome::Corrected);
                assert!(o.contains(&Outcome::Tapered), "axis {axis} {dir}");
                assert_eq!(o[n], Outcome::OutsideBox, "raw beyond the margin");
                // Without the taper the pose jumps by the whole correction at the face.
                let (jump, _) = max_step(&path(&c.clone().with_edge_taper(0.0), from, to, n));
                assert!(
                    jump > 0.5,
                    "axis {axis}: the field is {jump} mm at the face"
                );
            }
        }
        let m = EDGE_TAPER_MM.min(0.1 * b.widths()[0]);
        let at = |dx: f64| outer_taper(&b, &Point3::new(b.max[0] + dx, 0.0, -200.0), 10.0);
        assert_eq!(at(-1.0), 1.0);
        assert_eq!(at(0.0), 1.0);
        assert!(at(0.5 * m) > 0.0 && at(0.5 * m) < 1.0);
        assert_eq!(at(m), 0.0);
    }

    /// Inside the box and below the bound the taper changes nothing, bit for bit.
    #[test]
    fn the_taper_changes_nothing_inside_the_box_and_below_the_bound() {
        let (c, s) = corrector("bernstein:3");
        let off = c.clone().with_edge_taper(0.0);
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.9);
        for smp in &s {
            let raw = pose(q, smp.p.coords);
            let (on, o1) = c.correct(&raw);
            let (without, o2) = off.correct(&raw);
            assert_eq!(o1, o2);
            assert_eq!(on, without);
        }
    }

    #[test]
    fn crossing_the_safety_bound_does_not_jump() {
        let (c, _) = corrector("bernstein:3");
        // A bound the field crosses along the path (|ê| varies by a few mm along x).
        let from = Vector3::new(-70.0, 0.0, -160.0);
        let to = Vector3::new(70.0, 0.0, -160.0);
        let mags: Vec<f64> = (0..=100)
            .map(|i| {
                let t = from + (to - from) * (f64::from(i) / 100.0);
                let e = c.model.eval(&Point3::from(t)).unwrap();
                Vector3::new(e[0], e[1], e[2]).norm()
            })
            .collect();
        let (lo, hi) = mags
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), m| (l.min(*m), h.max(*m)));
        assert!(hi - lo > 0.3, "the field varies along the path: {lo}..{hi}");
        // A bound crossed at B only (2B above the field everywhere), then one whose 2B is
        // crossed too.
        let mid = lo.max(0.5 * hi);
        for bound in [0.5 * (mid + hi), 0.45 * hi] {
            let mut c = c.clone();
            c.bound.position_mm = bound;
            c.bound.orientation_deg = 90.0;
            let n = 2800; // 0.05 mm steps
            let (dt, _) = max_step(&path(&c, from, to, n));
            assert!(dt < 0.1, "a step of {dt} mm at the bound {bound}");
            let o = outcomes(&c, from, to, n);
            assert!(o.contains(&Outcome::Tapered));
            assert!(lo >= bound || o.contains(&Outcome::Corrected));
            assert_eq!(o.contains(&Outcome::BoundExceeded), 2.0 * bound < hi);
            // Without the taper: a jump by the whole correction (at least B).
            let (jump, _) = max_step(&path(&c.clone().with_edge_taper(0.0), from, to, n));
            assert!(lo >= bound || jump > 0.5 * bound, "{jump}");
        }
        // The applied correction is 2B − |ê| between B and 2B.
        let b = SafetyBound {
            position_mm: 1.0,
            orientation_deg: 1.0,
        };
        assert_eq!(bound_scale(&b, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 1.0);
        assert!((bound_scale(&b, &[1.5, 0.0, 0.0, 0.0, 0.0, 0.0]) * 1.5 - 0.5).abs() < 1e-12);
        assert_eq!(bound_scale(&b, &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0]), 0.0);
        assert_eq!(
            bound_scale(&b, &[f64::INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0]),
            0.0
        );
    }

    #[test]
    fn uncorrected_poses_are_bit_identical() {
        let (c, _) = corrector("bernstein:3");
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let outside = pose(q, Vector3::new(10.1 + c.model.bounds().max[0], 0.0, -200.0));
        let (out, outcome) = c.correct(&outside);
        assert_eq!(outcome, Outcome::OutsideBox);
        assert_eq!(out, outside);
        let (qn, tn) = crate::pose::pose_to_ndi(&outside);
        assert_eq!(c.correct_ndi(qn, tn), (qn, tn, Outcome::OutsideBox));
        // A bound of zero refuses every correction.
        let strict = Corrector::new(
            c.model.clone(),
            SafetyBound {
                position_mm: 0.0,
                orientation_deg: 0.0,
            },
        );
        let inside = pose(q, Vector3::new(0.0, 0.0, -200.0));
        let (out, outcome) = strict.correct(&inside);
        assert_eq!(outcome, Outcome::BoundExceeded);
        assert_eq!(out, inside);
        let (qn, tn) = crate::pose::pose_to_ndi(&inside);
        assert_eq!(strict.correct_ndi(qn, tn), (qn, tn, Outcome::BoundExceeded));
        let q32 = qn.map(|v| v as f32);
        let t32 = tn.map(|v| v as f32);
        assert_eq!(
            strict.correct_ndi_f32(q32, t32),
            (q32, t32, Outcome::BoundExceeded)
        );
        assert_eq!(c.correct_ndi([0.0; 4], tn).2, Outcome::Invalid);
        assert_eq!(c.correct_ndi(qn, [f64::NAN, 0.0, 0.0]).2, Outcome::Invalid);
    }

    #[test]
    fn clamping_corrects_outside_the_box() {
        let (c, _) = corrector("bernstein:3");
        let c = c.with_clamp_outside(true);
        let b = *c.model.bounds();
        let q = UnitQuaternion::identity();
        let (out, outcome) = c.correct(&pose(q, Vector3::new(b.max[0] + 5.0, 0.0, -200.0)));
        assert_eq!(outcome, Outcome::Corrected);
        let at_edge = c.model.eval(&Point3::new(b.max[0], 0.0, -200.0)).unwrap();
        assert!((out.translation.vector.x - (b.max[0] + 5.0 - at_edge[0])).abs() < 1e-12);
    }

    #[test]
    fn hemisphere_is_kept() {
        let (c, _) = corrector("bernstein:3");
        let q = UnitQuaternion::from_euler_angles(0.5, -0.3, 2.9);
        let (qn, tn) = crate::pose::pose_to_ndi(&pose(q, Vector3::new(5.0, 5.0, -200.0)));
        for raw in [qn, qn.map(|v| -v)] {
            let (cq, _, outcome) = c.correct_ndi(raw, tn);
            assert_eq!(outcome, Outcome::Corrected);
            let dot: f64 = cq.iter().zip(raw).map(|(a, b)| a * b).sum();
            assert!(dot > 0.9, "dot {dot}");
            let norm: f64 = cq.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((norm - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn per_frame_path_does_not_allocate() {
        for spec in ["bernstein:8", "kdtree"] {
            let (c, s) = corrector(spec);
            let poses: Vec<Pose> = s
                .iter()
                .take(200)
                .map(|s| pose(UnitQuaternion::identity(), s.p.coords))
                .collect();
            let before = allocations();
            let mut sum = 0.0;
            for p in &poses {
                let (out, _) = c.correct(p);
                sum += out.translation.vector.x;
                let (q, t, _) = c.correct_ndi(
                    [1.0, 0.0, 0.0, 0.0],
                    [p.translation.x, p.translation.y, p.translation.z],
                );
                sum += q[0] + t[0];
                sum += c.model.eval_clamped(&Point3::new(1e4, 0.0, 0.0))[0];
            }
            assert_eq!(allocations() - before, 0, "{spec} allocated");
            assert!(sum.is_finite());
        }
    }

    /// A corrector with an orientation-aware model fitted on axes within 35° of a centre.
    fn axis_corrector() -> (Corrector, Vec<ErrorSample>) {
        let s = axis_samples(2000, 41, 35.0, 0.0, oriented);
        let spec: ModelSpec = "bernstein:4+axis:2".parse().unwrap();
        let model = fit_model(&spec, &s, &FitOptions::default()).unwrap();
        (Corrector::new(model, SafetyBound::from_samples(&s)), s)
    }

    /// A rotation whose sensor axis (`R·ẑ`) is `a`, rolled by `roll` radians about it.
    fn with_axis(a: &Vector3<f64>, roll: f64) -> UnitQuaternion<f64> {
        let to = UnitQuaternion::rotation_between(&Vector3::z(), a).unwrap();
        to * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)
    }

    #[test]
    fn axis_models_correct_with_the_measured_axis() {
        let (c, s) = axis_corrector();
        for (i, smp) in s.iter().take(50).enumerate() {
            let pred = c.model.eval_unbounded_axis(&smp.p, &smp.a);
            let q = with_axis(&smp.a, 0.3 * i as f64);
            let (out, outcome) = c.correct(&pose(q, smp.p.coords));
            assert_eq!(outcome, Outcome::Corrected);
            let dt = smp.p.coords - out.translation.vector;
            assert!((dt - Vector3::new(pred[0], pred[1], pred[2])).norm() < 1e-12);
            let dr = (q.inverse() * out.rotation).scaled_axis();
            assert!((dr + Vector3::new(pred[3], pred[4], pred[5])).norm() < 1e-12);
            // The roll about the axis does not change the prediction.
            let (rolled, _) = c.correct(&pose(with_axis(&smp.a, 1.7), smp.p.coords));
            assert!((rolled.translation.vector - out.translation.vector).norm() < 1e-12);
            // The NDI path agrees.
            let (qn, tn) = crate::pose::pose_to_ndi(&pose(q, smp.p.coords));
            let (_, ct, o) = c.correct_ndi(qn, tn);
            assert_eq!(o, Outcome::Corrected);
            let d = Vector3::from(ct) - out.translation.vector;
            assert!(d.norm() < 1e-9, "{d}");
        }
        // Different axes at one position: different corrections (the model reads the axis).
        let p = s[0].p.coords;
        let (a, _) = c.correct(&pose(with_axis(&s[0].a, 0.0), p));
        let (b, _) = c.correct(&pose(with_axis(&s[1].a, 0.0), p));
        assert!((a.translation.vector - b.translation.vector).norm() > 1e-3);
    }

    #[test]
    fn axes_outside_the_cone_pass_raw() {
        let (c, s) = axis_corrector();
        let cone = *c.model.axes().unwrap();
        let mean = Vector3::from(cone.mean);
        let tilt = nalgebra::Unit::new_normalize(mean.cross(&Vector3::x()));
        let outside =
            UnitQuaternion::from_axis_angle(&tilt, (cone.max_angle_deg + 2.0).to_radians()) * mean;
        let raw = pose(with_axis(&outside, 0.4), s[0].p.coords);
        let (out, outcome) = c.correct(&raw);
        assert_eq!(outcome, Outcome::OutsideOrientations);
        assert_eq!(out, raw);
        let (qn, tn) = crate::pose::pose_to_ndi(&raw);
        assert_eq!(
            c.correct_ndi(qn, tn),
            (qn, tn, Outcome::OutsideOrientations)
        );
        // Clamping applies to positions, never to axes.
        let clamped = c.clone().with_clamp_outside(true);
        assert_eq!(clamped.correct(&raw).1, Outcome::OutsideOrientations);
        // Outside the box with an axis inside the cone: OutsideBox as before.
        let b = *c.model.bounds();
        let far = pose(
            with_axis(&mean, 0.0),
            Vector3::new(b.max[0] + EDGE_TAPER_MM + 1.0, 0.0, -200.0),
        );
        assert_eq!(c.correct(&far).1, Outcome::OutsideBox);
    }

    #[test]
    fn axis_model_path_does_not_allocate() {
        let (c, s) = axis_corrector();
        let poses: Vec<Pose> = s
            .iter()
            .take(200)
            .map(|s| pose(with_axis(&s.a, 0.2), s.p.coords))
            .collect();
        let before = allocations();
        let mut sum = 0.0;
        for p in &poses {
            let (out, _) = c.correct(p);
            sum += out.translation.vector.x;
            let (qn, tn) = crate::pose::pose_to_ndi(p);
            let (q, t, _) = c.correct_ndi(qn, tn);
            sum += q[0] + t[0];
        }
        assert_eq!(allocations() - before, 0, "the axis model allocated");
        assert!(sum.is_finite());
    }

    #[test]
    fn five_dof_correction_moves_position_and_axis_and_keeps_the_roll() {
        let (c, s) = axis_corrector();
        for (i, smp) in s.iter().take(40).enumerate() {
            let q = with_axis(&smp.a, 0.37 * i as f64);
            let raw = pose(q, smp.p.coords);
            let (six, o6) = c.correct(&raw);
            let (five, o5) = c.correct_5dof(&raw);
            assert_eq!((o5, o6), (Outcome::Corrected, Outcome::Corrected));
            assert_eq!(five.translation, six.translation);
            // The axis is the model's rotation error undone in the tracker's frame, whatever the
            // roll: exp(−r̂)·a with exp(−r̂) = Rᵀ·(the 6DOF correction's rotation).
            let undo = q.inverse() * six.rotation;
            let (a5, a6) = (five.rotation * Vector3::z(), undo * (q * Vector3::z()));
            assert!((a5 - a6).norm() < 1e-12, "{a5} vs {a6}");
            let (rolled, _) = c.correct_5dof(&pose(with_axis(&smp.a, 2.0), smp.p.coords));
            assert!((rolled.rotation * Vector3::z() - a5).norm() < 1e-12);
            // The change is a swing about an axis perpendicular to the measured axis: no roll.
            let swing = five.rotation * q.inverse();
            if let Some(axis) = swing.axis() {
                assert!(
                    axis.dot(&smp.a).abs() < 1e-9,
                    "swing {axis:?} has a roll part"
                );
            }
        }
        // A frame passed raw stays bit-identical.
        let far = pose(UnitQuaternion::identity(), Vector3::new(1e4, 0.0, 0.0));
        assert_eq!(c.correct_5dof(&far), (far, Outcome::OutsideBox));
    }

    #[test]
    fn bound_from_samples() {
        let (_, s) = corrector("bernstein:1");
        let b = SafetyBound::from_samples(&s);
        let mut mags: Vec<f64> = s.iter().map(|s| s.e.norm()).collect();
        mags.sort_by(f64::total_cmp);
        let rank = (0.995 * mags.len() as f64).ceil() as usize;
        let q = mags[rank - 1];
        assert!(mags.len() >= 200 && q < mags[mags.len() - 1]);
        assert!((b.position_mm - (1.5 * q + 1.0)).abs() < 1e-12);
        assert!(b.allows(&[q, 0.0, 0.0, 0.0, 0.0, 0.0]));
        assert!(!b.allows(&[2.0 * q + 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]));
    }

    /// `allows` by squared norms gives the bits of the square-root comparison it replaced, at
    /// and around the bound (a few units in the last place either side), far from it, and for
    /// bounds that are zero, tiny, huge, negative, infinite or NaN.
    #[test]
    fn allows_compares_as_the_norms_do() {
        let reference = |b: &SafetyBound, p: &[f64; 6]| {
            let e = Vector3::new(p[0], p[1], p[2]).norm();
            let r = Vector3::new(p[3], p[4], p[5]).norm().to_degrees();
            e <= b.position_mm && r <= b.orientation_deg
        };
        let mut checked = 0;
        for bound in [
            0.0,
            1e-160,
            1e-3,
            0.7,
            2.5,
            3.3,
            17.0,
            1e160,
            -1.0,
            f64::INFINITY,
            f64::NAN,
        ] {
            let b = SafetyBound {
                position_mm: bound,
                orientation_deg: bound,
            };
            let rad = bound.to_radians();
            for dir in [
                [1.0, 0.0, 0.0],
                [0.6, 0.8, 0.0],
                [0.3, -0.5, 0.812_403_840_463_596],
            ] {
                for k in -40i64..=40 {
                    let f = 1.0 + k as f64 * f64::EPSILON / 4.0;
                    for (m, other) in [(bound, 0.0), (rad, 0.0), (0.0, rad), (bound, rad)] {
                        for scale in [f, 0.5 * f, 2.0 * f, 1.0e-3, 1e3] {
                            let v = m * scale;
                            let w = other * scale;
                            let p = [
                                v * dir[0],
                                v * dir[1],
                                v * dir[2],
                                w * dir[2],
                                w * dir[0],
                                w * dir[1],
                            ];
                            assert_eq!(b.allows(&p), reference(&b, &p), "{bound} {p:?}");
                            checked += 1;
                        }
                    }
                }
            }
        }
        for p in [[f64::NAN; 6], [f64::INFINITY; 6], [0.0; 6]] {
            let b = SafetyBound {
                position_mm: 3.0,
                orientation_deg: 2.0,
            };
            assert_eq!(b.allows(&p), reference(&b, &p));
        }
        assert!(checked > 10_000);
    }

    #[test]
    fn one_bad_frame_does_not_widen_the_bound() {
        let (_, s) = corrector("bernstein:1");
        let clean = SafetyBound::from_samples(&s);
        let mut bad = s.clone();
        bad.push(ErrorSample::new(
            s[0].p,
            Vector3::new(80.0, 0.0, 0.0),
            Vector3::new(0.0, 0.3, 0.0),
        ));
        let b = SafetyBound::from_samples(&bad);
        assert!(
            b.position_mm <= clean.position_mm * 1.01,
            "{b:?} vs {clean:?}"
        );
        assert!(b.orientation_deg <= clean.orientation_deg * 1.01);
        // Small data: the largest error still counts.
        let few = SafetyBound::from_samples(&bad[bad.len() - 10..]);
        assert!((few.position_mm - (1.5 * 80.0 + 1.0)).abs() < 1e-9);
    }
}
