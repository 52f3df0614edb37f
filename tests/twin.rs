//! `sim_to_real --robot twin` against the MuJoCo twin of the rig (`twin/`): the real drivers
//! (franka-rs over FCI, the Robotiq Modbus driver, HTTP cameras) drive the twin's physics,
//! and the twin's judge decides each episode. Faults are injected through the twin's
//! `POST /fault`: a killed camera server and frames that stop updating. Needs the twin's
//! venv: `bash scripts/twin-setup.sh`.
#![cfg(all(feature = "franka", feature = "robotiq", feature = "http"))]

mod common;

use common::{example, exclusive, fresh_host, repo};
use core::time::Duration;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Instant;

/// The HTTP camera's frame-age limit (`HttpCameraConfig::default`), ms.
const MAX_FRAME_AGE_MS: f64 = 150.0;
/// The control period of the runs, ms.
const PERIOD_MS: f64 = 50.0;

/// The twin on a loopback address of its own; stopped on drop.
struct Twin {
    child: Child,
    host: String,
    log: PathBuf,
}

impl Twin {
    fn start(dir: &Path) -> Self {
        let python = repo().join("twin/.venv/bin/python");
        assert!(
            python.exists(),
            "{} is missing: run `bash scripts/twin-setup.sh` once",
            python.display()
        );
        let host = fresh_host();
        std::fs::create_dir_all(dir).unwrap();
        let log = dir.join("twin.log");
        let mut child = Command::new(&python)
            .args(["-m", "twin", "--config", "twin/lab.toml"])
            .args(["--host", &host, "--fci-host", &host])
            .args(["--http-port", "8780", "--camera-port", "8781"])
            .args(["--modbus-port", "63352"])
            .current_dir(repo())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("twin: ready") {
                    let _ = tx.send(());
                }
            }
        });
        let twin = Self { child, host, log };
        if rx.recv_timeout(Duration::from_secs(60)).is_err() {
            panic!(
                "the twin was not ready within 60 s:\n{}",
                std::fs::read_to_string(&twin.log).unwrap_or_default()
            );
        }
        twin
    }

    /// `POST path` with a JSON body on the control server; the status code.
    fn post(&self, path: &str, body: &str) -> u16 {
        let mut s = TcpStream::connect((self.host.as_str(), 8780)).unwrap();
        write!(
            s,
            "POST {path} HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\n\
             Content-Length: {}\r\nConnection: close\r\n\r\n{body}",
            self.host,
            body.len()
        )
        .unwrap();
        let mut answer = String::new();
        s.read_to_string(&mut answer).unwrap();
        answer
            .split_whitespace()
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or_else(|| panic!("no HTTP status in {answer:?}"))
    }
}

