//! Episodes as animated GIFs a person can watch: per step, each camera's RGB, the
//! segmentation the masks were made from (true or predicted) coloured by role, and the three
//! DOCIR groups, one row per camera, with the action drawn as four bars underneath.
//!
//! [`Recorder`] wraps any [`Env`] and records the episodes whose seeds it is given, so
//! `evaluate --gif` records exactly the episodes it reports; the deployment loop composes
//! its frames with [`compose`] from what it perceived.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use docir_mask::{Disentangler, Grouping, IdClass, IdMap, MaskOptions};
use docir_sim::api::{Action, Env, Observation, Step, View};
use docir_sim::video::{hstack, write_gif, RgbFrame, VideoError};
use docir_sim::SimError;

/// Pixels between tiles.
const GAP: usize = 2;
/// Height of the action bars.
const BAR_H: usize = 8;

/// One frame of an episode strip.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB, row-major HWC.
    pub rgb: Vec<u8>,
}

/// The colour of a segmentation id by its role this episode: robot blue-grey, objects of
/// interest green, obstacles red, table and background dark.
fn role_colour(map: &IdMap, interest: &[usize], id: u16) -> [u8; 3] {
    match map.class_of(id) {
        Some(IdClass::Robot) => [120, 140, 200],
        Some(IdClass::Object(n)) if interest.contains(&n) => [60, 210, 90],
        Some(IdClass::Object(_)) => [220, 70, 60],
        Some(IdClass::Table) => [70, 60, 50],
        Some(IdClass::Background) | None => [20, 20, 20],
    }
}

/// One camera's row: RGB | segmentation by role | the three groups' masked RGB.
fn view_row(
    view: &View,
    seg: &[u16],
    map: &IdMap,
    interest: &[usize],
) -> Result<(usize, usize, Vec<u8>), docir_mask::MaskError> {
    let (w, h) = (view.width, view.height);
    let roles: Vec<u8> = seg
        .iter()
        .flat_map(|&id| role_colour(map, interest, id))
        .collect();
    let docir = Disentangler::new(
        map,
        Grouping::Docir,
        interest,
        MaskOptions {
            // Unknown ids (a segmenter's mistake) show as background rather than failing.
            unknown: docir_mask::UnknownIdPolicy::Lenient,
            ..MaskOptions::default()
        },
    )?;
    let mut groups = vec![0u8; docir.output_len(w, h)];
    docir.apply_u8(&view.rgb, seg, w, h, &mut groups)?;
    let hw = w * h;
    // CHW (R, G, B, mask) per group -> HWC RGB.
    let tiles: Vec<Vec<u8>> = (0..3)
        .map(|g| {
            let base = g * 4 * hw;
            (0..hw)
                .flat_map(|p| {
                    [
                        groups[base + p],
                        groups[base + hw + p],
                        groups[base + 2 * hw + p],
                    ]
                })
                .collect()
        })
        .collect();
    let mut parts = vec![
        RgbFrame {
            width: w,
            height: h,
            rgb: &view.rgb,
        },
        RgbFrame {
            width: w,
            height: h,
            rgb: &roles,
        },
    ];
    parts.extend(tiles.iter().map(|t| RgbFrame {
        width: w,
        height: h,
        rgb: t,
    }));
    Ok(hstack(&parts, GAP))
}

