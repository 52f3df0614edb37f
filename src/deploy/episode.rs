//! The control step and the episode loop.

use super::controller::ms;
use super::controller::Controller;
use super::controller::StepTiming;
use super::error::arm_error;
use super::error::DeployError;
use super::log::fill_verdict;
use super::log::EnvelopeCounts;
use super::log::LogLine;
use super::perception::Perception;
use super::perception::Segmented;
use super::rig::EpisodeReport;
use super::rig::Rig;
use super::rig::StepRecord;
use super::rig::MAX_DROPPED_FRAMES;
use super::scene::Outcome;
use super::scene::Scene;
use core::time::Duration;
use docir_robot::Arm;
use docir_robot::Camera;
use docir_robot::Clock;
use docir_robot::Decision;
use docir_robot::Gripper;
use docir_robot::Violation;
use docir_sim::Observation;
use docir_sim::Proprio;
use std::time::Instant;

impl<A, C, G, B, W> Rig<A, C, G, B, W>
where
    A: Arm,
    C: Clock,
    G: Gripper,
    B: Camera,
    W: Camera,
{
    /// One control step: capture, segment, disentangle, act, command through the envelope.
    /// The command carries the frames' capture time: if perception took longer than the
    /// envelope's maximum age, the arm holds instead (the step is still recorded).
    ///
    /// # Errors
    /// Every fault; the caller stops the arm ([`Rig::safe_stop`]).
    pub fn step(
        &mut self,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        target: &str,
    ) -> Result<StepRecord, DeployError> {
        let t0 = Instant::now();
        let mut timing = StepTiming::default();
        let captured_us = self.arm.now_us();
        let [mut base, mut wrist] = self.capture_sized(controller.frame_size())?;
        let (arm, gripper) = self.states()?;
        timing.capture_ms = ms(t0);

        let t = Instant::now();
        let [sb, sw] = perception.segment([&base, &wrist])?;
        timing.segment_ms = ms(t);
        let target_index = perception.target_index(target)?;
        let seen = |s: &Segmented| {
            s.id_map
                .objects()
                .get(target_index)
                .is_some_and(|id| s.seg.contains(id))
        };
        if !seen(&sb) && !seen(&sw) {
            return Err(DeployError::TargetNotSeen {
                target: target.to_string(),
            });
        }
        base.seg = sb.seg;
        wrist.seg = sw.seg;
        let proprio = Proprio {
            q: arm.q,
            qd: arm.qd,
            ee_pos: arm.ee_pos,
            ee_quat: arm.ee_quat,
            prev_action: controller.prev_action(),
            grasped: gripper.grasped,
        };
        let obs = Observation::measured(base, wrist, proprio, target_index, sb.id_map);
        let action = controller.act(&obs, &mut timing)?;

        let t = Instant::now();
        let done = self.command(&action, &arm, captured_us)?;
        timing.command_ms = ms(t);
        timing.total_ms = ms(t0);
        let mut line = LogLine::new("step", 0, 0);
        let now = self.arm.now_us();
        line.capture_age_ms = Some(now.saturating_sub(captured_us) as f64 * 1e-3);
        line.timing = Some(timing);
        line.action = Some(action.to_array());
        fill_verdict(&mut line, done.decision);
        line.tcp_m = Some(arm.ee_pos);
        line.target_m = arm.target_pos;
        line.gripper = Some((gripper.position, gripper.grasped));
        line.gripper_cmd = done.gripper;
        if done.held {
            line.note = Some(match done.decision {
                Some(Decision::Refuse(Violation::ArmOutside { .. })) => {
                    "the arm is just outside the envelope: held".into()
                }
                _ => "stale observation: the arm held".into(),
            });
        }
        Ok(StepRecord {
            obs,
            action,
            timing,
            log: line,
        })
    }

    /// Runs one episode to success, failure, a fault or `max_steps`, in a motion session of
    /// its own that starts after [`Scene::reset`] (an operator lays out the scene with
    /// nothing moving) and stops before [`Scene::verdict`]. The watchdog ticks every period.
    /// A fault stops the arm safely and ends the episode as failed; nothing panics.
    ///
    /// # Errors
    /// Only a failing [`Scene::reset`] (the episode could not start) or a run log that cannot
    /// be written; everything else is reported in the [`EpisodeReport`].
    #[allow(clippy::too_many_arguments)]
    pub fn episode(
        &mut self,
        scene: &mut dyn Scene,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        seed: u64,
        max_steps: usize,
        record: bool,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<EpisodeReport, DeployError> {
        let target = scene.reset(seed)?;
        controller.reset();
        self.edge_holds = 0;
        let stats_at_start = *self.arm.envelope().stats();
        let mut report = EpisodeReport {
            seed,
            target: target.clone(),
            steps: 0,
            success: false,
            fault: None,
            link_lost: false,
            timings: Vec::new(),
            records: Vec::new(),
        };
        let mut start = LogLine::new("episode_start", seed, 0);
        start.note = Some(target.clone());
        self.log(start)?;
        let ran = self.session(|rig| {
            rig.run_steps(
                scene,
                perception,
                controller,
                &target,
                max_steps,
                record,
                interrupted,
                &mut report,
            )
        });
        let decided = match ran {
            Ok(decided) => decided,
            Err(e) => {
                report.link_lost |= e.is_link_lost();
                if report.fault.is_none() {
                    report.fault = Some(e.to_string());
                }
                true
            }
        };
        if !decided && report.fault.is_none() {
            // The step budget is spent; motion has stopped while the scene (an operator)
            // judges.
            match scene.verdict(max_steps) {
                Ok(Outcome::Success) => report.success = true,
                Ok(Outcome::Failed(why)) => report.fault = Some(why),
                Ok(Outcome::Running) => {
                    report.fault = Some(format!("not solved within {max_steps} steps"));
                }
                Err(e) => report.fault = Some(e.to_string()),
            }
        }
        let mut end = LogLine::new("episode_end", seed, report.steps);
        end.note = Some(if report.success {
            "success".to_string()
        } else {
            report.fault.clone().unwrap_or_default()
        });
        end.envelope = Some(EnvelopeCounts::between(
            &stats_at_start,
            self.arm.envelope().stats(),
        ));
        self.log(end)?;
        Ok(report)
    }

    /// The steps of [`Rig::episode`]; returns whether the outcome is decided (success, failure
    /// or fault) before the budget ran out.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run_steps(
        &mut self,
        scene: &mut dyn Scene,
        perception: &mut dyn Perception,
        controller: &mut Controller,
        target: &str,
        max_steps: usize,
        record: bool,
        interrupted: &dyn Fn() -> bool,
        report: &mut EpisodeReport,
    ) -> Result<bool, DeployError> {
        let seed = report.seed;
        // The arm holds at once; the `fault` line records when (the episode's end is logged
        // only after motion control has stopped and the scene has judged).
        let stop = |rig: &mut Self, why: String, n: usize| {
            let extra = rig.safe_stop();
            let mut why = match extra {
                Some(e) => format!("{why}; {e}"),
                None => why,
            };
            let mut line = LogLine::new("fault", seed, n);
            line.note = Some(why.clone());
            if let Err(e) = rig.log(line) {
                why = format!("{why}; {e}");
            }
            Some(why)
        };
        let mut next_start = Instant::now();
        let mut dropped = 0;
        for n in 0..max_steps {
            if let Some(p) = self.period {
                pace(&mut next_start, p);
            }
            if interrupted() {
                report.fault = stop(self, DeployError::Interrupted.to_string(), n);
                return Ok(true);
            }
            match self.arm.tick() {
                Ok(true) => {
                    let mut line = LogLine::new("watchdog", seed, n);
                    line.note = Some("no fresh command within the watchdog time: held".into());
                    self.log(line)?;
                }
                Ok(false) => {}
                Err(e) => {
                    let e = arm_error(e);
                    report.link_lost = e.is_link_lost();
                    report.fault = stop(self, e.to_string(), n);
                    return Ok(true);
                }
            }
            match self.step(perception, controller, target) {
                Ok(mut rec) => {
                    report.steps += 1;
                    report.timings.push(rec.timing);
                    rec.log.seed = seed;
                    rec.log.step = n;
                    self.log(rec.log.clone())?;
                    if record {
                        report.records.push(rec);
                    }
                }
                // Nothing was commanded this period: hold, and try the next frame.
                Err(e) if e.is_dropped_frame() && dropped + 1 < MAX_DROPPED_FRAMES => {
                    dropped += 1;
                    self.arm.hold().map_err(arm_error)?;
                    let mut line = LogLine::new("dropped_frame", seed, n);
                    line.note = Some(format!("{e}: the arm held"));
                    self.log(line)?;
                    continue;
                }
                Err(e) => {
                    report.link_lost = e.is_link_lost();
                    report.fault = stop(self, e.to_string(), n);
                    return Ok(true);
                }
            }
            dropped = 0;
            match scene.outcome() {
                Ok(Outcome::Running) => {}
                Ok(Outcome::Success) => {
                    report.success = true;
                    return Ok(true);
                }
                Ok(Outcome::Failed(why)) => {
                    report.fault = Some(why);
                    return Ok(true);
                }
                Err(e) => {
                    report.fault = stop(self, e.to_string(), n);
                    return Ok(true);
                }
            }
        }
        // Hold still before the session ends.
        if let Some(e) = self.safe_stop() {
            report.fault = Some(e);
            return Ok(true);
        }
        Ok(false)
    }
}

/// Sleeps until `next`, then sets `next` one `period` later (skipping missed periods, so a
/// slow step is not followed by a burst).
pub(super) fn pace(next: &mut Instant, period: Duration) {
    let now = Instant::now();
    if *next > now {
        std::thread::sleep(*next - now);
        *next += period;
    } else {
        *next = now + period;
    }
}
