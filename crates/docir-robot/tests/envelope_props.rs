//! Property tests: no sequence of commands (random, NaN, huge, stale, bursty) makes the
//! envelope emit a target outside the workspace, faster than the speed limit or farther
//! ahead of the arm than the lead limit, and an arm outside the box is never commanded.

use docir_robot::{
    ArmState, Decision, EeDeltaCommand, EnvelopeConfig, LimitStrategy, SafetyEnvelope, Vec3,
    Violation,
};
use proptest::prelude::*;

fn any_component() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -0.1f32..0.1,
        2 => -1e3f32..1e3,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
        1 => Just(f32::MAX),
        1 => Just(-f32::MAX),
        1 => Just(f32::MIN_POSITIVE),
    ]
}

#[derive(Debug, Clone)]
struct Step {
    delta: Vec3,
    /// Time since the previous command, µs.
    gap_us: u64,
    /// How old the command's stamp is, µs (sometimes stale, sometimes in the future).
    age_us: i64,
    /// A disturbance added to the measured pose (the arm not following exactly).
    disturbance: Vec3,
    /// How much of the way to its controller's target the arm does *not* cover this step
    /// (0: it arrives; 1: it does not move, and the lead builds up).
    lag: f32,
}

fn step() -> impl Strategy<Value = Step> {
    (
        [any_component(), any_component(), any_component()],
        prop_oneof![4 => 40_000u64..60_000, 2 => 0u64..10_000, 1 => 60_000u64..1_000_000],
        prop_oneof![8 => 0i64..50_000, 1 => 100_001i64..10_000_000, 1 => -10_000_000i64..-100_001],
        [-0.002f32..0.002, -0.002f32..0.002, -0.002f32..0.002],
        prop_oneof![2 => Just(0.0f32), 1 => 0.0f32..1.0, 1 => Just(1.0f32)],
    )
        .prop_map(|(delta, gap_us, age_us, disturbance, lag)| Step {
            delta,
            gap_us,
            age_us,
            disturbance,
            lag,
        })
}

fn strategy() -> impl Strategy<Value = LimitStrategy> {
    prop_oneof![
        Just(LimitStrategy::Error),
        Just(LimitStrategy::Clamp),
        Just(LimitStrategy::ClampWithWarn)
    ]
}

/// Per-axis distance from `p` to the box `[lo, hi]`.
fn dist(p: f32, lo: f32, hi: f32) -> f32 {
    if p < lo {
        lo - p
    } else if p > hi {
        p - hi
    } else {
        0.0
    }
}

fn norm(v: &Vec3) -> f64 {
    v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>().sqrt()
}

