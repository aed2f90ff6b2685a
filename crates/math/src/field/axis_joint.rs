//! An orientation-aware field fitted jointly with the registration's errors (issue 9), for one or
//! several sensors on the calibration body, 6DOF or 5DOF.
//!
//! A calibration sample's error is measured against the truth `F_A⁻¹·F_OT·F_B` of an estimated
//! registration. These errors of that registration are functions of the sensor's rotation `R` in
//! the tracker's frame (for a 6DOF sensor the reported one; for a 5DOF sensor the truth's, whose
//! roll is `F_B`'s convention, since the reported roll is arbitrary), not of its position and axis
//! alone:
//!
//! - a translation error of a sensor's `F_B` shows in its position errors as `R·u` (`u` in the
//!   sensor frame);
//! - a rotation error of a 5DOF sensor's `F_B` (its coil axis in the body) shows in its axis errors
//!   (tracker frame) as `R·(β_x, β_y, 0)`; of a 6DOF sensor's, in its (sensor-frame) rotation errors
//!   as `β`, a constant;
//! - a rotation error of `F_A` shows in a 6DOF sensor's rotation errors as `Rᵀ·ε` (`ε` in the field
//!   generator's frame), in a 5DOF sensor's axis errors as `(I − a·aᵀ)·ε`.
//!
//! A position-only field cannot imitate them, so the refinement rounds' re-registration on the
//! corrected frames removes them. An axis field `Σ_k a_k g_k(p)` (`a = R·ẑ`) imitates part of
//! each — the sweep's tilts and rolls are correlated — so fitting it alternately with the
//! registration splits the two arbitrarily and converges slowly; and a further sensor of the body,
//! registered with `F_A` held on its frames, takes the mean of the field's axis-dependent error
//! over its sweep into its `F_B`. [`fit_with_registration`] fits the field and the offsets at once,
//! by linear least squares.
//!
//! Which offsets are fitted ([`SensorOffsets`]):
//! - the first sensor's `u_x`, `u_y`, never its `u_z`: `R·ẑ·c = a·c` is exactly the axis term with
//!   `g_k = c` constant for output `k`. That is one unknown for the whole body: the offsets
//!   `u_z = c`, the same `c` for every sensor, show as `a·c` in every sample. So no data tell the
//!   first sensor's offset along its coil from the field's mean isotropic axis term (the
//!   registration keeps it), and every further sensor's offset along its coil is fitted relative
//!   to it: a further sensor's `u` has all three components. (Moving the first sensor along its
//!   coil by `c` afterwards, every sensor moves along its own coil by `c`.)
//! - a 5DOF sensor's `β_x`, `β_y` (its roll is not observable); a further 6DOF sensor's `β`; not
//!   the first 6DOF sensor's, a constant the field's constant term takes;
//! - `ε` when a sensor is 6DOF (a 5DOF sensor's axis errors see `ε` as a near-constant field term,
//!   and its positions see `F_A`'s rotation as a linear field, `ε × p`, for any sensor).
//!
//! The solve eliminates the model: with `H` the regularised Gram matrix of [`AxisNormalEquations`]
//! (the same penalty and ridge as a plain fit) and `B` the columns of the offsets, the offsets
//! solve the Schur complement `(BᵀWB − BᵀWA·H⁻¹·AᵀWB)·x = BᵀWy − BᵀWA·H⁻¹·AᵀWy`, one small system
//! for the position outputs' offsets (`u`) and one for the rotation outputs' (`β`, `ε`), and the
//! coefficients are `H⁻¹·AᵀW(y − B·x)`: one factorisation.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use super::axis::{AxisBernsteinModel, AxisCone, AxisModelSpec, AxisNormalEquations, design_row};
use super::bernstein::{BLOCK_ROWS, fit_box};
use super::{ErrorSample, FitOptions};
use crate::registration::SensorKind;
use crate::{Error, Result};

/// A sample's sensor in a joint fit: which one (an index into the sensors' kinds) and its rotation
/// in the tracker's frame (module docs: the reported one of a 6DOF sensor, the truth's of a 5DOF
/// one).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleSensor {
    /// The sensor (index into the kinds given to [`fit_with_registration`]).
    pub sensor: usize,
    /// Its rotation, sensor to tracker frame.
    pub rotation: UnitQuaternion<f64>,
}

