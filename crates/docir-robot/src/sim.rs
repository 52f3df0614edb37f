//! `SimRobot`: the [`Arm`], [`Gripper`] and [`Camera`] traits backed by
//! [`docir_sim::SimEnv`] (feature `sim`) — the default "robot" for running deployment code on
//! a laptop.
//!
//! One [`SimRobot`] owns the environment behind an `Arc<Mutex<_>>`; [`SimRobot::arm`],
//! [`SimRobot::gripper`], [`SimRobot::base_camera`] and [`SimRobot::wrist_camera`] hand out
//! handles that share it, so the deployment loop can own each device separately, as with
//! hardware.
//!
//! # Timing
//! Every arm call that moves ([`Arm::command_ee_delta`], [`Arm::hold`]) runs exactly one
//! 20 Hz environment step; [`SimRobot::clock`] advances 50 ms per step. A gripper command is
//! stored and applied with the next arm step (the environment's action carries both).
//!
//! # Imperfections (all seeded, [`SimRobotConfig`])
//! * `latency_steps = k`: the action of a command reaches the environment `k` steps later (the
//!   first `k` steps hold); `hold()` drops the queued actions, like a real stop.
//! * `joint_noise_std`, `ee_pos_noise_std`: Gaussian noise on what `Arm::state` reports.
//! * `frame_drop_prob`: each capture fails with [`ErrorKind::FrameDropped`] with this
//!   probability (then reuse the previous frame, as on hardware).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use docir_sim::env::{Action, Env, Observation, Proprio, SimEnv, StepInfo};
use docir_sim::SimError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::envelope::{EnvelopeConfig, LimitStrategy, Workspace};
use crate::error::{Error, ErrorKind, ErrorType};
use crate::traits::{Arm, Camera, Clock, Gripper};
use crate::types::{
    rgb_len, ArmState, EeDeltaCommand, FrameInfo, GripperCommand, GripperState, ARM_DOF,
};

/// Microseconds per environment step (20 Hz).
pub const STEP_US: u64 = 50_000;

/// Imperfections injected between the deployment code and the simulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimRobotConfig {
    /// Commands reach the environment this many steps late.
    pub latency_steps: usize,
    /// Std of Gaussian noise on reported joint positions, rad.
    pub joint_noise_std: f32,
    /// Std of Gaussian noise on the reported TCP position, m.
    pub ee_pos_noise_std: f32,
    /// Probability that a camera capture is dropped.
    pub frame_drop_prob: f64,
    /// Seed of the noise and frame drops.
    pub seed: u64,
}

impl Default for SimRobotConfig {
    /// A perfect robot: no latency, no noise, no drops.
    fn default() -> Self {
        Self {
            latency_steps: 0,
            joint_noise_std: 0.0,
            ee_pos_noise_std: 0.0,
            frame_drop_prob: 0.0,
            seed: 0,
        }
    }
}

