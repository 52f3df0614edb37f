//! Train a policy with PPO on docir-sim.
//!
//! ```text
//! cargo run --release --example train -- --method docir --task pick --target varying \
//!     --cubes 2 --plates 1 --steps 2000000 --seed 1 --out runs/docir-pick-varying-2c1p-s1
//! ```
//!
//! Writes `metrics.csv`, `learning_curve.png` and the `latest` and `best` checkpoints
//! (`latest.json` / `best.json` pointers to `ckpt-*` directories, saved crash-atomically)
//! under `--out`. `best` is chosen on the *selection* seeds: report `evaluate --checkpoint
//! OUT/best`, which runs the disjoint *test* seeds, not the `eval` numbers printed here.
//! `--resume` continues a killed run there (and refuses a run with progress but no
//! readable checkpoint rather than start over); what it repaired is printed. The last line
//! printed is a JSON summary (`reached`, `env_steps`, `wall_s`, `selection_success`,
//! `test_success` among its keys). `--stop-at-success 0.9` ends the run at the first
//! selection evaluation at 0.9 or more; `--test-episodes 100` then scores it on held-out seeds.

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;
use docir_policy::actor_critic::PolicyConfig;
use docir_policy::encoder::{EncoderConfig, EncoderKind};
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::PpoConfig;
use docir_policy::train::{run, RunOptions};
use docir_policy::PolicyError;
use docir_sim::config::{EnvConfig, TargetMode, TaskKind};
use docir_sim::env::SimEnv;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser, Debug)]
#[command(about = "Train a DOCIR / OCR / Flat / ablation policy with PPO on docir-sim")]
struct Args {
    /// docir | ocr | flat | ablation-a | ablation-b | ablation-c | state
    #[arg(long, default_value = "docir")]
    method: Method,
    /// pick | place
    #[arg(long, default_value = "pick", value_parser = parse_task)]
    task: TaskKind,
    /// fixed | varying
    #[arg(long, default_value = "varying", value_parser = parse_target)]
    target: TargetMode,
    /// Cubes in the scene.
    #[arg(long, default_value_t = 2)]
    cubes: usize,
    /// Plates in the scene.
    #[arg(long, default_value_t = 1)]
    plates: usize,
    /// Image side (pixels).
    #[arg(long, default_value_t = 64)]
    size: usize,
    /// Env steps to train for.
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// Run seed (network init, sampling, episodes).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Evaluate every N env steps (0: only at the end).
    #[arg(long, default_value_t = 100_000)]
    eval_every: u64,
    /// Episodes per evaluation.
    #[arg(long, default_value_t = 100)]
    eval_episodes: usize,
    /// Stop once a selection evaluation reaches this success rate (keep that checkpoint);
    /// evaluate often (`--eval-every`) to stop close to the moment it is reached.
    #[arg(long)]
    stop_at_success: Option<f64>,
    /// Held-out test episodes run on the final policy after training (outside `wall_s`).
    #[arg(long, default_value_t = 0)]
    test_episodes: usize,
    /// Continue the run in --out from its latest checkpoint (refused when --out holds
    /// progress but no readable checkpoint).
    #[arg(long)]
    resume: bool,
    /// Parallel environments (default: PPO config default).
    #[arg(long)]
    num_envs: Option<usize>,
    /// Steps per env per rollout.
    #[arg(long)]
    num_steps: Option<usize>,
    /// Minibatches per epoch.
    #[arg(long)]
    num_minibatches: Option<usize>,
    /// Epochs per rollout.
    #[arg(long)]
    update_epochs: Option<usize>,
    /// Learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Discount.
    #[arg(long)]
    gamma: Option<f32>,
    /// Episode step limit (0: the task default).
    #[arg(long)]
    max_steps: Option<u32>,
    /// Image encoder: compact | nature-cnn.
    #[arg(long, default_value = "compact")]
    encoder: String,
    /// Environment TOML overriding the defaults (task/target/cubes/plates flags still apply).
    #[arg(long)]
    env_config: Option<PathBuf>,
    /// PPO config JSON (fields not given take their defaults; flags override it).
    #[arg(long)]
    ppo_config: Option<PathBuf>,
    /// cpu | cuda | cuda:N
    #[arg(long, default_value = "cpu")]
    device: String,
}

