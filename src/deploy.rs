//! The deployment loop, the same on a simulated robot and on hardware:
//! camera frames → segmenter → `docir-mask` → policy → safety envelope → `Arm` / `Gripper`.
//!
//! Everything here is generic over the `docir-robot` traits; what differs between a
//! simulated "real" robot and a real one is only the [`Scene`] (how an episode starts and
//! how it is scored: the simulator's ground truth, or an operator) and which [`Perception`]
//! turns RGB into segmentation ids (the learned segmenter, or the simulator's true masks).

use core::time::Duration;
use std::path::Path;
use std::time::Instant;

use docir_mask::IdMap;
use docir_policy::{ActorCritic, ObsEncoder, PolicyError};
use docir_robot::{
    Arm, ArmState, Camera, Clock, EeDeltaCommand, Error as _, ErrorKind, Gripper, GripperCommand,
    GripperState, SafeArm,
};
use docir_segment::{SegmentError, Segmenter};
use docir_sim::{Action, Observation, Proprio, View};

/// What can stop a step of the deployment loop.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DeployError {
    /// A camera gave no frame (dropped, timed out, disconnected).
    #[error("{view} camera: {kind}")]
    Camera {
        /// `base` or `wrist`.
        view: &'static str,
        /// What went wrong.
        kind: ErrorKind,
    },
    /// A frame of another size than the policy was trained on.
    #[error("{view} camera gives {got:?} frames, the policy expects {expected:?}")]
    FrameSize {
        /// `base` or `wrist`.
        view: &'static str,
        /// Width and height received.
        got: (usize, usize),
        /// Width and height expected.
        expected: (usize, usize),
    },
    /// The arm driver (or the safety envelope in front of it) refused or failed.
    #[error("arm: {message}")]
    Arm {
        /// The error kind.
        kind: ErrorKind,
        /// The driver's message.
        message: String,
    },
    /// The gripper driver failed.
    #[error("gripper: {kind}")]
    Gripper {
        /// The error kind.
        kind: ErrorKind,
    },
    /// The target is in neither view's segmentation.
    #[error("the segmentation shows no `{target}` in either view")]
    TargetNotSeen {
        /// The target's class name.
        target: String,
    },
    /// The target name is not a class the perception knows.
    #[error("`{target}` is not an object class of the segmenter (known: {known})")]
    UnknownTarget {
        /// The target's name.
        target: String,
        /// The known object classes.
        known: String,
    },
    /// The user interrupted (Ctrl-C).
    #[error("interrupted")]
    Interrupted,
    /// The segmenter failed.
    #[error(transparent)]
    Segment(#[from] SegmentError),
    /// The policy failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The scene (simulator or operator) failed.
    #[error("scene: {0}")]
    Scene(String),
}

/// One view's segmentation in the form `docir-mask` consumes.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmented {
    /// Ids, one per pixel, row-major.
    pub seg: Vec<u16>,
    /// What the ids are.
    pub id_map: IdMap,
}

/// Turns the two views' RGB into segmentation ids.
pub trait Perception {
    /// Segments `[base, wrist]`.
    ///
    /// # Errors
    /// Whatever the segmenter can get wrong.
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError>;

    /// The object index (into the returned id map's objects) of the object class `target`.
    ///
    /// # Errors
    /// [`DeployError::UnknownTarget`].
    fn target_index(&self, target: &str) -> Result<usize, DeployError>;
}

/// Masks from trained [`Segmenter`]s: one per camera (their views differ too much for one
/// model of deployable size), or one shared by both views, batched.
#[derive(Debug)]
pub struct LearnedMasks {
    base: Segmenter,
    wrist: Option<Segmenter>,
    parallel: bool,
}

impl LearnedMasks {
    /// One segmenter for both views.
    pub fn shared(segmenter: Segmenter) -> Self {
        Self {
            base: segmenter,
            wrist: None,
            parallel: true,
        }
    }

