//! The deployment loop end to end with tiny models: on `SimRobot` (scoring by ground truth,
//! learned and true masks) and on expectation mocks (a dropped frame and a driver error stop
//! the arm and fail the episode, without a panic).

use candle_core::Device;
use docir::deploy::{
    Controller, DeployError, EpisodeReport, LearnedMasks, Outcome, Perception, Rig, RunLog, Scene,
    Segmented, SimRig, SimScene, TrueMasks,
};
use docir::mask::IdMap;
use docir::policy::{ActorCritic, Method, ObsSpec, PolicyConfig};
use docir::robot::mock::{
    ArmTransaction, CameraTransaction, GripperTransaction, MockArm, MockCamera, MockGripper,
};
use docir::robot::sim::{SimRobot, SimRobotConfig};
use docir::robot::{
    Arm, ArmState, EeDeltaCommand, ErrorKind, Gripper, GripperCommand, LimitStrategy, ManualClock,
    SafeArm, SafetyEnvelope,
};
use docir::segment::{Segmenter, SegmenterConfig};
use docir::sim::{EnvConfig, Expert, SimEnv};

const SIZE: usize = 32;

fn env_config() -> EnvConfig {
    EnvConfig {
        width: SIZE,
        height: SIZE,
        cubes: 2,
        plates: 1,
        ..EnvConfig::default()
    }
}

fn tiny_controller(objects: usize) -> Controller {
    let obs = ObsSpec::new(Method::Docir, SIZE, SIZE, objects);
    let cfg = PolicyConfig {
        hidden: vec![32],
        proprio_hidden: 16,
        ..PolicyConfig::new(obs)
    };
    Controller::new(ActorCritic::new(cfg, &Device::Cpu, 3).unwrap()).unwrap()
}

fn sim_rig(robot: &SimRobot) -> SimRig {
    SimRig::simulated(robot, LimitStrategy::Clamp).unwrap()
}

/// A rig on `robot`'s gripper, cameras and clock with another arm behind `envelope`.
fn sim_rig_with<A: Arm>(
    arm: A,
    envelope: SafetyEnvelope,
    robot: &SimRobot,
) -> Rig<
    A,
    docir::robot::sim::SimClock,
    docir::robot::sim::SimGripper,
    docir::robot::sim::SimCamera,
    docir::robot::sim::SimCamera,
> {
    Rig::new(
        SafeArm::new(arm, envelope, robot.clock()),
        robot.gripper(),
        robot.base_camera(),
        robot.wrist_camera(),
        robot.max_step_m(),
        None,
    )
}

fn sim_robot(latency: usize) -> SimRobot {
    let cfg = SimRobotConfig {
        latency_steps: latency,
        joint_noise_std: 0.001,
        ..SimRobotConfig::default()
    };
    SimRobot::new(SimEnv::new(env_config()).unwrap(), cfg, 1).unwrap()
}

#[test]
fn ground_truth_scores_an_expert_driven_through_the_envelope() {
    let robot = sim_robot(0);
    let mut rig = sim_rig(&robot);
    let mut scene = SimScene::new(robot.clone());
    let target = scene.reset(11).unwrap();
    assert!(target.starts_with("cube_"), "target class {target}");
    let mut expert = Expert::new();
    let mut outcome = Outcome::Running;
    for _ in 0..200 {
        let a = robot.with_env(|env| expert.act(&env.ground_truth()));
        rig.gripper
            .command(&GripperCommand::from_action(a.gripper))
            .unwrap();
        let cmd = EeDeltaCommand::from_action(a.delta, rig.max_step_m, rig.arm.now_us());
        rig.arm.command_ee_delta(&cmd).unwrap();
        outcome = scene.outcome().unwrap();
        if outcome != Outcome::Running {
            break;
        }
    }
    assert_eq!(outcome, Outcome::Success);
}

