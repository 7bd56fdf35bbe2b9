//! Charts for reports and studies: scatter and line charts ([`Chart`]) and image panels with
//! colour bars ([`write_panels`]), each written as a PNG and as an SVG beside it (same stem).
//!
//! Drawn with `plotters` (SVG backend and an in-memory RGB bitmap that the `png` encoder
//! writes); text goes through `ab_glyph` with DejaVu Sans embedded in the binary
//! (`files/fonts/DejaVuSans.ttf`, Bitstream Vera licence with DejaVu's public-domain changes,
//! `files/fonts/DejaVuSans-LICENSE.txt`), so no system font library is looked up. The SVG names
//! the family `sans-serif` and leaves the drawing of its text to the viewer.
//!
//! Every chart has titled axes (the caller puts the unit in the title), ticks chosen here (at
//! least three labelled per axis, decades and their 2 and 5 multiples on log axes), a legend
//! in a strip to the right of the plotting area (so it never covers data), and one marker
//! shape per series: later series get larger open shapes, so series whose points coincide
//! both show. Images are drawn with row 0 at the top, as NumPy shows them: in the PNG as a
//! rectangle per value, in the SVG as one embedded PNG of a pixel per value scaled over the
//! same rectangle without smoothing (axes, ticks, titles and colour bar stay vector elements).

use std::fmt::Write as _;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Once;

use ndarray::ArrayView2;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::coord::Shift;
use plotters::element::{Drawable, PointCollection};
use plotters::prelude::*;
use plotters_backend::{BackendCoord, DrawingErrorKind};

use super::IoError;

/// The embedded font (DejaVu Sans 2.37).
pub const FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");
/// The family the font is registered under (and the SVG names).
const FAMILY: &str = "sans-serif";
/// Text sizes in pixels: tick labels and legend, axis titles, panel titles.
/// (plotters draws a font of size s at s / 1.24 pixels per em.)
const TICK_SIZE: f64 = 16.0;
const TITLE_SIZE: f64 = 18.0;
/// The largest picture written, in pixels, to catch a runaway size or scale.
const MAX_PIXELS: u64 = 1 << 24;
/// The most image values a panel draws (each is a rectangle in the SVG).
const MAX_PANEL_VALUES: usize = 1 << 16;

/// The marker a series draws at each point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Marker {
    /// A filled circle of radius 3.
    FilledCircle,
    /// A filled square, 9 pixels wide.
    FilledSquare,
    /// A diagonal cross, 9 pixels wide.
    Cross,
    /// An open square, 11 pixels wide.
    OpenSquare,
    /// An open triangle, 13 pixels wide.
    OpenTriangle,
    /// An upright plus, 13 pixels wide.
    Plus,
    /// An open diamond, 15 pixels wide.
    OpenDiamond,
    /// An open circle of radius 8.
    OpenCircle,
}

impl Marker {
    /// The markers in the order [`Marker::nth`] hands them out: each open one larger than the
    /// one before, so a later series drawn over an earlier one at the same point leaves both
    /// visible.
    pub const ALL: [Marker; 8] = [
        Marker::FilledCircle,
        Marker::FilledSquare,
        Marker::Cross,
        Marker::OpenSquare,
        Marker::OpenTriangle,
        Marker::Plus,
        Marker::OpenDiamond,
        Marker::OpenCircle,
    ];

    /// The marker of the `n`-th series (cycling after eight).
    pub fn nth(n: usize) -> Marker {
        Marker::ALL[n % Marker::ALL.len()]
    }

    /// Half the marker's width in pixels.
    fn half(self) -> i32 {
        match self {
            Marker::FilledCircle => 3,
            Marker::FilledSquare | Marker::Cross => 4,
            Marker::OpenSquare => 5,
            Marker::OpenTriangle | Marker::Plus => 6,
            Marker::OpenDiamond => 7,
            Marker::OpenCircle => 8,
        }
    }
}

/// One series of a [`Chart`].
#[derive(Clone, Debug)]
pub struct Series {
    /// Name shown in the legend.
    pub name: String,
    /// The (x, y) points; non-finite values, and non-positive ones on a log axis, are skipped.
    pub points: Vec<(f64, f64)>,
    /// RGB colour.
    pub colour: [u8; 3],
    /// The marker drawn at each point, or none (a line only).
    pub marker: Option<Marker>,
    /// Whether consecutive points are joined by a line (a skipped point breaks it).
    pub line: bool,
}

impl Series {
    /// A series drawn as markers only.
    pub fn points(
        name: impl Into<String>,
        points: Vec<(f64, f64)>,
        colour: [u8; 3],
        marker: Marker,
    ) -> Self {
        Series {
            name: name.into(),
            points,
            colour,
            marker: Some(marker),
            line: false,
        }
    }

    /// A series drawn as a line with markers.
    pub fn line(
        name: impl Into<String>,
        points: Vec<(f64, f64)>,
        colour: [u8; 3],
        marker: Marker,
    ) -> Self {
        Series {
            line: true,
            ..Series::points(name, points, colour, marker)
        }
    }
}

/// One axis of a [`Chart`].
#[derive(Clone, Debug)]
pub struct Axis {
    /// Title with its unit, e.g. `wall time (s)`.
    pub title: String,
    /// Logarithmic axis.
    pub log: bool,
    /// A linear axis of whole numbers (counts, rounds): ticks only at integers, at least one
    /// apart, so no label reads 2.5.
    pub integer: bool,
}

impl Axis {
    /// A linear axis.
    pub fn linear(title: impl Into<String>) -> Self {
        Axis {
            title: title.into(),
            log: false,
            integer: false,
        }
    }

    /// A linear axis of whole numbers (a count of tags, a round): ticks at integers only.
    pub fn count(title: impl Into<String>) -> Self {
        Axis {
            integer: true,
            ..Axis::linear(title)
        }
    }

    /// A logarithmic axis.
    pub fn log(title: impl Into<String>) -> Self {
        Axis {
            title: title.into(),
            log: true,
            integer: false,
        }
    }
}

/// A scatter or line chart.
#[derive(Clone, Debug)]
pub struct Chart {
    /// Horizontal axis.
    pub x: Axis,
    /// Vertical axis.
    pub y: Axis,
    /// The series, drawn in order (later over earlier).
    pub series: Vec<Series>,
    /// Write each point's index in its series beside it.
    pub numbered: bool,
    /// Picture width in pixels, legend included.
    pub width: u32,
    /// Picture height in pixels.
    pub height: u32,
}

/// Where a chart's parts lie, in pixels from the top left.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    /// The plotting rectangle (x0, y0, x1, y1): every data point is drawn inside it.
    pub plot: (i32, i32, i32, i32),
    /// The legend rectangle, right of the plotting rectangle and apart from it.
    pub legend: (i32, i32, i32, i32),
}

/// The SVG written beside a PNG: same stem, `.svg`.
pub fn svg_path(png: &Path) -> PathBuf {
    png.with_extension("svg")
}

impl Chart {
    /// A chart of `width` x `height` pixels with no series yet.
    pub fn new(x: Axis, y: Axis, width: u32, height: u32) -> Self {
        Chart {
            x,
            y,
            series: Vec::new(),
            numbered: false,
            width,
            height,
        }
    }

    /// Adds a series.
    pub fn with(mut self, series: Series) -> Self {
        self.series.push(series);
        self
    }

