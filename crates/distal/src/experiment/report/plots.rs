//! The report's figures, as PNG (plotters' bitmap backend with an embedded
//! DejaVu Sans, so no system font is needed).

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow};
use distal_core::EpisodeLayout;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

static FONT: Once = Once::new();
const FONT_BYTES: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

fn font() {
    FONT.call_once(|| {
        // The font is a fixed, valid TTF compiled into the binary.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT_BYTES);
    });
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plot: {e}")
}

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend, boxed, at `pos`.
fn legend<'a>(chart: &mut Chart<'a, 'a>, pos: SeriesLabelPosition) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(pos)
        .draw()
        .map_err(err)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Draws into an RGB buffer and writes it as a PNG, atomically.
fn render(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl FnOnce(Area<'_>) -> Result<()>,
) -> Result<()> {
    font();
    let mut buf = vec![0u8; w as usize * h as usize * 3];
    draw(BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area())?;
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().map_err(err)?;
        wr.write_image_data(&buf).map_err(err)?;
        wr.finish().map_err(err)?;
    }
    distal_core::atomic::write(path, &bytes)?;
    Ok(())
}

/// The mean of the finite values of `v` (NaN when there are none).
fn finite_mean(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = v
        .filter(|x| x.is_finite())
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

/// Mean of an episode's finite scores in each of `bins` equal slices of
/// its normalised time.
pub fn resample(scores: &[f64], bins: usize) -> Vec<f64> {
    let n = scores.len();
    (0..bins)
        .map(|b| {
            let lo = b * n / bins;
            let hi = ((b + 1) * n / bins).max(lo + 1).min(n);
            finite_mean(scores[lo.min(n)..hi].iter().copied())
        })
        .collect()
}

/// The mean curve of `episodes` (each resampled to `bins`), ignoring NaN.
pub fn mean_curve(
    scores: &[f64],
    layout: &EpisodeLayout,
    episodes: &[usize],
    bins: usize,
) -> Vec<f64> {
    let curves: Vec<Vec<f64>> = episodes
        .iter()
        .map(|&e| resample(&scores[layout.range(e)], bins))
        .collect();
    (0..bins)
        .map(|b| finite_mean(curves.iter().map(|c| c[b])))
        .collect()
}

/// One detector panel: mean scores along successful and failed episodes.
pub struct TracePanel {
    /// Detector name.
    pub title: String,
    /// Mean curve over successful episodes (min-max normalised with `failed`).
    pub success: Vec<f64>,
    /// Mean curve over failed episodes.
    pub failed: Vec<f64>,
}

/// Normalises both curves of a panel jointly to [0, 1].
pub fn min_max(a: &mut [f64], b: &mut [f64]) {
    let finite = a.iter().chain(b.iter()).copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
        (l.min(v), h.max(v))
    });
    let span = if hi > lo { hi - lo } else { 1.0 };
    for v in a.iter_mut().chain(b.iter_mut()) {
        *v = (*v - lo) / span;
    }
}

fn series(curve: &[f64]) -> Vec<(f64, f64)> {
    let n = curve.len().max(1) as f64;
    curve
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .map(|(i, &v)| ((i as f64 + 0.5) / n, v))
        .collect()
}