#[test]
fn loop_runs_with_true_and_learned_masks_on_sim_robot() {
    let robot = sim_robot(1);
    let mut rig = sim_rig(&robot);
    let mut scene = SimScene::new(robot.clone());
    let objects = robot.observation().id_map.num_objects();
    let mut controller = tiny_controller(objects);
    let never = || false;

    let mut truth = TrueMasks::new(robot.clone());
    for seed in [5, 6] {
        let r = rig
            .episode(
                &mut scene,
                &mut truth,
                &mut controller,
                seed,
                4,
                true,
                &never,
            )
            .unwrap();
        assert_eq!(r.timings.len(), r.steps);
        assert_eq!(r.records.len(), r.steps);
        assert!(r.steps >= 1, "{:?}", r.fault);
        // A random policy does not solve Pick in 4 steps; it is scored as a failure.
        assert!(!r.success);
        assert!(r.fault.is_some());
        for rec in &r.records {
            assert!(rec.action.delta.iter().all(|v| v.abs() <= 1.0));
            assert_eq!(rec.obs.base.seg.len(), SIZE * SIZE);
        }
    }

    let classes = docir::segment::sim_export::sim_class_list(&env_config().palette).unwrap();
    let mut seg_cfg = SegmenterConfig::deploy_small(classes);
    seg_cfg.input_width = SIZE;
    seg_cfg.input_height = SIZE;
    let segmenter = Segmenter::random(seg_cfg.clone(), 9, &Device::Cpu).unwrap();
    let mut learned = LearnedMasks::shared(segmenter);
    let r = rig
        .episode(
            &mut scene,
            &mut learned,
            &mut controller,
            5,
            3,
            true,
            &never,
        )
        .unwrap();
    // An untrained segmenter may or may not see the target; either way the episode ends
    // as scored, with a reason, and never as a success.
    assert!(!r.success);
    assert!(r.fault.is_some());
    assert!(r.steps <= 3);
    // What the policy saw is what the learned segmenter made of the captured frames (the
    // same weights again give the same ids), not the simulator's truth; or the episode ended
    // because those masks show no target.
    let mut reference = LearnedMasks::shared(Segmenter::random(seg_cfg, 9, &Device::Cpu).unwrap());
    if r.records.is_empty() {
        let fault = r.fault.clone().unwrap_or_default();
        assert!(fault.contains("shows no `"), "{fault}");
    }
    for rec in &r.records {
        let [b, w] = reference.segment([&rec.obs.base, &rec.obs.wrist]).unwrap();
        assert_eq!(rec.obs.base.seg, b.seg);
        assert_eq!(rec.obs.wrist.seg, w.seg);
        assert_eq!(rec.obs.base.seg.len(), SIZE * SIZE);
    }
}

/// A perception that reports the target everywhere (for the mock rig).
struct AllTarget;

impl Perception for AllTarget {
    fn segment(&mut self, views: [&docir::sim::View; 2]) -> Result<[Segmented; 2], DeployError> {
        let map = IdMap::from_parts(&[0], &[], &[1], &[2]).unwrap();
        Ok(views.map(|v| Segmented {
            seg: vec![2; v.width * v.height],
            id_map: map.clone(),
        }))
    }
    fn target_index(&self, _: &str) -> Result<usize, DeployError> {
        Ok(0)
    }
}

struct FixedScene;

impl Scene for FixedScene {
    fn reset(&mut self, _: u64) -> Result<String, DeployError> {
        Ok("cube_red".into())
    }
    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        Ok(Outcome::Running)
    }
}

fn mock_rig(
    arm: &MockArm,
    gripper: &MockGripper,
    base: &MockCamera,
    wrist: &MockCamera,
) -> Rig<MockArm, ManualClock, MockGripper, MockCamera, MockCamera> {
    let envelope = SafetyEnvelope::new(Default::default()).unwrap();
    Rig::new(
        SafeArm::new(arm.clone(), envelope, ManualClock::default()),
        gripper.clone(),
        base.clone(),
        wrist.clone(),
        0.025,
        None,
    )
}

/// One 10-step episode of a tiny policy on the mock rig, the target seen everywhere.
fn mock_episode(
    rig: &mut Rig<MockArm, ManualClock, MockGripper, MockCamera, MockCamera>,
) -> EpisodeReport {
    rig.episode(
        &mut FixedScene,
        &mut AllTarget,
        &mut tiny_controller(1),
        0,
        10,
        false,
        &|| false,
    )
    .unwrap()
}

