//! The safety envelope and the [`SafeArm`] decorator that enforces it.
//!
//! # What the envelope guarantees
//! Let `B = workspace ∩ {z ≥ table_clearance_m}` be the box, `p` the *measured* TCP position,
//! `a` the *anchor* (the arm controller's own target, [`ArmState::anchor`]; `p` for arms
//! without one) and `e` the emitted displacement (the arm is driven to `t = a + e`). For every
//! command it lets through:
//!
//! 1. `e` is finite; non-finite commands, non-finite states and stale commands (older than
//!    `max_command_age_us`) are refused (the arm is told to [`hold`](crate::Arm::hold)) under
//!    every strategy.
//! 2. `|e| ≤ min(max_step_m, max_speed_mps · Δt)` with `Δt = min(now − last_emit, period)`
//!    (the first command uses `Δt = period`), so the target never moves faster than
//!    `max_speed_mps`, however fast commands arrive.
//! 3. `t ∈ B` whenever `a ∈ B`; an anchor in the tolerance band around `B` (below) only
//!    yields targets no farther outside.
//! 4. `|t − p| ≤ max_lead_m` whenever `|a − p| ≤ max_lead_m`: the target never runs
//!    farther ahead of the measured arm than this, so an arm slower than the commands, or a
//!    frame error between target and measurement, cannot accumulate into a runaway. A target
//!    already further ahead (the arm fell behind) is only walked back towards the arm; one
//!    more than twice as far is refused ([`Violation::Lead`]: the arm does not follow).
//!
//! The box is never widened. An arm measured outside `B` by more than `position_tolerance_m`
//! (sensor noise and tracking error at the boundary) is *not commanded at all*: every command
//! is refused with [`Violation::ArmOutside`]. The only motion allowed then is the explicit,
//! slow [`SafeArm::recovery_step`] towards the box, at `recovery_speed_mps`, which a person
//! has to ask for.
//!
//! # Clamping ([`LimitStrategy::Clamp`], [`LimitStrategy::ClampWithWarn`])
//! ```text
//! t_i = clamp(a_i + d_i, lo_i, hi_i)                     (per axis, the box B itself)
//! e   = (t − a) · min(1, s / |t − a|),  s = min(max_step_m, max_speed_mps · Δt)
//! e   = e · σ,  σ = max{σ ∈ [0, 1] : |a + σe − p| ≤ max_lead_m}
//! ```
//! Both scalings move `t` towards `a` along a segment, which stays in the box (convex, and it
//! contains `a`) and in the lead ball around `p` (convex, contains `a`). When `a` itself
//! leads by more than `max_lead_m`, the request is ignored and `t` moves from `a` towards
//! the box point nearest `p`, by at most the step limit. [`LimitStrategy::Error`] refuses (and holds) any command
//! that would need clamping.
//!
//! # Watchdog
//! Once a first command has been accepted, if no fresh command is accepted for
//! `watchdog_us`, [`SafetyEnvelope::poll_watchdog`] reports that a stop is due, once, and
//! [`SafeArm::tick`] then calls `hold()` on the arm. Call `tick()` every control period (the
//! Franka backend additionally settles on its last target on its own when targets stop
//! arriving).

use core::fmt;

use crate::error::{Error, ErrorKind, ErrorType};
use crate::traits::{Arm, Clock};
use crate::types::{ArmState, EeDeltaCommand, Vec3};

/// An axis-aligned box for the TCP position, metres, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vec3,
    /// Upper corner.
    pub max: Vec3,
}

impl Workspace {
    /// Whether `p` lies inside (boundary included).
    pub fn contains(&self, p: &Vec3) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The length of the box's diagonal, m (a sphere of this radius around any point of the
    /// box encloses it).
    pub fn diagonal_m(&self) -> f32 {
        norm(&[
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ])
    }

    /// Whether the box is well formed (finite, `min ≤ max` on every axis).
    pub fn is_valid(&self) -> bool {
        (0..3).all(|i| {
            self.min[i].is_finite() && self.max[i].is_finite() && self.min[i] <= self.max[i]
        })
    }
}

/// What the envelope does with a command that breaks a geometric limit (step, speed,
/// workspace, table). Non-finite, stale and bad-state commands are always refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LimitStrategy {
    /// Refuse the command, hold the arm, return an error.
    Error,
    /// Clamp silently (counted in [`EnvelopeStats::clamped`]).
    Clamp,
    /// Clamp, count, and log a warning per clamped command (`log::warn!`; the binary's
    /// logger decides where it goes).
    #[default]
    ClampWithWarn,
}

/// Limits of the [`SafetyEnvelope`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeConfig {
    /// Box the TCP must stay in.
    pub workspace: Workspace,
    /// Minimum TCP height above the table top (z = 0), metres; tightens `workspace.min[2]`.
    pub table_clearance_m: f32,
    /// Largest TCP displacement per command, metres.
    pub max_step_m: f32,
    /// Largest TCP target speed, m/s.
    pub max_speed_mps: f32,
    /// Nominal control period, µs (50 000 at 20 Hz).
    pub control_period_us: u64,
    /// Stop the arm when no fresh command was accepted for this long, µs.
    pub watchdog_us: u64,
    /// Refuse commands whose `stamp_us` is farther than this from now, µs. Stamp commands
    /// with the capture time of the frames they were computed from, so slow perception
    /// makes the arm hold.
    pub max_command_age_us: u64,
    /// Largest distance the target may lead the measured TCP, metres.
    pub max_lead_m: f32,
    /// How far outside the box a *measured* position may lie and still count as inside
    /// (noise, tracking error at the boundary), metres. Targets always stay in the box.
    pub position_tolerance_m: f32,
    /// Speed of the explicit recovery move into the box, m/s.
    pub recovery_speed_mps: f32,
    /// What to do with commands beyond a geometric limit.
    pub strategy: LimitStrategy,
}

