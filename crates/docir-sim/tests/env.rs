//! Environment-level behaviour: determinism, vector env, bad input, state bank, expert.

use docir_sim::config::{EnvConfig, OodMode, TargetMode, TaskKind, SCENE_SIZES};
use docir_sim::env::{Action, Env, Observation, Proprio, SimEnv};
use docir_sim::{Expert, SimError, StateBank, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn small_cfg(task: TaskKind) -> EnvConfig {
    let mut cfg = EnvConfig::with_scene(task, TargetMode::Varying, 3, 2);
    cfg.width = 32;
    cfg.height = 24;
    cfg
}

fn random_actions(n: usize, seed: u64) -> Vec<Action> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| Action {
            delta: [
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
                rng.random_range(-1.0..=1.0),
            ],
            gripper: rng.random_range(-1.0..=1.0),
        })
        .collect()
}

fn rollout(cfg: &EnvConfig, seed: u64, actions: &[Action]) -> Vec<(Observation, f32, bool, bool)> {
    let mut env = SimEnv::new(cfg.clone()).unwrap();
    let mut out = vec![(env.reset(seed).unwrap(), 0.0, false, false)];
    let mut episode = 0;
    for a in actions {
        let s = env.step(a).unwrap();
        let end = s.terminated || s.truncated;
        out.push((s.obs, s.reward, s.terminated, s.truncated));
        if end {
            episode += 1;
            out.push((env.reset(seed + episode).unwrap(), 0.0, false, false));
        }
    }
    out
}

#[test]
fn same_seed_same_trajectory_and_images() {
    let mut cfg = small_cfg(TaskKind::Pick);
    cfg.randomisation = Some(Default::default());
    let actions = random_actions(150, 3);
    let a = rollout(&cfg, 42, &actions);
    let b = rollout(&cfg, 42, &actions);
    assert_eq!(a, b);
    let c = rollout(&cfg, 43, &actions);
    assert_ne!(
        a[0].0.base.rgb, c[0].0.base.rgb,
        "different seeds give different scenes"
    );
    // The images are not blank.
    let rgb = &a[0].0.base.rgb;
    assert!(rgb.iter().any(|&v| v != rgb[0]));
}

#[test]
fn observation_shapes_and_ids() {
    let cfg = small_cfg(TaskKind::Pick);
    let mut env = SimEnv::new(cfg.clone()).unwrap();
    let obs = env.reset(1).unwrap();
    for v in [&obs.base, &obs.wrist] {
        assert_eq!((v.width, v.height), (32, 24));
        assert_eq!(v.rgb.len(), 32 * 24 * 3);
        assert_eq!(v.seg.len(), 32 * 24);
        // Every id in the image is known to the id map.
        assert!(v.seg.iter().all(|&id| obs.id_map.class_of(id).is_some()));
    }
    assert_eq!(obs.id_map.num_objects(), 5);
    assert!(obs.target < 3, "Pick targets a cube");
    assert_eq!(obs.state.as_ref().map(Vec::len), Some(cfg.state_dim()));
    let mut p = vec![0.0; Proprio::DIM];
    obs.proprio.write_to(&mut p);
    assert!(p.iter().all(|v| v.is_finite()));
    // The base camera sees the table, the robot and at least one object.
    let seg = &obs.base.seg;
    assert!(seg.contains(&1));
    assert!(seg.iter().any(|&id| (2..=12).contains(&id)));
    assert!(seg.iter().any(|&id| id >= 32));
}

#[test]
fn non_finite_actions_are_rejected_and_change_nothing() {
    let mut env = SimEnv::new(small_cfg(TaskKind::Pick)).unwrap();
    env.reset(0).unwrap();
    let before = env.state().clone();
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        for i in 0..4 {
            let mut a = [0.0f32; 4];
            a[i] = bad;
            let e = env.step(&Action::from_array(a)).unwrap_err();
            assert!(
                matches!(e, SimError::NonFiniteAction { index, .. } if index == i),
                "{e}"
            );
            assert_eq!(env.state(), &before);
        }
    }
    // Out-of-range actions are clamped: 100 moves as far as 1.
    let mut e1 = SimEnv::new(small_cfg(TaskKind::Pick)).unwrap();
    let mut e2 = SimEnv::new(small_cfg(TaskKind::Pick)).unwrap();
    e1.reset(0).unwrap();
    e2.reset(0).unwrap();
    e1.step(&Action::from_array([100.0, 0.0, -7.0, 3.0]))
        .unwrap();
    e2.step(&Action::from_array([1.0, 0.0, -1.0, 1.0])).unwrap();
    assert_eq!(e1.state().q, e2.state().q);
}

