//! Throughput of a whole training run, as the grid runs it, with the run's own timers per
//! phase, and the update's arithmetic rate against this CPU's measured FMA peak.
//!
//! ```text
//! cargo run --release --example bench_train -- --threads 1 --steps 16384 --json
//! cargo run --release --features cuda --example bench_train -- --device cuda --json   # on a GPU
//! ```
//!
//! Trains DOCIR on Pick (varying target, 2 cubes, 1 plate, 64²) with the grid's PPO config
//! (32 envs × 64 steps, 8 minibatches, 2 epochs) in a temporary directory, for `--steps`
//! env steps; evaluation only with `--eval-every`. Per iteration (medians over all but the
//! first): env steps/s, rollout (policy inference, simulation + rendering, masks and
//! observation writing), update. The update's FLOPs are counted from the network: forward
//! `F` per sample, backward `2F` less the first convolution's skipped image gradient. The
//! peak is `docir_policy::peak::fma_peak` on the same number of threads, measured first.
//! The last line printed is a JSON object.

use core::time::Duration;

use anyhow::Result;
use clap::Parser;
use docir_policy::actor_critic::PolicyConfig;
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::PpoConfig;
use docir_policy::train::{run, RunOptions};
use docir_policy::PolicyError;
use docir_sim::config::{EnvConfig, TargetMode, TaskKind};
use docir_sim::env::SimEnv;

