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
//!
//! ```text
//! RAYON_NUM_THREADS=1 cargo run --release -p docir-segment --example bench_vit -- --both-views [--steps 400] [--frame 64]
//! ```
//!
//! `--both-views` instead times the segmenter part of a deploy-loop step: both views (base
//! and wrist, `--frame`² RGB each, the simulator cameras' 64² by default) segmented to ids
//! at the frame size, with ViT-S/14 + the decoder at 112² and, for comparison, the small
//! deploy segmenter at 64² (random weights: latency does not depend on them). As
//! `LearnedMasks` does them: a segmenter per view on two threads side by side
//! (`per_view_threads`, the deploy default; with `RAYON_NUM_THREADS=1` each view gets one
//! candle thread), one segmenter for both views, a view per thread (`one_model_view_threads`,
//! the paper's setup), and one segmenter with both views in one batch (`batched`, what
//! `--serial-segmentation` does with one model; its backbone and its logits alone beside it,
//! to split the time). 5 warm-up steps, then `--steps` timed ones; p50 / p99 / max wall ms
//! per step and the mean CPU ms of all threads per step (on a loaded machine wall time
//! includes waiting for a core), and a JSON object as the last line.
//!
//! `--backward N` instead times a fine-tuning step's backbone part as `segment finetune
//! --train last:N` runs it: the first blocks once, without gradient (their output is
//! cached in training), then per step the last N blocks and the final norm forward with
//! their parameters as variables, a loss (mean square of the normalised tokens) and its
//! backward; batch `--train-batch` (8), at each `--sizes`; as `scripts/bench_vit_torch.py
//! --backward N` does in PyTorch. With `--reference` the same step through a graph node per
//! layer (`Vit::with_block_training_op(false)`, the same values) is timed too, the two
//! alternated rep by rep; with `--bf16` the step with the trained blocks' products in bf16
//! (`Vit::set_bf16_training`, mixed precision; as `bench_vit_torch.py --backward N --bf16`
//! under `torch.autocast`), alternated the same way. `--shards K` (1) splits the batch into K
//! shards, each forward and backward on its own thread ([`docir_segment::Shards`], what
//! `segment finetune --shards` does): the gradients are the batch's.
//!
//! `--bf16` adds, in both modes, ViT-S/14 with its block products in bf16 on AMX tiles or
//! with AVX-512 BF16 (`Segmenter::set_bf16_products`; only where the CPU has either; the
//! JSON's `bf16_kernel` says which): the forward table gets
//! its ms per call, and `--both-views` a `vits14_bf16` segmenter and the share of pixels whose
//! id equals the f32 segmenter's on the same frames (random weights: near-tied logits make
//! this a lower bound for a trained model). `--only NAME` times one of the segmenters
//! (`vits14`, `vits14_bf16`, `small`), e.g. under a profiler.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use docir_segment::{
    flatten_block_params, weights, ClassKind, ClassList, Result, SegmentError, Segmenter,
    SegmenterConfig, Shards, Vit, VitConfig,
};

struct Args {
    secs: f64,
    reps: usize,
    sizes: Vec<usize>,
    reference: bool,
    shards: usize,
    both_views: bool,
    steps: usize,
    frame: usize,
    bf16: bool,
    backward: usize,
    train_batch: usize,
    only: Option<String>,
}

fn parse() -> Result<Args> {
    let mut a = Args {
        secs: 1.5,
        reps: 3,
        sizes: vec![224, 112],
        reference: false,
        shards: 1,
        both_views: false,
        steps: 400,
        frame: 64,
        bf16: false,
        backward: 0,
        train_batch: 8,
        only: None,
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
            "--shards" => a.shards = val()?.parse().map_err(|e| bad(format!("--shards: {e}")))?,
            "--both-views" => a.both_views = true,
            "--bf16" => a.bf16 = true,
            "--backward" => {
                a.backward = val()?
                    .parse()
                    .map_err(|e| bad(format!("--backward: {e}")))?
            }
            "--train-batch" => {
                a.train_batch = val()?
                    .parse()
                    .map_err(|e| bad(format!("--train-batch: {e}")))?
            }
            "--steps" => a.steps = val()?.parse().map_err(|e| bad(format!("--steps: {e}")))?,
            "--frame" => a.frame = val()?.parse().map_err(|e| bad(format!("--frame: {e}")))?,
            "--only" => a.only = Some(val()?),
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

/// The `q`-quantile (nearest rank) of `v`, sorted in place.
fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n => v[((q * n as f64).ceil() as usize).clamp(1, n) - 1],
    }
}

