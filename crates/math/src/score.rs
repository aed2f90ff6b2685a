//! Scoring estimated (e.g. corrected) sensor poses against a simulator's truth (`method.md`,
//! "Scoring against a simulator's truth").
//!
//! EM coordinates are defined only through the registration, which absorbs the rigid part of a
//! distortion. Two things are free in `F_A · F_m = F_OT · F_B` [1] and cannot be measured:
//! - a rigid transform of the field generator's coordinates `G` (through `F_A`): positions are
//!   therefore compared after the best rigid alignment `A` of the estimated positions onto the true
//!   ones (Horn 1987), and the same `A` rotates the orientations, since a change of `G` moves both;
//! - a constant rotation in the sensor's own frame (through `F_B`'s rotation): a distortion whose
//!   rotation error `R_err = R_trueᵀ · R_meas` has a constant part `Q` is indistinguishable from
//!   `F_B · Q`, so every registration hands some of it to `F_B`. Orientations are therefore
//!   compared after the best constant rotation `Q` on the sensor side: `R_true ≈ A_R · R_est · Q`.
//!   (A constant rotation on the field-generator side is *not* free: the orientations fix `R_A`,
//!   and a tool calibration made in the sensor's frame absorbs `Q` exactly as `F_B` does.)
//!
//! Both alignments are reported beside the mean errors so that a large one is visible.
//! [`score_with_alignment`] scores other poses (e.g. the raw frames) under an alignment found for
//! the corrected ones, so that "before" and "after" are measured in the same coordinates — the
//! coordinates of the calibration's own registration, in which `emcal eval` measures.

use nalgebra::{Matrix4, Point3, Quaternion, UnitQuaternion};

use crate::horn::horn;
use crate::{Error, Pose, Result};

/// The result of [`score_against_truth`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthScore {
    /// The rigid transform that best maps the estimated positions onto the true ones
    /// (`p_true ≈ alignment · p_est`); its rotation also rotates the estimated orientations.
    pub alignment: Pose,
    /// The constant rotation `Q` on the sensor side that best maps the (aligned) estimated
    /// orientations onto the true ones: `R_true ≈ alignment.rotation · R_est · Q` (module docs).
    pub rotation_alignment: UnitQuaternion<f64>,
    /// Mean of `|alignment · p_est − p_true|` (mm).
    pub mean_position_error_mm: f64,
    /// Mean angle between `alignment.rotation · R_est · Q` and `R_true` (degrees).
    pub mean_orientation_error_deg: f64,
    /// Number of poses scored.
    pub n: usize,
}

impl TruthScore {
    /// Length of the alignment's translation (mm).
    pub fn alignment_translation_mm(&self) -> f64 {
        self.alignment.translation.vector.norm()
    }
    /// Rotation angle of the position alignment (degrees).
    pub fn alignment_angle_deg(&self) -> f64 {
        self.alignment.rotation.angle().to_degrees()
    }
    /// Rotation angle of the sensor-side orientation alignment `Q` (degrees).
    pub fn rotation_alignment_deg(&self) -> f64 {
        self.rotation_alignment.angle().to_degrees()
    }
}

fn check_lengths(estimated: &[Pose], truth: &[Pose]) -> Result<()> {
    if estimated.len() != truth.len() {
        return Err(Error::LengthMismatch {
            what: "estimated and true poses",
            left: estimated.len(),
            right: truth.len(),
        });
    }
    if estimated.is_empty() {
        return Err(Error::TooFewPoints {
            what: "scored poses",
            need: 1,
            got: 0,
        });
    }
    Ok(())
}

