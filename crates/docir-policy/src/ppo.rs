//! PPO in the order of CleanRL's `ppo_continuous_action.py` and ManiSkill's `ppo_rgb.py`,
//! to be read top to bottom: the config and its derived sizes, the storage, the rollout
//! (with value bootstrap on truncation from the final observation), GAE, the flattened
//! `b_*` batch, epochs × minibatches `mb_*` of clipped surrogate + value loss − entropy
//! bonus, global grad-norm clipping, the target-KL stop and explained variance.
//!
//! Metric keys follow CleanRL: `charts/*`, `losses/*`.

use alloc::collections::VecDeque;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use std::collections::BTreeMap;
use std::time::Instant;

use candle_core::Tensor;
use docir_sim::vec_env::VecEnvSnapshot;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::actor_critic::{to_env_action, ActorCritic, ACTION_DIM};
use crate::obs::{ObsBatch, ObsEncoder};
use crate::optim::{clip_scale, grad_norm, AdamW, AdamWConfig};
use crate::venv::VectorEnv;
use crate::{PolicyError, Result};

// ---------------------------------------------------------------------------------------
// Config
// ---------------------------------------------------------------------------------------

/// PPO hyperparameters. Defaults are sized for a 2-core CPU (see the crate README): a
/// rollout of 32 envs × 64 steps (2,048 samples, a quarter of ManiSkill's 512 × 50 on a
/// GPU) trained for 2 epochs in minibatches of 256, so that one update costs about as
/// much CPU as the rollout that fed it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    // -- general
    /// Seed of the network init, action sampling, minibatch order and env episodes.
    pub seed: u64,
    /// Env steps to train for (all envs together).
    pub total_timesteps: u64,
    // -- algorithm
    /// Parallel environments.
    pub num_envs: usize,
    /// Steps per env per rollout.
    pub num_steps: usize,
    /// Adam learning rate (start of the schedule).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the run.
    pub anneal_lr: bool,
    /// Discount factor.
    pub gamma: f32,
    /// GAE lambda.
    pub gae_lambda: f32,
    /// Minibatches per epoch.
    pub num_minibatches: usize,
    /// Passes over each rollout.
    pub update_epochs: usize,
    /// Normalise advantages per minibatch.
    pub norm_adv: bool,
    /// Surrogate clipping coefficient.
    pub clip_coef: f32,
    /// Clip the value loss around the old values (ManiSkill: off).
    pub clip_vloss: bool,
    /// Entropy bonus coefficient.
    pub ent_coef: f32,
    /// Value loss coefficient.
    pub vf_coef: f32,
    /// Global gradient-norm limit.
    pub max_grad_norm: f64,
    /// Stop the update when the approximate KL exceeds this (checked per minibatch).
    pub target_kl: Option<f32>,
    /// Adam epsilon.
    pub adam_eps: f64,
    /// Treat success as absorbing: a successful termination is bootstrapped with
    /// `r / (1 − γ)` (its reward forever) instead of 0. With dense per-step rewards in
    /// [0, 1], a plain terminal makes ending the episode by success worth less than
    /// hovering just before it.
    pub absorbing_success: bool,
    /// Episodes in the rolling window of `charts/*` statistics.
    pub stats_window: usize,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            total_timesteps: 2_000_000,
            num_envs: 32,
            num_steps: 64,
            learning_rate: 3e-4,
            anneal_lr: true,
            gamma: 0.9,
            gae_lambda: 0.9,
            num_minibatches: 8,
            update_epochs: 2,
            norm_adv: true,
            clip_coef: 0.2,
            clip_vloss: false,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: Some(0.2),
            adam_eps: 1e-5,
            absorbing_success: true,
            stats_window: 100,
        }
    }
}

/// Sizes filled in at run time (CleanRL's "to be filled in runtime").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Derived {
    /// Samples per rollout: `num_envs · num_steps`.
    pub batch_size: usize,
    /// Samples per minibatch: `batch_size / num_minibatches`.
    pub minibatch_size: usize,
    /// Rollout + update iterations: `total_timesteps / batch_size`.
    pub num_iterations: u64,
}

