//! Franka Panda / FR3 arm through `franka-rs` 0.4 (feature `franka`).
//!
//! # One frame for targets and measurements
//! franka-rs's Cartesian target control ([`franka::Robot::start_cartesian_target_control`],
//! impedance backend) drives *its own kinematic model's* end effector (flange · `F_T_EE`,
//! from the URDF the robot serves) to the target; the robot-reported `O_T_EE` may lie
//! elsewhere (0.107 m away on franka-sim, whose `O_T_EE` is the joint-7 frame; the model's
//! accuracy on a robot). So [`FrankaArm`] never mixes the two: the TCP position it reports
//! (and the envelope checks) is the model's end effector at the measured joint angles, each
//! command moves the loop's *own current target* by the envelope-checked displacement
//! (`target ← target + Δ`), and `hold()` retargets the model pose of the measured joints. The
//! reported `O_T_EE` is only compared with it ([`FrankaArm::reported_offset_m`]).
//!
//! # The TCP transform
//! The envelope, the table clearance and the start pose are for the gripper the policy was
//! trained with (Robotiq 2F-140: 0.214 m past the flange). [`FrankaConfig::tcp`] holds that
//! flange → TCP transform; at connect the driver either sets it ([`TcpMode::Set`]:
//! `NE_T_EE = F_T_NE⁻¹ · F_T_EE`) or only reads it ([`TcpMode::Check`]), and in both cases
//! refuses to go on when the robot's `F_T_EE` differs ([`FrankaArmError::TcpFrame`]).
//!
//! # Sessions, deadlines, staleness
//! Connecting moves nothing and starts no motion control: [`Arm::start_motion`] starts the
//! 1 kHz loop (after the dry-run checks, the operator's confirmation and the gripper's
//! activation), [`Arm::stop_motion`] ends it cleanly (the loop settles on the current pose
//! and finishes the motion, so the controller records no communication violation); dropping
//! the arm does the same. Every blocking call into franka-rs (connect, model, settings, error
//! recovery) runs under a deadline ([`FrankaConfig::call_timeout`]). While motion control
//! runs, every state read checks the state's age on this host: no new robot state for
//! [`FrankaConfig::max_state_age`] is a link loss, reported as [`FrankaArmError::Network`]
//! naming the robot, and the dead loop is released without waiting for franka-rs's 1 s UDP
//! timeout.
//!
//! # Errors and recovery
//! A reflex (collision, joint or Cartesian limit), a deviation guard or a lost connection ends
//! the loop on franka-rs's side with the robot stopped. The next call returns the error, and
//! every later motion call returns [`FrankaArmError::Stopped`] until the caller asks for
//! [`Recover::recover`] (`automatic_error_recovery`, or a fresh connection after a link
//! loss); motion then has to be started again. Nothing recovers on its own.
//!
//! # Testing without a robot
//! The loop sits behind the small [`TargetLoop`] trait. [`FrankaLoop`] is the real one (the
//! integration test `tests/franka_sim.rs` runs it against franka-sim, an FR3 FCI server on
//! MuJoCo); [`OtgLoopback`] runs franka-rs's own trajectory generator (`MultiOtg`) at 1 kHz in
//! virtual time with an ideal arm whose *reported* `O_T_EE` is offset from its model frame,
//! as franka-sim's is, so a driver that mixes the frames fails in CI.

use core::sync::atomic::{AtomicU64, Ordering};
use core::time::Duration;
use std::string::{String, ToString};
use std::sync::Arc;
use std::time::Instant;

/// Whether libfranka insists on a real-time kernel (re-exported for [`FrankaConfig::realtime`]).
pub use franka::RealtimeConfig;
use franka::{Frame, FrankaError, Model, OtgLimits, Robot, RobotState, TargetControlOptions};

use crate::envelope::Recover;
use crate::error::{Error, ErrorKind, ErrorType};
use crate::traits::Arm;
use crate::types::{ArmState, EeDeltaCommand, ARM_DOF};

/// What the 1 kHz loop (or a one-off read) last measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopSnapshot {
    /// Joint positions, rad.
    pub q: [f64; ARM_DOF],
    /// Joint velocities, rad/s.
    pub dq: [f64; ARM_DOF],
    /// TCP pose in the loop's frame (the model's flange · `F_T_EE` at `q`), column-major 4×4.
    pub tcp: [f64; 16],
    /// The pose the robot reports as `O_T_EE`, column-major 4×4.
    pub o_t_ee: [f64; 16],
    /// The robot's flange → end-effector transform `F_T_EE`, column-major 4×4.
    pub f_t_ee: [f64; 16],
    /// Robot time, µs.
    pub time_us: u64,
    /// How long ago, on this host, the robot's state last advanced, µs (0 for a fresh read).
    pub age_us: u64,
}