/// The action `[dx, dy, dz, gripper]` as four bars, each centred in its quarter: green
/// to the right for positive, red to the left for negative.
fn action_bars(width: usize, action: Option<&Action>) -> Vec<u8> {
    let mut out = vec![0u8; width * BAR_H * 3];
    let quarter = width / 4;
    let a = action.map_or([0.0; 4], Action::to_array);
    for (k, v) in a.iter().enumerate() {
        let v = v.clamp(-1.0, 1.0);
        let x0 = k * quarter + quarter / 2;
        let len = (v.abs() * (quarter / 2).saturating_sub(1) as f32).round() as usize;
        let (lo, hi) = if v >= 0.0 {
            (x0, x0 + len)
        } else {
            (x0 - len, x0)
        };
        let colour = if v >= 0.0 {
            [80, 200, 80]
        } else {
            [220, 80, 80]
        };
        for y in 0..BAR_H {
            for x in lo..=hi.min(width - 1) {
                let c = if x == x0 { [255; 3] } else { colour };
                let i = (y * width + x) * 3;
                let skip = !(2..BAR_H - 2).contains(&y) && x != x0;
                if !skip {
                    out[i..i + 3].copy_from_slice(&c);
                }
            }
        }
    }
    out
}

/// One frame from an observation: for each camera a row of RGB, segmentation by role and
/// the three DOCIR groups, made from `seg` (the two views' ids, e.g. a segmenter's
/// prediction) or the observation's own segmentation; the action underneath.
///
/// # Errors
/// [`docir_mask::MaskError`] for objects of interest the id map does not have, or a
/// segmentation whose size does not match its view.
pub fn compose(
    obs: &Observation,
    seg: Option<[&[u16]; 2]>,
    action: Option<&Action>,
) -> Result<Frame, docir_mask::MaskError> {
    let segs = seg.unwrap_or([&obs.base.seg, &obs.wrist.seg]);
    let rows = [
        view_row(&obs.base, segs[0], &obs.id_map, &obs.interest)?,
        view_row(&obs.wrist, segs[1], &obs.id_map, &obs.interest)?,
    ];
    let width = rows.iter().map(|r| r.0).max().unwrap_or(0);
    let mut rgb = Vec::new();
    let mut height = 0;
    for (w, h, data) in &rows {
        // Rows of different widths (cameras of different sizes) are padded on the right.
        for y in 0..*h {
            rgb.extend_from_slice(&data[y * w * 3..(y + 1) * w * 3]);
            rgb.resize(rgb.len() + (width - w) * 3, 0);
        }
        rgb.resize(rgb.len() + width * GAP * 3, 0);
        height += h + GAP;
    }
    rgb.extend(action_bars(width, action));
    height += BAR_H;
    Ok(Frame { width, height, rgb })
}

/// Writes frames as a looping GIF at `fps`.
///
/// # Errors
/// As [`docir_sim::video::write_gif`].
pub fn save(path: &Path, frames: &[Frame], fps: f64) -> Result<(), VideoError> {
    let refs: Vec<RgbFrame<'_>> = frames
        .iter()
        .map(|f| RgbFrame {
            width: f.width,
            height: f.height,
            rgb: &f.rgb,
        })
        .collect();
    write_gif(path, &refs, fps)
}

/// An [`Env`] that passes everything through and keeps the frames of the episodes whose
/// reset seeds are in its set.
#[derive(Debug)]
pub struct Recorder<E> {
    inner: E,
    wanted: BTreeSet<u64>,
    current: Option<(u64, Vec<Frame>)>,
    done: BTreeMap<u64, Vec<Frame>>,
}

impl<E> Recorder<E> {
    /// Records the episodes of `seeds` played by `inner`.
    pub fn new(inner: E, seeds: impl IntoIterator<Item = u64>) -> Self {
        Self {
            inner,
            wanted: seeds.into_iter().collect(),
            current: None,
            done: BTreeMap::new(),
        }
    }

    /// The wrapped env.
    pub fn inner(&self) -> &E {
        &self.inner
    }

    /// The finished recorded episodes by seed (an episode still running is not included).
    pub fn take_episodes(&mut self) -> BTreeMap<u64, Vec<Frame>> {
        core::mem::take(&mut self.done)
    }

    fn push(&mut self, obs: &Observation, action: Option<&Action>) -> Result<(), SimError> {
        if let Some((_, frames)) = &mut self.current {
            let f = compose(obs, None, action).map_err(SimError::from)?;
            frames.push(f);
        }
        Ok(())
    }
}

