//! The paper's experiment grid: `grid run` (a local pool), `grid slurm` (sbatch arrays), and
//! `grid status` / `grid collect` on the run directories either leaves.
//!
//! ```text
//! cargo run --release --example grid -- run --spec grids/smoke.toml --workers 2
//! cargo run --release --example grid -- slurm --spec grids/table1.toml [--submit]
//! cargo run --release --example grid -- status --spec grids/table1.toml
//! cargo run --release --example grid -- collect --spec grids/table1.toml
//! cargo run --release --example grid -- ood --spec grids/table1.toml --cell pick-varying-3c2p
//! ```

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use docir::grid::exec::{run_job, JobOutcome};
use docir::grid::pool::{run_pool, BUSY_EXIT};
use docir::grid::{
    results_csv, results_markdown, run_state, slurm_scripts, GridSpec, RunState, Stage,
};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser, Debug)]
#[command(about = "Run the paper's experiment grid on this machine or on Slurm")]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run every job with a local pool of workers (resumable: run it again after a stop).
    Run {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
        /// Jobs at a time (each uses the spec's `threads`).
        #[arg(long, default_value_t = 1)]
        workers: usize,
    },
    /// Run one job (what a pool worker or a Slurm array task does).
    Job {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
        /// pick | bank | place
        #[arg(long)]
        stage: String,
        /// Index of the job in its stage (`$SLURM_ARRAY_TASK_ID`).
        #[arg(long)]
        index: usize,
        /// cpu | cuda | cuda:N
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Write one sbatch script per stage (arrays, dependencies), and submit them.
    Slurm {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
        /// Where the scripts go (default: OUT/slurm).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Submit with sbatch, each stage `--dependency=afterok` on the one before.
        #[arg(long)]
        submit: bool,
    },
    /// Show where every run stands.
    Status {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
    },
    /// Write the results table (CSV and markdown) of the finished runs.
    Collect {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
        /// Output folder (default: the spec's `results`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace a table that lists more finished runs than are found now (by default that
        /// is refused: the missing runs' results would be lost).
        #[arg(long)]
        allow_fewer: bool,
    },
    /// The paper's Table 2: a cell's finished runs on the test episodes in distribution, with
    /// unseen colours and with distracting obstacles (`<out>/table2.{csv,md}`).
    Ood {
        /// The grid spec (TOML).
        #[arg(long)]
        spec: PathBuf,
        /// The cell, e.g. pick-varying-3c2p (the paper's).
        #[arg(long, default_value = "pick-varying-3c2p")]
        cell: String,
        /// The method.
        #[arg(long, default_value = "docir")]
        method: String,
        /// Test episodes per run and variant.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Output folder (default: the spec's `results`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> Result<()> {
    // Large tensors are made afresh every step: keep them in the heap (see its docs).
    docir_policy::tune_allocator();
    docir_policy::candle_ops_inline();
    match Args::parse().cmd {
        Cmd::Run { spec, workers } => run(&spec, workers),
        Cmd::Job {
            spec,
            stage,
            index,
            device,
        } => job(&spec, &stage, index, &device),
        Cmd::Slurm { spec, dir, submit } => slurm(&spec, dir, submit),
        Cmd::Status { spec } => status(&spec),
        Cmd::Collect {
            spec,
            out,
            allow_fewer,
        } => collect(&spec, out, allow_fewer),
        Cmd::Ood {
            spec,
            cell,
            method,
            episodes,
            out,
        } => ood(&spec, &cell, &method, episodes, out),
    }
}

fn run(spec_path: &Path, workers: usize) -> Result<()> {
    let spec = GridSpec::load(spec_path)?;
    let exe = std::env::current_exe().context("finding this program")?;
    let bar = if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        ProgressBar::new(spec.jobs().len() as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} jobs  {msg}",
    )?);
    // Started with nohup or under a scheduler there is no terminal to draw a bar on: a plain
    // line when a job finishes and every five minutes instead.
    let plain = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let total = spec.jobs().len();
    let t0 = std::time::Instant::now();
    let mut last_line: Option<(usize, std::time::Instant)> = None;
    let report = run_pool(&spec, spec_path, &exe, workers, &mut |p| {
        bar.set_position(p.done as u64);
        let eta = p
            .eta_s
            .map(|s| format!(", ETA {:.1} h", s / 3600.0))
            .unwrap_or_default();
        let msg = format!(
            "{} running, {:.0} env steps/s{eta}",
            p.running, p.env_steps_per_s
        );
        if plain {
            let due = last_line.is_none_or(|(done, at)| {
                done != p.done || at.elapsed() >= core::time::Duration::from_secs(300)
            });
            if due {
                eprintln!(
                    "[{:.0} min] {}/{total} jobs done, {msg}",
                    t0.elapsed().as_secs_f64() / 60.0,
                    p.done
                );
                last_line = Some((p.done, std::time::Instant::now()));
            }
        } else {
            bar.set_message(msg);
        }
    })?;
    bar.finish();
    println!(
        "{} jobs done, {} failed, {} blocked by a failed dependency",
        report.done,
        report.failed.len(),
        report.blocked
    );
    for (job, log) in &report.failed {
        println!("  failed: {job} (log {})", log.display());
    }
    println!(
        "{{\"done\": {}, \"failed\": {}, \"blocked\": {}}}",
        report.done,
        report.failed.len(),
        report.blocked
    );
    if !report.failed.is_empty() {
        bail!("{} jobs failed", report.failed.len());
    }
    Ok(())
}