/// Why a [`TargetLoop`] call failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LoopError {
    /// The loop ended: reflex, deviation guard, or preemption; the robot is stopped.
    #[error("control loop ended: {0}")]
    Ended(String),
    /// The network link failed (or a call passed its deadline).
    #[error("network: {0}")]
    Network(String),
    /// The target was refused (non-finite) or the operation is not allowed now.
    #[error("rejected: {0}")]
    Rejected(String),
    /// The robot's TCP transform is not the configured one.
    #[error("{0}")]
    Frame(String),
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
/// Positions are in the loop's own frame (the one its targets are in). `set_position` only
/// publishes a target (never blocks on the motion); `stop` settles the loop and returns why
/// it ended; `abandon` lets go of a loop whose link is lost without waiting for it;
/// `recover` clears a latched error and leaves motion control stopped.
pub trait TargetLoop {
    /// Starts motion control, the target anchored at the current pose.
    fn start(&mut self) -> Result<(), LoopError>;
    /// Whether motion control runs.
    fn is_running(&mut self) -> bool;
    /// The latest measured state (the loop's while it runs, else a fresh read).
    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError>;
    /// The loop's current target position, m.
    fn target(&mut self) -> Result<[f64; 3], LoopError>;
    /// Publishes an absolute TCP target position, base frame, m.
    fn set_position(&mut self, position: [f64; 3]) -> Result<(), LoopError>;
    /// Ends motion control (if it runs), the robot at rest; returns the loop's verdict.
    fn stop(&mut self) -> Result<(), LoopError>;
    /// Lets go of the loop without waiting (its link is gone).
    fn abandon(&mut self);
    /// Error recovery (a fresh connection after a link loss); motion control stays stopped.
    fn recover(&mut self) -> Result<(), LoopError>;
}

/// How the driver treats the robot's flange → TCP transform at connect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TcpMode {
    /// Set `NE_T_EE` so that `F_T_EE` is the configured transform, then check it.
    #[default]
    Set,
    /// Only read `F_T_EE` and refuse to go on when it differs.
    Check,
}

/// The flange → TCP transform the policy was trained with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TcpConfig {
    /// Flange → TCP, column-major 4×4 (rotation block orthonormal), m.
    pub f_t_ee: [f64; 16],
    /// Set it on the robot, or only check it.
    pub mode: TcpMode,
}

impl TcpConfig {
    /// A TCP `depth` metres along the flange's z axis, rotated `yaw` rad about it (the
    /// Robotiq 2F-140 of the simulator: 0.214 m, −π/4).
    pub fn along_flange(depth: f64, yaw: f64) -> Self {
        let (c, s) = (yaw.cos(), yaw.sin());
        Self {
            f_t_ee: [
                c, s, 0.0, 0.0, -s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, depth, 1.0,
            ],
            mode: TcpMode::Set,
        }
    }
}

impl Default for TcpConfig {
    /// The simulator's Robotiq 2F-140: 0.214 m past the flange, mount rotated −π/4.
    fn default() -> Self {
        Self::along_flange(0.214, -core::f64::consts::FRAC_PI_4)
    }
}

/// Motion limits, deadlines and connection settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrankaConfig {
    /// Translational limits of the trajectory generator (norm): m/s, m/s², m/s³.
    pub limits: OtgLimits,
    /// How far the measured pose may stray from the loop's start before it stops, m.
    pub max_deviation_m: f64,
    /// Require a real-time kernel (`Enforce`) or not (`Ignore`, tests/simulators only).
    pub realtime: RealtimeConfig,
    /// The TCP the envelope and the policy assume.
    pub tcp: TcpConfig,
    /// Deadline of the connection (handshake and model download included).
    pub connect_timeout: Duration,
    /// Deadline of every other blocking call (settings, reads, error recovery, loop start).
    pub call_timeout: Duration,
    /// A state older than this while motion control runs is a link loss.
    pub max_state_age: Duration,
}

