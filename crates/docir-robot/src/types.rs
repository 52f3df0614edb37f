//! Value types passed between a policy, the safety envelope and the drivers.
//!
//! Frame conventions (as everywhere in docir): world = robot base frame, z up, table top at
//! z = 0, metres, seconds; time stamps are microseconds on the clock of whoever produced them.

/// Number of arm joints (Franka Panda / FR3).
pub const ARM_DOF: usize = 7;

/// A 3-vector in metres (or metres per second).
pub type Vec3 = [f32; 3];

/// An end-effector displacement command: move the TCP by `delta` (metres, world frame) this
/// control period, orientation held.
///
/// A policy's normalised action `a ∈ [-1, 1]^3` becomes a command with
/// [`EeDeltaCommand::from_action`]. Never send one to a driver directly: wrap the arm in a
/// [`SafeArm`](crate::SafeArm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EeDeltaCommand {
    /// TCP displacement for this period, metres, world frame.
    pub delta: Vec3,
    /// When the observation this command was computed from was taken (µs, the arm's clock).
    /// The envelope refuses commands older than its `max_command_age_us`.
    pub stamp_us: u64,
}

impl EeDeltaCommand {
    /// A command of `delta` metres based on an observation taken at `stamp_us`.
    pub const fn new(delta: Vec3, stamp_us: u64) -> Self {
        Self { delta, stamp_us }
    }

    /// Scales a normalised action (`[-1, 1]^3`, as the policy outputs) by `max_step_m`.
    ///
    /// Components are *not* clamped here (the envelope does that, and counts it); NaN stays
    /// NaN so the envelope can refuse it.
    pub fn from_action(action: [f32; 3], max_step_m: f32, stamp_us: u64) -> Self {
        Self {
            delta: [
                action[0] * max_step_m,
                action[1] * max_step_m,
                action[2] * max_step_m,
            ],
            stamp_us,
        }
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.delta.iter().all(|v| v.is_finite())
    }
}

/// A gripper command; all fields are fractions in `[0, 1]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperCommand {
    /// Target closure: 0 = fully open, 1 = fully closed.
    pub position: f32,
    /// Speed: 0 = slowest the device allows, 1 = fastest.
    pub speed: f32,
    /// Grip force: 0 = lowest, 1 = highest.
    pub force: f32,
}

impl GripperCommand {
    /// Fully open at full speed, half force.
    pub const fn open() -> Self {
        Self {
            position: 0.0,
            speed: 1.0,
            force: 0.5,
        }
    }

    /// Fully closed at full speed, half force (the grasp stops on the object).
    pub const fn close() -> Self {
        Self {
            position: 1.0,
            speed: 1.0,
            force: 0.5,
        }
    }

    /// The policy's binary gripper action: `a > 0` closes, otherwise opens (NaN opens).
    pub fn from_action(a: f32) -> Self {
        if a > 0.0 {
            Self::close()
        } else {
            Self::open()
        }
    }

    /// The policy-side action value of this command: +1 closing, -1 opening.
    pub fn as_action(&self) -> f32 {
        if self.position > 0.5 {
            1.0
        } else {
            -1.0
        }
    }

    /// Whether every field is finite and in `[0, 1]`.
    pub fn is_valid(&self) -> bool {
        [self.position, self.speed, self.force]
            .iter()
            .all(|v| v.is_finite() && (0.0..=1.0).contains(v))
    }
}

/// What the arm reports: everything the policy's proprioception needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Joint positions, rad.
    pub q: [f32; ARM_DOF],
    /// Joint velocities, rad/s.
    pub qd: [f32; ARM_DOF],
    /// TCP position, metres, world frame.
    pub ee_pos: Vec3,
    /// TCP orientation as a unit quaternion `[w, x, y, z]`.
    pub ee_quat: [f32; 4],
    /// Where the arm's own controller is driving the TCP (its current target, same frame as
    /// `ee_pos`), for arms that track a target on their own (Franka's 1 kHz loop). Commands
    /// are applied to this position, not to the measured one; `None`: the arm moves from
    /// `ee_pos` (simulated arm, mocks).
    pub target_pos: Option<Vec3>,
    /// When this state was measured (µs, the arm's clock).
    pub stamp_us: u64,
}

