//! Throughput of the DOCIR actor-critic in candle on this CPU, for the reference encoder
//! (ManiSkill NatureCNN) and the default compact encoder, to compare with
//! `../shared/anchors/bench_torch.py --sizes 64 --archs docir`.
//!
//! Network: per view (base, wrist) one encoder shared by the 3 DOCIR groups (4×64×64 each),
//! state (26) → Linear 256 + ReLU, concat → 512 → 512 (ReLU) → arm mean (3), gripper logit
//! (1), value (1); state-independent log-std.
//! - infer: batch 64, no gradient: forward, sample a Gaussian arm action and a Bernoulli
//!   gripper, their log-probability.
//! - update: minibatch 256: forward, PPO loss (clipped surrogate, clipped value loss,
//!   entropy), backward, global grad-norm clip (0.5), AdamW step (lr 3e-4, eps 1e-5, wd 0).
//!
//! `cargo run --release -p docir-policy --example bench_policy -- --json`
//! The last line is a JSON object (`infer_samples_per_s`, `update_samples_per_s` for the
//! reference network; `default_*` for the compact encoder).

use std::time::Instant;

use anyhow::Result;
use candle_core::{DType, Device, Module, Tensor, Var, D};
use candle_nn::{Linear, VarBuilder, VarMap};
use clap::Parser;
use docir_policy::encoder::{Encoder, EncoderConfig, EncoderKind};
use docir_policy::optim::{clip_scale, grad_norm, AdamW, AdamWConfig};

const GROUPS: usize = 3;
const STATE: usize = 26;
const HIDDEN: usize = 512;

#[derive(Parser, Debug)]
#[command(about = "candle actor-critic throughput (reference NatureCNN and default encoder)")]
struct Args {
    /// Print a JSON object as the last line.
    #[arg(long)]
    json: bool,
    /// Only the reference NatureCNN network.
    #[arg(long)]
    reference_only: bool,
    /// Only this encoder (nature_cnn or compact).
    #[arg(long)]
    encoder: Option<String>,
    /// Image size (square).
    #[arg(long, default_value_t = 64)]
    size: usize,
    /// Inference batch.
    #[arg(long, default_value_t = 64)]
    infer_batch: usize,
    /// Update minibatch.
    #[arg(long, default_value_t = 256)]
    train_batch: usize,
    /// Timed repetitions (median reported).
    #[arg(long, default_value_t = 5)]
    reps: usize,
    /// Minimum seconds per repetition.
    #[arg(long, default_value_t = 1.0)]
    min_time: f64,
    /// Untimed warm-up calls.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Also time the pieces of one update (encoder forward, backward, optimiser).
    #[arg(long)]
    profile: bool,
    /// Only time each convolution layer of the encoders, then exit.
    #[arg(long)]
    convs_only: bool,
    /// Run the encoders' convolutions as im2col + gemm instead of the direct kernel (with
    /// --convs-only: time only im2col + gemm).
    #[arg(long)]
    gemm: bool,
    /// Time only inference (`infer`) or only the update (`update`); the other reads 0.
    #[arg(long)]
    only: Option<String>,
    /// With --convs-only: time only the direct kernel.
    #[arg(long)]
    direct: bool,
}

struct Net {
    enc: [Encoder; 2],
    state: Linear,
    trunk: [Linear; 2],
    actor: Linear,
    gripper: Linear,
    critic: Linear,
    log_std: Tensor,
    feat: usize,
}

fn linear(vb: &VarBuilder, name: &str, i: usize, o: usize) -> candle_core::Result<Linear> {
    candle_nn::linear(i, o, vb.pp(name))
}

