//! Evaluation: episodes with the deterministic policy on held-out seeds, in two disjoint
//! sets.
//!
//! * **Selection** seeds ([`selection_seed`], from 2⁶⁰): what training's periodic
//!   evaluation runs, and so what picks the `best` checkpoint. A number measured on them
//!   is biased upwards for the checkpoint they selected: never report it.
//! * **Test** seeds ([`test_seed`], from 2⁶⁰ + 2⁵⁹): what [`evaluate`] and the `evaluate`
//!   example run by default and what a reported result (the grid's tables) is measured on.
//!   Nothing is trained or selected on them.
//!
//! Each set holds [`SEEDS_PER_SET`] seeds; episode `i` of a set always has the same seed.
//! Both sets lie above every training seed (training pools start below 2⁵²; see
//! [`train_seed_base`]). The selection range is the one every evaluation used before the
//! two sets were split, so checkpoints selected then were selected on selection seeds.
//!
//! # Determinism
//!
//! An evaluation's result depends on the policy, the env config, the seed set and the
//! episode range only, not on how many environments run it nor on the thread count:
//!
//! * episode `i` resets with its own seed, whichever env runs it and whenever;
//! * the envs' observations go through the network as one batch whose rows do not depend
//!   on each other ([`crate::actor_critic::RowsPolicy`]: every product on the direct
//!   convolution kernel, which sums each output in an order fixed by the layer). The
//!   training forward's `gemm` rounds a row differently in batches of other sizes, by an ulp
//!   here and there, which is enough to change an episode's length now and then. Sampled
//!   actions, and any device but the CPU, forward each observation alone;
//! * per-episode outcomes are kept by episode index and summed in that order.
//!
//! So success counts, episode lengths and returns are bit-identical for any `--envs N`
//! on one machine and build (the test `evaluation_does_not_depend_on_the_pool_size`).
//! Another CPU (AVX-512 or not) or another build may still round differently.

use alloc::vec::Vec;

use docir_sim::env::{Action, Env, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::actor_critic::{to_env_action, ActorCritic, RowsPolicy};
use crate::obs::{ObsBatch, ObsEncoder};
use crate::{PolicyError, Result};

/// First evaluation seed (2⁶⁰): every evaluation seed, of either set, is at least this.
pub const EVAL_SEED_BASE: u64 = 1 << 60;

/// Seeds in each set (2⁵⁹): episode indices `0..SEEDS_PER_SET`.
pub const SEEDS_PER_SET: u64 = 1 << 59;

/// First selection seed.
pub const SELECTION_SEED_BASE: u64 = EVAL_SEED_BASE;

/// First test seed: the selection range's end.
pub const TEST_SEED_BASE: u64 = SELECTION_SEED_BASE + SEEDS_PER_SET;

/// Which held-out episodes an evaluation runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum SeedSet {
    /// Seeds training's periodic evaluation selects `best` on.
    #[default]
    Selection,
    /// Seeds results are reported on; never used for selection.
    Test,
}

impl SeedSet {
    /// The set's first seed.
    pub const fn base(self) -> u64 {
        match self {
            SeedSet::Selection => SELECTION_SEED_BASE,
            SeedSet::Test => TEST_SEED_BASE,
        }
    }

    /// The seed of episode `i` of the set (`i` taken modulo [`SEEDS_PER_SET`];
    /// [`evaluate`] refuses indices past it).
    pub const fn seed(self, i: u64) -> u64 {
        self.base() + (i & (SEEDS_PER_SET - 1))
    }

    /// `selection` or `test`.
    pub const fn name(self) -> &'static str {
        match self {
            SeedSet::Selection => "selection",
            SeedSet::Test => "test",
        }
    }
}

impl core::fmt::Display for SeedSet {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

impl core::str::FromStr for SeedSet {
    type Err = PolicyError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "selection" => Ok(SeedSet::Selection),
            "test" => Ok(SeedSet::Test),
            _ => Err(PolicyError::Config(alloc::format!(
                "unknown seed set {s:?} (selection | test)"
            ))),
        }
    }
}

/// Seed of selection episode `i` (training's periodic evaluation, which picks `best`).
pub const fn selection_seed(i: u64) -> u64 {
    SeedSet::Selection.seed(i)
}

/// Seed of test episode `i` (reported results).
pub const fn test_seed(i: u64) -> u64 {
    SeedSet::Test.seed(i)
}

/// The base seed of training episodes for run seed `seed`, restarted `restarts` times:
/// below 2⁵² for seeds below 2²⁰, so never an evaluation seed.
pub fn train_seed_base(seed: u64, restarts: u64) -> u64 {
    ((seed & 0xF_FFFF) << 32) | ((restarts & 0xFF) << 24)
}

