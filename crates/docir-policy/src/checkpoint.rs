//! Checkpoints: a directory holding
//!
//! * `model.safetensors`: the network's variables under their `vb.pp` names;
//! * `config.json`: the [`PolicyConfig`] (network + observation spec) and the simulator's
//!   `EnvConfig` it was trained on, enough to rebuild and evaluate it;
//! * for training checkpoints, `optimizer.safetensors` (Adam moments) and `state.json`
//!   ([`TrainState`]: counters, rng, PPO config and, where the environments keep snapshots,
//!   their state and the rollout's), so a killed run resumes where it was, bit for bit.
//!
//! A checkpoint is untrusted input. Loading ([`load_policy`]) validates `config.json`'s
//! sizes against [`crate::limits`] before anything is allocated, compares the weights file's
//! header (every tensor's name, shape and dtype) with what the config implies before the
//! network is built, reporting all mismatches at once, and rejects a weight tensor holding
//! NaN or ±∞ ([`PolicyError::NonFiniteWeight`]).
//!
//! # A run's checkpoints
//!
//! A training run keeps two slots, `latest` (what `--resume` continues) and `best`
//! (selected on the selection seeds, [`crate::eval`]), each a pointer file naming a
//! checkpoint directory beside it:
//!
//! ```text
//! OUT/
//!   latest.json                  {"checkpoint": "ckpt-latest-000000012288", "global_step": 12288}
//!   best.json                    {"checkpoint": "ckpt-best-000000008192", ...}
//!   ckpt-latest-000000012288/    model.safetensors, config.json, optimizer.safetensors, state.json
//!   ckpt-best-000000008192/
//!   latest -> ckpt-latest-000000012288, best -> ckpt-best-000000008192   (Unix symlinks)
//! ```
//!
//! [`save_slot`] writes a new checkpoint into a fresh directory, fsyncs it, switches the
//! pointer with one `rename` and only then removes the older copies, so a kill at any
//! moment leaves the slot holding a complete checkpoint, the previous one or the new
//! ([`SAVE_STEPS`]). `OUT/best` and `OUT/latest` still name the checkpoints on a command
//! line: [`resolve`] follows the pointer, and on Unix they are also symlinks following it,
//! for tools that open them as directories. Runs written before pointers (`OUT/latest/` and `OUT/best/`
//! directories) load as they are, and move to the pointer layout at their next save.

use alloc::collections::BTreeMap;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use core::fmt::Write as _;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use docir_sim::config::EnvConfig;
use docir_sim::vec_env::VecEnvSnapshot;
use serde::{Deserialize, Serialize};

use crate::actor_critic::{ActorCritic, PolicyConfig};
use crate::ppo::{Ppo, PpoConfig, RngState, RolloutState};
use crate::{PolicyError, Result};

/// Weights file name.
pub const MODEL_FILE: &str = "model.safetensors";
/// Config file name.
pub const CONFIG_FILE: &str = "config.json";
/// Optimiser state file name.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";
/// Training state file name.
pub const STATE_FILE: &str = "state.json";

/// What `config.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// The network and its observation spec.
    pub policy: PolicyConfig,
    /// The environment the policy was trained on.
    pub env: EnvConfig,
}

/// What a run needs beyond the networks, optimiser, counters and rng to continue exactly
/// where it stopped: its training environments and the rollout state between iterations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    /// The training environments, between two steps.
    pub envs: VecEnvSnapshot,
    /// The rollout state ([`Ppo::rollout_state`]).
    pub rollout: RolloutState,
}

/// `state.json`'s [`TrainState::resume`] written through `serde_json::Value`, whose numbers
/// are `f64` (an `f32` widened exactly), so every float reads back bit for bit.
mod exact {
    use serde::de::{DeserializeOwned, Error as _};
    use serde::ser::Error as _;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub(super) fn serialize<T: Serialize, S: Serializer>(
        v: &Option<T>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        serde_json::to_value(v)
            .map_err(S::Error::custom)?
            .serialize(s)
    }

    pub(super) fn deserialize<'de, T: DeserializeOwned, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<T>, D::Error> {
        serde_json::from_value(serde_json::Value::deserialize(d)?).map_err(D::Error::custom)
    }
}

/// Counters and rng of a run, beside its optimiser state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// PPO hyperparameters of the run.
    pub ppo: PpoConfig,
    /// Env steps taken.
    pub global_step: u64,
    /// Iterations done.
    pub iteration: u64,
    /// Adam steps taken.
    pub optimizer_steps: u64,
    /// The run's rng.
    pub rng: RngState,
    /// Best evaluation success so far and the step it was measured at.
    pub best_eval: Option<(f64, u64)>,
    /// Wall-clock seconds trained before this checkpoint (summed over resumes).
    pub elapsed_s: f64,
    /// The environments and rollout state, where the run's environments keep snapshots;
    /// absent in checkpoints written before they were kept (a run resumed from one restarts
    /// its environments with new seeds).
    #[serde(default, skip_serializing_if = "Option::is_none", with = "exact")]
    pub resume: Option<ResumeState>,
}

/// Writes `bytes` to `path` (created or truncated) and fsyncs it.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let mut f = std::fs::File::create(path).map_err(|e| PolicyError::io(path, e))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(|e| PolicyError::io(path, e))
}

/// Fsyncs a file written by someone else (candle's safetensors writer).
fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| PolicyError::io(path, e))
}

/// Fsyncs a directory, so that the entries created, renamed or removed in it are durable
/// (a no-op where directories cannot be opened, off Unix).
pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        std::fs::File::open(dir)
            .and_then(|f| f.sync_all())
            .map_err(|e| PolicyError::io(dir, e))
    }
    #[cfg(not(unix))]
    {
        let _ = dir;
        Ok(())
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(|e| PolicyError::format(path, e))?;
    write_synced(path, text.as_bytes())
}

/// Largest JSON file (`config.json`, `state.json`) read, in bytes.
pub const MAX_JSON_BYTES: u64 = 16 << 20;

