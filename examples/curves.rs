//! Several training runs' learning curves in one PNG (the paper's method comparison):
//! rolling training success as lines, held-out evaluation success as dots, one colour per
//! label.
//!
//! ```sh
//! cargo run --release --example curves -- --out docs/img/methods.png \
//!   DOCIR=runs/docir-probe OCR=runs/ocr-2c1p-s1 OCR=runs/ocr-2c1p-s2 Flat=runs/flat-2c1p-s1
//! ```

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use docir::policy::metrics::{dedup_resumed, read_metrics};
use docir::policy::plot::{plot_comparison, CurveRun};

#[derive(Parser, Debug)]
#[command(about = "Plot several runs' learning curves into one PNG")]
struct Args {
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Title (default: the task, target and scene of the first run, from its run.json).
    #[arg(long)]
    title: Option<String>,
    /// `LABEL=RUN_DIR` (the folder holding metrics.csv); runs with one label share a colour.
    #[arg(required = true)]
    runs: Vec<String>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let mut labels: Vec<String> = Vec::new();
    let mut loaded = Vec::new();
    for spec in &args.runs {
        let Some((label, dir)) = spec.split_once('=') else {
            bail!("`{spec}`: expected LABEL=RUN_DIR");
        };
        let path = PathBuf::from(dir).join("metrics.csv");
        let rows = read_metrics(&path).with_context(|| format!("reading {}", path.display()))?;
        let group = match labels.iter().position(|l| l == label) {
            Some(g) => g,
            None => {
                labels.push(label.to_string());
                labels.len() - 1
            }
        };
        let name = PathBuf::from(dir)
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        loaded.push((format!("{label} ({name})"), dedup_resumed(&rows), group));
    }
    let runs: Vec<CurveRun<'_>> = loaded
        .iter()
        .map(|(label, rows, group)| CurveRun {
            label: label.clone(),
            rows,
            group: *group,
        })
        .collect();
    let title = match args.title {
        Some(t) => t,
        None => default_title(&args.runs[0]),
    };
    plot_comparison(&runs, &args.out, &title)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

/// "Pick, varying target, (3 cubes, 2 plates), 64²" from the run.json of `LABEL=RUN_DIR`,
/// or a generic title when that file does not say.
fn default_title(spec: &str) -> String {
    let generic = "Learning curves".to_string();
    let Some((_, dir)) = spec.split_once('=') else {
        return generic;
    };
    let Ok(text) = std::fs::read_to_string(PathBuf::from(dir).join("run.json")) else {
        return generic;
    };
    let Ok(run) = serde_json::from_str::<serde_json::Value>(&text) else {
        return generic;
    };
    let env = &run["env"];
    let (Some(task), Some(target), Some(cubes), Some(plates), Some(w), Some(h)) = (
        env["task"].as_str(),
        env["target"].as_str(),
        env["cubes"].as_u64(),
        env["plates"].as_u64(),
        env["width"].as_u64(),
        env["height"].as_u64(),
    ) else {
        return generic;
    };
    let mut task = task.to_string();
    if let Some(first) = task.get_mut(..1) {
        first.make_ascii_uppercase();
    }
    let plural = |n: u64, one: &str| {
        if n == 1 {
            format!("{n} {one}")
        } else {
            format!("{n} {one}s")
        }
    };
    let size = if w == h {
        format!("{w}²")
    } else {
        format!("{w}×{h}")
    };
    format!(
        "{task}, {target} target, ({}, {}), {size}",
        plural(cubes, "cube"),
        plural(plates, "plate")
    )
}
