//! Pick and Place: rewards, success, failure and the privileged state vector.
//!
//! **Pick**: grasp the target cube and lift it at least `lift_height` above its start
//! height; success ends the episode. Moving any other object more than
//! `displacement_tolerance` from its start position is a failure that ends the episode
//! (`terminated`, not `success`) when `terminate_on_displacement` is set.
//!
//! **Place**: the episode starts with the cube in hand (a Pick success state). Success: the
//! cube is released, rests on the target (its support is the target) within
//! `place_xy_tolerance` of the target's centre, and no other object (target included) moved
//! more than the tolerance.
//!
//! **Reward** (dense, in `[0, 1]`, ManiSkill style, 1 on success, 0 on displacement failure):
//! Pick: `(reach + grasped + 2·grasped·lift) / 4 − 0.25·min(1, d_max / tol)` with
//! `reach = 1 − tanh(5‖tcp − cube‖)` and `lift = clamp(Δz / lift_height, 0, 1)`
//! ([`PickShaping::LiftProgress`]; [`PickShaping::GoalDistance`] is the earlier form). Place: `(held_or_placed + approach + release) / 3`
//! minus the same penalty, with `approach = 1 − tanh(5‖cube − target‖_xy)` (released above
//! the target, a cube lands on it), and `release` = 1 once released onto the target, ½ while
//! the cube is held above it within the placing tolerance and the release is commanded.

use serde::{Deserialize, Serialize};

use crate::config::{EnvConfig, PickShaping, TaskKind};
use crate::contact::Grasp;
use crate::scene::{Object, Support};

/// Names the reward `cfg`'s task is trained with, so that results trained with another
/// reward are told apart (the grid reruns those): `pick/lift-progress`,
/// `pick/goal-distance`, `place/release` (approach, and half the placed term for commanding
/// the release over the target).
pub fn reward_id(cfg: &EnvConfig) -> &'static str {
    match (cfg.task, cfg.task_params.pick_shaping) {
        (TaskKind::Pick, PickShaping::LiftProgress) => "pick/lift-progress",
        (TaskKind::Pick, PickShaping::GoalDistance) => "pick/goal-distance",
        (TaskKind::Place, _) => "place/release",
    }
}

pub use crate::config::STATE_HEAD;

/// The task-relevant part of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TaskTargets {
    /// Pick or Place.
    pub task: TaskKind,
    /// The object of interest (Pick: the cube to pick; Place: the cube/plate to place on).
    pub target: usize,
    /// Place: the cube that is carried and must be placed.
    pub held_cube: Option<usize>,
}

impl TaskTargets {
    /// The object the gripper manipulates (Pick: the target; Place: the held cube).
    pub fn manipulated(&self) -> usize {
        self.held_cube.unwrap_or(self.target)
    }
}

/// Outcome of evaluating the task on a state.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TaskEval {
    /// Dense reward in `[0, 1]`.
    pub reward: f32,
    /// Solved.
    pub success: bool,
    /// Something that must stay put moved more than the tolerance.
    pub displaced: bool,
    /// Largest displacement among objects that must stay put (m).
    pub max_displacement: f64,
    /// Pick: TCP to cube; Place: cube to goal (m).
    pub distance: f64,
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The goal position of the manipulated object's centre.
pub fn goal(cfg: &EnvConfig, t: &TaskTargets, objects: &[Object]) -> [f64; 3] {
    match t.task {
        TaskKind::Pick => {
            let s = objects[t.target].start_pos;
            [s[0], s[1], s[2] + cfg.task_params.lift_height + 0.01]
        }
        TaskKind::Place => {
            let tg = &objects[t.target];
            let h = objects[t.manipulated()].shape.half_height();
            [tg.pos[0], tg.pos[1], tg.top() + h]
        }
    }
}

/// Evaluates reward, success and displacement. `releasing`: the gripper is commanded open
/// this step (Place rewards commanding the release where it pays).
pub fn evaluate(
    cfg: &EnvConfig,
    t: &TaskTargets,
    objects: &[Object],
    grasp: Option<&Grasp>,
    tcp: [f64; 3],
    releasing: bool,
) -> TaskEval {
    let tp = &cfg.task_params;
    let m = t.manipulated();
    let held = grasp.is_some_and(|g| g.object == m);
    let max_displacement = objects
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != m)
        .map(|(_, o)| o.displacement())
        .fold(0.0, f64::max);
    let displaced = max_displacement > tp.displacement_tolerance;
    let penalty = 0.25 * (max_displacement / tp.displacement_tolerance).min(1.0);
    let g = goal(cfg, t, objects);
    let obj = &objects[m];
    let tanh = |d: f64| 1.0 - (5.0 * d).tanh();
    let (raw, success, distance) = match t.task {
        TaskKind::Pick => {
            let d_reach = dist(tcp, obj.pos);
            let lifted = obj.pos[2] - obj.start_pos[2] >= tp.lift_height;
            let held_f = f64::from(u8::from(held));
            let raw = match tp.pick_shaping {
                PickShaping::LiftProgress => {
                    let lift = ((obj.pos[2] - obj.start_pos[2]) / tp.lift_height).clamp(0.0, 1.0);
                    (tanh(d_reach) + held_f + 2.0 * held_f * lift) / 4.0
                }
                PickShaping::GoalDistance => {
                    let lift = if held { tanh(dist(obj.pos, g)) } else { 0.0 };
                    (tanh(d_reach) + held_f + lift) / 3.0
                }
            };
            (raw, held && lifted, d_reach)
        }
        TaskKind::Place => {
            let d = dist(obj.pos, g);
            let on_target = grasp.is_none() && obj.support == Support::Object(t.target);
            let tg = &objects[t.target];
            let dxy = ((obj.pos[0] - tg.pos[0]).powi(2) + (obj.pos[1] - tg.pos[1]).powi(2)).sqrt();
            let placed = on_target && dxy <= tp.place_xy_tolerance;
            // A cube released anywhere above the target within the tolerance lands on it, so
            // the approach is horizontal and, held there, commanding the release already earns
            // half the `placed` term: without it, holding (2/3 a step) competes with a success
            // reached only through a release, releases elsewhere lose the `held` term, and the
            // release is never explored where it pays.
            let over_goal = held && dxy <= tp.place_xy_tolerance && obj.pos[2] > g[2] - 0.005;
            let release = if placed {
                1.0
            } else if over_goal && releasing {
                0.5
            } else {
                0.0
            };
            let raw = (f64::from(u8::from(held || placed)) + tanh(dxy) + release) / 3.0;
            (raw, placed, d)
        }
    };
    let success = success && !displaced;
    let reward = if success {
        1.0
    } else if displaced && tp.terminate_on_displacement {
        0.0
    } else {
        (raw - penalty).clamp(0.0, 1.0)
    };
    TaskEval {
        reward: reward as f32,
        success,
        displaced,
        max_displacement,
        distance,
    }
}