/// Largest safetensors header read, in bytes (the safetensors crate's own limit).
const MAX_HEADER_BYTES: u64 = 100_000_000;

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let len = std::fs::metadata(path)
        .map_err(|e| PolicyError::io(path, e))?
        .len();
    if len > MAX_JSON_BYTES {
        return Err(PolicyError::format(
            path,
            alloc::format!("{len} bytes, more than the limit of {MAX_JSON_BYTES}"),
        ));
    }
    let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| PolicyError::format(path, e))
}

fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    candle_core::safetensors::save(tensors, path).map_err(|e| PolicyError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    sync_file(path)
}

fn load_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.exists() {
        return Err(PolicyError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    candle_core::safetensors::load(path, device).map_err(|e| PolicyError::Format {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes a standalone checkpoint directory: the files into a fresh sibling, fsynced, then
/// renamed into place (an existing `dir` is moved aside first, so replacing one is two
/// renames and not crash-atomic: a run's checkpoints go through [`save_slot`] instead).
fn replace_dir(dir: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| PolicyError::io(parent, e))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "checkpoint".to_string());
    let tmp = parent.join(alloc::format!(".{name}.tmp"));
    let old = parent.join(alloc::format!(".{name}.old"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    write(&tmp)?;
    sync_dir(&tmp)?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(|e| PolicyError::io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| PolicyError::io(dir, e))?;
    sync_dir(parent)?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Saves a policy's weights and config into the standalone directory `dir` (created or
/// replaced; every file fsynced).
///
/// # Errors
/// I/O and serialisation errors.
pub fn save_policy(dir: &Path, agent: &ActorCritic, env: &EnvConfig) -> Result<()> {
    replace_dir(dir, |d| write_policy(d, agent, env))
}

fn write_policy(dir: &Path, agent: &ActorCritic, env: &EnvConfig) -> Result<()> {
    let tensors: HashMap<String, Tensor> = agent
        .named_vars()
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    save_tensors(&dir.join(MODEL_FILE), &tensors)?;
    write_json(
        &dir.join(CONFIG_FILE),
        &CheckpointConfig {
            policy: agent.config().clone(),
            env: env.clone(),
        },
    )
}

/// What a training checkpoint holds, to be written file by file.
struct TrainingSnapshot<'a> {
    ppo: &'a Ppo,
    env: &'a EnvConfig,
    best_eval: Option<(f64, u64)>,
    elapsed_s: f64,
    resume: Option<&'a ResumeState>,
}

impl TrainingSnapshot<'_> {
    /// The files, in the order a save writes them.
    const FILES: [&'static str; 4] = [MODEL_FILE, CONFIG_FILE, OPTIMIZER_FILE, STATE_FILE];

    /// Writes (and fsyncs) one of [`Self::FILES`] into `dir`.
    fn write(&self, dir: &Path, file: &str) -> Result<()> {
        let ppo = self.ppo;
        let path = dir.join(file);
        match file {
            MODEL_FILE => {
                let tensors: HashMap<String, Tensor> = ppo
                    .agent
                    .named_vars()
                    .into_iter()
                    .map(|(k, v)| (k, v.as_tensor().clone()))
                    .collect();
                save_tensors(&path, &tensors)
            }
            CONFIG_FILE => write_json(
                &path,
                &CheckpointConfig {
                    policy: ppo.agent.config().clone(),
                    env: self.env.clone(),
                },
            ),
            OPTIMIZER_FILE => {
                let moments: HashMap<String, Tensor> = ppo.optimizer.state()?.into_iter().collect();
                save_tensors(&path, &moments)
            }
            _ => write_json(
                &path,
                &TrainState {
                    ppo: ppo.cfg.clone(),
                    global_step: ppo.global_step,
                    iteration: ppo.iteration,
                    optimizer_steps: ppo.optimizer.steps(),
                    rng: ppo.rng_state(),
                    best_eval: self.best_eval,
                    elapsed_s: self.elapsed_s,
                    resume: self.resume.cloned(),
                },
            ),
        }
    }
}

/// Saves a training checkpoint (the policy plus optimiser state and counters) into the
/// standalone directory `dir`, created or replaced. A run's `latest` and `best` are saved
/// with [`save_slot`], which is crash-atomic.
///
/// # Errors
/// I/O and serialisation errors.
pub fn save_training(
    dir: &Path,
    ppo: &Ppo,
    env: &EnvConfig,
    best_eval: Option<(f64, u64)>,
    elapsed_s: f64,
    resume: Option<&ResumeState>,
) -> Result<()> {
    let snap = TrainingSnapshot {
        ppo,
        env,
        best_eval,
        elapsed_s,
        resume,
    };
    replace_dir(dir, |d| {
        TrainingSnapshot::FILES
            .iter()
            .try_for_each(|f| snap.write(d, f))
    })
}

/// A training run's checkpoint slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Slot {
    /// The newest training checkpoint, which `--resume` continues from.
    Latest,
    /// The checkpoint with the best evaluation success on the selection seeds so far.
    Best,
}

impl Slot {
    /// Both slots.
    pub const ALL: [Slot; 2] = [Slot::Latest, Slot::Best];

    /// `latest` or `best`: the slot's name, and the name a run's checkpoint is given by on
    /// the command line (`OUT/best`), which [`resolve`] turns into its directory.
    pub const fn name(self) -> &'static str {
        match self {
            Slot::Latest => "latest",
            Slot::Best => "best",
        }
    }

    /// The slot's pointer file in the run directory: `latest.json`, `best.json`.
    pub fn pointer(self, run: &Path) -> PathBuf {
        run.join(alloc::format!("{}.json", self.name()))
    }

    /// The prefix of the slot's checkpoint directories: `ckpt-latest-`, `ckpt-best-`.
    fn prefix(self) -> String {
        alloc::format!("ckpt-{}-", self.name())
    }

    /// The old layout's directory for the slot (`latest/`), and the two its interrupted
    /// saves could leave (`.latest.tmp/`, `.latest.old/`).
    fn legacy(self, run: &Path) -> [PathBuf; 3] {
        let n = self.name();
        [
            run.join(n),
            run.join(alloc::format!(".{n}.tmp")),
            run.join(alloc::format!(".{n}.old")),
        ]
    }
}

/// What a slot's pointer file (`latest.json`, `best.json`) holds.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pointer {
    /// The checkpoint directory, a sibling of the pointer: `ckpt-latest-000000012288`.
    pub checkpoint: String,
    /// The checkpoint's env step count.
    pub global_step: u64,
}

/// Reads a slot's pointer: `None` when the run has none (a fresh run, or the old layout).
///
/// # Errors
/// I/O and parse errors; [`PolicyError::Format`] for a pointer naming anything but one of
/// the slot's checkpoint directories (a pointer is untrusted input).
pub fn read_pointer(run: &Path, slot: Slot) -> Result<Option<Pointer>> {
    let path = slot.pointer(run);
    if !path.exists() {
        return Ok(None);
    }
    let p: Pointer = read_json(&path)?;
    let name_ok = p.checkpoint.starts_with(&slot.prefix())
        && p.checkpoint
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if !name_ok {
        return Err(PolicyError::format(
            &path,
            alloc::format!(
                "names {:?}, not a {}* checkpoint directory",
                p.checkpoint,
                slot.prefix()
            ),
        ));
    }
    Ok(Some(p))
}

/// The directory a run's slot holds: the one its pointer names, else (a run written before
/// pointers) the old layout's `latest/` or `best/` directory; `None` when there is neither.
///
/// # Errors
/// As [`read_pointer`]; [`PolicyError::Format`] when the pointer names a directory that is
/// not there.
pub fn slot_dir(run: &Path, slot: Slot) -> Result<Option<PathBuf>> {
    if let Some(p) = read_pointer(run, slot)? {
        let dir = run.join(&p.checkpoint);
        if !dir.is_dir() {
            return Err(PolicyError::format(
                slot.pointer(run),
                alloc::format!("names {}, which is not there", dir.display()),
            ));
        }
        return Ok(Some(dir));
    }
    let [legacy, ..] = slot.legacy(run);
    Ok(legacy.is_dir().then_some(legacy))
}

/// The checkpoint directory a path given by a user names: `OUT/best` or `OUT/latest` of a
/// run follow the run's pointer (`OUT/best.json`); any other path, and a run of the old
/// layout (`OUT/best/` a directory), is itself.
///
/// # Errors
/// As [`slot_dir`]; [`PolicyError::Config`] for a run directory itself (name one of its
/// slots).
pub fn resolve(path: &Path) -> Result<PathBuf> {
    let name = path.file_name().and_then(|n| n.to_str());
    let parent = path.parent().unwrap_or(Path::new("."));
    for slot in Slot::ALL {
        if name == Some(slot.name()) && slot.pointer(parent).exists() {
            if let Some(dir) = slot_dir(parent, slot)? {
                return Ok(dir);
            }
        }
    }
    if !path.join(CONFIG_FILE).exists() && Slot::ALL.iter().any(|s| s.pointer(path).exists()) {
        return Err(PolicyError::Config(alloc::format!(
            "{} is a training run, not a checkpoint: name {}/best (selected on the selection \
             seeds) or {}/latest",
            path.display(),
            path.display(),
            path.display()
        )));
    }
    Ok(path.to_path_buf())
}

/// The steps of a [`save_slot`], in order; a kill can land between any two. Up to and
/// including step 7 the slot still holds the previous checkpoint; from step 8 (the
/// commit: one `rename`, [`SAVE_COMMIT_STEP`]) on, the new one.
pub const SAVE_STEPS: [&str; 10] = [
    "create a fresh ckpt-<slot>-<step> directory",
    "write and fsync model.safetensors",
    "write and fsync config.json",
    "write and fsync optimizer.safetensors",
    "write and fsync state.json",
    "fsync the checkpoint directory and the run directory",
    "write and fsync the pointer's temporary file .<slot>.json.tmp",
    "rename .<slot>.json.tmp over <slot>.json (the commit), fsync the run directory",
    "point the symlink <slot> at the new directory (a symlink renamed over the old one)",
    "remove the slot's older copies (other ckpt-<slot>-*, the old layout's <slot>/)",
];

/// Step of [`SAVE_STEPS`] from which the new checkpoint is the slot's (1-based): after
/// steps `1..SAVE_COMMIT_STEP` the slot holds the previous checkpoint.
pub const SAVE_COMMIT_STEP: usize = 8;

/// Saves a training checkpoint into a run's `slot`, crash-atomically: the checkpoint goes
/// into a fresh, uniquely named directory `ckpt-<slot>-<step>` (every file and the
/// directory fsynced), then the slot's pointer `<slot>.json` is switched to it with one
/// `rename` (the pointer written to a temporary file and fsynced first, the run
/// directory fsynced after), and only then are the slot's older copies removed, the old
/// layout's `<slot>/` directory included. A kill at any moment leaves the slot holding
/// either the previous complete checkpoint or the new one ([`SAVE_STEPS`]). Returns the
/// new checkpoint's directory.
///
/// On Unix a symlink `OUT/<slot>` follows the pointer (renamed into place after the
/// commit, before the older copies go), for tools that open `OUT/best` as a directory
/// without [`resolve`]; the pointer is the authority. Migrating an old-layout run, the
/// symlink can only take the `best/` directory's name once that is removed: a kill
/// between the two leaves no `OUT/best` entry, the pointer still naming the new checkpoint.
///
/// # Errors
/// I/O and serialisation errors.
pub fn save_slot(
    run: &Path,
    slot: Slot,
    ppo: &Ppo,
    env: &EnvConfig,
    best_eval: Option<(f64, u64)>,
    elapsed_s: f64,
    resume: Option<&ResumeState>,
) -> Result<PathBuf> {
    let snap = TrainingSnapshot {
        ppo,
        env,
        best_eval,
        elapsed_s,
        resume,
    };
    save_slot_until(run, slot, &snap, SAVE_STEPS.len())
}

/// [`save_slot`] stopping after step `last` of [`SAVE_STEPS`], as a kill there would (the
/// fault-injection point of the tests; `SAVE_STEPS.len()` for a whole save).
fn save_slot_until(
    run: &Path,
    slot: Slot,
    snap: &TrainingSnapshot<'_>,
    last: usize,
) -> Result<PathBuf> {
    std::fs::create_dir_all(run).map_err(|e| PolicyError::io(run, e))?;
    let step = snap.ppo.global_step;
    // 1: a name no directory has (a leftover of an interrupted save may hold the first).
    let base = alloc::format!("{}{step:012}", slot.prefix());
    let mut name = base.clone();
    let mut k = 0u32;
    while std::fs::symlink_metadata(run.join(&name)).is_ok() {
        k += 1;
        name = alloc::format!("{base}-{k}");
    }
    let dir = run.join(&name);
    std::fs::create_dir(&dir).map_err(|e| PolicyError::io(&dir, e))?;
    let mut done = 1;
    // 2-5: the files.
    for file in TrainingSnapshot::FILES {
        if done >= last {
            return Ok(dir);
        }
        snap.write(&dir, file)?;
        done += 1;
    }
    if done >= last {
        return Ok(dir);
    }
    // 6: the directory's entries, and the directory's own entry in the run.
    sync_dir(&dir)?;
    sync_dir(run)?;
    done += 1;
    if done >= last {
        return Ok(dir);
    }
    // 7: the pointer, beside its final name.
    let pointer = slot.pointer(run);
    let tmp = run.join(alloc::format!(".{}.json.tmp", slot.name()));
    write_json(
        &tmp,
        &Pointer {
            checkpoint: name.clone(),
            global_step: step,
        },
    )?;
    done += 1;
    if done >= last {
        return Ok(dir);
    }
    // 8: the commit.
    std::fs::rename(&tmp, &pointer).map_err(|e| PolicyError::io(&pointer, e))?;
    sync_dir(run)?;
    done += 1;
    if done >= last {
        return Ok(dir);
    }
    // 9: the convenience symlink (not where an old-layout directory still has the name).
    let linked = link_slot(run, slot, &name)?;
    done += 1;
    if done >= last {
        return Ok(dir);
    }
    // 10: the older copies, no longer named by anything.
    remove_older_copies(run, slot, &name)?;
    if !linked {
        link_slot(run, slot, &name)?;
    }
    Ok(dir)
}

/// Whether `path` is a directory itself, not a symlink to one (the old layout's slot).
fn is_real_dir(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok_and(|m| m.is_dir())
}

/// Points the symlink `run/<slot>` at `target` by renaming a fresh symlink over it; `false`
/// (nothing done) where a real directory has the name (an old-layout run).
#[cfg(unix)]
fn link_slot(run: &Path, slot: Slot, target: &str) -> Result<bool> {
    let link = run.join(slot.name());
    if is_real_dir(&link) {
        return Ok(false);
    }
    let tmp = run.join(alloc::format!(".{}.link.tmp", slot.name()));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    std::fs::rename(&tmp, &link).map_err(|e| PolicyError::io(&link, e))?;
    sync_dir(run)?;
    Ok(true)
}

#[cfg(not(unix))]
fn link_slot(_run: &Path, _slot: Slot, _target: &str) -> Result<bool> {
    Ok(true)
}

/// Removes a slot's checkpoint directories other than `keep`, and the old layout's.
fn remove_older_copies(run: &Path, slot: Slot, keep: &str) -> Result<()> {
    let prefix = slot.prefix();
    let entries = std::fs::read_dir(run).map_err(|e| PolicyError::io(run, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| PolicyError::io(run, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if name.starts_with(&prefix) && name != keep {
            remove_dir(&entry.path())?;
        }
    }
    for legacy in slot.legacy(run) {
        if is_real_dir(&legacy) {
            remove_dir(&legacy)?;
        }
    }
    sync_dir(run)
}

fn remove_dir(path: &Path) -> Result<()> {
    match std::fs::remove_dir_all(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(PolicyError::io(path, e)),
        _ => Ok(()),
    }
}

/// Every checkpoint-like entry of a run directory, described for a person: the pointers
/// and what they name, the `ckpt-*` directories, the old layout's `latest/` and `best/`
/// and their interrupted saves' `.latest.tmp/` and `.latest.old/`, each with the step its
/// `state.json` records, or why it has none. Empty for a directory without any.
pub fn describe_checkpoints(run: &Path) -> Vec<String> {
    let state = |dir: &Path| match read_train_state(dir) {
        Ok(s) => alloc::format!("step {}", s.global_step),
        Err(e) => alloc::format!("no readable state: {e}"),
    };
    let mut out = Vec::new();
    for slot in Slot::ALL {
        let p = slot.pointer(run);
        if p.exists() {
            out.push(match read_pointer(run, slot) {
                Ok(Some(ptr)) => alloc::format!("{} -> {}", p.display(), ptr.checkpoint),
                Ok(None) => p.display().to_string(),
                Err(e) => alloc::format!("{} (unreadable: {e})", p.display()),
            });
        }
        for legacy in slot.legacy(run) {
            if is_real_dir(&legacy) {
                out.push(alloc::format!("{}/ ({})", legacy.display(), state(&legacy)));
            }
        }
    }
    let mut ckpts: Vec<PathBuf> = std::fs::read_dir(run)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("ckpt-"))
        })
        .collect();
    ckpts.sort();
    for c in ckpts {
        out.push(alloc::format!("{}/ ({})", c.display(), state(&c)));
    }
    out
}

