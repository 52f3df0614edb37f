//! Grasp, carry, release, drop, push and displacement failure through the public API.

use docir_sim::config::{EnvConfig, TargetMode, TaskKind};
use docir_sim::env::{Action, Env, SimEnv};
use docir_sim::scene::Support;
use docir_sim::Expert;

fn pick_env(cubes: usize, plates: usize) -> SimEnv {
    let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, cubes, plates);
    cfg.render = false;
    cfg.objects.cube_on_plate = 0.0;
    SimEnv::new(cfg).unwrap()
}

fn act(dx: f32, dy: f32, dz: f32, close: bool) -> Action {
    Action {
        delta: [dx, dy, dz],
        gripper: if close { 1.0 } else { -1.0 },
    }
}

/// Runs the expert until Pick success; returns the number of steps.
fn run_expert_to_success(env: &mut SimEnv) -> u32 {
    let mut expert = Expert::new();
    for _ in 0..200 {
        let a = expert.act(&env.ground_truth());
        let s = env.step(&a).unwrap();
        if s.terminated || s.truncated {
            assert!(s.info.success, "expert failed: {:?}", s.info);
            return s.info.elapsed_steps;
        }
    }
    panic!("no success in 200 steps");
}

#[test]
fn grasp_carry_and_lift() {
    let mut env = pick_env(3, 2);
    env.reset(11).unwrap();
    let t = env.state().targets.target;
    let start = env.state().objects[t].start_pos;
    run_expert_to_success(&mut env);
    let st = env.state();
    let g = st.grasp.expect("holding");
    assert_eq!(g.object, t);
    // The gripper stopped at the cube's width, not at its minimum.
    assert!((st.opening - 0.04).abs() < 1e-6, "opening {}", st.opening);
    let cube = &st.objects[t];
    assert!(
        cube.pos[2] >= start[2] + 0.05,
        "{:?} vs {start:?}",
        cube.pos
    );
    assert_eq!(cube.support, Support::Held);
    // Carried rigidly: its offset from the TCP is constant while moving.
    let mut s = st.clone();
    s.steps = 1;
    env.load_state(s);
    let tcp0 = env.ground_truth().tcp_pos();
    let c0 = env.state().objects[t].pos;
    env.step(&act(1.0, -1.0, 0.5, true)).unwrap();
    let tcp1 = env.ground_truth().tcp_pos();
    let c1 = env.state().objects[t].pos;
    for i in 0..3 {
        assert!(((c1[i] - c0[i]) - (tcp1[i] - tcp0[i])).abs() < 1e-4);
    }
    assert!((tcp1[0] - tcp0[0]) > 0.02, "the arm moved");
}

#[test]
fn release_drops_onto_the_table() {
    let mut env = pick_env(2, 1);
    env.reset(3).unwrap();
    let t = env.state().targets.target;
    run_expert_to_success(&mut env);
    let mut s = env.state().clone();
    s.steps = 1;
    env.load_state(s);
    // Open: released within a step, dropped to the table.
    env.step(&act(0.0, 0.0, 0.0, false)).unwrap();
    let st = env.state();
    assert!(st.grasp.is_none());
    let cube = &st.objects[t];
    assert_eq!(cube.support, Support::Table);
    assert!((cube.pos[2] - 0.02).abs() < 1e-9, "{:?}", cube.pos);
}

#[test]
fn release_over_a_plate_lands_on_it() {
    let mut cfg = EnvConfig::with_scene(TaskKind::Place, TargetMode::Varying, 2, 1);
    cfg.render = false;
    let mut env = SimEnv::new(cfg).unwrap();
    // Find an episode whose target is the plate (index 2).
    let mut seed = 0;
    loop {
        env.reset(seed).unwrap();
        if env.state().targets.target == 2 {
            break;
        }
        seed += 1;
    }
    let mut expert = Expert::new();
    let mut done = false;
    for _ in 0..100 {
        let a = expert.act(&env.ground_truth());
        let s = env.step(&a).unwrap();
        if s.terminated {
            assert!(s.info.success);
            done = true;
            break;
        }
    }
    assert!(done);
    let st = env.state();
    let h = st.targets.held_cube.unwrap();
    assert_eq!(st.objects[h].support, Support::Object(2));
    let plate_top = st.objects[2].top();
    assert!((st.objects[h].pos[2] - (plate_top + 0.02)).abs() < 1e-9);
}

#[test]
fn closing_on_nothing_closes_fully() {
    let mut env = pick_env(2, 1);
    env.reset(5).unwrap();
    for _ in 0..15 {
        env.step(&act(0.0, 0.0, 1.0, true)).unwrap();
    }
    assert!(env.state().grasp.is_none());
    assert!(env.state().opening < 1e-9);
}