impl Net {
    fn new(cfg: &EncoderConfig, vm: &VarMap) -> candle_core::Result<Self> {
        let vb = VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu);
        let enc = [
            Encoder::new(cfg, vb.pp("enc_base"))?,
            Encoder::new(cfg, vb.pp("enc_wrist"))?,
        ];
        let feat = cfg.out_dim;
        let latent = 2 * GROUPS * feat + 256;
        Ok(Self {
            enc,
            state: linear(&vb, "state", STATE, 256)?,
            trunk: [
                linear(&vb, "trunk0", latent, HIDDEN)?,
                linear(&vb, "trunk1", HIDDEN, HIDDEN)?,
            ],
            actor: linear(&vb, "actor", HIDDEN, 3)?,
            gripper: linear(&vb, "gripper", HIDDEN, 1)?,
            critic: linear(&vb, "critic", HIDDEN, 1)?,
            log_std: vb.get_with_hints(3, "log_std", candle_nn::Init::Const(-0.5))?,
            feat,
        })
    }

    /// (arm mean [B, 3], gripper logit [B], value [B]) for views `[B·G, C, H, W]`.
    fn forward(
        &self,
        views: [&Tensor; 2],
        state: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
        let b = state.dim(0)?;
        let mut parts = Vec::with_capacity(3);
        // The two views side by side, as `ActorCritic` runs them.
        let (base, wrist) = rayon::join(
            || self.enc[0].forward(views[0]),
            || self.enc[1].forward(views[1]),
        );
        for f in [base?, wrist?] {
            parts.push(f.reshape((b, GROUPS * self.feat))?);
        }
        parts.push(self.state.forward(state)?.relu()?);
        let mut h = Tensor::cat(&parts, 1)?;
        for l in &self.trunk {
            h = l.forward(&h)?.relu()?;
        }
        Ok((
            self.actor.forward(&h)?,
            self.gripper.forward(&h)?.squeeze(1)?,
            self.critic.forward(&h)?.squeeze(1)?,
        ))
    }
}

/// Log-probability `[B]` of arm actions under N(mean, exp(log_std)) plus that of gripper
/// bits (1 close, 0 open) under Bernoulli(sigmoid(logit)); and the entropy `[B]`.
fn logp_entropy(
    mean: &Tensor,
    log_std: &Tensor,
    logit: &Tensor,
    arm: &Tensor,
    grip: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let half_log_2pi = 0.5 * (2.0 * core::f64::consts::PI).ln();
    let std = log_std.exp()?;
    let z = arm.broadcast_sub(mean)?.broadcast_div(&std)?;
    let lp_arm = ((z.sqr()? * -0.5)?.broadcast_sub(log_std)? - half_log_2pi)?.sum(D::Minus1)?;
    // log σ(l) = -softplus(-l); log(1-σ(l)) = -softplus(l); softplus(x) = relu(x) + log1p(e^-|x|)
    let softplus = |x: &Tensor| -> candle_core::Result<Tensor> {
        x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
    };
    let sp_pos = softplus(logit)?;
    let sp_neg = softplus(&logit.neg()?)?;
    let lp_grip = ((grip * &sp_neg)? + ((1.0 - grip)? * &sp_pos)?)?.neg()?;
    let ent_arm = (log_std.sum_all()? + 3.0 * (0.5 + half_log_2pi))?;
    let p = candle_nn::ops::sigmoid(logit)?;
    let ent_grip = ((&p * &sp_neg)? + ((1.0 - &p)? * &sp_pos)?)?;
    Ok(((lp_arm + lp_grip)?, ent_grip.broadcast_add(&ent_arm)?))
}

struct Batch {
    views: [Tensor; 2],
    state: Tensor,
    arm: Tensor,
    grip: Tensor,
    noise: Tensor,
    uniform: Tensor,
    old_logp: Tensor,
    adv: Tensor,
    ret: Tensor,
    old_v: Tensor,
}