/// Errors of the sim-backed devices.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimRobotError {
    /// The simulator refused (episode over: call [`SimRobot::reset`]; bad action; config).
    #[error("sim robot: {0}")]
    Sim(#[from] SimError),
    /// A camera frame was dropped (injected).
    #[error("sim robot: {0} camera dropped frame {1}")]
    FrameDropped(&'static str, u64),
    /// The camera buffer has the wrong size.
    #[error("sim robot: buffer has {got} bytes, the {view} view needs {expected}")]
    BufferSize {
        /// Which camera.
        view: &'static str,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// Rendering is off in the environment config, so cameras have nothing to give.
    #[error("sim robot: rendering is disabled (EnvConfig::render = false)")]
    NoRender,
    /// Invalid noise configuration.
    #[error("sim robot: invalid config: {0}")]
    Config(&'static str),
}

impl Error for SimRobotError {
    fn kind(&self) -> ErrorKind {
        match self {
            SimRobotError::Sim(SimError::NeedsReset) => ErrorKind::NotReady,
            SimRobotError::Sim(SimError::NonFiniteAction { .. }) => ErrorKind::InvalidCommand,
            SimRobotError::Sim(_) => ErrorKind::Other,
            SimRobotError::FrameDropped(..) => ErrorKind::FrameDropped,
            SimRobotError::BufferSize { .. } => ErrorKind::InvalidCommand,
            SimRobotError::NoRender => ErrorKind::NotReady,
            SimRobotError::Config(_) => ErrorKind::InvalidCommand,
        }
    }
}

/// The outcome of the latest environment step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StepOutcome {
    /// Dense reward in `[0, 1]`.
    pub reward: f32,
    /// The episode ended by success or failure.
    pub terminated: bool,
    /// The episode hit its step limit.
    pub truncated: bool,
    /// Diagnostics (success, displacement, grasp...).
    pub info: StepInfo,
}

#[derive(Debug)]
struct Shared {
    env: SimEnv,
    obs: Observation,
    last: Option<StepOutcome>,
    queue: VecDeque<Action>,
    gripper: f32,
    prev_opening: f64,
    moving: bool,
    steps: u64,
    rng: ChaCha8Rng,
    cfg: SimRobotConfig,
    joint_noise: Option<Normal<f32>>,
    pos_noise: Option<Normal<f32>>,
}

impl Shared {
    fn step(&mut self, action: Action) -> Result<(), SimRobotError> {
        let step = self.env.step(&action)?;
        self.obs = step.obs;
        self.last = Some(StepOutcome {
            reward: step.reward,
            terminated: step.terminated,
            truncated: step.truncated,
            info: step.info,
        });
        let opening = self.env.state().opening;
        self.moving = (opening - self.prev_opening).abs() > 1e-6;
        self.prev_opening = opening;
        self.steps += 1;
        Ok(())
    }
}

/// The simulator as a robot. Cheap to clone (handles share one environment).
#[derive(Debug, Clone)]
pub struct SimRobot {
    shared: Arc<Mutex<Shared>>,
}

fn noise(std: f32, what: &'static str) -> Result<Option<Normal<f32>>, SimRobotError> {
    if std == 0.0 {
        return Ok(None);
    }
    if !(std.is_finite() && std > 0.0) {
        return Err(SimRobotError::Config(what));
    }
    Normal::new(0.0, std)
        .map(Some)
        .map_err(|_| SimRobotError::Config(what))
}

impl SimRobot {
    /// Wraps `env` and starts an episode from `episode_seed`.
    ///
    /// # Errors
    /// [`SimRobotError::Config`] for negative / non-finite noise or a drop probability outside
    /// `[0, 1]`; the environment's reset errors.
    pub fn new(
        mut env: SimEnv,
        cfg: SimRobotConfig,
        episode_seed: u64,
    ) -> Result<Self, SimRobotError> {
        let joint_noise = noise(
            cfg.joint_noise_std,
            "joint_noise_std must be finite and >= 0",
        )?;
        let pos_noise = noise(
            cfg.ee_pos_noise_std,
            "ee_pos_noise_std must be finite and >= 0",
        )?;
        if !(0.0..=1.0).contains(&cfg.frame_drop_prob) {
            return Err(SimRobotError::Config("frame_drop_prob must be in [0, 1]"));
        }
        let obs = env.reset(episode_seed)?;
        let prev_opening = env.state().opening;
        Ok(Self {
            shared: Arc::new(Mutex::new(Shared {
                env,
                obs,
                last: None,
                queue: VecDeque::new(),
                gripper: -1.0,
                prev_opening,
                moving: false,
                steps: 0,
                rng: ChaCha8Rng::seed_from_u64(cfg.seed),
                cfg,
                joint_noise,
                pos_noise,
            })),
        })
    }

    fn lock(&self) -> MutexGuard<'_, Shared> {
        // A panic while holding the lock leaves plain data behind; keep going.
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Starts a new episode (same seed → same episode); clears queued commands. The clock
    /// keeps running.
    ///
    /// # Errors
    /// The environment's reset errors.
    pub fn reset(&self, episode_seed: u64) -> Result<Observation, SimRobotError> {
        let mut s = self.lock();
        s.obs = s.env.reset(episode_seed)?;
        s.queue.clear();
        s.last = None;
        s.gripper = -1.0;
        s.prev_opening = s.env.state().opening;
        s.moving = false;
        Ok(s.obs.clone())
    }

    /// The latest observation, exactly as training saw it (no injected noise or drops): both
    /// views with segmentation, proprioception, target, id map, privileged state.
    pub fn observation(&self) -> Observation {
        self.lock().obs.clone()
    }

    /// The outcome of the latest step (`None` right after a reset).
    pub fn last_step(&self) -> Option<StepOutcome> {
        self.lock().last
    }

    /// Whether the episode is over (the next motion fails until [`reset`](Self::reset)).
    pub fn episode_done(&self) -> bool {
        self.lock().env.needs_reset()
    }

    /// Runs `f` on the environment (ground truth for tests and experts).
    pub fn with_env<R>(&self, f: impl FnOnce(&SimEnv) -> R) -> R {
        f(&self.lock().env)
    }

    /// Steps run so far (all episodes).
    pub fn steps(&self) -> u64 {
        self.lock().steps
    }

    /// The arm.
    pub fn arm(&self) -> SimArm {
        SimArm(self.clone())
    }

    /// The gripper.
    pub fn gripper(&self) -> SimGripper {
        SimGripper(self.clone())
    }

    /// The base camera.
    pub fn base_camera(&self) -> SimCamera {
        SimCamera {
            robot: self.clone(),
            view: SimView::Base,
        }
    }

    /// The wrist camera.
    pub fn wrist_camera(&self) -> SimCamera {
        SimCamera {
            robot: self.clone(),
            view: SimView::Wrist,
        }
    }

    /// Simulated time: 50 ms per step, for [`SafeArm`](crate::SafeArm).
    pub fn clock(&self) -> SimClock {
        SimClock(self.clone())
    }

    /// Safety limits matching the environment: its TCP box and minimum TCP height, a step of
    /// `max_step · √3` (a full action on all three axes passes unclamped) and the matching
    /// speed, watchdog 3 periods, commands at most one period old.
    pub fn envelope_config(&self, strategy: LimitStrategy) -> EnvelopeConfig {
        let s = self.lock();
        let r = &s.env.config().robot;
        let gt = s.env.ground_truth();
        envelope_of(
            [r.workspace_min, r.workspace_max],
            gt.tcp_min_z,
            r.max_step,
            strategy,
        )
    }

    /// The environment's action scale: metres per unit action.
    pub fn max_step_m(&self) -> f32 {
        self.lock().env.config().robot.max_step as f32
    }

    fn now_us(&self) -> u64 {
        self.lock().steps * STEP_US
    }
}

/// The envelope of the training scene's robot, for hardware driven by a policy trained in
/// it: the same workspace box, table clearance, step and speed limits as
/// [`SimRobot::envelope_config`], from the config alone (no simulator instance).
pub fn training_envelope(setup: &docir_sim::RobotSetup, strategy: LimitStrategy) -> EnvelopeConfig {
    envelope_of(setup.workspace, setup.tcp_min[2], setup.max_step, strategy)
}

fn envelope_of(
    workspace: [[f64; 3]; 2],
    tcp_min_z: f64,
    max_step: f64,
    strategy: LimitStrategy,
) -> EnvelopeConfig {
    let step = (max_step * 3f64.sqrt()) as f32 * (1.0 + 1e-4);
    EnvelopeConfig {
        workspace: Workspace {
            min: workspace[0].map(|v| v as f32),
            max: workspace[1].map(|v| v as f32),
        },
        table_clearance_m: (tcp_min_z as f32).max(workspace[0][2] as f32),
        max_step_m: step,
        max_speed_mps: step / (STEP_US as f32 * 1e-6),
        control_period_us: STEP_US,
        watchdog_us: 3 * STEP_US,
        max_command_age_us: STEP_US,
        strategy,
        ..EnvelopeConfig::default()
    }
}

/// Builds the policy's proprioception from what the traits report, so a deployment loop
/// yields the same [`Proprio`] on hardware as the simulator does in training.
pub fn proprio_from(arm: &ArmState, gripper: &GripperState, prev_action: [f32; 4]) -> Proprio {
    Proprio {
        q: arm.q,
        qd: arm.qd,
        ee_pos: arm.ee_pos,
        ee_quat: arm.ee_quat,
        prev_action,
        grasped: gripper.grasped,
    }
}

/// The simulated time base (50 ms per step).
#[derive(Debug, Clone)]
pub struct SimClock(SimRobot);

impl Clock for SimClock {
    fn now_us(&mut self) -> u64 {
        self.0.now_us()
    }
}

/// The sim arm handle.
#[derive(Debug, Clone)]
pub struct SimArm(SimRobot);

impl ErrorType for SimArm {
    type Error = SimRobotError;
}

impl Arm for SimArm {
    fn state(&mut self) -> Result<ArmState, SimRobotError> {
        let mut g = self.0.lock();
        let s = &mut *g;
        let p = s.obs.proprio;
        let mut q = p.q;
        let mut ee = p.ee_pos;
        if let Some(n) = s.joint_noise {
            for v in &mut q {
                *v += n.sample(&mut s.rng);
            }
        }
        if let Some(n) = s.pos_noise {
            for v in &mut ee {
                *v += n.sample(&mut s.rng);
            }
        }
        Ok(ArmState {
            q,
            qd: p.qd,
            ee_pos: ee,
            ee_quat: p.ee_quat,
            target_pos: None,
            stamp_us: s.steps * STEP_US,
        })
    }

    /// Queues `cmd.delta / max_step` as the action (with the current gripper command) and runs
    /// one step with the action that is due.
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), SimRobotError> {
        let mut g = self.0.lock();
        let s = &mut *g;
        let scale = s.env.config().robot.max_step as f32;
        let action = Action {
            delta: cmd.delta.map(|d| d / scale),
            gripper: s.gripper,
        };
        // Checked before queueing, so a bad command fails now and not k steps later.
        action.sanitised()?;
        if s.env.needs_reset() {
            return Err(SimError::NeedsReset.into());
        }
        s.queue.push_back(action);
        let due = if s.queue.len() > s.cfg.latency_steps {
            s.queue.pop_front().unwrap_or_default()
        } else {
            Action {
                delta: [0.0; 3],
                gripper: s.queue.front().map_or(s.gripper, |a| a.gripper),
            }
        };
        s.step(due)
    }

    /// Drops queued commands and runs one step without motion.
    fn hold(&mut self) -> Result<(), SimRobotError> {
        let mut g = self.0.lock();
        g.queue.clear();
        if g.env.needs_reset() {
            // The episode is over and nothing moves: holding is already true, and stepping
            // an ended episode is an error.
            return Ok(());
        }
        let gripper = g.gripper;
        g.step(Action {
            delta: [0.0; 3],
            gripper,
        })
    }
}

/// The sim gripper handle.
#[derive(Debug, Clone)]
pub struct SimGripper(SimRobot);

impl ErrorType for SimGripper {
    type Error = SimRobotError;
}

impl Gripper for SimGripper {
    fn activate(&mut self) -> Result<(), SimRobotError> {
        Ok(())
    }

    /// Stores the binary action (`position > 0.5` closes); the next arm step applies it.
    fn command(&mut self, cmd: &GripperCommand) -> Result<(), SimRobotError> {
        if !cmd.is_valid() {
            return Err(SimError::NonFiniteAction {
                index: 3,
                value: cmd.position,
            }
            .into());
        }
        self.0.lock().gripper = cmd.as_action();
        Ok(())
    }

    fn state(&mut self) -> Result<GripperState, SimRobotError> {
        let s = self.0.lock();
        let gt = s.env.ground_truth();
        let opening = s.env.state().opening;
        let position = if gt.max_opening > 0.0 {
            (1.0 - opening / gt.max_opening).clamp(0.0, 1.0) as f32
        } else {
            0.0
        };
        Ok(GripperState {
            position,
            opening_m: opening as f32,
            grasped: s.obs.proprio.grasped,
            moving: s.moving,
            ready: true,
            fault: 0,
            stamp_us: s.steps * STEP_US,
        })
    }
}

/// Which camera a [`SimCamera`] reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimView {
    /// The base camera.
    Base,
    /// The wrist camera.
    Wrist,
}

