//! The vector-env interface PPO rolls out from, implemented by [`docir_sim::VecEnv`] (one
//! vectorised environment for training and the benchmarks, with Gymnasium-style auto-reset:
//! the ended episode's last observation comes back as `final_obs`, so truncated episodes can
//! be bootstrapped).

use alloc::vec::Vec;

use docir_sim::env::{Action, Env, Observation, Step};
use docir_sim::vec_env::VecEnvSnapshot;

use crate::{PolicyError, Result};

/// A batch of environments stepped in lock-step.
pub trait VectorEnv {
    /// Number of environments.
    fn num_envs(&self) -> usize;

    /// Resets every environment and returns the first observations.
    ///
    /// # Errors
    /// Simulator errors.
    fn reset(&mut self) -> Result<Vec<Observation>>;

    /// Steps every environment; an ended episode is reset at once (`Step::obs` is the new
    /// episode's first observation, `Step::final_obs` the ended one's last).
    ///
    /// # Errors
    /// Simulator errors; [`PolicyError::Config`] for a wrong number of actions.
    fn step(&mut self, actions: &[Action]) -> Result<Vec<Step>>;

    /// The batch's state between two steps, for [`VectorEnv::restore`]; `None` where it
    /// keeps none (the default).
    fn snapshot(&self) -> Option<VecEnvSnapshot> {
        None
    }

    /// Puts the batch into `snapshot`'s state and returns the observations it gave last.
    ///
    /// # Errors
    /// A snapshot of another batch; a batch that cannot restore (the default).
    fn restore(&mut self, snapshot: &VecEnvSnapshot) -> Result<Vec<Observation>> {
        let _ = snapshot;
        Err(PolicyError::Sim(docir_sim::SimError::Snapshot(
            "this vector env cannot restore snapshots".into(),
        )))
    }
}

/// The vectorised environment training uses: [`docir_sim::VecEnv`] over any
/// [`Env`] (episode `k` of env `i` of `n` uses seed `base_seed + k·n + i`).
pub type EnvPool<E> = docir_sim::VecEnv<E>;

fn sim(e: docir_sim::error::SimError) -> PolicyError {
    PolicyError::Sim(e)
}

impl<E: Env + Send> VectorEnv for docir_sim::VecEnv<E> {
    fn num_envs(&self) -> usize {
        docir_sim::VecEnv::num_envs(self)
    }

    fn reset(&mut self) -> Result<Vec<Observation>> {
        docir_sim::VecEnv::reset(self).map_err(sim)
    }

    fn step(&mut self, actions: &[Action]) -> Result<Vec<Step>> {
        match docir_sim::VecEnv::step(self, actions) {
            Err(docir_sim::SimError::BatchSize { got, expected }) => Err(PolicyError::Config(
                alloc::format!("{got} actions for {expected} envs"),
            )),
            r => r.map_err(sim),
        }
    }

    fn snapshot(&self) -> Option<VecEnvSnapshot> {
        docir_sim::VecEnv::snapshot(self)
    }

    fn restore(&mut self, snapshot: &VecEnvSnapshot) -> Result<Vec<Observation>> {
        docir_sim::VecEnv::restore(self, snapshot).map_err(sim)
    }
}
