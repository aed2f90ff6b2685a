//! Registration of the EM tracker to the optical reference: the unknown `F_A` (field generator `G`
//! into reference `W`) and `F_B` (sensor `S` into marker body `B`) of `F_A · F_m(k) = F_OT(k) · F_B`
//! (`method.md` \[1\]).
//!
//! The steps follow `method.md` "Registration":
//! 1. relative motions \[2-4\], taken against several *anchor* samples spread over the recording
//!    (not only sample 0): a single anchor that happens to be a glitch or sits at one end of the
//!    motion spoils every motion, while eight anchors give every sample several partners and leave
//!    the initial estimate dominated by good data;
//! 2. the initial rotation `R_A` from the weighted rotation axes \[6-12\] with Horn's method, skipping
//!    motions whose angle is too small to carry an axis;
//! 3. iterative linearised least squares for `R_A`, `p_A` \[13-15\] (scaled normal equations);
//! 4. `F_B` by Horn from points \[16-19\];
//! 5. beyond the paper: a joint Levenberg-Marquardt refinement of `F_A` and `F_B` (12 parameters)
//!    on the position residual \[30\] plus the orientation residual `log(R*ᵀ R_m)`, with a robust loss
//!    (Cauchy or Huber, scale from the median residual) applied by iteratively reweighted least
//!    squares, so that glitches do not pull the result.
//!
//! Motion that cannot determine the transforms is refused with a message naming what is missing
//! (too few poses, too little rotation, rotation about a single axis).
//!
//! A 5DOF sensor ([`SensorKind::FiveDof`], [`RegistrationOptions::sensor`]) reports its position
//! and coil axis `R·ẑ`, not its roll: its registration is in [`five_dof`] (another first estimate;
//! the same refinement, with the orientation residual reduced to the axis), and `F_B`'s roll about
//! the sensor's axis, which no data can determine, is fixed by the convention of
//! [`five_dof::axis_convention`].

use nalgebra::{Matrix3, Point3, SMatrix, SVector, UnitQuaternion, Vector3};
use rayon::prelude::*;

use crate::horn::{horn, horn_rotation_of_sums};
use crate::{Error, Pose, Result};

pub mod five_dof;
#[cfg(test)]
pub(crate) mod testgen;

/// What an EM sensor measures of its rotation (issue 9 §2).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
pub enum SensorKind {
    /// Position and the full rotation.
    #[default]
    #[serde(rename = "6dof")]
    SixDof,
    /// Position and coil axis `R·ẑ`; the roll it reports about that axis is arbitrary.
    #[serde(rename = "5dof")]
    FiveDof,
}

impl SensorKind {
    /// `"6dof"` or `"5dof"` (the spelling of `--em-tool 0A:5dof` and of the calibration file).
    pub fn as_str(self) -> &'static str {
        match self {
            SensorKind::SixDof => "6dof",
            SensorKind::FiveDof => "5dof",
        }
    }
}

impl std::fmt::Display for SensorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for SensorKind {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<SensorKind, String> {
        match s.to_ascii_lowercase().as_str() {
            "6dof" => Ok(SensorKind::SixDof),
            "5dof" => Ok(SensorKind::FiveDof),
            _ => Err(format!("unknown sensor kind {s:?} (6dof or 5dof)")),
        }
    }
}

/// One sample `k`: the EM sensor pose `F_m(k)` (sensor `S` in `G`) and the reference pose
/// `F_OT(k)` (body `B` in `W`) of the same physical instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PosePair {
    /// `F_m(k)`: EM sensor in field-generator coordinates.
    pub em: Pose,
    /// `F_OT(k)`: reference marker body in reference coordinates.
    pub reference: Pose,
}

/// The robust loss of the joint refinement, on residuals normalised by the robust scale (the median
/// residual norm, so that a typical good sample has `z ≈ 1`).
#[derive(Clone, Copy, Debug, PartialEq)]
#[non_exhaustive]
pub enum RobustLoss {
    /// Plain least squares.
    None,
    /// Huber: weight 1 up to `k`, then `k / z`.
    Huber {
        /// Threshold in units of the scale.
        k: f64,
    },
    /// Cauchy (Lorentzian): weight `1 / (1 + (z / c)²)`.
    Cauchy {
        /// Width in units of the scale.
        c: f64,
    },
}

impl RobustLoss {
    /// The IRLS weight of a normalised residual `z >= 0`.
    pub fn weight(&self, z: f64) -> f64 {
        match *self {
            RobustLoss::None => 1.0,
            RobustLoss::Huber { k } => {
                if z <= k {
                    1.0
                } else {
                    k / z
                }
            }
            RobustLoss::Cauchy { c } => 1.0 / (1.0 + (z / c) * (z / c)),
        }
    }
}

/// Options of [`register`]. `Default` gives the values documented on each field.
#[derive(Clone, Debug, PartialEq)]
pub struct RegistrationOptions {
    /// Stop the iteration \[14-15\] and the refinement when the rotation update falls below this
    /// (radians; translation updates are compared with `100 · eps` mm). 1e-10.
    pub eps: f64,
    /// Most iterations of \[14-15\]. 100.
    pub max_iter: usize,
    /// Joint Levenberg-Marquardt refinement of `F_A`, `F_B` (step 5). true.
    pub refine: bool,
    /// Most Levenberg-Marquardt iterations per robust round. 50.
    pub lm_max_iter: usize,
    /// Robust loss of the refinement. Cauchy with c = 4.
    pub robust: RobustLoss,
    /// Most reweighting rounds of the robust refinement. 8.
    pub robust_rounds: usize,
    /// Weight of the orientation residual in mm per radian; `None` (default) balances it against the
    /// position residual by their robust scales (clamped to 1..10⁴ mm/rad).
    pub orientation_weight_mm_per_rad: Option<f64>,
    /// The constant `r` of the axis weights \[10-11\]. 1000.
    pub r: f64,
    /// Relative motions with a smaller rotation angle carry no axis information and are skipped in
    /// \[12\] (degrees). 2.
    pub min_angle_deg: f64,
    /// Refuse when no relative rotation reaches this angle (degrees). 5.
    pub min_total_rotation_deg: f64,
    /// Refuse when the rotation axes spread less than this about their mean line (degrees). 2.
    pub min_axis_spread_deg: f64,
    /// Refuse fewer pose pairs than this (at least 3 are always needed). 6.
    pub min_poses: usize,
    /// Number of anchor samples for the relative motions \[2-4\]. 8.
    pub anchors: usize,
    /// What the EM sensor measures: a 5DOF sensor's reported roll is ignored ([`five_dof`]).
    /// 6DOF.
    pub sensor: SensorKind,
    /// Hold `F_A` in the refinement (set by [`register_f_b`]).
    hold_f_a: bool,
}

impl Default for RegistrationOptions {
    fn default() -> Self {
        RegistrationOptions {
            eps: 1e-10,
            max_iter: 100,
            refine: true,
            lm_max_iter: 50,
            robust: RobustLoss::Cauchy { c: 4.0 },
            robust_rounds: 8,
            orientation_weight_mm_per_rad: None,
            r: 1000.0,
            min_angle_deg: 2.0,
            min_total_rotation_deg: 5.0,
            min_axis_spread_deg: 2.0,
            min_poses: 6,
            anchors: 8,
            sensor: SensorKind::SixDof,
            hold_f_a: false,
        }
    }
}

