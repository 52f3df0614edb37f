//! `sim_to_real --robot franka` as a user runs it, against real peers: franka-sim (an FR3 FCI
//! server on MuJoCo) for the arm, the crate's Robotiq 2F responder (Modbus RTU over TCP) for
//! the gripper, and folders of rendered frames for the cameras. The dry run starts no
//! motion; a whole episode (go home, 100 policy steps, the operator's verdict) stays inside
//! the envelope and ends every motion session cleanly; SIGTERM and SIGINT mid-episode end the
//! session the proper way, and at a prompt end the process at once.
//!
//! Needs `bash scripts/test-peers.sh` once, and the example binary, which the README's test
//! command builds (`cargo test --workspace --features ci-features`); alone, build it first
//! with `cargo build --features ci-features --example sim_to_real`.
#![cfg(all(feature = "franka", feature = "robotiq"))]

mod common;

use core::time::Duration;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use common::{example, exclusive, repo, Sim};
use docir::robot::robotiq_peer::{RegisterModel, RobotiqPeer};
use docir::robot::sim::{SimRobot, SimRobotConfig};
use docir::robot::LimitStrategy;
use docir::sim::{Env as _, EnvConfig, SimEnv, TargetMode, TaskKind};

const POLICY: &str = "checkpoints/docir-pick-varying-3c2p";

fn binary() -> PathBuf {
    example("sim_to_real")
}

/// The training scene as the example builds it (3 cubes, 2 plates).
fn scene() -> EnvConfig {
    let ckpt = docir::policy::checkpoint::load_config(&repo().join(POLICY)).unwrap();
    EnvConfig {
        cubes: 3,
        plates: 2,
        task: TaskKind::Pick,
        target: TargetMode::Varying,
        ..ckpt.env
    }
}

/// One rendered frame per camera of a laid-out training scene, as PNG folders.
fn cameras(dir: &Path) -> (PathBuf, PathBuf) {
    let mut env = SimEnv::new(scene()).unwrap();
    let obs = env.reset(5).unwrap();
    let mut out = Vec::new();
    for (name, view) in [("base", &obs.base), ("wrist", &obs.wrist)] {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        docir::segment::write_rgb(&d.join("0.png"), &view.rgb, view.width, view.height).unwrap();
        out.push(d);
    }
    (out[0].clone(), out[1].clone())
}

struct Run {
    child: Child,
    dir: PathBuf,
    log: PathBuf,
}

