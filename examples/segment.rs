//! The segmenter command line: fine-tune, evaluate, predict, convert SAM2 masks, export a
//! domain-randomised sim dataset, and measure latency.
//!
//! ```text
//! cargo run --release --example segment -- finetune --data DIR [--data DIR] --out DIR [--backbone FILE] [--config small|vits14] [--interpolate-offset original|hf|N]
//! cargo run --release --example segment -- eval --checkpoint DIR --data DIR
//! cargo run --release --example segment -- predict --checkpoint DIR --image PNG --out PNG
//! cargo run --release --example segment -- convert --frames DIR --masks DIR --classes FILE --out DIR [--size WxH]
//! cargo run --release --example segment -- export-sim --out DIR --frames 900 [--camera base|wrist]
//! cargo run --release --example segment -- bench [--config small|vits14] [--size N] [--threads N] [--json]
//! ```
//!
//! `eval` and `bench --json` print a JSON object as their last line.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::{Parser, Subcommand, ValueEnum};
use docir::segment::{
    convert_masks, evaluate, finetune, overlay, read_rgb, write_label, write_rgb, Augment,
    ClassKind, ClassList, Dataset, Segmenter, SegmenterConfig, TrainConfig, Trainable,
};

#[derive(Parser)]
#[command(about = "DINOv2-layout ViT segmenter: fine-tune, evaluate, predict")]
struct Args {
    /// Threads for candle's kernels (sets RAYON_NUM_THREADS before any work).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum Preset {
    /// Patch 8, depth 4, width 128 (the 20 Hz deployment configuration).
    Small,
    /// DINOv2 ViT-S/14.
    Vits14,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train a segmenter; keeps the best checkpoint (held-out mIoU) in --out.
    Finetune {
        /// Dataset folder (images/, labels/, classes.toml). Repeat it to train one model on
        /// several, e.g. the base and the wrist camera's frames (the same classes and size).
        #[arg(long, required = true)]
        data: Vec<PathBuf>,
        /// Output checkpoint folder (also metrics.csv, train_config.json).
        #[arg(long)]
        out: PathBuf,
        /// Pretrained DINOv2 weights (original or Hugging Face names; local file).
        #[arg(long)]
        backbone: Option<PathBuf>,
        /// Backbone configuration.
        #[arg(long, value_enum, default_value = "small")]
        config: Preset,
        /// Position-embedding interpolation offset: `original` (0.1, the DINOv2 release),
        /// `hf` (0, Hugging Face transformers) or a number; default: follow --backbone's
        /// naming (0.1 without one). Stored in the checkpoint.
        #[arg(long)]
        interpolate_offset: Option<String>,
        /// A separate held-out dataset; otherwise --held-out of --data is held out.
        #[arg(long)]
        val: Option<PathBuf>,
        /// Fraction of --data held out when --val is not given.
        #[arg(long, default_value_t = 0.1)]
        held_out: f64,
        /// What trains: head, all, or last:N (decoder + last N blocks). Default: head with a
        /// --backbone, all without.
        #[arg(long)]
        train: Option<String>,
        #[arg(long, default_value_t = 30)]
        epochs: usize,
        #[arg(long, default_value_t = 16)]
        batch: usize,
        #[arg(long, default_value_t = 3e-3)]
        lr: f64,
        /// AdamW weight decay.
        #[arg(long, default_value_t = 1e-4)]
        weight_decay: f64,
        /// Largest random shift in pixels (0 disables).
        #[arg(long, default_value_t = 4)]
        max_shift: usize,
        /// Smallest random-crop side fraction, resized back (1 disables; blurs small objects).
        #[arg(long, default_value_t = 1.0)]
        min_crop: f32,
        /// Colour-jitter strength (0 disables).
        #[arg(long, default_value_t = 0.2)]
        jitter: f32,
        /// Evaluate every this many epochs.
        #[arg(long, default_value_t = 1)]
        eval_every: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Split each batch into this many shards, each forward and backward on its own
        /// thread (0: one per thread). The gradient is the batch's; its rounding depends on
        /// the count, so fix it to get the same bits on machines with other core counts.
        #[arg(long, default_value_t = 0)]
        shards: usize,
        /// Trained backbone blocks' products in bf16 with f32 sums (mixed precision; AMX or
        /// AVX-512 BF16 CPUs, else f32).
        #[arg(long)]
        bf16_training: bool,
        /// Hide the progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Per-class IoU and mIoU of a checkpoint on a dataset (last line: JSON).
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value_t = 16)]
        batch: usize,
    },
    /// Segment one PNG and write a side-by-side colour overlay.
    Predict {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        image: PathBuf,
        /// Overlay PNG (frame | frame tinted by class).
        #[arg(long)]
        out: PathBuf,
        /// Also write the class-id image (8/16-bit PNG).
        #[arg(long)]
        ids: Option<PathBuf>,
    },
    /// Convert RGB frames + per-object binary masks (SAM2 export) into a dataset.
    Convert {
        #[arg(long)]
        frames: PathBuf,
        #[arg(long)]
        masks: PathBuf,
        /// Class list (TOML, JSON or text).
        #[arg(long)]
        classes: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Resize to WxH (e.g. 224x168).
        #[arg(long)]
        size: Option<String>,
    },
    /// Write a domain-randomised dataset per camera from docir-sim.
    ExportSim {
        #[arg(long)]
        out: PathBuf,
        /// Frames per camera.
        #[arg(long, default_value_t = 900)]
        frames: usize,
        /// Cameras to export (each into its own sub-folder).
        #[arg(long, value_delimiter = ',', default_value = "base,wrist")]
        camera: Vec<String>,
        /// Frame side in pixels.
        #[arg(long, default_value_t = 64)]
        size: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write a segmenter with fresh (untrained) weights: the model and classes a real
    /// fine-tune would start from, e.g. to measure a ViT-S/14 deploy loop's latency
    /// (`sim_to_real --segmenter OUT`) before any training. With --like, one checkpoint per
    /// sub-folder of it (base/, wrist/) with its classes.
    Init {
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "vits14")]
        config: Preset,
        /// Input side in pixels (a multiple of the patch size).
        #[arg(long, default_value_t = 112)]
        size: usize,
        /// A checkpoint (or per-view folder) whose class list to use.
        #[arg(long)]
        like: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Inference latency per frame (median of --iters runs), batch 1 and batch 2 (both views),
    /// plus segment -> docir-mask for both views.
    Bench {
        #[arg(long, value_enum, default_value = "small")]
        config: Preset,
        /// Input side in pixels (default 64 for small, 224 for vits14).
        #[arg(long)]
        size: Option<usize>,
        /// Load this checkpoint instead of random weights.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long, default_value_t = 20)]
        iters: usize,
        /// Print a JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("size `{s}` must look like 224x168"))?;
    Ok((w.parse()?, h.parse()?))
}