/// Scores `estimated` against `truth` (same length, same order): Horn alignment `A` of the
/// positions, then the best constant sensor-side rotation `Q` of the orientations — the chordal
/// mean of `(A_R · R_est,k)ᵀ · R_true,k` (top eigenvector of `Σ q qᵀ`, which is sign-blind) — and
/// the mean errors after both (module docs).
///
/// Errors: [`Error::LengthMismatch`], [`Error::TooFewPoints`] (fewer than 3), [`Error::NonFinite`],
/// [`Error::Degenerate`] (all positions on one line).
pub fn score_against_truth(estimated: &[Pose], truth: &[Pose]) -> Result<TruthScore> {
    check_lengths(estimated, truth)?;
    let src: Vec<Point3<f64>> = estimated
        .iter()
        .map(|p| Point3::from(p.translation.vector))
        .collect();
    let dst: Vec<Point3<f64>> = truth
        .iter()
        .map(|p| Point3::from(p.translation.vector))
        .collect();
    let alignment = horn(&src, &dst, None)?;

    let mut m = Matrix4::zeros();
    for (e, t) in estimated.iter().zip(truth) {
        let q = ((alignment.rotation * e.rotation).inverse() * t.rotation)
            .into_inner()
            .coords;
        if q.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                what: "orientations",
            });
        }
        m += q * q.transpose();
    }
    let eig = m.symmetric_eigen();
    let top = eig.eigenvalues.imax();
    let v = eig.eigenvectors.column(top);
    // nalgebra stores quaternion coordinates as (i, j, k, w).
    let rotation_alignment = UnitQuaternion::new_normalize(Quaternion::new(v[3], v[0], v[1], v[2]));
    score_with_alignment(estimated, truth, &alignment, &rotation_alignment)
}

