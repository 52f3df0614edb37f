//! A training run on disk: PPO iterations, periodic evaluation, `latest` and `best`
//! checkpoints, `metrics.csv` and `learning_curve.png` under one output directory, and
//! resume after a kill. The `train` example is a thin command line over [`run`].
//!
//! ```text
//! OUT/
//!   run.json              the options the run was started with
//!   metrics.csv           one row per iteration (one series: see resume below)
//!   learning_curve.png    rewritten as training goes
//!   latest.json           -> ckpt-latest-<step>/: training checkpoint (weights, config,
//!                            optimizer, counters, rng, training environments)
//!   best.json             -> ckpt-best-<step>/: the checkpoint with the best evaluation
//!                            success on the selection seeds so far
//!   summary.json          how the run ended
//! ```
//!
//! Checkpoint saves are crash-atomic ([`checkpoint::save_slot`]). `OUT/latest` and
//! `OUT/best` name the checkpoints for `evaluate` ([`checkpoint::resolve`]).
//!
//! **Selection and test.** The periodic evaluation, which picks `best`, runs the
//! *selection* seeds ([`SeedSet::Selection`]); its numbers (`eval/*` in `metrics.csv`,
//! `best_eval`, `final_eval`) are biased upwards for the checkpoint they chose and are not
//! results. Report `evaluate` on the *test* seeds, its default.
//!
//! **Resume.** With `resume`, a run continues from `latest`; `metrics.csv` is repaired (a
//! torn last line dropped) and cut back to the checkpoint's step, so the redone iterations
//! are not logged twice. A directory with progress (`metrics.csv` rows, a pointer or any
//! checkpoint directory) but no readable `latest` is refused
//! ([`PolicyError::NoCheckpointToResume`]) rather than restarted from step 0. A fresh run
//! saves a step-0 `latest` before its first row, so only damage leads there.
//!
//! A resumed run is the run never stopped, bit for bit: `latest` holds, beside the weights,
//! optimiser, counters and rng, a snapshot of the training environments and the rollout
//! state between iterations ([`checkpoint::ResumeState`]). A checkpoint without them
//! (written before they were kept, or by environments that keep no snapshot) still resumes,
//! with its environments restarted on new seeds, and says so in the run's notes.

use alloc::string::ToString;
use alloc::vec::Vec;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Device;
use docir_sim::config::EnvConfig;
use docir_sim::env::Env;
use serde::{Deserialize, Serialize};

use crate::actor_critic::{ActorCritic, PolicyConfig};
use crate::checkpoint::{self, ResumeState, Slot};
use crate::eval::{evaluate_set, train_seed_base, EvalResult, SeedSet};
use crate::metrics::{self, dedup_resumed, read_metrics, MetricsLog};
use crate::plot::plot_learning_curve;
use crate::ppo::{Metrics, Ppo, PpoConfig};
use crate::venv::{EnvPool, VectorEnv};
use crate::{PolicyError, Result};

/// Options of a run (saved as `run.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunOptions {
    /// The network and observation spec.
    pub policy: PolicyConfig,
    /// The training environment.
    pub env: EnvConfig,
    /// PPO hyperparameters.
    pub ppo: PpoConfig,
    /// Evaluate every this many env steps (0: only at the end).
    pub eval_every: u64,
    /// Episodes per evaluation.
    pub eval_episodes: usize,
    /// Environments an evaluation runs in parallel.
    pub eval_envs: usize,
    /// Save `latest/` every this many iterations.
    pub checkpoint_every: u64,
    /// Redraw the learning curve every this many iterations.
    pub plot_every: u64,
    /// Stop once a selection evaluation reaches this success rate (its checkpoint is `best`
    /// and `latest`); `None`: train for `ppo.total_timesteps`.
    #[serde(default)]
    pub stop_at_success: Option<f64>,
    /// Episodes of the held-out test evaluation run on the final policy (0: none). Not part
    /// of the run's wall-clock time.
    #[serde(default)]
    pub test_episodes: usize,
}

impl RunOptions {
    /// Options with the defaults of everything but the network, env and PPO config.
    pub fn new(policy: PolicyConfig, env: EnvConfig, ppo: PpoConfig) -> Self {
        Self {
            policy,
            env,
            ppo,
            eval_every: 100_000,
            eval_episodes: 100,
            eval_envs: 25,
            checkpoint_every: 5,
            plot_every: 5,
            stop_at_success: None,
            test_episodes: 0,
        }
    }
}