impl PpoConfig {
    /// The derived sizes.
    ///
    /// # Errors
    /// [`PolicyError::Config`] for zero sizes, a batch that does not split into the
    /// minibatches, or out-of-range coefficients.
    pub fn derived(&self) -> Result<Derived> {
        let bad = |m: String| Err(PolicyError::Config(m));
        if self.num_envs == 0 || self.num_steps == 0 || self.num_minibatches == 0 {
            return bad("num_envs, num_steps and num_minibatches must be > 0".to_string());
        }
        let batch_size = self.num_envs * self.num_steps;
        if !batch_size.is_multiple_of(self.num_minibatches) {
            return bad(alloc::format!(
                "batch of {batch_size} samples does not split into {} minibatches",
                self.num_minibatches
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must be in [0, 1]".to_string());
        }
        if self.absorbing_success && self.gamma >= 1.0 {
            return bad("absorbing_success needs gamma < 1".to_string());
        }
        if self.learning_rate.is_nan()
            || self.learning_rate <= 0.0
            || self.max_grad_norm.is_nan()
            || self.max_grad_norm <= 0.0
        {
            return bad("learning_rate and max_grad_norm must be > 0".to_string());
        }
        Ok(Derived {
            batch_size,
            minibatch_size: batch_size / self.num_minibatches,
            num_iterations: (self.total_timesteps / batch_size as u64).max(1),
        })
    }
}

// ---------------------------------------------------------------------------------------
// GAE
// ---------------------------------------------------------------------------------------

/// Generalised advantage estimation over `[num_steps, num_envs]` storage (row `t · N + e`).
///
/// `dones[t]` says observation `t` starts a new episode (the step before it ended one);
/// `final_values[t]` is what step `t`'s ended episode is bootstrapped with (the value of
/// its final observation on truncation, 0 on failure). `next_value` / `next_done` belong
/// to the observation after the rollout. Returns `(advantages, returns)`.
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[f32],
    final_values: &[f32],
    next_value: &[f32],
    next_done: &[f32],
    num_envs: usize,
    gamma: f32,
    lambda: f32,
) -> (Vec<f32>, Vec<f32>) {
    let n = num_envs;
    let steps = rewards.len() / n;
    let mut adv = alloc::vec![0f32; rewards.len()];
    for e in 0..n {
        let mut lastgaelam = 0f32;
        for t in (0..steps).rev() {
            let (next_not_done, next_values) = if t + 1 == steps {
                (1.0 - next_done[e], next_value[e])
            } else {
                (1.0 - dones[(t + 1) * n + e], values[(t + 1) * n + e])
            };
            let i = t * n + e;
            let real_next_values = next_not_done * next_values + final_values[i];
            let delta = rewards[i] + gamma * real_next_values - values[i];
            lastgaelam = delta + gamma * lambda * next_not_done * lastgaelam;
            adv[i] = lastgaelam;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// `1 − Var(y − ŷ) / Var(y)`; NaN when `y` is constant.
pub fn explained_variance(y_pred: &[f32], y_true: &[f32]) -> f64 {
    fn var(x: impl Iterator<Item = f64> + Clone) -> f64 {
        let n = x.clone().count() as f64;
        let m = x.clone().sum::<f64>() / n;
        x.map(|v| (v - m) * (v - m)).sum::<f64>() / n
    }
    let vy = var(y_true.iter().map(|&v| f64::from(v)));
    if vy == 0.0 {
        return f64::NAN;
    }
    let vd = var(y_true
        .iter()
        .zip(y_pred)
        .map(|(&t, &p)| f64::from(t) - f64::from(p)));
    1.0 - vd / vy
}

// ---------------------------------------------------------------------------------------
// Storage
// ---------------------------------------------------------------------------------------

/// Rollout storage, `[num_steps, num_envs]` flattened to rows `t · N + e`.
#[derive(Debug)]
struct Storage {
    obs: ObsBatch,
    actions: Vec<f32>,
    logprobs: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<f32>,
    values: Vec<f32>,
    final_values: Vec<f32>,
}

/// Completed-episode statistics over a rolling window.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct EpisodeStats {
    window: usize,
    returns: VecDeque<f32>,
    lengths: VecDeque<u32>,
    successes: VecDeque<bool>,
    completed: u64,
    // Per env: running return, length and whether success was reached.
    run_return: Vec<f32>,
    run_length: Vec<u32>,
    run_success: Vec<bool>,
}

impl EpisodeStats {
    fn new(window: usize, num_envs: usize) -> Self {
        Self {
            window: window.max(1),
            run_return: alloc::vec![0.0; num_envs],
            run_length: alloc::vec![0; num_envs],
            run_success: alloc::vec![false; num_envs],
            ..Default::default()
        }
    }

    fn record(&mut self, env: usize, reward: f32, success: bool, done: bool) {
        self.run_return[env] += reward;
        self.run_length[env] += 1;
        self.run_success[env] |= success;
        if done {
            if self.returns.len() == self.window {
                self.returns.pop_front();
                self.lengths.pop_front();
                self.successes.pop_front();
            }
            self.returns.push_back(self.run_return[env]);
            self.lengths.push_back(self.run_length[env]);
            self.successes.push_back(self.run_success[env]);
            self.completed += 1;
            self.run_return[env] = 0.0;
            self.run_length[env] = 0;
            self.run_success[env] = false;
        }
    }

    fn mean<T: Copy>(v: &VecDeque<T>, f: impl Fn(T) -> f64) -> f64 {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().map(|&x| f(x)).sum::<f64>() / v.len() as f64
        }
    }
}

/// One iteration's metrics, keyed as CleanRL logs them.
pub type Metrics = BTreeMap<String, f64>;

/// The random-number state of a run, saved with checkpoints so a resumed run continues the
/// same stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The ChaCha8 seed.
    pub seed: [u8; 32],
    /// The stream.
    pub stream: u64,
    /// Position in the stream (words).
    pub word_pos: u128,
}

/// What a run carries from one iteration into the next besides the networks, the optimiser,
/// the rng and the environments: which envs' episodes just ended and the episode statistics
/// (running and windowed). Saved with checkpoints, so a resumed run continues exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutState {
    next_done: Vec<f32>,
    stats: EpisodeStats,
}

