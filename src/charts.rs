//! Charts for the report (Fig. 5, 7, 8, 9) as SVG. Shapes are drawn with plotters; the labels are
//! written as SVG `<text>` afterwards, so no font files are needed.

use std::path::Path;

use anyhow::{anyhow, Result};
use plotters::prelude::*;

const W: u32 = 640;
const H: u32 = 400;
const M: u32 = 50;

/// One line of a line chart.
pub struct Line {
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Colour.
    pub colour: RGBColor,
    /// Legend text.
    pub label: String,
}

/// A colour from a fixed palette.
pub fn palette(i: usize) -> RGBColor {
    const P: [RGBColor; 8] = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
        RGBColor(227, 119, 194),
        RGBColor(127, 127, 127),
    ];
    P[i % P.len()]
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Text elements added to an SVG document.
struct Labels(Vec<String>);

impl Labels {
    fn text(&mut self, x: f64, y: f64, size: u32, anchor: &str, s: &str) {
        self.0.push(format!(
            r#"<text x="{x:.1}" y="{y:.1}" font-family="sans-serif" font-size="{size}" text-anchor="{anchor}">{}</text>"#,
            esc(s)
        ));
    }

    fn finish(self, svg: String, path: &Path) -> Result<()> {
        let body = svg.trim_end();
        let cut = body
            .rfind("</svg>")
            .ok_or_else(|| anyhow!("plotters gave no SVG"))?;
        let out = format!("{}{}\n</svg>\n", &body[..cut], self.0.join("\n"));
        Ok(hexgait_agents::durable::write_atomic(path, out.as_bytes())?)
    }
}

fn nice_range(lo: f64, hi: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if (hi - lo).abs() < 1e-12 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// Axis frame, ticks and titles shared by the charts.
fn frame(labels: &mut Labels, title: &str, xlab: &str, ylab: &str, x: (f64, f64), y: (f64, f64)) {
    let (l, r, t, b) = (M as f64, (W - M / 2) as f64, M as f64, (H - M) as f64);
    labels.text(W as f64 / 2.0, 22.0, 15, "middle", title);
    labels.text((l + r) / 2.0, H as f64 - 10.0, 12, "middle", xlab);
    labels.0.push(format!(
        r#"<text x="14" y="{:.1}" font-family="sans-serif" font-size="12" text-anchor="middle" transform="rotate(-90 14 {:.1})">{}</text>"#,
        (t + b) / 2.0,
        (t + b) / 2.0,
        esc(ylab)
    ));
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let xv = x.0 + f * (x.1 - x.0);
        let yv = y.0 + f * (y.1 - y.0);
        labels.text(l + f * (r - l), b + 16.0, 10, "middle", &short(xv));
        labels.text(l - 4.0, b - f * (b - t) + 4.0, 10, "end", &short(yv));
    }
}

fn short(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.3}")
    }
}

/// A line chart with a legend.
pub fn line_chart(
    path: &Path,
    title: &str,
    xlab: &str,
    ylab: &str,
    lines: &[Line],
    y_fixed: Option<(f64, f64)>,
) -> Result<()> {
    let pts = lines.iter().flat_map(|l| l.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    let x = if x1 > x0 {
        (x0, x1)
    } else {
        nice_range(x0, x1)
    };
    let y = y_fixed.unwrap_or_else(|| nice_range(y0, y1));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
        let area = root.margin(M, M, M, M / 2);
        let mut chart = ChartBuilder::on(&area)
            .build_cartesian_2d(x.0..x.1, y.0..y.1)
            .map_err(|e| anyhow!("{e:?}"))?;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x.0, y.0), (x.1, y.1)],
                BLACK.stroke_width(1),
            )))
            .map_err(|e| anyhow!("{e:?}"))?;
        for l in lines {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    l.points.clone(),
                    l.colour.stroke_width(2),
                )))
                .map_err(|e| anyhow!("{e:?}"))?;
        }
        root.present().map_err(|e| anyhow!("{e:?}"))?;
    }
    let mut labels = Labels(Vec::new());
    frame(&mut labels, title, xlab, ylab, x, y);
    for (i, l) in lines.iter().enumerate() {
        let yy = M as f64 + 14.0 + 14.0 * i as f64;
        let c = l.colour;
        labels.0.push(format!(
            r#"<rect x="{}" y="{:.1}" width="12" height="4" fill="rgb({},{},{})"/>"#,
            M + 8,
            yy - 5.0,
            c.0,
            c.1,
            c.2
        ));
        labels.text((M + 24) as f64, yy, 11, "start", &l.label);
    }
    labels.finish(svg, path)
}