impl Default for EnvelopeConfig {
    /// A box in front of a Panda on a table: x 0.2–0.8, y ±0.4, z 0–0.7 m, 1 cm table
    /// clearance, 3 cm steps at 20 Hz (0.6 m/s), watchdog 3 periods, commands ≤ 2 periods old,
    /// a target at most 5 cm ahead of the arm, 5 mm position tolerance, 5 cm/s recovery.
    fn default() -> Self {
        Self {
            workspace: Workspace {
                min: [0.2, -0.4, 0.0],
                max: [0.8, 0.4, 0.7],
            },
            table_clearance_m: 0.01,
            max_step_m: 0.03,
            max_speed_mps: 0.6,
            control_period_us: 50_000,
            watchdog_us: 150_000,
            max_command_age_us: 100_000,
            max_lead_m: 0.05,
            position_tolerance_m: 0.005,
            recovery_speed_mps: 0.05,
            strategy: LimitStrategy::ClampWithWarn,
        }
    }
}

/// Why a command was changed or refused.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Violation {
    /// A command component was NaN or ±∞.
    NonFinite,
    /// The arm reported a non-finite state, so no safe target can be computed.
    BadState,
    /// The command's stamp is `age_us` away from now.
    Stale {
        /// `|now − stamp|`, µs.
        age_us: u64,
    },
    /// The requested step is longer than the step/speed limit.
    TooFast {
        /// Requested `|d|`, metres.
        requested_m: f32,
        /// Allowed `min(max_step, max_speed · Δt)`, metres.
        allowed_m: f32,
    },
    /// The target would leave the workspace box or go below the table clearance.
    OutsideWorkspace {
        /// The requested target `a + d`.
        target: Vec3,
    },
    /// The arm (or its controller's target) is outside the box: it is not commanded until an
    /// explicit recovery move brings it back.
    ArmOutside {
        /// The measured (or target) position that lies outside.
        position: Vec3,
    },
    /// The target would lead the measured TCP by more than `max_lead_m`.
    Lead {
        /// `|t − p|` of the request (or of the current anchor), metres.
        lead_m: f32,
    },
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Violation::NonFinite => f.write_str("command has a NaN or infinite component"),
            Violation::BadState => f.write_str("arm state is not finite"),
            Violation::Stale { age_us } => write!(f, "command is stale ({age_us} µs old)"),
            Violation::TooFast {
                requested_m,
                allowed_m,
            } => write!(
                f,
                "step of {requested_m} m exceeds the allowed {allowed_m} m this period"
            ),
            Violation::OutsideWorkspace { target } => write!(
                f,
                "target ({}, {}, {}) is outside the workspace or below the table clearance",
                target[0], target[1], target[2]
            ),
            Violation::ArmOutside { position } => write!(
                f,
                "the arm is at ({}, {}, {}), outside the envelope: not commanded (an explicit \
                 recovery move can bring it back)",
                position[0], position[1], position[2]
            ),
            Violation::Lead { lead_m } => write!(
                f,
                "the target would lead the measured TCP by {lead_m} m (frame error or arm \
                 not following)"
            ),
        }
    }
}

/// A refused command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SafetyError {
    /// The command broke a limit and was refused (the arm holds).
    #[error("safety envelope refused the command: {0}")]
    Refused(Violation),
    /// The envelope's configuration is unusable.
    #[error("invalid envelope configuration: {0}")]
    InvalidConfig(&'static str),
}

impl Error for SafetyError {
    fn kind(&self) -> ErrorKind {
        match self {
            SafetyError::Refused(Violation::NonFinite) => ErrorKind::InvalidCommand,
            _ => ErrorKind::SafetyViolation,
        }
    }
}

/// Counters of what the envelope did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EnvelopeStats {
    /// Commands seen.
    pub commands: u64,
    /// Commands passed unchanged.
    pub passed: u64,
    /// Commands passed after clamping.
    pub clamped: u64,
    /// Commands refused (arm held).
    pub refused: u64,
    /// Stops commanded by the watchdog.
    pub watchdog_stops: u64,
    /// Clamp warnings logged ([`LimitStrategy::ClampWithWarn`]).
    pub warnings: u64,
    /// Clamp warnings left out because one was logged less than [`WARN_INTERVAL_US`] before
    /// (an arm lagging for a whole episode clamps every step); the next warning counts them.
    pub warnings_suppressed: u64,
    /// The latest violation, if any.
    pub last_violation: Option<Violation>,
}

/// The envelope's verdict on one command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Send this (possibly clamped) displacement.
    Move {
        /// The safe displacement, metres.
        delta: Vec3,
        /// The violation that was clamped away, if any.
        clamped: Option<Violation>,
    },
    /// Hold; under [`LimitStrategy::Error`] or for unclampable violations.
    Refuse(Violation),
}

