//! Ground-truth distortion fields: a position error `e(p)` (mm) and a rotation error vector `r(p)`
//! (radians), functions of the TRUE sensor position `p` in field-generator coordinates, so that the
//! EM tracker measures `(R_true · exp(r(p)), p_true + e(p))` (`method.md`, [23-24]).
//!
//! A field is a sum of parts, each drawn from the seed:
//! - `smooth`: a polynomial of total degree 1..=N (no constant term) in the position normalised to
//!   the calibration cube (`u = (p − c) / half_size`, clamped to ±3 far outside);
//! - `bump`: Gaussian bumps `A · exp(−|p − c_i|² / 2σ²)` with centres inside the cube, as metal nearby;
//! - `ripple`: plane waves `A · sin(k·(p − c) + φ)` finer than the error models can follow.
//!
//! Each part is first normalised to a mean magnitude equal to its weight over the cube, then the
//! sum is scaled so that its mean magnitude over the cube is the configured one (position in mm,
//! orientation in degrees). The whole field, coefficients included, serialises to JSON, so that
//! `truth.json` describes it completely.
//!
//! An optional orientation-dependent term (`[field.axis]`, off by default) adds `M(p)·a` to the
//! position error and `N(p)·a` to the rotation error, where `a = R·ẑ` is the true sensor axis and
//! `M`, `N` are 3×3 matrices whose entries are polynomials of total degree 0..=`axis.degree` in the
//! normalised position, scaled so that the mean `|M(p)·u|` over the cube and unit vectors `u` is
//! `axis.position_mm` (and `|N(p)·u|` is `axis.orientation_deg`). It is drawn from its own random
//! stream, so switching it on leaves the position-only part unchanged.

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::Result;
use crate::field_config::{AxisConfig, FieldConfig};
pub use crate::field_config::{Family, parse_family};

/// A polynomial term: `coefficient · u_x^i u_y^j u_z^k`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Monomial {
    /// Exponents `[i, j, k]`.
    pub exponents: [u8; 3],
    /// The three output coefficients.
    pub coefficient: [f64; 3],
}

/// A Gaussian bump.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bump {
    /// Centre (mm, field-generator coordinates).
    pub centre_mm: [f64; 3],
    /// Standard deviation (mm).
    pub sigma_mm: f64,
    /// Peak value of the three outputs.
    pub amplitude: [f64; 3],
}

/// A plane-wave ripple.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ripple {
    /// Wave vector (radians per mm).
    pub wavevector: [f64; 3],
    /// Phase (radians), at the cube's centre.
    pub phase: f64,
    /// Peak value of the three outputs.
    pub amplitude: [f64; 3],
}

/// One three-valued output of the field (position in mm, or rotation in radians).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Channel {
    /// Polynomial terms in the normalised position.
    pub smooth: Vec<Monomial>,
    /// Bumps.
    pub bumps: Vec<Bump>,
    /// Ripples.
    pub ripples: Vec<Ripple>,
}

/// A complete ground-truth distortion field (serialisable: this is `truth.json`'s `field`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DistortionField {
    /// The family name as configured.
    pub family: String,
    /// The seed it was drawn from.
    pub seed: u64,
    /// The configuration it was drawn from.
    pub config: FieldConfig,
    /// Centre of the normalising cube (mm).
    pub centre_mm: [f64; 3],
    /// Half its edge (mm).
    pub half_size_mm: f64,
    /// Position error `e(p)` in mm.
    pub position: Channel,
    /// Rotation error vector `r(p)` in radians.
    pub rotation: Channel,
    /// The orientation-dependent term, when configured (absent from the JSON otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<AxisTerm>,
}

/// A matrix-valued polynomial term: `matrix · u_x^i u_y^j u_z^k`, applied to the sensor axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisMonomial {
    /// Exponents `[i, j, k]`.
    pub exponents: [u8; 3],
    /// Row-major 3×3 coefficient matrix: output `i` gains `Σ_j matrix[i][j] · a_j`.
    pub matrix: [[f64; 3]; 3],
}

/// The orientation-dependent part of a field: `e += M(p)·a`, `r += N(p)·a`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AxisTerm {
    /// Terms of `M(p)` (position error, mm per unit axis).
    pub position: Vec<AxisMonomial>,
    /// Terms of `N(p)` (rotation error, radians per unit axis).
    pub rotation: Vec<AxisMonomial>,
}

