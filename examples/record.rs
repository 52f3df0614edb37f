//! Data collection for the segmenter, as the paper did it: the arm sweeps predefined motions
//! over a laid-out scene (inside the safety envelope) and both cameras' frames are saved for
//! SAM2 annotation, then `segment convert` turns the masks into a dataset.
//!
//! `cargo run --release --example record -- --out runs/record` records from the simulated
//! robot; `--robot franka --arm-ip IP --gripper tcp:HOST:PORT --camera-base DEV
//! --camera-wrist DEV` (built with `--features hardware`) from the real one. The last line
//! printed is a JSON object with `frames`, `waypoints` and `out`.

use core::sync::atomic::{AtomicBool, Ordering};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use docir::deploy::{Rig, SimRig};
use docir::record::{record, Sweep};
use docir::robot::sim::{SimRobot, SimRobotConfig};
use docir::robot::LimitStrategy;
use docir::sim::{EnvConfig, SimEnv};

#[derive(Parser, Debug)]
#[command(about = "Sweep the arm over a laid-out scene and save both cameras' frames")]
struct Args {
    /// Output folder: base/, wrist/ and frames.jsonl.
    #[arg(long, default_value = "runs/record")]
    out: PathBuf,
    /// Sweep heights above the table, m.
    #[arg(long, value_delimiter = ',', default_value = "0.12,0.22,0.32")]
    heights: Vec<f32>,
    /// Grid spacing, m.
    #[arg(long, default_value_t = 0.08)]
    spacing: f32,
    /// Also save a frame every N control periods on the way between waypoints.
    #[arg(long, default_value_t = 10)]
    every: usize,
    /// Scene TOML (an `EnvConfig`): the envelope and, in simulation, the scene.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Simulation: frame size.
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Simulation: seed of the scene layout.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// `sim` (default) or `franka` (build with `--features hardware`).
    #[arg(long, default_value = "sim")]
    robot: String,
    /// Franka FCI address (hardware).
    #[arg(long)]
    arm_ip: Option<String>,
    /// Robotiq gripper: `tcp:HOST:PORT` or `serial:DEV` (hardware).
    #[arg(long)]
    gripper: Option<String>,
    /// Base camera device or PNG folder (hardware).
    #[arg(long)]
    camera_base: Option<String>,
    /// Wrist camera device or PNG folder (hardware).
    #[arg(long)]
    camera_wrist: Option<String>,
    /// Hardware: run without a real-time kernel (simulators only).
    #[arg(long)]
    ignore_realtime: bool,
    /// Hardware: do not ask for confirmation before the first motion.
    #[arg(long)]
    yes: bool,
    /// The per-period JSONL log of the motion (`plot_run` draws it).
    #[arg(long)]
    log: Option<PathBuf>,
    /// Hardware: a robot state older than this is a lost link, ms (20: the controller's own
    /// tolerance of lost 1 kHz cycles; raise it only for simulators on a loaded machine).
    #[arg(long, default_value_t = 20)]
    max_state_age_ms: u64,
}

static INTERRUPTED: AtomicBool = AtomicBool::new(false);
static IN_MOTION: std::sync::LazyLock<std::sync::Arc<AtomicBool>> =
    std::sync::LazyLock::new(|| std::sync::Arc::new(AtomicBool::new(false)));

fn interrupted() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

fn main() -> Result<()> {
    // The libraries log (the safety envelope's clamps among them); warnings go to stderr
    // unless RUST_LOG says otherwise.
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("warn")).init();
    let args = Args::parse();
    // As in sim_to_real: with motion running the sweep stops at the next period and the
    // session ends properly; otherwise there is nothing to stop.
    ctrlc::set_handler(|| {
        if IN_MOTION.load(Ordering::SeqCst) {
            INTERRUPTED.store(true, Ordering::SeqCst);
        } else {
            std::process::exit(130);
        }
    })?;
    let mut cfg = match &args.scene {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
        }
        None => EnvConfig::default(),
    };
    cfg.width = args.size;
    cfg.height = args.size;
    // Over the scene: the objects' region and 2 cm around it.
    let r = &cfg.objects.region;
    let sweep = Sweep {
        heights_m: args.heights.clone(),
        spacing_m: args.spacing,
        area_xy: Some([
            [r.x[0] as f32 - 0.02, r.x[1] as f32 + 0.02],
            [r.y[0] as f32 - 0.02, r.y[1] as f32 + 0.02],
        ]),
        ..Sweep::default()
    };
    let report = match args.robot.as_str() {
        "sim" => {
            // A sweep is one long motion, not a training episode.
            cfg.max_steps = 1_000_000;
            let robot = SimRobot::new(SimEnv::new(cfg)?, SimRobotConfig::default(), args.seed)?;
            robot.reset(args.seed)?;
            let mut rig = SimRig::simulated(&robot, LimitStrategy::Clamp)
                .map_err(|e| anyhow::anyhow!("safety envelope: {e:?}"))?;
            if let Some(p) = &args.log {
                rig.log = Some(docir::deploy::RunLog::create(p)?);
            }
            let waypoints = sweep.waypoints(&rig.arm.envelope().effective_box())?;
            println!("{} waypoints", waypoints.len());
            record(&mut rig, &waypoints, args.every, &args.out, &interrupted)?
        }
        "franka" => hardware(&args, cfg, &sweep)?,
        other => bail!("--robot {other}: expected `sim` or `franka`"),
    };
    println!(
        "saved {} frames per camera at {} waypoints to {}",
        report.frames,
        report.waypoints,
        report.out.display()
    );
    println!(
        "{{\"frames\": {}, \"waypoints\": {}, \"out\": {:?}}}",
        report.frames,
        report.waypoints,
        report.out.display().to_string()
    );
    Ok(())
}