    /// A segmenter per view. Their class lists must agree (the target is named once).
    pub fn per_view(base: Segmenter, wrist: Segmenter) -> Self {
        Self {
            base,
            wrist: Some(wrist),
            parallel: true,
        }
    }

    /// Loads `dir/base` and `dir/wrist` if both exist, else one checkpoint in `dir`.
    ///
    /// # Errors
    /// As [`Segmenter::load`].
    pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Self, DeployError> {
        let (b, w) = (dir.join("base"), dir.join("wrist"));
        if b.is_dir() && w.is_dir() {
            Ok(Self::per_view(
                Segmenter::load(&b, device)?,
                Segmenter::load(&w, device)?,
            ))
        } else {
            Ok(Self::shared(Segmenter::load(dir, device)?))
        }
    }

    /// With a segmenter per view, run the two on two threads (default) or one after the
    /// other. The two small models each leave most of a core idle in their many small
    /// kernels; side by side they take little more than one of them.
    pub fn set_parallel(&mut self, parallel: bool) {
        self.parallel = parallel;
    }

    /// The base view's segmenter (its class list names targets).
    pub fn segmenter(&self) -> &Segmenter {
        &self.base
    }

    /// The object class names, in object-index order.
    pub fn object_classes(&self) -> Vec<String> {
        self.base
            .classes()
            .class
            .iter()
            .filter(|c| c.kind == docir_segment::ClassKind::Object)
            .map(|c| c.name.clone())
            .collect()
    }
}

/// The object class `name` stands for among `classes`: the class itself, or the one class
/// ending in `_name` (a colour: `red` → `cube_red`), cubes first since Pick targets cubes.
///
/// # Errors
/// [`DeployError::UnknownTarget`] listing the classes when nothing or several match.
pub fn resolve_target(classes: &[String], name: &str) -> Result<String, DeployError> {
    let name = name.trim().to_ascii_lowercase();
    if let Some(c) = classes.iter().find(|c| **c == name) {
        return Ok(c.clone());
    }
    let suffix = format!("_{name}");
    let matches: Vec<&String> = classes.iter().filter(|c| c.ends_with(&suffix)).collect();
    let cubes: Vec<&String> = matches
        .iter()
        .copied()
        .filter(|c| c.starts_with("cube_"))
        .collect();
    match (cubes.as_slice(), matches.as_slice()) {
        ([one], _) | ([], [one]) => Ok((*one).clone()),
        _ => Err(DeployError::UnknownTarget {
            target: name,
            known: classes.join(", "),
        }),
    }
}

fn segmented(s: docir_segment::Segmentation) -> Segmented {
    Segmented {
        seg: s.ids,
        id_map: s.id_map,
    }
}

impl Perception for LearnedMasks {
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError> {
        let [b, w] = views;
        match &self.wrist {
            Some(wrist) if self.parallel => {
                let base = &self.base;
                let (sb, sw) = std::thread::scope(|s| {
                    let h = s.spawn(|| wrist.segment(&w.rgb, w.width, w.height));
                    (base.segment(&b.rgb, b.width, b.height), h.join())
                });
                let sw = sw.map_err(|_| {
                    DeployError::Scene("the wrist segmentation thread panicked".into())
                })?;
                Ok([segmented(sb?), segmented(sw?)])
            }
            Some(wrist) => Ok([
                segmented(self.base.segment(&b.rgb, b.width, b.height)?),
                segmented(wrist.segment(&w.rgb, w.width, w.height)?),
            ]),
            None => {
                let frames = [
                    (b.rgb.as_slice(), b.width, b.height),
                    (w.rgb.as_slice(), w.width, w.height),
                ];
                let mut out = self.base.segment_batch(&frames)?.into_iter().map(segmented);
                match (out.next(), out.next()) {
                    (Some(x), Some(y)) => Ok([x, y]),
                    _ => Err(DeployError::Scene(
                        "segmenter returned too few frames".into(),
                    )),
                }
            }
        }
    }

