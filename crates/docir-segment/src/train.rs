//! Fine-tuning and evaluation.
//!
//! With a frozen backbone (or only its last blocks trainable) the frozen part runs once per
//! frame and its outputs are cached (for the frame and its mirror image), so an epoch costs
//! only the decoder (and the trainable blocks). Trained from scratch, every step runs the whole
//! network on freshly augmented frames.

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

use candle_core::{Tensor, Var, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, LabelledFrame};
use crate::error::{Result, SegmentError};
use crate::interp;
use crate::metrics::{Confusion, EvalReport};
use crate::model::Segmenter;
use crate::shards::Shards;
use crate::vit::TensorMap;

/// Which parameters are trained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// Only the decoder; backbone frozen, its features cached.
    Head,
    /// The decoder, the last `n` blocks and the final norm; earlier blocks cached.
    LastBlocks(usize),
    /// Everything (training from scratch or full fine-tuning).
    All,
}

/// Data augmentation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Augment {
    /// Mirror frames left-right with probability 1/2.
    pub flip: bool,
    /// Strength of brightness, contrast, saturation and per-channel gain jitter (0 = off).
    pub colour_jitter: f32,
    /// Standard deviation of added pixel noise in 0..255 units (0 = off).
    pub noise: f32,
    /// Smallest side fraction of a random crop resized back to the frame size (1 = off).
    /// Only used when the whole network trains (cached features cannot be cropped).
    /// Resampling blurs objects a few pixels across and moves their edges against the
    /// nearest-neighbour labels, so it is off by default; prefer `max_shift`.
    pub min_crop: f32,
    /// Largest random translation in pixels, edges replicated: pixel-exact labels, the
    /// objects' scale kept (0 = off). Only used when the whole network trains.
    #[serde(default)]
    pub max_shift: usize,
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            flip: true,
            colour_jitter: 0.2,
            noise: 3.0,
            min_crop: 1.0,
            max_shift: 4,
        }
    }
}

/// Training hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Passes over the training frames.
    pub epochs: usize,
    /// Frames per step.
    pub batch_size: usize,
    /// Peak AdamW learning rate.
    pub lr: f64,
    /// AdamW weight decay (explicit: candle's default is 0.01).
    pub weight_decay: f64,
    /// Fraction of steps with a linear warm-up; cosine decay to 5 % afterwards.
    pub warmup_frac: f64,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f64,
    /// What trains.
    pub trainable: Trainable,
    /// Augmentation.
    pub augment: Augment,
    /// Weight the loss by inverse square-root class frequency (helps small objects).
    pub class_weighting: bool,
    /// Evaluate on the held-out frames every this many epochs (and after the last).
    pub eval_every: usize,
    /// Seed of shuffling, augmentation and initialisation.
    pub seed: u64,
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Shards of each batch, each forward and backward on its own thread ([`crate::Shards`]);
    /// 0 (the default) is one per thread. The gradient is the batch's either way, but its
    /// float rounding depends on the shard count: fix it for the same bits on other machines.
    #[serde(default)]
    pub shards: usize,
    /// Run the trained blocks' products in bf16 with f32 sums where the CPU can (mixed
    /// precision, [`crate::Vit::set_bf16_training`]).
    #[serde(default)]
    pub bf16_training: bool,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 30,
            batch_size: 16,
            lr: 1e-3,
            weight_decay: 1e-4,
            warmup_frac: 0.05,
            grad_clip: 1.0,
            trainable: Trainable::Head,
            augment: Augment::default(),
            class_weighting: true,
            eval_every: 1,
            seed: 0,
            progress: true,
            shards: 0,
            bf16_training: false,
        }
    }
}

/// What a training run achieved.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// Held-out evaluation of the best checkpoint (the one saved).
    pub best: EvalReport,
    /// Epoch (1-based) of the best checkpoint.
    pub best_epoch: usize,
    /// Optimiser steps taken.
    pub steps: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Segments `frames` of `ds` and compares them with their labels.
///
/// # Errors
/// [`SegmentError::WrongSize`] if the frames do not have the model's input size; tensor
/// errors.
pub fn evaluate(
    seg: &Segmenter,
    ds: &Dataset,
    frames: &[usize],
    batch: usize,
) -> Result<EvalReport> {
    let cfg = seg.config();
    ds.check_size(cfg.input_width, cfg.input_height)?;
    check_classes(seg, ds)?;
    let mut conf = Confusion::new(cfg.num_classes());
    for chunk in frames.chunks(batch.max(1)) {
        let batch: Vec<(&[u8], usize, usize)> = chunk
            .iter()
            .map(|&i| (ds.frames[i].rgb.as_slice(), ds.width, ds.height))
            .collect();
        let out = seg.segment_batch(&batch)?;
        for (&i, s) in chunk.iter().zip(&out) {
            conf.add(&ds.frames[i].classes, &s.ids);
        }
    }
    Ok(EvalReport::from_confusion(
        &conf,
        &cfg.classes,
        frames.len(),
    ))
}

