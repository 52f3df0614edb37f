//! The deployment loop end to end with tiny models: on `SimRobot` (scoring by ground truth,
//! learned and true masks) and on expectation mocks (a dropped frame and a driver error stop
//! the arm and fail the episode, without a panic).

use candle_core::Device;
use docir::deploy::{
    Controller, DeployError, EpisodeReport, LearnedMasks, Outcome, Perception, Rig, Scene,
    Segmented, SimRig, SimScene, TrueMasks,
};
use docir::mask::IdMap;
use docir::policy::{ActorCritic, Method, ObsSpec, PolicyConfig};
use docir::robot::mock::{ArmTransaction, CameraTransaction, MockArm, MockCamera, MockGripper};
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
        let a = robot.with_env(|env| expert.act(env));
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
    let segmenter = Segmenter::random(seg_cfg, 9, &Device::Cpu).unwrap();
    let mut learned = LearnedMasks::shared(segmenter);
    let r = rig
        .episode(
            &mut scene,
            &mut learned,
            &mut controller,
            5,
            3,
            false,
            &never,
        )
        .unwrap();
    // An untrained segmenter may or may not see the target; either way the episode ends
    // as scored, with a reason, and never as a success.
    assert!(!r.success);
    assert!(r.fault.is_some());
    assert!(r.steps <= 3);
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
    Rig {
        arm: SafeArm::new(arm.clone(), envelope, ManualClock::default()),
        gripper: gripper.clone(),
        base: base.clone(),
        wrist: wrist.clone(),
        max_step_m: 0.025,
        period: None,
    }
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
fn a_dropped_frame_holds_the_arm_and_fails_the_episode() {
    let mut arm = MockArm::new(&[ArmTransaction::hold()]);
    let mut gripper = MockGripper::new(&[]);
    let mut base = MockCamera::new(
        (SIZE as u32, SIZE as u32),
        &[CameraTransaction::failing(ErrorKind::FrameDropped)],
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
    let check = rig.check(&mut truth, &controller, Some("any")).unwrap();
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
fn per_view_segmenters_agree_on_one_thread_and_two() {
    let robot = sim_robot(0);
    let obs = robot.reset(8).unwrap();
    let classes = docir::segment::sim_export::sim_class_list(&env_config().palette).unwrap();
    let mut seg_cfg = SegmenterConfig::deploy_small(classes);
    seg_cfg.input_width = SIZE;
    seg_cfg.input_height = SIZE;
    let make = |seed| Segmenter::random(seg_cfg.clone(), seed, &Device::Cpu).unwrap();
    let mut masks = LearnedMasks::per_view(make(1), make(2));
    let two = masks.segment([&obs.base, &obs.wrist]).unwrap();
    masks.set_parallel(false);
    let one = masks.segment([&obs.base, &obs.wrist]).unwrap();
    assert_eq!(one, two);
    // The two views went through different models.
    let shared = LearnedMasks::shared(make(1))
        .segment([&obs.base, &obs.wrist])
        .unwrap();
    assert_eq!(shared[0], one[0]);
}