    fn target_index(&self, target: &str) -> Result<usize, DeployError> {
        let classes = self.base.classes();
        classes
            .object_index(target)
            .ok_or_else(|| DeployError::UnknownTarget {
                target: target.to_string(),
                known: classes
                    .class
                    .iter()
                    .filter(|c| c.kind == docir_segment::ClassKind::Object)
                    .map(|c| c.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }
}

/// How an episode starts and how it is scored.
pub trait Scene {
    /// Sets up episode `seed` and returns the target's object class name (e.g. `cube_red`).
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn reset(&mut self, seed: u64) -> Result<String, DeployError>;

    /// The outcome so far, from ground truth (simulator) or an operator.
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn outcome(&mut self) -> Result<Outcome, DeployError>;

    /// The verdict on an episode that used all `steps` without [`Scene::outcome`] deciding
    /// (an operator judges a real episode here). By default a failure.
    ///
    /// # Errors
    /// [`DeployError::Scene`].
    fn verdict(&mut self, steps: usize) -> Result<Outcome, DeployError> {
        Ok(Outcome::Failed(format!("not solved within {steps} steps")))
    }
}

/// Where an episode stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Not finished.
    Running,
    /// The task succeeded.
    Success,
    /// The task failed (e.g. another object was displaced), with the reason.
    Failed(String),
}

/// The policy side: a loaded actor-critic and its observation encoder.
#[derive(Debug)]
pub struct Controller {
    policy: ActorCritic,
    encoder: ObsEncoder,
    prev_action: [f32; 4],
}

impl Controller {
    /// Loads a policy checkpoint folder.
    ///
    /// # Errors
    /// As `docir_policy::checkpoint::load_policy`.
    pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Self, DeployError> {
        let (policy, _cfg) = docir_policy::checkpoint::load_policy(dir, device)?;
        Ok(Self::new(policy)?)
    }

    /// Wraps an actor-critic.
    ///
    /// # Errors
    /// An invalid observation spec.
    pub fn new(policy: ActorCritic) -> Result<Self, PolicyError> {
        let encoder = ObsEncoder::new(policy.config().obs.clone())?;
        Ok(Self {
            policy,
            encoder,
            prev_action: [0.0; 4],
        })
    }

    /// Image width and height the policy was trained on.
    pub fn frame_size(&self) -> (usize, usize) {
        let s = self.encoder.spec();
        (s.width, s.height)
    }

    /// Forgets the previous action (start of an episode).
    pub fn reset(&mut self) {
        self.prev_action = [0.0; 4];
    }

    /// The previous action `[dx, dy, dz, gripper]`, as proprioception reports it.
    pub fn prev_action(&self) -> [f32; 4] {
        self.prev_action
    }

    /// Disentangles `obs` (timed as the mask stage) and runs the deterministic policy.
    ///
    /// # Errors
    /// Mask and policy errors.
    pub fn act(
        &mut self,
        obs: &Observation,
        timing: &mut StepTiming,
    ) -> Result<Action, DeployError> {
        let t = Instant::now();
        let batch = self.encoder.encode(core::slice::from_ref(obs))?;
        timing.mask_ms = ms(t);
        let t = Instant::now();
        let tensors = batch.to_tensors(self.encoder.spec(), self.policy.device())?;
        let action = self
            .policy
            .act_deterministic(&tensors)?
            .into_iter()
            .next()
            .ok_or_else(|| DeployError::Scene("policy returned no action".into()))?;
        timing.policy_ms = ms(t);
        self.prev_action = action.to_array();
        Ok(action)
    }
}

/// Milliseconds per stage of one control step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTiming {
    /// Capturing both frames.
    pub capture_ms: f64,
    /// Segmenting both views.
    pub segment_ms: f64,
    /// Disentangling into the network's input.
    pub mask_ms: f64,
    /// The policy forward pass.
    pub policy_ms: f64,
    /// Envelope + arm and gripper commands.
    pub command_ms: f64,
    /// The whole step.
    pub total_ms: f64,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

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
}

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

/// What one step saw and did, for the strips.
#[derive(Debug, Clone)]
pub struct StepRecord {
    /// The observation the policy saw (learned or true masks).
    pub obs: Observation,
    /// The command sent.
    pub action: Action,
    /// Its timing.
    pub timing: StepTiming,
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
        Ok(Rig {
            arm: SafeArm::new(robot.arm(), envelope, robot.clock()),
            gripper: robot.gripper(),
            base: robot.base_camera(),
            wrist: robot.wrist_camera(),
            max_step_m: robot.max_step_m(),
            period: None,
        })
    }
}