fn check_classes(seg: &Segmenter, ds: &Dataset) -> Result<()> {
    if ds.classes != seg.config().classes {
        return Err(SegmentError::InvalidConfig(format!(
            "{}: the dataset's class list differs from the model's ({} vs {} classes); load it with the model's classes",
            ds.root.display(),
            ds.classes.len(),
            seg.config().classes.len()
        )));
    }
    Ok(())
}

/// Frozen-part outputs of one frame (and its mirror image).
struct Cached {
    /// Tokens entering the first trainable block (absent when only the head trains).
    tokens: Option<Tensor>,
    /// Normalised feature grids of the configured layers that lie in the frozen part.
    early: Vec<(usize, Tensor)>,
}

fn flip_rgb(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut out = vec![0u8; rgb.len()];
    for y in 0..h {
        for x in 0..w {
            let s = (y * w + x) * 3;
            let d = (y * w + (w - 1 - x)) * 3;
            out[d..d + 3].copy_from_slice(&rgb[s..s + 3]);
        }
    }
    out
}

fn flip_ids(ids: &[u16], w: usize, h: usize) -> Vec<u16> {
    let mut out = vec![0u16; ids.len()];
    for y in 0..h {
        for x in 0..w {
            out[y * w + (w - 1 - x)] = ids[y * w + x];
        }
    }
    out
}

fn normal(rng: &mut ChaCha8Rng) -> f32 {
    // Irwin-Hall approximation: cheap and bounded.
    (0..4).map(|_| rng.random::<f32>()).sum::<f32>() * 1.732 - 3.464
}