/// Reads a training checkpoint's `state.json`.
///
/// # Errors
/// I/O and parse errors naming the file.
pub fn read_train_state(dir: &Path) -> Result<TrainState> {
    read_json(&dir.join(STATE_FILE))
}

/// Reads `config.json` of a checkpoint and validates it: the policy config
/// ([`PolicyConfig::validate`]: every size within [`crate::limits`], the parameter count
/// with checked arithmetic) and the environment config, before anything sized by it is
/// allocated.
///
/// # Errors
/// I/O and parse errors naming the file; [`PolicyError::Config`] naming the file, the field
/// and its value.
pub fn load_config(dir: &Path) -> Result<CheckpointConfig> {
    let path = dir.join(CONFIG_FILE);
    let cfg: CheckpointConfig = read_json(&path)?;
    let invalid =
        |m: &dyn core::fmt::Display| PolicyError::Config(alloc::format!("{}: {m}", path.display()));
    cfg.policy.validate().map_err(|e| match e {
        PolicyError::Config(m) => invalid(&m),
        other => invalid(&other),
    })?;
    cfg.env
        .validate()
        .map_err(|e| invalid(&alloc::format!("env: {e}")))?;
    Ok(cfg)
}

/// One line per missing, unexpected, mis-shaped or mis-typed tensor; `expected` and `found`
/// map names to shape and dtype (as `Debug` prints it: `F32`).
fn shape_report(
    expected: &[(String, Vec<usize>, String)],
    found: &BTreeMap<&str, (Vec<usize>, String)>,
) -> String {
    let mut report = String::new();
    for (name, dims, dtype) in expected {
        match found.get(name.as_str()) {
            None => {
                let _ = writeln!(report, "  missing tensor {name} (expected shape {dims:?})");
            }
            Some((d, _)) if d != dims => {
                let _ = writeln!(
                    report,
                    "  tensor {name}: expected shape {dims:?}, found {d:?}"
                );
            }
            Some((_, t)) if t != dtype => {
                let _ = writeln!(report, "  tensor {name}: expected dtype {dtype}, found {t}");
            }
            Some(_) => {}
        }
    }
    for (k, (d, _)) in found {
        if !expected.iter().any(|(n, _, _)| n == k) {
            let _ = writeln!(report, "  unexpected tensor {k} (shape {d:?})");
        }
    }
    report
}

