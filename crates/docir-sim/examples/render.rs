//! Writes PNGs a person can look at: for a few scenes, both views' RGB, the colourised
//! segmentation and the three DOCIR groups (robot | objects of interest | obstacles) side by
//! side (the paper's Fig. 2), plus a strip of frames from one expert episode.
//!
//! `cargo run --release -p docir-sim --example render -- --out DIR`

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Parser;
use docir_mask::{Disentangler, Grouping, MaskOptions};
use docir_sim::config::{EnvConfig, OodMode, TargetMode, TaskKind};
use docir_sim::env::{Env, Observation, SimEnv, View};
use docir_sim::Expert;
use image::RgbImage;

#[derive(Parser, Debug)]
struct Args {
    /// Output directory.
    #[arg(long, default_value = "renders")]
    out: PathBuf,
    /// Image size (square).
    #[arg(long, default_value_t = 128)]
    size: usize,
    /// Also render at 64x64 (the training size).
    #[arg(long, default_value_t = true)]
    small: bool,
    /// A TOML config whose `cameras` table replaces the default cameras (to try poses).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// A fixed colour per segmentation id (background dark, table grey, robot shades, objects
/// hues).
fn id_colour(id: u16) -> [u8; 3] {
    match id {
        0 => [20, 20, 20],
        1 => [110, 110, 110],
        2..=12 => {
            let v = 150 + (id - 2) as u8 * 9;
            [v, v, 255]
        }
        _ => {
            let h = (id as u32).wrapping_mul(2654435761);
            [
                (h >> 24) as u8 | 64,
                (h >> 16) as u8 | 64,
                (h >> 8) as u8 | 64,
            ]
        }
    }
}

/// Tiles of `w x h` RGB (HWC) images in a grid.
struct Sheet {
    w: usize,
    h: usize,
    cols: usize,
    img: RgbImage,
}

impl Sheet {
    fn new(w: usize, h: usize, cols: usize, rows: usize) -> Self {
        let gap = 2;
        let img = RgbImage::from_pixel(
            (cols * (w + gap)) as u32,
            (rows * (h + gap)) as u32,
            image::Rgb([255, 255, 255]),
        );
        Self { w, h, cols, img }
    }

    fn put(&mut self, col: usize, row: usize, rgb: &[u8]) {
        assert!(col < self.cols);
        let gap = 2;
        for y in 0..self.h {
            for x in 0..self.w {
                let i = 3 * (y * self.w + x);
                self.img.put_pixel(
                    (col * (self.w + gap) + x) as u32,
                    (row * (self.h + gap) + y) as u32,
                    image::Rgb([rgb[i], rgb[i + 1], rgb[i + 2]]),
                );
            }
        }
    }

    fn save(&self, path: &Path) -> anyhow::Result<()> {
        self.img
            .save(path)
            .with_context(|| format!("writing {}", path.display()))
    }
}

fn seg_rgb(view: &View) -> Vec<u8> {
    view.seg.iter().flat_map(|&id| id_colour(id)).collect()
}

/// The DOCIR groups of one view as three HWC RGB images (masked-out pixels white).
fn docir_groups(obs: &Observation, view: &View) -> anyhow::Result<Vec<Vec<u8>>> {
    let d = Disentangler::new(
        &obs.id_map,
        Grouping::Docir,
        &obs.interest,
        MaskOptions::default(),
    )?;
    let (w, h) = (view.width, view.height);
    let mut out = vec![0u8; d.output_len(w, h)];
    d.apply_u8(&view.rgb, &view.seg, w, h, &mut out)?;
    let plane = w * h;
    let out = &out;
    Ok((0..3)
        .map(|g| {
            let base = g * 4 * plane;
            (0..plane)
                .flat_map(|p| (0..3).map(move |c| out[base + c * plane + p]))
                .collect()
        })
        .collect())
}

fn scene_sheet(env: &mut SimEnv, seed: u64, path: &Path) -> anyhow::Result<()> {
    let obs = env.reset(seed)?;
    let (w, h) = (obs.base.width, obs.base.height);
    let mut sheet = Sheet::new(w, h, 5, 2);
    for (row, view) in [&obs.base, &obs.wrist].into_iter().enumerate() {
        sheet.put(0, row, &view.rgb);
        sheet.put(1, row, &seg_rgb(view));
        for (g, img) in docir_groups(&obs, view)?.iter().enumerate() {
            sheet.put(2 + g, row, img);
        }
    }
    sheet.save(path)?;
    println!("wrote {}", path.display());
    Ok(())
}

fn expert_strip(mut cfg: EnvConfig, seed: u64, path: &Path) -> anyhow::Result<()> {
    cfg.render = true;
    let mut env = SimEnv::new(cfg)?;
    let first = env.reset(seed)?;
    let mut frames = vec![first];
    let mut expert = Expert::new();
    loop {
        let a = expert.act(&env.ground_truth());
        let s = env.step(&a)?;
        let end = s.terminated || s.truncated;
        frames.push(s.obs);
        if end {
            break;
        }
    }
    let every = frames.len().div_ceil(10).max(1);
    let picked: Vec<&Observation> = frames
        .iter()
        .enumerate()
        .filter(|(i, _)| i % every == 0 || *i == frames.len() - 1)
        .map(|(_, o)| o)
        .collect();
    let (w, h) = (picked[0].base.width, picked[0].base.height);
    let mut sheet = Sheet::new(w, h, picked.len(), 2);
    for (c, o) in picked.iter().enumerate() {
        sheet.put(c, 0, &o.base.rgb);
        sheet.put(c, 1, &o.wrist.rgb);
    }
    sheet.save(path)?;
    println!(
        "wrote {} ({} frames of {})",
        path.display(),
        picked.len(),
        frames.len()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let cameras = match &args.config {
        Some(p) => Some(EnvConfig::from_toml_file(p)?.cameras),
        None => None,
    };
    let mut sizes = vec![args.size];
    if args.small && args.size != 64 {
        sizes.push(64);
    }
    for &size in &sizes {
        let scenes: Vec<(&str, EnvConfig, u64)> = vec![
            (
                "pick_3_2",
                EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2),
                0,
            ),
            (
                "pick_5_4",
                EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 5, 4),
                1,
            ),
            (
                "place_3_2",
                EnvConfig::with_scene(TaskKind::Place, TargetMode::Varying, 3, 2),
                2,
            ),
            (
                "unseen_3_2",
                {
                    let mut c = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
                    c.ood = OodMode::UnseenColours;
                    c
                },
                3,
            ),
            (
                "distractors_3_2",
                {
                    let mut c = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
                    c.ood = OodMode::Distractors;
                    c
                },
                4,
            ),
            (
                "randomised_3_2",
                {
                    let mut c = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
                    c.randomisation = Some(Default::default());
                    c
                },
                5,
            ),
        ];
        for (name, mut cfg, seed) in scenes {
            if let Some(c) = &cameras {
                cfg.cameras = c.clone();
            }
            cfg.width = size;
            cfg.height = size;
            let mut env = SimEnv::new(cfg)?;
            scene_sheet(&mut env, seed, &args.out.join(format!("{name}_{size}.png")))?;
        }
        let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
        if let Some(c) = &cameras {
            cfg.cameras = c.clone();
        }
        cfg.width = size;
        cfg.height = size;
        expert_strip(
            cfg.clone(),
            7,
            &args.out.join(format!("expert_pick_{size}.png")),
        )?;
        cfg.task = TaskKind::Place;
        expert_strip(cfg, 8, &args.out.join(format!("expert_place_{size}.png")))?;
    }
    Ok(())
}
