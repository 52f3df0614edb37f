//! A scripted expert that solves Pick and Place from the true state.
//!
//! Pick: rise to a safe height, move above the cube, descend with the gripper open (stopping
//! where the fingers would touch something), close, lift. Place: rise with the cube until it
//! clears every object, move above the target, lower until the cube rests on it, open. If the
//! cube is dropped elsewhere it is picked up again. It proves the tasks are solvable with the
//! simulator's contact rules, and it is a cheap source of Place start states and demos.

use crate::api::Action;
use crate::config::TaskKind;
use crate::scene::{Object, Support};
use crate::state::GroundTruth;

/// What the expert is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Release,
}

/// The scripted expert. One per environment; call [`Expert::reset`] at each episode start
/// (it also re-synchronises itself from the state when phases no longer fit).
#[derive(Debug, Clone)]
pub struct Expert {
    phase: Phase,
    last_z: f64,
    stall: u32,
    steps: u32,
}

impl Default for Expert {
    fn default() -> Self {
        Self::new()
    }
}

fn safe_height(objects: &[Object], skip: Option<usize>) -> f64 {
    objects
        .iter()
        .enumerate()
        .filter(|(i, _)| Some(*i) != skip)
        .map(|(_, o)| o.top())
        .fold(0.0, f64::max)
}

impl Expert {
    /// A fresh expert.
    pub fn new() -> Self {
        Self {
            phase: Phase::Approach,
            last_z: f64::NAN,
            stall: 0,
            steps: 0,
        }
    }

    /// Forgets the current episode.
    pub fn reset(&mut self) {
        *self = Self::new();
    }

    /// The action for an environment's current state, from its ground truth
    /// ([`crate::env::SimEnv::ground_truth`]).
    pub fn act(&mut self, gt: &GroundTruth<'_>) -> Action {
        let st = gt.state;
        if st.steps == 0 && self.steps > 0 {
            self.reset();
        }
        self.steps = st.steps + 1;
        let tcp = gt.tcp_pos();
        let t = st.targets;
        let cube_i = t.manipulated();
        let cube = &st.objects[cube_i];
        let held = st.grasp.is_some_and(|g| g.object == cube_i);
        let pad_z = gt.pad_half[2];
        let stalled = |s: &mut Self| {
            let z = tcp[2];
            if (s.last_z - z).abs() < 5e-4 {
                s.stall += 1;
            } else {
                s.stall = 0;
            }
            s.last_z = z;
            s.stall >= 1
        };

        // Re-synchronise with the state.
        if held && matches!(self.phase, Phase::Approach | Phase::Descend | Phase::Close) {
            self.phase = if t.task == TaskKind::Place {
                Phase::Carry
            } else {
                Phase::Lift
            };
        }
        if !held && matches!(self.phase, Phase::Lift | Phase::Carry | Phase::Lower) {
            self.phase = Phase::Approach;
        }
        if st.grasp.is_some() && !held {
            // Holding the wrong object: let go.
            return self.toward(tcp, [tcp[0], tcp[1], tcp[2] + 0.02], gt.max_step, false);
        }

        let others_top = safe_height(&st.objects, Some(cube_i));
        let clear_z = (others_top + pad_z + 0.03).max(0.12);
        match self.phase {
            Phase::Approach => {
                let goal = [
                    cube.pos[0],
                    cube.pos[1],
                    clear_z.max(cube.top() + pad_z + 0.02),
                ];
                let dxy = ((tcp[0] - goal[0]).powi(2) + (tcp[1] - goal[1]).powi(2)).sqrt();
                let open = st.opening >= gt.max_opening - 1e-6;
                // Rise first when low, then move across at the safe height.
                let goal = if dxy > 0.01 && tcp[2] < goal[2] - 0.01 {
                    [tcp[0], tcp[1], goal[2]]
                } else {
                    goal
                };
                if dxy < 0.003 && (tcp[2] - goal[2]).abs() < 0.01 && open {
                    self.phase = Phase::Descend;
                    self.last_z = f64::NAN;
                }
                self.toward(tcp, goal, gt.max_step, false)
            }
            Phase::Descend => {
                // Keep the pads above whatever the cube stands on.
                let floor = match cube.support {
                    Support::Object(s) => st.objects[s].top() + pad_z + 0.002,
                    _ => 0.0,
                };
                let grasp_z = cube.pos[2].max(gt.tcp_min_z + 0.001).max(floor);
                let goal = [cube.pos[0], cube.pos[1], grasp_z];
                let stall = stalled(self);
                if (tcp[2] - grasp_z).abs() < 0.002 || stall {
                    self.phase = Phase::Close;
                    return self.toward(tcp, tcp, gt.max_step, true);
                }
                self.toward(tcp, goal, gt.max_step, false)
            }
            Phase::Close => {
                if st.opening <= 1e-3 {
                    // Closed on nothing: start over.
                    self.phase = Phase::Approach;
                    return self.toward(tcp, [tcp[0], tcp[1], tcp[2] + 0.03], gt.max_step, false);
                }
                self.toward(tcp, tcp, gt.max_step, true)
            }
            Phase::Lift => {
                let goal = [
                    cube.start_pos[0],
                    cube.start_pos[1],
                    tcp[2] + (cube.start_pos[2] + 0.075 - cube.pos[2]),
                ];
                self.toward(tcp, [tcp[0], tcp[1], goal[2]], gt.max_step, true)
            }
            Phase::Carry => {
                let target = &st.objects[t.target];
                let off = tcp[2] - cube.pos[2];
                let h = cube.shape.half_height();
                let carry_z = (others_top + h + 0.03 + off).max(others_top + pad_z + 0.03);
                let goal = [target.pos[0], target.pos[1], carry_z];
                let dxy = ((tcp[0] - goal[0]).powi(2) + (tcp[1] - goal[1]).powi(2)).sqrt();
                let goal = if dxy > 0.01 && tcp[2] < carry_z - 0.01 {
                    [tcp[0], tcp[1], carry_z]
                } else {
                    goal
                };
                if dxy < 0.002 && (tcp[2] - carry_z).abs() < 0.01 {
                    self.phase = Phase::Lower;
                    self.last_z = f64::NAN;
                }
                self.toward(tcp, goal, gt.max_step, true)
            }
            Phase::Lower => {
                let target = &st.objects[t.target];
                let off = tcp[2] - cube.pos[2];
                let h = cube.shape.half_height();
                let place_z = target.top() + h + 0.002 + off;
                let stall = stalled(self);
                if (tcp[2] - place_z).abs() < 0.0015 || stall {
                    self.phase = Phase::Release;
                    return self.toward(tcp, tcp, gt.max_step, false);
                }
                self.toward(
                    tcp,
                    [target.pos[0], target.pos[1], place_z],
                    gt.max_step,
                    true,
                )
            }
            Phase::Release => {
                if st.opening >= gt.max_opening - 1e-6 {
                    // Released but not solved: go and get it again.
                    self.phase = Phase::Approach;
                }
                self.toward(tcp, [tcp[0], tcp[1], tcp[2] + 0.01], gt.max_step, false)
            }
        }
    }

    fn toward(&self, tcp: [f64; 3], goal: [f64; 3], max_step: f64, close: bool) -> Action {
        let mut d = [0f32; 3];
        for i in 0..3 {
            d[i] = ((goal[i] - tcp[i]) / max_step).clamp(-1.0, 1.0) as f32;
        }
        Action {
            delta: d,
            gripper: if close { 1.0 } else { -1.0 },
        }
    }
}