#[test]
fn pushing_a_neighbour_is_a_displacement_failure() {
    let mut env = pick_env(2, 1);
    env.reset(7).unwrap();
    let t = env.state().targets.target;
    let other = 1 - t;
    let o = env.state().objects[other].pos;
    // Close the gripper (pads together at the TCP), go down beside the other cube, then
    // sweep through it.
    let mut done = None;
    let goal_above = [o[0] - 0.09, o[1], 0.12];
    for phase in 0..3 {
        for _ in 0..60 {
            let tcp = env.ground_truth().tcp_pos();
            let goal = match phase {
                0 => goal_above,
                1 => [goal_above[0], goal_above[1], 0.03],
                _ => [o[0] + 0.1, o[1], 0.03],
            };
            let d: Vec<f32> = (0..3)
                .map(|i| ((goal[i] - tcp[i]) / 0.025).clamp(-1.0, 1.0) as f32)
                .collect();
            let s = env.step(&act(d[0], d[1], d[2], true)).unwrap();
            if s.terminated {
                done = Some(s);
                break;
            }
            let err: f64 = (0..3).map(|i| (goal[i] - tcp[i]).abs()).sum();
            if err < 0.002 {
                break;
            }
        }
        if done.is_some() {
            break;
        }
    }
    let s = done.expect("the sweep must end the episode");
    assert!(s.info.displaced && !s.info.success);
    assert_eq!(s.reward, 0.0);
    let moved = &env.state().objects[other];
    assert!(moved.pos[0] > o[0] + 0.015, "{:?} from {o:?}", moved.pos);
    // Pushed horizontally: still resting on the table.
    assert!((moved.pos[2] - o[2]).abs() < 1e-9);
}

#[test]
fn descending_onto_a_cube_is_blocked_not_pushed() {
    let mut env = pick_env(2, 1);
    env.reset(9).unwrap();
    let t = env.state().targets.target;
    let c = env.state().objects[t].pos;
    // Put one pad right above the cube (offset along the closing axis by the pad position).
    let y_pad = 0.07 + 0.005;
    let above = [c[0], c[1] - y_pad, 0.15];
    for _ in 0..60 {
        let tcp = env.ground_truth().tcp_pos();
        let d: Vec<f32> = (0..3)
            .map(|i| ((above[i] - tcp[i]) / 0.025).clamp(-1.0, 1.0) as f32)
            .collect();
        env.step(&act(d[0], d[1], d[2], false)).unwrap();
    }
    for _ in 0..10 {
        env.step(&act(0.0, 0.0, -1.0, false)).unwrap();
    }
    let st = env.state();
    assert_eq!(st.objects[t].pos, c, "the cube must not move");
    let tcp = env.ground_truth().tcp_pos();
    // The pad rests on the cube top (pad half length 0.03 below the TCP).
    assert!((tcp[2] - 0.03 - 0.04).abs() < 0.003, "tcp z {}", tcp[2]);
}

#[test]
fn a_carried_cube_pushes_what_it_hits() {
    let mut env = pick_env(2, 1);
    env.reset(13).unwrap();
    let t = env.state().targets.target;
    let other = 1 - t;
    run_expert_to_success(&mut env);
    let mut s = env.state().clone();
    s.steps = 1;
    // Continue in an env where holding the cube up is not yet a success.
    let mut cfg = env.config().clone();
    cfg.task_params.lift_height = 0.4;
    let mut env = SimEnv::new(cfg).unwrap();
    env.load_state(s);
    let o = env.state().objects[other].pos;
    let rel_z = env.ground_truth().tcp_pos()[2] - env.state().objects[t].pos[2];
    let low = 0.02 + rel_z + 0.002;
    let goals = [
        [
            env.ground_truth().tcp_pos()[0],
            env.ground_truth().tcp_pos()[1],
            0.15,
        ],
        [o[0] - 0.1, o[1], 0.15],
        [o[0] - 0.1, o[1], low],
        [o[0] + 0.1, o[1], low],
    ];
    let mut ended = None;
    'outer: for goal in goals {
        for _ in 0..60 {
            let tcp = env.ground_truth().tcp_pos();
            let d: Vec<f32> = (0..3)
                .map(|i| ((goal[i] - tcp[i]) / 0.025).clamp(-1.0, 1.0) as f32)
                .collect();
            let s = env.step(&act(d[0], d[1], d[2], true)).unwrap();
            assert!(s.info.grasped, "still holding");
            if s.terminated {
                ended = Some(s);
                break 'outer;
            }
            if (0..3).map(|i| (goal[i] - tcp[i]).abs()).sum::<f64>() < 0.002 {
                break;
            }
        }
    }
    let s = ended.expect("pushing the neighbour ends the episode");
    assert!(s.info.displaced);
    assert!(env.state().objects[other].pos[0] > o[0] + 0.015);
}