impl RegistrationOptions {
    /// Sets [`eps`](Self::eps).
    pub fn with_eps(mut self, eps: f64) -> Self {
        self.eps = eps;
        self
    }
    /// Sets [`max_iter`](Self::max_iter).
    pub fn with_max_iter(mut self, max_iter: usize) -> Self {
        self.max_iter = max_iter;
        self
    }
    /// Sets [`refine`](Self::refine).
    pub fn with_refine(mut self, refine: bool) -> Self {
        self.refine = refine;
        self
    }
    /// Sets [`lm_max_iter`](Self::lm_max_iter).
    pub fn with_lm_max_iter(mut self, lm_max_iter: usize) -> Self {
        self.lm_max_iter = lm_max_iter;
        self
    }
    /// Sets [`robust`](Self::robust).
    pub fn with_robust(mut self, robust: RobustLoss) -> Self {
        self.robust = robust;
        self
    }
    /// Sets [`robust_rounds`](Self::robust_rounds).
    pub fn with_robust_rounds(mut self, rounds: usize) -> Self {
        self.robust_rounds = rounds;
        self
    }
    /// Sets [`orientation_weight_mm_per_rad`](Self::orientation_weight_mm_per_rad).
    pub fn with_orientation_weight_mm_per_rad(mut self, weight: Option<f64>) -> Self {
        self.orientation_weight_mm_per_rad = weight;
        self
    }
    /// Sets the constant [`r`](Self::r) of \[10-11\].
    pub fn with_r(mut self, r: f64) -> Self {
        self.r = r;
        self
    }
    /// Sets [`min_angle_deg`](Self::min_angle_deg).
    pub fn with_min_angle_deg(mut self, deg: f64) -> Self {
        self.min_angle_deg = deg;
        self
    }
    /// Sets [`min_total_rotation_deg`](Self::min_total_rotation_deg).
    pub fn with_min_total_rotation_deg(mut self, deg: f64) -> Self {
        self.min_total_rotation_deg = deg;
        self
    }
    /// Sets [`min_axis_spread_deg`](Self::min_axis_spread_deg).
    pub fn with_min_axis_spread_deg(mut self, deg: f64) -> Self {
        self.min_axis_spread_deg = deg;
        self
    }
    /// Sets [`min_poses`](Self::min_poses).
    pub fn with_min_poses(mut self, n: usize) -> Self {
        self.min_poses = n;
        self
    }
    /// Sets [`anchors`](Self::anchors).
    pub fn with_anchors(mut self, anchors: usize) -> Self {
        self.anchors = anchors;
        self
    }
    /// Sets [`sensor`](Self::sensor).
    pub fn with_sensor(mut self, sensor: SensorKind) -> Self {
        self.sensor = sensor;
        self
    }

    fn validate(&self) -> Result<()> {
        let checks: [(&'static str, f64, bool); 7] = [
            ("eps", self.eps, self.eps > 0.0),
            ("r", self.r, self.r >= 0.0),
            (
                "min_angle_deg",
                self.min_angle_deg,
                self.min_angle_deg > 0.0,
            ),
            (
                "min_total_rotation_deg",
                self.min_total_rotation_deg,
                self.min_total_rotation_deg >= 0.0,
            ),
            (
                "min_axis_spread_deg",
                self.min_axis_spread_deg,
                self.min_axis_spread_deg >= 0.0,
            ),
            ("anchors", self.anchors as f64, self.anchors >= 1),
            (
                "orientation_weight_mm_per_rad",
                self.orientation_weight_mm_per_rad.unwrap_or(1.0),
                self.orientation_weight_mm_per_rad.is_none_or(|w| w > 0.0),
            ),
        ];
        for (what, value, ok) in checks {
            if !ok || !value.is_finite() {
                return Err(Error::BadOption { what, value });
            }
        }
        match self.robust {
            RobustLoss::Huber { k: v } | RobustLoss::Cauchy { c: v } if v.is_nan() || v <= 0.0 => {
                Err(Error::BadOption {
                    what: "robust loss constant",
                    value: v,
                })
            }
            _ => Ok(()),
        }
    }
}

/// Position residual statistics in field-generator coordinates `G` (`method.md` \[30-31\]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ResidualStats {
    /// Mean of `|E_R,x|`, `|E_R,y|`, `|E_R,z|` (mm) \[31\].
    pub mean_abs_mm: [f64; 3],
    /// Root mean square of `|E_R|` (mm).
    pub rms_mm: f64,
    /// Largest `|E_R|` (mm).
    pub max_mm: f64,
    /// Number of samples.
    pub n: usize,
}

/// The result of [`register`].
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    /// `F_A`: field generator `G` into reference coordinates `W`.
    pub f_a: Pose,
    /// `F_B`: EM sensor `S` into the reference marker body `B`.
    pub f_b: Pose,
    /// Position residual \[30-31\] over all samples (unweighted).
    pub residual: ResidualStats,
    /// Mean orientation residual `|log(R*ᵀ R_m)|` over all samples (degrees).
    pub orientation_residual_deg: f64,
    /// Iterations of the linearised least squares \[14-15\].
    pub initial_iterations: usize,
    /// Levenberg-Marquardt iterations of the joint refinement, over all robust rounds.
    pub refine_iterations: usize,
    /// Robust reweighting rounds run.
    pub robust_rounds: usize,
    /// Final robust weight of every sample, in input order (1 = full inlier, near 0 = rejected;
    /// all 1 without refinement or with [`RobustLoss::None`]).
    pub weights: Vec<f64>,
    /// Robust-weighted RMS of the position residual (mm); the objective of the latency search.
    pub weighted_rms_mm: f64,
    /// Relative motions used for the initial rotation \[12\].
    pub motions_used: usize,
    /// The sensor kind registered: for [`SensorKind::FiveDof`] the orientation residuals are those
    /// of the axis alone and `F_B`'s roll is the convention's ([`Registration::f_b_roll_observable`]).
    pub sensor: SensorKind,
}

impl Registration {
    /// Whether `F_B`'s rotation about the sensor's axis was determined by the data: false for a
    /// 5DOF sensor, whose `F_B` roll is fixed by [`five_dof::axis_convention`].
    pub fn f_b_roll_observable(&self) -> bool {
        self.sensor == SensorKind::SixDof
    }
}

/// The true sensor pose of a reference pose: `F* = F_A⁻¹ · F_OT · F_B`  \[35\].
pub fn truth_pose(f_a: &Pose, f_b: &Pose, reference: &Pose) -> Pose {
    f_a.inverse() * reference * f_b
}

/// The position residual `E_R(k) = p_m(k) − (F_A⁻¹ · F_OT(k) · F_B) · 0` in `G`  \[30\].
pub fn position_residual(f_a: &Pose, f_b: &Pose, pair: &PosePair) -> Vector3<f64> {
    pair.em.translation.vector - truth_pose(f_a, f_b, &pair.reference).translation.vector
}

/// Residual statistics \[30-31\] of a registration on some pairs. Empty input gives `n = 0` and zeros.
pub fn residual_stats(f_a: &Pose, f_b: &Pose, pairs: &[PosePair]) -> ResidualStats {
    let f_a_inv = f_a.inverse();
    let mut sums = StatSums::default();
    for pair in pairs {
        sums.add(
            &(pair.em.translation.vector - (f_a_inv * pair.reference * f_b).translation.vector),
        );
    }
    sums.stats(pairs.len())
}

/// The running sums of [`ResidualStats`] over position residuals.
#[derive(Default)]
struct StatSums {
    sum_abs: Vector3<f64>,
    sum_sq: f64,
    max: f64,
}

impl StatSums {
    /// Adds one position residual.
    fn add(&mut self, e: &Vector3<f64>) {
        self.sum_abs += e.abs();
        self.sum_sq += e.norm_squared();
        self.max = self.max.max(e.norm());
    }

    /// The statistics of `n` residuals added.
    fn stats(&self, n: usize) -> ResidualStats {
        let d = n.max(1) as f64;
        ResidualStats {
            mean_abs_mm: [self.sum_abs.x / d, self.sum_abs.y / d, self.sum_abs.z / d],
            rms_mm: (self.sum_sq / d).sqrt(),
            max_mm: self.max,
            n,
        }
    }
}

/// The residual statistics of a registration not yet [`finish`]ed (which fills them).
fn unfinished_stats(n: usize) -> ResidualStats {
    StatSums::default().stats(n)
}

/// Registers the EM tracker to the reference: estimates `F_A` and `F_B` from pose pairs
/// (`method.md` "Registration", steps 1-5; see the module documentation).
///
/// Errors: [`Error::TooFewPoses`], [`Error::TooLittleRotation`], [`Error::SingleAxisRotation`],
/// [`Error::NonFinite`], [`Error::BadOption`], and [`Error::Degenerate`] if a closed-form step
/// still finds the data degenerate.
pub fn register(pairs: &[PosePair], options: &RegistrationOptions) -> Result<Registration> {
    check_pairs(pairs, options)?;
    if options.sensor == SensorKind::FiveDof {
        return five_dof::register(pairs, options);
    }
    let (r_a0, motions_used, sums) = motion_sums(pairs, options)?;
    let (f_a, initial_iterations) = iterate_rotation_translation(&sums, r_a0, options)?;
    let f_b = solve_f_b(pairs, &f_a, None)?;
    let mut reg = Registration {
        f_a,
        f_b,
        residual: unfinished_stats(pairs.len()),
        orientation_residual_deg: 0.0,
        initial_iterations,
        refine_iterations: 0,
        robust_rounds: 0,
        weights: vec![1.0; pairs.len()],
        weighted_rms_mm: 0.0,
        motions_used,
        sensor: SensorKind::SixDof,
    };
    if options.refine {
        refine(pairs, &mut reg, options);
    }
    Ok(finish(pairs, reg))
}

