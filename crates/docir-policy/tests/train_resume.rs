//! A run on disk is resumable: counters, optimiser and rng continue, `metrics.csv` holds one
//! series (torn lines repaired, rows past the checkpoint cut), a fresh run refuses an
//! occupied directory, and `--resume` refuses a run with progress but no readable
//! checkpoint instead of starting over.

use candle_core::Device;
use docir_policy::actor_critic::PolicyConfig;
use docir_policy::checkpoint::{self, load_policy, Slot};
use docir_policy::metrics::read_metrics;
use docir_policy::obs::{Method, ObsSpec};
use docir_policy::ppo::PpoConfig;
use docir_policy::toy::{ReachConfig, ReachEnv};
use docir_policy::train::{run, RunOptions};
use docir_policy::PolicyError;
use docir_sim::config::EnvConfig;

fn options(total: u64) -> RunOptions {
    let mut spec = ObsSpec::new(Method::State, 16, 16, 2);
    spec.state_dim = ReachEnv::STATE_DIM;
    let mut policy = PolicyConfig::new(spec);
    policy.hidden = vec![64, 64];
    let ppo = PpoConfig {
        total_timesteps: total,
        num_envs: 4,
        num_steps: 16,
        num_minibatches: 2,
        ..PpoConfig::default()
    };
    let mut o = RunOptions::new(policy, EnvConfig::default(), ppo);
    o.eval_every = 128;
    o.eval_episodes = 8;
    o.eval_envs = 4;
    o.checkpoint_every = 1;
    o.plot_every = 1;
    o
}

fn make(_: &EnvConfig) -> Result<ReachEnv, PolicyError> {
    Ok(ReachEnv::new(ReachConfig::default()))
}

