//! Training curves against environment steps, as PNGs in `plots/`: success (rollout and held-out), KL to
//! the reference and to θ_old, clip fraction, policy and value losses. Text uses a bundled DejaVu Sans
//! (`assets/DejaVuSans.ttf`, Bitstream Vera licence), so no system fonts are needed.

use crate::run_dir::RunDir;
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use robofft_rl::metrics as key;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// (file stem, title, metric keys).
const PANELS: &[(&str, &str, &[&str])] = &[
    ("success", "success rate", &[key::ENV_SUCCESS, key::EVAL_SUCCESS]),
    ("kl", "KL", &[key::KL_REF, key::APPROX_KL]),
    ("clip_fraction", "clip fraction", &[key::CLIP_FRACTION]),
    ("losses", "losses", &[key::POLICY_LOSS, key::VALUE_LOSS]),
];

/// Makes the bundled font the "sans-serif" every plot uses (once per process).
pub fn register_font() {
    REGISTER.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

pub fn write_plots(rd: &RunDir) -> Result<()> {
    register_font();
    let recs = rd.read_metrics()?;
    let dir = rd.subdir("plots")?;
    for (stem, title, keys) in PANELS {
        let series: Vec<(&str, Vec<(f64, f64)>)> = keys
            .iter()
            .map(|k| {
                (*k, recs.iter().filter_map(|r| Some((r[key::ENV_STEPS].as_f64()?, r.get(*k)?.as_f64()?))).filter(|(_, y)| y.is_finite()).collect::<Vec<_>>())
            })
            .filter(|(_, pts)| !pts.is_empty())
            .collect();
        if series.is_empty() {
            continue;
        }
        write_figure(&dir.join(format!("{stem}.png")), title, &series)?;
    }
    Ok(())
}

/// One figure at `path` (a PNG): each series (name, points (environment steps, y)) as a line.
pub fn write_figure(path: &std::path::Path, title: &str, series: &[(&str, Vec<(f64, f64)>)]) -> Result<()> {
    register_font();
    save_png(path, (720, 420), &|root| draw(root, title, series)).map_err(|e| anyhow!("{}: {e}", path.display()))
}

/// The drawing area figures are drawn on: an in-memory RGB bitmap.
pub type Canvas<'a> = plotters::drawing::DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;
type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

/// Draws a `size` figure in memory and writes it to `path` as a PNG with `fsio::write_atomic` (a new temp file
/// and a rename). The drawing library's own file output opens its path as given, following a link planted
/// there; drawing in memory leaves the file to robofft's writer.
pub fn save_png(path: &std::path::Path, size: (u32, u32), draw: &dyn Fn(Canvas<'_>) -> DrawResult) -> DrawResult {
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        draw(root)?;
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, size.0, size.1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header()?.write_image_data(&rgb)?;
    }
    robofft_model::fsio::write_atomic(path, &bytes)?;
    Ok(())
}

fn draw(root: Canvas<'_>, title: &str, series: &[(&str, Vec<(f64, f64)>)]) -> DrawResult {
    root.fill(&WHITE)?;
    let xs = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.0));
    let ys = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.1));
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?;
    chart.configure_mesh().x_desc("environment steps").label_style(("sans-serif", 13)).draw()?;
    let colors = [RGBColor(31, 119, 180), RGBColor(214, 39, 40), RGBColor(44, 160, 44)];
    for (i, (name, pts)) in series.iter().enumerate() {
        let c = colors[i % colors.len()];
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        if pts.len() < 30 {
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).label_font(("sans-serif", 13)).draw()?;
    root.present()?;
    Ok(())
}
