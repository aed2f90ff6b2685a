//! Closed-form absolute orientation with unit quaternions: B. K. P. Horn, *Closed-form solution of
//! absolute orientation using unit quaternions*, J. Opt. Soc. Am. A 4(4), 629-642 (1987).
//!
//! emcal uses it three times (`method.md`): for the initial rotation of `F_A` from rotation axes
//! \[12\], for `F_B` from points \[19\], and for scoring against a simulator's truth.

use nalgebra::{Matrix3, Matrix4, Point3, Quaternion, UnitQuaternion, Vector3};

use crate::{Error, Pose, Result};

/// Relative size of the second-largest spread eigenvalue below which input counts as degenerate
/// (all vectors parallel, or all points on one line).
const DEGENERACY_RATIO: f64 = 1e-12;

/// Checks lengths, finiteness and weights; returns the effective weights and how many are positive.
fn check_inputs<T: AsRef<[f64]>>(
    a: &[T],
    b: &[T],
    w: Option<&[f64]>,
    need: usize,
    what: &'static str,
) -> Result<(Vec<f64>, usize)> {
    if a.len() != b.len() {
        return Err(Error::LengthMismatch {
            what,
            left: a.len(),
            right: b.len(),
        });
    }
    if a.iter()
        .chain(b.iter())
        .any(|v| v.as_ref().iter().any(|x| !x.is_finite()))
    {
        return Err(Error::NonFinite { what });
    }
    let weights = match w {
        Some(w) => {
            if w.len() != a.len() {
                return Err(Error::LengthMismatch {
                    what: "weights",
                    left: w.len(),
                    right: a.len(),
                });
            }
            if let Some((index, &value)) = w
                .iter()
                .enumerate()
                .find(|(_, v)| !v.is_finite() || **v < 0.0)
            {
                return Err(Error::BadWeight { index, value });
            }
            w.to_vec()
        }
        None => vec![1.0; a.len()],
    };
    let used = weights.iter().filter(|&&v| v > 0.0).count();
    if used < need {
        return Err(Error::TooFewPoints {
            what,
            need,
            got: used,
        });
    }
    Ok((weights, used))
}

/// Ratio of the second-largest to the largest eigenvalue of a symmetric 3×3 scatter matrix.
fn spread_ratio(scatter: Matrix3<f64>) -> f64 {
    let mut ev: Vec<f64> = scatter.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|x, y| y.total_cmp(x));
    if ev[0] <= 0.0 { 0.0 } else { ev[1] / ev[0] }
}

/// The rotation `R` that best maps vectors `a` onto `b` (`b ≈ R a`) in the weighted least-squares
/// sense, by Horn's (1987) quaternion method: the eigenvector of the largest eigenvalue of the
/// symmetric 4×4 matrix built from `Σ w a bᵀ` (Horn 1987, section 4).
///
/// Used for `method.md` \[12\] (axis pairs). Needs at least two vectors with positive weight that are
/// not all parallel. Errors: [`Error::LengthMismatch`], [`Error::NonFinite`], [`Error::BadWeight`]
/// (negative or non-finite), [`Error::TooFewPoints`], [`Error::Degenerate`].
pub fn horn_rotation(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    w: Option<&[f64]>,
) -> Result<UnitQuaternion<f64>> {
    let (weights, _) = check_inputs(
        &a.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>(),
        &b.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>(),
        w,
        2,
        "vectors",
    )?;
    let mut sa = Matrix3::zeros();
    let mut sb = Matrix3::zeros();
    for ((ai, bi), &wi) in a.iter().zip(b).zip(&weights) {
        sa += wi * ai * ai.transpose();
        sb += wi * bi * bi.transpose();
    }
    if spread_ratio(sa) < DEGENERACY_RATIO || spread_ratio(sb) < DEGENERACY_RATIO {
        return Err(Error::Degenerate {
            what: "all vectors are parallel (or zero): the rotation about their direction is undetermined",
        });
    }
    rotation_from_sums(a, b, &weights)
}

