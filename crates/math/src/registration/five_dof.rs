//! Registration with a 5DOF sensor on the calibration body (issue 9 §2).
//!
//! A 5DOF sensor reports its position and its coil axis `a_m = R_m·ẑ`; the roll it reports about
//! that axis is arbitrary (it may drift from frame to frame). So in `F_A · F_m = F_OT · F_B` only
//! these are observed: the positions, `R_A·p_m + p_A = R_OT·p_B + p_OT`, and the axes,
//! `R_A·a_m = R_OT·b` with `b = R_B·ẑ` the sensor's axis in the marker body. `F_A` (6 degrees of
//! freedom), `p_B` (3) and `b` (2) are determined; `F_B`'s roll about `b` is not, by any data.
//!
//! The steps:
//! 1. the motion checks of [`super::register`] on the reference body's rotations (the EM rotations'
//!    rolls are not data);
//! 2. a first estimate from one linear least-squares problem in `R_A` (nine entries, projected on
//!    the rotations afterwards), `p_A`, `p_B` and `b`, stacking the position and the axis equations
//!    above (the axis rows weighted by the orientation weight in mm per radian), then `p_A`, `p_B`
//!    again with the projected `R_A`;
//! 3. the robust joint refinement of [`super::register`], its orientation residual taken against
//!    the measured rotation with its roll aligned to the current truth
//!    ([`measured_rotation`]): what is left is the rotation between the true and the measured
//!    axis, so the refinement fits positions and axes only;
//! 4. the convention for the roll ([`axis_convention`]): `F_B`'s rotation is the smallest rotation
//!    taking `ẑ` to `b`. The truth `F_A⁻¹·F_OT·F_B` of a frame then has the right position and axis
//!    and a roll of no meaning; error samples compare axes only ([`axis_error_sample`]).

use nalgebra::{DMatrix, DVector, Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

use super::{
    PosePair, Registration, RegistrationOptions, SensorKind, check_motion, checked_start, finish,
    refine, relative_motions, solve_normal_6,
};
use crate::field::axis::{AxisModelSpec, design_row};
use crate::field::bernstein::fit_box;
use crate::field::{ErrorSample, ModelSpec, error_of};
use crate::{Error, Pose, Result};

/// The smallest rotation taking `ẑ` to `r·ẑ` (a half turn about `x` when `r·ẑ = −ẑ`): the frame of
/// a 5DOF sensor's axis with the reported roll taken out, a function of the axis alone.
pub fn axis_frame(r: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    frame_of_axis(&(r * Vector3::z()))
}

/// The smallest rotation taking `ẑ` to `axis` (a half turn about `x` for `−ẑ`).
fn frame_of_axis(axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), axis).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    })
}

/// The convention that fixes a 5DOF sensor's unobservable `F_B` roll: the same position, and the
/// rotation [`axis_frame`] of `F_B`'s (the smallest rotation taking the sensor's `ẑ` to its axis in
/// the marker body).
pub fn axis_convention(f_b: &Pose) -> Pose {
    Pose::from_parts(f_b.translation, axis_frame(&f_b.rotation))
}

/// The rotation a frame's orientation residual is taken against: the reported one for a 6DOF
/// sensor; for a 5DOF sensor the truth turned by the smallest rotation taking the true axis to the
/// measured one (the reported rotation with its roll aligned to the truth, the closest rotation to
/// the truth that has the measured axis), so `log(R*ᵀ·R)` is the axis error alone.
pub fn measured_rotation(
    sensor: SensorKind,
    truth: &UnitQuaternion<f64>,
    reported: &UnitQuaternion<f64>,
) -> UnitQuaternion<f64> {
    match sensor {
        SensorKind::SixDof => *reported,
        SensorKind::FiveDof => {
            let (a_t, a_m) = (truth * Vector3::z(), reported * Vector3::z());
            match UnitQuaternion::rotation_between(&a_t, &a_m) {
                Some(s) => s * truth,
                None => *reported,
            }
        }
    }
}

