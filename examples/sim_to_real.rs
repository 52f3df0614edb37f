//! The paper's last step: a policy trained in simulation with true masks runs on a "real"
//! robot through learned masks. By default the robot is `SimRobot` made to look and behave
//! unlike training (unseen light and colour shifts, camera pose jitter, sensor noise, one
//! step of latency, proprioception noise); the loop is the one hardware runs
//! (`docir::deploy`): frames → segmenter → docir-mask → policy → safety envelope → arm.
//!
//! `cargo run --release --example sim_to_real` (see `--help`). The last line printed is a JSON
//! object with `success_learned_masks`, `success_true_masks`, `step_ms_p50`, `step_ms_p99`.

use core::sync::atomic::{AtomicBool, Ordering};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Parser;
use docir::deploy::{
    quantile, Controller, EpisodeReport, LearnedMasks, Perception, Rig, Scene, SimRig, SimScene,
    StepRecord, TrueMasks,
};
use docir::mask::{Disentangler, Grouping, MaskOptions, UnknownIdPolicy};
use docir::robot::sim::{SimRobot, SimRobotConfig};
use docir::robot::{Arm, Camera, Clock, Gripper, LimitStrategy};
use docir::sim::config::DomainRandomisation;
use docir::sim::{EnvConfig, SimEnv, TargetMode, TaskKind};

#[derive(Parser, Debug)]
#[command(about = "Deploy a DOCIR Pick policy through learned masks on a (simulated) real robot")]
struct Args {
    /// Episodes (the paper: 30).
    #[arg(long, default_value_t = 30)]
    episodes: usize,
    /// Seed of the episodes' scenes and targets (and of the robot's noise).
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Policy checkpoint folder (weights + config).
    #[arg(long, default_value = "checkpoints/docir-pick-varying-3c2p")]
    policy: PathBuf,
    /// Segmenter checkpoint folder.
    #[arg(long, default_value = "checkpoints/segmenter-sim")]
    segmenter: PathBuf,
    /// Only run with the simulator's true masks (no segmenter needed).
    #[arg(long)]
    true_masks: bool,
    /// Scene TOML (an `EnvConfig`); default: the policy's training scene with 3 cubes, 2 plates.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Where PNG strips go.
    #[arg(long, default_value = "runs/sim_to_real")]
    out: PathBuf,
    /// Episodes to draw as strips.
    #[arg(long, default_value_t = 3)]
    strips: usize,
    /// Also write the strips' episodes as animated GIFs (per camera RGB, the segmentation the
    /// masks came from by role, the three DOCIR groups; the action as bars).
    #[arg(long)]
    gif: bool,
    /// `sim` (default), `franka` (real hardware; build with `--features hardware`) or
    /// `twin`: the MuJoCo twin of `twin/` through the same drivers, unattended (its judge
    /// lays out and scores each episode; the drivers' addresses default to the twin's).
    #[arg(long, default_value = "sim")]
    robot: String,
    /// The twin's control server (`--robot twin`).
    #[arg(long, default_value = "http://127.0.0.1:8780")]
    twin_url: String,
    /// Franka FCI address (hardware).
    #[arg(long)]
    arm_ip: Option<String>,
    /// Robotiq gripper: `tcp:HOST:PORT` or `serial:DEV` (hardware).
    #[arg(long)]
    gripper: Option<String>,
    /// Base camera device (hardware), e.g. /dev/video4.
    #[arg(long)]
    camera_base: Option<String>,
    /// Wrist camera device (hardware).
    #[arg(long)]
    camera_wrist: Option<String>,
    /// Hardware: connect, read state, check envelope and frames, move nothing.
    #[arg(long)]
    dry_run: bool,
    /// Hardware: run without a real-time kernel (libfranka refuses otherwise; tests only).
    #[arg(long)]
    ignore_realtime: bool,
    /// Hardware: do not ask for confirmation before the first motion.
    #[arg(long)]
    yes: bool,
    /// Hardware: the target, by class name or colour (e.g. `red` → `cube_red`).
    #[arg(long)]
    target: Option<String>,
    /// Threads for candle's kernels (sets RAYON_NUM_THREADS before any work). One each is
    /// fastest when the two views are segmented side by side: the kernels are small, and
    /// two pools of two threads on two cores only contend.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Segment the two views one after the other instead of on two threads.
    #[arg(long)]
    serial_segmentation: bool,
    /// Run the segmenters' ViT products in bf16 on Intel AMX tiles or with AVX-512 BF16
    /// (CPUs that have either; a warning and f32 elsewhere): for ViT-S/14 segmenters,
    /// 1.5–2× faster.
    #[arg(long)]
    bf16_segmenter: bool,
    /// candle device.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// The per-step JSONL log (hardware default: OUT/run.jsonl; simulation: none); draw it
    /// with `plot_run`.
    #[arg(long)]
    log: Option<PathBuf>,
    /// Hardware: if the arm is outside the envelope, bring it back slowly (5 cm/s) after
    /// confirmation, instead of refusing to start; and between episodes, where one ended
    /// with the arm outside.
    #[arg(long)]
    recover_into_envelope: bool,
    /// Hardware: only check the robot's flange → TCP transform (set in Desk) instead of
    /// setting it to the training gripper's.
    #[arg(long)]
    tcp_check_only: bool,
    /// Hardware: deadline of the connection to the arm, ms.
    #[arg(long, default_value_t = 3000)]
    connect_timeout_ms: u64,
    /// Hardware: a robot state older than this is a lost link, ms (20: the controller's own
    /// tolerance of lost 1 kHz cycles; raise it only for simulators on a loaded machine).
    #[arg(long, default_value_t = 20)]
    max_state_age_ms: u64,
    /// Hardware: the control period, ms. The policy was trained on a kinematic arm that
    /// reaches each step's target within the step; the Franka's trajectory generator
    /// (0.3 m/s, 1 m/s²) needs longer than 50 ms for a full 2.5 cm step on every axis.
    #[arg(long, default_value_t = 50)]
    period_ms: u64,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);