/// Least time between two clamp warnings, µs: at 20 Hz a lagging arm would otherwise log one
/// every step.
pub const WARN_INTERVAL_US: u64 = 1_000_000;

/// Limits on TCP commands, with a watchdog. `no_std`, no allocation.
#[derive(Debug, Clone)]
pub struct SafetyEnvelope {
    cfg: EnvelopeConfig,
    last_warn_us: Option<u64>,
    unwarned: u64,
    last_emit_us: Option<u64>,
    last_fresh_us: Option<u64>,
    stopped: bool,
    stats: EnvelopeStats,
}

/// The next `f32` towards zero (0 stays 0).
fn toward_zero(x: f32) -> f32 {
    if x == 0.0 {
        0.0
    } else {
        f32::from_bits(x.to_bits() - 1)
    }
}

fn norm(v: &Vec3) -> f32 {
    libm::sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
}

fn dist(x: &Vec3, y: &Vec3) -> f32 {
    norm(&[x[0] - y[0], x[1] - y[1], x[2] - y[2]])
}

impl SafetyEnvelope {
    /// An envelope with these limits.
    ///
    /// # Errors
    /// [`SafetyError::InvalidConfig`] if the box is malformed, the table clearance leaves it
    /// empty, or a limit is not finite and positive.
    pub fn new(cfg: EnvelopeConfig) -> Result<Self, SafetyError> {
        if !cfg.workspace.is_valid() {
            return Err(SafetyError::InvalidConfig(
                "workspace box must be finite with min <= max",
            ));
        }
        if !cfg.table_clearance_m.is_finite() || cfg.table_clearance_m > cfg.workspace.max[2] {
            return Err(SafetyError::InvalidConfig(
                "table clearance must be finite and below the workspace top",
            ));
        }
        if !(cfg.max_step_m.is_finite() && cfg.max_step_m > 0.0) {
            return Err(SafetyError::InvalidConfig(
                "max_step_m must be finite and > 0",
            ));
        }
        if !(cfg.max_speed_mps.is_finite() && cfg.max_speed_mps > 0.0) {
            return Err(SafetyError::InvalidConfig(
                "max_speed_mps must be finite and > 0",
            ));
        }
        for (v, what) in [
            (cfg.max_lead_m, "max_lead_m must be finite and > 0"),
            (
                cfg.recovery_speed_mps,
                "recovery_speed_mps must be finite and > 0",
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SafetyError::InvalidConfig(what));
            }
        }
        if !(cfg.position_tolerance_m.is_finite() && cfg.position_tolerance_m >= 0.0) {
            return Err(SafetyError::InvalidConfig(
                "position_tolerance_m must be finite and >= 0",
            ));
        }
        if cfg.control_period_us == 0 || cfg.watchdog_us == 0 {
            return Err(SafetyError::InvalidConfig(
                "control_period_us and watchdog_us must be > 0",
            ));
        }
        Ok(Self {
            cfg,
            last_warn_us: None,
            unwarned: 0,
            last_emit_us: None,
            last_fresh_us: None,
            stopped: false,
            stats: EnvelopeStats::default(),
        })
    }

    /// The limits.
    pub fn config(&self) -> &EnvelopeConfig {
        &self.cfg
    }

    /// What the envelope has done so far.
    pub fn stats(&self) -> &EnvelopeStats {
        &self.stats
    }

    /// The effective box: the workspace with its floor raised to the table clearance.
    pub fn effective_box(&self) -> Workspace {
        let mut b = self.cfg.workspace;
        b.min[2] = b.min[2].max(self.cfg.table_clearance_m);
        b
    }

    /// Whether the watchdog has stopped the arm and no fresh command has come since.
    pub fn is_stopped(&self) -> bool {
        self.stopped
    }

    /// The step allowed at `now_us`: `min(max_step, max_speed · min(now − last_emit, period))`.
    pub fn allowed_step_m(&self, now_us: u64) -> f32 {
        let dt_us = match self.last_emit_us {
            Some(t) => now_us.saturating_sub(t).min(self.cfg.control_period_us),
            None => self.cfg.control_period_us,
        };
        let by_speed = self.cfg.max_speed_mps * (dt_us as f32 * 1e-6);
        self.cfg.max_step_m.min(by_speed)
    }

    /// Logs a clamp, at most once per [`WARN_INTERVAL_US`]; the ones left out are counted
    /// and named in the next warning.
    fn warn(&mut self, v: Violation, now_us: u64) {
        let due = self
            .last_warn_us
            .is_none_or(|t| now_us.saturating_sub(t) >= WARN_INTERVAL_US);
        if !due {
            self.unwarned += 1;
            self.stats.warnings_suppressed += 1;
            return;
        }
        match core::mem::take(&mut self.unwarned) {
            0 => log::warn!("safety envelope clamped a command: {v}"),
            n => log::warn!(
                "safety envelope clamped a command: {v} ({n} more clamps since the last warning)"
            ),
        }
        self.stats.warnings += 1;
        self.last_warn_us = Some(now_us);
    }

    fn refuse(&mut self, v: Violation) -> Decision {
        self.stats.refused += 1;
        self.stats.last_violation = Some(v);
        Decision::Refuse(v)
    }

    /// Judges `cmd` given the measured `state` at `now_us` (see the module docs for the
    /// formula). Updates the watchdog and the counters.
    pub fn filter(&mut self, cmd: &EeDeltaCommand, state: &ArmState, now_us: u64) -> Decision {
        self.stats.commands += 1;
        match self.would_refuse(cmd, state, now_us) {
            Some(v @ (Violation::NonFinite | Violation::BadState | Violation::Stale { .. })) => {
                return self.refuse(v)
            }
            refusal => {
                // From here on the command is fresh: it feeds the watchdog even if refused for
                // geometry, because the policy is alive.
                self.last_fresh_us = Some(now_us);
                self.stopped = false;
                if let Some(v) = refusal {
                    return self.refuse(v);
                }
            }
        }
        let p = state.ee_pos;
        let a = state.anchor();
        let b = self.effective_box();
        let d = cmd.delta;
        let requested = [a[0] + d[0], a[1] + d[1], a[2] + d[2]];
        let allowed = self.allowed_step_m(now_us);
        let requested_m = norm(&d);

        let mut violation = None;
        if !b.contains(&requested) {
            violation = Some(Violation::OutsideWorkspace { target: requested });
        }
        let lead = dist(&requested, &p);
        if lead > self.cfg.max_lead_m && lead > dist(&a, &p) {
            violation = Some(Violation::Lead { lead_m: lead });
        }
        if requested_m > allowed {
            violation = Some(Violation::TooFast {
                requested_m,
                allowed_m: allowed,
            });
        }
        if let Some(v) = violation {
            if self.cfg.strategy == LimitStrategy::Error {
                self.last_emit_us = Some(now_us);
                return self.refuse(v);
            }
        }

        // Unchanged commands pass bit for bit: `a + d` is exactly what was checked.
        let e = match violation {
            None => d,
            Some(_) => self.clamp(&a, &p, &requested, allowed),
        };
        self.last_emit_us = Some(now_us);
        match violation {
            None => self.stats.passed += 1,
            Some(v) => {
                self.stats.clamped += 1;
                self.stats.last_violation = Some(v);
                if self.cfg.strategy == LimitStrategy::ClampWithWarn {
                    self.warn(v, now_us);
                }
            }
        }
        Decision::Move {
            delta: e,
            clamped: violation,
        }
    }

    /// The refusal [`filter`](Self::filter) would give `cmd` whatever its displacement: not
    /// finite, a bad state, stale, the arm outside the box, or the target already leading by
    /// more than `max_lead_m`. Changes nothing: a caller checks this before commanding other
    /// devices (the gripper) on the same observation.
    pub fn would_refuse(
        &self,
        cmd: &EeDeltaCommand,
        state: &ArmState,
        now_us: u64,
    ) -> Option<Violation> {
        if !cmd.is_finite() {
            return Some(Violation::NonFinite);
        }
        if !state.is_finite() {
            return Some(Violation::BadState);
        }
        let age_us = now_us.abs_diff(cmd.stamp_us);
        if age_us > self.cfg.max_command_age_us {
            return Some(Violation::Stale { age_us });
        }
        let (p, a) = (state.ee_pos, state.anchor());
        if let Some(v) = self.arm_outside(&p, &a) {
            return Some(v);
        }
        // A lead up to twice the limit is walked back by clamping; more is a frame error or
        // an arm that does not follow at all.
        let lead_m = dist(&a, &p);
        (lead_m > 2.0 * self.cfg.max_lead_m).then_some(Violation::Lead { lead_m })
    }

    /// How far `p` lies outside the box grown by the position tolerance, metres (0 inside):
    /// a deployment loop holds through a small excursion at the edge (tracking overshoot,
    /// sensor noise) and stops on a large one.
    pub fn outside_by_m(&self, p: &Vec3) -> f32 {
        let t = self.tolerance_box();
        let d = [0, 1, 2].map(|i| (t.min[i] - p[i]).max(p[i] - t.max[i]).max(0.0));
        norm(&d)
    }

    /// The box grown by the position tolerance: where a *measured* position may lie.
    fn tolerance_box(&self) -> Workspace {
        let mut b = self.effective_box();
        let tol = self.cfg.position_tolerance_m;
        for i in 0..3 {
            b.min[i] -= tol;
            b.max[i] += tol;
        }
        b
    }

    /// Whether the arm (measured `p`) or its controller's target `a` lies outside the box
    /// beyond the tolerance.
    fn arm_outside(&self, p: &Vec3, a: &Vec3) -> Option<Violation> {
        let t = self.tolerance_box();
        [p, a]
            .into_iter()
            .find(|x| !t.contains(x))
            .map(|x| Violation::ArmOutside { position: *x })
    }

    /// The clamped displacement from `a` for a request `r` (see the module docs).
    fn clamp(&self, a: &Vec3, p: &Vec3, r: &Vec3, allowed: f32) -> Vec3 {
        let b = self.effective_box();
        let mut e = [0.0f32; 3];
        for i in 0..3 {
            // An anchor in the tolerance band may stay where it is, never go farther out.
            let lo = b.min[i].min(a[i]);
            let hi = b.max[i].max(a[i]);
            e[i] = r[i].clamp(lo, hi) - a[i];
            // `t - a` is rounded: step towards zero until `a + e` is inside again.
            let mut guard = 0;
            while !(lo..=hi).contains(&(a[i] + e[i])) && guard < 8 {
                e[i] = toward_zero(e[i]);
                guard += 1;
            }
        }
        let n = norm(&e);
        if n > allowed {
            // A little below the limit so f32 rounding of a + e cannot exceed it.
            let s = allowed / n * (1.0 - 1e-6);
            for v in &mut e {
                *v *= s;
            }
        }
        let w = [a[0] - p[0], a[1] - p[1], a[2] - p[2]];
        let l = self.cfg.max_lead_m;
        let lead = norm(&w);
        if lead > l {
            // The arm lags more than the lead allows: walk the target back towards the box
            // point nearest the arm (the distance to the arm shrinks all along that segment,
            // which stays in the box), ignoring the request until the arm has caught up.
            let q = [0, 1, 2].map(|i| p[i].clamp(b.min[i].min(a[i]), b.max[i].max(a[i])));
            let back = [q[0] - a[0], q[1] - a[1], q[2] - a[2]];
            let n = norm(&back);
            if n == 0.0 {
                return [0.0; 3];
            }
            let step = allowed.min(lead - l * (1.0 - 1e-5)).min(n) * (1.0 - 1e-6);
            return back.map(|v| v / n * step);
        }
        // Largest σ with |w + σe| ≤ L, w = a − p.
        let t = [w[0] + e[0], w[1] + e[1], w[2] + e[2]];
        if norm(&t) > l {
            let ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
            let we = w[0] * e[0] + w[1] * e[1] + w[2] * e[2];
            let ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
            let disc = (we * we - ee * (ww - l * l)).max(0.0);
            let sigma = ((-we + libm::sqrtf(disc)) / ee).clamp(0.0, 1.0) * (1.0 - 1e-5);
            for v in &mut e {
                *v *= sigma;
            }
        }
        e
    }

    /// The displacement of one period of the explicit recovery move: from the anchor towards
    /// the box point nearest the measured TCP (1 cm inside each face), at most
    /// `recovery_speed_mps · Δt` long. `None` once the arm is inside the box.
    ///
    /// # Errors
    /// The violation when the state is not finite, or the target already leads by more
    /// than twice `max_lead_m` (the arm is not following).
    pub fn recovery_delta(
        &mut self,
        state: &ArmState,
        now_us: u64,
    ) -> Result<Option<Vec3>, Violation> {
        if !state.is_finite() {
            return Err(Violation::BadState);
        }
        let b = self.effective_box();
        let (p, a) = (state.ee_pos, state.anchor());
        if b.contains(&p) && self.tolerance_box().contains(&a) {
            return Ok(None);
        }
        let lead = dist(&a, &p);
        if lead > 2.0 * self.cfg.max_lead_m {
            return Err(Violation::Lead { lead_m: lead });
        }
        let mut goal = [0.0f32; 3];
        for i in 0..3 {
            let m = (0.5 * (b.max[i] - b.min[i])).min(0.01);
            goal[i] = p[i].clamp(b.min[i] + m, b.max[i] - m);
        }
        let dir = [goal[0] - a[0], goal[1] - a[1], goal[2] - a[2]];
        let n = norm(&dir);
        let dt_us = match self.last_emit_us {
            Some(t) => now_us.saturating_sub(t).min(self.cfg.control_period_us),
            None => self.cfg.control_period_us,
        };
        let step = (self.cfg.recovery_speed_mps * (dt_us as f32 * 1e-6)).min(n);
        self.last_emit_us = Some(now_us);
        if n == 0.0 {
            return Ok(Some([0.0; 3]));
        }
        Ok(Some(dir.map(|v| v / n * step)))
    }

    /// Whether a watchdog stop is due at `now_us`: true once per silence longer than
    /// `watchdog_us` after the last fresh command (never before the first one).
    pub fn poll_watchdog(&mut self, now_us: u64) -> bool {
        match self.last_fresh_us {
            Some(t) if !self.stopped && now_us.saturating_sub(t) > self.cfg.watchdog_us => {
                self.stopped = true;
                self.stats.watchdog_stops += 1;
                true
            }
            _ => false,
        }
    }

    /// Forgets timing history (after a recovery or a reset of the episode).
    pub fn reset(&mut self) {
        self.last_emit_us = None;
        self.last_fresh_us = None;
        self.stopped = false;
    }
}