#[derive(Parser, Debug)]
#[command(about = "Training-run throughput with a per-phase breakdown")]
struct Args {
    /// Threads (the rayon pool of the run; the grid runs one per run).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Env steps to train.
    #[arg(long, default_value_t = 16_384)]
    steps: u64,
    /// Evaluate every this many env steps (0: never; the grid's Table 1 uses 25,000).
    #[arg(long, default_value_t = 0)]
    eval_every: u64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 50)]
    eval_episodes: usize,
    /// Method.
    #[arg(long, default_value = "docir")]
    method: Method,
    /// Run seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// cpu | cuda | cuda:N (CUDA needs a build with `--features cuda`). Off the CPU the
    /// update's fraction of the CPU's FMA peak is not reported.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Only measure the FMA peak.
    #[arg(long)]
    peak_only: bool,
    /// Print a JSON object as the last line.
    #[arg(long)]
    json: bool,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Forward FLOPs per sample, and those of the first convolution (whose image gradient the
/// backward skips), from the network's config.
fn forward_flops(cfg: &PolicyConfig, agent: &docir_policy::ActorCritic) -> Result<(f64, f64)> {
    let spec = &cfg.obs;
    let images = (spec.views() * spec.groups()) as f64;
    let enc = &cfg.encoder;
    let conv0 = {
        let maps = enc.feature_maps()?;
        let l = enc.kind.layers()[0];
        let (o, h, w) = maps[0];
        2.0 * (h * w * o * enc.in_channels * l.kernel * l.kernel) as f64
    };
    let mut f = images * enc.flops_per_image()? as f64;
    // Every other matrix product: 2 · in · out per sample (the encoders' own are counted
    // per image above; embeddings are lookups).
    for (name, var) in agent.named_vars() {
        if name.ends_with(".weight")
            && var.dims().len() == 2
            && !name.starts_with("enc_")
            && !name.contains("embed")
        {
            f += 2.0 * var.elem_count() as f64;
        }
    }
    Ok((f, images * conv0))
}

fn main() -> Result<()> {
    docir_policy::tune_allocator();
    docir_policy::candle_ops_inline();
    let a = Args::parse();
    // Before candle or rayon start a pool.
    std::env::set_var("RAYON_NUM_THREADS", a.threads.max(1).to_string());
    let device = docir_policy::device(&a.device)?;
    let peak = docir_policy::peak::fma_peak(a.threads, Duration::from_millis(500));
    println!(
        "FMA peak: {:.1} GFLOP/s on {} thread(s) ({} lanes)",
        peak.gflops, peak.threads, peak.lanes
    );
    if a.peak_only {
        if a.json {
            println!(
                "{}",
                serde_json::json!({"threads": a.threads, "fma_peak_gflops": peak.gflops, "lanes": peak.lanes})
            );
        }
        return Ok(());
    }
    let env = EnvConfig {
        task: TaskKind::Pick,
        target: TargetMode::Varying,
        cubes: 2,
        plates: 1,
        width: 64,
        height: 64,
        render: a.method != Method::State,
        ..EnvConfig::default()
    };
    let mut spec = ObsSpec::new(a.method, env.width, env.height, env.num_objects());
    spec.state_dim = env.state_dim();
    let policy = PolicyConfig::new(spec);
    let ppo = PpoConfig {
        total_timesteps: a.steps,
        seed: a.seed,
        ..PpoConfig::default()
    };
    let (num_envs, num_steps, epochs) = (ppo.num_envs, ppo.num_steps, ppo.update_epochs);
    let mut opts = RunOptions::new(policy.clone(), env, ppo);
    opts.eval_every = a.eval_every;
    opts.eval_episodes = a.eval_episodes;
    let out = std::env::temp_dir().join(format!("docir-bench-train-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let mut rows: Vec<std::collections::HashMap<String, f64>> = Vec::new();
    let summary = run(
        opts,
        &out,
        false,
        &device,
        |cfg| SimEnv::new(cfg.clone()).map_err(PolicyError::Sim),
        &mut |p| rows.push(p.metrics.iter().map(|(k, v)| (k.clone(), *v)).collect()),
    )?;
    let agent = docir_policy::ActorCritic::new(policy.clone(), &device, 0)?;
    let (f, conv0) = forward_flops(&policy, &agent)?;
    let _ = std::fs::remove_dir_all(&out);
    let col = |k: &str| -> f64 {
        median(
            rows.iter()
                .skip(1)
                .map(|r| r.get(k).copied().unwrap_or(f64::NAN))
                .collect(),
        )
    };
    let batch = (num_envs * num_steps) as f64;
    let (sps, rollout, env_s, obs_s, policy_s, update) = (
        col("charts/SPS"),
        col("charts/rollout_s"),
        col("charts/env_s"),
        col("charts/obs_s"),
        col("charts/policy_s"),
        col("charts/update_s"),
    );
    let update_flops = epochs as f64 * batch * (3.0 * f - conv0);
    let update_gflops = update_flops / update / 1e9;
    let infer_gflops = batch * f / policy_s / 1e9;
    let iter = rollout + update;
    println!(
        "{} iterations of {batch} env steps, {:.0} s: median {sps:.0} env steps/s",
        rows.len(),
        summary.elapsed_s
    );
    println!(
        "per iteration: rollout {rollout:.3} s (policy {policy_s:.3}, sim + render {env_s:.3}, \
         masks + obs {obs_s:.3}), update {update:.3} s ({:.0} % of the iteration)",
        100.0 * update / iter
    );
    // The CPU's peak says nothing about a GPU's update.
    let of_peak = device.is_cpu().then(|| update_gflops / peak.gflops);
    println!(
        "network: {:.2} MFLOP/sample forward on {}; update {update_gflops:.1} GFLOP/s ({}), \
         inference {infer_gflops:.1} GFLOP/s",
        f / 1e6,
        a.device,
        of_peak.map_or(
            "the CPU's FMA peak does not apply".to_string(),
            |x| format!("{:.0} % of the FMA peak", 100.0 * x)
        ),
    );
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "threads": a.threads,
                "device": a.device,
                "steps": summary.global_step,
                "iterations": rows.len(),
                "env_steps_per_s": sps,
                "rollout_s": rollout,
                "policy_s": policy_s,
                "env_s": env_s,
                "obs_s": obs_s,
                "update_s": update,
                "mflop_per_sample_fwd": f / 1e6,
                "update_gflops": update_gflops,
                "inference_gflops": infer_gflops,
                "fma_peak_gflops": peak.gflops,
                "update_fraction_of_peak": of_peak,
                "elapsed_s": summary.elapsed_s,
            })
        );
    }
    Ok(())
}