impl<E: Env> Env for Recorder<E> {
    fn reset(&mut self, seed: u64) -> Result<Observation, SimError> {
        if let Some((s, frames)) = self.current.take() {
            self.done.insert(s, frames);
        }
        let obs = self.inner.reset(seed)?;
        if self.wanted.contains(&seed) {
            self.current = Some((seed, Vec::new()));
            self.push(&obs, None)?;
        }
        Ok(obs)
    }

    fn step(&mut self, action: &Action) -> Result<Step, SimError> {
        let step = self.inner.step(action)?;
        self.push(&step.obs, Some(action))?;
        if step.terminated || step.truncated {
            if let Some((s, frames)) = self.current.take() {
                self.done.insert(s, frames);
            }
        }
        Ok(step)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use docir_sim::{EnvConfig, SimEnv};

    #[test]
    fn frames_show_each_view_its_roles_and_groups_with_the_action() {
        let mut env = SimEnv::new(EnvConfig::default()).unwrap();
        let obs = env.reset(5).unwrap();
        let a = Action::from_array([1.0, -0.5, 0.0, 1.0]);
        let f = compose(&obs, None, Some(&a)).unwrap();
        let (w, h) = (obs.base.width, obs.base.height);
        assert_eq!(f.width, 5 * w + 4 * GAP);
        assert_eq!(f.height, 2 * (h + GAP) + BAR_H);
        let px = |x: usize, y: usize| {
            let i = (y * f.width + x) * 3;
            [f.rgb[i], f.rgb[i + 1], f.rgb[i + 2]]
        };
        // The first tile is the base view's RGB.
        assert_eq!(
            px(3, 4),
            [
                obs.base.rgb[(4 * w + 3) * 3],
                obs.base.rgb[(4 * w + 3) * 3 + 1],
                obs.base.rgb[(4 * w + 3) * 3 + 2]
            ]
        );
        // The role tile shows the target in green wherever the base segmentation has it.
        let target_id = obs.id_map.objects()[obs.interest[0]];
        let p = obs
            .base
            .seg
            .iter()
            .position(|&id| id == target_id)
            .expect("target in view");
        assert_eq!(px(w + GAP + p % w, p / w), [60, 210, 90]);
        // dx = +1: a green bar right of the first quarter's centre; dy < 0: red to the left.
        let y = 2 * (h + GAP) + BAR_H / 2;
        let q = f.width / 4;
        assert_eq!(px(q / 2 + 3, y), [80, 200, 80]);
        assert_eq!(px(q + q / 2 - 3, y), [220, 80, 80]);
        assert_eq!(px(2 * q + q / 2 + 3, y), [0, 0, 0]);
    }

    #[test]
    fn the_recorder_keeps_exactly_the_wanted_episodes_one_frame_per_step() {
        let cfg = EnvConfig {
            max_steps: 4,
            ..EnvConfig::default()
        };
        let mut env = Recorder::new(SimEnv::new(cfg).unwrap(), [11]);
        for seed in [10, 11, 12] {
            env.reset(seed).unwrap();
            for _ in 0..4 {
                env.step(&Action::default()).unwrap();
            }
        }
        let eps = env.take_episodes();
        assert_eq!(eps.keys().copied().collect::<Vec<_>>(), vec![11]);
        assert_eq!(eps[&11].len(), 5);
        // The same episode unwrapped gives the same first frame.
        let mut plain = SimEnv::new(EnvConfig {
            max_steps: 4,
            ..EnvConfig::default()
        })
        .unwrap();
        let obs = plain.reset(11).unwrap();
        assert_eq!(eps[&11][0], compose(&obs, None, None).unwrap());
        let dir = std::env::temp_dir().join(format!("docir-rec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        save(&dir.join("e.gif"), &eps[&11], 20.0).unwrap();
        assert!(std::fs::metadata(dir.join("e.gif")).unwrap().len() > 100);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