fn batch(b: usize, size: usize) -> candle_core::Result<Batch> {
    let dev = &Device::Cpu;
    let img = |_| Tensor::rand(0f32, 1.0, (b * GROUPS, 4, size, size), dev);
    Ok(Batch {
        views: [img(0)?, img(1)?],
        state: Tensor::randn(0f32, 1.0, (b, STATE), dev)?,
        arm: Tensor::randn(0f32, 0.5, (b, 3), dev)?.clamp(-1f32, 1f32)?,
        grip: Tensor::rand(0f32, 1.0, b, dev)?
            .ge(0.5)?
            .to_dtype(DType::F32)?,
        noise: Tensor::randn(0f32, 1.0, (b, 3), dev)?,
        uniform: Tensor::rand(0f32, 1.0, b, dev)?,
        old_logp: (Tensor::randn(0f32, 1.0, b, dev)? - 3.0)?,
        adv: Tensor::randn(0f32, 1.0, b, dev)?,
        ret: Tensor::randn(0f32, 1.0, b, dev)?,
        old_v: Tensor::randn(0f32, 1.0, b, dev)?,
    })
}

fn infer_step(net: &Net, bt: &Batch) -> candle_core::Result<()> {
    let (mean, logit, v) = net.forward([&bt.views[0], &bt.views[1]], &bt.state)?;
    let std = net.log_std.exp()?;
    let arm = mean.broadcast_add(&bt.noise.broadcast_mul(&std)?)?;
    let grip = bt
        .uniform
        .lt(&candle_nn::ops::sigmoid(&logit)?)?
        .to_dtype(DType::F32)?;
    let (lp, _) = logp_entropy(&mean, &net.log_std, &logit, &arm, &grip)?;
    // Pull the results to the host as a rollout does.
    let _ = (
        lp.to_vec1::<f32>()?,
        v.to_vec1::<f32>()?,
        arm.to_vec2::<f32>()?,
    );
    Ok(())
}

fn ppo_loss(net: &Net, bt: &Batch) -> candle_core::Result<Tensor> {
    let (mean, logit, v) = net.forward([&bt.views[0], &bt.views[1]], &bt.state)?;
    let (lp, ent) = logp_entropy(&mean, &net.log_std, &logit, &bt.arm, &bt.grip)?;
    let ratio = (lp - &bt.old_logp)?.exp()?;
    let a = &bt.adv;
    let n = a.dim(0)? as f64;
    let a_mean = a.mean_all()?;
    let a_c = a.broadcast_sub(&a_mean)?;
    let a_std = (a_c.sqr()?.sum_all()? / (n - 1.0))?.sqrt()?;
    let a = a_c.broadcast_div(&(a_std + 1e-8)?)?;
    let pg1 = (a.neg()? * &ratio)?;
    let pg2 = (a.neg()? * ratio.clamp(0.8f32, 1.2f32)?)?;
    let pg = pg1.maximum(&pg2)?.mean_all()?;
    let v_clip = (&bt.old_v + (&v - &bt.old_v)?.clamp(-0.2f32, 0.2f32)?)?;
    let vl1 = (&v - &bt.ret)?.sqr()?;
    let vl2 = (v_clip - &bt.ret)?.sqr()?;
    let vl = (vl1.maximum(&vl2)?.mean_all()? * 0.5)?;
    (pg - (ent.mean_all()? * 0.0)? + (vl * 0.5)?)?.contiguous()
}

