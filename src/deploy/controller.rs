//! The policy side of a step: observation encoder, deterministic actor, stage timings.

use super::error::DeployError;
use docir_policy::ActorCritic;
use docir_policy::ObsEncoder;
use docir_policy::PolicyError;
use docir_sim::Action;
use docir_sim::Observation;
use std::path::Path;
use std::time::Instant;

/// The policy side: a loaded actor-critic and its observation encoder.
#[derive(Debug)]
pub struct Controller {
    policy: ActorCritic,
    encoder: ObsEncoder,
    prev_action: [f32; 4],
}

impl Controller {
    /// Loads a policy checkpoint folder.
    ///
    /// # Errors
    /// As `docir_policy::checkpoint::load_policy`.
    pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Self, DeployError> {
        let (policy, _cfg) = docir_policy::checkpoint::load_policy(dir, device)?;
        Ok(Self::new(policy)?)
    }

    /// Wraps an actor-critic.
    ///
    /// # Errors
    /// An invalid observation spec.
    pub fn new(policy: ActorCritic) -> Result<Self, PolicyError> {
        let encoder = ObsEncoder::new(policy.config().obs.clone())?;
        Ok(Self {
            policy,
            encoder,
            prev_action: [0.0; 4],
        })
    }

    /// Image width and height the policy was trained on.
    pub fn frame_size(&self) -> (usize, usize) {
        let s = self.encoder.spec();
        (s.width, s.height)
    }

    /// Forgets the previous action (start of an episode).
    pub fn reset(&mut self) {
        self.prev_action = [0.0; 4];
    }

    /// The previous action `[dx, dy, dz, gripper]`, as proprioception reports it.
    pub fn prev_action(&self) -> [f32; 4] {
        self.prev_action
    }

    /// Disentangles `obs` (timed as the mask stage) and runs the deterministic policy.
    ///
    /// # Errors
    /// Mask and policy errors.
    pub fn act(
        &mut self,
        obs: &Observation,
        timing: &mut StepTiming,
    ) -> Result<Action, DeployError> {
        let t = Instant::now();
        let batch = self.encoder.encode(core::slice::from_ref(obs))?;
        timing.mask_ms = ms(t);
        let t = Instant::now();
        let tensors = batch.to_tensors(self.encoder.spec(), self.policy.device())?;
        let action = self
            .policy
            .act_deterministic(&tensors)?
            .into_iter()
            .next()
            .ok_or_else(|| DeployError::Scene("policy returned no action".into()))?;
        timing.policy_ms = ms(t);
        self.prev_action = action.to_array();
        Ok(action)
    }
}

/// Milliseconds per stage of one control step.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StepTiming {
    /// Capturing both frames.
    pub capture_ms: f64,
    /// Segmenting both views.
    pub segment_ms: f64,
    /// Disentangling into the network's input.
    pub mask_ms: f64,
    /// The policy forward pass.
    pub policy_ms: f64,
    /// Envelope + arm and gripper commands.
    pub command_ms: f64,
    /// The whole step.
    pub total_ms: f64,
}

pub(super) fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}