/// The error sample of a 5DOF frame: `e` as [`error_of`]; `r` the rotation vector, in the
/// tracker's frame, of the smallest rotation taking the true axis to the measured one, so that
/// `exp(−r)·a_m` is the true axis, `|r|` the axis error, and `r` a function of the pose's position
/// and axis alone (not of the reported roll, which is arbitrary). `r` is perpendicular to the
/// measured axis: its component along it, a rotation about the axis, is not observed
/// ([`fill_unobserved_rotation`] fills it). A correction of such samples applies `exp(−r̂)` in
/// the same frame ([`crate::correction::Corrector::correct_5dof`]).
pub fn axis_error_sample(measured: &Pose, truth: &Pose) -> ErrorSample {
    let (a_m, a_t) = (
        measured.rotation * Vector3::z(),
        truth.rotation * Vector3::z(),
    );
    let r = UnitQuaternion::rotation_between(&a_t, &a_m)
        .map(|q| q.scaled_axis())
        .unwrap_or_else(Vector3::zeros);
    ErrorSample {
        r,
        axis_only: true,
        ..error_of(measured, truth)
    }
}

/// The model whose least-squares fit fills 5DOF samples' unobserved rotation components
/// ([`fill_unobserved_rotation`]): Bernstein of position degree `degree` and, when `axis_degree`
/// is set, axis terms of that degree (`f(p) + Σ a_k g_k(p)`); [`FillSpec::of`] the one for a model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FillSpec {
    /// The position part's degree.
    pub degree: u32,
    /// The axis terms' degree; `None`: a position-only fill.
    pub axis_degree: Option<u32>,
}

impl FillSpec {
    /// The fill of a position-only model: position degree 4, no axis terms.
    pub const POSITION: FillSpec = FillSpec {
        degree: 4,
        axis_degree: None,
    };

    /// The fill auto's first cross-validations and refinement rounds run on (their candidates'
    /// degrees are not known yet): position degree 4, axis terms of degree 1.
    pub const AXIS: FillSpec = FillSpec {
        degree: 4,
        axis_degree: Some(1),
    };

    /// The fill for samples a `model` is fitted to. A position-only model (Bernstein, KD-tree)
    /// gets [`FillSpec::POSITION`]: axis terms in the fill would add the isotropic part `h(p)·a`
    /// of their matrix, a rotation about the axis that no 5DOF sample observes, set by the ridge
    /// alone, and that arbitrary part becomes the target the model fits (`benches/other_lab.sh`,
    /// `--seed 7 --five-dof`, no orientation term, `bernstein:6`: the corrected axis 0.0610° with
    /// the [`FillSpec::AXIS`] fill, 0.0404° with this one, the floor 0.038°). An
    /// orientation-aware model gets its own degrees: the fill is then that model's least-squares
    /// fit of what the samples observe, and the model refitted to the filled samples keeps it (a
    /// lower-degree fill is a target the model's axis terms partly fit instead of the data). The
    /// filled part is not scored ([`crate::field::residual_after`] of a 5DOF sample is its axis
    /// angle), and position-only candidates are scored on their own fill beside orientation-aware
    /// ones ([`crate::field::Filled`]). Against [`FillSpec::AXIS`] for every axis model
    /// (`benches/other_lab.sh`, `benches/accuracy.sh`): the other lab's `--seed 7 --five-dof
    /// --orient 1.0` axis 0.0996° → 0.0829° (with `--f-b-from` 0.0672° → 0.0566°),
    /// `multi-sensor` seed 1 0.065° → 0.059°, `5dof` 0.042° / 0.039° → 0.042° / 0.040°.
    pub fn of(model: &ModelSpec) -> FillSpec {
        match *model {
            ModelSpec::BernsteinAxis {
                degree,
                axis_degree,
            } => FillSpec {
                degree,
                axis_degree: Some(axis_degree),
            },
            ModelSpec::Bernstein { .. } | ModelSpec::KdTree(_) => FillSpec::POSITION,
        }
    }
}

/// Relative ridge of the fill's system (to its mean diagonal). The component along the axes is
/// seen only through how the axes vary (a ±35° cone sees it weakly), so without a ridge the noise
/// of the observed components is amplified into it. On `tests/data/scenarios/5dof-5.toml`
/// (`emcal eval`'s corrected axis error, `bernstein:4+axis:1`): 0.155° at 1e-6, 0.043° at 1e-3,
/// 0.041° at 1e-2 and 1e-1, 0.049° at 1, 0.061° at 10, 0.068° with no fill at all.
const FILL_RIDGE: f64 = 1e-2;

