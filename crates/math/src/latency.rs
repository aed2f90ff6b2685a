//! Latency estimation (`method.md` "Latency"): for a candidate delay `τ`, every EM frame logged at
//! `t` pairs with the reference interpolated at `t − τ`; the registration residual is a function of
//! `τ`, and the estimate is its minimiser.
//!
//! The search is global then local. A coarse scan over `[min_ms, max_ms]` with a step well under
//! the motion's period (default 5 ms) runs a fast closed-form registration at every candidate on an
//! even subsample of the EM frames, so that periodic motion (whose residual curve has a local
//! minimum every half period) cannot trap it. Then a refinement minimises the *latency objective*
//! near the best scan point.
//!
//! The latency objective at `τ` is the fixed-scale Huber cost of the combined residual
//! `d_k = √(|e_p|² + (w·|e_r|)²)` (position mm, orientation at `w` mm/rad), minimised over `F_A`,
//! `F_B` at that `τ` (a profile: the transforms are re-estimated for every candidate, warm-started
//! from the minimiser of the nearest candidate already evaluated), averaged over a fixed set of EM
//! frames:
//! `J(τ) = min_{F_A,F_B} (1/N) Σ_k h_δ(d_k)`, `h_δ(d) = d²` for `d ≤ δ`, `2δd − δ²` beyond. Why:
//! only frames taken while the tool moves carry timing information (on static hold-and-move data
//! the holds fit equally well at every `τ`). A robust loss whose scale follows the median residual
//! calls exactly those moving frames outliers at any but the exact latency and flattens the curve;
//! a loss that rejects (Cauchy) does so even with a fixed scale. Huber with a fixed `δ` is convex,
//! so every moving frame keeps pulling towards the true delay from any distance, while a glitch's
//! pull is bounded. `w` and `δ` (`huber_k` × the median `d`) are taken once per refinement pass from
//! the robust registration at the pass's starting latency, so within a pass the objective is one
//! function of `τ`.
//!
//! Two passes of golden-section search: the first within two coarse steps of the scan's best, the
//! second (scale and start re-taken at the first pass's answer) within half a step of it, each
//! re-centred when its minimum lands on the bracket's edge. The second pass ends with a check of the
//! curve on both sides of its answer (0.25, 1 and 3 tolerances away, and 1 and 3 ms away); a lower
//! point restarts the search there. The reported latency is the lowest evaluated point of the reported
//! refinement curve and the reported residual is the objective there.
//!
//! [`estimate_latency_near`] is the second pass alone, started at a latency already known to be
//! close (the fit's refinement rounds, where the corrected frames move the answer by hundredths of
//! a millisecond): no coarse scan, no first pass.

use rayon::prelude::*;

use crate::interp::{
    DEFAULT_MAX_GAP_NS, DEFAULT_MAX_GAP_PERIODS, GapLimit, LocalCubic, Session,
    count_pairs_at_latency, interpolate, pose_in, pose_pairs_at_latency,
};
use crate::registration::{
    PosePair, Registration, RegistrationOptions, combined_residuals, median_residuals,
    refine_huber, refine_registration, register,
};
use crate::{Error, Pose, Result};

/// Options of [`estimate_latency`]. `Default` gives the values documented on each field.
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyOptions {
    /// Smallest candidate latency, ms. −300.
    pub min_ms: f64,
    /// Largest candidate latency, ms. 300.
    pub max_ms: f64,
    /// Step of the coarse scan, ms. 5.
    pub step_ms: f64,
    /// Width of the final refinement bracket, ms. 0.1.
    pub tolerance_ms: f64,
    /// Longest reference gap interpolated across, ns. 0.5 s.
    pub max_gap_ns: i64,
    /// Longest reference gap interpolated across, in local reference periods
    /// ([`GapLimit`](crate::interp::GapLimit)). 4.
    pub max_gap_periods: f64,
    /// EM frames (evenly subsampled) per coarse registration. 150.
    pub coarse_pairs: usize,
    /// EM frames (evenly subsampled) for the refinement and the final registration. 3000.
    pub refine_pairs: usize,
    /// Huber threshold of the latency objective in units of the median combined residual at the
    /// start of a refinement pass. 3.
    pub huber_k: f64,
    /// Registration options. The coarse scan uses the closed-form steps only (at most 2 anchors
    /// and 8 iterations of \[14\]); each refinement pass starts from the robust registration (these
    /// options) at its starting latency; each evaluation of the objective minimises the Huber cost
    /// from that start (at most `lm_max_iter.min(40)` LM iterations, reweighted at each); the
    /// registration reported at the estimate uses these options again.
    pub registration: RegistrationOptions,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        LatencyOptions {
            min_ms: -300.0,
            max_ms: 300.0,
            step_ms: 5.0,
            tolerance_ms: 0.1,
            max_gap_ns: DEFAULT_MAX_GAP_NS,
            max_gap_periods: DEFAULT_MAX_GAP_PERIODS,
            coarse_pairs: 150,
            refine_pairs: 3000,
            huber_k: 3.0,
            registration: RegistrationOptions::default(),
        }
    }
}