#[test]
fn dropped_frames_hold_the_arm_and_too_many_in_a_row_fail_the_episode() {
    use docir::deploy::MAX_DROPPED_FRAMES;
    // A hold for each dropped frame the loop waits through, and the stop's hold.
    let mut arm = MockArm::new(&vec![ArmTransaction::hold(); MAX_DROPPED_FRAMES]);
    let mut gripper = MockGripper::new(&[]);
    let mut base = MockCamera::new(
        (SIZE as u32, SIZE as u32),
        &vec![CameraTransaction::failing(ErrorKind::FrameDropped); MAX_DROPPED_FRAMES],
    );
    let mut wrist = MockCamera::new((SIZE as u32, SIZE as u32), &[]);
    let mut rig = mock_rig(&arm, &gripper, &base, &wrist);
    let r = mock_episode(&mut rig);
    assert!(!r.success);
    assert_eq!(r.steps, 0);
    let fault = r.fault.unwrap();
    assert!(fault.contains("base camera"), "{fault}");
    assert!(arm.commands().is_empty(), "no motion after a fault");
    arm.done();
    gripper.done();
    base.done();
    wrist.done();
}

#[test]
fn a_driver_error_holds_the_arm_and_fails_the_episode() {
    let mut arm = MockArm::new(&[
        ArmTransaction::state(ArmState::default()).with_error(ErrorKind::Disconnected),
        ArmTransaction::hold(),
    ]);
    let mut gripper = MockGripper::new(&[]);
    let frame = |seq| CameraTransaction::solid(SIZE as u32, SIZE as u32, 90, 0, seq);
    let mut base = MockCamera::new((SIZE as u32, SIZE as u32), &[frame(0)]);
    let mut wrist = MockCamera::new((SIZE as u32, SIZE as u32), &[frame(0)]);
    let mut rig = mock_rig(&arm, &gripper, &base, &wrist);
    let r = mock_episode(&mut rig);
    assert!(!r.success);
    let fault = r.fault.unwrap();
    assert!(fault.to_lowercase().contains("disconnected"), "{fault}");
    assert!(arm.commands().is_empty());
    arm.done();
    gripper.done();
    base.done();
    wrist.done();
}

#[test]
fn an_operator_scene_draws_targets_by_seed_and_asks_for_the_verdict() {
    use docir::deploy::OperatorScene;
    let targets = vec!["cube_red".to_string(), "cube_green".to_string()];
    // Episode 1: Enter, then an unclear answer and `y`; episode 2: Enter and `n`; then `q`.
    let input: &[u8] = b"\nmaybe\ny\n\nn\nq\n";
    let mut out = Vec::new();
    {
        let mut scene = OperatorScene::new(input, &mut out, targets.clone(), None).unwrap();
        let t1 = scene.reset(3).unwrap();
        assert!(targets.contains(&t1));
        assert_eq!(scene.outcome().unwrap(), Outcome::Running);
        assert_eq!(scene.verdict(60).unwrap(), Outcome::Success);
        scene.reset(4).unwrap();
        assert!(matches!(scene.verdict(60).unwrap(), Outcome::Failed(_)));
        let e = scene.reset(5).unwrap_err();
        assert!(e.to_string().contains("quit"), "{e}");
    }
    let said = String::from_utf8(out).unwrap();
    assert!(said.contains("please answer y or n"), "{said}");
    // The same seed names the same target; a fixed target is checked against the classes.
    let draw = |seed| {
        let mut s = OperatorScene::new(&b"\n"[..], Vec::new(), targets.clone(), None).unwrap();
        s.reset(seed).unwrap()
    };
    assert_eq!(draw(17), draw(17));
    assert!(
        (0..20).map(draw).any(|t| t != draw(0)),
        "seeds never change the target"
    );
    let e =
        OperatorScene::new(&b""[..], Vec::new(), targets, Some("cube_blue".into())).unwrap_err();
    assert!(matches!(e, DeployError::UnknownTarget { .. }), "{e}");
}

#[test]
fn targets_resolve_by_class_or_colour() {
    use docir::deploy::resolve_target;
    let classes: Vec<String> = ["cube_red", "cube_green", "plate_white", "plate_red"]
        .map(String::from)
        .to_vec();
    assert_eq!(
        resolve_target(&classes, "cube_green").unwrap(),
        "cube_green"
    );
    // Pick targets cubes: `red` is the red cube, not the red plate.
    assert_eq!(resolve_target(&classes, "Red").unwrap(), "cube_red");
    assert_eq!(resolve_target(&classes, "white").unwrap(), "plate_white");
    let e = resolve_target(&classes, "blue").unwrap_err();
    assert!(e.to_string().contains("cube_red, cube_green"), "{e}");
}

