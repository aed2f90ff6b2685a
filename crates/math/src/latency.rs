//! Latency estimation (`method.md` "Latency"): for a candidate delay `τ`, every EM frame logged at
//! `t` pairs with the reference interpolated at `t − τ`; the registration residual is a function of
//! `τ`, and the estimate is its minimiser.
//!
//! The search is global then local: a coarse scan over `[min_ms, max_ms]` with a step well under the
//! motion's period (default 5 ms), each point a fast registration on an even subsample of the
//! pairs, so that periodic motion (whose residual curve has a local minimum every half period)
//! cannot trap it; then golden-section refinement within two coarse steps of the best scan point
//! on (a larger subsample of) the full data, to well under 1 ms, each evaluation warm-starting the
//! joint robust refinement from one fixed start (the coarse solution refined at the coarse minimum).
//! The objective is the robust-weighted RMS position residual of the registration, so a few glitches
//! do not move the minimum.

use crate::interp::{DEFAULT_MAX_GAP_NS, Session, pair_at_latency};
use crate::registration::{
    PosePair, Registration, RegistrationOptions, refine_registration, register,
};
use crate::{Error, Result};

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
    /// Pairs (evenly subsampled) per coarse registration. 100.
    pub coarse_pairs: usize,
    /// Pairs (evenly subsampled) per refinement registration and for the final one. 3000.
    pub refine_pairs: usize,
    /// Registration options. The coarse scan uses the closed-form steps only (at most 2 anchors
    /// and 8 iterations of \[14\]); the start of the refinement is the coarse solution refined with
    /// these options; each refinement evaluation warm-starts the joint LM step from that start
    /// (one robust reweighting from the start's residuals, at most 8 LM iterations).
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
            coarse_pairs: 100,
            refine_pairs: 3000,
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
        if self.coarse_pairs < 3 || self.refine_pairs < 3 {
            return bad(
                "coarse_pairs/refine_pairs",
                self.coarse_pairs.min(self.refine_pairs) as f64,
            );
        }
        Ok(())
    }
}

/// The result of [`estimate_latency`].
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyEstimate {
    /// The estimated latency, ms (`> 0`: the EM tracker lags).
    pub latency_ms: f64,
    /// The objective (robust-weighted RMS position residual, mm) at the estimate.
    pub residual_mm: f64,
    /// The coarse scan: `(latency ms, residual mm)` for every candidate that could be registered.
    pub curve: Vec<(f64, f64)>,
    /// The refinement's evaluations, `(latency ms, residual mm)`, in evaluation order.
    pub refinement: Vec<(f64, f64)>,
    /// The best point of the coarse scan, ms.
    pub coarse_best_ms: f64,
    /// The registration at the estimate (on up to `refine_pairs` pairs).
    pub registration: Registration,
    /// Number of pairs at the estimate (before subsampling).
    pub pairs: usize,
}

/// Every `len / n`-th element, at most `n` of them (all when `len <= n`).
fn subsample(pairs: &[(usize, usize, PosePair)], n: usize) -> Vec<PosePair> {
    if pairs.len() <= n {
        return pairs.iter().map(|p| p.2).collect();
    }
    (0..n)
        .filter_map(|i| pairs.get(i * pairs.len() / n).map(|p| p.2))
        .collect()
}

/// Registers at one candidate latency, from scratch or (with `start`) by refinement of a nearby
/// solution; `None` when there are too few pairs or the motion at that delay cannot be registered.
fn evaluate(
    sessions: &[Session],
    latency_ms: f64,
    max_gap_ns: i64,
    n: usize,
    options: &RegistrationOptions,
    start: Option<&Registration>,
) -> Option<(f64, Registration, usize)> {
    let all = pair_at_latency(sessions, latency_ms, max_gap_ns);
    let pairs = subsample(&all, n);
    let reg = match start {
        Some(s) => refine_registration(&pairs, &s.f_a, &s.f_b, options),
        None => register(&pairs, options),
    }
    .ok()?;
    reg.weighted_rms_mm
        .is_finite()
        .then_some((reg.weighted_rms_mm, reg, all.len()))
}