/// Drives the envelope from `start`; with `tracking`, the arm has a controller target that
/// it follows with a lag (as Franka's loop), else commands apply to the measured pose.
fn run(
    start: Vec3,
    steps: &[Step],
    strategy: LimitStrategy,
    tracking: bool,
) -> Result<(), TestCaseError> {
    let cfg = EnvelopeConfig {
        strategy: if strategy == LimitStrategy::ClampWithWarn {
            // Same arithmetic as ClampWithWarn, without flooding the test output.
            LimitStrategy::Clamp
        } else {
            strategy
        },
        ..Default::default()
    };
    let mut env = SafetyEnvelope::new(cfg).unwrap();
    let b = env.effective_box();
    let tol = cfg.position_tolerance_m;
    let in_band = |x: &Vec3| (0..3).all(|i| dist(x[i], b.min[i], b.max[i]) <= tol);
    let mut p = start;
    let mut target = start;
    let mut now: u64 = 1_000_000_000;
    let mut last_emit: Option<u64> = None;
    for s in steps {
        now += s.gap_us;
        let stamp = (now as i64 - s.age_us).max(0) as u64;
        let state = ArmState {
            ee_pos: p,
            target_pos: tracking.then_some(target),
            stamp_us: now,
            ..Default::default()
        };
        let a = state.anchor();
        let allowed = {
            let dt = last_emit.map_or(cfg.control_period_us, |t| {
                (now - t).min(cfg.control_period_us)
            });
            f64::from(cfg.max_step_m).min(f64::from(cfg.max_speed_mps) * dt as f64 * 1e-6)
        };
        match env.filter(&EeDeltaCommand::new(s.delta, stamp), &state, now) {
            Decision::Move { delta: e, .. } => {
                prop_assert!(e.iter().all(|v| v.is_finite()), "non-finite output {e:?}");
                prop_assert!(in_band(&p) && in_band(&a), "commanded from outside: {p:?}");
                prop_assert!(
                    norm(&e) <= allowed + 1e-7,
                    "step {} > allowed {allowed}",
                    norm(&e)
                );
                let t = [a[0] + e[0], a[1] + e[1], a[2] + e[2]];
                for i in 0..3 {
                    let before = dist(a[i], b.min[i], b.max[i]);
                    let after = dist(t[i], b.min[i], b.max[i]);
                    prop_assert!(
                        after <= before,
                        "axis {i}: target {t:?} farther from the box than {a:?}"
                    );
                }
                if b.contains(&a) {
                    prop_assert!(b.contains(&t), "target {t:?} left the box from {a:?}");
                }
                let lead = norm(&[t[0] - p[0], t[1] - p[1], t[2] - p[2]]);
                let before = norm(&[a[0] - p[0], a[1] - p[1], a[2] - p[2]]);
                let limit = f64::from(cfg.max_lead_m);
                if before <= limit {
                    prop_assert!(lead <= limit + 1e-6, "target {t:?} leads {p:?} by {lead}");
                } else {
                    prop_assert!(
                        lead <= before + f64::from(tol),
                        "a lagging arm's lead grew: {before} -> {lead}"
                    );
                }
                last_emit = Some(now);
                target = t;
                // The arm follows, slightly off and possibly lagging behind.
                let k = if tracking { 1.0 - s.lag } else { 1.0 };
                p = [0, 1, 2].map(|i| p[i] + k * (t[i] - p[i]) + s.disturbance[i]);
            }
            Decision::Refuse(v) => {
                if !in_band(&p) {
                    prop_assert!(
                        matches!(v, Violation::ArmOutside { .. })
                            || !s.delta.iter().all(|x| x.is_finite())
                            || s.age_us.unsigned_abs() > cfg.max_command_age_us,
                        "{v:?}"
                    );
                }
                if matches!(
                    v,
                    Violation::TooFast { .. }
                        | Violation::OutsideWorkspace { .. }
                        | Violation::Lead { .. }
                ) {
                    // Geometric refusals count as an emission time (nothing moved).
                    last_emit = Some(now);
                }
                // The arm holds: its target is where it is.
                target = p;
            }
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn never_leaves_box_or_speeds_from_inside(
        start in [0.25f32..0.75, -0.35f32..0.35, 0.05f32..0.6],
        steps in prop::collection::vec(step(), 1..80),
        strategy in strategy(),
        tracking in any::<bool>(),
    ) {
        run(start, &steps, strategy, tracking)?;
    }

    #[test]
    fn never_commands_an_arm_outside(
        start in [-2.0f32..2.0, -2.0f32..2.0, -1.0f32..2.0],
        steps in prop::collection::vec(step(), 1..80),
        strategy in strategy(),
        tracking in any::<bool>(),
    ) {
        run(start, &steps, strategy, tracking)?;
    }

    #[test]
    fn watchdog_fires_after_any_silence_longer_than_deadline(
        gaps in prop::collection::vec(0u64..400_000, 1..40),
    ) {
        let cfg = EnvelopeConfig::default();
        let mut env = SafetyEnvelope::new(cfg).unwrap();
        let state = ArmState { ee_pos: [0.5, 0.0, 0.3], ..Default::default() };
        let mut now = 0u64;
        env.filter(&EeDeltaCommand::new([0.0; 3], now), &state, now);
        for g in gaps {
            let fired = env.poll_watchdog(now + g);
            prop_assert_eq!(fired, g > cfg.watchdog_us);
            now += g;
            env.filter(&EeDeltaCommand::new([0.0; 3], now), &state, now);
        }
    }
}
