//! The calibration report of `emcal fit --report FILE.html`: one self-contained HTML file (inline
//! CSS and inline SVG; no scripts, no external resources).
//!
//! The renderer is pure: [`render`] turns a [`ReportInput`] of plain numbers into a string, so it is
//! tested without any fit; [`from_fit`] gathers them from a fit's typed [`FitReport`] and
//! [`FitPlots`], and [`render_fit`] does both.

pub mod check;
mod svg;

use std::fmt::Write as _;

use svg::{HeatMap, Marker, Series, Style, esc};

use crate::fit::{FitPlots, FitReport};
pub use crate::fit::{LatencyCurve, Slice};

/// One cross-validation candidate.
#[derive(Clone, Debug, Default)]
pub struct CvRow {
    /// The model in `--model` syntax.
    pub model: String,
    /// Mean held-out position error magnitude (mm).
    pub position_mm: f64,
    /// Mean held-out orientation error magnitude (degrees).
    pub orientation_deg: f64,
    /// Whether this is the model written to the calibration file.
    pub chosen: bool,
}

/// Everything the report shows, as plain numbers.
#[derive(Clone, Debug, Default)]
pub struct ReportInput {
    /// Page title.
    pub title: String,
    /// Summary rows `(name, value)`, shown first.
    pub summary: Vec<(String, String)>,
    /// Mean |registration residual| per axis, mm (Table 1).
    pub residual_mean_abs_mm: [f64; 3],
    /// Registration residual RMS and max (mm).
    pub residual_rms_max_mm: (f64, f64),
    /// The latency search, when the latency was estimated.
    pub latency: Option<LatencyCurve>,
    /// Per-sample registration residuals `E_R(k)` `[x, y, z]` in field-generator coordinates (mm).
    pub registration_residuals: Vec<[f64; 3]>,
    /// Position error magnitudes before correction (mm), one per fit frame.
    pub position_before_mm: Vec<f64>,
    /// Held-out position error magnitudes after correction (mm).
    pub position_after_mm: Vec<f64>,
    /// Orientation error magnitudes before correction (degrees).
    pub orientation_before_deg: Vec<f64>,
    /// Held-out orientation error magnitudes after correction (degrees).
    pub orientation_after_deg: Vec<f64>,
    /// Heat maps of the fitted error magnitude.
    pub slices: Vec<Slice>,
    /// Each fit frame's axis angle from the mean axis (degrees), in the order of the error
    /// magnitudes (empty: no plot).
    pub axis_angle_deg: Vec<f64>,
    /// Every cross-validation candidate.
    pub cv: Vec<CvRow>,
    /// Notes printed at the end (what was used, warnings).
    pub notes: Vec<String>,
    /// Arrival delay over time above each device's clock, per log (empty under `--timing host`).
    pub arrival_delays: Vec<ArrivalPlot>,
}

/// One log's arrival delays, points `(s, ms)`.
#[derive(Clone, Debug, Default)]
pub struct ArrivalPlot {
    /// The log.
    pub log: String,
    /// The EM tracker's.
    pub em: Vec<(f64, f64)>,
    /// The reference tracker's.
    pub reference: Vec<(f64, f64)>,
}

const CSS: &str = "body{font-family:Helvetica,Arial,sans-serif;font-size:15px;color:#1a1a1a;margin:24px auto;max-width:1320px;padding:0 16px}\
h1{font-size:26px;margin-bottom:4px}h2{font-size:20px;margin-top:34px;border-bottom:1px solid #ccc;padding-bottom:4px}\
p.sub{color:#555;margin-top:0}table{border-collapse:collapse;margin:10px 0}th,td{border:1px solid #ccc;padding:5px 12px;text-align:left}\
th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}tr.chosen td{background:#e8f3e8;font-weight:bold}\
.row{display:flex;flex-wrap:wrap;gap:16px;align-items:flex-start}.row svg{border:1px solid #ddd}\
.note{color:#444;font-size:14px}";

