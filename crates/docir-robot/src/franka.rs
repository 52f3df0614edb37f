//! Franka Panda / FR3 arm through `franka-rs` 0.4 (feature `franka`).
//!
//! # How a 20 Hz command moves the robot
//! [`FrankaArm`] turns each end-effector displacement into an absolute Cartesian *target*
//! (`p + Δ`, with `p` the pose the safety envelope checked) for franka-rs's target control
//! ([`franka::Robot::start_cartesian_target_control`]): a 1 kHz loop on its own real-time
//! thread whose online trajectory generator moves the commanded pose towards the latest target
//! under velocity, acceleration and jerk limits ([`FrankaConfig`]), so the robot never sees the
//! 20 Hz steps. When commands stop arriving the loop settles on the last target — at most one
//! envelope step from where the arm was — which is the stop the watchdog asks for; `hold()`
//! retargets the measured pose explicitly. Because targets are anchored on the *measured*
//! pose, an arm slower than the commands (the generator's default 0.3 m/s is below the
//! envelope's 0.6 m/s) lags and covers less ground, but is never more than one step behind
//! its target; the policy sees the measured pose, as in simulation.
//!
//! # Errors and recovery
//! A reflex (collision, joint or Cartesian limit), a deviation guard or a lost connection ends
//! the loop on franka-rs's side with the robot stopped. The next call returns
//! [`FrankaArmError::Reflex`] (kind [`DeviceFault`](crate::ErrorKind::DeviceFault)) with the
//! robot's reason, and every later motion call returns [`FrankaArmError::Stopped`] until the
//! caller asks for [`Recover::recover`] (`automatic_error_recovery` + a fresh loop anchored at
//! the current pose). Nothing recovers on its own.
//!
//! # Testing without a robot
//! The loop sits behind the small [`TargetLoop`] trait. [`FrankaLoop`] is the real one;
//! [`OtgLoopback`] runs franka-rs's own trajectory generator (`MultiOtg`) at 1 kHz in virtual
//! time with an ideal arm, so the interpolation, the limits and the error paths are tested in
//! CI (`tests/franka_loopback.rs`).

use std::string::{String, ToString};
use std::sync::Arc;

/// Whether libfranka insists on a real-time kernel (re-exported for [`FrankaConfig::realtime`]).
pub use franka::RealtimeConfig;
use franka::{FrankaError, OtgLimits, Robot, TargetControlOptions};

use crate::envelope::Recover;
use crate::error::{Error, ErrorKind, ErrorType};
use crate::traits::Arm;
use crate::types::{ArmState, EeDeltaCommand, ARM_DOF};

/// A copy of what the 1 kHz loop last measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSnapshot {
    /// Joint positions, rad.
    pub q: [f64; ARM_DOF],
    /// Joint velocities, rad/s.
    pub dq: [f64; ARM_DOF],
    /// Flange/TCP pose in the base frame, column-major 4×4 (`O_T_EE`).
    pub o_t_ee: [f64; 16],
    /// Robot time, µs.
    pub time_us: u64,
}

/// Why a [`TargetLoop`] call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LoopError {
    /// The loop ended: reflex, deviation guard, or preemption; the robot is stopped.
    #[error("control loop ended: {0}")]
    Ended(String),
    /// The network link failed.
    #[error("network: {0}")]
    Network(String),
    /// The target was refused (non-finite) or the operation is not allowed now.
    #[error("rejected: {0}")]
    Rejected(String),
    /// Anything else franka-rs reports.
    #[error("{0}")]
    Other(String),
}

impl From<FrankaError> for LoopError {
    fn from(e: FrankaError) -> Self {
        match e {
            FrankaError::Control(c) => LoopError::Ended(c.message),
            FrankaError::Network(m) => LoopError::Network(m),
            FrankaError::InvalidOperation(m)
                if m == franka::robot::target_control::ENDED_MESSAGE =>
            {
                LoopError::Ended(m)
            }
            FrankaError::InvalidArgument(m) | FrankaError::InvalidOperation(m) => {
                LoopError::Rejected(m)
            }
            other => LoopError::Other(other.to_string()),
        }
    }
}

/// The 1 kHz Cartesian target loop [`FrankaArm`] commands.
///
/// # For implementers
/// `set_position` only publishes a target (never blocks on the motion); `stop` settles the
/// loop and returns why it ended; `restart` clears a latched error and starts a new loop
/// anchored at the current pose.
pub trait TargetLoop {
    /// Publishes an absolute TCP target position, base frame, m.
    fn set_position(&mut self, position: [f64; 3]) -> Result<(), LoopError>;
    /// The latest measured state.
    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError>;
    /// Whether the loop still runs.
    fn is_running(&mut self) -> bool;
    /// Ends the loop (if it runs), leaving the robot at rest; returns the loop's verdict.
    fn stop(&mut self) -> Result<(), LoopError>;
    /// Error recovery and a fresh loop.
    fn restart(&mut self) -> Result<(), LoopError>;
}