#[test]
fn a_check_reads_everything_and_moves_nothing() {
    let robot = sim_robot(0);
    let mut rig = sim_rig(&robot);
    let obs = robot.reset(21).unwrap();
    let controller = tiny_controller(obs.id_map.num_objects());
    let mut truth = TrueMasks::new(robot.clone());
    let before = robot.observation().proprio.ee_pos;
    // The target by its class name, as an operator or the scene gives it.
    let name = SimScene::new(robot.clone())
        .object_class(obs.target)
        .unwrap();
    assert!(rig
        .check(&mut truth, &controller, Some("cube_octarine"))
        .is_err());
    let check = rig.check(&mut truth, &controller, Some(&name)).unwrap();
    assert!(check.inside_envelope, "{:?}", check.ee_pos);
    assert_eq!(check.views[0].0, (SIZE, SIZE));
    assert!(!check.views[0].1.is_empty(), "the base view sees no object");
    assert_eq!(check.target_seen, Some(true));
    assert_eq!(
        robot.observation().proprio.ee_pos,
        before,
        "check moved the arm"
    );
}

#[test]
fn go_home_reaches_the_start_pose_through_the_envelope_at_the_period() {
    let robot = sim_robot(0);
    let mut rig = sim_rig(&robot);
    let home = robot.reset(2).unwrap().proprio.ee_pos;
    // Move away, then come back.
    let away = [home[0] + 0.06, home[1] - 0.04, home[2] + 0.05];
    rig.period = Some(core::time::Duration::from_millis(2));
    let t = std::time::Instant::now();
    let steps = rig.go_home(away, 0.005, 50, &|| false).unwrap();
    assert!(steps >= 2, "{steps}");
    assert!(t.elapsed() >= core::time::Duration::from_millis(2 * (steps as u64 - 1)));
    let back = rig.go_home(home, 0.005, 50, &|| false).unwrap();
    assert!(back >= 2);
    let p = robot.observation().proprio.ee_pos;
    let d: f32 = (0..3).map(|i| (p[i] - home[i]).powi(2)).sum::<f32>().sqrt();
    assert!(d <= 0.006, "{d}");
    // Outside the envelope (below the table) it cannot arrive: an error, the arm held.
    let e = rig
        .go_home([home[0], home[1], -0.5], 0.005, 10, &|| false)
        .unwrap_err();
    assert!(e.to_string().contains("not reached"), "{e}");
    assert_eq!(rig.arm.envelope().stats().refused, 0);
}

#[test]
fn segmentations_agree_on_one_thread_and_two() {
    let robot = sim_robot(0);
    let obs = robot.reset(8).unwrap();
    let classes = docir::segment::sim_export::sim_class_list(&env_config().palette).unwrap();
    let mut seg_cfg = SegmenterConfig::deploy_small(classes);
    seg_cfg.input_width = SIZE;
    seg_cfg.input_height = SIZE;
    let make = |seed| Segmenter::random(seg_cfg.clone(), seed, &Device::Cpu).unwrap();
    let mut masks = LearnedMasks::per_view(make(1), make(2)).unwrap();
    let two = masks.segment([&obs.base, &obs.wrist]).unwrap();
    masks.set_parallel(false);
    let one = masks.segment([&obs.base, &obs.wrist]).unwrap();
    assert_eq!(one, two);
    // One model for both views: a view per thread (the default) or both in one batch give
    // the same ids; its base view is the per-view pair's (the same model), its wrist view
    // not (the pair's wrist model is another).
    let mut shared = LearnedMasks::shared(make(1));
    let threads = shared.segment([&obs.base, &obs.wrist]).unwrap();
    shared.set_parallel(false);
    let batch = shared.segment([&obs.base, &obs.wrist]).unwrap();
    assert_eq!(threads, batch);
    assert_eq!(threads[0], one[0]);
    assert_ne!(threads[1], one[1]);
}

#[test]
fn per_view_segmenters_with_other_class_lists_are_refused() {
    let classes = docir::segment::sim_export::sim_class_list(&env_config().palette).unwrap();
    let mut other = classes.clone();
    other.class.swap(3, 4);
    let make = |c| {
        let mut cfg = SegmenterConfig::deploy_small(c);
        cfg.input_width = SIZE;
        cfg.input_height = SIZE;
        Segmenter::random(cfg, 1, &Device::Cpu).unwrap()
    };
    let e = LearnedMasks::per_view(make(classes), make(other)).unwrap_err();
    assert!(matches!(e, DeployError::ClassMismatch { .. }), "{e}");
    assert!(e.to_string().contains("class 3"), "{e}");
}