/// The error of a [`SafeArm`]: the envelope refused, or the arm failed.
#[derive(Debug)]
#[non_exhaustive]
pub enum SafeArmError<E> {
    /// The envelope refused the command; the arm was told to hold.
    Safety(SafetyError),
    /// The wrapped arm failed.
    Arm(E),
}

impl<E: fmt::Display> fmt::Display for SafeArmError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SafeArmError::Safety(e) => write!(f, "{e}"),
            SafeArmError::Arm(e) => write!(f, "arm error: {e}"),
        }
    }
}

impl<E: fmt::Debug + fmt::Display> core::error::Error for SafeArmError<E> {}

impl<E: Error> Error for SafeArmError<E> {
    fn kind(&self) -> ErrorKind {
        match self {
            SafeArmError::Safety(e) => e.kind(),
            SafeArmError::Arm(e) => e.kind(),
        }
    }
}

/// An arm whose error recovery can be asked for explicitly (Franka: `automatic_error_recovery`).
pub trait Recover: ErrorType {
    /// Clears a latched fault (reflex) so motion commands are accepted again.
    fn recover(&mut self) -> Result<(), Self::Error>;
}

/// An [`Arm`] decorator that passes every command through a [`SafetyEnvelope`].
///
/// The wrapped arm is only reachable by shared reference ([`SafeArm::inner`]), so a policy
/// output cannot reach the driver any other way.
#[derive(Debug)]
pub struct SafeArm<A, C> {
    arm: A,
    clock: C,
    envelope: SafetyEnvelope,
    last: Option<Decision>,
}

