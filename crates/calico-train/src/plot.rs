//! Loss curves as PNG pictures (plotters' bitmap backend).
//!
//! Text needs a TrueType font; plotters is built without system font discovery (no fontconfig), so the first
//! DejaVu Sans found in the usual system folders is registered at run time. Without one the curves are drawn
//! without labels rather than failing.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::error::{Error, Result};

/// One named curve of (step, value) points.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// Points in x order.
    pub points: Vec<(f64, f64)>,
}

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

fn font_available() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        for path in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// matplotlib's `tab10`: ten distinguishable colours (a series beyond the tenth reuses them).
const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// Draws `series` into a `width x height` PNG at `path` with a title and a legend; the axes read "step"
/// and "loss" (see [`plot_series_with_axes`] for others).
pub fn plot_series(path: &Path, title: &str, series: &[Series], size_px: (u32, u32)) -> Result<()> {
    plot_series_with_axes(path, title, ("step", "loss"), series, size_px)
}

/// [`plot_series`] with the axis descriptions `(x, y)`.
pub fn plot_series_with_axes(
    path: &Path,
    title: &str,
    axes: (&str, &str),
    series: &[Series],
    size_px: (u32, u32),
) -> Result<()> {
    let err = |e: String| Error::Plot {
        path: path.to_path_buf(),
        reason: e,
    };
    let points = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in points {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if (x1 - x0).abs() < 1e-12 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0).abs() * 0.05).max(1e-6);
    let with_text = font_available();
    // Drawn to a temporary file and renamed, so a reader never sees half a picture.
    calico_io::replace_atomic(path, |tmp| {
        let root = BitMapBackend::new(tmp, size_px).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(12);
        if with_text {
            builder
                .caption(title, ("sans-serif", 22))
                .x_label_area_size(36)
                .y_label_area_size(56);
        }
        let mut chart = builder
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(|e| err(e.to_string()))?;
        if with_text {
            chart
                .configure_mesh()
                .x_desc(axes.0)
                .y_desc(axes.1)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        for (i, s) in series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let line = LineSeries::new(
                s.points
                    .iter()
                    .copied()
                    .filter(|(x, y)| x.is_finite() && y.is_finite()),
                color,
            );
            let drawn = chart.draw_series(line).map_err(|e| err(e.to_string()))?;
            if with_text {
                drawn
                    .label(s.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
            }
        }
        if with_text {
            chart
                .configure_series_labels()
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))
    })
}
