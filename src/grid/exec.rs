//! Running one job of the grid in this process: a training run (train, then evaluate the
//! best checkpoint on the test episodes and write `result.json`) or a Place start-state
//! bank (the best Pick DOCIR policy of the cell, run until enough episodes succeeded).

use std::path::Path;

use candle_core::Device;
use docir_policy::actor_critic::PolicyConfig;
use docir_policy::checkpoint::{load_policy, slot_dir, Slot};
use docir_policy::eval::{evaluate_set, SeedSet};
use docir_policy::obs::{Method, ObsBatch, ObsEncoder, ObsSpec};
use docir_policy::ppo::PpoConfig;
use docir_policy::train::{run, RunOptions};
use docir_policy::PolicyError;
use docir_sim::config::{EnvConfig, TaskKind};
use docir_sim::env::{Action, Env as _, Observation, SimEnv};
use docir_sim::StateBank;

use super::{
    read_result, write_atomic, write_result, BankSource, Cell, GridError, GridSpec, Job, RunKey,
    RunLock, RunResult,
};

/// Seeds of the Pick episodes a Place bank is collected from.
pub const BANK_SEED_BASE: u64 = 9_000_000_000;

/// The checkpoint a run keeps as best (chosen on the selection episodes), or its latest when
/// no evaluation ran.
///
/// # Errors
/// A run directory with neither.
pub fn best_checkpoint(run: &Path) -> Result<std::path::PathBuf, PolicyError> {
    for slot in [Slot::Best, Slot::Latest] {
        if let Some(d) = slot_dir(run, slot)? {
            return Ok(d);
        }
    }
    Err(PolicyError::Config(format!(
        "{} has no checkpoint",
        run.display()
    )))
}

/// What running a job did.
#[derive(Debug, Clone, PartialEq)]
pub enum JobOutcome {
    /// It was finished already (valid result or bank): nothing was done.
    AlreadyDone,
    /// Another process holds the run directory's lock (an orphan or a twin task).
    Busy,
    /// It ran to the end now.
    Finished,
}

fn job_err(job: &Job, e: impl core::fmt::Display) -> GridError {
    GridError::Job {
        job: job.to_string(),
        message: e.to_string(),
    }
}

/// The simulator config of a run of the grid.
pub fn env_config(spec: &GridSpec, k: &RunKey) -> EnvConfig {
    let mut env = EnvConfig {
        task: k.task,
        target: k.target,
        cubes: k.cubes,
        plates: k.plates,
        width: spec.size,
        height: spec.size,
        ..EnvConfig::default()
    };
    env.render = k.method != Method::State;
    if k.task == TaskKind::Place {
        env.task_params.place_bank = Some(spec.bank_path(&Cell {
            task: TaskKind::Pick,
            ..k.cell()
        }));
    }
    env
}

/// The training options of a run, to its current budget ([`GridSpec::budget_of`]).
pub fn run_options(spec: &GridSpec, k: &RunKey) -> RunOptions {
    run_options_with_budget(spec, k, spec.budget_of(k))
}

/// The training options of a run trained to `total_timesteps`.
pub fn run_options_with_budget(spec: &GridSpec, k: &RunKey, total_timesteps: u64) -> RunOptions {
    let env = env_config(spec, k);
    let mut obs = ObsSpec::new(k.method, env.width, env.height, env.num_objects());
    obs.state_dim = env.state_dim();
    let policy = PolicyConfig::new(obs);
    let mut ppo = PpoConfig {
        total_timesteps,
        seed: k.seed,
        ..PpoConfig::default()
    };
    let o = &spec.ppo;
    ppo.num_envs = o.num_envs.unwrap_or(ppo.num_envs);
    ppo.num_steps = o.num_steps.unwrap_or(ppo.num_steps);
    ppo.num_minibatches = o.num_minibatches.unwrap_or(ppo.num_minibatches);
    ppo.update_epochs = o.update_epochs.unwrap_or(ppo.update_epochs);
    let mut opts = RunOptions::new(policy, env, ppo);
    opts.eval_every = spec.eval.every;
    opts.eval_episodes = spec.eval.selection_episodes;
    opts
}

