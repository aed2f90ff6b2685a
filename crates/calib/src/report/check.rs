//! The page of `emcal check --report FILE.html`: the verdict, the regions' table and the regions on
//! slices of the calibrated box, in the fit report's style (one self-contained HTML file, inline
//! CSS and SVG, the fit report's heat maps).
//!
//! The box is cut in half along each axis; each half's slice through its middle shows the four
//! octants it holds as a 2 × 2 heat map of their mean position error after correction (one colour
//! scale from 0 to the larger of the limit and the worst region), blank for an octant with too few
//! frames to be judged. Under each slice the octants that fail there are named.

use std::fmt::Write as _;

use emcal_math::field::Aabb;

use super::svg::{self, HeatMap, esc};
use crate::check::{CheckReport, Limits, RegionCheck};

const AXES: [&str; 3] = ["x", "y", "z"];

/// The octant of a region (bit `k` set on the upper side of axis `k`), from its centre.
fn octant(r: &RegionCheck, centre: &[f64; 3]) -> usize {
    (0..3).fold(0, |o, k| {
        o | (usize::from(r.centre_mm[k] >= centre[k]) << k)
    })
}

/// The page of a check of a calibration whose box is `bounds`, judged against `limits`.
pub fn render(report: &CheckReport, limits: Limits, bounds: &Aabb) -> String {
    let centre: [f64; 3] = std::array::from_fn(|k| 0.5 * (bounds.min[k] + bounds.max[k]));
    let mut by_octant: [Option<&RegionCheck>; 8] = [None; 8];
    for r in &report.regions {
        if let Some(slot) = by_octant.get_mut(octant(r, &centre)) {
            *slot = Some(r);
        }
    }
    let verdict = if report.holds { "holds" } else { "fails" };
    let mut h = String::with_capacity(32 * 1024);
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>emcal check: {verdict}</title>\
         <style>{}</style></head><body><h1>emcal check: the calibration {verdict}</h1>\
         <p class=\"sub\">emcal {}</p><p>Mean error after correction {:.3} mm, {:.3}&deg; \
         (limits {} mm, {}&deg;, overall and in every region).</p>",
        super::CSS,
        env!("CARGO_PKG_VERSION"),
        report.position_error_mm,
        report.orientation_error_deg,
        limits.position_mm,
        limits.orientation_deg
    );
    table(&mut h, report);
    let worst = report
        .regions
        .iter()
        .map(|r| r.position_error_mm)
        .fold(limits.position_mm, f64::max);
    h.push_str(
        "<h2>The regions on slices</h2><p class=\"note\">Each half of the calibrated box, cut \
         through its middle: the mean position error after correction of the four octants it \
         holds (blank: too few frames to judge). One colour scale, from 0 to the larger of the \
         limit and the worst region.</p><div class=\"row\">",
    );
    for (normal, side) in [(2, 0), (2, 1), (1, 0), (1, 1), (0, 0), (0, 1)] {
        slice(&mut h, &by_octant, bounds, (normal, side), (0.0, worst));
    }
    h.push_str("</div></body></html>\n");
    h
}

/// The regions' table, worst first.
fn table(h: &mut String, report: &CheckReport) {
    h.push_str(
        "<h2>Regions</h2><table><tr><th>octant</th><th>centre (mm)</th><th>frames</th>\
         <th>position (mm)</th><th>orientation (&deg;)</th><th>verdict</th></tr>",
    );
    for r in &report.regions {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>({:.0}, {:.0}, {:.0})</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td></tr>",
            esc(&r.name),
            r.centre_mm[0],
            r.centre_mm[1],
            r.centre_mm[2],
            r.frames,
            r.position_error_mm,
            r.orientation_error_deg,
            if r.holds { "holds" } else { "<b>fails</b>" }
        );
    }
    h.push_str("</table>");
}

/// One half's slice: the plane normal to axis `normal` through the middle of its `side` half.
fn slice(
    h: &mut String,
    by_octant: &[Option<&RegionCheck>; 8],
    bounds: &Aabb,
    (normal, side): (usize, usize),
    scale: (f64, f64),
) {
    let (u, v) = match normal {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    let at =
        bounds.min[normal] + (0.25 + 0.5 * side as f64) * (bounds.max[normal] - bounds.min[normal]);
    let mut values = [None; 4];
    let mut failing = Vec::new();
    for (cell, value) in values.iter_mut().enumerate() {
        let o = (side << normal) | ((cell & 1) << u) | ((cell >> 1 & 1) << v);
        if let Some(Some(r)) = by_octant.get(o) {
            *value = Some(r.position_error_mm);
            if !r.holds {
                failing.push(esc(&r.name));
            }
        }
    }
    let title = format!(
        "{} {} half ({} = {at:.0} mm)",
        AXES[normal],
        if side == 1 { "upper" } else { "lower" },
        AXES[normal]
    );
    let (xl, yl) = (format!("{} (mm)", AXES[u]), format!("{} (mm)", AXES[v]));
    h.push_str("<div>");
    h.push_str(&svg::heat_map(&HeatMap {
        title: &title,
        x_label: &xl,
        y_label: &yl,
        value_label: "mean error (mm)",
        x_range: (bounds.min[u], bounds.max[u]),
        y_range: (bounds.min[v], bounds.max[v]),
        values: &values,
        nx: 2,
        points: &[],
        scale: Some(scale),
    }));
    if failing.is_empty() {
        h.push_str("<p class=\"note\">every judged octant here holds</p>");
    } else {
        let _ = write!(
            h,
            "<p class=\"note\">fails here: {}</p>",
            failing.join(", ")
        );
    }
    h.push_str("</div>");
}

#[cfg(test)]
mod tests {
    use super::*;

    fn region(name: &str, centre_mm: [f64; 3], position_error_mm: f64, holds: bool) -> RegionCheck {
        RegionCheck {
            name: name.to_owned(),
            centre_mm,
            frames: 50,
            position_error_mm,
            orientation_error_deg: 0.1,
            holds,
        }
    }

    #[test]
    fn names_the_failing_region_under_the_slices_that_hold_it() {
        let bounds = Aabb {
            min: [-100.0, -100.0, -300.0],
            max: [100.0, 100.0, -100.0],
        };
        let report = CheckReport {
            holds: false,
            position_error_mm: 0.4,
            orientation_error_deg: 0.1,
            regions: vec![
                region("x+ y+ z+", [50.0, 50.0, -150.0], 1.2, false),
                region("x- y- z-", [-50.0, -50.0, -250.0], 0.2, true),
            ],
        };
        let limits = Limits {
            position_mm: 0.5,
            orientation_deg: 0.3,
        };
        let page = render(&report, limits, &bounds);
        assert!(page.starts_with("<!DOCTYPE html>"));
        assert!(page.contains("the calibration fails"));
        assert_eq!(page.matches("<svg").count(), 6);
        // The upper half of each axis holds x+ y+ z+; the lower halves do not.
        assert_eq!(page.matches("fails here: x+ y+ z+").count(), 3, "{page}");
        assert_eq!(page.matches("every judged octant here holds").count(), 3);
        // The table names both, worst first.
        let (a, b) = (
            page.find("<td>x+ y+ z+</td>"),
            page.find("<td>x- y- z-</td>"),
        );
        assert!(a.is_some() && a < b);
    }
}
