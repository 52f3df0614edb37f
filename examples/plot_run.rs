//! Draws a real (or simulated) run from its per-step JSONL log (`sim_to_real --log`): the
//! measured TCP and the arm controller's target per axis, the envelope's verdicts (clamped
//! orange, refused red), the frames' age when the command was judged against the maximum
//! age, and the gripper.
//!
//! `cargo run --release --example plot_run -- --log runs/sim_to_real/run.jsonl --out run.png`

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use plotters::prelude::*;

#[derive(Parser, Debug)]
#[command(about = "Plot a deployment run from its JSONL log")]
struct Args {
    /// The run log.
    #[arg(long)]
    log: PathBuf,
    /// The PNG to write.
    #[arg(long, default_value = "run.png")]
    out: PathBuf,
    /// The envelope's maximum command age, ms (a line on the age panel).
    #[arg(long, default_value_t = 100.0)]
    max_age_ms: f64,
}

/// One logged line, the fields drawn.
#[derive(Debug, Default)]
struct Row {
    t_s: f64,
    tcp: Option<[f64; 3]>,
    target: Option<[f64; 3]>,
    verdict: String,
    age_ms: Option<f64>,
    gripper: Option<f64>,
    gripper_cmd: Option<f64>,
}

fn vec3(v: &serde_json::Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    Some([
        a.first()?.as_f64()?,
        a.get(1)?.as_f64()?,
        a.get(2)?.as_f64()?,
    ])
}

fn read(path: &PathBuf) -> Result<Vec<Row>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut rows = Vec::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v: serde_json::Value = serde_json::from_str(line)
            .with_context(|| format!("{}:{}: not a JSON object", path.display(), i + 1))?;
        rows.push(Row {
            t_s: v["t_ms"].as_f64().unwrap_or(0.0) * 1e-3,
            tcp: vec3(&v["tcp_m"]),
            target: vec3(&v["target_m"]),
            verdict: v["verdict"].as_str().unwrap_or("none").to_string(),
            age_ms: v["capture_age_ms"].as_f64(),
            gripper: v["gripper"].get(0).and_then(|g| g.as_f64()),
            gripper_cmd: v["gripper_cmd"].as_f64(),
        });
    }
    anyhow::ensure!(!rows.is_empty(), "{}: no lines", path.display());
    Ok(rows)
}

type Series = Vec<(f64, f64)>;

fn series(rows: &[Row], f: impl Fn(&Row) -> Option<f64>) -> Series {
    rows.iter()
        .filter_map(|r| f(r).map(|y| (r.t_s, y)))
        .collect()
}

fn range(all: &[&Series], pad: f64) -> (f64, f64) {
    let (lo, hi) = all
        .iter()
        .flat_map(|s| s.iter().map(|p| p.1))
        .fold((f64::MAX, f64::MIN), |(a, b), y| (a.min(y), b.max(y)));
    if lo > hi {
        (0.0, 1.0)
    } else {
        (lo - pad, hi + pad)
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    let rows = read(&args.log)?;
    let text = docir::policy::plot::register_font();
    let t_max = rows.iter().map(|r| r.t_s).fold(0.1, f64::max);
    let root = BitMapBackend::new(&args.out, (1000, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((5, 1));
    let axis_names = ["x", "y", "z"];
    for (axis, area) in panels.iter().take(3).enumerate() {
        let measured = series(&rows, |r| r.tcp.map(|p| p[axis]));
        let target = series(&rows, |r| r.target.map(|p| p[axis]));
        let (lo, hi) = range(&[&measured, &target], 0.01);
        let mut b = ChartBuilder::on(area);
        b.margin(8).x_label_area_size(if text { 20 } else { 0 });
        b.y_label_area_size(if text { 60 } else { 0 });
        if text {
            b.caption(
                format!("TCP {} (m): measured, target", axis_names[axis]),
                ("sans-serif", 16),
            );
        }
        let mut c = b.build_cartesian_2d(0.0..t_max, lo..hi)?;
        if text {
            c.configure_mesh().max_light_lines(2).draw()?;
        }
        c.draw_series(LineSeries::new(measured.clone(), BLUE.stroke_width(2)))?;
        c.draw_series(LineSeries::new(target, GREEN.mix(0.8)))?;
        for (verdict, colour) in [("clamped", RGBColor(240, 150, 0)), ("refused", RED)] {
            let marks = rows
                .iter()
                .filter(|r| r.verdict == verdict)
                .filter_map(|r| r.tcp.map(|p| (r.t_s, p[axis])));
            c.draw_series(marks.map(|p| Circle::new(p, 3, colour.filled())))?;
        }
    }
    let ages = series(&rows, |r| r.age_ms);
    let (_, hi) = range(&[&ages], 5.0);
    let mut b = ChartBuilder::on(&panels[3]);
    b.margin(8).x_label_area_size(if text { 20 } else { 0 });
    b.y_label_area_size(if text { 60 } else { 0 });
    if text {
        b.caption(
            "capture age at the command (ms), maximum dashed",
            ("sans-serif", 16),
        );
    }
    let mut c = b.build_cartesian_2d(0.0..t_max, 0.0..hi.max(args.max_age_ms * 1.1))?;
    if text {
        c.configure_mesh().max_light_lines(2).draw()?;
    }
    c.draw_series(ages.iter().map(|p| Circle::new(*p, 2, BLUE.filled())))?;
    c.draw_series(DashedLineSeries::new(
        [(0.0, args.max_age_ms), (t_max, args.max_age_ms)],
        6,
        4,
        RED.into(),
    ))?;
    let grip = series(&rows, |r| r.gripper);
    let cmd = series(&rows, |r| r.gripper_cmd.map(|g| (g + 1.0) / 2.0));
    let mut b = ChartBuilder::on(&panels[4]);
    b.margin(8).x_label_area_size(if text { 20 } else { 0 });
    b.y_label_area_size(if text { 60 } else { 0 });
    if text {
        b.caption(
            "gripper: closure (line), command (dots), time (s)",
            ("sans-serif", 16),
        );
    }
    let mut c = b.build_cartesian_2d(0.0..t_max, -0.05..1.05)?;
    if text {
        c.configure_mesh().max_light_lines(2).draw()?;
    }
    c.draw_series(LineSeries::new(grip, BLUE.stroke_width(2)))?;
    c.draw_series(cmd.iter().map(|p| Circle::new(*p, 2, BLACK.filled())))?;
    root.present()?;
    let counts = |v: &str| rows.iter().filter(|r| r.verdict == v).count();
    println!(
        "{{\"lines\": {}, \"pass\": {}, \"clamped\": {}, \"refused\": {}, \"out\": {:?}}}",
        rows.len(),
        counts("pass"),
        counts("clamped"),
        counts("refused"),
        args.out.display().to_string()
    );
    Ok(())
}