#[test]
fn step_before_reset_is_an_error() {
    let mut env = SimEnv::new(small_cfg(TaskKind::Pick)).unwrap();
    assert!(matches!(
        env.step(&Action::default()),
        Err(SimError::NeedsReset)
    ));
}

#[test]
fn a_restored_vec_env_continues_bit_for_bit() {
    for task in [TaskKind::Pick, TaskKind::Place] {
        let mut cfg = small_cfg(task);
        // Pick: short episodes, so some end after the restore. Place: long enough for the
        // expert's Pick that starts each episode.
        cfg.max_steps = if task == TaskKind::Pick { 7 } else { 0 };
        // Randomised looks and pixel noise: the restored batch renders the same noise.
        cfg.randomisation = Some(docir_sim::config::DomainRandomisation::default());
        assert!(cfg.randomisation.as_ref().unwrap().pixel_noise > 0.0);
        let n = 3;
        let acts = random_actions(n * 24, 5);
        let (before, after) = acts.split_at(n * 10);
        let mut a = VecEnv::new(cfg.clone(), n, 9).unwrap();
        let mut last = a.reset().unwrap();
        for chunk in before.chunks(n) {
            last = a.step(chunk).unwrap().into_iter().map(|s| s.obs).collect();
        }
        // Through JSON text, as a checkpoint keeps it.
        let text = serde_json::to_string(&a.snapshot().expect("SimEnv keeps snapshots")).unwrap();
        let snap: docir_sim::vec_env::VecEnvSnapshot = serde_json::from_str(&text).unwrap();
        let mut b = VecEnv::new(cfg.clone(), n, 12345).unwrap();
        assert!(
            b.restore(&snap).unwrap() == last,
            "{task:?}: the last observations"
        );
        let mut ends = 0;
        for chunk in after.chunks(n) {
            let (sa, sb) = (a.step(chunk).unwrap(), b.step(chunk).unwrap());
            ends += sa.iter().filter(|s| s.final_obs.is_some()).count();
            assert!(sa == sb, "{task:?}: the steps after the restore");
        }
        if task == TaskKind::Pick {
            assert!(
                ends >= n,
                "episodes ended (and restarted with the seed scheme)"
            );
        }
        // Another batch size or scene is refused.
        let mut c = VecEnv::new(cfg.clone(), n + 1, 9).unwrap();
        assert!(matches!(c.restore(&snap), Err(SimError::Snapshot(_))));
        let mut other = EnvConfig::with_scene(task, TargetMode::Varying, 2, 1);
        other.width = 32;
        other.height = 24;
        let mut d = VecEnv::new(other, n, 9).unwrap();
        assert!(matches!(d.restore(&snap), Err(SimError::Snapshot(_))));
    }
}

#[test]
fn truncation_at_max_steps() {
    let mut cfg = small_cfg(TaskKind::Pick);
    cfg.max_steps = 5;
    cfg.render = false;
    let mut env = SimEnv::new(cfg).unwrap();
    env.reset(0).unwrap();
    for i in 0..5 {
        let s = env.step(&Action::default()).unwrap();
        assert_eq!(s.truncated, i == 4);
        assert!(!s.terminated);
        assert!((0.0..=1.0).contains(&s.reward));
    }
    assert!(matches!(
        env.step(&Action::default()),
        Err(SimError::NeedsReset)
    ));
}

#[test]
fn vec_env_is_independent_of_thread_count_and_keeps_final_obs() {
    let mut cfg = small_cfg(TaskKind::Pick);
    cfg.max_steps = 7;
    let n = 5;
    let run = |threads: usize| {
        let mut v = VecEnv::with_threads(cfg.clone(), n, 9, threads).unwrap();
        let mut out = vec![];
        out.push(format!("{:?}", v.reset().unwrap()));
        let acts = random_actions(n * 20, 5);
        let mut finals = 0;
        for chunk in acts.chunks(n) {
            let steps = v.step(chunk).unwrap();
            for s in &steps {
                assert_eq!(s.final_obs.is_some(), s.terminated || s.truncated);
                finals += usize::from(s.final_obs.is_some());
            }
            out.push(format!("{steps:?}"));
        }
        assert!(finals >= n * 2, "auto-reset happened");
        out
    };
    let one = run(1);
    let two = run(2);
    let three = run(3);
    assert_eq!(one, two);
    assert_eq!(one, three);
    let mut v = VecEnv::new(cfg, 2, 0).unwrap();
    v.reset().unwrap();
    assert!(matches!(
        v.step(&[Action::default()]),
        Err(SimError::BatchSize {
            got: 1,
            expected: 2
        })
    ));
}