fn update_step(net: &Net, opt: &mut AdamW, bt: &Batch) -> candle_core::Result<()> {
    let loss = ppo_loss(net, bt)?;
    let grads = loss.backward()?;
    let norm = grad_norm(&grads, opt.vars())?;
    opt.step(&grads, clip_scale(norm, 0.5))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Median samples/s over `reps` repetitions of at least `min_time` seconds each.
fn timed(
    args: &Args,
    samples: usize,
    mut f: impl FnMut() -> candle_core::Result<()>,
) -> Result<(f64, Vec<f64>)> {
    for _ in 0..args.warmup {
        f()?;
    }
    let mut reps = Vec::new();
    for _ in 0..args.reps.max(1) {
        let t0 = Instant::now();
        let mut n = 0usize;
        loop {
            f()?;
            n += 1;
            let dt = t0.elapsed().as_secs_f64();
            if n >= 2 && dt >= args.min_time {
                reps.push((n * samples) as f64 / dt);
                break;
            }
        }
    }
    Ok((median(reps.clone()), reps))
}

/// Median milliseconds of `f` over `n` calls.
fn ms(n: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::new();
    for _ in 0..n {
        let t0 = Instant::now();
        f()?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(t))
}

/// Per-layer forward and forward+backward times of the encoder's convolutions on `n` images,
/// for the direct channels-last kernel and for im2col + gemm.
fn profile_convs(cfg: &EncoderConfig, n: usize, backends: [bool; 2]) -> Result<()> {
    use docir_policy::conv::direct::{conv2d_nhwc, ActLayout};
    use docir_policy::conv::{conv2d, ConvSpec};
    let dev = &Device::Cpu;
    let (mut c, mut h) = (cfg.in_channels, cfg.height);
    for (i, l) in cfg.kind.layers().iter().enumerate() {
        let x = Tensor::rand(0f32, 1.0, (n, c, h, h), dev)?;
        let xv = Var::from_tensor(&x)?;
        let x_hwc = x.permute((0, 2, 3, 1))?.contiguous()?;
        let xv_hwc = Var::from_tensor(&x_hwc)?;
        let w = Var::from_tensor(
            &(Tensor::randn(0f32, 0.05, (l.out_channels, c, l.kernel, l.kernel), dev)?),
        )?;
        let b = Var::zeros(l.out_channels, DType::F32, dev)?;
        let spec = ConvSpec {
            input_grad: i > 0,
            ..ConvSpec::new(l.stride)
        };
        let oh = (h - l.kernel) / l.stride + 1;
        let gflop = 2.0 * (n * oh * oh * l.out_channels * c * l.kernel * l.kernel) as f64 / 1e9;
        let passes = if i > 0 { 3.0 } else { 2.0 };
        let probe = Tensor::randn(0f32, 1.0, (n, l.out_channels, oh, oh), dev)?;
        let probe_hwc = probe.permute((0, 2, 3, 1))?.contiguous()?;
        let gemm_in = if i > 0 { xv.as_tensor() } else { &x };
        let (direct_in, layout) = if i > 0 {
            (xv_hwc.as_tensor(), ActLayout::Nhwc)
        } else {
            (&x, ActLayout::Nchw)
        };
        let gemm_fwd = || conv2d(gemm_in, &w, Some(&b), spec);
        let direct_fwd = || conv2d_nhwc(direct_in, layout, &w, Some(&b), spec);
        for ((name, fwd, probe), _) in [
            (
                "direct",
                &direct_fwd as &dyn Fn() -> candle_core::Result<Tensor>,
                &probe_hwc,
            ),
            ("gemm", &gemm_fwd, &probe),
        ]
        .into_iter()
        .zip(backends)
        .filter(|(_, on)| *on)
        {
            let f = ms(5, || fwd().map(|_| ()))?;
            let fb = ms(5, || (fwd()? * probe)?.sum_all()?.backward().map(|_| ()))?;
            println!(
                "  conv{i} {c}->{} k{} s{} on {n}x{h}² {name:>6}: fwd {f:.1} ms ({:.0} GFLOP/s), \
                 fwd+bwd {fb:.1} ms ({:.0} GFLOP/s)",
                l.out_channels,
                l.kernel,
                l.stride,
                gflop / f * 1e3,
                passes * gflop / fb * 1e3
            );
        }
        c = l.out_channels;
        h = oh;
    }
    Ok(())
}

struct Row {
    name: &'static str,
    params: usize,
    enc_params: usize,
    mflop_fwd: f64,
    infer: f64,
    infer_reps: Vec<f64>,
    update: f64,
    update_reps: Vec<f64>,
}

fn bench(args: &Args, kind: EncoderKind) -> Result<Row> {
    let cfg = match kind {
        EncoderKind::NatureCnn => EncoderConfig::nature_cnn(4, args.size, args.size),
        EncoderKind::Compact => EncoderConfig {
            height: args.size,
            width: args.size,
            ..EncoderConfig::default()
        },
    };
    let vm = VarMap::new();
    let mut net = Net::new(&cfg, &vm)?;
    for e in &mut net.enc {
        e.set_direct(!args.gemm);
    }
    docir_policy::encoder::reinit(&vm, "", 0)?;
    let mut vars: Vec<(String, Var)> = vm
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("varmap lock"))?
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let latent = 2 * GROUPS * cfg.out_dim + 256;
    let mlp_flop = 2 * (STATE * 256 + latent * HIDDEN + HIDDEN * HIDDEN + HIDDEN * 5);
    let mflop_fwd = (2 * GROUPS * cfg.flops_per_image()? + mlp_flop) as f64 / 1e6;
    let mut opt = AdamW::new(vars.clone(), AdamWConfig::default())?;

    let bi = batch(args.infer_batch, args.size)?;
    let skip = |what: &str| args.only.as_deref().is_some_and(|o| o != what);
    let (infer, infer_reps) = if skip("infer") {
        (0.0, Vec::new())
    } else {
        timed(args, args.infer_batch, || infer_step(&net, &bi))?
    };
    let bu = batch(args.train_batch, args.size)?;
    let (update, update_reps) = if skip("update") {
        (0.0, Vec::new())
    } else {
        timed(args, args.train_batch, || update_step(&net, &mut opt, &bu))?
    };

    if args.profile {
        profile_convs(&cfg, args.train_batch * GROUPS, [!args.gemm, !args.direct])?;
        let x = &bu.views[0];
        let enc_fwd = ms(5, || net.enc[0].forward(x).map(|_| ()))?;
        let fwd = ms(5, || ppo_loss(&net, &bu).map(|_| ()))?;
        let fwd_bwd = ms(5, || ppo_loss(&net, &bu)?.backward().map(|_| ()))?;
        let grads = ppo_loss(&net, &bu)?.backward()?;
        let clip = ms(5, || grad_norm(&grads, &vars).map(|_| ()))?;
        let step = ms(5, || opt.step(&grads, 1.0))?;
        let mut stock = <candle_nn::AdamW as candle_nn::Optimizer>::new(
            vars.iter().map(|(_, v)| v.clone()).collect(),
            candle_nn::ParamsAdamW {
                lr: 3e-4,
                eps: 1e-5,
                weight_decay: 0.0,
                ..Default::default()
            },
        )?;
        let legacy_step = ms(5, || candle_nn::Optimizer::step(&mut stock, &grads))?;
        let xi = &bi.views[0];
        let enc_fwd_infer = ms(5, || net.enc[0].forward(xi).map(|_| ()))?;
        let infer_ms = ms(5, || infer_step(&net, &bi))?;
        let net_fwd_infer = ms(5, || {
            net.forward([&bi.views[0], &bi.views[1]], &bi.state)
                .map(|_| ())
        })?;
        println!(
            "profile {kind:?} (ms): inference step {infer_ms:.1}, its network forward \
             {net_fwd_infer:.1}"
        );
        println!(
            "profile {kind:?} (ms): encoder fwd one view of the minibatch {enc_fwd:.1}, \
             of the inference batch {enc_fwd_infer:.1}; loss fwd {fwd:.1}; fwd+bwd {fwd_bwd:.1}; \
             grad norm {clip:.2}; fused AdamW {step:.2} (candle-nn AdamW {legacy_step:.2})"
        );
    }
    let enc_params = 2 * cfg.param_count()?;
    Ok(Row {
        name: match kind {
            EncoderKind::NatureCnn => "nature_cnn",
            EncoderKind::Compact => "compact",
        },
        params,
        enc_params,
        mflop_fwd,
        infer,
        infer_reps,
        update,
        update_reps,
    })
}

