//! Pictures of point clouds: panels of orthographic views (top: x right, y up; side: x right,
//! z up), one colour per cloud, equal axis scaling, optional lines between matched points,
//! titles and a legend, written as PNG. Points are rasterised with `plotters` (bitmap backend),
//! text with the built-in bitmap fonts of `embedded-graphics`, so nothing depends on a system
//! font library.

use std::path::{Path, PathBuf};

use embedded_graphics::Drawable;
use embedded_graphics::mono_font::MonoTextStyle;
use embedded_graphics::mono_font::ascii::FONT_6X10;
use embedded_graphics::pixelcolor::Rgb888;
use embedded_graphics::prelude::{DrawTarget, OriginDimensions, Pixel, Point as EgPoint, Size};
use embedded_graphics::text::{Baseline, Text};
use plotters::prelude::*;
use speal_core::input::Point;

mod curves;
pub use curves::{Chart, Series, training_charts, write_charts_png};

/// Colour of the i-th cloud: reference blue, source orange, then further distinct colours.
pub fn palette(i: usize) -> [u8; 3] {
    const P: [[u8; 3]; 8] = [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [23, 190, 207],
    ];
    P[i % P.len()]
}

/// Colour of correspondence lines.
pub const LINE_COLOR: [u8; 3] = [0, 170, 0];

/// Which plane a panel shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Projection {
    /// x right, y up.
    Top,
    /// x right, z up.
    Side,
}

impl Projection {
    fn project(self, p: &Point) -> (f32, f32) {
        match self {
            Projection::Top => (p[0], p[1]),
            Projection::Side => (p[0], p[2]),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Projection::Top => "top (x, y)",
            Projection::Side => "side (x, z)",
        }
    }
}

/// One cloud in a panel.
#[derive(Debug, Clone)]
pub struct Layer {
    /// Its points.
    pub points: Vec<Point>,
    /// Its colour.
    pub color: [u8; 3],
    /// Its legend entry (a file name).
    pub label: String,
}

/// One view.
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title line.
    pub title: String,
    /// The plane shown.
    pub projection: Projection,
    /// The clouds, drawn in order.
    pub layers: Vec<Layer>,
    /// Lines between matched points, drawn over the clouds in [`LINE_COLOR`].
    pub lines: Vec<(Point, Point)>,
}

/// Drawing options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Style {
    /// Size of one panel in pixels.
    pub panel: (u32, u32),
    /// Panels per row.
    pub columns: u32,
    /// At most this many points of a layer are drawn (an even subsample).
    pub max_points: usize,
    /// At most this many lines are drawn (an even subsample).
    pub max_lines: usize,
}

impl Default for Style {
    fn default() -> Self {
        Style {
            panel: (640, 560),
            columns: 2,
            max_points: 20_000,
            max_lines: 150,
        }
    }
}

/// Why a picture could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ViewError {
    /// Nothing to draw.
    #[error("no finite points to draw")]
    Empty,
    /// An input could not be read (a training log line that is not JSON).
    #[error("{0}")]
    Input(String),
    /// The image could not be written.
    #[error("{path}: cannot write the PNG: {reason}")]
    Write {
        /// The output.
        path: PathBuf,
        /// The cause.
        reason: String,
    },
}

/// Every `len / max`-th item, at most `max` of them.
fn subsample<T: Copy>(items: &[T], max: usize) -> Vec<T> {
    if items.len() <= max || max == 0 {
        return items.to_vec();
    }
    (0..max).map(|k| items[k * items.len() / max]).collect()
}

const TITLE_H: i32 = 16;
const LEGEND_ROW: i32 = 12;
const MARGIN: i32 = 12;