/// Compares the tensors of a weights file with the variables of `agent`: one line per
/// missing, unexpected or mis-shaped tensor, empty when they match.
pub fn mismatch_report(agent: &ActorCritic, tensors: &HashMap<String, Tensor>) -> String {
    let expected: Vec<(String, Vec<usize>, String)> = agent
        .named_vars()
        .into_iter()
        .map(|(n, v)| {
            let dims = v.dims().to_vec();
            (n, dims, alloc::format!("{:?}", v.dtype()))
        })
        .collect();
    let found = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.as_str(),
                (t.dims().to_vec(), alloc::format!("{:?}", t.dtype())),
            )
        })
        .collect();
    shape_report(&expected, &found)
}

/// Reads the header of a safetensors file (names, dtypes, shapes and offsets of its
/// tensors) without reading the data, and checks the file's length matches it.
///
/// # Errors
/// I/O errors; [`PolicyError::Format`] for a truncated, oversized or malformed header.
pub fn read_weights_header(path: &Path) -> Result<safetensors::tensor::Metadata> {
    use std::io::Read as _;
    let bad = |m: String| PolicyError::format(path, m);
    let mut file = std::fs::File::open(path).map_err(|e| PolicyError::io(path, e))?;
    let file_len = file.metadata().map_err(|e| PolicyError::io(path, e))?.len();
    let mut n = [0u8; 8];
    file.read_exact(&mut n)
        .map_err(|e| PolicyError::io(path, e))?;
    let n = u64::from_le_bytes(n);
    if n > MAX_HEADER_BYTES || n > file_len.saturating_sub(8) {
        return Err(bad(alloc::format!(
            "safetensors header of {n} bytes in a file of {file_len} bytes"
        )));
    }
    let mut header = alloc::vec![0u8; n as usize];
    file.read_exact(&mut header)
        .map_err(|e| PolicyError::io(path, e))?;
    let meta: safetensors::tensor::Metadata =
        serde_json::from_slice(&header).map_err(|e| bad(alloc::format!("header: {e}")))?;
    let want = (meta.data_len() as u64).saturating_add(8 + n);
    if want != file_len {
        return Err(bad(alloc::format!(
            "the header describes {want} bytes but the file has {file_len}"
        )));
    }
    Ok(meta)
}

