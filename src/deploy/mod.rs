//! The deployment loop, the same on a simulated robot and on hardware:
//! camera frames → segmenter → `docir-mask` → policy → safety envelope → `Arm` / `Gripper`.
//!
//! Everything here is generic over the `docir-robot` traits; what differs between a
//! simulated "real" robot and a real one is only the [`Scene`] (how an episode starts and
//! how it is scored: the simulator's ground truth, or an operator) and which [`Perception`]
//! turns RGB into segmentation ids (the learned segmenter, or the simulator's true masks).

use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;
use std::io::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use docir_mask::IdMap;
use docir_policy::{ActorCritic, ObsEncoder, PolicyError};
use docir_robot::{
    Arm, ArmState, Camera, Clock, Decision, EeDeltaCommand, Error as _, ErrorKind, Gripper,
    GripperCommand, GripperState, SafeArm, SafeArmError, SafetyError, Violation,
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
    /// The user interrupted (Ctrl-C, SIGTERM).
    #[error("interrupted")]
    Interrupted,
    /// The policy's action is not finite: the whole action (arm and gripper) is refused.
    #[error("refused a non-finite action {0:?} (arm and gripper): the policy is broken")]
    InvalidAction([f32; 4]),
    /// The per-view segmenters do not share one class list (the target is named once, and
    /// both views' ids are read through one id map).
    #[error("the {view} segmenter's classes differ from the base segmenter's: {detail}")]
    ClassMismatch {
        /// Which segmenter differs.
        view: &'static str,
        /// The first difference.
        detail: String,
    },
    /// The per-step run log could not be written.
    #[error("run log {path}: {message}")]
    Log {
        /// The log file.
        path: String,
        /// What failed.
        message: String,
    },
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

    /// A segmenter per view. Their class lists must agree (the target is named once, and
    /// the observation carries one id map).
    ///
    /// # Errors
    /// [`DeployError::ClassMismatch`] naming the first class that differs.
    pub fn per_view(base: Segmenter, wrist: Segmenter) -> Result<Self, DeployError> {
        let (b, w) = (&base.classes().class, &wrist.classes().class);
        let differ = |detail: String| DeployError::ClassMismatch {
            view: "wrist",
            detail,
        };
        if b.len() != w.len() {
            return Err(differ(format!("{} classes, not {}", w.len(), b.len())));
        }
        for (i, (x, y)) in b.iter().zip(w).enumerate() {
            if x.name != y.name || x.kind != y.kind {
                return Err(differ(format!(
                    "class {i} is `{}` ({:?}), not `{}` ({:?})",
                    y.name, y.kind, x.name, x.kind
                )));
            }
        }
        Ok(Self {
            base,
            wrist: Some(wrist),
            parallel: true,
        })
    }

    /// Loads `dir/base` and `dir/wrist` if both exist, else one checkpoint in `dir`.
    ///
    /// # Errors
    /// As [`Segmenter::load`].
    pub fn load(dir: &Path, device: &candle_core::Device) -> Result<Self, DeployError> {
        let (b, w) = (dir.join("base"), dir.join("wrist"));
        if b.is_dir() && w.is_dir() {
            Self::per_view(Segmenter::load(&b, device)?, Segmenter::load(&w, device)?)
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

/// Both views' ids must mean the same: the observation reads them through one id map.
fn same_ids(views: [Segmented; 2]) -> Result<[Segmented; 2], DeployError> {
    if views[0].id_map != views[1].id_map {
        return Err(DeployError::ClassMismatch {
            view: "wrist",
            detail: "its segmentation ids map to other classes than the base view's".into(),
        });
    }
    Ok(views)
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
                same_ids([segmented(sb?), segmented(sw?)])
            }
            Some(wrist) => same_ids([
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
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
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
    /// Where every step is logged (JSONL), if anywhere.
    pub log: Option<RunLog>,
    /// True while a motion session runs: a signal handler reads it to choose between ending
    /// the session at the next period (motion) and exiting at once (nothing moves).
    pub in_motion: Arc<AtomicBool>,
}

/// The per-step log of a run: one JSON object per line (`docs/RESULTS.md` lists the fields;
/// `examples/plot_run.rs` draws it).
#[derive(Debug)]
pub struct RunLog {
    path: String,
    out: std::io::BufWriter<std::fs::File>,
    t0: Instant,
}

/// One line of the [`RunLog`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct LogLine {
    /// Milliseconds since the log was opened, when the step started.
    pub t_ms: f64,
    /// What the line is: `step`, `home`, `recovery`, `watchdog`, `episode_start`, `episode_end`.
    pub event: &'static str,
    /// The episode's seed.
    pub seed: u64,
    /// Step index within the episode (or the motion).
    pub step: usize,
    /// Age of the frames when the arm command was judged, ms (capture → command).
    pub capture_age_ms: Option<f64>,
    /// Per-stage timing, ms.
    pub timing: Option<StepTiming>,
    /// The policy's action `[dx, dy, dz, gripper]` (normalised).
    pub action: Option<[f32; 4]>,
    /// The envelope's verdict: `pass`, `clamped`, `refused`, or `none` (nothing judged).
    pub verdict: &'static str,
    /// The violation clamped away or refused, in words.
    pub violation: Option<String>,
    /// The displacement sent to the arm, m.
    pub sent_delta_m: Option<[f32; 3]>,
    /// Measured TCP when the frames were taken, m.
    pub tcp_m: Option<[f32; 3]>,
    /// The arm controller's target then, m.
    pub target_m: Option<[f32; 3]>,
    /// Gripper closure (0 open, 1 closed), grasp flag.
    pub gripper: Option<(f32, bool)>,
    /// The gripper command sent (+1 close, -1 open), if one was.
    pub gripper_cmd: Option<f32>,
    /// A fault or outcome, in words.
    pub note: Option<String>,
}

impl LogLine {
    fn new(event: &'static str, seed: u64, step: usize) -> Self {
        Self {
            t_ms: 0.0,
            event,
            seed,
            step,
            capture_age_ms: None,
            timing: None,
            action: None,
            verdict: "none",
            violation: None,
            sent_delta_m: None,
            tcp_m: None,
            target_m: None,
            gripper: None,
            gripper_cmd: None,
            note: None,
        }
    }
}

impl RunLog {
    /// Creates (truncates) `path`.
    ///
    /// # Errors
    /// [`DeployError::Log`] when the file cannot be created.
    pub fn create(path: &Path) -> Result<Self, DeployError> {
        let err = |e: std::io::Error| DeployError::Log {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(err)?;
        }
        let file = std::fs::File::create(path).map_err(err)?;
        Ok(Self {
            path: path.display().to_string(),
            out: std::io::BufWriter::new(file),
            t0: Instant::now(),
        })
    }

    /// Appends `line` (stamped now unless it carries a time) and flushes, so a crash loses
    /// nothing written.
    ///
    /// # Errors
    /// [`DeployError::Log`].
    pub fn write(&mut self, mut line: LogLine) -> Result<(), DeployError> {
        if line.t_ms == 0.0 {
            line.t_ms = self.t0.elapsed().as_secs_f64() * 1e3;
        }
        let err = |m: String| DeployError::Log {
            path: self.path.clone(),
            message: m,
        };
        let text = serde_json::to_string(&line).map_err(|e| err(e.to_string()))?;
        writeln!(self.out, "{text}")
            .and_then(|()| self.out.flush())
            .map_err(|e| err(e.to_string()))
    }

    /// Milliseconds since the log was opened.
    pub fn elapsed_ms(&self) -> f64 {
        self.t0.elapsed().as_secs_f64() * 1e3
    }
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
        }
    }
}

fn arm_error<E: docir_robot::Error + core::fmt::Display>(e: E) -> DeployError {
    DeployError::Arm {
        kind: e.kind(),
        message: format!("{e}"),
    }
}

/// What commanding one action did.
#[derive(Debug, Clone, Copy)]
struct Commanded {
    decision: Option<Decision>,
    gripper: Option<f32>,
    /// The envelope refused the stale observation: the arm held, nothing else was sent.
    held: bool,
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
        Ok(self.capture_frames()?.map(|frame| View {
            width: frame.info.width as usize,
            height: frame.info.height as usize,
            rgb: frame.rgb,
            seg: Vec::new(),
        }))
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
        let arm = self.arm.state().map_err(arm_error)?;
        let gripper = self
            .gripper
            .state()
            .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
        Ok((arm, gripper))
    }

    fn log(&mut self, line: LogLine) -> Result<(), DeployError> {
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
    fn command(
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
            if let Violation::Stale { .. } = v {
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
        self.gripper
            .command(&g)
            .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
        let sent = self.arm.command_ee_delta(&cmd);
        let decision = self.arm.last_decision();
        match sent {
            Ok(()) => Ok(Commanded {
                decision,
                gripper: Some(g.as_action()),
                held: false,
            }),
            // Perception took too long between the check and the send: hold, go on.
            Err(SafeArmError::Safety(SafetyError::Refused(Violation::Stale { .. }))) => {
                Ok(Commanded {
                    decision,
                    gripper: Some(g.as_action()),
                    held: true,
                })
            }
            Err(e) => Err(arm_error(e)),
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
        self.gripper
            .open()
            .map_err(|e| DeployError::Gripper { kind: e.kind() })?;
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
        let base = self.base.capture().map_err(|e| DeployError::Camera {
            view: "base",
            kind: e.kind(),
        })?;
        let wrist = self.wrist.capture().map_err(|e| DeployError::Camera {
            view: "wrist",
            kind: e.kind(),
        })?;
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

    /// One control step: capture, segment, disentangle, act, command through the envelope.
    /// The command carries the frames' capture time: if perception took longer than the
    /// envelope's maximum age, the arm holds instead (the step is still recorded).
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
        let captured_us = self.arm.now_us();
        let [mut base, mut wrist] = self.capture_sized(controller.frame_size())?;
        let (arm, gripper) = self.states()?;
        timing.capture_ms = ms(t0);

        let t = Instant::now();
        let [sb, sw] = perception.segment([&base, &wrist])?;
        timing.segment_ms = ms(t);
        let target_index = perception.target_index(target)?;
        let seen = |s: &Segmented| {
            s.id_map
                .objects()
                .get(target_index)
                .is_some_and(|id| s.seg.contains(id))
        };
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
        let done = self.command(&action, &arm, captured_us)?;
        timing.command_ms = ms(t);
        timing.total_ms = ms(t0);
        let mut line = LogLine::new("step", 0, 0);
        let now = self.arm.now_us();
        line.capture_age_ms = Some(now.saturating_sub(captured_us) as f64 * 1e-3);
        line.timing = Some(timing);
        line.action = Some(action.to_array());
        fill_verdict(&mut line, done.decision);
        line.tcp_m = Some(arm.ee_pos);
        line.target_m = arm.target_pos;
        line.gripper = Some((gripper.position, gripper.grasped));
        line.gripper_cmd = done.gripper;
        if done.held {
            line.note = Some("stale observation: the arm held".into());
        }
        Ok(StepRecord {
            obs,
            action,
            timing,
            log: line,
        })
    }

    /// Runs one episode to success, failure, a fault or `max_steps`, in a motion session of
    /// its own that starts after [`Scene::reset`] (an operator lays out the scene with
    /// nothing moving) and stops before [`Scene::verdict`]. The watchdog ticks every period.
    /// A fault stops the arm safely and ends the episode as failed; nothing panics.
    ///
    /// # Errors
    /// Only a failing [`Scene::reset`] (the episode could not start) or a run log that cannot
    /// be written; everything else is reported in the [`EpisodeReport`].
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
        let mut start = LogLine::new("episode_start", seed, 0);
        start.note = Some(target.clone());
        self.log(start)?;
        let ran = self.session(|rig| {
            rig.run_steps(
                scene,
                perception,
                controller,
                &target,
                max_steps,
                record,
                interrupted,
                &mut report,
            )
        });
        let decided = match ran {
            Ok(decided) => decided,
            Err(e) => {
                if report.fault.is_none() {
                    report.fault = Some(e.to_string());
                }
                true
            }
        };
        if !decided && report.fault.is_none() {
            // The step budget is spent; motion has stopped while the scene (an operator)
            // judges.
            match scene.verdict(max_steps) {
                Ok(Outcome::Success) => report.success = true,
                Ok(Outcome::Failed(why)) => report.fault = Some(why),
                Ok(Outcome::Running) => {
                    report.fault = Some(format!("not solved within {max_steps} steps"));
                }
                Err(e) => report.fault = Some(e.to_string()),
            }
        }
        let mut end = LogLine::new("episode_end", seed, report.steps);
        end.note = Some(if report.success {
            "success".to_string()
        } else {
            report.fault.clone().unwrap_or_default()
        });
        self.log(end)?;
        Ok(report)
    }

    /// The steps of [`Rig::episode`]; returns whether the outcome is decided (success, failure
    /// or fault) before the budget ran out.
    #[allow(clippy::too_many_arguments)]
    fn run_steps(
        &mut self,
        scene: &mut dyn Scene,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        target: &str,
        max_steps: usize,
        record: bool,
        interrupted: &dyn Fn() -> bool,
        report: &mut EpisodeReport,
    ) -> Result<bool, DeployError> {
        let stop = |rig: &mut Self, why: String| {
            let extra = rig.safe_stop();
            Some(match extra {
                Some(e) => format!("{why}; {e}"),
                None => why,
            })
        };
        let seed = report.seed;
        let mut next_start = Instant::now();
        for n in 0..max_steps {
            if let Some(p) = self.period {
                pace(&mut next_start, p);
            }
            if interrupted() {
                report.fault = stop(self, DeployError::Interrupted.to_string());
                return Ok(true);
            }
            match self.arm.tick() {
                Ok(true) => {
                    let mut line = LogLine::new("watchdog", seed, n);
                    line.note = Some("no fresh command within the watchdog time: held".into());
                    self.log(line)?;
                }
                Ok(false) => {}
                Err(e) => {
                    report.fault = stop(self, arm_error(e).to_string());
                    return Ok(true);
                }
            }
            match self.step(perception, controller, target) {
                Ok(mut rec) => {
                    report.steps += 1;
                    report.timings.push(rec.timing);
                    rec.log.seed = seed;
                    rec.log.step = n;
                    self.log(rec.log.clone())?;
                    if record {
                        report.records.push(rec);
                    }
                }
                Err(e) => {
                    report.fault = stop(self, e.to_string());
                    return Ok(true);
                }
            }
            match scene.outcome() {
                Ok(Outcome::Running) => {}
                Ok(Outcome::Success) => {
                    report.success = true;
                    return Ok(true);
                }
                Ok(Outcome::Failed(why)) => {
                    report.fault = Some(why);
                    return Ok(true);
                }
                Err(e) => {
                    report.fault = stop(self, e.to_string());
                    return Ok(true);
                }
            }
        }
        // Hold still before the session ends.
        if let Some(e) = self.safe_stop() {
            report.fault = Some(e);
            return Ok(true);
        }
        Ok(false)
    }
}

fn fill_verdict(line: &mut LogLine, decision: Option<Decision>) {
    match decision {
        Some(Decision::Move { delta, clamped }) => {
            line.sent_delta_m = Some(delta);
            line.verdict = if clamped.is_some() { "clamped" } else { "pass" };
            line.violation = clamped.map(|v| v.to_string());
        }
        Some(Decision::Refuse(v)) => {
            line.verdict = "refused";
            line.violation = Some(v.to_string());
        }
        None => {}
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