/// `Σ matrix · monomial(u)` applied to `a`, with `u` the clamped normalised position.
fn eval_matrix(
    terms: &[AxisMonomial],
    p: &Point3<f64>,
    centre: &Point3<f64>,
    half: f64,
    a: &Vector3<f64>,
) -> Vector3<f64> {
    let u = ((p - centre) / half).map(|v| v.clamp(-3.0, 3.0));
    let mut out = Vector3::zeros();
    for m in terms {
        let [i, j, k] = m.exponents;
        let b = u.x.powi(i32::from(i)) * u.y.powi(i32::from(j)) * u.z.powi(i32::from(k));
        let mat = nalgebra::Matrix3::from_row_slice(&m.matrix.concat());
        out += mat * a * b;
    }
    out
}

impl AxisTerm {
    /// Draws the term of a configuration (`None` when both strengths are zero), normalised over
    /// the cube `pts` samples.
    fn new(
        config: &AxisConfig,
        pts: &[Point3<f64>],
        centre: &Point3<f64>,
        half: f64,
        seed: u64,
    ) -> Option<AxisTerm> {
        if config.position_mm <= 0.0 && config.orientation_deg <= 0.0 {
            return None;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA715_0F1E_1D00);
        // One random unit direction per sample point, for the normalisation.
        let mut dir_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xD1EC_7104);
        let dirs: Vec<Vector3<f64>> = pts
            .iter()
            .map(|_| {
                loop {
                    let v = Vector3::from(normal3(&mut dir_rng));
                    if v.norm() > 1e-6 {
                        break v.normalize();
                    }
                }
            })
            .collect();
        let mut draw = |target: f64| -> Vec<AxisMonomial> {
            let n = config.degree;
            let mut terms = Vec::new();
            for i in 0..=n {
                for j in 0..=(n - i) {
                    for k in 0..=(n - i - j) {
                        let s = 1.0 / f64::from(1 + i + j + k);
                        let rows = [0, 1, 2].map(|_| normal3(&mut rng).map(|v| v * s));
                        terms.push(AxisMonomial {
                            exponents: [i as u8, j as u8, k as u8],
                            matrix: rows,
                        });
                    }
                }
            }
            if target <= 0.0 {
                return Vec::new();
            }
            let mean = pts
                .iter()
                .zip(&dirs)
                .map(|(p, u)| eval_matrix(&terms, p, centre, half, u).norm())
                .sum::<f64>()
                / pts.len().max(1) as f64;
            if mean > 0.0 {
                for t in &mut terms {
                    t.matrix = t.matrix.map(|row| row.map(|c| c * target / mean));
                }
            }
            terms
        };
        let position = draw(config.position_mm);
        let rotation = draw(config.orientation_deg.to_radians());
        Some(AxisTerm { position, rotation })
    }
}

impl Channel {
    fn eval(&self, p: &Point3<f64>, centre: &Point3<f64>, half: f64) -> Vector3<f64> {
        let mut out = Vector3::zeros();
        if !self.smooth.is_empty() {
            let u = (p - centre) / half;
            let u = u.map(|v| v.clamp(-3.0, 3.0));
            for m in &self.smooth {
                let [i, j, k] = m.exponents;
                let b = u.x.powi(i32::from(i)) * u.y.powi(i32::from(j)) * u.z.powi(i32::from(k));
                out += Vector3::from(m.coefficient) * b;
            }
        }
        for b in &self.bumps {
            let d2 = (p - Point3::from(b.centre_mm)).norm_squared();
            out += Vector3::from(b.amplitude) * (-d2 / (2.0 * b.sigma_mm * b.sigma_mm)).exp();
        }
        for r in &self.ripples {
            let arg = Vector3::from(r.wavevector).dot(&(p - centre)) + r.phase;
            out += Vector3::from(r.amplitude) * arg.sin();
        }
        out
    }

    fn scale(&mut self, s: f64) {
        for m in &mut self.smooth {
            m.coefficient = m.coefficient.map(|c| c * s);
        }
        for b in &mut self.bumps {
            b.amplitude = b.amplitude.map(|c| c * s);
        }
        for r in &mut self.ripples {
            r.amplitude = r.amplitude.map(|c| c * s);
        }
    }

