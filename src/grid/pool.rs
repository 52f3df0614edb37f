//! The local job pool of `grid run`: up to N jobs at a time, each a child process
//! (`<grid> job --spec … --stage … --index …`, the same command a Slurm array task runs),
//! started once its dependencies have finished, with its output appended to a log file per
//! run. Killing the pool at any moment loses at most what each run did since its last
//! checkpoint: a restarted pool skips finished runs, resumes the others, and waits for runs
//! an orphaned child still holds.

use core::time::Duration;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use super::{last_metrics_step, GridError, GridSpec, Job, Stage};

/// Exit status of a `job` whose run directory another process holds.
pub const BUSY_EXIT: i32 = 75;

/// How the pool ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PoolReport {
    /// Jobs finished (now or before).
    pub done: usize,
    /// Jobs that failed, with their log files.
    pub failed: Vec<(String, PathBuf)>,
    /// Jobs not run because a dependency failed.
    pub blocked: usize,
}

/// One line of progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoolProgress {
    /// Jobs finished.
    pub done: usize,
    /// All jobs.
    pub total: usize,
    /// Jobs running.
    pub running: usize,
    /// Env steps per second over the running jobs (smoothed).
    pub env_steps_per_s: f64,
    /// Seconds to go at that rate, if known.
    pub eta_s: Option<f64>,
}

#[derive(Debug)]
enum Slot {
    Waiting,
    Running(Child),
    Done,
    Failed,
}

/// Where a job's output goes.
pub fn log_path(spec: &GridSpec, job: &Job) -> PathBuf {
    match job {
        Job::Train(k) => spec.run_dir(k).join("log.txt"),
        Job::Bank(c) => spec.bank_path(c).with_extension("log"),
    }
}

fn index_of(spec: &GridSpec, job: &Job) -> (Stage, usize) {
    let stage = job.stage();
    let i = spec
        .stage_jobs(stage)
        .iter()
        .position(|j| j == job)
        .unwrap_or(0);
    (stage, i)
}

/// Env steps done so far by a training job (0 for banks).
fn steps_of(spec: &GridSpec, job: &Job) -> u64 {
    match job {
        Job::Train(k) => last_metrics_step(&spec.run_dir(k)).unwrap_or(0),
        Job::Bank(_) => 0,
    }
}

fn budget_of(spec: &GridSpec, job: &Job) -> u64 {
    match job {
        Job::Train(k) => spec.budget_of(k),
        Job::Bank(_) => 0,
    }
}

