//! The paper's experiment grid as one resumable job: a TOML spec, the runs it names, their
//! order (Pick DOCIR → a Place start-state bank per cell → every Place run of that cell),
//! one directory per run, and result files that say whether a run is finished.
//!
//! The same [`GridSpec::jobs`] list serves the local pool (`grid run`) and the Slurm arrays
//! (`grid slurm`): a job is named by its stage and its index in that stage, so an array task
//! `SLURM_ARRAY_TASK_ID` and a local worker run the same thing. Every job is resumable by
//! construction: a finished run (its `result.json` is complete and valid) is skipped, an
//! interrupted one resumes from its latest checkpoint, and a run directory is locked while a
//! process works in it, so a requeued or restarted job never races an orphaned one.

pub mod exec;
pub mod ood;
pub mod pool;

use core::fmt;
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use docir_policy::obs::Method;
use docir_sim::config::{TargetMode, TaskKind};
use serde::{Deserialize, Serialize};

/// What can be wrong with a grid spec, a run directory or a result.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GridError {
    /// The spec file cannot be read or parsed (unknown keys included).
    #[error("grid spec {path}: {message}")]
    Spec {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A value in the spec is invalid.
    #[error("grid spec: {0}")]
    Invalid(String),
    /// A job name that is not in the spec.
    #[error("no job {stage} #{index} in this grid (it has {count})")]
    NoSuchJob {
        /// The stage.
        stage: String,
        /// The index.
        index: usize,
        /// Jobs in that stage.
        count: usize,
    },
    /// A file of a run could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
    /// `grid collect` found fewer finished runs than the table it would replace lists.
    #[error(
        "{path} lists {existing} finished runs and only {found} are in the run directories and \
         the archive: refusing to replace it with fewer (restore the missing runs, or pass \
         --allow-fewer to replace it anyway)"
    )]
    FewerResults {
        /// The table.
        path: String,
        /// Runs it lists.
        existing: usize,
        /// Finished runs found now.
        found: usize,
    },
    /// A job's work failed (training, evaluation, the bank).
    #[error("{job}: {message}")]
    Job {
        /// The job.
        job: String,
        /// What failed.
        message: String,
    },
}

fn io_err(path: &Path, e: impl fmt::Display) -> GridError {
    GridError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Env-step budget per task.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// Env steps of a Pick run.
    pub pick: u64,
    /// Env steps of a Place run.
    pub place: u64,
    /// Runs still learning at their budget go on (none when absent).
    #[serde(default)]
    pub extend: Option<Extend>,
}

/// When a run that reached its budget goes on: its best selection success is below `until`
/// and it was found within the last `step` env steps (the curve is still rising). It then
/// continues from its checkpoints by `step` env steps at a time, up to `pick_max` /
/// `place_max`. A run whose curve is flat (a method that does not learn the cell) stops at
/// its budget, so the baselines are not given steps that would not change their row.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Extend {
    /// Selection success at which a run has converged enough (0, 1].
    pub until: f64,
    /// Env steps added each time.
    pub step: u64,
    /// Most env steps of a Pick run.
    pub pick_max: u64,
    /// Most env steps of a Place run.
    pub place_max: u64,
}

/// Evaluation cadence and episode counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Evaluate (on selection episodes) every this many env steps; the best is kept.
    pub every: u64,
    /// Selection episodes per evaluation (they choose the best checkpoint).
    pub selection_episodes: usize,
    /// Test episodes the best checkpoint is reported on (disjoint from the selection ones).
    pub test_episodes: usize,
}

/// Who makes the Place start states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BankSource {
    /// The best Pick DOCIR policy of the cell (the paper).
    #[default]
    Policy,
    /// The simulator's scripted expert (smoke tests: an untrained policy succeeds too
    /// rarely to make a bank in seconds).
    Expert,
}

/// The Place start-state banks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankSpec {
    /// Successful Pick terminal states per bank.
    pub states: usize,
    /// Pick episodes tried at most to collect them.
    pub max_episodes: usize,
    /// Who runs those Pick episodes.
    #[serde(default)]
    pub source: BankSource,
}

impl Default for BankSpec {
    /// What `grids/table1.toml` uses: 500 states from at most 5,000 episodes of the policy
    /// (a spec without Place runs needs no `[bank]`).
    fn default() -> Self {
        Self {
            states: 500,
            max_episodes: 5000,
            source: BankSource::default(),
        }
    }
}

/// PPO settings that differ from the defaults (`docir_policy::ppo::PpoConfig`).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpoOverrides {
    /// Parallel environments.
    pub num_envs: Option<usize>,
    /// Steps per env per rollout.
    pub num_steps: Option<usize>,
    /// Minibatches per epoch.
    pub num_minibatches: Option<usize>,
    /// Epochs per rollout.
    pub update_epochs: Option<usize>,
}

/// Slurm settings of the array jobs.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmSpec {
    /// `--time` of a Pick or Place run (`HH:MM:SS` or `D-HH:MM:SS`).
    pub time: String,
    /// `--time` of a bank job.
    #[serde(default)]
    pub bank_time: Option<String>,
    /// `--partition`, if any.
    #[serde(default)]
    pub partition: Option<String>,
    /// More `#SBATCH` lines, verbatim (e.g. `--account=…`).
    #[serde(default)]
    pub extra: Vec<String>,
}

/// A grid: every combination of tasks, target variants, scene sizes, methods and seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// A name for logs and job names.
    pub name: String,
    /// Root of the run directories (relative to the working directory).
    pub out: PathBuf,
    /// `pick`, `place`.
    pub tasks: Vec<String>,
    /// `fixed`, `varying`.
    pub targets: Vec<String>,
    /// `[cubes, plates]` per scene size.
    pub scenes: Vec<[usize; 2]>,
    /// Methods (`docir`, `ocr`, `flat`, `ablation-a|b|c`, `state`).
    pub methods: Vec<String>,
    /// Run seeds.
    pub seeds: Vec<u64>,
    /// Env steps per task.
    pub budget: Budget,
    /// Evaluation.
    pub eval: EvalSpec,
    /// Place start states.
    #[serde(default)]
    pub bank: BankSpec,
    /// Threads (cores) per run.
    pub threads: usize,
    /// Image side, pixels.
    #[serde(default = "default_size")]
    pub size: usize,
    /// PPO settings other than the defaults.
    #[serde(default)]
    pub ppo: PpoOverrides,
    /// Where `grid collect` writes the tables and archives finished results and banks (in git),
    /// from where a fresh checkout's `grid run` restores them instead of rerunning.
    #[serde(default = "default_results")]
    pub results: PathBuf,
    /// Slurm settings.
    #[serde(default)]
    pub slurm: SlurmSpec,
}

fn default_size() -> usize {
    64
}

fn default_results() -> PathBuf {
    PathBuf::from("docs/results")
}

/// One training run of the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RunKey {
    /// Pick or Place.
    pub task: TaskKind,
    /// Fixed or varying target.
    pub target: TargetMode,
    /// Cubes in the scene.
    pub cubes: usize,
    /// Plates in the scene.
    pub plates: usize,
    /// The method.
    pub method: Method,
    /// The seed.
    pub seed: u64,
}

/// A cell of the table: task, target variant and scene size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Cell {
    /// Pick or Place.
    pub task: TaskKind,
    /// Fixed or varying target.
    pub target: TargetMode,
    /// Cubes in the scene.
    pub cubes: usize,
    /// Plates in the scene.
    pub plates: usize,
}

/// The name of a task.
pub fn task_name(t: TaskKind) -> &'static str {
    match t {
        TaskKind::Pick => "pick",
        TaskKind::Place => "place",
    }
}

/// The name of a target variant.
pub fn target_name(t: TargetMode) -> &'static str {
    match t {
        TargetMode::Fixed => "fixed",
        TargetMode::Varying => "varying",
    }
}

impl Cell {
    /// The cell named `pick-varying-2c1p` (as [`Cell::dir_name`] writes it).
    ///
    /// # Errors
    /// [`GridError::Invalid`] naming what does not parse.
    pub fn parse(name: &str) -> Result<Self, GridError> {
        let bad = || {
            GridError::Invalid(format!(
                "cell `{name}`: expected TASK-TARGET-<cubes>c<plates>p, e.g. pick-varying-3c2p"
            ))
        };
        let mut parts = name.split('-');
        let (Some(task), Some(target), Some(scene), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(bad());
        };
        let (cubes, plates) = scene
            .strip_suffix('p')
            .and_then(|s| s.split_once('c'))
            .ok_or_else(bad)?;
        Ok(Cell {
            task: parse_task(task)?,
            target: parse_target(target)?,
            cubes: cubes.parse().map_err(|_| bad())?,
            plates: plates.parse().map_err(|_| bad())?,
        })
    }

    /// `pick-varying-2c1p`.
    pub fn dir_name(&self) -> String {
        format!(
            "{}-{}-{}c{}p",
            task_name(self.task),
            target_name(self.target),
            self.cubes,
            self.plates
        )
    }
}