    /// Writes the chart as a PNG at `path` and as an SVG beside it ([`svg_path`]); returns
    /// where its plotting rectangle and legend went.
    pub fn write(&self, path: &Path) -> Result<Layout, IoError> {
        if self.width < 320 || self.height < 200 {
            return Err(invalid(
                path,
                &format!(
                    "a chart needs at least 320 x 200 pixels, got {} x {}",
                    self.width, self.height
                ),
            ));
        }
        let legend_width = self.legend_width();
        if legend_width + 240 > self.width {
            return Err(invalid(
                path,
                &format!(
                    "the legend needs {legend_width} of the {} pixels of width; widen the chart or shorten the series names",
                    self.width
                ),
            ));
        }
        render(path, self.width, self.height, self)
    }

    /// The legend strip's width in pixels (0 without named series).
    fn legend_width(&self) -> u32 {
        let widest = self
            .series
            .iter()
            .map(|s| text_width(&s.name, TICK_SIZE))
            .fold(0.0, f64::max);
        if widest == 0.0 {
            0
        } else {
            widest.ceil() as u32 + 44
        }
    }

    fn ranges(&self) -> (Scale, Scale) {
        let usable = |v: f64, log: bool| v.is_finite() && (!log || v > 0.0);
        let (mut xs, mut ys) = (Vec::new(), Vec::new());
        for s in &self.series {
            for &(x, y) in &s.points {
                if usable(x, self.x.log) && usable(y, self.y.log) {
                    xs.push(x);
                    ys.push(y);
                }
            }
        }
        (Scale::fit_axis(&xs, &self.x), Scale::fit_axis(&ys, &self.y))
    }

    /// Draws the chart; returns where its parts went.
    fn draw_chart<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> Result<Layout, String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let legend_width = self.legend_width();
        let (area, legend) = root.split_horizontally(self.width - legend_width);
        let (xs, ys) = self.ranges();
        let y_label_width = ys
            .ticks
            .iter()
            .map(|&v| text_width(&format_tick(v), TICK_SIZE))
            .fold(0.0, f64::max);
        let mut chart = ChartBuilder::on(&area)
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(y_label_width.ceil() as u32 + 34)
            .build_cartesian_2d(xs, ys)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .bold_line_style(RGBColor(225, 225, 225))
            .label_style((FAMILY, TICK_SIZE))
            .axis_desc_style((FAMILY, TITLE_SIZE))
            .x_desc(self.x.title.as_str())
            .y_desc(self.y.title.as_str())
            .x_label_formatter(&|v| format_tick(*v))
            .y_label_formatter(&|v| format_tick(*v))
            .draw()
            .map_err(|e| e.to_string())?;
        let usable = |v: f64, log: bool| v.is_finite() && (!log || v > 0.0);
        for (index, s) in self.series.iter().enumerate() {
            let colour = rgb(s.colour);
            if s.line {
                // One line per run of usable points.
                let mut run: Vec<(f64, f64)> = Vec::new();
                for &(x, y) in s.points.iter().chain([(f64::NAN, f64::NAN)].iter()) {
                    if usable(x, self.x.log) && usable(y, self.y.log) {
                        run.push((x, y));
                    } else if !run.is_empty() {
                        chart
                            .draw_series(LineSeries::new(
                                std::mem::take(&mut run),
                                colour.stroke_width(2),
                            ))
                            .map_err(|e| e.to_string())?;
                    }
                }
            }
            let kept: Vec<(usize, (f64, f64))> = s
                .points
                .iter()
                .copied()
                .enumerate()
                .filter(|(_, (x, y))| usable(*x, self.x.log) && usable(*y, self.y.log))
                .collect();
            if let Some(marker) = s.marker {
                chart
                    .draw_series(kept.iter().map(|&(_, p)| marker_element(p, marker, colour)))
                    .map_err(|e| e.to_string())?;
            }
            if self.numbered {
                let half = s.marker.map_or(2, Marker::half);
                chart
                    .draw_series(kept.iter().map(|&(k, p)| {
                        EmptyElement::at(p)
                            + Text::new(
                                k.to_string(),
                                // Above right for even series, below right for odd ones,
                                // so two series' numbers at one point stay apart.
                                (half + 2, if index % 2 == 0 { -half - 14 } else { half }),
                                (FAMILY, TICK_SIZE).into_font().color(&colour),
                            )
                    }))
                    .map_err(|e| e.to_string())?;
            }
        }
        let (px, py) = chart.plotting_area().get_pixel_range();
        let (lx, ly) = legend.get_pixel_range();
        let layout = Layout {
            plot: (px.start, py.start, px.end, py.end),
            legend: (lx.start + 4, ly.start + 12, lx.end, ly.end),
        };
        // The legend: one row per series, marker (and line) then name, top down from the
        // plotting rectangle's top edge.
        for (k, s) in self.series.iter().enumerate() {
            let colour = rgb(s.colour);
            let y = layout.plot.1 + 10 + 22 * k as i32;
            let x = layout.legend.0 + 14;
            if s.line {
                root.draw(&PathElement::new(
                    vec![(x - 10, y), (x + 10, y)],
                    colour.stroke_width(2),
                ))
                .map_err(|e| e.to_string())?;
            }
            if let Some(marker) = s.marker {
                root.draw(&marker_element((x, y), marker, colour))
                    .map_err(|e| e.to_string())?;
            }
            root.draw(&Text::new(
                s.name.as_str(),
                (x + 16, y - 8),
                (FAMILY, TICK_SIZE).into_font().color(&BLACK),
            ))
            .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
        Ok(layout)
    }
}

impl Drawing for Chart {
    type Out = Layout;
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        _: Pass,
    ) -> Result<Layout, String> {
        self.draw_chart(root)
    }
}

/// One image of [`write_panels`]: its title and the unit of its values (the colour bar's title).
#[derive(Clone, Debug)]
pub struct Panel<'a> {
    /// Title above the image.
    pub title: &'a str,
    /// The values, row 0 drawn at the top.
    pub image: ArrayView2<'a, f64>,
    /// What the values are, with their unit, e.g. `counts per pixel`.
    pub unit: &'a str,
}

/// Pixel sizes of one panel column: image, its axes' label areas and its colour bar.
const PANEL_LEFT: u32 = 72;
const PANEL_TOP: u32 = 34;
const PANEL_BOTTOM: u32 = 52;
const BAR_WIDTH: u32 = 140;

