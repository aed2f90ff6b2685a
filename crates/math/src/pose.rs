//! Poses, rotation vectors and the NDI pose convention.
//!
//! A pose `F = (R, p)` maps points `x ↦ R x + p` (`method.md`, notation). Inside emcal every pose is
//! a [`Pose`] (an `nalgebra` isometry, millimetres). At every boundary (logs, calibration files,
//! the serial protocol) poses use the NDI convention: a unit quaternion scalar first `[w, x, y, z]`
//! and a translation `[x, y, z]` in millimetres.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A rigid transform in millimetres: rotation then translation.
pub type Pose = Isometry3<f64>;

/// A pose with the host time at which it was logged, in nanoseconds since the Unix epoch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stamped {
    /// Host wall-clock time in nanoseconds (MCAP `log_time`).
    pub t_ns: i64,
    /// The pose.
    pub pose: Pose,
}

/// How far from unit norm a quaternion read from outside may be before it is refused.
///
/// NDI devices report quaternions rounded to float32 (BX) or four decimals (TX, norm error up to
/// about 2e-4), so anything within 1 % is renormalised and anything further is an input error.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-2;

/// Builds a pose from the NDI convention: `q = [w, x, y, z]` (normalised here), `t` in millimetres.
///
/// Fails on non-finite numbers and on quaternions whose norm differs from 1 by more than
/// [`QUATERNION_NORM_TOLERANCE`].
#[inline]
pub fn pose_from_ndi(q: [f64; 4], t: [f64; 3]) -> Result<Pose> {
    if q.iter().chain(t.iter()).any(|v| !v.is_finite()) {
        return Err(Error::NonFinite { what: "pose" });
    }
    let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
    let norm = quat.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(Error::BadQuaternion { norm });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::new_normalize(quat),
    ))
}

/// Splits a pose into the NDI convention: `([w, x, y, z], [x, y, z])`.
///
/// The quaternion is returned exactly as stored; use [`same_hemisphere`] to keep the sign of a
/// reference quaternion.
pub fn pose_to_ndi(pose: &Pose) -> ([f64; 4], [f64; 3]) {
    let q = pose.rotation.quaternion();
    let t = pose.translation.vector;
    ([q.w, q.i, q.j, q.k], [t.x, t.y, t.z])
}

/// Returns `q` or `−q` (the same rotation), whichever lies in the hemisphere of `reference`
/// (non-negative dot product), both scalar first.
#[inline]
pub fn same_hemisphere(q: [f64; 4], reference: [f64; 4]) -> [f64; 4] {
    let dot: f64 = q.iter().zip(reference.iter()).map(|(a, b)| a * b).sum();
    if dot < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// The rotation vector (axis × angle, radians) of a rotation: `log(R)`, angle in `[0, π]`.
pub fn rotation_vector(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    r.scaled_axis()
}

/// The rotation of a rotation vector: `exp(v)`, axis `v/|v|`, angle `|v|`.
pub fn rotation_from_vector(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*v)
}

/// A pose as written in files: `{"q": [w, x, y, z], "t": [x, y, z]}` (`interfaces.md`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseJson {
    /// Unit quaternion, scalar first.
    pub q: [f64; 4],
    /// Translation in millimetres.
    pub t: [f64; 3],
}

impl From<&Pose> for PoseJson {
    fn from(pose: &Pose) -> Self {
        let (mut q, t) = pose_to_ndi(pose);
        // A canonical sign makes files comparable: scalar part non-negative.
        q = same_hemisphere(q, [1.0, 0.0, 0.0, 0.0]);
        PoseJson { q, t }
    }
}

impl PoseJson {
    /// Converts to a [`Pose`], with the checks of [`pose_from_ndi`].
    pub fn to_pose(&self) -> Result<Pose> {
        pose_from_ndi(self.q, self.t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn ndi_round_trip() {
        let q = [0.7303, 0.0, -0.6831, 0.0];
        let n: f64 = q[0] * q[0] + q[2] * q[2];
        let q = [q[0] / n.sqrt(), 0.0, q[2] / n.sqrt(), 0.0];
        let pose = pose_from_ndi(q, [1.0, -2.0, -250.0]).unwrap();
        let (q2, t2) = pose_to_ndi(&pose);
        for i in 0..4 {
            assert_relative_eq!(q[i], q2[i], epsilon = 1e-12);
        }
        assert_eq!(t2, [1.0, -2.0, -250.0]);
    }

    #[test]
    fn refuses_bad_quaternions() {
        assert!(matches!(
            pose_from_ndi([2.0, 0.0, 0.0, 0.0], [0.0; 3]),
            Err(Error::BadQuaternion { .. })
        ));
        assert!(matches!(
            pose_from_ndi([f64::NAN, 0.0, 0.0, 0.0], [0.0; 3]),
            Err(Error::NonFinite { .. })
        ));
    }

    #[test]
    fn rotation_vector_round_trip() {
        let v = Vector3::new(0.1, -0.2, 0.3);
        assert_relative_eq!(
            rotation_vector(&rotation_from_vector(&v)),
            v,
            epsilon = 1e-12
        );
    }

    #[test]
    fn hemisphere() {
        assert_eq!(
            same_hemisphere([-1.0, 0.0, 0.0, 0.0], [0.9, 0.1, 0.0, 0.0]),
            [1.0, 0.0, 0.0, 0.0]
        );
    }
}