/// Motion limits and connection settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrankaConfig {
    /// Translational limits of the trajectory generator (norm): m/s, m/s², m/s³.
    pub limits: OtgLimits,
    /// How far the measured pose may stray from the loop's start before it stops, m.
    pub max_deviation_m: f64,
    /// Require a real-time kernel (`Enforce`) or not (`Ignore`, tests/simulators only).
    pub realtime: RealtimeConfig,
}

impl Default for FrankaConfig {
    /// 0.3 m/s, 1.0 m/s², 20 m/s³ (franka-rs recommends staying below ~1 m/s² near the ready
    /// pose), 0.5 m deviation, real-time enforced.
    fn default() -> Self {
        Self {
            limits: OtgLimits {
                max_velocity: 0.3,
                max_acceleration: 1.0,
                max_jerk: 20.0,
            },
            max_deviation_m: 0.5,
            realtime: RealtimeConfig::Enforce,
        }
    }
}

impl FrankaConfig {
    fn options(&self) -> TargetControlOptions {
        TargetControlOptions::default()
            .with_limits(self.limits)
            .with_max_deviation(self.max_deviation_m)
    }
}

/// The real loop: a `franka::Robot` and its running Cartesian target control.
pub struct FrankaLoop {
    robot: Arc<Robot>,
    control: Option<franka::CartesianTargetControl>,
    cfg: FrankaConfig,
}

impl core::fmt::Debug for FrankaLoop {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("FrankaLoop")
            .field("running", &self.control.as_ref().map(|c| c.is_running()))
            .field("cfg", &self.cfg)
            .finish()
    }
}

impl FrankaLoop {
    /// Connects to the control box at `address` and starts target control at the current
    /// pose.
    ///
    /// # Errors
    /// Whatever `Robot::new` / `start_cartesian_target_control` fail with (network,
    /// incompatible version, real-time requirements).
    pub fn connect(address: &str, cfg: FrankaConfig) -> Result<Self, FrankaError> {
        let robot = Arc::new(Robot::new(address, cfg.realtime)?);
        let control = robot.start_cartesian_target_control(cfg.options())?;
        Ok(Self {
            robot,
            control: Some(control),
            cfg,
        })
    }

    /// The robot, for everything this crate does not wrap (gripper of the Franka Hand, model,
    /// collision behaviour). Motion calls on it fail while target control runs.
    pub fn robot(&self) -> &Arc<Robot> {
        &self.robot
    }

    fn control(&self) -> Result<&franka::CartesianTargetControl, LoopError> {
        self.control
            .as_ref()
            .ok_or_else(|| LoopError::Ended("target control is not running".to_string()))
    }
}

impl TargetLoop for FrankaLoop {
    fn set_position(&mut self, position: [f64; 3]) -> Result<(), LoopError> {
        Ok(self.control()?.set_position(position)?)
    }

    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError> {
        let s = self.control()?.state();
        Ok(LoopSnapshot {
            q: s.q,
            dq: s.dq,
            o_t_ee: s.O_T_EE,
            time_us: (s.time.as_secs_f64() * 1e6) as u64,
        })
    }

    fn is_running(&mut self) -> bool {
        self.control.as_ref().is_some_and(|c| c.is_running())
    }

    fn stop(&mut self) -> Result<(), LoopError> {
        match self.control.take() {
            Some(c) => {
                let verdict = c.stop();
                // Belt and braces: whatever the loop said, make sure nothing moves.
                let _ = self.robot.stop();
                Ok(verdict?)
            }
            None => Ok(()),
        }
    }

    fn restart(&mut self) -> Result<(), LoopError> {
        let _ = self.stop();
        self.robot.automatic_error_recovery()?;
        self.control = Some(
            self.robot
                .start_cartesian_target_control(self.cfg.options())?,
        );
        Ok(())
    }
}

/// Errors of [`FrankaArm`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrankaArmError {
    /// The loop ended on the robot's side (reflex, guard, preemption); the robot is stopped.
    #[error("franka: motion aborted, robot stopped: {reason}")]
    Reflex {
        /// The robot's words (error names, success rate...).
        reason: String,
    },
    /// An earlier error stopped the robot; call `recover()` after checking the scene.
    #[error("franka: robot stopped after an error; recover() must be called first")]
    Stopped,
    /// The network link failed.
    #[error("franka: network: {0}")]
    Network(String),
    /// A target or operation was refused.
    #[error("franka: rejected: {0}")]
    Rejected(String),
    /// Anything else.
    #[error("franka: {0}")]
    Other(String),
}

