//! Determinism that is tested, not claimed: PPO on the pixel reach task (DOCIR images, so
//! the convolutions' forward and backward, the MLP, the gradient norm and the optimiser all
//! run) gives the same weights, bit for bit, on one thread and on two, and twice on one;
//! and a run on disk trained N iterations in one go equals one killed after k, resumed and
//! trained to N, on the reach task and on the simulator.

use core::panic::AssertUnwindSafe;
use std::path::Path;

use candle_core::Device;
use docir_policy::actor_critic::{ActorCritic, PolicyConfig};
use docir_policy::checkpoint::{self, Slot};
use docir_policy::metrics::read_metrics;
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::{Ppo, PpoConfig};
use docir_policy::toy::{ReachConfig, ReachEnv};
use docir_policy::train::{run, RunOptions};
use docir_policy::venv::EnvPool;
use docir_policy::PolicyError;
use docir_sim::config::{DomainRandomisation, EnvConfig, TargetMode, TaskKind};
use docir_sim::env::{Env, SimEnv};

/// The weights (name, f32 bits) after `iters` PPO iterations, and every iteration's losses.
fn train(iters: u64, minibatches: usize) -> (Vec<(String, Vec<u32>)>, Vec<String>) {
    let env = ReachConfig {
        size: 32,
        ..ReachConfig::default()
    };
    let mut spec = ObsSpec::new(Method::Docir, env.size, env.size, env.objects);
    spec.state_dim = ReachEnv::STATE_DIM;
    spec.cameras = vec![docir_policy::obs::CameraView::Base];
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![64, 64];
    policy.proprio_hidden = 32;
    policy.encoder.out_dim = 32;
    let cfg = PpoConfig {
        seed: 3,
        total_timesteps: iters * 8 * 16,
        num_envs: 8,
        num_steps: 16,
        num_minibatches: minibatches,
        update_epochs: 2,
        ..PpoConfig::default()
    };
    let agent = ActorCritic::new(policy, &Device::Cpu, 3).unwrap();
    let mut ppo = Ppo::new(cfg.clone(), agent).unwrap();
    let mut pool = EnvPool::from_envs(
        (0..cfg.num_envs).map(|_| ReachEnv::new(env)).collect(),
        3 << 32,
    );
    ppo.start(&mut pool).unwrap();
    let mut losses = Vec::new();
    while !ppo.done() {
        let m = ppo.iterate(&mut pool).unwrap();
        let mut keys: Vec<&String> = m.keys().filter(|k| k.starts_with("losses/")).collect();
        keys.sort();
        losses.push(
            keys.iter()
                .map(|k| format!("{k}={:x}", m[*k].to_bits()))
                .collect::<Vec<_>>()
                .join(" "),
        );
    }
    let weights = ppo
        .agent
        .named_vars()
        .into_iter()
        .map(|(name, v)| {
            let bits = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|x| x.to_bits())
                .collect();
            (name, bits)
        })
        .collect();
    (weights, losses)
}

fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn training_gives_the_same_weights_on_one_thread_and_two() {
    // Minibatches of 64 samples (small convolution batches) and of 16.
    for minibatches in [2, 8] {
        let one = on_threads(1, || train(3, minibatches));
        let again = on_threads(1, || train(3, minibatches));
        assert!(one == again, "two runs on one thread differ");
        let two = on_threads(2, || train(3, minibatches));
        assert_eq!(one.1, two.1, "losses differ between 1 and 2 threads");
        for ((name, a), (_, b)) in one.0.iter().zip(&two.0) {
            assert!(a == b, "{name} differs between 1 and 2 threads");
        }
        // The weights moved (else the comparison proves little).
        let fresh = on_threads(1, || train(0, minibatches));
        assert!(one.0 != fresh.0);
    }
}

// ---------------------------------------------------------------------------------------
// Resume equivalence: N iterations in one go = k, a kill, a resume and the rest
// ---------------------------------------------------------------------------------------

/// A run's final weights (`latest`) as bits.
fn latest_weights(out: &Path) -> Vec<(String, Vec<u32>)> {
    let (agent, _) = checkpoint::load_policy(&out.join("latest"), &Device::Cpu).unwrap();
    agent
        .named_vars()
        .into_iter()
        .map(|(name, v)| {
            let t = v
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            (name, t.iter().map(|x| x.to_bits()).collect())
        })
        .collect()
}

