//! The steps of [`super::fit`]: the inputs (pairing, sessions), the first latency and
//! registration, the refinement rounds, the model choice.

use emcal_math::correction::{Corrector, SafetyBound};
use emcal_math::field::{
    self, CvReport, CvScore, ErrorField as _, ErrorSample, Filled, FitOptions as FieldOptions,
    Model, ModelSpec, RobustOptions, SampleSensor, SensorOffsets, fit_model,
};
use emcal_math::registration::five_dof::{self, FillSpec};
use emcal_math::registration::{self, PosePair, Registration, RegistrationOptions, SensorKind};
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use emcal_math::{
    LatencyEstimate, LatencyOptions, Session, TruthNoise, estimate_latency,
    estimate_latency_near_from, normalised_weights, pair_with_variances, pose_pairs_at_latency,
};

use super::options::{FitOptions, ORIENTATION_WEIGHT_MM_PER_RAD, REFINE_LATENCY_SPAN_MS, RefineOn};
use crate::clock::Timing;
use crate::handle::Handle;
use std::path::PathBuf;

use crate::logs::LogData;
use crate::pairing::{Pairing, PairingChoice, resolve_pairing};
use crate::tracks::{REFERENCE_GAP, corrected_sessions_as, sessions};
use crate::{CV_FOLDS, Error, MIN_FIT_SAMPLES, Result};

/// The logs of a fit as sessions under one pairing (the logs' frames are dropped once their
/// sessions are built).
#[derive(Debug)]
pub struct Inputs {
    /// The calibration logs' paths.
    pub calibration: Vec<PathBuf>,
    /// The registration logs' paths (empty: the calibration logs serve).
    pub registration: Vec<PathBuf>,
    /// The EM system's serial number over the logs ([`LogData::serial`]: the first one found).
    pub serial: Option<String>,
    /// The pairing, over all logs.
    pub pairing: Pairing,
    /// The sessions of the first sensor.
    pub sessions: SessionSets,
    /// What the truth of a calibration frame is uncertain by (its weight in the fit).
    pub noise: TruthNoise,
    /// Further EM sensors of the calibration body (`--em-tool` repeated), each registered against
    /// the first sensor's `F_A`; their error samples join the first one's in one field.
    pub more: Vec<Sensor>,
}

/// A further EM sensor of the calibration body: its pairing and sessions.
#[derive(Debug)]
pub struct Sensor {
    /// Its pairing (the first sensor's reference bodies).
    pub pairing: Pairing,
    /// Its sessions.
    pub sessions: SessionSets,
}

/// The sessions of one sensor over the logs of a fit (module docs of `fit`), each stored once:
/// the registration logs' then the calibration logs', the two sets being slices of the whole
/// (without registration logs the calibration logs' sessions are both).
#[derive(Debug)]
pub struct SessionSets {
    all: Vec<Session>,
    // The calibration sessions are `all[cal_start..]`, the registration sessions `all[..reg_end]`.
    cal_start: usize,
    reg_end: usize,
}

impl SessionSets {
    /// The sessions of a pairing over these logs.
    fn new(calibration: &[LogData], registration: &[LogData], pairing: &Pairing) -> Result<Self> {
        let cal = sessions(calibration, pairing)?;
        if registration.is_empty() {
            return Ok(SessionSets {
                cal_start: 0,
                reg_end: cal.len(),
                all: cal,
            });
        }
        let mut all = sessions(registration, pairing)?;
        let reg_end = all.len();
        all.extend(cal);
        Ok(SessionSets {
            all,
            cal_start: reg_end,
            reg_end,
        })
    }

    /// The calibration logs' sessions.
    pub fn calibration(&self) -> &[Session] {
        self.all.get(self.cal_start..).unwrap_or(&[])
    }

    /// The registration logs' sessions (the calibration logs' without registration logs).
    pub fn registration(&self) -> &[Session] {
        self.all.get(..self.reg_end).unwrap_or(&[])
    }

    /// Every session: registration then calibration.
    pub fn all(&self) -> &[Session] {
        &self.all
    }

    /// The registration logs' part of sessions made one for one from [`SessionSets::all`] (the
    /// corrected frames of `tracks::corrected_sessions_as`).
    fn registration_of<'a>(&self, made_from_all: &'a [Session]) -> &'a [Session] {
        made_from_all.get(..self.reg_end).unwrap_or(&[])
    }
}

/// The residual timing error of a frame timed by its device's clock (s): the clock line's own
/// error is microseconds; this is the latency estimate's resolution (0.1 ms) and a margin.
pub const DEVICE_TIMING_SIGMA_S: f64 = 0.2e-3;
/// The timing error of a frame timed by its host arrival (s): a nominal USB-serial jitter.
pub const HOST_TIMING_SIGMA_S: f64 = 2e-3;