/// Writes the images side by side, each in gray from its own minimum (black) to its maximum
/// (white) with a colour bar of that scale, as a PNG at `path` and an SVG beside it. Each
/// value is drawn `scale` pixels wide (at least 160 pixels per image side). Non-finite values
/// are drawn red and left out of the scale.
pub fn write_panels(path: &Path, panels: &[Panel<'_>], scale: u32) -> Result<(), IoError> {
    if panels.is_empty() {
        return Err(invalid(path, "no panels to draw; pass at least one image"));
    }
    if scale == 0 {
        return Err(invalid(path, "scale must be at least 1"));
    }
    for p in panels {
        if p.image.is_empty() {
            return Err(invalid(
                path,
                &format!(
                    "panel {:?} is empty (shape {:?}); nothing to draw",
                    p.title,
                    p.image.shape()
                ),
            ));
        }
        if p.image.len() > MAX_PANEL_VALUES {
            return Err(invalid(
                path,
                &format!(
                    "panel {:?} has {} values, more than the {MAX_PANEL_VALUES} a chart draws; bin the image first",
                    p.title,
                    p.image.len()
                ),
            ));
        }
    }
    let side = |n: usize| (n as u64 * u64::from(scale)).max(160);
    let columns: Vec<(u32, u32)> = panels
        .iter()
        .map(|p| {
            let (w, h) = (side(p.image.ncols()), side(p.image.nrows()));
            (w.min(1 << 14) as u32, h.min(1 << 14) as u32)
        })
        .collect();
    let width: u32 = columns
        .iter()
        .map(|(w, _)| PANEL_LEFT + w + BAR_WIDTH)
        .sum();
    let height = columns.iter().map(|(_, h)| *h).max().unwrap_or(160) + PANEL_TOP + PANEL_BOTTOM;
    let rasters = panels.iter().map(|p| Raster::of(p.image)).collect();
    render(
        path,
        width,
        height,
        &Panels {
            panels,
            rasters,
            columns,
            height,
        },
    )
    .map(|_| ())
}

/// The panels of [`write_panels`] with each one's image size in pixels and its gray levels.
struct Panels<'a, 'b> {
    panels: &'a [Panel<'b>],
    rasters: Vec<Raster>,
    columns: Vec<(u32, u32)>,
    height: u32,
}

/// A panel's values as colours, computed once for both pictures: gray from the finite
/// minimum (black) to the maximum (white), non-finite values red.
struct Raster {
    /// The gray scale's ends.
    lo: f64,
    hi: f64,
    rows: usize,
    cols: usize,
    /// RGB, one pixel per value, row 0 first.
    rgb: Vec<u8>,
}

/// The colour of a non-finite value.
const NOT_FINITE: [u8; 3] = [220, 30, 30];

impl Raster {
    fn of(image: ArrayView2<'_, f64>) -> Raster {
        let (rows, cols) = image.dim();
        let lo = image
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(f64::INFINITY, f64::min);
        let hi = image
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(f64::NEG_INFINITY, f64::max);
        let (lo, hi) = match (lo.is_finite(), hi > lo) {
            (true, true) => (lo, hi),
            (true, false) => (
                lo - 0.5 * lo.abs().max(1e-12),
                lo + 0.5 * lo.abs().max(1e-12),
            ),
            (false, _) => (0.0, 1.0),
        };
        let mut raster = Raster {
            lo,
            hi,
            rows,
            cols,
            rgb: Vec::with_capacity(rows * cols * 3),
        };
        for &v in image {
            let c = raster.colour(v);
            raster.rgb.extend_from_slice(&c);
        }
        raster
    }

    /// The colour of value `v` on this panel's scale.
    fn colour(&self, v: f64) -> [u8; 3] {
        if v.is_finite() {
            let g = ((v - self.lo) / (self.hi - self.lo) * 255.0)
                .round()
                .clamp(0.0, 255.0) as u8;
            [g, g, g]
        } else {
            NOT_FINITE
        }
    }

    /// The value at (`r`, `c`) as drawn.
    fn at(&self, r: usize, c: usize) -> RGBColor {
        let i = 3 * (r * self.cols + c);
        RGBColor(self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
    }

    /// This raster as a PNG file's bytes, one pixel per value.
    fn png(&self) -> Result<Vec<u8>, String> {
        let mut bytes = Vec::new();
        {
            let mut encoder = ::png::Encoder::new(&mut bytes, self.cols as u32, self.rows as u32);
            encoder.set_depth(::png::BitDepth::Eight);
            encoder.set_color(::png::ColorType::Rgb);
            let mut writer = encoder.write_header().map_err(|e| e.to_string())?;
            writer
                .write_image_data(&self.rgb)
                .map_err(|e| e.to_string())?;
            writer.finish().map_err(|e| e.to_string())?;
        }
        Ok(bytes)
    }
}

impl Drawing for Panels<'_, '_> {
    /// Where each panel's image went: (x0, y0, x1, y1) in pixels.
    type Out = Vec<(i32, i32, i32, i32)>;
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        pass: Pass,
    ) -> Result<Self::Out, String> {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let mut x0 = 0;
        let mut placed = Vec::with_capacity(self.panels.len());
        for ((p, raster), (w, h)) in self.panels.iter().zip(&self.rasters).zip(&self.columns) {
            let area = root
                .clone()
                .shrink((x0, 0), (PANEL_LEFT + w + BAR_WIDTH, self.height));
            placed.push(draw_panel(&area, p, raster, *w, *h, pass)?);
            x0 += PANEL_LEFT + w + BAR_WIDTH;
        }
        root.present().map_err(|e| e.to_string())?;
        Ok(placed)
    }

    /// Each panel's image as one embedded PNG (one pixel per value, scaled without smoothing
    /// to the plotting rectangle), where the bitmap draws one rectangle per value: the same
    /// picture in about a 14th of the SVG for three 64 x 64 panels (77 kB against 1.1 MB).
    fn svg_images(&self, out: &Self::Out) -> Result<String, String> {
        let mut text = String::new();
        for (raster, &(x0, y0, x1, y1)) in self.rasters.iter().zip(out) {
            let png = raster.png()?;
            let _ = write!(
                text,
                "<image x=\"{x0}\" y=\"{y0}\" width=\"{}\" height=\"{}\" preserveAspectRatio=\"none\" image-rendering=\"optimizeSpeed\" style=\"image-rendering:pixelated\" href=\"data:image/png;base64,",
                x1 - x0,
                y1 - y0
            );
            base64_into(&png, &mut text);
            text.push_str("\"/>\n");
        }
        Ok(text)
    }
}

/// Appends `bytes` in base64 (RFC 4648, with padding) to `out`.
fn base64_into(bytes: &[u8], out: &mut String) {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    out.reserve(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(char::from(ALPHABET[(n >> (18 - 6 * k)) as usize & 63]));
            } else {
                out.push('=');
            }
        }
    }
}