/// Renders `panels` into an RGB image (row-major, 3 bytes per pixel); returns (pixels, w, h).
pub fn render(panels: &[Panel], style: &Style) -> Result<(Vec<u8>, u32, u32), ViewError> {
    let finite = |p: &&Point| p.iter().all(|c| c.is_finite());
    if !panels.iter().any(|pn| {
        pn.layers
            .iter()
            .any(|l| l.points.iter().any(|p| finite(&p)))
    }) {
        return Err(ViewError::Empty);
    }
    let cols = style.columns.max(1);
    let rows = (panels.len() as u32).div_ceil(cols).max(1);
    let (pw, ph) = style.panel;
    let (w, h) = (pw * cols, ph * rows);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let mut texts: Vec<(i32, i32, String, [u8; 3])> = Vec::new();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for (k, panel) in panels.iter().enumerate() {
            let (x0, y0) = (
                ((k as u32 % cols) * pw) as i32,
                ((k as u32 / cols) * ph) as i32,
            );
            let legend_h = LEGEND_ROW * panel.layers.len() as i32;
            let top = y0 + TITLE_H + legend_h + MARGIN;
            let (left, right, bottom) = (
                x0 + MARGIN,
                x0 + pw as i32 - MARGIN,
                y0 + ph as i32 - MARGIN,
            );
            let proj = panel.projection;
            // Bounds over all points and line ends.
            let mut lo = (f32::INFINITY, f32::INFINITY);
            let mut hi = (f32::NEG_INFINITY, f32::NEG_INFINITY);
            let all = panel.layers.iter().flat_map(|l| l.points.iter());
            let ends = panel.lines.iter().flat_map(|(a, b)| [a, b]);
            for p in all.chain(ends).filter(finite) {
                let (u, v) = proj.project(p);
                lo = (lo.0.min(u), lo.1.min(v));
                hi = (hi.0.max(u), hi.1.max(v));
            }
            if !lo.0.is_finite() {
                continue;
            }
            // Equal scaling on both axes, centred.
            let span = ((hi.0 - lo.0).max(1e-6), (hi.1 - lo.1).max(1e-6));
            let (aw, ah) = ((right - left) as f32, (bottom - top) as f32);
            let s = (aw / span.0).min(ah / span.1);
            let ox = left as f32 + (aw - s * span.0) / 2.0;
            let oy = top as f32 + (ah - s * span.1) / 2.0;
            let px = |p: &Point| {
                let (u, v) = proj.project(p);
                ((ox + s * (u - lo.0)) as i32, (oy + s * (hi.1 - v)) as i32)
            };
            let frame = RGBColor(200, 200, 200);
            let _ = root.draw(&Rectangle::new(
                [(x0 + 2, y0 + 2), (x0 + pw as i32 - 3, y0 + ph as i32 - 3)],
                frame.stroke_width(1),
            ));
            texts.push((
                x0 + 8,
                y0 + 5,
                format!("{} - {}", panel.title, proj.name()),
                [0, 0, 0],
            ));
            for (i, layer) in panel.layers.iter().enumerate() {
                let [r, g, b] = layer.color;
                let c = RGBColor(r, g, b);
                let pts = subsample(&layer.points, style.max_points);
                let radius = if pts.len() > 8_000 { 1 } else { 2 };
                for p in pts.iter().filter(finite) {
                    let _ = root.draw(&Circle::new(px(p), radius, c.filled()));
                }
                let ly = y0 + TITLE_H + 4 + LEGEND_ROW * i as i32;
                let _ = root.draw(&Rectangle::new(
                    [(x0 + 8, ly), (x0 + 16, ly + 8)],
                    c.filled(),
                ));
                texts.push((
                    x0 + 22,
                    ly,
                    format!("{} ({} points)", layer.label, layer.points.len()),
                    [0, 0, 0],
                ));
            }
            let [r, g, b] = LINE_COLOR;
            let lc = RGBColor(r, g, b);
            for (a, bpt) in subsample(&panel.lines, style.max_lines) {
                if finite(&&a) && finite(&&bpt) {
                    let _ = root.draw(&PathElement::new(
                        vec![px(&a), px(&bpt)],
                        lc.stroke_width(1),
                    ));
                }
            }
        }
        let _ = root.present();
    }
    draw_texts(&mut buf, w, h, texts);
    Ok((buf, w, h))
}