fn names(paths: &[PathBuf]) -> String {
    paths
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

impl Inputs {
    /// Pairs the tools over every log and builds the sessions; the logs are dropped after.
    pub fn new(
        calibration: Vec<LogData>,
        registration: Vec<LogData>,
        choice: &PairingChoice,
        timing: Timing,
    ) -> Result<Inputs> {
        let all: Vec<&LogData> = calibration.iter().chain(registration.iter()).collect();
        let pairing = resolve_pairing(&all, choice)?;
        tracing::info!(
            em_tool = %Handle(pairing.em_tool),
            ref_tool = %Handle(pairing.ref_tool),
            ref_base = ?pairing.ref_base.map(|h| Handle(h).to_string()),
            "pairing"
        );
        let sessions = SessionSets::new(&calibration, &registration, &pairing)?;
        let mut more = Vec::new();
        for p in crate::pairing::more_sensors(&all, &pairing, choice)? {
            let sessions = SessionSets::new(&calibration, &registration, &p)?;
            tracing::info!(em_tool = %Handle(p.em_tool), kind = %p.em_kind, "further sensor");
            more.push(Sensor {
                pairing: p,
                sessions,
            });
        }
        let sigma_t_s = match timing {
            Timing::Device => DEVICE_TIMING_SIGMA_S,
            Timing::Host => HOST_TIMING_SIGMA_S,
        };
        let noise = TruthNoise::estimate(sessions.calibration(), sigma_t_s);
        tracing::info!(
            sigma_mm = noise.sigma_mm,
            sigma_t_ms = noise.sigma_t_s * 1e3,
            "truth noise"
        );
        let serial = super::seal::device_serial(calibration.iter().chain(&registration));
        let path = |l: &LogData| l.path.clone();
        Ok(Inputs {
            calibration: calibration.iter().map(path).collect(),
            registration: registration.iter().map(path).collect(),
            serial,
            pairing,
            sessions,
            noise,
            more,
        })
    }

    /// The registration logs' names (the calibration logs' without registration logs).
    fn registration_names(&self) -> String {
        if self.registration.is_empty() {
            names(&self.calibration)
        } else {
            names(&self.registration)
        }
    }

    /// Every log's name: registration then calibration.
    fn all_names(&self) -> String {
        let (r, c) = (names(&self.registration), names(&self.calibration));
        if r.is_empty() { c } else { format!("{r}, {c}") }
    }

    /// Every log's path: calibration then registration.
    pub fn paths(&self) -> Vec<String> {
        self.calibration
            .iter()
            .chain(&self.registration)
            .map(|p| p.display().to_string())
            .collect()
    }

    /// The error samples of the calibration frames through `reg` at `latency_ms` (and of each
    /// further sensor's through `reg`'s `F_A` and its own `F_B` in `more`, in order), each weighted
    /// by the inverse variance of its truth (`emcal_math::pair_with_variances`, mean weight 1).
    /// How many of [`Inputs::cal_samples`] each sensor gave, in order (one entry for one sensor).
    pub fn sensor_lengths(
        &self,
        reg: &Registration,
        more: &[Registration],
        latency_ms: f64,
    ) -> Vec<usize> {
        let (_, at) = self.cal_samples_sensors(reg, more, latency_ms, FillSpec::POSITION);
        let mut lengths = vec![0; 1 + self.more.len()];
        for s in &at {
            if let Some(n) = lengths.get_mut(s.sensor) {
                *n += 1;
            }
        }
        lengths
    }

    /// `fill`: the fill of 5DOF samples' unobserved rotation (`five_dof::FillSpec::of` the model
    /// they are for).
    fn cal_samples(
        &self,
        reg: &Registration,
        more: &[Registration],
        latency_ms: f64,
        fill: FillSpec,
    ) -> Vec<ErrorSample> {
        self.cal_samples_sensors(reg, more, latency_ms, fill).0
    }

    /// [`Inputs::cal_samples`] and each sample's sensor (0 the first, `k` the `k`-th of `more`)
    /// with its rotation in the tracker's frame for a joint fit (`field::SampleSensor`): a 6DOF
    /// sensor's measured one, a 5DOF sensor's truth's (its measured roll is arbitrary; the truth's
    /// is `F_B`'s convention).
    fn cal_samples_sensors(
        &self,
        reg: &Registration,
        more: &[Registration],
        latency_ms: f64,
        fill: FillSpec,
    ) -> (Vec<ErrorSample>, Vec<SampleSensor>) {
        let sensors =
            std::iter::once((self.sessions.calibration(), self.pairing.em_kind, &reg.f_b)).chain(
                self.more
                    .iter()
                    .zip(more)
                    .map(|(s, r)| (s.sessions.calibration(), s.pairing.em_kind, &r.f_b)),
            );
        let mut samples: Vec<ErrorSample> = Vec::new();
        let mut at: Vec<SampleSensor> = Vec::new();
        for (sensor, (sessions, kind, f_b)) in sensors.enumerate() {
            let pairs = pair_with_variances(sessions, latency_ms, REFERENCE_GAP, &self.noise);
            let var: Vec<f64> = pairs.iter().map(|p| p.3).collect();
            samples.reserve(pairs.len());
            at.reserve(pairs.len());
            for ((_, _, pair, _), w) in pairs.iter().zip(normalised_weights(&var)) {
                let truth = registration::truth_pose(&reg.f_a, f_b, &pair.reference);
                let sample = sample_of(kind, &pair.em, &truth).with_weight(w);
                if sample.is_finite() {
                    samples.push(sample);
                    let rotation = match kind {
                        SensorKind::SixDof => pair.em.rotation,
                        SensorKind::FiveDof => truth.rotation,
                    };
                    at.push(SampleSensor { sensor, rotation });
                }
            }
        }
        // A 5DOF sample's rotation about its axis is not observed: filled by one fit of what is.
        if let Err(e) = five_dof::fill_unobserved_rotation(&mut samples, fill) {
            tracing::warn!("5DOF samples' unobserved rotation left at zero: {e}");
        }
        let mean = samples.iter().map(|s| s.w).sum::<f64>() / samples.len().max(1) as f64;
        if mean > 0.0 {
            for s in &mut samples {
                s.w /= mean;
            }
        }
        (samples, at)
    }

    /// Whether a sensor of the body is 5DOF (its samples' rotation about the axis is filled).
    pub fn has_five_dof(&self) -> bool {
        std::iter::once(&self.pairing)
            .chain(self.more.iter().map(|s| &s.pairing))
            .any(|p| p.em_kind == SensorKind::FiveDof)
    }

    /// The registration frames' pose pairs at `latency_ms`.
    fn reg_pairs(&self, latency_ms: f64) -> Vec<PosePair> {
        pose_pairs(self.sessions.registration(), latency_ms)
    }
}

/// The error sample of a frame against its truth: a 5DOF sensor's compares axes only
/// ([`five_dof::axis_error_sample`]).
fn sample_of(
    kind: SensorKind,
    measured: &emcal_math::Pose,
    truth: &emcal_math::Pose,
) -> ErrorSample {
    match kind {
        SensorKind::SixDof => field::error_of(measured, truth),
        SensorKind::FiveDof => five_dof::axis_error_sample(measured, truth),
    }
}

/// The latency search's options for a sensor of this kind.
fn latency_options(kind: SensorKind) -> LatencyOptions {
    LatencyOptions::default().with_registration(RegistrationOptions::default().with_sensor(kind))
}

fn pose_pairs(sessions: &[Session], latency_ms: f64) -> Vec<PosePair> {
    pose_pairs_at_latency(sessions, latency_ms, REFERENCE_GAP)
}

/// Position (mm) and orientation (degrees) error magnitudes of samples before correction.
pub fn magnitudes(samples: &[ErrorSample]) -> (Vec<f64>, Vec<f64>) {
    samples
        .iter()
        .map(|s| field::residual_after(s, &[0.0; 6]))
        .unzip()
}

/// The mean (NaN when empty).
pub fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// The first latency: fixed, or estimated over every session.
#[derive(Clone, Debug)]
pub struct Latency {
    /// The latency (ms).
    pub latency_ms: f64,
    /// The estimate, when it was estimated.
    pub estimate: Option<LatencyEstimate>,
}

/// Step 2: one latency over every session (or the fixed one).
pub fn initial_latency(
    inputs: &Inputs,
    fixed_ms: Option<f64>,
    progress: &mut dyn FnMut(&str),
) -> Result<Latency> {
    let latency = match fixed_ms {
        Some(latency_ms) => Latency {
            latency_ms,
            estimate: None,
        },
        None => {
            progress("estimating the latency");
            let est = estimate_latency(
                inputs.sessions.all(),
                &latency_options(inputs.pairing.em_kind),
            )
            .map_err(|source| Error::Latency {
                logs: inputs.all_names(),
                source,
            })?;
            Latency {
                latency_ms: est.latency_ms,
                estimate: Some(est),
            }
        }
    };
    tracing::info!(latency_ms = latency.latency_ms, "latency (raw frames)");
    Ok(latency)
}

fn registration_options(kind: SensorKind) -> RegistrationOptions {
    RegistrationOptions::default()
        .with_orientation_weight_mm_per_rad(Some(ORIENTATION_WEIGHT_MM_PER_RAD))
        .with_sensor(kind)
}

/// What the refinement rounds update: latency, registration and the samples through them.
#[derive(Clone, Debug)]
pub struct State {
    /// The latency (ms).
    pub latency_ms: f64,
    /// The last refinement round's narrow latency scan of the corrected frames (sorted).
    pub latency_near: Vec<(f64, f64)>,
    /// The registration.
    pub reg: Registration,
    /// The raw registration frames at the latency.
    pub reg_input: Vec<PosePair>,
    /// The calibration frames' error samples through the registration.
    pub samples: Vec<ErrorSample>,
    /// The further sensors' registrations (`Inputs::more`, in order), against `reg`'s `F_A`.
    pub more_regs: Vec<Registration>,
    /// The fill of the samples' 5DOF unobserved rotation (`five_dof::FillSpec::of` the model
    /// they were measured for).
    pub fill: FillSpec,
    /// With a 5DOF sensor and samples filled for orientation-aware models: the same samples
    /// filled for position-only ones ([`State::filled`]). `None` otherwise.
    pub position_samples: Option<Vec<ErrorSample>>,
}

impl State {
    /// Steps 3 and 4: the registration on the raw registration frames, and the error samples
    /// (`fill`: for the models they are first cross-validated with).
    pub fn first(inputs: &Inputs, latency_ms: f64, fill: FillSpec) -> Result<State> {
        let reg_input = inputs.reg_pairs(latency_ms);
        let reg = registration::register(&reg_input, &registration_options(inputs.pairing.em_kind))
            .map_err(|source| Error::Registration {
                logs: inputs.registration_names(),
                source,
            })?;
        let more_regs = register_more(inputs, &reg.f_a, latency_ms, None)?;
        let mut state = State {
            latency_ms,
            latency_near: Vec::new(),
            reg,
            reg_input,
            samples: Vec::new(),
            more_regs,
            fill,
            position_samples: None,
        };
        state.measure(inputs, fill);
        if state.samples.len() < MIN_FIT_SAMPLES {
            return Err(Error::TooFewFrames {
                found: state.samples.len(),
                need: MIN_FIT_SAMPLES,
            });
        }
        Ok(state)
    }

    /// The samples measured (again) through the current registration and latency, filled with
    /// `fill`, and with a 5DOF sensor and an orientation-aware `fill` also filled for
    /// position-only models (`position_samples`). The previous samples are freed first.
    pub fn measure(&mut self, inputs: &Inputs, fill: FillSpec) {
        drop(std::mem::take(&mut self.samples));
        self.position_samples = None;
        self.samples = inputs.cal_samples(&self.reg, &self.more_regs, self.latency_ms, fill);
        self.fill = fill;
        if fill != FillSpec::POSITION && inputs.has_five_dof() {
            self.position_samples = Some(inputs.cal_samples(
                &self.reg,
                &self.more_regs,
                self.latency_ms,
                FillSpec::POSITION,
            ));
        }
    }

    /// The samples as each family of model is fitted to them (`field::Filled`).
    pub fn filled(&self) -> Filled<'_> {
        match &self.position_samples {
            Some(position) => Filled {
                position,
                axis: &self.samples,
            },
            None => Filled::one(&self.samples),
        }
    }

    /// The samples filled for `spec`, when theirs are filled for another family (nothing
    /// without a 5DOF sensor: the fill leaves other samples alone); what was done.
    ///
    /// A position-only `spec` takes the copy [`State::measure`] made for position-only models
    /// (the same samples: no new measurement, and a model fitted on [`State::filled`] was
    /// fitted on them); any other is measured again through the current registration.
    pub fn fill_for(&mut self, inputs: &Inputs, spec: &ModelSpec) -> Refill {
        let fill = FillSpec::of(spec);
        if fill == self.fill || !inputs.has_five_dof() {
            return Refill::Unchanged;
        }
        match self.position_samples.take() {
            Some(position) if fill == FillSpec::POSITION => {
                self.samples = position;
                self.fill = fill;
                Refill::PositionCopy
            }
            _ => {
                self.measure(inputs, fill);
                Refill::Measured
            }
        }
    }

    /// Table 1: the final registration's residual on the raw registration frames, and each
    /// further sensor's on its own (its `F_B` may have moved since its registration).
    pub fn final_residual(&mut self, inputs: &Inputs) {
        self.reg.residual =
            registration::residual_stats(&self.reg.f_a, &self.reg.f_b, &self.reg_input);
        for (s, r) in inputs.more.iter().zip(&mut self.more_regs) {
            let pairs = pose_pairs(s.sessions.registration(), self.latency_ms);
            r.residual = registration::residual_stats(&r.f_a, &r.f_b, &pairs);
        }
    }
}

