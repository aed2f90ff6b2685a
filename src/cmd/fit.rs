//! `emcal fit`: latency, registration and error-field fit from recorded logs; writes a calibration
//! file (`interfaces.md`, "emcal fit" and "Calibration file").
//!
//! The pipeline lives in [`fit`] (no printing, no file writing) so that `demo` reuses it:
//! 1. every log is one session (`data`); the tools are paired once over all logs;
//! 2. one latency over every log (estimated, or fixed by `--latency-ms`);
//! 3. the registration `F_A`, `F_B` on the registration logs with that latency;
//! 4. the error samples of every calibration frame against its truth `F_A⁻¹·F_OT·F_B` at
//!    `t − latency` (`method.md` [35], [23-24]);
//! 5. (beyond the paper) rounds of alternating refinement: fit the field, correct the frames,
//!    re-estimate latency and registration on the corrected frames of every log (or of the
//!    registration logs only, `--refine-on registration`), re-measure the errors;
//! 6. the model: the one asked for, or the best of 5-fold contiguous-block cross-validation;
//! 7. the safety bound and the calibration file.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context as _, bail};
use emcal_math::PoseJson;
use emcal_math::Stamped;
use emcal_math::calibration::{
    self, Calibration, DeviceInfo, FitSummary, RegistrationRecord, RegistrationResidual,
};
use emcal_math::correction::{Corrector, Outcome, SafetyBound};
use emcal_math::field::{
    self, Aabb, CvReport, ErrorField, ErrorSample, FitOptions, Model, ModelSpec, fit_model,
};
use emcal_math::registration::{self, PosePair, Registration, RegistrationOptions};
use emcal_math::{LatencyEstimate, LatencyOptions, Session, estimate_latency, pair_at_latency};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point3;
use serde_json::json;

use crate::data::{self, Handle, LogData, Pairing, PairingArgs};
use crate::report::{self, CvRow, LatencyCurve, ReportInput, Slice};

/// Reference gaps longer than this are never interpolated across (`interfaces.md`).
pub const MAX_GAP_NS: i64 = 500_000_000;
/// Folds of the model-selection cross-validation.
pub const CV_FOLDS: usize = 5;
/// Weight of the orientation residual in the registration (mm per radian): large, so that the
/// orientations determine `R_A`. The linear part of a position distortion is indistinguishable
/// from a rotation of `F_A` in the positions (the position field would absorb either), but not in
/// the orientations: an `R_A` taken from positions leaves an orientation error `R*ᵀ·δ·R*` that
/// depends on the sensor's orientation, which no field of position can represent. (On the default
/// simulated lab: `R_A` error 0.52° with balanced weights, 0.05° with this weight.)
pub const ORIENTATION_WEIGHT_MM_PER_RAD: f64 = 1000.0;
/// Rounds of alternating registration / field refinement by default.
pub const REFINE_ROUNDS: usize = 3;
/// Half-width of the latency search in the refinement rounds (ms).
pub const REFINE_LATENCY_SPAN_MS: f64 = 10.0;

/// Flags of `emcal fit`.
#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// Calibration logs (MCAP), each one session with /aurora/frames and /reference/frames.
    #[arg(required = true, value_name = "LOG.mcap")]
    pub logs: Vec<PathBuf>,
    /// Where to write the calibration file (JSON).
    #[arg(long, value_name = "CALIB.json")]
    pub out: PathBuf,
    /// A log used for the registration and latency only (repeat the flag for more files). Without
    /// it the calibration logs serve.
    #[arg(long = "registration", value_name = "REG.mcap")]
    pub registration: Vec<PathBuf>,
    /// The error model: bernstein:N (N = 1..8), kdtree, kdtree:key=value,..., or auto (chosen by
    /// 5-fold cross-validation with contiguous time blocks).
    #[arg(long, default_value = "auto", value_name = "M", value_parser = parse_model)]
    pub model: ModelChoice,
    /// Write a self-contained HTML report with plots here.
    #[arg(long, value_name = "FILE.html")]
    pub report: Option<PathBuf>,
    /// Print the results as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Fix the latency in milliseconds (> 0: EM frames arrive later) instead of estimating it.
    #[arg(long, value_name = "X", allow_negative_numbers = true, value_parser = parse_latency)]
    pub latency_ms: Option<f64>,
    /// Rounds of alternating refinement: fit the field, correct the frames, re-estimate latency
    /// and registration on the corrected frames, refit (0: the paper's single pass).
    #[arg(long, default_value_t = REFINE_ROUNDS, value_name = "N")]
    pub refine_rounds: usize,
    /// Which corrected frames the refinement rounds register on: `all` (registration and
    /// calibration logs: the calibration frames' orientations pin `F_B` where a few static
    /// registration poses cannot) or `registration` (the registration logs only). The first,
    /// uncorrected registration always uses the registration logs only.
    #[arg(long, value_enum, default_value_t = RefineOn::All, value_name = "LOGS")]
    pub refine_on: RefineOn,
    /// Tool pairing.
    #[command(flatten)]
    pub pairing: PairingArgs,
}