impl SimView {
    fn name(self) -> &'static str {
        match self {
            SimView::Base => "base",
            SimView::Wrist => "wrist",
        }
    }
}

/// A sim camera handle: the latest rendered frame of one view.
#[derive(Debug, Clone)]
pub struct SimCamera {
    robot: SimRobot,
    view: SimView,
}

impl SimCamera {
    /// Which view.
    pub fn view(&self) -> SimView {
        self.view
    }

    /// Copies the latest segmentation ids of this view (`u16`, row-major) into `ids`; the
    /// matching `IdMap` is in [`SimRobot::observation`]. Never dropped.
    ///
    /// # Errors
    /// [`SimRobotError::BufferSize`], [`SimRobotError::NoRender`].
    pub fn segmentation_into(&mut self, ids: &mut [u16]) -> Result<(), SimRobotError> {
        let s = self.robot.lock();
        let v = match self.view {
            SimView::Base => &s.obs.base,
            SimView::Wrist => &s.obs.wrist,
        };
        if v.seg.is_empty() {
            return Err(SimRobotError::NoRender);
        }
        if ids.len() != v.seg.len() {
            return Err(SimRobotError::BufferSize {
                view: self.view.name(),
                expected: v.seg.len(),
                got: ids.len(),
            });
        }
        ids.copy_from_slice(&v.seg);
        Ok(())
    }
}