/// What [`State::fill_for`] did to the samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refill {
    /// Nothing: they were filled for the model's family already.
    Unchanged,
    /// The position-only copy became the samples: a model chosen on [`State::filled`] was
    /// fitted on these very samples.
    PositionCopy,
    /// Measured again with the model's fill: a model fitted before was fitted on others.
    Measured,
}

/// The further sensors' `F_B` against `f_a` (`registration::register_f_b`), on their raw
/// registration frames, or (`corrected`: a corrector and the refinement's choice of logs) on their
/// corrected frames.
fn register_more(
    inputs: &Inputs,
    f_a: &emcal_math::Pose,
    latency_ms: f64,
    corrected: Option<(&Corrector, RefineOn)>,
) -> Result<Vec<Registration>> {
    let mut out = Vec::with_capacity(inputs.more.len());
    for s in &inputs.more {
        let kind = s.pairing.em_kind;
        let pairs = match corrected {
            None => pose_pairs(s.sessions.registration(), latency_ms),
            Some((c, RefineOn::All)) => pose_pairs(
                &corrected_sessions_as(s.sessions.all(), c, kind),
                latency_ms,
            ),
            Some((c, RefineOn::Registration)) => pose_pairs(
                &corrected_sessions_as(s.sessions.registration(), c, kind),
                latency_ms,
            ),
        };
        let reg = registration::register_f_b(&pairs, f_a, &registration_options(kind)).map_err(
            |source| Error::Registration {
                logs: format!(
                    "{} (sensor {})",
                    inputs.registration_names(),
                    Handle(s.pairing.em_tool)
                ),
                source,
            },
        )?;
        out.push(reg);
    }
    Ok(out)
}

