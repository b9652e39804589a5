//! A report's curves as a PNG: Recall@N per set on the left, the
//! precision/recall curve of the top-1 distance on the right.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::eval::Report;

static FONT: Once = Once::new();

/// Registers the embedded DejaVu Sans as plotters' "sans-serif" (once a
/// process), so that text renders without a system font library.
pub fn register_embedded_font() {
    FONT.call_once(|| {
        // Registering an embedded font cannot fail for a valid TTF; if it
        // did, text would be missing from the picture, nothing worse.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

fn plot_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

impl Report {
    /// Writes the Recall@N and precision/recall curves of every set to a
    /// PNG of `width x height` pixels.
    pub fn write_png(&self, path: &Path, width: u32, height: u32) -> Result<()> {
        register_embedded_font();
        let err = |e| plot_error(path, e);
        let root = BitMapBackend::new(path, (width.max(400), height.max(250))).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (left, right) = root.split_horizontally(width.max(400) / 2);
        let max_n = self
            .sets
            .iter()
            .map(|s| s.evaluation.recall.len())
            .max()
            .unwrap_or(1)
            .max(1);
        let mut recall = ChartBuilder::on(&left)
            .caption(format!("Recall@N, {}", self.title), ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(32)
            .y_label_area_size(44)
            .build_cartesian_2d(1f64..max_n as f64, 0f64..100f64)
            .map_err(err)?;
        recall
            .configure_mesh()
            .x_desc("N")
            .y_desc("recall (%)")
            .draw()
            .map_err(err)?;
        let mut pr = ChartBuilder::on(&right)
            .caption("precision / recall (top-1 distance)", ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(32)
            .y_label_area_size(44)
            .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
            .map_err(err)?;
        pr.configure_mesh()
            .x_desc("recall")
            .y_desc("precision")
            .draw()
            .map_err(err)?;
        for (k, set) in self.sets.iter().enumerate() {
            let colour = Palette99::pick(k).to_rgba();
            let e = &set.evaluation;
            recall
                .draw_series(LineSeries::new(
                    e.recall
                        .iter()
                        .enumerate()
                        .map(|(i, &r)| ((i + 1) as f64, r)),
                    colour.stroke_width(2),
                ))
                .map_err(err)?
                .label(set.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            pr.draw_series(LineSeries::new(
                e.pr_curve.iter().map(|&(_, p, r)| (r, p)),
                colour.stroke_width(2),
            ))
            .map_err(err)?
            .label(format!("{} (max F1 {:.2})", set.name, e.max_f1))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
            });
        }
        recall
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        pr.configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
        Ok(())
    }
}