/// True while a motion session runs (shared with the rig).
static IN_MOTION: std::sync::LazyLock<std::sync::Arc<AtomicBool>> =
    std::sync::LazyLock::new(|| std::sync::Arc::new(AtomicBool::new(false)));

/// How the "real" robot differs from training.
fn real_world(mut cfg: EnvConfig) -> EnvConfig {
    cfg.randomisation = Some(DomainRandomisation {
        colour_jitter: 0.12,
        light_jitter: 0.3,
        light_direction_deg: 25.0,
        camera_position: 0.012,
        camera_look_at: 0.012,
        pixel_noise: 8.0,
    });
    cfg
}

fn main() -> Result<()> {
    // The libraries log (the safety envelope's clamps among them); warnings go to stderr
    // unless RUST_LOG says otherwise.
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    // Large tensors are made afresh every step: keep them in the heap (see its docs).
    docir_policy::tune_allocator();
    docir_policy::candle_ops_inline();
    let args = Args::parse();
    // Before candle or rayon start any thread pool.
    std::env::set_var("RAYON_NUM_THREADS", args.threads.max(1).to_string());
    // Ctrl-C / SIGTERM: with motion running, the loop notices within a period, holds the arm
    // and ends the session the proper way; with nothing moving (a prompt, loading, the dry
    // run) there is nothing to stop, so the process ends at once.
    ctrlc::set_handler(|| {
        if IN_MOTION.load(Ordering::SeqCst) {
            INTERRUPTED.store(true, Ordering::SeqCst);
        } else {
            eprintln!("interrupted; nothing was moving");
            std::process::exit(130);
        }
    })?;
    let device = docir::policy::device(&args.device)?;
    let ckpt = docir::policy::checkpoint::load_config(&args.policy)
        .with_context(|| format!("loading the policy config in {}", args.policy.display()))?;
    let scene_cfg = match &args.scene {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => EnvConfig {
            cubes: 3,
            plates: 2,
            task: TaskKind::Pick,
            target: TargetMode::Varying,
            ..ckpt.env.clone()
        },
    };
    match args.robot.as_str() {
        "sim" => run_sim(&args, scene_cfg, &device),
        "franka" | "twin" => run_hardware(&args, scene_cfg, &device),
        other => bail!("--robot {other}: expected `sim`, `franka` or `twin`"),
    }
}

fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::Relaxed)
}

