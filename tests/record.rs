//! The data-collection sweep on the simulated robot: every waypoint lies inside the envelope
//! and is reached, both cameras' frames land in the layout `segment convert` reads, and the
//! index names every frame with the TCP it was taken at.

use docir::deploy::SimRig;
use docir::record::{record, Sweep};
use docir::robot::sim::{SimRobot, SimRobotConfig};
use docir::robot::LimitStrategy;
use docir::sim::{EnvConfig, SimEnv};

#[test]
fn a_sweep_saves_both_views_inside_the_envelope() {
    let cfg = EnvConfig {
        width: 48,
        height: 48,
        // A sweep is one long motion, not a training episode.
        max_steps: 100_000,
        ..EnvConfig::default()
    };
    let robot = SimRobot::new(SimEnv::new(cfg).unwrap(), SimRobotConfig::default(), 3).unwrap();
    robot.reset(3).unwrap();
    let mut rig = SimRig::simulated(&robot, LimitStrategy::Error).unwrap();
    let b = rig.arm.envelope().effective_box();
    let sweep = Sweep {
        heights_m: vec![0.15, 0.25],
        spacing_m: 0.12,
        margin_m: 0.03,
        area_xy: Some([[0.30, 0.64], [-0.24, 0.24]]),
    };
    let waypoints = sweep.waypoints(&b).unwrap();
    assert!(waypoints.len() >= 4, "{waypoints:?}");
    for w in &waypoints {
        assert!(b.contains(w), "{w:?} outside {b:?}");
    }
    // Consecutive waypoints are neighbours (a boustrophedon), never a jump across the box.
    for p in waypoints.windows(2) {
        let d: f32 = (0..3)
            .map(|i| (p[1][i] - p[0][i]).powi(2))
            .sum::<f32>()
            .sqrt();
        assert!(d <= 0.12 * 1.0001 + 0.1, "{p:?}");
    }
    let out = std::env::temp_dir().join(format!("docir-record-{}", std::process::id()));
    let r = record(&mut rig, &waypoints[..4], 5, &out, &|| false).unwrap();
    assert_eq!(r.waypoints, 4);
    assert!(r.frames >= 4);
    assert_eq!(
        rig.arm.envelope().stats().refused,
        0,
        "LimitStrategy::Error refused a step"
    );
    let index = std::fs::read_to_string(out.join("frames.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = index
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), r.frames);
    for l in &lines {
        let name = l["frame"].as_str().unwrap();
        for view in ["base", "wrist"] {
            let (rgb, w, h) =
                docir::segment::read_rgb(&out.join(view).join(format!("{name}.png"))).unwrap();
            assert_eq!((w, h), (48, 48));
            assert_eq!(rgb.len(), 48 * 48 * 3);
        }
        let tcp: Vec<f32> = l["tcp_m"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert!(b.contains(&[tcp[0], tcp[1], tcp[2]]), "{l}");
    }
    // The last frame of each waypoint is taken there.
    let last = lines.last().unwrap();
    let tcp = last["tcp_m"].as_array().unwrap();
    let goal = waypoints[3];
    let d: f64 = (0..3)
        .map(|i| (tcp[i].as_f64().unwrap() - f64::from(goal[i])).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(d < 0.006, "{d}");
    // A sweep that cannot fit is a named error.
    let tiny = Sweep {
        margin_m: 1.0,
        ..sweep
    };
    assert!(tiny
        .waypoints(&b)
        .unwrap_err()
        .to_string()
        .contains("margin"));
    std::fs::remove_dir_all(&out).unwrap();
}