impl<A, C, G, B, W> Rig<A, C, G, B, W>
where
    A: Arm,
    C: Clock,
    G: Gripper,
    B: Camera,
    W: Camera,
{
    fn capture(&mut self) -> Result<[View; 2], DeployError> {
        fn grab<K: Camera>(cam: &mut K, view: &'static str) -> Result<View, DeployError> {
            let frame = cam.capture().map_err(|e| DeployError::Camera {
                view,
                kind: e.kind(),
            })?;
            Ok(View {
                width: frame.info.width as usize,
                height: frame.info.height as usize,
                rgb: frame.rgb,
                seg: Vec::new(),
            })
        }
        Ok([
            grab(&mut self.base, "base")?,
            grab(&mut self.wrist, "wrist")?,
        ])
    }

    /// Both frames, each checked to be `expected` (the policy's `(width, height)`).
    fn capture_sized(&mut self, expected: (usize, usize)) -> Result<[View; 2], DeployError> {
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

    fn states(&mut self) -> Result<(ArmState, GripperState), DeployError> {
        let arm = self.arm.state().map_err(|e| DeployError::Arm {
            kind: e.kind(),
            message: format!("{e}"),
        })?;
        let gripper = self
            .gripper
            .state()
            .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
        Ok((arm, gripper))
    }

    fn command(&mut self, action: &Action) -> Result<(), DeployError> {
        // The gripper first: an arm command may advance time (a simulated robot steps on it),
        // and both halves of one action belong to the same control period.
        self.gripper
            .command(&GripperCommand::from_action(action.gripper))
            .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
        let now = self.arm.now_us();
        let cmd = EeDeltaCommand::from_action(action.delta, self.max_step_m, now);
        self.arm
            .command_ee_delta(&cmd)
            .map_err(|e| DeployError::Arm {
                kind: e.kind(),
                message: format!("{e}"),
            })
    }

    /// Reads everything once and moves nothing: arm and gripper state, one frame per camera
    /// (checked against the policy's frame size) and its segmentation. `--dry-run` on
    /// hardware is exactly this.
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
        let [base, wrist] = self.capture_sized(controller.frame_size())?;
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
    /// [`Rig::period`], the gripper opened first. Used between real episodes, to bring the arm
    /// back to the pose training episodes start from; stops safely on any fault.
    ///
    /// # Errors
    /// Arm and gripper errors; [`DeployError::Interrupted`]; [`DeployError::Scene`] when
    /// `home` is not reached within `max_steps` commands (e.g. it lies outside the envelope).
    pub fn go_home(
        &mut self,
        home: [f32; 3],
        tolerance_m: f32,
        max_steps: usize,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<usize, DeployError> {
        let mut run = || -> Result<usize, DeployError> {
            self.gripper
                .open()
                .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
            let mut next_start = Instant::now();
            for n in 0..=max_steps {
                let (arm, _) = self.states()?;
                let d = [0, 1, 2].map(|i| home[i] - arm.ee_pos[i]);
                let dist = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                if dist <= tolerance_m {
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
                // One envelope-sized step along the way (the envelope would clamp a longer one).
                let step = self.max_step_m.min(dist);
                let delta = d.map(|v| v / dist * step / self.max_step_m);
                let now = self.arm.now_us();
                let cmd = EeDeltaCommand::from_action(delta, self.max_step_m, now);
                self.arm
                    .command_ee_delta(&cmd)
                    .map_err(|e| DeployError::Arm {
                        kind: e.kind(),
                        message: format!("{e}"),
                    })?;
            }
            Err(DeployError::Scene(format!(
                "home ({:.3}, {:.3}, {:.3}) not reached within {max_steps} steps",
                home[0], home[1], home[2]
            )))
        };
        let result = run();
        if result.is_err() {
            let _ = self.safe_stop();
        }
        result
    }

    /// Stops safely: the arm holds its position, the gripper stays as it is. Errors here are
    /// reported but cannot be acted on further.
    pub fn safe_stop(&mut self) -> Option<String> {
        self.arm.hold().err().map(|e| format!("hold failed: {e}"))
    }

    /// One control step: capture, segment, disentangle, act, command through the envelope.
    ///
    /// # Errors
    /// Every fault; the caller stops the arm ([`Rig::safe_stop`]).
    pub fn step(
        &mut self,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        target: &str,
    ) -> Result<StepRecord, DeployError> {
        let t0 = Instant::now();
        let mut timing = StepTiming::default();
        let [mut base, mut wrist] = self.capture_sized(controller.frame_size())?;
        let (arm, gripper) = self.states()?;
        timing.capture_ms = ms(t0);

        let t = Instant::now();
        let [sb, sw] = perception.segment([&base, &wrist])?;
        timing.segment_ms = ms(t);
        let target_index = perception.target_index(target)?;
        let target_id = sb.id_map.objects().get(target_index).copied();
        let seen = |s: &Segmented| target_id.is_some_and(|id| s.seg.contains(&id));
        if !seen(&sb) && !seen(&sw) {
            return Err(DeployError::TargetNotSeen {
                target: target.to_string(),
            });
        }
        base.seg = sb.seg;
        wrist.seg = sw.seg;
        let obs = Observation {
            base,
            wrist,
            proprio: Proprio {
                q: arm.q,
                qd: arm.qd,
                ee_pos: arm.ee_pos,
                ee_quat: arm.ee_quat,
                prev_action: controller.prev_action(),
                grasped: gripper.grasped,
            },
            target: target_index,
            interest: vec![target_index],
            id_map: sb.id_map,
            state: Vec::new(),
        };
        let action = controller.act(&obs, &mut timing)?;

        let t = Instant::now();
        self.command(&action)?;
        timing.command_ms = ms(t);
        timing.total_ms = ms(t0);
        Ok(StepRecord {
            obs,
            action,
            timing,
        })
    }

    /// Runs one episode to success, failure, a fault or `max_steps`. A fault stops the arm
    /// safely and ends the episode as failed; nothing panics.
    ///
    /// # Errors
    /// Only a failing [`Scene::reset`] (the episode could not start); everything after is
    /// reported in the [`EpisodeReport`].
    #[allow(clippy::too_many_arguments)]
    pub fn episode(
        &mut self,
        scene: &mut dyn Scene,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        seed: u64,
        max_steps: usize,
        record: bool,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<EpisodeReport, DeployError> {
        let target = scene.reset(seed)?;
        controller.reset();
        let mut report = EpisodeReport {
            seed,
            target: target.clone(),
            steps: 0,
            success: false,
            fault: None,
            timings: Vec::new(),
            records: Vec::new(),
        };
        let stop = |rig: &mut Self, why: String| {
            let extra = rig.safe_stop();
            Some(match extra {
                Some(e) => format!("{why}; {e}"),
                None => why,
            })
        };
        let mut next_start = Instant::now();
        for _ in 0..max_steps {
            if let Some(p) = self.period {
                pace(&mut next_start, p);
            }
            if interrupted() {
                report.fault = stop(self, DeployError::Interrupted.to_string());
                return Ok(report);
            }
            match self.step(perception, controller, &target) {
                Ok(rec) => {
                    report.steps += 1;
                    report.timings.push(rec.timing);
                    if record {
                        report.records.push(rec);
                    }
                }
                Err(e) => {
                    report.fault = stop(self, e.to_string());
                    return Ok(report);
                }
            }
            match scene.outcome() {
                Ok(Outcome::Running) => {}
                Ok(Outcome::Success) => {
                    report.success = true;
                    return Ok(report);
                }
                Ok(Outcome::Failed(why)) => {
                    report.fault = Some(why);
                    return Ok(report);
                }
                Err(e) => {
                    report.fault = stop(self, e.to_string());
                    return Ok(report);
                }
            }
        }
        // The step budget is spent: hold still while the scene (an operator) judges.
        if let Some(e) = self.safe_stop() {
            report.fault = Some(e);
            return Ok(report);
        }
        match scene.verdict(max_steps) {
            Ok(Outcome::Success) => report.success = true,
            Ok(Outcome::Failed(why)) => report.fault = Some(why),
            Ok(Outcome::Running) => {
                report.fault = Some(format!("not solved within {max_steps} steps"));
            }
            Err(e) => report.fault = Some(e.to_string()),
        }
        Ok(report)
    }
}

/// Sleeps until `next`, then sets `next` one `period` later (skipping missed periods, so a
/// slow step is not followed by a burst).
fn pace(next: &mut Instant, period: Duration) {
    let now = Instant::now();
    if *next > now {
        std::thread::sleep(*next - now);
        *next += period;
    } else {
        *next = now + period;
    }
}

/// The `q`-th quantile (0..=1) of `values` in milliseconds (nearest rank); 0 when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::quantile;

    #[test]
    fn quantiles_by_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
    }
}

/// The simulated robot as a [`Scene`]: episodes from seeds, scored by the simulator's ground
/// truth (which the policy never sees).
#[derive(Debug, Clone)]
pub struct SimScene {
    robot: docir_robot::sim::SimRobot,
}

impl SimScene {
    /// Scores episodes of `robot`.
    pub fn new(robot: docir_robot::sim::SimRobot) -> Self {
        Self { robot }
    }

    /// The class name (`cube_red`, `plate_blue`, …) of object `index` of the current episode:
    /// its kind and the nearest palette colour, as the segmenter's sim classes are named.
    pub fn object_class(&self, index: usize) -> Option<String> {
        self.robot.with_env(|env| {
            let palette = &env.config().palette;
            let o = env.state().objects.get(index)?;
            let (kind, names) = match o.kind {
                docir_sim::scene::ObjectKind::Cube => ("cube", &palette.cubes),
                docir_sim::scene::ObjectKind::Plate => ("plate", &palette.plates),
                docir_sim::scene::ObjectKind::Distractor => return None,
            };
            let name = palette.nearest_name(o.colour, names)?;
            Some(format!("{kind}_{name}"))
        })
    }
}

impl Scene for SimScene {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        let obs = self
            .robot
            .reset(seed)
            .map_err(|e| DeployError::Scene(e.to_string()))?;
        self.object_class(obs.target)
            .ok_or_else(|| DeployError::Scene(format!("target object {} has no class", obs.target)))
    }

    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        Ok(match self.robot.last_step() {
            Some(s) if s.info.success => Outcome::Success,
            Some(s) if s.info.displaced => Outcome::Failed("another object was displaced".into()),
            Some(s) if s.terminated || s.truncated => Outcome::Failed(format!(
                "episode ended after {} steps",
                s.info.elapsed_steps
            )),
            _ => Outcome::Running,
        })
    }
}

