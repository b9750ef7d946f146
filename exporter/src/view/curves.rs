//! Line charts, and the training curves of `speal train` runs drawn from their `log.jsonl`
//! (the model card's figure): losses as trailing means over a window of steps, validation RR
//! and IR per validation. Same rendering as the cloud pictures: `plotters` for the lines,
//! `embedded-graphics` bitmap fonts for the text.

use std::path::Path;

use plotters::prelude::*;

use super::{ViewError, draw_texts, palette, save_rgb};

/// One line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub label: String,
    /// Its colour.
    pub color: [u8; 3],
    /// `(x, y)` points in order of x; non-finite ones (and, on a log axis, y ≤ 0) are gaps.
    pub points: Vec<(f64, f64)>,
    /// Draw a marker at each point (for sparse series such as validations).
    pub markers: bool,
}

/// One chart: a title, an x-axis name and its lines.
#[derive(Debug, Clone)]
pub struct Chart {
    /// Title line.
    pub title: String,
    /// Name of the x axis.
    pub x_label: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Logarithmic y axis.
    pub log_y: bool,
}

const TEXT: [u8; 3] = [0, 0, 0];
const GRID: RGBColor = RGBColor(225, 225, 225);
const AXIS: RGBColor = RGBColor(120, 120, 120);

/// About five round tick values covering `[lo, hi]`.
fn ticks(lo: f64, hi: f64) -> (Vec<f64>, f64) {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    ((first..=last).map(|k| k as f64 * step).collect(), step)
}

/// A tick label with as many decimals as the tick step needs.
fn label(v: f64, step: f64) -> String {
    if v.abs() >= 10_000.0 && step >= 1000.0 {
        return format!("{}k", v / 1000.0);
    }
    // The fewest decimals that write the step exactly (0.25 needs two).
    let decimals = (0..6)
        .find(|&d| {
            let scaled = step * 10f64.powi(d);
            (scaled - scaled.round()).abs() < 1e-6 * scaled.abs().max(1.0)
        })
        .unwrap_or(6) as usize;
    format!("{v:.decimals$}")
}

/// Renders `charts` into an RGB image, `columns` panels of `panel` pixels per row; returns
/// (pixels, w, h). Errors when no chart has a point to draw.
pub fn render_charts(
    charts: &[Chart],
    panel: (u32, u32),
    columns: u32,
) -> Result<(Vec<u8>, u32, u32), ViewError> {
    let drawable =
        |c: &Chart, &(x, y): &(f64, f64)| x.is_finite() && y.is_finite() && (!c.log_y || y > 0.0);
    if !charts.iter().any(|c| {
        c.series
            .iter()
            .any(|s| s.points.iter().any(|p| drawable(c, p)))
    }) {
        return Err(ViewError::Empty);
    }
    let cols = columns.max(1);
    let rows = (charts.len() as u32).div_ceil(cols).max(1);
    let (pw, ph) = panel;
    let (w, h) = (pw * cols, ph * rows);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let mut texts: Vec<(i32, i32, String, [u8; 3])> = Vec::new();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for (k, chart) in charts.iter().enumerate() {
            let x0 = ((k as u32 % cols) * pw) as i32;
            let y0 = ((k as u32 / cols) * ph) as i32;
            texts.push((x0 + 8, y0 + 5, chart.title.clone(), TEXT));
            // Legend: one row under the title.
            let mut lx = x0 + 8;
            for s in &chart.series {
                let [r, g, b] = s.color;
                let _ = root.draw(&Rectangle::new(
                    [(lx, y0 + 20), (lx + 8, y0 + 28)],
                    RGBColor(r, g, b).filled(),
                ));
                texts.push((lx + 12, y0 + 19, s.label.clone(), TEXT));
                lx += 12 + 6 * s.label.len() as i32 + 14;
            }
            let (left, right) = (x0 + 58, x0 + pw as i32 - 14);
            let (top, bottom) = (y0 + 38, y0 + ph as i32 - 30);
            let points = || {
                chart
                    .series
                    .iter()
                    .flat_map(|s| s.points.iter())
                    .filter(|p| drawable(chart, p))
            };
            let fy = |y: f64| if chart.log_y { y.log10() } else { y };
            let (mut xlo, mut xhi, mut ylo, mut yhi) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            for &(x, y) in points() {
                (xlo, xhi) = (xlo.min(x), xhi.max(x));
                (ylo, yhi) = (ylo.min(fy(y)), yhi.max(fy(y)));
            }
            let _ = root.draw(&Rectangle::new(
                [(left, top), (right, bottom)],
                AXIS.stroke_width(1),
            ));
            texts.push((
                (left + right) / 2 - 3 * chart.x_label.len() as i32,
                bottom + 16,
                chart.x_label.clone(),
                TEXT,
            ));
            if !xlo.is_finite() {
                continue;
            }
            if xhi - xlo < 1e-12 {
                (xlo, xhi) = (xlo - 0.5, xhi + 0.5);
            }
            if yhi - ylo < 1e-9 {
                // A flat line (RR of 0 at every validation): a unit-sized range around it.
                let half = (ylo.abs() * 0.1).max(0.5);
                (ylo, yhi) = (ylo - half, yhi + half);
            }
            let pad = ((yhi - ylo) * 0.05).max(if chart.log_y { 0.05 } else { 1e-6 });
            (ylo, yhi) = (ylo - pad, yhi + pad);
            if !chart.log_y && ylo < 0.0 && points().all(|&(_, y)| y >= 0.0) {
                ylo = 0.0;
            }
            let px = |x: f64| left + ((x - xlo) / (xhi - xlo) * f64::from(right - left)) as i32;
            let py = |v: f64| bottom - ((v - ylo) / (yhi - ylo) * f64::from(bottom - top)) as i32;
            let (xt, xstep) = ticks(xlo, xhi);
            for x in xt {
                let _ = root.draw(&PathElement::new(
                    vec![(px(x), top + 1), (px(x), bottom - 1)],
                    GRID.stroke_width(1),
                ));
                let t = label(x, xstep);
                texts.push((px(x) - 3 * t.len() as i32, bottom + 4, t, TEXT));
            }
            let (yt, ystep) = ticks(ylo, yhi);
            for v in yt {
                let _ = root.draw(&PathElement::new(
                    vec![(left + 1, py(v)), (right - 1, py(v))],
                    GRID.stroke_width(1),
                ));
                let t = if chart.log_y {
                    let y = 10f64.powf(v);
                    label(y, 10f64.powf(v.floor()).min(y) / 10.0)
                } else {
                    label(v, ystep)
                };
                texts.push((left - 4 - 6 * t.len() as i32, py(v) - 5, t, TEXT));
            }
            for s in &chart.series {
                let [r, g, b] = s.color;
                let c = RGBColor(r, g, b);
                let mut run: Vec<(i32, i32)> = Vec::new();
                for p in &s.points {
                    if drawable(chart, p) {
                        let q = (px(p.0), py(fy(p.1)));
                        run.push(q);
                        if s.markers {
                            let _ = root.draw(&Circle::new(q, 3, c.filled()));
                        }
                    } else if !run.is_empty() {
                        let _ = root.draw(&PathElement::new(
                            std::mem::take(&mut run),
                            c.stroke_width(2),
                        ));
                    }
                }
                if !run.is_empty() {
                    let _ = root.draw(&PathElement::new(run, c.stroke_width(2)));
                }
            }
        }
        let _ = root.present();
    }
    draw_texts(&mut buf, w, h, texts);
    Ok((buf, w, h))
}

