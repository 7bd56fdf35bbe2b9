//! Pictures for reports: gray images, titled panels side by side, and line plots, as PNG.
//!
//! Only the `png` encoder is used; text comes from the built-in 5x7 bitmap font in `font`.
//! Images are drawn with row 0 at the top, as NumPy shows them.

mod font;

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use ndarray::ArrayView2;

use super::IoError;

/// Gap between panels and around the picture, in pixels.
const GAP: u32 = 8;
/// The largest picture written, in pixels, to catch a runaway `scale`.
const MAX_PIXELS: u64 = 1 << 26;

const WHITE: [u8; 3] = [255, 255, 255];
const BLACK: [u8; 3] = [0, 0, 0];
const GREY: [u8; 3] = [160, 160, 160];

/// Writes `image` as an 8-bit grayscale PNG, min-max normalised (black = minimum), each
/// value drawn as a `scale` x `scale` block. Non-finite values are drawn black.
pub fn write_gray_png(path: &Path, image: ArrayView2<'_, f64>, scale: u32) -> Result<(), IoError> {
    check_image(path, "image", image, scale)?;
    let (rows, columns) = image.dim();
    let mut canvas = Canvas::new(path, columns as u32 * scale, rows as u32 * scale, WHITE)?;
    canvas.image(0, 0, image, scale);
    canvas.save(path, true)
}

