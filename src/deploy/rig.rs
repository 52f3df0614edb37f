//! The hardware one loop drives, behind the safety envelope: wiring, sessions, checks, going home,
//! recovering, stopping.

use super::controller::Controller;
use super::controller::StepTiming;
use super::episode::pace;
use super::error::DeployError;
use super::error::{arm_error, camera_error, gripper_error};
use super::log::fill_verdict;
use super::log::LogLine;
use super::log::RunLog;
use super::perception::Perception;
use super::perception::Segmented;
use core::sync::atomic::AtomicBool;
use core::sync::atomic::Ordering;
use core::time::Duration;
use docir_robot::Arm;
use docir_robot::ArmState;
use docir_robot::Camera;
use docir_robot::Clock;
use docir_robot::Decision;
use docir_robot::EeDeltaCommand;
use docir_robot::Gripper;
use docir_robot::GripperCommand;
use docir_robot::GripperState;
use docir_robot::SafeArm;
use docir_robot::SafeArmError;
use docir_robot::SafetyError;
use docir_robot::Violation;
use docir_sim::Action;
use docir_sim::Observation;
use docir_sim::View;
use std::sync::Arc;
use std::time::Instant;

/// The hardware (or simulated hardware) one loop drives.
#[derive(Debug)]
pub struct Rig<A, C, G, B, W> {
    /// The arm, behind the safety envelope: the only way commands reach it.
    pub arm: SafeArm<A, C>,
    /// The gripper.
    pub gripper: G,
    /// The base camera.
    pub base: B,
    /// The wrist camera.
    pub wrist: W,
    /// Metres per unit of policy action (the training config's `max_step`).
    pub max_step_m: f32,
    /// Wall-clock control period on hardware (50 ms at 20 Hz): each step starts one period
    /// after the previous one. `None` for a simulated robot, whose time advances per command.
    pub period: Option<Duration>,
    /// Where every step is logged (JSONL), if anywhere.
    pub log: Option<RunLog>,
    /// True while a motion session runs: a signal handler reads it to choose between ending
    /// the session at the next period (motion) and exiting at once (nothing moves).
    pub in_motion: Arc<AtomicBool>,
    /// Consecutive steps held because the arm was measured just outside the envelope.
    pub(super) edge_holds: usize,
}

/// How far outside the envelope's tolerance band a measured TCP may be and the loop still
/// holds and goes on (a tracking overshoot at the box edge, sensor noise), metres. Farther out
/// ends the episode.
pub const EDGE_HOLD_M: f32 = 0.02;

/// Consecutive steps the loop holds at the edge before it ends the episode (1 s at 20 Hz):
/// an arm that stays outside is not coming back by itself.
pub const MAX_EDGE_HOLDS: usize = 20;

/// Consecutive periods without a usable frame (dropped, or stale on arrival) the loop holds
/// through before it ends the episode (150 ms at 20 Hz: the HTTP camera's frame-age limit).
pub const MAX_DROPPED_FRAMES: usize = 3;

/// What [`Rig::check`] found, before anything moves.
#[derive(Debug, Clone, PartialEq)]
pub struct RigCheck {
    /// The arm's measured TCP position, m.
    pub ee_pos: [f32; 3],
    /// Whether that position lies in the envelope's box (above the table clearance).
    pub inside_envelope: bool,
    /// The gripper's state.
    pub gripper: GripperState,
    /// Per view (base, wrist): frame size and the object indices the segmentation shows.
    pub views: [((usize, usize), Vec<usize>); 2],
    /// Whether the target (if one was named) is seen in either view.
    pub target_seen: Option<bool>,
}

/// What one step saw and did, for the strips and the run log.
#[derive(Debug, Clone)]
pub struct StepRecord {
    /// The observation the policy saw (learned or true masks).
    pub obs: Observation,
    /// The command sent.
    pub action: Action,
    /// Its timing.
    pub timing: StepTiming,
    /// Its line of the run log (envelope verdict, measured and commanded TCP...).
    pub log: LogLine,
}

/// One finished episode.
#[derive(Debug, Clone)]
pub struct EpisodeReport {
    /// The episode's seed.
    pub seed: u64,
    /// The target's class name.
    pub target: String,
    /// Steps taken.
    pub steps: usize,
    /// The outcome (a fault counts as failure and is named in `fault`).
    pub success: bool,
    /// Why it ended early, if it did (fault or task failure).
    pub fault: Option<String>,
    /// The fault was a device's lost link ([`DeployError::is_link_lost`]): no later episode
    /// can run, and the session must end as failed.
    pub link_lost: bool,
    /// Per-step timings.
    pub timings: Vec<StepTiming>,
    /// Per-step records, when asked for.
    pub records: Vec<StepRecord>,
}