/// Draws one panel: its image (on the bitmap; the SVG embeds it afterwards), axes and colour
/// bar. Returns where the image went, (x0, y0, x1, y1) in pixels.
fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel<'_>,
    raster: &Raster,
    w: u32,
    h: u32,
    pass: Pass,
) -> Result<(i32, i32, i32, i32), String> {
    let (rows, cols) = (raster.rows, raster.cols);
    let (lo, hi) = (raster.lo, raster.hi);
    let gray = |v: f64| -> RGBColor { rgb(raster.colour(v)) };
    let (image_area, bar_area) = area.split_horizontally(PANEL_LEFT + w);
    let image_area = image_area.shrink((0, 0), (PANEL_LEFT + w, h + PANEL_TOP + PANEL_BOTTOM));
    let (nx, ny) = (cols as f64, rows as f64);
    let x_ticks = integer_ticks(cols);
    let y_ticks = integer_ticks(rows);
    let mut chart = ChartBuilder::on(&image_area)
        .caption(p.title, (FAMILY, TITLE_SIZE))
        .margin_top(6)
        .margin_left(8)
        .x_label_area_size(PANEL_BOTTOM - 6)
        .y_label_area_size(PANEL_LEFT - 8)
        .build_cartesian_2d(
            Scale::with_ticks(0.0, nx, x_ticks.iter().map(|&t| t + 0.5).collect()),
            Scale::with_ticks(0.0, ny, y_ticks.iter().map(|&t| ny - t - 0.5).collect()),
        )
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .label_style((FAMILY, TICK_SIZE))
        .axis_desc_style((FAMILY, TITLE_SIZE))
        .x_desc("column (pixel)")
        .y_desc("row (pixel)")
        .x_label_formatter(&|v| format!("{:.0}", v - 0.5))
        .y_label_formatter(&|v| format!("{:.0}", ny - v - 0.5))
        .draw()
        .map_err(|e| e.to_string())?;
    let (x0, y0) = chart.backend_coord(&(0.0, ny));
    let (x1, y1) = chart.backend_coord(&(nx, 0.0));
    if pass == Pass::Bitmap {
        chart
            .draw_series(
                (0..rows)
                    .flat_map(|r| (0..cols).map(move |c| (r, c)))
                    .map(|(r, c)| {
                        let (x, y) = (c as f64, ny - r as f64);
                        Rectangle::new([(x, y - 1.0), (x + 1.0, y)], raster.at(r, c).filled())
                    }),
            )
            .map_err(|e| e.to_string())?;
    }
    // The colour bar: the gray scale against the values, with its own ticks.
    let bar_area = bar_area.shrink((10, 0), (BAR_WIDTH - 10, h + PANEL_TOP + PANEL_BOTTOM));
    let values = Scale::fit(&[lo, hi], false);
    let ticks: Vec<f64> = values
        .ticks
        .iter()
        .copied()
        .filter(|t| (lo..=hi).contains(t))
        .collect();
    let ticks = if ticks.len() >= 3 {
        ticks
    } else {
        vec![lo, 0.5 * (lo + hi), hi]
    };
    let mut bar = ChartBuilder::on(&bar_area)
        .margin_top(PANEL_TOP)
        .margin_bottom(PANEL_BOTTOM)
        .margin_right(34)
        .y_label_area_size(0)
        .right_y_label_area_size(BAR_WIDTH - 10 - 18 - 34)
        .build_cartesian_2d(0.0..1.0, Scale::with_ticks(lo, hi, ticks))
        .map_err(|e| e.to_string())?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .label_style((FAMILY, TICK_SIZE))
        .axis_desc_style((FAMILY, TICK_SIZE))
        .y_desc(p.unit)
        .y_label_formatter(&|v| format_tick(*v))
        .draw()
        .map_err(|e| e.to_string())?;
    let steps = 64;
    bar.draw_series((0..steps).map(|k| {
        let a = lo + (hi - lo) * k as f64 / steps as f64;
        let b = lo + (hi - lo) * (k + 1) as f64 / steps as f64;
        Rectangle::new([(0.0, a), (1.0, b)], gray(0.5 * (a + b)).filled())
    }))
    .map_err(|e| e.to_string())?;
    bar.draw_series(std::iter::once(Rectangle::new(
        [(0.0, lo), (1.0, hi)],
        BLACK.stroke_width(1),
    )))
    .map_err(|e| e.to_string())?;
    Ok((x0, y0, x1, y1))
}

/// Ticks at whole pixels: 0, a round step, and so on below `n`.
fn integer_ticks(n: usize) -> Vec<f64> {
    let step = [1, 2, 5, 10, 20, 25, 50, 100, 200, 250, 500, 1000]
        .into_iter()
        .find(|s| n / s <= 6)
        .unwrap_or(n.max(1));
    let ticks: Vec<f64> = (0..n).step_by(step).map(|t| t as f64).collect();
    if ticks.len() >= 3 || n < 3 {
        ticks
    } else {
        (0..n).map(|t| t as f64).collect()
    }
}

/// An axis' range and its labelled ticks.
#[derive(Clone, Debug)]
struct Scale {
    lo: f64,
    hi: f64,
    log: bool,
    ticks: Vec<f64>,
}

impl Scale {
    /// A linear scale over [lo, hi] with the given ticks.
    fn with_ticks(lo: f64, hi: f64, ticks: Vec<f64>) -> Scale {
        Scale {
            lo,
            hi,
            log: false,
            ticks,
        }
    }

    /// [`Self::fit`] for `axis`: on a count axis ([`Axis::count`]) the range spans at least
    /// three integers and the ticks are integers at least one apart.
    fn fit_axis(values: &[f64], axis: &Axis) -> Scale {
        let mut scale = Self::fit(values, axis.log);
        if axis.integer && !axis.log {
            let mid = 0.5 * (scale.lo + scale.hi);
            if scale.hi - scale.lo < 2.2 {
                (scale.lo, scale.hi) = (mid - 1.1, mid + 1.1);
            }
            scale.ticks = whole_ticks(scale.lo, scale.hi);
        }
        scale
    }

    /// The range that holds `values` with a margin, and at least three ticks inside it.
    fn fit(values: &[f64], log: bool) -> Scale {
        let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if log {
            let (a, b) = if lo.is_finite() {
                (lo.log10(), hi.log10())
            } else {
                (0.0, 1.0)
            };
            // At least a factor of 3 shown, 5 % margin on each end.
            let mid = 0.5 * (a + b);
            let span = (b - a).max(0.5);
            let (a, b) = (mid - 0.55 * span, mid + 0.55 * span);
            let ticks = log_ticks(a, b);
            Scale {
                lo: 10f64.powf(a),
                hi: 10f64.powf(b),
                log,
                ticks,
            }
        } else {
            let (a, b) = if !lo.is_finite() {
                (0.0, 1.0)
            } else if hi > lo {
                let pad = 0.05 * (hi - lo);
                (lo - pad, hi + pad)
            } else {
                let pad = if lo == 0.0 { 0.5 } else { 0.1 * lo.abs() };
                (lo - pad, lo + pad)
            };
            Scale {
                lo: a,
                hi: b,
                log,
                ticks: linear_ticks(a, b),
            }
        }
    }
}

