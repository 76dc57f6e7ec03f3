//! PNG plots (plotters, bitmap backend; no fonts, so the axes' ranges and
//! the legend are written under each plot in `results.md`; D32).

use crate::{write_file, ExperimentError, Result};
use plotters::prelude::*;
use std::path::Path;

/// Width and height of a plot, pixels.
pub const SIZE: (u32, u32) = (640, 400);

/// One curve: per x its mean and the min–max band over seeds.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Colour.
    pub color: (u8, u8, u8),
    /// (x, mean, min, max), x ascending.
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// The colours of the curves and bars: ours blue, the comparison orange.
pub const COLORS: [(u8, u8, u8); 3] = [(31, 119, 180), (255, 127, 14), (44, 160, 44)];

/// The (x, y) ranges a set of series spans (y padded, 0 included).
pub fn ranges(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let pts = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (0.0f64, 1.0f64, 0.0f64, 0.0f64);
    for &(x, _, lo, hi) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(lo);
        y1 = y1.max(hi);
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    ((x0, x1), (y0 - pad, y1 + pad))
}

fn plot_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> ExperimentError + '_ {
    move |e| ExperimentError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Encodes an RGB buffer as PNG and writes it atomically.
fn save_rgb(path: &Path, rgb: &[u8], (w, h): (u32, u32)) -> Result<()> {
    let err = plot_err(path);
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().map_err(|e| err(&e))?;
        writer.write_image_data(rgb).map_err(|e| err(&e))?;
    }
    write_file(path, &bytes)
}

/// Learning curves: each series' mean as a line over its min–max band.
pub fn curves_png(path: &Path, series: &[Series]) -> Result<()> {
    let err = plot_err(path);
    let (w, h) = SIZE;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let ((x0, x1), (y0, y1)) = ranges(series);
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .margin(20)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_labels(6)
            .y_labels(6)
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(|e| err(&e))?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x0, 0.0), (x1, 0.0)],
                RGBColor(120, 120, 120),
            )))
            .map_err(|e| err(&e))?;
        for s in series {
            let c = RGBColor(s.color.0, s.color.1, s.color.2);
            let mut band: Vec<(f64, f64)> = s.points.iter().map(|p| (p.0, p.3)).collect();
            band.extend(s.points.iter().rev().map(|p| (p.0, p.2)));
            if band.len() >= 3 {
                chart
                    .draw_series(std::iter::once(Polygon::new(band, c.mix(0.2).filled())))
                    .map_err(|e| err(&e))?;
            }
            chart
                .draw_series(LineSeries::new(
                    s.points.iter().map(|p| (p.0, p.1)),
                    c.stroke_width(2),
                ))
                .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    save_rgb(path, &rgb, SIZE)
}

/// Grouped bars: one group per label, one bar per value (colours in
/// [`COLORS`] order); `None` leaves a gap.
pub fn bars_png(path: &Path, groups: &[(String, Vec<Option<f64>>)]) -> Result<(f64, f64)> {
    let err = plot_err(path);
    let (w, h) = SIZE;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let vals = groups.iter().flat_map(|g| g.1.iter().flatten().copied());
    let (mut y0, mut y1) = (0.0f64, 0.0f64);
    for v in vals {
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let n = groups.len().max(1) as f64;
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .margin(20)
            .build_cartesian_2d(0.0..n, y0..y1)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_labels(6)
            .light_line_style(RGBColor(235, 235, 235))
            .bold_line_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(|e| err(&e))?;
        for (g, (_, values)) in groups.iter().enumerate() {
            let k = values.len().max(1) as f64;
            let width = 0.8 / k;
            for (i, v) in values.iter().enumerate() {
                let Some(v) = *v else { continue };
                let (r, gr, b) = COLORS[i % COLORS.len()];
                let left = g as f64 + 0.1 + i as f64 * width;
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(left, 0.0), (left + width * 0.9, v)],
                        RGBColor(r, gr, b).filled(),
                    )))
                    .map_err(|e| err(&e))?;
            }
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(0.0, 0.0), (n, 0.0)],
                BLACK,
            )))
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    save_rgb(path, &rgb, SIZE)?;
    Ok((y0, y1))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
        let d = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut r = d.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        (info.width, info.height, buf)
    }

    #[test]
    fn a_curve_plot_draws_each_series_colour_and_is_the_same_twice() {
        let dir = std::env::temp_dir().join(format!("preco-exp-plot-{}", std::process::id()));
        let s = vec![
            Series {
                label: "FT".into(),
                color: COLORS[0],
                points: vec![(0.0, 1.0, 0.5, 1.5), (10.0, 3.0, 2.0, 4.0)],
            },
            Series {
                label: "Scratch".into(),
                color: COLORS[1],
                points: vec![(0.0, 0.0, 0.0, 0.0), (10.0, 1.0, -1.0, 2.0)],
            },
        ];
        let (a, b) = (dir.join("a.png"), dir.join("b.png"));
        curves_png(&a, &s).unwrap();
        curves_png(&b, &s).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let (w, h, px) = decode(&a);
        assert_eq!((w, h), SIZE);
        let has = |c: (u8, u8, u8)| px.chunks(3).any(|p| p == [c.0, c.1, c.2]);
        assert!(has(COLORS[0]) && has(COLORS[1]));
        let (y0, y1) = bars_png(
            &dir.join("bars.png"),
            &[
                ("T".into(), vec![Some(2.0), Some(-1.0)]),
                ("U".into(), vec![None, Some(0.5)]),
            ],
        )
        .unwrap();
        assert!(y0 < -1.0 && y1 > 2.0);
        let (_, _, px) = decode(&dir.join("bars.png"));
        assert!(px
            .chunks(3)
            .any(|p| p == [COLORS[1].0, COLORS[1].1, COLORS[1].2]));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