    fn add(&mut self, other: Channel) {
        self.smooth.extend(other.smooth);
        self.bumps.extend(other.bumps);
        self.ripples.extend(other.ripples);
    }
}

fn normal3(rng: &mut ChaCha8Rng) -> [f64; 3] {
    [
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    ]
}

/// Stratified sample points over a cube: one jittered point in each of `n³` cells.
fn cube_samples(centre: &Point3<f64>, half: f64, n: usize, seed: u64) -> Vec<Point3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n * n * n);
    let cell = 2.0 * half / n as f64;
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                let v = Vector3::new(
                    (i as f64 + rng.random::<f64>()) * cell - half,
                    (j as f64 + rng.random::<f64>()) * cell - half,
                    (k as f64 + rng.random::<f64>()) * cell - half,
                );
                out.push(centre + v);
            }
        }
    }
    out
}

fn mean_norm(c: &Channel, pts: &[Point3<f64>], centre: &Point3<f64>, half: f64) -> f64 {
    if pts.is_empty() {
        return 0.0;
    }
    pts.iter()
        .map(|p| c.eval(p, centre, half).norm())
        .sum::<f64>()
        / pts.len() as f64
}

impl DistortionField {
    /// Draws a field from its configuration and a seed, normalised over the cube of edge
    /// `size_mm` centred at `centre_mm`.
    pub fn new(config: &FieldConfig, centre_mm: [f64; 3], size_mm: f64, seed: u64) -> Result<Self> {
        let family = parse_family(&config.family)?;
        let half = 0.5 * size_mm;
        let centre = Point3::from(centre_mm);
        let pts = cube_samples(&centre, half, 16, seed ^ 0x5EED_F1E1D);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let make = |target: f64, rng: &mut ChaCha8Rng| -> Channel {
            let mut total = Channel::default();
            let mut parts = Vec::new();
            if family.smooth && config.smooth.weight > 0.0 {
                let mut c = Channel::default();
                let n = config.smooth.degree;
                for i in 0..=n {
                    for j in 0..=(n - i) {
                        for k in 0..=(n - i - j) {
                            if i + j + k == 0 {
                                continue;
                            }
                            // Lower degrees dominate, as in measured Aurora fields.
                            let s = 1.0 / f64::from(i + j + k);
                            c.smooth.push(Monomial {
                                exponents: [i as u8, j as u8, k as u8],
                                coefficient: normal3(rng).map(|v| v * s),
                            });
                        }
                    }
                }
                parts.push((c, config.smooth.weight));
            }
            if family.bump && config.bump.weight > 0.0 && config.bump.count > 0 {
                let mut c = Channel::default();
                for _ in 0..config.bump.count {
                    let off = [0, 1, 2].map(|_| rng.random_range(-0.8..0.8) * half);
                    c.bumps.push(Bump {
                        centre_mm: [centre.x + off[0], centre.y + off[1], centre.z + off[2]],
                        sigma_mm: config.bump.sigma_mm,
                        amplitude: normal3(rng),
                    });
                }
                parts.push((c, config.bump.weight));
            }
            if family.ripple && config.ripple.weight > 0.0 && config.ripple.count > 0 {
                let mut c = Channel::default();
                let k = 2.0 * std::f64::consts::PI / config.ripple.wavelength_mm;
                for _ in 0..config.ripple.count {
                    let dir = Vector3::from(normal3(rng));
                    let dir = if dir.norm() > 1e-9 {
                        dir.normalize()
                    } else {
                        Vector3::x()
                    };
                    c.ripples.push(Ripple {
                        wavevector: (dir * k).into(),
                        phase: rng.random_range(0.0..std::f64::consts::TAU),
                        amplitude: normal3(rng),
                    });
                }
                parts.push((c, config.ripple.weight));
            }
            for (mut c, w) in parts {
                let m = mean_norm(&c, &pts, &centre, half);
                if m > 0.0 {
                    c.scale(w / m);
                }
                total.add(c);
            }
            let m = mean_norm(&total, &pts, &centre, half);
            if m > 0.0 {
                total.scale(target / m);
            }
            total
        };
        let position = make(config.position_mm, &mut rng);
        let rotation = make(config.orientation_deg.to_radians(), &mut rng);
        let axis = AxisTerm::new(&config.axis, &pts, &centre, half, seed);
        Ok(DistortionField {
            family: config.family.clone(),
            seed,
            config: config.clone(),
            centre_mm,
            half_size_mm: half,
            position,
            rotation,
            axis,
        })
    }