/// What an evaluation measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that reached success.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// Mean undiscounted return.
    pub mean_return: f64,
    /// Mean episode length (steps).
    pub mean_length: f64,
    /// First seed used.
    pub first_seed: u64,
    /// The seed set the episodes came from.
    #[serde(default)]
    pub seeds: SeedSet,
    /// Index in the set of the first episode.
    #[serde(default)]
    pub first_index: u64,
}

/// One evaluation episode's outcome.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    /// Index of the episode in its seed set.
    pub index: u64,
    /// Its seed.
    pub seed: u64,
    /// Whether it reached success.
    pub success: bool,
    /// Steps it ran.
    pub length: u32,
    /// Undiscounted return.
    pub ret: f64,
    /// Steps that ended with an object held (whichever: a wrong cube counts).
    #[serde(default)]
    pub grasped_steps: u32,
    /// It ended because another object was displaced.
    #[serde(default)]
    pub displaced: bool,
    /// Closest the TCP came to the object of interest (Place: to the place goal), m.
    #[serde(default)]
    pub min_distance: f32,
}

/// Why an episode failed, from its outcome: what a reader looks at first when a policy
/// stalls (a reward optimum short of success shows as `Held` on most episodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Failure {
    /// Another object was moved past the tolerance (the episode ended there).
    Displaced,
    /// Nothing was ever held.
    NeverHeld,
    /// Something was held at some point but the task was not completed in time.
    Held,
}

impl Failure {
    /// `displaced`, `never-held` or `held`.
    pub const fn name(self) -> &'static str {
        match self {
            Failure::Displaced => "displaced",
            Failure::NeverHeld => "never-held",
            Failure::Held => "held",
        }
    }
}

impl EpisodeOutcome {
    /// `None` for a success, else why it failed.
    pub fn failure(&self) -> Option<Failure> {
        if self.success {
            None
        } else if self.displaced {
            Some(Failure::Displaced)
        } else if self.grasped_steps == 0 {
            Some(Failure::NeverHeld)
        } else {
            Some(Failure::Held)
        }
    }
}

struct Slot {
    /// Position of the episode in this evaluation (0-based).
    k: usize,
    obs: Observation,
    /// Its sampled actions' generator ([`ActionMode::Sampled`]).
    rng: ChaCha8Rng,
    ret: f64,
    len: u32,
    success: bool,
    grasped: u32,
    displaced: bool,
    min_distance: f32,
}

impl Slot {
    fn new(k: usize, seed: u64, obs: Observation) -> Self {
        Slot {
            k,
            obs,
            rng: episode_rng(seed),
            ret: 0.0,
            len: 0,
            success: false,
            grasped: 0,
            displaced: false,
            min_distance: f32::INFINITY,
        }
    }
}

/// Runs test episodes `first_index..first_index + episodes` ([`SeedSet::Test`]): the
/// evaluation whose numbers are reported. As [`evaluate_set`].
///
/// # Errors
/// As [`evaluate_set`].
pub fn evaluate<E: Env + Send>(
    agent: &ActorCritic,
    envs: &mut [E],
    episodes: usize,
    first_index: u64,
) -> Result<EvalResult> {
    evaluate_set(agent, envs, episodes, SeedSet::Test, first_index)
}

/// Runs episodes `first_index..first_index + episodes` of `seeds` with the deterministic
/// policy over `envs` (any number: the result does not depend on it; see the module docs).
///
/// # Errors
/// [`PolicyError::Config`] without envs or episodes, or for indices past
/// [`SEEDS_PER_SET`]; simulator, mask and candle errors.
pub fn evaluate_set<E: Env + Send>(
    agent: &ActorCritic,
    envs: &mut [E],
    episodes: usize,
    seeds: SeedSet,
    first_index: u64,
) -> Result<EvalResult> {
    evaluate_episodes(agent, envs, episodes, seeds, first_index).map(|(r, _)| r)
}

/// How an evaluation picks the policy's actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ActionMode {
    /// The arm's mean and the more likely gripper state: what results report.
    #[default]
    Deterministic,
    /// Sampled from the policy as in training, from a generator seeded by each episode's
    /// seed: as reproducible as the deterministic mode, and as independent of the env count.
    /// It measures what training's success rate counts, which a policy that releases by
    /// chance (Place) reaches while its deterministic action does not.
    Sampled,
}

impl ActionMode {
    /// `deterministic` or `sampled`.
    pub const fn name(self) -> &'static str {
        match self {
            ActionMode::Deterministic => "deterministic",
            ActionMode::Sampled => "sampled",
        }
    }
}