fn run_sim(args: &Args, scene_cfg: EnvConfig, device: &candle_core::Device) -> Result<()> {
    let max_steps = scene_cfg.episode_steps() as usize;
    let mut controller = Controller::load(&args.policy, device)?;
    let mut learned = if args.true_masks {
        None
    } else {
        Some(load_segmenter(args, device)?)
    };
    let robot = SimRobot::new(
        SimEnv::new(real_world(scene_cfg))?,
        SimRobotConfig {
            latency_steps: 1,
            joint_noise_std: 0.002,
            ee_pos_noise_std: 0.001,
            frame_drop_prob: 0.0,
            seed: args.seed,
        },
        args.seed,
    )?;
    let mut rig = SimRig::simulated(&robot, LimitStrategy::Clamp)
        .map_err(|e| anyhow::anyhow!("safety envelope: {e:?}"))?;
    if let Some(path) = &args.log {
        rig.log = Some(docir::deploy::RunLog::create(path)?);
    }
    let mut scene = SimScene::new(robot.clone());
    let mut truth = TrueMasks::new(robot.clone());
    let learned_reports = match learned.as_mut() {
        Some(l) => Some(run_episodes(
            &mut rig,
            "learned",
            &mut scene,
            l,
            &mut controller,
            args,
            max_steps,
            None,
        )?),
        None => None,
    };
    let true_reports = run_episodes(
        &mut rig,
        "true",
        &mut scene,
        &mut truth,
        &mut controller,
        args,
        max_steps,
        None,
    )?;
    summarise(learned_reports.as_deref(), Some(&true_reports), args);
    Ok(())
}

fn load_segmenter(args: &Args, device: &candle_core::Device) -> Result<LearnedMasks> {
    let mut masks = LearnedMasks::load(&args.segmenter, device)
        .with_context(|| format!("loading the segmenter in {}", args.segmenter.display()))?;
    masks.set_parallel(!args.serial_segmentation);
    if args.bf16_segmenter && !masks.set_bf16_products(true) {
        eprintln!(
            "warning: --bf16-segmenter: this CPU has neither AMX-BF16 tiles nor AVX-512 BF16; the segmenter stays f32"
        );
    }
    Ok(masks)
}

/// Runs `args.episodes` episodes, printing each and drawing the first `args.strips`. With
/// `home`, the arm is brought back there (gripper open) before each episode.
#[allow(clippy::too_many_arguments)]
fn run_episodes<A: Arm, C: Clock, G: Gripper, B: Camera, W: Camera>(
    rig: &mut Rig<A, C, G, B, W>,
    name: &str,
    scene: &mut dyn Scene,
    perception: &mut dyn Perception,
    controller: &mut Controller,
    args: &Args,
    max_steps: usize,
    home: Option<[f32; 3]>,
) -> Result<Vec<EpisodeReport>> {
    std::fs::create_dir_all(&args.out)?;
    let mut reports = Vec::new();
    for e in 0..args.episodes {
        if let Some(home) = home {
            // An episode can end with the arm pushed or carried past the box's edge; where
            // the operator allowed it, bring it back slowly before going home.
            if args.recover_into_envelope {
                let p = rig
                    .arm
                    .state()
                    .map_err(|e| anyhow::anyhow!("arm state: {e:?}"))?
                    .ee_pos;
                if rig.arm.envelope().outside_by_m(&p) > 0.0 {
                    let n = rig
                        .recover_into_envelope(2000, &interrupted)
                        .context("recovering into the envelope")?;
                    println!(
                        "[{name}] the arm was at ({:.3}, {:.3}, {:.3}), outside the envelope: \
                         back inside after {n} periods",
                        p[0], p[1], p[2]
                    );
                }
            }
            rig.go_home(home, 0.01, 400, &interrupted)
                .context("returning to the start pose")?;
        }
        let seed = args.seed.wrapping_mul(1_000_003).wrapping_add(e as u64);
        let record = e < args.strips;
        let r = rig.episode(
            scene,
            perception,
            controller,
            seed,
            max_steps,
            record,
            &interrupted,
        )?;
        println!(
            "[{name}] episode {e:>2} seed {seed}: target {:<14} {} after {} steps{}",
            r.target,
            if r.success { "SUCCESS" } else { "failed " },
            r.steps,
            r.fault
                .as_deref()
                .map(|f| format!(" ({f})"))
                .unwrap_or_default()
        );
        if record {
            let path = args.out.join(format!("{name}-episode{e}.png"));
            write_strip(&path, &r.records)?;
            if args.gif {
                let frames = r
                    .records
                    .iter()
                    .map(|rec| docir::video::compose(&rec.obs, None, Some(&rec.action)))
                    .collect::<Result<Vec<_>, _>>()?;
                let gif = args.out.join(format!("{name}-episode{e}.gif"));
                // The loop runs at 20 Hz: the GIF plays in real time.
                docir::video::save(&gif, &frames, 20.0)?;
            }
        }
        let lost = r.link_lost;
        reports.push(r);
        if interrupted() || lost {
            break;
        }
    }
    Ok(reports)
}