/// Runs every job of `spec` with up to `workers` children of `exe`, the spec read from
/// `spec_path` by each child. `progress` is called about once a second.
///
/// # Errors
/// [`GridError::Io`] when a child or its log cannot be started.
pub fn run_pool(
    spec: &GridSpec,
    spec_path: &Path,
    exe: &Path,
    workers: usize,
    progress: &mut dyn FnMut(&PoolProgress),
) -> Result<PoolReport, GridError> {
    super::restore(spec)?;
    let jobs = spec.jobs_by_priority();
    let mut slots: Vec<Slot> = jobs
        .iter()
        .map(|j| {
            if spec.is_done(j) {
                Slot::Done
            } else {
                Slot::Waiting
            }
        })
        .collect();
    let index: HashMap<Job, usize> = jobs.iter().enumerate().map(|(i, j)| (*j, i)).collect();
    let mut failed = Vec::new();
    let mut retry_at: HashMap<usize, Instant> = HashMap::new();
    let mut last_steps: Option<(Instant, u64)> = None;
    let mut rate = 0.0f64;
    loop {
        // Reap finished children.
        for (i, slot) in slots.iter_mut().enumerate() {
            if let Slot::Running(child) = slot {
                if let Some(status) = child.try_wait().map_err(|e| GridError::Io {
                    path: jobs[i].to_string(),
                    message: e.to_string(),
                })? {
                    *slot = if status.success() && spec.is_done(&jobs[i]) {
                        Slot::Done
                    } else if status.code() == Some(BUSY_EXIT) {
                        // Another process works in this run: look again later.
                        retry_at.insert(i, Instant::now() + Duration::from_secs(5));
                        Slot::Waiting
                    } else {
                        failed.push((jobs[i].to_string(), log_path(spec, &jobs[i])));
                        Slot::Failed
                    };
                }
            }
        }
        // A job whose dependency failed can never run.
        let blocked = |slots: &[Slot], j: &Job| -> bool {
            spec.deps(j).iter().any(|d| {
                index
                    .get(d)
                    .is_some_and(|&k| matches!(slots[k], Slot::Failed))
            })
        };
        let mut blocked_count = 0;
        let mut running = slots
            .iter()
            .filter(|s| matches!(s, Slot::Running(_)))
            .count();
        for i in 0..jobs.len() {
            if !matches!(slots[i], Slot::Waiting) {
                continue;
            }
            if blocked(&slots, &jobs[i]) {
                blocked_count += 1;
                continue;
            }
            if running >= workers.max(1) {
                continue;
            }
            if retry_at.get(&i).is_some_and(|t| Instant::now() < *t) {
                continue;
            }
            let ready = spec.deps(&jobs[i]).iter().all(|d| {
                index
                    .get(d)
                    .is_some_and(|&k| matches!(slots[k], Slot::Done))
            });
            if !ready {
                continue;
            }
            slots[i] = Slot::Running(spawn(spec, spec_path, exe, &jobs[i])?);
            running += 1;
        }
        let done = slots.iter().filter(|s| matches!(s, Slot::Done)).count();
        // Throughput over all training runs' metrics (what the running jobs add).
        let now = Instant::now();
        let steps: u64 = jobs.iter().map(|j| steps_of(spec, j)).sum();
        if let Some((t, s)) = last_steps {
            let dt = now.duration_since(t).as_secs_f64();
            if dt >= 5.0 {
                let r = steps.saturating_sub(s) as f64 / dt;
                rate = if rate == 0.0 { r } else { 0.7 * rate + 0.3 * r };
                last_steps = Some((now, steps));
            }
        } else {
            last_steps = Some((now, steps));
        }
        let remaining: u64 = jobs
            .iter()
            .zip(&slots)
            .filter(|(_, s)| !matches!(s, Slot::Done | Slot::Failed))
            .map(|(j, _)| budget_of(spec, j).saturating_sub(steps_of(spec, j)))
            .sum();
        progress(&PoolProgress {
            done,
            total: jobs.len(),
            running,
            env_steps_per_s: rate,
            eta_s: (rate > 0.0).then(|| remaining as f64 / rate),
        });
        let waiting = slots.iter().filter(|s| matches!(s, Slot::Waiting)).count();
        if running == 0 && waiting == blocked_count {
            return Ok(PoolReport {
                done,
                failed,
                blocked: blocked_count,
            });
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn spawn(spec: &GridSpec, spec_path: &Path, exe: &Path, job: &Job) -> Result<Child, GridError> {
    let (stage, i) = index_of(spec, job);
    // Before the log is opened: a run moved aside takes its log with it.
    let aside = match job {
        Job::Train(k) => super::exec::set_aside_if_stale(spec, k)?,
        Job::Bank(_) => None,
    };
    let log = log_path(spec, job);
    if let Some(d) = log.parent() {
        std::fs::create_dir_all(d).map_err(|e| GridError::Io {
            path: d.display().to_string(),
            message: e.to_string(),
        })?;
    }
    let open = || {
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .map_err(|e| GridError::Io {
                path: log.display().to_string(),
                message: e.to_string(),
            })
    };
    let (mut out, err) = (open()?, open()?);
    if let Some((dir, trained)) = aside {
        use std::io::Write as _;
        let _ = writeln!(
            out,
            "{job}: trained with reward {trained}: moved to {}",
            dir.display()
        );
    }
    Command::new(exe)
        .arg("job")
        .arg("--spec")
        .arg(spec_path)
        .args(["--stage", stage.name(), "--index", &i.to_string()])
        .env("RAYON_NUM_THREADS", spec.threads.to_string())
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err)
        .spawn()
        .map_err(|e| GridError::Io {
            path: exe.display().to_string(),
            message: e.to_string(),
        })
}