/// Compares a weights file's header with the variables `cfg` implies
/// ([`PolicyConfig::param_shapes`]), before anything is built or the data is read.
///
/// # Errors
/// [`PolicyError::CheckpointMismatch`] listing every difference; as [`read_weights_header`]
/// and [`PolicyConfig::param_shapes`].
pub fn check_weights_header(cfg: &PolicyConfig, path: &Path) -> Result<()> {
    let meta = read_weights_header(path)?;
    let expected: Vec<(String, Vec<usize>, String)> = cfg
        .param_shapes()?
        .into_iter()
        .map(|(n, d)| (n, d, alloc::format!("{:?}", candle_core::DType::F32)))
        .collect();
    let infos = meta.tensors();
    let found = infos
        .iter()
        .map(|(k, i)| {
            (
                k.as_str(),
                (i.shape.clone(), alloc::format!("{:?}", i.dtype)),
            )
        })
        .collect();
    let report = shape_report(&expected, &found);
    if !report.is_empty() {
        return Err(PolicyError::CheckpointMismatch {
            path: path.to_path_buf(),
            report,
        });
    }
    Ok(())
}

/// How many values of `t` are NaN or ±∞ (on the host; f32 tensors).
fn count_non_finite(t: &Tensor) -> Result<usize> {
    let v: Vec<f32> = t
        .flatten_all()?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1()?;
    Ok(v.iter().filter(|x| !x.is_finite()).count())
}