/// Registers a further sensor of the same calibration body (issue 9 §3) with `F_A` known (from the
/// first sensor's registration): its `F_B` alone, by a closed form (Horn from points \[16-19\] for a
/// 6DOF sensor, [`five_dof::f_b_given_f_a`] for a 5DOF one), then the robust refinement with `F_A`
/// held. Errors: [`Error::TooFewPoses`], [`Error::NonFinite`], [`Error::BadOption`],
/// [`Error::Degenerate`].
pub fn register_f_b(
    pairs: &[PosePair],
    f_a: &Pose,
    options: &RegistrationOptions,
) -> Result<Registration> {
    check_pairs(pairs, options)?;
    let f_b = match options.sensor {
        SensorKind::SixDof => solve_f_b(pairs, f_a, None)?,
        SensorKind::FiveDof => five_dof::f_b_given_f_a(pairs, f_a)?,
    };
    let mut held = options.clone();
    held.hold_f_a = true;
    let mut reg = checked_start(pairs, f_a, &f_b, &held)?;
    if options.refine {
        refine(pairs, &mut reg, &held);
    }
    Ok(finish(pairs, reg))
}

/// The input checks of [`register`] and [`register_f_b`]: the options, enough and finite pairs.
fn check_pairs(pairs: &[PosePair], options: &RegistrationOptions) -> Result<()> {
    options.validate()?;
    let need = options.min_poses.max(3);
    if pairs.len() < need {
        return Err(Error::TooFewPoses {
            need,
            got: pairs.len(),
        });
    }
    if pairs
        .iter()
        .any(|p| !pose_is_finite(&p.em) || !pose_is_finite(&p.reference))
    {
        return Err(Error::NonFinite { what: "pose pairs" });
    }
    Ok(())
}

/// Refines a known registration (`f_a`, `f_b`, e.g. from a neighbouring latency candidate or an
/// earlier fit) by the joint robust Levenberg-Marquardt step alone, skipping the closed-form steps
/// 1-4: fast, but it converges only from a start near the solution. The motion checks of
/// [`register`] are not repeated. Errors: [`Error::TooFewPoses`] (fewer than 3),
/// [`Error::NonFinite`], [`Error::BadOption`].
pub fn refine_registration(
    pairs: &[PosePair],
    f_a: &Pose,
    f_b: &Pose,
    options: &RegistrationOptions,
) -> Result<Registration> {
    let mut reg = checked_start(pairs, f_a, f_b, options)?;
    refine(pairs, &mut reg, options);
    Ok(finish(pairs, reg))
}

/// The checks of a refinement from a known start, and the start as a registration.
fn checked_start(
    pairs: &[PosePair],
    f_a: &Pose,
    f_b: &Pose,
    options: &RegistrationOptions,
) -> Result<Registration> {
    options.validate()?;
    if pairs.len() < 3 {
        return Err(Error::TooFewPoses {
            need: 3,
            got: pairs.len(),
        });
    }
    if pairs
        .iter()
        .any(|p| !pose_is_finite(&p.em) || !pose_is_finite(&p.reference))
        || !pose_is_finite(f_a)
        || !pose_is_finite(f_b)
    {
        return Err(Error::NonFinite { what: "pose pairs" });
    }
    Ok(Registration {
        f_a: *f_a,
        f_b: *f_b,
        residual: unfinished_stats(pairs.len()),
        orientation_residual_deg: 0.0,
        initial_iterations: 0,
        refine_iterations: 0,
        robust_rounds: 0,
        weights: vec![1.0; pairs.len()],
        weighted_rms_mm: 0.0,
        motions_used: 0,
        sensor: options.sensor,
    })
}

/// The combined residual `d_k = √(|e_p(k)|² + (w·|e_r(k)|)²)` (mm) of every pair: position residual
/// \[30\] and orientation residual `log(R*ᵀ R_m)` weighted by `w = mm_per_rad`.
pub(crate) fn combined_residuals(
    f_a: &Pose,
    f_b: &Pose,
    pairs: &[PosePair],
    mm_per_rad: f64,
    sensor: SensorKind,
) -> Vec<f64> {
    combined_of(&residual_squares(f_a, f_b, pairs, sensor), mm_per_rad)
}

/// [`combined_residuals`] from the pairs' [`residual_squares`].
fn combined_of(squares: &[[f64; 2]], mm_per_rad: f64) -> Vec<f64> {
    squares
        .iter()
        .map(|s| (s[0] + mm_per_rad * mm_per_rad * s[1]).sqrt())
        .collect()
}

/// `[|e_p|², |e_r|²]` of every pair (position and orientation residuals of [`residuals_inv`]):
/// one pass gives the robust weights or the combined residuals and the cost at the same solution.
fn residual_squares(
    f_a: &Pose,
    f_b: &Pose,
    pairs: &[PosePair],
    sensor: SensorKind,
) -> Vec<[f64; 2]> {
    let f_a_inv = f_a.inverse();
    pairs
        .iter()
        .map(|pair| {
            let (ep, er) = residuals_inv(&f_a_inv, f_b, pair, sensor);
            [ep.norm_squared(), er.norm_squared()]
        })
        .collect()
}

/// Medians of the position residual norm (mm) and of the orientation residual norm (rad) of a
/// registration on some pairs (0 for empty input).
pub(crate) fn median_residuals(
    f_a: &Pose,
    f_b: &Pose,
    pairs: &[PosePair],
    sensor: SensorKind,
) -> (f64, f64) {
    let f_a_inv = f_a.inverse();
    let (mut np, mut nr): (Vec<f64>, Vec<f64>) = pairs
        .iter()
        .map(|pair| {
            let (ep, er) = residuals_inv(&f_a_inv, f_b, pair, sensor);
            (ep.norm(), er.norm())
        })
        .unzip();
    (median(&mut np), median(&mut nr))
}

/// The Huber cost of one combined residual `d` with threshold `delta`: `d²` up to `delta`, then
/// `2·delta·d − delta²` (convex, continuous slope).
pub(crate) fn huber_cost(d: f64, delta: f64) -> f64 {
    if d <= delta {
        d * d
    } else {
        2.0 * delta * d - delta * delta
    }
}

/// Minimises the fixed-scale Huber cost `(1/N) Σ huber_cost(d_k, delta_mm)` of the combined residuals
/// ([`combined_residuals`] with `mm_per_rad`) over `F_A`, `F_B`, from a start near the solution, by
/// Levenberg-Marquardt reweighted at every linearisation ([`Weighting::Huber`]: weights
/// `min(1, delta/d_k)`, at most `options.lm_max_iter` iterations). Unlike the refinement of
/// [`register`], the scale is fixed, so the cost is one function of the data for every call: the
/// latency search compares it across candidates. Returns the registration (with the Huber weights)
/// and the cost at it.
pub(crate) fn refine_huber(
    pairs: &[PosePair],
    f_a: &Pose,
    f_b: &Pose,
    mm_per_rad: f64,
    delta_mm: f64,
    options: &RegistrationOptions,
) -> Result<(Registration, f64)> {
    let mut reg = checked_start(pairs, f_a, f_b, options)?;
    if !(mm_per_rad.is_finite() && mm_per_rad > 0.0 && delta_mm.is_finite() && delta_mm > 0.0) {
        return Err(Error::BadOption {
            what: "Huber scale (mm_per_rad, delta_mm)",
            value: mm_per_rad.min(delta_mm),
        });
    }
    let mut squares = residual_squares(&reg.f_a, &reg.f_b, pairs, reg.sensor);
    let mut weights = vec![1.0; pairs.len()];
    let huber = Weighting::Huber { delta: delta_mm };
    let (sp, sr) = (1.0, 1.0 / mm_per_rad);
    reg.robust_rounds = 1;
    reg.refine_iterations = levenberg_marquardt(
        pairs,
        &mut reg,
        &mut weights,
        sp,
        sr,
        huber,
        &mut squares,
        options,
    );
    // The weights and the cost at the solution (from the residual squares the solver left there).
    huber.reweigh(&squares, sp, sr, &mut weights);
    let n = pairs.len().max(1) as f64;
    let cost = huber_of(&squares, sp, sr, delta_mm) / n;
    reg.weights = weights;
    Ok((finish(pairs, reg), cost))
}