/// The simulator's own segmentation of the latest frames (the "true masks" of the paper's
/// sim/real comparison).
#[derive(Debug, Clone)]
pub struct TrueMasks {
    robot: docir_robot::sim::SimRobot,
}

impl TrueMasks {
    /// True masks of `robot`'s simulator.
    pub fn new(robot: docir_robot::sim::SimRobot) -> Self {
        Self { robot }
    }
}

impl Perception for TrueMasks {
    fn segment(&mut self, views: [&View; 2]) -> Result<[Segmented; 2], DeployError> {
        let obs = self.robot.observation();
        let [b, w] = views;
        for (truth, got) in [(&obs.base, b), (&obs.wrist, w)] {
            if (truth.width, truth.height) != (got.width, got.height) {
                return Err(DeployError::FrameSize {
                    view: "simulated",
                    got: (got.width, got.height),
                    expected: (truth.width, truth.height),
                });
            }
        }
        Ok([
            Segmented {
                seg: obs.base.seg,
                id_map: obs.id_map.clone(),
            },
            Segmented {
                seg: obs.wrist.seg,
                id_map: obs.id_map,
            },
        ])
    }

    fn target_index(&self, _target: &str) -> Result<usize, DeployError> {
        // The simulator knows the target by index; the name is for people.
        Ok(self.robot.observation().target)
    }
}