/// Detector scores along episodes, one panel per detector.
pub fn detector_traces(path: &Path, panels: &[TracePanel], caption: &str) -> Result<()> {
    font();
    let w = 320 * panels.len().max(1) as u32;
    render(path, (w, 330), |root| {
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(caption, ("sans-serif", 18)).map_err(err)?;
        let areas = root.split_evenly((1, panels.len().max(1)));
        for (p, area) in panels.iter().zip(areas.iter()) {
            let mut chart = ChartBuilder::on(area)
                .caption(&p.title, ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(36)
                .build_cartesian_2d(0f64..1f64, -0.05f64..1.05f64)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("episode progress")
                .y_desc("score (min-max)")
                .x_labels(5)
                .y_labels(5)
                .draw()
                .map_err(err)?;
            for (curve, color, name) in [
                (&p.success, COLORS[2], "success"),
                (&p.failed, COLORS[3], "failure"),
            ] {
                chart
                    .draw_series(LineSeries::new(series(curve), color.stroke_width(2)))
                    .map_err(err)?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
                    });
            }
            legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
}

/// One line of a line plot.
pub struct Line {
    /// Legend entry.
    pub name: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Dashed (a reference such as the Monte-Carlo return) or solid.
    pub dashed: bool,
    /// Palette index.
    pub color: usize,
}

/// Panels of lines (e.g. the value function along a few episodes).
pub fn line_panels(
    path: &Path,
    panels: &[(String, Vec<Line>)],
    y: (f64, f64),
    x_desc: &str,
    y_desc: &str,
) -> Result<()> {
    font();
    let w = 360 * panels.len().max(1) as u32;
    render(path, (w, 320), |root| {
        root.fill(&WHITE).map_err(err)?;
        let areas = root.split_evenly((1, panels.len().max(1)));
        for ((title, lines), area) in panels.iter().zip(areas.iter()) {
            let xmax = lines
                .iter()
                .flat_map(|l| l.points.iter().map(|p| p.0))
                .fold(1.0f64, f64::max);
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(40)
                .build_cartesian_2d(0f64..xmax, y.0..y.1)
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc(x_desc)
                .y_desc(y_desc)
                .x_labels(5)
                .y_labels(5)
                .draw()
                .map_err(err)?;
            for l in lines {
                let color = COLORS[l.color % COLORS.len()];
                let style = color.stroke_width(if l.dashed { 1 } else { 2 });
                let s = chart
                    .draw_series(LineSeries::new(l.points.clone(), style))
                    .map_err(err)?;
                s.label(l.name.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
            }
            legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        }
        root.present().map_err(err)?;
        Ok(())
    })
}

/// Grouped bars with 95% CI whiskers: `values[group][series] = (mean, lo, hi)`.
pub fn grouped_bars(
    path: &Path,
    groups: &[String],
    series_names: &[&str],
    values: &[Vec<(f64, f64, f64)>],
    caption: &str,
) -> Result<()> {
    font();
    let w = (120 * groups.len().max(1) as u32 + 160).max(480);
    render(path, (w, 360), |root| {
        root.fill(&WHITE).map_err(err)?;
        let ng = groups.len().max(1);
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(44)
            .build_cartesian_2d(0f64..ng as f64, 0f64..1.05f64)
            .map_err(err)?;
        let labels = groups.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(ng * 2 + 1)
            .x_label_formatter(&move |x| {
                let i = x.floor() as usize;
                if (x - i as f64 - 0.5).abs() < 1e-6 && i < labels.len() {
                    labels[i].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("success rate")
            .y_labels(6)
            .draw()
            .map_err(err)?;
        let ns = series_names.len().max(1) as f64;
        let bw = 0.8 / ns;
        for (si, name) in series_names.iter().enumerate() {
            let color = COLORS[si % COLORS.len()];
            let mut rects = Vec::new();
            let mut whiskers = Vec::new();
            for (gi, row) in values.iter().enumerate() {
                let Some(&(m, lo, hi)) = row.get(si) else {
                    continue;
                };
                if !m.is_finite() {
                    continue;
                }
                let x0 = gi as f64 + 0.1 + si as f64 * bw;
                rects.push(Rectangle::new(
                    [(x0, 0.0), (x0 + bw * 0.9, m)],
                    color.filled(),
                ));
                if lo.is_finite() && hi.is_finite() {
                    let xc = x0 + bw * 0.45;
                    whiskers.push(PathElement::new(
                        vec![(xc, lo.max(0.0)), (xc, hi.min(1.05))],
                        BLACK.stroke_width(1),
                    ));
                }
            }
            chart
                .draw_series(rects)
                .map_err(err)?
                .label(*name)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled())
                });
            chart.draw_series(whiskers).map_err(err)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        root.present().map_err(err)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_and_normalisation() {
        let r = resample(&[0.0, 1.0, 2.0, 3.0], 2);
        assert_eq!(r, vec![0.5, 2.5]);
        let r = resample(&[f64::NAN, 1.0, f64::NAN, f64::NAN], 2);
        assert_eq!(r[0], 1.0);
        assert!(r[1].is_nan());
        let mut a = vec![1.0, 3.0];
        let mut b = vec![2.0, f64::NAN];
        min_max(&mut a, &mut b);
        assert_eq!(a, vec![0.0, 1.0]);
        assert_eq!(b[0], 0.5);
        let layout = EpisodeLayout::from_lengths(&[2, 4]).unwrap();
        let s = [0.0, 2.0, 1.0, 1.0, 3.0, 3.0];
        assert_eq!(mean_curve(&s, &layout, &[0, 1], 2), vec![0.5, 2.5]);
    }

    #[test]
    fn figures_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.png");
        detector_traces(
            &p,
            &[TracePanel {
                title: "knn".into(),
                success: vec![0.0, 0.2, f64::NAN],
                failed: vec![0.5, 1.0, 0.9],
            }],
            "caption",
        )
        .unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 1000);
        let p = dir.path().join("b.png");
        grouped_bars(
            &p,
            &["a".into(), "b".into()],
            &["x", "y"],
            &[
                vec![(0.5, 0.4, 0.6), (0.7, 0.6, 0.8)],
                vec![(0.1, f64::NAN, f64::NAN), (1.0, 1.0, 1.0)],
            ],
            "bars",
        )
        .unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 1000);
    }
}