/// Horn's eigenvector step on `S = Σ w a bᵀ`.
fn rotation_from_sums(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    weights: &[f64],
) -> Result<UnitQuaternion<f64>> {
    let mut s = Matrix3::zeros();
    for ((ai, bi), &wi) in a.iter().zip(b).zip(weights) {
        s += wi * ai * bi.transpose();
    }
    rotation_of_cross(&s)
}

/// [`horn_rotation`] from its sums over `used` vector pairs of positive weight: `sa = Σ w a aᵀ`,
/// `sb = Σ w b bᵀ`, `s = Σ w a bᵀ` (for callers that accumulate them in one pass instead of storing
/// the vectors). The same checks and errors, less those of the input vectors themselves.
pub(crate) fn horn_rotation_of_sums(
    used: usize,
    sa: &Matrix3<f64>,
    sb: &Matrix3<f64>,
    s: &Matrix3<f64>,
) -> Result<UnitQuaternion<f64>> {
    if used < 2 {
        return Err(Error::TooFewPoints {
            what: "vectors",
            need: 2,
            got: used,
        });
    }
    if [sa, sb, s].iter().any(|m| m.iter().any(|v| !v.is_finite())) {
        return Err(Error::NonFinite { what: "vectors" });
    }
    if spread_ratio(*sa) < DEGENERACY_RATIO || spread_ratio(*sb) < DEGENERACY_RATIO {
        return Err(Error::Degenerate {
            what: "all vectors are parallel (or zero): the rotation about their direction is undetermined",
        });
    }
    rotation_of_cross(s)
}

/// Horn's eigenvector step on the cross sum `S = Σ w a bᵀ`.
fn rotation_of_cross(s: &Matrix3<f64>) -> Result<UnitQuaternion<f64>> {
    let (sxx, sxy, sxz) = (s[(0, 0)], s[(0, 1)], s[(0, 2)]);
    let (syx, syy, syz) = (s[(1, 0)], s[(1, 1)], s[(1, 2)]);
    let (szx, szy, szz) = (s[(2, 0)], s[(2, 1)], s[(2, 2)]);
    // Horn (1987), eq. (4.11): N, whose top eigenvector is the optimal quaternion (w, x, y, z).
    #[rustfmt::skip]
    let n = Matrix4::new(
        sxx + syy + szz, syz - szy,        szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz,  sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,        -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,        syz + szy,        -sxx - syy + szz,
    );
    let eig = n.symmetric_eigen();
    let mut order: Vec<usize> = (0..4).collect();
    order.sort_by(|&i, &j| eig.eigenvalues[j].total_cmp(&eig.eigenvalues[i]));
    let top = order[0];
    let scale = eig.eigenvalues.iter().map(|v| v.abs()).fold(0.0, f64::max);
    if scale.is_nan()
        || scale <= 0.0
        || eig.eigenvalues[top] - eig.eigenvalues[order[1]] <= 1e-14 * scale
    {
        return Err(Error::Degenerate {
            what: "the best rotation is not unique (symmetric configuration)",
        });
    }
    let v = eig.eigenvectors.column(top);
    let q = Quaternion::new(v[0], v[1], v[2], v[3]);
    if q.norm().is_nan() || q.norm() <= 0.0 || q.coords.iter().any(|x| !x.is_finite()) {
        return Err(Error::NonFinite {
            what: "Horn eigenvector",
        });
    }
    Ok(UnitQuaternion::new_normalize(q))
}