#[cfg(all(feature = "franka", feature = "robotiq"))]
/// A session that lost a device's link ends as failed (exit code non-zero), after its
/// summary: the episodes it ran still count.
fn fail_on_lost_link(reports: &[EpisodeReport]) -> Result<()> {
    match reports.iter().find(|r| r.link_lost) {
        Some(r) => bail!(
            "episode seed {} lost a device's link ({}): the session stopped",
            r.seed,
            r.fault.as_deref().unwrap_or("no detail")
        ),
        None => Ok(()),
    }
}

/// Prints the success rates and per-stage latencies; the last line is the JSON summary.
fn summarise(learned: Option<&[EpisodeReport]>, truth: Option<&[EpisodeReport]>, args: &Args) {
    let rate =
        |r: &[EpisodeReport]| r.iter().filter(|e| e.success).count() as f64 / r.len().max(1) as f64;
    let timed = learned.or(truth).unwrap_or(&[]);
    let stage = |f: fn(&docir::deploy::StepTiming) -> f64| -> Vec<f64> {
        timed.iter().flat_map(|e| e.timings.iter().map(f)).collect()
    };
    let stages = [
        ("capture", stage(|t| t.capture_ms)),
        ("segment", stage(|t| t.segment_ms)),
        ("mask", stage(|t| t.mask_ms)),
        ("policy", stage(|t| t.policy_ms)),
        ("command", stage(|t| t.command_ms)),
        ("step", stage(|t| t.total_ms)),
    ];
    println!("\nper-stage latency ({} steps), ms:", stages[5].1.len());
    for (name, v) in &stages {
        println!(
            "  {name:<8} p50 {:>7.2}  p99 {:>7.2}",
            quantile(v, 0.5),
            quantile(v, 0.99)
        );
    }
    let learned_rate = learned.map(rate);
    let true_rate = truth.map(rate);
    if let Some(l) = learned_rate {
        println!("success with learned masks: {l:.2}");
    }
    if let Some(t) = true_rate {
        println!("success with true masks:    {t:.2}");
    }
    let json = |v: Option<f64>| v.map_or("null".to_string(), |v| v.to_string());
    let step = &stages[5].1;
    println!(
        "{{\"success_learned_masks\": {}, \"success_true_masks\": {}, \"step_ms_p50\": {:.3}, \"step_ms_p99\": {:.3}, \"segment_ms_p50\": {:.3}, \"segment_ms_p99\": {:.3}, \"episodes\": {}, \"seed\": {}, \"robot\": \"{}\"}}",
        json(learned_rate),
        json(true_rate),
        quantile(step, 0.5),
        quantile(step, 0.99),
        quantile(&stages[1].1, 0.5),
        quantile(&stages[1].1, 0.99),
        timed.len(),
        args.seed,
        args.robot
    );
}

#[cfg(not(all(feature = "franka", feature = "robotiq")))]
fn run_hardware(_: &Args, _: EnvConfig, _: &candle_core::Device) -> Result<()> {
    bail!(
        "--robot franka: this build has no hardware drivers; rebuild with \
         `cargo run --release --features hardware --example sim_to_real -- --robot franka …` \
         (add `v4l` for V4L2 cameras)"
    )
}