    /// The errors at a true position: `(e mm, r rad)`.
    pub fn eval(&self, p: &Point3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let c = Point3::from(self.centre_mm);
        (
            self.position.eval(p, &c, self.half_size_mm),
            self.rotation.eval(p, &c, self.half_size_mm),
        )
    }

    /// The orientation-dependent part alone at a true position and sensor axis `a = R·ẑ`:
    /// `(M(p)·a mm, N(p)·a rad)`; zero without `[field.axis]`.
    pub fn axis_part(&self, p: &Point3<f64>, a: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let Some(axis) = &self.axis else {
            return (Vector3::zeros(), Vector3::zeros());
        };
        let c = Point3::from(self.centre_mm);
        let h = self.half_size_mm;
        (
            eval_matrix(&axis.position, p, &c, h, a),
            eval_matrix(&axis.rotation, p, &c, h, a),
        )
    }

    /// The whole error at a true position and sensor axis `a = R·ẑ`: [`DistortionField::eval`]
    /// plus [`DistortionField::axis_part`].
    pub fn eval_with_axis(
        &self,
        p: &Point3<f64>,
        a: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let (e, r) = self.eval(p);
        let (ea, ra) = self.axis_part(p, a);
        (e + ea, r + ra)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(family: &str, seed: u64) -> DistortionField {
        let config = FieldConfig {
            family: family.into(),
            ..FieldConfig::default()
        };
        DistortionField::new(&config, [0.0, 0.0, -250.0], 200.0, seed).unwrap()
    }

    fn random_means(f: &DistortionField, n: usize) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let (mut e, mut r) = (0.0, 0.0);
        for _ in 0..n {
            let p = Point3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            let (a, b) = f.eval(&p);
            e += a.norm();
            r += b.norm();
        }
        (e / n as f64, (r / n as f64).to_degrees())
    }

    #[test]
    fn magnitudes_match_the_configuration() {
        for family in ["smooth", "bump", "ripple", "bump+ripple"] {
            for seed in [1, 7] {
                let f = field(family, seed);
                let (e, r) = random_means(&f, 20_000);
                assert!(
                    (e - 2.0).abs() < 0.2,
                    "{family} seed {seed}: mean |e| = {e}"
                );
                assert!(
                    (r - 0.6).abs() < 0.06,
                    "{family} seed {seed}: mean |r| = {r}°"
                );
            }
        }
    }

    #[test]
    fn families_have_their_parts() {
        let f = field("ripple", 3);
        assert!(!f.position.smooth.is_empty() && !f.position.ripples.is_empty());
        assert!(f.position.bumps.is_empty());
        let f = field("bump", 3);
        assert_eq!(f.position.bumps.len(), 2);
        let f = field("none", 3);
        let (e, r) = f.eval(&Point3::new(10.0, 20.0, -200.0));
        assert_eq!((e.norm(), r.norm()), (0.0, 0.0));
        assert!(parse_family("smooth+bumpy").is_err());
        assert_eq!(
            parse_family("bump+ripple").unwrap(),
            Family {
                smooth: true,
                bump: true,
                ripple: true
            }
        );
    }

    #[test]
    fn ripple_varies_on_its_wavelength() {
        // Half a wavelength along the wave vector flips the ripple part's sign.
        let mut config = FieldConfig {
            family: "ripple".into(),
            ..FieldConfig::default()
        };
        config.smooth.weight = 0.0;
        config.ripple.count = 1;
        let f = DistortionField::new(&config, [0.0, 0.0, -250.0], 200.0, 5).unwrap();
        let k = Vector3::from(f.position.ripples[0].wavevector);
        let p = Point3::new(3.0, -7.0, -240.0);
        let q = p + k * (std::f64::consts::PI / k.norm_squared());
        let (a, _) = f.eval(&p);
        let (b, _) = f.eval(&q);
        assert!((a + b).norm() < 1e-9 * (1.0 + a.norm()), "{a} vs {b}");
    }

