//! The deployment loop, the same on a simulated robot and on hardware:
//! camera frames → segmenter → `docir-mask` → policy → safety envelope → `Arm` / `Gripper`.
//!
//! Everything here is generic over the `docir-robot` traits; what differs between a
//! simulated "real" robot and a real one is only the [`Scene`] (how an episode starts and
//! how it is scored: the simulator's ground truth, or an operator) and which [`Perception`]
//! turns RGB into segmentation ids (the learned segmenter, or the simulator's true masks).
//!
//! The files, in the order a step runs through them:
//!
//! - `rig.rs`: the hardware ([`Rig`]: the arm behind its [`docir_robot::SafeArm`], the
//!   gripper, both cameras), motion sessions, the start-up check, going home, recovering into
//!   the envelope, commanding one action, stopping;
//! - `perception.rs`: RGB → segmentation ids ([`LearnedMasks`], [`TrueMasks`]);
//! - `controller.rs`: ids → `docir-mask` → the deterministic policy ([`Controller`]), with
//!   the stage timings;
//! - `episode.rs`: one control step and the episode loop ([`Rig::step`], [`Rig::episode`]);
//! - `scene.rs`: how an episode starts and is scored ([`SimScene`], [`OperatorScene`]);
//! - `log.rs`: the per-step run log ([`RunLog`]);
//! - `error.rs`: [`DeployError`] and the mapping of driver errors onto it.

mod controller;
mod episode;
mod error;
mod log;
mod perception;
mod rig;
mod scene;
#[cfg(feature = "http")]
mod twin;

pub use controller::{Controller, StepTiming};
pub use error::DeployError;
pub use log::{EnvelopeCounts, LogLine, RunLog};
pub use perception::{resolve_target, LearnedMasks, Perception, Segmented, TrueMasks};
pub use rig::{
    EpisodeReport, Rig, RigCheck, SimRig, StepRecord, EDGE_HOLD_M, MAX_DROPPED_FRAMES,
    MAX_EDGE_HOLDS,
};
pub use scene::{OperatorScene, Outcome, Scene, SimScene};
#[cfg(feature = "http")]
pub use twin::{Judgement, TwinMasks, TwinScene};

/// The `q`-th quantile (0..=1) of `values` in milliseconds (nearest rank); 0 when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
    }
}