/// Every `metrics.csv` row without its wall-clock columns, as bits.
fn metric_rows(out: &Path) -> Vec<String> {
    let timing = |k: &str| k.ends_with("_s") || k == "charts/SPS";
    read_metrics(&out.join("metrics.csv"))
        .unwrap()
        .iter()
        .map(|row| {
            row.iter()
                .filter(|(k, _)| !timing(k))
                .map(|(k, v)| format!("{k}={:x}", v.to_bits()))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect()
}

/// Runs `opts` in `out`, killed (a panic out of the progress callback) once iteration
/// `kill_after` is done: its checkpoint, if it saves one, is written, nothing after it.
fn run_killed<E, F>(opts: &RunOptions, out: &Path, kill_after: u64, make: F)
where
    E: Env + Send,
    F: Fn(&EnvConfig) -> Result<E, PolicyError>,
{
    let batch = (opts.ppo.num_envs * opts.ppo.num_steps) as u64;
    let killed = std::panic::catch_unwind(AssertUnwindSafe(|| {
        run(opts.clone(), out, false, &Device::Cpu, make, &mut |p| {
            if p.global_step == kill_after * batch {
                std::panic::panic_any("a simulated kill");
            }
        })
    }));
    assert!(killed.is_err(), "the run was not stopped");
}

/// Resumes the run in `out` to its end; returns its notes.
fn resume<E, F>(opts: &RunOptions, out: &Path, make: F) -> Vec<String>
where
    E: Env + Send,
    F: Fn(&EnvConfig) -> Result<E, PolicyError>,
{
    run(opts.clone(), out, true, &Device::Cpu, make, &mut |_| {})
        .unwrap()
        .notes
}

/// Trains `opts` (4 iterations, a checkpoint every 2) in one go, and killed after iteration
/// 3 then resumed (from iteration 2: iteration 3 is redone), and checks both end with the
/// same weights and metrics, bit for bit. Then resumes once more from a checkpoint stripped
/// of its environment state, as checkpoints were written before it was kept: that run
/// resumes too, says so, and ends elsewhere.
fn check_resume_equivalence<E, F>(name: &str, opts: RunOptions, make: F)
where
    E: Env + Send,
    F: Fn(&EnvConfig) -> Result<E, PolicyError> + Copy,
{
    let dir = std::env::temp_dir().join(format!("docir-resume-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (whole, resumed, old) = (dir.join("whole"), dir.join("resumed"), dir.join("old"));
    run(opts.clone(), &whole, false, &Device::Cpu, make, &mut |_| {}).unwrap();

    run_killed(&opts, &resumed, 3, make);
    assert_eq!(
        metric_rows(&resumed).len(),
        3,
        "{name}: killed after iteration 3"
    );
    let notes = resume(&opts, &resumed, make);
    assert!(
        notes
            .iter()
            .any(|n| n.contains("continue from the checkpoint")),
        "{name}: {notes:?}"
    );
    let rows = metric_rows(&whole);
    assert_eq!(rows.len(), 4);
    assert_eq!(rows, metric_rows(&resumed), "{name}: the metrics differ");
    let weights = latest_weights(&whole);
    for ((n, a), (_, b)) in weights.iter().zip(&latest_weights(&resumed)) {
        assert!(a == b, "{name}: {n} differs after the resume");
    }

    // A checkpoint as written before the environments were kept.
    run_killed(&opts, &old, 3, make);
    let latest = checkpoint::slot_dir(&old, Slot::Latest).unwrap().unwrap();
    let state = latest.join(checkpoint::STATE_FILE);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    assert!(v.as_object_mut().unwrap().remove("resume").is_some());
    std::fs::write(&state, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    let notes = resume(&opts, &old, make);
    assert!(
        notes
            .iter()
            .any(|n| n.contains("holds no environment state")),
        "{name}: {notes:?}"
    );
    assert_eq!(metric_rows(&old).len(), 4);
    assert_eq!(metric_rows(&old)[..2], rows[..2]);
    assert!(
        latest_weights(&old) != weights,
        "{name}: restarted environments gave the same weights (the comparison proves little)"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn small_run(policy: PolicyConfig, env: EnvConfig) -> RunOptions {
    let ppo = PpoConfig {
        seed: 5,
        total_timesteps: 4 * 4 * 16,
        num_envs: 4,
        num_steps: 16,
        num_minibatches: 2,
        update_epochs: 2,
        ..PpoConfig::default()
    };
    let mut o = RunOptions::new(policy, env, ppo);
    o.eval_every = 0;
    o.eval_episodes = 2;
    o.eval_envs = 2;
    o.checkpoint_every = 2;
    o.plot_every = 100;
    o
}

#[test]
fn training_n_iterations_equals_k_then_a_kill_a_resume_and_the_rest_bit_for_bit() {
    // The pixel reach task: images through the DOCIR masks, short episodes (many resets).
    let reach = ReachConfig {
        size: 32,
        ..ReachConfig::default()
    };
    let mut spec = ObsSpec::new(Method::Docir, reach.size, reach.size, reach.objects);
    spec.state_dim = ReachEnv::STATE_DIM;
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![64, 64];
    policy.proprio_hidden = 32;
    policy.encoder.out_dim = 32;
    check_resume_equivalence(
        "reach",
        small_run(policy, EnvConfig::default()),
        move |_: &EnvConfig| Ok(ReachEnv::new(reach)),
    );

    // The simulator: rendered Pick episodes with a randomised look and pixel noise, cut at
    // 24 steps so episodes end inside the run.
    let mut env = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 2, 1);
    (env.width, env.height, env.max_steps) = (32, 32, 24);
    env.randomisation = Some(DomainRandomisation::default());
    let mut spec = ObsSpec::new(Method::Docir, 32, 32, env.num_objects());
    spec.state_dim = env.state_dim();
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![64, 64];
    policy.proprio_hidden = 32;
    policy.encoder.out_dim = 32;
    check_resume_equivalence("sim", small_run(policy, env), |cfg: &EnvConfig| {
        SimEnv::new(cfg.clone()).map_err(PolicyError::Sim)
    });
}