impl Default for FrankaConfig {
    /// 0.3 m/s, 1.0 m/s², 20 m/s³ (franka-rs recommends staying below ~1 m/s² near the ready
    /// pose), 0.5 m deviation, real-time enforced, the Robotiq 2F-140 TCP set, 3 s to connect,
    /// 2 s per call, 20 ms of state age (20 lost 1 kHz cycles: what the controller itself
    /// tolerates before a communication violation).
    fn default() -> Self {
        Self {
            limits: OtgLimits {
                max_velocity: 0.3,
                max_acceleration: 1.0,
                max_jerk: 20.0,
            },
            max_deviation_m: 0.5,
            realtime: RealtimeConfig::Enforce,
            tcp: TcpConfig::default(),
            connect_timeout: Duration::from_secs(3),
            call_timeout: Duration::from_secs(2),
            max_state_age: Duration::from_millis(20),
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

/// Runs a blocking franka-rs call on a worker thread and gives up after `timeout` (the call
/// cannot be cancelled: the worker is left to finish or fail on its own).
fn with_deadline<T: Send + 'static>(
    what: &str,
    timeout: Duration,
    f: impl FnOnce() -> Result<T, FrankaError> + Send + 'static,
) -> Result<T, LoopError> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("franka-call".into())
        .spawn(move || {
            let _ = tx.send(f());
        })
        .map_err(|e| LoopError::Other(std::format!("{what}: cannot start a thread: {e}")))?;
    match rx.recv_timeout(timeout) {
        Ok(r) => r.map_err(LoopError::from),
        Err(_) => Err(LoopError::Network(std::format!(
            "{what}: no answer within {} ms",
            timeout.as_millis()
        ))),
    }
}

fn mat_mul(a: &[f64; 16], b: &[f64; 16]) -> [f64; 16] {
    let mut o = [0.0; 16];
    for c in 0..4 {
        for r in 0..4 {
            o[c * 4 + r] = (0..4).map(|k| a[k * 4 + r] * b[c * 4 + k]).sum();
        }
    }
    o
}

/// Inverse of a rigid transform (column-major 4×4).
fn rigid_inverse(m: &[f64; 16]) -> [f64; 16] {
    let mut o = [0.0; 16];
    for r in 0..3 {
        for c in 0..3 {
            o[c * 4 + r] = m[r * 4 + c];
        }
    }
    for r in 0..3 {
        o[12 + r] = -(0..3).map(|k| o[k * 4 + r] * m[12 + k]).sum::<f64>();
    }
    o[15] = 1.0;
    o
}

/// Largest element-wise difference of two transforms.
fn transform_gap(a: &[f64; 16], b: &[f64; 16]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The real loop: a `franka::Robot`, its model, and (while motion runs) the Cartesian target
/// control.
pub struct FrankaLoop {
    address: String,
    robot: Arc<Robot>,
    model: Arc<Model>,
    control: Option<franka::CartesianTargetControl>,
    cfg: FrankaConfig,
    /// The host clock's zero for `last_state_us`.
    epoch: Instant,
    /// When (µs since `epoch`, host clock) the running loop last received a robot state:
    /// stamped by the loop's observer on its own thread, every cycle.
    last_state_us: Arc<AtomicU64>,
    /// The link was lost: the robot object is dead and recovery needs a new connection.
    link_lost: bool,
}

impl core::fmt::Debug for FrankaLoop {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("FrankaLoop")
            .field("address", &self.address)
            .field("running", &self.control.as_ref().map(|c| c.is_running()))
            .field("cfg", &self.cfg)
            .finish()
    }
}

impl FrankaLoop {
    /// Connects to the control box at `address`, loads the robot's model and sets (or checks)
    /// the TCP transform. Starts no motion.
    ///
    /// # Errors
    /// [`LoopError::Network`] when the robot does not answer within the deadlines,
    /// [`LoopError::Frame`] when its TCP transform differs from `cfg.tcp`, and whatever
    /// franka-rs reports (incompatible version, real-time requirements).
    pub fn connect(address: &str, cfg: FrankaConfig) -> Result<Self, LoopError> {
        let (robot, model) = Self::open(address, &cfg)?;
        let this = Self {
            address: address.to_string(),
            robot,
            model,
            control: None,
            cfg,
            epoch: Instant::now(),
            last_state_us: Arc::new(AtomicU64::new(0)),
            link_lost: false,
        };
        this.apply_tcp()?;
        Ok(this)
    }