/// The cross-validation of candidates on samples.
pub fn cross_validate(filled: Filled<'_>, candidates: &[ModelSpec]) -> Result<CvReport> {
    field::cross_validate_filled(filled, candidates, CV_FOLDS, &FieldOptions::default())
        .map_err(Error::CrossValidation)
}

/// Step 5 (beyond the paper): the distortion biases a registration made on raw frames, and the
/// bias (through `F_B`, a function of the sensor's orientation) is not a function of position that
/// any field could absorb. So: fit the field (`spec`), correct the frames, re-estimate the latency
/// (narrow range) and the registration on the corrected frames, re-measure the errors of the raw
/// frames through the new registration, refit; a few rounds converge. The rounds stop early when
/// nothing moves any more: the latency is still ([`LATENCY_STILL_MS`], or fixed by the caller) and
/// the round moved every sensor's `F_B` translation by less than [`RefineMove::still`] (its
/// statistical noise).
pub fn refine(
    inputs: &Inputs,
    options: &FitOptions,
    state: &mut State,
    spec: &ModelSpec,
    progress: &mut dyn FnMut(&str),
) -> Result<()> {
    let mut latency_still = false;
    for round in 1..=options.refine_rounds {
        progress(&format!("refining registration and field (round {round})"));
        let Some(moved) = refine_round(inputs, options, state, spec, round, &mut latency_still)?
        else {
            break;
        };
        let latency_settled = options.latency_ms.is_some() || latency_still;
        if latency_settled && moved.still() {
            tracing::info!(
                round,
                f_b_moved_mm = moved.moved_mm,
                noise_mm = moved.noise_mm,
                "refinement settled: the later rounds would not move"
            );
            break;
        }
        if round == options.refine_rounds || state.samples.len() < MIN_FIT_SAMPLES {
            break;
        }
    }
    Ok(())
}

/// How far a refinement round moved the registration, against the registration's noise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefineMove {
    /// The largest move of a sensor's `F_B` translation in the round (mm).
    pub moved_mm: f64,
    /// The smallest of the sensors' registration noise: the position residual's RMS over the
    /// square root of the pairs registered (mm), the standard error of a mean of that many
    /// residuals, which a translation fitted to them cannot beat.
    pub noise_mm: f64,
}

impl RefineMove {
    /// The move, of one registration against its predecessor's `F_B`.
    fn of(previous: &emcal_math::Pose, r: &Registration) -> RefineMove {
        let n = r.residual.n.max(1) as f64;
        RefineMove {
            moved_mm: (r.f_b.translation.vector - previous.translation.vector).norm(),
            noise_mm: r.residual.rms_mm / n.sqrt(),
        }
    }

    /// Both moves together: the larger move against the smaller noise.
    fn and(self, other: RefineMove) -> RefineMove {
        RefineMove {
            moved_mm: self.moved_mm.max(other.moved_mm),
            noise_mm: self.noise_mm.min(other.noise_mm),
        }
    }

    /// The round moved less than the noise (a non-finite figure never counts as still).
    pub fn still(&self) -> bool {
        self.moved_mm.is_finite() && self.noise_mm.is_finite() && self.moved_mm < self.noise_mm
    }
}

/// A latency re-estimate that moved by less than this (ms, a tenth of the latency search's 0.1 ms
/// tolerance) is final: the later rounds keep it (refinement rounds stop what no longer moves).
pub const LATENCY_STILL_MS: f64 = 0.01;

/// One round: how far it moved the registration, `None` when its registration failed (the state
/// keeps the previous one).
/// `latency_still`: the last re-estimate moved less than [`LATENCY_STILL_MS`] (then this round
/// keeps the latency; set here for the next round).
fn refine_round(
    inputs: &Inputs,
    options: &FitOptions,
    state: &mut State,
    spec: &ModelSpec,
    round: usize,
    latency_still: &mut bool,
) -> Result<Option<RefineMove>> {
    let model = fit_model(spec, &state.samples, &FieldOptions::default())
        .map_err(|e| Error::model_fit(spec, "", e))?;
    let corrector = Corrector::new(model, SafetyBound::from_samples(&state.samples));
    let kind = inputs.pairing.em_kind;
    let latency_now = options.latency_ms.is_none() && !*latency_still;
    // Every session's frames corrected once per round, for the latency re-estimate and the
    // registration both (the registration logs' part of them when the round registers on those).
    let corrected_all = (latency_now || options.refine_on == RefineOn::All)
        .then(|| corrected_sessions_as(inputs.sessions.all(), &corrector, kind));
    if let Some(corrected) = corrected_all.as_deref().filter(|_| latency_now) {
        let before = state.latency_ms;
        refine_latency(corrected, kind, state, round);
        *latency_still = (state.latency_ms - before).abs() < LATENCY_STILL_MS;
    }
    // The registration of a round uses every corrected frame by default: with a separate
    // registration log of a few static poses, its re-registration alone settles where the
    // field has absorbed part of the registration's error, while the calibration frames'
    // many orientations at each position tell the two apart (alternating least squares on
    // the joint problem). The first registration stays on the registration logs.
    // The corrected frames and their pairs are dropped before the samples are re-measured (at
    // 100 000 frames they are about 35 MB of the fit's peak memory, docs/performance.md).
    let registered = {
        let only_reg;
        let corrected_reg: &[Session] = match (options.refine_on, corrected_all.as_deref()) {
            (RefineOn::All, Some(all)) => all,
            (RefineOn::Registration, Some(all)) => inputs.sessions.registration_of(all),
            (_, None) => {
                only_reg = corrected_sessions_as(inputs.sessions.registration(), &corrector, kind);
                &only_reg
            }
        };
        let pairs = pose_pairs(corrected_reg, state.latency_ms);
        // Warm start: the previous round's F_A, F_B start the robust refinement (the round moves
        // them by a fraction of a millimetre; the closed-form steps from scratch found the same
        // minimum in more iterations).
        registration::refine_registration(
            &pairs,
            &state.reg.f_a,
            &state.reg.f_b,
            &registration_options(kind),
        )
    };
    drop(corrected_all);
    let mut moved;
    match registered {
        Ok(r) => {
            moved = RefineMove::of(&state.reg.f_b, &r);
            tracing::info!(
                round,
                latency_ms = state.latency_ms,
                f_b_moved_mm = moved.moved_mm,
                iterations = r.refine_iterations,
                robust_rounds = r.robust_rounds,
                "refined"
            );
            match register_more(
                inputs,
                &r.f_a,
                state.latency_ms,
                Some((&corrector, options.refine_on)),
            ) {
                Ok(more) => {
                    for (old, new) in state.more_regs.iter().zip(&more) {
                        moved = moved.and(RefineMove::of(&old.f_b, new));
                    }
                    state.more_regs = more;
                }
                Err(e) => {
                    tracing::warn!("further sensors on corrected frames (round {round}): {e}");
                    return Ok(None);
                }
            }
            state.reg = r;
            state.reg_input = inputs.reg_pairs(state.latency_ms);
        }
        Err(e) => {
            tracing::warn!("registration on corrected frames (round {round}) failed: {e}");
            return Ok(None);
        }
    }
    // Measured again with the fill they had.
    state.measure(inputs, state.fill);
    Ok(Some(moved))
}