/// Writes the panels side by side as a grayscale PNG, each normalised on its own and drawn
/// at `scale`, with its title above it in the built-in font.
pub fn write_panels_png(
    path: &Path,
    panels: &[(&str, ArrayView2<'_, f64>)],
    scale: u32,
) -> Result<(), IoError> {
    if panels.is_empty() {
        return Err(invalid(path, "no panels to draw; pass at least one image"));
    }
    for (title, image) in panels {
        check_image(path, &format!("panel {title:?}"), *image, scale)?;
    }
    let font_scale = if scale >= 4 { 2 } else { 1 };
    let title_height = font::HEIGHT * font_scale + 6;
    let column_widths: Vec<u32> = panels
        .iter()
        .map(|(title, image)| {
            (image.ncols() as u32 * scale).max(font::text_width(title) * font_scale)
        })
        .collect();
    let width = GAP + column_widths.iter().map(|w| w + GAP).sum::<u32>();
    let tallest = panels
        .iter()
        .map(|(_, i)| i.nrows() as u32)
        .max()
        .unwrap_or(0)
        * scale;
    let height = GAP + title_height + tallest + GAP;
    let mut canvas = Canvas::new(path, width, height, WHITE)?;
    let mut x = GAP;
    for ((title, image), column_width) in panels.iter().zip(&column_widths) {
        let title_width = font::text_width(title) * font_scale;
        canvas.text(
            i64::from(x + (column_width - title_width) / 2),
            i64::from(GAP + 3),
            title,
            font_scale,
            BLACK,
        );
        let image_width = image.ncols() as u32 * scale;
        canvas.image(
            x + (column_width - image_width) / 2,
            GAP + title_height,
            *image,
            scale,
        );
        x += column_width + GAP;
    }
    canvas.save(path, true)
}

/// Writes a line plot of `curves` (name, y values, colour) against `x` as an RGB PNG of
/// `width` x `height` pixels, with axes, the range of each axis written at its ends and a
/// legend. With `log_y` the y axis is logarithmic and non-positive values are skipped; NaN
/// and infinite values are always skipped, breaking the line. A curve shorter or longer than
/// `x` is drawn over the common length.
pub fn write_curves_png(
    path: &Path,
    x: &[f64],
    curves: &[(&str, &[f64], [u8; 3])],
    log_y: bool,
    width: u32,
    height: u32,
) -> Result<(), IoError> {
    if width < 160 || height < 100 {
        return Err(invalid(
            path,
            &format!("a plot needs at least 160 x 100 pixels, got {width} x {height}"),
        ));
    }
    // A plottable point in axis coordinates (log10 of y on a log axis), or None to skip it.
    let point = |xv: f64, yv: f64| {
        let yv = match (log_y, yv > 0.0) {
            (true, true) => yv.log10(),
            (true, false) => return None,
            (false, _) => yv,
        };
        (xv.is_finite() && yv.is_finite()).then_some((xv, yv))
    };
    let points = || {
        curves
            .iter()
            .flat_map(|(_, ys, _)| x.iter().zip(ys.iter()).filter_map(|(&a, &b)| point(a, b)))
    };
    let (x_range, y_range) = {
        let mut xr = Range::default();
        let mut yr = Range::default();
        for (a, b) in points() {
            xr.add(a);
            yr.add(b);
        }
        (xr.finish(0.0), yr.finish(0.05))
    };
    let untransform = |v: f64| if log_y { 10f64.powf(v) } else { v };
    let y_labels = [
        format_tick(untransform(y_range.1)),
        format_tick(untransform(y_range.0)),
    ];
    let label_width = y_labels
        .iter()
        .map(|l| font::text_width(l))
        .max()
        .unwrap_or(0);
    let left = GAP + label_width + 4;
    let right = GAP + 2;
    let top = GAP;
    let bottom = font::HEIGHT + 2 * GAP;
    let plot_w = width.saturating_sub(left + right).max(2);
    let plot_h = height.saturating_sub(top + bottom).max(2);

    let mut canvas = Canvas::new(path, width, height, WHITE)?;
    let plot = PlotArea {
        left,
        top,
        width: plot_w,
        height: plot_h,
        x_range,
        y_range,
    };
    let to_px = |xv: f64, yv: f64| plot.to_px((xv, yv));
    // Axes, with a tick at each end.
    let (x0, y0) = plot.axes(&mut canvas);
    canvas.line(x0 - 3, i64::from(top), x0, i64::from(top), BLACK);
    canvas.line(x0 - 3, y0 - 1, x0, y0 - 1, BLACK);
    canvas.line(
        i64::from(left + plot_w - 1),
        y0,
        i64::from(left + plot_w - 1),
        y0 + 3,
        BLACK,
    );
    // Axis ranges written at the ends of each axis.
    let label_x = |l: &str| x0 - 4 - i64::from(font::text_width(l));
    canvas.text(
        label_x(&y_labels[0]),
        i64::from(top),
        &y_labels[0],
        1,
        BLACK,
    );
    let bottom_label_y = y0 - i64::from(font::HEIGHT);
    canvas.text(
        label_x(&y_labels[1]),
        bottom_label_y,
        &y_labels[1],
        1,
        BLACK,
    );
    let x_labels = [format_tick(x_range.0), format_tick(x_range.1)];
    let label_y = y0 + 6;
    canvas.text(i64::from(left), label_y, &x_labels[0], 1, BLACK);
    let x_max_width = i64::from(font::text_width(&x_labels[1]));
    canvas.text(
        i64::from(left + plot_w) - x_max_width,
        label_y,
        &x_labels[1],
        1,
        BLACK,
    );
    if log_y {
        let centre = i64::from(left + plot_w / 2) - i64::from(font::text_width("LOG Y") / 2);
        canvas.text(centre, label_y, "LOG Y", 1, GREY);
    }
    // Curves, broken at skipped values.
    for (_, ys, colour) in curves {
        let mut previous: Option<(i64, i64)> = None;
        for (&xv, &yv) in x.iter().zip(ys.iter()) {
            let here = point(xv, yv).map(|(a, b)| to_px(a, b));
            match (previous, here) {
                (Some((px, py)), Some((hx, hy))) => canvas.line(px, py, hx, hy, *colour),
                (None, Some((hx, hy))) => canvas.set(hx, hy, *colour),
                _ => {}
            }
            previous = here;
        }
    }
    // Legend in the top right corner of the plot area.
    if !curves.is_empty() {
        let row = font::HEIGHT + 4;
        let text_w = curves
            .iter()
            .map(|(n, _, _)| font::text_width(n))
            .max()
            .unwrap_or(0);
        let box_w = 4 + 12 + 4 + text_w + 4;
        let box_h = 4 + row * curves.len() as u32;
        let bx = i64::from(left + plot_w) - i64::from(box_w) - 2;
        let by = i64::from(top) + 2;
        canvas.fill_rect(bx, by, box_w, box_h, WHITE);
        canvas.rect(bx, by, box_w, box_h, GREY);
        for (k, (name, _, colour)) in curves.iter().enumerate() {
            let ry = by + 4 + i64::from(row) * k as i64;
            let mid = ry + i64::from(font::HEIGHT) / 2;
            canvas.fill_rect(bx + 4, mid - 1, 12, 2, *colour);
            canvas.text(bx + 20, ry, name, 1, BLACK);
        }
    }
    canvas.save(path, false)
}

/// One series of a scatter plot: name, (x, y) points, colour, and whether the points are
/// drawn as filled squares (marked) rather than crosses.
pub type PointSeries<'a> = (&'a str, &'a [(f64, f64)], [u8; 3], bool);

/// Writes a scatter plot as an RGB PNG: each point a cross (or a filled square when its
/// series is marked) with its index in the series written beside it when `numbered`; with
/// `log_x` / `log_y` an axis is logarithmic and non-positive values are skipped. The axis
/// ranges are written at the ends of each axis and `x_title` / `y_title` below and above.
#[allow(clippy::too_many_arguments)]
pub fn write_points_png(
    path: &Path,
    series: &[PointSeries<'_>],
    log_x: bool,
    log_y: bool,
    x_title: &str,
    y_title: &str,
    numbered: bool,
    width: u32,
    height: u32,
) -> Result<(), IoError> {
    if width < 160 || height < 100 {
        return Err(invalid(
            path,
            &format!("a plot needs at least 160 x 100 pixels, got {width} x {height}"),
        ));
    }
    let tr = |v: f64, log: bool| match (log, v > 0.0) {
        (true, true) => Some(v.log10()),
        (true, false) => None,
        (false, _) => v.is_finite().then_some(v),
    };
    let point = |(x, y): (f64, f64)| Some((tr(x, log_x)?, tr(y, log_y)?));
    let (mut xr, mut yr) = (Range::default(), Range::default());
    for (_, pts, _, _) in series {
        for p in pts.iter().filter_map(|&p| point(p)) {
            xr.add(p.0);
            yr.add(p.1);
        }
    }
    let (x_range, y_range) = (xr.finish(0.05), yr.finish(0.05));
    let un = |v: f64, log: bool| if log { 10f64.powf(v) } else { v };
    let y_labels = [
        format_tick(un(y_range.1, log_y)),
        format_tick(un(y_range.0, log_y)),
    ];
    let label_width = y_labels
        .iter()
        .map(|l| font::text_width(l))
        .max()
        .unwrap_or(0);
    let left = GAP + label_width + 4;
    let right = GAP + 2;
    let top = GAP + font::HEIGHT + 4;
    let bottom = 2 * font::HEIGHT + 3 * GAP;
    let plot_w = width.saturating_sub(left + right).max(2);
    let plot_h = height.saturating_sub(top + bottom).max(2);
    let mut canvas = Canvas::new(path, width, height, WHITE)?;
    let plot = PlotArea {
        left,
        top,
        width: plot_w,
        height: plot_h,
        x_range,
        y_range,
    };
    let to_px = |q: (f64, f64)| plot.to_px(q);
    let (x0, y0) = plot.axes(&mut canvas);
    let label_x = |l: &str| x0 - 4 - i64::from(font::text_width(l));
    canvas.text(
        label_x(&y_labels[0]),
        i64::from(top),
        &y_labels[0],
        1,
        BLACK,
    );
    canvas.text(
        label_x(&y_labels[1]),
        y0 - i64::from(font::HEIGHT),
        &y_labels[1],
        1,
        BLACK,
    );
    let x_labels = [
        format_tick(un(x_range.0, log_x)),
        format_tick(un(x_range.1, log_x)),
    ];
    let label_y = y0 + 6;
    canvas.text(i64::from(left), label_y, &x_labels[0], 1, BLACK);
    canvas.text(
        i64::from(left + plot_w) - i64::from(font::text_width(&x_labels[1])),
        label_y,
        &x_labels[1],
        1,
        BLACK,
    );
    let x_title = if log_x {
        format!("{x_title} (LOG)")
    } else {
        x_title.to_owned()
    };
    let y_title = if log_y {
        format!("{y_title} (LOG)")
    } else {
        y_title.to_owned()
    };
    canvas.text(
        i64::from(left + plot_w / 2) - i64::from(font::text_width(&x_title) / 2),
        label_y + i64::from(font::HEIGHT) + 4,
        &x_title,
        1,
        BLACK,
    );
    canvas.text(i64::from(left), i64::from(GAP / 2), &y_title, 1, BLACK);
    for (_, pts, colour, marked) in series {
        for (k, p) in pts.iter().enumerate() {
            let Some(q) = point(*p) else { continue };
            let (px, py) = to_px(q);
            if *marked {
                canvas.fill_rect(px - 3, py - 3, 7, 7, *colour);
            } else {
                canvas.line(px - 3, py - 3, px + 3, py + 3, *colour);
                canvas.line(px - 3, py + 3, px + 3, py - 3, *colour);
            }
            if numbered {
                canvas.text(px + 5, py - 3, &k.to_string(), 1, *colour);
            }
        }
    }
    if !series.is_empty() {
        let row = font::HEIGHT + 4;
        let text_w = series
            .iter()
            .map(|(n, _, _, _)| font::text_width(n))
            .max()
            .unwrap_or(0);
        let box_w = 4 + 12 + 4 + text_w + 4;
        let box_h = 4 + row * series.len() as u32;
        let bx = i64::from(left + plot_w) - i64::from(box_w) - 2;
        let by = i64::from(top) + 2;
        canvas.fill_rect(bx, by, box_w, box_h, WHITE);
        canvas.rect(bx, by, box_w, box_h, GREY);
        for (k, (name, _, colour, _)) in series.iter().enumerate() {
            let ry = by + 4 + i64::from(row) * k as i64;
            canvas.fill_rect(bx + 6, ry, 7, 7, *colour);
            canvas.text(bx + 20, ry, name, 1, BLACK);
        }
    }
    canvas.save(path, false)
}

/// The plotting rectangle of a chart (pixels) and the data ranges it shows.
#[derive(Debug)]
struct PlotArea {
    left: u32,
    top: u32,
    width: u32,
    height: u32,
    x_range: (f64, f64),
    y_range: (f64, f64),
}

impl PlotArea {
    /// Pixel of a data point (y grows upwards).
    fn to_px(&self, (xv, yv): (f64, f64)) -> (i64, i64) {
        let fx = (xv - self.x_range.0) / (self.x_range.1 - self.x_range.0);
        let fy = (yv - self.y_range.0) / (self.y_range.1 - self.y_range.0);
        (
            i64::from(self.left) + (fx * f64::from(self.width - 1)).round() as i64,
            i64::from(self.top + self.height - 1)
                - (fy * f64::from(self.height - 1)).round() as i64,
        )
    }

    /// Draws the left and bottom axes; returns their corner.
    fn axes(&self, canvas: &mut Canvas) -> (i64, i64) {
        let (x0, y0) = (i64::from(self.left) - 1, i64::from(self.top + self.height));
        canvas.line(x0, i64::from(self.top), x0, y0, BLACK);
        canvas.line(x0, y0, i64::from(self.left + self.width), y0, BLACK);
        (x0, y0)
    }
}

/// Running min and max of finite values.
#[derive(Debug, Default)]
struct Range {
    min: Option<f64>,
    max: Option<f64>,
}

impl Range {
    fn add(&mut self, v: f64) {
        self.min = Some(self.min.map_or(v, |m| m.min(v)));
        self.max = Some(self.max.map_or(v, |m| m.max(v)));
    }

    /// `(min, max)` widened by `margin` of the span; never empty.
    fn finish(&self, margin: f64) -> (f64, f64) {
        match (self.min, self.max) {
            (Some(lo), Some(hi)) if hi > lo => {
                let pad = (hi - lo) * margin;
                (lo - pad, hi + pad)
            }
            (Some(v), Some(_)) => {
                let pad = if v == 0.0 { 0.5 } else { v.abs() * 0.1 };
                (v - pad, v + pad)
            }
            _ => (0.0, 1.0),
        }
    }
}

/// A short axis label: about three significant digits, exponent form far from 1.
fn format_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".to_owned()
    } else if (1e-3..1e5).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 6) as usize;
        let s = format!("{v:.decimals$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    } else {
        format!("{v:.2E}")
    }
}