/// The real robot: Franka + Robotiq + two cameras, an operator running the scene.
#[cfg(all(feature = "franka", feature = "robotiq"))]
fn run_hardware(args: &Args, scene_cfg: EnvConfig, device: &candle_core::Device) -> Result<()> {
    use std::io::{BufRead, Write};

    use docir::deploy::{resolve_target, OperatorScene, RunLog};
    use docir::hardware::{connect_arm, open_camera, HwGripper};
    use docir::robot::franka::{FrankaConfig, TcpConfig, TcpMode};
    use docir::robot::robotiq::RobotiqConfig;
    use docir::robot::{SafeArm, SafetyEnvelope, StdClock};

    let twin = args.robot == "twin";
    if args.true_masks && !twin {
        bail!(
            "--true-masks needs a simulator's ground truth (--robot sim or twin); a real robot \
             has learned masks only"
        );
    }
    // On the twin every address has a default: its servers on this machine.
    let need = |v: &Option<String>, flag: &str, on_twin: &str| match v {
        Some(v) => Ok(v.clone()),
        None if twin => Ok(on_twin.to_string()),
        None => Err(anyhow::anyhow!("--robot franka needs {flag}")),
    };
    let ip = need(&args.arm_ip, "--arm-ip IP", "127.0.0.1")?;
    let gripper_spec = need(
        &args.gripper,
        "--gripper tcp:HOST:PORT|serial:DEV",
        "tcp:127.0.0.1:63352",
    )?;
    let base_spec = need(
        &args.camera_base,
        "--camera-base DEV",
        "http://127.0.0.1:8781/camera/base/snapshot.jpg",
    )?;
    let wrist_spec = need(
        &args.camera_wrist,
        "--camera-wrist DEV",
        "http://127.0.0.1:8781/camera/wrist/snapshot.jpg",
    )?;
    let max_steps = scene_cfg.episode_steps() as usize;
    let mut controller = Controller::load(&args.policy, device)?;
    let mut learned = load_segmenter(args, device)?;
    let classes = learned.object_classes();
    let target = args
        .target
        .as_deref()
        .map(|t| resolve_target(&classes, t))
        .transpose()?;
    let cubes: Vec<String> = classes
        .iter()
        .filter(|c| c.starts_with("cube_"))
        .cloned()
        .collect();

    // The envelope, the start pose and the TCP come from the training scene: the robot's
    // base frame is the simulator's, with the table top at z = 0 (calibrate the cameras to
    // match), and the TCP is the simulated gripper's.
    let setup = docir::sim::RobotSetup::new(&scene_cfg)?;
    let f_t_ee = setup.flange_to_tcp_column_major();
    let home = setup.home_position();
    let mut env_cfg = docir::robot::sim::training_envelope(&setup, LimitStrategy::ClampWithWarn);
    // The watchdog must outlast a period, with room for one late step.
    env_cfg.watchdog_us = 200_000.max(3 * 1000 * args.period_ms);
    env_cfg.max_command_age_us = 100_000;
    let envelope =
        SafetyEnvelope::new(env_cfg).map_err(|e| anyhow::anyhow!("safety envelope: {e:?}"))?;
    // franka-rs's deviation guard is a sphere around where each motion session starts; the
    // envelope's box is the workspace limit, so the sphere encloses the whole box.
    let max_deviation_m = f64::from(envelope.effective_box().diagonal_m()) + 0.05;

    let (w, h) = controller.frame_size();
    println!("connecting: arm {ip}, gripper {gripper_spec}, cameras {base_spec} / {wrist_spec}");
    let franka_cfg = FrankaConfig {
        realtime: if args.ignore_realtime {
            docir::robot::franka::RealtimeConfig::Ignore
        } else {
            docir::robot::franka::RealtimeConfig::Enforce
        },
        tcp: TcpConfig {
            f_t_ee,
            mode: if args.tcp_check_only {
                TcpMode::Check
            } else {
                TcpMode::Set
            },
        },
        connect_timeout: core::time::Duration::from_millis(args.connect_timeout_ms),
        max_state_age: core::time::Duration::from_millis(args.max_state_age_ms),
        max_deviation_m,
        ..FrankaConfig::default()
    };
    // Connecting moves nothing and starts no motion control.
    let arm = connect_arm(&ip, franka_cfg)?;
    let gripper = HwGripper::open(&gripper_spec, RobotiqConfig::default())?;
    let base = open_camera(&base_spec, w as u32, h as u32)?;
    let wrist = open_camera(&wrist_spec, w as u32, h as u32)?;
    let mut rig = Rig::new(
        SafeArm::new(arm, envelope, StdClock::new()),
        gripper,
        base,
        wrist,
        setup.max_step as f32,
        Some(core::time::Duration::from_millis(args.period_ms)),
    );
    rig.in_motion = IN_MOTION.clone();
    let log_path = args
        .log
        .clone()
        .unwrap_or_else(|| args.out.join("run.jsonl"));
    rig.log = Some(RunLog::create(&log_path)?);

    let check = rig.check(&mut learned, &controller, target.as_deref())?;
    let names = |v: &[usize]| -> String {
        v.iter()
            .filter_map(|&i| classes.get(i).cloned())
            .collect::<Vec<_>>()
            .join(", ")
    };
    println!(
        "arm TCP at ({:.3}, {:.3}, {:.3}) m: {}; robot-reported O_T_EE {:.3} m from the model's TCP",
        check.ee_pos[0],
        check.ee_pos[1],
        check.ee_pos[2],
        if check.inside_envelope {
            "inside the envelope"
        } else {
            "OUTSIDE the envelope"
        },
        rig.arm.inner().reported_offset_m()
    );
    println!(
        "gripper: ready {}, position {:.2}, grasped {}",
        check.gripper.ready, check.gripper.position, check.gripper.grasped
    );
    for ((size, seen), view) in check.views.iter().zip(["base", "wrist"]) {
        println!("{view} camera: {size:?} frames, sees [{}]", names(seen));
    }
    if let (Some(t), Some(seen)) = (&target, check.target_seen) {
        println!(
            "target {t}: {}",
            if seen {
                "seen"
            } else {
                "NOT seen in either view"
            }
        );
    }
    if args.dry_run {
        println!(
            "dry run: connected, read state, checked envelope and frames; no motion control \
             was started, nothing moved"
        );
        return Ok(());
    }
    let confirm = |question: &str| -> Result<()> {
        if args.yes || twin {
            return Ok(());
        }
        print!("{question}; type `yes` to go on: ");
        std::io::stdout().flush()?;
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line)?;
        if line.trim() != "yes" {
            bail!("not confirmed; nothing moved");
        }
        Ok(())
    };
    if !check.inside_envelope {
        if !args.recover_into_envelope {
            bail!(
                "the arm is outside the safety envelope: it will not be commanded. Move it into \
                 the workspace by hand, or rerun with --recover-into-envelope"
            );
        }
        confirm("the arm will move slowly (5 cm/s) back into the envelope")?;
        let n = rig
            .recover_into_envelope(2000, &interrupted)
            .context("recovering into the envelope")?;
        println!("back inside the envelope after {n} periods");
    }
    confirm(&format!(
        "the arm will move to ({:.3}, {:.3}, {:.3}) and run {} episodes",
        home[0], home[1], home[2], args.episodes
    ))?;
    // Activation resets (and opens) an inactive gripper only: a held object stays held.
    rig.gripper
        .activate()
        .map_err(|e| anyhow::anyhow!("gripper activation: {e}"))?;
    let mut true_masks: Option<Box<dyn Perception>> = None;
    let mut scene: Box<dyn Scene> = if twin {
        if target.is_some() {
            bail!(
                "--robot twin draws each episode's target from its seed, as training does: no \
                 --target"
            );
        }
        let (scene, truth) = twin_scene(&args.twin_url, &scene_cfg, [&base_spec, &wrist_spec])?;
        true_masks = args.true_masks.then_some(truth);
        scene
    } else {
        Box::new(OperatorScene::new(
            std::io::stdin().lock(),
            std::io::stdout(),
            if cubes.is_empty() {
                classes.clone()
            } else {
                cubes
            },
            target,
        )?)
    };
    // Each motion (going home, an episode) runs in a session of its own: motion control is
    // stopped whenever the operator is asked something or the run ends, however it ends.
    let result = run_episodes(
        &mut rig,
        if twin { "twin" } else { "real" },
        scene.as_mut(),
        match true_masks.as_mut() {
            Some(t) => t.as_mut(),
            None => &mut learned,
        },
        &mut controller,
        args,
        max_steps,
        Some(home),
    );
    println!("per-step log: {}", log_path.display());
    let reports = result?;
    if true_masks.is_some() {
        summarise(None, Some(&reports), args);
    } else {
        summarise(Some(&reports), None, args);
    }
    fail_on_lost_link(&reports)
}