/// Renders the report as one HTML document.
pub fn render(r: &ReportInput) -> String {
    let mut h = String::with_capacity(64 * 1024);
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{}</title><style>{CSS}</style></head><body>",
        esc(&r.title)
    );
    let _ = write!(
        h,
        "<h1>{}</h1><p class=\"sub\">emcal {} &middot; Wu &amp; Taylor calibration</p>",
        esc(&r.title),
        env!("CARGO_PKG_VERSION")
    );
    summary(&mut h, r);
    table1(&mut h, r);
    latency(&mut h, r);
    arrival(&mut h, r);
    errors(&mut h, r);
    axis_angle(&mut h, r);
    slices(&mut h, r);
    cross_validation(&mut h, r);
    notes(&mut h, r);
    h.push_str("</body></html>\n");
    h
}

/// The report of a fit: the summary rows from the typed [`FitReport`], the plots from
/// [`FitPlots`].
pub fn from_fit(report: &FitReport, plots: &FitPlots) -> ReportInput {
    let p = &report.pairing;
    let b = &report.safety_bound;
    let before = &report.fit_error_before;
    let summary = vec![
        (
            "latency".to_string(),
            format!(
                "{:.2} ms ({})",
                report.latency_ms,
                if report.latency_estimated {
                    "estimated"
                } else {
                    "fixed"
                }
            ),
        ),
        ("model".into(), report.model.clone()),
        (
            "cross-validated error (held out)".into(),
            format!(
                "{:.3} mm, {:.3}°",
                report.cv_position_error_mm, report.cv_orientation_error_deg
            ),
        ),
        (
            "error before correction".into(),
            format!(
                "{:.3} mm, {:.3}°",
                before.position_mm, before.orientation_deg
            ),
        ),
        (
            "frames used".into(),
            format!(
                "registration {}, fit {}",
                report.frames_used.registration, report.frames_used.fit
            ),
        ),
        (
            "pairing".into(),
            format!(
                "EM {} · reference {}{}",
                p.em_tool,
                p.ref_tool,
                p.ref_base
                    .as_ref()
                    .map(|h| format!(" relative to base {h}"))
                    .unwrap_or_default()
            ),
        ),
        (
            "safety bound".into(),
            format!("{:.2} mm, {:.2}°", b.position_mm, b.orientation_deg),
        ),
        ("frame timing".into(), timing_row(report)),
        ("calibration sha256".into(), report.sha256.clone()),
        ("logs".into(), plots.logs.join(", ")),
    ];
    ReportInput {
        title: "emcal calibration report".into(),
        summary,
        residual_mean_abs_mm: report.registration_residual_mm,
        residual_rms_max_mm: (report.registration_rms_mm, report.registration_max_mm),
        latency: plots.latency.clone(),
        registration_residuals: plots.registration_residuals.clone(),
        position_before_mm: plots.position_before_mm.clone(),
        position_after_mm: plots.position_after_mm.clone(),
        orientation_before_deg: plots.orientation_before_deg.clone(),
        orientation_after_deg: plots.orientation_after_deg.clone(),
        slices: plots.slices.clone(),
        axis_angle_deg: plots.axis_angle_deg.clone(),
        cv: report
            .cross_validation
            .iter()
            .map(|s| CvRow {
                model: s.model.clone(),
                position_mm: s.position_mm,
                orientation_deg: s.orientation_deg,
                chosen: s.chosen,
            })
            .collect(),
        arrival_delays: plots
            .arrival_delays
            .iter()
            .map(|d| ArrivalPlot {
                log: d.path.clone(),
                em: thinned(&d.em),
                reference: thinned(&d.reference),
            })
            .collect(),
        notes: vec![
            "Residuals and errors are in field-generator coordinates (mm).".into(),
            "The model is fitted for the paired EM sensor; other sensors share the field only \
             approximately."
                .into(),
        ],
    }
}

/// Renders the report of a fit as one HTML document.
pub fn render_fit(report: &FitReport, plots: &FitPlots) -> String {
    render(&from_fit(report, plots))
}

/// At most about [`ARRIVAL_POINTS`] points of a delay series: the largest delay of each run of
/// frames (so that stalls and bursts stay visible), at the run's first time.
fn thinned(d: &crate::clock::DelaySeries) -> Vec<(f64, f64)> {
    let n = d.t_s.len().min(d.delay_ms.len());
    let step = n.div_ceil(ARRIVAL_POINTS).max(1);
    (0..n)
        .step_by(step)
        .map(|i| {
            let end = (i + step).min(n);
            let worst = d.delay_ms[i..end].iter().copied().fold(f64::MIN, f64::max);
            (d.t_s[i], worst)
        })
        .collect()
}

