//! The per-step run log (JSONL).

use super::controller::StepTiming;
use super::error::DeployError;
use docir_robot::{Decision, EnvelopeStats};
use std::path::Path;
use std::time::Instant;

use std::io::Write as _;

/// The per-step log of a run: one JSON object per line (`docs/RESULTS.md` lists the fields;
/// `examples/plot_run.rs` draws it).
#[derive(Debug)]
pub struct RunLog {
    path: String,
    out: std::io::BufWriter<std::fs::File>,
    t0: Instant,
}

/// One line of the [`RunLog`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct LogLine {
    /// Milliseconds since the log was opened, when the step started.
    pub t_ms: f64,
    /// What the line is: `step`, `home`, `recovery`, `watchdog`, `fault` (the arm held on a fault),
    /// `dropped_frame` (no usable frame this period: held), `episode_start`, `episode_end`.
    pub event: &'static str,
    /// The episode's seed.
    pub seed: u64,
    /// Step index within the episode (or the motion).
    pub step: usize,
    /// Age of the frames when the arm command was judged, ms (capture → command).
    pub capture_age_ms: Option<f64>,
    /// Per-stage timing, ms.
    pub timing: Option<StepTiming>,
    /// The policy's action `[dx, dy, dz, gripper]` (normalised).
    pub action: Option<[f32; 4]>,
    /// The envelope's verdict: `pass`, `clamped`, `refused`, or `none` (nothing judged).
    pub verdict: &'static str,
    /// The violation clamped away or refused, in words.
    pub violation: Option<String>,
    /// The displacement sent to the arm, m.
    pub sent_delta_m: Option<[f32; 3]>,
    /// Measured TCP when the frames were taken, m.
    pub tcp_m: Option<[f32; 3]>,
    /// The arm controller's target then, m.
    pub target_m: Option<[f32; 3]>,
    /// Gripper closure (0 open, 1 closed), grasp flag.
    pub gripper: Option<(f32, bool)>,
    /// The gripper command sent (+1 close, -1 open), if one was.
    pub gripper_cmd: Option<f32>,
    /// A fault or outcome, in words.
    pub note: Option<String>,
    /// On `episode_end`: what the safety envelope did during the episode.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub envelope: Option<EnvelopeCounts>,
}

/// The safety envelope's decisions over one episode (the `episode_end` line): clamp warnings
/// are rate-limited in the log output, so their count is kept here.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct EnvelopeCounts {
    /// Commands the envelope saw.
    pub commands: u64,
    /// Commands it clamped.
    pub clamped: u64,
    /// Commands it refused.
    pub refused: u64,
    /// Clamp warnings written to the log output.
    pub warnings: u64,
    /// Clamp warnings held back by the rate limit.
    pub warnings_suppressed: u64,
}

impl EnvelopeCounts {
    /// The counts between two snapshots of the envelope's statistics.
    pub fn between(before: &EnvelopeStats, after: &EnvelopeStats) -> Self {
        Self {
            commands: after.commands.saturating_sub(before.commands),
            clamped: after.clamped.saturating_sub(before.clamped),
            refused: after.refused.saturating_sub(before.refused),
            warnings: after.warnings.saturating_sub(before.warnings),
            warnings_suppressed: after
                .warnings_suppressed
                .saturating_sub(before.warnings_suppressed),
        }
    }
}

impl LogLine {
    pub(super) fn new(event: &'static str, seed: u64, step: usize) -> Self {
        Self {
            t_ms: 0.0,
            event,
            seed,
            step,
            capture_age_ms: None,
            timing: None,
            action: None,
            verdict: "none",
            violation: None,
            sent_delta_m: None,
            tcp_m: None,
            target_m: None,
            gripper: None,
            gripper_cmd: None,
            note: None,
            envelope: None,
        }
    }
}

impl RunLog {
    /// Creates (truncates) `path`.
    ///
    /// # Errors
    /// [`DeployError::Log`] when the file cannot be created.
    pub fn create(path: &Path) -> Result<Self, DeployError> {
        let err = |e: std::io::Error| DeployError::Log {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(err)?;
        }
        let file = std::fs::File::create(path).map_err(err)?;
        Ok(Self {
            path: path.display().to_string(),
            out: std::io::BufWriter::new(file),
            t0: Instant::now(),
        })
    }

    /// Appends `line` (stamped now unless it carries a time) and flushes, so a crash loses
    /// nothing written.
    ///
    /// # Errors
    /// [`DeployError::Log`].
    pub fn write(&mut self, mut line: LogLine) -> Result<(), DeployError> {
        if line.t_ms == 0.0 {
            line.t_ms = self.t0.elapsed().as_secs_f64() * 1e3;
        }
        let err = |m: String| DeployError::Log {
            path: self.path.clone(),
            message: m,
        };
        let text = serde_json::to_string(&line).map_err(|e| err(e.to_string()))?;
        writeln!(self.out, "{text}")
            .and_then(|()| self.out.flush())
            .map_err(|e| err(e.to_string()))
    }

    /// Milliseconds since the log was opened.
    pub fn elapsed_ms(&self) -> f64 {
        self.t0.elapsed().as_secs_f64() * 1e3
    }
}

pub(super) fn fill_verdict(line: &mut LogLine, decision: Option<Decision>) {
    match decision {
        Some(Decision::Move { delta, clamped }) => {
            line.sent_delta_m = Some(delta);
            line.verdict = if clamped.is_some() { "clamped" } else { "pass" };
            line.violation = clamped.map(|v| v.to_string());
        }
        Some(Decision::Refuse(v)) => {
            line.verdict = "refused";
            line.violation = Some(v.to_string());
        }
        None => {}
    }
}