/// Loads weights from `path` into `agent` after checking every name, shape and dtype, and
/// that every value is finite. Nothing is written into `agent` unless all checks pass.
///
/// # Errors
/// [`PolicyError::CheckpointMismatch`] listing every difference;
/// [`PolicyError::NonFiniteWeight`] naming the first tensor (by name) holding NaN or ±∞;
/// I/O errors.
pub fn load_weights(agent: &ActorCritic, path: &Path) -> Result<()> {
    // Read on the host: the finiteness check looks at every value there.
    let tensors = load_tensors(path, &Device::Cpu)?;
    let report = mismatch_report(agent, &tensors);
    if !report.is_empty() {
        return Err(PolicyError::CheckpointMismatch {
            path: path.to_path_buf(),
            report,
        });
    }
    let vars = agent.named_vars();
    for (name, _) in &vars {
        let t = &tensors[name];
        let count = count_non_finite(t)?;
        if count > 0 {
            return Err(PolicyError::NonFiniteWeight {
                path: path.to_path_buf(),
                tensor: name.clone(),
                count,
                total: t.elem_count(),
            });
        }
    }
    for (name, var) in vars {
        var.set(&tensors[&name].to_device(agent.device())?)?;
    }
    Ok(())
}

/// Loads a policy checkpoint from `dir` onto `device`: the entry point for evaluation and
/// deployment. In order: [`load_config`] (sizes validated), [`check_weights_header`]
/// (tensor names and shapes against the config, before building), the network built,
/// [`load_weights`] (again names and shapes, and every value finite).
///
/// `dir` may name a run's slot, `OUT/best` or `OUT/latest`: the checkpoint its pointer
/// names is loaded ([`resolve`]).
///
/// # Errors
/// As [`resolve`], [`load_config`], [`check_weights_header`] and [`load_weights`].
pub fn load_policy(dir: &Path, device: &Device) -> Result<(ActorCritic, CheckpointConfig)> {
    let dir = &resolve(dir)?;
    let cfg = load_config(dir)?;
    let weights = dir.join(MODEL_FILE);
    check_weights_header(&cfg.policy, &weights)?;
    let agent = ActorCritic::build(cfg.policy.clone(), device)?;
    load_weights(&agent, &weights)?;
    Ok((agent, cfg))
}

/// Restores a training checkpoint into `ppo` (whose network must match the checkpoint):
/// weights, optimiser moments, counters and rng. Returns the saved state.
///
/// # Errors
/// As [`load_weights`]; a missing or mismatched optimiser state.
pub fn load_training(dir: &Path, ppo: &mut Ppo) -> Result<TrainState> {
    load_weights(&ppo.agent, &dir.join(MODEL_FILE))?;
    let state = read_train_state(dir)?;
    let moments = load_tensors(&dir.join(OPTIMIZER_FILE), ppo.agent.device())?;
    let moments: Vec<(String, Tensor)> = moments.into_iter().collect();
    ppo.optimizer
        .load_state(&moments, state.optimizer_steps)
        .map_err(|e| PolicyError::Format {
            path: dir.join(OPTIMIZER_FILE),
            message: e.to_string(),
        })?;
    ppo.restore(state.rng, state.global_step, state.iteration);
    Ok(state)
}