impl core::str::FromStr for ActionMode {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "deterministic" => Ok(ActionMode::Deterministic),
            "sampled" => Ok(ActionMode::Sampled),
            other => Err(PolicyError::Config(alloc::format!(
                "unknown action mode {other:?} (deterministic | sampled)"
            ))),
        }
    }
}

/// The generator of an episode's sampled actions: its seed, mixed so that it is not the
/// env's own stream.
fn episode_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x9E37_79B9_7F4A_7C15)
}

/// The action of each row of `batch`, independent of what else is in it: deterministic
/// actions on the CPU in one batched forward whose rows do not depend on each other
/// (`rows`, a [`RowsPolicy`] of `agent`); otherwise each row forwarded alone, rows in
/// parallel, each sampled (if at all) from its own episode's generator.
fn act_each(
    agent: &ActorCritic,
    rows: Option<&RowsPolicy>,
    batch: &ObsBatch,
    rngs: &mut [&mut ChaCha8Rng],
    mode: ActionMode,
) -> Result<Vec<Action>> {
    let spec = &agent.config().obs;
    if let (ActionMode::Deterministic, Some(rows)) = (mode, rows) {
        return rows.act_deterministic(&batch.to_tensors(spec, agent.device())?);
    }
    (0..batch.n)
        .into_par_iter()
        .zip(rngs.par_iter_mut())
        .map(|(row, rng)| {
            let x = batch.gather(&[row]).to_tensors(spec, agent.device())?;
            let a = match mode {
                ActionMode::Deterministic => agent.act_deterministic(&x)?.pop(),
                ActionMode::Sampled => {
                    let out = agent.action_and_value(&x, None, Some(&mut **rng))?;
                    let v: Vec<f32> = out.action.flatten_all()?.to_vec1()?;
                    (v.len() == crate::actor_critic::ACTION_DIM).then(|| to_env_action(&v))
                }
            };
            a.ok_or_else(|| PolicyError::Config("the policy returned no action".into()))
        })
        .collect()
}

/// As [`evaluate_set`], also returning every episode's outcome, in episode order.
///
/// # Errors
/// As [`evaluate_set`].
pub fn evaluate_episodes<E: Env + Send>(
    agent: &ActorCritic,
    envs: &mut [E],
    episodes: usize,
    seeds: SeedSet,
    first_index: u64,
) -> Result<(EvalResult, Vec<EpisodeOutcome>)> {
    evaluate_episodes_with(
        agent,
        envs,
        episodes,
        seeds,
        first_index,
        ActionMode::Deterministic,
    )
}