impl Error for FrankaArmError {
    fn kind(&self) -> ErrorKind {
        match self {
            FrankaArmError::Reflex { .. } | FrankaArmError::Stopped => ErrorKind::DeviceFault,
            FrankaArmError::Network(_) => ErrorKind::Disconnected,
            FrankaArmError::Rejected(_) => ErrorKind::InvalidCommand,
            FrankaArmError::Other(_) => ErrorKind::Other,
        }
    }
}

/// Rotation block of a column-major 4×4 → unit quaternion `[w, x, y, z]` (Shepperd's method).
pub fn quat_from_pose(m: &[f64; 16]) -> [f64; 4] {
    let r = |row: usize, col: usize| m[col * 4 + row];
    let (m00, m11, m22) = (r(0, 0), r(1, 1), r(2, 2));
    let trace = m00 + m11 + m22;
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r(2, 1) - r(1, 2)) / s,
            (r(0, 2) - r(2, 0)) / s,
            (r(1, 0) - r(0, 1)) / s,
        ]
    } else if m00 > m11 && m00 > m22 {
        let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
        [
            (r(2, 1) - r(1, 2)) / s,
            0.25 * s,
            (r(0, 1) + r(1, 0)) / s,
            (r(0, 2) + r(2, 0)) / s,
        ]
    } else if m11 > m22 {
        let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
        [
            (r(0, 2) - r(2, 0)) / s,
            (r(0, 1) + r(1, 0)) / s,
            0.25 * s,
            (r(1, 2) + r(2, 1)) / s,
        ]
    } else {
        let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
        [
            (r(1, 0) - r(0, 1)) / s,
            (r(0, 2) + r(2, 0)) / s,
            (r(1, 2) + r(2, 1)) / s,
            0.25 * s,
        ]
    };
    // One hemisphere (w ≥ 0), so the same orientation always reads the same.
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

fn to_f32<const N: usize>(v: &[f64; N]) -> [f32; N] {
    let mut o = [0.0f32; N];
    for (d, s) in o.iter_mut().zip(v) {
        *d = *s as f32;
    }
    o
}

/// A Franka arm as an [`Arm`], over any [`TargetLoop`].
#[derive(Debug)]
pub struct FrankaArm<L> {
    target_loop: L,
    faulted: bool,
    last_pos: Option<[f64; 3]>,
}

impl FrankaArm<FrankaLoop> {
    /// Connects to the robot at `address` (the control box, e.g. `172.16.0.2`).
    ///
    /// # Errors
    /// [`FrankaArmError::Network`] and friends when the connection or the loop start fails.
    pub fn connect(address: &str, cfg: FrankaConfig) -> Result<Self, FrankaArmError> {
        let l = FrankaLoop::connect(address, cfg).map_err(|e| map_loop(LoopError::from(e)))?;
        Ok(Self::new(l))
    }
}

fn map_loop(e: LoopError) -> FrankaArmError {
    match e {
        LoopError::Ended(reason) => FrankaArmError::Reflex { reason },
        LoopError::Network(m) => FrankaArmError::Network(m),
        LoopError::Rejected(m) => FrankaArmError::Rejected(m),
        LoopError::Other(m) => FrankaArmError::Other(m),
    }
}

impl<L: TargetLoop> FrankaArm<L> {
    /// Wraps a running loop.
    pub fn new(target_loop: L) -> Self {
        Self {
            target_loop,
            faulted: false,
            last_pos: None,
        }
    }

    /// The loop, read-only.
    pub fn target_loop(&self) -> &L {
        &self.target_loop
    }

    /// Whether an error has latched (the robot is stopped until `recover()`).
    pub fn is_faulted(&self) -> bool {
        self.faulted
    }

    /// Stops the loop, latches the fault, and turns the loop's verdict into the error to report.
    fn fail(&mut self, e: LoopError) -> FrankaArmError {
        let verdict = self.target_loop.stop();
        self.faulted = true;
        self.last_pos = None;
        match (e, verdict) {
            // The loop's own verdict has the robot's reason; prefer it.
            (_, Err(LoopError::Ended(reason))) => FrankaArmError::Reflex { reason },
            (LoopError::Rejected(m), _) => FrankaArmError::Rejected(m),
            (e, _) => map_loop(e),
        }
    }