impl Ranged for Scale {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let t = |v: f64| if self.log { v.log10() } else { v };
        let f = (t(*value) - t(self.lo)) / (t(self.hi) - t(self.lo));
        limit.0 + (f * f64::from(limit.1 - limit.0)).round() as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// Round ticks inside [a, b]: steps of 1, 2 or 5 times a power of ten, 4 to 10 of them.
fn linear_ticks(a: f64, b: f64) -> Vec<f64> {
    let span = b - a;
    if !(span > 0.0 && span.is_finite()) {
        return vec![a];
    }
    let mut step = 10f64.powf((span / 10.0).log10().floor());
    for m in [1.0, 2.0, 5.0, 10.0, 20.0] {
        if span / (step * m) <= 10.0 {
            step *= m;
            break;
        }
    }
    let first = (a / step).ceil() as i64;
    let last = (b / step).floor() as i64;
    (first..=last)
        .map(|k| {
            let v = k as f64 * step;
            // Drop the float noise of k * step (0.30000000000000004).
            let digits = (-step.log10().floor()).max(0.0) as i32 + 1;
            let p = 10f64.powi(digits);
            (v * p).round() / p
        })
        .collect()
}

/// [`linear_ticks`] for whole numbers: steps of 1, 2, 5, 10, ... (never below 1), so every
/// tick is an integer.
fn whole_ticks(a: f64, b: f64) -> Vec<f64> {
    let ticks = linear_ticks(a, b);
    let step = match ticks.as_slice() {
        [t0, t1, ..] => t1 - t0,
        _ => 1.0,
    };
    if step >= 1.0 {
        return ticks;
    }
    ((a.ceil() as i64)..=(b.floor() as i64))
        .map(|k| k as f64)
        .collect()
}

/// Ticks on a log axis from 10^a to 10^b: the decades, then their 2 and 5 multiples, then
/// every integer multiple, until at least three lie inside.
fn log_ticks(a: f64, b: f64) -> Vec<f64> {
    let (lo, hi) = (10f64.powf(a), 10f64.powf(b));
    let decades = (a.floor() as i32)..=(b.ceil() as i32);
    for mantissas in [
        &[1.0][..],
        &[1.0, 2.0, 5.0],
        &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0],
    ] {
        let ticks: Vec<f64> = decades
            .clone()
            .flat_map(|d| mantissas.iter().map(move |m| m * 10f64.powi(d)))
            .filter(|v| (lo..=hi).contains(v))
            .collect();
        if ticks.len() >= 3 {
            // Keep at most about ten labels.
            let stride = ticks.len().div_ceil(10);
            return ticks.into_iter().step_by(stride).collect();
        }
    }
    // Narrower than a factor of 1.3: three evenly spaced in log.
    (0..3)
        .map(|k| 10f64.powf(a + (b - a) * (0.25 + 0.25 * k as f64)))
        .collect()
}

/// A tick label: about three significant digits, exponent form far from 1.
pub fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".to_owned()
    } else if (1e-3..1e4).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 6) as usize;
        let s = format!("{v:.decimals$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    } else {
        let s = format!("{v:.2e}");
        let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
        let m = if m.contains('.') {
            m.trim_end_matches('0').trim_end_matches('.')
        } else {
            m
        };
        format!("{m}e{e}")
    }
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// One marker at a point (data coordinates or, in the legend, pixels).
struct MarkerElement<C> {
    at: C,
    marker: Marker,
    colour: RGBColor,
}

fn marker_element<C>(at: C, marker: Marker, colour: RGBColor) -> MarkerElement<C> {
    MarkerElement { at, marker, colour }
}

impl<'a, C: 'a> PointCollection<'a, C> for &'a MarkerElement<C> {
    type Point = &'a C;
    type IntoIter = std::iter::Once<&'a C>;
    fn point_iter(self) -> Self::IntoIter {
        std::iter::once(&self.at)
    }
}

impl<C, DB: DrawingBackend> Drawable<DB> for MarkerElement<C> {
    fn draw<I: Iterator<Item = BackendCoord>>(
        &self,
        mut points: I,
        backend: &mut DB,
        _: (u32, u32),
    ) -> Result<(), DrawingErrorKind<DB::ErrorType>> {
        let Some((x, y)) = points.next() else {
            return Ok(());
        };
        let h = self.marker.half();
        let stroke = self.colour.stroke_width(2);
        let path = |backend: &mut DB, p: &[(i32, i32)]| {
            backend.draw_path(p.iter().map(|(dx, dy)| (x + dx, y + dy)), &stroke)
        };
        match self.marker {
            Marker::FilledCircle => backend.draw_circle((x, y), h as u32, &self.colour, true),
            Marker::FilledSquare => {
                backend.draw_rect((x - h, y - h), (x + h, y + h), &self.colour, true)
            }
            Marker::Cross => {
                path(backend, &[(-h, -h), (h, h)])?;
                path(backend, &[(-h, h), (h, -h)])
            }
            Marker::OpenSquare => path(backend, &[(-h, -h), (h, -h), (h, h), (-h, h), (-h, -h)]),
            Marker::OpenTriangle => {
                let b = h * 3 / 4;
                path(backend, &[(0, -h), (h, b), (-h, b), (0, -h)])
            }
            Marker::Plus => {
                path(backend, &[(-h, 0), (h, 0)])?;
                path(backend, &[(0, -h), (0, h)])
            }
            Marker::OpenDiamond => path(backend, &[(0, -h), (h, 0), (0, h), (-h, 0), (0, -h)]),
            Marker::OpenCircle => backend.draw_circle((x, y), h as u32, &stroke, false),
        }
    }
}

/// Width of `text` at `size` pixels in the embedded font, as plotters lays it out.
fn text_width(text: &str, size: f64) -> f64 {
    use ab_glyph::{Font, FontRef, ScaleFont};
    let Ok(font) = FontRef::try_from_slice(FONT) else {
        return 0.6 * size * text.chars().count() as f64;
    };
    let font = font.as_scaled(size as f32);
    text.chars()
        .map(|c| f64::from(font.h_advance(font.glyph_id(c))))
        .sum()
}

/// Registers the embedded font with plotters once.
fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font is a file of this crate: a failure here is a broken build, and the chart
        // then reports the missing font when it draws text.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT);
    });
}

/// Which picture a [`Drawing`] is drawn onto.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pass {
    /// The SVG: raster content is left out of the drawing and embedded afterwards by
    /// [`Drawing::svg_images`].
    Svg,
    /// The PNG's RGB bitmap: everything is drawn.
    Bitmap,
}

/// Something drawn the same way on every backend.
trait Drawing {
    /// What a drawing tells about itself (the same on every backend).
    type Out;
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        pass: Pass,
    ) -> Result<Self::Out, String>;
    /// SVG elements that end the SVG pass's document: the raster content the pass left out,
    /// placed where `out` says it went.
    fn svg_images(&self, _out: &Self::Out) -> Result<String, String> {
        Ok(String::new())
    }
}

/// Draws `what` onto an SVG and an RGB bitmap of `width` x `height` pixels, and writes the PNG
/// at `path` and the SVG beside it.
fn render<D: Drawing>(path: &Path, width: u32, height: u32, what: &D) -> Result<D::Out, IoError> {
    let pixels = u64::from(width) * u64::from(height);
    if pixels > MAX_PIXELS {
        return Err(invalid(
            path,
            &format!("picture of {width} x {height} pixels is too large; use a smaller scale"),
        ));
    }
    register_font();
    let svg = svg_path(path);
    let mut text = String::new();
    let out = {
        let root = SVGBackend::with_string(&mut text, (width, height)).into_drawing_area();
        what.draw(&root, Pass::Svg)
            .map_err(|e| IoError::writing(svg.clone(), e))?
    };
    let images = what
        .svg_images(&out)
        .map_err(|e| IoError::writing(svg.clone(), e))?;
    if !images.is_empty() {
        let Some(end) = text.rfind("</svg>") else {
            return Err(IoError::writing(
                svg,
                "the SVG backend wrote no closing tag",
            ));
        };
        text.insert_str(end, &images);
    }
    std::fs::write(&svg, text).map_err(|e| IoError::writing(svg.clone(), e))?;
    let mut rgb = vec![255u8; pixels as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        what.draw(&root, Pass::Bitmap)
            .map_err(|e| IoError::writing(path.to_owned(), e))?;
    }
    let file = File::create(path).map_err(|e| IoError::writing(path.to_owned(), e))?;
    let mut encoder = ::png::Encoder::new(BufWriter::new(file), width, height);
    encoder.set_depth(::png::BitDepth::Eight);
    encoder.set_color(::png::ColorType::Rgb);
    let mut writer = encoder
        .write_header()
        .map_err(|e| IoError::writing(path.to_owned(), e))?;
    writer
        .write_image_data(&rgb)
        .map_err(|e| IoError::writing(path.to_owned(), e))?;
    writer
        .finish()
        .map_err(|e| IoError::writing(path.to_owned(), e))?;
    Ok(out)
}

