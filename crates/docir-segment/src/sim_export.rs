//! A domain-randomised dataset per camera from `docir-sim` (feature `sim`).
//!
//! Episodes run the scripted expert (mixed with random actions so the arm visits varied poses)
//! in scenes of random size, with the simulator's domain randomisation (object colour, light
//! intensity and direction, camera pose jitter, pixel noise) plus a procedural texture on
//! the background and table pixels. Each recorded step writes the base view into `base/` and
//! the wrist view into `wrist/`, both in the dataset format of [`crate::Dataset`].
//!
//! Classes: `background` (background and table), `robot` (every link and finger), then one
//! class per object identity: `cube_<colour>` for each training cube colour and
//! `plate_<colour>` for each training plate colour of the palette. An object's identity is
//! the palette colour of its kind nearest to its (jittered) colour.

use std::path::Path;

use docir_mask::IdClass;
use docir_sim::config::{DomainRandomisation, PaletteConfig};
use docir_sim::scene::ObjectKind;
use docir_sim::{Action, Env, EnvConfig, Expert, SimEnv, TargetMode, TaskKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::classes::{ClassKind, ClassList};
use crate::dataset::{create_dataset_dir, write_frame};
use crate::error::{Result, SegmentError};

/// Settings of a sim export.
#[derive(Debug, Clone)]
pub struct SimExportConfig {
    /// Frames per camera.
    pub frames: usize,
    /// Frame width and height.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// Seed of scenes, actions and textures (same seed, same dataset).
    pub seed: u64,
    /// Scene sizes `(cubes, plates)` drawn uniformly per episode.
    pub scene_sizes: Vec<(usize, usize)>,
    /// The simulator's domain randomisation.
    pub randomisation: DomainRandomisation,
    /// Procedural texture on background and table pixels.
    pub background_texture: bool,
    /// Simulator steps between recorded frames.
    pub stride: usize,
    /// Frames recorded per episode before a new scene is drawn.
    pub frames_per_episode: usize,
    /// Probability of a random action instead of the expert's.
    pub random_action: f64,
}

impl Default for SimExportConfig {
    fn default() -> Self {
        Self {
            frames: 900,
            width: 64,
            height: 64,
            seed: 0,
            scene_sizes: docir_sim::config::SCENE_SIZES.to_vec(),
            randomisation: DomainRandomisation {
                colour_jitter: 0.12,
                light_jitter: 0.3,
                light_direction_deg: 25.0,
                camera_position: 0.02,
                camera_look_at: 0.02,
                pixel_noise: 6.0,
            },
            background_texture: true,
            stride: 3,
            frames_per_episode: 8,
            random_action: 0.3,
        }
    }
}

/// The class list of sim datasets for `palette` (see the module docs).
///
/// # Errors
/// [`SegmentError::InvalidConfig`] if a palette colour name is unknown.
pub fn sim_class_list(palette: &PaletteConfig) -> Result<ClassList> {
    let mut v = vec![
        ("background".to_string(), ClassKind::Background, [0, 0, 0]),
        ("robot".to_string(), ClassKind::Robot, [255, 255, 255]),
    ];
    for (kind, names) in [("cube", &palette.cubes), ("plate", &palette.plates)] {
        for n in names {
            let rgb = palette
                .resolve(n, kind)
                .map_err(|e| SegmentError::InvalidConfig(e.to_string()))?;
            v.push((format!("{kind}_{n}"), ClassKind::Object, rgb));
        }
    }
    ClassList::new(v)
}

/// Sim segmentation id → class index for the current episode of `env`.
fn id_lut(env: &SimEnv, classes: &ClassList, palette: &PaletteConfig) -> Result<Vec<Option<u16>>> {
    let map = env.id_map();
    let robot = classes.index_of("robot").unwrap_or(1) as u16;
    let mut lut = vec![None; usize::from(docir_mask::MAX_SEG_ID) + 1];
    let objects = &env.state().objects;
    for (id, class) in map.iter() {
        let c = match class {
            IdClass::Background | IdClass::Table => 0,
            IdClass::Robot => robot,
            IdClass::Object(_) => {
                let Some(o) = objects.iter().find(|o| o.seg_id == id) else {
                    return Err(SegmentError::InvalidConfig(format!(
                        "sim id {id} is an object in the id map but no object has it"
                    )));
                };
                let (prefix, names) = match o.kind {
                    ObjectKind::Cube => ("cube", &palette.cubes),
                    ObjectKind::Plate => ("plate", &palette.plates),
                    // Unknown shapes are not an identity the segmenter knows.
                    ObjectKind::Distractor => {
                        lut[usize::from(id)] = Some(0);
                        continue;
                    }
                };
                let name = palette.nearest_name(o.colour, names).ok_or_else(|| {
                    SegmentError::InvalidConfig(format!("no palette colour for {prefix} id {id}"))
                })?;
                let cname = format!("{prefix}_{name}");
                classes.index_of(&cname).ok_or_else(|| {
                    SegmentError::InvalidConfig(format!("class `{cname}` is not in the class list"))
                })? as u16
            }
        };
        lut[usize::from(id)] = Some(c);
    }
    Ok(lut)
}

fn texture(rgb: &mut [u8], ids: &[u16], w: usize, rng: &mut ChaCha8Rng) {
    let a = rng.random_range(0.05..0.3f32);
    let (f1, f2) = (
        rng.random_range(0.05..0.8f32),
        rng.random_range(0.05..0.8f32),
    );
    let (t1, t2) = (
        rng.random_range(0.0..core::f32::consts::TAU),
        rng.random_range(0.0..core::f32::consts::TAU),
    );
    let (p1, p2) = (rng.random_range(0.0..6.3f32), rng.random_range(0.0..6.3f32));
    let cell = rng.random_range(3..16usize);
    let checker = rng.random_range(0.0..0.15f32);
    let tint = [
        rng.random_range(0.8..1.2f32),
        rng.random_range(0.8..1.2f32),
        rng.random_range(0.8..1.2f32),
    ];
    for (i, &c) in ids.iter().enumerate() {
        if c != 0 {
            continue;
        }
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        let s1 = (f1 * (x * t1.cos() + y * t1.sin()) + p1).sin();
        let s2 = (f2 * (x * t2.cos() + y * t2.sin()) + p2).sin();
        let ch = if ((i % w) / cell + (i / w) / cell).is_multiple_of(2) {
            checker
        } else {
            -checker
        };
        let m = 1.0 + a * s1 * s2 + ch;
        for k in 0..3 {
            let v = f32::from(rgb[i * 3 + k]) * m * tint[k];
            rgb[i * 3 + k] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Writes `cfg.frames` frames per camera into `out/base` and `out/wrist`; returns the class
/// list used.
///
/// # Errors
/// Simulator errors, an id the id map does not know (never skipped), I/O errors.
pub fn export_sim_dataset(out: &Path, cfg: &SimExportConfig) -> Result<ClassList> {
    let sim_err = |e: docir_sim::SimError| SegmentError::InvalidConfig(format!("simulator: {e}"));
    if cfg.scene_sizes.is_empty() || cfg.frames_per_episode == 0 {
        return Err(SegmentError::InvalidConfig(
            "scene_sizes and frames_per_episode must be non-empty / > 0".into(),
        ));
    }
    let palette = EnvConfig::default().palette;
    let classes = sim_class_list(&palette)?;
    let dirs = [out.join("base"), out.join("wrist")];
    for d in &dirs {
        create_dataset_dir(d, &classes)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut envs: Vec<((usize, usize), SimEnv)> = Vec::new();
    let mut written = 0usize;
    let mut episode = 0u64;
    while written < cfg.frames {
        let size = cfg.scene_sizes[rng.random_range(0..cfg.scene_sizes.len())];
        if !envs.iter().any(|(s, _)| *s == size) {
            let mut ec = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, size.0, size.1);
            ec.width = cfg.width;
            ec.height = cfg.height;
            ec.randomisation = Some(cfg.randomisation.clone());
            ec.palette = palette.clone();
            envs.push((size, SimEnv::new(ec).map_err(sim_err)?));
        }
        let env = &mut envs
            .iter_mut()
            .find(|(s, _)| *s == size)
            .ok_or_else(|| SegmentError::InvalidConfig("scene cache".into()))?
            .1;
        let ep_seed = cfg.seed.wrapping_mul(1_000_003).wrapping_add(episode);
        episode += 1;
        let mut obs = env.reset(ep_seed).map_err(sim_err)?;
        let lut = id_lut(env, &classes, &palette)?;
        let mut expert = Expert::new();
        // Start the recording at a random point so early approach frames do not dominate.
        let skip = rng.random_range(0..cfg.stride.max(1) * 4);
        let mut recorded = 0;
        let mut t = 0usize;
        while recorded < cfg.frames_per_episode && written < cfg.frames {
            if t >= skip && (t - skip).is_multiple_of(cfg.stride.max(1)) {
                for (view, dir) in [(&obs.base, &dirs[0]), (&obs.wrist, &dirs[1])] {
                    let mut ids = Vec::with_capacity(view.seg.len());
                    for (i, &id) in view.seg.iter().enumerate() {
                        let c = lut.get(usize::from(id)).copied().flatten().ok_or_else(|| {
                            SegmentError::InvalidConfig(format!(
                                "episode {ep_seed}: pixel ({}, {}) has sim id {id}, which the id map does not know",
                                i % view.width,
                                i / view.width
                            ))
                        })?;
                        ids.push(c);
                    }
                    let mut rgb = view.rgb.clone();
                    if cfg.background_texture {
                        texture(&mut rgb, &ids, view.width, &mut rng);
                    }
                    let name = format!("{written:05}");
                    write_frame(dir, &name, &rgb, &ids, view.width, view.height, &classes)?;
                }
                written += 1;
                recorded += 1;
            }
            let action = if rng.random::<f64>() < cfg.random_action {
                Action::from_array([
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    if rng.random::<bool>() { 1.0 } else { -1.0 },
                ])
            } else {
                expert.act(&env.ground_truth())
            };
            let step = env.step(&action).map_err(sim_err)?;
            t += 1;
            if step.terminated || step.truncated {
                break;
            }
            obs = step.obs;
        }
    }
    Ok(classes)
}