/// Rounds of [`joint_registration`].
pub const JOINT_ROUNDS: usize = 3;

/// Step 5b, for an orientation-aware `spec` (nothing for others): the axis field fitted jointly
/// with the registration's errors it could otherwise imitate (`emcal_math::field::axis_joint`:
/// every sensor's `F_B` translation, the first one's across its coil only; a 5DOF sensor's coil
/// axis in the body; a further 6DOF sensor's `F_B` rotation; with a 6DOF sensor, `F_A`'s rotation),
/// the registration corrected by what that fit found, the samples re-measured; [`JOINT_ROUNDS`]
/// rounds (the truth is not linear in the rotations). A round whose fit fails leaves the state as
/// it is. Then, with `prior` (the `F_B` of a registration in a field without orientation-dependent
/// error, [`FitOptions::f_b_prior`]), the first sensor's offset along its coil, which the joint fit
/// cannot determine, is taken from it ([`take_offset_along_coil`]), and every further sensor moves
/// as far along its own coil (that one offset is common to the body's sensors: the joint fit
/// determines theirs relative to the first one's).
pub fn joint_registration(
    inputs: &Inputs,
    state: &mut State,
    spec: &ModelSpec,
    prior: Option<&emcal_math::Pose>,
) {
    let ModelSpec::BernsteinAxis {
        degree,
        axis_degree,
    } = *spec
    else {
        return;
    };
    let axis_spec = field::AxisModelSpec {
        degree,
        axis_degree,
    };
    let kinds: Vec<SensorKind> = std::iter::once(inputs.pairing.em_kind)
        .chain(inputs.more.iter().map(|s| s.pairing.em_kind))
        .collect();
    let fill = FillSpec::of(spec);
    for round in 1..=JOINT_ROUNDS {
        let (samples, at) =
            inputs.cal_samples_sensors(&state.reg, &state.more_regs, state.latency_ms, fill);
        let offsets = match field::fit_with_registration(
            axis_spec,
            &samples,
            &at,
            &kinds,
            &FieldOptions::default(),
        ) {
            Ok((_, o)) => o,
            Err(e) => {
                tracing::warn!("joint axis and registration fit (round {round}) failed: {e}");
                return;
            }
        };
        let regs = std::iter::once(&mut state.reg).chain(state.more_regs.iter_mut());
        let mut moved = Vec::with_capacity(kinds.len());
        for ((reg, off), &kind) in regs.zip(&offsets.sensors).zip(&kinds) {
            moved.push(apply_sensor_offsets(&mut reg.f_b, off, kind));
        }
        let eps = Vector3::from(offsets.f_a_rotation_rad);
        state.reg.f_a *= emcal_math::Pose::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_scaled_axis(-eps),
        );
        for r in &mut state.more_regs {
            r.f_a = state.reg.f_a;
        }
        tracing::info!(
            round,
            f_b_moved_mm = ?moved,
            f_a_turned_deg = eps.norm().to_degrees(),
            "joint axis and registration fit"
        );
    }
    if let Some(prior) = prior {
        match take_offset_along_coil(&mut state.reg.f_b, prior) {
            Some(moved) => {
                for r in &mut state.more_regs {
                    let axis = r.f_b.rotation * Vector3::z();
                    r.f_b.translation = Translation3::from(r.f_b.translation.vector + moved * axis);
                }
                tracing::info!(
                    f_b_moved_mm = moved,
                    "F_B's offset along the coil taken from --f-b-from"
                );
            }
            None => tracing::warn!(
                "--f-b-from: its F_B's coil axis differs from this registration's by more than \
                 {PRIOR_AXIS_TOLERANCE_DEG} deg (another sensor or body?); not used"
            ),
        }
    }
    state.measure(inputs, fill);
    state.reg_input = inputs.reg_pairs(state.latency_ms);
}

/// Corrects a sensor's `F_B` by a joint fit's offsets (`field::SensorOffsets`: its translation
/// moves by `R_B·u`, its rotation turns by `exp(β)` on its right; a 5DOF sensor's roll then back to
/// the convention, `five_dof::axis_convention`); returns how far it moved (mm).
fn apply_sensor_offsets(f_b: &mut emcal_math::Pose, off: &SensorOffsets, kind: SensorKind) -> f64 {
    let shift = f_b.rotation * Vector3::from(off.f_b_translation_mm);
    f_b.translation = Translation3::from(f_b.translation.vector + shift);
    f_b.rotation *= UnitQuaternion::from_scaled_axis(Vector3::from(off.f_b_rotation_rad));
    if kind == SensorKind::FiveDof {
        *f_b = five_dof::axis_convention(f_b);
    }
    shift.norm()
}

/// The largest angle (degrees) between the coil axes of `F_B` and of an `--f-b-from` prior for the
/// prior to be used: a registration determines `F_B`'s rotation to a fraction of a degree, so a
/// larger difference means another sensor or body.
pub const PRIOR_AXIS_TOLERANCE_DEG: f64 = 3.0;

/// Moves `f_b`'s translation along its coil axis (`R_B·ẑ`, body frame) to the prior's offset along
/// that axis, keeping its rotation and its translation across the coil (which the data
/// determine); returns how far it moved (mm, signed), or `None` when the two coil axes differ by
/// more than [`PRIOR_AXIS_TOLERANCE_DEG`].
pub fn take_offset_along_coil(f_b: &mut emcal_math::Pose, prior: &emcal_math::Pose) -> Option<f64> {
    let axis = f_b.rotation * Vector3::z();
    let prior_axis = prior.rotation * Vector3::z();
    if axis.angle(&prior_axis).to_degrees() > PRIOR_AXIS_TOLERANCE_DEG {
        return None;
    }
    let moved = axis.dot(&(prior.translation.vector - f_b.translation.vector));
    f_b.translation = Translation3::from(f_b.translation.vector + moved * axis);
    Some(moved)
}

/// Half-width (ms) of the latency re-estimate of the refinement rounds after the first: five times
/// the latency search's 0.1 ms tolerance. After the first round the latency moves by hundredths of
/// a millisecond (0.03 then 0.007 ms on the default simulated lab); an estimate at the edge of this
/// range is searched again over [`REFINE_LATENCY_SPAN_MS`].
pub const LATER_ROUND_LATENCY_SPAN_MS: f64 = 0.5;