impl RunKey {
    /// The run's table cell.
    pub fn cell(&self) -> Cell {
        Cell {
            task: self.task,
            target: self.target,
            cubes: self.cubes,
            plates: self.plates,
        }
    }

    /// The reward the run trains with ([`docir_sim::task::reward_id`] of its env config).
    pub fn reward(&self) -> &'static str {
        docir_sim::task::reward_id(&docir_sim::config::EnvConfig {
            task: self.task,
            ..docir_sim::config::EnvConfig::default()
        })
    }

    /// `pick-varying-2c1p/docir-s1`, relative to the grid's `out`.
    pub fn rel_dir(&self) -> PathBuf {
        PathBuf::from(self.cell().dir_name()).join(format!("{}-s{}", self.method.name(), self.seed))
    }
}

impl fmt::Display for RunKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.rel_dir().display())
    }
}

/// The stages, in dependency order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// Every Pick run.
    Pick,
    /// One Place start-state bank per (target, scene) with Place runs.
    Bank,
    /// Every Place run.
    Place,
}

impl Stage {
    /// All stages in order.
    pub const ALL: [Stage; 3] = [Stage::Pick, Stage::Bank, Stage::Place];

    /// `pick`, `bank`, `place`.
    pub fn name(&self) -> &'static str {
        match self {
            Stage::Pick => "pick",
            Stage::Bank => "bank",
            Stage::Place => "place",
        }
    }

    /// Parses a stage name.
    ///
    /// # Errors
    /// [`GridError::Invalid`] for anything else.
    pub fn parse(s: &str) -> Result<Self, GridError> {
        match s {
            "pick" => Ok(Stage::Pick),
            "bank" => Ok(Stage::Bank),
            "place" => Ok(Stage::Place),
            _ => Err(GridError::Invalid(format!(
                "unknown stage `{s}` (pick | bank | place)"
            ))),
        }
    }
}

/// One unit of work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Job {
    /// Train a run, then evaluate its best checkpoint on the test episodes.
    Train(RunKey),
    /// Build the Place start-state bank of a (target, scene) from its best Pick DOCIR run.
    Bank(Cell),
}

impl Job {
    /// The job's stage.
    pub fn stage(&self) -> Stage {
        match self {
            Job::Train(k) if k.task == TaskKind::Pick => Stage::Pick,
            Job::Train(_) => Stage::Place,
            Job::Bank(_) => Stage::Bank,
        }
    }
}

impl fmt::Display for Job {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Job::Train(k) => write!(f, "{k}"),
            Job::Bank(c) => write!(f, "bank {}", bank_cell(c).dir_name()),
        }
    }
}

/// A bank is named by the Place cell it serves.
fn bank_cell(c: &Cell) -> Cell {
    Cell {
        task: TaskKind::Place,
        ..*c
    }
}

fn parse_task(s: &str) -> Result<TaskKind, GridError> {
    match s {
        "pick" => Ok(TaskKind::Pick),
        "place" => Ok(TaskKind::Place),
        _ => Err(GridError::Invalid(format!(
            "unknown task `{s}` (pick | place)"
        ))),
    }
}

fn parse_target(s: &str) -> Result<TargetMode, GridError> {
    match s {
        "fixed" => Ok(TargetMode::Fixed),
        "varying" => Ok(TargetMode::Varying),
        _ => Err(GridError::Invalid(format!(
            "unknown target `{s}` (fixed | varying)"
        ))),
    }
}

fn parse_method(s: &str) -> Result<Method, GridError> {
    s.parse::<Method>()
        .map_err(|e| GridError::Invalid(format!("unknown method `{s}`: {e}")))
}