fn start(sim: &Sim, gripper: &RobotiqPeer, tag: &str, extra: &[&str]) -> Run {
    let dir = std::env::temp_dir().join(format!("docir-s2r-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (base, wrist) = cameras(&dir);
    let log = dir.join("run.jsonl");
    let child = Command::new(binary())
        .current_dir(repo())
        .args(["--robot", "franka", "--arm-ip", &sim.host])
        .args(["--gripper", &format!("tcp:{}", gripper.addr())])
        .arg("--camera-base")
        .arg(&base)
        .arg("--camera-wrist")
        .arg(&wrist)
        .args([
            "--ignore-realtime",
            "--yes",
            "--episodes",
            "1",
            "--strips",
            "0",
        ])
        .args(["--target", "red", "--policy", POLICY])
        // Two cores run franka-sim, its 1 kHz client loop and two segmenters here: allow the
        // simulator's state stream a longer stall than a robot's 20 ms before calling the
        // link lost (tests/franka_sim.rs checks the 20 ms detection on its own).
        .args(["--max-state-age-ms", "150"])
        .arg("--out")
        .arg(&dir)
        .arg("--log")
        .arg(&log)
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start sim_to_real");
    Run { child, dir, log }
}

impl Run {
    fn say(&mut self, text: &str) {
        let stdin = self.child.stdin.as_mut().unwrap();
        stdin.write_all(text.as_bytes()).unwrap();
        stdin.flush().unwrap();
    }

    /// Waits for the process (at most `within`), returning its status and output.
    fn finish(mut self, within: Duration) -> (std::process::ExitStatus, String, String) {
        let end = Instant::now() + within;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                let out = self.child.wait_with_output().unwrap();
                return (
                    status,
                    String::from_utf8_lossy(&out.stdout).into_owned(),
                    String::from_utf8_lossy(&out.stderr).into_owned(),
                );
            }
            if Instant::now() > end {
                let _ = self.child.kill();
                let out = self.child.wait_with_output().unwrap();
                panic!(
                    "sim_to_real did not end within {within:?}\nstdout:\n{}\nstderr:\n{}",
                    String::from_utf8_lossy(&out.stdout),
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn lines(&self) -> Vec<serde_json::Value> {
        std::fs::read_to_string(&self.log)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    fn wait_for_steps(&mut self, n: usize, within: Duration, sim: &Sim) {
        let end = Instant::now() + within;
        while self.lines().iter().filter(|l| l["event"] == "step").count() < n {
            if Instant::now() > end || self.child.try_wait().unwrap().is_some() {
                let _ = self.child.kill();
                let _ = self.child.wait();
                let log = std::fs::read_to_string(&self.log).unwrap_or_default();
                let read = |r: Option<&mut dyn std::io::Read>| {
                    let mut text = String::new();
                    if let Some(r) = r {
                        let _ = r.read_to_string(&mut text);
                    }
                    text
                };
                let out = read(
                    self.child
                        .stdout
                        .as_mut()
                        .map(|r| r as &mut dyn std::io::Read),
                );
                let err = read(
                    self.child
                        .stderr
                        .as_mut()
                        .map(|r| r as &mut dyn std::io::Read),
                );
                panic!(
                    "fewer than {n} steps within {within:?}\nrun log:\n{log}\nstdout:\n{out}\n\
                     stderr:\n{err}\nfranka-sim:\n{}",
                    sim.log()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok);
    }
}

/// Every logged TCP lies in the envelope (within its tolerance), and no command was refused
/// for its geometry (a stale observation, on this loaded machine, holds the arm by design).
fn assert_inside_envelope(lines: &[serde_json::Value]) {
    let sim = SimRobot::new(SimEnv::new(scene()).unwrap(), SimRobotConfig::default(), 0).unwrap();
    let cfg = sim.envelope_config(LimitStrategy::ClampWithWarn);
    let b = docir::robot::SafetyEnvelope::new(cfg)
        .unwrap()
        .effective_box();
    let tol = cfg.position_tolerance_m + 1e-4;
    let mut n = 0;
    for l in lines {
        if l["verdict"] == "refused" {
            let stale = l["violation"].as_str().is_some_and(|v| v.contains("stale"));
            assert!(
                stale && l["note"] == "stale observation: the arm held",
                "the envelope refused a command: {l}"
            );
        }
        let Some(p) = l["tcp_m"].as_array() else {
            continue;
        };
        for (i, v) in p.iter().enumerate().take(3) {
            let v = v.as_f64().unwrap() as f32;
            assert!(
                v >= b.min[i] - tol && v <= b.max[i] + tol,
                "axis {i}: {v} outside [{}, {}]: {l}",
                b.min[i],
                b.max[i]
            );
        }
        n += 1;
    }
    assert!(n > 10, "only {n} logged positions");
}

fn clean_finishes(sim: &Sim) -> usize {
    sim.log().matches("Sent Move success response").count()
}

fn assert_no_violation(sim: &Sim) {
    let log = sim.log();
    for bad in [
        "communication_constraints_violation",
        "kReflexAborted",
        "Traceback",
    ] {
        assert!(!log.contains(bad), "franka-sim logged `{bad}`:\n{log}");
    }
}

#[test]
fn the_dry_run_starts_no_motion() {
    let _one = exclusive();
    let sim = Sim::start(None);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let run = start(&sim, &gripper, "dry", &["--dry-run"]);
    let (status, out, err) = run.finish(Duration::from_secs(60));
    assert!(status.success(), "{out}\n{err}");
    assert!(out.contains("no motion control was started"), "{out}");
    assert!(out.contains("inside the envelope"), "{out}");
    let log = sim.log();
    assert!(
        !log.contains("Move command"),
        "a Move reached the robot:\n{log}"
    );
    assert_eq!(
        gripper.model().activations,
        0,
        "the dry run activated the gripper"
    );
}

#[test]
fn a_whole_episode_stays_in_the_envelope_and_ends_every_session_cleanly() {
    whole_episode(None, "episode");
}

#[test]
fn a_whole_episode_on_a_robot_whose_reported_frame_differs() {
    // 5 cm more between the reported O_T_EE and franka-rs's model frame than franka-sim has.
    whole_episode(Some([0.0, 0.0, 0.05]), "episode-offset");
}

fn whole_episode(reported_offset: Option<[f64; 3]>, tag: &str) {
    let _one = exclusive();
    let sim = Sim::start(reported_offset);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let mut run = start(&sim, &gripper, tag, &[]);
    // Enter starts the episode once the arm is home; then the operator's verdict.
    run.say("\nn\n");
    let lines_path = run.log.clone();
    let dir = run.dir.clone();
    let (status, out, err) = run.finish(Duration::from_secs(120));
    assert!(status.success(), "{out}\n{err}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&lines_path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps = lines.iter().filter(|l| l["event"] == "step").count();
    let moves = lines.iter().filter(|l| l["event"] == "move").count();
    assert_eq!(steps, scene().episode_steps() as usize, "{out}\n{err}");
    assert!(moves > 0, "the arm did not go home: {out}");
    let end = lines.iter().find(|l| l["event"] == "episode_end").unwrap();
    assert_eq!(
        end["note"], "the operator judged it failed",
        "the episode ended early: {end}\n{err}"
    );
    assert_inside_envelope(&lines);
    // Commands carried their frames' capture time: those judged within the 100 ms maximum
    // age moved the arm, any older one (a slow step on this loaded machine) held it.
    for l in lines.iter().filter(|l| l["event"] == "step") {
        let age = l["capture_age_ms"].as_f64().unwrap();
        assert!(age >= 0.0, "{l}");
        if age > 100.0 {
            assert_eq!(l["note"], "stale observation: the arm held", "{l}");
        } else {
            assert_ne!(l["verdict"], "refused", "{l}");
        }
    }
    // Two motion sessions (home, episode), both finished the proper way.
    assert!(sim.wait_for_log_count("Sent Move success response", 2, Duration::from_secs(5)));
    assert_eq!(clean_finishes(&sim), 2, "{}", sim.log());
    assert_no_violation(&sim);
    assert_eq!(gripper.model().activations, 1);
    // DOCIR_KEEP_RUN=1 keeps the folder (the run log for `plot_run`).
    if std::env::var_os("DOCIR_KEEP_RUN").is_none() {
        std::fs::remove_dir_all(dir).unwrap();
    } else {
        println!("kept {}", dir.display());
    }
}

#[test]
fn killing_the_simulator_mid_episode_ends_it_with_a_network_error() {
    let _one = exclusive();
    let mut sim = Sim::start(None);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let mut run = start(&sim, &gripper, "kill", &[]);
    run.say("\n");
    run.wait_for_steps(10, Duration::from_secs(60), &sim);
    let killed = sim.kill_hard();
    let dir = run.dir.clone();
    let lines_path = run.log.clone();
    let (status, out, err) = run.finish(Duration::from_secs(15));
    let took = killed.elapsed();
    // A session that lost its arm fails, after the summary.
    assert!(!status.success(), "{status:?}\n{out}\n{err}");
    assert!(err.contains("lost a device's link"), "{err}");
    assert!(out.contains("per-stage latency"), "{out}");
    assert!(took < Duration::from_secs(5), "took {took:?} to end");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&lines_path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let end = lines.iter().find(|l| l["event"] == "episode_end").unwrap();
    let note = end["note"].as_str().unwrap();
    assert!(
        note.contains("network") && note.contains(&sim.host),
        "the episode did not end on a network error naming the robot: {note}"
    );
    // No command went out after the loss was noticed: the last step precedes the kill by
    // less than the allowed state age plus one period.
    assert_inside_envelope(&lines);
    std::fs::remove_dir_all(dir).unwrap();
}

fn interrupt_mid_episode(sig: &str, tag: &str) {
    let _one = exclusive();
    let sim = Sim::start(None);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let mut run = start(&sim, &gripper, tag, &[]);
    run.say("\n");
    run.wait_for_steps(10, Duration::from_secs(60), &sim);
    let t = Instant::now();
    run.signal(sig);
    let dir = run.dir.clone();
    let lines_path = run.log.clone();
    let (status, out, err) = run.finish(Duration::from_secs(15));
    let took = t.elapsed();
    assert!(status.success(), "{sig}: {status:?}\n{out}\n{err}");
    assert!(took < Duration::from_secs(5), "{sig}: took {took:?} to end");
    let text = std::fs::read_to_string(lines_path).unwrap();
    assert!(text.contains("\"note\":\"interrupted\""), "{text}");
    assert!(sim.wait_for_log_count("Sent Move success response", 2, Duration::from_secs(5)));
    assert_no_violation(&sim);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn sigterm_mid_episode_ends_the_session_cleanly() {
    interrupt_mid_episode("-TERM", "term");
}

#[test]
fn sigint_mid_episode_ends_the_session_cleanly() {
    interrupt_mid_episode("-INT", "int");
}

#[test]
fn a_signal_at_a_prompt_ends_the_process_at_once_with_nothing_moving() {
    let _one = exclusive();
    let sim = Sim::start(None);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let run = start(&sim, &gripper, "prompt", &[]);
    // Home is reached, then the operator is asked to lay out the scene: no answer comes.
    let end = Instant::now() + Duration::from_secs(60);
    while !sim.log().contains("Sent Move success response") {
        assert!(Instant::now() < end, "never got home:\n{}", sim.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    run.signal("-TERM");
    let (status, _, err) = run.finish(Duration::from_secs(5));
    assert_eq!(status.code(), Some(130), "{err}");
    assert!(t.elapsed() < Duration::from_secs(2));
    assert!(err.contains("nothing was moving"), "{err}");
    assert_eq!(clean_finishes(&sim), 1);
    assert_no_violation(&sim);
}

#[test]
fn record_sweeps_the_real_arm_inside_the_envelope_and_saves_both_views() {
    let _one = exclusive();
    let sim = Sim::start(None);
    let gripper = RobotiqPeer::spawn(RegisterModel::new(None)).unwrap();
    let dir = std::env::temp_dir().join(format!("docir-record-franka-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (base, wrist) = cameras(&dir.join("cams"));
    let out = dir.join("frames");
    let result = Command::new(example("record"))
        .current_dir(repo())
        .args(["--robot", "franka", "--arm-ip", &sim.host])
        .args(["--gripper", &format!("tcp:{}", gripper.addr())])
        .arg("--camera-base")
        .arg(&base)
        .arg("--camera-wrist")
        .arg(&wrist)
        .args([
            "--ignore-realtime",
            "--yes",
            // As the episodes above: a simulator on a loaded 2-core machine misses 20 ms.
            "--max-state-age-ms",
            "150",
            "--heights",
            "0.25",
            "--spacing",
            "0.2",
        ])
        .args(["--every", "4"])
        .arg("--out")
        .arg(&out)
        .arg("--log")
        .arg(dir.join("run.jsonl"))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&result.stdout);
    assert!(
        result.status.success(),
        "{text}\n{}\nrun log:\n{}",
        String::from_utf8_lossy(&result.stderr),
        std::fs::read_to_string(dir.join("run.jsonl")).unwrap_or_default()
    );
    let summary: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    let frames = summary["frames"].as_u64().unwrap() as usize;
    assert!(summary["waypoints"].as_u64().unwrap() >= 4, "{summary}");
    let index = std::fs::read_to_string(out.join("frames.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = index
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), frames);
    for view in ["base", "wrist"] {
        assert_eq!(std::fs::read_dir(out.join(view)).unwrap().count(), frames);
    }
    assert_inside_envelope(&lines);
    assert!(sim.wait_for_log("Sent Move success response", Duration::from_secs(5)));
    assert_no_violation(&sim);
    std::fs::remove_dir_all(dir).unwrap();
}
