//! Simulator throughput: one env on one thread with both cameras rendering RGB +
//! segmentation every step, random actions, auto-reset; then the vector env on 2 threads;
//! then how the cost grows with the number of objects and with resolution.
//!
//! `cargo run --release -p docir-sim --example bench_sim -- --json`
//!
//! `--vec-only --envs 16 --threads 2` measures only the vector env, (3,2) at 64x64, as
//! `python/bench/bench_env.py` does from Python in the same run.

use std::time::Instant;

use clap::Parser;
use docir_sim::config::{EnvConfig, OodMode, TargetMode, TaskKind};
use docir_sim::env::{Action, Env, SimEnv};
use docir_sim::VecEnv;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Parser, Debug)]
struct Args {
    /// Steps per measurement.
    #[arg(long, default_value_t = 20_000)]
    steps: usize,
    /// Repetitions (the median is reported).
    #[arg(long, default_value_t = 3)]
    reps: usize,
    /// Print the final JSON line.
    #[arg(long)]
    json: bool,
    /// Only the vector env measurement.
    #[arg(long)]
    vec_only: bool,
    /// Environments of the vector env.
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Threads of the vector env.
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

fn random_action(rng: &mut ChaCha8Rng) -> Action {
    Action {
        delta: [
            rng.random_range(-1.0..=1.0),
            rng.random_range(-1.0..=1.0),
            rng.random_range(-1.0..=1.0),
        ],
        gripper: if rng.random::<bool>() { 1.0 } else { -1.0 },
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Steps per second of one env (auto-reset), median over `reps`.
fn single(cfg: &EnvConfig, steps: usize, reps: usize) -> anyhow::Result<f64> {
    let mut env = SimEnv::new(cfg.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut seed = 0;
    env.reset(seed)?;
    // Warm-up.
    for _ in 0..200 {
        let s = env.step(&random_action(&mut rng))?;
        if s.terminated || s.truncated {
            seed += 1;
            env.reset(seed)?;
        }
    }
    let mut rates = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        for _ in 0..steps {
            let s = env.step(&random_action(&mut rng))?;
            if s.terminated || s.truncated {
                seed += 1;
                env.reset(seed)?;
            }
        }
        rates.push(steps as f64 / t.elapsed().as_secs_f64());
    }
    Ok(median(rates))
}

fn vector(
    cfg: &EnvConfig,
    envs: usize,
    threads: usize,
    steps: usize,
    reps: usize,
) -> anyhow::Result<f64> {
    let mut v = VecEnv::with_threads(cfg.clone(), envs, 0, threads)?;
    v.reset()?;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let batches = (steps / envs).max(1);
    let mut rates = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        for _ in 0..batches {
            let actions: Vec<Action> = (0..envs).map(|_| random_action(&mut rng)).collect();
            v.step(&actions)?;
        }
        rates.push((batches * envs) as f64 / t.elapsed().as_secs_f64());
    }
    Ok(median(rates))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let scene = |c: usize, p: usize, size: usize| {
        let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, c, p);
        cfg.width = size;
        cfg.height = size;
        cfg
    };
    let n = args.steps;
    let r = args.reps;
    if args.vec_only {
        let rate = vector(&scene(3, 2, 64), args.envs, args.threads, n, r)?;
        println!(
            "VecEnv {} envs, {} threads, (3,2), 64x64: {rate:.0} steps/s",
            args.envs, args.threads
        );
        if args.json {
            let j = serde_json::json!({
                "vec_steps_per_s_64": rate.round(),
                "vec_envs": args.envs,
                "vec_threads": args.threads,
            });
            println!("{j}");
        }
        return Ok(());
    }
    let s64 = single(&scene(3, 2, 64), n, r)?;
    println!("1 env, 1 thread, (3,2), 64x64 base+wrist RGB+seg: {s64:.0} steps/s");
    let s128 = single(&scene(3, 2, 128), n / 3, r)?;
    println!("1 env, 1 thread, (3,2), 128x128: {s128:.0} steps/s");
    let mut state_only = scene(3, 2, 64);
    state_only.render = false;
    let s_state = single(&state_only, n, r)?;
    println!("1 env, 1 thread, (3,2), state only: {s_state:.0} steps/s");
    let v64 = vector(&scene(3, 2, 64), args.envs, args.threads, n, r)?;
    println!(
        "VecEnv {} envs, {} threads, 64x64: {v64:.0} steps/s",
        args.envs, args.threads
    );
    let mut by_objects = serde_json::Map::new();
    for (c, p) in [(2, 1), (3, 2), (4, 3), (5, 4)] {
        let rate = single(&scene(c, p, 64), n / 2, r)?;
        println!("  ({c},{p}) = {} objects, 64x64: {rate:.0} steps/s", c + p);
        by_objects.insert(format!("{}", c + p), serde_json::json!(rate.round()));
    }
    let mut d = scene(5, 4, 64);
    d.ood = OodMode::Distractors;
    let n_d = d.num_objects();
    let rate_d = single(&d, n / 2, r)?;
    println!(
        "  (5,4) + {} distractors = {n_d} objects, 64x64: {rate_d:.0} steps/s",
        d.objects.distractors
    );
    by_objects.insert(
        format!("{n_d}_with_distractors"),
        serde_json::json!(rate_d.round()),
    );
    let mut by_res = serde_json::Map::new();
    for size in [32, 64, 96, 128, 192, 256] {
        let rate = single(&scene(3, 2, size), (n / 4).max(500) * 64 / size, r)?;
        println!("  (3,2) at {size}x{size}: {rate:.0} steps/s");
        by_res.insert(format!("{size}"), serde_json::json!(rate.round()));
    }
    let mut wide = scene(3, 2, 128);
    wide.height = 72;
    let rate_wide = single(&wide, n / 3, r)?;
    println!("  (3,2) at 128x72 (non-square): {rate_wide:.0} steps/s");
    if args.json {
        let j = serde_json::json!({
            "steps_per_s_64": s64.round(),
            "steps_per_s_128": s128.round(),
            "steps_per_s_state_only": s_state.round(),
            "vec_steps_per_s_64": v64.round(),
            "vec_envs": args.envs,
            "vec_threads": args.threads,
            "steps_per_s_64_by_objects": by_objects,
            "steps_per_s_by_resolution": by_res,
            "steps_per_s_128x72": rate_wide.round(),
        });
        println!("{j}");
    }
    Ok(())
}
