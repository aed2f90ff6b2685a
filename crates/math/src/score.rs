//! Scoring estimated (e.g. corrected) sensor poses against a simulator's truth (`method.md`,
//! "Scoring against a simulator's truth").
//!
//! EM coordinates are defined only through the registration, which absorbs the rigid part of a
//! distortion. So positions are compared after the best rigid alignment of the estimated positions
//! onto the true ones (Horn 1987), orientations after the best constant rotation, and both
//! alignments are reported beside the mean errors so that a large one is visible.

use nalgebra::{Matrix4, Point3, Quaternion, UnitQuaternion};

use crate::horn::horn;
use crate::{Error, Pose, Result};

/// The result of [`score_against_truth`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthScore {
    /// The rigid transform that best maps the estimated positions onto the true ones
    /// (`p_true ≈ alignment · p_est`).
    pub alignment: Pose,
    /// The constant rotation `Q` that best maps estimated orientations onto the true ones
    /// (`R_true ≈ Q · R_est`, in the field generator's frame).
    pub rotation_alignment: UnitQuaternion<f64>,
    /// Mean of `|alignment · p_est − p_true|` (mm).
    pub mean_position_error_mm: f64,
    /// Mean angle between `Q · R_est` and `R_true` (degrees).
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
    /// Rotation angle of the orientation alignment `Q` (degrees).
    pub fn rotation_alignment_deg(&self) -> f64 {
        self.rotation_alignment.angle().to_degrees()
    }
}

/// Scores `estimated` against `truth` (same length, same order): Horn alignment of positions,
/// then the best constant rotation of orientations — the chordal mean of `R_true,k · R_est,kᵀ`
/// (top eigenvector of `Σ q qᵀ`, which is sign-blind) — and the mean errors after both.
///
/// Errors: [`Error::LengthMismatch`], [`Error::TooFewPoints`] (fewer than 3), [`Error::NonFinite`],
/// [`Error::Degenerate`] (all positions on one line).
pub fn score_against_truth(estimated: &[Pose], truth: &[Pose]) -> Result<TruthScore> {
    if estimated.len() != truth.len() {
        return Err(Error::LengthMismatch {
            what: "estimated and true poses",
            left: estimated.len(),
            right: truth.len(),
        });
    }
    let src: Vec<Point3<f64>> = estimated
        .iter()
        .map(|p| Point3::from(p.translation.vector))
        .collect();
    let dst: Vec<Point3<f64>> = truth
        .iter()
        .map(|p| Point3::from(p.translation.vector))
        .collect();
    let alignment = horn(&src, &dst, None)?;
    let n = estimated.len();
    let mean_position_error_mm = src
        .iter()
        .zip(&dst)
        .map(|(s, d)| (alignment * s - d).norm())
        .sum::<f64>()
        / n as f64;

    let mut m = Matrix4::zeros();
    for (e, t) in estimated.iter().zip(truth) {
        let q = (t.rotation * e.rotation.inverse()).into_inner().coords;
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
    let mean_orientation_error_deg = estimated
        .iter()
        .zip(truth)
        .map(|(e, t)| (rotation_alignment * e.rotation).angle_to(&t.rotation))
        .sum::<f64>()
        .to_degrees()
        / n as f64;
    Ok(TruthScore {
        alignment,
        rotation_alignment,
        mean_position_error_mm,
        mean_orientation_error_deg,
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
        assert!(s.rotation_alignment.angle_to(&inv.rotation) < 1e-10);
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