/// A 5DOF sample observes only the part of its rotation error perpendicular to its axis `a`
/// ([`axis_error_sample`] sets the part along `a` to zero); a model fitted to such samples would
/// fit that zero too, which is not a smooth function of the axis (`r − (r·a)a`), and the model's
/// error on it leaks into the axis. This fills the unobserved part: one weighted least-squares fit
/// of the model `fill` (`f(p)`, or `f(p) + Σ a_k g_k(p)`, rotation outputs only) to what every sample observes
/// (for an [`ErrorSample::axis_only`] sample the projection of the rotation on the plane perpendicular to `a`, for the
/// others all of it), then each 5DOF sample's rotation becomes its observed part plus the fit's
/// component along its axis. Every later fit then sees a smooth target whose observed part is the
/// data. Samples not [`ErrorSample::axis_only`] (6DOF) are left alone.
pub fn fill_unobserved_rotation(samples: &mut [ErrorSample], fill: FillSpec) -> Result<()> {
    if !samples.iter().any(|s| s.axis_only) {
        return Ok(());
    }
    let spec = AxisModelSpec {
        degree: fill.degree,
        axis_degree: fill.axis_degree.unwrap_or(0),
    };
    spec.validate()?;
    let bounds = fit_box(samples)?;
    // The basis visits the position terms first: a position-only fill keeps those.
    let m = match fill.axis_degree {
        Some(_) => spec.parameter_count(),
        None => (spec.degree as usize + 1).pow(3),
    };
    let n = 3 * m;
    let mut gram = DMatrix::<f64>::zeros(n, n);
    let mut rhs = DVector::<f64>::zeros(n);
    let mut phi = vec![0.0; spec.parameter_count()];
    let mut rows = DMatrix::<f64>::zeros(FILL_BLOCK, n);
    let mut ys = DVector::<f64>::zeros(FILL_BLOCK);
    let mut used = 0;
    let mut flush = |rows: &DMatrix<f64>, ys: &DVector<f64>, k: usize| {
        let (r, y) = (rows.rows(0, k), ys.rows(0, k));
        gram += r.transpose() * r;
        rhs += r.transpose() * y;
    };
    for s in samples.iter() {
        design_row(&spec, &bounds, &s.p, &s.a).for_each(|j, v| phi[j] = v);
        let sw = s.w.max(0.0).sqrt();
        let directions = if s.axis_only {
            let u = s.a.cross(&least_aligned(&s.a)).normalize();
            [Some(u), Some(s.a.cross(&u)), None]
        } else {
            [Some(Vector3::x()), Some(Vector3::y()), Some(Vector3::z())]
        };
        for u in directions.into_iter().flatten() {
            for (j, &v) in phi.iter().take(m).enumerate() {
                for c in 0..3 {
                    rows[(used, 3 * j + c)] = sw * v * u[c];
                }
            }
            ys[used] = sw * u.dot(&s.r);
            used += 1;
            if used == FILL_BLOCK {
                flush(&rows, &ys, used);
                used = 0;
            }
        }
    }
    flush(&rows, &ys, used);
    let ridge = FILL_RIDGE * gram.trace() / n as f64;
    for k in 0..n {
        gram[(k, k)] += ridge;
    }
    let coef = gram.cholesky().ok_or(Error::Degenerate {
        what: "the fill of the 5DOF samples' unobserved rotation",
    })?;
    let coef = coef.solve(&rhs);
    if coef.iter().any(|v| !v.is_finite()) {
        return Err(Error::NonFinite {
            what: "the fill of the 5DOF samples' unobserved rotation",
        });
    }
    for s in samples.iter_mut().filter(|s| s.axis_only) {
        let mut fit = Vector3::zeros();
        design_row(&spec, &bounds, &s.p, &s.a).for_each(|j, v| {
            if j < m {
                fit += v * Vector3::new(coef[3 * j], coef[3 * j + 1], coef[3 * j + 2]);
            }
        });
        s.r = (s.r - s.r.dot(&s.a) * s.a) + fit.dot(&s.a) * s.a;
    }
    Ok(())
}

/// Rows of the fill's design matrix summed at a time.
const FILL_BLOCK: usize = 256;