impl ErrorType for SimCamera {
    type Error = SimRobotError;
}

impl Camera for SimCamera {
    fn resolution(&mut self) -> Result<(u32, u32), SimRobotError> {
        let s = self.robot.lock();
        let c = s.env.config();
        Ok((c.width as u32, c.height as u32))
    }

    fn capture_into(&mut self, rgb: &mut [u8]) -> Result<FrameInfo, SimRobotError> {
        let mut g = self.robot.lock();
        let s = &mut *g;
        let (w, h) = (s.env.config().width as u32, s.env.config().height as u32);
        let expected = rgb_len(w, h);
        if rgb.len() != expected {
            return Err(SimRobotError::BufferSize {
                view: self.view.name(),
                expected,
                got: rgb.len(),
            });
        }
        let p = s.cfg.frame_drop_prob;
        if p > 0.0 && s.rng.random_bool(p) {
            return Err(SimRobotError::FrameDropped(self.view.name(), s.steps));
        }
        let v = match self.view {
            SimView::Base => &s.obs.base,
            SimView::Wrist => &s.obs.wrist,
        };
        if v.rgb.is_empty() {
            return Err(SimRobotError::NoRender);
        }
        if v.rgb.len() != expected {
            return Err(SimRobotError::BufferSize {
                view: self.view.name(),
                expected: v.rgb.len(),
                got: expected,
            });
        }
        rgb.copy_from_slice(&v.rgb);
        Ok(FrameInfo {
            width: w,
            height: h,
            stamp_us: s.steps * STEP_US,
            seq: s.steps,
        })
    }
}