/// Records the order of session, command and scene events of an arm.
struct SessionArm {
    inner: docir::robot::sim::SimArm,
    events: std::rc::Rc<core::cell::RefCell<Vec<&'static str>>>,
    in_session: bool,
}

impl docir::robot::ErrorType for SessionArm {
    type Error = docir::robot::sim::SimRobotError;
}

impl Arm for SessionArm {
    fn state(&mut self) -> Result<ArmState, Self::Error> {
        self.inner.state()
    }
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), Self::Error> {
        assert!(self.in_session, "commanded outside a motion session");
        self.events.borrow_mut().push("command");
        self.inner.command_ee_delta(cmd)
    }
    fn hold(&mut self) -> Result<(), Self::Error> {
        self.inner.hold()
    }
    fn start_motion(&mut self) -> Result<(), Self::Error> {
        self.in_session = true;
        self.events.borrow_mut().push("start");
        Ok(())
    }
    fn stop_motion(&mut self) -> Result<(), Self::Error> {
        self.in_session = false;
        self.events.borrow_mut().push("stop");
        Ok(())
    }
}

/// A scene that notes when it is asked to reset and to judge.
struct NotingScene {
    inner: SimScene,
    events: std::rc::Rc<core::cell::RefCell<Vec<&'static str>>>,
}

impl Scene for NotingScene {
    fn reset(&mut self, seed: u64) -> Result<String, DeployError> {
        self.events.borrow_mut().push("reset");
        self.inner.reset(seed)
    }
    fn outcome(&mut self) -> Result<Outcome, DeployError> {
        Ok(Outcome::Running)
    }
    fn verdict(&mut self, _steps: usize) -> Result<Outcome, DeployError> {
        self.events.borrow_mut().push("verdict");
        Ok(Outcome::Failed("judged".into()))
    }
}

