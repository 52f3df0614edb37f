//! `SimRobot` through the traits: the scripted expert solves Pick through `SafeArm`, the
//! traits report what training observes, and latency / noise / frame drops behave as
//! configured and are seeded.
#![cfg(feature = "sim")]

use docir_robot::sim::{proprio_from, SimRobot, SimRobotConfig};
use docir_robot::{
    Arm, Camera, EeDeltaCommand, Error, ErrorKind, Gripper, GripperCommand, LimitStrategy, SafeArm,
    SafetyEnvelope,
};
use docir_sim::{EnvConfig, Expert, SimEnv};

fn env() -> SimEnv {
    SimEnv::new(EnvConfig::default()).unwrap()
}

fn robot(cfg: SimRobotConfig) -> SimRobot {
    SimRobot::new(env(), cfg, 7).unwrap()
}

#[test]
fn expert_solves_pick_through_the_envelope() {
    let robot = robot(SimRobotConfig::default());
    let env_cfg = robot.envelope_config(LimitStrategy::Error);
    let mut arm = SafeArm::new(
        robot.arm(),
        SafetyEnvelope::new(env_cfg).unwrap(),
        robot.clock(),
    );
    let mut gripper = robot.gripper();
    let mut base = robot.base_camera();
    let mut wrist = robot.wrist_camera();
    gripper.activate().unwrap();
    let mut expert = Expert::new();
    let max_step = robot.max_step_m();
    let mut frames = 0;
    while !robot.episode_done() {
        let a = robot.with_env(|e| expert.act(&e.ground_truth()));
        let stamp = arm.now_us();
        gripper
            .command(&GripperCommand::from_action(a.gripper))
            .unwrap();
        // Under `LimitStrategy::Error` any clamping would fail the episode here.
        arm.command_ee_delta(&EeDeltaCommand::from_action(a.delta, max_step, stamp))
            .unwrap();
        let fb = base.capture().unwrap();
        let fw = wrist.capture().unwrap();
        assert_eq!(fb.rgb, robot.observation().base.rgb);
        assert_eq!(fw.rgb, robot.observation().wrist.rgb);
        frames += 1;
        assert!(frames <= 200, "episode never ended");
    }
    assert!(frames > 10, "a pick takes more than {frames} steps");
    let last = robot.last_step().unwrap();
    assert!(last.info.success, "expert failed through SafeArm: {last:?}");
    assert!(gripper.state().unwrap().grasped);
    assert_eq!(arm.envelope().stats().refused, 0);
    // The episode is over: motion is refused until reset.
    let stamp = arm.now_us();
    let e = arm
        .command_ee_delta(&EeDeltaCommand::new([0.0; 3], stamp))
        .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::NotReady, "{e}");
    robot.reset(8).unwrap();
    assert!(!robot.episode_done());
}

#[test]
fn traits_yield_the_training_observation() {
    let robot = robot(SimRobotConfig::default());
    let mut arm = robot.arm();
    let mut gripper = robot.gripper();
    for k in 0..5 {
        gripper
            .command(&GripperCommand::from_action(if k > 2 { 1.0 } else { -1.0 }))
            .unwrap();
        arm.command_ee_delta(&EeDeltaCommand::new([0.01, -0.005, -0.01], 0))
            .unwrap();
    }
    let obs = robot.observation();
    let a = arm.state().unwrap();
    let g = gripper.state().unwrap();
    let p = proprio_from(&a, &g, obs.proprio.prev_action);
    assert_eq!(p, obs.proprio);
    assert_eq!(a.stamp_us, 5 * 50_000);
    // The last action as the env saw it: delta / max_step, gripper closing.
    let s = robot.max_step_m();
    let want = [0.01 / s, -0.005 / s, -0.01 / s, 1.0];
    for (x, y) in obs.proprio.prev_action.iter().zip(want) {
        assert!(
            (x - y).abs() < 1e-5,
            "{:?} vs {want:?}",
            obs.proprio.prev_action
        );
    }
    let mut seg = vec![0u16; 64 * 64];
    robot.base_camera().segmentation_into(&mut seg).unwrap();
    assert_eq!(seg, obs.base.seg);
}