/// Runs `job` to its end (or finds it done). `log` receives progress lines.
///
/// # Errors
/// [`GridError::Job`] when training, evaluation or the bank fail; I/O errors of the run's
/// files. A failed job leaves its checkpoints for the next attempt.
pub fn run_job(
    spec: &GridSpec,
    job: &Job,
    device: &Device,
    log: &mut dyn FnMut(&str),
) -> Result<JobOutcome, GridError> {
    if spec.is_done(job) {
        return Ok(JobOutcome::AlreadyDone);
    }
    for dep in spec.deps(job) {
        if !spec.is_done(&dep) {
            return Err(job_err(
                job,
                format!("waits for {dep}, which has not finished"),
            ));
        }
    }
    match job {
        Job::Train(k) => {
            // A run that ends still rising below `budget.extend.until` goes on at once, one
            // extension step at a time: one `grid job` (a pool worker, a Slurm array task)
            // trains its run to the final budget.
            let mut last = None;
            loop {
                let out = train(spec, job, k, device, log)?;
                if !matches!(out, JobOutcome::Finished) || spec.is_done(job) {
                    return Ok(out);
                }
                let steps = read_result(&spec.run_dir(k)).ok().map(|r| r.env_steps);
                if steps.is_none() || steps == last {
                    return Err(job_err(
                        job,
                        "finished short of its budget, without progress",
                    ));
                }
                last = steps;
            }
        }
        Job::Bank(c) => bank(spec, job, c, device, log),
    }
}