impl GridSpec {
    /// Reads and checks a spec file.
    ///
    /// # Errors
    /// [`GridError::Spec`] for unreadable or unparsable files (unknown keys included),
    /// [`GridError::Invalid`] for bad values (see [`GridSpec::validate`]).
    pub fn load(path: &Path) -> Result<Self, GridError> {
        let text = fs::read_to_string(path).map_err(|e| GridError::Spec {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let spec: GridSpec = toml::from_str(&text).map_err(|e| GridError::Spec {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        spec.validate()?;
        Ok(spec)
    }

    /// Checks every value, so that a grid never fails halfway on a typo.
    ///
    /// # Errors
    /// [`GridError::Invalid`] naming the first problem: unknown task, target or method, no
    /// seeds, a zero budget, duplicate entries, a Place cell without its Pick DOCIR cell,
    /// zero threads or episodes, a scene the simulator cannot lay out.
    pub fn validate(&self) -> Result<(), GridError> {
        let bad = |m: String| Err(GridError::Invalid(m));
        if self.name.trim().is_empty()
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return bad(format!(
                "name `{}`: use letters, digits, - and _",
                self.name
            ));
        }
        for (what, n) in [
            ("tasks", self.tasks.len()),
            ("targets", self.targets.len()),
            ("scenes", self.scenes.len()),
            ("methods", self.methods.len()),
            ("seeds", self.seeds.len()),
        ] {
            if n == 0 {
                return bad(format!("`{what}` is empty"));
            }
        }
        let tasks = self
            .tasks
            .iter()
            .map(|t| parse_task(t))
            .collect::<Result<Vec<_>, _>>()?;
        self.targets
            .iter()
            .try_for_each(|t| parse_target(t).map(|_| ()))?;
        let methods = self
            .methods
            .iter()
            .map(|m| parse_method(m))
            .collect::<Result<Vec<_>, _>>()?;
        fn dupes<T: PartialEq + fmt::Debug>(what: &str, v: &[T]) -> Result<(), GridError> {
            for (i, x) in v.iter().enumerate() {
                if v[..i].contains(x) {
                    return Err(GridError::Invalid(format!("`{what}` lists {x:?} twice")));
                }
            }
            Ok(())
        }
        dupes("tasks", &self.tasks)?;
        dupes("targets", &self.targets)?;
        dupes("scenes", &self.scenes)?;
        dupes("methods", &self.methods)?;
        dupes("seeds", &self.seeds)?;
        if tasks.contains(&TaskKind::Pick) && self.budget.pick == 0 {
            return bad("budget.pick is 0".into());
        }
        if let Some(x) = self.budget.extend {
            if !(x.until > 0.0 && x.until <= 1.0) {
                return bad(format!("budget.extend.until {} (in (0, 1])", x.until));
            }
            if x.step == 0 {
                return bad("budget.extend.step is 0".into());
            }
            if x.pick_max < self.budget.pick || x.place_max < self.budget.place {
                return bad(format!(
                    "budget.extend: pick_max {} / place_max {} below the budget {} / {}",
                    x.pick_max, x.place_max, self.budget.pick, self.budget.place
                ));
            }
        }
        if tasks.contains(&TaskKind::Place) {
            if self.budget.place == 0 {
                return bad("budget.place is 0".into());
            }
            // Place start states come from the best Pick DOCIR policy of the same cell.
            if !tasks.contains(&TaskKind::Pick) || !methods.contains(&Method::Docir) {
                return bad(
                    "Place runs need the Pick DOCIR runs of the same cells (their best policy \
                     makes the Place start states): add `pick` to tasks and `docir` to methods"
                        .into(),
                );
            }
            if self.bank.states == 0 || self.bank.max_episodes < self.bank.states {
                return bad("bank.states must be > 0 and bank.max_episodes >= bank.states".into());
            }
        }
        for (what, v) in [
            ("ppo.num_envs", self.ppo.num_envs),
            ("ppo.num_steps", self.ppo.num_steps),
            ("ppo.num_minibatches", self.ppo.num_minibatches),
            ("ppo.update_epochs", self.ppo.update_epochs),
        ] {
            if v == Some(0) {
                return bad(format!("{what} is 0"));
            }
        }
        if self.threads == 0 {
            return bad("threads is 0".into());
        }
        if self.eval.selection_episodes == 0 || self.eval.test_episodes == 0 {
            return bad("eval.selection_episodes and eval.test_episodes must be > 0".into());
        }
        if self.size == 0 || self.size > 1024 {
            return bad(format!("size {} (1..=1024 pixels)", self.size));
        }
        for s in &self.scenes {
            let cfg = docir_sim::EnvConfig {
                cubes: s[0],
                plates: s[1],
                ..docir_sim::EnvConfig::default()
            };
            cfg.validate()
                .map_err(|e| GridError::Invalid(format!("scene {s:?}: {e}")))?;
        }
        if !self.slurm.time.is_empty() && !valid_slurm_time(&self.slurm.time) {
            return bad(format!(
                "slurm.time `{}`: expected HH:MM:SS or D-HH:MM:SS",
                self.slurm.time
            ));
        }
        Ok(())
    }

    /// Every run, Pick runs first, then by method in the spec's order, then seed, target
    /// and scene: the first method's first seed covers every cell before anything else.
    pub fn runs(&self) -> Vec<RunKey> {
        let mut out = Vec::new();
        for task in ["pick", "place"] {
            if !self.tasks.iter().any(|t| t == task) {
                continue;
            }
            let task = parse_task(task).unwrap_or(TaskKind::Pick);
            for m in &self.methods {
                let method = parse_method(m).unwrap_or(Method::Docir);
                for &seed in &self.seeds {
                    for target in &self.targets {
                        let target = parse_target(target).unwrap_or(TargetMode::Varying);
                        for s in &self.scenes {
                            out.push(RunKey {
                                task,
                                target,
                                cubes: s[0],
                                plates: s[1],
                                method,
                                seed,
                            });
                        }
                    }
                }
            }
        }
        out
    }

    /// Every job in the order a local pool starts them when it can: DOCIR's Pick runs, the
    /// banks and DOCIR's Place runs first (the table's main rows fill in), then the other
    /// methods' seed by seed, so that every baseline cell has a first seed before any has a
    /// second. Within a seed and stage the cheaper method goes first (Flat before OCR): a
    /// Flat run encodes one image per view where OCR encodes one per object, so on the
    /// project's machine Flat's Place runs took ~10 minutes and OCR's ~100, and ten cells
    /// fill in before the next hour-long one starts.
    pub fn jobs_by_priority(&self) -> Vec<Job> {
        let docir = |j: &Job| match j {
            Job::Train(k) => k.method == Method::Docir,
            Job::Bank(_) => true,
        };
        let all = self.jobs();
        let (first, mut rest): (Vec<Job>, Vec<Job>) = all.into_iter().partition(docir);
        // Stable: within a seed, stage and cost, the spec's order stays.
        rest.sort_by_key(|j| match j {
            Job::Train(k) => (
                k.seed,
                k.task == TaskKind::Place,
                method_cost_rank(k.method),
            ),
            Job::Bank(_) => (0, false, 0),
        });
        first.into_iter().chain(rest).collect()
    }

    /// The jobs of `stage`, in array-index order.
    pub fn stage_jobs(&self, stage: Stage) -> Vec<Job> {
        match stage {
            Stage::Pick | Stage::Place => self
                .runs()
                .into_iter()
                .map(Job::Train)
                .filter(|j| j.stage() == stage)
                .collect(),
            Stage::Bank => {
                let mut cells: Vec<Cell> = Vec::new();
                for k in self.runs() {
                    if k.task == TaskKind::Place {
                        let c = Cell {
                            task: TaskKind::Pick,
                            ..k.cell()
                        };
                        if !cells.contains(&c) {
                            cells.push(c);
                        }
                    }
                }
                cells.into_iter().map(Job::Bank).collect()
            }
        }
    }

    /// Every job, stage by stage.
    pub fn jobs(&self) -> Vec<Job> {
        Stage::ALL
            .iter()
            .flat_map(|s| self.stage_jobs(*s))
            .collect()
    }

    /// The job `index` of `stage`.
    ///
    /// # Errors
    /// [`GridError::NoSuchJob`].
    pub fn job(&self, stage: Stage, index: usize) -> Result<Job, GridError> {
        let jobs = self.stage_jobs(stage);
        jobs.get(index).copied().ok_or(GridError::NoSuchJob {
            stage: stage.name().into(),
            index,
            count: jobs.len(),
        })
    }

    /// The jobs `job` waits for.
    pub fn deps(&self, job: &Job) -> Vec<Job> {
        match job {
            Job::Train(k) if k.task == TaskKind::Place => vec![Job::Bank(Cell {
                task: TaskKind::Pick,
                ..k.cell()
            })],
            Job::Train(_) => Vec::new(),
            Job::Bank(c) => self
                .seeds
                .iter()
                .map(|&seed| {
                    Job::Train(RunKey {
                        task: TaskKind::Pick,
                        target: c.target,
                        cubes: c.cubes,
                        plates: c.plates,
                        method: Method::Docir,
                        seed,
                    })
                })
                .collect(),
        }
    }

    /// A run's directory.
    pub fn run_dir(&self, k: &RunKey) -> PathBuf {
        self.out.join(k.rel_dir())
    }

    /// The Place start-state bank of a Pick cell.
    pub fn bank_path(&self, c: &Cell) -> PathBuf {
        self.out
            .join("banks")
            .join(format!("{}.json", bank_cell(c).dir_name()))
    }

    /// The spec's env steps for a run before any extension.
    pub fn base_budget(&self, k: &RunKey) -> u64 {
        match k.task {
            TaskKind::Pick => self.budget.pick,
            TaskKind::Place => self.budget.place,
        }
    }

    /// The env steps a run trains to now: its base budget, or, for a run whose result on
    /// disk qualifies for [`Extend`], its next extension.
    pub fn budget_of(&self, k: &RunKey) -> u64 {
        self.budget_after(k, read_result(&self.run_dir(k)).ok().as_ref())
    }

    /// The env steps a run with result `prior` (if any) trains to: the base budget until a
    /// result reaches it; then, under `budget.extend`, the next level of `step` above the
    /// one reached while the result is below `until` and its best is recent, up to the
    /// maximum; else the level reached (so the result is final).
    pub fn budget_after(&self, k: &RunKey, prior: Option<&RunResult>) -> u64 {
        let base = self.base_budget(k);
        let (Some(x), Some(r)) = (self.budget.extend, prior) else {
            return base;
        };
        let batch = self.batch_of(k);
        // A run stops at its last whole rollout: within one batch of a level is at it.
        let reached = |b: u64| r.env_steps + batch > b;
        if !r.matches(k) || !reached(base) {
            return base;
        }
        let max = match k.task {
            TaskKind::Pick => x.pick_max,
            TaskKind::Place => x.place_max,
        }
        .max(base);
        let mut level = base;
        while level < max && reached((level + x.step).min(max)) {
            level = (level + x.step).min(max);
        }
        let rising = r.best_step + x.step > r.env_steps;
        if level < max && r.selection_success < x.until && rising {
            (level + x.step).min(max)
        } else {
            level
        }
    }

    /// Env steps per rollout of a run.
    fn batch_of(&self, k: &RunKey) -> u64 {
        let p = exec::run_options_with_budget(self, k, 0).ppo;
        (p.num_envs * p.num_steps) as u64
    }

    /// Whether `r` is `k`'s final result: its own ([`RunResult::matches`]) and trained to the
    /// spec's budget (within one rollout: a run stops at its last whole rollout), extensions
    /// included. A result short of a budget raised since is not: the run resumes from its
    /// checkpoints to the new budget (the learning rate's linear decay then continues over
    /// the longer run).
    pub fn is_final(&self, k: &RunKey, r: &RunResult) -> bool {
        r.matches(k) && r.env_steps + self.batch_of(k) > self.budget_after(k, Some(r))
    }

    /// Whether `job` has finished (its result is complete, valid and final).
    pub fn is_done(&self, job: &Job) -> bool {
        match job {
            Job::Train(k) => read_result(&self.run_dir(k)).is_ok_and(|r| self.is_final(k, &r)),
            Job::Bank(c) => docir_sim::StateBank::load(&self.bank_path(c))
                .is_ok_and(|b| b.states.len() >= self.bank.states.min(1)),
        }
    }
}

fn valid_slurm_time(t: &str) -> bool {
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, t),
    };
    let digits = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit());
    days.is_none_or(digits) && {
        let parts: Vec<&str> = rest.split(':').collect();
        (1..=3).contains(&parts.len()) && parts.iter().all(|p| digits(p))
    }
}

/// What a finished run reports: one row of `table1.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunResult {
    /// `pick` | `place`.
    pub task: String,
    /// `fixed` | `varying`.
    pub target: String,
    /// Cubes.
    pub cubes: usize,
    /// Plates.
    pub plates: usize,
    /// Method name.
    pub method: String,
    /// Seed.
    pub seed: u64,
    /// Env steps trained.
    pub env_steps: u64,
    /// Training wall clock over all attempts, s.
    pub wall_clock_s: f64,
    /// Env step of the checkpoint kept as best (on the selection episodes).
    pub best_step: u64,
    /// Its success on the selection episodes.
    pub selection_success: f64,
    /// Test episodes it was reported on.
    pub test_episodes: usize,
    /// Successes among them.
    pub test_successes: usize,
    /// `test_successes / test_episodes`.
    pub success: f64,
    /// Mean test episode length.
    pub mean_length: f64,
    /// The reward it was trained with ([`docir_sim::task::reward_id`]); empty in results
    /// written before rewards were named (a Pick reward that plateaued short of success).
    #[serde(default)]
    pub reward: String,
}

impl RunResult {
    /// A result naming run `k` (task, cell, method, seed and reward) with every figure zero,
    /// for the caller to fill in.
    pub fn of(k: &RunKey) -> Self {
        Self {
            task: task_name(k.task).into(),
            target: target_name(k.target).into(),
            cubes: k.cubes,
            plates: k.plates,
            method: k.method.name().into(),
            seed: k.seed,
            env_steps: 0,
            wall_clock_s: 0.0,
            best_step: 0,
            selection_success: 0.0,
            test_episodes: 0,
            test_successes: 0,
            success: 0.0,
            mean_length: 0.0,
            reward: k.reward().into(),
        }
    }

