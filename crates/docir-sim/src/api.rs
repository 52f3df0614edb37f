//! The Gymnasium-style interface: what an environment takes and gives ([`Env`], [`Action`],
//! [`Observation`], [`Step`]), shared by the simulator, the scripted expert, the policy and
//! the robot path, none of which needs a simulator instance to use these types.

use docir_mask::IdMap;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::SimError;

/// One camera's frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct View {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB, `u8`, HWC row-major (`height * width * 3`); empty when rendering is off.
    pub rgb: Vec<u8>,
    /// Segmentation ids, row-major (`height * width`); empty when rendering is off.
    pub seg: Vec<u16>,
}

impl View {
    /// An empty view of the given size with zeroed buffers.
    pub fn zeros(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            rgb: vec![0; width * height * 3],
            seg: vec![0; width * height],
        }
    }
}

/// Proprioception, as the paper lists it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Proprio {
    /// Joint positions (rad).
    pub q: [f32; 7],
    /// Joint velocities (rad/s), from the last step's displacement.
    pub qd: [f32; 7],
    /// TCP position (world, m).
    pub ee_pos: [f32; 3],
    /// TCP orientation quaternion `[w, x, y, z]`.
    pub ee_quat: [f32; 4],
    /// The previous (sanitised) action `[dx, dy, dz, gripper]`.
    pub prev_action: [f32; 4],
    /// Whether an object is held.
    pub grasped: bool,
}

impl Proprio {
    /// Length of [`Proprio::write_to`]'s output.
    pub const DIM: usize = 26;

    /// Writes `q, qd, ee_pos, ee_quat, prev_action, grasped (0/1)` into `out[..26]`.
    ///
    /// # Panics
    /// If `out.len() < Proprio::DIM` (a caller bug, not an input error).
    pub fn write_to(&self, out: &mut [f32]) {
        let out = &mut out[..Self::DIM];
        out[0..7].copy_from_slice(&self.q);
        out[7..14].copy_from_slice(&self.qd);
        out[14..17].copy_from_slice(&self.ee_pos);
        out[17..21].copy_from_slice(&self.ee_quat);
        out[21..25].copy_from_slice(&self.prev_action);
        out[25] = if self.grasped { 1.0 } else { 0.0 };
    }

    /// The same as a vector.
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v = vec![0.0; Self::DIM];
        self.write_to(&mut v);
        v
    }
}

/// What the agent sees after a reset or step.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Base camera frame.
    pub base: View,
    /// Wrist camera frame.
    pub wrist: View,
    /// Proprioception.
    pub proprio: Proprio,
    /// The object of interest: an index into `id_map.objects()`. Pick: the cube to pick.
    /// Place: the cube or plate to place on.
    pub target: usize,
    /// All objects of interest for the DOCIR "objects" group (Pick: `[target]`;
    /// Place: `[target, held cube]`).
    pub interest: Vec<usize>,
    /// Segmentation ids of both views.
    pub id_map: IdMap,
    /// Privileged state, fixed length [`crate::config::EnvConfig::state_dim`] (see
    /// [`crate::task::write_state`]); `None` where nothing measures it, as on a robot.
    pub state: Option<Vec<f32>>,
}

impl Observation {
    /// What a robot measures: both frames with their segmentation and its id map,
    /// proprioception and the object the operator names as the target, the only object of
    /// interest. It has no privileged state.
    pub fn measured(
        base: View,
        wrist: View,
        proprio: Proprio,
        target: usize,
        id_map: IdMap,
    ) -> Self {
        Self {
            base,
            wrist,
            proprio,
            target,
            interest: vec![target],
            id_map,
            state: None,
        }
    }
}

/// One control command.
///
/// Sanitising: components outside `[-1, 1]` are clamped; NaN or infinite components make
/// [`Env::step`] return [`SimError::NonFiniteAction`] before anything changes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Action {
    /// TCP displacement in `[-1, 1]^3`, scaled by `robot.max_step` metres.
    pub delta: [f32; 3],
    /// `> 0` closes the gripper, `<= 0` opens it.
    pub gripper: f32,
}

impl Action {
    /// From a flat `[dx, dy, dz, gripper]`.
    pub fn from_array(a: [f32; 4]) -> Self {
        Self {
            delta: [a[0], a[1], a[2]],
            gripper: a[3],
        }
    }

