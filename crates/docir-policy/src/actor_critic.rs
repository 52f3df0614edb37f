//! The actor-critic: one shared CNN per camera view across its groups, proprioception (and
//! for OCR/Flat a learned target-id embedding) joined to the image features, an MLP trunk
//! identical for every method, and three heads.
//!
//! Action distribution: the arm is a diagonal Gaussian on R³ with a state-independent
//! log-std (ManiSkill's `ppo_rgb`); the env receives the sample **clipped** to [-1, 1]³ and
//! the log-probability is that of the unclipped sample, as in CleanRL and ManiSkill (a tanh
//! squash would need a Jacobian correction and saturates early). The gripper is a Bernoulli
//! on a logit: 1 → close (+1), 0 → open (−1). Stored actions are `[u_x, u_y, u_z, b]` with
//! `u` unclipped and `b ∈ {0, 1}`.

use alloc::string::{String, ToString};
use alloc::vec::Vec;

use candle_core::{DType, Device, Module, Tensor, Var, D};
use candle_nn::{Embedding, Linear, VarBuilder, VarMap};
use docir_sim::env::Action;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::conv::direct::DenseRows;
use crate::encoder::{default_encoder, Encoder, EncoderConfig, EncoderRows};
use crate::limits::{at_most, MAX_CHANNELS, MAX_IMAGE_SIDE, MAX_LAYERS, MAX_PARAMETERS, MAX_WIDTH};
use crate::obs::{CameraView, Method, ObsSpec, ObsTensors};
use crate::{OutputComponent, PolicyError, Result};

/// Dimensions of the arm action (TCP displacement).
pub const ARM_DIM: usize = 3;
/// Values stored per action: the arm's unclipped sample and the gripper bit.
pub const ACTION_DIM: usize = ARM_DIM + 1;

/// Everything needed to rebuild the network; saved beside every checkpoint's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The observation the network reads.
    pub obs: ObsSpec,
    /// The per-view image encoder (one instance per camera, shared across its groups).
    pub encoder: EncoderConfig,
    /// Width of the proprioception (and privileged state) projection, ReLU.
    pub proprio_hidden: usize,
    /// Width of the target-id embedding (OCR and Flat).
    pub id_embed_dim: usize,
    /// Hidden widths of the MLP trunk (ReLU), shared by actor and critic.
    pub hidden: Vec<usize>,
    /// Initial log standard deviation of the arm Gaussian.
    pub log_std_init: f32,
}

impl PolicyConfig {
    /// The default network for `obs`: the default encoder, 256-wide proprioception,
    /// 32-wide id embedding, MLP 512-512, log-std −0.5.
    pub fn new(obs: ObsSpec) -> Self {
        let encoder = default_encoder(obs.channels().max(1), obs.width, obs.height);
        Self {
            obs,
            encoder,
            proprio_hidden: 256,
            id_embed_dim: 32,
            hidden: alloc::vec![512, 512],
            log_std_init: -0.5,
        }
    }