/// The coordinate axis least aligned with `a` (a direction never parallel to it).
fn least_aligned(a: &Vector3<f64>) -> Vector3<f64> {
    let i = a.iamin();
    Vector3::ith(i, 1.0)
}

/// The registration of a 5DOF sensor (module docs), called by [`super::register`] after its input
/// checks.
pub(super) fn register(pairs: &[PosePair], options: &RegistrationOptions) -> Result<Registration> {
    let motions_used = check_rotation(pairs, options)?;
    let (f_a, f_b) = first_estimate(pairs, options)?;
    let mut reg = checked_start(pairs, &f_a, &f_b, options)?;
    reg.initial_iterations = 1;
    reg.motions_used = motions_used;
    if options.refine {
        refine(pairs, &mut reg, options);
    }
    Ok(finish(pairs, reg))
}

/// The motion checks on the reference body's relative rotations; the motions with an axis.
fn check_rotation(pairs: &[PosePair], options: &RegistrationOptions) -> Result<usize> {
    let min_angle = options.min_angle_deg.to_radians();
    let mut max_seen: f64 = 0.0;
    let mut scatter = Matrix3::zeros();
    let mut used = 0;
    for m in relative_motions(pairs, options.anchors) {
        let q = m.d.rotation.angle();
        max_seen = max_seen.max(q);
        if q < min_angle {
            continue;
        }
        if let Some(axis) = m.d.rotation.axis() {
            scatter += q * axis.into_inner() * axis.into_inner().transpose();
            used += 1;
        }
    }
    check_motion(used > 0, max_seen, &scatter, options)?;
    Ok(used)
}

type Mat18 = SMatrix<f64, 18, 18>;
type Vec18 = SVector<f64, 18>;

/// Step 2: the linear first estimate of `F_A` and `F_B` (roll by the convention).
fn first_estimate(pairs: &[PosePair], options: &RegistrationOptions) -> Result<(Pose, Pose)> {
    let degenerate = || Error::Degenerate {
        what: "the 5DOF registration's linear first estimate is rank deficient",
    };
    let w = options.orientation_weight_mm_per_rad.unwrap_or(100.0);
    let mut ata = Mat18::zeros();
    let mut atb = Vec18::zeros();
    let mut add_row = |row: &[(usize, f64)], rhs: f64| {
        for &(i, vi) in row {
            atb[i] += vi * rhs;
            for &(j, vj) in row {
                ata[(i, j)] += vi * vj;
            }
        }
    };
    for pair in pairs {
        let r_ot = pair.reference.rotation.to_rotation_matrix().into_inner();
        let p_ot = pair.reference.translation.vector;
        let p_m = pair.em.translation.vector;
        let a_m = pair.em.rotation * Vector3::z();
        for i in 0..3 {
            // R_A p_m + p_A − R_OT p_B = p_OT
            let mut row = Vec::with_capacity(7);
            for j in 0..3 {
                row.push((3 * i + j, p_m[j]));
                row.push((12 + j, -r_ot[(i, j)]));
            }
            row.push((9 + i, 1.0));
            add_row(&row, p_ot[i]);
            // w (R_A a_m − R_OT b) = 0
            let row: Vec<(usize, f64)> = (0..3)
                .flat_map(|j| [(3 * i + j, w * a_m[j]), (15 + j, -w * r_ot[(i, j)])])
                .collect();
            add_row(&row, 0.0);
        }
    }
    let x = solve_scaled(ata, atb).ok_or_else(degenerate)?;
    let m = Matrix3::from_fn(|i, j| x[3 * i + j]);
    let r_a = nearest_rotation(&m).ok_or_else(degenerate)?;
    // p_A, p_B again with the rotation: p_A − R_OT p_B = p_OT − R_A p_m.
    let mut ata6 = [[0.0f64; 6]; 6];
    let mut atb6 = [0.0f64; 6];
    let mut b = Vector3::zeros();
    for pair in pairs {
        let r_ot = pair.reference.rotation.to_rotation_matrix().into_inner();
        let rhs = pair.reference.translation.vector - r_a * pair.em.translation.vector;
        for i in 0..3 {
            let mut row = [0.0f64; 6];
            row[i] = 1.0;
            for j in 0..3 {
                row[3 + j] = -r_ot[(i, j)];
            }
            for r in 0..6 {
                atb6[r] += row[r] * rhs[i];
                for c in r..6 {
                    ata6[r][c] += row[r] * row[c];
                }
            }
        }
        b += pair.reference.rotation.inverse() * (r_a * (pair.em.rotation * Vector3::z()));
    }
    let p = solve_normal_6(&ata6, &atb6).ok_or_else(degenerate)?;
    let (p_a, p_b) = (
        Vector3::new(p[0], p[1], p[2]),
        Vector3::new(p[3], p[4], p[5]),
    );
    let b = b.try_normalize(1e-9).ok_or_else(degenerate)?;
    let f_b_rot = frame_of_axis(&b);
    let f_a = Pose::from_parts(p_a.into(), UnitQuaternion::from_matrix(&r_a));
    let f_b = Pose::from_parts(p_b.into(), f_b_rot);
    if [p_a, p_b].iter().any(|v| v.iter().any(|c| !c.is_finite())) {
        return Err(Error::NonFinite {
            what: "5DOF registration first estimate",
        });
    }
    Ok((f_a, f_b))
}