impl LatencyOptions {
    /// Sets the search range [`min_ms`](Self::min_ms), [`max_ms`](Self::max_ms).
    pub fn with_range_ms(mut self, min_ms: f64, max_ms: f64) -> Self {
        self.min_ms = min_ms;
        self.max_ms = max_ms;
        self
    }
    /// Sets [`step_ms`](Self::step_ms).
    pub fn with_step_ms(mut self, step_ms: f64) -> Self {
        self.step_ms = step_ms;
        self
    }
    /// Sets [`tolerance_ms`](Self::tolerance_ms).
    pub fn with_tolerance_ms(mut self, tolerance_ms: f64) -> Self {
        self.tolerance_ms = tolerance_ms;
        self
    }
    /// Sets [`max_gap_ns`](Self::max_gap_ns).
    pub fn with_max_gap_ns(mut self, max_gap_ns: i64) -> Self {
        self.max_gap_ns = max_gap_ns;
        self
    }
    /// Sets [`max_gap_periods`](Self::max_gap_periods).
    pub fn with_max_gap_periods(mut self, periods: f64) -> Self {
        self.max_gap_periods = periods;
        self
    }
    /// Both gap limits as one [`GapLimit`].
    pub fn gap(&self) -> GapLimit {
        GapLimit::new(self.max_gap_ns, self.max_gap_periods)
    }
    /// Sets [`coarse_pairs`](Self::coarse_pairs).
    pub fn with_coarse_pairs(mut self, n: usize) -> Self {
        self.coarse_pairs = n;
        self
    }
    /// Sets [`refine_pairs`](Self::refine_pairs).
    pub fn with_refine_pairs(mut self, n: usize) -> Self {
        self.refine_pairs = n;
        self
    }
    /// Sets [`huber_k`](Self::huber_k).
    pub fn with_huber_k(mut self, k: f64) -> Self {
        self.huber_k = k;
        self
    }
    /// Sets [`registration`](Self::registration).
    pub fn with_registration(mut self, registration: RegistrationOptions) -> Self {
        self.registration = registration;
        self
    }

    fn validate(&self) -> Result<()> {
        let bad = |what, value| Err(Error::BadOption { what, value });
        if !self.min_ms.is_finite() || !self.max_ms.is_finite() || self.min_ms > self.max_ms {
            return bad("latency range (min_ms > max_ms or non-finite)", self.min_ms);
        }
        if !self.step_ms.is_finite() || self.step_ms <= 0.0 {
            return bad("step_ms", self.step_ms);
        }
        if (self.max_ms - self.min_ms) / self.step_ms > 1e6 {
            return bad("step_ms (too many candidates)", self.step_ms);
        }
        if !self.tolerance_ms.is_finite() || self.tolerance_ms <= 0.0 {
            return bad("tolerance_ms", self.tolerance_ms);
        }
        if self.max_gap_ns <= 0 {
            return bad("max_gap_ns", self.max_gap_ns as f64);
        }
        if self.max_gap_periods.is_nan() || self.max_gap_periods <= 0.0 {
            return bad("max_gap_periods", self.max_gap_periods);
        }
        if self.coarse_pairs < 3 || self.refine_pairs < 3 {
            return bad(
                "coarse_pairs/refine_pairs",
                self.coarse_pairs.min(self.refine_pairs) as f64,
            );
        }
        if !self.huber_k.is_finite() || self.huber_k <= 0.0 {
            return bad("huber_k", self.huber_k);
        }
        Ok(())
    }
}

/// The result of [`estimate_latency`].
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyEstimate {
    /// The estimated latency, ms (`> 0`: the EM tracker lags): the lowest point of
    /// [`refinement`](Self::refinement).
    pub latency_ms: f64,
    /// The latency objective at the estimate, as a root mean Huber cost `√J` (mm; equal to the RMS
    /// combined residual when every residual is within [`huber_delta_mm`](Self::huber_delta_mm)).
    pub residual_mm: f64,
    /// The coarse scan: `(latency ms, RMS position residual mm of the closed-form registration on
    /// the coarse subsample)` for every candidate that could be registered.
    pub curve: Vec<(f64, f64)>,
    /// The final refinement pass's evaluations of the latency objective, `(latency ms, √J mm)`, in
    /// evaluation order; its lowest point is the estimate.
    pub refinement: Vec<(f64, f64)>,
    /// The best point of the coarse scan, ms.
    pub coarse_best_ms: f64,
    /// The Huber threshold `δ` of the final pass's objective, mm.
    pub huber_delta_mm: f64,
    /// The orientation weight `w` of the final pass's objective, mm per radian.
    pub orientation_weight_mm_per_rad: f64,
    /// The robust registration (the options' [`RegistrationOptions`]) at the estimate, on up to
    /// `refine_pairs` pairs.
    pub registration: Registration,
    /// Number of pairs at the estimate (all EM frames that pair, before subsampling).
    pub pairs: usize,
}

/// EM frames `(session, index)` evenly subsampled over all sessions, at most `n` of them (all when
/// there are no more). The choice does not depend on the latency, so every candidate sees the same
/// frames (as far as they pair).
fn frame_subsample(sessions: &[Session], n: usize) -> Vec<(usize, usize)> {
    let all: Vec<(usize, usize)> = sessions
        .iter()
        .enumerate()
        .flat_map(|(s, session)| (0..session.em.len()).map(move |i| (s, i)))
        .collect();
    if all.len() <= n {
        return all;
    }
    (0..n)
        .filter_map(|i| all.get(i * all.len() / n).copied())
        .collect()
}