/// Renders `charts` into the PNG file `path` (see [`render_charts`]).
pub fn write_charts_png(
    charts: &[Chart],
    panel: (u32, u32),
    columns: u32,
    path: &Path,
) -> Result<(), ViewError> {
    let (buf, w, h) = render_charts(charts, panel, columns)?;
    save_rgb(&buf, w, h, path)
}

/// One run's log: training rows `(step, coarse, fine, skeleton, PIR)` and validation rows
/// `(step, RR, IR)`.
#[derive(Debug, Default)]
struct RunLog {
    train: Vec<(f64, [f64; 4])>,
    val: Vec<(f64, f64, f64)>,
}

fn parse_log(name: &str, text: &str) -> Result<RunLog, ViewError> {
    let mut log = RunLog::default();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(line)
            .map_err(|e| ViewError::Input(format!("{name}: line {}: not JSON: {e}", i + 1)))?;
        let num = |k: &str| v[k].as_f64();
        let Some(step) = num("step") else { continue };
        if v["validation"] == true {
            log.val.push((
                step,
                num("rr").unwrap_or(f64::NAN),
                num("ir").unwrap_or(f64::NAN),
            ));
        } else if num("loss").is_some() && v.get("skipped").is_none() {
            let f = |k: &str| num(k).unwrap_or(f64::NAN);
            log.train
                .push((step, [f("coarse"), f("fine"), f("skeleton"), f("pir")]));
        }
    }
    Ok(log)
}

/// Trailing mean over `window` rows of column `c`, one point per row.
fn trailing_mean(rows: &[(f64, [f64; 4])], c: usize, window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(rows.len());
    for (i, (step, v)) in rows.iter().enumerate() {
        sum += v[c];
        if i >= window {
            sum -= rows[i - window].1[c];
        }
        out.push((*step, sum / (i + 1).min(window) as f64));
    }
    out
}