/// `F_B` of a 5DOF sensor with `F_A` known (a further sensor of the body, [`super::register_f_b`]):
/// `p_B` the mean of `R_OTᵀ·(R_A·p_m + p_A − p_OT)`, the axis `b` the normalised mean of
/// `R_OTᵀ·R_A·a_m`, the roll by [`axis_convention`].
pub(super) fn f_b_given_f_a(pairs: &[PosePair], f_a: &Pose) -> Result<Pose> {
    let (mut p, mut b) = (Vector3::zeros(), Vector3::zeros());
    for pair in pairs {
        let inv = pair.reference.rotation.inverse();
        let in_g = f_a.rotation * pair.em.translation.vector + f_a.translation.vector;
        p += inv * (in_g - pair.reference.translation.vector);
        b += inv * (f_a.rotation * (pair.em.rotation * Vector3::z()));
    }
    let n = pairs.len().max(1) as f64;
    let b = b.try_normalize(1e-9).ok_or(Error::Degenerate {
        what: "the 5DOF sensor's axes cancel out",
    })?;
    Ok(Pose::from_parts((p / n).into(), frame_of_axis(&b)))
}

/// Solves symmetric normal equations with Jacobi scaling (Cholesky, else an SVD pseudo-inverse).
fn solve_scaled(mut m: Mat18, rhs: Vec18) -> Option<Vec18> {
    let d = Vec18::from_fn(|i, _| {
        if m[(i, i)] > 0.0 {
            1.0 / m[(i, i)].sqrt()
        } else {
            1.0
        }
    });
    for r in 0..18 {
        for c in 0..18 {
            m[(r, c)] *= d[r] * d[c];
        }
    }
    let scaled = rhs.component_mul(&d);
    let y = match m.cholesky() {
        Some(ch) => ch.solve(&scaled),
        None => m.svd(true, true).solve(&scaled, 1e-12).ok()?,
    };
    let x = y.component_mul(&d);
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The rotation nearest to `m` in the Frobenius norm (`U·diag(1, 1, ±1)·Vᵀ`).
fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    if svd.singular_values.min() <= 1e-9 * svd.singular_values.max() {
        return None;
    }
    let sign = (u * v_t).determinant().signum();
    let fix = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign));
    Some(u * fix * v_t)
}

#[cfg(test)]
mod tests {
    use super::super::testgen::{Noise, generate};
    use super::super::{RegistrationOptions, register};
    use super::*;

    /// The generated pairs as a 5DOF sensor reports them: the rotation replaced by its axis frame
    /// turned by a roll that drifts from frame to frame.
    fn as_five_dof(pairs: &mut [PosePair]) {
        for (k, p) in pairs.iter_mut().enumerate() {
            let roll = 0.37 * k as f64 + (0.11 * k as f64).sin();
            p.em.rotation = axis_frame(&p.em.rotation)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        }
    }

    fn axis_deg(a: &Pose, b: &Pose) -> f64 {
        (a.rotation * Vector3::z())
            .angle(&(b.rotation * Vector3::z()))
            .to_degrees()
    }