/// The pairs of some EM frames at one latency (frames whose reference time is not covered are
/// left out), in the frames' order; interpolated on both cores. `cubics` is these frames' cache of
/// local cubics ([`pose_in`]: a pass evaluates the same frames at many latencies, most of them in
/// the same reference interval each time); empty or of other frames' length, it starts afresh.
fn pairs_of(
    sessions: &[Session],
    frames: &[(usize, usize)],
    latency_ms: f64,
    gap: GapLimit,
    cubics: &mut Vec<Option<LocalCubic>>,
) -> Vec<PosePair> {
    let tau_ns = (latency_ms * 1e6).round() as i64;
    if cubics.len() != frames.len() {
        cubics.clear();
        cubics.resize(frames.len(), None);
    }
    frames
        .par_iter()
        .zip(cubics.par_iter_mut())
        .with_min_len(256)
        .filter_map(|(&(s, i), cubic)| {
            let session = sessions.get(s)?;
            let em = session.em.get(i)?;
            let t = em.t_ns.checked_sub(tau_ns)?;
            let reference = pose_in(&session.reference, t, gap, cubic)?;
            Some(PosePair {
                em: em.pose,
                reference,
            })
        })
        .collect()
}

/// [`pairs_of`] for frames paired at this latency only (no cubics kept).
fn pairs_once(
    sessions: &[Session],
    frames: &[(usize, usize)],
    latency_ms: f64,
    gap: GapLimit,
) -> Vec<PosePair> {
    pairs_of(sessions, frames, latency_ms, gap, &mut Vec::new())
}

/// The frames of `frames` that pair at every one of `latencies`.
fn frames_pairing_at(
    sessions: &[Session],
    frames: &[(usize, usize)],
    latencies: &[f64],
    gap: GapLimit,
) -> Vec<(usize, usize)> {
    let taus: Vec<i64> = latencies
        .iter()
        .map(|&l| (l * 1e6).round() as i64)
        .collect();
    frames
        .iter()
        .copied()
        .filter(|&(s, i)| {
            let Some(session) = sessions.get(s) else {
                return false;
            };
            let Some(em) = session.em.get(i) else {
                return false;
            };
            taus.iter().all(|&tau_ns| {
                em.t_ns
                    .checked_sub(tau_ns)
                    .and_then(|t| interpolate(&session.reference, t, gap))
                    .is_some()
            })
        })
        .collect()
}

/// The registration residual at one fixed latency on all pairs (for comparisons such as "with
/// compensation off", `latency_ms = 0`).
pub fn register_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    gap: impl Into<GapLimit>,
    options: &RegistrationOptions,
) -> Result<Registration> {
    let pairs = pose_pairs_at_latency(sessions, latency_ms, gap);
    register(&pairs, options)
}

/// One refinement pass: a fixed objective (frames, start, scale) and its evaluations.
struct Pass<'a> {
    sessions: &'a [Session],
    frames: Vec<(usize, usize)>,
    /// The frames' local cubics (`pairs_of`).
    cubics: Vec<Option<LocalCubic>>,
    start: Registration,
    mm_per_rad: f64,
    delta_mm: f64,
    gap: GapLimit,
    options: RegistrationOptions,
    evaluations: Vec<(f64, f64)>,
    /// Every successful evaluation's minimiser (the warm starts).
    solved: Vec<(f64, Pose, Pose)>,
    best: Option<(f64, f64, Registration)>,
}

impl<'a> Pass<'a> {
    /// Sets up a pass at latency `tau0`: the robust registration there (from `start`) fixes the
    /// start and the scale; the frames are those pairing across `tau0 ± reach_ms`.
    fn new(
        sessions: &'a [Session],
        frames: &[(usize, usize)],
        tau0: f64,
        reach_ms: f64,
        start: &Registration,
        options: &LatencyOptions,
    ) -> Option<Self> {
        let gap = options.gap();
        let frames = frames_pairing_at(
            sessions,
            frames,
            &[tau0 - reach_ms, tau0, tau0 + reach_ms],
            gap,
        );
        let mut cubics = Vec::new();
        let pairs = pairs_of(sessions, &frames, tau0, gap, &mut cubics);
        let start = refine_registration(&pairs, &start.f_a, &start.f_b, &options.registration)
            .ok()
            .unwrap_or_else(|| start.clone());
        let (mp, mr) = median_residuals(&start.f_a, &start.f_b, &pairs, start.sensor);
        let mm_per_rad = match options.registration.orientation_weight_mm_per_rad {
            Some(w) => w,
            None => (mp.max(1e-9) / mr.max(1e-11)).clamp(1.0, 1e4),
        };
        let mut d = combined_residuals(&start.f_a, &start.f_b, &pairs, mm_per_rad, start.sensor);
        d.sort_by(f64::total_cmp);
        let median_d = d.get(d.len() / 2).copied()?;
        let delta_mm = (options.huber_k * median_d).max(1e-9);
        let lm = options.registration.lm_max_iter.clamp(1, 40);
        Some(Pass {
            sessions,
            frames,
            cubics,
            start,
            mm_per_rad,
            delta_mm,
            gap,
            options: options.registration.clone().with_lm_max_iter(lm),
            evaluations: Vec::new(),
            solved: Vec::new(),
            best: None,
        })
    }

