//! A bank of Pick success states on disk: the start states of Place, and how they are made
//! ([`StateBank::from_pick_successes`]: the scripted expert on Pick episodes).
//!
//! JSON (serde) with a format tag and version, the scene size it was made for, and the
//! states. Loading checks all of it, so a truncated, edited or foreign file is a
//! [`SimError::CorruptState`] naming the file, never a panic.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::api::{Action, Step};
use crate::config::EnvConfig;
use crate::error::SimError;
use crate::expert::Expert;
use crate::state::{GroundTruth, SimState};

const FORMAT: &str = "docir-sim/state-bank";
const VERSION: u32 = 1;

/// What harvesting Pick successes needs of an environment ([`crate::env::SimEnv`] is one).
/// A trait rather than the environment itself, so that the environment, which starts Place
/// episodes from a bank, need not be imported here.
pub trait PickEpisodes {
    /// The environment's config (scene size and episode length).
    fn config(&self) -> &EnvConfig;

    /// Starts a Pick episode from `seed` with the arm at home; `cube` is the cube to pick
    /// (`None`: the one the config's target mode picks). No episode look is sampled: the
    /// state is what a bank stores.
    ///
    /// # Errors
    /// Placement errors.
    fn start_pick(&mut self, seed: u64, cube: Option<usize>) -> Result<(), SimError>;

    /// The true state the expert reads.
    fn ground_truth(&self) -> GroundTruth<'_>;

    /// One control step of the episode.
    ///
    /// # Errors
    /// As [`crate::api::Env::step`].
    fn step_pick(&mut self, action: &Action) -> Result<Step, SimError>;
}

/// Runs `expert` on one Pick episode of `env` from `seed` (picking `cube`, if given) for at
/// most `max_steps` steps. Returns whether the episode succeeded; `env` then holds the success
/// state, the start of a Place episode.
///
/// # Errors
/// As [`PickEpisodes::start_pick`] and [`PickEpisodes::step_pick`].
pub fn pick_succeeds<E: PickEpisodes + ?Sized>(
    env: &mut E,
    expert: &mut Expert,
    seed: u64,
    cube: Option<usize>,
    max_steps: u32,
) -> Result<bool, SimError> {
    env.start_pick(seed, cube)?;
    expert.reset();
    for _ in 0..max_steps {
        let action = expert.act(&env.ground_truth());
        let step = env.step_pick(&action)?;
        if step.info.success {
            return Ok(true);
        }
        if step.terminated || step.truncated {
            return Ok(false);
        }
    }
    Ok(false)
}

/// Pick success states for one scene size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateBank {
    /// Always `"docir-sim/state-bank"`.
    pub format: String,
    /// File format version.
    pub version: u32,
    /// Cubes in every state.
    pub cubes: usize,
    /// Plates in every state.
    pub plates: usize,
    /// The states (each has a held cube).
    pub states: Vec<SimState>,
}