#[test]
fn impossible_configs_are_clear_errors() {
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 5, 4);
    cfg.objects.region.x = [0.40, 0.45];
    cfg.objects.region.y = [-0.05, 0.05];
    let e = SimEnv::new(cfg).unwrap_err();
    assert!(e.to_string().contains("region"), "{e}");
    let mut cfg = EnvConfig::default();
    cfg.palette.cubes[1] = "octarine".into();
    let e = SimEnv::new(cfg).unwrap_err();
    assert!(e.to_string().contains("octarine"), "{e}");
    let mut cfg = EnvConfig::default();
    cfg.cameras.base.eye = [0.4, 0.0, -1.0];
    assert!(SimEnv::new(cfg).is_err());
    let mut cfg = EnvConfig::default();
    cfg.robot.home_tcp = [1.5, 0.0, 0.3];
    let e = SimEnv::new(cfg).unwrap_err();
    assert!(e.to_string().contains("home_tcp"), "{e}");
}

#[test]
fn state_bank_round_trip_and_corrupt_files() {
    let dir = std::env::temp_dir().join(format!("docir-sim-bank-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Harvest a few Pick success states with the expert.
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 2, 1);
    cfg.render = false;
    let mut env = SimEnv::new(cfg.clone()).unwrap();
    let mut bank = StateBank::new(2, 1);
    for seed in 0..4 {
        env.reset(seed).unwrap();
        let mut ex = Expert::new();
        loop {
            let s = env.step(&ex.act(&env.ground_truth())).unwrap();
            if s.terminated || s.truncated {
                break;
            }
        }
        if let Some(st) = env.pick_success_state() {
            bank.push(st).unwrap();
        }
    }
    assert_eq!(bank.states.len(), 4);
    let path = dir.join("bank.json");
    bank.save(&path).unwrap();
    assert_eq!(StateBank::load(&path).unwrap(), bank);
    // Place from the bank: the episode starts holding the cube, the expert places it.
    let mut pcfg = cfg.clone();
    pcfg.task = TaskKind::Place;
    pcfg.task_params.place_bank = Some(path.clone());
    let mut penv = SimEnv::new(pcfg).unwrap();
    for seed in 0..3 {
        let obs = penv.reset(seed).unwrap();
        assert!(obs.proprio.grasped);
        let mut ex = Expert::new();
        let ok = loop {
            let s = penv.step(&ex.act(&penv.ground_truth())).unwrap();
            if s.terminated || s.truncated {
                break s.info.success;
            }
        };
        assert!(ok);
    }
    // Corrupt: truncated JSON, wrong format tag, NaN smuggled in, missing file.
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, &text[..text.len() / 2]).unwrap();
    assert!(matches!(
        StateBank::load(&path),
        Err(SimError::CorruptState { .. })
    ));
    std::fs::write(
        &path,
        text.replace("docir-sim/state-bank", "something-else"),
    )
    .unwrap();
    let e = StateBank::load(&path).unwrap_err();
    assert!(e.to_string().contains("format"), "{e}");
    std::fs::write(&path, b"\x00\xff garbage").unwrap();
    assert!(matches!(
        StateBank::load(&path),
        Err(SimError::CorruptState { .. })
    ));
    let mut pcfg = cfg.clone();
    pcfg.task = TaskKind::Place;
    pcfg.task_params.place_bank = Some(dir.join("missing.json"));
    assert!(matches!(SimEnv::new(pcfg), Err(SimError::Io { .. })));
    // A bank for another scene size is rejected.
    bank.save(&path).unwrap();
    let mut pcfg = EnvConfig::with_scene(TaskKind::Place, TargetMode::Varying, 3, 2);
    pcfg.task_params.place_bank = Some(path.clone());
    assert!(matches!(
        SimEnv::new(pcfg),
        Err(SimError::StateMismatch { .. })
    ));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bank_from_pick_successes_is_the_expert_harvest_of_those_seeds() {
    // The same states, bit for bit, as resetting each seed and running the expert to the end
    // of the episode, and only the successes (a 20-step limit makes the expert fail some).
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
    cfg.render = false;
    cfg.max_steps = 20;
    let mut env = SimEnv::new(cfg.clone()).unwrap();
    let mut by_hand = Vec::new();
    for seed in 10..22 {
        env.reset(seed).unwrap();
        let mut ex = Expert::new();
        loop {
            let s = env.step(&ex.act(&env.ground_truth())).unwrap();
            if s.terminated || s.truncated {
                break;
            }
        }
        by_hand.extend(env.pick_success_state());
    }
    assert!(
        !by_hand.is_empty() && by_hand.len() < 12,
        "{}",
        by_hand.len()
    );
    let mut fresh = SimEnv::new(cfg).unwrap();
    let (bank, tried) =
        StateBank::from_pick_successes(&mut fresh, &mut Expert::new(), 10..22, 100).unwrap();
    assert_eq!((bank.cubes, bank.plates, tried), (3, 2, 12));
    assert!(bank.states == by_hand);
    // It stops once full.
    let (bank, tried) =
        StateBank::from_pick_successes(&mut fresh, &mut Expert::new(), 10..22, 1).unwrap();
    assert_eq!(bank.states, by_hand[..1]);
    assert!(tried < 12);
}

#[test]
fn expert_solves_every_cell_on_a_few_episodes() {
    for task in [TaskKind::Pick, TaskKind::Place] {
        for target in [TargetMode::Fixed, TargetMode::Varying] {
            for (c, p) in SCENE_SIZES {
                let mut cfg = EnvConfig::with_scene(task, target, c, p);
                cfg.render = false;
                let mut env = SimEnv::new(cfg).unwrap();
                for seed in 0..3 {
                    env.reset(seed).unwrap();
                    let mut ex = Expert::new();
                    let s = loop {
                        let s = env.step(&ex.act(&env.ground_truth())).unwrap();
                        if s.terminated || s.truncated {
                            break s;
                        }
                    };
                    assert!(
                        s.info.success,
                        "{task:?} {target:?} ({c},{p}) seed {seed}: {:?}",
                        s.info
                    );
                    assert_eq!(s.reward, 1.0);
                }
            }
        }
    }
    // OOD variants are solvable too.
    for ood in [OodMode::UnseenColours, OodMode::Distractors] {
        let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
        cfg.ood = ood;
        cfg.render = false;
        let mut env = SimEnv::new(cfg).unwrap();
        env.reset(0).unwrap();
        let mut ex = Expert::new();
        let s = loop {
            let s = env.step(&ex.act(&env.ground_truth())).unwrap();
            if s.terminated || s.truncated {
                break s;
            }
        };
        assert!(s.info.success, "{ood:?}");
    }
}

#[test]
fn fixed_target_is_the_same_object_every_episode() {
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Fixed, 3, 2);
    cfg.fixed_target = 2;
    cfg.render = false;
    let mut env = SimEnv::new(cfg).unwrap();
    for seed in 0..5 {
        assert_eq!(env.reset(seed).unwrap().target, 2);
    }
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 5, 4);
    cfg.render = false;
    let mut env = SimEnv::new(cfg).unwrap();
    let targets: std::collections::BTreeSet<usize> =
        (0..30).map(|s| env.reset(s).unwrap().target).collect();
    assert!(targets.len() >= 3, "{targets:?}");
}

