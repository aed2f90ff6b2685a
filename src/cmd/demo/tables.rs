//! The demo's result (its `--json` object, `interfaces.md` "emcal demo --json") and the tables
//! printed from it for a human.

use std::collections::BTreeMap;

use emcal_calib::{CorrectStats, EvalReport, FitReport};
use serde::Serialize;

use super::score::{Row, TruthTable};

/// The validation frames outside the calibrated box (left raw, counted at their raw error).
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct OutsideBox {
    frames: usize,
    of: usize,
    fraction: f64,
}

impl From<&EvalReport> for OutsideBox {
    fn from(e: &EvalReport) -> OutsideBox {
        OutsideBox {
            frames: e.frames_outside,
            of: e.frames,
            fraction: e.outside_fraction(),
        }
    }
}

/// The estimated latency beside the simulated one.
#[derive(Clone, Debug, Serialize)]
pub(super) struct LatencyRow {
    pub(super) estimated_ms: f64,
    /// The scenario's latency (`null` when unknown).
    pub(super) true_ms: serde_json::Value,
}

/// What the client read through the proxy, compared with the proxy's log.
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct ClientCheck {
    pub(super) frames: usize,
    pub(super) matched: usize,
    pub(super) max_position_difference_mm: f64,
}

/// Messages recorded per session (live).
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct LiveFrames {
    pub(super) registration_messages: u64,
    pub(super) calibration_messages: u64,
    pub(super) validation_em_messages: usize,
    pub(super) validation_reference_messages: usize,
}

/// Session lengths (s, live).
#[derive(Clone, Copy, Debug, Serialize)]
pub(super) struct SessionsS {
    pub(super) registration: f64,
    pub(super) calibration: f64,
    pub(super) validation: f64,
    pub(super) validation_recorded: f64,
}

/// The demo's result.
#[derive(Clone, Debug, Serialize)]
pub(super) struct DemoResult {
    pub(super) mode: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) seed: Option<u64>,
    pub(super) table1_registration_residual_mm: [f64; 3],
    pub(super) table2_truth: TruthTable,
    pub(super) table2_eval: EvalReport,
    pub(super) outside_box: OutsideBox,
    pub(super) latency: LatencyRow,
    pub(super) fit: FitReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) client: Option<ClientCheck>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) frames: Option<LiveFrames>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) sessions_s: Option<SessionsS>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(super) correct: Option<CorrectStats>,
    pub(super) files: BTreeMap<&'static str, String>,
    pub(super) seconds: f64,
}

/// `100 · (1 − after / before)` (0 when there is no error before).
pub(super) fn improvement(before: f64, after: f64) -> f64 {
    if before > 0.0 {
        100.0 * (1.0 - after / before)
    } else {
        0.0
    }
}

/// Prints Table 1 and Table 2 (and what else the result holds) for a human.
/// Prints the demo's result: the JSON object with `--json`, else the tables under `title`.
pub(super) fn print_result(result: &DemoResult, json: bool, title: &str) -> anyhow::Result<()> {
    if json {
        crate::args::JsonArgs::print(result)?;
    } else {
        print_tables(result, title);
    }
    Ok(())
}

fn print_tables(result: &DemoResult, title: &str) {
    let s = &result.fit;
    println!("emcal demo: {title}\n");
    println!(
        "latency: {:.2} ms estimated{}; model: {} (cross-validated {:.3} mm, {:.3}°)\n",
        s.latency_ms,
        result
            .latency
            .true_ms
            .as_f64()
            .map(|t| format!(" (simulated: {t:.2} ms)"))
            .unwrap_or_default(),
        s.model,
        s.cv_position_error_mm,
        s.cv_orientation_error_deg
    );
    let r = &result.table1_registration_residual_mm;
    println!(
        "Table 1: registration residual, mean |E_R| per axis (mm), static registration poses ({} frames)",
        s.frames_used.registration
    );
    println!("  {:>8} {:>8} {:>8}", "x", "y", "z");
    println!("  {:>8.3} {:>8.3} {:>8.3}\n", r[0], r[1], r[2]);
    print_table2(result);
    if let Some(c) = &result.client {
        println!(
            "client through the proxy: {} frames, {} equal to the proxy's /aurora/corrected (max {:.2e} mm apart)\n",
            c.frames, c.matched, c.max_position_difference_mm
        );
    }
    println!(
        "files in {}:",
        result.files.get("dir").map_or("?", |d| d.as_str())
    );
    for (k, v) in &result.files {
        if *k != "dir" {
            println!("  {k:<18} {v}");
        }
    }
    println!("done in {:.1} s", result.seconds);
}

fn print_table2(result: &DemoResult) {
    let t = &result.table2_truth;
    let e = &result.table2_eval;
    println!(
        "Table 2: validation error, mean magnitude ({} frames vs truth, {} frames vs reference)",
        t.corrected_score.frames, e.frames
    );
    println!(
        "  {:<38} {:>9} {:>9} {:>12}",
        "", "original", "corrected", "improvement"
    );
    let row = |name: &str, a: f64, b: f64| {
        println!(
            "  {name:<38} {a:>9.3} {b:>9.3} {:>11.1}%",
            improvement(a, b)
        );
    };
    let truth = |name: &str, r: &Row| row(name, r.original, r.corrected);
    truth("position vs truth (mm)", &t.position_error_mm);
    truth("orientation vs truth (deg)", &t.orientation_error_deg);
    let (p, o) = (&e.position_error_mm, &e.orientation_error_deg);
    row("position vs reference, eval (mm)", p.original, p.corrected);
    row(
        "orientation vs reference, eval (deg)",
        o.original,
        o.corrected,
    );
    println!(
        "  outside the calibrated box: {} of {} validation frames ({:.1} %), left raw and counted at their raw error",
        e.frames_outside,
        e.frames,
        if e.frames > 0 {
            100.0 * e.frames_outside as f64 / e.frames as f64
        } else {
            0.0
        }
    );
    println!(
        "  (truth: raw and corrected under the corrected frames' best rigid alignment; eval through the calibration's own \
         registration and latency)\n"
    );
}