fn invalid(path: &Path, message: &str) -> IoError {
    IoError::Invalid {
        path: path.to_owned(),
        message: message.to_owned(),
    }
}

fn check_image(
    path: &Path,
    what: &str,
    image: ArrayView2<'_, f64>,
    scale: u32,
) -> Result<(), IoError> {
    if scale == 0 {
        return Err(invalid(path, "scale must be at least 1"));
    }
    if image.is_empty() {
        return Err(invalid(
            path,
            &format!(
                "{what} is empty (shape {:?}); nothing to draw",
                image.shape()
            ),
        ));
    }
    Ok(())
}

/// An RGB drawing surface; drawing outside it is clipped.
struct Canvas {
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

impl Canvas {
    fn new(path: &Path, width: u32, height: u32, background: [u8; 3]) -> Result<Self, IoError> {
        let pixels = u64::from(width) * u64::from(height);
        if pixels > MAX_PIXELS {
            return Err(invalid(
                path,
                &format!("picture of {width} x {height} pixels is too large; use a smaller scale"),
            ));
        }
        Ok(Self {
            width,
            height,
            rgb: background.repeat(pixels as usize),
        })
    }

    fn set(&mut self, x: i64, y: i64, colour: [u8; 3]) {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return;
        }
        let at = (y as usize * self.width as usize + x as usize) * 3;
        self.rgb[at..at + 3].copy_from_slice(&colour);
    }

