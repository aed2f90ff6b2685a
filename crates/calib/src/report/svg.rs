//! Small, dependency-free SVG plotting: axes with ticks and units, line series, histograms and heat
//! maps. Every function returns one self-contained `<svg>` element as a string.

use std::fmt::Write as _;

/// Width and height of every plot in CSS pixels.
pub const WIDTH: f64 = 620.0;
/// Plot height.
pub const HEIGHT: f64 = 340.0;
const MARGIN_LEFT: f64 = 70.0;
const MARGIN_RIGHT: f64 = 20.0;
const MARGIN_TOP: f64 = 36.0;
const MARGIN_BOTTOM: f64 = 52.0;

/// Series colours (colour-blind friendly, Okabe-Ito).
pub const COLOURS: [&str; 6] = [
    "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9",
];

/// Escapes text for HTML and SVG.
pub fn esc(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// "Nice" tick positions covering `[lo, hi]` with about `n` intervals.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !lo.is_finite() || !hi.is_finite() || hi <= lo || n == 0 {
        return vec![lo];
    }
    let raw = (hi - lo) / n as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let step = mag
        * if norm <= 1.0 {
            1.0
        } else if norm <= 2.0 {
            2.0
        } else if norm <= 2.5 {
            2.5
        } else if norm <= 5.0 {
            5.0
        } else {
            10.0
        };
    let start = (lo / step).ceil();
    let end = (hi / step).floor();
    let mut ticks = Vec::new();
    let mut k = start;
    while k <= end + 1e-9 && ticks.len() < 100 {
        let v = k * step;
        // Avoid "-0".
        ticks.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        k += 1.0;
    }
    ticks
}

/// Formats a tick label with as many decimals as the tick step needs.
fn tick_label(v: f64, ticks: &[f64]) -> String {
    let step = if ticks.len() >= 2 {
        (ticks[1] - ticks[0]).abs()
    } else {
        v.abs().max(1.0)
    };
    // The fewest decimals that represent the step exactly (0.25 -> 2, 5 -> 0).
    let decimals = (0..=6)
        .find(|&d| {
            let scaled = step * 10f64.powi(d);
            (scaled - scaled.round()).abs() < 1e-6 * scaled.max(1.0)
        })
        .unwrap_or(6) as usize;
    format!("{v:.decimals$}")
}

/// Extends a data range so that it is never empty and has a little air.
pub fn padded_range(lo: f64, hi: f64, pad_frac: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        let d = lo.abs().max(1.0) * 0.05;
        return (lo - d, hi + d);
    }
    let pad = (hi - lo) * pad_frac;
    (lo - pad, hi + pad)
}

/// A linear map from data coordinates to pixels.
#[derive(Clone, Copy, Debug)]
pub struct Frame {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
}

impl Frame {
    /// A frame with data ranges `[x0, x1]` × `[y0, y1]` inside the standard margins.
    pub fn new(x: (f64, f64), y: (f64, f64), width: f64, height: f64, right_margin: f64) -> Self {
        Frame {
            x0: x.0,
            x1: x.1,
            y0: y.0,
            y1: y.1,
            left: MARGIN_LEFT,
            right: width - right_margin,
            top: MARGIN_TOP,
            bottom: height - MARGIN_BOTTOM,
        }
    }

    /// Pixel x of data x.
    pub fn px(&self, x: f64) -> f64 {
        self.left + (x - self.x0) / (self.x1 - self.x0) * (self.right - self.left)
    }

    /// Pixel y of data y (up is up).
    pub fn py(&self, y: f64) -> f64 {
        self.bottom - (y - self.y0) / (self.y1 - self.y0) * (self.bottom - self.top)
    }
}