/// The training-curve charts of runs `(name, log.jsonl text)`: coarse (circle) loss, fine
/// (point matching) loss, the skeleton loss (when a run has one), training PIR — each a
/// trailing mean over `window` steps — then validation RR and IR. Errors name the run and line
/// of a row that is not JSON.
pub fn training_charts(runs: &[(String, String)], window: usize) -> Result<Vec<Chart>, ViewError> {
    let logs = runs
        .iter()
        .map(|(name, text)| parse_log(name, text))
        .collect::<Result<Vec<_>, _>>()?;
    let series = |f: &dyn Fn(&RunLog) -> Vec<(f64, f64)>, markers: bool| -> Vec<Series> {
        runs.iter()
            .zip(&logs)
            .enumerate()
            .map(|(i, ((name, _), log))| Series {
                label: name.clone(),
                color: palette(i),
                points: f(log),
                markers,
            })
            .collect()
    };
    let mean_of = |c: usize| move |l: &RunLog| trailing_mean(&l.train, c, window);
    let chart = |title: String, series: Vec<Series>, log_y: bool| Chart {
        title,
        x_label: "step".into(),
        series,
        log_y,
    };
    let mut charts = vec![
        chart(
            format!("coarse loss (circle), mean of {window} steps"),
            series(&mean_of(0), false),
            false,
        ),
        chart(
            format!("fine loss (point matching), mean of {window} steps"),
            series(&mean_of(1), false),
            false,
        ),
    ];
    let with_skeleton: Vec<Series> = series(&mean_of(2), false)
        .into_iter()
        .filter(|s| s.points.iter().any(|p| p.1 > 0.0))
        .collect();
    if !with_skeleton.is_empty() {
        charts.push(chart(
            format!("skeleton loss, mean of {window} steps"),
            with_skeleton,
            true,
        ));
    }
    charts.push(chart(
        format!("training PIR, mean of {window} steps"),
        series(&mean_of(3), false),
        false,
    ));
    charts.push(chart(
        "validation RR".into(),
        series(&|l| l.val.iter().map(|v| (v.0, v.1)).collect(), true),
        false,
    ));
    charts.push(chart(
        "validation IR".into(),
        series(&|l| l.val.iter().map(|v| (v.0, v.2)).collect(), true),
        false,
    ));
    Ok(charts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        let (t, step) = ticks(0.0, 1000.0);
        assert_eq!(step, 200.0);
        assert_eq!(t, [0.0, 200.0, 400.0, 600.0, 800.0, 1000.0]);
        let (t, step) = ticks(0.013, 0.037);
        assert_eq!(step, 0.005);
        assert_eq!(t.len(), 5);
        assert_eq!(label(0.015, step), "0.015");
        assert_eq!(label(20_000.0, 5000.0), "20k");
        assert_eq!(label(1.25, 0.25), "1.25");
        assert_eq!(label(400.0, 200.0), "400");
    }

    #[test]
    fn trailing_mean_averages_the_last_rows() {
        let rows: Vec<(f64, [f64; 4])> = (1..=5)
            .map(|s| (s as f64, [s as f64, 0.0, 0.0, 0.0]))
            .collect();
        let m = trailing_mean(&rows, 0, 2);
        assert_eq!(
            m,
            [(1.0, 1.0), (2.0, 1.5), (3.0, 2.5), (4.0, 3.5), (5.0, 4.5)]
        );
    }

    #[test]
    fn training_charts_read_a_log_and_draw() {
        let log = [
            r#"{"step":1,"loss":3.0,"coarse":1.0,"fine":2.0,"skeleton":0.0,"pir":0.1}"#,
            r#"{"resumed":true,"step":1,"options":{}}"#,
            r#"{"step":2,"pair":"x","skipped":"no patch pairs"}"#,
            r#"{"step":2,"loss":2.0,"coarse":0.5,"fine":1.5,"skeleton":0.0,"pir":0.3}"#,
            r#"{"validation":true,"step":2,"rr":0.5,"ir":0.2}"#,
        ]
        .join("\n");
        let charts = training_charts(&[("geo".into(), log)], 1).unwrap();
        // No skeleton loss in this run: coarse, fine, PIR, RR, IR.
        assert_eq!(charts.len(), 5);
        assert_eq!(charts[0].series[0].points, [(1.0, 1.0), (2.0, 0.5)]);
        assert_eq!(charts[3].series[0].points, [(2.0, 0.5)]);
        let (buf, w, h) = render_charts(&charts, (320, 240), 3).unwrap();
        assert_eq!((w, h), (960, 480));
        // Something besides the white background was drawn in the first panel's plot area.
        let coloured = (40..230)
            .flat_map(|y| (60..300).map(move |x| (y * w + x) as usize * 3))
            .filter(|&i| buf[i..i + 3] == palette(0))
            .count();
        assert!(coloured > 50, "{coloured} pixels of the series colour");

        let bad = training_charts(&[("geo".into(), "{".into())], 1).unwrap_err();
        assert!(bad.to_string().contains("geo: line 1"), "{bad}");
    }
}