    #[test]
    fn deterministic_and_serialisable() {
        let a = field("bump+ripple", 11);
        let b = field("bump+ripple", 11);
        assert_eq!(a, b);
        assert_ne!(a, field("bump+ripple", 12));
        let json = serde_json::to_string(&a).unwrap();
        let back: DistortionField = serde_json::from_str(&json).unwrap();
        let p = Point3::new(-50.0, 40.0, -300.0);
        let (e1, r1) = a.eval(&p);
        let (e2, r2) = back.eval(&p);
        assert!((e1 - e2).norm() < 1e-12 && (r1 - r2).norm() < 1e-15);
    }

    fn axis_field(position_mm: f64, orientation_deg: f64, seed: u64) -> DistortionField {
        let mut config = FieldConfig::default();
        config.axis.position_mm = position_mm;
        config.axis.orientation_deg = orientation_deg;
        DistortionField::new(&config, [0.0, 0.0, -250.0], 200.0, seed).unwrap()
    }

    #[test]
    fn axis_term_is_off_at_strength_zero() {
        let off = field("smooth", 4);
        assert!(off.axis.is_none());
        let json = serde_json::to_string(&off).unwrap();
        assert!(!json.contains("axis"), "{json}");
        let p = Point3::new(30.0, -60.0, -200.0);
        for a in [Vector3::z(), Vector3::x(), Vector3::new(0.6, 0.0, 0.8)] {
            assert_eq!(off.eval_with_axis(&p, &a), off.eval(&p));
        }
        // Switching it on leaves the position-only part as it was.
        let on = axis_field(0.9, 0.3, 4);
        assert_eq!((&on.position, &on.rotation), (&off.position, &off.rotation));
        assert_ne!(on.eval_with_axis(&p, &Vector3::x()), on.eval(&p));
        let back: DistortionField =
            serde_json::from_str(&serde_json::to_string(&on).unwrap()).unwrap();
        assert_eq!(back, on);
    }

    /// `a0` tilted by `angle` about the unit `w ⟂ a0`.
    fn tilt(a0: &Vector3<f64>, w: &Vector3<f64>, angle: f64) -> Vector3<f64> {
        a0 * angle.cos() + w * angle.sin()
    }

    #[test]
    fn axis_term_has_the_stated_size_at_35_degrees() {
        for seed in [1, 9] {
            let f = axis_field(0.9, 0.3, seed);
            let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
            let (mut de, mut dr, n) = (0.0, 0.0, 20_000);
            for _ in 0..n {
                let p = Point3::new(
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-100.0..100.0),
                    rng.random_range(-350.0..-150.0),
                );
                let a0 = Vector3::from(normal3(&mut rng)).normalize();
                let w = a0.cross(&Vector3::from(normal3(&mut rng))).normalize();
                let th = 35f64.to_radians();
                let (e1, r1) = f.eval_with_axis(&p, &tilt(&a0, &w, th));
                let (e2, r2) = f.eval_with_axis(&p, &tilt(&a0, &w, -th));
                de += (e1 - e2).norm();
                dr += (r1 - r2).norm();
            }
            let chord = 2.0 * 35f64.to_radians().sin();
            let (de, dr) = (de / f64::from(n), (dr / f64::from(n)).to_degrees());
            // From -35° to +35°: about 1 mm and 0.34°.
            assert!(
                (de / (0.9 * chord) - 1.0).abs() < 0.1,
                "seed {seed}: {de} mm"
            );
            assert!((dr / (0.3 * chord) - 1.0).abs() < 0.1, "seed {seed}: {dr}°");
        }
    }

    #[test]
    fn axis_term_is_continuous() {
        let f = axis_field(0.9, 0.3, 2);
        let p = Point3::new(12.0, -40.0, -280.0);
        let a = Vector3::new(0.3, -0.2, 0.93).normalize();
        let (e0, r0) = f.eval_with_axis(&p, &a);
        let mut last = f64::INFINITY;
        for step in [1e-2, 1e-4, 1e-6] {
            let q = p + Vector3::new(1.0, -1.0, 0.5) * step;
            let b = (a + Vector3::new(-0.2, 0.4, 0.1) * step).normalize();
            let (e, r) = f.eval_with_axis(&q, &b);
            let d = (e - e0).norm() + (r - r0).norm();
            assert!(d < 10.0 * step, "step {step}: {d}");
            assert!(d < last);
            last = d;
        }
    }
}