    fn open(address: &str, cfg: &FrankaConfig) -> Result<(Arc<Robot>, Arc<Model>), LoopError> {
        let addr = address.to_string();
        let realtime = cfg.realtime;
        with_deadline("connect", cfg.connect_timeout, move || {
            let robot = Robot::new(&addr, realtime)?;
            let model = robot.load_model()?;
            Ok((Arc::new(robot), Arc::new(model)))
        })
    }

    fn call<T: Send + 'static>(
        &self,
        what: &str,
        f: impl FnOnce(&Robot) -> Result<T, FrankaError> + Send + 'static,
    ) -> Result<T, LoopError> {
        let robot = Arc::clone(&self.robot);
        with_deadline(what, self.cfg.call_timeout, move || f(&robot))
    }

    fn read_once(&self) -> Result<RobotState, LoopError> {
        self.call("read state", |r| r.read_once())
    }

    fn apply_tcp(&self) -> Result<(), LoopError> {
        let want = self.cfg.tcp.f_t_ee;
        let mut state = self.read_once()?;
        if self.cfg.tcp.mode == TcpMode::Set && transform_gap(&state.F_T_EE, &want) > 1e-6 {
            let ne_t_ee = mat_mul(&rigid_inverse(&state.F_T_NE), &want);
            self.call("set the end-effector frame", move |r| r.set_ee(ne_t_ee))?;
            // A state the robot sent just before it applied the setting can arrive after its
            // reply (seen on franka-sim, about one connect in six): read again for a moment.
            let until = Instant::now() + Duration::from_millis(100);
            loop {
                state = self.read_once()?;
                if transform_gap(&state.F_T_EE, &want) <= 1e-4 || Instant::now() > until {
                    break;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        let gap = transform_gap(&state.F_T_EE, &want);
        if gap > 1e-4 {
            return Err(LoopError::Frame(std::format!(
                "the robot's flange → TCP transform F_T_EE (translation {:.4?} m) is not the \
                 gripper's the policy was trained with ({:.4?} m; largest difference {gap:.4}); \
                 set it in Desk or use TcpMode::Set",
                &state.F_T_EE[12..15],
                &want[12..15]
            )));
        }
        Ok(())
    }

    /// The robot, for everything this crate does not wrap. Motion calls on it fail while
    /// target control runs.
    pub fn robot(&self) -> &Arc<Robot> {
        &self.robot
    }

    /// The address this loop talks to.
    pub fn address(&self) -> &str {
        &self.address
    }

    fn control(&self) -> Result<&franka::CartesianTargetControl, LoopError> {
        self.control
            .as_ref()
            .ok_or_else(|| LoopError::Rejected("motion control is not running".to_string()))
    }

    fn snap(&self, s: &RobotState, age_us: u64) -> LoopSnapshot {
        LoopSnapshot {
            q: s.q,
            dq: s.dq,
            tcp: self.model.pose(Frame::EndEffector, s),
            o_t_ee: s.O_T_EE,
            f_t_ee: s.F_T_EE,
            time_us: s.time.as_millis().saturating_mul(1000),
            age_us,
        }
    }
}

impl TargetLoop for FrankaLoop {
    fn start(&mut self) -> Result<(), LoopError> {
        if self.control.is_some() {
            return Ok(());
        }
        let robot = Arc::clone(&self.robot);
        let (stamp, epoch) = (Arc::clone(&self.last_state_us), self.epoch);
        let micros = move || u64::try_from(epoch.elapsed().as_micros()).unwrap_or(u64::MAX);
        stamp.store(micros(), Ordering::Relaxed);
        // The loop's observer runs on its thread for every state it receives: the state's
        // age is then the time since the last one arrived, not since this side read it.
        let options = self
            .cfg
            .options()
            .with_observer(move |_, _| stamp.store(micros(), Ordering::Relaxed));
        let control = with_deadline("start motion control", self.cfg.call_timeout, move || {
            robot.start_cartesian_target_control(options)
        })?;
        self.control = Some(control);
        Ok(())
    }

    fn is_running(&mut self) -> bool {
        self.control.as_ref().is_some_and(|c| c.is_running())
    }

    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError> {
        if self.link_lost {
            // The abandoned loop still holds the robot until franka-rs's own 1 s UDP timeout:
            // a read would block that long, and the robot object is dead anyway.
            return Err(LoopError::Network(
                "link lost: recover() reconnects".to_string(),
            ));
        }
        let Some(c) = self.control.as_ref() else {
            let s = self.read_once()?;
            return Ok(self.snap(&s, 0));
        };
        let s = c.state();
        let now = u64::try_from(self.epoch.elapsed().as_micros()).unwrap_or(u64::MAX);
        let age = now.saturating_sub(self.last_state_us.load(Ordering::Relaxed));
        Ok(self.snap(&s, age))
    }

    fn target(&mut self) -> Result<[f64; 3], LoopError> {
        Ok(self.control()?.target())
    }

    fn set_position(&mut self, position: [f64; 3]) -> Result<(), LoopError> {
        Ok(self.control()?.set_position(position)?)
    }

    fn stop(&mut self) -> Result<(), LoopError> {
        match self.control.take() {
            Some(c) => Ok(c.stop()?),
            None => Ok(()),
        }
    }

    fn abandon(&mut self) {
        // Dropping the handle asks the loop to stop and detaches from it: franka-rs ends it
        // on its own UDP timeout, and the robot object is not used again.
        self.control = None;
        self.link_lost = true;
    }

    fn recover(&mut self) -> Result<(), LoopError> {
        let _ = self.stop();
        if self.link_lost {
            let (robot, model) = Self::open(&self.address, &self.cfg)?;
            self.robot = robot;
            self.model = model;
            self.link_lost = false;
            self.apply_tcp()?;
        }
        self.call("automatic error recovery", |r| r.automatic_error_recovery())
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
    /// Motion control has not been started ([`Arm::start_motion`]).
    #[error("franka: motion control is not running (start_motion() first)")]
    NotStarted,
    /// The network link failed or a call passed its deadline.
    #[error("franka at {device}: network: {message}")]
    Network {
        /// The robot's address.
        device: String,
        /// What failed.
        message: String,
    },
    /// The robot's TCP transform is not the one the policy was trained with.
    #[error("franka: {0}")]
    TcpFrame(String),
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
            FrankaArmError::NotStarted => ErrorKind::NotReady,
            FrankaArmError::Network { .. } => ErrorKind::Disconnected,
            FrankaArmError::TcpFrame(_) | FrankaArmError::Rejected(_) => ErrorKind::InvalidCommand,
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
pub struct FrankaArm<L: TargetLoop> {
    target_loop: L,
    device: String,
    max_state_age_us: u64,
    faulted: bool,
    motion: bool,
    reported_offset_m: f64,
}

impl FrankaArm<FrankaLoop> {
    /// Connects to the robot at `address` (the control box, e.g. `172.16.0.2`), loads its
    /// model and sets or checks the TCP transform. Nothing moves and motion control is not
    /// started ([`Arm::start_motion`]).
    ///
    /// # Errors
    /// [`FrankaArmError::Network`] (no answer within `cfg.connect_timeout`, refused),
    /// [`FrankaArmError::TcpFrame`], and what franka-rs reports.
    pub fn connect(address: &str, cfg: FrankaConfig) -> Result<Self, FrankaArmError> {
        let l = FrankaLoop::connect(address, cfg).map_err(|e| map_loop(address, e))?;
        Ok(Self::new(l, address, cfg.max_state_age))
    }
}

fn map_loop(device: &str, e: LoopError) -> FrankaArmError {
    match e {
        LoopError::Ended(reason) => FrankaArmError::Reflex { reason },
        LoopError::Network(message) => FrankaArmError::Network {
            device: device.to_string(),
            message,
        },
        LoopError::Rejected(m) => FrankaArmError::Rejected(m),
        LoopError::Frame(m) => FrankaArmError::TcpFrame(m),
        LoopError::Other(m) => FrankaArmError::Other(m),
    }
}

fn position(m: &[f64; 16]) -> [f64; 3] {
    [m[12], m[13], m[14]]
}

impl<L: TargetLoop> FrankaArm<L> {
    /// Wraps a loop; `device` names the robot in errors, a state older than `max_state_age`
    /// while motion runs is a link loss.
    pub fn new(target_loop: L, device: &str, max_state_age: Duration) -> Self {
        Self {
            target_loop,
            device: device.to_string(),
            max_state_age_us: u64::try_from(max_state_age.as_micros()).unwrap_or(u64::MAX),
            faulted: false,
            motion: false,
            reported_offset_m: 0.0,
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

    /// How far the robot-reported `O_T_EE` lay from the model's TCP at the last state read,
    /// m (the model's accuracy on a robot; 0.107 m on franka-sim). Targets and the envelope
    /// use the model's frame, the one the control loop tracks.
    pub fn reported_offset_m(&self) -> f64 {
        self.reported_offset_m
    }

    /// Latches the fault, lets go of the loop (stopping it cleanly unless the link is gone)
    /// and turns the loop's verdict into the error to report.
    fn fail(&mut self, e: LoopError) -> FrankaArmError {
        self.faulted = true;
        self.motion = false;
        if let LoopError::Network(_) = e {
            self.target_loop.abandon();
            return map_loop(&self.device, e);
        }
        let verdict = self.target_loop.stop();
        match (e, verdict) {
            // The loop's own verdict has the robot's reason; prefer it.
            (_, Err(LoopError::Ended(reason))) => FrankaArmError::Reflex { reason },
            (_, Err(v @ LoopError::Network(_))) => map_loop(&self.device, v),
            (e, _) => map_loop(&self.device, e),
        }
    }

    fn check_running(&mut self) -> Result<(), FrankaArmError> {
        if self.faulted {
            return Err(FrankaArmError::Stopped);
        }
        if !self.motion {
            return Err(FrankaArmError::NotStarted);
        }
        if !self.target_loop.is_running() {
            return Err(self.fail(LoopError::Ended("control loop is not running".to_string())));
        }
        Ok(())
    }

    /// A state whose age is checked while motion runs.
    fn fresh_snapshot(&mut self) -> Result<LoopSnapshot, FrankaArmError> {
        let s = match self.target_loop.snapshot() {
            Ok(s) => s,
            Err(e) => return Err(self.fail(e)),
        };
        if self.motion && s.age_us > self.max_state_age_us {
            return Err(self.fail(LoopError::Network(std::format!(
                "no robot state for {} ms (limit {} ms): link lost",
                s.age_us / 1000,
                self.max_state_age_us / 1000
            ))));
        }
        Ok(s)
    }
}

impl<L: TargetLoop> Drop for FrankaArm<L> {
    /// Ends a running motion cleanly, so that no exit path leaves the controller mid-session.
    fn drop(&mut self) {
        let _ = self.stop_motion();
    }
}

impl<L: TargetLoop> ErrorType for FrankaArm<L> {
    type Error = FrankaArmError;
}

impl<L: TargetLoop> Arm for FrankaArm<L> {
    fn state(&mut self) -> Result<ArmState, FrankaArmError> {
        if self.motion && !self.faulted && !self.target_loop.is_running() {
            return Err(self.fail(LoopError::Ended("control loop is not running".to_string())));
        }
        let s = self.fresh_snapshot()?;
        let tcp = position(&s.tcp);
        let reported = position(&s.o_t_ee);
        self.reported_offset_m = (0..3)
            .map(|i| (reported[i] - tcp[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        let target_pos = if self.motion && !self.faulted {
            match self.target_loop.target() {
                Ok(t) => Some(to_f32(&t)),
                Err(e) => return Err(self.fail(e)),
            }
        } else {
            None
        };
        Ok(ArmState {
            q: to_f32(&s.q),
            qd: to_f32(&s.dq),
            ee_pos: to_f32(&tcp),
            ee_quat: to_f32(&quat_from_pose(&s.tcp)),
            target_pos,
            stamp_us: s.time_us,
        })
    }

    /// Moves the loop's own target by `cmd.delta` (`target ← target + Δ`), the target
    /// [`SafeArm`](crate::SafeArm) checked as the state's `target_pos`.
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), FrankaArmError> {
        self.check_running()?;
        if !cmd.is_finite() {
            return Err(FrankaArmError::Rejected(std::format!(
                "non-finite delta {:?}",
                cmd.delta
            )));
        }
        let a = self.target_loop.target().map_err(|e| self.fail(e))?;
        let target = [
            a[0] + f64::from(cmd.delta[0]),
            a[1] + f64::from(cmd.delta[1]),
            a[2] + f64::from(cmd.delta[2]),
        ];
        self.target_loop
            .set_position(target)
            .map_err(|e| self.fail(e))
    }

    /// Retargets the model pose of the measured joints (the arm's TCP now, in the loop's
    /// frame); a stopped robot already holds, so this succeeds.
    fn hold(&mut self) -> Result<(), FrankaArmError> {
        if self.faulted || !self.motion || !self.target_loop.is_running() {
            return Ok(());
        }
        let s = self.fresh_snapshot()?;
        self.target_loop
            .set_position(position(&s.tcp))
            .map_err(|e| self.fail(e))
    }

    fn start_motion(&mut self) -> Result<(), FrankaArmError> {
        if self.faulted {
            return Err(FrankaArmError::Stopped);
        }
        if self.motion && self.target_loop.is_running() {
            return Ok(());
        }
        self.target_loop.start().map_err(|e| self.fail(e))?;
        self.motion = true;
        Ok(())
    }

    /// Holds, lets the loop settle at the current pose and finishes the motion.
    fn stop_motion(&mut self) -> Result<(), FrankaArmError> {
        if !self.motion {
            return Ok(());
        }
        let held = self.hold();
        self.motion = false;
        if self.faulted {
            return held;
        }
        match self.target_loop.stop() {
            Ok(()) => held,
            Err(e) => {
                self.faulted = true;
                Err(map_loop(&self.device, e))
            }
        }
    }
}

impl<L: TargetLoop> Recover for FrankaArm<L> {
    /// `automatic_error_recovery` (after a link loss, a new connection first). Motion control
    /// stays stopped until [`Arm::start_motion`]. Call only after a person has checked why the
    /// robot stopped.
    fn recover(&mut self) -> Result<(), FrankaArmError> {
        self.target_loop
            .recover()
            .map_err(|e| map_loop(&self.device, e))?;
        self.faulted = false;
        self.motion = false;
        Ok(())
    }
}

/// A [`TargetLoop`] without a robot: franka-rs's own trajectory generator
/// ([`franka::MultiOtg`], per-axis share of the norm limits, synchronised) stepped at 1 kHz
/// in virtual time, with an ideal arm that follows the generator exactly. Like franka-sim,
/// the arm *reports* an `O_T_EE` offset from the frame its targets are in
/// ([`OtgLoopback::with_reported_offset`]).
///
/// Clones share the loop (as the real loop runs on its own thread): the test keeps a clone to
/// [`advance`](OtgLoopback::advance) time (50 cycles per 20 Hz period), read the per-cycle
/// [`trace`](OtgLoopback::trace), [`inject_reflex`](OtgLoopback::inject_reflex) and
/// [`cut_link`](OtgLoopback::cut_link).
#[derive(Debug, Clone)]
pub struct OtgLoopback {
    inner: Arc<std::sync::Mutex<Loopback>>,
}

/// One generator cycle: commanded position, velocity, acceleration (per axis).
pub type OtgSample = ([f64; 3], [f64; 3], [f64; 3]);

#[derive(Debug)]
struct Loopback {
    otg: franka::MultiOtg<3>,
    target: [f64; 3],
    q: [f64; ARM_DOF],
    offset: [f64; 3],
    cycles: u64,
    running: bool,
    link: bool,
    last_state_cycle: u64,
    reflex: Option<String>,
    trace: std::vec::Vec<OtgSample>,
    targets: std::vec::Vec<[f64; 3]>,
    starts: u32,
    stops: u32,
    recoveries: u32,
}

impl OtgLoopback {
    /// An arm at TCP position `start` with `limits` (a norm budget, as franka-rs's options),
    /// motion control not started, reporting `O_T_EE` where its TCP is.
    ///
    /// # Errors
    /// [`LoopError::Rejected`] for invalid limits.
    pub fn new(start: [f64; 3], limits: OtgLimits) -> Result<Self, LoopError> {
        let otg = franka::MultiOtg::new(start, limits.per_axis_for_norm(3), true)?;
        Ok(Self {
            inner: Arc::new(std::sync::Mutex::new(Loopback {
                otg,
                target: start,
                q: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
                offset: [0.0; 3],
                cycles: 0,
                running: false,
                link: true,
                last_state_cycle: 0,
                reflex: None,
                trace: std::vec::Vec::new(),
                targets: std::vec::Vec::new(),
                starts: 0,
                stops: 0,
                recoveries: 0,
            })),
        })
    }

    /// Reports `O_T_EE` at `offset` from the TCP the loop tracks (franka-sim: 0.107 m up when
    /// the gripper points down), as a robot whose reported frame is not its model's.
    pub fn with_reported_offset(self, offset: [f64; 3]) -> Self {
        self.lock().offset = offset;
        self
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Loopback> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Runs `n` 1 ms cycles (the generator only moves while motion control runs).
    pub fn advance(&self, n: usize) {
        let mut l = self.lock();
        for _ in 0..n {
            l.cycles += 1;
            if l.link {
                l.last_state_cycle = l.cycles;
            }
            if !l.running {
                continue;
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
        }
    }

    /// Ends the loop as a reflex would (the generator freezes: the robot stops).
    pub fn inject_reflex(&self, reason: &str) {
        let mut l = self.lock();
        l.running = false;
        l.reflex = Some(reason.to_string());
    }

    /// Stops the state stream, as a pulled cable or a killed controller would: the loop
    /// keeps its last state, which ages.
    pub fn cut_link(&self) {
        self.lock().link = false;
    }

    /// Every cycle run while motion control ran.
    pub fn trace(&self) -> std::vec::Vec<OtgSample> {
        self.lock().trace.clone()
    }

    /// Virtual time, µs.
    pub fn now_us(&self) -> u64 {
        self.lock().cycles * 1000
    }

    /// Every target received so far.
    pub fn targets(&self) -> std::vec::Vec<[f64; 3]> {
        self.lock().targets.clone()
    }

    /// How many times motion control was started, stopped cleanly, and recovered.
    pub fn sessions(&self) -> (u32, u32, u32) {
        let l = self.lock();
        (l.starts, l.stops, l.recoveries)
    }

    /// The generator's current position (the TCP, in the loop's frame).
    pub fn position(&self) -> [f64; 3] {
        self.lock().otg.position()
    }
}

impl TargetLoop for OtgLoopback {
    fn start(&mut self) -> Result<(), LoopError> {
        let mut l = self.lock();
        if !l.link {
            return Err(LoopError::Network("no connection".to_string()));
        }
        if l.reflex.is_some() {
            return Err(LoopError::Rejected("robot in reflex mode".to_string()));
        }
        let p = l.otg.position();
        l.otg.reset(p);
        l.target = p;
        l.running = true;
        l.starts += 1;
        Ok(())
    }

    fn is_running(&mut self) -> bool {
        self.lock().running
    }

    fn snapshot(&mut self) -> Result<LoopSnapshot, LoopError> {
        let l = self.lock();
        if !l.running && !l.link {
            return Err(LoopError::Network("no connection".to_string()));
        }
        let p = l.otg.position();
        // Gripper pointing down: diag(1, -1, -1).
        let mut tcp = [0.0; 16];
        tcp[0] = 1.0;
        tcp[5] = -1.0;
        tcp[10] = -1.0;
        tcp[12..15].copy_from_slice(&p);
        tcp[15] = 1.0;
        let mut o_t_ee = tcp;
        for i in 0..3 {
            o_t_ee[12 + i] += l.offset[i];
        }
        Ok(LoopSnapshot {
            q: l.q,
            dq: [0.0; ARM_DOF],
            tcp,
            o_t_ee,
            f_t_ee: TcpConfig::default().f_t_ee,
            time_us: l.last_state_cycle * 1000,
            age_us: (l.cycles - l.last_state_cycle) * 1000,
        })
    }

    fn target(&mut self) -> Result<[f64; 3], LoopError> {
        let l = self.lock();
        if !l.running {
            return Err(LoopError::Rejected(
                "motion control is not running".to_string(),
            ));
        }
        Ok(l.target)
    }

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
        l.target = position;
        Ok(l.otg.set_target(position)?)
    }

    fn stop(&mut self) -> Result<(), LoopError> {
        let mut l = self.lock();
        let was = l.running;
        l.running = false;
        match l.reflex.clone() {
            Some(r) => Err(LoopError::Ended(r)),
            None => {
                if was {
                    l.stops += 1;
                }
                Ok(())
            }
        }
    }

    fn abandon(&mut self) {
        self.lock().running = false;
    }

    fn recover(&mut self) -> Result<(), LoopError> {
        let mut l = self.lock();
        if !l.link {
            return Err(LoopError::Network("no connection".to_string()));
        }
        l.running = false;
        l.reflex = None;
        l.recoveries += 1;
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
        let e = map_loop("172.16.0.2", LoopError::Network("x".into()));
        assert_eq!(e.kind(), ErrorKind::Disconnected);
        assert!(e.to_string().contains("172.16.0.2"), "{e}");
    }

    #[test]
    fn rigid_transforms_invert_and_compose() {
        let t = TcpConfig::along_flange(0.214, -0.7).f_t_ee;
        let id = mat_mul(&rigid_inverse(&t), &t);
        let eye = TcpConfig::along_flange(0.0, 0.0).f_t_ee;
        assert!(transform_gap(&id, &eye) < 1e-12, "{id:?}");
    }
}