    /// Whether this result belongs to `k`, was trained with `k`'s reward and is internally
    /// consistent.
    pub fn matches(&self, k: &RunKey) -> bool {
        self.reward == k.reward()
            && self.task == task_name(k.task)
            && self.target == target_name(k.target)
            && self.cubes == k.cubes
            && self.plates == k.plates
            && self.method == k.method.name()
            && self.seed == k.seed
            && self.test_episodes > 0
            && self.test_successes <= self.test_episodes
            && (self.success - self.test_successes as f64 / self.test_episodes as f64).abs() < 1e-9
    }
}

/// The result file of a run directory.
pub const RESULT_FILE: &str = "result.json";

/// Reads a run's result.
///
/// # Errors
/// [`GridError::Io`] when it is missing, truncated or not a result.
pub fn read_result(run_dir: &Path) -> Result<RunResult, GridError> {
    let path = run_dir.join(RESULT_FILE);
    let text = fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    serde_json::from_str(&text).map_err(|e| io_err(&path, e))
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, fsynced, then
/// renamed over `path`, then the directory fsynced.
///
/// # Errors
/// [`GridError::Io`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), GridError> {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("file"),
        std::process::id()
    ));
    let mut f = fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
    f.write_all(bytes).map_err(|e| io_err(&tmp, e))?;
    f.sync_all().map_err(|e| io_err(&tmp, e))?;
    drop(f);
    fs::rename(&tmp, path).map_err(|e| io_err(path, e))?;
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Writes a run's result atomically.
///
/// # Errors
/// [`GridError::Io`].
pub fn write_result(run_dir: &Path, r: &RunResult) -> Result<(), GridError> {
    let text = serde_json::to_string_pretty(r).map_err(|e| io_err(run_dir, e))?;
    write_atomic(&run_dir.join(RESULT_FILE), text.as_bytes())
}

/// An exclusive lock on a run directory for as long as it lives (the OS releases it when the
/// process dies, so a killed job never leaves a stale lock).
#[derive(Debug)]
pub struct RunLock {
    _file: fs::File,
}

impl RunLock {
    /// Takes the lock of `dir`, or says who has it.
    ///
    /// # Errors
    /// [`GridError::Io`] when the lock file cannot be opened; `Ok(None)` when another process
    /// holds the lock.
    pub fn try_take(dir: &Path) -> Result<Option<Self>, GridError> {
        fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let path = dir.join(".lock");
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| io_err(&path, e))?;
        match file.try_lock() {
            Ok(()) => Ok(Some(Self { _file: file })),
            Err(fs::TryLockError::WouldBlock) => Ok(None),
            Err(fs::TryLockError::Error(e)) => Err(io_err(&path, e)),
        }
    }
}

/// Where a run stands.
#[derive(Debug, Clone, PartialEq)]
pub enum RunState {
    /// Finished: its result.
    Done(Box<RunResult>),
    /// Started: env steps so far (from its metrics).
    Partial(u64),
    /// Not started.
    Pending,
}

/// The state of a run: from its directory, else from the committed archive (a fresh
/// checkout has no run directories, and its finished runs are the archive's). A run directory
/// that is further along than the archive wins; an archived result short of a budget raised
/// since counts as partial.
pub fn run_state(spec: &GridSpec, k: &RunKey) -> RunState {
    let dir = spec.run_dir(k);
    let local = match read_result(&dir) {
        Ok(r) if spec.is_final(k, &r) => return RunState::Done(Box::new(r)),
        Ok(r) if r.matches(k) => Some(r.env_steps),
        _ => last_metrics_step(&dir),
    };
    match (archived_run(spec, k), local) {
        (Some(r), _) if spec.is_final(k, &r) => RunState::Done(Box::new(r)),
        (Some(r), s) => RunState::Partial(s.unwrap_or(0).max(r.env_steps)),
        (None, Some(s)) => RunState::Partial(s),
        (None, None) => RunState::Pending,
    }
}

/// Refuses to overwrite a results table that holds more finished runs than `rows`: a checkout
/// whose run directories and archive lack runs the committed table has must not erase them.
///
/// # Errors
/// [`GridError::FewerResults`] when `csv` already lists more runs; [`GridError::Io`] when it
/// exists but cannot be read.
pub fn check_not_fewer(csv: &Path, rows: usize) -> Result<(), GridError> {
    let existing = match fs::read_to_string(csv) {
        Ok(text) => text
            .lines()
            .skip(1)
            .filter(|l| !l.trim().is_empty())
            .count(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(csv, e)),
    };
    if rows < existing {
        return Err(GridError::FewerResults {
            path: csv.display().to_string(),
            existing,
            found: rows,
        });
    }
    Ok(())
}

/// The `global_step` of the last complete row of a run's `metrics.csv`.
pub fn last_metrics_step(run_dir: &Path) -> Option<u64> {
    let text = fs::read_to_string(run_dir.join("metrics.csv")).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let col = header.iter().position(|h| *h == "global_step")?;
    text.lines()
        .skip(1)
        .filter(|l| l.split(',').count() == header.len())
        .filter_map(|l| l.split(',').nth(col)?.parse::<f64>().ok())
        .map(|v| v as u64)
        .last()
}

/// The paper's Table 1 (skill learning success rates), for the cells it has.
pub fn paper_number(c: &Cell, method: Method) -> Option<f64> {
    let row: [f64; 8] = match (c.target, method) {
        (TargetMode::Fixed, Method::Docir) => [0.94, 0.96, 0.93, 0.91, 0.82, 0.86, 0.83, 0.52],
        (TargetMode::Fixed, Method::Ocr) => [0.92, 0.96, 0.91, 0.87, 0.77, 0.67, 0.66, 0.56],
        (TargetMode::Fixed, Method::Flat) => [0.92, 0.82, 0.79, 0.76, 0.12, 0.12, 0.02, 0.02],
        (TargetMode::Varying, Method::Docir) => [0.95, 0.95, 0.90, 0.94, 0.81, 0.73, 0.34, 0.32],
        (TargetMode::Varying, Method::Ocr) => [0.56, 0.49, 0.00, 0.03, 0.25, 0.02, 0.00, 0.00],
        (TargetMode::Varying, Method::Flat) => [0.15, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.01],
        _ => return None,
    };
    let scene = [(2, 1), (3, 2), (4, 3), (5, 4)]
        .iter()
        .position(|s| *s == (c.cubes, c.plates))?;
    let off = if c.task == TaskKind::Place { 4 } else { 0 };
    Some(row[off + scene])
}

/// `table1.csv`: one row per finished run, in the spec's order.
pub fn results_csv(spec: &GridSpec) -> (String, usize) {
    let mut out = String::from(
        "task,target,cubes,plates,method,seed,env_steps,wall_clock_s,best_step,selection_success,test_episodes,test_successes,success,mean_length,reward\n",
    );
    let mut n = 0;
    for k in spec.runs() {
        if let RunState::Done(r) = run_state(spec, &k) {
            out.push_str(&format!(
                "{},{},{},{},{},{},{},{:.1},{},{:.4},{},{},{:.4},{:.2},{}\n",
                r.task,
                r.target,
                r.cubes,
                r.plates,
                r.method,
                r.seed,
                r.env_steps,
                r.wall_clock_s,
                r.best_step,
                r.selection_success,
                r.test_episodes,
                r.test_successes,
                r.success,
                r.mean_length,
                r.reward
            ));
            n += 1;
        }
    }
    (out, n)
}

/// The archive of finished work beside the tables: `<results>/<name>/runs/<run>.json` and
/// `<results>/<name>/banks/<bank>.json`.
pub fn archive_dir(spec: &GridSpec) -> PathBuf {
    spec.results.join(&spec.name)
}

fn archived_result(spec: &GridSpec, k: &RunKey) -> PathBuf {
    archive_dir(spec)
        .join("runs")
        .join(format!("{}.json", k.rel_dir().display()))
}

/// `k`'s archived result, if there is one that parses and belongs to `k` (an archive from an
/// older spec or reward may hold another run's).
fn archived_run(spec: &GridSpec, k: &RunKey) -> Option<RunResult> {
    let text = fs::read_to_string(archived_result(spec, k)).ok()?;
    serde_json::from_str::<RunResult>(&text)
        .ok()
        .filter(|r| r.matches(k))
}

/// A finished run's learning curve in the archive (`<results>/<name>/curves-data/<run>.csv`):
/// the columns the figures plot, so a fresh checkout's `grid collect` draws every finished run
/// without its run directory.
fn archived_curve(spec: &GridSpec, k: &RunKey) -> PathBuf {
    archive_dir(spec)
        .join("curves-data")
        .join(format!("{}.csv", k.rel_dir().display()))
}

/// The columns of a run's metrics that [`curves`] plots.
const CURVE_COLUMNS: [&str; 3] = ["global_step", "charts/success_rate", "eval/success_rate"];