/// A real scene run by a person: before each episode they lay out the objects and press
/// Enter; after it they say whether it succeeded. Targets are named by the operator
/// (`fixed`) or drawn from the object classes by the episode seed, as in the paper's
/// protocol of random targets.
#[derive(Debug)]
pub struct OperatorScene<R, W> {
    input: R,
    output: W,
    targets: Vec<String>,
    fixed: Option<String>,
    current: Option<String>,
    episode: usize,
}

impl<R: std::io::BufRead, W: std::io::Write> OperatorScene<R, W> {
    /// A scene that asks on `output` and reads answers from `input` (stdin/stdout in the
    /// example). `targets` are the object classes to draw from; `fixed` names one for every
    /// episode.
    ///
    /// # Errors
    /// [`DeployError::UnknownTarget`] if `fixed` is not among `targets`, or `targets` is
    /// empty.
    pub fn new(
        input: R,
        output: W,
        targets: Vec<String>,
        fixed: Option<String>,
    ) -> Result<Self, DeployError> {
        let unknown = |t: &str| DeployError::UnknownTarget {
            target: t.to_string(),
            known: targets.join(", "),
        };
        if let Some(t) = &fixed {
            if !targets.contains(t) {
                return Err(unknown(t));
            }
        }
        if targets.is_empty() {
            return Err(unknown(fixed.as_deref().unwrap_or("(any)")));
        }
        Ok(Self {
            input,
            output,
            targets,
            fixed,
            current: None,
            episode: 0,
        })
    }