/// The clocks in one line.
fn timing_row(report: &FitReport) -> String {
    let Some(c) = report.clock else {
        return "host arrival times".into();
    };
    let one = |name: &str, c: Option<emcal_math::clock::ClockSummary>| match c {
        Some(c) => format!(
            "{name} {:.4} Hz ({:+.1} ppm), jitter {:.2} ms, {} late, {} segment(s)",
            c.rate_hz, c.drift_ppm, c.jitter_ms, c.late_frames, c.segments
        ),
        None => format!("{name} host arrival"),
    };
    format!(
        "device clocks: {} · {}",
        one("EM", c.em),
        one("reference", c.reference)
    )
}

/// Points per arrival-delay series in the report.
const ARRIVAL_POINTS: usize = 1500;

/// Arrival delay over time, per log, when frames were timed by the devices' clocks.
fn arrival(h: &mut String, r: &ReportInput) {
    if r.arrival_delays.is_empty() {
        return;
    }
    h.push_str(
        "<h2>Arrival delay</h2><p class=\"note\">How late each frame reached the host after its \
         device clock's lower envelope (the largest of each run of frames is drawn). Frames are \
         timed by the device clocks, so these delays do not enter the fit.</p><div class=\"row\">",
    );
    for a in &r.arrival_delays {
        let series = [
            Series {
                name: "EM",
                points: &a.em,
                style: Style::Dots,
            },
            Series {
                name: "reference",
                points: &a.reference,
                style: Style::Dots,
            },
        ];
        h.push_str(&svg::line_chart(
            &a.log,
            "time in log (s)",
            "arrival delay (ms)",
            &series,
            None,
        ));
    }
    h.push_str("</div>");
}

/// The summary table.
fn summary(h: &mut String, r: &ReportInput) {
    h.push_str("<h2>Summary</h2><table>");
    for (k, v) in &r.summary {
        let _ = write!(h, "<tr><th>{}</th><td>{}</td></tr>", esc(k), esc(v));
    }
    h.push_str("</table>");
}

