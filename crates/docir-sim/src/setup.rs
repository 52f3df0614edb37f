//! The robot as the training scene sets it up, without a simulator instance: the gripper
//! model, the home posture (gripper straight down over `robot.home_tcp`), the TCP workspace
//! the controller keeps to, and the action scale. What the hardware path needs from the
//! training config (its safety envelope, its start pose, the TCP it sets on the arm).

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::config::{EnvConfig, GripperPreset};
use crate::error::SimError;
use crate::gripper::GripperModel;
use crate::kinematics::{IkParams, PandaKinematics};

/// The robot of a training config.
#[derive(Debug, Clone)]
pub struct RobotSetup {
    /// The gripper (its TCP, pads, opening range).
    pub gripper: GripperModel,
    /// Joint positions at home (rad).
    pub home_q: [f64; 7],
    /// The TCP at home (world).
    pub home_tcp: Isometry3<f64>,
    /// The TCP orientation the controller holds (gripper down).
    pub tcp_rot: UnitQuaternion<f64>,
    /// Lowest TCP position the controller allows (the pads 1 mm above the table).
    pub tcp_min: [f64; 3],
    /// Highest TCP position the controller allows.
    pub tcp_max: [f64; 3],
    /// The configured workspace box (`robot.workspace_min` / `workspace_max`).
    pub workspace: [[f64; 3]; 2],
    /// TCP displacement per step at |action| = 1 (m).
    pub max_step: f64,
}

/// The exactly-down TCP rotation nearest to `r`: approach along −z, closing axis the
/// horizontal projection of `r`'s y snapped to the nearest world axis.
fn gripper_down(r: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let y = r * Vector3::y();
    let y = if y.x.abs() > y.y.abs() {
        Vector3::new(y.x.signum(), 0.0, 0.0)
    } else {
        Vector3::new(0.0, y.y.signum(), 0.0)
    };
    let z = Vector3::new(0.0, 0.0, -1.0);
    let x = y.cross(&z);
    let m = nalgebra::Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(m))
}

impl RobotSetup {
    /// Solves the home posture of `cfg`'s robot.
    ///
    /// # Errors
    /// [`SimError::Config`] for an invalid config or a `robot.home_tcp` the arm cannot reach
    /// with the gripper down.
    pub fn new(cfg: &EnvConfig) -> Result<Self, SimError> {
        cfg.validate()?;
        let kin = PandaKinematics::panda();
        let mut gripper = match cfg.robot.gripper {
            GripperPreset::Robotiq2f140 => GripperModel::robotiq_2f140(),
            GripperPreset::FrankaHand => GripperModel::franka_hand(),
        };
        if let Some(s) = cfg.robot.gripper_speed {
            gripper.opening_speed = s;
        }
        let seed_flange = kin.forward(&cfg.robot.home_q);
        let tcp_rot = gripper_down(&gripper.tcp(&seed_flange).rotation);
        let h = cfg.robot.home_tcp;
        let home_tcp = Isometry3::from_parts(Translation3::new(h[0], h[1], h[2]), tcp_rot);
        let sol = kin
            .solve_ik(
                &cfg.robot.home_q,
                &gripper.flange_from_tcp(&home_tcp),
                &IkParams {
                    max_iters: 300,
                    ..IkParams::default()
                },
            )
            .map_err(|e| SimError::config("robot.home_q", e.to_string()))?;
        if !sol.converged || sol.position_error > 1e-4 {
            return Err(SimError::config(
                "robot.home_tcp",
                format!(
                    "unreachable with the gripper down (IK error {:.4} m)",
                    sol.position_error
                ),
            ));
        }
        let pad = gripper.pad_half_extents;
        let pad_offset = gripper.pad_depth - gripper.tcp_depth;
        let mut tcp_min = cfg.robot.workspace_min;
        tcp_min[2] = tcp_min[2].max(pad.z + pad_offset + 0.001);
        Ok(Self {
            home_tcp: gripper.tcp(&kin.forward(&sol.q)),
            gripper,
            home_q: sol.q,
            tcp_rot,
            tcp_min,
            tcp_max: cfg.robot.workspace_max,
            workspace: [cfg.robot.workspace_min, cfg.robot.workspace_max],
            max_step: cfg.robot.max_step,
        })
    }

    /// The flange → TCP transform, column-major 4×4 (what a Franka's `set_EE` takes).
    pub fn flange_to_tcp_column_major(&self) -> [f64; 16] {
        let m = self.gripper.flange_to_tcp().to_homogeneous();
        let mut out = [0.0; 16];
        out.copy_from_slice(m.as_slice());
        out
    }

    /// The TCP position at home, as the arm reports it (`ArmState::ee_pos`).
    pub fn home_position(&self) -> [f32; 3] {
        let t = self.home_tcp.translation.vector;
        [t.x as f32, t.y as f32, t.z as f32]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Env, SimEnv};

    #[test]
    fn the_setup_is_what_the_simulator_starts_from() {
        let cfg = EnvConfig::default();
        let setup = RobotSetup::new(&cfg).unwrap();
        let mut env = SimEnv::new(cfg.clone()).unwrap();
        let obs = env.reset(3).unwrap();
        assert_eq!(obs.proprio.ee_pos, setup.home_position());
        assert_eq!(obs.proprio.q, setup.home_q.map(|v| v as f32));
        let gt = env.ground_truth();
        assert_eq!(gt.tcp_min_z, setup.tcp_min[2]);
        assert_eq!(gt.max_step, setup.max_step);
        // An unreachable home is a config error naming the key.
        let mut far = cfg;
        far.robot.home_tcp = [2.0, 0.0, 0.3];
        let e = RobotSetup::new(&far).unwrap_err().to_string();
        assert!(e.contains("home"), "{e}");
    }
}