fn parse_task(s: &str) -> Result<TaskKind, String> {
    match s {
        "pick" => Ok(TaskKind::Pick),
        "place" => Ok(TaskKind::Place),
        _ => Err(format!("unknown task {s:?} (pick | place)")),
    }
}

fn parse_target(s: &str) -> Result<TargetMode, String> {
    match s {
        "fixed" => Ok(TargetMode::Fixed),
        "varying" => Ok(TargetMode::Varying),
        _ => Err(format!("unknown target mode {s:?} (fixed | varying)")),
    }
}

fn main() -> Result<()> {
    // Large tensors are made afresh every step: keep them in the heap (see its docs).
    docir_policy::tune_allocator();
    docir_policy::candle_ops_inline();
    let a = Args::parse();
    let device = docir_policy::device(&a.device)?;
    let mut env = match &a.env_config {
        Some(p) => EnvConfig::from_toml_file(p)?,
        None => EnvConfig::default(),
    };
    env.task = a.task;
    env.target = a.target;
    env.cubes = a.cubes;
    env.plates = a.plates;
    env.width = a.size;
    env.height = a.size;
    if let Some(m) = a.max_steps {
        env.max_steps = m;
    }
    env.render = a.method != Method::State;
    env.validate()?;

    let mut ppo: PpoConfig = match &a.ppo_config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => PpoConfig::default(),
    };
    ppo.total_timesteps = a.steps;
    ppo.seed = a.seed;
    if let Some(v) = a.num_envs {
        ppo.num_envs = v;
    }
    if let Some(v) = a.num_steps {
        ppo.num_steps = v;
    }
    if let Some(v) = a.num_minibatches {
        ppo.num_minibatches = v;
    }
    if let Some(v) = a.update_epochs {
        ppo.update_epochs = v;
    }
    if let Some(v) = a.lr {
        ppo.learning_rate = v;
    }
    if let Some(v) = a.gamma {
        ppo.gamma = v;
    }

    let mut spec = ObsSpec::new(a.method, env.width, env.height, env.num_objects());
    spec.state_dim = env.state_dim();
    let mut policy = PolicyConfig::new(spec);
    if a.encoder == "nature-cnn" {
        policy.encoder = EncoderConfig::nature_cnn(policy.obs.channels(), env.height, env.width);
    } else if a.encoder != "compact" {
        anyhow::bail!("unknown encoder {:?} (compact | nature-cnn)", a.encoder);
    }
    policy.encoder.kind = if a.encoder == "nature-cnn" {
        EncoderKind::NatureCnn
    } else {
        policy.encoder.kind
    };
    let mut opts = RunOptions::new(policy, env, ppo);
    opts.eval_every = a.eval_every;
    opts.eval_episodes = a.eval_episodes;
    if let Some(x) = a.stop_at_success {
        anyhow::ensure!(
            (0.0..=1.0).contains(&x),
            "--stop-at-success {x}: a success rate in 0..=1"
        );
    }
    opts.stop_at_success = a.stop_at_success;
    opts.test_episodes = a.test_episodes;

    let bar = ProgressBar::new(a.steps);
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:30}] {pos}/{len} steps  {msg}",
    )?);
    let summary = run(
        opts,
        &a.out,
        a.resume,
        &device,
        |cfg| SimEnv::new(cfg.clone()).map_err(PolicyError::Sim),
        &mut |p| {
            let m = p.metrics;
            let g = |k: &str| m.get(k).copied().unwrap_or(f64::NAN);
            bar.set_length(p.total_steps);
            bar.set_position(p.global_step);
            for n in p.notes {
                bar.println(format!("note: {n}"));
            }
            let eval = p
                .last_eval
                .map(|e| format!("  selection eval {:.2}", e.success_rate))
                .unwrap_or_default();
            bar.set_message(format!(
                "{:.0} steps/s  return {:.2}  success {:.2}{eval}",
                g("charts/SPS"),
                g("charts/episodic_return"),
                g("charts/success_rate"),
            ));
        },
    )?;
    bar.finish();
    // The summary, and the time-to-success figures under flat names.
    let mut out = serde_json::to_value(&summary)?;
    out["env_steps"] = summary.global_step.into();
    out["wall_s"] = summary.elapsed_s.into();
    out["selection_success"] = summary.final_eval.map(|e| e.success_rate).into();
    out["test_success"] = summary.test_eval.map(|e| e.success_rate).into();
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}