/// Stacked bars: one bar per group, one segment per part (values are shares in [0, 1]).
pub fn stacked_bars(
    path: &Path,
    title: &str,
    groups: &[(String, Vec<f64>)],
    parts: &[&str],
) -> Result<()> {
    let n = groups.len().max(1);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
        let area = root.margin(M, M, M, M / 2);
        let mut chart = ChartBuilder::on(&area)
            .build_cartesian_2d(0.0..n as f64, 0.0..1.0)
            .map_err(|e| anyhow!("{e:?}"))?;
        for (g, (_, shares)) in groups.iter().enumerate() {
            let mut acc = 0.0;
            for (k, s) in shares.iter().enumerate() {
                let x = g as f64;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x + 0.15, acc), (x + 0.85, acc + s)],
                        palette(k).filled(),
                    )))
                    .map_err(|e| anyhow!("{e:?}"))?;
                acc += s;
            }
        }
        root.present().map_err(|e| anyhow!("{e:?}"))?;
    }
    let mut labels = Labels(Vec::new());
    let (l, r, b) = (M as f64, (W - M / 2) as f64, (H - M) as f64);
    labels.text(W as f64 / 2.0, 22.0, 15, "middle", title);
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        labels.text(
            l - 4.0,
            b - f * (b - M as f64) + 4.0,
            10,
            "end",
            &format!("{:.0}%", 100.0 * f),
        );
    }
    for (g, (name, _)) in groups.iter().enumerate() {
        labels.text(
            l + (g as f64 + 0.5) * (r - l) / n as f64,
            b + 16.0,
            10,
            "middle",
            name,
        );
    }
    for (k, p) in parts.iter().enumerate() {
        let c = palette(k);
        let x = l + 10.0 + 110.0 * k as f64;
        labels.0.push(format!(
            r#"<rect x="{x:.1}" y="{}" width="12" height="10" fill="rgb({},{},{})"/>"#,
            H - 22,
            c.0,
            c.1,
            c.2
        ));
        labels.text(x + 16.0, (H - 13) as f64, 11, "start", p);
    }
    labels.finish(svg, path)
}

/// A square heat map of `cells[row][col]` in [0, 1] (row 0 at the bottom), darker is larger.
pub fn heat_map(path: &Path, title: &str, cells: &[Vec<f64>], size_m: f64) -> Result<()> {
    let n = cells.len().max(1);
    let side = 420u32;
    let mut svg = String::new();
    {
        let root =
            SVGBackend::with_string(&mut svg, (side + 2 * M, side + 2 * M)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
        let area = root.margin(M, M, M, M);
        let mut chart = ChartBuilder::on(&area)
            .build_cartesian_2d(0.0..size_m, 0.0..size_m)
            .map_err(|e| anyhow!("{e:?}"))?;
        let h = size_m / n as f64;
        for (r, row) in cells.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                let t = v.clamp(0.0, 1.0);
                let colour = RGBColor(
                    (255.0 - 225.0 * t) as u8,
                    (255.0 - 200.0 * t) as u8,
                    (255.0 - 90.0 * t) as u8,
                );
                let (x, y) = (c as f64 * h, r as f64 * h);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x, y), (x + h, y + h)],
                        colour.filled(),
                    )))
                    .map_err(|e| anyhow!("{e:?}"))?;
            }
        }
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(0.0, 0.0), (size_m, size_m)],
                BLACK.stroke_width(1),
            )))
            .map_err(|e| anyhow!("{e:?}"))?;
        root.present().map_err(|e| anyhow!("{e:?}"))?;
    }
    let mut labels = Labels(Vec::new());
    labels.text(((side + 2 * M) / 2) as f64, 22.0, 15, "middle", title);
    labels.text(
        ((side + 2 * M) / 2) as f64,
        (side + 2 * M - 12) as f64,
        11,
        "middle",
        &format!("x [m], 0 to {size_m:.2}; y upwards; darker: more often passed"),
    );
    labels.finish(svg, path)
}