fn jitter(rgb: &mut [u8], a: &Augment, rng: &mut ChaCha8Rng) {
    let j = a.colour_jitter;
    if j <= 0.0 && a.noise <= 0.0 {
        return;
    }
    let mut u = |s: f32| 1.0 + s * (2.0 * rng.random::<f32>() - 1.0);
    let (b, c, s) = (u(j), u(j), u(j));
    let gain = [u(j * 0.5), u(j * 0.5), u(j * 0.5)];
    let n = rgb.len() / 3;
    let mean: f32 = rgb.iter().map(|&v| f32::from(v)).sum::<f32>() / rgb.len().max(1) as f32;
    for i in 0..n {
        let px = &mut rgb[i * 3..i * 3 + 3];
        let grey = 0.299 * f32::from(px[0]) + 0.587 * f32::from(px[1]) + 0.114 * f32::from(px[2]);
        for ch in 0..3 {
            let mut v = f32::from(px[ch]);
            v = grey + s * (v - grey);
            v = mean + c * (v - mean);
            v *= b * gain[ch];
            if a.noise > 0.0 {
                v += a.noise * normal(rng);
            }
            px[ch] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Translates frame and labels by the same random whole-pixel offset, replicating edges.
fn shift(
    rgb: &[u8],
    ids: &[u16],
    w: usize,
    h: usize,
    max: usize,
    rng: &mut ChaCha8Rng,
) -> (Vec<u8>, Vec<u16>) {
    if max == 0 {
        return (rgb.to_vec(), ids.to_vec());
    }
    let m = max as i64;
    let (dx, dy) = (rng.random_range(-m..=m), rng.random_range(-m..=m));
    let mut out_rgb = Vec::with_capacity(rgb.len());
    let mut out_ids = Vec::with_capacity(ids.len());
    for y in 0..h as i64 {
        let sy = (y - dy).clamp(0, h as i64 - 1) as usize;
        for x in 0..w as i64 {
            let sx = (x - dx).clamp(0, w as i64 - 1) as usize;
            let k = sy * w + sx;
            out_rgb.extend_from_slice(&rgb[k * 3..k * 3 + 3]);
            out_ids.push(ids[k]);
        }
    }
    (out_rgb, out_ids)
}

fn crop(
    rgb: &[u8],
    ids: &[u16],
    w: usize,
    h: usize,
    min: f32,
    rng: &mut ChaCha8Rng,
) -> (Vec<u8>, Vec<u16>) {
    if min >= 1.0 {
        return (rgb.to_vec(), ids.to_vec());
    }
    let s = min + (1.0 - min) * rng.random::<f32>();
    let cw = ((w as f32 * s).round() as usize).clamp(1, w);
    let ch = ((h as f32 * s).round() as usize).clamp(1, h);
    let x0 = rng.random_range(0..=w - cw);
    let y0 = rng.random_range(0..=h - ch);
    let mut cr = Vec::with_capacity(cw * ch * 3);
    let mut ci = Vec::with_capacity(cw * ch);
    for y in y0..y0 + ch {
        cr.extend_from_slice(&rgb[(y * w + x0) * 3..(y * w + x0 + cw) * 3]);
        ci.extend_from_slice(&ids[y * w + x0..y * w + x0 + cw]);
    }
    (
        interp::resize_rgb(&cr, cw, ch, w, h),
        interp::resize_nearest(&ci, cw, ch, w, h),
    )
}

fn class_weights(ds: &Dataset, frames: &[usize], on: bool) -> Vec<f32> {
    let counts = ds.class_pixel_counts(frames);
    let k = counts.len();
    if !on {
        return vec![1.0; k];
    }
    let total: u64 = counts.iter().sum::<u64>().max(1);
    let mut w: Vec<f32> = counts
        .iter()
        .map(|&c| {
            if c == 0 {
                0.0
            } else {
                (total as f32 / c as f32).sqrt()
            }
        })
        .collect();
    let min = w
        .iter()
        .copied()
        .filter(|&v| v > 0.0)
        .fold(f32::INFINITY, f32::min);
    for v in &mut w {
        *v = (*v).min(25.0 * min);
    }
    // Normalise so an average pixel weighs 1.
    let mean: f32 = counts
        .iter()
        .zip(&w)
        .map(|(&c, &v)| c as f32 * v)
        .sum::<f32>()
        / total as f32;
    w.iter().map(|v| v / mean.max(1e-12)).collect()
}

/// A shard's part of the class-weighted cross entropy: `-Σ w · log p` over its pixels divided
/// by `den`, the whole batch's weight `Σ w` (+ 1e-12), so that the parts add up to the batch's
/// weighted mean.
fn weighted_ce_part(
    logits: &Tensor,
    targets: &Tensor,
    class_w: &Tensor,
    den: &Tensor,
) -> Result<Tensor> {
    let k = logits.dim(D::Minus1)?;
    let flat = logits.reshape(((), k))?;
    let logp = candle_nn::ops::log_softmax(&flat, 1)?;
    let picked = logp.gather(&targets.unsqueeze(1)?, 1)?.squeeze(1)?;
    let w = class_w.index_select(targets, 0)?;
    let num = (picked * &w)?.sum_all()?;
    Ok(num.div(den)?.neg()?)
}

fn lr_at(step: usize, total: usize, cfg: &TrainConfig) -> f64 {
    let warm = ((total as f64 * cfg.warmup_frac).round() as usize).max(1);
    if step < warm {
        return cfg.lr * (step + 1) as f64 / warm as f64;
    }
    let t = (step - warm) as f64 / (total.saturating_sub(warm)).max(1) as f64;
    let floor = 0.05;
    cfg.lr * (floor + (1.0 - floor) * 0.5 * (1.0 + (core::f64::consts::PI * t).cos()))
}

fn clip_grads(grads: &mut candle_core::backprop::GradStore, vars: &[Var], max: f64) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += f64::from(g.sqr()?.sum_all()?.to_scalar::<f32>()?);
        }
    }
    let norm = sq.sqrt();
    if max > 0.0 && norm > max {
        let s = max / (norm + 1e-6);
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * s)?);
            }
        }
    }
    Ok(norm)
}