fn round2(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Per-step wall ms of `steps` calls of `step` after 5 warm-up calls.
fn step_times(steps: usize, step: &dyn Fn() -> Result<()>) -> Result<Vec<f64>> {
    for _ in 0..5 {
        step()?;
    }
    (0..steps.max(1))
        .map(|_| {
            let t = Instant::now();
            step()?;
            Ok(t.elapsed().as_secs_f64() * 1e3)
        })
        .collect()
}

fn both_views(a: &Args) -> Result<()> {
    let dev = Device::Cpu;
    // The committed deploy segmenters' 11 classes: the decoder's width depends on them.
    let objects = [
        "cube_red",
        "cube_green",
        "cube_blue",
        "cube_yellow",
        "cube_magenta",
        "plate_white",
        "plate_orange",
        "plate_cyan",
        "plate_purple",
    ];
    let classes = ClassList::new(
        [
            ("background", ClassKind::Background),
            ("robot", ClassKind::Robot),
        ]
        .into_iter()
        .chain(objects.map(|n| (n, ClassKind::Object)))
        .map(|(n, k)| (n.to_string(), k, [0, 0, 0])),
    )?;
    let mut vits = SegmenterConfig::vit_small_14(classes.clone());
    vits.input_width = 112;
    vits.input_height = 112;
    let small = SegmenterConfig::deploy_small(classes);
    let f = a.frame;
    let base_rgb: Vec<u8> = (0..f * f * 3).map(|i| (i * 31 % 251) as u8).collect();
    let wrist_rgb: Vec<u8> = (0..f * f * 3).map(|i| (i * 17 % 241) as u8).collect();
    let threads = candle_core::utils::get_num_threads();
    let mut rows = Vec::new();
    println!("| segmenter | input | views | p50 ms | p99 ms | max ms | CPU ms / step |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let amx = a.bf16 && Vit::bf16_available();
    if a.bf16 && !amx {
        eprintln!(
            "--bf16: this CPU has neither AMX-BF16 (granted by the OS) nor AVX-512 BF16: skipped"
        );
    }
    let mut variants = vec![("vits14", vits.clone(), false)];
    if amx {
        variants.push(("vits14_bf16", vits, true));
    }
    variants.push(("small", small, false));
    if let Some(only) = &a.only {
        variants.retain(|v| v.0 == only);
        if variants.is_empty() {
            return Err(SegmentError::InvalidConfig(format!(
                "--only {only}: not one of vits14, vits14_bf16 (with --bf16), small"
            )));
        }
    }
    let mut agreement = None;
    for (name, cfg, bf16) in variants {
        let mut base = Segmenter::random(cfg.clone(), 0, &dev)?;
        let mut wrist = Segmenter::random(cfg.clone(), 1, &dev)?;
        if bf16 {
            base.set_bf16_products(true);
            wrist.set_bf16_products(true);
            // The same random weights (seeds 0 and 1) in f32: how many ids move.
            let f32_base = Segmenter::random(cfg.clone(), 0, &dev)?;
            let f32_wrist = Segmenter::random(cfg.clone(), 1, &dev)?;
            let (mut same, mut all) = (0usize, 0usize);
            for (s32, s16, rgb) in [
                (&f32_base, &base, &base_rgb),
                (&f32_wrist, &wrist, &wrist_rgb),
            ] {
                let (x, y) = (s32.segment(rgb, f, f)?, s16.segment(rgb, f, f)?);
                same += x.ids.iter().zip(&y.ids).filter(|(a, b)| a == b).count();
                all += x.ids.len();
            }
            agreement = Some(same as f64 / all.max(1) as f64);
        }
        let (base, wrist) = (&base, &wrist);
        // A view per thread, as `LearnedMasks` runs them: with a model per view, or with one
        // model for both (the paper's setup).
        let view_per_thread = |bm: &Segmenter, wm: &Segmenter| -> Result<()> {
            let (b, w) = std::thread::scope(|s| {
                let h = s.spawn(|| wm.segment(&wrist_rgb, f, f));
                (bm.segment(&base_rgb, f, f), h.join())
            });
            let w = w.map_err(|_| SegmentError::InvalidConfig("wrist thread panicked".into()))?;
            b?;
            w?;
            Ok(())
        };
        let per_view = || view_per_thread(base, wrist);
        let shared = || view_per_thread(base, base);
        let batched = || -> Result<()> {
            base.segment_batch(&[(&base_rgb, f, f), (&wrist_rgb, f, f)])?;
            Ok(())
        };
        let x = Tensor::cat(
            &[
                &base.preprocess(&base_rgb, f, f)?,
                &wrist.preprocess(&wrist_rgb, f, f)?,
            ],
            0,
        )?;
        // The parts of `batched`: the backbone alone, and backbone + decoder to logits.
        let backbone = || -> Result<()> {
            base.features(&x)?;
            Ok(())
        };
        let logits = || -> Result<()> {
            base.logits(&x)?;
            Ok(())
        };
        let modes: [(&str, &dyn Fn() -> Result<()>); 5] = [
            ("per_view_threads", &per_view),
            ("one_model_view_threads", &shared),
            ("batched", &batched),
            ("batched_backbone_only", &backbone),
            ("batched_logits_only", &logits),
        ];
        for (mode, step) in modes {
            let c0 = cpu_secs();
            let mut t = step_times(a.steps, step)?;
            let cpu = match (c0, cpu_secs()) {
                (Some(c0), Some(c1)) => Some((c1 - c0) * 1e3 / (a.steps.max(1) + 5) as f64),
                _ => None,
            };
            let (p50, p99, max) = (
                quantile(&mut t, 0.5),
                quantile(&mut t, 0.99),
                quantile(&mut t, 1.0),
            );
            let cpu_txt = cpu.map_or("-".into(), |c| format!("{c:.1}"));
            println!(
                "| {name} | {}x{} | {mode} | {p50:.1} | {p99:.1} | {max:.1} | {cpu_txt} |",
                cfg.input_width, cfg.input_height
            );
            rows.push(serde_json::json!({
                "segmenter": name,
                "input": [cfg.input_width, cfg.input_height],
                "mode": mode,
                "p50_ms": round2(p50),
                "p99_ms": round2(p99),
                "max_ms": round2(max),
                "cpu_ms_per_step": cpu.map(round2),
            }));
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "bench": "both_views",
            "frame": [f, f],
            "threads": threads,
            "bf16_kernel": Vit::bf16_kernel(),
            "steps": a.steps,
            "bf16_id_agreement": agreement,
            "results": rows,
        })
    );
    Ok(())
}

/// The fine-tuning backward of the last `a.backward` blocks (see the module docs).
fn backward(a: &Args) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = VitConfig::vit_small_14();
    let n = a.backward.min(cfg.depth);
    let first = cfg.depth - n;
    let mut params = weights::init_params(&weights::backbone_specs(&cfg), 0, &dev)?;
    let trained = |name: &str| {
        name == "norm.weight"
            || name == "norm.bias"
            || name
                .strip_prefix("blocks.")
                .and_then(|r| r.split('.').next())
                .and_then(|i| i.parse::<usize>().ok())
                .is_some_and(|i| i >= first)
    };
    // As `segment finetune`: each trained block's parameters are slices of one variable.
    let mut flats = Vec::new();
    for i in first..cfg.depth {
        flats.push((i, flatten_block_params(&mut params, i)?));
    }
    let flat = |mut v: Vit| -> Result<Vit> {
        for (i, f) in &flats {
            v.set_flat_block_params(*i, f.as_tensor())?;
        }
        Ok(v)
    };
    let mut vars: Vec<candle_core::Var> = flats.iter().map(|(_, v)| v.clone()).collect();
    for (name, t) in params.iter_mut() {
        if trained(name) && !name.starts_with("blocks.") {
            let v = candle_core::Var::from_tensor(t)?;
            *t = v.as_tensor().clone();
            vars.push(v);
        }
    }
    let vit = flat(Vit::new(&cfg, &params)?)?;
    let per_layer = a
        .reference
        .then(|| Vit::new(&cfg, &params).map(|v| v.with_block_training_op(false)))
        .transpose()?;
    if a.bf16 && !Vit::bf16_available() {
        eprintln!(
            "--bf16: this CPU has neither AMX-BF16 (granted by the OS) nor AVX-512 BF16: skipped"
        );
    }
    let mixed = (a.bf16 && Vit::bf16_available())
        .then(|| {
            Vit::new(&cfg, &params).and_then(flat).map(|mut v| {
                v.set_bf16_training(true);
                v
            })
        })
        .transpose()?;
    let shards = Shards::new(a.shards)?;
    let threads = candle_core::utils::get_num_threads();
    let mut rows = Vec::new();
    println!("| input | batch | blocks trained | candle ms / step (forward + backward) |");
    println!("| --- | --- | --- | --- |");
    for &s in &a.sizes {
        let b = a.train_batch;
        let x = Tensor::randn(0f32, 1f32, (b, 3, s, s), &dev)?;
        let (tok, _) = vit.run_blocks(&vit.embed(&x)?.detach(), 0, first, &[])?;
        let tok = tok.detach();
        let p = cfg.patch_size;
        // The mean square over the whole batch, each shard's part divided by the batch's count.
        let count = (b * (s / p) * (s / p) * cfg.embed_dim) as f64;
        let ranges = shards.ranges(b);
        let step = |vit: &Vit| -> Result<()> {
            let (_, grads) = shards.backward(&vars, |i| {
                let r = &ranges[i];
                if r.is_empty() {
                    return Ok(None);
                }
                let (out, _) =
                    vit.run_blocks(&tok.narrow(0, r.start, r.len())?, first, cfg.depth, &[])?;
                Ok(Some(
                    (vit.to_grid(&out, s / p, s / p)?.sqr()?.sum_all()? / count)?,
                ))
            })?;
            // Every trained tensor got its gradient (else the step timed less than it says).
            if vars.iter().any(|v| grads.get(v.as_tensor()).is_none()) {
                return Err(SegmentError::InvalidConfig(
                    "a trained tensor has no gradient".into(),
                ));
            }
            Ok(())
        };
        for _ in 0..2 {
            step(&vit)?;
            if let Some(m) = &mixed {
                step(m)?;
            }
        }
        let timed = |vit: &Vit| -> Result<f64> {
            let t = Instant::now();
            let mut k = 0usize;
            while k == 0 || t.elapsed().as_secs_f64() < a.secs {
                step(vit)?;
                k += 1;
            }
            Ok(t.elapsed().as_secs_f64() * 1e3 / k as f64)
        };
        let (mut runs, mut runs_ref, mut runs_bf16) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..a.reps.max(1) {
            runs.push(timed(&vit)?);
            if let Some(per_layer) = &per_layer {
                runs_ref.push(timed(per_layer)?);
            }
            if let Some(m) = &mixed {
                runs_bf16.push(timed(m)?);
            }
        }
        let ms = median(runs);
        let ms_ref = (!runs_ref.is_empty()).then(|| median(runs_ref));
        let ms_bf16 = (!runs_bf16.is_empty()).then(|| median(runs_bf16));
        let mut line = format!("| {s}² | {b} | {n} | {ms:.1}");
        if let Some(r) = ms_ref {
            line += &format!(" (a node per layer: {r:.1})");
        }
        if let Some(r) = ms_bf16 {
            line += &format!(" (bf16 products: {r:.1})");
        }
        println!("{line} |");
        rows.push(serde_json::json!({
            "size": s,
            "batch": b,
            "blocks": n,
            "ms_per_step": (ms * 10.0).round() / 10.0,
            "ms_per_step_per_layer_nodes": ms_ref.map(|r| (r * 10.0).round() / 10.0),
            "ms_per_step_bf16": ms_bf16.map(|r| (r * 10.0).round() / 10.0),
        }));
    }
    println!(
        "{}",
        serde_json::json!({
            "impl": "candle",
            "bench": "backward",
            "model": "vits14",
            "threads": threads,
            "shards": a.shards,
            "bf16_kernel": Vit::bf16_kernel(),
            "secs": a.secs,
            "reps": a.reps,
            "results": rows,
        })
    );
    Ok(())
}