    fn five_dof_options() -> RegistrationOptions {
        RegistrationOptions::default().with_sensor(SensorKind::FiveDof)
    }

    #[test]
    fn noise_free_five_dof_recovers_f_a_position_and_axis_of_f_b() {
        for seed in [11, 12] {
            let mut g = generate(80, seed, Noise::none());
            as_five_dof(&mut g.pairs);
            let reg = register(&g.pairs, &five_dof_options()).unwrap();
            assert!(!reg.f_b_roll_observable());
            assert!(reg.f_a.rotation.angle_to(&g.f_a.rotation) < 1e-8);
            assert!((reg.f_a.translation.vector - g.f_a.translation.vector).norm() < 1e-6);
            assert!((reg.f_b.translation.vector - g.f_b.translation.vector).norm() < 1e-6);
            assert!(axis_deg(&reg.f_b, &g.f_b) < 1e-6);
            // The roll is the convention's, not the truth's.
            assert!(reg.f_b.rotation.angle_to(&axis_convention(&g.f_b).rotation) < 1e-8);
            assert!(reg.residual.rms_mm < 1e-6);
            assert!(reg.orientation_residual_deg < 1e-6);
        }
    }

    #[test]
    fn noisy_five_dof_registration_is_the_truth_to_the_noise() {
        for seed in [3, 4] {
            let mut g = generate(300, seed, Noise::default());
            as_five_dof(&mut g.pairs);
            let reg = register(&g.pairs, &five_dof_options()).unwrap();
            let ra = reg.f_a.rotation.angle_to(&g.f_a.rotation).to_degrees();
            let pa = (reg.f_a.translation.vector - g.f_a.translation.vector).norm();
            let pb = (reg.f_b.translation.vector - g.f_b.translation.vector).norm();
            let ab = axis_deg(&reg.f_b, &g.f_b);
            assert!(ra < 0.05 && ab < 0.05, "rotation errors {ra} {ab} deg");
            assert!(pa < 0.1 && pb < 0.1, "translation errors {pa} {pb} mm");
            let expect = (3.0f64 * (0.06f64.powi(2) + 0.03f64.powi(2))).sqrt();
            assert!(
                (reg.residual.rms_mm - expect).abs() < 0.5 * expect,
                "rms {} vs {expect}",
                reg.residual.rms_mm
            );
            // Read as 6DOF, the drifting roll spoils the registration.
            let six = register(&g.pairs, &RegistrationOptions::default());
            assert!(!six.is_ok_and(|r| r.orientation_residual_deg <= 1.0));
        }
    }

    #[test]
    fn a_second_sensor_is_registered_against_the_first_ones_f_a() {
        for (seed, kind) in [(21, SensorKind::FiveDof), (22, SensorKind::SixDof)] {
            let g = generate(200, seed, Noise::default());
            let f_b2 = Pose::from_parts(
                Vector3::new(40.0, -25.0, 55.0).into(),
                UnitQuaternion::from_euler_angles(1.0, 0.2, -0.4),
            );
            let mut pairs: Vec<PosePair> = g
                .pairs
                .iter()
                .zip(&g.truth_em)
                .map(|(p, em)| {
                    // The same instants: the second sensor's true pose, with the first's noise.
                    let truth2 = g.f_a.inverse() * (g.f_a * em * g.f_b.inverse()) * f_b2;
                    let noise = em.inverse() * p.em;
                    PosePair {
                        em: truth2 * noise,
                        reference: p.reference,
                    }
                })
                .collect();
            if kind == SensorKind::FiveDof {
                as_five_dof(&mut pairs);
            }
            let opts = RegistrationOptions::default().with_sensor(kind);
            let reg = super::super::register_f_b(&pairs, &g.f_a, &opts).unwrap();
            assert_eq!(reg.f_a, g.f_a, "F_A is held");
            let pb = (reg.f_b.translation.vector - f_b2.translation.vector).norm();
            let ab = axis_deg(&reg.f_b, &f_b2);
            assert!(pb < 0.1 && ab < 0.05, "{kind}: {pb} mm, {ab} deg");
            if kind == SensorKind::SixDof {
                assert!(reg.f_b.rotation.angle_to(&f_b2.rotation).to_degrees() < 0.05);
            }
        }
    }