fn parse_trainable(s: &str) -> Result<Trainable> {
    Ok(match s {
        "head" => Trainable::Head,
        "all" => Trainable::All,
        _ => match s.strip_prefix("last:") {
            Some(n) => Trainable::LastBlocks(n.parse().context("last:N needs a number")?),
            None => bail!("--train must be head, all or last:N, not `{s}`"),
        },
    })
}

/// A configuration whose input size is the dataset's frame size.
fn config_for(preset: Preset, classes: ClassList, w: usize, h: usize) -> Result<SegmenterConfig> {
    let mut cfg = match preset {
        Preset::Small => SegmenterConfig::deploy_small(classes),
        Preset::Vits14 => SegmenterConfig::vit_small_14(classes),
    };
    let p = cfg.backbone.patch_size;
    if !w.is_multiple_of(p) || !h.is_multiple_of(p) {
        bail!(
            "frames are {w}x{h}, not a multiple of the patch size {p}; resize them (convert --size)"
        );
    }
    cfg.input_width = w;
    cfg.input_height = h;
    if preset == Preset::Small {
        // Trained from scratch: store the position grid at the training resolution.
        cfg.backbone.pos_grid = (w / p).max(h / p);
    }
    Ok(cfg)
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2] * 1e3
}

fn main() -> Result<()> {
    // Training makes large tensors afresh every step: keep glibc from unmapping and faulting
    // them in again (the fine-tuning backward: 230 -> 204 ms a step, docs/BENCHMARKS.md).
    docir_policy::tune_allocator();
    // A batch's shards train side by side on their own threads: one malloc arena (a thread's
    // own arena unmapped and faulted in its buffers every step) and candle's element-wise ops
    // on the calling thread (its shared pool serialised the shards' ops).
    docir_policy::one_malloc_arena();
    docir_policy::candle_ops_inline();
    let args = Args::parse();
    if let Some(t) = args.threads {
        // Before candle or rayon start any thread pool.
        std::env::set_var("RAYON_NUM_THREADS", t.to_string());
    }
    let dev = Device::Cpu;
    match args.cmd {
        Cmd::Finetune {
            data,
            out,
            backbone,
            config,
            interpolate_offset,
            val,
            held_out,
            train,
            epochs,
            batch,
            lr,
            weight_decay,
            jitter,
            max_shift,
            min_crop,
            eval_every,
            seed,
            shards,
            bf16_training,
            quiet,
        } => {
            let ds = Dataset::merge(
                data.iter()
                    .map(Dataset::load)
                    .collect::<docir_segment::Result<Vec<_>>>()?,
            )?;
            let mut cfg = config_for(config, ds.classes.clone(), ds.width, ds.height)?;
            if let Some(o) = interpolate_offset.as_deref() {
                let offset = match o {
                    "original" => docir_segment::ORIGINAL_INTERPOLATE_OFFSET,
                    "hf" => docir_segment::HUGGING_FACE_INTERPOLATE_OFFSET,
                    n => n
                        .parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| {
                            anyhow::anyhow!(
                                "--interpolate-offset {n:?}: original, hf or a finite number"
                            )
                        })?,
                };
                cfg.backbone = cfg.backbone.with_interpolate_offset(Some(offset));
            }
            let trainable = match train {
                Some(t) => parse_trainable(&t)?,
                None if backbone.is_some() => Trainable::Head,
                None => Trainable::All,
            };
            let seg = match &backbone {
                Some(b) => Segmenter::with_backbone(cfg, b, seed, &dev)?,
                None => Segmenter::random(cfg, seed, &dev)?,
            };
            let vds;
            let (tidx, vidx, vref): (Vec<usize>, Vec<usize>, &Dataset) = match &val {
                Some(v) => {
                    vds = Dataset::load_with_classes(v, ds.classes.clone())?;
                    ((0..ds.len()).collect(), (0..vds.len()).collect(), &vds)
                }
                None => {
                    let (a, b) = ds.split(held_out, seed);
                    (a, b, &ds)
                }
            };
            let tc = TrainConfig {
                epochs,
                batch_size: batch,
                lr,
                weight_decay,
                trainable,
                augment: Augment {
                    colour_jitter: jitter,
                    max_shift,
                    min_crop,
                    ..Augment::default()
                },
                eval_every,
                seed,
                progress: !quiet,
                shards,
                bf16_training,
                ..TrainConfig::default()
            };
            eprintln!(
                "training {} frames ({}x{}), holding out {}, {:?}",
                tidx.len(),
                ds.width,
                ds.height,
                vidx.len(),
                trainable
            );
            let (_, outcome) = finetune(seg, (&ds, &tidx), (vref, &vidx), &tc, &out)?;
            eprintln!(
                "best held-out mIoU {:.4} at epoch {} ({} steps, {:.0} s); checkpoint in {}",
                outcome.best.miou,
                outcome.best_epoch,
                outcome.steps,
                outcome.seconds,
                out.display()
            );
            println!("{}", outcome.best.to_json());
        }
        Cmd::Init {
            out,
            config,
            size,
            like,
            seed,
        } => {
            let views: Vec<(PathBuf, PathBuf)> =
                if like.join("base").is_dir() && like.join("wrist").is_dir() {
                    ["base", "wrist"]
                        .iter()
                        .map(|v| (like.join(v), out.join(v)))
                        .collect()
                } else {
                    vec![(like.clone(), out.clone())]
                };
            for (i, (src, dst)) in views.iter().enumerate() {
                let classes = Segmenter::load(src, &dev)
                    .with_context(|| format!("reading the classes of {}", src.display()))?
                    .classes()
                    .clone();
                let cfg = config_for(config, classes, size, size)?;
                let seg = Segmenter::random(cfg, seed + i as u64, &dev)?;
                seg.save(dst)?;
                eprintln!(
                    "untrained {config:?} segmenter at {size}² in {}",
                    dst.display()
                );
            }
        }
        Cmd::Eval {
            checkpoint,
            data,
            batch,
        } => {
            let seg = Segmenter::load(&checkpoint, &dev)?;
            let ds = Dataset::load_with_classes(&data, seg.classes().clone())?;
            let idx: Vec<usize> = (0..ds.len()).collect();
            let t = Instant::now();
            let r = evaluate(&seg, &ds, &idx, batch)?;
            eprintln!("{} frames in {:.2} s", ds.len(), t.elapsed().as_secs_f64());
            for (name, iou) in &r.per_class_iou {
                match iou {
                    Some(v) => eprintln!("  {name:>16}: {v:.4}"),
                    None => eprintln!("  {name:>16}: absent"),
                }
            }
            println!("{}", r.to_json());
        }
        Cmd::Predict {
            checkpoint,
            image,
            out,
            ids,
        } => {
            let seg = Segmenter::load(&checkpoint, &dev)?;
            let (rgb, w, h) = read_rgb(&image)?;
            let s = seg.segment(&rgb, w, h)?;
            let (ov, ow, oh) = overlay(&rgb, &s.ids, w, h, seg.classes())?;
            write_rgb(&out, &ov, ow, oh)?;
            if let Some(p) = ids {
                write_label(&p, &s.ids, w, h)?;
            }
            let mut counts = serde_json::Map::new();
            for (i, c) in seg.classes().class.iter().enumerate() {
                let n = s.ids.iter().filter(|&&v| usize::from(v) == i).count();
                counts.insert(c.name.clone(), n.into());
            }
            eprintln!("overlay written to {}", out.display());
            println!("{}", serde_json::json!({ "pixels_per_class": counts }));
        }
        Cmd::Convert {
            frames,
            masks,
            classes,
            out,
            size,
        } => {
            let classes = ClassList::load(&classes)?;
            let size = size.as_deref().map(parse_size).transpose()?;
            let r = convert_masks(&frames, &masks, &classes, &out, size)?;
            eprintln!(
                "{} frames, {} masks written to {}",
                r.frames,
                r.masks,
                out.display()
            );
            if !r.frames_without_masks.is_empty() {
                eprintln!(
                    "{} frames had no mask and are all background: {:?}",
                    r.frames_without_masks.len(),
                    r.frames_without_masks
                );
            }
        }
        Cmd::ExportSim {
            out,
            frames,
            camera,
            size,
            seed,
        } => export_sim(&out, frames, &camera, size, seed)?,
        Cmd::Bench {
            config,
            size,
            checkpoint,
            iters,
            json,
        } => bench(config, size, checkpoint, iters, json, &dev)?,
    }
    Ok(())
}