impl<A: Arm, C: Clock> SafeArm<A, C> {
    /// Wraps `arm`; `clock` must be the arm's time base (the one its state and the commands'
    /// `stamp_us` use).
    pub fn new(arm: A, envelope: SafetyEnvelope, clock: C) -> Self {
        Self {
            arm,
            clock,
            envelope,
            last: None,
        }
    }

    /// The envelope's verdict on the latest command (`None` before the first, or when the
    /// state could not be read): what was sent, clamped or refused, for the run log.
    pub fn last_decision(&self) -> Option<Decision> {
        self.last
    }

    /// The envelope (limits and counters).
    pub fn envelope(&self) -> &SafetyEnvelope {
        &self.envelope
    }

    /// The wrapped arm, read-only.
    pub fn inner(&self) -> &A {
        &self.arm
    }

    /// The current time on the envelope's clock, µs (stamp commands with this or with the
    /// observation's `stamp_us`).
    pub fn now_us(&mut self) -> u64 {
        self.clock.now_us()
    }

    /// Runs the watchdog: holds the arm if no fresh command came for `watchdog_us`.
    /// Returns whether it commanded a stop. Call every control period.
    ///
    /// # Errors
    /// [`SafeArmError::Arm`] if the hold itself failed.
    pub fn tick(&mut self) -> Result<bool, SafeArmError<A::Error>> {
        let now = self.clock.now_us();
        if self.envelope.poll_watchdog(now) {
            self.arm.hold().map_err(SafeArmError::Arm)?;
            return Ok(true);
        }
        Ok(false)
    }