    #[test]
    fn axis_error_samples_ignore_the_reported_roll() {
        let truth = Pose::from_parts(
            Vector3::new(1.0, 2.0, -250.0).into(),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        );
        let tilt = UnitQuaternion::from_euler_angles(0.004, -0.003, 0.0);
        let mut first: Option<ErrorSample> = None;
        for k in 0..8 {
            let roll = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.8 * k as f64);
            let measured = Pose::from_parts(
                Vector3::new(1.5, 2.0, -249.0).into(),
                tilt * truth.rotation * roll,
            );
            let s = axis_error_sample(&measured, &truth);
            let want = axis_deg(&measured, &truth);
            assert!((s.r.norm().to_degrees() - want).abs() < 1e-9);
            let a_m = measured.rotation * Vector3::z();
            let back = UnitQuaternion::from_scaled_axis(-s.r) * a_m;
            assert!((back - truth.rotation * Vector3::z()).norm() < 1e-12);
            assert!(s.r.dot(&a_m).abs() < 1e-15, "r has a part along the axis");
            assert!((s.e - Vector3::new(0.5, 0.0, 1.0)).norm() < 1e-12);
            let f = *first.get_or_insert(s);
            assert!((f.r - s.r).norm() < 1e-12, "r depends on the roll");
        }
    }

    /// Samples of a rotation-error field of the position alone, `ρ₀(p)`, seen by a 5DOF sensor
    /// whose axis sweeps ±35°: a position-only model fitted after the fill for its family
    /// ([`FillSpec::of`]: no axis terms) corrects the axis of other poses (new axes at the same
    /// positions) to a fraction of what it reaches after a fill with axis terms, whose isotropic
    /// part `h(p)·a` no sample observes (noise-free: 0.06 % against 5.7 % of the error's size).
    #[test]
    fn a_position_only_model_gets_a_position_only_fill() {
        use crate::field::{ErrorField, FitOptions, ModelSpec, fit_model};
        let rho = |p: &Vector3<f64>| {
            Vector3::new(
                0.008 + 4e-5 * p.x - 1e-7 * p.y * p.y,
                -0.006 + 3e-5 * p.y + 2e-7 * p.x * p.z,
                0.004 - 2e-5 * p.z,
            )
        };
        let u = |k: usize, m: usize| {
            (k as f64 * [0.618_034, 0.414_214, 0.732_051, 0.236_068, 0.162_278][m % 5]
                + 0.1 * m as f64)
                .fract()
        };
        let pose = |k: usize, tilt: [f64; 2]| {
            let p = Vector3::new(
                160.0 * u(k, 0) - 80.0,
                160.0 * u(k, 1) - 80.0,
                160.0 * u(k, 2) - 330.0,
            );
            let a = UnitQuaternion::from_euler_angles(tilt[0], tilt[1], 0.0) * Vector3::z();
            (p, a)
        };
        let observed: Vec<ErrorSample> = (0..3000)
            .map(|k| {
                let (p, a) = pose(k, [1.2 * u(k, 3) - 0.6, 1.2 * u(k, 4) - 0.6]);
                let r = rho(&p);
                ErrorSample {
                    a,
                    axis_only: true,
                    ..ErrorSample::new(p.into(), Vector3::zeros(), r - r.dot(&a) * a)
                }
            })
            .collect();
        let spec: ModelSpec = "bernstein:4".parse().unwrap();
        let err = |fill: FillSpec| {
            let mut filled = observed.clone();
            fill_unobserved_rotation(&mut filled, fill).unwrap();
            let model = fit_model(&spec, &filled, &FitOptions::default()).unwrap();
            // The same positions, the axes of another sweep.
            let total: f64 = (0..3000)
                .map(|k| {
                    let (p, a) = pose(k, [1.2 * u(k, 4) - 0.6, 0.6 - 1.2 * u(k, 3)]);
                    let o = model.eval_unbounded(&p.into());
                    let d = Vector3::new(o[3], o[4], o[5]) - rho(&p);
                    (d - d.dot(&a) * a).norm()
                })
                .sum();
            total / 3000.0
        };
        let own = err(FillSpec::of(&spec));
        let axis = err(FillSpec {
            axis_degree: Some(1),
            ..FillSpec::POSITION
        });
        let size = observed
            .iter()
            .map(|s| rho(&s.p.coords).norm())
            .sum::<f64>()
            / 3000.0;
        eprintln!("other axes: position-only fill {own}, axis fill {axis}, size {size}");
        assert_eq!(FillSpec::of(&spec), FillSpec::POSITION);
        assert!(own < 0.02 * size, "position-only fill: {own} of {size}");
        assert!(
            axis > 3.0 * own,
            "axis fill {axis}, position-only fill {own}"
        );
    }

    /// Samples of a rotation-error field linear in the axis, `ρ(p, a) = ρ₀(p) + N·a`, seen by a
    /// 5DOF sensor (only the part perpendicular to `a`): after the fill, an axis model fitted to
    /// them gives back the perpendicular part to a small fraction of what it reaches without it
    /// (noise-free: 1.2 % of the error's size against 8.3 %; the fill's ridge, [`FILL_RIDGE`],
    /// which keeps noise out of the unobserved part, costs what is left: 0.0004 % at a ridge of 1e-6).
    #[test]
    fn filling_the_unobserved_rotation_makes_the_axis_fit_close() {
        use crate::field::{ErrorField, FitOptions, ModelSpec, fit_model};
        let rho = |p: &Vector3<f64>, a: &Vector3<f64>| {
            let r0 = Vector3::new(0.008 + 4e-5 * p.x, -0.006 + 3e-5 * p.y, 0.004 - 2e-5 * p.z);
            let n = Matrix3::new(
                0.003, -0.002, 0.001, 0.002, 0.004, -0.003, -0.001, 0.002, 0.003,
            );
            r0 + n * a
        };
        let make = |k: usize| {
            // Deterministic scatter (a Weyl sequence per coordinate).
            let u = |m: usize| {
                (k as f64 * [0.618_034, 0.414_214, 0.732_051, 0.236_068, 0.162_278][m % 5]
                    + 0.1 * m as f64)
                    .fract()
            };
            let p = Vector3::new(
                160.0 * u(0) - 80.0,
                160.0 * u(1) - 80.0,
                160.0 * u(2) - 330.0,
            );
            let tilt = UnitQuaternion::from_euler_angles(1.2 * u(3) - 0.6, 1.2 * u(4) - 0.6, 0.0);
            let a = tilt * Vector3::z();
            let r = rho(&p, &a);
            ErrorSample {
                a,
                axis_only: true,
                ..ErrorSample::new(p.into(), Vector3::zeros(), r - r.dot(&a) * a)
            }
        };
        let observed: Vec<ErrorSample> = (0..3000).map(make).collect();
        let spec: ModelSpec = "bernstein:4+axis:1".parse().unwrap();
        let mut filled = observed.clone();
        fill_unobserved_rotation(&mut filled, FillSpec::of(&spec)).unwrap();
        for (o, f) in observed.iter().zip(&filled) {
            let perp = f.r - f.r.dot(&f.a) * f.a;
            assert!((perp - o.r).norm() < 1e-15, "the observed part changed");
        }
        let opts = FitOptions::default();
        let err = |samples: &[ErrorSample]| {
            let model = fit_model(&spec, samples, &opts).unwrap();
            let total: f64 = observed
                .iter()
                .map(|s| {
                    let o = model.eval_unbounded_axis(&s.p, &s.a);
                    let r = Vector3::new(o[3], o[4], o[5]);
                    ((r - s.r) - (r - s.r).dot(&s.a) * s.a).norm()
                })
                .sum();
            total / observed.len() as f64
        };
        let (with, without) = (err(&filled), err(&observed));
        let size = observed.iter().map(|s| s.r.norm()).sum::<f64>() / 3000.0;
        eprintln!("axis fit error: filled {with}, not filled {without}, size {size}");
        assert!(with < 0.02 * size, "filled: {with} of {size}");
        assert!(without > 5.0 * with, "not filled: {without}, filled {with}");
        // 6DOF samples are left alone.
        let six: Vec<ErrorSample> = observed
            .iter()
            .map(|s| ErrorSample {
                axis_only: false,
                ..*s
            })
            .collect();
        let mut left = six.clone();
        fill_unobserved_rotation(&mut left, FillSpec::of(&spec)).unwrap();
        assert_eq!(left, six);
    }
}