fn main() -> Result<()> {
    // As the trainer does: large tensors stay in the heap.
    docir_policy::tune_allocator();
    let args = Args::parse();
    let kinds: Vec<EncoderKind> = match (&args.encoder, args.reference_only) {
        (_, true) => vec![EncoderKind::NatureCnn],
        (Some(e), _) => match e.as_str() {
            "nature_cnn" | "nature-cnn" => vec![EncoderKind::NatureCnn],
            "compact" => vec![EncoderKind::Compact],
            other => anyhow::bail!("unknown --encoder {other:?} (nature_cnn or compact)"),
        },
        (None, false) => vec![EncoderKind::NatureCnn, EncoderKind::Compact],
    };
    let threads = rayon::current_num_threads();
    println!(
        "candle 0.11.1 CPU, {threads} rayon threads, {}² images, infer batch {}, update minibatch {}",
        args.size, args.infer_batch, args.train_batch
    );
    if args.convs_only {
        for kind in kinds {
            let cfg = match kind {
                EncoderKind::NatureCnn => EncoderConfig::nature_cnn(4, args.size, args.size),
                EncoderKind::Compact => EncoderConfig {
                    height: args.size,
                    width: args.size,
                    ..EncoderConfig::default()
                },
            };
            println!("{kind:?}");
            profile_convs(&cfg, args.train_batch * GROUPS, [!args.gemm, !args.direct])?;
        }
        return Ok(());
    }
    let mut rows = Vec::new();
    for kind in kinds {
        rows.push(bench(&args, kind)?);
    }
    println!(
        "{:<11} {:>9} {:>10} {:>12} {:>12} {:>13} {:>12}",
        "encoder",
        "params",
        "enc params",
        "MFLOP/sample",
        "infer smp/s",
        "update smp/s",
        "update GFLOP/s"
    );
    for r in &rows {
        println!(
            "{:<11} {:>9} {:>10} {:>12.1} {:>12.0} {:>13.0} {:>12.1}",
            r.name,
            r.params,
            r.enc_params,
            r.mflop_fwd,
            r.infer,
            r.update,
            // Update ≈ forward + 2× for the backward (minus the skipped image gradient).
            3.0 * r.mflop_fwd * r.update / 1e3
        );
    }
    if args.json {
        let mut obj = serde_json::Map::new();
        obj.insert("threads".into(), threads.into());
        obj.insert("size".into(), args.size.into());
        obj.insert("infer_batch".into(), args.infer_batch.into());
        obj.insert("train_batch".into(), args.train_batch.into());
        for r in &rows {
            let prefix = if r.name == "nature_cnn" {
                ""
            } else {
                "default_"
            };
            let round = |x: f64| (x * 10.0).round() / 10.0;
            obj.insert(
                format!("{prefix}infer_samples_per_s"),
                round(r.infer).into(),
            );
            obj.insert(
                format!("{prefix}update_samples_per_s"),
                round(r.update).into(),
            );
            let reps = |v: &[f64]| v.iter().map(|&x| round(x)).collect::<Vec<_>>();
            obj.insert(format!("{prefix}infer_reps"), reps(&r.infer_reps).into());
            obj.insert(format!("{prefix}update_reps"), reps(&r.update_reps).into());
            obj.insert(format!("{prefix}params"), r.params.into());
            obj.insert(format!("{prefix}encoder_params"), r.enc_params.into());
            obj.insert(
                format!("{prefix}mflop_per_sample_fwd"),
                round(r.mflop_fwd).into(),
            );
        }
        if let Some(r) = rows.iter().find(|r| r.name != "nature_cnn") {
            obj.insert("default_encoder".into(), r.name.into());
        }
        println!("{}", serde_json::Value::Object(obj));
    }
    Ok(())
}
