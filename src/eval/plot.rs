//! The picture of `storm report` (a PNG next to the Markdown, for the README and papers): one
//! panel per simulator, success rate (%) per setting for every row, a filled marker at the
//! row's value with its 95% interval as a bar, and each training seed's value as an open
//! circle. The only user of `plotters`; drawn into memory, encoded with `image`'s PNG encoder
//! and written atomically. Labels use DejaVu Sans (cut to ASCII by `scripts/plot-font.sh`,
//! licence in `assets/fonts/LICENSE-DejaVu.txt`), compiled in.

use std::path::Path;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

use super::comparison::Panel;
use super::EvalError;

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans-ascii.ttf");
const FAMILY: &str = "storm-sans";
/// Pixels: width, and height per panel.
pub const WIDTH: u32 = 960;
pub const PANEL_HEIGHT: u32 = 420;

/// Row colours (Okabe–Ito, distinguishable with the common colour-vision deficiencies).
const COLOURS: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];

fn draw_err(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::File {
        path: path.to_path_buf(),
        message: format!("drawing the picture: {e}"),
    }
}

/// Draw `panels` into an RGB buffer of `WIDTH × PANEL_HEIGHT·panels` pixels.
pub fn render(panels: &[Panel], path: &Path) -> Result<(u32, u32, Vec<u8>), EvalError> {
    if panels.is_empty() {
        return Err(EvalError::Usage("no results to draw".into()));
    }
    // Registering the same bytes again replaces the entry: harmless.
    register_font(FAMILY, FontStyle::Normal, FONT)
        .map_err(|_| draw_err(path, "the compiled-in font does not parse"))?;
    let (w, h) = (WIDTH, PANEL_HEIGHT * panels.len() as u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| draw_err(path, e))?;
        for (area, panel) in root.split_evenly((panels.len(), 1)).iter().zip(panels) {
            draw_panel(&root, area, panel).map_err(|e| draw_err(path, e))?;
        }
        root.present().map_err(|e| draw_err(path, e))?;
    }
    Ok((w, h, buf))
}

/// One panel; `root` is the whole picture, where the setting names are written under the
/// x axis (plotters would label a numeric axis at round numbers, not at the settings).
fn draw_panel<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    area: &DrawingArea<DB, plotters::coord::Shift>,
    panel: &Panel,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let k = panel.settings.len();
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FAMILY, 22))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(-0.5f64..k as f64 - 0.5, 0f64..100f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(0)
        .x_label_formatter(&|_| String::new())
        .y_labels(11)
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(WHITE)
        .y_desc("success rate (%)")
        .label_style((FAMILY, 15))
        .axis_desc_style((FAMILY, 16))
        .draw()?;
    for (i, name) in panel.settings.iter().enumerate() {
        let (px, py) = chart.backend_coord(&(i as f64, 0.0));
        let style =
            TextStyle::from((FAMILY, 15).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
        root.draw(&Text::new(name.clone(), (px, py + 8), style))?;
    }
    let m = panel.series.len().max(1) as f64;
    for (j, (label, values)) in panel.series.iter().enumerate() {
        let colour = COLOURS[j % COLOURS.len()];
        // Rows side by side within a setting, centred on it.
        let dx = (j as f64 - (m - 1.0) / 2.0) * 0.7 / m;
        let points: Vec<(f64, &super::comparison::Summary)> = values
            .iter()
            .enumerate()
            .filter_map(|(i, s)| Some((i as f64 + dx, s.as_ref()?)))
            .collect();
        chart.draw_series(points.iter().filter_map(|(x, s)| {
            let (lo, hi) = s.interval?;
            Some(PathElement::new(
                vec![(*x, 100.0 * lo), (*x, 100.0 * hi)],
                colour.stroke_width(2),
            ))
        }))?;
        // One open circle per training seed, when there are several (one would repeat the mean).
        chart.draw_series(points.iter().flat_map(|(x, s)| {
            s.per_seed
                .iter()
                .filter(|_| s.per_seed.len() > 1)
                .map(move |v| Circle::new((*x + 0.04, 100.0 * v), 4, colour.stroke_width(1)))
        }))?;
        chart
            .draw_series(
                points
                    .iter()
                    .map(|(x, s)| Circle::new((*x, 100.0 * s.mean), 6, colour.filled())),
            )?
            .label(label.as_str())
            .legend(move |(x, y)| Circle::new((x, y), 5, colour.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FAMILY, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

/// Render `panels` and write them to `path` as a PNG, atomically.
pub fn write_png(panels: &[Panel], path: &Path) -> Result<(), EvalError> {
    let (w, h, buf) = render(panels, path)?;
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &buf,
        w,
        h,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| draw_err(path, e))?;
    crate::util::fs::atomic_write(path, &png).map_err(EvalError::io(path))
}