#[test]
fn resume_continues_counters_and_appends_metrics() {
    let out = std::env::temp_dir().join(format!("docir-policy-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let dev = Device::Cpu;
    let s1 = run(options(3 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    assert_eq!(s1.global_step, 3 * 64);
    assert_eq!(read_metrics(&out.join("metrics.csv")).unwrap().len(), 3);
    assert!(out.join("learning_curve.png").exists());
    let best = checkpoint::slot_dir(&out, Slot::Best).unwrap().unwrap();
    assert!(best.join(checkpoint::MODEL_FILE).exists());
    // `OUT/best` names it for tools that open it as a directory (a symlink on Unix).
    assert!(out.join("best").join(checkpoint::MODEL_FILE).exists());

    // Starting afresh in the same directory is refused.
    let err = run(options(3 * 64), &out, false, &dev, make, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("--resume"), "{err}");

    // Resume with a larger budget: two more iterations, rows appended.
    let mut seen = Vec::new();
    let s2 = run(options(5 * 64), &out, true, &dev, make, &mut |p| {
        seen.push(p.global_step)
    })
    .unwrap();
    assert_eq!(seen, [4 * 64, 5 * 64]);
    assert_eq!(s2.global_step, 5 * 64);
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 5);
    let iters: Vec<f64> = rows.iter().map(|r| r["iteration"]).collect();
    assert_eq!(iters, [1.0, 2.0, 3.0, 4.0, 5.0]);
    assert!(rows[4]["charts/elapsed_s"] >= rows[2]["charts/elapsed_s"]);
    let (_, cfg) = load_policy(&out.join("latest"), &dev).unwrap();
    assert_eq!(cfg.policy.obs.method, Method::State);
    let _ = std::fs::remove_dir_all(&out);
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("docir-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn metrics_text(out: &std::path::Path) -> String {
    std::fs::read_to_string(out.join("metrics.csv")).unwrap()
}

#[test]
fn resume_refuses_progress_without_a_readable_checkpoint() {
    let dev = Device::Cpu;
    let out = tmp("refuse");
    run(options(2 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    let before = metrics_text(&out);

    // 1. latest is gone (pointer, symlink and directory): best and the rows remain.
    let latest = checkpoint::slot_dir(&out, Slot::Latest).unwrap().unwrap();
    std::fs::remove_dir_all(&latest).unwrap();
    std::fs::remove_file(Slot::Latest.pointer(&out)).unwrap();
    let _ = std::fs::remove_file(out.join("latest"));
    let err = run(options(4 * 64), &out, true, &dev, make, &mut |_| {}).unwrap_err();
    match &err {
        PolicyError::NoCheckpointToResume { found, .. } => {
            assert!(
                found.iter().any(|f| f.contains("metrics.csv with 2 rows")),
                "{found:?}"
            );
            assert!(found.iter().any(|f| f.contains("best.json")), "{found:?}");
        }
        other => panic!("expected NoCheckpointToResume, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("latest.json"), "{msg}");
    assert!(msg.contains("step 0"), "{msg}");
    assert_eq!(metrics_text(&out), before, "nothing appended");

    // 2. latest names a damaged checkpoint.
    let _ = std::fs::remove_dir_all(&out);
    run(options(2 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    let latest = checkpoint::slot_dir(&out, Slot::Latest).unwrap().unwrap();
    let model = latest.join(checkpoint::MODEL_FILE);
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let err = run(options(4 * 64), &out, true, &dev, make, &mut |_| {}).unwrap_err();
    assert!(
        matches!(err, PolicyError::NoCheckpointToResume { .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("model.safetensors"), "{err}");

    // 3. The old layout's interrupted save: `latest` renamed to `.latest.old`, the new copy
    // in `.latest.tmp`, no `latest/`. Both complete copies are named, neither deleted.
    let _ = std::fs::remove_dir_all(&out);
    run(options(2 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    let latest = checkpoint::slot_dir(&out, Slot::Latest).unwrap().unwrap();
    std::fs::rename(&latest, out.join(".latest.old")).unwrap();
    std::fs::remove_file(Slot::Latest.pointer(&out)).unwrap();
    let _ = std::fs::remove_file(out.join("latest"));
    let err = run(options(4 * 64), &out, true, &dev, make, &mut |_| {}).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains(".latest.old/ (step 128)"), "{msg}");
    assert!(out
        .join(".latest.old")
        .join(checkpoint::STATE_FILE)
        .exists());

    // 4. Only rows, no checkpoint at all (killed before the first save).
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("metrics.csv"), "global_step,iteration\n64,1\n").unwrap();
    let err = run(options(4 * 64), &out, true, &dev, make, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("1 rows"), "{err}");

    // Without progress, resume starts afresh (a header alone is not progress).
    std::fs::write(out.join("metrics.csv"), "global_step,iteration\n").unwrap();
    let s = run(options(64), &out, true, &dev, make, &mut |_| {}).unwrap();
    assert_eq!(s.global_step, 64);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn resume_after_a_kill_repairs_metrics_into_one_series() {
    let dev = Device::Cpu;
    let out = tmp("one-series");
    run(options(3 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    // A kill after iteration 4's row was logged but before its checkpoint, in the middle
    // of iteration 5's row.
    let text = metrics_text(&out);
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = text.lines().last().unwrap().split(',').collect();
    let fake: Vec<String> = header
        .iter()
        .zip(&last)
        .map(|(c, v)| match *c {
            "global_step" => "256".to_string(),
            "iteration" => "4".to_string(),
            "charts/elapsed_s" => "12345".to_string(),
            _ => v.to_string(),
        })
        .collect();
    let torn = fake.join(",");
    std::fs::write(
        out.join("metrics.csv"),
        format!("{text}{}\n{}", fake.join(","), &torn[..torn.len() / 2]),
    )
    .unwrap();
    let mut notes = Vec::new();
    let s = run(options(5 * 64), &out, true, &dev, make, &mut |p| {
        notes.extend(p.notes.iter().cloned())
    })
    .unwrap();
    assert_eq!(s.notes, notes);
    assert!(
        notes.iter().any(|n| n.contains("torn last line")),
        "{notes:?}"
    );
    assert!(
        notes
            .iter()
            .any(|n| n.contains("dropped 1 rows logged after the resumed checkpoint's step 192")),
        "{notes:?}"
    );
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    let iters: Vec<f64> = rows.iter().map(|r| r["iteration"]).collect();
    assert_eq!(iters, [1.0, 2.0, 3.0, 4.0, 5.0]);
    assert!(
        rows[3]["charts/elapsed_s"] < 12345.0,
        "iteration 4 was redone"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_run_of_the_old_layout_resumes_and_moves_to_pointers() {
    let dev = Device::Cpu;
    let out = tmp("legacy");
    run(options(2 * 64), &out, false, &dev, make, &mut |_| {}).unwrap();
    // Rewrite it as the old layout wrote it: `latest/` and `best/` directories.
    for slot in Slot::ALL {
        let dir = checkpoint::slot_dir(&out, slot).unwrap().unwrap();
        std::fs::remove_file(slot.pointer(&out)).unwrap();
        let _ = std::fs::remove_file(out.join(slot.name()));
        std::fs::rename(&dir, out.join(slot.name())).unwrap();
    }
    assert!(load_policy(&out.join("best"), &dev).is_ok());
    let s = run(options(3 * 64), &out, true, &dev, make, &mut |_| {}).unwrap();
    assert_eq!(s.global_step, 3 * 64);
    let latest = checkpoint::slot_dir(&out, Slot::Latest).unwrap().unwrap();
    assert!(latest
        .file_name()
        .unwrap()
        .to_str()
        .unwrap()
        .starts_with("ckpt-latest-"));
    assert!(checkpoint::read_pointer(&out, Slot::Latest)
        .unwrap()
        .is_some());
    // The old `latest/` directory went once the pointer named the new one; `best/` stays
    // until a better evaluation replaces it, and still loads.
    assert!(!std::fs::symlink_metadata(out.join("latest"))
        .unwrap()
        .is_dir());
    assert!(load_policy(&out.join("best"), &dev).is_ok());
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 3);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_run_killed_before_its_first_periodic_save_resumes_from_step_0() {
    let dev = Device::Cpu;
    let out = tmp("first-save");
    let mut opts = options(3 * 64);
    opts.checkpoint_every = 100;
    // "Killed" after iteration 1's row was logged, long before a periodic save.
    let killed = std::panic::catch_unwind(core::panic::AssertUnwindSafe(|| {
        run(opts.clone(), &out, false, &dev, make, &mut |_| {
            panic!("killed after the first iteration")
        })
    }));
    assert!(killed.is_err());
    assert_eq!(read_metrics(&out.join("metrics.csv")).unwrap().len(), 1);
    let latest = checkpoint::slot_dir(&out, Slot::Latest).unwrap().unwrap();
    assert_eq!(
        checkpoint::read_train_state(&latest).unwrap().global_step,
        0
    );
    // Resumed from the step-0 checkpoint, not refused, and the row is redone, not doubled.
    let s = run(opts, &out, true, &dev, make, &mut |_| {}).unwrap();
    assert_eq!(s.global_step, 3 * 64);
    let iters: Vec<f64> = read_metrics(&out.join("metrics.csv"))
        .unwrap()
        .iter()
        .map(|r| r["iteration"])
        .collect();
    assert_eq!(iters, [1.0, 2.0, 3.0]);
    let _ = std::fs::remove_dir_all(&out);
}