/// `rows` (one continuous run) as a CSV of [`CURVE_COLUMNS`].
fn curve_csv(rows: &[docir_policy::ppo::Metrics]) -> String {
    let mut out = CURVE_COLUMNS.join(",");
    out.push('\n');
    for r in rows {
        let cells: Vec<String> = CURVE_COLUMNS
            .iter()
            .map(|c| r.get(*c).map_or(String::new(), |v| v.to_string()))
            .collect();
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    out
}

/// The rows of a run's own `metrics.csv` when it was trained for `k` (its reward), as one
/// continuous run; `None` when there is none.
fn run_curve(
    spec: &GridSpec,
    k: &RunKey,
) -> Result<Option<Vec<docir_policy::ppo::Metrics>>, GridError> {
    let path = spec.run_dir(k).join("metrics.csv");
    // A run trained with another reward is not the table's (it is set aside when the pool
    // reaches it): left out of the figure as it is of the table.
    let trained = exec::trained_reward(&spec.run_dir(k).join("run.json"));
    if !path.exists() || trained.as_deref() != Some(k.reward()) {
        return Ok(None);
    }
    let m = docir_policy::metrics::read_metrics(&path).map_err(|e| io_err(&path, e))?;
    Ok(Some(docir_policy::metrics::dedup_resumed(&m)))
}

fn archived_bank(spec: &GridSpec, c: &Cell) -> PathBuf {
    archive_dir(spec)
        .join("banks")
        .join(spec.bank_path(c).file_name().unwrap_or_default())
}

/// Copies every finished run's result and every bank into the archive (atomically, file by
/// file). Returns how many results and banks it holds now.
///
/// # Errors
/// [`GridError::Io`].
pub fn archive(spec: &GridSpec) -> Result<(usize, usize), GridError> {
    let mut runs = 0;
    for k in spec.runs() {
        if let RunState::Done(r) = run_state(spec, &k) {
            let text = serde_json::to_string_pretty(&*r).map_err(|e| io_err(&spec.out, e))?;
            write_atomic(&archived_result(spec, &k), text.as_bytes())?;
            if let Some(rows) = run_curve(spec, &k)? {
                write_atomic(&archived_curve(spec, &k), curve_csv(&rows).as_bytes())?;
            }
            runs += 1;
        }
    }
    let mut banks = 0;
    for j in spec.stage_jobs(Stage::Bank) {
        if let Job::Bank(c) = j {
            if spec.is_done(&j) {
                let bytes =
                    fs::read(spec.bank_path(&c)).map_err(|e| io_err(&spec.bank_path(&c), e))?;
                write_atomic(&archived_bank(spec, &c), &bytes)?;
                banks += 1;
            }
        }
    }
    Ok((runs, banks))
}

/// Puts archived results and banks back into run directories that lack them (a fresh
/// checkout), so finished work is not run again. Never overwrites a valid result; an
/// archived file that does not belong to its run is ignored. Returns how many it restored.
///
/// # Errors
/// [`GridError::Io`] when a restored file cannot be written.
pub fn restore(spec: &GridSpec) -> Result<usize, GridError> {
    let mut n = 0;
    for k in spec.runs() {
        let dir = spec.run_dir(&k);
        if read_result(&dir).is_ok_and(|r| r.matches(&k)) {
            continue;
        }
        if let Some(r) = archived_run(spec, &k) {
            write_result(&dir, &r)?;
            n += 1;
        }
    }
    for j in spec.stage_jobs(Stage::Bank) {
        if let Job::Bank(c) = j {
            let from = archived_bank(spec, &c);
            if !spec.is_done(&j) && docir_sim::StateBank::load(&from).is_ok() {
                let bytes = fs::read(&from).map_err(|e| io_err(&from, e))?;
                write_atomic(&spec.bank_path(&c), &bytes)?;
                n += 1;
            }
        }
    }
    Ok(n)
}

/// One learning-curve PNG per table cell that has runs with metrics (`<dir>/<cell>.png`):
/// every seed's rolling training success and selection evaluations, one colour per method,
/// the paper's figure layout cell by cell. Returns the files written.
///
/// # Errors
/// [`GridError::Io`] when a metrics file cannot be read or a PNG written.
pub fn curves(spec: &GridSpec, dir: &Path) -> Result<Vec<PathBuf>, GridError> {
    let mut cells: Vec<Cell> = Vec::new();
    for k in spec.runs() {
        if !cells.contains(&k.cell()) {
            cells.push(k.cell());
        }
    }
    let mut written = Vec::new();
    for c in cells {
        let mut rows: Vec<(String, usize, Vec<docir_policy::ppo::Metrics>)> = Vec::new();
        for k in spec.runs().into_iter().filter(|k| k.cell() == c) {
            // The run's own metrics, else (a fresh checkout) the archived curve of a run whose
            // archived result is its own.
            let archived = archived_curve(spec, &k);
            let m = match run_curve(spec, &k)? {
                Some(m) => m,
                None if archived.exists() && archived_run(spec, &k).is_some() => {
                    docir_policy::metrics::read_metrics(&archived)
                        .map_err(|e| io_err(&archived, e))?
                }
                None => continue,
            };
            let group = spec
                .methods
                .iter()
                .position(|x| parse_method(x).is_ok_and(|m| m == k.method))
                .unwrap_or(0);
            rows.push((format!("{} s{}", k.method.name(), k.seed), group, m));
        }
        if rows.is_empty() {
            continue;
        }
        let runs: Vec<docir_policy::plot::CurveRun<'_>> = rows
            .iter()
            .map(|(label, group, m)| docir_policy::plot::CurveRun {
                label: label.clone(),
                rows: m,
                group: *group,
            })
            .collect();
        fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let path = dir.join(format!("{}.png", c.dir_name()));
        let title = format!(
            "{}, {} target, ({} cubes, {} plates)",
            task_name(c.task),
            target_name(c.target),
            c.cubes,
            c.plates
        );
        docir_policy::plot::plot_comparison(&runs, &path, &title).map_err(|e| io_err(&path, e))?;
        written.push(path);
    }
    Ok(written)
}

/// Mean and (sample) standard deviation.
fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// The finished runs of a spec with their test success, in the spec's order.
fn finished(spec: &GridSpec) -> Vec<(RunKey, f64)> {
    spec.runs()
        .iter()
        .filter_map(|k| match run_state(spec, k) {
            RunState::Done(r) => Some((*k, r.success)),
            _ => None,
        })
        .collect()
}

/// The successes of a cell's finished runs of one method.
fn cell_successes(done: &[(RunKey, f64)], c: &Cell, method: Method) -> Vec<f64> {
    done.iter()
        .filter(|(k, _)| k.cell() == *c && k.method == method)
        .map(|(_, s)| *s)
        .collect()
}

/// The markdown table in the paper's layout: a block per target variant, a row per method, a
/// column per (task, scene); each cell `mean ± std (n seeds) [paper]`, `–` where no run has
/// finished. Then, where the spec has the paper's baselines, the paper's comparisons checked
/// against the finished runs ([`comparisons_markdown`]).
pub fn results_markdown(spec: &GridSpec) -> String {
    let runs = spec.runs();
    let done = finished(spec);
    let mut cols: Vec<(TaskKind, [usize; 2])> = Vec::new();
    for k in &runs {
        let c = (k.task, [k.cubes, k.plates]);
        if !cols.contains(&c) {
            cols.push(c);
        }
    }
    let mut md = String::new();
    md.push_str("| | ");
    md.push_str(
        &cols
            .iter()
            .map(|(t, s)| format!("{} ({}, {})", task_name(*t), s[0], s[1]))
            .collect::<Vec<_>>()
            .join(" | "),
    );
    md.push_str(" |\n|---|");
    md.push_str(&"---|".repeat(cols.len()));
    md.push('\n');
    for target in &spec.targets {
        let target = parse_target(target).unwrap_or(TargetMode::Varying);
        md.push_str(&format!(
            "| **{} target** |{}\n",
            target_name(target),
            " |".repeat(cols.len())
        ));
        for m in &spec.methods {
            let method = parse_method(m).unwrap_or(Method::Docir);
            md.push_str(&format!("| {} |", method.name()));
            for (task, s) in &cols {
                let cell = Cell {
                    task: *task,
                    target,
                    cubes: s[0],
                    plates: s[1],
                };
                let v = cell_successes(&done, &cell, method);
                let paper = paper_number(&cell, method)
                    .map(|p| format!(" [{p:.2}]"))
                    .unwrap_or_default();
                if v.is_empty() {
                    md.push_str(&format!(" –{paper} |"));
                } else {
                    let (mean, std) = mean_std(&v);
                    md.push_str(&format!(" {mean:.2} ± {std:.2} ({}){paper} |", v.len()));
                }
            }
            md.push('\n');
        }
    }
    md.push_str(
        "\nSuccess of each run's best checkpoint (chosen on selection episodes) on its test \
         episodes, mean ± std over the finished seeds (their number in parentheses); the \
         paper's number in brackets.\n",
    );
    let cmp = comparisons_markdown(&runs, &done);
    if !cmp.is_empty() {
        md.push('\n');
        md.push_str(&cmp);
    }
    md
}

/// How far below another method's mean success ours may fall and still count as at least
/// as good: two test episodes in a hundred.
pub const ORDER_TOLERANCE: f64 = 0.02;

/// A mean success further than this from the paper's number is named beside the comparisons.
pub const FAR_FROM_PAPER: f64 = 0.25;

/// Below this mean success a method has failed a cell (the paper's Flat Place is at most 0.12).
pub const FAILED_BELOW: f64 = 0.2;

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| mean_std(v).0)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), |x| format!("{x:.2}"))
}