#[test]
fn motion_runs_only_between_the_operator_s_layout_and_verdict_and_every_step_is_logged() {
    let robot = sim_robot(0);
    let events = std::rc::Rc::new(core::cell::RefCell::new(Vec::new()));
    let envelope = SafetyEnvelope::new(robot.envelope_config(LimitStrategy::Clamp)).unwrap();
    let arm = SessionArm {
        inner: robot.arm(),
        events: events.clone(),
        in_session: false,
    };
    let mut rig = sim_rig_with(arm, envelope, &robot);
    let dir = std::env::temp_dir().join(format!("docir-runlog-{}", std::process::id()));
    let path = dir.join("run.jsonl");
    rig.log = Some(RunLog::create(&path).unwrap());
    let mut scene = NotingScene {
        inner: SimScene::new(robot.clone()),
        events: events.clone(),
    };
    let obs = robot.reset(4).unwrap();
    let mut controller = tiny_controller(obs.id_map.num_objects());
    let mut truth = TrueMasks::new(robot.clone());
    let home = obs.proprio.ee_pos;
    rig.go_home([home[0] + 0.03, home[1], home[2]], 0.005, 20, &|| false)
        .unwrap();
    assert!(!rig.in_motion.load(core::sync::atomic::Ordering::SeqCst));
    let r = rig
        .episode(
            &mut scene,
            &mut truth,
            &mut controller,
            4,
            6,
            false,
            &|| false,
        )
        .unwrap();
    assert_eq!(r.steps, 6);
    let ev = events.borrow().clone();
    let first_cmd = ev.iter().position(|e| *e == "command").unwrap();
    assert_eq!(&ev[..1], &["start"], "{ev:?}");
    assert!(first_cmd > 0);
    // go_home's session, then: reset (no motion), start, 6 commands, stop, verdict.
    let reset = ev.iter().position(|e| *e == "reset").unwrap();
    assert_eq!(ev[reset - 1], "stop", "{ev:?}");
    assert_eq!(ev[reset + 1], "start", "{ev:?}");
    assert_eq!(&ev[ev.len() - 2..], &["stop", "verdict"], "{ev:?}");
    assert_eq!(ev[reset..].iter().filter(|e| **e == "command").count(), 6);
    // The run log: one line per step with the envelope's verdict and both TCPs.
    drop(rig);
    let text = std::fs::read_to_string(&path).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<_> = lines.iter().filter(|l| l["event"] == "step").collect();
    assert_eq!(steps.len(), 6, "{text}");
    for l in &steps {
        assert!(
            ["pass", "clamped"].contains(&l["verdict"].as_str().unwrap()),
            "{l}"
        );
        assert_eq!(l["tcp_m"].as_array().unwrap().len(), 3);
        assert!(l["capture_age_ms"].as_f64().unwrap() >= 0.0);
        assert!(l["timing"]["total_ms"].as_f64().unwrap() > 0.0);
    }
    assert!(lines.iter().any(|l| l["event"] == "move"));
    assert_eq!(lines.last().unwrap()["event"], "episode_end");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A clock the test moves while the rig owns it.
#[derive(Clone)]
struct SharedClock(std::rc::Rc<core::cell::Cell<u64>>);
impl docir::robot::Clock for SharedClock {
    fn now_us(&mut self) -> u64 {
        self.0.get()
    }
}

/// True masks that take `delay_us` of the rig's clock to compute.
struct SlowMasks {
    inner: AllTarget,
    clock: SharedClock,
    delay_us: u64,
}

impl Perception for SlowMasks {
    fn segment(&mut self, views: [&docir::sim::View; 2]) -> Result<[Segmented; 2], DeployError> {
        let c = &self.clock.0;
        c.set(c.get() + self.delay_us);
        self.inner.segment(views)
    }
    fn target_index(&self, target: &str) -> Result<usize, DeployError> {
        self.inner.target_index(target)
    }
}

fn mock_rig_clocked(
    arm: &MockArm,
    gripper: &MockGripper,
    cam: &MockCamera,
    clock: &SharedClock,
) -> Rig<MockArm, SharedClock, MockGripper, MockCamera, MockCamera> {
    let envelope = SafetyEnvelope::new(Default::default()).unwrap();
    Rig::new(
        SafeArm::new(arm.clone(), envelope, clock.clone()),
        gripper.clone(),
        cam.clone(),
        cam.clone(),
        0.025,
        None,
    )
}

#[test]
fn slow_perception_makes_the_arm_hold_and_commands_nothing_else() {
    let at = ArmState {
        ee_pos: [0.5, 0.0, 0.3],
        ..Default::default()
    };
    let frame = |seq| CameraTransaction::solid(SIZE as u32, SIZE as u32, 90, 0, seq);
    let clock = SharedClock(std::rc::Rc::new(core::cell::Cell::new(1_000_000)));
    // Perception takes 150 ms > the 100 ms maximum command age: state, hold; no gripper.
    let mut arm = MockArm::new(&[ArmTransaction::state(at), ArmTransaction::hold()]);
    let mut gripper = MockGripper::new(&[GripperTransaction::state(Default::default())]);
    let mut cam = MockCamera::new((SIZE as u32, SIZE as u32), &[frame(0), frame(1)]);
    let mut rig = mock_rig_clocked(&arm, &gripper, &cam, &clock);
    let mut slow = SlowMasks {
        inner: AllTarget,
        clock: clock.clone(),
        delay_us: 150_000,
    };
    let rec = rig
        .step(&mut slow, &mut tiny_controller(1), "cube_red")
        .unwrap();
    assert_eq!(rec.log.verdict, "refused", "{:?}", rec.log);
    assert!(rec.log.violation.as_deref().unwrap().contains("stale"));
    assert_eq!(rec.log.gripper_cmd, None);
    assert!(rec.log.capture_age_ms.unwrap() >= 150.0);
    assert!(arm.commands().is_empty());
    arm.done();
    gripper.done();
    cam.done();
}

#[test]
fn a_non_finite_policy_output_is_refused_before_the_gripper_moves() {
    let at = ArmState {
        ee_pos: [0.5, 0.0, 0.3],
        ..Default::default()
    };
    let frame = |seq| CameraTransaction::solid(SIZE as u32, SIZE as u32, 90, 0, seq);
    for bias in ["gripper.bias", "actor_mean.bias"] {
        let clock = SharedClock(std::rc::Rc::new(core::cell::Cell::new(0)));
        let mut arm = MockArm::new(&[ArmTransaction::state(at)]);
        let mut gripper = MockGripper::new(&[GripperTransaction::state(Default::default())]);
        let mut cam = MockCamera::new((SIZE as u32, SIZE as u32), &[frame(0), frame(1)]);
        let mut rig = mock_rig_clocked(&arm, &gripper, &cam, &clock);
        let mut controller = poisoned_controller(bias);
        let e = rig
            .step(&mut AllTarget, &mut controller, "cube_red")
            .unwrap_err();
        assert!(e.to_string().contains("not finite"), "{bias}: {e}");
        assert!(arm.commands().is_empty());
        arm.done();
        gripper.done();
        cam.done();
    }
}

fn poisoned_controller(var: &str) -> Controller {
    let obs = ObsSpec::new(Method::Docir, SIZE, SIZE, 1);
    let cfg = PolicyConfig {
        hidden: vec![32],
        proprio_hidden: 16,
        ..PolicyConfig::new(obs)
    };
    let net = ActorCritic::new(cfg, &Device::Cpu, 3).unwrap();
    let (_, v) = net
        .named_vars()
        .into_iter()
        .find(|(n, _)| n == var)
        .unwrap();
    let mut values = vec![0.0f32; v.elem_count()];
    values[0] = f32::NAN;
    v.set(&candle_core::Tensor::from_slice(&values, v.dims(), &Device::Cpu).unwrap())
        .unwrap();
    Controller::new(net).unwrap()
}

#[test]
fn true_masks_find_the_target_the_scene_names_and_refuse_others() {
    let robot = sim_robot(0);
    let mut scene = SimScene::new(robot.clone());
    let truth = TrueMasks::new(robot.clone());
    for seed in 0..4 {
        let name = scene.reset(seed).unwrap();
        let target = robot.observation().target;
        assert_eq!(
            truth.target_index(&name).unwrap(),
            target,
            "seed {seed}: {name}"
        );
        // Another object of the episode is another index.
        let other = (0..3)
            .find(|&i| i != target && scene.object_class(i).is_some())
            .unwrap();
        let other_name = scene.object_class(other).unwrap();
        assert_eq!(truth.target_index(&other_name).unwrap(), other);
        let e = truth.target_index("cube_octarine").unwrap_err();
        assert!(
            matches!(&e, DeployError::UnknownTarget { known, .. } if known.contains(&name)),
            "{e}"
        );
    }
}

#[test]
fn an_ocr_policy_takes_the_objects_in_view_as_its_slots() {
    // Trained with 3 objects (3 OCR slots); the segmenter knows 6 object classes.
    let obs_spec = ObsSpec::new(Method::Ocr, SIZE, SIZE, 3);
    let cfg = PolicyConfig {
        hidden: vec![32],
        proprio_hidden: 16,
        ..PolicyConfig::new(obs_spec)
    };
    let mut controller = Controller::new(ActorCritic::new(cfg, &Device::Cpu, 3).unwrap()).unwrap();
    let objects: Vec<u16> = (10..16).collect();
    let id_map = IdMap::from_parts(&[0], &[1], &[2], &objects).unwrap();
    let mut base = docir::sim::View::zeros(SIZE, SIZE);
    let mut wrist = docir::sim::View::zeros(SIZE, SIZE);
    // Object 1 (id 11): 40 px; object 3 (id 13): 30 px; object 4 (id 14): 2 stray px; the
    // target, object 5 (id 15), only 1 px in the wrist view.
    base.seg[..40].fill(11);
    base.seg[100..130].fill(13);
    base.seg[200..202].fill(14);
    wrist.seg[7] = 15;
    let obs =
        docir::sim::Observation::measured(base, wrist, docir::sim::Proprio::default(), 5, id_map);
    let reduced = controller.ocr_observation(&obs).unwrap().unwrap();
    // The two largest besides the target, and the target, in the id map's order.
    assert_eq!(reduced.id_map.objects(), &[11, 13, 15]);
    assert_eq!(reduced.target, 2);
    assert_eq!(reduced.interest, vec![2]);
    // The stray pixels of the object left out are background now.
    assert_eq!(&reduced.base.seg[200..202], &[0, 0]);
    assert_eq!(&reduced.base.seg[..40], &[11; 40][..]);
    // The policy acts on it (the full map would be refused by the OCR grouping).
    let mut timing = docir::deploy::StepTiming::default();
    let a = controller.act(&obs, &mut timing).unwrap();
    assert!(a.delta.iter().all(|v| v.is_finite()));
    // A map that fits is left alone; DOCIR never reduces.
    let mut small = obs.clone();
    small.id_map = IdMap::from_parts(&[0], &[1], &[2], &[11, 13, 15]).unwrap();
    small.target = 2;
    assert!(controller.ocr_observation(&small).unwrap().is_none());
    assert!(tiny_controller(6).ocr_observation(&obs).unwrap().is_none());
}

/// A simulated arm whose measured TCP is reported `out_m` beyond the envelope's tolerance
/// band in +x: what a tracking overshoot or sensor noise at the box edge looks like.
struct EdgeArm {
    inner: docir::robot::sim::SimArm,
    x: f32,
}

impl docir::robot::ErrorType for EdgeArm {
    type Error = docir::robot::sim::SimRobotError;
}

impl Arm for EdgeArm {
    fn state(&mut self) -> Result<ArmState, Self::Error> {
        let mut s = self.inner.state()?;
        s.ee_pos[0] = self.x;
        Ok(s)
    }
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), Self::Error> {
        self.inner.command_ee_delta(cmd)
    }
    fn hold(&mut self) -> Result<(), Self::Error> {
        self.inner.hold()
    }
}