/// The rig of a simulated robot: its arm behind its own envelope, its gripper and cameras.
pub type SimRig = Rig<
    docir_robot::sim::SimArm,
    docir_robot::sim::SimClock,
    docir_robot::sim::SimGripper,
    docir_robot::sim::SimCamera,
    docir_robot::sim::SimCamera,
>;

impl SimRig {
    /// Wires `robot` into a rig, the envelope from its scene with `strategy`; no pacing
    /// (simulated time advances per command).
    ///
    /// # Errors
    /// An envelope configuration the scene makes invalid.
    pub fn simulated(
        robot: &docir_robot::sim::SimRobot,
        strategy: docir_robot::LimitStrategy,
    ) -> Result<Self, docir_robot::SafetyError> {
        let envelope = docir_robot::SafetyEnvelope::new(robot.envelope_config(strategy))?;
        Ok(Rig::new(
            SafeArm::new(robot.arm(), envelope, robot.clock()),
            robot.gripper(),
            robot.base_camera(),
            robot.wrist_camera(),
            robot.max_step_m(),
            None,
        ))
    }
}

impl<A, C, G, B, W> Rig<A, C, G, B, W> {
    /// A rig with no run log, nothing in motion.
    pub fn new(
        arm: SafeArm<A, C>,
        gripper: G,
        base: B,
        wrist: W,
        max_step_m: f32,
        period: Option<Duration>,
    ) -> Self {
        Self {
            arm,
            gripper,
            base,
            wrist,
            max_step_m,
            period,
            log: None,
            in_motion: Arc::new(AtomicBool::new(false)),
            edge_holds: 0,
        }
    }
}

/// What commanding one action did.
#[derive(Debug, Clone, Copy)]
pub(super) struct Commanded {
    pub(super) decision: Option<Decision>,
    pub(super) gripper: Option<f32>,
    /// The envelope refused the observation (stale, or the arm just outside the box): the
    /// arm held, nothing else was sent.
    pub(super) held: bool,
}