/// Draws text lines `(x, y, text, colour)` (top-left anchored, 6×10 bitmap font) into an RGB
/// buffer of `w × h` pixels.
fn draw_texts(buf: &mut [u8], w: u32, h: u32, texts: Vec<(i32, i32, String, [u8; 3])>) {
    let mut canvas = Canvas { buf, w, h };
    for (x, y, text, [r, g, b]) in texts {
        let style = MonoTextStyle::new(&FONT_6X10, Rgb888::new(r, g, b));
        let _ =
            Text::with_baseline(&text, EgPoint::new(x, y), style, Baseline::Top).draw(&mut canvas);
    }
}

/// Renders `panels` into the PNG file `path`.
pub fn write_png(panels: &[Panel], style: &Style, path: &Path) -> Result<(), ViewError> {
    let (buf, w, h) = render(panels, style)?;
    save_rgb(&buf, w, h, path)
}

/// Writes an RGB buffer as the PNG file `path`.
fn save_rgb(buf: &[u8], w: u32, h: u32, path: &Path) -> Result<(), ViewError> {
    image::save_buffer_with_format(
        path,
        buf,
        w,
        h,
        image::ColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|e| ViewError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })
}

/// The picture of `speal view`: every cloud in its colour, top view and side view side by side.
pub fn clouds_panels(clouds: Vec<(String, Vec<Point>)>) -> Vec<Panel> {
    let layers: Vec<Layer> = clouds
        .into_iter()
        .enumerate()
        .map(|(i, (label, points))| Layer {
            points,
            color: palette(i),
            label,
        })
        .collect();
    [Projection::Top, Projection::Side]
        .into_iter()
        .map(|projection| Panel {
            title: "clouds".into(),
            projection,
            layers: layers.clone(),
            lines: Vec::new(),
        })
        .collect()
}

/// The picture of a registration: the pair as given (top row) and with the source moved by
/// `transform` (bottom row), top and side views, and lines between the matched points
/// `matches` (source point, reference point) — in the bottom row with the source ends moved.
pub fn registration_panels(
    reference: (&str, &[Point]),
    src: (&str, &[Point]),
    transform: &crate::geometry::Matrix4,
    matches: &[(Point, Point)],
) -> Vec<Panel> {
    let moved: Vec<Point> = src
        .1
        .iter()
        .map(|p| crate::geometry::apply_f32(transform, *p))
        .collect();
    let moved_matches: Vec<(Point, Point)> = matches
        .iter()
        .map(|(s, r)| (crate::geometry::apply_f32(transform, *s), *r))
        .collect();
    let layer = |i: usize, label: &str, points: &[Point]| Layer {
        points: points.to_vec(),
        color: palette(i),
        label: label.to_string(),
    };
    let mut panels = Vec::new();
    for (title, src_points, lines) in [
        ("before", src.1, matches.to_vec()),
        ("after", moved.as_slice(), moved_matches),
    ] {
        for projection in [Projection::Top, Projection::Side] {
            panels.push(Panel {
                title: format!("{title}: {} correspondences", matches.len()),
                projection,
                layers: vec![
                    layer(0, reference.0, reference.1),
                    layer(1, src.0, src_points),
                ],
                lines: lines.clone(),
            });
        }
    }
    panels
}

/// An embedded-graphics target over the RGB buffer.
struct Canvas<'a> {
    buf: &'a mut [u8],
    w: u32,
    h: u32,
}

impl OriginDimensions for Canvas<'_> {
    fn size(&self) -> Size {
        Size::new(self.w, self.h)
    }
}