/// The latency re-estimated on the `corrected` frames, in a narrow range around the current one
/// (`emcal_math::estimate_latency_near_from`: the final pass of the search, started at the current
/// latency from the current registration, without a coarse scan): ±[`REFINE_LATENCY_SPAN_MS`] in
/// the first round, ±[`LATER_ROUND_LATENCY_SPAN_MS`] in later ones (the wider range again when the
/// estimate falls on its edge).
fn refine_latency(corrected: &[Session], kind: SensorKind, state: &mut State, round: usize) {
    let search = |span: f64| {
        let opts = latency_options(kind)
            .with_range_ms(state.latency_ms - span, state.latency_ms + span)
            .with_step_ms(1.0);
        let est = estimate_latency_near_from(corrected, state.latency_ms, &state.reg, &opts);
        (est, opts.tolerance_ms)
    };
    let est = if round > 1 {
        let span = LATER_ROUND_LATENCY_SPAN_MS;
        match search(span) {
            (Ok(e), tol) if (e.latency_ms - state.latency_ms).abs() < span - 2.0 * tol => Ok(e),
            _ => search(REFINE_LATENCY_SPAN_MS).0,
        }
    } else {
        search(REFINE_LATENCY_SPAN_MS).0
    };
    match est {
        Ok(est) => {
            state.latency_ms = est.latency_ms;
            // The report keeps round 0's wide scan of the raw frames and shows the last round's
            // narrow scan of the corrected frames beside it. (The refinement's evaluations alone
            // when there are enough: the coarse scan registers fewer pairs, so its residuals sit
            // on another level.)
            let mut near: Vec<(f64, f64)> = if est.refinement.len() >= 4 {
                est.refinement
            } else {
                est.curve
            };
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            near.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
            state.latency_near = near;
        }
        Err(e) => tracing::warn!("latency refinement round {round} failed: {e}"),
    }
}

/// The chosen model and what was measured of it.
#[derive(Clone, Debug)]
pub struct ChosenModel {
    /// The final cross-validation of every candidate.
    pub cv: CvReport,
    /// The chosen candidate.
    pub spec: ModelSpec,
    /// Its score.
    pub best: CvScore,
    /// It, fitted on every sample.
    pub model: Model,
    /// Held-out residual magnitudes (position mm, orientation degrees): those the expected error
    /// is fitted on ([`HeldOut`]).
    pub held_out: (Vec<f64>, Vec<f64>),
    /// An orientation-aware model's leverage (`field::Leverage`), which the expected error
    /// scales by; `None` for other kinds.
    pub leverage: Option<field::Leverage>,
    /// The Bernstein smoothness weight it was fitted with (`None` for other kinds).
    pub smoothing: Option<f64>,
}

/// The folds of the chosen model's held-out residuals in [`choose_model`].
#[derive(Clone, Debug, PartialEq)]
pub enum HeldOut {
    /// [`bound_residuals`] of samples of one or several sensors, these many of each in order
    /// (one sensor: `BySensor(vec![samples.len()])`).
    BySensor(Vec<usize>),
}

/// Step 6: the final choice among all candidates, on the final samples.
/// `time_blocks`: the time-block cross-validation of `candidates` on these `samples` when the
/// caller has it (else it is run here).
pub fn choose_model(
    filled: Filled<'_>,
    candidates: &[ModelSpec],
    time_blocks: Option<CvReport>,
    held_out: HeldOut,
    smoothing: Option<f64>,
    progress: &mut dyn FnMut(&str),
) -> Result<ChosenModel> {
    let mut cv = match time_blocks {
        Some(cv) => cv,
        None => {
            progress("cross-validating the error models");
            cross_validate(filled, candidates)?
        }
    };
    // An axis model chosen on time blocks must also beat the simpler model on folds that leave
    // out sectors of axes (field::confirm_axis_choice): the extrapolation a validation path needs.
    let HeldOut::BySensor(lengths) = held_out;
    let choice =
        field::confirm_axis_choice(filled, &cv, &lengths, CV_FOLDS, &FieldOptions::default());
    if let Some(sectors) = &choice.sectors {
        tracing::info!(
            time_blocks = %cv.best,
            chosen = %choice.spec,
            scores = ?sectors.scores,
            "axis model checked on axis-sector folds"
        );
    }
    cv.best = choice.spec;
    let spec = cv.best;
    let best = cv.best_score().copied().ok_or_else(|| Error::NoScore {
        spec: spec.to_string(),
    })?;
    progress(&format!("fitting {spec}"));
    let samples = filled.of(&spec);
    // Robust reweighting (Huber, field::robust) on top of the truth weights, then the smoothing.
    let samples = field::robust_samples(
        &spec,
        samples,
        &FieldOptions::default(),
        &RobustOptions::default(),
    )
    .map_err(|e| Error::model_fit(&spec, " (robust reweighting)", e))?;
    let (options, best, smoothing) = smoothing_of(&spec, &samples, smoothing, best)?;
    let model = fit_model(&spec, &samples, &options).map_err(|e| Error::model_fit(&spec, "", e))?;
    let held_out = bound_residuals(&spec, &samples, &lengths, CV_FOLDS, &options)?;
    // An orientation-aware model's leverage at each pose (the bound's √(1 + h), field::leverage),
    // of the same samples and options as its fit.
    let leverage = match spec {
        ModelSpec::BernsteinAxis {
            degree,
            axis_degree,
        } => Some(
            field::Leverage::of_fit(
                field::AxisModelSpec {
                    degree,
                    axis_degree,
                },
                &samples,
                &options,
            )
            .map_err(|e| Error::model_fit(&spec, " (its leverage)", e))?,
        ),
        _ => None,
    };
    Ok(ChosenModel {
        cv,
        spec,
        best,
        model,
        held_out,
        leverage,
        smoothing,
    })
}

/// The smoothing of a Bernstein model: `fixed`, or chosen by cross-validation among
/// [`field::SMOOTHING_CANDIDATES`] (an orientation-aware one among
/// [`field::AXIS_SMOOTHING_CANDIDATES`]; then `best` is its score); `None` for a KD-tree.
fn smoothing_of(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    fixed: Option<f64>,
    best: CvScore,
) -> Result<(FieldOptions, CvScore, Option<f64>)> {
    let defaults = FieldOptions::default();
    // An orientation-aware model's smoothing is chosen likewise, never 0 (AXIS_SMOOTHING_CANDIDATES).
    let candidates: &[f64] = match spec {
        ModelSpec::Bernstein { .. } => &field::SMOOTHING_CANDIDATES,
        ModelSpec::BernsteinAxis { .. } => &field::AXIS_SMOOTHING_CANDIDATES,
        ModelSpec::KdTree(_) => return Ok((defaults, best, None)),
    };
    if let Some(l) = fixed {
        return Ok((defaults.with_smoothing(l), best, Some(l)));
    }
    let c = field::choose_smoothing_of(samples, *spec, CV_FOLDS, &defaults, candidates)
        .map_err(Error::CrossValidation)?;
    tracing::info!(smoothing = c.smoothing, scores = ?c.scores, "smoothing chosen by cross-validation");
    Ok((
        defaults.with_smoothing(c.smoothing),
        c.score,
        Some(c.smoothing),
    ))
}