/// Fills the residual figures of a registration.
fn finish(pairs: &[PosePair], mut reg: Registration) -> Registration {
    if reg.sensor == SensorKind::FiveDof {
        reg.f_b = five_dof::axis_convention(&reg.f_b);
    }
    let mut stats = StatSums::default();
    let mut sum_rot = 0.0;
    let mut sum_w = 0.0;
    let mut sum_wsq = 0.0;
    let f_a_inv = reg.f_a.inverse();
    for (pair, &w) in pairs.iter().zip(&reg.weights) {
        let (ep, er) = residuals_inv(&f_a_inv, &reg.f_b, pair, reg.sensor);
        stats.add(&ep);
        sum_rot += er.norm();
        sum_w += w;
        sum_wsq += w * ep.norm_squared();
    }
    reg.residual = stats.stats(pairs.len());
    reg.orientation_residual_deg = (sum_rot / pairs.len() as f64).to_degrees();
    reg.weighted_rms_mm = if sum_w > 0.0 {
        (sum_wsq / sum_w).sqrt()
    } else {
        reg.residual.rms_mm
    };
    reg
}

fn pose_is_finite(p: &Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite())
        && p.rotation.coords.iter().all(|v| v.is_finite())
}

/// A relative motion pair (`F_C`, `F_D`) of \[2-4\].
struct Motion {
    c: Pose,
    d: Pose,
}

/// Relative motions against `anchors` samples spread evenly over the recording \[2-4\]:
/// `F_C = F_m(k) · F_m(a)⁻¹`, `F_D = F_OT(k) · F_OT(a)⁻¹` for every anchor `a` and sample `k ≠ a`,
/// made as they are consumed (`anchors · N` motions are never stored: at 120 000 frames and eight
/// anchors they and their fixed matrices took 280 MB).
fn relative_motions(pairs: &[PosePair], anchors: usize) -> impl Iterator<Item = Motion> + '_ {
    let n = pairs.len();
    let anchors = anchors.clamp(1, n.max(1));
    (0..anchors)
        .filter_map(move |i| {
            let a = (2 * i + 1) * n / (2 * anchors);
            let anchor = pairs.get(a)?;
            Some((a, anchor.em.inverse(), anchor.reference.inverse()))
        })
        .flat_map(move |(a, m_inv, ot_inv)| {
            pairs
                .iter()
                .enumerate()
                .filter(move |(k, _)| *k != a)
                .map(move |(_, pair)| Motion {
                    c: pair.em * m_inv,
                    d: pair.reference * ot_inv,
                })
        })
}

/// The sums over every relative motion of the parts of \[14\] that do not depend on `R_A^reg`
/// (`L = R_D − I`, `S = skew(p_C)`, `c = p_C`, `d = p_D`), so that an iteration of
/// [`iterate_rotation_translation`] builds its 6×6 normal equations from them in constant time:
/// `AᵀA = [ΣLᵀL, Σ_ab R_ab·ls_ab; ·, ΣSᵀS]` (`Rᵀ R = I`), `Aᵀb = [Σ_ab R_ab·lc_ab − ΣLᵀd;
/// ΣSᵀc − Σ_ab R_ba·sd_ab]`, with `ls_ab = Σ L_a,:ᵀ S_b,:`, `lc_ab = Σ L_a,:ᵀ c_b`,
/// `sd_ab = Σ S_a,:ᵀ d_b` (rows `a`, components `b`).
#[derive(Clone, Debug, Default)]
struct LinearSums {
    ll: Matrix3<f64>,
    ss: Matrix3<f64>,
    ls: [[Matrix3<f64>; 3]; 3],
    lc: [[Vector3<f64>; 3]; 3],
    sd: [[Vector3<f64>; 3]; 3],
    ld: Vector3<f64>,
    sc: Vector3<f64>,
}

impl LinearSums {
    /// Adds one motion.
    fn add(&mut self, m: &Motion) {
        let c = m.c.translation.vector;
        let d = m.d.translation.vector;
        let l = m.d.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        let s = skew(&c);
        let lt = l.transpose();
        let st = s.transpose();
        self.ll += lt * l;
        self.ss += st * s;
        self.ld += lt * d;
        self.sc += st * c;
        for a in 0..3 {
            let la = lt.column(a);
            let sa = st.column(a);
            for b in 0..3 {
                self.ls[a][b] += la * s.row(b);
                self.lc[a][b] += la * c[b];
                self.sd[a][b] += sa * d[b];
            }
        }
    }

    /// The normal equations of \[14\] at `R_A^reg = r0` (upper triangle used).
    fn normal_equations(&self, r0: &Matrix3<f64>) -> ([[f64; 6]; 6], [f64; 6]) {
        let mut tr = Matrix3::zeros();
        let mut top = -self.ld;
        let mut bottom = self.sc;
        for a in 0..3 {
            for b in 0..3 {
                tr += r0[(a, b)] * self.ls[a][b];
                top += r0[(a, b)] * self.lc[a][b];
                bottom -= r0[(b, a)] * self.sd[a][b];
            }
        }
        let mut ata = [[0.0f64; 6]; 6];
        let mut atb = [0.0f64; 6];
        for i in 0..3 {
            atb[i] = top[i];
            atb[i + 3] = bottom[i];
            for j in 0..3 {
                ata[i][j] = self.ll[(i, j)];
                ata[i][j + 3] = tr[(i, j)];
                ata[i + 3][j] = tr[(j, i)];
                ata[i + 3][j + 3] = self.ss[(i, j)];
            }
        }
        (ata, atb)
    }
}

/// One pass over the relative motions (never stored): the initial rotation \[6-12\] with the
/// motion checks that refuse undetermined input, the number of motions it used, and the sums of
/// the linearised least squares \[14\].
fn motion_sums(
    pairs: &[PosePair],
    options: &RegistrationOptions,
) -> Result<(UnitQuaternion<f64>, usize, LinearSums)> {
    let min_angle = options.min_angle_deg.to_radians();
    // Axes near 180° lose their sign; they are rare and skipped.
    let max_angle = 175f64.to_radians();
    let mut max_seen: f64 = 0.0;
    let mut used = 0usize;
    // Horn's sums Σ w a aᵀ, Σ w b bᵀ, Σ w a bᵀ over the axis pairs.
    let (mut saa, mut sbb, mut sab) = (Matrix3::zeros(), Matrix3::zeros(), Matrix3::zeros());
    let mut scatter = Matrix3::zeros();
    let mut sums = LinearSums::default();
    for m in relative_motions(pairs, options.anchors) {
        sums.add(&m);
        let (qc, qd) = (m.c.rotation.angle(), m.d.rotation.angle());
        max_seen = max_seen.max(qc);
        if qc < min_angle || qd < min_angle || qc > max_angle || qd > max_angle {
            continue;
        }
        let (Some(rc), Some(rd)) = (m.c.rotation.axis(), m.d.rotation.axis()) else {
            continue;
        };
        let (rc, rd) = (rc.into_inner(), rd.into_inner());
        // [10-11]: weight by how well the two rotation angles agree.
        let ratio = (qd - qc) / (qd + qc);
        let wk = 1.0 / (1.0 + options.r * ratio * ratio);
        scatter += qc * rc * rc.transpose();
        saa += wk * rc * rc.transpose();
        sbb += wk * rd * rd.transpose();
        sab += wk * rc * rd.transpose();
        used += 1;
    }
    check_motion(used > 0, max_seen, &scatter, options)?;
    // [12]: w q̄ = R_A w r̄, solved by Horn.
    let r = horn_rotation_of_sums(used, &saa, &sbb, &sab)?;
    Ok((r, used, sums))
}

