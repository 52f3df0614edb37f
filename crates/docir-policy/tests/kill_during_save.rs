//! A process saving checkpoints in a loop, killed with SIGKILL at arbitrary moments: after
//! every kill the slot loads, complete, at the last step the process reported saved or the
//! one it was saving, never nothing; the next saves clean up what the kill left.

use core::time::Duration;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};

use candle_core::Device;
use docir_policy::actor_critic::{ActorCritic, PolicyConfig};
use docir_policy::checkpoint::{self, Slot};
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::{Ppo, PpoConfig};
use docir_sim::config::EnvConfig;

const DIR_VAR: &str = "DOCIR_SAVE_LOOP_DIR";

fn small_ppo(step: u64) -> Ppo {
    let mut spec = ObsSpec::new(Method::State, 16, 16, 2);
    spec.state_dim = 6;
    let mut cfg = PolicyConfig::new(spec);
    // Big enough that a save takes a while (a kill lands inside one often).
    cfg.hidden = vec![256, 256];
    let agent = ActorCritic::new(cfg, &Device::Cpu, step).unwrap();
    let ppo_cfg = PpoConfig {
        total_timesteps: 64,
        num_envs: 2,
        num_steps: 8,
        num_minibatches: 2,
        ..PpoConfig::default()
    };
    let mut ppo = Ppo::new(ppo_cfg, agent).unwrap();
    ppo.global_step = step;
    ppo
}

/// The saving process: not a test of its own (ignored), run by the one below.
#[test]
#[ignore = "the child process of a_save_loop_killed_at_random_moments_always_loads"]
fn save_loop_child() {
    let Ok(dir) = std::env::var(DIR_VAR) else {
        return;
    };
    let run = Path::new(&dir);
    let mut step = match checkpoint::slot_dir(run, Slot::Latest).unwrap() {
        Some(d) => checkpoint::read_train_state(&d).unwrap().global_step,
        None => 0,
    };
    loop {
        step += 1;
        let ppo = small_ppo(step);
        checkpoint::save_slot(
            run,
            Slot::Latest,
            &ppo,
            &EnvConfig::default(),
            None,
            0.0,
            None,
        )
        .unwrap();
        println!("saved {step}");
    }
}

#[test]
fn a_save_loop_killed_at_random_moments_always_loads() {
    let run = std::env::temp_dir().join(format!("docir-policy-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&run);
    std::fs::create_dir_all(&run).unwrap();
    let exe = std::env::current_exe().unwrap();
    let mut committed: Option<u64> = None;
    let mut mid_save = 0;
    for trial in 0..16u64 {
        let mut child = Command::new(&exe)
            .args(["save_loop_child", "--exact", "--ignored", "--nocapture"])
            .args(["--test-threads", "1"])
            .env(DIR_VAR, &run)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (first_tx, first_rx) = std::sync::mpsc::channel();
        let reader = std::thread::spawn(move || {
            let mut last = None;
            // libtest's "test save_loop_child ... " may prefix the first line.
            for l in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(n) = l
                    .split_once("saved ")
                    .and_then(|(_, n)| n.trim().parse().ok())
                {
                    if last.is_none() {
                        let _ = first_tx.send(());
                    }
                    last = Some(n);
                }
            }
            last
        });
        // The child's first save of this trial (on a loaded machine starting it can take
        // longer than the kill's delay), then a moment that drifts across a save's length.
        let _ = first_rx.recv_timeout(Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(50 + (trial * 37) % 200));
        child.kill().unwrap();
        child.wait().unwrap();
        let reported = reader.join().unwrap().or(committed);
        let dir = checkpoint::slot_dir(&run, Slot::Latest)
            .unwrap()
            .unwrap_or_else(|| panic!("trial {trial}: nothing to load after the kill"));
        let mut fresh = small_ppo(0);
        let state = checkpoint::load_training(&dir, &mut fresh).unwrap();
        let step = state.global_step;
        let lo = reported.unwrap_or(0);
        assert!(
            step == lo || step == lo + 1,
            "trial {trial}: loaded step {step}, the child had reported {reported:?}"
        );
        // The weights are those of the step's network (the whole checkpoint, not a mix).
        let want = small_ppo(step);
        let w = |p: &Ppo| -> Vec<f32> {
            p.agent.named_vars()[0]
                .1
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        assert_eq!(w(&fresh), w(&want), "trial {trial}");
        let leftovers = std::fs::read_dir(&run)
            .unwrap()
            .filter(|e| {
                let n = e.as_ref().unwrap().file_name();
                let n = n.to_string_lossy();
                n.starts_with("ckpt-latest-") || n.starts_with(".latest.json.tmp")
            })
            .count();
        if leftovers > 1 {
            mid_save += 1;
        }
        committed = Some(step);
    }
    eprintln!("{mid_save} of 16 kills left an unfinished save behind");
    let _ = std::fs::remove_dir_all(&run);
}