    /// One period of the explicit, slow recovery move into the box (see
    /// [`SafetyEnvelope::recovery_delta`]): call it every control period, only when a person
    /// asked for the arm to be brought back. Returns `true` once the arm is inside (nothing
    /// is sent then).
    ///
    /// # Errors
    /// [`SafeArmError::Safety`] when no safe recovery step exists (the arm holds),
    /// [`SafeArmError::Arm`] when the driver fails.
    pub fn recovery_step(&mut self) -> Result<bool, SafeArmError<A::Error>> {
        let state = self.arm.state().map_err(SafeArmError::Arm)?;
        let now = self.clock.now_us();
        match self.envelope.recovery_delta(&state, now) {
            Ok(None) => Ok(true),
            Ok(Some(delta)) => {
                self.arm
                    .command_ee_delta(&EeDeltaCommand::new(delta, now))
                    .map_err(SafeArmError::Arm)?;
                Ok(false)
            }
            Err(v) => {
                self.arm.hold().map_err(SafeArmError::Arm)?;
                Err(SafeArmError::Safety(SafetyError::Refused(v)))
            }
        }
    }

    /// Clears a latched arm fault (only when the caller asks) and resets the envelope's timing.
    ///
    /// # Errors
    /// [`SafeArmError::Arm`] if the arm could not recover.
    pub fn recover(&mut self) -> Result<(), SafeArmError<A::Error>>
    where
        A: Recover,
    {
        Recover::recover(&mut self.arm).map_err(SafeArmError::Arm)?;
        self.envelope.reset();
        Ok(())
    }
}

impl<A: Arm, C> ErrorType for SafeArm<A, C> {
    type Error = SafeArmError<A::Error>;
}

impl<A: Arm, C: Clock> Arm for SafeArm<A, C> {
    fn state(&mut self) -> Result<ArmState, Self::Error> {
        self.arm.state().map_err(SafeArmError::Arm)
    }

    /// # Errors
    /// [`SafeArmError::Safety`] when refused (after holding the arm); [`SafeArmError::Arm`]
    /// when reading the state or sending fails (the arm is told to hold, best effort).
    fn command_ee_delta(&mut self, cmd: &EeDeltaCommand) -> Result<(), Self::Error> {
        self.last = None;
        let state = match self.arm.state() {
            Ok(s) => s,
            Err(e) => {
                let _ = self.arm.hold();
                return Err(SafeArmError::Arm(e));
            }
        };
        let now = self.clock.now_us();
        let decision = self.envelope.filter(cmd, &state, now);
        self.last = Some(decision);
        match decision {
            Decision::Move { delta, .. } => {
                let safe = EeDeltaCommand::new(delta, cmd.stamp_us);
                if let Err(e) = self.arm.command_ee_delta(&safe) {
                    let _ = self.arm.hold();
                    return Err(SafeArmError::Arm(e));
                }
                Ok(())
            }
            Decision::Refuse(v) => {
                self.arm.hold().map_err(SafeArmError::Arm)?;
                Err(SafeArmError::Safety(SafetyError::Refused(v)))
            }
        }
    }