impl ArmState {
    /// Whether positions, velocities, pose and target are all finite.
    pub fn is_finite(&self) -> bool {
        self.q
            .iter()
            .chain(self.qd.iter())
            .chain(self.ee_pos.iter())
            .chain(self.ee_quat.iter())
            .chain(self.target_pos.iter().flatten())
            .all(|v| v.is_finite())
    }

    /// The position a displacement command is applied to: the controller's target if the
    /// arm has one, else the measured TCP.
    pub fn anchor(&self) -> Vec3 {
        self.target_pos.unwrap_or(self.ee_pos)
    }
}

impl Default for ArmState {
    fn default() -> Self {
        Self {
            q: [0.0; ARM_DOF],
            qd: [0.0; ARM_DOF],
            ee_pos: [0.0; 3],
            ee_quat: [1.0, 0.0, 0.0, 0.0],
            target_pos: None,
            stamp_us: 0,
        }
    }
}

/// What the gripper reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GripperState {
    /// Measured closure: 0 = fully open, 1 = fully closed.
    pub position: f32,
    /// Measured distance between the fingers, metres.
    pub opening_m: f32,
    /// An object is held (the fingers stopped on contact while closing).
    pub grasped: bool,
    /// The fingers are moving towards a target.
    pub moving: bool,
    /// Whether the gripper is activated and accepts motion commands.
    pub ready: bool,
    /// Device fault code, 0 = none (driver-specific meaning; Robotiq: `gFLT`).
    pub fault: u8,
    /// When this state was measured (µs, the gripper's clock).
    pub stamp_us: u64,
}

/// Metadata of one RGB frame (`u8`, HWC row-major, 3 channels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameInfo {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// When the frame was exposed (µs, the camera's clock).
    pub stamp_us: u64,
    /// Frame counter; a gap means frames were dropped.
    pub seq: u64,
}

impl FrameInfo {
    /// Bytes an RGB buffer of this size needs (`width * height * 3`).
    pub const fn rgb_len(&self) -> usize {
        rgb_len(self.width, self.height)
    }
}

/// Bytes an RGB `u8` buffer of `(width, height)` needs.
pub const fn rgb_len(width: u32, height: u32) -> usize {
    width as usize * height as usize * 3
}

/// An owned RGB frame.
#[cfg(feature = "std")]
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Frame {
    /// Size, time stamp and counter.
    pub info: FrameInfo,
    /// RGB `u8`, HWC row-major, `info.rgb_len()` bytes.
    pub rgb: std::vec::Vec<u8>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_scaling_and_gripper_mapping() {
        let c = EeDeltaCommand::from_action([1.0, -0.5, 0.0], 0.02, 7);
        assert_eq!(c.delta, [0.02, -0.01, 0.0]);
        assert_eq!(c.stamp_us, 7);
        assert!(c.is_finite());
        assert!(!EeDeltaCommand::from_action([f32::NAN, 0.0, 0.0], 0.02, 0).is_finite());
        assert_eq!(GripperCommand::from_action(0.3).as_action(), 1.0);
        assert_eq!(GripperCommand::from_action(-0.3).as_action(), -1.0);
        assert_eq!(
            GripperCommand::from_action(f32::NAN),
            GripperCommand::open()
        );
        assert!(GripperCommand::close().is_valid());
        let bad = GripperCommand {
            position: 1.5,
            ..GripperCommand::close()
        };
        assert!(!bad.is_valid());
    }

    #[test]
    fn frame_len() {
        let info = FrameInfo {
            width: 64,
            height: 48,
            ..Default::default()
        };
        assert_eq!(info.rgb_len(), 64 * 48 * 3);
    }
}
