//! Data collection as the paper did it: the arm moves through predefined motions over a
//! laid-out scene, inside the safety envelope, and both cameras' frames are saved to a folder
//! ready for SAM2 annotation and `segment convert` (`<out>/base/<frame>.png`,
//! `<out>/wrist/<frame>.png`, one line per frame in `<out>/frames.jsonl`).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use docir_robot::{Arm, Camera, Clock, Error as _, Gripper, Workspace};

use crate::deploy::{DeployError, Rig};

/// The predefined motion: a boustrophedon sweep over the envelope's box at several heights.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// Heights of the sweep planes above the table, m (clamped into the box).
    pub heights_m: Vec<f32>,
    /// Distance between sweep lines and between waypoints on a line, m.
    pub spacing_m: f32,
    /// Distance kept from the box's faces, m.
    pub margin_m: f32,
    /// The area to sweep, `[x_min, x_max]` and `[y_min, y_max]` (the scene's object region),
    /// intersected with the box; `None`: the whole box.
    pub area_xy: Option<[[f32; 2]; 2]>,
}

impl Default for Sweep {
    /// 0.12, 0.22 and 0.32 m above the table, 8 cm grid, 3 cm from the box's faces.
    fn default() -> Self {
        Self {
            heights_m: vec![0.12, 0.22, 0.32],
            spacing_m: 0.08,
            margin_m: 0.03,
            area_xy: None,
        }
    }
}

impl Sweep {
    /// The waypoints in visiting order, all inside `b` shrunk by the margin.
    ///
    /// # Errors
    /// [`DeployError::Scene`] for a non-positive spacing, no heights, or a box too small for
    /// the margin.
    pub fn waypoints(&self, b: &Workspace) -> Result<Vec<[f32; 3]>, DeployError> {
        let bad = |m: &str| DeployError::Scene(format!("sweep: {m}"));
        if !(self.spacing_m.is_finite() && self.spacing_m > 0.0) {
            return Err(bad("spacing must be finite and > 0"));
        }
        if self.heights_m.is_empty() || self.heights_m.iter().any(|h| !h.is_finite()) {
            return Err(bad("give at least one finite height"));
        }
        let mut lo = [0, 1, 2].map(|i| b.min[i] + self.margin_m);
        let mut hi = [0, 1, 2].map(|i| b.max[i] - self.margin_m);
        if (0..3).any(|i| lo[i] > hi[i]) {
            return Err(bad("the envelope's box is smaller than twice the margin"));
        }
        if let Some(area) = self.area_xy {
            for i in 0..2 {
                lo[i] = lo[i].max(area[i][0]);
                hi[i] = hi[i].min(area[i][1]);
            }
            if (0..2).any(|i| lo[i] > hi[i] || lo[i].is_nan() || hi[i].is_nan()) {
                return Err(bad("the area does not overlap the envelope's box"));
            }
        }
        let ticks = |lo: f32, hi: f32| -> Vec<f32> {
            let n = ((hi - lo) / self.spacing_m).floor() as usize;
            (0..=n).map(|k| lo + k as f32 * self.spacing_m).collect()
        };
        let (xs, ys) = (ticks(lo[0], hi[0]), ticks(lo[1], hi[1]));
        let mut out = Vec::new();
        let mut line_no = 0usize;
        for (l, &h) in self.heights_m.iter().enumerate() {
            let z = h.clamp(lo[2], hi[2]);
            // Every other plane runs its lines in reverse, and every line alternates its
            // direction, so that consecutive waypoints are neighbours (a plane starts above
            // or below where the previous one ended).
            let order: Vec<f32> = if l.is_multiple_of(2) {
                xs.clone()
            } else {
                xs.iter().rev().copied().collect()
            };
            for &x in &order {
                let forward = line_no.is_multiple_of(2);
                line_no += 1;
                let line: Vec<f32> = if forward {
                    ys.clone()
                } else {
                    ys.iter().rev().copied().collect()
                };
                out.extend(line.into_iter().map(|y| [x, y, z]));
            }
        }
        Ok(out)
    }
}

/// What [`record`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordReport {
    /// Frames saved per camera.
    pub frames: usize,
    /// Waypoints reached.
    pub waypoints: usize,
    /// The folder.
    pub out: PathBuf,
}

fn io_err(path: &Path, e: impl core::fmt::Display) -> DeployError {
    DeployError::Log {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Visits `waypoints` in one motion session (envelope-sized steps at the rig's period,
/// gripper open) and saves both cameras' frames at every waypoint and every `every`
/// periods on the way. Frames are saved at the cameras' own resolution.
///
/// # Errors
/// Arm, gripper and camera errors, an unreachable waypoint, files that cannot be written,
/// [`DeployError::Interrupted`]. Frames written before the error stay on disk.
#[allow(clippy::too_many_arguments)]
pub fn record<A, C, G, B, W>(
    rig: &mut Rig<A, C, G, B, W>,
    waypoints: &[[f32; 3]],
    every: usize,
    out: &Path,
    interrupted: &dyn Fn() -> bool,
) -> Result<RecordReport, DeployError>
where
    A: Arm,
    C: Clock,
    G: Gripper,
    B: Camera,
    W: Camera,
{
    for dir in ["base", "wrist"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| io_err(&out.join(dir), e))?;
    }
    let index = out.join("frames.jsonl");
    let mut lines = std::fs::File::create(&index).map_err(|e| io_err(&index, e))?;
    let mut frames = 0usize;
    let every = every.max(1);
    let mut save = |rig: &mut Rig<A, C, G, B, W>, waypoint: usize| -> Result<(), DeployError> {
        let name = format!("{frames:06}");
        let state = rig.arm_state()?;
        for (view, frame) in ["base", "wrist"].into_iter().zip(rig.capture_frames()?) {
            let path = out.join(view).join(format!("{name}.png"));
            image::save_buffer(
                &path,
                &frame.rgb,
                frame.info.width,
                frame.info.height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| io_err(&path, e))?;
        }
        let line = serde_json::json!({
            "frame": name,
            "waypoint": waypoint,
            "tcp_m": state.ee_pos,
            "q": state.q,
            "stamp_us": state.stamp_us,
        });
        writeln!(lines, "{line}").map_err(|e| io_err(&index, e))?;
        frames += 1;
        Ok(())
    };
    let n = waypoints.len();
    rig.gripper.open().map_err(|e| DeployError::Gripper {
        kind: e.kind(),
        message: e.to_string(),
    })?;
    rig.session(|rig| {
        for (i, w) in waypoints.iter().enumerate() {
            let mut since = 0usize;
            rig.move_to(*w, 0.005, 400, interrupted, &mut |rig| {
                since += 1;
                if since.is_multiple_of(every) {
                    save(rig, i)
                } else {
                    Ok(())
                }
            })?;
            save(rig, i)?;
        }
        Ok(())
    })?;
    Ok(RecordReport {
        frames,
        waypoints: n,
        out: out.to_path_buf(),
    })
}