    /// The objective `J(τ)` (returned as `√J`, infinite when `τ` cannot be registered).
    ///
    /// Each minimisation starts from the minimiser of the nearest evaluated latency (the pass's
    /// start before the first): the minimum is the same, reached in fewer iterations.
    fn eval(&mut self, tau: f64) -> f64 {
        let pairs = pairs_of(self.sessions, &self.frames, tau, self.gap, &mut self.cubics);
        let start = self
            .solved
            .iter()
            .min_by(|a, b| (a.0 - tau).abs().total_cmp(&(b.0 - tau).abs()))
            .map_or((self.start.f_a, self.start.f_b), |n| (n.1, n.2));
        let (f_a, f_b) = start;
        let r = refine_huber(
            &pairs,
            &f_a,
            &f_b,
            self.mm_per_rad,
            self.delta_mm,
            &self.options,
        )
        .ok()
        .filter(|(_, j)| j.is_finite());
        let value = r.as_ref().map_or(f64::INFINITY, |(_, j)| j.sqrt());
        self.evaluations.push((tau, value));
        if let Some((reg, _)) = r {
            self.solved.push((tau, reg.f_a, reg.f_b));
            if self.best.as_ref().is_none_or(|b| value < b.1) {
                self.best = Some((tau, value, reg));
            }
        }
        value
    }

    /// Golden-section search on `[lo, hi]` down to `tolerance` wide.
    fn golden(&mut self, mut lo: f64, mut hi: f64, tolerance: f64) {
        let golden = 0.5 * (5f64.sqrt() - 1.0);
        let mut x1 = hi - golden * (hi - lo);
        let mut x2 = lo + golden * (hi - lo);
        let mut f1 = self.eval(x1);
        let mut f2 = self.eval(x2);
        while hi - lo > tolerance {
            if f1 <= f2 {
                hi = x2;
                x2 = x1;
                f2 = f1;
                x1 = hi - golden * (hi - lo);
                f1 = self.eval(x1);
            } else {
                lo = x1;
                x1 = x2;
                f1 = f2;
                x2 = lo + golden * (hi - lo);
                f2 = self.eval(x2);
            }
        }
    }

    /// Golden-section search on `centre ± half` (clamped to `[min, max]`), re-centred (at most 4
    /// times) while the best point lies on an edge that is not a range limit.
    fn search(&mut self, centre: f64, half: f64, tolerance: f64, min: f64, max: f64) {
        let mut centre = centre;
        for _ in 0..5 {
            let (lo, hi) = ((centre - half).max(min), (centre + half).min(max));
            self.golden(lo, hi, tolerance);
            let Some(best) = self.best.as_ref().map(|b| b.0) else {
                return;
            };
            let at_lo = best - lo < 2.0 * tolerance && lo > min;
            let at_hi = hi - best < 2.0 * tolerance && hi < max;
            if !(at_lo || at_hi) {
                return;
            }
            centre = best;
        }
    }
}

/// Estimates the latency of the EM frames against the reference over all sessions (one latency
/// for all; pairing never crosses sessions). See the module documentation for the search.
///
/// Errors: [`Error::BadOption`]; [`Error::NoOverlap`] when no candidate yields a registration (the
/// error of the registration at the range's centre is returned instead when there are pairs but
/// the motion cannot be registered, e.g. [`Error::SingleAxisRotation`]).
pub fn estimate_latency(sessions: &[Session], options: &LatencyOptions) -> Result<LatencyEstimate> {
    options.validate()?;
    // The coarse scan: a fast registration from scratch at every candidate (no warm start, so
    // that a wrong region of the scan cannot lead the solver astray): the closed-form steps of
    // the paper only, with two anchors and a few iterations of [14].
    let coarse_opts = coarse_options(options);
    let coarse_frames = frame_subsample(sessions, options.coarse_pairs);
    let steps = ((options.max_ms - options.min_ms) / options.step_ms).floor() as usize;
    // The candidates are independent: registered at once (rayon), taken in latency order.
    let scanned: Vec<Option<(f64, Registration)>> = (0..=steps)
        .into_par_iter()
        .map(|i| {
            let tau = options.min_ms + i as f64 * options.step_ms;
            let pairs = pairs_once(sessions, &coarse_frames, tau, options.gap());
            let reg = register(&pairs, &coarse_opts).ok()?;
            reg.residual.rms_mm.is_finite().then_some((tau, reg))
        })
        .collect();
    let mut curve = Vec::with_capacity(steps + 1);
    let mut best: Option<(f64, f64, Registration)> = None;
    for (tau, reg) in scanned.into_iter().flatten() {
        let r = reg.residual.rms_mm;
        curve.push((tau, r));
        if best.as_ref().is_none_or(|b| r < b.1) {
            best = Some((tau, r, reg));
        }
    }
    let Some((coarse_best, _, coarse_reg)) = best else {
        let centre = 0.5 * (options.min_ms + options.max_ms);
        let pairs = pose_pairs_at_latency(sessions, centre, options.gap());
        if !pairs.is_empty() {
            register(&pairs, &options.registration)?;
        }
        return Err(no_overlap(options));
    };
    let frames = frame_subsample(sessions, options.refine_pairs);
    let (min, max, step, tol) = (
        options.min_ms,
        options.max_ms,
        options.step_ms,
        options.tolerance_ms,
    );
    // Pass 1: within two coarse steps of the scan's best (the subsampled closed-form curve may put
    // its minimum a step off), to a tenth of a step.
    let mut first = Pass::new(
        sessions,
        &frames,
        coarse_best,
        3.0 * step,
        &coarse_reg,
        options,
    )
    .ok_or_else(|| no_overlap(options))?;
    first.search(coarse_best, 2.0 * step, tol.max(0.1 * step), min, max);
    let (tau1, start1) = match first.best {
        Some((t, _, reg)) => (t, reg),
        None => (coarse_best, first.start),
    };
    let near = final_pass(sessions, &frames, tau1, &start1, options)?;
    Ok(LatencyEstimate {
        curve,
        coarse_best_ms: coarse_best,
        ..near
    })
}