    fn check_running(&mut self) -> Result<(), FrankaArmError> {
        if self.faulted {
            return Err(FrankaArmError::Stopped);
        }
        if !self.target_loop.is_running() {
            return Err(self.fail(LoopError::Ended("control loop is not running".to_string())));
        }
        Ok(())
    }
}

impl<L: TargetLoop> ErrorType for FrankaArm<L> {
    type Error = FrankaArmError;
}

impl<L: TargetLoop> Arm for FrankaArm<L> {
    fn state(&mut self) -> Result<ArmState, FrankaArmError> {
        let s = match self.target_loop.snapshot() {
            Ok(s) => s,
            Err(e) => return Err(self.fail(e)),
        };
        let pos = [s.o_t_ee[12], s.o_t_ee[13], s.o_t_ee[14]];
        self.last_pos = Some(pos);
        Ok(ArmState {
            q: to_f32(&s.q),
            qd: to_f32(&s.dq),
            ee_pos: to_f32(&pos),
            ee_quat: to_f32(&quat_from_pose(&s.o_t_ee)),
            stamp_us: s.time_us,
        })
    }

    /// Targets `p + Δ`, with `p` the position the last `state()` returned (what
    /// [`SafeArm`](crate::SafeArm) checked), or a fresh reading if there was none.
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), FrankaArmError> {
        self.check_running()?;
        if !cmd.is_finite() {
            return Err(FrankaArmError::Rejected(std::format!(
                "non-finite delta {:?}",
                cmd.delta
            )));
        }
        let p = match self.last_pos.take() {
            Some(p) => p,
            None => {
                self.state()?;
                self.last_pos.take().unwrap_or_default()
            }
        };
        let target = [
            p[0] + f64::from(cmd.delta[0]),
            p[1] + f64::from(cmd.delta[1]),
            p[2] + f64::from(cmd.delta[2]),
        ];
        self.target_loop
            .set_position(target)
            .map_err(|e| self.fail(e))
    }

    /// Retargets the measured position; a stopped robot already holds, so this succeeds.
    fn hold(&mut self) -> Result<(), FrankaArmError> {
        if self.faulted || !self.target_loop.is_running() {
            return Ok(());
        }
        let s = self.target_loop.snapshot().map_err(|e| self.fail(e))?;
        self.last_pos = None;
        self.target_loop
            .set_position([s.o_t_ee[12], s.o_t_ee[13], s.o_t_ee[14]])
            .map_err(|e| self.fail(e))
    }
}

impl<L: TargetLoop> Recover for FrankaArm<L> {
    /// `automatic_error_recovery` and a fresh loop at the current pose. Call only after a
    /// person has checked why the robot stopped.
    fn recover(&mut self) -> Result<(), FrankaArmError> {
        self.target_loop.restart().map_err(map_loop)?;
        self.faulted = false;
        self.last_pos = None;
        Ok(())
    }
}

/// A [`TargetLoop`] without a robot: franka-rs's own trajectory generator
/// ([`franka::MultiOtg`], per-axis share of the norm limits, synchronised) stepped at 1 kHz
/// in virtual time, with an ideal arm that follows the generator exactly.
///
/// Clones share the loop (as the real loop runs on its own thread): the test keeps a clone to
/// [`advance`](OtgLoopback::advance) time (50 cycles per 20 Hz period), read the per-cycle
/// [`trace`](OtgLoopback::trace) and [`inject_reflex`](OtgLoopback::inject_reflex).
#[derive(Debug, Clone)]
pub struct OtgLoopback {
    inner: Arc<std::sync::Mutex<Loopback>>,
}

/// One generator cycle: commanded position, velocity, acceleration (per axis).
pub type OtgSample = ([f64; 3], [f64; 3], [f64; 3]);

#[derive(Debug)]
struct Loopback {
    otg: franka::MultiOtg<3>,
    q: [f64; ARM_DOF],
    cycles: u64,
    running: bool,
    reflex: Option<String>,
    trace: std::vec::Vec<OtgSample>,
    targets: std::vec::Vec<[f64; 3]>,
    restarts: u32,
}