/// Writes the privileged state (length [`EnvConfig::state_dim`]) into `out`:
/// the [`STATE_HEAD`] values, then the centre of every other object in index order.
pub fn write_state(
    cfg: &EnvConfig,
    t: &TaskTargets,
    objects: &[Object],
    grasp: Option<&Grasp>,
    tcp: [f64; 3],
    opening: f64,
    out: &mut Vec<f32>,
) {
    out.clear();
    let m = t.manipulated();
    let o = objects[m].pos;
    let g = goal(cfg, t, objects);
    out.extend(tcp.iter().map(|&v| v as f32));
    out.push(opening as f32);
    out.push(if grasp.is_some_and(|g| g.object == m) {
        1.0
    } else {
        0.0
    });
    out.extend(o.iter().map(|&v| v as f32));
    out.extend((0..3).map(|i| (o[i] - tcp[i]) as f32));
    out.extend(g.iter().map(|&v| v as f32));
    out.extend((0..3).map(|i| (g[i] - o[i]) as f32));
    for (i, obj) in objects.iter().enumerate() {
        if i != m {
            out.extend(obj.pos.iter().map(|&v| v as f32));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TaskConfig;
    use crate::scene::{ObjectKind, Shape};

    fn cube(pos: [f64; 3]) -> Object {
        Object {
            kind: ObjectKind::Cube,
            shape: Shape::Cube { half: 0.02 },
            colour: [200, 40, 40],
            pos,
            yaw: 0.0,
            start_pos: [pos[0], pos[1], 0.02],
            support: Support::Table,
            seg_id: 1,
        }
    }

    /// Pick reward with the target cube held 1 cm under the TCP, lifted `dz` above its start.
    fn held_reward(shaping: PickShaping, dz: f64) -> TaskEval {
        let mut cfg = EnvConfig {
            task: TaskKind::Pick,
            ..EnvConfig::default()
        };
        cfg.task_params.pick_shaping = shaping;
        let t = TaskTargets {
            task: TaskKind::Pick,
            target: 0,
            held_cube: None,
        };
        let objects = [cube([0.5, 0.0, 0.02 + dz]), cube([0.6, 0.1, 0.02])];
        let grasp = Grasp {
            object: 0,
            rel: [0.0, 0.0, 0.01],
            width: 0.04,
        };
        evaluate(
            &cfg,
            &t,
            &objects,
            Some(&grasp),
            [0.5, 0.0, 0.03 + dz],
            false,
        )
    }

    #[test]
    fn lifting_pays_and_holding_in_place_is_well_short_of_success() {
        let r = |dz| held_reward(PickShaping::LiftProgress, dz);
        // Holding where it lies earns about half of what success does per step.
        let hold = r(0.0).reward;
        assert!((0.45..0.55).contains(&hold), "{hold}");
        // Each centimetre of lift pays a tenth of success, up to the lift height.
        let mut last = hold;
        for cm in 1..5 {
            let e = r(0.01 * f64::from(cm));
            assert!(!e.success);
            assert!(e.reward > last + 0.09, "{cm} cm: {} after {last}", e.reward);
            last = e.reward;
        }
        let top = r(0.05);
        assert!(top.success && top.reward == 1.0, "{top:?}");
        // The earlier form saturates before success: that plateau is the reason for the change.
        let old = held_reward(PickShaping::GoalDistance, 0.0).reward;
        assert!(old > 0.85, "{old}");
        assert_ne!(
            reward_id(&EnvConfig::default()),
            reward_id(&EnvConfig {
                task_params: TaskConfig {
                    pick_shaping: PickShaping::GoalDistance,
                    ..TaskConfig::default()
                },
                ..EnvConfig::default()
            })
        );
    }

    #[test]
    fn the_shaping_defaults_to_lift_progress_in_files_that_do_not_name_it() {
        let t: TaskConfig = toml::from_str("lift_height = 0.05").unwrap();
        assert_eq!(t.pick_shaping, PickShaping::LiftProgress);
        let t: TaskConfig = toml::from_str("pick_shaping = \"goal-distance\"").unwrap();
        assert_eq!(t.pick_shaping, PickShaping::GoalDistance);
        assert!(toml::from_str::<TaskConfig>("pick_shaping = \"height\"").is_err());
    }
}
