//! `TRANSFORM`: a 4 × 4 homogeneous transform as 12 big-endian `float32`.
//!
//! Wire order: the rotation's columns, then the translation in millimetres:
//! `R11 R21 R31 R12 R22 R32 R13 R23 R33 TX TY TZ` (the last row `0 0 0 1` is implied).

use super::Content;
use crate::error::{Error, Result};
use crate::name::TypeName;

/// The type name.
pub const TYPE: &str = "TRANSFORM";
/// Size of the content.
pub const CONTENT_SIZE: usize = 48;

/// A TRANSFORM content: the upper three rows of the 4 × 4 matrix, row-major (`matrix[row][col]`,
/// column 3 the translation in millimetres).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    /// Rows 1–3 of the 4 × 4 matrix.
    pub matrix: [[f32; 4]; 3],
}

impl Transform {
    /// The identity.
    pub const IDENTITY: Self = Self {
        matrix: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
    };

    /// From a rotation quaternion in NDI order `[w, x, y, z]` (normalised here) and a translation
    /// in millimetres, computed in `f64` and rounded once to `f32`.
    ///
    /// ```
    /// use emcal_igtl::Transform;
    /// let h = std::f64::consts::FRAC_1_SQRT_2;
    /// // 90° about z, then 10 mm along x.
    /// let t = Transform::from_quaternion([h, 0.0, 0.0, h], [10.0, 0.0, 0.0]).unwrap();
    /// let m = t.matrix4();
    /// assert!((m[0][1] + 1.0).abs() < 1e-6 && (m[1][0] - 1.0).abs() < 1e-6);
    /// assert_eq!(m[0][3], 10.0);
    /// ```
    pub fn from_quaternion(q: [f64; 4], t_mm: [f64; 3]) -> Result<Self> {
        let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        if !norm.is_finite() || norm == 0.0 {
            return Err(Error::BadPose("quaternion of zero or non-finite norm"));
        }
        if !t_mm.iter().all(|c| c.is_finite()) {
            return Err(Error::BadPose("non-finite translation"));
        }
        let [w, x, y, z] = q.map(|c| c / norm);
        let r = [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ];
        let row = |i: usize| {
            [
                r[i][0] as f32,
                r[i][1] as f32,
                r[i][2] as f32,
                t_mm[i] as f32,
            ]
        };
        Ok(Self {
            matrix: [row(0), row(1), row(2)],
        })
    }

    /// From a full 4 × 4 matrix, row-major (its last row is not sent).
    pub fn from_matrix4(m: [[f32; 4]; 4]) -> Self {
        Self {
            matrix: [m[0], m[1], m[2]],
        }
    }

    /// The full 4 × 4 matrix, row-major.
    pub fn matrix4(&self) -> [[f32; 4]; 4] {
        let [a, b, c] = self.matrix;
        [a, b, c, [0.0, 0.0, 0.0, 1.0]]
    }

    /// The 12 values in wire order.
    pub fn wire_values(&self) -> [f32; 12] {
        let m = &self.matrix;
        let mut out = [0.0; 12];
        for col in 0..4 {
            for row in 0..3 {
                out[col * 3 + row] = m[row][col];
            }
        }
        out
    }

    /// From the 12 values in wire order.
    pub fn from_wire_values(v: [f32; 12]) -> Self {
        let mut matrix = [[0.0; 4]; 3];
        for col in 0..4 {
            for (row, line) in matrix.iter_mut().enumerate() {
                line[col] = v[col * 3 + row];
            }
        }
        Self { matrix }
    }

    /// Decode a 48-byte content.
    pub fn decode(content: &[u8]) -> Result<Self> {
        if content.len() != CONTENT_SIZE {
            return Err(Error::BadContentSize {
                type_name: TYPE,
                size: content.len(),
                expected: "48",
            });
        }
        let mut v = [0.0f32; 12];
        for (value, bytes) in v.iter_mut().zip(content.chunks_exact(4)) {
            *value = f32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
        }
        Ok(Self::from_wire_values(v))
    }

    /// The 48 content bytes.
    pub fn to_bytes(&self) -> [u8; CONTENT_SIZE] {
        let mut out = [0; CONTENT_SIZE];
        self.write_content(&mut out);
        out
    }
}

impl Default for Transform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Content for Transform {
    fn type_name(&self) -> TypeName {
        super::type_name(TYPE.as_bytes())
    }

    fn content_len(&self) -> usize {
        CONTENT_SIZE
    }

    fn write_content(&self, out: &mut [u8]) {
        for (bytes, value) in out.chunks_exact_mut(4).zip(self.wire_values()) {
            bytes.copy_from_slice(&value.to_be_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Quaternion, UnitQuaternion};
    use proptest::prelude::*;

    #[test]
    fn wire_order_is_columns_then_translation() {
        let t = Transform {
            matrix: [
                [11.0, 12.0, 13.0, 14.0],
                [21.0, 22.0, 23.0, 24.0],
                [31.0, 32.0, 33.0, 34.0],
            ],
        };
        assert_eq!(
            t.wire_values(),
            [
                11.0, 21.0, 31.0, 12.0, 22.0, 32.0, 13.0, 23.0, 33.0, 14.0, 24.0, 34.0
            ]
        );
        let b = t.to_bytes();
        assert_eq!(&b[..4], &11.0f32.to_be_bytes());
        assert_eq!(&b[44..], &34.0f32.to_be_bytes());
        assert_eq!(Transform::decode(&b).unwrap(), t);
        assert_eq!(t.type_name(), TYPE);
    }

    #[test]
    fn refusals() {
        assert!(Transform::decode(&[0; 47]).is_err());
        assert!(Transform::decode(&[0; 49]).is_err());
        assert!(Transform::from_quaternion([0.0; 4], [0.0; 3]).is_err());
        assert!(Transform::from_quaternion([f64::NAN, 0.0, 0.0, 0.0], [0.0; 3]).is_err());
        assert!(
            Transform::from_quaternion([1.0, 0.0, 0.0, 0.0], [f64::INFINITY, 0.0, 0.0]).is_err()
        );
        assert_eq!(
            Transform::from_quaternion([2.0, 0.0, 0.0, 0.0], [0.0; 3]).unwrap(),
            Transform::IDENTITY
        );
    }

    proptest! {
        #[test]
        fn round_trip_bits(v in any::<[u32; 12]>()) {
            let t = Transform::from_wire_values(v.map(f32::from_bits));
            let back = Transform::decode(&t.to_bytes()).unwrap();
            prop_assert_eq!(back.wire_values().map(f32::to_bits), v);
        }

        /// The quaternion helper agrees with nalgebra's rotation matrix (w, x, y, z order).
        #[test]
        fn quaternion_matches_nalgebra(
            q in proptest::array::uniform4(-1.0f64..1.0),
            t in proptest::array::uniform3(-500.0f64..500.0),
        ) {
            let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
            prop_assume!(norm > 1e-3);
            let ours = Transform::from_quaternion(q, t).unwrap();
            let r = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
                .to_rotation_matrix();
            for row in 0..3 {
                for col in 0..3 {
                    let want = r[(row, col)];
                    prop_assert!((f64::from(ours.matrix[row][col]) - want).abs() < 1e-6);
                }
                prop_assert_eq!(ours.matrix[row][3], t[row] as f32);
            }
        }
    }
}