/// What a progress callback sees after each iteration.
#[derive(Debug, Clone)]
pub struct Progress<'a> {
    /// The iteration's metrics (eval keys when it evaluated).
    pub metrics: &'a Metrics,
    /// Env steps so far.
    pub global_step: u64,
    /// Env steps the run aims for.
    pub total_steps: u64,
    /// The latest evaluation, if any.
    pub last_eval: Option<EvalResult>,
    /// Best evaluation success so far and its step.
    pub best_eval: Option<(f64, u64)>,
    /// What resuming repaired or noticed (a torn `metrics.csv` line dropped, rows cut back
    /// to the checkpoint): for the person running it; empty but on the first iteration.
    pub notes: &'a [String],
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    /// Env steps trained.
    pub global_step: u64,
    /// Wall-clock seconds (all segments of a resumed run).
    pub elapsed_s: f64,
    /// Final evaluation (selection seeds: not a result to report).
    pub final_eval: Option<EvalResult>,
    /// Best evaluation success and its step (selection seeds: not a result to report).
    pub best_eval: Option<(f64, u64)>,
    /// The output directory.
    pub out: PathBuf,
    /// What resuming repaired or noticed.
    #[serde(default)]
    pub notes: Vec<String>,
    /// A selection evaluation reached [`RunOptions::stop_at_success`] and the run stopped
    /// there.
    #[serde(default)]
    pub reached: bool,
    /// The held-out test evaluation of the final policy ([`RunOptions::test_episodes`]).
    #[serde(default)]
    pub test_eval: Option<EvalResult>,
}

/// What a checkpoint needs to continue `pool` and the rollout exactly, where the pool's
/// environments keep snapshots.
fn resume_state(pool: &dyn VectorEnv, ppo: &Ppo) -> Option<ResumeState> {
    Some(ResumeState {
        envs: pool.snapshot()?,
        rollout: ppo.rollout_state(),
    })
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| PolicyError::format(path, e))?;
    std::fs::write(path, text).map_err(|e| PolicyError::io(path, e))
}

