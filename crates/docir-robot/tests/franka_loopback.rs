//! `FrankaArm` end to end over `OtgLoopback`: franka-rs's own 1 kHz trajectory generator in
//! virtual time, with an arm whose reported `O_T_EE` is offset from the frame its targets are
//! in (as franka-sim's is by 0.107 m). 20 Hz envelope-checked steps become a motion within the
//! velocity and acceleration limits that goes where it was sent; a reflex stops the robot,
//! surfaces, latches, and only an explicit recover() clears it; a cut link is noticed within
//! one control period; motion control runs only between start_motion and stop_motion.
#![cfg(feature = "franka")]

use core::time::Duration;

use docir_robot::franka::{FrankaArm, FrankaArmError, OtgLoopback};
use docir_robot::{
    Arm, Clock, EeDeltaCommand, EnvelopeConfig, Error, ErrorKind, LimitStrategy, SafeArm,
    SafeArmError, SafetyEnvelope,
};
use franka::OtgLimits;

const LIMITS: OtgLimits = OtgLimits {
    max_velocity: 0.3,
    max_acceleration: 1.0,
    max_jerk: 20.0,
};
const PERIOD_CYCLES: usize = 50;
/// franka-sim's `O_T_EE` (joint 7) lies 0.107 m above the model's flange when pointing down.
const REPORTED_OFFSET: [f64; 3] = [0.0, 0.0, 0.107];

/// The envelope's clock reads the loopback's virtual time.
struct LoopClock(OtgLoopback);
impl Clock for LoopClock {
    fn now_us(&mut self) -> u64 {
        self.0.now_us()
    }
}

type Rig = SafeArm<FrankaArm<OtgLoopback>, LoopClock>;

fn setup_at(start: [f64; 3]) -> (OtgLoopback, Rig) {
    let lb = OtgLoopback::new(start, LIMITS)
        .unwrap()
        .with_reported_offset(REPORTED_OFFSET);
    let env = SafetyEnvelope::new(EnvelopeConfig {
        strategy: LimitStrategy::Clamp,
        ..Default::default()
    })
    .unwrap();
    let arm = FrankaArm::new(lb.clone(), "loopback", Duration::from_millis(20));
    let mut arm = SafeArm::new(arm, env, LoopClock(lb.clone()));
    arm.start_motion().unwrap();
    (lb, arm)
}

fn setup() -> (OtgLoopback, Rig) {
    setup_at([0.45, 0.0, 0.3])
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn step(arm: &mut Rig, lb: &OtgLoopback, a: [f32; 3]) -> Result<(), SafeArmError<FrankaArmError>> {
    let now = arm.now_us();
    let r = arm.command_ee_delta(&EeDeltaCommand::from_action(a, 0.03, now));
    lb.advance(PERIOD_CYCLES);
    r
}

#[test]
fn policy_steps_become_a_limited_smooth_motion() {
    let (lb, mut arm) = setup();
    // 20 periods of full-speed policy output (+x, then diagonal), then silence.
    for k in 0..20 {
        let a = if k < 10 {
            [1.0, 0.0, 0.0]
        } else {
            [0.7, 0.7, -0.2]
        };
        step(&mut arm, &lb, a).unwrap();
        assert!(!arm.tick().unwrap());
    }
    lb.advance(3000);
    let trace = lb.trace();
    assert_eq!(trace.len(), 20 * PERIOD_CYCLES + 3000);
    let (mut vmax, mut amax, mut stepmax) = (0.0f64, 0.0f64, 0.0f64);
    let mut prev = [0.45, 0.0, 0.3];
    for (p, v, a) in &trace {
        vmax = vmax.max(norm(v));
        amax = amax.max(norm(a));
        stepmax = stepmax.max(norm(&[p[0] - prev[0], p[1] - prev[1], p[2] - prev[2]]));
        prev = *p;
    }
    assert!(
        vmax <= LIMITS.max_velocity * (1.0 + 1e-6),
        "peak speed {vmax}"
    );
    assert!(vmax > 0.1, "the arm should actually move: peak {vmax}");
    assert!(
        amax <= LIMITS.max_acceleration * (1.0 + 1e-6),
        "peak accel {amax}"
    );
    assert!(
        stepmax <= LIMITS.max_velocity * 1e-3 * (1.0 + 1e-6),
        "1 ms step {stepmax}"
    );
    // It settles on the last target, which never led the arm by more than the envelope's
    // 5 cm, whatever the 0.107 m between reported and model frames.
    let last = *lb.targets().last().unwrap();
    let end = lb.position();
    assert!(norm(&[end[0] - last[0], end[1] - last[1], end[2] - last[2]]) < 1e-4);
    assert!(
        end[0] > 0.55 && end[1] > 0.03,
        "moved along +x, then +y: {end:?}"
    );
    assert!((end[2] - 0.3).abs() < 0.08, "no drift in z: {end:?}");
}

#[test]
fn zero_actions_hold_the_pose_despite_the_reported_frame_offset() {
    // The runaway of issue 12: targets built on the reported O_T_EE climbed 0.107 m a step.
    let (lb, mut arm) = setup();
    for _ in 0..40 {
        step(&mut arm, &lb, [0.0; 3]).unwrap();
    }
    let end = lb.position();
    assert!(
        norm(&[end[0] - 0.45, end[1], end[2] - 0.3]) < 1e-9,
        "{end:?}"
    );
    assert!((arm.inner().reported_offset_m() - 0.107).abs() < 1e-9);
    // The state the envelope checks is the loop's frame, not the reported one.
    let s = arm.state().unwrap();
    assert!((s.ee_pos[2] - 0.3).abs() < 1e-6, "{s:?}");
    assert_eq!(s.target_pos, Some([0.45, 0.0, 0.3]));
}

#[test]
fn go_home_reaches_a_target_below_in_the_model_frame() {
    let (lb, mut arm) = setup_at([0.45, 0.0, 0.45]);
    let home = [0.5f32, 0.05, 0.22];
    for _ in 0..200 {
        let s = arm.state().unwrap();
        let d = [0, 1, 2].map(|i| home[i] - s.ee_pos[i]);
        let dist = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        if dist < 0.002 {
            break;
        }
        let k = (0.03f32.min(dist)) / dist / 0.03;
        step(&mut arm, &lb, d.map(|v| v * k)).unwrap();
    }
    let end = lb.position();
    assert!(
        norm(&[end[0] - 0.5, end[1] - 0.05, end[2] - 0.22]) < 0.003,
        "{end:?}"
    );
    assert_eq!(arm.envelope().stats().refused, 0);
}

#[test]
fn reflex_mid_motion_stops_surfaces_latches_and_recovers_on_request() {
    let (lb, mut arm) = setup();
    for _ in 0..5 {
        step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap();
    }
    lb.inject_reflex("cartesian_reflex: collision detected");
    let cycles_at_reflex = lb.trace().len();
    lb.advance(PERIOD_CYCLES);
    assert_eq!(
        lb.trace().len(),
        cycles_at_reflex,
        "robot stopped within the period"
    );
    let e = step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::DeviceFault, "{e}");
    assert!(e.to_string().contains("collision"), "{e}");
    // Latched: no automatic recovery; hold is harmless.
    let e = step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap_err();
    assert!(format!("{e:?}").contains("Stopped"), "{e:?}");
    arm.hold().unwrap();
    assert!(arm.inner().is_faulted());
    assert_eq!(lb.sessions().2, 0);
    // The caller asks for recovery; motion is started again explicitly.
    arm.recover().unwrap();
    assert_eq!(lb.sessions().2, 1);
    let e = step(&mut arm, &lb, [0.0, 1.0, 0.0]).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::NotReady, "{e}");
    arm.start_motion().unwrap();
    let before = lb.position();
    step(&mut arm, &lb, [0.0, 1.0, 0.0]).unwrap();
    lb.advance(2000);
    let after = lb.position();
    assert!(
        (after[1] - before[1] - 0.03).abs() < 1e-4,
        "{before:?} -> {after:?}"
    );
}