/// Opens an `<svg>` with a title, a frame and both axes with ticks, labels and grid lines.
fn open(out: &mut String, f: &Frame, width: f64, height: f64, title: &str, xl: &str, yl: &str) {
    let xticks = if width < 500.0 { 5 } else { 8 };
    let _ = write!(
        out,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="Helvetica, Arial, sans-serif" font-size="13">"##
    );
    let _ = write!(
        out,
        r##"<rect x="0" y="0" width="{width}" height="{height}" fill="#ffffff"/><text x="{}" y="22" font-size="15" font-weight="bold" text-anchor="middle">{}</text>"##,
        (f.left + f.right) / 2.0,
        esc(title)
    );
    let xt = nice_ticks(f.x0, f.x1, xticks);
    let yt = nice_ticks(f.y0, f.y1, 6);
    for &x in &xt {
        let p = f.px(x);
        let _ = write!(
            out,
            r##"<line x1="{p:.1}" y1="{:.1}" x2="{p:.1}" y2="{:.1}" stroke="#e4e4e4"/><line x1="{p:.1}" y1="{:.1}" x2="{p:.1}" y2="{:.1}" stroke="#333"/><text x="{p:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
            f.top,
            f.bottom,
            f.bottom,
            f.bottom + 5.0,
            f.bottom + 19.0,
            tick_label(x, &xt)
        );
    }
    for &y in &yt {
        let p = f.py(y);
        let _ = write!(
            out,
            r##"<line x1="{:.1}" y1="{p:.1}" x2="{:.1}" y2="{p:.1}" stroke="#e4e4e4"/><line x1="{:.1}" y1="{p:.1}" x2="{:.1}" y2="{p:.1}" stroke="#333"/><text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
            f.left,
            f.right,
            f.left - 5.0,
            f.left,
            f.left - 8.0,
            p + 4.0,
            tick_label(y, &yt)
        );
    }
    let _ = write!(
        out,
        r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#333"/><text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text transform="translate(16 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"##,
        f.left,
        f.top,
        f.right - f.left,
        f.bottom - f.top,
        (f.left + f.right) / 2.0,
        height - 12.0,
        esc(xl),
        (f.top + f.bottom) / 2.0,
        esc(yl)
    );
}

/// Draws a legend in the top-right corner of the plot area.
fn legend(out: &mut String, f: &Frame, names: &[(&str, &str)]) {
    let w = names
        .iter()
        .map(|(n, _)| n.chars().count())
        .max()
        .unwrap_or(0) as f64
        * 7.2
        + 34.0;
    let x = f.right - w - 6.0;
    let y = f.top + 6.0;
    let _ = write!(
        out,
        r##"<rect x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{:.1}" fill="#ffffff" fill-opacity="0.85" stroke="#999"/>"##,
        names.len() as f64 * 18.0 + 6.0
    );
    for (i, (name, colour)) in names.iter().enumerate() {
        let yy = y + 15.0 + i as f64 * 18.0;
        let _ = write!(
            out,
            r##"<rect x="{:.1}" y="{:.1}" width="16" height="8" fill="{colour}"/><text x="{:.1}" y="{:.1}">{}</text>"##,
            x + 6.0,
            yy - 8.0,
            x + 27.0,
            yy,
            esc(name)
        );
    }
}

/// How a series is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// A polyline (dots too when there are few points).
    Line,
    /// Dots only (for scattered samples such as residuals).
    Dots,
}

/// One series of a chart.
#[derive(Clone, Debug)]
pub struct Series<'a> {
    /// Legend name.
    pub name: &'a str,
    /// Points in data coordinates.
    pub points: &'a [(f64, f64)],
    /// How it is drawn.
    pub style: Style,
}

/// A vertical marker line with a label.
#[derive(Clone, Debug)]
pub struct Marker<'a> {
    /// Data x.
    pub x: f64,
    /// Label beside the line.
    pub label: &'a str,
}