/// One sensor's registration errors a joint fit found (module docs), in the sense of a correction:
/// its samples' truth becomes right when its `F_B`'s translation moves by `R_B·u` and its rotation
/// turns by `exp(β)` on its right. Components the fit does not determine are zero.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SensorOffsets {
    /// `u`: `F_B`'s translation error, sensor frame (mm); `u_z` zero for the first sensor.
    pub f_b_translation_mm: [f64; 3],
    /// `β`: `F_B`'s rotation error, sensor frame (rad, a rotation vector); `β_z` zero for a 5DOF
    /// sensor, all zero for the first sensor when it is 6DOF.
    pub f_b_rotation_rad: [f64; 3],
}

/// The registration errors a joint fit found (module docs), in the sense of a correction.
#[derive(Clone, Debug, PartialEq)]
pub struct RegistrationOffsets {
    /// Each sensor's, in the order of the kinds given.
    pub sensors: Vec<SensorOffsets>,
    /// `ε`: `F_A`'s rotation error, field-generator frame (rad, a rotation vector); the
    /// registration becomes right when `F_A` turns by `exp(−ε)` on its right. Zero without a 6DOF
    /// sensor.
    pub f_a_rotation_rad: [f64; 3],
}

/// An offset the joint fit solves for: `k` its component.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Offset {
    /// `u_k` of a sensor (position outputs).
    Translation { sensor: usize, k: usize },
    /// `β_k` of a sensor (rotation outputs).
    Rotation { sensor: usize, k: usize },
    /// `ε_k` (rotation outputs).
    FrameRotation { k: usize },
}

/// The offsets the data determine (module docs): those of the position outputs, then those of the
/// rotation outputs.
fn offsets_of(kinds: &[SensorKind]) -> (Vec<Offset>, Vec<Offset>) {
    let mut position = Vec::new();
    let mut rotation = Vec::new();
    for (sensor, kind) in kinds.iter().enumerate() {
        let translation = if sensor == 0 { 0..2 } else { 0..3 };
        position.extend(translation.map(|k| Offset::Translation { sensor, k }));
        let turn = match (kind, sensor) {
            (SensorKind::FiveDof, _) => 0..2,
            (SensorKind::SixDof, 0) => 0..0,
            (SensorKind::SixDof, _) => 0..3,
        };
        rotation.extend(turn.map(|k| Offset::Rotation { sensor, k }));
    }
    if kinds.contains(&SensorKind::SixDof) {
        rotation.extend((0..3).map(|k| Offset::FrameRotation { k }));
    }
    (position, rotation)
}

/// How `offset` shows in the three outputs of its group for a sample of `sensor` (kind `kind`,
/// rotation matrix `r`, measured axis `a`): zero for another sensor's offset.
fn effect(
    offset: Offset,
    sensor: usize,
    kind: SensorKind,
    r: &Matrix3<f64>,
    a: &Vector3<f64>,
) -> Vector3<f64> {
    match offset {
        Offset::Translation { sensor: s, k } if s == sensor => r.column(k).into(),
        Offset::Rotation { sensor: s, k } if s == sensor => match kind {
            SensorKind::FiveDof => r.column(k).into(),
            SensorKind::SixDof => Vector3::ith(k, 1.0),
        },
        Offset::FrameRotation { k } => match kind {
            SensorKind::SixDof => r.row(k).transpose(),
            SensorKind::FiveDof => Vector3::ith(k, 1.0) - a * a[k],
        },
        _ => Vector3::zeros(),
    }
}