    /// Checks the config.
    ///
    /// # Errors
    /// [`PolicyError::Config`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        self.obs.validate()?;
        self.check_bounds()?;
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(PolicyError::Config(alloc::format!(
                "hidden = {:?} must be non-empty and positive",
                self.hidden
            )));
        }
        if self.proprio_hidden == 0 {
            return Err(PolicyError::Config("proprio_hidden must be > 0".into()));
        }
        if self.obs.views() > 0 {
            self.encoder.feature_maps()?;
            let e = &self.encoder;
            let o = &self.obs;
            if (e.in_channels, e.height, e.width) != (o.channels(), o.height, o.width) {
                return Err(PolicyError::Config(alloc::format!(
                    "encoder input {}x{}x{} but the observation gives {}x{}x{}",
                    e.in_channels,
                    e.height,
                    e.width,
                    o.channels(),
                    o.height,
                    o.width
                )));
            }
        }
        if self.obs.method.uses_target_embedding() && self.id_embed_dim == 0 {
            return Err(PolicyError::Config("id_embed_dim must be > 0".into()));
        }
        if !self.log_std_init.is_finite() {
            return Err(PolicyError::Config("log_std_init must be finite".into()));
        }
        let n = self.num_parameters()?;
        if n > MAX_PARAMETERS {
            return Err(PolicyError::Config(alloc::format!(
                "the config implies {n} parameters, more than the limit of {MAX_PARAMETERS}"
            )));
        }
        Ok(())
    }

    /// Every size field within [`crate::limits`] (the observation spec's are checked by
    /// [`ObsSpec::validate`]).
    fn check_bounds(&self) -> Result<()> {
        at_most("hidden (number of layers)", self.hidden.len(), MAX_LAYERS)?;
        for (i, &h) in self.hidden.iter().enumerate() {
            at_most(&alloc::format!("hidden[{i}]"), h, MAX_WIDTH)?;
        }
        at_most("proprio_hidden", self.proprio_hidden, MAX_WIDTH)?;
        at_most("id_embed_dim", self.id_embed_dim, MAX_WIDTH)?;
        let e = &self.encoder;
        at_most("encoder.in_channels", e.in_channels, MAX_CHANNELS)?;
        at_most("encoder.width", e.width, MAX_IMAGE_SIDE)?;
        at_most("encoder.height", e.height, MAX_IMAGE_SIDE)?;
        at_most("encoder.out_dim", e.out_dim, MAX_WIDTH)?;
        Ok(())
    }

    /// Name and shape of every variable the network has, sorted by name: the keys and
    /// shapes of its checkpoint's weights file. Computed from the config alone (nothing
    /// sized by it is allocated), with checked arithmetic.
    ///
    /// # Errors
    /// [`PolicyError::Config`] when a size is out of [`crate::limits`], the encoder's kernels
    /// do not fit the images or a size overflows.
    pub fn param_shapes(&self) -> Result<Vec<(String, Vec<usize>)>> {
        self.check_bounds()?;
        let overflow = || PolicyError::Config("the config's sizes overflow".to_string());
        let mut shapes = alloc::collections::BTreeMap::new();
        // A layer's `weight` and `bias` (candle_nn::linear: weight [out, in]).
        let mut layer = |name: &str, weight: Vec<usize>, d_out: usize| {
            shapes.insert(alloc::format!("{name}.weight"), weight);
            shapes.insert(alloc::format!("{name}.bias"), alloc::vec![d_out]);
        };
        let spec = &self.obs;
        let mut latent = self.proprio_hidden;
        if spec.views() > 0 {
            let e = &self.encoder;
            let flat = e
                .flat_dim()
                .map_err(|err| PolicyError::Config(err.to_string()))?;
            for cam in &spec.cameras {
                let prefix = alloc::format!("encoder.{}", camera_name(*cam));
                let mut c = e.in_channels;
                for (i, l) in e.kind.layers().iter().enumerate() {
                    layer(
                        &alloc::format!("{prefix}.conv{i}"),
                        alloc::vec![l.out_channels, c, l.kernel, l.kernel],
                        l.out_channels,
                    );
                    c = l.out_channels;
                }
                layer(
                    &alloc::format!("{prefix}.fc"),
                    alloc::vec![e.out_dim, flat],
                    e.out_dim,
                );
            }
            let image = spec
                .views()
                .checked_mul(spec.groups())
                .and_then(|v| v.checked_mul(e.out_dim))
                .ok_or_else(overflow)?;
            latent = latent.checked_add(image).ok_or_else(overflow)?;
        }
        layer(
            "proprio",
            alloc::vec![self.proprio_hidden, spec.proprio_dim],
            self.proprio_hidden,
        );
        if spec.method == Method::State {
            layer(
                "state",
                alloc::vec![self.proprio_hidden, spec.state_dim],
                self.proprio_hidden,
            );
            latent = latent
                .checked_add(self.proprio_hidden)
                .ok_or_else(overflow)?;
        }
        if spec.method.uses_target_embedding() {
            latent = latent.checked_add(self.id_embed_dim).ok_or_else(overflow)?;
        }
        let mut d = latent;
        for (i, &h) in self.hidden.iter().enumerate() {
            layer(&alloc::format!("trunk.{i}"), alloc::vec![h, d], h);
            d = h;
        }
        layer("actor_mean", alloc::vec![ARM_DIM, d], ARM_DIM);
        layer("gripper", alloc::vec![1, d], 1);
        layer("critic", alloc::vec![1, d], 1);
        if spec.method.uses_target_embedding() {
            shapes.insert(
                "id_embed.weight".to_string(),
                alloc::vec![spec.num_objects, self.id_embed_dim],
            );
        }
        shapes.insert("actor_logstd".to_string(), alloc::vec![1, ARM_DIM]);
        Ok(shapes.into_iter().collect())
    }

    /// Number of scalar parameters the config implies, with checked arithmetic.
    ///
    /// # Errors
    /// As [`PolicyConfig::param_shapes`]; [`PolicyError::Config`] when the count overflows.
    pub fn num_parameters(&self) -> Result<usize> {
        let overflow = || PolicyError::Config("the config's parameter count overflows".into());
        self.param_shapes()?
            .iter()
            .try_fold(0usize, |acc, (_, dims)| {
                let n = dims
                    .iter()
                    .try_fold(1usize, |a, &d| a.checked_mul(d))
                    .ok_or_else(overflow)?;
                acc.checked_add(n).ok_or_else(overflow)
            })
    }

    /// Width of the trunk's input.
    pub fn latent_dim(&self) -> usize {
        let spec = &self.obs;
        let mut d = self.proprio_hidden;
        d += spec.views() * spec.groups() * self.encoder.out_dim;
        if spec.method.uses_target_embedding() {
            d += self.id_embed_dim;
        }
        if spec.method == Method::State {
            d += self.proprio_hidden;
        }
        d
    }
}

/// The variable prefix of a camera's encoder (`encoder.<name>.`).
fn camera_name(cam: CameraView) -> &'static str {
    match cam {
        CameraView::Base => "base",
        CameraView::Wrist => "wrist",
    }
}

/// `Err(NonFiniteOutput)` for the first non-finite value of `values` (row-major, `width`
/// per sample), `component` naming it by its column.
fn check_finite(
    values: &[f32],
    width: usize,
    component: impl Fn(usize) -> OutputComponent,
) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(PolicyError::NonFiniteOutput {
            sample: i / width,
            component: component(i % width),
            value: values[i],
        }),
    }
}

/// What [`ActorCritic::action_and_value`] returns, one row per sample.
#[derive(Debug, Clone)]
pub struct ActionAndValue {
    /// `[N, 4]`: unclipped arm sample and gripper bit.
    pub action: Tensor,
    /// `[N]` log-probability of `action`.
    pub logprob: Tensor,
    /// `[N]` entropy of the policy.
    pub entropy: Tensor,
    /// `[N]` value estimate.
    pub value: Tensor,
}

/// The actor-critic network.
pub struct ActorCritic {
    cfg: PolicyConfig,
    varmap: VarMap,
    device: Device,
    encoders: Vec<Encoder>,
    proprio: Linear,
    state: Option<Linear>,
    id_embed: Option<Embedding>,
    trunk: Vec<Linear>,
    actor_mean: Linear,
    gripper: Linear,
    critic: Linear,
    log_std: Tensor,
}

impl core::fmt::Debug for ActorCritic {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ActorCritic")
            .field("cfg", &self.cfg)
            .field("parameters", &self.num_parameters())
            .finish_non_exhaustive()
    }
}