// ---------------------------------------------------------------------------------------
// The agent's training loop
// ---------------------------------------------------------------------------------------

/// A PPO run: the agent, its optimiser, the rollout storage and the counters.
pub struct Ppo {
    /// Hyperparameters.
    pub cfg: PpoConfig,
    derived: Derived,
    /// The network.
    pub agent: ActorCritic,
    /// Its optimiser.
    pub optimizer: AdamW,
    encoder: ObsEncoder,
    storage: Storage,
    next_obs: ObsBatch,
    next_done: Vec<f32>,
    rng: ChaCha8Rng,
    stats: EpisodeStats,
    /// Env steps taken so far (all envs).
    pub global_step: u64,
    /// Iterations completed.
    pub iteration: u64,
}

impl core::fmt::Debug for Ppo {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Ppo")
            .field("cfg", &self.cfg)
            .field("global_step", &self.global_step)
            .field("iteration", &self.iteration)
            .finish_non_exhaustive()
    }
}

impl Ppo {
    /// Sets up a run for `agent` (storage, optimiser, rng from `cfg.seed`).
    ///
    /// # Errors
    /// As [`PpoConfig::derived`]; candle errors.
    pub fn new(cfg: PpoConfig, agent: ActorCritic) -> Result<Self> {
        let derived = cfg.derived()?;
        let spec = agent.config().obs.clone();
        let b = derived.batch_size;
        let optimizer = AdamW::new(
            agent.named_vars(),
            AdamWConfig {
                lr: cfg.learning_rate,
                eps: cfg.adam_eps,
                weight_decay: 0.0,
                ..AdamWConfig::default()
            },
        )?;
        let storage = Storage {
            obs: ObsBatch::zeros(&spec, b),
            actions: alloc::vec![0.0; b * ACTION_DIM],
            logprobs: alloc::vec![0.0; b],
            rewards: alloc::vec![0.0; b],
            dones: alloc::vec![0.0; b],
            values: alloc::vec![0.0; b],
            final_values: alloc::vec![0.0; b],
        };
        Ok(Self {
            next_obs: ObsBatch::zeros(&spec, cfg.num_envs),
            next_done: alloc::vec![0.0; cfg.num_envs],
            // A distinct stream from the init's, same seed.
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x005e_ed0f_99a5),
            stats: EpisodeStats::new(cfg.stats_window, cfg.num_envs),
            encoder: ObsEncoder::new(spec)?,
            cfg,
            derived,
            agent,
            optimizer,
            storage,
            global_step: 0,
            iteration: 0,
        })
    }

    /// The derived sizes.
    pub fn derived(&self) -> Derived {
        self.derived
    }

    /// The rng state (for checkpoints).
    pub fn rng_state(&self) -> RngState {
        RngState {
            seed: self.rng.get_seed(),
            stream: self.rng.get_stream(),
            word_pos: self.rng.get_word_pos(),
        }
    }

    /// Restores an rng state and counters saved with a checkpoint.
    pub fn restore(&mut self, rng: RngState, global_step: u64, iteration: u64) {
        let mut r = ChaCha8Rng::from_seed(rng.seed);
        r.set_stream(rng.stream);
        r.set_word_pos(rng.word_pos);
        self.rng = r;
        self.global_step = global_step;
        self.iteration = iteration;
    }

    /// Episodes completed so far.
    pub fn episodes_completed(&self) -> u64 {
        self.stats.completed
    }

    /// Whether the run has done `total_timesteps`.
    pub fn done(&self) -> bool {
        self.iteration >= self.derived.num_iterations
    }

    /// Resets `envs` and encodes the first observations; call once before
    /// [`Ppo::iterate`] (and again after a resume).
    ///
    /// # Errors
    /// [`PolicyError::Config`] if `envs` has the wrong size; simulator and mask errors.
    pub fn start(&mut self, envs: &mut dyn VectorEnv) -> Result<()> {
        if envs.num_envs() != self.cfg.num_envs {
            return Err(PolicyError::Config(alloc::format!(
                "the vector env has {} envs, the config {}",
                envs.num_envs(),
                self.cfg.num_envs
            )));
        }
        let obs = envs.reset()?;
        self.encoder.write_all(&obs, &mut self.next_obs)?;
        self.next_done.fill(0.0);
        self.stats = EpisodeStats::new(self.cfg.stats_window, self.cfg.num_envs);
        Ok(())
    }

    /// The rollout state to save beside `envs`' snapshot ([`Ppo::resume`]).
    pub fn rollout_state(&self) -> RolloutState {
        RolloutState {
            next_done: self.next_done.clone(),
            stats: self.stats.clone(),
        }
    }

    /// Continues a checkpointed run where it stopped, instead of [`Ppo::start`]: restores
    /// `envs` from `snapshot`, encodes the observations they gave last and takes back the
    /// rollout state saved with them. Together with [`Ppo::restore`] and the optimiser's
    /// state, the next iteration is the one the run would have done.
    ///
    /// # Errors
    /// [`PolicyError::Config`] if `envs` or `rollout` have the wrong size; as
    /// [`VectorEnv::restore`]; mask errors.
    pub fn resume(
        &mut self,
        envs: &mut dyn VectorEnv,
        snapshot: &VecEnvSnapshot,
        rollout: RolloutState,
    ) -> Result<()> {
        let n = self.cfg.num_envs;
        let s = &rollout.stats;
        if envs.num_envs() != n
            || rollout.next_done.len() != n
            || [s.run_return.len(), s.run_length.len(), s.run_success.len()] != [n; 3]
        {
            return Err(PolicyError::Config(alloc::format!(
                "resuming {} envs with the rollout state of {}, the config has {n}",
                envs.num_envs(),
                rollout.next_done.len()
            )));
        }
        let obs = envs.restore(snapshot)?;
        self.encoder.write_all(&obs, &mut self.next_obs)?;
        self.next_done = rollout.next_done;
        self.stats = rollout.stats;
        Ok(())
    }

    /// One iteration: anneal, roll out, GAE, update. Returns CleanRL's metrics.
    ///
    /// # Errors
    /// Simulator, mask and candle errors.
    pub fn iterate(&mut self, envs: &mut dyn VectorEnv) -> Result<Metrics> {
        let t_start = Instant::now();
        let cfg = self.cfg.clone();
        let Derived {
            batch_size,
            minibatch_size,
            num_iterations,
        } = self.derived;
        let n = cfg.num_envs;
        let device = self.agent.device().clone();
        let spec = self.agent.config().obs.clone();
        self.iteration += 1;

        // ALGO LOGIC: annealing the rate.
        if cfg.anneal_lr {
            let frac = 1.0 - (self.iteration - 1) as f64 / num_iterations as f64;
            self.optimizer.set_learning_rate(frac * cfg.learning_rate);
        }

        // ALGO LOGIC: rollout.
        let img_len = spec.image_len();
        let p_dim = spec.proprio_dim;
        let s_dim = self.next_obs.state.len() / n;
        let (mut t_policy, mut t_env, mut t_obs) = (0.0, 0.0, 0.0);
        // On the CPU the rollout's forwards run on the weights packed once per iteration
        // (`RowsPolicy`): the same draws from the rng, the outputs up to float rounding,
        // without `gemm` repacking each weight at every step's 32 rows.
        let t0 = Instant::now();
        let packed = if device.is_cpu() {
            Some(self.agent.rows_policy()?)
        } else {
            None
        };
        t_policy += t0.elapsed().as_secs_f64();
        for step in 0..cfg.num_steps {
            self.global_step += n as u64;
            let rows = step * n..(step + 1) * n;
            // storage.obs[step] = next_obs; storage.dones[step] = next_done
            let st = &mut self.storage;
            st.obs.images[rows.start * img_len..rows.end * img_len]
                .copy_from_slice(&self.next_obs.images);
            st.obs.proprio[rows.start * p_dim..rows.end * p_dim]
                .copy_from_slice(&self.next_obs.proprio);
            st.obs.target[rows.clone()].copy_from_slice(&self.next_obs.target);
            st.obs.state[rows.start * s_dim..rows.end * s_dim]
                .copy_from_slice(&self.next_obs.state);
            st.dones[rows.clone()].copy_from_slice(&self.next_done);

            let t0 = Instant::now();
            let x = self.next_obs.to_tensors(&spec, &device)?;
            let (action, logprob, value) = match &packed {
                Some(p) => {
                    let out = p.action_and_value(&x, &mut self.rng)?;
                    (out.action, out.logprob, out.value)
                }
                None => {
                    let out = self.agent.action_and_value(&x, None, Some(&mut self.rng))?;
                    let action: Vec<f32> = out.action.flatten_all()?.to_vec1()?;
                    (action, out.logprob.to_vec1()?, out.value.to_vec1()?)
                }
            };
            t_policy += t0.elapsed().as_secs_f64();
            st.values[rows.clone()].copy_from_slice(&value);
            st.logprobs[rows.clone()].copy_from_slice(&logprob);
            st.actions[rows.start * ACTION_DIM..rows.end * ACTION_DIM].copy_from_slice(&action);

            // TRY NOT TO MODIFY: execute the game and log data.
            let t0 = Instant::now();
            let env_actions: Vec<_> = action.chunks_exact(ACTION_DIM).map(to_env_action).collect();
            let steps = envs.step(&env_actions)?;
            t_env += t0.elapsed().as_secs_f64();

            let t0 = Instant::now();
            let mut truncated_envs = Vec::new();
            for (e, s) in steps.iter().enumerate() {
                let i = step * n + e;
                let done = s.terminated || s.truncated;
                self.storage.rewards[i] = s.reward;
                self.storage.final_values[i] = 0.0;
                if s.terminated && s.info.success && cfg.absorbing_success {
                    self.storage.final_values[i] = s.reward / (1.0 - cfg.gamma);
                } else if s.truncated && !s.terminated {
                    truncated_envs.push(e);
                }
                self.next_done[e] = if done { 1.0 } else { 0.0 };
                self.stats.record(e, s.reward, s.info.success, done);
            }
            // Bootstrap truncated episodes from the value of their final observation.
            if !truncated_envs.is_empty() {
                let mut fin = ObsBatch::zeros(&spec, truncated_envs.len());
                for (row, &e) in truncated_envs.iter().enumerate() {
                    let obs = steps[e].final_obs.as_deref().ok_or_else(|| {
                        PolicyError::Config(alloc::format!(
                            "env {e} was truncated without a final observation (a vector env \
                             must return the ended episode's last one)"
                        ))
                    })?;
                    self.encoder.write(e, obs, &mut fin, row)?;
                }
                let fin = fin.to_tensors(&spec, &device)?;
                let v: Vec<f32> = match &packed {
                    Some(p) => p.value(&fin)?,
                    None => self.agent.value(&fin)?.to_vec1()?,
                };
                for (&e, v) in truncated_envs.iter().zip(v) {
                    self.storage.final_values[step * n + e] = v;
                }
            }
            for (e, s) in steps.iter().enumerate() {
                self.encoder.write(e, &s.obs, &mut self.next_obs, e)?;
            }
            t_obs += t0.elapsed().as_secs_f64();
        }
        let t_rollout = t_start.elapsed().as_secs_f64();

        // ALGO LOGIC: bootstrap value if not done; GAE.
        let last = self.next_obs.to_tensors(&spec, &device)?;
        let next_value: Vec<f32> = match &packed {
            Some(p) => p.value(&last)?,
            None => self.agent.value(&last)?.to_vec1()?,
        };
        drop(packed);
        let st = &self.storage;
        let (advantages, returns) = gae(
            &st.rewards,
            &st.values,
            &st.dones,
            &st.final_values,
            &next_value,
            &self.next_done,
            n,
            cfg.gamma,
            cfg.gae_lambda,
        );

        // Flatten the batch: the storage already is `b_*` (rows t · N + e).
        let b_logprobs = &st.logprobs;
        let b_actions = &st.actions;
        let b_advantages = &advantages;
        let b_returns = &returns;
        let b_values = &st.values;

        // Optimizing the policy and value network.
        let t_update = Instant::now();
        let mut b_inds: Vec<usize> = (0..batch_size).collect();
        let mut clipfracs = Vec::new();
        let (mut pg_loss_v, mut v_loss_v, mut entropy_v, mut old_kl_v, mut kl_v, mut gnorm_v) =
            (f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN, f64::NAN);
        let mut minibatches = 0u64;
        'epochs: for _epoch in 0..cfg.update_epochs {
            b_inds.shuffle(&mut self.rng);
            for start in (0..batch_size).step_by(minibatch_size) {
                let mb_inds = &b_inds[start..start + minibatch_size];
                let m = mb_inds.len();
                let mb_obs = st.obs.gather(mb_inds).into_tensors(&spec, &device)?;
                let pick = |src: &[f32]| -> Vec<f32> { mb_inds.iter().map(|&i| src[i]).collect() };
                let mb_actions: Vec<f32> = mb_inds
                    .iter()
                    .flat_map(|&i| {
                        b_actions[i * ACTION_DIM..(i + 1) * ACTION_DIM]
                            .iter()
                            .copied()
                    })
                    .collect();
                let mb_actions = Tensor::from_vec(mb_actions, (m, ACTION_DIM), &device)?;
                let mb_logprobs = Tensor::from_vec(pick(b_logprobs), m, &device)?;
                let mb_returns = Tensor::from_vec(pick(b_returns), m, &device)?;
                let mb_values = Tensor::from_vec(pick(b_values), m, &device)?;
                let mut mb_adv = pick(b_advantages);

                let out = self
                    .agent
                    .action_and_value(&mb_obs, Some(&mb_actions), None)?;
                let logratio = (&out.logprob - &mb_logprobs)?;
                let ratio = logratio.exp()?;

                // Approximate KL (http://joschu.net/blog/kl-approx.html), no grad.
                let lr_host: Vec<f32> = logratio.detach().to_vec1()?;
                let (mut old_kl, mut kl, mut clipped) = (0f64, 0f64, 0usize);
                for &l in &lr_host {
                    let r = f64::from(l).exp();
                    old_kl -= f64::from(l);
                    kl += (r - 1.0) - f64::from(l);
                    if (r - 1.0).abs() > f64::from(cfg.clip_coef) {
                        clipped += 1;
                    }
                }
                old_kl_v = old_kl / m as f64;
                kl_v = kl / m as f64;
                clipfracs.push(clipped as f64 / m as f64);
                if let Some(target) = cfg.target_kl {
                    if kl_v > f64::from(target) {
                        break 'epochs;
                    }
                }

                if cfg.norm_adv {
                    let mean = mb_adv.iter().sum::<f32>() / m as f32;
                    let var = mb_adv.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>()
                        / (m.max(2) - 1) as f32;
                    let std = var.sqrt() + 1e-8;
                    mb_adv.iter_mut().for_each(|a| *a = (*a - mean) / std);
                }
                let mb_adv = Tensor::from_vec(mb_adv, m, &device)?;

                // Policy loss.
                let c = f64::from(cfg.clip_coef);
                let pg_loss1 = (mb_adv.neg()? * &ratio)?;
                let pg_loss2 = (mb_adv.neg()? * ratio.clamp(1.0 - c, 1.0 + c)?)?;
                let pg_loss = pg_loss1.maximum(&pg_loss2)?.mean_all()?;

                // Value loss.
                let newvalue = &out.value;
                let v_loss = if cfg.clip_vloss {
                    let v_unclipped = (newvalue - &mb_returns)?.sqr()?;
                    let v_clipped = (&mb_values + (newvalue - &mb_values)?.clamp(-c, c)?)?;
                    let v_clipped = (v_clipped - &mb_returns)?.sqr()?;
                    (v_unclipped.maximum(&v_clipped)?.mean_all()? * 0.5)?
                } else {
                    ((newvalue - &mb_returns)?.sqr()?.mean_all()? * 0.5)?
                };

                let entropy_loss = out.entropy.mean_all()?;
                let loss = ((&pg_loss - (&entropy_loss * f64::from(cfg.ent_coef))?)?
                    + (&v_loss * f64::from(cfg.vf_coef))?)?;

                let grads = loss.backward()?;
                let norm = grad_norm(&grads, self.optimizer.vars())?;
                let scale = clip_scale(norm, cfg.max_grad_norm);
                self.optimizer.step(&grads, scale)?;

                pg_loss_v = f64::from(pg_loss.to_scalar::<f32>()?);
                v_loss_v = f64::from(v_loss.to_scalar::<f32>()?);
                entropy_v = f64::from(entropy_loss.to_scalar::<f32>()?);
                gnorm_v = norm;
                minibatches += 1;
            }
        }
        let t_update = t_update.elapsed().as_secs_f64();
        let explained_var = explained_variance(b_values, b_returns);

        // TRY NOT TO MODIFY: record rewards for plotting purposes.
        let s = &self.stats;
        let elapsed = t_start.elapsed().as_secs_f64();
        let mut m = Metrics::new();
        let mut put = |k: &str, v: f64| {
            m.insert(k.to_string(), v);
        };
        put("global_step", self.global_step as f64);
        put("iteration", self.iteration as f64);
        put("charts/learning_rate", self.optimizer.config().lr);
        put(
            "charts/episodic_return",
            EpisodeStats::mean(&s.returns, f64::from),
        );
        put(
            "charts/episodic_length",
            EpisodeStats::mean(&s.lengths, f64::from),
        );
        put(
            "charts/success_rate",
            EpisodeStats::mean(&s.successes, |b| if b { 1.0 } else { 0.0 }),
        );
        put("charts/episodes", s.completed as f64);
        put("charts/SPS", batch_size as f64 / elapsed);
        put("charts/rollout_s", t_rollout);
        put("charts/policy_s", t_policy);
        put("charts/env_s", t_env);
        put("charts/obs_s", t_obs);
        put("charts/update_s", t_update);
        put(
            "charts/mean_reward",
            st.rewards.iter().map(|&r| f64::from(r)).sum::<f64>() / batch_size as f64,
        );
        put("losses/value_loss", v_loss_v);
        put("losses/policy_loss", pg_loss_v);
        put("losses/entropy", entropy_v);
        put("losses/old_approx_kl", old_kl_v);
        put("losses/approx_kl", kl_v);
        put(
            "losses/clipfrac",
            if clipfracs.is_empty() {
                f64::NAN
            } else {
                clipfracs.iter().sum::<f64>() / clipfracs.len() as f64
            },
        );
        put("losses/explained_variance", explained_var);
        put("losses/grad_norm", gnorm_v);
        put("losses/minibatches", minibatches as f64);
        let log_std: Vec<f32> = self.agent.log_std().flatten_all()?.to_vec1()?;
        put(
            "losses/log_std",
            log_std.iter().map(|&v| f64::from(v)).sum::<f64>() / log_std.len() as f64,
        );
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_matches_a_hand_computation() {
        // One env, three steps, gamma 0.5, lambda 0.5.
        // Step 1 ends an episode by truncation (bootstrapped with final value 4),
        // so obs 2 starts a new episode (dones[2] = 1).
        let rewards = [1.0, 2.0, 3.0];
        let values = [0.5, 1.0, 2.0];
        let dones = [0.0, 0.0, 1.0];
        let final_values = [0.0, 4.0, 0.0];
        let next_value = [10.0];
        let next_done = [0.0];
        let (adv, ret) = gae(
            &rewards,
            &values,
            &dones,
            &final_values,
            &next_value,
            &next_done,
            1,
            0.5,
            0.5,
        );
        // t = 2: delta = 3 + 0.5 * 10 - 2 = 6; A2 = 6.
        // t = 1: next obs starts an episode: delta = 2 + 0.5 * 4 - 1 = 3; A1 = 3 (chain cut).
        // t = 0: delta = 1 + 0.5 * 1 - 0.5 = 1; A0 = 1 + 0.25 * 3 = 1.75.
        let want = [1.75, 3.0, 6.0];
        for (a, w) in adv.iter().zip(want) {
            assert!((a - w).abs() < 1e-6, "{adv:?}");
        }
        assert!((ret[0] - 2.25).abs() < 1e-6 && (ret[2] - 8.0).abs() < 1e-6);
    }

    #[test]
    fn gae_keeps_envs_apart() {
        // Two envs interleaved (rows t * 2 + e); env 1 has zero rewards, so its
        // advantages are only minus its values.
        let rewards = [1.0, 0.0, 1.0, 0.0];
        let values = [0.0, 1.0, 0.0, 1.0];
        let zeros = [0.0; 4];
        let (adv, _) = gae(
            &rewards,
            &values,
            &zeros,
            &zeros,
            &[0.0, 0.0],
            &[1.0, 1.0],
            2,
            1.0,
            1.0,
        );
        // env 0: A1 = 1, A0 = 1 + 1 = 2. env 1: A1 = -1, A0 = 0 + 1 - 1 + (-1) = -1.
        assert_eq!(adv, [2.0, -1.0, 1.0, -1.0]);
    }

    #[test]
    fn explained_variance_is_one_for_a_perfect_fit_and_zero_for_the_mean() {
        let y = [1.0, 2.0, 3.0];
        assert!((explained_variance(&y, &y) - 1.0).abs() < 1e-12);
        assert!(explained_variance(&[2.0, 2.0, 2.0], &y).abs() < 1e-12);
        assert!(explained_variance(&y, &[1.0, 1.0, 1.0]).is_nan());
    }

    #[test]
    fn derived_sizes_and_bad_configs() {
        let d = PpoConfig::default().derived().unwrap();
        assert_eq!(d.batch_size, 2048);
        assert_eq!(d.minibatch_size, 256);
        assert_eq!(d.num_iterations, 2_000_000 / 2048);
        let bad = PpoConfig {
            num_minibatches: 3,
            ..PpoConfig::default()
        };
        assert!(bad.derived().is_err());
    }
}