/// The registration residual at one fixed latency on all pairs (for comparisons such as "with
/// compensation off", `latency_ms = 0`).
pub fn register_at_latency(
    sessions: &[Session],
    latency_ms: f64,
    max_gap_ns: i64,
    options: &RegistrationOptions,
) -> Result<Registration> {
    let pairs: Vec<PosePair> = pair_at_latency(sessions, latency_ms, max_gap_ns)
        .into_iter()
        .map(|p| p.2)
        .collect();
    register(&pairs, options)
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
    let coarse_opts = options
        .registration
        .clone()
        .with_anchors(options.registration.anchors.min(2))
        .with_max_iter(options.registration.max_iter.min(8))
        .with_refine(false);
    // The refinement's evaluations warm-start the joint LM step from one fixed start.
    let local_opts = options
        .registration
        .clone()
        .with_robust_rounds(1)
        .with_lm_max_iter(options.registration.lm_max_iter.min(8));
    let steps = ((options.max_ms - options.min_ms) / options.step_ms).floor() as usize;
    let mut curve = Vec::with_capacity(steps + 1);
    let mut best: Option<(f64, f64, Registration)> = None;
    for i in 0..=steps {
        let tau = options.min_ms + i as f64 * options.step_ms;
        if let Some((r, reg, _)) = evaluate(
            sessions,
            tau,
            options.max_gap_ns,
            options.coarse_pairs,
            &coarse_opts,
            None,
        ) {
            curve.push((tau, r));
            if best.as_ref().is_none_or(|b| r < b.1) {
                best = Some((tau, r, reg));
            }
        }
    }
    let no_overlap = Error::NoOverlap {
        min_ms: options.min_ms,
        max_ms: options.max_ms,
        max_gap_ms: options.max_gap_ns as f64 / 1e6,
    };
    let Some((coarse_best, _, coarse_reg)) = best else {
        let centre = 0.5 * (options.min_ms + options.max_ms);
        let pairs: Vec<PosePair> = pair_at_latency(sessions, centre, options.max_gap_ns)
            .into_iter()
            .map(|p| p.2)
            .collect();
        if !pairs.is_empty() {
            register(&pairs, &options.registration)?;
        }
        return Err(no_overlap);
    };
    // The start of every refinement evaluation: the coarse solution refined on the larger sample
    // at the coarse minimum (one fixed start keeps the objective a function of τ alone).
    let start = evaluate(
        sessions,
        coarse_best,
        options.max_gap_ns,
        options.refine_pairs,
        &options.registration,
        Some(&coarse_reg),
    )
    .map_or(coarse_reg, |e| e.1);

    // Golden-section search within two coarse steps either side of the best scan point (the
    // subsampled coarse objective may put its minimum a step off the full data's).
    let mut refinement = Vec::new();
    let f = |tau: f64, refinement: &mut Vec<(f64, f64)>| -> f64 {
        let r = evaluate(
            sessions,
            tau,
            options.max_gap_ns,
            options.refine_pairs,
            &local_opts,
            Some(&start),
        )
        .map_or(f64::INFINITY, |e| e.0);
        refinement.push((tau, r));
        r
    };
    let golden = 0.5 * (5f64.sqrt() - 1.0);
    let mut lo = (coarse_best - 2.0 * options.step_ms).max(options.min_ms);
    let mut hi = (coarse_best + 2.0 * options.step_ms).min(options.max_ms);
    let mut x1 = hi - golden * (hi - lo);
    let mut x2 = lo + golden * (hi - lo);
    let mut f1 = f(x1, &mut refinement);
    let mut f2 = f(x2, &mut refinement);
    while hi - lo > options.tolerance_ms {
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - golden * (hi - lo);
            f1 = f(x1, &mut refinement);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + golden * (hi - lo);
            f2 = f(x2, &mut refinement);
        }
    }
    let mid = 0.5 * (lo + hi);
    let (latency_ms, (residual_mm, registration, pairs)) = match evaluate(
        sessions,
        mid,
        options.max_gap_ns,
        options.refine_pairs,
        &local_opts,
        Some(&start),
    ) {
        Some(e) => (mid, e),
        None => {
            let e = evaluate(
                sessions,
                coarse_best,
                options.max_gap_ns,
                options.refine_pairs,
                &local_opts,
                Some(&start),
            )
            .ok_or(no_overlap)?;
            (coarse_best, e)
        }
    };
    Ok(LatencyEstimate {
        latency_ms,
        residual_mm,
        curve,
        refinement,
        coarse_best_ms: coarse_best,
        registration,
        pairs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::interp::interpolate;
    use crate::registration::testgen::{perturb, random_f_a_f_b, random_rotation, reference_of};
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

    /// A dynamic session: EM at 40 Hz and reference at 60 Hz on different clocks (rates and
    /// offsets), Gaussian logging jitter, EM lagging by `latency_ms`.
    fn session(seconds: f64, latency_ms: f64, seed: u64, host_offset_ns: i64) -> Session {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (f_a, f_b) = random_f_a_f_b(&mut ChaCha8Rng::seed_from_u64(42));
        let base = random_rotation(&mut ChaCha8Rng::seed_from_u64(43));
        let jitter = Normal::new(0.0, 0.5e-3).unwrap();
        let mut em = Vec::new();
        let mut reference = Vec::new();
        let em_rate = 40.0 * (1.0 + 3e-4);
        let ref_rate = 60.0 * (1.0 - 2e-4);
        let (em_phase, ref_phase) = (0.0123, 0.0041);
        let host = |s: f64| host_offset_ns + (s * 1e9).round() as i64;
        let mut i = 0;
        loop {
            let s = em_phase + i as f64 / em_rate;
            if s > seconds {
                break;
            }
            let pose = perturb(&motion(s, &base), 0.06, 0.02, &mut rng);
            let t = s + latency_ms * 1e-3 + jitter.sample(&mut rng);
            em.push(Stamped {
                t_ns: host(t),
                pose,
            });
            i += 1;
        }
        let mut j = 0;
        loop {
            let s = ref_phase + j as f64 / ref_rate;
            if s > seconds {
                break;
            }
            let truth = reference_of(&f_a, &f_b, &motion(s, &base));
            let pose = perturb(&truth, 0.03, 0.01, &mut rng);
            let t = s + jitter.sample(&mut rng);
            reference.push(Stamped {
                t_ns: host(t),
                pose,
            });
            j += 1;
        }
        Session::new(em, reference)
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
        let pairs = pair_at_latency(std::slice::from_ref(&s), 0.0, DEFAULT_MAX_GAP_NS);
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