/// The held-out residual magnitudes of `spec` under the cross-validation's own folds
/// ([`field::fold_blocks`]: interleaved one-second blocks): each sample corrected by a model fitted
/// without its fold, in sample order. Samples a fold's model cannot evaluate (outside its box) are
/// evaluated on the model's formula, as [`field::cross_validate`] scores them, so the report's
/// histogram shows the distribution whose mean is the chosen candidate's CV figure. (A Bernstein
/// fold model here takes its training data's box where the cross-validation keeps the whole data's
/// box; with interleaved folds the two boxes differ by a fraction of a millimetre.) The fit itself
/// uses [`bound_residuals`], which are these on a sweep.
#[cfg(test)]
pub fn held_out_residuals(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    folds: usize,
    options: &FieldOptions,
) -> Result<(Vec<f64>, Vec<f64>)> {
    held_out_residuals_in(
        spec,
        samples,
        &field::fold_blocks(samples.len(), folds),
        options,
    )
}

/// The residuals the expected error is fitted on: the held-out residual magnitudes under folds whose
/// held-out blocks are sized by the samples' spacing ([`field::bound_block_samples`]): the
/// cross-validation's one-second blocks on a sweep, shorter ones on a robot grid, where a
/// one-second block is a whole grid point and its residual an extrapolation no new path needs.
///
/// The samples are those of one or several sensors on one body, concatenated sensor by sensor
/// (`lengths`, each over the same calibration session; one sensor is `[samples.len()]`): the
/// blocks are cut in each sensor's samples ([`field::sensor_fold_blocks`]), so the sensors' samples of
/// the same second (the body's same pose) are held out together. Blocks over the concatenation
/// held out one sensor's second with the other sensors' samples of that second in the training
/// data, near in position and time. (Frames a sensor lost shift its blocks against the others' by
/// as many samples.)
pub fn bound_residuals(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    lengths: &[usize],
    folds: usize,
    options: &FieldOptions,
) -> Result<(Vec<f64>, Vec<f64>)> {
    if lengths.iter().sum::<usize>() != samples.len() {
        return Err(Error::SensorLengths {
            lengths: lengths.to_vec(),
            samples: samples.len(),
        });
    }
    let positions: Vec<_> = samples.iter().map(|s| s.p).collect();
    let choice =
        field::bound_block_samples(&positions, lengths, folds).map_err(Error::CrossValidation)?;
    tracing::debug!(
        block = choice.block,
        use_distance_mm = choice.use_distance,
        hold_out_distances_mm = ?choice.tried,
        "expected error: held-out block length (samples)"
    );
    held_out_residuals_in(
        spec,
        samples,
        &field::sensor_fold_blocks(lengths, folds, choice.block),
        options,
    )
}