/// `--refine-on`: the logs whose corrected frames the refinement rounds register on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RefineOn {
    /// The registration and the calibration logs.
    All,
    /// The registration logs only (the calibration logs when no `--registration` is given).
    Registration,
}

/// `--model`: a model, or `auto`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ModelChoice {
    /// Cross-validation over the default candidates.
    Auto,
    /// This model.
    Spec(ModelSpec),
}

fn parse_model(s: &str) -> Result<ModelChoice, String> {
    if s == "auto" {
        return Ok(ModelChoice::Auto);
    }
    s.parse::<ModelSpec>()
        .map(ModelChoice::Spec)
        .map_err(|e| format!("{e} (or auto)"))
}

fn parse_latency(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v.abs() <= 10_000.0 => Ok(v),
        _ => Err(format!(
            "`{s}` is not a latency in milliseconds (a finite number, |x| ≤ 10000)"
        )),
    }
}

/// What the fit needs, apart from the flags of the command line.
#[derive(Clone, Debug)]
pub struct FitConfig {
    /// Calibration logs.
    pub logs: Vec<PathBuf>,
    /// Registration logs (empty: the calibration logs serve).
    pub registration: Vec<PathBuf>,
    /// The model.
    pub model: ModelChoice,
    /// Fixed latency (ms), or estimate it.
    pub latency_ms: Option<f64>,
    /// Pairing flags.
    pub pairing: PairingArgs,
    /// Whether to build the report's numbers (slices, held-out errors).
    pub report: bool,
    /// Rounds of alternating registration / field refinement (0: the paper's one pass).
    pub refine_rounds: usize,
    /// The logs the refinement rounds register on.
    pub refine_on: RefineOn,
}

/// Everything the fit produced.
#[derive(Debug)]
pub struct FitOutcome {
    /// The calibration file's content.
    pub calibration: Calibration,
    /// The `--json` object.
    pub summary: serde_json::Value,
    /// The report's numbers, when asked for.
    pub report: Option<ReportInput>,
}