/// The motion checks: refuses too little rotation (`any_axis`: some motion carried an axis;
/// `max_seen`: the largest relative angle, radians) and rotation about a single axis (`scatter`:
/// `Σ θ·n·nᵀ` over the motions' axes `n`).
fn check_motion(
    any_axis: bool,
    max_seen: f64,
    scatter: &Matrix3<f64>,
    options: &RegistrationOptions,
) -> Result<()> {
    let need_deg = options.min_total_rotation_deg.max(options.min_angle_deg);
    if !any_axis || max_seen.to_degrees() < options.min_total_rotation_deg {
        return Err(Error::TooLittleRotation {
            max_deg: max_seen.to_degrees(),
            need_deg,
        });
    }
    let mut ev: Vec<f64> = scatter.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|x, y| y.total_cmp(x));
    let spread_deg = if ev[0] > 0.0 {
        (ev[1].max(0.0) / ev[0]).sqrt().atan().to_degrees()
    } else {
        0.0
    };
    if spread_deg < options.min_axis_spread_deg {
        return Err(Error::SingleAxisRotation {
            spread_deg,
            need_deg: options.min_axis_spread_deg,
        });
    }
    Ok(())
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Iterative linearised least squares for `R_A`, `p_A` \[13-15\].
///
/// Each iteration solves the stacked system \[14\] through its 6×6 normal equations with Jacobi
/// column scaling (Cholesky, falling back to an SVD pseudo-inverse), built in constant time from
/// the motions' [`LinearSums`] (one pass over the motions for all iterations, nothing stored per
/// motion); a dense QR of the `3M × 6` system (tried with faer) gave the same answers but dominated
/// unoptimised test builds. The accuracy of this step does not bound the final answer: the joint
/// refinement iterates on the exact residual.
///
/// Stops when the rotation update falls below `eps`, when it stops shrinking (inconsistent data,
/// e.g. a wrong latency candidate, where Gauss-Newton only oscillates at the noise level), or after
/// `max_iter` iterations.
fn iterate_rotation_translation(
    sums: &LinearSums,
    r_a0: UnitQuaternion<f64>,
    options: &RegistrationOptions,
) -> Result<(Pose, usize)> {
    let mut r_a = r_a0;
    let mut p_a = Vector3::zeros();
    let mut iterations = 0;
    let mut previous = f64::INFINITY;
    for _ in 0..options.max_iter.max(1) {
        iterations += 1;
        let r0 = r_a.to_rotation_matrix().into_inner();
        let (ata, atb) = sums.normal_equations(&r0);
        let x = solve_normal_6(&ata, &atb).ok_or(Error::Degenerate {
            what: "the linearised registration [14] is rank deficient",
        })?;
        let p = Vector3::new(x[0], x[1], x[2]);
        let step = Vector3::new(x[3], x[4], x[5]);
        if p.iter().chain(step.iter()).any(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                what: "linearised registration [14]",
            });
        }
        p_a = p;
        // [15]: R_A ← R_A · exp(a)
        r_a *= UnitQuaternion::from_scaled_axis(step);
        let size = step.norm();
        if size < options.eps || (size >= previous && size < 1e-6) {
            break;
        }
        previous = size;
    }
    Ok((Pose::from_parts(p_a.into(), r_a), iterations))
}

/// Solves the symmetric 6×6 normal equations (upper triangle given) with Jacobi scaling.
fn solve_normal_6(ata: &[[f64; 6]; 6], atb: &[f64; 6]) -> Option<[f64; 6]> {
    let mut m = SMatrix::<f64, 6, 6>::zeros();
    for r in 0..6 {
        for c in r..6 {
            m[(r, c)] = ata[r][c];
            m[(c, r)] = ata[r][c];
        }
    }
    let d: Vec<f64> = (0..6)
        .map(|i| {
            if m[(i, i)] > 0.0 {
                1.0 / m[(i, i)].sqrt()
            } else {
                1.0
            }
        })
        .collect();
    let mut rhs = SVector::<f64, 6>::zeros();
    for r in 0..6 {
        rhs[r] = atb[r] * d[r];
        for c in 0..6 {
            m[(r, c)] *= d[r] * d[c];
        }
    }
    let y = match m.cholesky() {
        Some(ch) => ch.solve(&rhs),
        None => m.svd(true, true).solve(&rhs, 1e-12).ok()?,
    };
    let mut x = [0.0; 6];
    for i in 0..6 {
        x[i] = y[i] * d[i];
    }
    Some(x)
}

/// `F_B` by Horn from the points of \[19\]: `p̄_1(k) = F_B · p̄_2(k)` with `(R_1, p̄_1) = F_OT(k)⁻¹ F_A`
/// and `(R_2, p̄_2) = F_m(k)⁻¹`.
fn solve_f_b(pairs: &[PosePair], f_a: &Pose, w: Option<&[f64]>) -> Result<Pose> {
    let mut src = Vec::with_capacity(pairs.len());
    let mut dst = Vec::with_capacity(pairs.len());
    for pair in pairs {
        src.push(Point3::from(pair.em.inverse().translation.vector));
        dst.push(Point3::from(
            (pair.reference.inverse() * f_a).translation.vector,
        ));
    }
    horn(&src, &dst, w)
}

/// Position residual in `G` and orientation residual `log(R*ᵀ R_m)` of one pair, with `F_A⁻¹` given
/// (for a 5DOF sensor `R_m` is [`five_dof::measured_rotation`]: the axis residual alone).
fn residuals_inv(
    f_a_inv: &Pose,
    f_b: &Pose,
    pair: &PosePair,
    sensor: SensorKind,
) -> (Vector3<f64>, Vector3<f64>) {
    let truth = f_a_inv * pair.reference * f_b;
    let ep = pair.em.translation.vector - truth.translation.vector;
    let measured = five_dof::measured_rotation(sensor, &truth.rotation, &pair.em.rotation);
    let er = rotation_log(&(truth.rotation.inverse() * measured));
    (ep, er)
}

/// `|w|` above which [`rotation_log`] takes the series: then `x = |v|/|w| < 10⁻²`.
const LOG_SERIES_MAX_RATIO: f64 = 1e-2;

/// The rotation vector (`scaled_axis`, axis times angle in `[0, π]`) of a unit quaternion
/// `q = (w, v)`: `sign(w)·v·2·atan(|v|/|w|)/|v|`. For the small rotations of residuals
/// (`x = |v|/|w| < 10⁻²`, an angle below about 1.15°) `atan(x)/x` is its alternating series
/// `1 − x²/3 + x⁴/5 − x⁶/7 + x⁸/9`, whose truncation error is below `x¹⁰/11 < 10⁻²¹` (relative),
/// far under the rounding of an `f64`; larger rotations take `atan2`, as nalgebra's
/// `scaled_axis` does.
pub(crate) fn rotation_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let w = q.w;
    let v = if w >= 0.0 {
        q.vector().into_owned()
    } else {
        -q.vector()
    };
    let aw = w.abs();
    let s = v.norm();
    if s == 0.0 {
        return Vector3::zeros();
    }
    if s < LOG_SERIES_MAX_RATIO * aw {
        let x = s / aw;
        let x2 = x * x;
        let series =
            1.0 - x2 * (1.0 / 3.0 - x2 * (1.0 / 5.0 - x2 * (1.0 / 7.0 - x2 * (1.0 / 9.0))));
        v * (2.0 * series / aw)
    } else {
        v * (2.0 * s.atan2(aw) / s)
    }
}

/// The angle (radians) below which [`right_jacobian_inv`] takes [`right_jacobian_inv_series`].
const JACOBIAN_SERIES_MAX_ANGLE: f64 = 0.05;

/// `1/θ² − (1 + cos θ)/(2θ sin θ)` by its series `1/12 + θ²/720 + θ⁴/30240 + θ⁶/1209600`: below
/// [`JACOBIAN_SERIES_MAX_ANGLE`] the first term left out, `θ⁸/47900160`, is under 10⁻¹⁷ of the
/// value (less than an `f64`'s rounding; the closed form loses digits to cancellation there).
fn right_jacobian_inv_series(theta: f64) -> f64 {
    let t2 = theta * theta;
    1.0 / 12.0 + t2 * (1.0 / 720.0 + t2 * (1.0 / 30240.0 + t2 * (1.0 / 1209600.0)))
}

/// Inverse of the right Jacobian of SO(3) at `phi`.
fn right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let s = skew(phi);
    let coef = if theta < JACOBIAN_SERIES_MAX_ANGLE {
        right_jacobian_inv_series(theta)
    } else {
        1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Matrix3::identity() + 0.5 * s + coef * s * s
}

/// The largest absolute difference between two weight vectors.
fn max_change(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    // The order statistics by selection (those of a sort, in linear time).
    let n = values.len();
    let (below, &mut upper, _) = values.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        upper
    } else {
        let lower = below
            .iter()
            .copied()
            .max_by(f64::total_cmp)
            .unwrap_or(upper);
        0.5 * (lower + upper)
    }
}

type Mat12 = SMatrix<f64, 12, 12>;
type Vec12 = SVector<f64, 12>;

/// One pair's term `w (|e_p|²/σ_p² + |e_r|²/σ_r²)` of the cost, from `[|e_p|², |e_r|²]`.
fn cost_term(wk: f64, squares: [f64; 2], sp: f64, sr: f64) -> f64 {
    wk * (squares[0] / (sp * sp) + squares[1] / (sr * sr))
}

/// [`cost`] from the pairs' [`residual_squares`] at the solution.
fn cost_of(squares: &[[f64; 2]], w: &[f64], sp: f64, sr: f64) -> f64 {
    squares
        .iter()
        .zip(w)
        .filter(|(_, wk)| **wk > 0.0)
        .map(|(s, &wk)| cost_term(wk, *s, sp, sr))
        .sum()
}