/// The held-out residual magnitudes of `spec` under the given folds (index ranges into
/// `samples`), in sample order (`held_out_residuals`, [`bound_residuals`]).
fn held_out_residuals_in(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    fold_blocks: &[Vec<std::ops::Range<usize>>],
    options: &FieldOptions,
) -> Result<(Vec<f64>, Vec<f64>)> {
    use rayon::prelude::*;
    // The folds' fits at once (rayon); each writes only its own held-out samples, so the result
    // does not depend on the number of threads.
    // Per fold: (sample index, (position, orientation residual)) of its held-out samples.
    type Residuals = Vec<(usize, (f64, f64))>;
    let per_fold: Vec<Result<Residuals>> = fold_blocks
        .par_iter()
        .map(|fold| {
            let mut held = vec![false; samples.len()];
            for range in fold {
                for h in held.get_mut(range.clone()).unwrap_or(&mut []) {
                    *h = true;
                }
            }
            let train: Vec<ErrorSample> = samples
                .iter()
                .zip(&held)
                .filter(|&(_, &h)| !h)
                .map(|(s, _)| *s)
                .collect();
            let model = fit_model(spec, &train, options)
                .map_err(|e| Error::model_fit(spec, " for the held-out errors", e))?;
            Ok(samples
                .iter()
                .enumerate()
                .zip(&held)
                .filter(|&(_, &h)| h)
                .map(|((i, s), _)| {
                    let r = field::residual_after(s, &model.eval_unbounded_axis(&s.p, &s.a));
                    (i, r)
                })
                .collect())
        })
        .collect();
    let mut pos = vec![f64::NAN; samples.len()];
    let mut rot = vec![f64::NAN; samples.len()];
    for fold in per_fold {
        for (i, (p, r)) in fold? {
            if let (Some(pi), Some(ri)) = (pos.get_mut(i), rot.get_mut(i)) {
                (*pi, *ri) = (p, r);
            }
        }
    }
    Ok((pos, rot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_math::field::{KdTreeOptions, cross_validate_with};
    use nalgebra::{Point3, Vector3};

    /// A sweep-like time series: a slow path through a box with a smooth error and a
    /// deterministic pseudo-noise, so that neighbouring samples are correlated as in a log.
    fn sweep(n: usize) -> Vec<ErrorSample> {
        (0..n)
            .map(|i| {
                let t = i as f64 * 0.025;
                let p = Point3::new(
                    90.0 * (0.21 * t).sin(),
                    80.0 * (0.13 * t + 1.0).sin(),
                    -250.0 + 90.0 * (0.17 * t + 2.0).sin(),
                );
                let (x, y, z) = (p.x / 100.0, p.y / 100.0, (p.z + 250.0) / 100.0);
                let wiggle = 0.05 * ((i * 7919 % 101) as f64 / 50.0 - 1.0);
                ErrorSample {
                    p,
                    e: Vector3::new(
                        1.0 + 0.5 * x * y - 0.3 * z * z + wiggle,
                        -0.4 * x + 0.2 * y * z,
                        0.6 * x * x - 0.2 * z + wiggle,
                    ),
                    r: Vector3::new(
                        0.004 * x + 0.01 * wiggle,
                        -0.003 * y * z,
                        0.002 * z + 0.001 * x * y - 0.01 * wiggle,
                    ),
                    a: Vector3::z(),
                    w: 1.0,
                    axis_only: false,
                }
            })
            .collect()
    }

    #[test]
    fn a_round_is_still_when_every_sensor_moved_less_than_the_noise() {
        let m = |moved_mm, noise_mm| RefineMove { moved_mm, noise_mm };
        assert!(m(0.003, 0.006).still());
        assert!(!m(0.27, 0.006).still());
        assert!(!m(0.006, 0.006).still());
        assert!(!m(f64::NAN, 0.006).still());
        assert!(!m(0.0, f64::NAN).still());
        // Several sensors: the largest move against the smallest noise.
        let both = m(0.003, 0.006).and(m(0.004, 0.02));
        assert_eq!(both, m(0.004, 0.006));
        assert!(both.still());
        assert!(!m(0.003, 0.006).and(m(0.01, 0.02)).still());
        assert!(!m(0.003, 0.02).and(m(0.004, 0.0035)).still());
    }

    #[test]
    fn several_sensors_samples_of_the_same_second_are_held_out_together() {
        // Three sensors of 1199, 1199 and 1190 samples over one session, concatenated.
        let lengths = [1199, 1199, 1190];
        let folds = field::sensor_fold_blocks(&lengths, CV_FOLDS, field::cv::BLOCK_SAMPLES);
        assert_eq!(folds.len(), CV_FOLDS);
        let n: usize = lengths.iter().sum();
        let mut fold_of = vec![usize::MAX; n];
        for (f, ranges) in folds.iter().enumerate() {
            for r in ranges {
                for i in r.clone() {
                    assert_eq!(fold_of[i], usize::MAX, "sample {i} in two folds");
                    fold_of[i] = f;
                }
            }
        }
        assert!(
            fold_of.iter().all(|f| *f < CV_FOLDS),
            "every sample in a fold"
        );
        // The same moment of every sensor (the middles of the 25ths of each one's samples: its
        // blocks, 5 folds x 5 of about 48 samples) is in one fold.
        for b in 0..25 {
            let at = |sensor: usize| {
                let start: usize = lengths[..sensor].iter().sum();
                fold_of[start + (2 * b + 1) * lengths[sensor] / 50]
            };
            assert_eq!(at(0), at(1), "block {b}");
            assert_eq!(at(0), at(2), "block {b}");
        }
        // Blocks over the concatenation do not do that: sensor 1's first second is in another
        // fold than sensor 0's.
        let plain = field::fold_blocks(n, CV_FOLDS);
        let plain_fold = |i: usize| plain.iter().position(|f| f.iter().any(|r| r.contains(&i)));
        assert_ne!(plain_fold(20), plain_fold(1199 + 20));
        // One sensor: the plain folds of its samples, block for block (bound_residuals of
        // `[n]` is the one-sensor bound).
        for (n, block) in [(2399, 40), (2990, 20), (1199, 10), (7, 40)] {
            assert_eq!(
                field::sensor_fold_blocks(&[n], CV_FOLDS, block),
                field::fold_blocks_of(n, CV_FOLDS, block),
                "{n} samples in blocks of {block}"
            );
        }
    }

    #[test]
    fn the_offset_along_the_coil_comes_from_the_prior() {
        let rotation = UnitQuaternion::from_euler_angles(0.4, -0.9, 1.3);
        let axis = rotation * Vector3::z();
        let across = rotation * Vector3::x();
        let t = Vector3::new(30.0, -12.0, 55.0);
        let f_b = emcal_math::Pose::from_parts(Translation3::from(t), rotation);
        // A prior 0.5° off in rotation, 0.7 mm further along the coil and 0.2 mm across it.
        let tilt = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.5f64.to_radians());
        let prior = emcal_math::Pose::from_parts(
            Translation3::from(t + 0.7 * axis + 0.2 * across),
            tilt * rotation,
        );
        let mut moved = f_b;
        let d = take_offset_along_coil(&mut moved, &prior).unwrap();
        assert!((d - 0.7).abs() < 1e-9, "{d}");
        let v = moved.translation.vector - t;
        assert!((v - 0.7 * axis).norm() < 1e-9, "{v}");
        assert_eq!(moved.rotation, rotation);
        // Another sensor's F_B (coil axis 10° away) is not used.
        let far = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 10f64.to_radians());
        let other = emcal_math::Pose::from_parts(prior.translation, far * rotation);
        let mut kept = f_b;
        assert!(take_offset_along_coil(&mut kept, &other).is_none());
        assert_eq!(kept, f_b);
    }

    #[test]
    fn held_out_residuals_are_the_cross_validation_figures() {
        let samples = sweep(1200);
        let options = FieldOptions::default();
        let kd = ModelSpec::KdTree(KdTreeOptions::default().with_min_points(48));
        let specs = [ModelSpec::Bernstein { degree: 3 }, kd];
        let cv = cross_validate_with(&samples, &specs, CV_FOLDS, &options).unwrap();
        for spec in specs {
            let (pos, rot) = held_out_residuals(&spec, &samples, CV_FOLDS, &options).unwrap();
            assert_eq!(pos.len(), samples.len());
            assert!(pos.iter().chain(&rot).all(|v| v.is_finite() && *v >= 0.0));
            let score = cv.scores.iter().find(|s| s.spec == spec).unwrap();
            // The KD-tree folds are fitted exactly as the cross-validation fits them; a Bernstein
            // fold model takes its training box instead of the whole box (doc comment).
            let tol = if matches!(spec, ModelSpec::KdTree(_)) {
                1e-9
            } else {
                0.005
            };
            let (mp, mr) = (mean(&pos), mean(&rot));
            assert!(
                (mp - score.position_mm).abs() <= tol * score.position_mm,
                "{spec}: {mp} vs {}",
                score.position_mm
            );
            assert!(
                (mr - score.orientation_deg).abs() <= tol * score.orientation_deg,
                "{spec}: {mr} vs {}",
                score.orientation_deg
            );
        }
        // The old single long blocks score extrapolation into the sweep's holes: a different,
        // larger figure for the same candidate — so the folds matter for the comparison above.
        let bern = ModelSpec::Bernstein { degree: 3 };
        let long: Vec<f64> = field::fold_ranges(samples.len(), CV_FOLDS)
            .into_iter()
            .flat_map(|r| {
                let train: Vec<ErrorSample> = samples[..r.start]
                    .iter()
                    .chain(&samples[r.end..])
                    .copied()
                    .collect();
                let m = fit_model(&bern, &train, &options).unwrap();
                samples[r]
                    .iter()
                    .map(|s| field::residual_after(s, &m.eval_unbounded(&s.p)).0)
                    .collect::<Vec<_>>()
            })
            .collect();
        let (pos, _) = held_out_residuals(&bern, &samples, CV_FOLDS, &options).unwrap();
        assert!(
            mean(&long) > 1.5 * mean(&pos),
            "{} vs {}",
            mean(&long),
            mean(&pos)
        );
    }
}