fn train(
    spec: &GridSpec,
    job: &Job,
    k: &RunKey,
    device: &Device,
    log: &mut dyn FnMut(&str),
) -> Result<JobOutcome, GridError> {
    let dir = spec.run_dir(k);
    if let Some((aside, trained)) = set_aside_if_stale(spec, k)? {
        log(&format!(
            "{job}: trained with reward {trained} (now {}): moved to {}",
            k.reward(),
            aside.display()
        ));
    }
    let Some(_lock) = RunLock::try_take(&dir)? else {
        return Ok(JobOutcome::Busy);
    };
    // Whatever a killed attempt left, a half-written result is not a result; a result short
    // of the spec's budget is continued from the run's checkpoints.
    if read_result(&dir).is_ok_and(|r| spec.is_final(k, &r)) {
        return Ok(JobOutcome::AlreadyDone);
    }
    let budget = spec.budget_of(k);
    let opts = run_options_with_budget(spec, k, budget);
    let resume = dir.join("run.json").exists();
    log(&format!(
        "{job}: {} to {budget} env steps{}",
        if resume { "resuming" } else { "training" },
        if budget > spec.base_budget(k) {
            " (extended: still rising below the spec's `budget.extend.until`)"
        } else {
            ""
        }
    ));
    let mut last_logged = 0u64;
    let summary = run(
        opts,
        &dir,
        resume,
        device,
        |cfg| SimEnv::new(cfg.clone()).map_err(PolicyError::Sim),
        &mut |p| {
            if p.global_step >= last_logged + 10_000 || p.global_step == p.total_steps {
                last_logged = p.global_step;
                let sps = p.metrics.get("charts/SPS").copied().unwrap_or(f64::NAN);
                log(&format!(
                    "{job}: step {} / {} ({sps:.0} env steps/s){}",
                    p.global_step,
                    p.total_steps,
                    p.last_eval
                        .map(|e| format!(", selection success {:.2}", e.success_rate))
                        .unwrap_or_default()
                ));
            }
        },
    )
    .map_err(|e| job_err(job, e))?;
    let (selection_success, best_step) = summary.best_eval.unwrap_or((f64::NAN, 0));
    let best = best_checkpoint(&dir).map_err(|e| job_err(job, e))?;
    let (agent, cfg) = load_policy(&best, device).map_err(|e| job_err(job, e))?;
    let n = spec.eval.test_episodes;
    let mut envs = (0..n.clamp(1, 25))
        .map(|_| SimEnv::new(cfg.env.clone()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| job_err(job, e))?;
    // Reported on the test episodes, never on the selection episodes that chose `best`.
    let r = evaluate_set(&agent, &mut envs, n, SeedSet::Test, 0).map_err(|e| job_err(job, e))?;
    let result = RunResult {
        env_steps: summary.global_step,
        wall_clock_s: summary.elapsed_s,
        best_step,
        selection_success,
        test_episodes: r.episodes,
        test_successes: r.successes,
        success: r.successes as f64 / r.episodes as f64,
        mean_length: r.mean_length,
        reward: docir_sim::task::reward_id(&cfg.env).into(),
        ..RunResult::of(k)
    };
    write_result(&dir, &result)?;
    log(&format!(
        "{job}: done, best at step {best_step} (selection {selection_success:.2}), test \
         success {:.2} on {n} episodes",
        result.success
    ));
    Ok(JobOutcome::Finished)
}

/// The reward a run directory's `run.json` was trained with, `None` if it cannot be read.
/// A Pick config written before the shaping was a setting has none, and was trained with
/// what is now [`docir_sim::config::PickShaping::GoalDistance`].
pub fn trained_reward(run_json: &Path) -> Option<String> {
    let text = std::fs::read_to_string(run_json).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let env = v.get("env")?;
    let mut cfg: EnvConfig = serde_json::from_value(env.clone()).ok()?;
    if env
        .get("task_params")
        .and_then(|t| t.get("pick_shaping"))
        .is_none()
    {
        cfg.task_params.pick_shaping = docir_sim::config::PickShaping::GoalDistance;
    }
    Some(docir_sim::task::reward_id(&cfg).to_string())
}

/// Moves `k`'s run directory aside when it was trained with another reward than `k`'s (it
/// is neither resumed nor reported, and nothing in it is lost): returns where it went and
/// the reward it had. `None` when there is no run, it is `k`'s, or another process holds it.
///
/// # Errors
/// [`GridError::Io`] when the directory cannot be locked or renamed.
pub fn set_aside_if_stale(
    spec: &GridSpec,
    k: &RunKey,
) -> Result<Option<(std::path::PathBuf, String)>, GridError> {
    let dir = spec.run_dir(k);
    let run_json = dir.join("run.json");
    if !run_json.exists() {
        return Ok(None);
    }
    let trained = trained_reward(&run_json).unwrap_or_else(|| "unknown-reward".into());
    if trained == k.reward() {
        return Ok(None);
    }
    // Renamed with its lock held (the lock follows the directory), so no other process
    // starts on it in between.
    let Some(_lock) = RunLock::try_take(&dir)? else {
        return Ok(None);
    };
    let aside = aside_dir(&dir, &trained);
    std::fs::rename(&dir, &aside).map_err(|e| GridError::Io {
        path: dir.display().to_string(),
        message: format!("moving a run trained with another reward aside: {e}"),
    })?;
    Ok(Some((aside, trained)))
}

/// `docir-s1.pick-goal-distance` beside `dir` (`-2`, `-3`, … if taken).
fn aside_dir(dir: &Path, reward: &str) -> std::path::PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let base = format!("{name}.{}", reward.replace('/', "-"));
    let mut p = dir.with_file_name(&base);
    let mut n = 2;
    while p.exists() {
        p = dir.with_file_name(format!("{base}-{n}"));
        n += 1;
    }
    p
}

