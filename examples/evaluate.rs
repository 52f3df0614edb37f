//! Evaluate a checkpoint: deterministic policy, held-out seeds.
//!
//! ```text
//! cargo run --release --example evaluate -- --checkpoint checkpoints/docir-pick-varying-2c1p \
//!     --episodes 100 [--ood unseen-colours|distractors] [--seed S] [--seeds test|selection] \
//!     [--gif DIR [--gif-episodes 3]]
//! ```
//!
//! `--gif DIR` writes the first `--gif-episodes` episodes as animated GIFs
//! (`DIR/episode-<index>.gif`: per camera RGB, segmentation by role, the three DOCIR groups;
//! the action as bars), recorded while they are evaluated.
//!
//! `--checkpoint` is a checkpoint directory, or a run's `OUT/best` / `OUT/latest` (the
//! pointer is followed). Episodes come from the *test* seeds by default, disjoint from the
//! *selection* seeds training picked `best` on (`docir_policy::eval`); the set used is
//! printed. Results do not depend on `--envs` (every episode has its own seed, and the
//! envs' observations are forwarded as one batch whose rows do not depend on each other:
//! `ActorCritic::rows_policy`). The last line printed is a JSON object with the success
//! rate.

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use docir::video::Recorder;
use docir_policy::checkpoint::{load_policy, resolve};
use docir_policy::eval::{evaluate_episodes_with, ActionMode, SeedSet};
use docir_policy::PolicyError;
use docir_sim::config::OodMode;
use docir_sim::env::SimEnv;

#[derive(Parser, Debug)]
#[command(about = "Evaluate a docir-policy checkpoint on held-out episodes")]
struct Args {
    /// Checkpoint directory (model.safetensors + config.json).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Episodes.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Out-of-distribution variant: unseen-colours | distractors.
    #[arg(long)]
    ood: Option<String>,
    /// Offset of the episodes in their seed set, in millions (different offsets: different
    /// held-out episodes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seed set: test (reported results) | selection (what training selected best on).
    #[arg(long, default_value = "test")]
    seeds: SeedSet,
    /// Environments run in parallel.
    #[arg(long, default_value_t = 25)]
    envs: usize,
    /// cpu | cuda | cuda:N
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Write every episode's outcome (seed, success, length, return, steps held,
    /// displaced, closest approach, failure) to this file, one JSON object per line.
    #[arg(long)]
    outcomes: Option<PathBuf>,
    /// Actions: deterministic (the arm mean, the more likely gripper state; what results
    /// report) | sampled (from the policy as in training, seeded by each episode's seed).
    #[arg(long, default_value = "deterministic")]
    actions: ActionMode,
    /// Write the first `--gif-episodes` episodes as animated GIFs into this folder.
    #[arg(long)]
    gif: Option<PathBuf>,
    /// Episodes `--gif` records.
    #[arg(long, default_value_t = 3)]
    gif_episodes: usize,
}

fn main() -> Result<()> {
    // Large tensors are made afresh every step: keep them in the heap (see its docs).
    docir_policy::tune_allocator();
    docir_policy::candle_ops_inline();
    let a = Args::parse();
    let device = docir_policy::device(&a.device)?;
    let resolved = resolve(&a.checkpoint)?;
    let (agent, cfg) = load_policy(&resolved, &device)?;
    let mut env = cfg.env.clone();
    env.ood = match a.ood.as_deref() {
        None | Some("none") => OodMode::None,
        Some("unseen-colours") => OodMode::UnseenColours,
        Some("distractors") => OodMode::Distractors,
        Some(o) => anyhow::bail!("unknown --ood {o:?} (unseen-colours | distractors)"),
    };
    env.validate()?;
    let first = a
        .seed
        .checked_mul(1_000_000)
        .ok_or_else(|| anyhow::anyhow!("--seed {} is too large", a.seed))?;
    // Recording wraps every env; only the episodes of the wanted seeds keep frames.
    let gif_count = if a.gif.is_some() {
        a.gif_episodes.min(a.episodes)
    } else {
        0
    };
    let wanted: Vec<u64> = (0..gif_count as u64)
        .map(|k| a.seeds.seed(first + k))
        .collect();
    let mut envs = (0..a.envs.clamp(1, a.episodes.max(1)))
        .map(|_| {
            SimEnv::new(env.clone())
                .map(|e| Recorder::new(e, wanted.iter().copied()))
                .map_err(PolicyError::Sim)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let t0 = std::time::Instant::now();
    let (r, episodes) =
        evaluate_episodes_with(&agent, &mut envs, a.episodes, a.seeds, first, a.actions)?;
    let secs = t0.elapsed().as_secs_f64();
    if let Some(dir) = &a.gif {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
        let mut recorded = std::collections::BTreeMap::new();
        for e in &mut envs {
            recorded.append(&mut e.take_episodes());
        }
        for (k, seed) in wanted.iter().enumerate() {
            if let Some(frames) = recorded.get(seed) {
                let path = dir.join(format!("episode-{}.gif", first + k as u64));
                docir::video::save(&path, frames, 20.0)?;
                println!("wrote {} ({} frames)", path.display(), frames.len());
            }
        }
    }
    // FNV-1a over every episode's (success, length), in episode order: equal digests, equal
    // episodes (compare runs with different --envs).
    let digest = episodes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, e| {
        let mut h = h;
        for b in [u8::from(e.success)]
            .into_iter()
            .chain(e.length.to_le_bytes())
        {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        h
    });
    println!(
        "{} seeds: episodes {}..{} (first seed {})",
        r.seeds,
        r.first_index,
        r.first_index + r.episodes as u64,
        r.first_seed
    );
    println!(
        "{}: {} / {} successes ({:.1}%), mean return {:.2}, mean length {:.2}, {:.1} s",
        resolved.display(),
        r.successes,
        r.episodes,
        100.0 * r.success_rate,
        r.mean_return,
        r.mean_length,
        secs
    );
    // Failure modes: a policy stuck in a reward optimum short of success shows as one
    // dominant mode (e.g. holding the cube without lifting it).
    let mut failures = std::collections::BTreeMap::<&str, usize>::new();
    for e in &episodes {
        if let Some(f) = e.failure() {
            *failures.entry(f.name()).or_default() += 1;
        }
    }
    if !failures.is_empty() {
        let list: Vec<String> = failures.iter().map(|(k, v)| format!("{k} {v}")).collect();
        println!("failures: {}", list.join(", "));
    }
    if let Some(path) = &a.outcomes {
        let mut text = String::new();
        for e in &episodes {
            let mut v = serde_json::to_value(e)?;
            v["failure"] = serde_json::json!(e.failure().map(|f| f.name()));
            text.push_str(&v.to_string());
            text.push('\n');
        }
        std::fs::write(path, text)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    let json = serde_json::json!({
        "failures": failures,
        "checkpoint": a.checkpoint.display().to_string(),
        "resolved": resolved.display().to_string(),
        "seeds": r.seeds.name(),
        "actions": a.actions.name(),
        "first_index": r.first_index,
        "envs": envs.len(),
        "episode_digest": format!("{digest:016x}"),
        "method": cfg.policy.obs.method.name(),
        "ood": a.ood.unwrap_or_else(|| "none".into()),
        "episodes": r.episodes,
        "successes": r.successes,
        "success_rate": r.success_rate,
        "mean_return": r.mean_return,
        "mean_length": r.mean_length,
        "first_seed": r.first_seed,
        "seconds": secs,
    });
    println!("{json}");
    Ok(())
}