/// A line chart of one or more series, optionally with a vertical marker.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series<'_>],
    marker: Option<&Marker<'_>>,
) -> String {
    let finite = |v: f64| v.is_finite();
    let xs = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0))
        .filter(|v| finite(*v));
    let ys = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .filter(|v| finite(*v));
    let (xlo, xhi) = min_max(xs);
    let (ylo, yhi) = min_max(ys);
    let (xlo, xhi) = padded_range(xlo, xhi, 0.0);
    let (ylo, yhi) = padded_range(ylo, yhi, 0.06);
    let f = Frame::new((xlo, xhi), (ylo, yhi), WIDTH, HEIGHT, MARGIN_RIGHT);
    let mut out = String::new();
    open(&mut out, &f, WIDTH, HEIGHT, title, x_label, y_label);
    for (i, s) in series.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let mut d = String::new();
        let mut pen_up = true;
        for &(x, y) in s.points {
            if !finite(x) || !finite(y) {
                pen_up = true;
                continue;
            }
            let _ = write!(
                d,
                "{}{:.1},{:.1} ",
                if pen_up { "M" } else { "L" },
                f.px(x),
                f.py(y)
            );
            pen_up = false;
        }
        if s.style == Style::Line {
            let _ = write!(
                out,
                r##"<path class="series" data-name="{}" d="{}" fill="none" stroke="{colour}" stroke-width="1.6"/>"##,
                esc(s.name),
                d.trim_end()
            );
        } else {
            let _ = write!(
                out,
                r##"<g class="series" data-name="{}" fill="{colour}" fill-opacity="0.75">"##,
                esc(s.name)
            );
        }
        if s.style == Style::Dots || s.points.len() <= 60 {
            let r = if s.style == Style::Dots { 1.8 } else { 2.2 };
            for &(x, y) in s.points.iter().filter(|p| finite(p.0) && finite(p.1)) {
                let _ = write!(
                    out,
                    r##"<circle cx="{:.1}" cy="{:.1}" r="{r}" fill="{colour}"/>"##,
                    f.px(x),
                    f.py(y)
                );
            }
        }
        if s.style == Style::Dots {
            out.push_str("</g>");
        }
    }
    if let Some(m) = marker
        && m.x.is_finite()
    {
        let p = f.px(m.x.clamp(xlo, xhi));
        let anchor = if p > (f.left + f.right) / 2.0 {
            ("end", -5.0)
        } else {
            ("start", 5.0)
        };
        let _ = write!(
            out,
            r##"<line class="marker" x1="{p:.1}" y1="{:.1}" x2="{p:.1}" y2="{:.1}" stroke="#C00000" stroke-width="1.5" stroke-dasharray="5 3"/><text x="{:.1}" y="{:.1}" fill="#C00000" text-anchor="{}">{}</text>"##,
            f.top,
            f.bottom,
            p + anchor.1,
            f.bottom - 8.0,
            anchor.0,
            esc(m.label)
        );
    }
    if series.len() > 1 {
        let names: Vec<(&str, &str)> = series
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name, COLOURS[i % COLOURS.len()]))
            .collect();
        legend(&mut out, &f, &names);
    }
    out.push_str("</svg>");
    out
}

/// Overlaid histograms of one or more samples on shared bins.
pub fn histogram(title: &str, x_label: &str, samples: &[(&str, &[f64])], bins: usize) -> String {
    let bins = bins.max(1);
    let all = samples
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| v.is_finite());
    let (lo, hi) = min_max(all);
    let (lo, hi) = if lo.is_finite() && lo >= 0.0 {
        // Magnitudes: start at zero.
        padded_range(0.0, hi, 0.0)
    } else {
        padded_range(lo, hi, 0.0)
    };
    let width = (hi - lo) / bins as f64;
    let counts: Vec<Vec<usize>> = samples
        .iter()
        .map(|(_, v)| {
            let mut c = vec![0usize; bins];
            for &x in v.iter().filter(|x| x.is_finite()) {
                let i = (((x - lo) / width).floor().max(0.0) as usize).min(bins - 1);
                c[i] += 1;
            }
            c
        })
        .collect();
    let max_count = counts
        .iter()
        .flat_map(|c| c.iter().copied())
        .max()
        .unwrap_or(0)
        .max(1);
    let f = Frame::new(
        (lo, hi),
        (0.0, max_count as f64 * 1.08),
        WIDTH,
        HEIGHT,
        MARGIN_RIGHT,
    );
    let mut out = String::new();
    open(&mut out, &f, WIDTH, HEIGHT, title, x_label, "frames");
    for (si, c) in counts.iter().enumerate() {
        let colour = COLOURS[si % COLOURS.len()];
        let _ = write!(
            out,
            r##"<g class="series" data-name="{}" fill="{colour}" fill-opacity="0.55" stroke="{colour}">"##,
            esc(samples[si].0)
        );
        for (i, &n) in c.iter().enumerate() {
            if n == 0 {
                continue;
            }
            let x0 = f.px(lo + i as f64 * width);
            let x1 = f.px(lo + (i + 1) as f64 * width);
            let y = f.py(n as f64);
            let _ = write!(
                out,
                r##"<rect x="{x0:.1}" y="{y:.1}" width="{:.1}" height="{:.1}"/>"##,
                (x1 - x0).max(0.5),
                f.py(0.0) - y
            );
        }
        out.push_str("</g>");
    }
    let names: Vec<(&str, &str)> = samples
        .iter()
        .enumerate()
        .map(|(i, s)| (s.0, COLOURS[i % COLOURS.len()]))
        .collect();
    legend(&mut out, &f, &names);
    out.push_str("</svg>");
    out
}