/// glibc keeps freed blocks, as `segment finetune` has it (`docir_policy::tune_allocator`,
/// which this crate cannot depend on): a training step makes its large buffers afresh, and
/// without this each one is unmapped on free and faulted in again (0.3 against 0.5–1.2 s of
/// system time in a `--backward 2 --sizes 112` run).
#[allow(unsafe_code)]
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters and takes plain integers.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// glibc's allocator limited to one arena, as `segment finetune` sets it
/// (docir_policy::one_malloc_arena): a shard thread's own arena unmapped and faulted in its
/// buffers again every step.
#[allow(unsafe_code)]
fn one_malloc_arena() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: as in `tune_allocator`.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

fn main() -> Result<()> {
    tune_allocator();
    let a = parse()?;
    if a.both_views {
        return both_views(&a);
    }
    if a.backward > 0 {
        // As `segment finetune` (docir_policy::candle_ops_inline): candle's element-wise ops on
        // the calling thread, before any op reads the setting; an explicit value is kept.
        if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
            std::env::set_var("CANDLE_NUM_THREADS", "1");
        }
        one_malloc_arena();
        return backward(&a);
    }
    let dev = Device::Cpu;
    let cfg = VitConfig::vit_small_14();
    let params = weights::init_params(&weights::backbone_specs(&cfg), 0, &dev)?;
    let fused = Vit::new(&cfg, &params)?;
    let reference = Vit::new(&cfg, &params)?.with_fused_kernels(false);
    let mut bf16 = Vit::new(&cfg, &params)?;
    bf16.set_bf16_products(true);
    let amx = a.bf16 && Vit::bf16_available();
    if a.bf16 && !amx {
        eprintln!(
            "--bf16: this CPU has neither AMX-BF16 (granted by the OS) nor AVX-512 BF16: skipped"
        );
    }
    let threads = candle_core::utils::get_num_threads();
    let mut rows = Vec::new();
    println!(
        "| input | batch | candle ms (fused) | CPU ms (fused) | candle ms (candle ops) | candle ms (bf16) |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for &s in &a.sizes {
        for b in [1usize, 2] {
            let x = Tensor::randn(0f32, 1f32, (b, 3, s, s), &dev)?.to_dtype(DType::F32)?;
            let (ms, cpu) = time(&fused, &x, a.secs, a.reps)?;
            let ms_ref = if a.reference {
                Some(time(&reference, &x, a.secs, a.reps)?.0)
            } else {
                None
            };
            let ms_bf16 = if amx {
                Some(time(&bf16, &x, a.secs, a.reps)?.0)
            } else {
                None
            };
            let opt = |v: Option<f64>| v.map_or("-".to_string(), |r| format!("{r:.1}"));
            println!(
                "| {s}² | {b} | {ms:.1} | {} | {} | {} |",
                opt(cpu),
                opt(ms_ref),
                opt(ms_bf16)
            );
            rows.push(serde_json::json!({
                "size": s,
                "batch": b,
                "ms_per_call": (ms * 10.0).round() / 10.0,
                "cpu_ms_per_call": cpu.map(|c| (c * 10.0).round() / 10.0),
                "ms_per_call_candle_ops": ms_ref.map(|r| (r * 10.0).round() / 10.0),
                "ms_per_call_bf16": ms_bf16.map(|r| (r * 10.0).round() / 10.0),
            }));
        }
    }
    println!(
        "{}",
        serde_json::json!({
            "impl": "candle",
            "model": "vits14",
            "threads": threads,
            "bf16_kernel": Vit::bf16_kernel(),
            "secs": a.secs,
            "reps": a.reps,
            "results": rows,
        })
    );
    Ok(())
}