/// The Huber cost `Σ huber_cost(d_k, delta)` of the combined residuals
/// `d_k = √(|e_p|²/σ_p² + |e_r|²/σ_r²)`, from `[|e_p|², |e_r|²]`.
fn huber_of(squares: &[[f64; 2]], sp: f64, sr: f64, delta: f64) -> f64 {
    squares
        .iter()
        .map(|&s| huber_cost(cost_term(1.0, s, sp, sr).sqrt(), delta))
        .sum()
}

/// How [`levenberg_marquardt`] weighs the pairs, and so which cost it minimises.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Weighting {
    /// The caller's weights, fixed: the cost `Σ w (|e_p|²/σ_p² + |e_r|²/σ_r²)`.
    Fixed,
    /// The Huber cost ([`huber_of`]) with threshold `delta`, the weights `min(1, delta/d_k)` taken
    /// again at the solution before every linearisation. With them the weighted squares plus a
    /// constant majorise the Huber cost (equal at the solution, above it elsewhere: the weight's
    /// excess over Huber is `delta (d − d₀)²/d₀` beyond the threshold), so a step that lowers the
    /// weighted model lowers the Huber cost: one solver run, where rounds of fixed weights each ran
    /// one to convergence.
    Huber {
        /// The threshold, in the units of the combined residual.
        delta: f64,
    },
}

impl Weighting {
    /// The cost at residual squares `squares` with weights `w`.
    fn cost(self, squares: &[[f64; 2]], w: &[f64], sp: f64, sr: f64) -> f64 {
        match self {
            Weighting::Fixed => cost_of(squares, w, sp, sr),
            Weighting::Huber { delta } => huber_of(squares, sp, sr, delta),
        }
    }

    /// The weights at residual squares `squares` (the fixed ones stay).
    fn reweigh(self, squares: &[[f64; 2]], sp: f64, sr: f64, w: &mut [f64]) {
        if let Weighting::Huber { delta } = self {
            for (wk, &s) in w.iter_mut().zip(squares) {
                let d = cost_term(1.0, s, sp, sr).sqrt();
                *wk = if d <= delta { 1.0 } else { delta / d };
            }
        }
    }
}

/// Every pair's [`residual_squares`] at `f_a`, `f_b`, into `squares` (its buffer reused: the
/// solver's trial steps), on both cores by [`SOLVER_CHUNK`]s of pairs.
fn squares_into(
    sensor: SensorKind,
    f_a: &Pose,
    f_b: &Pose,
    pairs: &[PosePair],
    squares: &mut Vec<[f64; 2]>,
) {
    let f_a_inv = f_a.inverse();
    pairs
        .par_iter()
        .with_min_len(SOLVER_CHUNK)
        .map(|pair| {
            let (ep, er) = residuals_inv(&f_a_inv, f_b, pair, sensor);
            [ep.norm_squared(), er.norm_squared()]
        })
        .collect_into_vec(squares);
}

/// Pairs per task of the solver's passes over the pairs (the normal equations, the trial steps'
/// residuals): a few thousand pairs, one latency candidate's, make several tasks; each task's
/// work (about a million instructions) is far above its cost.
const SOLVER_CHUNK: usize = 512;

/// Applies a 12-vector update `[α, β, γ, δ]`: `R_A ← R_A exp(α)`, `p_A += β`, `R_B ← R_B exp(γ)`,
/// `p_B += δ`.
fn apply(f_a: &Pose, f_b: &Pose, d: &Vec12) -> (Pose, Pose) {
    let v = |i: usize| Vector3::new(d[i], d[i + 1], d[i + 2]);
    let a = Pose::from_parts(
        (f_a.translation.vector + v(3)).into(),
        f_a.rotation * UnitQuaternion::from_scaled_axis(v(0)),
    );
    let b = Pose::from_parts(
        (f_b.translation.vector + v(9)).into(),
        f_b.rotation * UnitQuaternion::from_scaled_axis(v(6)),
    );
    (a, b)
}

/// Step 5: joint robust Levenberg-Marquardt refinement of `F_A`, `F_B`.
fn refine(pairs: &[PosePair], reg: &mut Registration, options: &RegistrationOptions) {
    let rounds = if options.robust == RobustLoss::None {
        1
    } else {
        options.robust_rounds.max(1)
    };
    let mut weights = vec![1.0; pairs.len()];
    let mut squares = residual_squares(&reg.f_a, &reg.f_b, pairs, reg.sensor);
    for _ in 0..rounds {
        reg.robust_rounds += 1;
        let (new_weights, mp, mr) = robust_weights(&squares, options.robust);
        let sp = mp;
        let sr = match options.orientation_weight_mm_per_rad {
            Some(wmm) => sp / wmm,
            None => sp / (mp / mr).clamp(1.0, 1e4),
        };
        let change = max_change(&new_weights, &weights);
        weights = new_weights;
        if reg.robust_rounds > 1 && change < 1e-3 {
            break;
        }
        reg.refine_iterations += levenberg_marquardt(
            pairs,
            reg,
            &mut weights,
            sp,
            sr,
            Weighting::Fixed,
            &mut squares,
            options,
        );
    }
    // The reported weights belong to the final solution.
    reg.weights = robust_weights(&squares, options.robust).0;
}

/// Robust weights of every pair at the current solution, with the robust scales: the median
/// position and orientation residual norms (floored so that noise-free data stays finite). A pair's
/// normalised residual is `z = √(((|e_p|/m_p)² + (|e_r|/m_r)²)/2)`, so a typical good pair has
/// `z ≈ 1`. From the pairs' [`residual_squares`] at the solution.
fn robust_weights(squares: &[[f64; 2]], loss: RobustLoss) -> (Vec<f64>, f64, f64) {
    let (np, nr): (Vec<f64>, Vec<f64>) = squares.iter().map(|s| (s[0].sqrt(), s[1].sqrt())).unzip();
    let mp = median(&mut np.clone()).max(1e-9);
    let mr = median(&mut nr.clone()).max(1e-11);
    let weights = np
        .iter()
        .zip(&nr)
        .map(|(&p, &r)| loss.weight((0.5 * ((p / mp).powi(2) + (r / mr).powi(2))).sqrt()))
        .collect();
    (weights, mp, mr)
}

/// The normal equations `JᵀWJ`, `JᵀWr` of the refinement by 3×3 blocks, for the parameters
/// `[α, β, γ, δ]` (`R_A`, `p_A`, `R_B`, `p_B`): the blocks that are not zero by construction (the
/// position residual does not depend on `R_B`, the orientation residual on neither translation).
#[derive(Default)]
struct NormalBlocks {
    h00: Matrix3<f64>,
    h03: Matrix3<f64>,
    h06: Matrix3<f64>,
    h09: Matrix3<f64>,
    h33: Matrix3<f64>,
    h39: Matrix3<f64>,
    h66: Matrix3<f64>,
    h99: Matrix3<f64>,
    g: [Vector3<f64>; 4],
}

impl NormalBlocks {
    /// The blocks of `pairs` (weights `w`) at the registration `reg`.
    fn of(pairs: &[PosePair], w: &[f64], reg: &Registration, sp: f64, sr: f64) -> NormalBlocks {
        let mut acc = NormalBlocks::default();
        let ra_t = reg
            .f_a
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose();
        let pb = reg.f_b.translation.vector;
        let pa = reg.f_a.translation.vector;
        for (pair, &wk) in pairs.iter().zip(w) {
            if wk <= 0.0 {
                continue;
            }
            let rot = pair.reference.rotation.to_rotation_matrix().into_inner();
            let v = rot * pb + pair.reference.translation.vector - pa;
            let u = ra_t * v;
            let ep = pair.em.translation.vector - u;
            let truth_rot = reg.f_a.rotation.inverse() * pair.reference.rotation * reg.f_b.rotation;
            // A 5DOF sensor's roll is aligned with the current truth (the minimum over the roll,
            // whose gradient is this one at fixed roll).
            let measured = five_dof::measured_rotation(reg.sensor, &truth_rot, &pair.em.rotation);
            let rm_t = measured.to_rotation_matrix().into_inner().transpose();
            let e_rot = truth_rot.inverse() * measured;
            let er = rotation_log(&e_rot);
            let jinv = right_jacobian_inv(&er);
            let e_t = e_rot.to_rotation_matrix().into_inner().transpose();
            // The Jacobian's blocks that are not zero by construction: the position rows depend
            // on `R_A` (α), `p_A` (β), `p_B` (δ), the orientation rows on `R_A` and `R_B` (γ).
            let a0 = -skew(&u);
            let a3 = ra_t;
            let a9 = -(ra_t * rot);
            let b0 = jinv * rm_t;
            let b6 = -(jinv * e_t);
            let cp = wk / (sp * sp);
            let cr = wk / (sr * sr);
            let (wp, wr) = (cp * ep, cr * er);
            let (a0t, a3t, a9t) = (a0.transpose(), a3.transpose(), a9.transpose());
            let (b0t, b6t) = (b0.transpose(), b6.transpose());
            acc.g[0] += a0t * wp + b0t * wr;
            acc.g[1] += a3t * wp;
            acc.g[2] += b6t * wr;
            acc.g[3] += a9t * wp;
            acc.h00 += cp * (a0t * a0) + cr * (b0t * b0);
            acc.h03 += cp * (a0t * a3);
            acc.h06 += cr * (b0t * b6);
            acc.h09 += cp * (a0t * a9);
            acc.h33 += cp * (a3t * a3);
            acc.h39 += cp * (a3t * a9);
            acc.h66 += cr * (b6t * b6);
            acc.h99 += cp * (a9t * a9);
        }
        acc
    }

