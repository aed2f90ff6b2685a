//! `emcal demo --offline`: the fit/correct/eval steps on logs from `emcal simulate-log`.

use std::collections::BTreeMap;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context as _;
use emcal_calib::{PairingChoice, Selection};

use super::score::{TruthTable, score_log};
use super::tables::{DemoResult, LatencyRow, OutsideBox, print_result};
use super::{DemoArgs, fit_and_save, offline_scenario, simulate};
use crate::console;

/// The offline pipeline on `emcal simulate-log` logs.
pub(super) fn run(args: &DemoArgs) -> anyhow::Result<ExitCode> {
    let start = Instant::now();
    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let sim_dir = out.join("sim");
    let pb = console::spinner("simulating the lab");
    let scenario = offline_scenario(args, out)?;
    simulate(&sim_dir, Some(&scenario), args.seed).context("simulating the logs")?;
    pb.finish_and_clear();
    let registration = sim_dir.join("registration.mcap");
    let calibration_log = sim_dir.join("calibration.mcap");
    let validation = sim_dir.join("validation.mcap");

    let calib_path = out.join("calibration.json");
    let report_path = out.join("report.html");
    let outcome = fit_and_save(
        &calibration_log,
        &registration,
        args.model.model,
        PairingChoice::default(),
        &calib_path,
        &report_path,
    )?;

    let calibration = &outcome.calibration;
    let corrector = emcal_calib::calibfile::corrector(calibration, false);
    let corrected = out.join("validation-corrected.mcap");
    let expected = calibration.expected_error.as_ref();
    let selection = Selection::default();
    let stats = console::correct_file(&validation, &corrected, &corrector, &selection, expected)?;
    let pairing = emcal_calib::pairing_for(calibration, &PairingChoice::default())?;
    let log = console::load_log(&validation)?;
    let ev = emcal_calib::evaluate_log(calibration, &corrector, &log, &pairing)?;
    let (raw, cor) = score_log(&corrected, &corrected, pairing.em_tool)?;
    let truth_json: serde_json::Value = std::fs::read_to_string(sim_dir.join("truth.json"))
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default();

    let s = outcome.report;
    let files = BTreeMap::from([
        ("dir", out.display().to_string()),
        ("logs", sim_dir.display().to_string()),
        ("calibration", calib_path.display().to_string()),
        ("report", report_path.display().to_string()),
        ("corrected_log", corrected.display().to_string()),
    ]);
    let result = DemoResult {
        mode: "offline",
        seed: None,
        table1_registration_residual_mm: s.registration_residual_mm,
        table2_truth: TruthTable::new(&raw, &cor),
        table2_eval: ev,
        outside_box: OutsideBox::from(&ev),
        latency: LatencyRow {
            estimated_ms: s.latency_ms,
            true_ms: truth_json["latency_ms"].clone(),
        },
        fit: s,
        client: None,
        frames: None,
        sessions_s: None,
        correct: Some(stats),
        files,
        seconds: start.elapsed().as_secs_f64(),
    };
    print_result(
        &result,
        args.json.json,
        "simulated logs, offline pipeline (simulate → fit → correct → eval)",
    )?;
    Ok(ExitCode::SUCCESS)
}