/// Table 1 and the registration residual plots.
fn table1(h: &mut String, r: &ReportInput) {
    let [x, y, z] = r.residual_mean_abs_mm;
    let _ = write!(
        h,
        "<h2>Registration residual (Table 1)</h2><table><tr><th></th><th>x</th><th>y</th><th>z</th><th>RMS</th><th>max</th></tr>\
         <tr><th>mean |E<sub>R</sub>| (mm)</th><td class=\"num\">{x:.3}</td><td class=\"num\">{y:.3}</td><td class=\"num\">{z:.3}</td>\
         <td class=\"num\">{:.3}</td><td class=\"num\">{:.3}</td></tr></table>",
        r.residual_rms_max_mm.0, r.residual_rms_max_mm.1
    );
    h.push_str("<div class=\"row\">");
    let series: [Vec<(f64, f64)>; 3] = std::array::from_fn(|axis| {
        r.registration_residuals
            .iter()
            .enumerate()
            .map(|(k, e)| (k as f64, e[axis]))
            .collect()
    });
    h.push_str(&svg::line_chart(
        "Registration residual per axis",
        "registration sample",
        "residual E_R (mm)",
        &[
            Series {
                name: "x",
                points: &series[0],
                style: Style::Dots,
            },
            Series {
                name: "y",
                points: &series[1],
                style: Style::Dots,
            },
            Series {
                name: "z",
                points: &series[2],
                style: Style::Dots,
            },
        ],
        None,
    ));
    let mags: Vec<f64> = r
        .registration_residuals
        .iter()
        .map(|e| (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt())
        .collect();
    h.push_str(&svg::histogram(
        "Registration residual magnitude",
        "|E_R| (mm)",
        &[("|E_R|", &mags)],
        30,
    ));
    h.push_str("</div>");
}

/// The latency search.
fn latency(h: &mut String, r: &ReportInput) {
    h.push_str("<h2>Latency</h2>");
    match &r.latency {
        Some(curve) => {
            let label = format!("{:.2} ms", curve.chosen_ms);
            let _ = write!(
                h,
                "<p class=\"note\">Minimum of the scan of the raw frames: {:.2} ms; after the \
                 refinement rounds on corrected frames: {:.2} ms (used).</p>",
                curve.raw_minimum_ms, curve.chosen_ms
            );
            let marker = Marker {
                x: curve.chosen_ms,
                label: &label,
            };
            h.push_str("<div class=\"row\">");
            h.push_str(&svg::line_chart(
                "Registration residual vs assumed EM delay",
                "delay (ms; > 0: EM lags)",
                "RMS residual (mm)",
                &[Series {
                    name: "residual",
                    points: &curve.points,
                    style: Style::Line,
                }],
                Some(&marker),
            ));
            // The neighbourhood of the minimum: the refinement rounds' scan of the corrected
            // frames when there is one, else the raw scan's points near the minimum.
            let (near, title) = if curve.near.len() >= 4 {
                (curve.near.clone(), "Near the minimum, corrected frames")
            } else {
                let near = curve
                    .points
                    .iter()
                    .copied()
                    .filter(|p| (p.0 - curve.chosen_ms).abs() <= 12.5)
                    .collect();
                (near, "Near the minimum (±12.5 ms)")
            };
            if near.len() >= 4 {
                h.push_str(&svg::line_chart(
                    title,
                    "delay (ms)",
                    "RMS residual (mm)",
                    &[Series {
                        name: "residual",
                        points: &near,
                        style: Style::Line,
                    }],
                    Some(&marker),
                ));
            }
            h.push_str("</div>");
        }
        None => h.push_str(
            "<p class=\"note\">The latency was fixed on the command line; no search was run.</p>",
        ),
    }
}

/// The error distributions before and after correction.
fn errors(h: &mut String, r: &ReportInput) {
    h.push_str(
        "<h2>Error before and after correction</h2><p class=\"note\">Before: every fit frame against the \
         reference through the registration. After: held-out frames of the chosen model's cross-validation \
         (each frame corrected by a model that never saw its time block).</p><div class=\"row\">",
    );
    h.push_str(&svg::histogram(
        "Position error magnitude",
        "|e| (mm)",
        &[
            ("before", &r.position_before_mm),
            ("after (held out)", &r.position_after_mm),
        ],
        40,
    ));
    h.push_str(&svg::histogram(
        "Orientation error magnitude",
        "angle (deg)",
        &[
            ("before", &r.orientation_before_deg),
            ("after (held out)", &r.orientation_after_deg),
        ],
        40,
    ));
    h.push_str("</div>");
}

/// Width of the axis-angle bins (degrees).
const AXIS_BIN_DEG: f64 = 5.0;
/// Fewest frames in a bin for its mean to be drawn.
const AXIS_BIN_MIN: usize = 10;

/// `(bin centre, mean)` of `values` binned by `angles`, bins with at least [`AXIS_BIN_MIN`] values.
fn binned_means(angles: &[f64], values: &[f64]) -> Vec<(f64, f64)> {
    let mut bins: Vec<(f64, usize)> = Vec::new();
    for (a, v) in angles.iter().zip(values) {
        if !(a.is_finite() && v.is_finite() && *a >= 0.0) {
            continue;
        }
        let i = (a / AXIS_BIN_DEG) as usize;
        if bins.len() <= i {
            bins.resize(i + 1, (0.0, 0));
        }
        if let Some(b) = bins.get_mut(i) {
            b.0 += v;
            b.1 += 1;
        }
    }
    bins.iter()
        .enumerate()
        .filter(|(_, b)| b.1 >= AXIS_BIN_MIN)
        .map(|(i, b)| ((i as f64 + 0.5) * AXIS_BIN_DEG, b.0 / b.1 as f64))
        .collect()
}

/// The mean error against the sensor axis's angle from the mean axis, before and after (held
/// out): flat after correction when the model captures the error's orientation dependence.
fn axis_angle(h: &mut String, r: &ReportInput) {
    let widest = r.axis_angle_deg.iter().copied().fold(0.0, f64::max);
    if widest < AXIS_BIN_DEG {
        return;
    }
    h.push_str(
        "<h2>Error against the sensor axis</h2><p class=\"note\">Mean error magnitude of the fit \
         frames in 5° bins of the angle between the measured sensor axis (R·z) and the frames' mean \
         axis; after: held out, as above.</p><div class=\"row\">",
    );
    let charts = [
        (
            "Position error vs axis angle",
            "mean |e| (mm)",
            &r.position_before_mm,
            &r.position_after_mm,
        ),
        (
            "Orientation error vs axis angle",
            "mean angle (deg)",
            &r.orientation_before_deg,
            &r.orientation_after_deg,
        ),
    ];
    for (title, y_label, before, after) in charts {
        let (b, a) = (
            binned_means(&r.axis_angle_deg, before),
            binned_means(&r.axis_angle_deg, after),
        );
        h.push_str(&svg::line_chart(
            title,
            "axis angle from the mean axis (deg)",
            y_label,
            &[
                Series {
                    name: "before",
                    points: &b,
                    style: Style::Line,
                },
                Series {
                    name: "after (held out)",
                    points: &a,
                    style: Style::Line,
                },
            ],
            None,
        ));
    }
    h.push_str("</div>");
}

/// Heat maps of the fitted field.
fn slices(h: &mut String, r: &ReportInput) {
    if !r.slices.is_empty() {
        h.push_str(
            "<h2>Fitted position error magnitude on slices through the centre</h2><p class=\"note\">\
             |ê(p)| of the chosen model on three axis-aligned planes through the centre of the calibrated box; \
             white dots: fit samples within a slab around the plane, projected onto it. One colour scale.</p><div class=\"row\">",
        );
        let (lo, hi) = svg::min_max(
            r.slices
                .iter()
                .flat_map(|s| s.values.iter().flatten().copied()),
        );
        let scale = (lo.is_finite() && hi > lo).then_some((0.0, hi));
        for s in &r.slices {
            h.push_str(&svg::heat_map(&HeatMap {
                title: &s.title,
                x_label: &s.x_label,
                y_label: &s.y_label,
                value_label: "|ê| (mm)",
                x_range: s.x_range,
                y_range: s.y_range,
                values: &s.values,
                nx: s.nx,
                points: &s.points,
                scale,
            }));
        }
        h.push_str("</div>");
    }
}

/// The cross-validation table.
fn cross_validation(h: &mut String, r: &ReportInput) {
    if !r.cv.is_empty() {
        h.push_str(
            "<h2>Cross-validation (5 contiguous time blocks)</h2><table><tr><th>model</th>\
             <th>held-out position error (mm)</th><th>held-out orientation error (deg)</th></tr>",
        );
        for row in &r.cv {
            let _ = write!(
                h,
                "<tr{}><td>{}{}</td><td class=\"num\">{:.4}</td><td class=\"num\">{:.4}</td></tr>",
                if row.chosen { " class=\"chosen\"" } else { "" },
                esc(&row.model),
                if row.chosen { " (chosen)" } else { "" },
                row.position_mm,
                row.orientation_deg
            );
        }
        h.push_str("</table>");
    }
}

/// The notes.
fn notes(h: &mut String, r: &ReportInput) {
    if !r.notes.is_empty() {
        h.push_str("<h2>Notes</h2><ul>");
        for n in &r.notes {
            let _ = write!(h, "<li class=\"note\">{}</li>", esc(n));
        }
        h.push_str("</ul>");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> ReportInput {
        ReportInput {
            title: "Calibration <test>".into(),
            summary: vec![("latency".into(), "80.00 ms".into())],
            residual_mean_abs_mm: [0.43, 0.65, 0.84],
            residual_rms_max_mm: (1.0, 2.5),
            latency: Some(LatencyCurve {
                raw_minimum_ms: 80.0,
                near: Vec::new(),
                points: (-30..=30)
                    .map(|i| (i as f64 * 10.0, 1.0 + ((i - 8) as f64).powi(2) * 0.01))
                    .collect(),
                chosen_ms: 80.0,
            }),
            registration_residuals: (0..50).map(|k| [k as f64 * 0.01, -0.2, 0.3]).collect(),
            position_before_mm: vec![2.0, 2.2, 1.8],
            position_after_mm: vec![0.2, 0.25],
            orientation_before_deg: vec![0.6, 0.7],
            orientation_after_deg: vec![0.05, 0.06],
            slices: vec![Slice {
                title: "z = 0.0 mm".into(),
                x_label: "x (mm)".into(),
                y_label: "y (mm)".into(),
                x_range: (-100.0, 100.0),
                y_range: (-100.0, 100.0),
                values: (0..16).map(|i| Some(i as f64 / 8.0)).collect(),
                nx: 4,
                points: vec![(0.0, 0.0)],
            }],
            axis_angle_deg: Vec::new(),
            cv: vec![
                CvRow {
                    model: "bernstein:3".into(),
                    position_mm: 0.3,
                    orientation_deg: 0.06,
                    chosen: false,
                },
                CvRow {
                    model: "bernstein:4".into(),
                    position_mm: 0.2,
                    orientation_deg: 0.05,
                    chosen: true,
                },
            ],
            notes: vec!["a & b".into()],
            arrival_delays: vec![ArrivalPlot {
                log: "cal.mcap".into(),
                em: vec![(0.0, 0.1), (1.0, 42.0)],
                reference: vec![(0.0, 0.0), (1.0, 0.2)],
            }],
        }
    }

    #[test]
    fn report_is_self_contained_and_complete() {
        let html = render(&sample());
        assert!(html.starts_with("<!DOCTYPE html>"));
        assert!(!html.contains("<script"), "no scripts");
        assert!(
            !html.contains("http://")
                || html.matches("http://").count()
                    == html.matches("xmlns=\"http://www.w3.org/2000/svg\"").count(),
            "no external resources beyond the SVG namespace"
        );
        assert!(!html.contains("https://"));
        assert!(!html.contains("<link") && !html.contains("<img"));
        // 2 registration plots, latency, arrival delay, 2 histograms, 1 heat map.
        assert_eq!(html.matches("<svg").count(), 7);
        assert!(html.contains("Arrival delay") && html.contains("cal.mcap"));
        assert!(html.contains("Calibration &lt;test&gt;"));
        assert!(html.contains("0.430") && html.contains("0.650") && html.contains("0.840"));
        assert!(html.contains("80.00 ms"));
        assert!(html.contains("bernstein:4 (chosen)"));
        assert!(html.contains("a &amp; b"));
        assert!(html.contains(r#"data-name="after (held out)""#));
        let body = html
            .split("<body>")
            .nth(1)
            .unwrap()
            .split("</body>")
            .next()
            .unwrap();
        svg::tests::assert_well_formed(body);
    }

    #[test]
    fn error_against_the_axis_angle_is_plotted_when_the_axes_spread() {
        let mut r = sample();
        let n = 400;
        r.axis_angle_deg = (0..n).map(|i| 30.0 * i as f64 / n as f64).collect();
        r.position_before_mm = r.axis_angle_deg.iter().map(|a| 0.5 + 0.02 * a).collect();
        r.position_after_mm = vec![0.1; n];
        r.orientation_before_deg = vec![0.3; n];
        r.orientation_after_deg = vec![0.05; n];
        let html = render(&r);
        assert!(html.contains("Error against the sensor axis"));
        // Two more charts than the sample's 7.
        assert_eq!(html.matches("<svg").count(), 9);
        // Six 5° bins of 30°: the before curve rises from bin to bin.
        let b = binned_means(&r.axis_angle_deg, &r.position_before_mm);
        assert_eq!(b.len(), 6);
        assert!(b.windows(2).all(|w| w[1].1 > w[0].1), "{b:?}");
        assert!((b[0].0 - 2.5).abs() < 1e-12);
        // Narrow axes: no plot.
        r.axis_angle_deg = vec![1.0; n];
        assert_eq!(render(&r).matches("<svg").count(), 7);
    }

    #[test]
    fn fixed_latency_and_empty_parts_render() {
        let mut r = sample();
        r.latency = None;
        r.slices.clear();
        r.cv.clear();
        r.arrival_delays.clear();
        let html = render(&r);
        assert!(html.contains("fixed on the command line"));
        assert!(!html.contains("Arrival delay"));
        assert_eq!(html.matches("<svg").count(), 4);
    }
}