    /// The sum of two pair sets' blocks.
    fn plus(mut self, other: NormalBlocks) -> NormalBlocks {
        let (a, b) = (&mut self, &other);
        for (x, y) in [
            (&mut a.h00, &b.h00),
            (&mut a.h03, &b.h03),
            (&mut a.h06, &b.h06),
            (&mut a.h09, &b.h09),
            (&mut a.h33, &b.h33),
            (&mut a.h39, &b.h39),
            (&mut a.h66, &b.h66),
            (&mut a.h99, &b.h99),
        ] {
            *x += y;
        }
        for (x, y) in a.g.iter_mut().zip(&b.g) {
            *x += y;
        }
        self
    }

    /// The symmetric 12×12 matrix (the upper blocks, mirrored; the others zero) and the gradient.
    fn fill(&self, h: &mut Mat12, g: &mut Vec12) {
        let upper = [
            (0, 0, &self.h00),
            (0, 3, &self.h03),
            (0, 6, &self.h06),
            (0, 9, &self.h09),
            (3, 3, &self.h33),
            (3, 9, &self.h39),
            (6, 6, &self.h66),
            (9, 9, &self.h99),
        ];
        for (r0, c0, m) in upper {
            h.fixed_view_mut::<3, 3>(r0, c0).copy_from(m);
        }
        // The lower triangle from the upper one (exactly symmetric).
        for i in 0..12 {
            for j in 0..i {
                h[(i, j)] = h[(j, i)];
            }
        }
        for (k, gk) in self.g.iter().enumerate() {
            g.fixed_rows_mut::<3>(3 * k).copy_from(gk);
        }
    }
}

/// The Levenberg-Marquardt solver stops once a step's predicted decrease of the cost (the
/// Gauss-Newton model's, `−(2gᵀs + sᵀHs)`) is below this fraction of the mean cost of one pair,
/// without trying that step. Every cost it minimises is a sum of squared residuals in units of
/// their own scale (the robust median, or the Huber threshold), so a pair's mean cost is about one
/// unit of χ², and the decrease left to the optimum is the squared distance to it in standard
/// errors: the solution is within about √(10⁻⁶) = 0.001 standard errors of the optimum, far below
/// what the data determine. (Before this stop the solver iterated until rounding stopped it, and
/// a step that rounding made no better was retried up to ten times, docs/performance.md
/// "wave 11".)
const PREDICTED_GAIN_STOP: f64 = 1e-6;

/// Levenberg-Marquardt on the cost of `weighting` (weights `w`, which [`Weighting::Huber`]
/// rewrites), from the pairs' [`residual_squares`] at the start (the caller's residual pass), left
/// at the solution; returns the iterations run. Stops when a step's predicted gain is below
/// [`PREDICTED_GAIN_STOP`], when a step gains nothing, when the step is below `options.eps`, or
/// after `options.lm_max_iter` iterations.
#[allow(clippy::too_many_arguments)]
fn levenberg_marquardt(
    pairs: &[PosePair],
    reg: &mut Registration,
    w: &mut [f64],
    sp: f64,
    sr: f64,
    weighting: Weighting,
    squares: &mut Vec<[f64; 2]>,
    options: &RegistrationOptions,
) -> usize {
    let mut mu = 1e-6;
    let mut current = weighting.cost(squares, w, sp, sr);
    let mut trial = Vec::with_capacity(pairs.len());
    let mut iterations = 0;
    for _ in 0..options.lm_max_iter {
        iterations += 1;
        weighting.reweigh(squares, sp, sr, w);
        let w: &[f64] = w;
        let active = w.iter().filter(|&&wk| wk > 0.0).count().max(1) as f64;
        let mut h = Mat12::zeros();
        let mut g = Vec12::zeros();
        // By fixed chunks of pairs on both cores, summed in chunk order: the same sums whatever
        // the threads.
        let at: &Registration = reg;
        let acc = pairs
            .par_chunks(SOLVER_CHUNK)
            .zip(w.par_chunks(SOLVER_CHUNK))
            .map(|(pairs, w)| NormalBlocks::of(pairs, w, at, sp, sr))
            .collect::<Vec<_>>()
            .into_iter()
            .fold(NormalBlocks::default(), NormalBlocks::plus);
        acc.fill(&mut h, &mut g);
        if options.hold_f_a {
            // F_A's six parameters out of the step: zero gradient, identity rows and columns.
            for i in 0..6 {
                g[i] = 0.0;
                for j in 0..12 {
                    h[(i, j)] = 0.0;
                    h[(j, i)] = 0.0;
                }
                h[(i, i)] = 1.0;
            }
        }
        let mut improved = false;
        let mut small_step = false;
        for _ in 0..10 {
            let mut damped = h;
            for i in 0..12 {
                damped[(i, i)] += mu * h[(i, i)].max(1e-12);
            }
            let Some(chol) = damped.cholesky() else {
                mu *= 10.0;
                continue;
            };
            let step = -chol.solve(&g);
            // Converged: what is left to gain is far below what the data determine.
            let predicted = -(2.0 * g.dot(&step) + step.dot(&(h * step)));
            if predicted <= PREDICTED_GAIN_STOP * current / active {
                break;
            }
            let (a, b) = apply(&reg.f_a, &reg.f_b, &step);
            squares_into(reg.sensor, &a, &b, pairs, &mut trial);
            let c = weighting.cost(&trial, w, sp, sr);
            let rot_step = Vector3::new(step[0], step[1], step[2])
                .norm()
                .max(Vector3::new(step[6], step[7], step[8]).norm());
            let pos_step = Vector3::new(step[3], step[4], step[5])
                .norm()
                .max(Vector3::new(step[9], step[10], step[11]).norm());
            small_step = rot_step < options.eps && pos_step < options.eps * 1e2;
            if c <= current {
                let gain = current - c;
                reg.f_a = a;
                reg.f_b = b;
                current = c;
                std::mem::swap(squares, &mut trial);
                mu = (mu / 3.0).max(1e-12);
                improved = gain > 1e-12 * current;
                break;
            }
            mu *= 4.0;
            if small_step {
                break;
            }
        }
        if !improved || small_step {
            break;
        }
    }
    iterations
}

#[cfg(test)]
mod tests {
    use super::testgen::{Noise, generate};
    use super::*;

    fn rot_err_deg(a: &Pose, b: &Pose) -> f64 {
        a.rotation.angle_to(&b.rotation).to_degrees()
    }
    fn pos_err(a: &Pose, b: &Pose) -> f64 {
        (a.translation.vector - b.translation.vector).norm()
    }

    /// The normal equations of [14] from the motions' sums are those of its stacked rows.
    #[test]
    fn normal_equations_from_sums_are_those_of_the_rows() {
        let g = generate(50, 9, Noise::default());
        let r0 = (g.f_a.rotation
            * UnitQuaternion::from_scaled_axis(Vector3::new(0.01, -0.02, 0.03)))
        .to_rotation_matrix()
        .into_inner();
        let mut sums = LinearSums::default();
        let mut ata = [[0.0f64; 6]; 6];
        let mut atb = [0.0f64; 6];
        for m in relative_motions(&g.pairs, 3) {
            sums.add(&m);
            let pc = m.c.translation.vector;
            let left = m.d.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
            let right = r0 * skew(&pc);
            let b = r0 * pc - m.d.translation.vector;
            for i in 0..3 {
                let row: Vec<f64> = left
                    .row(i)
                    .iter()
                    .chain(right.row(i).iter())
                    .copied()
                    .collect();
                for r in 0..6 {
                    atb[r] += row[r] * b[i];
                    for c in 0..6 {
                        ata[r][c] += row[r] * row[c];
                    }
                }
            }
        }
        let (sa, sb) = sums.normal_equations(&r0);
        let scale = ata.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        for r in 0..6 {
            assert!((sa[r].iter().zip(&ata[r])).all(|(x, y)| (x - y).abs() <= 1e-12 * scale));
            assert!(
                (sb[r] - atb[r]).abs() <= 1e-12 * scale,
                "{} vs {}",
                sb[r],
                atb[r]
            );
        }
    }