fn job(spec_path: &Path, stage: &str, index: usize, device: &str) -> Result<()> {
    let spec = GridSpec::load(spec_path)?;
    let job = spec.job(Stage::parse(stage)?, index)?;
    let device = docir::policy::device(device)?;
    let outcome = run_job(&spec, &job, &device, &mut |line| println!("{line}"))?;
    match outcome {
        JobOutcome::AlreadyDone => println!("{job}: already done"),
        JobOutcome::Finished => {}
        JobOutcome::Busy => {
            println!("{job}: another process works in this run; leaving it");
            std::process::exit(BUSY_EXIT);
        }
    }
    Ok(())
}

fn slurm(spec_path: &Path, dir: Option<PathBuf>, submit: bool) -> Result<()> {
    let spec = GridSpec::load(spec_path)?;
    let exe = std::env::current_exe()?;
    let spec_abs = std::fs::canonicalize(spec_path)?;
    let dir = dir.unwrap_or_else(|| spec.out.join("slurm"));
    std::fs::create_dir_all(&dir)?;
    std::fs::create_dir_all(spec.out.join("slurm"))?;
    let mut previous: Option<String> = None;
    for (stage, script) in slurm_scripts(&spec, &exe, &spec_abs) {
        let path = dir.join(format!("{}-{}.sbatch", spec.name, stage.name()));
        std::fs::write(&path, &script)?;
        println!(
            "wrote {} ({} array tasks)",
            path.display(),
            spec.stage_jobs(stage).len()
        );
        if submit {
            let mut cmd = std::process::Command::new("sbatch");
            cmd.arg("--parsable");
            if let Some(id) = &previous {
                cmd.arg(format!("--dependency=afterok:{id}"));
            }
            let out = cmd.arg(&path).output().context("running sbatch")?;
            if !out.status.success() {
                bail!(
                    "sbatch {}: {}",
                    path.display(),
                    String::from_utf8_lossy(&out.stderr).trim()
                );
            }
            let id = String::from_utf8_lossy(&out.stdout)
                .trim()
                .split(';')
                .next()
                .unwrap_or_default()
                .to_string();
            println!("submitted {} as job {id}", stage.name());
            previous = Some(id);
        }
    }
    Ok(())
}