/// The twin's layouts and judge (each episode laid out as the training scene samples it), and
/// its own segmentation of the two camera views.
#[cfg(feature = "http")]
fn twin_scene(
    url: &str,
    scene_cfg: &EnvConfig,
    views: [&str; 2],
) -> Result<(Box<dyn Scene>, Box<dyn Perception>)> {
    let scene = docir::deploy::TwinScene::connect(url, scene_cfg.clone())
        .with_context(|| format!("connecting to the twin at {url}"))?;
    let truth = scene.true_masks(views)?;
    Ok((Box::new(scene), Box::new(truth)))
}

#[cfg(not(feature = "http"))]
fn twin_scene(
    _: &str,
    _: &EnvConfig,
    _: [&str; 2],
) -> Result<(Box<dyn Scene>, Box<dyn Perception>)> {
    bail!("--robot twin needs the `http` feature (in `--features hardware`)")
}

/// A colour per segmentation id, stable across frames.
fn id_colour(id: u16) -> [u8; 3] {
    let h = u32::from(id).wrapping_mul(2_654_435_761);
    [
        (h >> 24) as u8 | 0x30,
        (h >> 16) as u8 | 0x30,
        (h >> 8) as u8 | 0x30,
    ]
}

/// One column per step: base RGB, wrist RGB, both segmentations, the three DOCIR groups of
/// each view, and the commanded action (bars: dx, dy, dz, gripper; up = positive).
fn write_strip(path: &Path, records: &[StepRecord]) -> Result<()> {
    let Some(first) = records.first() else {
        return Ok(());
    };
    let (w, h) = (first.obs.base.width, first.obs.base.height);
    let rows = 11;
    let mut img = image::RgbImage::from_pixel(
        (w * records.len()) as u32,
        (h * rows) as u32,
        image::Rgb([40, 40, 40]),
    );
    let mut put = |col: usize, row: usize, rgb: &dyn Fn(usize, usize) -> [u8; 3]| {
        for y in 0..h {
            for x in 0..w {
                img.put_pixel(
                    (col * w + x) as u32,
                    (row * h + y) as u32,
                    image::Rgb(rgb(x, y)),
                );
            }
        }
    };
    let opts = MaskOptions {
        unknown: UnknownIdPolicy::Lenient,
        ..MaskOptions::default()
    };
    for (c, rec) in records.iter().enumerate() {
        let o = &rec.obs;
        let d = Disentangler::new(&o.id_map, Grouping::Docir, &o.interest, opts)?;
        for (v, view) in [&o.base, &o.wrist].into_iter().enumerate() {
            put(c, v, &|x, y| {
                let p = (y * w + x) * 3;
                [view.rgb[p], view.rgb[p + 1], view.rgb[p + 2]]
            });
            put(c, 2 + v, &|x, y| id_colour(view.seg[y * w + x]));
            let mut groups = vec![0u8; d.output_len(w, h)];
            d.apply_u8(&view.rgb, &view.seg, w, h, &mut groups)?;
            for g in 0..3 {
                put(c, 4 + v * 3 + g, &|x, y| {
                    let plane = |ch: usize| groups[(g * 4 + ch) * w * h + y * w + x];
                    [plane(0), plane(1), plane(2)]
                });
            }
        }
        let a = rec.action.to_array();
        put(c, 10, &|x, y| {
            let bar = (x * 4 / w).min(3);
            let v = a[bar].clamp(-1.0, 1.0);
            let mid = h as f32 / 2.0;
            let top = mid - v * mid;
            let yy = y as f32;
            let inside =
                (v >= 0.0 && yy >= top && yy <= mid) || (v < 0.0 && yy <= top && yy >= mid);
            if inside {
                [[220, 60, 60], [60, 200, 60], [60, 100, 230], [230, 200, 40]][bar]
            } else if (yy - mid).abs() < 0.5 {
                [200, 200, 200]
            } else {
                [20, 20, 20]
            }
        });
    }
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