    fn fill_rect(&mut self, x: i64, y: i64, w: u32, h: u32, colour: [u8; 3]) {
        for dy in 0..i64::from(h) {
            for dx in 0..i64::from(w) {
                self.set(x + dx, y + dy, colour);
            }
        }
    }

    fn rect(&mut self, x: i64, y: i64, w: u32, h: u32, colour: [u8; 3]) {
        let (x1, y1) = (x + i64::from(w) - 1, y + i64::from(h) - 1);
        self.line(x, y, x1, y, colour);
        self.line(x, y1, x1, y1, colour);
        self.line(x, y, x, y1, colour);
        self.line(x1, y, x1, y1, colour);
    }

    /// Bresenham's line, both ends included.
    fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, colour: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, colour);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Draws `text` with its top-left corner at (x, y), each font pixel `scale` wide.
    fn text(&mut self, x: i64, y: i64, text: &str, scale: u32, colour: [u8; 3]) {
        let s = i64::from(scale);
        for (k, c) in text.chars().enumerate() {
            let gx = x + k as i64 * i64::from(font::ADVANCE) * s;
            for (row, bits) in font::glyph(c).iter().enumerate() {
                for col in 0..font::WIDTH {
                    if bits & (1 << (font::WIDTH - 1 - col)) != 0 {
                        let px = gx + i64::from(col) * s;
                        let py = y + row as i64 * s;
                        self.fill_rect(px, py, scale, scale, colour);
                    }
                }
            }
        }
    }

    /// Draws `image` min-max normalised to gray, each value a `scale` x `scale` block.
    fn image(&mut self, x: u32, y: u32, image: ArrayView2<'_, f64>, scale: u32) {
        let finite = image.iter().copied().filter(|v| v.is_finite());
        let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
        for ((r, c), &v) in image.indexed_iter() {
            let level = if v.is_finite() && hi > lo {
                ((v - lo) / (hi - lo) * 255.0).round() as u8
            } else {
                0
            };
            self.fill_rect(
                i64::from(x + c as u32 * scale),
                i64::from(y + r as u32 * scale),
                scale,
                scale,
                [level; 3],
            );
        }
    }

    fn save(&self, path: &Path, gray: bool) -> Result<(), IoError> {
        let file = File::create(path).map_err(|e| IoError::writing(path.to_owned(), e))?;
        let mut encoder = ::png::Encoder::new(BufWriter::new(file), self.width, self.height);
        encoder.set_depth(::png::BitDepth::Eight);
        let data = if gray {
            encoder.set_color(::png::ColorType::Grayscale);
            self.rgb.iter().step_by(3).copied().collect()
        } else {
            encoder.set_color(::png::ColorType::Rgb);
            self.rgb.clone()
        };
        let mut writer = encoder
            .write_header()
            .map_err(|e| IoError::writing(path.to_owned(), e))?;
        writer
            .write_image_data(&data)
            .map_err(|e| IoError::writing(path.to_owned(), e))?;
        writer
            .finish()
            .map_err(|e| IoError::writing(path.to_owned(), e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    /// Decodes a PNG: (width, height, colour type, pixels).
    fn decode(path: &Path) -> (u32, u32, ::png::ColorType, Vec<u8>) {
        let decoder = ::png::Decoder::new(std::io::BufReader::new(File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buffer = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buffer).unwrap();
        assert_eq!(info.bit_depth, ::png::BitDepth::Eight);
        buffer.truncate(info.buffer_size());
        (info.width, info.height, info.color_type, buffer)
    }

    #[test]
    fn gray_png_is_normalised_and_upscaled() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.png");
        let image =
            Array2::from_shape_vec((2, 3), vec![1.0, 2.0, 3.0, 4.0, 5.0, f64::NAN]).unwrap();
        write_gray_png(&path, image.view(), 4).unwrap();
        let (w, h, colour, pixels) = decode(&path);
        assert_eq!((w, h, colour), (12, 8, ::png::ColorType::Grayscale));
        let at = |x: usize, y: usize| pixels[y * 12 + x];
        assert_eq!(at(0, 0), 0); // minimum
        assert_eq!(at(3, 3), 0); // same block
        assert_eq!(at(4, 0), 64); // 1/4 of the way
        assert_eq!(at(4, 4), 255); // maximum (5.0) at row 1, column 1
        assert_eq!(at(11, 7), 0); // NaN drawn black
        let flat = Array2::from_elem((1, 1), 7.0);
        write_gray_png(&path, flat.view(), 1).unwrap();
        assert_eq!(decode(&path).3, vec![0]);
    }

    #[test]
    fn panels_png_has_titles_and_expected_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.png");
        let a = Array2::from_shape_fn((4, 5), |(r, c)| (r * 5 + c) as f64);
        let b = Array2::from_shape_fn((3, 3), |(r, c)| (r + c) as f64);
        write_panels_png(
            &path,
            &[("truth", a.view()), ("target (tv) %", b.view())],
            2,
        )
        .unwrap();
        let (w, h, colour, pixels) = decode(&path);
        let title_a = font::text_width("truth");
        let title_b = font::text_width("target (tv) %");
        assert_eq!(w, GAP + title_a.max(10) + GAP + title_b.max(6) + GAP);
        assert_eq!(h, GAP + font::HEIGHT + 6 + 8 + GAP);
        assert_eq!(colour, ::png::ColorType::Grayscale);
        let title_rows = &pixels[(GAP as usize * w as usize)..((GAP + 10) as usize * w as usize)];
        assert!(title_rows.contains(&0), "titles are drawn in black");
        assert!(write_panels_png(&path, &[], 2).is_err());
        let empty = Array2::<f64>::zeros((0, 3));
        let shown = write_panels_png(&path, &[("e", empty.view())], 2)
            .unwrap_err()
            .to_string();
        assert!(shown.contains("panel \"e\" is empty"), "{shown}");
    }

    #[test]
    fn curves_png_draws_lines_axes_and_legend() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        let x: Vec<f64> = (0..50).map(f64::from).collect();
        let decay: Vec<f64> = x.iter().map(|t| 1000.0 * (-t / 10.0).exp()).collect();
        let with_zeros: Vec<f64> = x.iter().map(|t| if *t < 10.0 { 0.0 } else { *t }).collect();
        let red = [220, 30, 30];
        let blue = [30, 30, 220];
        for log_y in [false, true] {
            write_curves_png(
                &path,
                &x,
                &[
                    ("measured", &decay, red),
                    ("model - fit", &with_zeros, blue),
                ],
                log_y,
                320,
                200,
            )
            .unwrap();
            let (w, h, colour, pixels) = decode(&path);
            assert_eq!((w, h, colour), (320, 200, ::png::ColorType::Rgb));
            let count = |c: [u8; 3]| pixels.chunks(3).filter(|p| *p == c).count();
            assert!(count(red) > 100, "red curve drawn ({log_y})");
            assert!(count(blue) > 50, "blue curve drawn ({log_y})");
            assert!(count(BLACK) > 300, "axes and text drawn ({log_y})");
        }
        let nothing: Vec<f64> = vec![-1.0; 50];
        write_curves_png(&path, &x, &[("neg", &nothing, red)], true, 160, 100).unwrap();
        let shown = write_curves_png(&path, &x, &[], false, 10, 10)
            .unwrap_err()
            .to_string();
        assert!(
            shown.contains("at least 160 x 100 pixels, got 10 x 10"),
            "{shown}"
        );
    }

    #[test]
    fn ticks_are_short() {
        assert_eq!(format_tick(0.0), "0");
        assert_eq!(format_tick(1234.0), "1234");
        assert_eq!(format_tick(2.5), "2.5");
        assert_eq!(format_tick(0.012345), "0.0123");
        assert_eq!(format_tick(-3.0), "-3");
        assert_eq!(format_tick(1.5e-6), "1.50E-6");
        assert_eq!(format_tick(2.0e7), "2.00E7");
    }
}