/// The names of a run's `latest` and `best` checkpoints, `OUT/latest` and `OUT/best`: what
/// [`load_policy`] and [`resolve`] take (they follow the pointers); [`slot_dir`] gives the
/// directories themselves.
pub fn run_dirs(out: &Path) -> (PathBuf, PathBuf) {
    (out.join("latest"), out.join("best"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obs::{Method, ObsBatch, ObsSpec};
    use crate::ppo::PpoConfig;

    /// A fresh, empty temporary directory for one test.
    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(alloc::format!(
            "docir-policy-unit-{name}-{}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn small_net() -> ActorCritic {
        let mut cfg = PolicyConfig::new(ObsSpec::new(Method::Docir, 32, 32, 3));
        cfg.hidden = alloc::vec![32, 32];
        ActorCritic::new(cfg, &Device::Cpu, 7).unwrap()
    }

    /// Sets `k` values of `name` to `bad` (bypassing every check, as a damaged file would).
    fn poison(agent: &ActorCritic, name: &str, k: usize, bad: f32) {
        let (_, var) = agent
            .named_vars()
            .into_iter()
            .find(|(n, _)| n == name)
            .unwrap();
        let mut v: Vec<f32> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        v[..k].iter_mut().for_each(|x| *x = bad);
        var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap())
            .unwrap();
    }

    fn write_config(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
        let path = dir.join(CONFIG_FILE);
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        edit(&mut v);
        std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    }

    #[test]
    fn non_finite_weights_fail_to_load_naming_the_tensor() {
        for (bad, tensor, k) in [
            (f32::NAN, "trunk.0.weight", 3),
            (f32::INFINITY, "actor_mean.bias", 1),
            (f32::NEG_INFINITY, "encoder.wrist.conv0.weight", 2),
        ] {
            let dir = tmp("nonfinite");
            let net = small_net();
            save_policy(&dir, &net, &EnvConfig::default()).unwrap();
            // The clean checkpoint loads.
            load_policy(&dir, &Device::Cpu).unwrap();
            poison(&net, tensor, k, bad);
            save_policy(&dir, &net, &EnvConfig::default()).unwrap();
            let err = load_policy(&dir, &Device::Cpu).unwrap_err();
            match &err {
                PolicyError::NonFiniteWeight {
                    tensor: t,
                    count,
                    path,
                    ..
                } => {
                    assert_eq!(t, tensor);
                    assert_eq!(*count, k);
                    assert!(path.ends_with(MODEL_FILE), "{path:?}");
                }
                other => panic!("expected NonFiniteWeight, got {other:?}"),
            }
            let msg = err.to_string();
            assert!(
                msg.contains(&alloc::format!(
                    "weight `{tensor}` has {k} non-finite values"
                )),
                "{msg}"
            );
            // load_weights into an existing network refuses too and leaves it untouched.
            let fresh = small_net();
            let before = fresh.named_vars()[0].1.as_tensor().flatten_all().unwrap();
            let err = load_weights(&fresh, &dir.join(MODEL_FILE)).unwrap_err();
            assert!(
                matches!(err, PolicyError::NonFiniteWeight { .. }),
                "{err:?}"
            );
            let after = fresh.named_vars()[0].1.as_tensor().flatten_all().unwrap();
            assert_eq!(
                before.to_vec1::<f32>().unwrap(),
                after.to_vec1::<f32>().unwrap()
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn absurd_config_sizes_fail_quickly_with_config_errors() {
        let dir = tmp("absurd");
        save_policy(&dir, &small_net(), &EnvConfig::default()).unwrap();
        type Edit = fn(&mut serde_json::Value);
        let cases: [(&str, Edit); 4] = [
            ("hidden[0] = 1099511627776", |v| {
                v["policy"]["hidden"][0] = (1u64 << 40).into();
            }),
            ("obs.width = 1099511627776", |v| {
                v["policy"]["obs"]["width"] = (1u64 << 40).into();
                v["policy"]["encoder"]["width"] = (1u64 << 40).into();
            }),
            ("encoder.height = 1000000", |v| {
                v["policy"]["encoder"]["height"] = 1_000_000.into();
            }),
            ("encoder.out_dim = 1099511627776", |v| {
                v["policy"]["encoder"]["out_dim"] = (1u64 << 40).into();
            }),
        ];
        for (needle, edit) in cases {
            let saved = std::fs::read_to_string(dir.join(CONFIG_FILE)).unwrap();
            write_config(&dir, edit);
            let t = std::time::Instant::now();
            let err = load_policy(&dir, &Device::Cpu).unwrap_err();
            assert!(
                t.elapsed().as_secs() < 5,
                "{needle}: took {:?}",
                t.elapsed()
            );
            assert!(matches!(err, PolicyError::Config(_)), "{needle}: {err:?}");
            let msg = err.to_string();
            assert!(msg.contains(needle), "{msg}");
            assert!(msg.contains(CONFIG_FILE), "{msg}");
            let err = load_config(&dir).unwrap_err();
            assert!(matches!(err, PolicyError::Config(_)), "{needle}: {err:?}");
            std::fs::write(dir.join(CONFIG_FILE), saved).unwrap();
        }
        load_policy(&dir, &Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn weights_header_is_compared_with_the_config_before_building() {
        let dir = tmp("header");
        save_policy(&dir, &small_net(), &EnvConfig::default()).unwrap();
        // A valid config for another network: every difference is named from the header.
        write_config(&dir, |v| v["policy"]["hidden"][1] = 16.into());
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(
            matches!(err, PolicyError::CheckpointMismatch { .. }),
            "{err:?}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains("trunk.1.weight: expected shape [16, 32], found [32, 32]"),
            "{msg}"
        );
        assert!(msg.contains("critic.weight"), "{msg}");
        // A truncated weights file is a format error, found from the header alone.
        write_config(&dir, |v| v["policy"]["hidden"][1] = 32.into());
        let path = dir.join(MODEL_FILE);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PolicyError::Format { .. }), "{err:?}");
        // A header claiming a huge size.
        let mut huge = bytes.clone();
        huge[..8].copy_from_slice(&(1u64 << 60).to_le_bytes());
        std::fs::write(&path, &huge).unwrap();
        let err = load_policy(&dir, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PolicyError::Format { .. }), "{err:?}");
        std::fs::write(&path, &bytes).unwrap();
        load_policy(&dir, &Device::Cpu).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A small PPO run whose checkpoint records `step`, its network from `seed`.
    fn small_ppo(seed: u64, step: u64) -> Ppo {
        let mut spec = ObsSpec::new(Method::State, 16, 16, 2);
        spec.state_dim = 6;
        let mut cfg = PolicyConfig::new(spec);
        cfg.hidden = alloc::vec![16, 16];
        let agent = ActorCritic::new(cfg, &Device::Cpu, seed).unwrap();
        let ppo_cfg = PpoConfig {
            total_timesteps: 64,
            num_envs: 2,
            num_steps: 8,
            num_minibatches: 2,
            ..PpoConfig::default()
        };
        let mut ppo = Ppo::new(ppo_cfg, agent).unwrap();
        ppo.global_step = step;
        ppo.iteration = step / 16;
        ppo
    }

    /// The step a run's slot holds, after loading it all (weights, optimiser, state) into
    /// a fresh run and checking the weights are those of the network from `seeds[k]`.
    fn loaded(run: &Path, slot: Slot, seeds: &[(u64, u64)]) -> Option<u64> {
        let dir = slot_dir(run, slot).unwrap()?;
        let mut fresh = small_ppo(999, 0);
        let state = load_training(&dir, &mut fresh).unwrap();
        let (seed, _) = seeds
            .iter()
            .find(|(_, step)| *step == state.global_step)
            .expect("a step some save wrote");
        let want = small_ppo(*seed, 0);
        let w = |p: &Ppo| -> Vec<f32> {
            p.agent.named_vars()[0]
                .1
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        assert_eq!(w(&fresh), w(&want), "weights of step {}", state.global_step);
        // What a user names on a command line loads the same checkpoint.
        let (agent, _) = load_policy(&run.join(slot.name()), &Device::Cpu).unwrap();
        let p = agent.named_vars()[0].1.as_tensor().flatten_all().unwrap();
        assert_eq!(p.to_vec1::<f32>().unwrap(), w(&want));
        Some(state.global_step)
    }

    /// Truncates every file under `path` (or `path` itself) to half: what a crash before
    /// the data reached the disk could leave of files nothing has fsynced or committed.
    fn tear(path: &Path) {
        if path.is_dir() {
            for e in std::fs::read_dir(path).unwrap() {
                tear(&e.unwrap().path());
            }
        } else if path.is_file() {
            let bytes = std::fs::read(path).unwrap();
            std::fs::write(path, &bytes[..bytes.len() / 2]).unwrap();
        }
    }

    #[derive(Debug, Clone, Copy)]
    enum Start {
        Empty,
        Pointer,
        Legacy,
    }

    #[test]
    fn a_save_killed_after_any_step_leaves_the_old_or_the_new_checkpoint() {
        let env = EnvConfig::default();
        let (old, new, next) = ((1, 100), (2, 200), (3, 300));
        let seeds = [old, new, next];
        for start in [Start::Empty, Start::Pointer, Start::Legacy] {
            for k in 1..=SAVE_STEPS.len() {
                let run = tmp(&alloc::format!("kill-{start:?}-{k}"));
                let had_old = match start {
                    Start::Empty => false,
                    Start::Pointer => {
                        save_slot(
                            &run,
                            Slot::Latest,
                            &small_ppo(old.0, old.1),
                            &env,
                            None,
                            0.0,
                            None,
                        )
                        .unwrap();
                        true
                    }
                    Start::Legacy => {
                        // The old layout: a run's `latest/` directory.
                        let ppo = small_ppo(old.0, old.1);
                        save_training(&run.join("latest"), &ppo, &env, None, 0.0, None).unwrap();
                        true
                    }
                };
                let ppo = small_ppo(new.0, new.1);
                let snap = TrainingSnapshot {
                    ppo: &ppo,
                    env: &env,
                    best_eval: None,
                    elapsed_s: 0.0,
                    resume: None,
                };
                let dir = save_slot_until(&run, Slot::Latest, &snap, k).unwrap();
                if k < SAVE_COMMIT_STEP {
                    // Nothing fsynced or committed may have survived whole.
                    tear(&dir);
                    tear(&run.join(".latest.json.tmp"));
                }
                let got = loaded(&run, Slot::Latest, &seeds);
                let want = if k >= SAVE_COMMIT_STEP {
                    Some(new.1)
                } else if had_old {
                    Some(old.1)
                } else {
                    None
                };
                assert_eq!(
                    got,
                    want,
                    "{start:?}, killed after step {k}: {}",
                    SAVE_STEPS[k - 1]
                );
                // The next save goes through and leaves one copy.
                save_slot(
                    &run,
                    Slot::Latest,
                    &small_ppo(next.0, next.1),
                    &env,
                    None,
                    0.0,
                    None,
                )
                .unwrap();
                assert_eq!(loaded(&run, Slot::Latest, &seeds), Some(next.1));
                let mut names: Vec<String> = std::fs::read_dir(&run)
                    .unwrap()
                    .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                    .collect();
                names.sort();
                let mut want_names = alloc::vec!["ckpt-latest-000000000300", "latest.json"];
                if cfg!(unix) {
                    want_names.insert(1, "latest");
                }
                assert_eq!(names, want_names, "{start:?}, {k}");
                #[cfg(unix)]
                assert_eq!(
                    std::fs::read_link(run.join("latest")).unwrap(),
                    Path::new("ckpt-latest-000000000300")
                );
                let _ = std::fs::remove_dir_all(&run);
            }
        }
    }

    #[test]
    fn best_and_latest_are_separate_slots() {
        let run = tmp("slots");
        let env = EnvConfig::default();
        save_slot(
            &run,
            Slot::Best,
            &small_ppo(1, 100),
            &env,
            Some((0.5, 100)),
            0.0,
            None,
        )
        .unwrap();
        save_slot(
            &run,
            Slot::Latest,
            &small_ppo(2, 100),
            &env,
            None,
            0.0,
            None,
        )
        .unwrap();
        save_slot(
            &run,
            Slot::Latest,
            &small_ppo(3, 200),
            &env,
            None,
            0.0,
            None,
        )
        .unwrap();
        let seeds = [(1, 100), (3, 200)];
        let best = slot_dir(&run, Slot::Best).unwrap().unwrap();
        assert_eq!(read_train_state(&best).unwrap().best_eval, Some((0.5, 100)));
        assert_eq!(loaded(&run, Slot::Latest, &seeds), Some(200));
        // The same step saved twice (a redone iteration) gets a fresh directory.
        let d1 = save_slot(&run, Slot::Best, &small_ppo(1, 100), &env, None, 0.0, None).unwrap();
        assert_ne!(d1, best);
        assert!(!best.exists(), "the older copy is removed");
        assert_eq!(loaded(&run, Slot::Best, &seeds), Some(100));
        let _ = std::fs::remove_dir_all(&run);
    }

    #[test]
    fn pointers_are_untrusted_and_a_run_is_not_a_checkpoint() {
        let run = tmp("pointer");
        let env = EnvConfig::default();
        save_slot(
            &run,
            Slot::Latest,
            &small_ppo(1, 100),
            &env,
            None,
            0.0,
            None,
        )
        .unwrap();
        // A run directory itself is not a checkpoint: the error says what to name.
        let err = load_policy(&run, &Device::Cpu).unwrap_err();
        assert!(matches!(err, PolicyError::Config(_)), "{err:?}");
        assert!(err.to_string().contains("/best"), "{err}");
        for bad in [
            r#"{"checkpoint": "../elsewhere", "global_step": 1}"#,
            r#"{"checkpoint": "ckpt-best-000000000100", "global_step": 1}"#,
            r#"{"checkpoint": "ckpt-latest-000000000999", "global_step": 1}"#,
            r#"{"checkpoint": "ckpt-latest-0000"#,
        ] {
            std::fs::write(Slot::Latest.pointer(&run), bad).unwrap();
            let err = slot_dir(&run, Slot::Latest).unwrap_err();
            assert!(matches!(err, PolicyError::Format { .. }), "{bad}: {err:?}");
            assert!(
                load_policy(&run.join("latest"), &Device::Cpu).is_err(),
                "{bad}"
            );
        }
        let _ = std::fs::remove_dir_all(&run);
    }

    #[test]
    fn committed_checkpoints_still_load_and_act() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../checkpoints");
        let mut loaded = 0;
        for name in [
            "docir-pick-varying-2c1p",
            "docir-pick-varying-3c2p",
            "docir-place-varying-3c2p",
        ] {
            let dir = root.join(name);
            if !dir.join(MODEL_FILE).exists() {
                continue;
            }
            let (agent, cfg) = load_policy(&dir, &Device::Cpu).unwrap();
            let spec = &cfg.policy.obs;
            let x = ObsBatch::zeros(spec, 2)
                .to_tensors(spec, &Device::Cpu)
                .unwrap();
            assert_eq!(agent.act_deterministic(&x).unwrap().len(), 2);
            loaded += 1;
        }
        assert!(loaded > 0, "no committed checkpoint under {root:?}");
    }
}