/// The comparisons the paper draws, checked against finished runs (empty when no cell has
/// two of DOCIR, OCR and Flat finished):
/// - per cell, each pair the paper orders as `a ≥ b`: whether ours holds it (mean `a` +
///   [`ORDER_TOLERANCE`] ≥ mean `b`); a pair the paper has the other way round is shown, not
///   judged;
/// - OCR under a varying target falls as the scene grows: every larger finished scene at most
///   half of its (2, 1) success (or under [`FAILED_BELOW`]);
/// - Flat fails Place: every finished Flat Place cell under [`FAILED_BELOW`].
pub fn comparisons_markdown(runs: &[RunKey], done: &[(RunKey, f64)]) -> String {
    const METHODS: [Method; 3] = [Method::Docir, Method::Ocr, Method::Flat];
    let mut cells: Vec<Cell> = Vec::new();
    for k in runs {
        if METHODS.contains(&k.method) && !cells.contains(&k.cell()) {
            cells.push(k.cell());
        }
    }
    let ours = |c: &Cell, m: Method| mean(&cell_successes(done, c, m));
    let mut rows = String::new();
    for c in &cells {
        let o = METHODS.map(|m| ours(c, m));
        if o.iter().flatten().count() < 2 {
            continue;
        }
        let p = METHODS.map(|m| paper_number(c, m));
        let pair = |a: usize, b: usize| -> String {
            let (Some(pa), Some(pb)) = (p[a], p[b]) else {
                return "–".into();
            };
            let (Some(oa), Some(ob)) = (o[a], o[b]) else {
                return "–".into();
            };
            let holds = oa + ORDER_TOLERANCE >= ob;
            match (pa >= pb, holds) {
                (true, true) => "✓".into(),
                (true, false) => format!("**✗** ({oa:.2} < {ob:.2})"),
                (false, true) => format!("paper below ({pa:.2} < {pb:.2}); ours ≥"),
                (false, false) => format!("paper below ({pa:.2} < {pb:.2}); ours below too"),
            }
        };
        let far: Vec<String> = METHODS
            .iter()
            .zip(o.iter().zip(&p))
            .filter_map(|(m, (o, p))| {
                let d = (*o)? - (*p)?;
                (d.abs() > FAR_FROM_PAPER).then(|| format!("{} {d:+.2}", m.name()))
            })
            .collect();
        rows.push_str(&format!(
            "| {} {} ({}, {}) | {} | {} | {} | {} | {} | {} |\n",
            task_name(c.task),
            target_name(c.target),
            c.cubes,
            c.plates,
            o.map(fmt_opt).join(" / "),
            p.map(fmt_opt).join(" / "),
            pair(0, 1),
            pair(1, 2),
            pair(0, 2),
            if far.is_empty() {
                "–".to_string()
            } else {
                far.join(", ")
            },
        ));
    }
    if rows.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "### The paper's comparisons, checked\n\n\
         | cell | ours: DOCIR / OCR / Flat | paper | DOCIR ≥ OCR | OCR ≥ Flat | DOCIR ≥ Flat | off the paper |\n\
         |---|---|---|---|---|---|---|\n",
    );
    md.push_str(&rows);
    md.push_str(&format!(
        "\nA pair the paper orders `a ≥ b` holds here when ours is `a + {ORDER_TOLERANCE} ≥ b` \
         (mean test success; two episodes in a hundred); a pair the paper has the other way \
         round is shown, not judged. *Off the paper*: a method whose mean is more than \
         {FAR_FROM_PAPER} from the paper's number, and by how much.\n\n\
         | trend | paper | ours | holds |\n|---|---|---|---|\n"
    ));
    let mut trends = 0;
    for task in [TaskKind::Pick, TaskKind::Place] {
        let row: Vec<&Cell> = cells
            .iter()
            .filter(|c| c.task == task && c.target == TargetMode::Varying)
            .collect();
        let o: Vec<Option<f64>> = row.iter().map(|c| ours(c, Method::Ocr)).collect();
        let Some(&Some(first)) = o.first() else {
            continue;
        };
        let later: Vec<f64> = o.iter().skip(1).flatten().copied().collect();
        if later.is_empty() {
            continue;
        }
        let falls = later.iter().all(|&x| x <= first / 2.0 || x < FAILED_BELOW);
        let p: Vec<String> = row
            .iter()
            .map(|c| fmt_opt(paper_number(c, Method::Ocr)))
            .collect();
        let o: Vec<String> = o.into_iter().map(fmt_opt).collect();
        md.push_str(&format!(
            "| OCR collapses with more objects: {}, varying target, by scene | {} | {} | {} |\n",
            task_name(task),
            p.join(", "),
            o.join(", "),
            if falls {
                "yes".to_string()
            } else {
                format!("**no**: a larger scene above half of (2, 1)'s {first:.2}")
            }
        ));
        trends += 1;
    }
    let flat_place: Vec<f64> = cells
        .iter()
        .filter(|c| c.task == TaskKind::Place)
        .filter_map(|c| ours(c, Method::Flat))
        .collect();
    if !flat_place.is_empty() {
        let worst = flat_place.iter().copied().fold(f64::MIN, f64::max);
        md.push_str(&format!(
            "| Flat fails Place (under {FAILED_BELOW}) | at most 0.12 | at most {worst:.2} ({} cells) | {} |\n",
            flat_place.len(),
            if worst < FAILED_BELOW { "yes" } else { "**no**" }
        ));
        trends += 1;
    }
    if trends == 0 {
        md.push_str("| (no trend has its runs yet) | | | |\n");
    }
    md
}