#[cfg(not(all(feature = "franka", feature = "robotiq")))]
fn hardware(_: &Args, _: EnvConfig, _: &Sweep) -> Result<docir::record::RecordReport> {
    bail!("--robot franka: rebuild with `--features hardware`")
}

#[cfg(all(feature = "franka", feature = "robotiq"))]
fn hardware(args: &Args, cfg: EnvConfig, sweep: &Sweep) -> Result<docir::record::RecordReport> {
    use std::io::{BufRead, Write};

    use docir::hardware::{connect_arm, open_camera_native, HwGripper};
    use docir::robot::franka::{FrankaConfig, RealtimeConfig, TcpConfig, TcpMode};
    use docir::robot::robotiq::RobotiqConfig;
    use docir::robot::{SafeArm, SafetyEnvelope, StdClock};

    let need = |v: &Option<String>, flag: &str| {
        v.clone()
            .ok_or_else(|| anyhow::anyhow!("--robot franka needs {flag}"))
    };
    let setup = docir::sim::RobotSetup::new(&cfg)?;
    let f_t_ee = setup.flange_to_tcp_column_major();
    let envelope = SafetyEnvelope::new(docir::robot::sim::training_envelope(
        &setup,
        LimitStrategy::ClampWithWarn,
    ))
    .map_err(|e| anyhow::anyhow!("safety envelope: {e:?}"))?;
    // franka-rs's deviation guard (a sphere around the session's start) encloses the box.
    let max_deviation_m = f64::from(envelope.effective_box().diagonal_m()) + 0.05;
    let arm = connect_arm(
        &need(&args.arm_ip, "--arm-ip IP")?,
        FrankaConfig {
            realtime: if args.ignore_realtime {
                RealtimeConfig::Ignore
            } else {
                RealtimeConfig::Enforce
            },
            tcp: TcpConfig {
                f_t_ee,
                mode: TcpMode::Set,
            },
            max_deviation_m,
            max_state_age: core::time::Duration::from_millis(args.max_state_age_ms),
            ..FrankaConfig::default()
        },
    )?;
    let gripper = HwGripper::open(
        &need(&args.gripper, "--gripper tcp:HOST:PORT|serial:DEV")?,
        RobotiqConfig::default(),
    )?;
    let base = open_camera_native(&need(&args.camera_base, "--camera-base DEV")?)?;
    let wrist = open_camera_native(&need(&args.camera_wrist, "--camera-wrist DEV")?)?;
    let mut rig = Rig::new(
        SafeArm::new(arm, envelope, StdClock::new()),
        gripper,
        base,
        wrist,
        setup.max_step as f32,
        Some(core::time::Duration::from_millis(50)),
    );
    rig.in_motion = IN_MOTION.clone();
    if let Some(p) = &args.log {
        rig.log = Some(docir::deploy::RunLog::create(p)?);
    }
    let b = rig.arm.envelope().effective_box();
    let now = rig.arm_state()?.ee_pos;
    if !b.contains(&now) {
        bail!("the arm is outside the safety envelope; move it into the workspace first");
    }
    let waypoints = sweep.waypoints(&b)?;
    if !args.yes {
        print!(
            "the arm will sweep {} waypoints at heights {:?} m; type `yes` to go on: ",
            waypoints.len(),
            sweep.heights_m
        );
        std::io::stdout().flush()?;
        let mut line = String::new();
        std::io::stdin().lock().read_line(&mut line)?;
        if line.trim() != "yes" {
            bail!("not confirmed; nothing moved");
        }
    }
    use docir::robot::Gripper as _;
    rig.gripper
        .activate()
        .map_err(|e| anyhow::anyhow!("gripper activation: {e}"))?;
    Ok(record(
        &mut rig,
        &waypoints,
        args.every,
        &args.out,
        &interrupted,
    )?)
}