/// Fits `spec` to `samples` jointly with the registration's offsets (module docs): `sensors[i]`
/// is sample `i`'s sensor and rotation, `kinds` the sensors' kinds (the first is the one whose
/// offset along its coil stays).
pub fn fit_with_registration(
    spec: AxisModelSpec,
    samples: &[ErrorSample],
    sensors: &[SampleSensor],
    kinds: &[SensorKind],
    options: &FitOptions,
) -> Result<(AxisBernsteinModel, RegistrationOffsets)> {
    spec.validate()?;
    if sensors.len() != samples.len() {
        return Err(Error::InvalidModel {
            reason: format!(
                "a joint fit needs one sensor rotation per sample, found {} for {}",
                sensors.len(),
                samples.len()
            ),
        });
    }
    if let Some(s) = sensors.iter().find(|s| s.sensor >= kinds.len()) {
        return Err(Error::InvalidModel {
            reason: format!(
                "a joint fit's sample names sensor {} of {}",
                s.sensor,
                kinds.len()
            ),
        });
    }
    if let Some(i) = samples.iter().position(|s| !super::axis::is_axis_sample(s)) {
        return Err(Error::NonFiniteSample { index: i });
    }
    let bounds = fit_box(samples)?;
    let cone = AxisCone::from_axes(samples.iter().map(|s| &s.a)).ok_or(Error::TooFewSamples {
        what: "axis model",
        need: 1,
        got: 0,
    })?;
    let (pos_offsets, rot_offsets) = offsets_of(kinds);
    let (nu, nr) = (pos_offsets.len(), rot_offsets.len());
    // Columns of the right-hand side: the 6 outputs, then for each position output `o` the
    // effects of the position offsets on it, then likewise for each rotation output.
    let pos_col = |o: usize, k: usize| 6 + nu * o + k;
    let rot_col = |o: usize, k: usize| 6 + 3 * nu + nr * (o - 3) + k;
    let zc = 6 + 3 * (nu + nr);
    let m = spec.parameter_count();
    let mut gram = Mat::<f64>::zeros(m, m);
    let mut atz = Mat::<f64>::zeros(m, zc);
    let mut ztz = Mat::<f64>::zeros(zc, zc);
    let mut a = vec![0.0; BLOCK_ROWS * m];
    let mut z = vec![0.0; BLOCK_ROWS * zc];
    let mut flush = |rows: usize, a: &[f64], z: &[f64]| {
        if rows > 0 {
            let ab = MatRef::from_row_major_slice(&a[..rows * m], rows, m);
            let zb = MatRef::from_row_major_slice(&z[..rows * zc], rows, zc);
            matmul(gram.as_mut(), Accum::Add, ab.transpose(), ab, 1.0, Par::Seq);
            matmul(atz.as_mut(), Accum::Add, ab.transpose(), zb, 1.0, Par::Seq);
            matmul(ztz.as_mut(), Accum::Add, zb.transpose(), zb, 1.0, Par::Seq);
        }
    };
    let mut rows = 0;
    for (s, at) in samples.iter().zip(sensors) {
        let sw = s.w.sqrt();
        let kind = kinds.get(at.sensor).copied().unwrap_or_default();
        let r = at.rotation.to_rotation_matrix();
        let r = r.matrix();
        if let (Some(arow), Some(zrow)) = (
            a.get_mut(rows * m..(rows + 1) * m),
            z.get_mut(rows * zc..(rows + 1) * zc),
        ) {
            design_row(&spec, &bounds, &s.p, &s.a).for_each(|i, v| arow[i] = sw * v);
            zrow.fill(0.0);
            for (zo, v) in zrow.iter_mut().zip(s.outputs()) {
                *zo = sw * v;
            }
            for (k, &off) in pos_offsets.iter().enumerate() {
                let v = effect(off, at.sensor, kind, r, &s.a);
                for o in 0..3 {
                    zrow[pos_col(o, k)] = sw * v[o];
                }
            }
            for (k, &off) in rot_offsets.iter().enumerate() {
                let v = effect(off, at.sensor, kind, r, &s.a);
                for o in 3..6 {
                    zrow[rot_col(o, k)] = sw * v[o - 3];
                }
            }
        }
        rows += 1;
        if rows == BLOCK_ROWS {
            flush(rows, &a, &z);
            rows = 0;
        }
    }
    flush(rows, &a, &z);
    let rhs = Mat::<f64>::from_fn(m, 6, |i, j| atz[(i, j)]);
    let system = AxisNormalEquations::from_sums(spec, gram, rhs, samples.len());
    let llt = system.regularised(options)?;
    // X = H⁻¹·AᵀWZ: the plain solution (columns 0..6) and the offsets' responses.
    let x = faer::linalg::solvers::Solve::solve(&llt, atz.as_ref());
    // The Schur complement of one group of offsets: columns `col(o, k)` for outputs `outs`.
    let schur = |outs: std::ops::Range<usize>, n: usize, col: &dyn Fn(usize, usize) -> usize| {
        let mut s = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut b = nalgebra::DVector::<f64>::zeros(n);
        for o in outs {
            for k in 0..n {
                let ck = col(o, k);
                b[k] += ztz[(ck, o)] - dot_cols(&atz, ck, &x, o);
                for l in 0..n {
                    let cl = col(o, l);
                    s[(k, l)] += ztz[(ck, cl)] - dot_cols(&atz, ck, &x, cl);
                }
            }
        }
        (s, b)
    };
    let own = |outs: std::ops::Range<usize>, n: usize, col: &dyn Fn(usize, usize) -> usize| {
        outs.flat_map(|o| (0..n).map(move |k| (o, k)))
            .map(|(o, k)| ztz[(col(o, k), col(o, k))])
            .sum::<f64>()
    };
    let (su, bu) = schur(0..3, nu, &pos_col);
    let (sr, br) = schur(3..6, nr, &rot_col);
    let u = solve_offsets(&su, &bu, own(0..3, nu, &pos_col))?;
    let v = solve_offsets(&sr, &br, own(3..6, nr, &rot_col))?;
    let coef: Vec<[f64; 6]> = (0..m)
        .map(|i| {
            std::array::from_fn(|o| {
                if o < 3 {
                    x[(i, o)] - (0..nu).map(|k| x[(i, pos_col(o, k))] * u[k]).sum::<f64>()
                } else {
                    x[(i, o)] - (0..nr).map(|k| x[(i, rot_col(o, k))] * v[k]).sum::<f64>()
                }
            })
        })
        .collect();
    let model = AxisBernsteinModel::from_parts(spec, bounds, cone, coef)?;
    let mut offsets = RegistrationOffsets {
        sensors: vec![SensorOffsets::default(); kinds.len()],
        f_a_rotation_rad: [0.0; 3],
    };
    for (off, value) in pos_offsets
        .iter()
        .zip(u.iter())
        .chain(rot_offsets.iter().zip(v.iter()))
    {
        let slot = match *off {
            Offset::Translation { sensor, k } => offsets
                .sensors
                .get_mut(sensor)
                .and_then(|s| s.f_b_translation_mm.get_mut(k)),
            Offset::Rotation { sensor, k } => offsets
                .sensors
                .get_mut(sensor)
                .and_then(|s| s.f_b_rotation_rad.get_mut(k)),
            Offset::FrameRotation { k } => offsets.f_a_rotation_rad.get_mut(k),
        };
        if let Some(slot) = slot {
            *slot = *value;
        }
    }
    if u.iter().chain(v.iter()).any(|v| !v.is_finite()) {
        return Err(Error::Singular {
            what: "the joint axis and registration fit",
        });
    }
    Ok((model, offsets))
}