/// Scores `estimated` against `truth` under a given alignment: position error
/// `|alignment · p_est − p_true|`, orientation error the angle between
/// `alignment.rotation · R_est · rotation_alignment` and `R_true` (module docs). Use it with the
/// alignment [`score_against_truth`] found for the corrected poses to score the raw poses of the
/// same frames in the same coordinates.
///
/// Errors: [`Error::LengthMismatch`], [`Error::TooFewPoints`] (no poses), [`Error::NonFinite`].
pub fn score_with_alignment(
    estimated: &[Pose],
    truth: &[Pose],
    alignment: &Pose,
    rotation_alignment: &UnitQuaternion<f64>,
) -> Result<TruthScore> {
    check_lengths(estimated, truth)?;
    let n = estimated.len();
    let (mut sp, mut so) = (0.0, 0.0);
    for (e, t) in estimated.iter().zip(truth) {
        sp += (alignment.transform_point(&Point3::from(e.translation.vector))
            - Point3::from(t.translation.vector))
        .norm();
        so += (alignment.rotation * e.rotation * rotation_alignment).angle_to(&t.rotation);
    }
    if !(sp.is_finite() && so.is_finite()) {
        return Err(Error::NonFinite { what: "poses" });
    }
    Ok(TruthScore {
        alignment: *alignment,
        rotation_alignment: *rotation_alignment,
        mean_position_error_mm: sp / n as f64,
        mean_orientation_error_deg: so.to_degrees() / n as f64,
        n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::testgen::{Noise, generate, perturb};
    use nalgebra::Vector3;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn offset() -> Pose {
        Pose::from_parts(
            Vector3::new(3.0, -1.5, 0.7).into(),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.01, -0.02, 0.015)),
        )
    }

    #[test]
    fn known_offset_is_the_alignment_and_error_vanishes() {
        let g = generate(200, 11, Noise::none());
        let t = offset();
        let estimated: Vec<Pose> = g.truth_em.iter().map(|p| t * p).collect();
        let s = score_against_truth(&estimated, &g.truth_em).unwrap();
        let inv = t.inverse();
        assert!(s.alignment.rotation.angle_to(&inv.rotation) < 1e-10);
        assert!((s.alignment.translation.vector - inv.translation.vector).norm() < 1e-8);
        // The position alignment already rotates the orientations back: nothing is left for Q.
        assert!(s.rotation_alignment.angle() < 1e-10);
        assert!(s.mean_position_error_mm < 1e-9);
        assert!(s.mean_orientation_error_deg < 1e-8);
        assert!((s.alignment_angle_deg() - t.rotation.angle().to_degrees()).abs() < 1e-8);
        assert_eq!(s.n, 200);
    }

    #[test]
    fn noise_is_measured_after_alignment() {
        let g = generate(2000, 12, Noise::none());
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let t = offset();
        let estimated: Vec<Pose> = g
            .truth_em
            .iter()
            .map(|p| perturb(&(t * p), 0.1, 0.05, &mut rng))
            .collect();
        let s = score_against_truth(&estimated, &g.truth_em).unwrap();
        // Mean norm of a 3-D Gaussian with σ per axis is 1.596 σ.
        assert!(
            (s.mean_position_error_mm - 0.1596).abs() < 0.01,
            "{}",
            s.mean_position_error_mm
        );
        assert!((s.mean_orientation_error_deg - 0.0798).abs() < 0.005);
        assert!(
            (s.alignment_translation_mm() - t.inverse().translation.vector.norm()).abs() < 0.05
        );
    }

    #[test]
    fn constant_sensor_side_rotation_is_free() {
        // A registration hands the constant part of the rotation error to F_B: the corrected
        // orientations carry `R_true · Y`. That is not an error of the calibration (module docs).
        let g = generate(300, 14, Noise::none());
        let t = offset();
        let y = UnitQuaternion::from_scaled_axis(Vector3::new(0.004, -0.007, 0.002));
        let estimated: Vec<Pose> = g
            .truth_em
            .iter()
            .map(|p| t * p * Pose::from_parts(Vector3::zeros().into(), y))
            .collect();
        let s = score_against_truth(&estimated, &g.truth_em).unwrap();
        assert!(s.mean_position_error_mm < 1e-9, "{s:?}");
        assert!(s.mean_orientation_error_deg < 1e-7, "{s:?}");
        assert!(s.rotation_alignment.angle_to(&y.inverse()) < 1e-9, "{s:?}");
        assert!(s.alignment.rotation.angle_to(&t.rotation.inverse()) < 1e-10);
    }

    #[test]
    fn field_side_rotation_of_orientations_alone_is_an_error() {
        // Orientations rotated in G while the positions are exact: no gauge explains that, the
        // score must show it (about the rotation's angle, 0.4°, for varied orientations).
        let g = generate(300, 15, Noise::none());
        let d = UnitQuaternion::from_scaled_axis(Vector3::new(0.007, 0.0, 0.0));
        let estimated: Vec<Pose> = g
            .truth_em
            .iter()
            .map(|p| Pose::from_parts(p.translation, d * p.rotation))
            .collect();
        let s = score_against_truth(&estimated, &g.truth_em).unwrap();
        assert!(s.mean_position_error_mm < 1e-9);
        let angle = d.angle().to_degrees();
        assert!(
            s.mean_orientation_error_deg > 0.5 * angle && s.mean_orientation_error_deg <= angle,
            "{} vs {angle}",
            s.mean_orientation_error_deg
        );
    }

    #[test]
    fn raw_poses_scored_under_the_corrected_alignment() {
        let g = generate(200, 16, Noise::none());
        let t = offset();
        let corrected: Vec<Pose> = g.truth_em.iter().map(|p| t * p).collect();
        let s = score_against_truth(&corrected, &g.truth_em).unwrap();
        let again =
            score_with_alignment(&corrected, &g.truth_em, &s.alignment, &s.rotation_alignment)
                .unwrap();
        assert_eq!(again, s);
        // Raw poses: 1.5 mm off along the sensor's x axis and 0.2° about its z axis. Under the
        // corrected frames' alignment exactly that remains; a fresh alignment absorbs most of the
        // rotation (Q) and hides part of the offset.
        let shift = Pose::from_parts(
            Vector3::new(1.5, 0.0, 0.0).into(),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.2f64.to_radians())),
        );
        let raw: Vec<Pose> = corrected.iter().map(|p| p * shift).collect();
        let r =
            score_with_alignment(&raw, &g.truth_em, &s.alignment, &s.rotation_alignment).unwrap();
        assert!((r.mean_position_error_mm - 1.5).abs() < 1e-8, "{r:?}");
        assert!((r.mean_orientation_error_deg - 0.2).abs() < 1e-8, "{r:?}");
        let fresh = score_against_truth(&raw, &g.truth_em).unwrap();
        assert!(fresh.mean_orientation_error_deg < 0.05, "{fresh:?}");
        assert!(fresh.mean_position_error_mm < 1.5, "{fresh:?}");
        assert!(matches!(
            score_with_alignment(
                &raw[..0],
                &g.truth_em[..0],
                &s.alignment,
                &s.rotation_alignment
            ),
            Err(Error::TooFewPoints { .. })
        ));
    }

    #[test]
    fn refuses_mismatched_and_degenerate_input() {
        let g = generate(5, 13, Noise::none());
        assert!(matches!(
            score_against_truth(&g.truth_em[..4], &g.truth_em),
            Err(Error::LengthMismatch { .. })
        ));
        assert!(matches!(
            score_against_truth(&g.truth_em[..2], &g.truth_em[..2]),
            Err(Error::TooFewPoints { .. })
        ));
    }
}