fn invalid(path: &Path, message: &str) -> IoError {
    IoError::Invalid {
        path: path.to_owned(),
        message: message.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    /// The `<text>` elements of an SVG as (x, y, text, rotated).
    fn texts(svg: &str) -> Vec<(f64, f64, String, bool)> {
        let mut out = Vec::new();
        for chunk in svg.split("<text ").skip(1) {
            let (attrs, rest) = chunk.split_once('>').unwrap();
            let body = rest.split("</text>").next().unwrap().trim().to_owned();
            out.push((
                attr(attrs, "x"),
                attr(attrs, "y"),
                body,
                attrs.contains("rotate("),
            ));
        }
        out
    }

    fn attr(attrs: &str, name: &str) -> f64 {
        let key = format!(" {name}=\"");
        let at = format!(" {attrs}").find(&key).unwrap() + key.len() - 1;
        attrs[at..].split('"').next().unwrap().parse().unwrap()
    }

    /// Bounding boxes (x0, y0, x1, y1) of the shapes drawn in `colour` (circles, rectangles
    /// and polylines, filled or stroked).
    fn shapes(svg: &str, colour: [u8; 3]) -> Vec<(f64, f64, f64, f64)> {
        let hex = format!("#{:02X}{:02X}{:02X}", colour[0], colour[1], colour[2]);
        let mut out = Vec::new();
        for element in svg.split('<').filter(|e| e.contains(&hex)) {
            if element.starts_with("circle") {
                let (x, y, r) = (attr(element, "cx"), attr(element, "cy"), attr(element, "r"));
                out.push((x - r, y - r, x + r, y + r));
            } else if element.starts_with("rect") {
                let (x, y) = (attr(element, "x"), attr(element, "y"));
                let (w, h) = (attr(element, "width"), attr(element, "height"));
                out.push((x, y, x + w, y + h));
            } else if element.starts_with("polyline") {
                let points = element.split("points=\"").nth(1).unwrap();
                let xy: Vec<(f64, f64)> = points
                    .split('"')
                    .next()
                    .unwrap()
                    .split_whitespace()
                    .map(|p| {
                        let (x, y) = p.split_once(',').unwrap();
                        (x.parse().unwrap(), y.parse().unwrap())
                    })
                    .collect();
                let b = xy.iter().fold(
                    (
                        f64::INFINITY,
                        f64::INFINITY,
                        f64::NEG_INFINITY,
                        f64::NEG_INFINITY,
                    ),
                    |b, p| (b.0.min(p.0), b.1.min(p.1), b.2.max(p.0), b.3.max(p.1)),
                );
                out.push(b);
            }
        }
        out
    }

    fn overlaps(a: (f64, f64, f64, f64), b: (f64, f64, f64, f64)) -> bool {
        a.0 <= b.2 && b.0 <= a.2 && a.1 <= b.3 && b.1 <= a.3
    }

    fn rect(r: (i32, i32, i32, i32)) -> (f64, f64, f64, f64) {
        (
            f64::from(r.0),
            f64::from(r.1),
            f64::from(r.2),
            f64::from(r.3),
        )
    }

    /// Decodes a PNG: (width, height, RGB pixels).
    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder = ::png::Decoder::new(std::io::BufReader::new(File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buffer = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buffer).unwrap();
        assert_eq!(info.color_type, ::png::ColorType::Rgb);
        buffer.truncate(info.buffer_size());
        (info.width, info.height, buffer)
    }

    /// Labelled ticks of each axis: numeric texts left of the plotting rectangle (y) and
    /// below it (x).
    fn ticks(svg: &str, layout: &Layout) -> (usize, usize) {
        let numeric: Vec<(f64, f64)> = texts(svg)
            .into_iter()
            .filter(|t| !t.3 && t.2.parse::<f64>().is_ok())
            .map(|t| (t.0, t.1))
            .collect();
        let x = numeric
            .iter()
            .filter(|t| t.1 > f64::from(layout.plot.3))
            .count();
        let y = numeric
            .iter()
            .filter(|t| t.0 < f64::from(layout.plot.0))
            .count();
        (x, y)
    }

    #[test]
    fn a_count_axis_labels_whole_numbers_only() {
        let dir = tempfile::tempdir().unwrap();
        // Three tag counts: a plain linear axis would tick every 0.5 (1, 1.5, 2, 2.5, 3).
        for (xs, n) in [
            (vec![1.0, 2.0, 3.0], 3),
            (vec![4.0, 4.0], 3),
            (vec![0.0, 60.0], 4),
        ] {
            let path = dir.path().join(format!("count-{n}-{}.png", xs.len()));
            let pts: Vec<(f64, f64)> = xs.iter().map(|&x| (x, 0.5 * x + 0.1)).collect();
            let chart = Chart::new(
                Axis::count("true number of tags (count)"),
                Axis::linear("fraction right (fraction)"),
                640,
                400,
            )
            .with(Series::points("right", pts, RED, Marker::nth(0)));
            let layout = chart.write(&path).unwrap();
            let svg = std::fs::read_to_string(svg_path(&path)).unwrap();
            let labels: Vec<String> = texts(&svg)
                .into_iter()
                .filter(|t| !t.3 && t.1 > f64::from(layout.plot.3) && t.2.parse::<f64>().is_ok())
                .map(|t| t.2)
                .collect();
            assert!(labels.len() >= n, "{xs:?}: x labels {labels:?}");
            for l in &labels {
                let v: f64 = l.parse().unwrap();
                assert!(
                    v.fract() == 0.0 && !l.contains('.'),
                    "{xs:?}: label {l} on a count axis"
                );
            }
            // The plain axis of the first case does show half steps (what the count axis fixes).
            if n == 3 && xs.len() == 3 {
                assert!(linear_ticks(0.9, 3.1).contains(&2.5));
            }
        }
    }

    const RED: [u8; 3] = [220, 30, 30];
    const BLUE: [u8; 3] = [30, 30, 220];

    #[test]
    fn coinciding_series_both_show_and_the_legend_covers_no_point() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        // The last point sits in the top right corner, where a legend inside the plot would go.
        let pts: Vec<(f64, f64)> = vec![(1.0, 0.0), (2.0, 0.25), (3.0, 0.5), (5.0, 1.0)];
        let chart = Chart::new(
            Axis::linear("separation (mm)"),
            Axis::linear("scenes right (fraction ≤ 1)"),
            640,
            400,
        )
        .with(Series::points("first", pts.clone(), RED, Marker::nth(0)))
        .with(Series::points(
            "second, the same points",
            pts.clone(),
            BLUE,
            Marker::nth(2),
        ));
        let layout = chart.write(&path).unwrap();
        let svg = std::fs::read_to_string(svg_path(&path)).unwrap();
        let all = texts(&svg);
        for title in ["separation (mm)", "scenes right (fraction ≤ 1)"] {
            assert!(
                all.iter().any(|t| t.2 == title),
                "axis title {title:?} in {all:?}"
            );
        }
        let (x_ticks, y_ticks) = ticks(&svg, &layout);
        assert!(
            x_ticks >= 3 && y_ticks >= 3,
            "{x_ticks} x and {y_ticks} y ticks"
        );
        // Both series: one marker per point plus one in the legend (a cross is two strokes).
        let (red, blue) = (shapes(&svg, RED), shapes(&svg, BLUE));
        assert_eq!(red.len(), pts.len() + 1, "{red:?}");
        assert_eq!(blue.len(), 2 * (pts.len() + 1), "{blue:?}");
        // The legend lies right of the plotting rectangle; no data marker reaches into it.
        let legend = rect(layout.legend);
        assert!(layout.legend.0 > layout.plot.2, "{layout:?}");
        let plot = rect(layout.plot);
        let inside = |b: &(f64, f64, f64, f64)| overlaps(*b, plot);
        let data: Vec<_> = red.iter().chain(&blue).filter(|b| inside(b)).collect();
        assert_eq!(data.len(), 3 * pts.len(), "{data:?}");
        for b in &data {
            assert!(
                !overlaps(**b, legend),
                "marker {b:?} under the legend {legend:?}"
            );
        }
        for name in ["first", "second, the same points"] {
            let t = all.iter().find(|t| t.2 == name).expect("legend entry");
            assert!(
                overlaps((t.0, t.1, t.0, t.1), legend),
                "{t:?} in {legend:?}"
            );
        }
        // In the PNG both colours show at a shared point: the cross does not hide the disc.
        let (w, h, rgb) = decode(&path);
        assert_eq!((w, h), (640, 400));
        let near = |p: &[u8], c: [u8; 3]| (0..3).all(|k| p[k].abs_diff(c[k]) < 40);
        let disc = red.iter().find(|b| inside(b)).unwrap();
        let (cx, cy) = ((disc.0 + disc.2) / 2.0, (disc.1 + disc.3) / 2.0);
        let mut seen = (0, 0);
        for y in (cy as u32 - 6)..=(cy as u32 + 6) {
            for x in (cx as u32 - 6)..=(cx as u32 + 6) {
                let at = (y * w + x) as usize * 3;
                seen.0 += usize::from(near(&rgb[at..at + 3], RED));
                seen.1 += usize::from(near(&rgb[at..at + 3], BLUE));
            }
        }
        assert!(
            seen.0 >= 4 && seen.1 >= 4,
            "red and blue pixels at the point: {seen:?}"
        );
    }

    #[test]
    fn log_axes_get_three_ticks_and_lines_break_at_gaps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.png");
        let x: Vec<f64> = (0..40).map(|k| 1e3 * 10f64.powf(k as f64 / 10.0)).collect();
        // Less than a decade on y, a zero and a NaN that break the line.
        let ys: Vec<(f64, f64)> = x
            .iter()
            .enumerate()
            .map(|(k, &x)| match k {
                10 => (x, 0.0),
                20 => (x, f64::NAN),
                _ => (x, 0.2 + 0.7 * k as f64 / 40.0),
            })
            .collect();
        let mut chart = Chart::new(
            Axis::log("photons (counts)"),
            Axis::log("error (m)"),
            480,
            300,
        )
        .with(Series {
            marker: None,
            ..Series::line("model", ys, RED, Marker::nth(0))
        });
        chart.numbered = false;
        let layout = chart.write(&path).unwrap();
        let svg = std::fs::read_to_string(svg_path(&path)).unwrap();
        let (x_ticks, y_ticks) = ticks(&svg, &layout);
        assert!(
            x_ticks >= 3 && y_ticks >= 3,
            "{x_ticks} x and {y_ticks} y ticks"
        );
        // Three runs of points: three lines, and the legend's.
        let lines = shapes(&svg, RED);
        assert_eq!(lines.len(), 4, "{lines:?}");
        let (w, h, rgb) = decode(&path);
        assert_eq!((w, h), (480, 300));
        assert!(rgb.chunks(3).filter(|p| p[0] > 150 && p[1] < 90).count() > 200);
        for (lo, hi) in [(0.2, 0.9), (1.0, 1.2), (3e-6, 2e-1), (0.5, 5e4)] {
            let s = Scale::fit(&[lo, hi], true);
            let inside = s
                .ticks
                .iter()
                .filter(|t| (s.lo..=s.hi).contains(*t))
                .count();
            assert!(inside >= 3, "{lo}..{hi}: {:?}", s.ticks);
        }
        for (lo, hi) in [(0.0, 1.0), (-3.0, 1e4), (7.0, 7.0), (0.999, 1.001)] {
            let s = Scale::fit(&[lo, hi], false);
            let inside = s
                .ticks
                .iter()
                .filter(|t| (s.lo..=s.hi).contains(*t))
                .count();
            assert!(inside >= 3, "{lo}..{hi}: {:?}", s.ticks);
        }
        let small = Chart::new(Axis::linear("a (s)"), Axis::linear("b (s)"), 100, 100)
            .write(&path)
            .unwrap_err()
            .to_string();
        assert!(
            small.contains("at least 320 x 200 pixels, got 100 x 100"),
            "{small}"
        );
    }

    /// Decodes base64 (RFC 4648, padded), written apart from the encoder.
    fn unbase64(text: &str) -> Vec<u8> {
        let value = |c: u8| match c {
            b'A'..=b'Z' => u32::from(c - b'A'),
            b'a'..=b'z' => u32::from(c - b'a') + 26,
            b'0'..=b'9' => u32::from(c - b'0') + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("{:?} is not base64", char::from(c)),
        };
        assert_eq!(text.len() % 4, 0, "padded to whole quads");
        let mut out = Vec::new();
        for quad in text.as_bytes().chunks(4) {
            let pad = quad.iter().filter(|&&c| c == b'=').count();
            let n = quad[..4 - pad]
                .iter()
                .fold(0u32, |n, &c| (n << 6) | value(c))
                << (6 * pad);
            out.extend_from_slice(&n.to_be_bytes()[1..4 - pad]);
        }
        out
    }

    /// The SVG's `<image>` elements: (x, y, width, height) and the embedded PNG decoded as
    /// (width, height, RGB pixels).
    #[allow(clippy::type_complexity)] // reason: one test helper's tuple, named in its doc
    fn embedded_images(svg: &str) -> Vec<((f64, f64, f64, f64), (u32, u32, Vec<u8>))> {
        let mut out = Vec::new();
        for chunk in svg.split("<image ").skip(1) {
            let attrs = chunk.split("/>").next().unwrap();
            let place = (
                attr(attrs, "x"),
                attr(attrs, "y"),
                attr(attrs, "width"),
                attr(attrs, "height"),
            );
            let href = attrs.split(" href=\"").nth(1).unwrap();
            let data = href.split('"').next().unwrap();
            let data = data
                .strip_prefix("data:image/png;base64,")
                .expect("a PNG data URI");
            let bytes = unbase64(data);
            let decoder = ::png::Decoder::new(std::io::Cursor::new(bytes));
            let mut reader = decoder.read_info().unwrap();
            let mut buffer = vec![0; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buffer).unwrap();
            assert_eq!(info.color_type, ::png::ColorType::Rgb);
            buffer.truncate(info.buffer_size());
            out.push((place, (info.width, info.height, buffer)));
        }
        out
    }

    #[test]
    fn base64_matches_the_rfc_4648_vectors() {
        for (plain, coded) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            let mut out = String::new();
            base64_into(plain.as_bytes(), &mut out);
            assert_eq!(out, coded, "{plain:?}");
            assert_eq!(unbase64(coded), plain.as_bytes(), "{coded:?}");
        }
        let all: Vec<u8> = (0..=255).collect();
        let mut out = String::new();
        base64_into(&all, &mut out);
        assert_eq!(unbase64(&out), all);
    }

    /// The SVG draws each image panel as one embedded PNG: one pixel per value in the gray of
    /// that value on the panel's own scale, placed over the plotting rectangle, and the PNG
    /// chart shows the same colour at the centre of every value's cell.
    #[test]
    fn each_svg_image_panel_is_one_embedded_png_of_its_values() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        let a = Array2::from_shape_fn((64, 64), |(r, c)| {
            ((r as f64 - 20.0).powi(2) + (c as f64 - 40.0).powi(2)).sqrt() - 7.5
        });
        let mut b = Array2::from_shape_fn((7, 11), |(r, c)| (3 * r) as f64 - c as f64);
        b[[2, 3]] = f64::INFINITY;
        b[[6, 0]] = f64::NAN;
        let panels = [
            Panel {
                title: "image",
                image: a.view(),
                unit: "counts per pixel",
            },
            Panel {
                title: "residual",
                image: b.view(),
                unit: "counts per pixel",
            },
        ];
        write_panels(&path, &panels, 4).unwrap();
        let svg = std::fs::read_to_string(svg_path(&path)).unwrap();
        let images = embedded_images(&svg);
        assert_eq!(images.len(), panels.len(), "one <image> per panel");
        // Only the colour bars' steps and outlines remain as rectangles.
        let rects = svg.matches("<rect").count();
        assert!(rects < panels.len() * (64 + 8), "{rects} rectangles");
        let (pw, ph, png) = decode(&path);
        let mut right_of = 0.0;
        for (p, ((x, y, w, h), (cols, rows, rgb))) in panels.iter().zip(&images) {
            let (nr, nc) = p.image.dim();
            assert_eq!((*rows as usize, *cols as usize), (nr, nc), "{}", p.title);
            let finite = || p.image.iter().copied().filter(|v| v.is_finite());
            let lo = finite().fold(f64::INFINITY, f64::min);
            let hi = finite().fold(f64::NEG_INFINITY, f64::max);
            // The image lies right of the previous panel, inside the picture.
            assert!(*x > right_of && x + w <= f64::from(pw) && y + h <= f64::from(ph));
            right_of = x + w;
            for ((r, c), &v) in p.image.indexed_iter() {
                let want = if v.is_finite() {
                    let g = (255.0 * (v - lo) / (hi - lo)).round() as u8;
                    [g, g, g]
                } else {
                    [220, 30, 30]
                };
                let i = 3 * (r * nc + c);
                assert_eq!(rgb[i..i + 3], want, "{} value ({r}, {c}) = {v}", p.title);
                let px = (x + (c as f64 + 0.5) * w / nc as f64) as usize;
                let py = (y + (r as f64 + 0.5) * h / nr as f64) as usize;
                let j = 3 * (py * pw as usize + px);
                assert_eq!(png[j..j + 3], want, "{} PNG at ({px}, {py})", p.title);
            }
        }
    }

    #[test]
    fn panels_have_titles_axes_and_colour_bars() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        let a = Array2::from_shape_fn((4, 5), |(r, c)| (r * 5 + c) as f64);
        let mut b = Array2::from_shape_fn((24, 30), |(r, c)| 1e4 * (r + c) as f64);
        b[[0, 0]] = f64::NAN;
        let panels = [
            Panel {
                title: "target",
                image: a.view(),
                unit: "T (relative)",
            },
            Panel {
                title: "time-averaged",
                image: b.view(),
                unit: "counts per pixel",
            },
        ];
        write_panels(&path, &panels, 8).unwrap();
        let svg = std::fs::read_to_string(svg_path(&path)).unwrap();
        let all = texts(&svg);
        for title in [
            "target",
            "time-averaged",
            "T (relative)",
            "counts per pixel",
            "column (pixel)",
            "row (pixel)",
        ] {
            assert!(all.iter().any(|t| t.2 == title), "{title:?} in {all:?}");
        }
        // Per panel: column, row and colour-bar ticks, at least three each.
        let numeric = all.iter().filter(|t| t.2.parse::<f64>().is_ok()).count();
        assert!(numeric >= 2 * 3 * 3, "{numeric} tick labels");
        // Each image one embedded PNG with a pixel per value, the NaN one red; the bars'
        // 64 steps each as rectangles.
        let images = embedded_images(&svg);
        assert_eq!(images.len(), 2, "one <image> per panel");
        assert_eq!((images[0].1 .0, images[0].1 .1), (5, 4));
        assert_eq!((images[1].1 .0, images[1].1 .1), (30, 24));
        assert_eq!(
            &images[1].1 .2[..3],
            &[220, 30, 30],
            "the NaN value drawn red"
        );
        let rects = svg.matches("<rect").count();
        assert!(rects > 2 * 64, "{rects} rectangles");
        let (w, h, rgb) = decode(&path);
        let side = |n: u32| (n * 8).max(160);
        assert_eq!(
            (w, h),
            (
                2 * (PANEL_LEFT + BAR_WIDTH) + side(5) + side(30),
                side(24) + PANEL_TOP + PANEL_BOTTOM
            )
        );
        let black = rgb.chunks(3).filter(|p| p == &[0, 0, 0]).count();
        let gray = rgb
            .chunks(3)
            .filter(|p| p[0] == p[1] && p[1] == p[2] && (60..200).contains(&p[0]))
            .count();
        assert!(
            black > 500 && gray > 5000,
            "{black} black, {gray} gray pixels"
        );
        assert!(write_panels(&path, &[], 2).is_err());
        let empty = Array2::<f64>::zeros((0, 3));
        let shown = write_panels(
            &path,
            &[Panel {
                title: "e",
                image: empty.view(),
                unit: "counts",
            }],
            2,
        )
        .unwrap_err()
        .to_string();
        assert!(shown.contains("panel \"e\" is empty"), "{shown}");
    }

    #[test]
    fn the_embedded_font_has_the_symbols_the_charts_use() {
        use ab_glyph::{Font, FontRef};
        let font = FontRef::try_from_slice(FONT).unwrap();
        for c in ['≤', 'µ', '²', '×', 'σ', '°', '\''] {
            assert_ne!(font.glyph_id(c).0, 0, "{c:?} has no glyph");
        }
    }

    #[test]
    fn ticks_are_short() {
        assert_eq!(format_tick(0.0), "0");
        assert_eq!(format_tick(1234.0), "1234");
        assert_eq!(format_tick(2.5), "2.5");
        assert_eq!(format_tick(0.012345), "0.0123");
        assert_eq!(format_tick(-3.0), "-3");
        assert_eq!(format_tick(1.5e-6), "1.5e-6");
        assert_eq!(format_tick(2.0e7), "2e7");
        assert_eq!(
            linear_ticks(0.0, 1.0),
            vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
        );
        assert_eq!(log_ticks(-3.0, 0.0), vec![1e-3, 1e-2, 1e-1, 1.0]);
    }
}
