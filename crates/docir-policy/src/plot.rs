//! The learning curve: rolling training success (stochastic policy, the last 100 episodes)
//! and evaluation success (deterministic policy, held-out seeds) against env steps, like
//! the paper's Figs. 4–5. Axis labels need a TrueType font: DejaVu Sans is used when the
//! system has it, otherwise the curve is drawn without text.

use alloc::string::{String, ToString};
use alloc::vec::Vec;
use std::path::Path;

use plotters::prelude::*;

use crate::ppo::Metrics;
use crate::{PolicyError, Result};

const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers DejaVu Sans as plotters' `sans-serif` once; whether text can be drawn.
pub fn register_font() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                // The font must live as long as the program: leak the one copy.
                let bytes: &'static [u8] = Vec::leak(bytes);
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// One drawn series.
struct Curve {
    label: Option<String>,
    points: Vec<(f64, f64)>,
    colour: RGBColor,
    line: bool,
    dots: bool,
}

fn series(rows: &[Metrics], key: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| Some((r.get("global_step").copied()?, r.get(key).copied()?)))
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect()
}

/// Success rate (0..1) against env steps, with a legend where a font exists.
fn draw(curves: &[Curve], path: &Path, title: &str, y_desc: &str) -> Result<()> {
    let err = |e: &dyn core::fmt::Display| PolicyError::Plot {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let x_max = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    let text = register_font();
    let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if text {
        builder
            .caption(title, ("sans-serif", 22))
            .x_label_area_size(45)
            .y_label_area_size(55);
    }
    let mut chart = builder
        .build_cartesian_2d(0.0..x_max, 0.0..1.0f64)
        .map_err(|e| err(&e))?;
    let fmt_steps = |x: &f64| {
        if x_max >= 1e6 {
            alloc::format!("{:.1}M", x / 1e6)
        } else {
            alloc::format!("{:.0}k", x / 1e3)
        }
    };
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("env steps")
            .y_desc(y_desc)
            .x_label_formatter(&fmt_steps);
    } else {
        mesh.disable_x_mesh().x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| err(&e))?;
    for c in curves {
        let colour = c.colour;
        if c.line {
            let s = chart
                .draw_series(LineSeries::new(c.points.clone(), colour.stroke_width(2)))
                .map_err(|e| err(&e))?;
            if let (true, Some(l)) = (text, &c.label) {
                s.label(l.clone()).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            }
        }
        if c.dots {
            chart
                .draw_series(c.points.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(|e| err(&e))?;
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Draws `rows` (as read from `metrics.csv`, de-duplicated) into a PNG at `path`.
///
/// # Errors
/// [`PolicyError::Plot`] when drawing or writing fails.
pub fn plot_learning_curve(rows: &[Metrics], path: &Path, title: &str) -> Result<()> {
    let curves = [
        Curve {
            label: Some("train (rolling 100 episodes, stochastic)".into()),
            points: series(rows, "charts/success_rate"),
            colour: PALETTE[0],
            line: true,
            dots: false,
        },
        Curve {
            label: Some("eval (held-out seeds, deterministic)".into()),
            points: series(rows, "eval/success_rate"),
            colour: PALETTE[1],
            line: true,
            dots: true,
        },
    ];
    draw(&curves, path, title, "success rate")
}

/// One labelled run of [`plot_comparison`]: its metrics rows and the series' colour group.
#[derive(Debug, Clone)]
pub struct CurveRun<'a> {
    /// Legend label (e.g. `DOCIR seed 1`).
    pub label: String,
    /// Rows of its `metrics.csv`.
    pub rows: &'a [Metrics],
    /// Runs sharing a group (a method) share a colour.
    pub group: usize,
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(40, 90, 200),
    RGBColor(210, 60, 40),
    RGBColor(40, 150, 70),
    RGBColor(150, 60, 170),
    RGBColor(220, 140, 20),
    RGBColor(90, 90, 90),
];

/// Draws several runs' rolling training success (lines) and held-out evaluation success
/// (dots) against env steps into one PNG, one colour per group: the paper's method
/// comparison (Figs. 4–5).
///
/// # Errors
/// [`PolicyError::Plot`] when drawing or writing fails.
pub fn plot_comparison(runs: &[CurveRun<'_>], path: &Path, title: &str) -> Result<()> {
    let mut curves = Vec::new();
    for run in runs {
        let colour = PALETTE[run.group % PALETTE.len()];
        curves.push(Curve {
            label: Some(run.label.clone()),
            points: series(run.rows, "charts/success_rate"),
            colour,
            line: true,
            dots: false,
        });
        curves.push(Curve {
            label: None,
            points: series(run.rows, "eval/success_rate"),
            colour,
            line: false,
            dots: true,
        });
    }
    draw(
        &curves,
        path,
        title,
        "success (lines: train, rolling; dots: held-out eval)",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png() {
        let path =
            std::env::temp_dir().join(alloc::format!("docir-curve-{}.png", std::process::id()));
        let rows: Vec<Metrics> = (0..20)
            .map(|i| {
                let mut m = Metrics::new();
                m.insert("global_step".into(), f64::from(i) * 1000.0);
                m.insert("charts/success_rate".into(), f64::from(i) / 20.0);
                if i % 5 == 0 {
                    m.insert("eval/success_rate".into(), f64::from(i) / 25.0);
                }
                m
            })
            .collect();
        plot_learning_curve(&rows, &path, "test").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let runs = [0, 1].map(|g| CurveRun {
            label: alloc::format!("run {g}"),
            rows: &rows,
            group: g,
        });
        plot_comparison(&runs, &path, "compare").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        let _ = std::fs::remove_file(&path);
    }
}