    fn say(&mut self, text: &str) -> Result<(), DeployError> {
        write!(self.output, "{text}")
            .and_then(|()| self.output.flush())
            .map_err(|e| DeployError::Scene(format!("operator console: {e}")))
    }

    fn ask(&mut self, question: &str) -> Result<String, DeployError> {
        self.say(question)?;
        let mut line = String::new();
        let n = self
            .input
            .read_line(&mut line)
            .map_err(|e| DeployError::Scene(format!("operator console: {e}")))?;
        if n == 0 {
            return Err(DeployError::Scene("operator console closed".into()));
        }
        Ok(line.trim().to_ascii_lowercase())
    }
}

impl<R: std::io::BufRead, W: std::io::Write> Scene for OperatorScene<R, W> {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        let target = match &self.fixed {
            Some(t) => t.clone(),
            None => {
                // SplitMix64 of the seed: the same seed names the same target.
                let mut z = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
                z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                z ^= z >> 31;
                self.targets[(z % self.targets.len() as u64) as usize].clone()
            }
        };
        self.episode += 1;
        let answer = self.ask(&format!(
            "\nepisode {} (seed {seed}): lay out the objects at random, target `{target}`; \
             Enter to start, q to quit: ",
            self.episode
        ))?;
        if answer == "q" || answer == "quit" {
            return Err(DeployError::Scene("the operator quit".into()));
        }
        self.current = Some(target.clone());
        Ok(target)
    }

    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        // Nobody watches the loop step by step; the operator judges at the end.
        Ok(Outcome::Running)
    }

    fn verdict(&mut self, steps: usize) -> Result<Outcome, DeployError> {
        let target = self.current.clone().unwrap_or_default();
        loop {
            let answer = self.ask(&format!(
                "{steps} steps done: is `{target}` lifted in the gripper? [y/n]: "
            ))?;
            match answer.as_str() {
                "y" | "yes" => return Ok(Outcome::Success),
                "n" | "no" => return Ok(Outcome::Failed("the operator judged it failed".into())),
                _ => self.say("please answer y or n\n")?,
            }
        }
    }
}
