//! The envelope reports clamps through `log` (the binary picks the output) under
//! `ClampWithWarn`, at most once per `WARN_INTERVAL_US` with a count of the clamps in between,
//! and never under `Clamp`. Its own test binary: the global logger can be set once per process.

use std::sync::Mutex;

use docir_robot::{
    ArmState, Decision, EeDeltaCommand, EnvelopeConfig, LimitStrategy, SafetyEnvelope,
    WARN_INTERVAL_US,
};

static LINES: Mutex<Vec<(log::Level, String)>> = Mutex::new(Vec::new());

struct Capture;

impl log::Log for Capture {
    fn enabled(&self, _: &log::Metadata<'_>) -> bool {
        true
    }
    fn log(&self, record: &log::Record<'_>) {
        LINES
            .lock()
            .unwrap()
            .push((record.level(), record.args().to_string()));
    }
    fn flush(&self) {}
}

/// Commands straight down into the table at `times_us` (each one clamped), then a small step
/// that passes; returns the clamp count and the envelope's warning counters.
fn clamped_moves(strategy: LimitStrategy, times_us: &[u64]) -> (usize, u64, u64) {
    let mut e = SafetyEnvelope::new(EnvelopeConfig {
        strategy,
        max_command_age_us: u64::MAX,
        watchdog_us: u64::MAX,
        ..Default::default()
    })
    .unwrap();
    let state = ArmState {
        ee_pos: [0.5, 0.0, 0.02],
        ..Default::default()
    };
    let mut clamped = 0;
    let last = times_us.last().copied().unwrap_or(0) + 50_000;
    let moves = times_us
        .iter()
        .map(|&t| ([0.0, 0.0, -1.0], t))
        .chain([([0.001, 0.0, 0.0], last)]);
    for (d, t) in moves {
        let state = ArmState {
            stamp_us: t,
            ..state
        };
        if let Decision::Move {
            clamped: Some(_), ..
        } = e.filter(&EeDeltaCommand::new(d, t), &state, t)
        {
            clamped += 1;
        }
    }
    let s = e.stats();
    (clamped, s.warnings, s.warnings_suppressed)
}

#[test]
fn clamp_with_warn_warns_at_most_once_an_interval_and_clamp_never() {
    log::set_logger(&Capture).unwrap();
    log::set_max_level(log::LevelFilter::Trace);
    // 20 Hz for 1.5 s: 30 clamps.
    let times: Vec<u64> = (0..30).map(|i| i * 50_000).collect();
    assert_eq!(clamped_moves(LimitStrategy::Clamp, &times), (30, 0, 0));
    assert!(LINES.lock().unwrap().is_empty());
    // One warning at t = 0 and one at t = WARN_INTERVAL_US naming the 19 clamps in between;
    // the other 10 are counted, not written.
    assert_eq!(WARN_INTERVAL_US, 1_000_000);
    assert_eq!(
        clamped_moves(LimitStrategy::ClampWithWarn, &times),
        (30, 2, 28)
    );
    let lines = LINES.lock().unwrap();
    assert_eq!(lines.len(), 2, "{lines:?}");
    for (level, text) in lines.iter() {
        assert_eq!(*level, log::Level::Warn);
        assert!(text.contains("clamped"), "{text}");
    }
    assert!(
        lines[1]
            .1
            .contains("(19 more clamps since the last warning)"),
        "{}",
        lines[1].1
    );
}
