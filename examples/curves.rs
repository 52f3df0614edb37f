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
    /// Title.
    #[arg(long, default_value = "Pick, varying target, (2 cubes, 1 plate), 64²")]
    title: String,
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
    plot_comparison(&runs, &args.out, &args.title)?;
    println!("wrote {}", args.out.display());
    Ok(())
}