/// As [`evaluate_episodes`], with the actions picked by `mode`.
///
/// # Errors
/// As [`evaluate_set`].
pub fn evaluate_episodes_with<E: Env + Send>(
    agent: &ActorCritic,
    envs: &mut [E],
    episodes: usize,
    seeds: SeedSet,
    first_index: u64,
    mode: ActionMode,
) -> Result<(EvalResult, Vec<EpisodeOutcome>)> {
    if envs.is_empty() || episodes == 0 {
        return Err(PolicyError::Config(
            "evaluation needs at least one env and one episode".into(),
        ));
    }
    if first_index
        .checked_add(episodes as u64)
        .is_none_or(|end| end > SEEDS_PER_SET)
    {
        return Err(PolicyError::Config(alloc::format!(
            "episodes {first_index}..+{episodes} run past the {} seeds of a set",
            SEEDS_PER_SET
        )));
    }
    let sim = PolicyError::Sim;
    let seed_of = |k: usize| seeds.seed(first_index + k as u64);
    let spec = agent.config().obs.clone();
    let mut encoder = ObsEncoder::new(spec.clone())?;
    // The weights packed once for the whole evaluation (they do not change during it).
    let fast = (mode == ActionMode::Deterministic && agent.device().is_cpu())
        .then(|| agent.rows_policy())
        .transpose()?;
    let mut outcomes: Vec<Option<EpisodeOutcome>> = alloc::vec![None; episodes];
    let mut next = 0usize;
    let mut slots: Vec<Option<Slot>> = Vec::with_capacity(envs.len());
    for env in envs.iter_mut() {
        if next < episodes {
            let obs = env.reset(seed_of(next)).map_err(sim)?;
            slots.push(Some(Slot::new(next, seed_of(next), obs)));
            next += 1;
        } else {
            slots.push(None);
        }
    }
    let mut done = 0usize;
    while done < episodes {
        let active: Vec<usize> = (0..slots.len()).filter(|&i| slots[i].is_some()).collect();
        let mut batch = ObsBatch::zeros(&spec, active.len());
        for (row, &i) in active.iter().enumerate() {
            if let Some(s) = &slots[i] {
                encoder.write(i, &s.obs, &mut batch, row)?;
            }
        }
        let mut rngs: Vec<&mut ChaCha8Rng> = slots
            .iter_mut()
            .filter_map(|s| s.as_mut().map(|s| &mut s.rng))
            .collect();
        let actions = act_each(agent, fast.as_ref(), &batch, &mut rngs, mode)?;
        let mut act_of = alloc::vec![None; envs.len()];
        for (&i, a) in active.iter().zip(actions) {
            act_of[i] = Some(a);
        }
        let results: Vec<Option<docir_sim::env::Step>> = envs
            .par_iter_mut()
            .zip(act_of.par_iter())
            .map(|(env, a)| a.as_ref().map(|a| env.step(a)).transpose())
            .collect::<core::result::Result<_, _>>()
            .map_err(sim)?;
        for (i, r) in results.into_iter().enumerate() {
            let (Some(step), Some(slot)) = (r, slots[i].as_mut()) else {
                continue;
            };
            slot.ret += f64::from(step.reward);
            slot.len += 1;
            slot.success |= step.info.success;
            slot.grasped += u32::from(step.info.grasped);
            slot.displaced |= step.info.displaced;
            slot.min_distance = slot.min_distance.min(step.info.tcp_to_target);
            if step.terminated || step.truncated {
                done += 1;
                outcomes[slot.k] = Some(EpisodeOutcome {
                    index: first_index + slot.k as u64,
                    seed: seed_of(slot.k),
                    success: slot.success,
                    length: slot.len,
                    ret: slot.ret,
                    grasped_steps: slot.grasped,
                    displaced: slot.displaced,
                    min_distance: slot.min_distance,
                });
                if next < episodes {
                    let obs = envs[i].reset(seed_of(next)).map_err(sim)?;
                    *slot = Slot::new(next, seed_of(next), obs);
                    next += 1;
                } else {
                    slots[i] = None;
                }
            } else {
                slot.obs = step.obs;
            }
        }
    }
    let outcomes: Vec<EpisodeOutcome> = outcomes.into_iter().flatten().collect();
    // In episode order, so that the sums do not depend on which episode ended first.
    let (mut successes, mut ret_sum, mut len_sum) = (0usize, 0f64, 0f64);
    for o in &outcomes {
        successes += usize::from(o.success);
        ret_sum += o.ret;
        len_sum += f64::from(o.length);
    }
    let n = episodes as f64;
    Ok((
        EvalResult {
            episodes,
            successes,
            success_rate: successes as f64 / n,
            mean_return: ret_sum / n,
            mean_length: len_sum / n,
            first_seed: seed_of(0),
            seeds,
            first_index,
        },
        outcomes,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actor_critic::PolicyConfig;
    use crate::obs::{Method, ObsSpec};
    use crate::toy::{ReachConfig, ReachEnv};
    use candle_core::Device;

    #[test]
    fn selection_and_test_seeds_are_disjoint_and_above_training() {
        const N: u64 = 1_000_000;
        let sel: std::collections::HashSet<u64> = (0..N).map(selection_seed).collect();
        assert_eq!(sel.len() as u64, N);
        assert!((0..N).map(test_seed).all(|s| !sel.contains(&s)));
        // As ranges, over the whole index space of each set.
        let sel_range = selection_seed(0)..=selection_seed(SEEDS_PER_SET - 1);
        let test_range = test_seed(0)..=test_seed(SEEDS_PER_SET - 1);
        assert!(sel_range.end() < test_range.start());
        assert_eq!(*sel_range.start(), EVAL_SEED_BASE);
        // Training seeds (run seeds below 2^20, 255 restarts, 2^24 episodes per pool
        // restart) stay below every evaluation seed.
        let max_train = train_seed_base(0xF_FFFF, 0xFF) + (1 << 24);
        assert!(max_train < *sel_range.start());
        assert_eq!(selection_seed(7), (1 << 60) + 7);
        assert_eq!(test_seed(7), (1 << 60) + (1 << 59) + 7);
        assert_eq!("test".parse::<SeedSet>().unwrap(), SeedSet::Test);
        assert!("train".parse::<SeedSet>().is_err());
    }

    fn tiny_policy(method: Method) -> (ActorCritic, ReachConfig) {
        let env = ReachConfig {
            size: 32,
            objects: 3,
            max_steps: 12,
            ..ReachConfig::default()
        };
        let mut spec = ObsSpec::new(method, env.size, env.size, env.objects);
        spec.state_dim = ReachEnv::STATE_DIM;
        let mut cfg = PolicyConfig::new(spec);
        cfg.hidden = alloc::vec![32, 32];
        let agent = ActorCritic::new(cfg, &Device::Cpu, 11).unwrap();
        // The untrained arm mean is ~0: scale the head up so that episodes move and differ.
        for (name, var) in agent.named_vars() {
            if name == "actor_mean.weight" {
                var.set(&(var.as_tensor() * 300.0).unwrap()).unwrap();
            }
        }
        (agent, env)
    }

    #[test]
    fn evaluation_does_not_depend_on_the_pool_size() {
        for method in [Method::Docir, Method::State] {
            let (agent, env) = tiny_policy(method);
            let run = |n: usize| {
                let mut envs: Vec<ReachEnv> = (0..n).map(|_| ReachEnv::new(env)).collect();
                evaluate_episodes(&agent, &mut envs, 40, SeedSet::Test, 5).unwrap()
            };
            let (r1, e1) = run(1);
            // The episodes differ among themselves (else the comparison proves little).
            let lengths: std::collections::HashSet<u32> = e1.iter().map(|o| o.length).collect();
            assert!(lengths.len() > 2, "{method}: lengths {lengths:?}");
            assert!(r1.successes > 0 && r1.successes < 40, "{method}: {r1:?}");
            for n in [2, 3, 4, 7, 16, 40] {
                let (r, e) = run(n);
                assert_eq!(e, e1, "{method}: episodes with {n} envs");
                assert_eq!(r, r1, "{method}: result with {n} envs");
            }
            // Nor on the threads rayon runs it on.
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let (r, e) = pool.install(|| run(4));
                assert_eq!((r, e), (r1, e1.clone()), "{method}: {threads} threads");
            }
            assert_eq!(e1[0].seed, test_seed(5));
            assert_eq!(r1.first_seed, test_seed(5));
            assert_eq!(r1.seeds, SeedSet::Test);
            // Another seed set gives other episodes.
            let mut envs: Vec<ReachEnv> = (0..4).map(|_| ReachEnv::new(env)).collect();
            let (_, sel) = evaluate_episodes(&agent, &mut envs, 40, SeedSet::Selection, 5).unwrap();
            assert_ne!(sel, e1);
        }
    }

    #[test]
    fn sampled_actions_are_reproducible_pool_independent_and_not_the_deterministic_ones() {
        let (agent, env) = tiny_policy(Method::State);
        let run = |n: usize, mode: ActionMode| {
            let mut envs: Vec<ReachEnv> = (0..n).map(|_| ReachEnv::new(env)).collect();
            evaluate_episodes_with(&agent, &mut envs, 30, SeedSet::Test, 0, mode).unwrap()
        };
        let (r1, e1) = run(1, ActionMode::Sampled);
        for n in [3, 30] {
            assert_eq!(run(n, ActionMode::Sampled), (r1, e1.clone()), "{n} envs");
        }
        let (_, det) = run(4, ActionMode::Deterministic);
        assert_eq!(det, run(4, ActionMode::Deterministic).1);
        // Same episodes (seeds), other actions: the returns differ.
        assert_eq!(
            det.iter().map(|o| o.seed).collect::<Vec<_>>(),
            e1.iter().map(|o| o.seed).collect::<Vec<_>>()
        );
        assert_ne!(
            det.iter().map(|o| o.ret).collect::<Vec<_>>(),
            e1.iter().map(|o| o.ret).collect::<Vec<_>>()
        );
        assert_eq!(
            "sampled".parse::<ActionMode>().unwrap(),
            ActionMode::Sampled
        );
        assert!("greedy".parse::<ActionMode>().is_err());
    }

    #[test]
    fn evaluation_refuses_indices_past_the_set() {
        let (agent, env) = tiny_policy(Method::State);
        let mut envs = alloc::vec![ReachEnv::new(env)];
        let err = evaluate(&agent, &mut envs, 2, SEEDS_PER_SET - 1).unwrap_err();
        assert!(matches!(err, PolicyError::Config(_)), "{err:?}");
        let r = evaluate(&agent, &mut envs, 1, SEEDS_PER_SET - 1).unwrap();
        assert_eq!(r.seeds, SeedSet::Test);
        assert_eq!(r.first_seed, test_seed(SEEDS_PER_SET - 1));
        let r = evaluate_set(&agent, &mut envs, 1, SeedSet::Selection, 3).unwrap();
        assert_eq!(r.first_seed, selection_seed(3));
    }
}