fn export_sim(
    out: &std::path::Path,
    frames: usize,
    cameras: &[String],
    size: usize,
    seed: u64,
) -> Result<()> {
    use docir::segment::sim_export::{export_sim_dataset, SimExportConfig};
    for c in cameras {
        if c != "base" && c != "wrist" {
            bail!("--camera takes base and/or wrist, not `{c}`");
        }
    }
    let cfg = SimExportConfig {
        frames,
        width: size,
        height: size,
        seed,
        ..SimExportConfig::default()
    };
    let t = Instant::now();
    let classes = export_sim_dataset(out, &cfg)?;
    // Both views are rendered per step anyway; drop the ones not asked for.
    for cam in ["base", "wrist"] {
        if !cameras.iter().any(|c| c == cam) {
            let d = out.join(cam);
            std::fs::remove_dir_all(&d).with_context(|| format!("removing {}", d.display()))?;
        }
    }
    eprintln!(
        "{frames} frames per camera ({size}x{size}, {} classes) in {:.1} s under {}",
        classes.len(),
        t.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}

fn bench(
    preset: Preset,
    size: Option<usize>,
    checkpoint: Option<PathBuf>,
    iters: usize,
    json: bool,
    dev: &Device,
) -> Result<()> {
    let seg = match checkpoint {
        Some(c) => Segmenter::load(&c, dev)?,
        None => {
            let classes = ClassList::new(
                [
                    ("background", ClassKind::Background),
                    ("robot", ClassKind::Robot),
                    ("cube_a", ClassKind::Object),
                    ("cube_b", ClassKind::Object),
                    ("plate_a", ClassKind::Object),
                ]
                .map(|(n, k)| (n.to_string(), k, [0, 0, 0])),
            )?;
            let side = size.unwrap_or(if preset == Preset::Small { 64 } else { 224 });
            Segmenter::random(config_for(preset, classes, side, side)?, 0, dev)?
        }
    };
    let cfg = seg.config().clone();
    let (w, h) = (cfg.input_width, cfg.input_height);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 31 % 251) as u8).collect();
    let x1 = seg.preprocess(&rgb, w, h)?;
    let x2 = candle_core::Tensor::cat(&[&x1, &x1], 0)?;
    let time = |f: &dyn Fn() -> Result<()>| -> Result<f64> {
        for _ in 0..3 {
            f()?;
        }
        let mut v = Vec::with_capacity(iters);
        for _ in 0..iters.max(1) {
            let t = Instant::now();
            f()?;
            v.push(t.elapsed().as_secs_f64());
        }
        Ok(median_ms(v))
    };
    let backbone_b1 = time(&|| {
        seg.features(&x1)?;
        Ok(())
    })?;
    let backbone_b2 = time(&|| {
        seg.features(&x2)?;
        Ok(())
    })?;
    let seg_b1 = time(&|| {
        seg.segment(&rgb, w, h)?;
        Ok(())
    })?;
    let seg_b2 = time(&|| {
        seg.segment_batch(&[(&rgb, w, h), (&rgb, w, h)])?;
        Ok(())
    })?;
    // Segment both views, then disentangle both into DOCIR groups ready for the policy.
    let interest = if seg.id_map().num_objects() > 0 {
        vec![0]
    } else {
        vec![]
    };
    let dis = docir::mask::Disentangler::new(
        seg.id_map(),
        docir::mask::Grouping::Docir,
        &interest,
        docir::mask::MaskOptions::default(),
    )?;
    let buf = core::cell::RefCell::new(vec![0f32; 2 * dis.output_len(w, h)]);
    let policy_ready = time(&|| {
        let out = seg.segment_batch(&[(&rgb, w, h), (&rgb, w, h)])?;
        let mut buf = buf.borrow_mut();
        let (base, wrist) = buf.split_at_mut(dis.output_len(w, h));
        dis.apply_f32(&rgb, &out[0].ids, w, h, base)?;
        dis.apply_f32(&rgb, &out[1].ids, w, h, wrist)?;
        Ok(())
    })?;
    let threads = candle_core::utils::get_num_threads();
    let b = &cfg.backbone;
    eprintln!(
        "{}x{} input, patch {}, depth {}, width {}, {} threads: backbone {:.2} ms (batch 1), {:.2} ms (batch 2); segmenter {:.2} ms / {:.2} ms; both views segment+mask {:.2} ms",
        w, h, b.patch_size, b.depth, b.embed_dim, threads, backbone_b1, backbone_b2, seg_b1, seg_b2, policy_ready
    );
    if json {
        println!(
            "{}",
            serde_json::json!({
                "input": [w, h],
                "patch": b.patch_size,
                "depth": b.depth,
                "width": b.embed_dim,
                "heads": b.num_heads,
                "threads": threads,
                "backbone_ms_batch1": backbone_b1,
                "backbone_ms_batch2": backbone_b2,
                "segmenter_ms_batch1": seg_b1,
                "segmenter_ms_batch2": seg_b2,
                "both_views_segment_and_mask_ms": policy_ready,
                "iters": iters,
            })
        );
    }
    Ok(())
}