/// Runs one episode of `steps` with the arm measured `out_m` outside the tolerance band and
/// returns the report and the run log's step notes.
fn edge_episode(out_m: f32, steps: usize) -> (EpisodeReport, Vec<String>) {
    let robot = sim_robot(0);
    let cfg = robot.envelope_config(LimitStrategy::Clamp);
    let envelope = SafetyEnvelope::new(cfg).unwrap();
    let x = envelope.effective_box().max[0] + cfg.position_tolerance_m + out_m;
    let arm = EdgeArm {
        inner: robot.arm(),
        x,
    };
    let mut rig = sim_rig_with(arm, envelope, &robot);
    let dir = std::env::temp_dir().join(format!("docir-edge-{}-{out_m}", std::process::id()));
    let path = dir.join("run.jsonl");
    rig.log = Some(RunLog::create(&path).unwrap());
    let mut scene = SimScene::new(robot.clone());
    let obs = robot.reset(5).unwrap();
    let mut controller = tiny_controller(obs.id_map.num_objects());
    let mut truth = TrueMasks::new(robot.clone());
    let r = rig
        .episode(
            &mut scene,
            &mut truth,
            &mut controller,
            5,
            steps,
            false,
            &|| false,
        )
        .unwrap();
    drop(rig);
    let notes = std::fs::read_to_string(&path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|l| l["event"] == "step")
        .map(|l| l["note"].as_str().unwrap_or("").to_string())
        .collect();
    std::fs::remove_dir_all(&dir).ok();
    (r, notes)
}

