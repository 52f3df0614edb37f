//! What the integration tests share: the example binaries, and the peers they run against:
//! franka-sim (an FR3 FCI server on MuJoCo) on its own loopback address, started from
//! `.venv-peers` (`bash scripts/test-peers.sh`).
#![allow(dead_code)]

use core::sync::atomic::{AtomicU32, Ordering};
use core::time::Duration;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::thread;
use std::time::Instant;

/// An example binary of this package (`target/<profile>/examples/<name>`), which the
/// README's test command builds; a clear failure when it is not there.
pub fn example(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe
        .parent()
        .and_then(std::path::Path::parent)
        .unwrap()
        .join("examples")
        .join(name);
    assert!(
        bin.exists(),
        "{} is missing: build it with `cargo build --features ci-features --examples` (the \
         README's test command does)",
        bin.display()
    );
    bin
}

/// One real-time run at a time within a test binary (a simulator and a deployment loop each
/// want the machine's cores); a test that panicked does not poison it for the others.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
}

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The venv's python and the MJCF, or a failure telling how to make them.
pub fn peers() -> (PathBuf, PathBuf) {
    let python = std::env::var_os("DOCIR_PEERS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv-peers/bin/python"));
    let mjcf = std::env::var_os("DOCIR_FR3_MJCF")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv-peers/fr3.xml"));
    for (what, p) in [("franka-sim's python", &python), ("the arm's MJCF", &mjcf)] {
        assert!(
            p.exists(),
            "{what} is missing ({}): run `bash scripts/test-peers.sh` once (or point \
             DOCIR_PEERS_PYTHON / DOCIR_FR3_MJCF at them)",
            p.display()
        );
    }
    (python, mjcf)
}

/// A loopback address no other test of any process uses: 127.0.(pid % 200 + 20).(n + 2).
pub fn fresh_host() -> String {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    assert!(n < 250, "out of loopback addresses");
    format!("127.0.{}.{}", std::process::id() % 200 + 20, n + 2)
}

/// franka-sim on its own loopback address; stopped (SIGTERM, then SIGKILL) on drop. Its log
/// (stderr) is collected for the tests to read.
pub struct Sim {
    /// The launcher process.
    pub child: Child,
    /// Its loopback address.
    pub host: String,
    log: Arc<Mutex<String>>,
}

impl Sim {
    pub fn start(reported_offset: Option<[f64; 3]>) -> Sim {
        let (python, mjcf) = peers();
        let host = fresh_host();
        let mut cmd = Command::new(python);
        cmd.arg(repo().join("tests/peers/franka_sim_server.py"))
            .args(["--host", &host])
            .arg("--mjcf")
            .arg(&mjcf)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(d) = reported_offset {
            cmd.arg("--reported-offset")
                .args(d.iter().map(|v| v.to_string()));
        }
        let mut child = cmd.spawn().expect("start the franka-sim launcher");
        let log = Arc::new(Mutex::new(String::new()));
        let stderr = child.stderr.take().unwrap();
        let sink = Arc::clone(&log);
        thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let mut l = sink.lock().unwrap_or_else(|p| p.into_inner());
                l.push_str(&line);
                l.push('\n');
            }
        });
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut sim = Sim { child, host, log };
        let deadline = Instant::now() + Duration::from_secs(20);
        loop {
            match rx.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                Ok(line) if line.starts_with("READY ") => {
                    assert_eq!(line, format!("READY {}:1337", sim.host));
                    return sim;
                }
                Ok(_) => continue,
                Err(e) => {
                    let status = sim.child.try_wait();
                    panic!(
                        "franka-sim on {} not ready within 20 s ({e}; exit: {status:?}); log:\n{}",
                        sim.host,
                        sim.log()
                    );
                }
            }
        }
    }

    pub fn log(&self) -> String {
        self.log.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Waits up to `within` for `needle` to show in the log.
    pub fn wait_for_log(&self, needle: &str, within: Duration) -> bool {
        let end = Instant::now() + within;
        loop {
            if self.log().contains(needle) {
                return true;
            }
            if Instant::now() > end {
                return false;
            }
            thread::sleep(Duration::from_millis(10));
        }
    }

    /// Waits up to `within` for `needle` to show `n` times in the log.
    pub fn wait_for_log_count(&self, needle: &str, n: usize, within: Duration) -> bool {
        let end = Instant::now() + within;
        loop {
            if self.log().matches(needle).count() >= n {
                return true;
            }
            if Instant::now() > end {
                return false;
            }
            thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "kill {sig} {}", self.child.id());
    }

    /// SIGKILL, as a crashed controller; returns the instant just before the signal.
    pub fn kill_hard(&mut self) -> Instant {
        let t = Instant::now();
        self.child.kill().expect("SIGKILL franka-sim");
        t
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = Command::new("kill")
                .args(["-CONT", &self.child.id().to_string()])
                .status();
            let _ = Command::new("kill")
                .args(["-TERM", &self.child.id().to_string()])
                .status();
            let end = Instant::now() + Duration::from_secs(5);
            while Instant::now() < end {
                if let Ok(Some(_)) = self.child.try_wait() {
                    return;
                }
                thread::sleep(Duration::from_millis(20));
            }
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}
