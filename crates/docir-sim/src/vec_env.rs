//! A batch of environments stepped in parallel on a rayon pool, with Gymnasium-style
//! auto-reset: what PPO trains from and what the throughput benchmark measures.
//!
//! Episode `k` of environment `i` (of `n`) uses the seed `base_seed + k·n + i`, so the
//! batch's trajectories depend only on `(base_seed, actions)`, never on the thread count or
//! scheduling, and two batches whose base seeds are further apart than the episodes they run
//! never share an episode. When an episode ends inside [`VecEnv::step`], the returned
//! [`Step`] carries the new episode's first observation in `obs` and the ended episode's last
//! one in `final_obs` (needed to bootstrap values on truncation).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::api::{Action, Env, EnvSnapshot, Observation, Step};
use crate::config::EnvConfig;
use crate::env::SimEnv;
use crate::error::SimError;

/// What [`VecEnv::snapshot`] keeps: the seed scheme's position and every environment's
/// state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VecEnvSnapshot {
    /// The batch's base seed.
    pub base_seed: u64,
    /// Per environment, the index of its current episode.
    pub episodes: Vec<u64>,
    /// Per environment, its state.
    pub envs: Vec<EnvSnapshot>,
}

/// `n` independent environments of any [`Env`] (by default [`SimEnv`]s).
#[derive(Debug)]
pub struct VecEnv<E = SimEnv> {
    envs: Vec<E>,
    base_seed: u64,
    episodes: Vec<u64>,
    pool: Option<rayon::ThreadPool>,
}

impl VecEnv<SimEnv> {
    /// Builds `num_envs` simulators of `cfg`, stepped on rayon's global pool.
    ///
    /// # Errors
    /// As [`SimEnv::new`]; [`SimError::Config`] for `num_envs == 0`.
    pub fn new(cfg: EnvConfig, num_envs: usize, base_seed: u64) -> Result<Self, SimError> {
        if num_envs == 0 {
            return Err(SimError::config("num_envs", "must be at least 1"));
        }
        let envs = (0..num_envs)
            .map(|_| SimEnv::new(cfg.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self::from_envs(envs, base_seed))
    }

    /// As [`VecEnv::new`] on a dedicated pool of `threads` threads.
    ///
    /// # Errors
    /// As [`VecEnv::new`]; [`SimError::Config`] if the pool cannot be built.
    pub fn with_threads(
        cfg: EnvConfig,
        num_envs: usize,
        base_seed: u64,
        threads: usize,
    ) -> Result<Self, SimError> {
        let mut v = Self::new(cfg, num_envs, base_seed)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .build()
            .map_err(|e| SimError::config("threads", e.to_string()))?;
        v.pool = Some(pool);
        Ok(v)
    }
}

impl<E: Env + Send> VecEnv<E> {
    /// A batch over `envs` (not yet reset), stepped on rayon's current pool.
    pub fn from_envs(envs: Vec<E>, base_seed: u64) -> Self {
        let n = envs.len();
        Self {
            envs,
            base_seed,
            episodes: vec![0; n],
            pool: None,
        }
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    /// The environments (e.g. for the expert's ground truth).
    pub fn envs(&self) -> &[E] {
        &self.envs
    }

    /// The seed of episode `k` of env `i`.
    fn seed(&self, i: usize, k: u64) -> u64 {
        let n = self.envs.len() as u64;
        self.base_seed
            .wrapping_add(k.wrapping_mul(n))
            .wrapping_add(i as u64)
    }

    fn on_pool<R: Send>(pool: Option<&rayon::ThreadPool>, f: impl FnOnce() -> R + Send) -> R {
        match pool {
            Some(p) => p.install(f),
            None => f(),
        }
    }

    /// Starts the current episode of every environment (the first, on a fresh batch).
    ///
    /// # Errors
    /// The first environment's reset error.
    pub fn reset(&mut self) -> Result<Vec<Observation>, SimError> {
        let seeds: Vec<u64> = (0..self.envs.len())
            .map(|i| self.seed(i, self.episodes[i]))
            .collect();
        let envs = &mut self.envs;
        Self::on_pool(self.pool.as_ref(), || {
            envs.par_iter_mut()
                .zip(seeds)
                .map(|(env, s)| env.reset(s))
                .collect()
        })
    }

    /// The batch's state between two steps, for [`VecEnv::restore`]; `None` if an
    /// environment keeps no snapshot ([`Env::snapshot`]).
    pub fn snapshot(&self) -> Option<VecEnvSnapshot> {
        Some(VecEnvSnapshot {
            base_seed: self.base_seed,
            episodes: self.episodes.clone(),
            envs: self
                .envs
                .iter()
                .map(Env::snapshot)
                .collect::<Option<Vec<_>>>()?,
        })
    }

    /// Puts every environment and the seed scheme into `snapshot`'s state and returns the
    /// observations they gave last, as [`VecEnv::reset`] returns the first ones: the next
    /// [`VecEnv::step`] continues where the snapshot's batch was.
    ///
    /// # Errors
    /// [`SimError::Snapshot`] for a snapshot of another number of environments; the first
    /// environment's [`Env::restore`] error.
    pub fn restore(&mut self, snapshot: &VecEnvSnapshot) -> Result<Vec<Observation>, SimError> {
        let n = self.envs.len();
        if snapshot.envs.len() != n || snapshot.episodes.len() != n {
            return Err(SimError::Snapshot(format!(
                "a snapshot of {} environments for a batch of {n}",
                snapshot.envs.len()
            )));
        }
        let envs = &mut self.envs;
        let obs = Self::on_pool(self.pool.as_ref(), || {
            envs.par_iter_mut()
                .zip(&snapshot.envs)
                .map(|(env, s)| env.restore(s))
                .collect::<Result<Vec<_>, _>>()
        })?;
        self.base_seed = snapshot.base_seed;
        self.episodes.clone_from(&snapshot.episodes);
        Ok(obs)
    }

    /// Steps every environment with its action; an ended episode is reset at once with the
    /// next episode's seed.
    ///
    /// # Errors
    /// [`SimError::BatchSize`] for a wrong number of actions, otherwise the first
    /// environment's error (non-finite action, not reset, ...).
    pub fn step(&mut self, actions: &[Action]) -> Result<Vec<Step>, SimError> {
        if actions.len() != self.envs.len() {
            return Err(SimError::BatchSize {
                got: actions.len(),
                expected: self.envs.len(),
            });
        }
        let next: Vec<u64> = (0..self.envs.len())
            .map(|i| self.seed(i, self.episodes[i] + 1))
            .collect();
        let envs = &mut self.envs;
        let steps: Vec<Step> = Self::on_pool(self.pool.as_ref(), || {
            envs.par_iter_mut()
                .zip(actions.par_iter())
                .zip(next)
                .map(|((env, a), seed)| -> Result<Step, SimError> {
                    let mut s = env.step(a)?;
                    if s.terminated || s.truncated {
                        let first = env.reset(seed)?;
                        let last = core::mem::replace(&mut s.obs, first);
                        s.final_obs = Some(Box::new(last));
                    }
                    Ok(s)
                })
                .collect::<Result<_, _>>()
        })?;
        for (i, s) in steps.iter().enumerate() {
            if s.terminated || s.truncated {
                self.episodes[i] += 1;
            }
        }
        Ok(steps)
    }
}