impl<A, C, G, B, W> Rig<A, C, G, B, W>
where
    A: Arm,
    C: Clock,
    G: Gripper,
    B: Camera,
    W: Camera,
{
    pub(super) fn capture(&mut self) -> Result<[View; 2], DeployError> {
        Ok(self.capture_frames()?.map(|frame| View {
            width: frame.info.width as usize,
            height: frame.info.height as usize,
            rgb: frame.rgb,
            seg: Vec::new(),
        }))
    }

    /// Both frames, each checked to be `expected` (the policy's `(width, height)`).
    pub(super) fn capture_sized(
        &mut self,
        expected: (usize, usize),
    ) -> Result<[View; 2], DeployError> {
        let views = self.capture()?;
        for (view, name) in views.iter().zip(["base", "wrist"]) {
            if (view.width, view.height) != expected {
                return Err(DeployError::FrameSize {
                    view: name,
                    got: (view.width, view.height),
                    expected,
                });
            }
        }
        Ok(views)
    }

    pub(super) fn states(&mut self) -> Result<(ArmState, GripperState), DeployError> {
        let arm = self.arm.state().map_err(arm_error)?;
        let gripper = self.gripper.state().map_err(gripper_error)?;
        Ok((arm, gripper))
    }

    pub(super) fn log(&mut self, line: LogLine) -> Result<(), DeployError> {
        match self.log.as_mut() {
            Some(l) => l.write(line),
            None => Ok(()),
        }
    }

    /// Commands `action`, computed from frames captured at `captured_us` (the envelope's
    /// clock) while the arm was in `state`. A non-finite action is refused whole; an
    /// observation the envelope would refuse whatever the displacement (stale, arm outside,
    /// target too far ahead) holds the arm and commands nothing else; only then does the
    /// gripper act, before the arm (a simulated arm steps time on its command, and both
    /// halves belong to one period).
    pub(super) fn command(
        &mut self,
        action: &Action,
        state: &ArmState,
        captured_us: u64,
    ) -> Result<Commanded, DeployError> {
        let a = action.to_array();
        if !a.iter().all(|v| v.is_finite()) {
            let _ = self.arm.hold();
            return Err(DeployError::InvalidAction(a));
        }
        let cmd = EeDeltaCommand::from_action(action.delta, self.max_step_m, captured_us);
        let now = self.arm.now_us();
        if let Some(v) = self.arm.envelope().would_refuse(&cmd, state, now) {
            self.arm.hold().map_err(arm_error)?;
            if self.holds_on(v) {
                return Ok(Commanded {
                    decision: Some(Decision::Refuse(v)),
                    gripper: None,
                    held: true,
                });
            }
            return Err(arm_error(SafeArmError::<A::Error>::Safety(
                SafetyError::Refused(v),
            )));
        }
        let g = GripperCommand::from_action(action.gripper);
        self.gripper.command(&g).map_err(gripper_error)?;
        let sent = self.arm.command_ee_delta(&cmd);
        let decision = self.arm.last_decision();
        match sent {
            Ok(()) => {
                self.edge_holds = 0;
                Ok(Commanded {
                    decision,
                    gripper: Some(g.as_action()),
                    held: false,
                })
            }
            // Perception took too long between the check and the send, or the arm's fresh
            // state (read again by the envelope) lies just outside: hold, go on.
            // (The envelope has told the arm to hold already.)
            Err(SafeArmError::Safety(SafetyError::Refused(v))) if self.holds_on(v) => {
                Ok(Commanded {
                    decision,
                    gripper: Some(g.as_action()),
                    held: true,
                })
            }
            Err(e) => Err(arm_error(e)),
        }
    }

    /// Whether a refusal holds the arm for this step and the loop goes on: a stale
    /// observation, or the arm measured at most [`EDGE_HOLD_M`] outside the envelope for at
    /// most [`MAX_EDGE_HOLDS`] steps in a row. Anything else ends the episode.
    fn holds_on(&mut self, v: Violation) -> bool {
        match v {
            Violation::Stale { .. } => true,
            Violation::ArmOutside { position } => {
                self.edge_holds += 1;
                self.arm.envelope().outside_by_m(&position) <= EDGE_HOLD_M
                    && self.edge_holds <= MAX_EDGE_HOLDS
            }
            _ => false,
        }
    }

    /// Runs `f` inside a motion session: motion control starts before it and always stops
    /// after it, whatever `f` returned (a real controller records a communication violation
    /// for a session left open).
    ///
    /// # Errors
    /// `f`'s error, or the arm's if starting or stopping failed.
    pub fn session<T>(
        &mut self,
        f: impl FnOnce(&mut Self) -> Result<T, DeployError>,
    ) -> Result<T, DeployError> {
        self.arm.start_motion().map_err(arm_error)?;
        self.in_motion.store(true, Ordering::SeqCst);
        let result = f(self);
        let stopped = self.arm.stop_motion().map_err(arm_error);
        self.in_motion.store(false, Ordering::SeqCst);
        let value = result?;
        stopped?;
        Ok(value)
    }

    /// Reads everything once and moves nothing (motion control is not even started): arm
    /// and gripper state, one frame per camera (checked against the policy's frame size) and
    /// its segmentation. `--dry-run` on hardware is exactly this.
    ///
    /// # Errors
    /// Driver, camera and segmenter errors; [`DeployError::FrameSize`]; an unknown target.
    pub fn check(
        &mut self,
        perception: &mut dyn Perception,
        controller: &Controller,
        target: Option<&str>,
    ) -> Result<RigCheck, DeployError> {
        let (arm, gripper) = self.states()?;
        let mut dropped = 0;
        let [base, wrist] = loop {
            match self.capture_sized(controller.frame_size()) {
                Err(e) if e.is_dropped_frame() && dropped + 1 < MAX_DROPPED_FRAMES => {
                    dropped += 1;
                }
                other => break other?,
            }
        };
        let segs = perception.segment([&base, &wrist])?;
        let visible = |s: &Segmented| -> Vec<usize> {
            let objects = s.id_map.objects();
            (0..objects.len())
                .filter(|&i| s.seg.contains(&objects[i]))
                .collect()
        };
        let views = [
            ((base.width, base.height), visible(&segs[0])),
            ((wrist.width, wrist.height), visible(&segs[1])),
        ];
        let target_seen = match target {
            Some(t) => {
                let i = perception.target_index(t)?;
                Some(views.iter().any(|(_, v)| v.contains(&i)))
            }
            None => None,
        };
        Ok(RigCheck {
            ee_pos: arm.ee_pos,
            inside_envelope: self.arm.envelope().effective_box().contains(&arm.ee_pos),
            gripper,
            views,
            target_seen,
        })
    }

    /// Moves the TCP to `home` (metres, robot base frame) in envelope-sized steps, paced by
    /// [`Rig::period`], in a motion session of its own started once the gripper is open. Used
    /// between real episodes, to bring the arm back to the pose training episodes start
    /// from; stops safely on any fault.
    ///
    /// # Errors
    /// Arm and gripper errors; [`DeployError::Interrupted`]; [`DeployError::Scene`] when
    /// `home` is not reached within `max_steps` commands (e.g. it lies outside the envelope).
    /// Every command is logged (event `move`).
    pub fn go_home(
        &mut self,
        home: [f32; 3],
        tolerance_m: f32,
        max_steps: usize,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<usize, DeployError> {
        // The gripper opens before motion control starts.
        self.gripper.open().map_err(gripper_error)?;
        self.session(|rig| rig.move_to(home, tolerance_m, max_steps, interrupted, &mut |_| Ok(())))
    }

    /// Moves the TCP to `goal` in envelope-sized steps paced by [`Rig::period`] (a motion
    /// session must run), calling `each_period` after every command. Returns the commands
    /// it took.
    pub(crate) fn move_to(
        &mut self,
        goal: [f32; 3],
        tolerance_m: f32,
        max_steps: usize,
        interrupted: &dyn Fn() -> bool,
        each_period: &mut dyn FnMut(&mut Self) -> Result<(), DeployError>,
    ) -> Result<usize, DeployError> {
        let mut next_start = Instant::now();
        for n in 0..=max_steps {
            let (arm, _) = self.states()?;
            let norm = |d: &[f32; 3]| d.iter().map(|v| v * v).sum::<f32>().sqrt();
            if norm(&[0, 1, 2].map(|i| goal[i] - arm.ee_pos[i])) <= tolerance_m {
                return Ok(n);
            }
            if n == max_steps {
                break;
            }
            if interrupted() {
                return Err(DeployError::Interrupted);
            }
            if let Some(p) = self.period {
                pace(&mut next_start, p);
            }
            // Steps move the controller's target (the anchor), so they are measured from it:
            // measured from the lagging arm they would overshoot and circle the goal.
            let a = arm.anchor();
            let d = [0, 1, 2].map(|i| goal[i] - a[i]);
            let dist = norm(&d);
            // One envelope-sized step along the way (the envelope would clamp a longer one);
            // once the target is there, zero steps while the arm settles.
            let step = self.max_step_m.min(dist);
            let delta = if dist > 0.0 {
                d.map(|v| v / dist * step / self.max_step_m)
            } else {
                [0.0; 3]
            };
            let now = self.arm.now_us();
            let cmd = EeDeltaCommand::from_action(delta, self.max_step_m, now);
            self.arm.command_ee_delta(&cmd).map_err(arm_error)?;
            let mut line = LogLine::new("move", 0, n);
            line.tcp_m = Some(arm.ee_pos);
            line.target_m = arm.target_pos;
            fill_verdict(&mut line, self.arm.last_decision());
            self.log(line)?;
            each_period(self)?;
        }
        Err(DeployError::Scene(format!(
            "({:.3}, {:.3}, {:.3}) not reached within {max_steps} steps",
            goal[0], goal[1], goal[2]
        )))
    }

    /// The arm's state now.
    ///
    /// # Errors
    /// [`DeployError::Arm`].
    pub fn arm_state(&mut self) -> Result<ArmState, DeployError> {
        self.arm.state().map_err(arm_error)
    }

    /// One frame from each camera, at the cameras' own size.
    ///
    /// # Errors
    /// [`DeployError::Camera`].
    pub fn capture_frames(&mut self) -> Result<[docir_robot::Frame; 2], DeployError> {
        let base = self.base.capture().map_err(camera_error("base"))?;
        let wrist = self.wrist.capture().map_err(camera_error("wrist"))?;
        Ok([base, wrist])
    }

    /// Brings an arm that is outside the envelope back into it, slowly
    /// ([`SafeArm::recovery_step`], `recovery_speed_mps`), in a motion session of its own.
    /// Only when a person asked for it. Returns the periods it took.
    ///
    /// # Errors
    /// Arm errors, a refused recovery step, [`DeployError::Interrupted`], or
    /// [`DeployError::Scene`] when the box is not reached within `max_steps`.
    pub fn recover_into_envelope(
        &mut self,
        max_steps: usize,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<usize, DeployError> {
        self.session(|rig| {
            let mut next_start = Instant::now();
            for n in 0..max_steps {
                if interrupted() {
                    return Err(DeployError::Interrupted);
                }
                if let Some(p) = rig.period {
                    pace(&mut next_start, p);
                }
                let inside = rig.arm.recovery_step().map_err(arm_error)?;
                let (arm, _) = rig.states()?;
                let mut line = LogLine::new("recovery", 0, n);
                line.tcp_m = Some(arm.ee_pos);
                line.target_m = arm.target_pos;
                rig.log(line)?;
                if inside {
                    return Ok(n);
                }
            }
            Err(DeployError::Scene(format!(
                "the envelope was not reached within {max_steps} recovery steps"
            )))
        })
    }

    /// Stops safely: the arm holds its position, the gripper stays as it is. Errors here are
    /// reported but cannot be acted on further.
    pub fn safe_stop(&mut self) -> Option<String> {
        self.arm.hold().err().map(|e| format!("hold failed: {e}"))
    }
}