#[test]
fn latency_delays_commands_by_k_steps() {
    let k = 2;
    let fast = robot(SimRobotConfig::default());
    let slow = robot(SimRobotConfig {
        latency_steps: k,
        ..Default::default()
    });
    let cmds: Vec<[f32; 3]> = (0..6).map(|i| [0.004 * i as f32, 0.006, -0.005]).collect();
    let (mut fa, mut sa) = (fast.arm(), slow.arm());
    let start = sa.state().unwrap().ee_pos;
    for (i, c) in cmds.iter().enumerate() {
        fa.command_ee_delta(&EeDeltaCommand::new(*c, 0)).unwrap();
        sa.command_ee_delta(&EeDeltaCommand::new(*c, 0)).unwrap();
        let s = sa.state().unwrap().ee_pos;
        if i < k {
            let moved: f32 = (0..3).map(|j| (s[j] - start[j]).abs()).sum();
            assert!(moved < 1e-4, "moved {moved} before the latency elapsed");
        }
    }
    // A slow robot given k extra zero commands ends where the fast one did.
    let slow2 = robot(SimRobotConfig {
        latency_steps: k,
        ..Default::default()
    });
    let mut s2 = slow2.arm();
    for c in &cmds {
        s2.command_ee_delta(&EeDeltaCommand::new(*c, 0)).unwrap();
    }
    for _ in 0..k {
        s2.command_ee_delta(&EeDeltaCommand::new([0.0; 3], 0))
            .unwrap();
    }
    let (pf, ps) = (fa.state().unwrap().ee_pos, s2.state().unwrap().ee_pos);
    for j in 0..3 {
        assert!((pf[j] - ps[j]).abs() < 2e-4, "{pf:?} vs {ps:?}");
    }
}

#[test]
fn noise_is_seeded_and_sized() {
    let cfg = SimRobotConfig {
        joint_noise_std: 0.01,
        ee_pos_noise_std: 0.002,
        seed: 3,
        ..Default::default()
    };
    let (r1, r2) = (robot(cfg), robot(cfg));
    let r3 = robot(SimRobotConfig { seed: 4, ..cfg });
    let truth = r1.observation().proprio;
    let (mut a1, mut a2, mut a3) = (r1.arm(), r2.arm(), r3.arm());
    let mut sq = 0.0f64;
    let n = 200;
    for _ in 0..n {
        let (s1, s2, s3) = (
            a1.state().unwrap(),
            a2.state().unwrap(),
            a3.state().unwrap(),
        );
        assert_eq!(s1, s2, "same seed, same noise");
        assert_ne!(s1.ee_pos, s3.ee_pos);
        sq += f64::from(s1.ee_pos[0] - truth.ee_pos[0]).powi(2);
    }
    let std = (sq / n as f64).sqrt();
    assert!((0.0014..0.0026).contains(&std), "measured std {std}");
    assert!(SimRobot::new(
        env(),
        SimRobotConfig {
            frame_drop_prob: 1.5,
            ..Default::default()
        },
        0
    )
    .is_err());
}

#[test]
fn frames_drop_at_the_configured_rate() {
    let cfg = SimRobotConfig {
        frame_drop_prob: 0.3,
        seed: 11,
        ..Default::default()
    };
    let count = |r: &SimRobot| {
        let mut cam = r.wrist_camera();
        let mut buf = vec![0u8; 64 * 64 * 3];
        (0..300)
            .map(|_| match cam.capture_into(&mut buf) {
                Ok(_) => false,
                Err(e) => {
                    assert_eq!(e.kind(), ErrorKind::FrameDropped);
                    true
                }
            })
            .collect::<Vec<_>>()
    };
    let (d1, d2) = (count(&robot(cfg)), count(&robot(cfg)));
    assert_eq!(d1, d2, "seeded");
    let drops = d1.iter().filter(|d| **d).count();
    assert!((60..120).contains(&drops), "{drops} of 300 dropped");
    let mut small = [0u8; 10];
    let e = robot(SimRobotConfig::default())
        .base_camera()
        .capture_into(&mut small)
        .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::InvalidCommand);
}
