//! The library's pipeline without the command line: simulated logs, the fit, the evaluation, the
//! offline correction, the report and a calibration file that loads back.

use emcal_calib::simulate::write_session;
use emcal_calib::{
    FitOptions, ModelChoice, PairingChoice, Selection, calibfile, correct_file, evaluate_log, fit,
    load_log, pairing_for,
};
use emcal_sim::{Phase, Scenario, Scene};

/// Short sessions: a linear model fits a 10 s sweep; the validation stays inside its cube.
const SCENARIO: &str = r#"
seed = 7
registration = { kind = "static", poses = 7, hold_s = 0.3, move_s = 0.4 }
calibration = { kind = "sweep", duration_s = 10.0 }
validation = { kind = "sweep", duration_s = 8.0, extent_mm = 140.0 }
"#;

#[test]
fn simulate_fit_evaluate_correct() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = Scenario::from_toml_str(SCENARIO).unwrap();
    let scene = Scene::new(&scenario, scenario.seed).unwrap();
    let mut written = 0u64;
    for phase in Phase::ALL {
        let session = scene.simulate_session(phase);
        let path = dir.path().join(format!("{}.mcap", phase.name()));
        let counts = write_session(&path, &scene, &session, &mut |n| written += n).unwrap();
        assert!(counts.em > 100 && counts.reference > 100, "{counts:?}");
    }
    assert!(written > 0);
    let log = |name: &str| load_log(&dir.path().join(name)).unwrap();
    let (cal, reg, val) = (
        log("calibration.mcap"),
        log("registration.mcap"),
        log("validation.mcap"),
    );
    let options = FitOptions {
        model: "bernstein:1".parse::<ModelChoice>().unwrap(),
        plots: true,
        ..FitOptions::default()
    };
    let outcome = fit(vec![cal], vec![reg], &options).unwrap();
    let report = &outcome.report;
    assert_eq!(report.model, "bernstein:1");
    assert!(report.latency_estimated);
    assert_eq!(report.sha256, outcome.calibration.sha256);
    assert!(report.frames_used.fit >= emcal_calib::MIN_FIT_SAMPLES);
    let plots = outcome.plots.as_ref().unwrap();
    assert_eq!(plots.position_after_mm.len(), report.frames_used.fit);
    let html = emcal_calib::report::render_fit(report, plots);
    assert!(html.contains(&report.sha256));

    let calib_path = dir.path().join("calibration.json");
    calibfile::save(&calib_path, &outcome.calibration).unwrap();
    let calibration = calibfile::load(&calib_path).unwrap();
    assert_eq!(calibration.sha256, outcome.calibration.sha256);

    let corrector = calibfile::corrector(&calibration, false);
    let pairing = pairing_for(&calibration, &PairingChoice::default()).unwrap();
    let ev = evaluate_log(&calibration, &corrector, &val, &pairing).unwrap();
    assert!(ev.frames > 100);
    assert!(
        ev.position_error_mm.corrected < ev.position_error_mm.original,
        "{ev:?}"
    );

    let input = dir.path().join("validation.mcap");
    let out = dir.path().join("corrected.mcap");
    let corrected = correct_file(&input, &out, &corrector, &Selection::default()).unwrap();
    assert!(corrected.stats.frames > 100 && corrected.stats.corrected > 0);
    assert!(corrected.truncated.is_none());
    // The output may not be the input.
    let err = correct_file(&input, &input, &corrector, &Selection::default()).unwrap_err();
    assert!(err.to_string().contains("is the input log"), "{err}");
}