const _: () = assert!(ARM_DOF == 7, "docir-sim's Panda has 7 joints");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_noise_configs_are_refused() {
        assert!(matches!(noise(-1.0, "x"), Err(SimRobotError::Config(_))));
        assert!(matches!(
            noise(f32::NAN, "x"),
            Err(SimRobotError::Config(_))
        ));
        assert!(noise(0.0, "x").unwrap().is_none());
        assert_eq!(
            SimRobotError::Sim(SimError::NeedsReset).kind(),
            ErrorKind::NotReady
        );
    }

    #[test]
    fn holding_after_the_episode_ended_moves_nothing_and_is_not_an_error() {
        let cfg = docir_sim::EnvConfig {
            max_steps: 2,
            ..docir_sim::EnvConfig::default()
        };
        let robot = SimRobot::new(
            docir_sim::SimEnv::new(cfg).unwrap(),
            SimRobotConfig::default(),
            0,
        )
        .unwrap();
        robot.reset(0).unwrap();
        let mut arm = robot.arm();
        let cmd = EeDeltaCommand {
            delta: [0.01, 0.0, 0.0],
            stamp_us: 0,
        };
        arm.command_ee_delta(&cmd).unwrap();
        arm.command_ee_delta(&cmd).unwrap();
        let before = arm.state().unwrap();
        // The episode has ended: a further command is an error, a hold is not.
        assert!(arm.command_ee_delta(&cmd).is_err());
        arm.hold().unwrap();
        assert_eq!(arm.state().unwrap().ee_pos, before.ee_pos);
    }

    #[test]
    fn the_training_envelope_is_the_simulated_robots() {
        let cfg = docir_sim::EnvConfig::default();
        let setup = docir_sim::RobotSetup::new(&cfg).unwrap();
        let robot = SimRobot::new(
            docir_sim::SimEnv::new(cfg).unwrap(),
            SimRobotConfig::default(),
            0,
        )
        .unwrap();
        for strategy in [LimitStrategy::ClampWithWarn, LimitStrategy::Error] {
            assert_eq!(
                training_envelope(&setup, strategy),
                robot.envelope_config(strategy)
            );
        }
        assert_eq!(
            robot.reset(0).unwrap().proprio.ee_pos,
            setup.home_position()
        );
    }
}