/// Runs `emcal fit`.
pub fn run(args: FitArgs) -> anyhow::Result<ExitCode> {
    let config = FitConfig {
        logs: args.logs,
        registration: args.registration,
        model: args.model,
        latency_ms: args.latency_ms,
        pairing: args.pairing,
        report: args.report.is_some(),
        refine_rounds: args.refine_rounds,
        refine_on: args.refine_on,
    };
    let mut outcome = fit(&config)?;
    crate::calibfile::save(&args.out, &outcome.calibration)?;
    if let Some(path) = &args.report
        && let Some(r) = &outcome.report
    {
        std::fs::write(path, report::render(r))
            .with_context(|| format!("writing the report {}", path.display()))?;
    }
    if let Some(obj) = outcome.summary.as_object_mut() {
        obj.insert("out".into(), json!(args.out.display().to_string()));
        if let Some(path) = &args.report {
            obj.insert("report".into(), json!(path.display().to_string()));
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&outcome.summary)?);
    } else {
        print_summary(&outcome.summary);
        println!("calibration written to {}", args.out.display());
        if let Some(path) = &args.report {
            println!("report written to {}", path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn print_summary(s: &serde_json::Value) {
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let r = &s["registration_residual_mm"];
    println!(
        "latency: {:.2} ms ({})",
        num(&s["latency_ms"]),
        if s["latency_estimated"].as_bool() == Some(true) {
            "estimated"
        } else {
            "fixed"
        }
    );
    println!(
        "registration residual (mean |E_R|, mm): x {:.3}  y {:.3}  z {:.3}  (RMS {:.3}, max {:.3})",
        num(&r[0]),
        num(&r[1]),
        num(&r[2]),
        num(&s["registration_rms_mm"]),
        num(&s["registration_max_mm"])
    );
    println!(
        "model: {}  cross-validated error: {:.3} mm, {:.3} deg (before correction {:.3} mm, {:.3} deg)",
        s["model"].as_str().unwrap_or("?"),
        num(&s["cv_position_error_mm"]),
        num(&s["cv_orientation_error_deg"]),
        num(&s["fit_error_before"]["position_mm"]),
        num(&s["fit_error_before"]["orientation_deg"])
    );
    println!(
        "frames used: registration {}, fit {}",
        s["frames_used"]["registration"], s["frames_used"]["fit"]
    );
}

/// A spinner on stderr for a step that may take more than a second (hidden when stderr is not a
/// terminal).
pub fn spinner(msg: &str) -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_style(
        ProgressStyle::with_template("{spinner} {msg} ({elapsed})")
            .unwrap_or_else(|_| ProgressStyle::default_spinner()),
    );
    pb.set_message(msg.to_string());
    pb.enable_steady_tick(Duration::from_millis(120));
    pb
}

/// Loads logs, with a progress bar.
pub fn load_logs(paths: &[PathBuf], what: &str) -> anyhow::Result<Vec<LogData>> {
    let pb = spinner(&format!("reading {what} logs"));
    let mut out = Vec::with_capacity(paths.len());
    for p in paths {
        pb.set_message(format!("reading {}", p.display()));
        out.push(data::load_log(p)?);
    }
    pb.finish_and_clear();
    Ok(out)
}

/// The sessions of some logs under a pairing.
pub fn sessions(logs: &[LogData], pairing: &Pairing) -> anyhow::Result<Vec<Session>> {
    logs.iter()
        .map(|log| {
            let (em, reference) = data::session_tracks(log, pairing)?;
            Ok(Session { em, reference })
        })
        .collect()
}

/// The sessions with every EM frame corrected; frames the corrector leaves raw (outside the box,
/// over the bound) are left out.
pub fn corrected_sessions(sessions: &[Session], corrector: &Corrector) -> Vec<Session> {
    sessions
        .iter()
        .map(|s| Session {
            em: s
                .em
                .iter()
                .filter_map(|f| match corrector.correct(&f.pose) {
                    (pose, Outcome::Corrected) => Some(Stamped { t_ns: f.t_ns, pose }),
                    _ => None,
                })
                .collect(),
            reference: s.reference.clone(),
        })
        .collect()
}

/// The serial number found in the logs (the first one; a different one in another log is a warning).
fn device_serial(logs: &[&LogData]) -> Option<String> {
    let mut found: Option<String> = None;
    for log in logs {
        if let Some(s) = &log.serial {
            match &found {
                None => found = Some(s.clone()),
                Some(f) if f != s => tracing::warn!(
                    "{} was recorded on device {s}, another log on {f}",
                    log.path.display()
                ),
                Some(_) => {}
            }
        }
    }
    found
}

/// Error samples of paired frames against their truth through a registration ([35], [23-24]).
pub fn error_samples(reg: &Registration, pairs: &[(usize, usize, PosePair)]) -> Vec<ErrorSample> {
    pairs
        .iter()
        .map(|(_, _, pair)| {
            let truth = registration::truth_pose(&reg.f_a, &reg.f_b, &pair.reference);
            field::error_of(&pair.em, &truth)
        })
        .filter(|s| s.is_finite())
        .collect()
}

/// Position (mm) and orientation (degrees) error magnitudes of samples before correction.
fn magnitudes(samples: &[ErrorSample]) -> (Vec<f64>, Vec<f64>) {
    samples
        .iter()
        .map(|s| (s.e.norm(), s.r.norm().to_degrees()))
        .unzip()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// The held-out residual magnitudes of `spec` under the cross-validation's own folds
/// ([`field::fold_blocks`]: interleaved one-second blocks): each sample corrected by a model fitted
/// without its fold, in sample order. Samples a fold's model cannot evaluate (outside its box) are
/// evaluated on the model's formula, as [`field::cross_validate`] scores them, so the report's
/// histogram shows the distribution whose mean is the chosen candidate's CV figure. (A Bernstein
/// fold model here takes its training data's box where the cross-validation keeps the whole data's
/// box; with interleaved folds the two boxes differ by a fraction of a millimetre.)
pub fn held_out_residuals(
    spec: &ModelSpec,
    samples: &[ErrorSample],
    folds: usize,
    options: &FitOptions,
) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let mut pos = vec![f64::NAN; samples.len()];
    let mut rot = vec![f64::NAN; samples.len()];
    for fold in field::fold_blocks(samples.len(), folds) {
        let mut held = vec![false; samples.len()];
        for range in &fold {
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
            .with_context(|| format!("fitting {spec} for the held-out errors"))?;
        let slots = pos.iter_mut().zip(rot.iter_mut());
        for ((s, _), (p, r)) in samples
            .iter()
            .zip(&held)
            .zip(slots)
            .filter(|((_, h), _)| **h)
        {
            (*p, *r) = field::residual_after(s, &model.eval_unbounded(&s.p));
        }
    }
    Ok((pos, rot))
}

/// Runs the whole fit.
pub fn fit(config: &FitConfig) -> anyhow::Result<FitOutcome> {
    let cal_logs = load_logs(&config.logs, "calibration")?;
    let reg_logs = load_logs(&config.registration, "registration")?;
    let all: Vec<&LogData> = cal_logs.iter().chain(reg_logs.iter()).collect();
    let pairing = data::resolve_pairing(&all, &config.pairing)?;
    tracing::info!(
        em_tool = %Handle(pairing.em_tool),
        ref_tool = %Handle(pairing.ref_tool),
        ref_base = ?pairing.ref_base.map(|h| Handle(h).to_string()),
        "pairing"
    );
    let cal_sessions = sessions(&cal_logs, &pairing)?;
    let reg_names = if reg_logs.is_empty() {
        &cal_logs
    } else {
        &reg_logs
    }
    .iter()
    .map(|l| l.path.display().to_string())
    .collect::<Vec<_>>()
    .join(", ");
    let reg_sessions = if reg_logs.is_empty() {
        cal_sessions.clone()
    } else {
        sessions(&reg_logs, &pairing)?
    };

    // Latency, over every session (one latency for all logs).
    let all_sessions: Vec<Session> = if reg_logs.is_empty() {
        cal_sessions.clone()
    } else {
        reg_sessions
            .iter()
            .chain(cal_sessions.iter())
            .cloned()
            .collect()
    };
    let all_names = config
        .registration
        .iter()
        .chain(config.logs.iter())
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(", ");
    let mut latency_est: Option<LatencyEstimate> = None;
    let mut latency_near: Vec<(f64, f64)> = Vec::new();
    let mut latency_ms = match config.latency_ms {
        Some(x) => x,
        None => {
            let pb = spinner("estimating the latency");
            let est = estimate_latency(&all_sessions, &LatencyOptions::default())
                .with_context(|| format!("estimating the latency on {all_names}"))?;
            pb.finish_and_clear();
            let l = est.latency_ms;
            latency_est = Some(est);
            l
        }
    };
    tracing::info!(latency_ms, "latency (raw frames)");

    // Registration on the raw frames.
    let pb = spinner("registering");
    let options = FitOptions::default();
    let reg_opts = RegistrationOptions::default()
        .with_orientation_weight_mm_per_rad(Some(ORIENTATION_WEIGHT_MM_PER_RAD));
    let mut reg_input: Vec<PosePair> = pair_at_latency(&reg_sessions, latency_ms, MAX_GAP_NS)
        .into_iter()
        .map(|p| p.2)
        .collect();
    let mut reg = registration::register(&reg_input, &reg_opts)
        .with_context(|| format!("registration on {reg_names}"))?;
    pb.finish_and_clear();

    // Alternating refinement (beyond the paper): the distortion biases a registration made on raw
    // frames, and the bias (through F_B, a function of the sensor's orientation) is not a function
    // of position that any field could absorb. So: fit the field, correct the frames, re-estimate
    // the latency (narrow range) and the registration on the corrected frames, re-measure the
    // errors of the raw frames through the new registration, refit; a few rounds converge.
    let cal_samples = |reg: &Registration, latency_ms: f64| -> Vec<ErrorSample> {
        let pairs = pair_at_latency(&cal_sessions, latency_ms, MAX_GAP_NS);
        error_samples(reg, &pairs)
    };
    let mut samples = cal_samples(&reg, latency_ms);
    if samples.len() < 4 * CV_FOLDS {
        bail!(
            "only {} calibration frames could be paired with the reference (need at least {}); \
             check the latency and that both trackers saw the tools at the same time",
            samples.len(),
            4 * CV_FOLDS
        );
    }
    let candidates = match config.model {
        ModelChoice::Spec(spec) => vec![spec],
        ModelChoice::Auto => field::default_candidates(),
    };
    let pb = spinner("cross-validating the error models");
    let mut cv = field::cross_validate_with(&samples, &candidates, CV_FOLDS, &options)
        .context("cross-validation")?;
    for round in 1..=config.refine_rounds {
        pb.set_message(format!("refining registration and field (round {round})"));
        let model = fit_model(&cv.best, &samples, &options)
            .with_context(|| format!("fitting {}", cv.best))?;
        let corrector = Corrector::new(model, SafetyBound::from_samples(&samples));
        if config.latency_ms.is_none() {
            let corrected = corrected_sessions(&all_sessions, &corrector);
            let opts = LatencyOptions::default()
                .with_range_ms(
                    latency_ms - REFINE_LATENCY_SPAN_MS,
                    latency_ms + REFINE_LATENCY_SPAN_MS,
                )
                .with_step_ms(1.0);
            match estimate_latency(&corrected, &opts) {
                Ok(est) => {
                    latency_ms = est.latency_ms;
                    // The report keeps round 0's wide scan of the raw frames and shows the
                    // last round's narrow scan of the corrected frames beside it.
                    // (The refinement's evaluations alone when there are enough: the coarse
                    // scan registers fewer pairs, so its residuals sit on another level.)
                    let mut near: Vec<(f64, f64)> = if est.refinement.len() >= 4 {
                        est.refinement.clone()
                    } else {
                        est.curve.clone()
                    };
                    near.sort_by(|a, b| a.0.total_cmp(&b.0));
                    near.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
                    latency_near = near;
                }
                Err(e) => tracing::warn!("latency refinement round {round} failed: {e}"),
            }
        }
        // The registration of a round uses every corrected frame by default: with a separate
        // registration log of a few static poses, its re-registration alone settles where the
        // field has absorbed part of the registration's error, while the calibration frames'
        // many orientations at each position tell the two apart (alternating least squares on
        // the joint problem). The first registration above stays on the registration logs.
        let corrected_reg = match config.refine_on {
            RefineOn::All => corrected_sessions(&all_sessions, &corrector),
            RefineOn::Registration => corrected_sessions(&reg_sessions, &corrector),
        };
        let pairs: Vec<PosePair> = pair_at_latency(&corrected_reg, latency_ms, MAX_GAP_NS)
            .into_iter()
            .map(|p| p.2)
            .collect();
        match registration::register(&pairs, &reg_opts) {
            Ok(r) => {
                let moved = (r.f_b.translation.vector - reg.f_b.translation.vector).norm();
                tracing::info!(round, latency_ms, f_b_moved_mm = moved, "refined");
                reg = r;
                reg_input = pair_at_latency(&reg_sessions, latency_ms, MAX_GAP_NS)
                    .into_iter()
                    .map(|p| p.2)
                    .collect();
            }
            Err(e) => {
                tracing::warn!("registration on corrected frames (round {round}) failed: {e}");
                break;
            }
        }
        samples = cal_samples(&reg, latency_ms);
        if round == config.refine_rounds || samples.len() < 4 * CV_FOLDS {
            break;
        }
    }
    // The final choice among all candidates, on the final samples.
    pb.set_message("cross-validating the error models");
    cv = field::cross_validate_with(&samples, &candidates, CV_FOLDS, &options)
        .context("cross-validation")?;
    let spec = cv.best;
    let best = cv
        .best_score()
        .copied()
        .with_context(|| format!("no score for {spec}"))?;
    pb.set_message(format!("fitting {spec}"));
    let model = fit_model(&spec, &samples, &options).with_context(|| format!("fitting {spec}"))?;
    let (held_pos, held_rot) = if config.report {
        held_out_residuals(&spec, &samples, CV_FOLDS, &options)?
    } else {
        (Vec::new(), Vec::new())
    };
    pb.finish_and_clear();
    // Table 1: the final registration's residual on the raw registration frames.
    reg.residual = registration::residual_stats(&reg.f_a, &reg.f_b, &reg_input);
    let (before_pos, before_rot) = magnitudes(&samples);

    let bound = SafetyBound::from_samples(&samples);
    let serial = device_serial(&all);
    let calibration = build_calibration(CalibrationParts {
        model: &model,
        reg: &reg,
        latency_ms,
        pairing: &pairing,
        serial,
        bound,
        samples: &samples,
        cv: &cv,
    })?;

    let r = &reg.residual;
    let summary = json!({
        "latency_ms": latency_ms,
        "latency_estimated": latency_est.is_some(),
        "registration_residual_mm": r.mean_abs_mm,
        "registration_rms_mm": r.rms_mm,
        "registration_max_mm": r.max_mm,
        "model": spec.to_string(),
        "cv_position_error_mm": best.position_mm,
        "cv_orientation_error_deg": best.orientation_deg,
        "fit_error_before": {"position_mm": mean(&before_pos), "orientation_deg": mean(&before_rot)},
        "frames_used": {"registration": reg_input.len(), "fit": samples.len()},
        "refine_rounds": config.refine_rounds,
        "refine_on": match config.refine_on {
            RefineOn::All => "all",
            RefineOn::Registration => "registration",
        },
        "pairing": {
            "em_tool": Handle(pairing.em_tool).to_string(),
            "ref_tool": Handle(pairing.ref_tool).to_string(),
            "ref_base": pairing.ref_base.map(|h| Handle(h).to_string()),
        },
        "safety_bound": bound,
        "box": model.bounds(),
        "cross_validation": cv.scores.iter().map(|s| json!({
            "model": s.spec.to_string(),
            "position_mm": s.position_mm,
            "orientation_deg": s.orientation_deg,
            "parameters": s.parameters,
        })).collect::<Vec<_>>(),
        "sha256": calibration.sha256.clone(),
    });

    let report = config.report.then(|| {
        let residuals: Vec<[f64; 3]> = reg_input
            .iter()
            .map(|p| {
                let truth = registration::truth_pose(&reg.f_a, &reg.f_b, &p.reference);
                let e = p.em.translation.vector - truth.translation.vector;
                [e.x, e.y, e.z]
            })
            .collect();
        let mut summary_rows = vec![
            (
                "latency".to_string(),
                format!(
                    "{latency_ms:.2} ms ({})",
                    if latency_est.is_some() {
                        "estimated"
                    } else {
                        "fixed"
                    }
                ),
            ),
            ("model".into(), spec.to_string()),
            (
                "cross-validated error (held out)".into(),
                format!("{:.3} mm, {:.3}°", best.position_mm, best.orientation_deg),
            ),
            (
                "error before correction".into(),
                format!("{:.3} mm, {:.3}°", mean(&before_pos), mean(&before_rot)),
            ),
            (
                "frames used".into(),
                format!("registration {}, fit {}", reg_input.len(), samples.len()),
            ),
            (
                "pairing".into(),
                format!(
                    "EM {} · reference {}{}",
                    Handle(pairing.em_tool),
                    Handle(pairing.ref_tool),
                    pairing
                        .ref_base
                        .map(|h| format!(" relative to base {}", Handle(h)))
                        .unwrap_or_default()
                ),
            ),
            (
                "safety bound".into(),
                format!("{:.2} mm, {:.2}°", bound.position_mm, bound.orientation_deg),
            ),
            ("calibration sha256".into(), calibration.sha256.clone()),
        ];
        summary_rows.push((
            "logs".into(),
            config
                .logs
                .iter()
                .chain(config.registration.iter())
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ));
        ReportInput {
            title: "emcal calibration report".into(),
            summary: summary_rows,
            residual_mean_abs_mm: r.mean_abs_mm,
            residual_rms_max_mm: (r.rms_mm, r.max_mm),
            latency: latency_est.as_ref().map(|e| {
                // The coarse scan plus the refinement's evaluations, as one curve.
                let mut points: Vec<(f64, f64)> =
                    e.curve.iter().chain(e.refinement.iter()).copied().collect();
                points.sort_by(|a, b| a.0.total_cmp(&b.0));
                points.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-9);
                LatencyCurve {
                    points,
                    raw_minimum_ms: e.latency_ms,
                    chosen_ms: latency_ms,
                    near: latency_near.clone(),
                }
            }),
            registration_residuals: residuals,
            position_before_mm: before_pos.clone(),
            position_after_mm: held_pos.clone(),
            orientation_before_deg: before_rot.clone(),
            orientation_after_deg: held_rot.clone(),
            slices: slices(&model, &samples),
            cv: cv
                .scores
                .iter()
                .map(|s| CvRow {
                    model: s.spec.to_string(),
                    position_mm: s.position_mm,
                    orientation_deg: s.orientation_deg,
                    chosen: s.spec == spec,
                })
                .collect(),
            notes: vec![
                "Residuals and errors are in field-generator coordinates (mm).".into(),
                "The model is fitted for the paired EM sensor; other sensors share the field only \
                 approximately."
                    .into(),
            ],
        }
    });
    Ok(FitOutcome {
        calibration,
        summary,
        report,
    })
}

/// Heat-map slices of the fitted position-error magnitude through the centre of the box.
fn slices(model: &Model, samples: &[ErrorSample]) -> Vec<Slice> {
    const N: usize = 40;
    let b: &Aabb = model.bounds();
    let c = [
        0.5 * (b.min[0] + b.max[0]),
        0.5 * (b.min[1] + b.max[1]),
        0.5 * (b.min[2] + b.max[2]),
    ];
    let w = b.widths();
    let names = ["x", "y", "z"];
    // (fixed axis, horizontal axis, vertical axis)
    [(2usize, 0usize, 1usize), (1, 0, 2), (0, 1, 2)]
        .iter()
        .map(|&(fixed, u, v)| {
            let mut values = Vec::with_capacity(N * N);
            for iv in 0..N {
                for iu in 0..N {
                    let mut p = Point3::from(c);
                    p[u] = b.min[u] + (iu as f64 + 0.5) / N as f64 * w[u];
                    p[v] = b.min[v] + (iv as f64 + 0.5) / N as f64 * w[v];
                    values.push(
                        model
                            .eval(&p)
                            .map(|e| (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt()),
                    );
                }
            }
            let slab = w[fixed] / 6.0;
            let points = samples
                .iter()
                .filter(|s| (s.p[fixed] - c[fixed]).abs() <= slab)
                .map(|s| (s.p[u], s.p[v]))
                .collect();
            Slice {
                title: format!(
                    "{} = {:.1} mm (±{:.0} mm slab)",
                    names[fixed], c[fixed], slab
                ),
                x_label: format!("{} (mm)", names[u]),
                y_label: format!("{} (mm)", names[v]),
                x_range: (b.min[u], b.max[u]),
                y_range: (b.min[v], b.max[v]),
                values,
                nx: N,
                points,
            }
        })
        .collect()
}

/// What goes into the calibration file.
struct CalibrationParts<'a> {
    model: &'a Model,
    reg: &'a Registration,
    latency_ms: f64,
    pairing: &'a Pairing,
    serial: Option<String>,
    bound: SafetyBound,
    samples: &'a [ErrorSample],
    cv: &'a CvReport,
}

/// Assembles the calibration file's content and seals it (the returned value carries its
/// checksum, read back through the strict loader so that what is written is what loads).
fn build_calibration(parts: CalibrationParts<'_>) -> anyhow::Result<Calibration> {
    let r = &parts.reg.residual;
    let draft = Calibration {
        format: calibration::FORMAT.to_string(),
        version: calibration::VERSION,
        model: parts.model.clone(),
        registration: RegistrationRecord {
            f_a: PoseJson::from(&parts.reg.f_a),
            f_b: PoseJson::from(&parts.reg.f_b),
            residual: RegistrationResidual {
                mean_abs_mm: r.mean_abs_mm,
                rms_mm: r.rms_mm,
                max_mm: r.max_mm,
                n: r.n,
            },
        },
        latency_ms: parts.latency_ms,
        pairing: calibration::Pairing {
            em_tool: Handle(parts.pairing.em_tool).to_string(),
            ref_tool: Handle(parts.pairing.ref_tool).to_string(),
            ref_base: parts.pairing.ref_base.map(|h| Handle(h).to_string()),
        },
        device: DeviceInfo {
            serial: parts.serial,
        },
        safety_bound: parts.bound,
        fit_summary: FitSummary::from_samples(parts.samples, parts.model),
        cross_validation: parts.cv.clone(),
        validation: None,
        emcal_version: env!("CARGO_PKG_VERSION").to_string(),
        sha256: String::new(),
    };
    let text = crate::calibfile::to_text(&draft)?;
    Calibration::from_json(&text).context("the calibration does not load back")
}

#[cfg(test)]
mod tests {
    use super::*;
    use emcal_math::field::{KdTreeOptions, cross_validate_with};
    use nalgebra::Vector3;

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
                }
            })
            .collect()
    }

    #[test]
    fn held_out_residuals_are_the_cross_validation_figures() {
        let samples = sweep(1200);
        let options = FitOptions::default();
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