/// Re-estimates a latency known to lie near `latency_ms` (a refinement round of the fit, after the
/// frames were corrected): no coarse scan and no first pass. The closed-form registration of the
/// coarse subsample at `latency_ms` starts the final pass of [`estimate_latency`] there (search
/// within half a step, re-centred at an edge, then the check on both sides), bounded by the
/// options' range. The estimate's [`curve`](LatencyEstimate::curve) is empty and its
/// [`coarse_best_ms`](LatencyEstimate::coarse_best_ms) is `latency_ms`.
///
/// Errors: as [`estimate_latency`]; also the registration's error when the frames at
/// `latency_ms` cannot be registered.
pub fn estimate_latency_near(
    sessions: &[Session],
    latency_ms: f64,
    options: &LatencyOptions,
) -> Result<LatencyEstimate> {
    check_near(latency_ms, options)?;
    let coarse_frames = frame_subsample(sessions, options.coarse_pairs);
    let pairs = pairs_once(sessions, &coarse_frames, latency_ms, options.gap());
    if pairs.is_empty() {
        return Err(no_overlap(options));
    }
    let start = register(&pairs, &coarse_options(options))?;
    estimate_latency_near_from(sessions, latency_ms, &start, options)
}

/// The options' checks of [`estimate_latency_near`]: valid, and `latency_ms` within their range.
fn check_near(latency_ms: f64, options: &LatencyOptions) -> Result<()> {
    options.validate()?;
    if !(options.min_ms..=options.max_ms).contains(&latency_ms) {
        return Err(Error::BadOption {
            what: "latency_ms (outside the range)",
            value: latency_ms,
        });
    }
    Ok(())
}

/// [`estimate_latency_near`] started from a known registration (`start`, e.g. the previous
/// refinement round's, near the solution at `latency_ms`) instead of the coarse subsample's
/// closed-form one: the final pass's robust registration at `latency_ms` refines `start`.
///
/// Errors: as [`estimate_latency_near`].
pub fn estimate_latency_near_from(
    sessions: &[Session],
    latency_ms: f64,
    start: &Registration,
    options: &LatencyOptions,
) -> Result<LatencyEstimate> {
    check_near(latency_ms, options)?;
    let frames = frame_subsample(sessions, options.refine_pairs);
    final_pass(sessions, &frames, latency_ms, start, options)
}

/// The registration options of the coarse scan: the closed-form steps of the paper only, with two
/// anchors and a few iterations of \[14\].
fn coarse_options(options: &LatencyOptions) -> RegistrationOptions {
    options
        .registration
        .clone()
        .with_anchors(options.registration.anchors.min(2))
        .with_max_iter(options.registration.max_iter.min(8))
        .with_refine(false)
}

fn no_overlap(options: &LatencyOptions) -> Error {
    Error::NoOverlap {
        min_ms: options.min_ms,
        max_ms: options.max_ms,
        max_gap_ms: options.max_gap_ns as f64 / 1e6,
    }
}