/// Trains `seg` on `train` frames, evaluates on `val` frames, keeps the best checkpoint (by
/// held-out mIoU) in `out_dir` with `metrics.csv` and `train_config.json`, and returns the
/// best model.
///
/// # Errors
/// Dataset/model mismatches (size, classes), I/O errors naming the file, tensor errors.
pub fn finetune(
    seg: Segmenter,
    train: (&Dataset, &[usize]),
    val: (&Dataset, &[usize]),
    cfg: &TrainConfig,
    out_dir: &Path,
) -> Result<(Segmenter, TrainOutcome)> {
    let start = Instant::now();
    let (tds, tidx) = train;
    let (vds, vidx) = val;
    let scfg = seg.config().clone();
    let (w, h) = (scfg.input_width, scfg.input_height);
    for ds in [tds, vds] {
        ds.check_size(w, h)?;
        check_classes(&seg, ds)?;
    }
    if tidx.is_empty() || vidx.is_empty() {
        return Err(SegmentError::InvalidConfig(format!(
            "need training and held-out frames, got {} and {}",
            tidx.len(),
            vidx.len()
        )));
    }
    if cfg.batch_size == 0 || cfg.epochs == 0 {
        return Err(SegmentError::InvalidConfig(
            "epochs and batch_size must be > 0".into(),
        ));
    }
    std::fs::create_dir_all(out_dir).map_err(|e| SegmentError::io(out_dir, e))?;
    let tc_path = out_dir.join("train_config.json");
    std::fs::write(
        &tc_path,
        serde_json::to_string_pretty(cfg)
            .map_err(|e| SegmentError::parse(&tc_path, e.to_string()))?,
    )
    .map_err(|e| SegmentError::io(&tc_path, e))?;

    let depth = scfg.backbone.depth;
    let n_train_blocks = match cfg.trainable {
        Trainable::Head => 0,
        Trainable::LastBlocks(n) => n.min(depth),
        Trainable::All => depth,
    };
    let boundary = depth - n_train_blocks;
    let cached = cfg.trainable != Trainable::All;
    let train_set = trainable_names(seg.params(), cfg.trainable, depth);

    // Trainable tensors become Vars; the model is rebuilt on their storage.
    let dev = seg.device().clone();
    let mut vars = Vec::new();
    let mut params: TensorMap = HashMap::new();
    // A trained block's parameters are slices of one variable (`Vit::set_flat_block_params`:
    // the same gradients and updates, without a concatenation and a gradient node per
    // parameter every step).
    let mut flats = Vec::new();
    for i in boundary..depth {
        let names = crate::vit::block_param_names(i);
        if !names.iter().all(|n| train_set.contains(n)) {
            continue;
        }
        let mut block: TensorMap = names
            .into_iter()
            .filter_map(|n| seg.params().get(&n).map(|t| (n, t.clone())))
            .collect();
        let flat = crate::vit::flatten_block_params(&mut block, i)?;
        params.extend(block);
        flats.push((i, flat.as_tensor().clone()));
        vars.push(flat);
    }
    let mut names: Vec<&String> = seg.params().keys().collect();
    names.sort();
    for name in names {
        if params.contains_key(name) {
            continue;
        }
        let t = &seg.params()[name];
        if train_set.contains(name) {
            let v = Var::from_tensor(t)?;
            params.insert(name.clone(), v.as_tensor().clone());
            vars.push(v);
        } else {
            params.insert(name.clone(), t.detach());
        }
    }
    let mut seg = Segmenter::from_params(scfg.clone(), params, &dev)?;
    for (i, flat) in &flats {
        seg.set_flat_block_params(*i, flat)?;
    }
    seg.set_bf16_training(cfg.bf16_training);
    let vit = seg.backbone();
    let shards = Shards::new(match cfg.shards {
        0 => crate::fused::threads(),
        n => n,
    })?;
    let p = scfg.backbone.patch_size;
    let (rows, cols) = (h / p, w / p);
    let layers = scfg.feature_layers.clone();

    // Frozen-part cache: index 0 the frame, 1 its mirror image.
    let mut cache: Vec<[Option<Cached>; 2]> = Vec::new();
    if cached {
        let flips: &[bool] = if cfg.augment.flip {
            &[false, true]
        } else {
            &[false]
        };
        let early_layers: Vec<usize> = layers.iter().copied().filter(|&l| l < boundary).collect();
        let pb = progress(
            cfg.progress,
            (tidx.len() * flips.len()) as u64,
            "caching features",
        );
        cache = (0..tidx.len()).map(|_| [None, None]).collect();
        for &flip in flips {
            for (ci, chunk) in tidx.chunks(16).enumerate() {
                let xs = chunk
                    .iter()
                    .map(|&i| {
                        let f = &tds.frames[i];
                        let rgb = if flip {
                            flip_rgb(&f.rgb, w, h)
                        } else {
                            f.rgb.clone()
                        };
                        seg.preprocess(&rgb, w, h)
                    })
                    .collect::<Result<Vec<_>>>()?;
                let x = Tensor::cat(&xs, 0)?;
                let tok = vit.embed(&x)?;
                let (out, taken) = vit.run_blocks(&tok, 0, boundary, &early_layers)?;
                let grids = taken
                    .iter()
                    .map(|(l, t)| Ok((*l, vit.to_grid(t, rows, cols)?)))
                    .collect::<Result<Vec<_>>>()?;
                for j in 0..chunk.len() {
                    let entry = Cached {
                        tokens: if boundary < depth {
                            Some(out.narrow(0, j, 1)?.contiguous()?)
                        } else {
                            None
                        },
                        early: grids
                            .iter()
                            .map(|(l, g)| Ok((*l, g.narrow(0, j, 1)?.contiguous()?)))
                            .collect::<Result<Vec<_>>>()?,
                    };
                    cache[ci * 16 + j][usize::from(flip)] = Some(entry);
                }
                pb.inc(chunk.len() as u64);
            }
        }
        pb.finish_and_clear();
    }

    let class_w = Tensor::from_vec(
        class_weights(tds, tidx, cfg.class_weighting),
        scfg.num_classes(),
        &dev,
    )?;
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: cfg.lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: cfg.weight_decay,
        },
    )?;
    let steps_per_epoch = tidx.len().div_ceil(cfg.batch_size);
    let total = steps_per_epoch * cfg.epochs;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5e6_7e57);
    let csv_path = out_dir.join("metrics.csv");
    let mut csv = std::fs::File::create(&csv_path).map_err(|e| SegmentError::io(&csv_path, e))?;
    let header: Vec<String> = scfg
        .classes
        .class
        .iter()
        .map(|c| format!("iou_{}", c.name))
        .collect();
    writeln!(
        csv,
        "epoch,step,lr,train_loss,grad_norm,val_miou,val_pixel_acc,{},seconds",
        header.join(",")
    )
    .map_err(|e| SegmentError::io(&csv_path, e))?;
    let pb = progress(cfg.progress, total as u64, "training");
    let mut best: Option<(EvalReport, usize)> = None;
    let mut step = 0usize;
    let mut order: Vec<usize> = (0..tidx.len()).collect();
    for epoch in 1..=cfg.epochs {
        order.shuffle(&mut rng);
        let (mut loss_sum, mut gn_sum, mut n_batches) = (0f64, 0f64, 0usize);
        for chunk in order.chunks(cfg.batch_size) {
            let mut imgs = Vec::with_capacity(chunk.len());
            let mut targets: Vec<u32> = Vec::with_capacity(chunk.len() * w * h);
            let mut flips = Vec::with_capacity(chunk.len());
            for &k in chunk {
                let f: &LabelledFrame = &tds.frames[tidx[k]];
                let flip = cfg.augment.flip && rng.random::<bool>();
                let (mut rgb, mut ids) = if flip {
                    (flip_rgb(&f.rgb, w, h), flip_ids(&f.classes, w, h))
                } else {
                    (f.rgb.clone(), f.classes.clone())
                };
                if !cached {
                    (rgb, ids) = crop(&rgb, &ids, w, h, cfg.augment.min_crop, &mut rng);
                    (rgb, ids) = shift(&rgb, &ids, w, h, cfg.augment.max_shift, &mut rng);
                }
                jitter(&mut rgb, &cfg.augment, &mut rng);
                imgs.push(seg.preprocess(&rgb, w, h)?);
                targets.extend(ids.iter().map(|&v| u32::from(v)));
                flips.push(flip);
            }
            let targets = Tensor::from_vec(targets, chunk.len() * w * h, &dev)?;
            // The loss's denominator is the whole batch's weight, so that the shards' parts
            // add up to the batch's loss and their gradients to its gradient.
            let den = (class_w.index_select(&targets, 0)?.sum_all()? + 1e-12)?;
            let ranges = shards.ranges(chunk.len());
            let shard_logits = |r: &core::ops::Range<usize>| -> Result<Tensor> {
                let x = Tensor::cat(&imgs[r.clone()], 0)?;
                if !cached {
                    return seg.logits(&x);
                }
                let pick = |k: usize, flip: bool| cache[k][usize::from(flip)].as_ref();
                let entries: Vec<&Cached> = chunk[r.clone()]
                    .iter()
                    .zip(&flips[r.clone()])
                    .map(|(&k, &fl)| {
                        pick(k, fl).ok_or_else(|| {
                            SegmentError::InvalidConfig("feature cache entry missing".into())
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                let mut feats: HashMap<usize, Tensor> = HashMap::new();
                for &l in layers.iter().filter(|&&l| l < boundary) {
                    let parts: Vec<Tensor> = entries
                        .iter()
                        .map(|e| {
                            e.early
                                .iter()
                                .find(|(el, _)| *el == l)
                                .map(|(_, t)| t.clone())
                        })
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| {
                            SegmentError::InvalidConfig(format!("cached layer {l} missing"))
                        })?;
                    feats.insert(l, Tensor::cat(&parts, 0)?);
                }
                if boundary < depth {
                    let toks: Vec<Tensor> = entries
                        .iter()
                        .map(|e| e.tokens.clone())
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| {
                            SegmentError::InvalidConfig("cached tokens missing".into())
                        })?;
                    let tok = Tensor::cat(&toks, 0)?;
                    let late: Vec<usize> =
                        layers.iter().copied().filter(|&l| l >= boundary).collect();
                    let (_, taken) = vit.run_blocks(&tok, boundary, depth, &late)?;
                    for (l, t) in taken {
                        feats.insert(l, vit.to_grid(&t, rows, cols)?);
                    }
                }
                let ordered = layers
                    .iter()
                    .map(|l| {
                        feats.get(l).cloned().ok_or_else(|| {
                            SegmentError::InvalidConfig(format!("layer {l} missing"))
                        })
                    })
                    .collect::<Result<Vec<_>>>()?;
                seg.decode(&ordered, &x)
            };
            let (loss, mut grads) = shards.backward(&vars, |i| {
                let r = &ranges[i];
                if r.is_empty() {
                    return Ok(None);
                }
                let logits = shard_logits(r)?;
                let t = targets.narrow(0, r.start * w * h, r.len() * w * h)?;
                Ok(Some(weighted_ce_part(&logits, &t, &class_w, &den)?))
            })?;
            let lr = lr_at(step, total, cfg);
            opt.set_learning_rate(lr);
            let gn = clip_grads(&mut grads, &vars, cfg.grad_clip)?;
            opt.step(&grads)?;
            let l = f64::from(loss);
            loss_sum += l;
            gn_sum += gn;
            n_batches += 1;
            step += 1;
            pb.set_message(format!("epoch {epoch}/{} loss {l:.4}", cfg.epochs));
            pb.inc(1);
        }
        let last = epoch == cfg.epochs;
        let (miou, acc, ious) = if last || epoch % cfg.eval_every.max(1) == 0 {
            let r = evaluate(&seg, vds, vidx, 16)?;
            let better = best.as_ref().is_none_or(|(b, _)| r.miou > b.miou);
            if better {
                seg.save(out_dir)?;
                best = Some((r.clone(), epoch));
            }
            pb.println(format!(
                "epoch {epoch}: loss {:.4}, held-out mIoU {:.4}{}",
                loss_sum / n_batches as f64,
                r.miou,
                if better { " (saved)" } else { "" }
            ));
            let ious: Vec<String> = r
                .per_class_iou
                .iter()
                .map(|(_, v)| v.map_or(String::new(), |v| format!("{v:.5}")))
                .collect();
            (
                format!("{:.5}", r.miou),
                format!("{:.5}", r.pixel_accuracy),
                ious,
            )
        } else {
            (
                String::new(),
                String::new(),
                vec![String::new(); scfg.num_classes()],
            )
        };
        writeln!(
            csv,
            "{epoch},{step},{:.6e},{:.5},{:.4},{miou},{acc},{},{:.1}",
            lr_at(step.saturating_sub(1), total, cfg),
            loss_sum / n_batches as f64,
            gn_sum / n_batches as f64,
            ious.join(","),
            start.elapsed().as_secs_f64()
        )
        .map_err(|e| SegmentError::io(&csv_path, e))?;
    }
    pb.finish_and_clear();
    let (best, best_epoch) =
        best.ok_or_else(|| SegmentError::InvalidConfig("no evaluation ran".into()))?;
    let model = Segmenter::load(out_dir, &dev)?;
    Ok((
        model,
        TrainOutcome {
            best,
            best_epoch,
            steps: step,
            seconds: start.elapsed().as_secs_f64(),
        },
    ))
}

fn progress(show: bool, len: u64, what: &str) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{prefix} [{elapsed_precise}] {bar:30} {pos}/{len} (eta {eta}) {msg}",
    ) {
        pb.set_style(style);
    }
    pb.set_prefix(what.to_string());
    pb
}