/// Solves one Schur system, refusing it when its smallest eigenvalue is below 1e-9 of the offsets'
/// own `BᵀWB` (`own`, its trace): the offsets are then not told apart from the field. An empty
/// system has the empty solution.
fn solve_offsets(
    s: &nalgebra::DMatrix<f64>,
    b: &nalgebra::DVector<f64>,
    own: f64,
) -> Result<nalgebra::DVector<f64>> {
    if s.nrows() == 0 {
        return Ok(nalgebra::DVector::zeros(0));
    }
    let eig = s.clone().symmetric_eigen();
    let min = eig
        .eigenvalues
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    if !(own > 0.0 && min > 1e-9 * own) {
        return Err(Error::Singular {
            what: "the joint axis and registration fit",
        });
    }
    s.clone()
        .cholesky()
        .map(|c| c.solve(b))
        .ok_or(Error::Singular {
            what: "the joint axis and registration fit",
        })
}

/// `Σ_i p[i, cp] · q[i, cq]`.
fn dot_cols(p: &Mat<f64>, cp: usize, q: &Mat<f64>, cq: usize) -> f64 {
    (0..p.nrows()).map(|i| p[(i, cp)] * q[(i, cq)]).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::field::test_fields::{axis_near, axis_samples, oriented};
    use nalgebra::{Point3, Unit};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Samples of the `oriented` field seen through a registration with `F_B` off by `delta`
    /// (sensor frame) and `F_A` turned by `eps`: `e − R·delta`, `r − Rᵀ·eps`, each with a roll.
    fn distorted(
        n: usize,
        seed: u64,
        delta: Vector3<f64>,
        eps: Vector3<f64>,
    ) -> (Vec<ErrorSample>, Vec<SampleSensor>) {
        let mut s = axis_samples(n, seed, 35.0, 0.02, oriented);
        let mut sensors = Vec::with_capacity(n);
        for (i, x) in s.iter_mut().enumerate() {
            // A rotation with axis x.a and a roll that varies along the series.
            let tilt = UnitQuaternion::rotation_between(&Vector3::z(), &x.a)
                .unwrap_or_else(UnitQuaternion::identity);
            let roll =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.9 * (i as f64 * 0.013).sin());
            let q = tilt * roll;
            let r = q.to_rotation_matrix();
            x.e -= r * delta;
            x.r -= r.transpose() * eps;
            sensors.push(SampleSensor {
                sensor: 0,
                rotation: q,
            });
        }
        (s, sensors)
    }

    /// Mean position error of a model against `truth` on the samples' poses.
    fn model_error(
        m: &AxisBernsteinModel,
        check: &[ErrorSample],
        truth: impl Fn(&Point3<f64>, &Vector3<f64>) -> Vector3<f64>,
    ) -> f64 {
        check
            .iter()
            .filter_map(|c| {
                let e = m.eval(&c.p, &c.a)?;
                Some((Vector3::new(e[0], e[1], e[2]) - truth(&c.p, &c.a)).norm())
            })
            .sum::<f64>()
            / check.len() as f64
    }

    fn oriented_position(p: &Point3<f64>, a: &Vector3<f64>) -> Vector3<f64> {
        let t = oriented(p, a);
        Vector3::new(t[0], t[1], t[2])
    }

    #[test]
    fn recovers_the_registration_offsets_and_the_field() {
        let delta = Vector3::new(0.3, -0.2, 0.0);
        let eps = Vector3::new(0.002, -0.001, 0.0015);
        let (s, sensors) = distorted(4000, 21, delta, eps);
        let opts = FitOptions::default();
        let spec: AxisModelSpec = "bernstein:4+axis:2".parse().unwrap();
        let six = [SensorKind::SixDof];
        let (model, off) = fit_with_registration(spec, &s, &sensors, &six, &opts).unwrap();
        // The offsets are those of the correction: u = −delta, ε as applied.
        let u = off.sensors[0].f_b_translation_mm;
        assert!((u[0] + 0.3).abs() < 0.01, "{off:?}");
        assert!((u[1] - 0.2).abs() < 0.01, "{off:?}");
        assert_eq!(u[2], 0.0);
        assert_eq!(off.sensors[0].f_b_rotation_rad, [0.0; 3]);
        for k in 0..3 {
            assert!((off.f_a_rotation_rad[k] + eps[k]).abs() < 5e-5, "{off:?}");
        }
        // With the offsets, the model is the true field's.
        let (check, _) = distorted(500, 22, Vector3::zeros(), Vector3::zeros());
        let err = model_error(&model, &check, oriented_position);
        assert!(err < 0.03, "mean model error {err} mm");
        // The plain fit leaves part of the offsets in the field.
        let plain = AxisBernsteinModel::fit(spec, &s, &opts).unwrap();
        let plain_err = model_error(&plain, &check, oriented_position);
        assert!(plain_err > 2.0 * err, "plain {plain_err} vs joint {err} mm");
    }

    /// Samples of the `oriented` field by three 5DOF sensors on one body, coil axes 60° apart
    /// (`z`, `z` turned about `x`, about `y`), the body tilted up to 35° and rolled: sensor `k`
    /// seen through an `F_B` off by `delta[k]` in translation and `beta[k]` (across its coil) in
    /// rotation, `e − R·delta`, `r − R·beta`.
    #[allow(clippy::type_complexity)]
    fn body_of_three(
        n: usize,
        seed: u64,
        delta: &[Vector3<f64>; 3],
        beta: &[Vector3<f64>; 3],
    ) -> (Vec<ErrorSample>, Vec<SampleSensor>) {
        let turn =
            |axis: Unit<Vector3<f64>>| UnitQuaternion::from_axis_angle(&axis, 60f64.to_radians());
        let mounts = [
            UnitQuaternion::identity(),
            turn(Vector3::x_axis()),
            turn(Vector3::y_axis()),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut samples, mut sensors) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for i in 0..n {
            let k = i % 3;
            let axis = axis_near(&mut rng, &Vector3::z(), 35.0);
            let tilt = UnitQuaternion::rotation_between(&Vector3::z(), &axis)
                .unwrap_or_else(UnitQuaternion::identity);
            let roll =
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rng.random_range(-0.9..0.9));
            let q = tilt * roll * mounts[k];
            let r = q.to_rotation_matrix();
            let a = q * Vector3::z();
            let p = Point3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-80.0..80.0),
                rng.random_range(-300.0..-100.0),
            );
            let f = oriented(&p, &a);
            let mut nz = || 0.02 * (rng.random_range(-1.0..1.0) + rng.random_range(-1.0..1.0));
            let e = Vector3::new(f[0] + nz(), f[1] + nz(), f[2] + nz()) - r * delta[k];
            let r_err = Vector3::new(f[3], f[4], f[5]) - r * beta[k];
            samples.push(ErrorSample {
                a,
                ..ErrorSample::new(p, e, r_err)
            });
            sensors.push(SampleSensor {
                sensor: k,
                rotation: q,
            });
        }
        (samples, sensors)
    }

    #[test]
    fn recovers_every_sensors_offsets_of_a_body_of_three_five_dof_sensors() {
        let delta = [
            Vector3::new(0.2, -0.1, 0.15),
            Vector3::new(-0.25, 0.1, 0.3),
            Vector3::new(0.05, 0.2, -0.2),
        ];
        let beta = [
            Vector3::new(0.002, -0.001, 0.0),
            Vector3::new(-0.0015, 0.002, 0.0),
            Vector3::new(0.001, 0.001, 0.0),
        ];
        let (s, sensors) = body_of_three(6000, 31, &delta, &beta);
        let opts = FitOptions::default();
        let spec: AxisModelSpec = "bernstein:4+axis:2".parse().unwrap();
        let kinds = [SensorKind::FiveDof; 3];
        let (model, off) = fit_with_registration(spec, &s, &sensors, &kinds, &opts).unwrap();
        // The first sensor's offset along its coil stays (module docs): every sensor's `u` is
        // `−delta` plus that one common offset along its own coil.
        let c = delta[0].z;
        for k in 0..3 {
            let u = Vector3::from(off.sensors[k].f_b_translation_mm);
            let want = -delta[k] + c * Vector3::z();
            assert!((u - want).norm() < 0.01, "sensor {k}: {u} vs {want}");
            let b = Vector3::from(off.sensors[k].f_b_rotation_rad);
            assert!(
                (b + beta[k]).norm() < 1e-4,
                "sensor {k}: {b} vs {}",
                -beta[k]
            );
        }
        assert_eq!(off.f_a_rotation_rad, [0.0; 3]);
        // The model is the true field's less that common offset's axis term `c·a`.
        let (check, _) = body_of_three(900, 32, &[Vector3::zeros(); 3], &[Vector3::zeros(); 3]);
        let shifted = |p: &Point3<f64>, a: &Vector3<f64>| oriented_position(p, a) - c * a;
        let err = model_error(&model, &check, shifted);
        assert!(err < 0.03, "mean model error {err} mm");
        let plain = AxisBernsteinModel::fit(spec, &s, &opts).unwrap();
        let plain_err = model_error(&plain, &check, shifted);
        assert!(plain_err > 2.0 * err, "plain {plain_err} vs joint {err} mm");
    }

    #[test]
    fn refuses_mismatched_inputs() {
        let (s, sensors) = distorted(200, 23, Vector3::zeros(), Vector3::zeros());
        let spec: AxisModelSpec = "bernstein:2+axis:1".parse().unwrap();
        let opts = FitOptions::default();
        let six = [SensorKind::SixDof];
        assert!(fit_with_registration(spec, &s, &sensors[..199], &six, &opts).is_err());
        // A sample of a sensor not in the kinds.
        let mut stray = sensors.clone();
        stray[5].sensor = 1;
        assert!(fit_with_registration(spec, &s, &stray, &six, &opts).is_err());
        let mut bad = s.clone();
        bad[3].p = Point3::new(f64::NAN, 0.0, 0.0);
        assert!(matches!(
            fit_with_registration(spec, &bad, &sensors, &six, &opts),
            Err(Error::NonFiniteSample { index: 3 })
        ));
        // All rotations equal: the offsets are not observable.
        let q = UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::x()), 0.1);
        let same = vec![
            SampleSensor {
                sensor: 0,
                rotation: q
            };
            200
        ];
        assert!(fit_with_registration(spec, &s, &same, &six, &opts).is_err());
    }
}