#[test]
fn a_cut_link_is_a_network_error_within_one_period() {
    let (lb, mut arm) = setup();
    step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap();
    lb.advance(20);
    lb.cut_link();
    lb.advance(PERIOD_CYCLES - 20);
    // The next period's step finds the state 30 ms old (> 20 ms) and stops.
    let e = step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    let text = e.to_string();
    assert!(
        text.contains("loopback") && text.contains("link lost"),
        "{text}"
    );
    assert_eq!(
        lb.targets().len(),
        1,
        "nothing sent after the link was lost"
    );
    assert!(!lb.trace().is_empty());
}

#[test]
fn watchdog_hold_retargets_the_arm_where_it_is() {
    let (lb, mut arm) = setup();
    step(&mut arm, &lb, [1.0, 0.0, 0.0]).unwrap();
    assert!(!arm.tick().unwrap());
    lb.advance(3 * PERIOD_CYCLES + 1);
    assert!(
        arm.tick().unwrap(),
        "watchdog fires after 150 ms of silence"
    );
    let held = *lb.targets().last().unwrap();
    let at = lb.position();
    assert_eq!(held, at);
}

#[test]
fn motion_runs_only_inside_a_session_and_ends_cleanly() {
    let lb = OtgLoopback::new([0.45, 0.0, 0.3], LIMITS).unwrap();
    let mut raw = FrankaArm::new(lb.clone(), "loopback", Duration::from_millis(20));
    // Before start_motion: state reads work, commands are refused, nothing moves.
    assert!(raw.state().unwrap().target_pos.is_none());
    let e = raw
        .command_ee_delta(&EeDeltaCommand::new([0.01, 0.0, 0.0], 0))
        .unwrap_err();
    assert!(matches!(e, FrankaArmError::NotStarted), "{e}");
    raw.start_motion().unwrap();
    let e = raw
        .command_ee_delta(&EeDeltaCommand::new([f32::NAN, 0.0, 0.0], 0))
        .unwrap_err();
    assert!(matches!(e, FrankaArmError::Rejected(_)), "{e}");
    assert!(lb.targets().is_empty());
    raw.command_ee_delta(&EeDeltaCommand::new([0.01, 0.0, 0.0], 0))
        .unwrap();
    lb.advance(PERIOD_CYCLES);
    raw.stop_motion().unwrap();
    assert_eq!(lb.sessions(), (1, 1, 0));
    // Dropping an arm mid-session ends it the same way.
    raw.start_motion().unwrap();
    drop(raw);
    assert_eq!(lb.sessions(), (2, 2, 0));
}
