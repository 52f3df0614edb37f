//! `FrankaArm` against franka-sim (an FR3 FCI server on MuJoCo, protocol v10) over loopback:
//! connecting sets the TCP and moves nothing; envelope-checked 20 Hz steps reach a point in
//! the model's frame, also on a robot whose reported `O_T_EE` is elsewhere, and finish
//! cleanly; a killed or frozen simulator is a network error naming the robot within one
//! control period, and nothing hangs; a port that accepts and never answers fails within the
//! connect deadline.
//!
//! Needs the simulator: run `bash scripts/test-peers.sh` once (it makes `.venv-peers/` with
//! franka-sim and `.venv-peers/fr3.xml`, the arm's MJCF). `DOCIR_PEERS_PYTHON` and
//! `DOCIR_FR3_MJCF` override where they are. Without them these tests fail, never skip.
//!
//! libfranka's port is fixed (1337), so every simulator binds its own loopback address
//! 127.0.P.N (P from the process id, N from a counter). The tests take turns all the same
//! (`one_at_a_time`): a Python MuJoCo simulator each, streaming state at 1 kHz, on a 2-core CI
//! machine stalled a stream past the driver's 20 ms state deadline now and then.
#![cfg(feature = "franka")]

use core::sync::atomic::{AtomicBool, Ordering};
use core::time::Duration;
use std::net::TcpListener;
use std::sync::Arc;
use std::thread;
use std::time::Instant;

use docir::robot::franka::{FrankaArm, FrankaArmError, FrankaConfig, FrankaLoop, RealtimeConfig};
use docir::robot::{
    Arm, ArmState, EeDeltaCommand, EnvelopeConfig, Error, ErrorKind, LimitStrategy, SafeArm,
    SafeArmError, SafetyEnvelope, StdClock,
};

/// Serialises the tests (see the module docs).
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TURN.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// One control period of the policy loop (20 Hz).
const PERIOD: Duration = Duration::from_millis(50);
/// Robotiq 2F-140 TCP the driver sets by default: 0.214 m past the flange, yawed −π/4.
const TCP_DEPTH_M: f64 = 0.214;
const TCP_YAW: f64 = -core::f64::consts::FRAC_PI_4;
/// franka-sim reports `O_T_EE` at link 7, 0.107 m short of the served URDF's flange.
const SIM_FLANGE_GAP_M: f64 = 0.107;

mod common;
use common::{fresh_host, Sim};

// ---------------------------------------------------------------------------------------
// The arm

fn config() -> FrankaConfig {
    FrankaConfig {
        realtime: RealtimeConfig::Ignore,
        ..Default::default()
    }
}

fn connect(sim: &Sim) -> FrankaArm<FrankaLoop> {
    let t = Instant::now();
    let arm = FrankaArm::connect(&sim.host, config())
        .unwrap_or_else(|e| panic!("connect to {}: {e}; sim log:\n{}", sim.host, sim.log()));
    eprintln!("connected to {} in {:?}", sim.host, t.elapsed());
    arm
}

type Rig = SafeArm<FrankaArm<FrankaLoop>, StdClock>;

/// The default envelope (x 0.2–0.8, y ±0.4, z 0–0.7 m), which contains franka-sim's start
/// pose TCP (about (0.55, 0, 0.41) m), clamping silently.
fn envelope() -> EnvelopeConfig {
    EnvelopeConfig {
        strategy: LimitStrategy::Clamp,
        ..Default::default()
    }
}

fn rig(arm: FrankaArm<FrankaLoop>) -> Rig {
    SafeArm::new(
        arm,
        SafetyEnvelope::new(envelope()).unwrap(),
        StdClock::new(),
    )
}

/// Sleeps until `*next`, then moves it one period on (real-time 20 Hz pacing).
fn pace(next: &mut Instant) {
    let now = Instant::now();
    if *next > now {
        thread::sleep(*next - now);
    }
    *next += PERIOD;
}

fn step(arm: &mut Rig, delta: [f32; 3]) -> Result<ArmState, SafeArmError<FrankaArmError>> {
    let s = arm.state()?;
    let now = arm.now_us();
    arm.command_ee_delta(&EeDeltaCommand::new(delta, now))?;
    Ok(s)
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

// ---------------------------------------------------------------------------------------
// Independent kinematics: the Franka arm's published (modified) Denavit–Hartenberg table,
// the same for the Panda and the FR3, to check the reported TCP without franka-rs's model.

type Mat4 = [[f64; 4]; 4];

fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut o = [[0.0; 4]; 4];
    for (r, row) in o.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[r][k] * b[k][c]).sum();
        }
    }
    o
}