#[test]
fn no_place_start_is_solved_by_opening_at_once() {
    // 14 of 200 varying-target starts were, before starts over the target were excluded.
    for target in [TargetMode::Varying, TargetMode::Fixed] {
        let cfg = EnvConfig {
            task: TaskKind::Place,
            target,
            render: false,
            ..EnvConfig::default()
        };
        let mut env = SimEnv::new(cfg).unwrap();
        for seed in 0..200u64 {
            env.reset(seed).unwrap();
            let mut solved = false;
            for _ in 0..6 {
                let s = env
                    .step(&Action {
                        delta: [0.0; 3],
                        gripper: -1.0,
                    })
                    .unwrap();
                solved |= s.info.success;
                if s.terminated || s.truncated {
                    break;
                }
            }
            assert!(!solved, "{target:?} seed {seed}: solved by opening at once");
        }
    }
}

#[test]
fn place_rewards_commanding_the_release_over_the_target_only() {
    let cfg = EnvConfig {
        task: TaskKind::Place,
        render: false,
        ..EnvConfig::default()
    };
    let mut env = SimEnv::new(cfg).unwrap();
    env.reset(3).unwrap();
    // Far from the target, holding: the release is not rewarded (it drops the cube).
    let hold = env
        .step(&Action {
            delta: [0.0; 3],
            gripper: 1.0,
        })
        .unwrap();
    let mut expert = Expert::new();
    // Carry the cube over the target with the expert, then compare holding and releasing.
    let mut best_over: Option<f32> = None;
    for _ in 0..100 {
        let mut a = expert.act(&env.ground_truth());
        if a.gripper <= 0.0 {
            // The expert is about to release: that step is over the target.
            a.delta = [0.0; 3];
            let before = env.state().clone();
            let released = env.step(&a).unwrap();
            env.load_state(before);
            let held = env
                .step(&Action {
                    delta: [0.0; 3],
                    gripper: 1.0,
                })
                .unwrap();
            assert!(
                released.reward > held.reward,
                "release {} vs hold {}",
                released.reward,
                held.reward
            );
            best_over = Some(released.reward);
            break;
        }
        env.step(&a).unwrap();
    }
    assert!(best_over.is_some(), "the expert never released");
    assert!(hold.reward < 0.7, "{}", hold.reward);
}
