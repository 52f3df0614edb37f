//! The policy side of a step: observation encoder, deterministic actor, stage timings.

use super::error::DeployError;
use docir_policy::actor_critic::RowsPolicy;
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
    /// On the CPU, the policy's weights packed once for the batch-independent forward
    /// that evaluation runs: the same action for the same observation as `evaluate`, and no
    /// weight repacked per step (what `gemm` does at batch 1).
    fast: Option<RowsPolicy>,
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
        let fast = policy
            .device()
            .is_cpu()
            .then(|| policy.rows_policy())
            .transpose()?;
        Ok(Self {
            policy,
            fast,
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

    /// An OCR policy has one slot per object of its training scene, but a segmenter's id map
    /// lists every object class it knows (the sim segmenters: 9 colours for 5 objects). The
    /// slots are then the objects the frames show most (by pixels over both views; a few
    /// stray pixels of an absent class lose to real objects), the target always among them,
    /// in the id map's order (cubes before plates for the sim classes, as in training); the
    /// pixels of the others become background. `None` when the map already fits (true
    /// masks, other methods).
    ///
    /// # Errors
    /// [`DeployError::Scene`] if the reduced id map cannot be built (a bug).
    pub fn ocr_observation(&self, obs: &Observation) -> Result<Option<Observation>, DeployError> {
        let spec = self.encoder.spec();
        let Some(docir_mask::Grouping::Ocr { slots }) = spec.grouping() else {
            return Ok(None);
        };
        let objects = obs.id_map.objects();
        if objects.len() <= slots {
            return Ok(None);
        }
        let mut pixels = vec![0usize; objects.len()];
        for id in obs.base.seg.iter().chain(&obs.wrist.seg) {
            if let Some(i) = objects.iter().position(|o| o == id) {
                pixels[i] += 1;
            }
        }
        let mut by_size: Vec<usize> = (0..objects.len())
            .filter(|&i| i != obs.target && pixels[i] > 0)
            .collect();
        // Most pixels first; ties in id-map order (the sort is stable).
        by_size.sort_by(|&a, &b| pixels[b].cmp(&pixels[a]));
        let mut keep: Vec<usize> = by_size.into_iter().take(slots.saturating_sub(1)).collect();
        if obs.target < objects.len() {
            keep.push(obs.target);
        }
        keep.sort_unstable();
        let ids: Vec<u16> = keep.iter().map(|&i| objects[i]).collect();
        let m = &obs.id_map;
        let id_map = docir_mask::IdMap::from_parts(m.background(), m.table(), m.robot(), &ids)
            .map_err(|e| DeployError::Scene(format!("OCR slots: {e}")))?;
        let slot = |i: usize| keep.iter().position(|&k| k == i);
        let mut out = obs.clone();
        // The pixels of the objects left out become background, as an unknown scene
        // object's pixels are in training.
        let dropped: Vec<u16> = (0..objects.len())
            .filter(|i| !keep.contains(i))
            .map(|i| objects[i])
            .collect();
        let bg = *m.background().first().ok_or_else(|| {
            DeployError::Scene("OCR slots: the id map has no background id".into())
        })?;
        for id in out.base.seg.iter_mut().chain(out.wrist.seg.iter_mut()) {
            if dropped.contains(id) {
                *id = bg;
            }
        }
        out.id_map = id_map;
        out.target = slot(obs.target).unwrap_or(0);
        out.interest = obs.interest.iter().filter_map(|&i| slot(i)).collect();
        Ok(Some(out))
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
        let reduced = self.ocr_observation(obs)?;
        let obs = reduced.as_ref().unwrap_or(obs);
        let batch = self.encoder.encode(core::slice::from_ref(obs))?;
        timing.mask_ms = ms(t);
        let t = Instant::now();
        let tensors = batch.to_tensors(self.encoder.spec(), self.policy.device())?;
        let actions = match &self.fast {
            Some(fast) => fast.act_deterministic(&tensors)?,
            None => self.policy.act_deterministic(&tensors)?,
        };
        let action = actions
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