/// Craig's convention: RotX(α) · TransX(a) · RotZ(θ) · TransZ(d).
fn dh(alpha: f64, a: f64, d: f64, theta: f64) -> Mat4 {
    let (ca, sa, ct, st) = (alpha.cos(), alpha.sin(), theta.cos(), theta.sin());
    [
        [ct, -st, 0.0, a],
        [st * ca, ct * ca, -sa, -d * sa],
        [st * sa, ct * sa, ca, d * ca],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// Base → flange (link 8) at joint angles `q`.
fn flange(q: &[f32; 7]) -> Mat4 {
    use core::f64::consts::FRAC_PI_2 as H;
    let table = [
        (0.0, 0.0, 0.333),
        (-H, 0.0, 0.0),
        (H, 0.0, 0.316),
        (H, 0.0825, 0.0),
        (-H, -0.0825, 0.384),
        (H, 0.0, 0.0),
        (H, 0.088, 0.0),
    ];
    let mut t = dh(0.0, 0.0, 0.0, 0.0);
    for (i, (alpha, a, d)) in table.iter().enumerate() {
        t = mul(&t, &dh(*alpha, *a, *d, f64::from(q[i])));
    }
    mul(&t, &dh(0.0, 0.0, 0.107, 0.0))
}

/// Rotation matrix of a unit quaternion `[w, x, y, z]`.
fn rot(q: &[f32; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q.map(f64::from);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

// ---------------------------------------------------------------------------------------
// Tests

#[test]
fn connect_sets_the_tcp_and_moves_nothing() {
    let _turn = one_at_a_time();
    let sim = Sim::start(None);
    let mut arm = connect(&sim);
    let first = arm.state().unwrap();
    eprintln!("start TCP {:?}", first.ee_pos);
    let mut drift = 0.0f32;
    for _ in 0..5 {
        thread::sleep(Duration::from_millis(40));
        let s = arm.state().unwrap();
        assert_eq!(s.target_pos, None, "no motion control after connect");
        drift = drift.max(dist(&s.ee_pos, &first.ee_pos));
    }
    assert!(drift < 1e-3, "TCP moved {drift} m after connect");

    // The TCP is 0.214 m along the flange's z, yawed −π/4 (F_T_EE as set), the flange
    // being where the served URDF puts it at the measured joints.
    let f = flange(&first.q);
    let want_p: [f64; 3] = core::array::from_fn(|r| f[r][3] + TCP_DEPTH_M * f[r][2]);
    let got_p = first.ee_pos.map(f64::from);
    let gap_p = (0..3)
        .map(|i| (got_p[i] - want_p[i]).abs())
        .fold(0.0, f64::max);
    assert!(
        gap_p < 2e-4,
        "TCP {got_p:?} is not 0.214 m past the flange: want {want_p:?}"
    );
    let (c, s) = (TCP_YAW.cos(), TCP_YAW.sin());
    let yaw = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let got_r = rot(&first.ee_quat);
    let mut gap_r = 0.0f64;
    for r in 0..3 {
        for col in 0..3 {
            let want: f64 = (0..3).map(|k| f[r][k] * yaw[k][col]).sum();
            gap_r = gap_r.max((got_r[r][col] - want).abs());
        }
    }
    assert!(
        gap_r < 1e-3,
        "TCP orientation off by {gap_r} (rotation element)"
    );
    // franka-sim reports O_T_EE at link 7 (· F_T_EE): 0.107 m from the model's TCP.
    assert!(
        (arm.reported_offset_m() - SIM_FLANGE_GAP_M).abs() < 1e-3,
        "reported O_T_EE is {} m from the TCP, franka-sim's gap is {SIM_FLANGE_GAP_M}",
        arm.reported_offset_m()
    );

    drop(arm);
    let log = sim.log();
    assert!(
        log.contains("Handling SetNEToEE command"),
        "the driver did not set the TCP; log:\n{log}"
    );
    assert!(
        !log.contains("Received Move command") && !log.contains("Processing command: kMove"),
        "connecting started a motion; log:\n{log}"
    );
}

/// Goes from franka-sim's start pose to start + (5, 5, −8) cm at 20 Hz through the envelope.
fn go_home(reported_offset: Option<[f64; 3]>) {
    let sim = Sim::start(reported_offset);
    let mut arm = rig(connect(&sim));
    let start = arm.state().unwrap().ee_pos;
    eprintln!("start TCP {start:?}");
    let b = arm.envelope().effective_box();
    assert!(
        (0..3).all(|i| start[i] > b.min[i] && start[i] < b.max[i]),
        "franka-sim's start TCP {start:?} is outside the envelope {b:?}"
    );
    let margin = 0.02;
    let home: [f32; 3] = core::array::from_fn(|i| {
        (start[i] + [0.05, 0.05, -0.08][i]).clamp(b.min[i] + margin, b.max[i] - margin)
    });
    arm.start_motion().unwrap();
    let t0 = Instant::now();
    let mut next = Instant::now();
    let (mut steps, mut zmax, mut reached) = (0, start[2], None);
    while steps < 200 {
        pace(&mut next);
        let s = arm
            .state()
            .unwrap_or_else(|e| panic!("{e}; log:\n{}", sim.log()));
        zmax = zmax.max(s.ee_pos[2]);
        if dist(&s.ee_pos, &home) < 0.01 {
            reached = Some(s.ee_pos);
            break;
        }
        // Towards home from the controller's own target, at most 1.2 cm a period
        // (0.24 m/s, under the loop's 0.3 m/s).
        let a = s.anchor();
        let d: [f32; 3] = core::array::from_fn(|i| home[i] - a[i]);
        let n = dist(&home, &a);
        let k = if n > 0.012 { 0.012 / n } else { 1.0 };
        let now = arm.now_us();
        arm.command_ee_delta(&EeDeltaCommand::new(d.map(|v| v * k), now))
            .unwrap_or_else(|e| panic!("step {steps}: {e}; log:\n{}", sim.log()));
        steps += 1;
    }
    let offset = arm.inner().reported_offset_m();
    eprintln!(
        "home {home:?}: reached {reached:?} after {steps} steps ({:?}); max z {zmax}, \
         reported O_T_EE {offset:.4} m from the TCP; envelope {:?}",
        t0.elapsed(),
        arm.envelope().stats()
    );
    assert!(
        reached.is_some(),
        "not within 1 cm of {home:?} after {steps} steps"
    );
    assert_eq!(arm.envelope().stats().refused, 0);
    assert!(
        zmax <= start[2] + 0.02,
        "the TCP rose to z = {zmax} from {} (runaway)",
        start[2]
    );
    let d = reported_offset.unwrap_or([0.0; 3]);
    let want_gap = (d[0].powi(2) + d[1].powi(2) + (d[2] - SIM_FLANGE_GAP_M).powi(2)).sqrt();
    assert!(
        (offset - want_gap).abs() < 2e-3,
        "reported O_T_EE {offset} m from the TCP, the simulated robot's gap is {want_gap}"
    );

    let t = Instant::now();
    arm.stop_motion()
        .unwrap_or_else(|e| panic!("stop_motion: {e}; log:\n{}", sim.log()));
    eprintln!("stop_motion took {:?}", t.elapsed());
    assert!(
        sim.wait_for_log("Sent Move success response", Duration::from_secs(2)),
        "no clean finish of the motion; log:\n{}",
        sim.log()
    );
    let log = sim.log();
    for line in log
        .lines()
        .filter(|l| l.contains(" WARNING ") || l.contains(" ERROR "))
    {
        eprintln!("sim: {line}");
    }
    assert!(
        !log.contains("communication_constraints_violation")
            && !log.contains("aborting the motion"),
        "the motion was aborted; log:\n{log}"
    );
}

#[test]
fn go_home_reaches_the_target_in_the_model_frame() {
    let _turn = one_at_a_time();
    go_home(None);
}

#[test]
fn go_home_reaches_the_target_on_a_robot_whose_reported_frame_differs() {
    let _turn = one_at_a_time();
    go_home(Some([0.0, 0.0, 0.05]));
}

/// Runs 20 Hz zero steps for 0.5 s, then `cut` (returns when it happened) and steps on until
/// the first failure; returns it, how long after the cut it came, and how many steps passed.
fn step_until_failure(
    sim: &mut Sim,
    arm: &mut Rig,
    cut: impl FnOnce(&mut Sim) -> Instant,
) -> (SafeArmError<FrankaArmError>, Duration, usize) {
    arm.start_motion().unwrap();
    let mut next = Instant::now();
    for k in 0..10 {
        pace(&mut next);
        step(arm, [0.0; 3]).unwrap_or_else(|e| panic!("step {k}: {e}; log:\n{}", sim.log()));
    }
    let cut_at = cut(sim);
    for k in 0..40 {
        pace(&mut next);
        if let Err(e) = step(arm, [0.0; 3]) {
            return (e, cut_at.elapsed(), k);
        }
    }
    panic!("the arm kept accepting commands 2 s after the link was cut");
}

fn assert_network_error(e: &SafeArmError<FrankaArmError>, host: &str) {
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(
        matches!(e, SafeArmError::Arm(FrankaArmError::Network { .. })),
        "{e}"
    );
    assert!(e.to_string().contains(host), "{e} does not name {host}");
}

#[test]
fn killing_the_simulator_is_a_network_error_within_one_period() {
    let _turn = one_at_a_time();
    let t0 = Instant::now();
    let mut sim = Sim::start(None);
    let host = sim.host.clone();
    let mut arm = rig(connect(&sim));
    let (e, after, steps) = step_until_failure(&mut sim, &mut arm, Sim::kill_hard);
    eprintln!("killed: first failure {after:?} after the kill, {steps} steps passed: {e}");
    assert_network_error(&e, &host);
    assert!(
        after <= PERIOD + Duration::from_millis(20),
        "the link loss surfaced {after:?} after the kill"
    );
    let t = Instant::now();
    arm.stop_motion().unwrap();
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "stop_motion took {:?}",
        t.elapsed()
    );
    // Still an error (latched), and quickly.
    let t = Instant::now();
    assert!(step(&mut arm, [0.0; 3]).is_err());
    assert!(t.elapsed() < Duration::from_millis(500));
    drop(arm);
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
}

#[test]
fn stop_motion_after_an_error_does_not_hang() {
    let _turn = one_at_a_time();
    // A frozen simulator (SIGSTOP): the TCP connection stays open and the state stream just
    // stops, as with a pulled cable; only the state's age shows it.
    let t0 = Instant::now();
    let mut sim = Sim::start(None);
    let host = sim.host.clone();
    let mut arm = rig(connect(&sim));
    let (e, after, steps) = step_until_failure(&mut sim, &mut arm, |s| {
        let t = Instant::now();
        s.signal("-STOP");
        t
    });
    eprintln!("frozen: first failure {after:?} after SIGSTOP, {steps} steps passed: {e}");
    assert_network_error(&e, &host);
    assert!(
        after <= PERIOD + Duration::from_millis(20),
        "the link loss surfaced {after:?} after the freeze"
    );
    let t = Instant::now();
    let r = arm.stop_motion();
    eprintln!("stop_motion after the error: {r:?} in {:?}", t.elapsed());
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "stop_motion took {:?}",
        t.elapsed()
    );
    let t = Instant::now();
    assert!(arm.hold().is_ok(), "a stopped robot holds");
    assert!(step(&mut arm, [0.0; 3]).is_err(), "the error latches");
    drop(arm);
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "{:?}",
        t.elapsed()
    );
    sim.signal("-CONT");
    assert!(t0.elapsed() < Duration::from_secs(10), "{:?}", t0.elapsed());
}

#[test]
fn a_port_that_accepts_and_never_answers_fails_within_the_deadline() {
    let _turn = one_at_a_time();
    let host = fresh_host();
    let listener = TcpListener::bind((host.as_str(), 1337)).unwrap();
    listener.set_nonblocking(true).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let quit = Arc::clone(&done);
    let acceptor = thread::spawn(move || {
        let mut held = Vec::new();
        while !quit.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((s, _)) => held.push(s),
                Err(_) => thread::sleep(Duration::from_millis(5)),
            }
        }
        held.len()
    });
    let cfg = FrankaConfig {
        connect_timeout: Duration::from_secs(1),
        ..config()
    };
    let t = Instant::now();
    let r = FrankaArm::connect(&host, cfg);
    let took = t.elapsed();
    done.store(true, Ordering::Relaxed);
    let accepted = acceptor.join().unwrap();
    let e = r.expect_err("connected to a peer that never answers");
    eprintln!("silent peer: {e} after {took:?} ({accepted} connection(s) accepted)");
    assert!(accepted >= 1, "the driver never connected");
    assert!(
        matches!(e.kind(), ErrorKind::Disconnected | ErrorKind::Timeout),
        "{e}"
    );
    assert!(e.to_string().contains("no answer"), "{e}");
    assert!(e.to_string().contains(&host), "{e} does not name {host}");
    assert!(took < Duration::from_millis(1500), "took {took:?}");
}