    fn hold(&mut self) -> Result<(), Self::Error> {
        self.arm.hold().map_err(SafeArmError::Arm)
    }

    /// Starts the arm's motion session with the envelope's timing reset (the watchdog arms
    /// with the first command).
    fn start_motion(&mut self) -> Result<(), Self::Error> {
        self.envelope.reset();
        self.arm.start_motion().map_err(SafeArmError::Arm)
    }

    fn stop_motion(&mut self) -> Result<(), Self::Error> {
        self.arm.stop_motion().map_err(SafeArmError::Arm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state_at(p: Vec3) -> ArmState {
        ArmState {
            ee_pos: p,
            ..Default::default()
        }
    }

    fn env(strategy: LimitStrategy) -> SafetyEnvelope {
        SafetyEnvelope::new(EnvelopeConfig {
            strategy,
            ..Default::default()
        })
        .unwrap()
    }

    #[test]
    fn passes_small_steps_unchanged() {
        let mut e = env(LimitStrategy::Clamp);
        let d = e.filter(
            &EeDeltaCommand::new([0.01, 0.0, -0.01], 0),
            &state_at([0.5, 0.0, 0.3]),
            0,
        );
        assert_eq!(
            d,
            Decision::Move {
                delta: [0.01, 0.0, -0.01],
                clamped: None
            }
        );
        assert_eq!(e.stats().passed, 1);
    }

    #[test]
    fn clamps_to_table_and_step() {
        let mut e = env(LimitStrategy::Clamp);
        let Decision::Move { delta, clamped } = e.filter(
            &EeDeltaCommand::new([0.0, 0.0, -1.0], 0),
            &state_at([0.5, 0.0, 0.02]),
            0,
        ) else {
            panic!("expected a move")
        };
        assert!(clamped.is_some());
        assert!((0.02 + delta[2] - 0.01).abs() < 1e-6, "{delta:?}");
        let Decision::Move { delta, .. } = e.filter(
            &EeDeltaCommand::new([1.0, 0.0, 0.0], 50_000),
            &state_at([0.5, 0.0, 0.3]),
            50_000,
        ) else {
            panic!("expected a move")
        };
        assert!(delta[0] <= 0.03 && delta[0] > 0.029, "{delta:?}");
    }

    #[test]
    fn error_strategy_refuses() {
        let mut e = env(LimitStrategy::Error);
        let d = e.filter(
            &EeDeltaCommand::new([0.5, 0.0, 0.0], 0),
            &state_at([0.5, 0.0, 0.3]),
            0,
        );
        assert!(matches!(d, Decision::Refuse(Violation::TooFast { .. })));
    }

    #[test]
    fn refuses_nan_and_stale_under_clamp() {
        let mut e = env(LimitStrategy::Clamp);
        let s = state_at([0.5, 0.0, 0.3]);
        assert_eq!(
            e.filter(&EeDeltaCommand::new([f32::NAN, 0.0, 0.0], 0), &s, 0),
            Decision::Refuse(Violation::NonFinite)
        );
        assert!(matches!(
            e.filter(&EeDeltaCommand::new([0.0; 3], 0), &s, 1_000_000),
            Decision::Refuse(Violation::Stale { .. })
        ));
        let mut bad = s;
        bad.q[3] = f32::INFINITY;
        assert_eq!(
            e.filter(&EeDeltaCommand::new([0.0; 3], 0), &bad, 0),
            Decision::Refuse(Violation::BadState)
        );
    }

    #[test]
    fn fast_commands_get_smaller_steps() {
        let mut e = env(LimitStrategy::Clamp);
        let s = state_at([0.5, 0.0, 0.3]);
        e.filter(&EeDeltaCommand::new([0.0; 3], 0), &s, 0);
        // 10 ms later: 0.6 m/s * 0.01 s = 6 mm.
        let Decision::Move { delta, .. } =
            e.filter(&EeDeltaCommand::new([0.03, 0.0, 0.0], 10_000), &s, 10_000)
        else {
            panic!()
        };
        assert!(delta[0] <= 0.006 && delta[0] > 0.0059, "{delta:?}");
    }

    #[test]
    fn an_arm_outside_the_box_is_never_commanded_and_the_box_never_grows() {
        for strategy in [LimitStrategy::Error, LimitStrategy::Clamp] {
            let mut e = env(strategy);
            let before = e.effective_box();
            // 0.84 m up: far above the 0.7 m top.
            let s = state_at([0.5, 0.0, 0.84]);
            for (i, d) in [[0.0, 0.0, -0.02], [0.0, 0.0, 0.02], [0.0; 3]]
                .into_iter()
                .enumerate()
            {
                let now = i as u64 * 50_000;
                assert!(matches!(
                    e.filter(&EeDeltaCommand::new(d, now), &s, now),
                    Decision::Refuse(Violation::ArmOutside { .. })
                ));
            }
            assert_eq!(e.effective_box(), before);
            // A controller target outside the box is refused the same way.
            let mut s = state_at([0.5, 0.0, 0.3]);
            s.target_pos = Some([0.5, 0.0, 0.9]);
            assert!(matches!(
                e.filter(&EeDeltaCommand::new([0.0; 3], 200_000), &s, 200_000),
                Decision::Refuse(Violation::ArmOutside { .. })
            ));
        }
    }

    #[test]
    fn a_command_clamped_every_step_warns_once_a_second_and_counts_the_rest() {
        let mut e = env(LimitStrategy::ClampWithWarn);
        let s = state_at([0.5, 0.0, 0.3]);
        // 60 steps at 20 Hz, each one too long: 3 s of clamps.
        for i in 0..60u64 {
            let now = i * 50_000;
            let d = e.filter(&EeDeltaCommand::new([0.1, 0.0, 0.0], now), &s, now);
            assert!(matches!(
                d,
                Decision::Move {
                    clamped: Some(_),
                    ..
                }
            ));
        }
        let st = e.stats();
        assert_eq!(st.clamped, 60);
        assert_eq!(st.warnings, 3, "one at 0 s, 1 s and 2 s");
        assert_eq!(st.warnings + st.warnings_suppressed, st.clamped);
    }

    #[test]
    fn within_the_tolerance_band_targets_go_back_into_the_box() {
        let mut e = env(LimitStrategy::Clamp);
        // 3 mm below the 1 cm floor (noise): commanded, but never lower.
        let s = state_at([0.5, 0.0, 0.007]);
        let Decision::Move { delta, .. } =
            e.filter(&EeDeltaCommand::new([0.0, 0.0, -0.01], 0), &s, 0)
        else {
            panic!("expected a move")
        };
        assert!(delta[2] >= 0.0, "{delta:?}");
    }

    #[test]
    fn targets_are_anchored_on_the_controller_target_and_may_not_lead_far() {
        let mut e = env(LimitStrategy::Clamp);
        let mut s = state_at([0.5, 0.0, 0.3]);
        s.target_pos = Some([0.5, 0.0, 0.34]);
        // 4 cm ahead already: another 3 cm up is cut at the 5 cm lead.
        let Decision::Move { delta, clamped } =
            e.filter(&EeDeltaCommand::new([0.0, 0.0, 0.03], 0), &s, 0)
        else {
            panic!("expected a move")
        };
        assert!(matches!(clamped, Some(Violation::Lead { .. })));
        assert!(delta[2] > 0.009 && delta[2] <= 0.01, "{delta:?}");
        // 6 cm ahead (the arm fell behind): whatever is asked, the target walks back.
        s.target_pos = Some([0.5, 0.0, 0.36]);
        let Decision::Move { delta, .. } =
            e.filter(&EeDeltaCommand::new([0.0, 0.0, 0.03], 50_000), &s, 50_000)
        else {
            panic!("expected a move")
        };
        assert!(delta[2] < -0.009 && delta[2] >= -0.0101, "{delta:?}");
        // More than 10 cm ahead: the arm does not follow; refused.
        s.target_pos = Some([0.5, 0.0, 0.41]);
        assert!(matches!(
            e.filter(&EeDeltaCommand::new([0.0; 3], 100_000), &s, 100_000),
            Decision::Refuse(Violation::Lead { .. })
        ));
    }

    #[test]
    fn recovery_moves_slowly_towards_the_box_and_ends_inside() {
        let mut e = env(LimitStrategy::Clamp);
        let mut p = [0.5f32, 0.0, 0.84];
        let mut now = 0;
        let mut steps = 0;
        while let Some(d) = e.recovery_delta(&state_at(p), now).unwrap() {
            assert!(norm(&d) <= 0.05 * 0.05 + 1e-6, "{d:?}");
            p = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            now += 50_000;
            steps += 1;
            assert!(steps < 200, "no progress: {p:?}");
        }
        assert!(e.effective_box().contains(&p), "{p:?}");
        // 0.84 → 0.69 at 2.5 mm per period: 60 periods.
        assert!((55..=65).contains(&steps), "{steps}");
        assert_eq!(e.recovery_delta(&state_at(p), now), Ok(None));
    }

    #[test]
    fn watchdog_fires_once_after_silence() {
        let mut e = env(LimitStrategy::Clamp);
        assert!(!e.poll_watchdog(10_000_000), "not armed before a command");
        let s = state_at([0.5, 0.0, 0.3]);
        e.filter(&EeDeltaCommand::new([0.0; 3], 0), &s, 0);
        assert!(!e.poll_watchdog(150_000));
        assert!(e.poll_watchdog(150_001));
        assert!(!e.poll_watchdog(300_000));
        assert!(e.is_stopped());
        e.filter(&EeDeltaCommand::new([0.0; 3], 400_000), &s, 400_000);
        assert!(!e.is_stopped());
        assert_eq!(e.stats().watchdog_stops, 1);
    }

    #[test]
    fn rejects_bad_configs() {
        let mut c = EnvelopeConfig::default();
        c.workspace.min[0] = 2.0;
        assert!(SafetyEnvelope::new(c).is_err());
        let c = EnvelopeConfig {
            max_speed_mps: f32::NAN,
            ..Default::default()
        };
        assert!(SafetyEnvelope::new(c).is_err());
        let c = EnvelopeConfig {
            table_clearance_m: 5.0,
            ..Default::default()
        };
        assert!(SafetyEnvelope::new(c).is_err());
    }
}