fn bank(
    spec: &GridSpec,
    job: &Job,
    c: &Cell,
    device: &Device,
    log: &mut dyn FnMut(&str),
) -> Result<JobOutcome, GridError> {
    let path = spec.bank_path(c);
    let lock_dir = path.with_extension("lock.d");
    let Some(_lock) = RunLock::try_take(&lock_dir)? else {
        return Ok(JobOutcome::Busy);
    };
    if spec.bank.source == BankSource::Expert {
        return expert_bank(spec, job, c, &path, log);
    }
    // The best Pick DOCIR run of the cell, by its selection score (never by the test score).
    let mut best: Option<(f64, RunKey)> = None;
    for dep in spec.deps(job) {
        let Job::Train(k) = dep else { continue };
        let r = read_result(&spec.run_dir(&k))?;
        if best.as_ref().is_none_or(|(s, _)| r.selection_success > *s) {
            best = Some((r.selection_success, k));
        }
    }
    let Some((score, k)) = best else {
        return Err(job_err(job, "no Pick DOCIR run in this cell"));
    };
    let ckpt = best_checkpoint(&spec.run_dir(&k)).map_err(|e| job_err(job, e))?;
    log(&format!("{job}: from {k} (selection success {score:.2})"));
    let (agent, cfg) = load_policy(&ckpt, device).map_err(|e| job_err(job, e))?;
    let obs_spec = agent.config().obs.clone();
    let mut encoder = ObsEncoder::new(obs_spec.clone()).map_err(|e| job_err(job, e))?;
    let env = SimEnv::new(cfg.env.clone()).map_err(|e| job_err(job, e))?;
    let (bank, tried) = collect_bank(spec, job, c, env, &mut |_, obs| {
        let mut batch = ObsBatch::zeros(&obs_spec, 1);
        encoder.write(0, obs, &mut batch, 0)?;
        let tensors = batch.to_tensors(&obs_spec, agent.device())?;
        agent
            .act_deterministic(&tensors)?
            .into_iter()
            .next()
            .ok_or_else(|| PolicyError::Config("the policy returned no action".into()))
    })?;
    save_bank(job, &bank, tried, &path, &format!("{k}'s best policy"), log)
}

/// Runs Pick episodes with `act` until the bank is full or `max_episodes` were tried; the
/// state at each success goes in. Returns the bank and the episodes tried.
fn collect_bank(
    spec: &GridSpec,
    job: &Job,
    c: &Cell,
    mut env: SimEnv,
    act: &mut dyn FnMut(&SimEnv, &Observation) -> Result<Action, PolicyError>,
) -> Result<(StateBank, usize), GridError> {
    let mut bank = StateBank::new(c.cubes, c.plates);
    let mut tried = 0usize;
    while bank.states.len() < spec.bank.states && tried < spec.bank.max_episodes {
        let mut obs = env
            .reset(BANK_SEED_BASE + tried as u64)
            .map_err(|e| job_err(job, e))?;
        tried += 1;
        loop {
            let action = act(&env, &obs).map_err(|e| job_err(job, e))?;
            let step = env.step(&action).map_err(|e| job_err(job, e))?;
            if step.info.success {
                bank.push(env.state().clone())
                    .map_err(|e| job_err(job, e))?;
                break;
            }
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
    }
    Ok((bank, tried))
}

/// The bank from the scripted expert (smoke grids).
fn expert_bank(
    spec: &GridSpec,
    job: &Job,
    c: &Cell,
    path: &Path,
    log: &mut dyn FnMut(&str),
) -> Result<JobOutcome, GridError> {
    let cfg = EnvConfig {
        task: TaskKind::Pick,
        target: c.target,
        cubes: c.cubes,
        plates: c.plates,
        render: false,
        ..EnvConfig::default()
    };
    let mut env = SimEnv::new(cfg).map_err(|e| job_err(job, e))?;
    let seeds = (0..spec.bank.max_episodes as u64).map(|k| BANK_SEED_BASE + k);
    let (bank, tried) = StateBank::from_pick_successes(
        &mut env,
        &mut docir_sim::Expert::new(),
        seeds,
        spec.bank.states,
    )
    .map_err(|e| job_err(job, e))?;
    save_bank(job, &bank, tried, path, "the scripted expert", log)
}

fn save_bank(
    job: &Job,
    bank: &StateBank,
    tried: usize,
    path: &Path,
    from: &str,
    log: &mut dyn FnMut(&str),
) -> Result<JobOutcome, GridError> {
    if bank.states.is_empty() {
        return Err(job_err(
            job,
            format!("{from} succeeded in none of {tried} Pick episodes: no Place start states"),
        ));
    }
    let text = serde_json::to_vec(bank).map_err(|e| io_err_path(path, e))?;
    write_atomic(path, &text)?;
    log(&format!(
        "{job}: {} start states from {tried} Pick episodes of {from} ({:.2} success) → {}",
        bank.states.len(),
        bank.states.len() as f64 / tried as f64,
        path.display()
    ));
    Ok(JobOutcome::Finished)
}

fn io_err_path(path: &Path, e: impl core::fmt::Display) -> GridError {
    GridError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}