/// Pass 2 of the search (the scale and the start taken at `tau1` from `start1`, within half a
/// step of it), the check of the curve on both sides of its answer, and the registration at the
/// estimate. The estimate's curve is left empty and its coarse best is `tau1`.
fn final_pass(
    sessions: &[Session],
    frames: &[(usize, usize)],
    tau1: f64,
    start1: &Registration,
    options: &LatencyOptions,
) -> Result<LatencyEstimate> {
    let (min, max, step, tol) = (
        options.min_ms,
        options.max_ms,
        options.step_ms,
        options.tolerance_ms,
    );
    let mut pass = Pass::new(sessions, frames, tau1, 2.0 * step, start1, options)
        .ok_or_else(|| no_overlap(options))?;
    pass.search(tau1, 0.5 * step, tol, min, max);
    // Check the curve on both sides of the answer; restart from a lower point if there is one.
    for _ in 0..3 {
        let Some(t) = pass.best.as_ref().map(|b| b.0) else {
            break;
        };
        let before = pass.best.as_ref().map_or(f64::INFINITY, |b| b.1);
        for off in [0.25 * tol, tol, 3.0 * tol, 1.0, 3.0] {
            for tau in [t - off, t + off] {
                if (min..=max).contains(&tau) {
                    pass.eval(tau);
                }
            }
        }
        let Some((t_new, v_new)) = pass.best.as_ref().map(|b| (b.0, b.1)) else {
            break;
        };
        if v_new >= before {
            break;
        }
        pass.search(t_new, (t_new - t).abs().max(tol), tol, min, max);
    }
    let (latency_ms, residual_mm, huber_reg) = pass.best.ok_or_else(|| no_overlap(options))?;
    let pairs = pairs_of(
        sessions,
        &pass.frames,
        latency_ms,
        options.gap(),
        &mut pass.cubics,
    );
    let registration = refine_registration(
        &pairs,
        &huber_reg.f_a,
        &huber_reg.f_b,
        &options.registration,
    )?;
    let paired = count_pairs_at_latency(sessions, latency_ms, options.gap());
    Ok(LatencyEstimate {
        latency_ms,
        residual_mm,
        curve: Vec::new(),
        refinement: pass.evaluations,
        coarse_best_ms: tau1,
        huber_delta_mm: pass.delta_mm,
        orientation_weight_mm_per_rad: pass.mm_per_rad,
        registration,
        pairs: paired,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interp::interpolate;
    use crate::registration::testgen::{
        Noise, generate, perturb, random_f_a_f_b, random_rotation, reference_of,
    };
    use crate::{Pose, Stamped};
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use std::f64::consts::TAU;

    /// Hand-held-like motion: a 2.5 Hz sweep with rotation, plus slower wander on other axes.
    fn motion(s: f64, base: &UnitQuaternion<f64>) -> Pose {
        let p = Vector3::new(
            60.0 * (TAU * 2.5 * s).sin() + 20.0 * (TAU * 0.37 * s).sin(),
            40.0 * (TAU * 0.23 * s + 1.0).sin(),
            -250.0 + 30.0 * (TAU * 0.31 * s + 2.0).sin(),
        );
        let r = Vector3::new(
            0.5 * (TAU * 0.41 * s).sin(),
            0.4 * (TAU * 0.53 * s + 0.5).sin(),
            0.3 * (TAU * 2.5 * s).sin(),
        );
        Pose::from_parts(p.into(), base * UnitQuaternion::from_scaled_axis(r))
    }

    /// Clock and noise of a simulated recording.
    #[derive(Clone, Copy)]
    struct Rig {
        em_hz: f64,
        ref_hz: f64,
        /// EM position (mm) and orientation (deg) noise, per axis.
        em_noise: (f64, f64),
        /// Reference position (mm) and orientation (deg) noise, per axis.
        ref_noise: (f64, f64),
        /// Host receive-time jitter, s (Gaussian sd).
        jitter_s: f64,
    }

    impl Rig {
        fn noisy(em_hz: f64) -> Self {
            Rig {
                em_hz,
                ref_hz: 60.0,
                em_noise: (0.06, 0.02),
                ref_noise: (0.03, 0.01),
                jitter_s: 0.5e-3,
            }
        }
        fn noise_free(em_hz: f64) -> Self {
            Rig {
                em_noise: (0.0, 0.0),
                ref_noise: (0.0, 0.0),
                jitter_s: 0.0,
                ..Rig::noisy(em_hz)
            }
        }
    }

    /// A session of `seconds` following the true sensor path `motion` (in `G`): EM and reference
    /// on different clocks (rates 3e-4 fast and 2e-4 slow, offset phases), EM lagging by
    /// `latency_ms`.
    fn record(
        motion: &dyn Fn(f64) -> Pose,
        (f_a, f_b): (Pose, Pose),
        seconds: f64,
        latency_ms: f64,
        rig: Rig,
        seed: u64,
        host_offset_ns: i64,
    ) -> Session {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let jitter = Normal::new(0.0, rig.jitter_s).unwrap();
        let em_rate = rig.em_hz * (1.0 + 3e-4);
        let ref_rate = rig.ref_hz * (1.0 - 2e-4);
        let (em_phase, ref_phase) = (0.0123, 0.0041);
        let host = |s: f64| host_offset_ns + (s * 1e9).round() as i64;
        let mut em = Vec::new();
        let mut reference = Vec::new();
        for i in 0.. {
            let s = em_phase + i as f64 / em_rate;
            if s > seconds {
                break;
            }
            let pose = perturb(&motion(s), rig.em_noise.0, rig.em_noise.1, &mut rng);
            let t = s + latency_ms * 1e-3 + jitter.sample(&mut rng);
            em.push(Stamped {
                t_ns: host(t),
                pose,
            });
        }
        for j in 0.. {
            let s = ref_phase + j as f64 / ref_rate;
            if s > seconds {
                break;
            }
            let truth = reference_of(&f_a, &f_b, &motion(s));
            let pose = perturb(&truth, rig.ref_noise.0, rig.ref_noise.1, &mut rng);
            let t = s + jitter.sample(&mut rng);
            reference.push(Stamped {
                t_ns: host(t),
                pose,
            });
        }
        Session::new(em, reference)
    }

    /// A dynamic session (the 2.5 Hz sweep of [`motion`]), EM at 40 Hz and reference at 60 Hz with
    /// default noise and 0.5 ms jitter.
    fn session(seconds: f64, latency_ms: f64, seed: u64, host_offset_ns: i64) -> Session {
        let transforms = random_f_a_f_b(&mut ChaCha8Rng::seed_from_u64(42));
        let base = random_rotation(&mut ChaCha8Rng::seed_from_u64(43));
        record(
            &|s| motion(s, &base),
            transforms,
            seconds,
            latency_ms,
            Rig::noisy(40.0),
            seed,
            host_offset_ns,
        )
    }

    /// Static registration poses (random in a 200 mm cube, ±40° about each axis): each held for
    /// `hold_s`, then left for the next one over `move_s` with a minimum-jerk profile (linear in
    /// position, SLERP in rotation); the session starts and ends with a hold.
    fn static_session(
        poses: usize,
        (hold_s, move_s): (f64, f64),
        latency_ms: f64,
        rig: Rig,
        seed: u64,
    ) -> Session {
        let g = generate(poses, seed, Noise::none());
        let keys = g.truth_em.clone();
        let cycle = hold_s + move_s;
        let path = move |s: f64| -> Pose {
            let k = (s / cycle).floor().max(0.0) as usize;
            let within = s - k as f64 * cycle;
            let last = keys.len() - 1;
            let from = keys[k.min(last)];
            if within < hold_s || k >= last {
                return from;
            }
            let to = keys[k + 1];
            let x = (within - hold_s) / move_s;
            let m = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
            let p = from.translation.vector.lerp(&to.translation.vector, m);
            Pose::from_parts(p.into(), from.rotation.slerp(&to.rotation, m))
        };
        record(
            &path,
            (g.f_a, g.f_b),
            poses as f64 * cycle - move_s,
            latency_ms,
            rig,
            seed + 1000,
            1_700_000_000_000_000_000,
        )
    }

    /// The estimate is the lowest point of the reported refinement curve, the reported residual is
    /// the objective there, and the curve rises on both sides of it.
    fn assert_consistent(est: &LatencyEstimate) {
        let at = est
            .refinement
            .iter()
            .find(|p| p.0 == est.latency_ms)
            .expect("the estimate is an evaluated point");
        assert_eq!(at.1, est.residual_mm);
        assert!(est.refinement.iter().all(|p| p.1 >= est.residual_mm));
        for side in [-1.0, 1.0] {
            let far = est
                .refinement
                .iter()
                .filter(|p| side * (p.0 - est.latency_ms) >= 0.9)
                .map(|p| p.1)
                .fold(f64::INFINITY, f64::min);
            assert!(
                far.is_finite() && far > est.residual_mm,
                "no higher point ≥ 0.9 ms on side {side}: {far} vs {}",
                est.residual_mm
            );
        }
    }

    /// Estimates on `sessions` with the default options and checks the answer against `true_ms`
    /// within `tol_ms`, and the reported curve with [`assert_consistent`].
    fn check(sessions: &[Session], true_ms: f64, tol_ms: f64, what: &str) -> LatencyEstimate {
        let est = estimate_latency(sessions, &LatencyOptions::default()).unwrap();
        eprintln!(
            "{what}: {} ms (true {true_ms}, coarse {}), residual {} mm, δ {} mm, {} evaluations",
            est.latency_ms,
            est.coarse_best_ms,
            est.residual_mm,
            est.huber_delta_mm,
            est.refinement.len()
        );
        assert!(
            (est.latency_ms - true_ms).abs() < tol_ms,
            "{what}: estimated {} ms, true {true_ms} ms",
            est.latency_ms
        );
        assert_consistent(&est);
        est
    }

    #[test]
    fn static_noise_free_within_0_2_ms() {
        // The reported bug: on noise-free hold-and-move data the median-scaled robust objective
        // was flat (moving frames weighted ~0) and the estimate landed ~3 ms off.
        let s = static_session(60, (1.0, 0.7), 83.7, Rig::noise_free(40.0), 11);
        check(&[s], 83.7, 0.2, "static noise-free");
    }

    #[test]
    fn static_default_noise_within_1_ms() {
        let mut rig = Rig::noisy(40.0);
        rig.jitter_s = 1e-3;
        let s = static_session(60, (1.0, 0.7), 83.7, rig, 12);
        check(&[s], 83.7, 1.0, "static noisy");
    }

    #[test]
    fn spread_of_latencies_and_rates() {
        // (true latency ms, EM rate Hz, noise-free)
        let cases = [
            (-40.0, 40.0, false),
            (0.0, 40.0, true),
            (17.3, 66.0, false),
            (150.0, 40.0, false),
            (260.0, 66.0, true),
            (-212.9, 25.0, false),
        ];
        for (k, (true_ms, hz, clean)) in cases.into_iter().enumerate() {
            let rig = if clean {
                Rig::noise_free(hz)
            } else {
                Rig::noisy(hz)
            };
            let s = static_session(25, (1.5, 0.6), true_ms, rig, 20 + k as u64);
            let tol = if clean { 0.2 } else { 1.0 };
            check(&[s], true_ms, tol, &format!("static at {hz} Hz"));
        }
    }

    #[test]
    fn dynamic_latency_within_one_ms() {
        let true_ms = 83.7;
        let sessions = [
            session(7.0, true_ms, 1, 1_700_000_000_000_000_000),
            session(4.0, true_ms, 2, 1_700_000_100_000_000_000),
        ];
        let est = estimate_latency(&sessions, &LatencyOptions::default()).unwrap();
        assert!(
            (est.latency_ms - true_ms).abs() < 1.0,
            "estimated {} ms, true {true_ms} ms",
            est.latency_ms
        );
        assert!((est.coarse_best_ms - true_ms).abs() <= 5.0);
        assert_eq!(est.curve.len(), 121);
        // The scan is a real curve: far delays are much worse than the best.
        let worst = est.curve.iter().map(|c| c.1).fold(0.0, f64::max);
        assert!(
            worst > 10.0 * est.residual_mm,
            "{worst} vs {}",
            est.residual_mm
        );

        // Compensation off (τ = 0) is at least twice as bad on all pairs.
        let opts = RegistrationOptions::default();
        let off = register_at_latency(&sessions, 0.0, DEFAULT_MAX_GAP_NS, &opts).unwrap();
        let on = register_at_latency(&sessions, est.latency_ms, DEFAULT_MAX_GAP_NS, &opts).unwrap();
        let mean = |r: &Registration| r.residual.mean_abs_mm.iter().sum::<f64>();
        assert!(
            mean(&off) >= 2.0 * mean(&on),
            "off {:?} on {:?}",
            off.residual.mean_abs_mm,
            on.residual.mean_abs_mm
        );
    }

    #[test]
    fn the_near_search_agrees_with_the_full_search() {
        let true_ms = 41.3;
        let sessions = [session(6.0, true_ms, 6, 0)];
        let full = estimate_latency(&sessions, &LatencyOptions::default()).unwrap();
        // As the fit's refinement rounds call it: ±10 ms, 1 ms steps, started 0.4 ms off.
        let opts = LatencyOptions::default()
            .with_range_ms(full.latency_ms - 10.0, full.latency_ms + 10.0)
            .with_step_ms(1.0);
        let near = estimate_latency_near(&sessions, full.latency_ms + 0.4, &opts).unwrap();
        assert!(
            (near.latency_ms - full.latency_ms).abs() <= 0.1,
            "near {} vs full {} ms",
            near.latency_ms,
            full.latency_ms
        );
        assert!((near.latency_ms - true_ms).abs() < 1.0);
        assert!(near.curve.is_empty());
        assert_consistent(&near);
        let outside = estimate_latency_near(&sessions, 100.0, &opts);
        assert!(matches!(outside, Err(Error::BadOption { .. })));
    }

    #[test]
    fn periodic_motion_has_false_minima_that_the_scan_avoids() {
        // A sweep-dominated session: the residual curve has local minima about a period apart.
        let true_ms = 80.0;
        let sessions = [session(8.0, true_ms, 3, 0)];
        let est = estimate_latency(&sessions, &LatencyOptions::default()).unwrap();
        assert!((est.latency_ms - true_ms).abs() < 1.0, "{}", est.latency_ms);
        let c = &est.curve;
        let local_minima: Vec<f64> = (1..c.len() - 1)
            .filter(|&i| c[i].1 < c[i - 1].1 && c[i].1 < c[i + 1].1)
            .map(|i| c[i].0)
            .filter(|tau| (tau - true_ms).abs() > 50.0)
            .collect();
        assert!(
            !local_minima.is_empty(),
            "expected false local minima on periodic motion"
        );
        // A local search started at such a minimum would stay there; the global scan does not.
        for tau in local_minima {
            let r = c.iter().find(|p| p.0 == tau).map(|p| p.1).unwrap();
            assert!(r > 2.0 * est.residual_mm);
        }
    }

    #[test]
    fn glitches_do_not_move_the_latency() {
        let true_ms = 62.4;
        let mut s = session(6.0, true_ms, 5, 0);
        // Every 20th EM frame (5 %) jumps 20 mm and turns 10°.
        for (i, e) in s.em.iter_mut().enumerate().filter(|(i, _)| i % 20 == 7) {
            let dir = Vector3::new(1.0, -2.0, 0.5).normalize() * 20.0;
            let turn = UnitQuaternion::from_scaled_axis(
                Vector3::new(0.3, 1.0, (i % 3) as f64).normalize() * 10f64.to_radians(),
            );
            e.pose = Pose::from_parts(
                (e.pose.translation.vector + dir).into(),
                e.pose.rotation * turn,
            );
        }
        let est = estimate_latency(&[s], &LatencyOptions::default()).unwrap();
        assert!(
            (est.latency_ms - true_ms).abs() < 1.0,
            "estimated {} ms, true {true_ms} ms",
            est.latency_ms
        );
        let rejected = est
            .registration
            .weights
            .iter()
            .filter(|&&w| w < 0.05)
            .count();
        assert!(rejected >= 10, "only {rejected} frames rejected");
    }

    #[test]
    fn reference_gap_of_600_ms_is_not_interpolated_across() {
        let mut s = session(4.0, 0.0, 4, 0);
        let t0 = s.reference[0].t_ns + 2_000_000_000;
        let t1 = t0 + 600_000_000;
        s.reference.retain(|r| r.t_ns < t0 || r.t_ns > t1);
        let inside: Vec<usize> =
            s.em.iter()
                .enumerate()
                .filter(|(_, e)| e.t_ns > t0 + 20_000_000 && e.t_ns < t1 - 20_000_000)
                .map(|(i, _)| i)
                .collect();
        assert!(inside.len() > 15);
        let pairs =
            crate::interp::pair_at_latency(std::slice::from_ref(&s), 0.0, DEFAULT_MAX_GAP_NS);
        assert!(pairs.iter().all(|p| !inside.contains(&p.1)));
        assert!(pairs.len() + inside.len() + 8 >= s.em.len());
        let mid = (t0 + t1) / 2;
        assert!(interpolate(&s.reference, mid, DEFAULT_MAX_GAP_NS).is_none());
        assert!(interpolate(&s.reference, mid, 700_000_000).is_some());
    }

    #[test]
    fn refuses_bad_options_and_empty_input() {
        let bad = LatencyOptions::default().with_range_ms(10.0, -10.0);
        assert!(matches!(
            estimate_latency(&[], &bad),
            Err(Error::BadOption { .. })
        ));
        assert!(matches!(
            estimate_latency(&[], &LatencyOptions::default()),
            Err(Error::NoOverlap { .. })
        ));
    }
}
