//! The simulator's full state and the ground truth the scripted expert and scoring read:
//! what the state bank stores, apart from the environment that steps it.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use crate::contact::Grasp;
use crate::scene::Object;
use crate::task::TaskTargets;

/// The full simulator state: what the state bank stores and the expert reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimState {
    /// Joint positions (rad).
    pub q: [f64; 7],
    /// Joint velocities (rad/s).
    pub qd: [f64; 7],
    /// Distance between the pads' inner faces (m).
    pub opening: f64,
    /// The held object, if any.
    pub grasp: Option<Grasp>,
    /// Every object (cubes, plates, distractors).
    pub objects: Vec<Object>,
    /// Task and objects of interest.
    pub targets: TaskTargets,
    /// Steps taken in this episode.
    pub steps: u32,
    /// The previous sanitised action.
    pub prev_action: [f32; 4],
    /// The episode seed.
    pub seed: u64,
    /// Number of cubes.
    pub cubes: usize,
    /// Number of plates.
    pub plates: usize,
}

/// The true state the scripted expert and scoring use.
#[derive(Debug, Clone, Copy)]
pub struct GroundTruth<'a> {
    /// TCP pose (world).
    pub tcp: Isometry3<f64>,
    /// The simulator state.
    pub state: &'a SimState,
    /// Lowest TCP height the controller allows (pads 1 mm above the table).
    pub tcp_min_z: f64,
    /// TCP displacement per step at |action| = 1 (m).
    pub max_step: f64,
    /// Largest pad opening (m).
    pub max_opening: f64,
    /// Pad half extents (across, thickness, along the approach).
    pub pad_half: [f64; 3],
}

impl GroundTruth<'_> {
    /// TCP position.
    pub fn tcp_pos(&self) -> [f64; 3] {
        let t = self.tcp.translation.vector;
        [t.x, t.y, t.z]
    }
}

impl SimState {
    /// The state at the start of an episode: the arm at rest in `home_q`, the gripper open to
    /// `opening`, nothing held, `objects` as laid out.
    pub(crate) fn at_home(
        cfg: &crate::config::EnvConfig,
        home_q: [f64; 7],
        opening: f64,
        objects: Vec<Object>,
        targets: TaskTargets,
        seed: u64,
    ) -> Self {
        SimState {
            q: home_q,
            qd: [0.0; 7],
            opening,
            grasp: None,
            objects,
            targets,
            steps: 0,
            prev_action: [0.0; 4],
            seed,
            cubes: cfg.cubes,
            plates: cfg.plates,
        }
    }
}