impl OtgLoopback {
    /// A loop at TCP position `start` with `limits` (a norm budget, as franka-rs's options).
    ///
    /// # Errors
    /// [`LoopError::Rejected`] for invalid limits.
    pub fn new(start: [f64; 3], limits: OtgLimits) -> Result<Self, LoopError> {
        let otg = franka::MultiOtg::new(start, limits.per_axis_for_norm(3), true)?;
        Ok(Self {
            inner: Arc::new(std::sync::Mutex::new(Loopback {
                otg,
                q: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
                cycles: 0,
                running: true,
                reflex: None,
                trace: std::vec::Vec::new(),
                targets: std::vec::Vec::new(),
                restarts: 0,
            })),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Loopback> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `n` 1 ms cycles (none once the loop has ended: the robot stands still).
    pub fn advance(&self, n: usize) {
        let mut l = self.lock();
        for _ in 0..n {
            if !l.running {
                return;
            }
            let p = l.otg.step(franka::rate_limiting::DELTA_T);
            let axes = l.otg.axes();
            let v = [axes[0].velocity(), axes[1].velocity(), axes[2].velocity()];
            let a = [
                axes[0].acceleration(),
                axes[1].acceleration(),
                axes[2].acceleration(),
            ];
            l.trace.push((p, v, a));
            l.cycles += 1;
        }
    }

    /// Ends the loop as a reflex would (the generator freezes: the robot stops).
    pub fn inject_reflex(&self, reason: &str) {
        let mut l = self.lock();
        l.running = false;
        l.reflex = Some(reason.to_string());
    }

    /// Every cycle run so far.
    pub fn trace(&self) -> std::vec::Vec<OtgSample> {
        self.lock().trace.clone()
    }

    /// Every target received so far.
    pub fn targets(&self) -> std::vec::Vec<[f64; 3]> {
        self.lock().targets.clone()
    }

    /// How many times `restart` ran.
    pub fn restarts(&self) -> u32 {
        self.lock().restarts
    }

    /// The generator's current position.
    pub fn position(&self) -> [f64; 3] {
        self.lock().otg.position()
    }
}

impl TargetLoop for OtgLoopback {
    fn set_position(&mut self, position: [f64; 3]) -> Result<(), LoopError> {
        let mut l = self.lock();
        if !l.running {
            return Err(LoopError::Ended(
                franka::robot::target_control::ENDED_MESSAGE.to_string(),
            ));
        }
        if position.iter().any(|v| !v.is_finite()) {
            return Err(LoopError::Rejected(std::format!(
                "non-finite target {position:?}"
            )));
        }
        l.targets.push(position);
        Ok(l.otg.set_target(position)?)
    }

    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError> {
        let l = self.lock();
        let p = l.otg.position();
        let mut o_t_ee = [0.0; 16];
        // Gripper pointing down: diag(1, -1, -1).
        o_t_ee[0] = 1.0;
        o_t_ee[5] = -1.0;
        o_t_ee[10] = -1.0;
        o_t_ee[12..15].copy_from_slice(&p);
        o_t_ee[15] = 1.0;
        Ok(LoopSnapshot {
            q: l.q,
            dq: [0.0; ARM_DOF],
            o_t_ee,
            time_us: l.cycles * 1000,
        })
    }

    fn is_running(&mut self) -> bool {
        self.lock().running
    }

    fn stop(&mut self) -> Result<(), LoopError> {
        let mut l = self.lock();
        l.running = false;
        match l.reflex.take() {
            Some(r) => Err(LoopError::Ended(r)),
            None => Ok(()),
        }
    }

    fn restart(&mut self) -> Result<(), LoopError> {
        let mut l = self.lock();
        let p = l.otg.position();
        l.otg.reset(p);
        l.reflex = None;
        l.running = true;
        l.restarts += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_of_gripper_down_and_yaw() {
        let mut m = [0.0; 16];
        m[0] = 1.0;
        m[5] = -1.0;
        m[10] = -1.0;
        m[15] = 1.0;
        let q = quat_from_pose(&m);
        // 180° about x: [w, x, y, z] = [0, 1, 0, 0].
        assert!(q[0].abs() < 1e-12 && (q[1] - 1.0).abs() < 1e-12, "{q:?}");
        let (c, s) = (0.6f64.cos(), 0.6f64.sin());
        let mut yaw = [0.0; 16];
        yaw[0] = c;
        yaw[1] = s;
        yaw[4] = -s;
        yaw[5] = c;
        yaw[10] = 1.0;
        yaw[15] = 1.0;
        let q = quat_from_pose(&yaw);
        assert!((q[0] - 0.3f64.cos()).abs() < 1e-12 && (q[3] - 0.3f64.sin()).abs() < 1e-12);
    }

    #[test]
    fn franka_errors_map_to_loop_errors() {
        let ended =
            FrankaError::InvalidOperation(franka::robot::target_control::ENDED_MESSAGE.to_string());
        assert!(matches!(LoopError::from(ended), LoopError::Ended(_)));
        assert!(matches!(
            LoopError::from(FrankaError::Network("gone".into())),
            LoopError::Network(_)
        ));
        assert_eq!(
            map_loop(LoopError::Network("x".into())).kind(),
            ErrorKind::Disconnected
        );
    }
}