    #[test]
    fn noise_free_recovery() {
        let g = generate(60, 1, Noise::none());
        let reg = register(&g.pairs, &RegistrationOptions::default()).unwrap();
        assert!(rot_err_deg(&reg.f_a, &g.f_a).to_radians() < 1e-9);
        assert!(rot_err_deg(&reg.f_b, &g.f_b).to_radians() < 1e-9);
        assert!(
            pos_err(&reg.f_a, &g.f_a) < 1e-9,
            "{}",
            pos_err(&reg.f_a, &g.f_a)
        );
        assert!(pos_err(&reg.f_b, &g.f_b) < 1e-9);
        assert!(reg.residual.rms_mm < 1e-9);
    }

    #[test]
    fn paper_steps_alone_recover_noise_free() {
        let g = generate(40, 2, Noise::none());
        let reg = register(&g.pairs, &RegistrationOptions::default().with_refine(false)).unwrap();
        assert!(rot_err_deg(&reg.f_a, &g.f_a).to_radians() < 1e-9);
        assert!(pos_err(&reg.f_a, &g.f_a) < 1e-9);
        assert!(pos_err(&reg.f_b, &g.f_b) < 1e-9);
        assert!(reg.initial_iterations >= 1);
    }

    #[test]
    fn default_noise_300_poses() {
        for seed in [3, 4] {
            let g = generate(300, seed, Noise::default());
            let reg = register(&g.pairs, &RegistrationOptions::default()).unwrap();
            let (ra, rb) = (rot_err_deg(&reg.f_a, &g.f_a), rot_err_deg(&reg.f_b, &g.f_b));
            let (pa, pb) = (pos_err(&reg.f_a, &g.f_a), pos_err(&reg.f_b, &g.f_b));
            assert!(ra < 0.05 && rb < 0.05, "rotation errors {ra} {rb} deg");
            assert!(pa < 0.1 && pb < 0.1, "translation errors {pa} {pb} mm");
            // Residual is about the combined noise (EM 0.06 + optical 0.03 per axis, mm).
            let expect = (3.0f64 * (0.06f64.powi(2) + 0.03f64.powi(2))).sqrt();
            assert!(
                (reg.residual.rms_mm - expect).abs() < 0.5 * expect,
                "rms {} vs {expect}",
                reg.residual.rms_mm
            );
        }
    }

    #[test]
    fn glitches_do_not_pull_the_robust_result() {
        let clean = generate(300, 5, Noise::default());
        let mut dirty = clean.pairs.clone();
        let glitched = testgen::add_glitches(&mut dirty, 0.05, 20.0, 10.0, 77);
        assert_eq!(glitched.len(), 15);
        let opts = RegistrationOptions::default();
        let a = register(&clean.pairs, &opts).unwrap();
        let b = register(&dirty, &opts).unwrap();
        let (dra, drb) = (rot_err_deg(&a.f_a, &b.f_a), rot_err_deg(&a.f_b, &b.f_b));
        let (dpa, dpb) = (pos_err(&a.f_a, &b.f_a), pos_err(&a.f_b, &b.f_b));
        assert!(dra < 0.05 && drb < 0.05, "rotation moved {dra} {drb} deg");
        assert!(dpa < 0.1 && dpb < 0.1, "translation moved {dpa} {dpb} mm");
        for &k in &glitched {
            assert!(b.weights[k] < 0.05, "glitch {k} weight {}", b.weights[k]);
        }
        let good = b
            .weights
            .iter()
            .enumerate()
            .filter(|(k, _)| !glitched.contains(k));
        let mean_good: f64 = good.map(|(_, w)| w).sum::<f64>() / 285.0;
        assert!(mean_good > 0.8, "{mean_good}");
        // Plain least squares is pulled much further: the robust loss is doing the work.
        let plain = register(&dirty, &opts.clone().with_robust(RobustLoss::None)).unwrap();
        assert!(pos_err(&a.f_a, &plain.f_a) > 3.0 * dpa.max(0.01));
    }

    #[test]
    fn single_axis_rotation_is_refused() {
        let g = testgen::generate_single_axis(100, 6);
        let err = register(&g.pairs, &RegistrationOptions::default()).unwrap_err();
        assert!(matches!(err, Error::SingleAxisRotation { .. }), "{err}");
        assert!(
            err.to_string()
                .contains("rotate the tool about a second axis")
        );
    }

    #[test]
    fn too_few_poses_and_too_little_rotation_are_refused() {
        let g = generate(5, 7, Noise::default());
        let err = register(&g.pairs, &RegistrationOptions::default()).unwrap_err();
        assert!(
            matches!(err, Error::TooFewPoses { need: 6, got: 5 }),
            "{err}"
        );
        let still = testgen::generate_translation_only(50, 8);
        let err = register(&still.pairs, &RegistrationOptions::default()).unwrap_err();
        assert!(matches!(err, Error::TooLittleRotation { .. }), "{err}");
        assert!(err.to_string().contains("rotate the tool more"));
    }

    #[test]
    fn residual_stats_of_known_offsets() {
        let g = generate(10, 9, Noise::none());
        let mut pairs = g.pairs.clone();
        // Shift every EM position by +1 mm in x and −2 mm in z (in G).
        for p in &mut pairs {
            p.em.translation.vector += Vector3::new(1.0, 0.0, -2.0);
        }
        let s = residual_stats(&g.f_a, &g.f_b, &pairs);
        assert!((s.mean_abs_mm[0] - 1.0).abs() < 1e-9);
        assert!(s.mean_abs_mm[1].abs() < 1e-9);
        assert!((s.mean_abs_mm[2] - 2.0).abs() < 1e-9);
        assert!((s.rms_mm - 5f64.sqrt()).abs() < 1e-9);
        assert_eq!(s.n, 10);
    }

    /// The series branch of `rotation_log` (small angles) and its `atan2` branch agree with
    /// nalgebra's `scaled_axis` to a few units in the last place, for either sign of `w`.
    #[test]
    fn rotation_log_equals_scaled_axis() {
        assert_eq!(rotation_log(&UnitQuaternion::identity()), Vector3::zeros());
        for k in 0..400 {
            // Angles from 1e-9 rad to 3.1 rad, log-spaced, across the series' limit (~0.02 rad).
            let angle = 1e-9 * (3.1e9f64).powf(k as f64 / 399.0);
            let f = k as f64;
            let axis = Vector3::new(
                (0.7 * f).sin(),
                (1.3 * f + 0.4).cos(),
                (0.3 * f).sin() + 0.5,
            );
            let q = UnitQuaternion::from_scaled_axis(axis.normalize() * angle);
            let flipped = UnitQuaternion::new_unchecked(-q.into_inner());
            for q in [q, flipped] {
                let expect = q.scaled_axis();
                let got = rotation_log(&q);
                assert!(
                    (got - expect).norm() <= 4.0 * f64::EPSILON * expect.norm(),
                    "angle {angle}: {got:?} vs {expect:?}"
                );
            }
        }
    }

    /// The series of the Jacobian's coefficient agrees with the closed form where the closed
    /// form is still accurate, up to the series' limit.
    #[test]
    fn right_jacobian_series_matches_closed_form() {
        for k in 0..=100 {
            let theta = 0.02 + 0.03 * k as f64 / 100.0;
            let closed = 1.0 / (theta * theta) - (1.0 + theta.cos()) / (2.0 * theta * theta.sin());
            let series = right_jacobian_inv_series(theta);
            assert!(
                (series - closed).abs() < 1e-11 * closed,
                "theta {theta}: {series} vs {closed}"
            );
        }
    }

    #[test]
    fn right_jacobian_inverse_matches_finite_differences() {
        let phi = Vector3::new(0.3, -0.5, 0.2);
        let jinv = right_jacobian_inv(&phi);
        let r = UnitQuaternion::from_scaled_axis(phi);
        let h = 1e-6;
        for i in 0..3 {
            let mut d = Vector3::zeros();
            d[i] = h;
            let col = ((r * UnitQuaternion::from_scaled_axis(d)).scaled_axis() - phi) / h;
            assert!((col - jinv.column(i)).norm() < 1e-5);
        }
    }
}