fn status(spec_path: &Path) -> Result<()> {
    use std::io::Write;
    let spec = GridSpec::load(spec_path)?;
    let mut out = std::io::stdout().lock();
    // `grid status | head` closes the pipe early: stop quietly rather than panic in println!.
    let mut line = |text: String| match writeln!(out, "{text}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
        r => r,
    };
    let (mut done, mut partial, mut pending) = (0, 0, 0);
    for k in spec.runs() {
        let s = run_state(&spec, &k);
        let text = match &s {
            RunState::Done(r) => {
                done += 1;
                format!(
                    "done     success {:.2} (best at {})",
                    r.success, r.best_step
                )
            }
            RunState::Partial(step) => {
                partial += 1;
                format!("partial  {step} / {} env steps", spec.budget_of(&k))
            }
            RunState::Pending => {
                pending += 1;
                "pending".to_string()
            }
        };
        line(format!("{:<40} {text}", k.to_string()))?;
    }
    for j in spec.stage_jobs(Stage::Bank) {
        line(format!(
            "{:<40} {}",
            j.to_string(),
            if spec.is_done(&j) { "done" } else { "pending" }
        ))?;
    }
    line(format!(
        "{{\"done\": {done}, \"partial\": {partial}, \"pending\": {pending}}}"
    ))?;
    Ok(())
}

fn collect(spec_path: &Path, out: Option<PathBuf>, allow_fewer: bool) -> Result<()> {
    let spec = GridSpec::load(spec_path)?;
    let out = out.unwrap_or_else(|| spec.results.clone());
    std::fs::create_dir_all(&out)?;
    let (csv, rows) = results_csv(&spec);
    let csv_path = out.join(format!("{}.csv", spec.name));
    if !allow_fewer {
        docir::grid::check_not_fewer(&csv_path, rows)?;
    }
    std::fs::write(&csv_path, csv)?;
    let md_path = out.join(format!("{}.md", spec.name));
    std::fs::write(&md_path, results_markdown(&spec))?;
    let (archived, banks) = docir::grid::archive(&spec)?;
    let pngs = docir::grid::curves(&spec, &out.join(&spec.name).join("curves"))?;
    println!("{} learning-curve figures", pngs.len());
    println!(
        "{rows} finished runs of {} → {}, {}; {archived} results and {banks} banks archived in {} \
         (commit them: a fresh checkout's `grid run` restores them)",
        spec.runs().len(),
        csv_path.display(),
        md_path.display(),
        docir::grid::archive_dir(&spec).display()
    );
    println!(
        "{{\"rows\": {rows}, \"runs\": {}, \"csv\": {:?}}}",
        spec.runs().len(),
        csv_path.display().to_string()
    );
    Ok(())
}

fn ood(
    spec_path: &Path,
    cell: &str,
    method: &str,
    episodes: usize,
    out: Option<PathBuf>,
) -> Result<()> {
    use docir::grid::ood::{ood_csv, ood_markdown, ood_rows};
    let spec = GridSpec::load(spec_path)?;
    let cell = docir::grid::Cell::parse(cell)?;
    let method: docir_policy::obs::Method = method
        .parse()
        .map_err(|e| anyhow::anyhow!("--method {method:?}: {e}"))?;
    let out = out.unwrap_or_else(|| spec.results.clone());
    std::fs::create_dir_all(&out)?;
    let rows = ood_rows(
        &spec,
        cell,
        method,
        episodes,
        &candle_core::Device::Cpu,
        &mut |l| println!("{l}"),
    )?;
    let (csv, md) = (out.join("table2.csv"), out.join("table2.md"));
    std::fs::write(&csv, ood_csv(&rows))?;
    std::fs::write(&md, ood_markdown(&rows))?;
    println!("{} rows -> {}, {}", rows.len(), csv.display(), md.display());
    println!(
        "{{\"rows\": {}, \"csv\": {:?}}}",
        rows.len(),
        csv.display().to_string()
    );
    Ok(())
}