impl StateBank {
    /// An empty bank for a scene size.
    pub fn new(cubes: usize, plates: usize) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            cubes,
            plates,
            states: Vec::new(),
        }
    }

    /// Place start states from Pick successes: runs `expert` on one Pick episode of `env` per
    /// seed of `seeds`, in order, and keeps the state at each success, until the bank holds
    /// `max_states`. Returns the bank (for `env`'s scene size) and the episodes run.
    ///
    /// # Errors
    /// As [`pick_succeeds`]; [`SimError::StateMismatch`] if a success holds nothing.
    pub fn from_pick_successes<E: PickEpisodes + ?Sized>(
        env: &mut E,
        expert: &mut Expert,
        seeds: impl IntoIterator<Item = u64>,
        max_states: usize,
    ) -> Result<(Self, usize), SimError> {
        let cfg = env.config();
        let mut bank = Self::new(cfg.cubes, cfg.plates);
        let mut tried = 0;
        for seed in seeds {
            if bank.states.len() >= max_states {
                break;
            }
            tried += 1;
            if pick_succeeds(env, expert, seed, None, u32::MAX)? {
                bank.push(env.ground_truth().state.clone())?;
            }
        }
        Ok((bank, tried))
    }

    /// Adds a Pick success state.
    ///
    /// # Errors
    /// [`SimError::StateMismatch`] if it holds nothing or has another scene size.
    pub fn push(&mut self, state: SimState) -> Result<(), SimError> {
        let index = self.states.len();
        self.check_state(index, &state)?;
        self.states.push(state);
        Ok(())
    }

    fn check_state(&self, index: usize, s: &SimState) -> Result<(), SimError> {
        let mismatch = |reason: String| SimError::StateMismatch { index, reason };
        if s.cubes != self.cubes || s.plates != self.plates {
            return Err(mismatch(format!(
                "scene ({}, {}) but the bank is for ({}, {})",
                s.cubes, s.plates, self.cubes, self.plates
            )));
        }
        let g = s
            .grasp
            .ok_or_else(|| mismatch("no object is held (not a Pick success state)".into()))?;
        if g.object >= s.cubes || s.objects.len() < s.cubes + s.plates {
            return Err(mismatch("held object or object list inconsistent".into()));
        }
        let finite = s.q.iter().chain(&s.qd).all(|v| v.is_finite())
            && s.opening.is_finite()
            && g.rel.iter().all(|v| v.is_finite())
            && s.objects.iter().all(|o| {
                o.pos.iter().chain(&o.start_pos).all(|v| v.is_finite()) && o.yaw.is_finite()
            });
        if !finite {
            return Err(mismatch("non-finite values".into()));
        }
        Ok(())
    }

    /// Checks that the bank fits `cfg` (scene size and distractor count).
    ///
    /// # Errors
    /// [`SimError::StateMismatch`], [`SimError::EmptyBank`].
    pub fn check_compatible(&self, cfg: &EnvConfig) -> Result<(), SimError> {
        if self.states.is_empty() {
            return Err(SimError::EmptyBank);
        }
        if self.cubes != cfg.cubes || self.plates != cfg.plates {
            return Err(SimError::StateMismatch {
                index: 0,
                reason: format!(
                    "bank for ({}, {}) but the config has ({}, {})",
                    self.cubes, self.plates, cfg.cubes, cfg.plates
                ),
            });
        }
        for (i, s) in self.states.iter().enumerate() {
            if s.objects.len() != cfg.num_objects() {
                return Err(SimError::StateMismatch {
                    index: i,
                    reason: format!(
                        "{} objects but the config has {}",
                        s.objects.len(),
                        cfg.num_objects()
                    ),
                });
            }
        }
        Ok(())
    }

    /// Writes the bank as JSON.
    ///
    /// # Errors
    /// [`SimError::Io`].
    pub fn save(&self, path: &Path) -> Result<(), SimError> {
        let text = serde_json::to_string(self).map_err(|e| SimError::CorruptState {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        std::fs::write(path, text).map_err(|source| SimError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads and checks a bank.
    ///
    /// # Errors
    /// [`SimError::Io`] if unreadable, [`SimError::CorruptState`] if it is not a valid bank.
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read(path).map_err(|source| SimError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let corrupt = |reason: String| SimError::CorruptState {
            path: path.to_path_buf(),
            reason,
        };
        let bank: StateBank = serde_json::from_slice(&text).map_err(|e| corrupt(e.to_string()))?;
        if bank.format != FORMAT {
            return Err(corrupt(format!(
                "format {:?}, expected {FORMAT:?}",
                bank.format
            )));
        }
        if bank.version != VERSION {
            return Err(corrupt(format!(
                "version {}, expected {VERSION}",
                bank.version
            )));
        }
        for (i, s) in bank.states.iter().enumerate() {
            bank.check_state(i, s).map_err(|e| corrupt(e.to_string()))?;
        }
        Ok(bank)
    }
}
