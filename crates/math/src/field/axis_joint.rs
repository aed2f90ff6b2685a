//! An orientation-aware field fitted jointly with the registration's error (issue 9).
//!
//! A calibration sample's error is measured against the truth `F_A⁻¹·F_OT·F_B` of an estimated
//! registration. Two errors of that registration are functions of the sensor's rotation `R`:
//!
//! - a translation error of `F_B` shows in the position error as `R·u` (`u` in the sensor frame);
//! - a rotation error of `F_A` shows in the (sensor-frame) rotation error as `Rᵀ·ε` (`ε` in the
//!   field generator's frame).
//!
//! A position-only field cannot imitate either, so the refinement rounds' re-registration on the
//! corrected frames removes them. An axis field `Σ_k a_k g_k(p)` (`a = R·ẑ`) imitates part of
//! each — the sweep's tilts and rolls are correlated — so fitting it alternately with the
//! registration splits the two arbitrarily and converges slowly. [`fit_with_registration`] fits
//! both at once, by linear least squares: the model's coefficients, `u_x`, `u_y` and `ε`.
//!
//! `u_z` is left out: `R·ẑ·u_z = a·u_z` is exactly the axis term with `g_k = u_z` constant for
//! output `k`, so no data tell `F_B`'s offset along the coil from the field's mean isotropic axis
//! term (the registration keeps it). `ε` is observable: its `r_x`, `r_y` parts are not axis terms.
//!
//! The solve eliminates the model: with `H` the regularised Gram matrix of a plain fit (the same
//! penalty and ridge; its normal equations and the offsets' products `AᵀWB` from weighted moments,
//! `moments.rs`) and `B` the columns of the offsets, the offsets
//! solve the Schur complement `(BᵀWB − BᵀWA·H⁻¹·AᵀWB)·x = BᵀWy − BᵀWA·H⁻¹·AᵀWy`, a 2×2 and a
//! 3×3 system, and the coefficients are `H⁻¹·AᵀW(y − B·x)`: one factorisation.

use faer::Mat;
use nalgebra::UnitQuaternion;

use super::axis::{AxisBernsteinModel, AxisCone, AxisModelSpec};
use super::bernstein::fit_box;
use super::moments::{AxisReach, BernsteinMoments, axis_design_products};
use super::{ErrorSample, FitOptions};
use crate::{Error, Result};

/// The registration errors a joint fit found (module docs), in the sense of a correction: the
/// truth of a sample becomes right when `F_B`'s translation moves by `R_B·(u_x, u_y, 0)` and
/// `F_A` turns by `exp(−ε)` on its right.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RegistrationOffsets {
    /// `u_x`, `u_y`: `F_B`'s translation error perpendicular to the coil, sensor frame (mm).
    pub f_b_translation_mm: [f64; 2],
    /// `ε`: `F_A`'s rotation error, field-generator frame (rad, a rotation vector).
    pub f_a_rotation_rad: [f64; 3],
}

/// Columns of the right-hand side per row: 6 outputs, `R[o][0..2]` for each position output
/// (the `u` columns), `R[0..3][o]` for each rotation output (the `ε` columns).
const Z_COLS: usize = 6 + OFFSET_COLS;

/// The offset columns per row: `u_x`, `u_y` of each position output, `ε` of each rotation output.
const OFFSET_COLS: usize = 3 * 2 + 3 * 3;

/// The offset columns of one sample with measured rotation `q`, after its six outputs.
fn offset_columns(q: &UnitQuaternion<f64>) -> [f64; OFFSET_COLS] {
    let r = q.to_rotation_matrix();
    let r = r.matrix();
    let mut z = [0.0; OFFSET_COLS];
    for o in 0..3 {
        z[2 * o] = r[(o, 0)];
        z[2 * o + 1] = r[(o, 1)];
        for k in 0..3 {
            z[6 + 3 * o + k] = r[(k, o)];
        }
    }
    z
}

