//! The envelope reports clamps through `log` (the binary picks the output), once per clamped
//! command under `ClampWithWarn` and never under `Clamp`. Its own test binary: the global
//! logger can be set once per process.

use std::sync::Mutex;

use docir_robot::{
    ArmState, Decision, EeDeltaCommand, EnvelopeConfig, LimitStrategy, SafetyEnvelope,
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

fn clamped_moves(strategy: LimitStrategy) -> usize {
    let mut e = SafetyEnvelope::new(EnvelopeConfig {
        strategy,
        ..Default::default()
    })
    .unwrap();
    let state = ArmState {
        ee_pos: [0.5, 0.0, 0.02],
        ..Default::default()
    };
    // Straight down into the table, then a small step that passes.
    let mut clamped = 0;
    for (i, d) in [[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.001, 0.0, 0.0]]
        .iter()
        .enumerate()
    {
        let t = i as u64 * 50_000;
        if let Decision::Move {
            clamped: Some(_), ..
        } = e.filter(&EeDeltaCommand::new(*d, t), &state, t)
        {
            clamped += 1;
        }
    }
    clamped
}

#[test]
fn clamp_with_warn_logs_one_warning_per_clamped_command_and_clamp_none() {
    log::set_logger(&Capture).unwrap();
    log::set_max_level(log::LevelFilter::Trace);
    assert_eq!(clamped_moves(LimitStrategy::Clamp), 2);
    assert!(LINES.lock().unwrap().is_empty());
    assert_eq!(clamped_moves(LimitStrategy::ClampWithWarn), 2);
    let lines = LINES.lock().unwrap();
    assert_eq!(lines.len(), 2, "{lines:?}");
    for (level, text) in lines.iter() {
        assert_eq!(*level, log::Level::Warn);
        assert!(text.contains("clamped"), "{text}");
    }
}