fn softplus(x: &Tensor) -> candle_core::Result<Tensor> {
    // log(1 + e^x) = max(x, 0) + log(1 + e^-|x|), stable for large |x|.
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

impl ActorCritic {
    /// Builds the network on `device` with weights initialised from `seed`: orthogonal
    /// (gain √2; 0.01 for the actor's outputs, 1 for the critic), zero biases, N(0, 1)
    /// embeddings. Every variable is initialised from the seed, so the same seed gives the
    /// same network.
    ///
    /// # Errors
    /// [`PolicyError::Config`] for an invalid config, candle errors.
    pub fn new(cfg: PolicyConfig, device: &Device, seed: u64) -> Result<Self> {
        let net = Self::build(cfg, device)?;
        net.init_weights(seed)?;
        Ok(net)
    }

    /// Builds the network without initialising it deterministically (for loading).
    pub(crate) fn build(cfg: PolicyConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let spec = &cfg.obs;
        let mut encoders = Vec::new();
        for cam in &spec.cameras {
            if spec.views() == 0 {
                break;
            }
            encoders.push(Encoder::new(
                &cfg.encoder,
                vb.pp("encoder").pp(camera_name(*cam)),
            )?);
        }
        let proprio = candle_nn::linear(spec.proprio_dim, cfg.proprio_hidden, vb.pp("proprio"))?;
        let state = if spec.method == Method::State {
            Some(candle_nn::linear(
                spec.state_dim,
                cfg.proprio_hidden,
                vb.pp("state"),
            )?)
        } else {
            None
        };
        let id_embed = if spec.method.uses_target_embedding() {
            Some(candle_nn::embedding(
                spec.num_objects,
                cfg.id_embed_dim,
                vb.pp("id_embed"),
            )?)
        } else {
            None
        };
        let mut trunk = Vec::new();
        let mut d = cfg.latent_dim();
        for (i, &h) in cfg.hidden.iter().enumerate() {
            trunk.push(candle_nn::linear(d, h, vb.pp(alloc::format!("trunk.{i}")))?);
            d = h;
        }
        let actor_mean = candle_nn::linear(d, ARM_DIM, vb.pp("actor_mean"))?;
        let gripper = candle_nn::linear(d, 1, vb.pp("gripper"))?;
        let critic = candle_nn::linear(d, 1, vb.pp("critic"))?;
        let log_std = vb.get_with_hints(
            (1, ARM_DIM),
            "actor_logstd",
            candle_nn::Init::Const(f64::from(cfg.log_std_init)),
        )?;
        Ok(Self {
            cfg,
            varmap,
            device: device.clone(),
            encoders,
            proprio,
            state,
            id_embed,
            trunk,
            actor_mean,
            gripper,
            critic,
            log_std,
        })
    }

    fn init_weights(&self, seed: u64) -> Result<()> {
        use rand::SeedableRng;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let log_std_init = self.cfg.log_std_init;
        // The CNNs keep PyTorch-style Kaiming init (as ManiSkill's NatureCNN), seeded.
        crate::encoder::reinit(&self.varmap, "encoder", seed ^ 0xC0DE)?;
        for (name, var) in self.named_vars() {
            if name.starts_with("encoder.") {
                continue;
            }
            let dims = var.dims().to_vec();
            let t = if name == "actor_logstd" {
                Tensor::full(log_std_init, dims.as_slice(), &self.device)?
            } else if name.starts_with("id_embed") {
                let n: usize = dims.iter().product();
                let v: Vec<f32> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
                Tensor::from_vec(v, dims.as_slice(), &self.device)?
            } else if dims.len() >= 2 {
                let gain = if name.starts_with("actor_mean") || name.starts_with("gripper") {
                    0.01
                } else if name.starts_with("critic") {
                    1.0
                } else {
                    core::f64::consts::SQRT_2
                };
                let rows = dims[0];
                let cols: usize = dims[1..].iter().product();
                let w = orthogonal(rows, cols, gain, &mut rng);
                Tensor::from_vec(w, dims.as_slice(), &self.device)?
            } else if name.ends_with("bias") || name.ends_with("beta") {
                Tensor::zeros(dims.as_slice(), DType::F32, &self.device)?
            } else {
                // Rank-1 scales (normalisation layers) start at one.
                Tensor::ones(dims.as_slice(), DType::F32, &self.device)?
            };
            var.set(&t)?;
        }
        Ok(())
    }

    /// The config.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The variables, sorted by name (the checkpoint keys).
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let data = self
            .varmap
            .data()
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The variable map (for saving and loading).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Number of scalar parameters.
    pub fn num_parameters(&self) -> usize {
        self.named_vars().iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// The trunk's output `[N, hidden]`.
    fn features(&self, obs: &ObsTensors) -> Result<Tensor> {
        let spec = &self.cfg.obs;
        let mut parts = Vec::with_capacity(4);
        if let Some(images) = &obs.images {
            let &[n, v, g, c, h, w] = images.dims() else {
                return Err(PolicyError::ObsMismatch {
                    env: 0,
                    what: alloc::format!("images of shape {:?}, expected rank 6", images.dims()),
                });
            };
            if v != self.encoders.len() || g != spec.groups() || c != spec.channels() {
                return Err(PolicyError::ObsMismatch {
                    env: 0,
                    what: alloc::format!(
                        "images [N, {v}, {g}, {c}, {h}, {w}] but the network expects [N, {}, {}, {}, {}, {}]",
                        self.encoders.len(),
                        spec.groups(),
                        spec.channels(),
                        spec.height,
                        spec.width
                    ),
                });
            }
            // The views side by side: each one's single-threaded steps (conversion, weight
            // packing, the small ops) overlap the other's parallel convolutions.
            let views = self
                .encoders
                .par_iter()
                .enumerate()
                .map(|(i, enc)| -> Result<Tensor> {
                    // Stack the groups into the batch: one shared CNN per view.
                    let f = enc.forward_view(images, i)?;
                    let fd = f.dim(1)?;
                    Ok(f.reshape((n, g * fd))?)
                })
                .collect::<Result<Vec<_>>>()?;
            parts.extend(views);
        }
        parts.push(self.proprio.forward(&obs.proprio)?.relu()?);
        if let Some(lin) = &self.state {
            parts.push(lin.forward(state_of(obs)?)?.relu()?);
        }
        if let Some(emb) = &self.id_embed {
            parts.push(emb.forward(target_of(obs)?)?);
        }
        let mut x = Tensor::cat(&parts, 1)?;
        for lin in &self.trunk {
            x = lin.forward(&x)?.relu()?;
        }
        Ok(x)
    }

    /// The network's current weights for inference whose rows do not depend on the batch
    /// ([`RowsPolicy`]), copied: training afterwards does not change it.
    ///
    /// # Errors
    /// A network on another device than the CPU, a layer without a bias; candle errors.
    pub fn rows_policy(&self) -> Result<RowsPolicy> {
        if !self.device.is_cpu() {
            return Err(PolicyError::Config(
                "the batch-independent forward runs on the CPU only".into(),
            ));
        }
        // A layer's weight `[out × in]` and bias as host vectors.
        let host = |lin: &Linear| -> Result<(Vec<f32>, Vec<f32>)> {
            let b = lin
                .bias()
                .ok_or_else(|| PolicyError::Config("a linear layer has no bias".into()))?;
            Ok((lin.weight().flatten_all()?.to_vec1()?, b.to_vec1()?))
        };
        let dense = |lin: &Linear| -> Result<DenseRows> {
            let (w, b) = host(lin)?;
            Ok(DenseRows::new(&w, &b, b.len(), None)?)
        };
        // The three heads as one layer: arm mean, gripper logit, value.
        let (mut hw, mut hb) = (Vec::new(), Vec::new());
        for lin in [&self.actor_mean, &self.gripper, &self.critic] {
            let (w, b) = host(lin)?;
            hw.extend(w);
            hb.extend(b);
        }
        Ok(RowsPolicy {
            encoders: self
                .encoders
                .iter()
                .map(Encoder::rows)
                .collect::<candle_core::Result<_>>()?,
            proprio: dense(&self.proprio)?,
            state: self.state.as_ref().map(dense).transpose()?,
            id_embed: match &self.id_embed {
                Some(e) => Some(e.embeddings().to_dtype(DType::F32)?.to_vec2()?),
                None => None,
            },
            trunk: self.trunk.iter().map(dense).collect::<Result<_>>()?,
            heads: DenseRows::new(&hw, &hb, hb.len(), None)?,
            log_std: self.log_std.flatten_all()?.to_vec1()?,
        })
    }

    /// The value estimate `[N]`.
    ///
    /// # Errors
    /// Shape mismatches and candle errors.
    pub fn value(&self, obs: &ObsTensors) -> Result<Tensor> {
        let h = self.features(obs)?;
        Ok(self.critic.forward(&h)?.squeeze(1)?)
    }

    /// Arm mean `[N, 3]`, gripper logit `[N]` and value `[N]` in one pass.
    ///
    /// # Errors
    /// Shape mismatches and candle errors.
    pub fn heads(&self, obs: &ObsTensors) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.features(obs)?;
        let mean = self.actor_mean.forward(&h)?;
        let logit = self.gripper.forward(&h)?.squeeze(1)?;
        let value = self.critic.forward(&h)?.squeeze(1)?;
        Ok((mean, logit, value))
    }

    /// Samples actions (`actions = None`, noise from `rng`) or re-scores stored ones, as
    /// CleanRL's `get_action_and_value`.
    ///
    /// # Errors
    /// [`PolicyError::Config`] when neither actions nor an rng are given; shape mismatches.
    pub fn action_and_value(
        &self,
        obs: &ObsTensors,
        actions: Option<&Tensor>,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<ActionAndValue> {
        let (mean, logit, value) = self.heads(obs)?;
        let n = mean.dim(0)?;
        let log_std = self.log_std.broadcast_as((n, ARM_DIM))?;
        let std = log_std.exp()?;
        let action = match actions {
            Some(a) => a.clone(),
            None => {
                let rng = rng.ok_or_else(|| {
                    PolicyError::Config("sampling actions needs an rng".to_string())
                })?;
                let noise: Vec<f32> = (0..n * ARM_DIM)
                    .map(|_| rng.sample(StandardNormal))
                    .collect();
                let noise = Tensor::from_vec(noise, (n, ARM_DIM), &self.device)?;
                let arm = (mean.detach() + (noise * std.detach())?)?;
                // A non-finite sample or logit is a fault, not an action (a NaN logit would
                // otherwise always sample "open"). n × 4 values: cheap beside the forward.
                check_finite(&arm.flatten_all()?.to_vec1::<f32>()?, ARM_DIM, |axis| {
                    OutputComponent::ArmSample { axis }
                })?;
                check_finite(&logit.to_vec1::<f32>()?, 1, |_| {
                    OutputComponent::GripperLogit
                })?;
                let p: Vec<f32> = candle_nn::ops::sigmoid(&logit)?.to_vec1()?;
                let bits: Vec<f32> = p
                    .iter()
                    .map(|&p| if rng.random::<f32>() < p { 1.0 } else { 0.0 })
                    .collect();
                let bits = Tensor::from_vec(bits, (n, 1), &self.device)?;
                Tensor::cat(&[arm, bits], 1)?
            }
        };
        let arm = action.narrow(1, 0, ARM_DIM)?;
        let bit = action.narrow(1, ARM_DIM, 1)?.squeeze(1)?;
        // Gaussian: -((a - mu)^2 / (2 sigma^2)) - log sigma - log sqrt(2 pi), summed.
        let half_ln_2pi = 0.5 * (2.0 * core::f64::consts::PI).ln();
        let z = ((arm - &mean)? / &std)?;
        let lp_arm = ((z.sqr()? * -0.5)? - &log_std)?
            .affine(1.0, -half_ln_2pi)?
            .sum(D::Minus1)?;
        let ent_arm = log_std.affine(1.0, 0.5 + half_ln_2pi)?.sum(D::Minus1)?;
        // Bernoulli on a logit l: log p(b) = b l - softplus(l); H = softplus(l) - l sigmoid(l).
        let sp = softplus(&logit)?;
        let lp_grip = ((&bit * &logit)? - &sp)?;
        let ent_grip = (&sp - (&logit * candle_nn::ops::sigmoid(&logit)?)?)?;
        Ok(ActionAndValue {
            action,
            logprob: (lp_arm + lp_grip)?,
            entropy: (ent_arm + ent_grip)?,
            value,
        })
    }

    /// The deterministic action per sample: the clipped arm mean and the more likely gripper
    /// state (evaluation and deployment mode).
    ///
    /// # Errors
    /// [`PolicyError::NonFiniteOutput`] when any arm mean component or gripper logit is NaN
    /// or ±∞ (checked before clamping: no action is returned for such a batch); shape
    /// mismatches and candle errors.
    pub fn act_deterministic(&self, obs: &ObsTensors) -> Result<Vec<Action>> {
        let (mean, logit, _) = self.heads(obs)?;
        let mean: Vec<f32> = mean.flatten_all()?.to_vec1()?;
        let logit: Vec<f32> = logit.to_vec1()?;
        deterministic_actions(&mean, &logit)
    }

    /// The log-std parameter `[1, 3]` (for logging).
    pub fn log_std(&self) -> &Tensor {
        &self.log_std
    }
}

/// The deterministic action per row from the arm means `[N × 3]` and gripper logits `[N]`:
/// the clipped mean and the more likely gripper state; an error for any non-finite output.
fn deterministic_actions(mean: &[f32], logit: &[f32]) -> Result<Vec<Action>> {
    check_finite(mean, ARM_DIM, |axis| OutputComponent::ArmMean { axis })?;
    check_finite(logit, 1, |_| OutputComponent::GripperLogit)?;
    Ok(mean
        .chunks_exact(ARM_DIM)
        .zip(logit)
        .map(|(m, &l)| to_env_action(&[m[0], m[1], m[2], if l > 0.0 { 1.0 } else { 0.0 }]))
        .collect())
}

/// The privileged state of `obs` (the state method's input).
fn state_of(obs: &ObsTensors) -> Result<&Tensor> {
    obs.state.as_ref().ok_or_else(|| PolicyError::ObsMismatch {
        env: 0,
        what: "the state method needs the privileged state".to_string(),
    })
}

/// The target ids of `obs` (OCR's and Flat's input).
fn target_of(obs: &ObsTensors) -> Result<&Tensor> {
    obs.target.as_ref().ok_or_else(|| PolicyError::ObsMismatch {
        env: 0,
        what: "OCR and Flat need the target id".to_string(),
    })
}

/// An [`ActorCritic`]'s weights for inference in which each row's result is independent of
/// the batch it is in, bit for bit: every product on the direct convolution kernel
/// ([`EncoderRows`], [`DenseRows`]), which sums each output in an order fixed by the layer.
/// The training forward's `gemm` rounds a row differently in batches of other sizes, which is
/// enough to change an evaluation episode's length now and then; with this, an evaluation
/// batches its environments' observations and its episodes still do not depend on how many
/// environments run them. The same actions as [`ActorCritic::act_deterministic`] up to float
/// rounding. CPU only (made by [`ActorCritic::rows_policy`]).
#[derive(Debug)]
pub struct RowsPolicy {
    encoders: Vec<EncoderRows>,
    proprio: DenseRows,
    state: Option<DenseRows>,
    id_embed: Option<Vec<Vec<f32>>>,
    trunk: Vec<DenseRows>,
    heads: DenseRows,
    log_std: Vec<f32>,
}

/// What [`RowsPolicy::action_and_value`] returns, host vectors of one row per sample (as
/// [`ActionAndValue`] without the entropy, which a rollout does not use).
#[derive(Debug, Clone, PartialEq)]
pub struct SampledRows {
    /// `[N × 4]`: unclipped arm sample and gripper bit.
    pub action: Vec<f32>,
    /// `[N]` log-probability of `action`.
    pub logprob: Vec<f32>,
    /// `[N]` value estimate.
    pub value: Vec<f32>,
}

impl RowsPolicy {
    /// The deterministic action of each row of `obs`, as
    /// [`ActorCritic::act_deterministic`].
    ///
    /// # Errors
    /// As [`ActorCritic::act_deterministic`]; observations that are not on the CPU.
    pub fn act_deterministic(&self, obs: &ObsTensors) -> Result<Vec<Action>> {
        let (mean, logit, _) = self.heads(obs)?;
        deterministic_actions(&mean, &logit)
    }

    /// The value estimate of each row, as [`ActorCritic::value`].
    ///
    /// # Errors
    /// As [`RowsPolicy::act_deterministic`].
    pub fn value(&self, obs: &ObsTensors) -> Result<Vec<f32>> {
        Ok(self.heads(obs)?.2)
    }

    /// Samples an action per row and scores it, as [`ActorCritic::action_and_value`] with
    /// an rng: the same draws from `rng` in the same order (arm noise row by row, then one
    /// uniform per gripper bit), so a rollout takes the same random stream either way and
    /// the results differ only by the float rounding of the forward.
    ///
    /// # Errors
    /// [`PolicyError::NonFiniteOutput`] for a non-finite arm sample or gripper logit; as
    /// [`RowsPolicy::act_deterministic`].
    pub fn action_and_value(&self, obs: &ObsTensors, rng: &mut ChaCha8Rng) -> Result<SampledRows> {
        let (mean, logit, value) = self.heads(obs)?;
        let n = logit.len();
        let std: Vec<f32> = self.log_std.iter().map(|l| l.exp()).collect();
        let noise: Vec<f32> = (0..n * ARM_DIM)
            .map(|_| rng.sample(StandardNormal))
            .collect();
        let arm: Vec<f32> = noise
            .iter()
            .zip(&mean)
            .enumerate()
            .map(|(i, (z, m))| m + z * std[i % ARM_DIM])
            .collect();
        check_finite(&arm, ARM_DIM, |axis| OutputComponent::ArmSample { axis })?;
        check_finite(&logit, 1, |_| OutputComponent::GripperLogit)?;
        let bits: Vec<f32> = logit
            .iter()
            .map(|&l| {
                let p = 1.0 / (1.0 + (-l).exp());
                if rng.random::<f32>() < p {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        // The same terms as `ActorCritic::action_and_value`, in f32.
        let half_ln_2pi = (0.5 * (2.0 * core::f64::consts::PI).ln()) as f32;
        let mut action = Vec::with_capacity(n * (ARM_DIM + 1));
        let mut logprob = Vec::with_capacity(n);
        for r in 0..n {
            let row = r * ARM_DIM..(r + 1) * ARM_DIM;
            let mut lp_arm = 0.0f32;
            for (((x, m), s), ls) in arm[row.clone()]
                .iter()
                .zip(&mean[row.clone()])
                .zip(&std)
                .zip(&self.log_std)
            {
                let z = (x - m) / s;
                lp_arm += z * z * -0.5 - ls - half_ln_2pi;
            }
            let l = logit[r];
            let softplus = l.max(0.0) + ((-l.abs()).exp() + 1.0).ln();
            logprob.push(lp_arm + (bits[r] * l - softplus));
            action.extend_from_slice(&arm[row]);
            action.push(bits[r]);
        }
        Ok(SampledRows {
            action,
            logprob,
            value,
        })
    }

    /// Arm means `[N × 3]`, gripper logits `[N]` and values `[N]`, as [`ActorCritic::heads`].
    fn heads(&self, obs: &ObsTensors) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let n = obs.proprio.dim(0)?;
        let mut parts: Vec<(Vec<f32>, usize)> = Vec::with_capacity(4);
        if let Some(images) = &obs.images {
            let groups = images.dims().get(2).copied().unwrap_or(0);
            let views = self
                .encoders
                .par_iter()
                .enumerate()
                .map(|(i, enc)| -> Result<(Vec<f32>, usize)> {
                    Ok((enc.forward_view(images, i)?, groups * enc.out_dim()))
                })
                .collect::<Result<Vec<_>>>()?;
            parts.extend(views);
        }
        let rows_of = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1()?) };
        parts.push((
            self.proprio.forward(&rows_of(&obs.proprio)?, true)?,
            self.proprio.outputs(),
        ));
        if let Some(d) = &self.state {
            parts.push((d.forward(&rows_of(state_of(obs)?)?, true)?, d.outputs()));
        }
        if let Some(table) = &self.id_embed {
            let ids: Vec<u32> = target_of(obs)?.to_vec1()?;
            let mut e = Vec::new();
            for id in ids {
                let row = table
                    .get(id as usize)
                    .ok_or_else(|| PolicyError::ObsMismatch {
                        env: 0,
                        what: alloc::format!(
                            "target id {id} past the {} of the embedding",
                            table.len()
                        ),
                    })?;
                e.extend_from_slice(row);
            }
            parts.push((e, table.first().map_or(0, Vec::len)));
        }
        if let Some((p, w)) = parts.iter().find(|(p, w)| p.len() != n * w) {
            return Err(PolicyError::ObsMismatch {
                env: 0,
                what: alloc::format!("{} features for {n} rows of {w}", p.len()),
            });
        }
        // The parts side by side, row by row (as `Tensor::cat` on dim 1).
        let width: usize = parts.iter().map(|p| p.1).sum();
        let mut x = Vec::with_capacity(n * width);
        for r in 0..n {
            for (p, w) in &parts {
                x.extend_from_slice(&p[r * w..(r + 1) * w]);
            }
        }
        for d in &self.trunk {
            x = d.forward(&x, true)?;
        }
        let out = self.heads.forward(&x, false)?;
        let k = self.heads.outputs();
        let (mut mean, mut logit) = (Vec::with_capacity(n * ARM_DIM), Vec::with_capacity(n));
        let mut value = Vec::with_capacity(n);
        for row in out.chunks_exact(k) {
            mean.extend_from_slice(&row[..ARM_DIM]);
            logit.push(row[ARM_DIM]);
            value.push(row[ARM_DIM + 1]);
        }
        Ok((mean, logit, value))
    }
}

/// A stored action `[u_x, u_y, u_z, b]` → the env's action: arm clipped to [-1, 1], gripper
/// bit 1 → +1 (close), 0 → −1 (open).
pub fn to_env_action(a: &[f32]) -> Action {
    let c = |v: f32| v.clamp(-1.0, 1.0);
    Action {
        delta: [c(a[0]), c(a[1]), c(a[2])],
        gripper: if a[3] > 0.5 { 1.0 } else { -1.0 },
    }
}

/// A `rows × cols` matrix with orthonormal rows or columns (whichever are fewer), times
/// `gain`: Gram–Schmidt on a Gaussian matrix, as `torch.nn.init.orthogonal_` does with QR.
pub fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut ChaCha8Rng) -> Vec<f32> {
    // Orthonormalise k vectors of length m (k <= m), then lay them out as rows or columns.
    let (m, k) = if rows >= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(k);
    while q.len() < k {
        let mut v: Vec<f64> = (0..m).map(|_| rng.sample(StandardNormal)).collect();
        // Modified Gram-Schmidt, twice for numerical orthogonality.
        for _ in 0..2 {
            for u in &q {
                let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
                for (a, b) in v.iter_mut().zip(u) {
                    *a -= d * b;
                }
            }
        }
        let norm = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        if norm > 1e-8 {
            v.iter_mut().for_each(|a| *a /= norm);
            q.push(v);
        }
    }
    let mut out = alloc::vec![0f32; rows * cols];
    for (j, u) in q.iter().enumerate() {
        for (i, &x) in u.iter().enumerate() {
            let (r, c) = if rows >= cols { (i, j) } else { (j, i) };
            out[r * cols + c] = (x * gain) as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// `n` random observations for `spec`: sparse images (as masked views are), proprio and
    /// state in [-1, 1], target ids.
    fn random_obs(spec: &ObsSpec, n: usize, seed: u64) -> crate::obs::ObsBatch {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut b = crate::obs::ObsBatch::zeros(spec, n);
        for v in &mut b.images {
            if rng.random::<f32>() < 0.3 {
                *v = rng.random();
            }
        }
        for v in b.proprio.iter_mut().chain(&mut b.state) {
            *v = rng.random::<f32>() * 2.0 - 1.0;
        }
        for v in &mut b.target {
            *v = rng.random_range(0..spec.num_objects as u32);
        }
        b
    }

    #[test]
    fn batched_deterministic_actions_are_each_rows_own_bit_for_bit() {
        let dev = &Device::Cpu;
        for method in [Method::Docir, Method::Ocr, Method::Flat, Method::State] {
            let mut spec = ObsSpec::new(method, 64, 64, 5);
            spec.state_dim = 29;
            let net = ActorCritic::new(PolicyConfig::new(spec.clone()), dev, 3).unwrap();
            let n = 9;
            let all = random_obs(&spec, n, 1);
            let fast = net.rows_policy().unwrap();
            let act = |rows: &[usize]| {
                let x = all.gather(rows).to_tensors(&spec, dev).unwrap();
                fast.act_deterministic(&x).unwrap()
            };
            let bits = |a: &Action| (a.delta.map(f32::to_bits), a.gripper.to_bits());
            let alone: Vec<Action> = (0..n).map(|r| act(&[r])[0]).collect();
            for rows in [
                alloc::vec![3, 4],
                (0..n).collect(),
                alloc::vec![8, 0, 7, 7, 2, 5],
            ] {
                for (a, &r) in act(&rows).iter().zip(&rows) {
                    assert_eq!(bits(a), bits(&alone[r]), "{method:?}, row {r} in {rows:?}");
                }
            }
            // The actions of the per-layer path (gemm), up to rounding.
            let x = all.to_tensors(&spec, dev).unwrap();
            for (a, b) in net.act_deterministic(&x).unwrap().iter().zip(&alone) {
                assert_eq!(a.gripper, b.gripper, "{method:?}");
                for (u, v) in a.delta.iter().zip(&b.delta) {
                    assert!((u - v).abs() < 1e-6, "{method:?}: {u} vs {v}");
                }
            }
        }
    }

    #[test]
    fn sampled_rows_draw_and_score_as_the_network() {
        let dev = &Device::Cpu;
        for method in [Method::Docir, Method::Ocr, Method::Flat, Method::State] {
            let mut spec = ObsSpec::new(method, 64, 64, 5);
            spec.state_dim = 29;
            let mut cfg = PolicyConfig::new(spec.clone());
            // A log-std away from the initial one, so a missing term shows.
            cfg.log_std_init = 0.3;
            let net = ActorCritic::new(cfg, dev, 5).unwrap();
            let x = random_obs(&spec, 7, 2).to_tensors(&spec, dev).unwrap();
            let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(9), ChaCha8Rng::seed_from_u64(9));
            let want = net.action_and_value(&x, None, Some(&mut r1)).unwrap();
            let got = net
                .rows_policy()
                .unwrap()
                .action_and_value(&x, &mut r2)
                .unwrap();
            // The same random stream consumed: the next draws agree.
            assert_eq!(r1.random::<u64>(), r2.random::<u64>(), "{method:?}");
            let close = |a: &[f32], b: &[f32], what: &str| {
                assert_eq!(a.len(), b.len(), "{method:?} {what}");
                for (u, v) in a.iter().zip(b) {
                    assert!((u - v).abs() < 1e-5, "{method:?} {what}: {u} vs {v}");
                }
            };
            let action: Vec<f32> = want.action.flatten_all().unwrap().to_vec1().unwrap();
            close(&got.action, &action, "action");
            close(
                &got.logprob,
                &want.logprob.to_vec1::<f32>().unwrap(),
                "logprob",
            );
            close(&got.value, &want.value.to_vec1::<f32>().unwrap(), "value");
            // Re-scoring the sampled actions gives the same log-probabilities.
            let a = Tensor::from_vec(got.action.clone(), (7, ARM_DIM + 1), dev).unwrap();
            let again = net.action_and_value(&x, Some(&a), None).unwrap();
            close(
                &got.logprob,
                &again.logprob.to_vec1::<f32>().unwrap(),
                "re-scored",
            );
        }
    }

    #[test]
    fn orthogonal_rows_or_columns_are_orthonormal() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (r, c) in [(5, 3), (3, 5), (4, 4)] {
            let w = orthogonal(r, c, 2.0, &mut rng);
            let k = r.min(c);
            for a in 0..k {
                for b in 0..k {
                    let dot: f64 = if r >= c {
                        (0..r)
                            .map(|i| f64::from(w[i * c + a]) * f64::from(w[i * c + b]))
                            .sum()
                    } else {
                        (0..c)
                            .map(|i| f64::from(w[a * c + i]) * f64::from(w[b * c + i]))
                            .sum()
                    };
                    let want = if a == b { 4.0 } else { 0.0 };
                    assert!((dot - want).abs() < 1e-4, "{r}x{c} ({a},{b}) {dot}");
                }
            }
        }
    }

    /// A small State-method network (no images: fast) and a batch of `n` zero observations.
    fn state_net(n: usize) -> (ActorCritic, ObsTensors) {
        let mut spec = ObsSpec::new(Method::State, 8, 8, 2);
        spec.state_dim = 5;
        let mut cfg = PolicyConfig::new(spec.clone());
        cfg.hidden = alloc::vec![16, 16];
        cfg.proprio_hidden = 8;
        let net = ActorCritic::new(cfg, &Device::Cpu, 1).unwrap();
        let x = crate::obs::ObsBatch::zeros(&spec, n)
            .to_tensors(&spec, &Device::Cpu)
            .unwrap();
        (net, x)
    }

    /// Overwrites the variable `name` of `net` with `values`.
    fn poison(net: &ActorCritic, name: &str, values: &[f32]) {
        let (_, var) = net
            .named_vars()
            .into_iter()
            .find(|(n, _)| n == name)
            .unwrap();
        let t = Tensor::from_slice(values, var.dims(), &Device::Cpu).unwrap();
        var.set(&t).unwrap();
    }

    #[test]
    fn non_finite_gripper_logit_is_an_error_not_open() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let (net, x) = state_net(3);
            assert_eq!(net.act_deterministic(&x).unwrap().len(), 3);
            poison(&net, "gripper.bias", &[bad]);
            let err = net.act_deterministic(&x).unwrap_err();
            match err {
                PolicyError::NonFiniteOutput {
                    sample: 0,
                    component: OutputComponent::GripperLogit,
                    value,
                } => assert!(
                    value.is_nan() == bad.is_nan() && !value.is_finite(),
                    "{value}"
                ),
                other => panic!("{bad}: expected NonFiniteOutput, got {other:?}"),
            }
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let err = net.action_and_value(&x, None, Some(&mut rng)).unwrap_err();
            assert!(
                matches!(
                    err,
                    PolicyError::NonFiniteOutput {
                        sample: 0,
                        component: OutputComponent::GripperLogit,
                        ..
                    }
                ),
                "{bad}: {err:?}"
            );
        }
    }

    #[test]
    fn non_finite_arm_output_is_an_error_not_a_clamped_step() {
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let (net, x) = state_net(2);
            poison(&net, "actor_mean.bias", &[0.0, bad, 0.0]);
            let err = net.act_deterministic(&x).unwrap_err();
            assert!(
                matches!(
                    err,
                    PolicyError::NonFiniteOutput {
                        sample: 0,
                        component: OutputComponent::ArmMean { axis: 1 },
                        ..
                    }
                ),
                "{bad}: {err:?}"
            );
            assert!(err.to_string().contains("arm mean y"), "{err}");
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let err = net.action_and_value(&x, None, Some(&mut rng)).unwrap_err();
            assert!(
                matches!(
                    err,
                    PolicyError::NonFiniteOutput {
                        sample: 0,
                        component: OutputComponent::ArmSample { axis: 1 },
                        ..
                    }
                ),
                "{bad}: {err:?}"
            );
            // Re-scoring stored actions (the PPO update) is not an acting path: unchanged.
            let a = Tensor::zeros((2, ACTION_DIM), DType::F32, &Device::Cpu).unwrap();
            assert!(net.action_and_value(&x, Some(&a), None).is_ok());
        }
    }

    #[test]
    fn finite_outputs_are_still_clamped() {
        let (net, x) = state_net(2);
        poison(&net, "actor_mean.bias", &[1e30, -5.0, 0.25]);
        poison(&net, "gripper.bias", &[1e30]);
        for a in net.act_deterministic(&x).unwrap() {
            assert_eq!(a.delta[0], 1.0);
            assert_eq!(a.delta[1], -1.0);
            assert!((a.delta[2] - 0.25).abs() < 0.1, "{:?}", a.delta);
            assert_eq!(a.gripper, 1.0);
        }
    }

    #[test]
    fn param_shapes_match_the_built_network() {
        for method in Method::ALL {
            let mut spec = ObsSpec::new(method, 32, 32, 3);
            spec.state_dim = 7;
            let cfg = PolicyConfig::new(spec);
            let net = ActorCritic::new(cfg.clone(), &Device::Cpu, 0).unwrap();
            let built: Vec<(String, Vec<usize>)> = net
                .named_vars()
                .into_iter()
                .map(|(n, v)| (n, v.dims().to_vec()))
                .collect();
            assert_eq!(cfg.param_shapes().unwrap(), built, "{method}");
            assert_eq!(
                cfg.num_parameters().unwrap(),
                net.num_parameters(),
                "{method}"
            );
        }
    }

    #[test]
    fn oversized_configs_are_config_errors() {
        let base = PolicyConfig::new(ObsSpec::new(Method::Docir, 64, 64, 3));
        base.validate().unwrap();
        let check = |cfg: &PolicyConfig, needle: &str| {
            let t = std::time::Instant::now();
            let err = cfg.validate().unwrap_err();
            assert!(matches!(err, PolicyError::Config(_)), "{err:?}");
            assert!(err.to_string().contains(needle), "{needle}: {err}");
            // And building fails the same way, before allocating.
            let err = ActorCritic::new(cfg.clone(), &Device::Cpu, 0).unwrap_err();
            assert!(matches!(err, PolicyError::Config(_)), "{err:?}");
            assert!(t.elapsed().as_secs() < 5);
        };
        let mut c = base.clone();
        c.hidden[0] = 1 << 40;
        check(&c, "hidden[0] = 1099511627776");
        let mut c = base.clone();
        c.obs.width = 1 << 20;
        c.encoder.width = 1 << 20;
        check(&c, "obs.width = 1048576");
        let mut c = base.clone();
        c.encoder.in_channels = 1 << 30;
        check(&c, "encoder.in_channels = 1073741824");
        let mut c = base.clone();
        c.obs.cameras = alloc::vec![CameraView::Base; 100];
        check(&c, "views");
        let mut c = base.clone();
        c.proprio_hidden = usize::MAX;
        check(&c, "proprio_hidden");
        // Each width within bounds, the total not.
        let mut c = base.clone();
        c.hidden = alloc::vec![MAX_WIDTH; 3];
        check(&c, "parameters");
        // Images within bounds but an encoder too large in total.
        let mut c = base;
        c.obs.width = MAX_IMAGE_SIDE;
        c.obs.height = MAX_IMAGE_SIDE;
        c.encoder.width = MAX_IMAGE_SIDE;
        c.encoder.height = MAX_IMAGE_SIDE;
        c.encoder.out_dim = 4096;
        check(&c, "parameters");
    }

    #[test]
    fn env_action_clips_and_maps_the_gripper_bit() {
        let a = to_env_action(&[2.0, -3.0, 0.5, 1.0]);
        assert_eq!(a.delta, [1.0, -1.0, 0.5]);
        assert_eq!(a.gripper, 1.0);
        assert_eq!(to_env_action(&[0.0, 0.0, 0.0, 0.0]).gripper, -1.0);
    }
}
