//! Test-only synthetic data: random `F_A`, `F_B`, sensor poses in a 200 mm cube around
//! (0, 0, −250) mm with rotations of ±40°, and Gaussian tracker noise. (emcal-sim is the real
//! simulator; math must not depend on it.)

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::PosePair;
use crate::Pose;

/// Per-axis Gaussian noise: position in mm, rotation in degrees (as a rotation vector).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Noise {
    pub em_mm: f64,
    pub em_deg: f64,
    pub ot_mm: f64,
    pub ot_deg: f64,
}

impl Noise {
    pub(crate) fn none() -> Self {
        Noise {
            em_mm: 0.0,
            em_deg: 0.0,
            ot_mm: 0.0,
            ot_deg: 0.0,
        }
    }
}

impl Default for Noise {
    fn default() -> Self {
        Noise {
            em_mm: 0.06,
            em_deg: 0.02,
            ot_mm: 0.03,
            ot_deg: 0.01,
        }
    }
}

/// Generated data with its truth.
pub(crate) struct Generated {
    pub f_a: Pose,
    pub f_b: Pose,
    pub pairs: Vec<PosePair>,
    /// True (noise-free) EM sensor poses in `G`.
    pub truth_em: Vec<Pose>,
}

pub(crate) fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    let n = Normal::new(0.0, 1.0).unwrap();
    let q = nalgebra::Quaternion::new(n.sample(rng), n.sample(rng), n.sample(rng), n.sample(rng));
    UnitQuaternion::new_normalize(q)
}

pub(crate) fn random_f_a_f_b(rng: &mut ChaCha8Rng) -> (Pose, Pose) {
    let f_a = Pose::from_parts(
        Vector3::new(
            rng.random_range(-500.0..500.0),
            rng.random_range(-500.0..500.0),
            rng.random_range(-2000.0..-500.0),
        )
        .into(),
        random_rotation(rng),
    );
    let f_b = Pose::from_parts(
        Vector3::new(
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
            rng.random_range(-60.0..60.0),
        )
        .into(),
        random_rotation(rng),
    );
    (f_a, f_b)
}

/// Applies noise to a pose: `p + N(σ_p)`, `R · exp(N(σ_r))`.
pub(crate) fn perturb(pose: &Pose, mm: f64, deg: f64, rng: &mut ChaCha8Rng) -> Pose {
    if mm == 0.0 && deg == 0.0 {
        return *pose;
    }
    let np = Normal::new(0.0, mm).unwrap();
    let nr = Normal::new(0.0, deg.to_radians()).unwrap();
    let dp = Vector3::new(np.sample(rng), np.sample(rng), np.sample(rng));
    let dr = Vector3::new(nr.sample(rng), nr.sample(rng), nr.sample(rng));
    Pose::from_parts(
        (pose.translation.vector + dp).into(),
        pose.rotation * UnitQuaternion::from_scaled_axis(dr),
    )
}

/// The reference pose of a true sensor pose: `F_OT = F_A · F_m · F_B⁻¹` \[1\].
pub(crate) fn reference_of(f_a: &Pose, f_b: &Pose, em: &Pose) -> Pose {
    f_a * em * f_b.inverse()
}

fn build(
    truth_em: Vec<Pose>,
    f_a: Pose,
    f_b: Pose,
    noise: Noise,
    rng: &mut ChaCha8Rng,
) -> Generated {
    let pairs = truth_em
        .iter()
        .map(|em| {
            let reference = reference_of(&f_a, &f_b, em);
            PosePair {
                em: perturb(em, noise.em_mm, noise.em_deg, rng),
                reference: perturb(&reference, noise.ot_mm, noise.ot_deg, rng),
            }
        })
        .collect();
    Generated {
        f_a,
        f_b,
        pairs,
        truth_em,
    }
}

/// `n` random static poses with the given noise.
pub(crate) fn generate(n: usize, seed: u64, noise: Noise) -> Generated {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (f_a, f_b) = random_f_a_f_b(&mut rng);
    let base = random_rotation(&mut rng);
    let lim = 40f64.to_radians();
    let truth_em = (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            let r = Vector3::new(
                rng.random_range(-lim..lim),
                rng.random_range(-lim..lim),
                rng.random_range(-lim..lim),
            );
            Pose::from_parts(p.into(), base * UnitQuaternion::from_scaled_axis(r))
        })
        .collect();
    build(truth_em, f_a, f_b, noise, &mut rng)
}

/// Poses rotating about one fixed axis only (plus translation), with default noise.
pub(crate) fn generate_single_axis(n: usize, seed: u64) -> Generated {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (f_a, f_b) = random_f_a_f_b(&mut rng);
    let base = random_rotation(&mut rng);
    let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
    let truth_em = (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            let angle = rng.random_range(-1.0..1.0);
            Pose::from_parts(
                p.into(),
                base * UnitQuaternion::from_scaled_axis(axis * angle),
            )
        })
        .collect();
    build(truth_em, f_a, f_b, Noise::default(), &mut rng)
}

/// Poses that translate but keep one orientation, with default noise.
pub(crate) fn generate_translation_only(n: usize, seed: u64) -> Generated {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (f_a, f_b) = random_f_a_f_b(&mut rng);
    let base = random_rotation(&mut rng);
    let truth_em = (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-350.0..-150.0),
            );
            Pose::from_parts(p.into(), base)
        })
        .collect();
    build(truth_em, f_a, f_b, Noise::default(), &mut rng)
}

/// Replaces a fraction of the EM poses by glitches (`mm` position jump and `deg` rotation about a
/// random axis); returns the indices hit, in increasing order.
pub(crate) fn add_glitches(
    pairs: &mut [PosePair],
    fraction: f64,
    mm: f64,
    deg: f64,
    seed: u64,
) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let count = (fraction * pairs.len() as f64).round() as usize;
    let mut hit: Vec<usize> = Vec::new();
    while hit.len() < count {
        let k = rng.random_range(0..pairs.len());
        if !hit.contains(&k) {
            hit.push(k);
        }
    }
    hit.sort_unstable();
    for &k in &hit {
        let dir = random_rotation(&mut rng) * Vector3::x();
        let axis = random_rotation(&mut rng) * Vector3::z();
        let em = &mut pairs[k].em;
        *em = Pose::from_parts(
            (em.translation.vector + dir * mm).into(),
            em.rotation * UnitQuaternion::from_scaled_axis(axis * deg.to_radians()),
        );
    }
    hit
}
