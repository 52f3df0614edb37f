//! Times the DINOv2 ViT-S/14 backbone forward (patch embedding, 12 blocks, final norm; random
//! weights) at 224² and 112², batch 1 and 2, on the CPU, as `scripts/bench_vit_torch.py` does
//! for PyTorch.
//!
//! ```text
//! RAYON_NUM_THREADS=2 cargo run --release -p docir-segment --example bench_vit -- [--secs 1.5] [--reps 3] [--sizes 224,112] [--reference]
//! ```
//!
//! Each shape: 3 warm-up calls, then `--reps` timed runs of `--secs` seconds each (calls
//! back to back); the figure is the median over the runs of each run's mean ms per call
//! (wall time; the CPU time of all threads per call beside it).
//! `--reference` also times candle's own ops (the implementation before the fused CPU
//! kernels) in the same process. Prints a table, and a JSON object as the last line.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use docir_segment::{weights, Result, SegmentError, Vit, VitConfig};

struct Args {
    secs: f64,
    reps: usize,
    sizes: Vec<usize>,
    reference: bool,
}

fn parse() -> Result<Args> {
    let mut a = Args {
        secs: 1.5,
        reps: 3,
        sizes: vec![224, 112],
        reference: false,
    };
    let mut it = std::env::args().skip(1);
    let bad = |m: String| SegmentError::InvalidConfig(m);
    while let Some(k) = it.next() {
        let mut val = || it.next().ok_or_else(|| bad(format!("{k} needs a value")));
        match k.as_str() {
            "--secs" => a.secs = val()?.parse().map_err(|e| bad(format!("--secs: {e}")))?,
            "--reps" => a.reps = val()?.parse().map_err(|e| bad(format!("--reps: {e}")))?,
            "--sizes" => {
                a.sizes = val()?
                    .split(',')
                    .map(|s| s.trim().parse().map_err(|e| bad(format!("--sizes: {e}"))))
                    .collect::<Result<_>>()?
            }
            "--reference" => a.reference = true,
            _ => return Err(bad(format!("unknown argument {k}"))),
        }
    }
    Ok(a)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// This process's user + system CPU time in seconds (Linux `/proc/self/stat`, 100 ticks a
/// second), `None` elsewhere.
fn cpu_secs() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which is in parentheses and may hold spaces).
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// Median over `reps` runs of each run's mean wall ms per call, and of its CPU ms per call
/// (all threads; on a loaded machine wall time includes waiting for a core, CPU time not).
fn time(vit: &Vit, x: &Tensor, secs: f64, reps: usize) -> Result<(f64, Option<f64>)> {
    let last = vit.depth() - 1;
    for _ in 0..3 {
        vit.features(x, &[last])?;
    }
    let mut runs = Vec::with_capacity(reps);
    let mut cpu = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let c0 = cpu_secs();
        let t = Instant::now();
        let mut n = 0usize;
        while n == 0 || t.elapsed().as_secs_f64() < secs {
            vit.features(x, &[last])?;
            n += 1;
        }
        runs.push(t.elapsed().as_secs_f64() * 1e3 / n as f64);
        if let (Some(a), Some(b)) = (c0, cpu_secs()) {
            cpu.push((b - a) * 1e3 / n as f64);
        }
    }
    let cpu = (cpu.len() == runs.len()).then(|| median(cpu));
    Ok((median(runs), cpu))
}

fn main() -> Result<()> {
    let a = parse()?;
    let dev = Device::Cpu;
    let cfg = VitConfig::vit_small_14();
    let params = weights::init_params(&weights::backbone_specs(&cfg), 0, &dev)?;
    let fused = Vit::new(&cfg, &params)?;
    let reference = Vit::new(&cfg, &params)?.with_fused_kernels(false);
    let threads = candle_core::utils::get_num_threads();
    let mut rows = Vec::new();
    println!("| input | batch | candle ms (fused) | CPU ms (fused) | candle ms (candle ops) |");
    println!("| --- | --- | --- | --- | --- |");
    for &s in &a.sizes {
        for b in [1usize, 2] {
            let x = Tensor::randn(0f32, 1f32, (b, 3, s, s), &dev)?.to_dtype(DType::F32)?;
            let (ms, cpu) = time(&fused, &x, a.secs, a.reps)?;
            let ms_ref = if a.reference {
                Some(time(&reference, &x, a.secs, a.reps)?.0)
            } else {
                None
            };
            let opt = |v: Option<f64>| v.map_or("-".to_string(), |r| format!("{r:.1}"));
            println!("| {s}² | {b} | {ms:.1} | {} | {} |", opt(cpu), opt(ms_ref));
            rows.push(serde_json::json!({
                "size": s,
                "batch": b,
                "ms_per_call": (ms * 10.0).round() / 10.0,
                "cpu_ms_per_call": cpu.map(|c| (c * 10.0).round() / 10.0),
                "ms_per_call_candle_ops": ms_ref.map(|r| (r * 10.0).round() / 10.0),
            }));
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "impl": "candle",
            "model": "vits14",
            "threads": threads,
            "secs": a.secs,
            "reps": a.reps,
            "results": rows,
        })
    );
    Ok(())
}