/// A heat map on a regular grid, with a colour bar and optional overlaid points.
#[derive(Clone, Debug)]
pub struct HeatMap<'a> {
    /// Plot title.
    pub title: &'a str,
    /// Horizontal axis label (with unit).
    pub x_label: &'a str,
    /// Vertical axis label (with unit).
    pub y_label: &'a str,
    /// Colour bar label (with unit).
    pub value_label: &'a str,
    /// Data range of the horizontal axis.
    pub x_range: (f64, f64),
    /// Data range of the vertical axis.
    pub y_range: (f64, f64),
    /// Values, row-major: `values[iy * nx + ix]`, cell centres evenly spread over the ranges; `None`
    /// is drawn blank.
    pub values: &'a [Option<f64>],
    /// Cells per row.
    pub nx: usize,
    /// Points to overlay, data coordinates.
    pub points: &'a [(f64, f64)],
    /// Shared colour scale `(lo, hi)`; `None` scales to this map's values.
    pub scale: Option<(f64, f64)>,
}

/// A perceptually even colour map (viridis, sampled), `t` in `[0, 1]`.
pub fn viridis(t: f64) -> String {
    const STOPS: [(f64, f64, f64); 9] = [
        (68.0, 1.0, 84.0),
        (71.0, 44.0, 122.0),
        (59.0, 81.0, 139.0),
        (44.0, 113.0, 142.0),
        (33.0, 144.0, 141.0),
        (39.0, 173.0, 129.0),
        (92.0, 200.0, 99.0),
        (170.0, 220.0, 50.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let s = t * (STOPS.len() - 1) as f64;
    let i = (s.floor() as usize).min(STOPS.len() - 2);
    let u = s - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * u).round() as u8;
    format!(
        "#{:02x}{:02x}{:02x}",
        mix(a.0, b.0),
        mix(a.1, b.1),
        mix(a.2, b.2)
    )
}

/// Renders a [`HeatMap`].
pub fn heat_map(h: &HeatMap<'_>) -> String {
    const W: f64 = 420.0;
    const H: f64 = 400.0;
    const BAR: f64 = 100.0;
    let nx = h.nx.max(1);
    let ny = h.values.len() / nx;
    let (vlo, vhi) = h
        .scale
        .unwrap_or_else(|| min_max(h.values.iter().flatten().copied()));
    let (vlo, vhi) = if vlo.is_finite() && vhi.is_finite() && vhi > vlo {
        (vlo, vhi)
    } else {
        padded_range(vlo, vhi, 0.0)
    };
    let f = Frame::new(h.x_range, h.y_range, W, H, BAR);
    let mut out = String::new();
    open(&mut out, &f, W, H, h.title, h.x_label, h.y_label);
    let cw = (h.x_range.1 - h.x_range.0) / nx as f64;
    let ch = (h.y_range.1 - h.y_range.0) / ny.max(1) as f64;
    out.push_str(r##"<g class="cells" shape-rendering="crispEdges">"##);
    for iy in 0..ny {
        for ix in 0..nx {
            let Some(Some(v)) = h.values.get(iy * nx + ix) else {
                continue;
            };
            let x0 = f.px(h.x_range.0 + ix as f64 * cw);
            let x1 = f.px(h.x_range.0 + (ix + 1) as f64 * cw);
            let y0 = f.py(h.y_range.0 + (iy + 1) as f64 * ch);
            let y1 = f.py(h.y_range.0 + iy as f64 * ch);
            let _ = write!(
                out,
                r##"<rect x="{x0:.1}" y="{y0:.1}" width="{:.2}" height="{:.2}" fill="{}"/>"##,
                x1 - x0 + 0.3,
                y1 - y0 + 0.3,
                viridis((v - vlo) / (vhi - vlo))
            );
        }
    }
    out.push_str("</g>");
    if !h.points.is_empty() {
        out.push_str(r##"<g class="points" fill="#ffffff" fill-opacity="0.8" stroke="#000" stroke-width="0.5">"##);
        for &(x, y) in h.points.iter().filter(|p| {
            p.0 >= h.x_range.0 && p.0 <= h.x_range.1 && p.1 >= h.y_range.0 && p.1 <= h.y_range.1
        }) {
            let _ = write!(
                out,
                r##"<circle cx="{:.1}" cy="{:.1}" r="1.8"/>"##,
                f.px(x),
                f.py(y)
            );
        }
        out.push_str("</g>");
    }
    // Colour bar.
    let bx = W - BAR + 18.0;
    let steps = 40;
    for i in 0..steps {
        let t0 = i as f64 / steps as f64;
        let y0 = f.bottom - (i + 1) as f64 / steps as f64 * (f.bottom - f.top);
        let _ = write!(
            out,
            r##"<rect x="{bx:.1}" y="{y0:.1}" width="16" height="{:.2}" fill="{}"/>"##,
            (f.bottom - f.top) / steps as f64 + 0.3,
            viridis(t0 + 0.5 / steps as f64)
        );
    }
    let _ = write!(
        out,
        r##"<rect x="{bx:.1}" y="{:.1}" width="16" height="{:.1}" fill="none" stroke="#333"/>"##,
        f.top,
        f.bottom - f.top
    );
    let ticks = nice_ticks(vlo, vhi, 5);
    for &v in &ticks {
        let y = f.bottom - (v - vlo) / (vhi - vlo) * (f.bottom - f.top);
        let _ = write!(
            out,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}" stroke="#333"/><text x="{:.1}" y="{:.1}">{}</text>"##,
            bx + 16.0,
            bx + 20.0,
            bx + 22.0,
            y + 4.0,
            tick_label(v, &ticks)
        );
    }
    let _ = write!(
        out,
        r##"<text transform="translate({:.1} {:.1}) rotate(-90)" text-anchor="middle">{}</text>"##,
        W - 8.0,
        (f.top + f.bottom) / 2.0,
        esc(h.value_label)
    );
    out.push_str("</svg>");
    out
}

/// The smallest and largest finite value (`(+inf, -inf)` when there is none).
pub fn min_max(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A minimal XML well-formedness check: balanced tags, quoted attributes, no stray `<` or `&`.
    pub(crate) fn assert_well_formed(xml: &str) {
        let mut stack: Vec<String> = Vec::new();
        let bytes = xml.as_bytes();
        let mut i = 0;
        while i < bytes.len() {
            match bytes[i] {
                b'<' => {
                    let end = xml[i..].find('>').map(|e| i + e).expect("unclosed tag");
                    let tag = &xml[i + 1..end];
                    assert!(!tag.contains('<'), "nested '<' in tag {tag}");
                    assert_eq!(tag.matches('"').count() % 2, 0, "unbalanced quotes: {tag}");
                    if let Some(name) = tag.strip_prefix('/') {
                        let open = stack.pop().expect("close without open");
                        assert_eq!(open, name.trim(), "mismatched tags");
                    } else if !tag.ends_with('/') && !tag.starts_with('!') {
                        let name = tag.split_whitespace().next().unwrap_or("").to_string();
                        stack.push(name);
                    }
                    i = end + 1;
                }
                b'&' => {
                    let end = xml[i..].find(';').expect("bare &");
                    let ent = &xml[i + 1..i + end];
                    assert!(
                        [
                            "amp", "lt", "gt", "quot", "#39", "deg", "middot", "mdash", "plusmn"
                        ]
                        .contains(&ent),
                        "unknown entity {ent}"
                    );
                    i += end + 1;
                }
                _ => i += 1,
            }
        }
        assert!(stack.is_empty(), "unclosed elements: {stack:?}");
    }

    #[test]
    fn ticks_are_nice_and_cover() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        let t = nice_ticks(-300.0, 300.0, 8);
        assert_eq!(t.first(), Some(&-300.0));
        assert_eq!(t.last(), Some(&300.0));
        assert!(t.contains(&0.0));
        let t = nice_ticks(0.013, 0.087, 6);
        assert!(t.len() >= 4 && t.len() <= 9, "{t:?}");
        assert!(t.iter().all(|v| (0.013..=0.087).contains(v)));
        assert_eq!(tick_label(0.02, &[0.01, 0.02]), "0.02");
        assert_eq!(tick_label(2.5, &[0.0, 2.5]), "2.5");
        assert_eq!(tick_label(100.0, &[0.0, 50.0]), "100");
    }

    #[test]
    fn line_chart_contains_series_and_marker() {
        let pts: Vec<(f64, f64)> = (0..100)
            .map(|i| (i as f64, (i as f64 - 40.0).powi(2)))
            .collect();
        let svg = line_chart(
            "Residual vs delay",
            "delay (ms)",
            "residual (mm)",
            &[Series {
                name: "residual",
                points: &pts,
                style: Style::Line,
            }],
            Some(&Marker {
                x: 40.0,
                label: "40 ms",
            }),
        );
        assert_well_formed(&svg);
        assert!(svg.contains(r#"data-name="residual""#));
        assert!(svg.contains(r#"class="marker""#));
        assert!(svg.contains("delay (ms)"));
        // 100 points: M + 99 L.
        let path = svg.split("d=\"").nth(1).unwrap().split('"').next().unwrap();
        assert_eq!(path.matches('L').count(), 99);
        assert_eq!(path.matches('M').count(), 1);
    }

    #[test]
    fn histogram_counts_every_sample() {
        let a: Vec<f64> = (0..50).map(|i| i as f64 * 0.1).collect();
        let b = vec![0.05; 10];
        let svg = histogram("Errors", "error (mm)", &[("before", &a), ("after", &b)], 10);
        assert_well_formed(&svg);
        assert!(svg.contains(r#"data-name="before""#) && svg.contains(r#"data-name="after""#));
        // "after" lies in one bin: one rect in its group.
        let after = svg.split(r#"data-name="after""#).nth(1).unwrap();
        let group = after.split("</g>").next().unwrap();
        assert_eq!(group.matches("<rect").count(), 1);
    }

    #[test]
    fn heat_map_draws_cells_points_and_escapes() {
        let values: Vec<Option<f64>> = (0..12)
            .map(|i| if i == 5 { None } else { Some(i as f64) })
            .collect();
        let svg = heat_map(&HeatMap {
            title: "x < y & z",
            x_label: "x (mm)",
            y_label: "y (mm)",
            value_label: "|e| (mm)",
            x_range: (-100.0, 100.0),
            y_range: (0.0, 50.0),
            values: &values,
            nx: 4,
            points: &[(0.0, 10.0), (500.0, 10.0)],
            scale: None,
        });
        assert_well_formed(&svg);
        assert!(svg.contains("x &lt; y &amp; z"));
        let cells = svg
            .split(r#"class="cells""#)
            .nth(1)
            .unwrap()
            .split("</g>")
            .next()
            .unwrap();
        assert_eq!(cells.matches("<rect").count(), 11);
        let points = svg
            .split(r#"class="points""#)
            .nth(1)
            .unwrap()
            .split("</g>")
            .next()
            .unwrap();
        assert_eq!(
            points.matches("<circle").count(),
            1,
            "the point outside is clipped"
        );
        assert_eq!(viridis(0.0), "#440154");
        assert_eq!(viridis(1.0), "#fde725");
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let svg = line_chart(
            "e",
            "x",
            "y",
            &[Series {
                name: "s",
                points: &[],
                style: Style::Dots,
            }],
            None,
        );
        assert_well_formed(&svg);
        let svg = histogram("e", "x", &[("s", &[f64::NAN, 1.0, 1.0])], 5);
        assert_well_formed(&svg);
        let svg = heat_map(&HeatMap {
            title: "t",
            x_label: "x",
            y_label: "y",
            value_label: "v",
            x_range: (0.0, 1.0),
            y_range: (0.0, 1.0),
            values: &[],
            nx: 0,
            points: &[],
            scale: None,
        });
        assert_well_formed(&svg);
    }
}