/// One `#SBATCH` script per stage that has jobs, with `--array` over the stage's jobs.
/// `exe` is the `grid` program as the compute nodes see it, `spec_path` the spec.
pub fn slurm_scripts(spec: &GridSpec, exe: &Path, spec_path: &Path) -> Vec<(Stage, String)> {
    let mut out = Vec::new();
    for stage in Stage::ALL {
        let n = spec.stage_jobs(stage).len();
        if n == 0 {
            continue;
        }
        let time = match stage {
            Stage::Bank => spec
                .slurm
                .bank_time
                .clone()
                .unwrap_or_else(|| spec.slurm.time.clone()),
            _ => spec.slurm.time.clone(),
        };
        let logs = spec.out.join("slurm");
        let mut s = String::from("#!/bin/bash\n");
        s.push_str(&format!(
            "#SBATCH --job-name={}-{}\n",
            spec.name,
            stage.name()
        ));
        s.push_str(&format!("#SBATCH --array=0-{}\n", n - 1));
        s.push_str("#SBATCH --ntasks=1\n");
        s.push_str(&format!("#SBATCH --cpus-per-task={}\n", spec.threads));
        if !time.is_empty() {
            s.push_str(&format!("#SBATCH --time={time}\n"));
        }
        if let Some(p) = &spec.slurm.partition {
            s.push_str(&format!("#SBATCH --partition={p}\n"));
        }
        // A requeued task (node failure, preemption) starts over in the same run directory
        // and resumes from its latest checkpoint; the log is appended to, not replaced.
        s.push_str("#SBATCH --requeue\n#SBATCH --open-mode=append\n");
        s.push_str(&format!("#SBATCH --output={}/%x-%a.out\n", logs.display()));
        for e in &spec.slurm.extra {
            s.push_str(&format!("#SBATCH {e}\n"));
        }
        s.push_str("set -euo pipefail\n");
        s.push_str(&format!(
            "export RAYON_NUM_THREADS=${{SLURM_CPUS_PER_TASK:-{}}}\n",
            spec.threads
        ));
        s.push_str(&format!(
            "exec {} job --spec {} --stage {} --index \"$SLURM_ARRAY_TASK_ID\"\n",
            shell_quote(&exe.display().to_string()),
            shell_quote(&spec_path.display().to_string()),
            stage.name()
        ));
        out.push((stage, s));
    }
    out
}

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// A method's training cost, cheapest first: the images its encoder runs per sample (Flat one
/// per view; DOCIR and the ablations a few groups; OCR one per object).
fn method_cost_rank(m: Method) -> u8 {
    match m {
        Method::State => 0,
        Method::Flat => 1,
        Method::Docir | Method::AblationA | Method::AblationB | Method::AblationC => 2,
        Method::Ocr => 3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn smoke() -> GridSpec {
        toml::from_str(
            r#"
name = "t"
out = "runs/t"
tasks = ["pick", "place"]
targets = ["varying"]
scenes = [[2, 1], [3, 2]]
methods = ["docir", "flat"]
seeds = [1, 2]
threads = 1
[budget]
pick = 100
place = 200
[eval]
every = 50
selection_episodes = 5
test_episodes = 10
[bank]
states = 4
max_episodes = 40
[slurm]
time = "01:00:00"
"#,
        )
        .unwrap()
    }

    #[test]
    fn jobs_are_ordered_pick_bank_place_with_their_dependencies() {
        let s = smoke();
        s.validate().unwrap();
        assert_eq!(s.runs().len(), 2 * 2 * 2 * 2);
        assert_eq!(s.stage_jobs(Stage::Pick).len(), 8);
        assert_eq!(s.stage_jobs(Stage::Bank).len(), 2);
        assert_eq!(s.stage_jobs(Stage::Place).len(), 8);
        let place = s.job(Stage::Place, 0).unwrap();
        let bank = s.deps(&place);
        assert_eq!(bank, vec![s.job(Stage::Bank, 0).unwrap()]);
        let picks = s.deps(&bank[0]);
        assert_eq!(picks.len(), 2);
        for p in &picks {
            let Job::Train(k) = p else { panic!() };
            assert_eq!(
                (k.task, k.method, k.cubes),
                (TaskKind::Pick, Method::Docir, 2)
            );
        }
        assert!(s.job(Stage::Bank, 2).is_err());
        assert_eq!(
            s.run_dir(&match place {
                Job::Train(k) => k,
                _ => panic!(),
            }),
            PathBuf::from("runs/t/place-varying-2c1p/docir-s1")
        );
    }

    #[test]
    fn baselines_get_a_first_seed_everywhere_before_a_second() {
        let mut s = smoke();
        // OCR listed before Flat, as in the table's spec.
        s.methods = vec!["docir".into(), "ocr".into(), "flat".into()];
        let order: Vec<RunKey> = s
            .jobs_by_priority()
            .into_iter()
            .filter_map(|j| match j {
                Job::Train(k) if k.method != Method::Docir => Some(k),
                _ => None,
            })
            .collect();
        assert!(!order.is_empty());
        let first_s2 = order.iter().position(|k| k.seed != order[0].seed).unwrap();
        assert!(order[first_s2..].iter().all(|k| k.seed != order[0].seed));
        // Within a seed, a cell's Pick run comes before its Place run.
        let pick = order.iter().position(|k| k.task == TaskKind::Pick).unwrap();
        let place = order
            .iter()
            .position(|k| k.task == TaskKind::Place)
            .unwrap();
        assert!(pick < place && place < first_s2);
        // Within a seed and stage, Flat's runs come before OCR's.
        let last_flat_pick = order
            .iter()
            .rposition(|k| {
                k.seed == order[0].seed && k.task == TaskKind::Pick && k.method == Method::Flat
            })
            .unwrap();
        let first_ocr_place = order
            .iter()
            .position(|k| k.task == TaskKind::Place && k.method == Method::Ocr)
            .unwrap();
        let first_flat_place = order
            .iter()
            .position(|k| k.task == TaskKind::Place && k.method == Method::Flat)
            .unwrap();
        let first_ocr_pick = order
            .iter()
            .position(|k| k.task == TaskKind::Pick && k.method == Method::Ocr)
            .unwrap();
        assert!(last_flat_pick < first_ocr_pick);
        assert!(first_flat_place < first_ocr_place);
        // DOCIR's jobs all come before any baseline's.
        let jobs = s.jobs_by_priority();
        let last_docir = jobs
            .iter()
            .rposition(|j| matches!(j, Job::Train(k) if k.method == Method::Docir))
            .unwrap();
        let first_base = jobs
            .iter()
            .position(|j| matches!(j, Job::Train(k) if k.method != Method::Docir))
            .unwrap();
        assert!(last_docir < first_base);
    }

    #[test]
    fn bad_specs_fail_before_anything_starts() {
        type Edit = fn(&mut GridSpec);
        let cases: [(&str, Edit); 8] = [
            ("unknown method", |s| s.methods.push("docirr".into())),
            ("unknown task", |s| s.tasks.push("push".into())),
            ("`seeds` is empty", |s| s.seeds.clear()),
            ("budget.place is 0", |s| s.budget.place = 0),
            ("need the Pick DOCIR", |s| {
                s.methods.retain(|m| m != "docir")
            }),
            ("need the Pick DOCIR", |s| s.tasks.retain(|t| t != "pick")),
            ("twice", |s| s.seeds.push(1)),
            ("slurm.time", |s| s.slurm.time = "ten hours".into()),
        ];
        for (want, f) in cases {
            let mut s = smoke();
            f(&mut s);
            let e = s.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{want}: {e}");
        }
        let e = toml::from_str::<GridSpec>("name = \"x\"\nbogus = 1\n").unwrap_err();
        assert!(
            e.to_string().contains("bogus") || e.to_string().contains("unknown"),
            "{e}"
        );
    }

    #[test]
    fn a_result_short_of_a_raised_budget_is_not_final() {
        let dir = std::env::temp_dir().join(format!("docir-grid-budget-{}", std::process::id()));
        let mut spec = smoke();
        spec.out = dir.clone();
        let k = spec.runs()[0];
        let p = exec::run_options(&spec, &k).ppo;
        let batch = (p.num_envs * p.num_steps) as u64;
        // Trained to the budget's last whole rollout.
        let steps = spec.budget_of(&k) / batch * batch;
        let r = RunResult {
            env_steps: steps,
            wall_clock_s: 1.0,
            best_step: steps,
            selection_success: 0.5,
            test_episodes: 10,
            test_successes: 5,
            success: 0.5,
            mean_length: 20.0,
            ..RunResult::of(&k)
        };
        fs::create_dir_all(spec.run_dir(&k)).unwrap();
        write_result(&spec.run_dir(&k), &r).unwrap();
        assert!(spec.is_final(&k, &r));
        assert!(spec.is_done(&Job::Train(k)));
        assert!(matches!(run_state(&spec, &k), RunState::Done(_)));
        // The budget grows by more than a rollout: the run is to be continued.
        spec.budget.pick += 2 * batch;
        assert!(!spec.is_final(&k, &r));
        assert!(!spec.is_done(&Job::Train(k)));
        assert_eq!(run_state(&spec, &k), RunState::Partial(steps));
        fs::remove_dir_all(&dir).unwrap();
    }

    /// A job whose run ends still rising is continued by the same job up to the extension's
    /// maximum (the pool once took such a run's exit for a failure, and a Slurm task never
    /// came back to it).
    #[test]
    fn one_job_trains_through_its_extensions() {
        let dir = std::env::temp_dir().join(format!("docir-grid-extend-{}", std::process::id()));
        let mut spec = smoke();
        spec.out = dir.clone();
        let k = spec.runs()[0];
        let batch = spec.batch_of(&k);
        // One rollout, then one extension of one more: always "rising" (the step is longer
        // than the run) below an `until` of 1.
        spec.budget.pick = batch;
        let base = spec.base_budget(&k);
        spec.budget.extend = Some(Extend {
            until: 1.0,
            step: 2 * batch,
            pick_max: 2 * batch,
            place_max: spec.budget.place,
        });
        spec.validate().unwrap();
        let mut lines = Vec::new();
        let out = exec::run_job(&spec, &Job::Train(k), &candle_core::Device::Cpu, &mut |l| {
            lines.push(l.to_string())
        })
        .unwrap();
        assert!(matches!(out, exec::JobOutcome::Finished));
        let r = read_result(&spec.run_dir(&k)).unwrap();
        assert_eq!(base, batch);
        assert_eq!(r.env_steps, 2 * batch, "stopped short of the extension");
        assert!(spec.is_done(&Job::Train(k)));
        assert!(lines.iter().any(|l| l.contains("extended")), "{lines:?}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_still_rising_below_until_is_extended_up_to_its_maximum() {
        let mut spec = smoke();
        let k = spec.runs()[0];
        let batch = spec.batch_of(&k);
        spec.budget.pick = 20 * batch;
        let base = spec.base_budget(&k);
        spec.budget.extend = Some(Extend {
            until: 0.9,
            step: 4 * batch,
            pick_max: base + 10 * batch,
            place_max: spec.budget.place,
        });
        spec.validate().unwrap();
        // `matches` wants a consistent test figure.
        let at = |steps: u64, best_step: u64, selection: f64| RunResult {
            env_steps: steps / batch * batch,
            best_step,
            selection_success: selection,
            test_episodes: 10,
            test_successes: 5,
            success: 0.5,
            ..RunResult::of(&k)
        };
        let x = spec.budget.extend.unwrap();
        // No result yet, or short of the base budget: the base budget.
        assert_eq!(spec.budget_after(&k, None), base);
        assert_eq!(spec.budget_after(&k, Some(&at(base / 2, 0, 0.1))), base);
        // At the budget, below `until`, best at the end: one step more, not final.
        let r = at(base, base / batch * batch, 0.5);
        assert_eq!(spec.budget_after(&k, Some(&r)), base + x.step);
        assert!(!spec.is_final(&k, &r));
        // Converged, or flat (best long ago): final at the budget.
        assert!(spec.is_final(&k, &at(base, base / batch * batch, 0.95)));
        assert!(spec.is_final(&k, &at(base, 0, 0.0)));
        // Each extension goes one step further while the curve rises, and stops at the max.
        let r = at(base + x.step, base + x.step - batch, 0.6);
        assert_eq!(spec.budget_after(&k, Some(&r)), base + 2 * x.step);
        let r = at(base + 2 * x.step, base + 2 * x.step - batch, 0.7);
        assert_eq!(spec.budget_after(&k, Some(&r)), x.pick_max);
        let r = at(x.pick_max, x.pick_max - batch, 0.8);
        assert_eq!(spec.budget_after(&k, Some(&r)), x.pick_max);
        assert!(spec.is_final(&k, &r));
        // A bad extension fails validation.
        for bad in [
            Extend { until: 0.0, ..x },
            Extend { step: 0, ..x },
            Extend {
                pick_max: base - 1,
                ..x
            },
        ] {
            let mut s = spec.clone();
            s.budget.extend = Some(bad);
            assert!(s.validate().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn results_are_valid_only_when_complete_and_their_own() {
        let dir = std::env::temp_dir().join(format!("docir-grid-res-{}", std::process::id()));
        let k = smoke().runs()[0];
        let r = RunResult {
            task: "pick".into(),
            target: "varying".into(),
            cubes: 2,
            plates: 1,
            method: "docir".into(),
            seed: 1,
            env_steps: 100,
            wall_clock_s: 1.0,
            best_step: 50,
            selection_success: 0.4,
            test_episodes: 10,
            test_successes: 3,
            success: 0.3,
            mean_length: 20.0,
            reward: k.reward().into(),
        };
        write_result(&dir, &r).unwrap();
        assert!(read_result(&dir).unwrap().matches(&k));
        // Trained with another reward (or before rewards were named): not this run's result.
        for reward in ["", "pick/goal-distance"] {
            write_result(
                &dir,
                &RunResult {
                    reward: reward.into(),
                    ..r.clone()
                },
            )
            .unwrap();
            assert!(!read_result(&dir).unwrap().matches(&k), "{reward:?}");
        }
        // Truncated: not a result.
        let text = fs::read_to_string(dir.join(RESULT_FILE)).unwrap();
        fs::write(dir.join(RESULT_FILE), &text[..text.len() / 2]).unwrap();
        assert!(read_result(&dir).is_err());
        // Another run's result.
        write_result(
            &dir,
            &RunResult {
                seed: 2,
                ..r.clone()
            },
        )
        .unwrap();
        assert!(!read_result(&dir).unwrap().matches(&k));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_directory_is_locked_while_a_process_holds_it() {
        let dir = std::env::temp_dir().join(format!("docir-grid-lock-{}", std::process::id()));
        let a = RunLock::try_take(&dir).unwrap();
        assert!(a.is_some());
        assert!(RunLock::try_take(&dir).unwrap().is_none());
        drop(a);
        assert!(RunLock::try_take(&dir).unwrap().is_some());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn slurm_scripts_have_arrays_cpus_time_and_requeue() {
        let s = smoke();
        let scripts = slurm_scripts(
            &s,
            Path::new("/opt/docir/grid"),
            Path::new("grids/smoke.toml"),
        );
        assert_eq!(scripts.len(), 3);
        let (stage, pick) = &scripts[0];
        assert_eq!(*stage, Stage::Pick);
        for line in [
            "#SBATCH --array=0-7",
            "#SBATCH --cpus-per-task=1",
            "#SBATCH --time=01:00:00",
            "#SBATCH --requeue",
            "job --spec grids/smoke.toml --stage pick --index \"$SLURM_ARRAY_TASK_ID\"",
        ] {
            assert!(pick.contains(line), "{line}:\n{pick}");
        }
        assert!(scripts[1].1.contains("#SBATCH --array=0-1"));
    }

    #[test]
    fn cells_parse_from_their_directory_names() {
        for c in smoke().runs().iter().map(RunKey::cell) {
            assert_eq!(Cell::parse(&c.dir_name()).unwrap(), c);
        }
        let c = Cell::parse("place-fixed-5c4p").unwrap();
        assert_eq!(
            (c.task, c.target, c.cubes, c.plates),
            (TaskKind::Place, TargetMode::Fixed, 5, 4)
        );
        for bad in [
            "pick-varying",
            "pick-varying-3c2",
            "pick-varying-xc2p",
            "lift-varying-3c2p",
            "pick-varying-3c2p-x",
        ] {
            assert!(Cell::parse(bad).is_err(), "{bad}");
        }
    }

    fn key(task: TaskKind, target: TargetMode, scene: (usize, usize), method: Method) -> RunKey {
        RunKey {
            task,
            target,
            cubes: scene.0,
            plates: scene.1,
            method,
            seed: 1,
        }
    }

    #[test]
    fn the_paper_comparisons_are_judged_where_the_paper_orders_them() {
        use TargetMode::{Fixed, Varying};
        use TaskKind::{Pick, Place};
        let done = [
            // Pick varying (2,1): DOCIR ≥ OCR ≥ Flat holds.
            (key(Pick, Varying, (2, 1), Method::Docir), 0.98),
            (key(Pick, Varying, (2, 1), Method::Ocr), 0.95),
            (key(Pick, Varying, (2, 1), Method::Flat), 0.00),
            // Pick varying (3,2): OCR above DOCIR beyond the tolerance, and OCR does not fall.
            (key(Pick, Varying, (3, 2), Method::Docir), 0.90),
            (key(Pick, Varying, (3, 2), Method::Ocr), 0.95),
            // Place fixed (5,4): the paper has OCR (0.56) above DOCIR (0.52): shown, not judged.
            (key(Place, Fixed, (5, 4), Method::Docir), 0.97),
            (key(Place, Fixed, (5, 4), Method::Ocr), 0.60),
            (key(Place, Fixed, (5, 4), Method::Flat), 0.30),
            // Only DOCIR: no row.
            (key(Pick, Fixed, (2, 1), Method::Docir), 1.00),
        ];
        let runs: Vec<RunKey> = done.iter().map(|(k, _)| *k).collect();
        let md = comparisons_markdown(&runs, &done);
        let line = |cell: &str| {
            md.lines()
                .find(|l| l.starts_with(&format!("| {cell} |")))
                .unwrap_or_else(|| panic!("no row {cell}:\n{md}"))
                .to_string()
        };
        assert_eq!(
            line("pick varying (2, 1)"),
            "| pick varying (2, 1) | 0.98 / 0.95 / 0.00 | 0.95 / 0.56 / 0.15 | ✓ | ✓ | ✓ | ocr +0.39 |"
        );
        assert!(line("pick varying (3, 2)").contains("**✗** (0.90 < 0.95) | – | – | ocr +0.46 |"));
        assert!(line("place fixed (5, 4)")
            .contains("| paper below (0.52 < 0.56); ours ≥ | ✓ | ✓ | docir +0.45, flat +0.28 |"));
        assert!(!md.contains("| pick fixed (2, 1) |"), "{md}");
        assert!(md.contains("| OCR collapses with more objects: pick, varying target, by scene | 0.56, 0.49 | 0.95, 0.95 | **no**"));
        assert!(md.contains(
            "| Flat fails Place (under 0.2) | at most 0.12 | at most 0.30 (1 cells) | **no** |"
        ));
        // A tie within the tolerance holds; OCR falling to nothing is the paper's collapse.
        let done = [
            (key(Pick, Varying, (2, 1), Method::Docir), 0.94),
            (key(Pick, Varying, (2, 1), Method::Ocr), 0.95),
            (key(Pick, Varying, (3, 2), Method::Ocr), 0.00),
        ];
        let runs: Vec<RunKey> = done.iter().map(|(k, _)| *k).collect();
        let md = comparisons_markdown(&runs, &done);
        assert!(
            md.contains("| 0.94 / 0.95 / – | 0.95 / 0.56 / 0.15 | ✓ | – | – | ocr +0.39 |"),
            "{md}"
        );
        assert!(
            md.contains("by scene | 0.56, 0.49 | 0.95, 0.00 | yes |"),
            "{md}"
        );
        assert_eq!(comparisons_markdown(&runs[..1], &done[..1]), "");
    }

    #[test]
    fn the_paper_table_is_indexed_by_cell() {
        let c = Cell {
            task: TaskKind::Place,
            target: TargetMode::Varying,
            cubes: 3,
            plates: 2,
        };
        assert_eq!(paper_number(&c, Method::Docir), Some(0.73));
        let c = Cell {
            task: TaskKind::Pick,
            target: TargetMode::Fixed,
            cubes: 5,
            plates: 4,
        };
        assert_eq!(paper_number(&c, Method::Flat), Some(0.76));
        assert_eq!(paper_number(&c, Method::State), None);
    }
}