/// Trains (or, with `resume`, continues) a run in `out`. `make_env` builds one
/// environment from the run's env config; `progress` is called after every iteration.
///
/// A fresh run refuses a directory that already holds one (pass `resume`). With `resume`:
/// a directory without progress starts afresh; one whose `latest` checkpoint loads
/// continues it, taking the network, env and PPO config from `out/run.json` (only
/// `ppo.total_timesteps` may grow, from `opts`), the training environments continuing from
/// the checkpoint's snapshot (restarted with new seeds where it has none), and repairing and
/// cutting `metrics.csv` back to the checkpoint's step ([`metrics::repair`]); anything else
/// is refused.
///
/// # Errors
/// [`PolicyError::NoCheckpointToResume`] for a run with progress but no readable `latest`;
/// [`PolicyError::CorruptMetrics`] for a `metrics.csv` corrupt before its last line; I/O,
/// config, simulator and candle errors.
pub fn run<E, F>(
    mut opts: RunOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    make_env: F,
    progress: &mut dyn FnMut(&Progress<'_>),
) -> Result<RunSummary>
where
    E: Env + Send,
    F: Fn(&EnvConfig) -> Result<E>,
{
    let t0 = Instant::now();
    let run_json = out.join("run.json");
    let metrics_csv = out.join("metrics.csv");
    std::fs::create_dir_all(out).map_err(|e| PolicyError::io(out, e))?;
    // What the directory holds already.
    let mut found = Vec::new();
    let rows = metrics::count_rows(&metrics_csv)?;
    if rows > 0 {
        found.push(alloc::format!("{} with {rows} rows", metrics_csv.display()));
    }
    found.extend(checkpoint::describe_checkpoints(out));
    if !resume && (!found.is_empty() || metrics_csv.exists()) {
        return Err(PolicyError::Config(alloc::format!(
            "{} already holds a run: pass --resume to continue it, or choose another --out",
            out.display()
        )));
    }
    let refuse = |reason: String| PolicyError::NoCheckpointToResume {
        dir: out.to_path_buf(),
        found: found.clone(),
        reason,
    };
    let latest = if resume && !found.is_empty() {
        match checkpoint::slot_dir(out, Slot::Latest) {
            Ok(Some(dir)) => Some(dir),
            Ok(None) => {
                return Err(refuse(alloc::format!(
                    "no {} and no latest/ directory",
                    Slot::Latest.pointer(out).display()
                )))
            }
            Err(e) => return Err(refuse(e.to_string())),
        }
    } else {
        None
    };
    if latest.is_some() {
        let text = std::fs::read_to_string(&run_json)
            .map_err(|e| refuse(alloc::format!("{}: {e}", run_json.display())))?;
        let saved: RunOptions = serde_json::from_str(&text)
            .map_err(|e| refuse(alloc::format!("{}: {e}", run_json.display())))?;
        let total = opts.ppo.total_timesteps.max(saved.ppo.total_timesteps);
        opts = RunOptions {
            ppo: PpoConfig {
                total_timesteps: total,
                ..saved.ppo.clone()
            },
            ..saved
        };
    } else if resume && metrics_csv.exists() {
        // No rows: a header (or a torn one) from a run killed before its first iteration.
        std::fs::remove_file(&metrics_csv).map_err(|e| PolicyError::io(&metrics_csv, e))?;
    }
    write_json(&run_json, &opts)?;

    let agent = ActorCritic::new(opts.policy.clone(), device, opts.ppo.seed)?;
    let mut ppo = Ppo::new(opts.ppo.clone(), agent)?;
    let mut best_eval = None;
    let mut elapsed_before = 0.0;
    let mut restarts = 0;
    let mut notes = Vec::new();
    let mut saved_envs = None;
    if let Some(dir) = &latest {
        let mut state = checkpoint::load_training(dir, &mut ppo)
            .map_err(|e| refuse(alloc::format!("{}: {e}", dir.display())))?;
        saved_envs = state.resume.take();
        best_eval = state.best_eval;
        elapsed_before = state.elapsed_s;
        restarts = state.iteration.max(1);
        notes.push(alloc::format!(
            "resumed from {} at step {}",
            dir.display(),
            state.global_step
        ));
        // What `best` holds on disk is the truth about the best so far: a kill between
        // the two saves of one iteration can leave it ahead of latest's record.
        if let Ok(Some(b)) = checkpoint::slot_dir(out, Slot::Best) {
            if let Ok(bs) = checkpoint::read_train_state(&b) {
                if bs.best_eval != best_eval {
                    notes.push(alloc::format!(
                        "best holds {:?} (selection success, step), latest recorded {:?}: \
                         keeping best's",
                        bs.best_eval,
                        best_eval
                    ));
                    best_eval = bs.best_eval;
                }
            }
        }
        notes.extend(metrics::repair(&metrics_csv, Some(state.global_step))?);
    }
    // Without a snapshot of the envs, a resumed run's episodes take seeds no earlier segment
    // used (`restarts`); with one, the seed scheme continues from it.
    let mut pool = EnvPool::from_envs(
        (0..opts.ppo.num_envs)
            .map(|_| make_env(&opts.env))
            .collect::<Result<Vec<_>>>()?,
        train_seed_base(opts.ppo.seed, restarts),
    );
    let mut eval_envs = (0..opts.eval_envs.clamp(1, opts.eval_episodes.max(1)))
        .map(|_| make_env(&opts.env))
        .collect::<Result<Vec<_>>>()?;
    const RESTART: &str = "the environments restart with new seeds, so this run will not be \
                           bit-identical to one never stopped";
    match saved_envs {
        Some(saved) => match ppo.resume(&mut pool, &saved.envs, saved.rollout) {
            Ok(()) => notes.push(
                "the training environments continue from the checkpoint's snapshot".to_string(),
            ),
            Err(e) => {
                notes.push(alloc::format!(
                    "the checkpoint's environments do not restore ({e}): {RESTART}"
                ));
                ppo.start(&mut pool)?;
            }
        },
        None => {
            if latest.is_some() {
                notes.push(alloc::format!(
                    "the checkpoint holds no environment state (saved before checkpoints kept \
                     it, or by environments that keep none): {RESTART}"
                ));
            }
            ppo.start(&mut pool)?;
        }
    }
    if latest.is_none() {
        // A fresh run commits its step-0 state before it logs anything: from its first
        // row on, the directory always holds a checkpoint to resume from.
        let resume = resume_state(&pool, &ppo);
        checkpoint::save_slot(
            out,
            Slot::Latest,
            &ppo,
            &opts.env,
            None,
            0.0,
            resume.as_ref(),
        )?;
    }
    let mut log = MetricsLog::open(&metrics_csv)?;
    let curve = out.join("learning_curve.png");
    let title = alloc::format!(
        "{} on {:?} ({} cubes, {} plates, {:?} target), seed {}",
        opts.policy.obs.method,
        opts.env.task,
        opts.env.cubes,
        opts.env.plates,
        opts.env.target,
        opts.ppo.seed
    );
    let batch = ppo.derived().batch_size as u64;
    let eval_every_iters = if opts.eval_every == 0 {
        0
    } else {
        opts.eval_every.div_ceil(batch).max(1)
    };
    let mut last_eval = None;
    let elapsed = |t0: &Instant| elapsed_before + t0.elapsed().as_secs_f64();
    let redraw = |log: &MetricsLog| -> Result<()> {
        let rows = dedup_resumed(&read_metrics(log.path())?);
        plot_learning_curve(&rows, &curve, &title)
    };
    let mut it_first = true;
    let mut reached = false;
    while !ppo.done() && !reached {
        let mut metrics = ppo.iterate(&mut pool)?;
        let last = ppo.done();
        let it = ppo.iteration;
        if last || (eval_every_iters > 0 && it % eval_every_iters == 0) {
            let r = evaluate_set(
                &ppo.agent,
                &mut eval_envs,
                opts.eval_episodes,
                SeedSet::Selection,
                0,
            )?;
            metrics.insert("eval/success_rate".to_string(), r.success_rate);
            metrics.insert("eval/mean_return".to_string(), r.mean_return);
            metrics.insert("eval/mean_length".to_string(), r.mean_length);
            metrics.insert("eval/episodes".to_string(), r.episodes as f64);
            if best_eval.is_none_or(|(b, _)| r.success_rate > b) {
                best_eval = Some((r.success_rate, ppo.global_step));
                log.sync()?;
                // Only `latest` is resumed from: `best` keeps no environments.
                checkpoint::save_slot(
                    out,
                    Slot::Best,
                    &ppo,
                    &opts.env,
                    best_eval,
                    elapsed(&t0),
                    None,
                )?;
            }
            reached = opts.stop_at_success.is_some_and(|x| r.success_rate >= x);
            last_eval = Some(r);
        }
        metrics.insert("charts/elapsed_s".to_string(), elapsed(&t0));
        log.append(&metrics)?;
        let last = last || reached;
        if last || it % opts.checkpoint_every.max(1) == 0 {
            // The rows up to this step are durable before the checkpoint that resumes
            // after them (resume cuts back rows past the checkpoint, never misses one).
            log.sync()?;
            let resume = resume_state(&pool, &ppo);
            checkpoint::save_slot(
                out,
                Slot::Latest,
                &ppo,
                &opts.env,
                best_eval,
                elapsed(&t0),
                resume.as_ref(),
            )?;
        }
        if last || it % opts.plot_every.max(1) == 0 {
            redraw(&log)?;
        }
        progress(&Progress {
            metrics: &metrics,
            global_step: ppo.global_step,
            total_steps: ppo.derived().num_iterations * batch,
            last_eval,
            best_eval,
            notes: if it_first { &notes } else { &[] },
        });
        it_first = false;
    }
    let elapsed_s = elapsed(&t0);
    let test_eval = if opts.test_episodes > 0 {
        Some(evaluate_set(
            &ppo.agent,
            &mut eval_envs,
            opts.test_episodes,
            SeedSet::Test,
            0,
        )?)
    } else {
        None
    };
    let summary = RunSummary {
        global_step: ppo.global_step,
        elapsed_s,
        final_eval: last_eval,
        best_eval,
        out: out.to_path_buf(),
        notes,
        reached,
        test_eval,
    };
    write_json(&out.join("summary.json"), &summary)?;
    Ok(summary)
}