/// Fits `spec` to `samples` jointly with the registration's offsets (module docs); `rotations`
/// are the samples' measured rotations (`a = R·ẑ`), one per sample.
pub fn fit_with_registration(
    spec: AxisModelSpec,
    samples: &[ErrorSample],
    rotations: &[UnitQuaternion<f64>],
    options: &FitOptions,
) -> Result<(AxisBernsteinModel, RegistrationOffsets)> {
    spec.validate()?;
    if rotations.len() != samples.len() {
        return Err(Error::InvalidModel {
            reason: format!(
                "a joint fit needs one rotation per sample, found {} for {}",
                rotations.len(),
                samples.len()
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
    let m = spec.parameter_count();
    // AᵀWA and AᵀWy from the moments (moments.rs), AᵀW·offsets likewise; ZᵀWZ (21 × 21) directly.
    let reach = Some(AxisReach::of(spec));
    let system = BernsteinMoments::accumulate_with_axes(spec.degree, reach, &bounds, samples)?
        .axis_normal_equations(spec)?;
    let rotation_of = |i: usize| {
        rotations
            .get(i)
            .copied()
            .unwrap_or_else(UnitQuaternion::identity)
    };
    let offsets =
        axis_design_products::<OFFSET_COLS, { 3 * OFFSET_COLS }>(spec, &bounds, samples, |i| {
            offset_columns(&rotation_of(i))
        });
    let outputs = system.rhs();
    let atz = Mat::<f64>::from_fn(m, Z_COLS, |i, j| {
        if j < 6 {
            outputs[(i, j)]
        } else {
            offsets[(i, j - 6)]
        }
    });
    let mut ztz = Mat::<f64>::zeros(Z_COLS, Z_COLS);
    for (s, q) in samples.iter().zip(rotations) {
        let mut z = [0.0; Z_COLS];
        z[..6].copy_from_slice(&s.outputs());
        z[6..].copy_from_slice(&offset_columns(q));
        for (k, zk) in z.iter().enumerate() {
            let wz = s.w * zk;
            for (l, zl) in z.iter().enumerate().skip(k) {
                ztz[(k, l)] += wz * zl;
            }
        }
    }
    for k in 0..Z_COLS {
        for l in 0..k {
            ztz[(k, l)] = ztz[(l, k)];
        }
    }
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
    let (su, bu) = schur(0..3, 2, &|o, k| 6 + 2 * o + k);
    let (se, be) = schur(3..6, 3, &|o, k| 12 + 3 * (o - 3) + k);
    let u = solve_offsets(&su, &bu, &ztz, 6..12)?;
    let eps = solve_offsets(&se, &be, &ztz, 12..Z_COLS)?;
    let coef: Vec<[f64; 6]> = (0..m)
        .map(|i| {
            std::array::from_fn(|o| {
                if o < 3 {
                    x[(i, o)] - x[(i, 6 + 2 * o)] * u[0] - x[(i, 6 + 2 * o + 1)] * u[1]
                } else {
                    let c = 12 + 3 * (o - 3);
                    x[(i, o)] - (0..3).map(|k| x[(i, c + k)] * eps[k]).sum::<f64>()
                }
            })
        })
        .collect();
    let model = AxisBernsteinModel::from_parts(spec, bounds, cone, coef)?;
    let offsets = RegistrationOffsets {
        f_b_translation_mm: [u[0], u[1]],
        f_a_rotation_rad: [eps[0], eps[1], eps[2]],
    };
    if offsets
        .f_b_translation_mm
        .iter()
        .chain(&offsets.f_a_rotation_rad)
        .any(|v| !v.is_finite())
    {
        return Err(Error::Singular {
            what: "the joint axis and registration fit",
        });
    }
    Ok((model, offsets))
}

/// Solves one Schur system, refusing it when its smallest eigenvalue is below 1e-9 of the offsets'
/// own `BᵀWB` (columns `cols` of `ztz`): the offsets are then not told apart from the field.
fn solve_offsets(
    s: &nalgebra::DMatrix<f64>,
    b: &nalgebra::DVector<f64>,
    ztz: &Mat<f64>,
    cols: std::ops::Range<usize>,
) -> Result<nalgebra::DVector<f64>> {
    let own: f64 = cols.map(|c| ztz[(c, c)]).sum();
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
    use crate::field::test_fields::{axis_samples, oriented};
    use nalgebra::{Point3, Unit, Vector3};

    /// Samples of the `oriented` field seen through a registration with `F_B` off by `delta`
    /// (sensor frame) and `F_A` turned by `eps`: `e − R·delta`, `r − Rᵀ·eps`, each with a roll.
    fn distorted(
        n: usize,
        seed: u64,
        delta: Vector3<f64>,
        eps: Vector3<f64>,
    ) -> (Vec<ErrorSample>, Vec<UnitQuaternion<f64>>) {
        let mut s = axis_samples(n, seed, 35.0, 0.02, oriented);
        let mut rotations = Vec::with_capacity(n);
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
            rotations.push(q);
        }
        (s, rotations)
    }

    #[test]
    fn recovers_the_registration_offsets_and_the_field() {
        let delta = Vector3::new(0.3, -0.2, 0.0);
        let eps = Vector3::new(0.002, -0.001, 0.0015);
        let (s, rot) = distorted(4000, 21, delta, eps);
        let opts = FitOptions::default();
        let spec: AxisModelSpec = "bernstein:4+axis:2".parse().unwrap();
        let (model, off) = fit_with_registration(spec, &s, &rot, &opts).unwrap();
        // The offsets are those of the correction: u = −delta, ε as applied.
        assert!((off.f_b_translation_mm[0] + 0.3).abs() < 0.01, "{off:?}");
        assert!((off.f_b_translation_mm[1] - 0.2).abs() < 0.01, "{off:?}");
        for k in 0..3 {
            assert!((off.f_a_rotation_rad[k] + eps[k]).abs() < 5e-5, "{off:?}");
        }
        // With the offsets, the model is the true field's.
        let (check, _) = distorted(500, 22, Vector3::zeros(), Vector3::zeros());
        // Mean position error of a model against the true field on `check`.
        let error_of = |m: &AxisBernsteinModel| -> f64 {
            check
                .iter()
                .filter_map(|c| {
                    let e = m.eval(&c.p, &c.a)?;
                    let t = oriented(&c.p, &c.a);
                    Some(((0..3).map(|o| (e[o] - t[o]).powi(2)).sum::<f64>()).sqrt())
                })
                .sum::<f64>()
                / check.len() as f64
        };
        let err = error_of(&model);
        assert!(err < 0.03, "mean model error {err} mm");
        // The plain fit leaves part of the offsets in the field.
        let plain_err = error_of(&AxisBernsteinModel::fit(spec, &s, &opts).unwrap());
        assert!(plain_err > 2.0 * err, "plain {plain_err} vs joint {err} mm");
    }

    #[test]
    fn refuses_mismatched_inputs() {
        let (s, rot) = distorted(200, 23, Vector3::zeros(), Vector3::zeros());
        let spec: AxisModelSpec = "bernstein:2+axis:1".parse().unwrap();
        let opts = FitOptions::default();
        assert!(fit_with_registration(spec, &s, &rot[..199], &opts).is_err());
        let mut bad = s.clone();
        bad[3].p = Point3::new(f64::NAN, 0.0, 0.0);
        assert!(matches!(
            fit_with_registration(spec, &bad, &rot, &opts),
            Err(Error::NonFiniteSample { index: 3 })
        ));
        // All rotations equal: the offsets are not observable.
        let same =
            vec![UnitQuaternion::from_axis_angle(&Unit::new_normalize(Vector3::x()), 0.1); 200];
        assert!(fit_with_registration(spec, &s, &same, &opts).is_err());
    }
}