#[test]
fn an_arm_just_outside_the_envelope_holds_and_the_episode_goes_on() {
    use docir::deploy::{EDGE_HOLD_M, MAX_EDGE_HOLDS};
    // Within the edge band, for fewer steps than the limit: every step holds and the episode
    // runs out its budget and ends by the scene's verdict, not by a refusal (a hold on the
    // simulated arm never steps an episode that has ended).
    let (r, notes) = edge_episode(EDGE_HOLD_M / 2.0, MAX_EDGE_HOLDS / 2);
    let budget = format!("not solved within {} steps", MAX_EDGE_HOLDS / 2);
    assert_eq!(r.fault.as_deref(), Some(budget.as_str()));
    assert_eq!(notes.len(), MAX_EDGE_HOLDS / 2);
    assert!(
        notes
            .iter()
            .all(|n| n.contains("just outside the envelope")),
        "{notes:?}"
    );
    // Held for longer than the limit: the episode ends with the envelope's refusal.
    let (r, notes) = edge_episode(EDGE_HOLD_M / 2.0, 3 * MAX_EDGE_HOLDS);
    let fault = r.fault.expect("an arm that stays outside ends the episode");
    assert!(fault.contains("outside the envelope"), "{fault}");
    assert_eq!(notes.len(), MAX_EDGE_HOLDS);
    assert!(!r.link_lost);
    // Far outside: refused at once, nothing held.
    let (r, notes) = edge_episode(2.0 * EDGE_HOLD_M, 10);
    let fault = r.fault.expect("far outside ends the episode");
    assert!(fault.contains("outside the envelope"), "{fault}");
    assert!(notes.is_empty(), "{notes:?}");
}