/// The rigid transform `F` that best maps points `src` onto `dst` (`dst ≈ F src`) in the weighted
/// least-squares sense (Horn 1987): weighted centroids, the rotation of the centred points by
/// [`horn_rotation`]'s eigenvector method, then the translation between the centroids.
///
/// Used for `F_B` (`method.md` \[16-19\]) and for scoring against truth. Needs at least three points
/// with positive weight that do not lie on one line. Points with weight zero are ignored.
pub fn horn(src: &[Point3<f64>], dst: &[Point3<f64>], w: Option<&[f64]>) -> Result<Pose> {
    let (weights, _) = check_inputs(
        &src.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>(),
        &dst.iter().map(|v| [v.x, v.y, v.z]).collect::<Vec<_>>(),
        w,
        3,
        "points",
    )?;
    let total: f64 = weights.iter().sum();
    let mut cs = Vector3::zeros();
    let mut cd = Vector3::zeros();
    for ((s, d), &wi) in src.iter().zip(dst).zip(&weights) {
        cs += wi * s.coords;
        cd += wi * d.coords;
    }
    cs /= total;
    cd /= total;
    let a: Vec<Vector3<f64>> = src.iter().map(|p| p.coords - cs).collect();
    let b: Vec<Vector3<f64>> = dst.iter().map(|p| p.coords - cd).collect();
    let mut sa = Matrix3::zeros();
    let mut sb = Matrix3::zeros();
    for ((ai, bi), &wi) in a.iter().zip(&b).zip(&weights) {
        sa += wi * ai * ai.transpose();
        sb += wi * bi * bi.transpose();
    }
    if spread_ratio(sa) < DEGENERACY_RATIO || spread_ratio(sb) < DEGENERACY_RATIO {
        return Err(Error::Degenerate {
            what: "all points lie on one line (or coincide): the rotation about it is undetermined",
        });
    }
    let r = rotation_from_sums(&a, &b, &weights)?;
    let t = cd - r * cs;
    Ok(Pose::from_parts(t.into(), r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn cloud() -> Vec<Point3<f64>> {
        vec![
            Point3::new(10.0, 0.0, -250.0),
            Point3::new(-30.0, 40.0, -200.0),
            Point3::new(55.0, -12.0, -310.0),
            Point3::new(3.0, 80.0, -260.0),
            Point3::new(-70.0, -60.0, -180.0),
            Point3::new(20.0, 20.0, -330.0),
        ]
    }

    fn known() -> Pose {
        Pose::from_parts(
            Vector3::new(12.5, -40.0, 300.0).into(),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.4, -1.1, 2.0)),
        )
    }

    #[test]
    fn recovers_known_transform() {
        let f = known();
        let src = cloud();
        let dst: Vec<_> = src.iter().map(|p| f * p).collect();
        let est = horn(&src, &dst, None).unwrap();
        assert!(est.rotation.angle_to(&f.rotation) < 1e-9);
        assert_relative_eq!(est.translation.vector, f.translation.vector, epsilon = 1e-9);
    }

    #[test]
    fn recovers_rotation_near_180_degrees() {
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 3.1));
        let a: Vec<Vector3<f64>> = cloud().iter().map(|p| p.coords).collect();
        let b: Vec<_> = a.iter().map(|v| r * v).collect();
        let est = horn_rotation(&a, &b, None).unwrap();
        assert!(est.angle_to(&r) < 1e-9);
    }

    #[test]
    fn zero_weights_ignore_points() {
        let f = known();
        let src = cloud();
        let mut dst: Vec<_> = src.iter().map(|p| f * p).collect();
        dst[1] += Vector3::new(100.0, -50.0, 7.0);
        dst[4] += Vector3::new(-30.0, 20.0, 90.0);
        let w = [1.0, 0.0, 2.0, 0.5, 0.0, 1.0];
        let est = horn(&src, &dst, Some(&w)).unwrap();
        assert!(est.rotation.angle_to(&f.rotation) < 1e-9);
        assert_relative_eq!(est.translation.vector, f.translation.vector, epsilon = 1e-9);
        // And without the weights the corrupted points do pull the result.
        let bad = horn(&src, &dst, None).unwrap();
        assert!((bad.translation.vector - f.translation.vector).norm() > 1.0);
    }

    #[test]
    fn refuses_bad_input() {
        let src = cloud();
        assert!(matches!(
            horn(&src[..2], &src[..2], None),
            Err(Error::TooFewPoints {
                need: 3,
                got: 2,
                ..
            })
        ));
        assert!(matches!(
            horn(&src, &src[..4], None),
            Err(Error::LengthMismatch { .. })
        ));
        let line: Vec<_> = (0..5)
            .map(|i| Point3::new(i as f64, 2.0 * i as f64, -3.0 * i as f64))
            .collect();
        let err = horn(&line, &line, None).unwrap_err();
        assert!(matches!(err, Error::Degenerate { .. }));
        assert!(err.to_string().contains("one line"), "{err}");
        let mut nan = src.clone();
        nan[2].x = f64::NAN;
        assert!(matches!(
            horn(&nan, &src, None),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            horn(&src, &src, Some(&[1.0, 1.0, -1.0, 1.0, 1.0, 1.0])),
            Err(Error::BadWeight { index: 2, .. })
        ));
        assert!(matches!(
            horn(&src, &src, Some(&[1.0, 1.0, 0.0, 0.0, 0.0, 0.0])),
            Err(Error::TooFewPoints { got: 2, .. })
        ));
        let par = vec![Vector3::new(1.0, 2.0, 3.0), Vector3::new(-2.0, -4.0, -6.0)];
        let err = horn_rotation(&par, &par, None).unwrap_err();
        assert!(err.to_string().contains("parallel"), "{err}");
    }

    fn pose_strategy() -> impl Strategy<Value = Pose> {
        (
            prop::array::uniform3(-3.0f64..3.0),
            prop::array::uniform3(-500.0f64..500.0),
        )
            .prop_map(|(r, t)| {
                Pose::from_parts(
                    Vector3::from(t).into(),
                    UnitQuaternion::from_scaled_axis(Vector3::from(r)),
                )
            })
    }

    fn cloud_strategy() -> impl Strategy<Value = Vec<Point3<f64>>> {
        prop::collection::vec(prop::array::uniform3(-100.0f64..100.0), 4..30)
            .prop_map(|v| v.into_iter().map(Point3::from).collect())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn inverse_composes_to_identity(f in pose_strategy()) {
            let id = f * f.inverse();
            prop_assert!(id.rotation.angle() < 1e-12);
            prop_assert!(id.translation.vector.norm() < 1e-9);
        }

        #[test]
        fn horn_of_mapped_points_gives_the_map(f in pose_strategy(), src in cloud_strategy()) {
            let dst: Vec<_> = src.iter().map(|p| f * p).collect();
            match horn(&src, &dst, None) {
                Ok(est) => {
                    prop_assert!(est.rotation.angle_to(&f.rotation) < 1e-7);
                    prop_assert!((est.translation.vector - f.translation.vector).norm() < 1e-6);
                }
                // Random clouds may be nearly collinear; that must be reported, never wrong.
                Err(Error::Degenerate { .. }) => {}
                Err(e) => prop_assert!(false, "unexpected error {e}"),
            }
        }

        #[test]
        fn horn_ignores_point_order(f in pose_strategy(), src in cloud_strategy(), seed in 0usize..1000) {
            let dst: Vec<_> = src
                .iter()
                .enumerate()
                .map(|(i, p)| f * p + Vector3::new(0.1, -0.2, 0.05) * ((i * 7 % 5) as f64 - 2.0))
                .collect();
            let n = src.len();
            let perm: Vec<usize> = (0..n).map(|i| (i * 7 + seed) % n).collect();
            let mut seen = perm.clone();
            seen.sort_unstable();
            seen.dedup();
            prop_assume!(seen.len() == n);
            let src2: Vec<_> = perm.iter().map(|&i| src[i]).collect();
            let dst2: Vec<_> = perm.iter().map(|&i| dst[i]).collect();
            if let (Ok(a), Ok(b)) = (horn(&src, &dst, None), horn(&src2, &dst2, None)) {
                prop_assert!(a.rotation.angle_to(&b.rotation) < 1e-9);
                prop_assert!((a.translation.vector - b.translation.vector).norm() < 1e-7);
            }
        }
    }
}
