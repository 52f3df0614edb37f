//! Evaluates the scripted expert on every (task × fixed/varying × scene size) cell.
//!
//! `cargo run --release -p docir-sim --example expert -- --episodes 200 --json`
//! prints one line per cell and, last, a JSON object with each cell's success rate.

use std::time::Instant;

use clap::Parser;
use docir_sim::config::{EnvConfig, OodMode, TargetMode, TaskKind, SCENE_SIZES};
use docir_sim::env::{Env, SimEnv};
use docir_sim::expert::Expert;

#[derive(Parser, Debug)]
struct Args {
    /// Episodes per cell.
    #[arg(long, default_value_t = 200)]
    episodes: u64,
    /// Print the final JSON line.
    #[arg(long)]
    json: bool,
    /// Render both cameras every step (slower; the expert does not need images).
    #[arg(long)]
    render: bool,
    /// Also evaluate the OOD variants (unseen colours, distractors) on (3, 2).
    #[arg(long)]
    ood: bool,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn run_cell(cfg: EnvConfig, args: &Args) -> anyhow::Result<(f64, f64)> {
    let mut env = SimEnv::new(cfg)?;
    let mut expert = Expert::new();
    let mut ok = 0u64;
    let mut steps = 0u64;
    for e in 0..args.episodes {
        env.reset(args.seed + e)?;
        expert.reset();
        loop {
            let a = expert.act(&env.ground_truth());
            let s = env.step(&a)?;
            steps += 1;
            if s.terminated || s.truncated {
                ok += u64::from(s.info.success);
                break;
            }
        }
    }
    Ok((
        ok as f64 / args.episodes as f64,
        steps as f64 / args.episodes as f64,
    ))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut cells = Vec::new();
    for task in [TaskKind::Pick, TaskKind::Place] {
        for target in [TargetMode::Fixed, TargetMode::Varying] {
            for (c, p) in SCENE_SIZES {
                let mut cfg = EnvConfig::with_scene(task, target, c, p);
                cfg.render = args.render;
                let name = format!(
                    "{}_{}_{c}_{p}",
                    if task == TaskKind::Pick {
                        "pick"
                    } else {
                        "place"
                    },
                    if target == TargetMode::Fixed {
                        "fixed"
                    } else {
                        "varying"
                    }
                );
                cells.push((name, cfg));
            }
        }
    }
    if args.ood {
        for (name, ood) in [
            ("unseen_colours", OodMode::UnseenColours),
            ("distractors", OodMode::Distractors),
        ] {
            let mut cfg = EnvConfig::with_scene(TaskKind::Pick, TargetMode::Varying, 3, 2);
            cfg.ood = ood;
            cfg.render = args.render;
            cells.push((format!("pick_varying_3_2_{name}"), cfg));
        }
    }
    let mut json = serde_json::Map::new();
    let t0 = Instant::now();
    for (name, cfg) in cells {
        let t = Instant::now();
        let (rate, len) = run_cell(cfg, &args)?;
        println!(
            "{name:<24} success {rate:.3}  mean length {len:.1} steps  ({:.1} s)",
            t.elapsed().as_secs_f64()
        );
        json.insert(name, serde_json::json!(rate));
    }
    let min = json
        .values()
        .filter_map(|v| v.as_f64())
        .fold(1.0f64, f64::min);
    println!(
        "all cells: min success {min:.3} in {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    if args.json {
        json.insert("episodes_per_cell".into(), serde_json::json!(args.episodes));
        json.insert("min_success".into(), serde_json::json!(min));
        println!("{}", serde_json::Value::Object(json));
    }
    Ok(())
}