impl DrawTarget for Canvas<'_> {
    type Color = Rgb888;
    type Error = core::convert::Infallible;

    fn draw_iter<I: IntoIterator<Item = Pixel<Rgb888>>>(
        &mut self,
        pixels: I,
    ) -> Result<(), Self::Error> {
        use embedded_graphics::pixelcolor::RgbColor as _;
        for Pixel(p, c) in pixels {
            if p.x >= 0 && p.y >= 0 && (p.x as u32) < self.w && (p.y as u32) < self.h {
                let i = ((p.y as u32 * self.w + p.x as u32) * 3) as usize;
                self.buf[i..i + 3].copy_from_slice(&[c.r(), c.g(), c.b()]);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(buf: &[u8], c: [u8; 3]) -> usize {
        buf.chunks(3).filter(|p| *p == c).count()
    }

    fn ring(cx: f32, n: usize) -> Vec<Point> {
        (0..n)
            .map(|i| {
                let a = i as f32 / n as f32 * std::f32::consts::TAU;
                [cx + a.cos(), a.sin(), 0.3 * a.sin()]
            })
            .collect()
    }

    #[test]
    fn clouds_picture_has_its_size_and_both_colours() {
        let panels = clouds_panels(vec![
            ("a.ply".into(), ring(0.0, 500)),
            ("b.ply".into(), ring(3.0, 500)),
        ]);
        let style = Style::default();
        let (buf, w, h) = render(&panels, &style).unwrap();
        assert_eq!((w, h), (2 * style.panel.0, style.panel.1));
        assert_eq!(buf.len(), (w * h * 3) as usize);
        assert!(count(&buf, palette(0)) > 500, "reference colour");
        assert!(count(&buf, palette(1)) > 500, "source colour");
        assert_eq!(count(&buf, LINE_COLOR), 0, "no lines asked for");
        // The text is drawn in black.
        assert!(count(&buf, [0, 0, 0]) > 100);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.png");
        write_png(&panels, &style, &path).unwrap();
        let img = image::open(&path).unwrap();
        assert_eq!((img.width(), img.height()), (w, h));
    }

    #[test]
    fn equal_axis_scaling_keeps_a_circle_round() {
        let panels = vec![Panel {
            title: "t".into(),
            projection: Projection::Top,
            layers: vec![Layer {
                points: ring(0.0, 4000),
                color: palette(2),
                label: "c".into(),
            }],
            lines: Vec::new(),
        }];
        let style = Style {
            panel: (800, 400),
            columns: 1,
            ..Style::default()
        };
        let (buf, w, _) = render(&panels, &style).unwrap();
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for (i, p) in buf.chunks(3).enumerate() {
            if p == palette(2) && (i as u32 / w) > 40 {
                xs.push(i as u32 % w);
                ys.push(i as u32 / w);
            }
        }
        let wx = xs.iter().max().unwrap() - xs.iter().min().unwrap();
        let wy = ys.iter().max().unwrap() - ys.iter().min().unwrap();
        assert!((wx as i32 - wy as i32).abs() <= 6, "{wx} × {wy}");
    }

    #[test]
    fn registration_picture_draws_the_correspondences() {
        let reference = ring(0.0, 300);
        let gt = crate::geometry::axis_angle([0.0, 0.0, 1.0], 0.4, [2.0, 0.5, 0.0]);
        let inv = crate::geometry::inverse(&gt);
        let src: Vec<Point> = reference
            .iter()
            .map(|p| crate::geometry::apply_f32(&inv, *p))
            .collect();
        let matches: Vec<(Point, Point)> = (0..300)
            .step_by(10)
            .map(|i| (src[i], reference[i]))
            .collect();
        let panels = registration_panels(("ref.ply", &reference), ("src.ply", &src), &gt, &matches);
        assert_eq!(panels.len(), 4);
        let (buf, w, h) = render(&panels, &Style::default()).unwrap();
        assert_eq!((w, h), (1280, 1120));
        assert!(count(&buf, LINE_COLOR) > 200, "lines drawn");
        assert!(count(&buf, palette(0)) > 300 && count(&buf, palette(1)) > 300);
        let none = registration_panels(("ref.ply", &reference), ("src.ply", &src), &gt, &[]);
        let (buf, _, _) = render(&none, &Style::default()).unwrap();
        assert_eq!(count(&buf, LINE_COLOR), 0);
    }

    #[test]
    fn nothing_to_draw_is_an_error() {
        let panels = clouds_panels(vec![("e.ply".into(), vec![[f32::NAN; 3]])]);
        assert!(matches!(
            render(&panels, &Style::default()),
            Err(ViewError::Empty)
        ));
    }
}