/// Parameters trained under `trainable` for a backbone of `depth` blocks (for reports).
pub fn trainable_names(params: &TensorMap, trainable: Trainable, depth: usize) -> HashSet<String> {
    let boundary = match trainable {
        Trainable::Head => depth,
        Trainable::LastBlocks(n) => depth - n.min(depth),
        Trainable::All => 0,
    };
    params
        .keys()
        .filter(|n| {
            n.starts_with("decoder.")
                || trainable == Trainable::All
                || (boundary < depth
                    && (n.starts_with("norm.")
                        || n.strip_prefix("blocks.")
                            .and_then(|r| r.split('.').next())
                            .and_then(|i| i.parse::<usize>().ok())
                            .is_some_and(|i| i >= boundary)))
        })
        .cloned()
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{create_dataset_dir, write_frame};
    use crate::tests::{tiny_classes, tiny_config, tmp_dir};
    use candle_core::Device;

    /// Frames with a grey, noisy background, a yellow robot bar and a small red square.
    pub(crate) fn synthetic(dir: &Path, n: usize, size: usize, seed: u64) -> Dataset {
        let classes = tiny_classes();
        create_dataset_dir(dir, &classes).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for i in 0..n {
            let mut rgb = vec![0u8; size * size * 3];
            let mut ids = vec![0u16; size * size];
            let bar = rng.random_range(0..size - 4);
            let (sx, sy) = (rng.random_range(0..size - 3), rng.random_range(0..size - 3));
            for y in 0..size {
                for x in 0..size {
                    let k = y * size + x;
                    let g = 100 + rng.random_range(0..40u8);
                    let mut c = [g, g, g];
                    if (bar..bar + 4).contains(&x) {
                        c = [220, 200, 30];
                        ids[k] = 1;
                    }
                    if (sx..sx + 3).contains(&x) && (sy..sy + 3).contains(&y) {
                        c = [210, 30, 30];
                        ids[k] = 2;
                    }
                    rgb[k * 3..k * 3 + 3].copy_from_slice(&c);
                }
            }
            write_frame(dir, &format!("s{i:03}"), &rgb, &ids, size, size, &classes).unwrap();
        }
        Dataset::load(dir).unwrap()
    }

    fn quick(trainable: Trainable, epochs: usize) -> TrainConfig {
        TrainConfig {
            epochs,
            batch_size: 8,
            lr: 1e-2,
            trainable,
            progress: false,
            eval_every: epochs,
            seed: 3,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn training_from_scratch_learns_the_synthetic_scene() {
        let d = tmp_dir("train-all");
        let ds = synthetic(&d.join("data"), 40, 16, 1);
        let (tr, va) = ds.split(0.25, 0);
        let seg = Segmenter::random(tiny_config(), 1, &Device::Cpu).unwrap();
        let before = evaluate(&seg, &ds, &va, 8).unwrap();
        let (model, out) = finetune(
            seg,
            (&ds, &tr),
            (&ds, &va),
            &quick(Trainable::All, 30),
            &d.join("out"),
        )
        .unwrap();
        assert!(
            out.best.miou > 0.85 && out.best.miou > before.miou + 0.3,
            "{before:?} -> {:?}",
            out.best
        );
        // The saved checkpoint is the returned model and scores the same.
        let again = evaluate(&model, &ds, &va, 4).unwrap();
        assert!((again.miou - out.best.miou).abs() < 1e-9);
        let csv = std::fs::read_to_string(d.join("out/metrics.csv")).unwrap();
        assert_eq!(csv.lines().count(), 31);
        assert!(csv.lines().next().unwrap().contains("iou_robot"));
        let json = again.to_json();
        assert!(json.contains("\"miou\"") && json.contains("\"red\""));
    }

    #[test]
    fn cached_head_and_last_block_training_run_and_improve() {
        let d = tmp_dir("train-head");
        let ds = synthetic(&d.join("data"), 24, 16, 2);
        let (tr, va) = ds.split(0.25, 0);
        for (t, name) in [(Trainable::Head, "h"), (Trainable::LastBlocks(1), "l")] {
            let seg = Segmenter::random(tiny_config(), 2, &Device::Cpu).unwrap();
            let frozen = seg.params()["blocks.0.attn.qkv.weight"]
                .to_vec2::<f32>()
                .unwrap();
            let last = seg.params()["blocks.1.mlp.fc1.weight"]
                .to_vec2::<f32>()
                .unwrap();
            let (m, out) =
                finetune(seg, (&ds, &tr), (&ds, &va), &quick(t, 6), &d.join(name)).unwrap();
            assert!(out.best.miou > 0.6, "{t:?}: {:?}", out.best);
            assert_eq!(
                m.params()["blocks.0.attn.qkv.weight"]
                    .to_vec2::<f32>()
                    .unwrap(),
                frozen
            );
            let moved = m.params()["blocks.1.mlp.fc1.weight"]
                .to_vec2::<f32>()
                .unwrap()
                != last;
            assert_eq!(moved, t != Trainable::Head, "{t:?}");
        }
    }

    #[test]
    fn sharded_steps_are_the_same_on_one_thread_and_two() {
        // Two shards per batch: run side by side (a pool of two threads) or in turn (one
        // thread), the trained weights come out the same bits; one shard differs from two only
        // in rounding, and in bf16 (where the CPU has it) by bf16's precision.
        let d = tmp_dir("train-shards");
        let ds = synthetic(&d.join("data"), 12, 16, 5);
        let (tr, va) = ds.split(0.25, 0);
        let name = "blocks.1.mlp.fc1.weight";
        let run = |threads: usize, shards: usize, bf16: bool, out: &str| {
            let cfg = TrainConfig {
                shards,
                bf16_training: bf16,
                ..quick(Trainable::LastBlocks(1), 2)
            };
            let seg = Segmenter::random(tiny_config(), 4, &Device::Cpu).unwrap();
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| finetune(seg, (&ds, &tr), (&ds, &va), &cfg, &d.join(out)))
                .unwrap()
                .0
                .params()[name]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let two = run(2, 2, false, "two");
        let one = run(1, 2, false, "one");
        assert_eq!(
            two.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            one.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        let close = |a: &[f32], b: &[f32], tol: f32| {
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(err <= tol * scale, "difference {err} of {scale}");
            err
        };
        let whole = run(2, 1, false, "whole");
        close(&two, &whole, 1e-3);
        if crate::Vit::bf16_available() {
            let mixed = run(2, 2, true, "bf16");
            assert!(
                close(&two, &mixed, 5e-2) > 0.0,
                "bf16 training changed nothing"
            );
        }
    }

    #[test]
    fn mismatched_data_is_refused_not_skipped() {
        let d = tmp_dir("train-bad");
        let ds = synthetic(&d.join("data"), 4, 8, 3);
        let seg = Segmenter::random(tiny_config(), 1, &Device::Cpu).unwrap();
        let e = finetune(
            seg,
            (&ds, &[0, 1]),
            (&ds, &[2]),
            &quick(Trainable::All, 1),
            &d.join("o"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("s000.png") && e.contains("8x8") && e.contains("16x16"),
            "{e}"
        );
        let ds = synthetic(&d.join("data16"), 4, 16, 3);
        let mut other = tiny_config();
        other.classes.class[2].name = "blue".into();
        let seg = Segmenter::random(other, 1, &Device::Cpu).unwrap();
        let e = finetune(
            seg,
            (&ds, &[0, 1]),
            (&ds, &[2]),
            &quick(Trainable::All, 1),
            &d.join("o2"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("class list differs"), "{e}");
    }

    #[test]
    fn augmentations_keep_labels_aligned() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (w, h) = (6, 4);
        let rgb: Vec<u8> = (0..w * h).flat_map(|i| [i as u8 * 10, 0, 0]).collect();
        let ids: Vec<u16> = (0..w * h).map(|i| i as u16).collect();
        let fr = flip_rgb(&rgb, w, h);
        let fi = flip_ids(&ids, w, h);
        for k in 0..w * h {
            assert_eq!(u16::from(fr[k * 3] / 10), fi[k]);
        }
        // Crops zoom frame and labels alike: on four uniform quadrants (id q, red 60·q), every
        // pixel whose 3×3 neighbourhood has one label keeps that label's colour.
        let n = 16;
        let qid = |x: usize, y: usize| 1 + u16::from(x >= n / 2) + 2 * u16::from(y >= n / 2);
        let qids: Vec<u16> = (0..n * n).map(|k| qid(k % n, k / n)).collect();
        let qrgb: Vec<u8> = qids.iter().flat_map(|&q| [60 * q as u8, 0, 0]).collect();
        let mut zoomed = false;
        for _ in 0..20 {
            let (cr, ci) = crop(&qrgb, &qids, n, n, 0.5, &mut rng);
            assert_eq!((cr.len(), ci.len()), (qrgb.len(), qids.len()));
            zoomed |= ci != qids;
            for y in 1..n - 1 {
                for x in 1..n - 1 {
                    let q = ci[y * n + x];
                    let uniform =
                        (y - 1..=y + 1).all(|yy| (x - 1..=x + 1).all(|xx| ci[yy * n + xx] == q));
                    if uniform {
                        let red = i32::from(cr[(y * n + x) * 3]);
                        assert!(
                            (red - 60 * i32::from(q)).abs() <= 1,
                            "({x}, {y}): {red} vs {q}"
                        );
                    }
                }
            }
        }
        assert!(
            zoomed,
            "no crop of at least half the frame changed the labels"
        );
        for _ in 0..20 {
            let (sr, si) = shift(&rgb, &ids, w, h, 2, &mut rng);
            assert_eq!((sr.len(), si.len()), (rgb.len(), ids.len()));
            // Every pixel keeps its own label: the shift moves both the same way.
            for k in 0..w * h {
                assert_eq!(u16::from(sr[k * 3] / 10), si[k]);
            }
        }
        let moved = (0..20).any(|_| shift(&rgb, &ids, w, h, 2, &mut rng).1 != ids);
        assert!(moved, "a shift of up to 2 px never moved anything");
        let mut j = rgb.clone();
        jitter(&mut j, &Augment::default(), &mut rng);
        assert_ne!(j, rgb);
        assert!((lr_at(0, 100, &TrainConfig::default()) - 1e-3 / 5.0).abs() < 1e-12);
        assert!(lr_at(99, 100, &TrainConfig::default()) < 1e-4);
    }
}