    /// As a flat `[dx, dy, dz, gripper]`.
    pub fn to_array(&self) -> [f32; 4] {
        [self.delta[0], self.delta[1], self.delta[2], self.gripper]
    }

    /// Checks finiteness and clamps into range.
    ///
    /// # Errors
    /// [`SimError::NonFiniteAction`].
    pub fn sanitised(&self) -> Result<Self, SimError> {
        let a = self.to_array();
        if let Some((index, &value)) = a.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index, value });
        }
        let c = |v: f32| v.clamp(-1.0, 1.0);
        Ok(Self {
            delta: [c(a[0]), c(a[1]), c(a[2])],
            gripper: c(a[3]),
        })
    }
}

/// Diagnostics of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepInfo {
    /// The task is solved.
    pub success: bool,
    /// An object that must stay put moved more than the tolerance.
    pub displaced: bool,
    /// An object is held.
    pub grasped: bool,
    /// Steps taken in this episode, this one included.
    pub elapsed_steps: u32,
    /// Largest displacement (m) of any object that must stay put.
    pub max_displacement: f32,
    /// Distance (m) from the TCP to the object of interest (Place: to the place goal).
    pub tcp_to_target: f32,
    /// The IK solve of this step did not reach its target (clamped by limits or blocked).
    pub ik_limited: bool,
}

/// The result of [`Env::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The observation after the step (in a [`crate::vec_env::VecEnv`], after an auto-reset
    /// this is the new episode's first observation).
    pub obs: Observation,
    /// Dense reward in `[0, 1]`.
    pub reward: f32,
    /// The episode ended by success or failure.
    pub terminated: bool,
    /// The episode hit the step limit.
    pub truncated: bool,
    /// Diagnostics.
    pub info: StepInfo,
    /// Vector env auto-reset: the last observation of the episode that ended.
    pub final_obs: Option<Box<Observation>>,
}

/// An environment's state between two steps, enough for [`Env::restore`] to continue its
/// episode bit for bit (a resumed training run). Opaque JSON whose numbers are all `f64`
/// (an `f32` widened exactly), so it survives a JSON file unchanged.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EnvSnapshot(serde_json::Value);

impl EnvSnapshot {
    /// The snapshot of `state`, checked to read back as `state`.
    ///
    /// # Errors
    /// [`SimError::Snapshot`] if it does not (JSON writes a non-finite float as `null`).
    pub fn of<T: Serialize + DeserializeOwned + PartialEq>(state: &T) -> Result<Self, SimError> {
        let v = serde_json::to_value(state).map_err(|e| SimError::Snapshot(e.to_string()))?;
        let snapshot = Self(v);
        if snapshot.read::<T>()? != *state {
            return Err(SimError::Snapshot(
                "the state does not read back as itself (a non-finite value?)".into(),
            ));
        }
        Ok(snapshot)
    }

    /// The state this snapshot holds.
    ///
    /// # Errors
    /// [`SimError::Snapshot`] if it holds another type's state.
    pub fn read<T: DeserializeOwned>(&self) -> Result<T, SimError> {
        T::deserialize(&self.0).map_err(|e| SimError::Snapshot(e.to_string()))
    }
}

/// A Gymnasium-style environment.
pub trait Env {
    /// Starts a new episode from `seed` (same seed → same episode).
    ///
    /// # Errors
    /// Placement or state bank problems.
    fn reset(&mut self, seed: u64) -> Result<Observation, SimError>;

    /// Applies one action at 20 Hz.
    ///
    /// # Errors
    /// [`SimError::NonFiniteAction`], [`SimError::NeedsReset`].
    fn step(&mut self, action: &Action) -> Result<Step, SimError>;

    /// The state [`Env::restore`] continues from bit for bit, or `None` for an environment
    /// that keeps none (the default).
    fn snapshot(&self) -> Option<EnvSnapshot> {
        None
    }

    /// Puts the environment into a [`Env::snapshot`]'s state and returns the observation it
    /// gave last before the snapshot was taken, so that the next step is the one it would
    /// have taken.
    ///
    /// # Errors
    /// [`SimError::Snapshot`] for another environment's or config's snapshot, or an
    /// environment that keeps none (the default).
    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<Observation, SimError> {
        let _ = snapshot;
        Err(SimError::Snapshot(
            "this environment cannot restore snapshots".into(),
        ))
    }
}