impl Drop for Twin {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `sim_to_real --robot twin` with the committed Pick policy on the twin's own segmentation
/// (`--true-masks`): what is tested is the path through the drivers and the judge, not how
/// well the sim-trained segmenter sees the twin (`docs/RESULTS.md` reports that).
fn start_run(twin: &Twin, dir: &Path, episodes: usize) -> Child {
    let h = &twin.host;
    Command::new(example("sim_to_real"))
        .current_dir(repo())
        .args(["--robot", "twin", "--seed", "7"])
        .args(["--episodes", &episodes.to_string()])
        .args(["--policy", "checkpoints/docir-pick-varying-3c2p"])
        .args(["--segmenter", "checkpoints/segmenter-sim"])
        .arg("--out")
        .arg(dir)
        .arg("--log")
        .arg(dir.join("run.jsonl"))
        .args(["--twin-url", &format!("http://{h}:8780")])
        .args(["--arm-ip", h, "--gripper", &format!("tcp:{h}:63352")])
        .args([
            "--camera-base",
            &format!("http://{h}:8781/camera/base/snapshot.jpg"),
        ])
        .args([
            "--camera-wrist",
            &format!("http://{h}:8781/camera/wrist/snapshot.jpg"),
        ])
        .args(["--ignore-realtime", "--max-state-age-ms", "100"])
        .args(["--period-ms", &PERIOD_MS.to_string(), "--true-masks"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn lines(log: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Waits until the run has logged `n` steps; fails with the run's output if it ends first.
fn wait_for_steps(log: &Path, n: usize, within: Duration, run: &mut Child) {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if lines(log).iter().filter(|l| l["event"] == "step").count() >= n {
            return;
        }
        if let Ok(Some(status)) = run.try_wait() {
            let mut out = String::new();
            for pipe in [
                run.stdout.take().map(|p| Box::new(p) as Box<dyn Read>),
                run.stderr.take().map(|p| Box::new(p) as Box<dyn Read>),
            ]
            .into_iter()
            .flatten()
            {
                let mut p = pipe;
                let _ = p.read_to_string(&mut out);
            }
            panic!("the run ended ({status}) before {n} steps:\n{out}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    panic!("fewer than {n} steps logged within {within:?}");
}

fn finish(child: Child, twin: &Twin) -> (ExitStatus, String, String) {
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    if !stdout.contains("per-step log") {
        eprintln!(
            "sim_to_real:\n{stdout}\n{stderr}\ntwin:\n{}",
            std::fs::read_to_string(&twin.log).unwrap_or_default()
        );
    }
    (out.status, stdout, stderr)
}

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("docir-twin-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Frames acted on (steps the envelope did not refuse) were never older than the camera's
/// limit. (A step's `capture_age_ms` is its observation's age when the command was judged.)
fn assert_no_stale_frame_acted_on(lines: &[serde_json::Value]) {
    for l in lines
        .iter()
        .filter(|l| l["event"] == "step" && l["verdict"] != "refused")
    {
        let age = l["capture_age_ms"].as_f64().unwrap_or(0.0);
        assert!(
            age <= MAX_FRAME_AGE_MS,
            "a step acted on a frame {age} ms old: {l}"
        );
    }
}

#[test]
fn two_unattended_episodes_reach_the_twin_s_judgement() {
    let _one = exclusive();
    let d = dir("two");
    let twin = Twin::start(&d);
    let (status, stdout, _) = finish(start_run(&twin, &d, 2), &twin);
    assert!(status.success(), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_str(stdout.lines().last().unwrap_or("")).unwrap();
    assert_eq!(summary["robot"], "twin");
    assert_eq!(summary["episodes"], 2);
    let log = lines(&d.join("run.jsonl"));
    let ends: Vec<_> = log.iter().filter(|l| l["event"] == "episode_end").collect();
    assert_eq!(ends.len(), 2, "{ends:?}");
    for e in &ends {
        let note = e["note"].as_str().unwrap_or("");
        assert!(
            note == "success" || note.contains("the twin's judge"),
            "an episode ended without the judge's verdict: {note}"
        );
        assert!(e["envelope"]["commands"].as_u64().unwrap() > 0, "{e}");
    }
    assert!(log.iter().filter(|l| l["event"] == "step").count() >= 2);
    assert_no_stale_frame_acted_on(&log);
}

#[test]
fn a_killed_camera_server_holds_the_arm_and_ends_the_session_with_a_camera_error() {
    let _one = exclusive();
    let d = dir("kill");
    let twin = Twin::start(&d);
    let log_path = d.join("run.jsonl");
    let mut run = start_run(&twin, &d, 3);
    wait_for_steps(&log_path, 10, Duration::from_secs(60), &mut run);
    assert_eq!(twin.post("/fault", r#"{"camera_server": "kill"}"#), 200);
    let (status, stdout, stderr) = finish(run, &twin);
    // A lost camera ends the session, not only the episode, and the process fails.
    assert!(!status.success(), "{stdout}");
    assert!(stderr.contains("lost a device's link"), "{stderr}");
    let log = lines(&log_path);
    let ends: Vec<_> = log.iter().filter(|l| l["event"] == "episode_end").collect();
    assert_eq!(
        ends.len(),
        1,
        "no episode after the camera was lost: {ends:?}"
    );
    let note = ends[0]["note"].as_str().unwrap();
    assert!(note.contains("camera"), "{note}");
    // The arm holds at the first capture after the kill: within a period and a refused
    // connection, inside the age a frame may have.
    let last_step = log
        .iter()
        .filter(|l| l["event"] == "step")
        .map(|l| l["t_ms"].as_f64().unwrap())
        .fold(0.0, f64::max);
    let fault = log
        .iter()
        .find(|l| l["event"] == "fault")
        .unwrap_or_else(|| panic!("no fault line: {log:?}"));
    assert!(
        fault["note"].as_str().unwrap().contains("camera"),
        "{fault}"
    );
    let held_after = fault["t_ms"].as_f64().unwrap() - last_step;
    assert!(
        held_after <= PERIOD_MS + MAX_FRAME_AGE_MS,
        "{held_after} ms between the last step and the hold"
    );
    assert_no_stale_frame_acted_on(&log);
}

#[test]
fn frames_that_stop_updating_are_never_acted_on() {
    let _one = exclusive();
    let d = dir("freeze");
    let twin = Twin::start(&d);
    let log_path = d.join("run.jsonl");
    let mut run = start_run(&twin, &d, 1);
    wait_for_steps(&log_path, 10, Duration::from_secs(60), &mut run);
    let steps_before = lines(&log_path)
        .iter()
        .filter(|l| l["event"] == "step")
        .count();
    assert_eq!(twin.post("/fault", r#"{"freeze_frames_ms": 2000}"#), 200);
    let (_, stdout, _) = finish(run, &twin);
    let log = lines(&log_path);
    assert_no_stale_frame_acted_on(&log);
    let end = log
        .iter()
        .find(|l| l["event"] == "episode_end")
        .unwrap_or_else(|| panic!("no episode_end: {stdout}"));
    let note = end["note"].as_str().unwrap();
    assert!(note.contains("old on arrival"), "{note}");
    // At most the steps already under way when the frames froze.
    let steps_after = log.iter().filter(|l| l["event"] == "step").count();
    assert!(
        steps_after <= steps_before + 4,
        "{steps_before} steps before the freeze, {steps_after} at the end"
    );
}
