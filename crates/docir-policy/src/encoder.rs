//! Per-view image encoders: ManiSkill's NatureCNN (the paper's reference) and a compact CNN
//! that is several times cheaper on a CPU (the default).
//!
//! An [`Encoder`] maps `[N, C, H, W]` f32 images in [0, 1] to `[N, out_dim]` features:
//! a stack of ReLU convolutions ([`crate::conv::conv2d`], fast on CPU), flatten, a linear
//! layer and a ReLU. Parameter names under its `VarBuilder` prefix are checkpoint keys and stay
//! fixed: `conv0.weight`, `conv0.bias`, `conv1.*`, `conv2.*`, `fc.weight`, `fc.bias`.

use candle_core::{bail, DType, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder, VarMap};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::conv::direct::{conv2d_nhwc, conv_stack_images, conv_stack_nhwc, ActLayout, DenseRows};
use crate::conv::{out_size, Conv2d, ConvSpec};

/// Which convolution stack an [`Encoder`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderKind {
    /// ManiSkill `ppo_rgb` NatureCNN: 8×8/4 → 32, 4×4/2 → 64, 3×3/1 → 64 (the paper's encoder).
    NatureCnn,
    /// 4×4/4 → 16 (a learned patchify: every pixel is seen once), 3×3/2 → 32, 3×3/1 → 32.
    /// About 5× fewer FLOPs than NatureCNN at 64², with a finer first feature map (16² vs 15²).
    Compact,
}

/// One convolution layer of an encoder: output channels, square kernel, stride.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerSpec {
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
}

impl EncoderKind {
    /// The convolution layers, in order.
    pub fn layers(self) -> &'static [LayerSpec] {
        const fn l(out_channels: usize, kernel: usize, stride: usize) -> LayerSpec {
            LayerSpec {
                out_channels,
                kernel,
                stride,
            }
        }
        const NATURE: [LayerSpec; 3] = [l(32, 8, 4), l(64, 4, 2), l(64, 3, 1)];
        const COMPACT: [LayerSpec; 3] = [l(16, 4, 4), l(32, 3, 2), l(32, 3, 1)];
        match self {
            EncoderKind::NatureCnn => &NATURE,
            EncoderKind::Compact => &COMPACT,
        }
    }
}

/// Serialisable description of an [`Encoder`] (part of a checkpoint's config).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Convolution stack.
    pub kind: EncoderKind,
    /// Input channels (4 for DOCIR groups: masked RGB + mask; 3 for raw RGB).
    pub in_channels: usize,
    /// Input height in pixels.
    pub height: usize,
    /// Input width in pixels.
    pub width: usize,
    /// Feature size after the final linear layer.
    pub out_dim: usize,
}

impl Default for EncoderConfig {
    /// The compact encoder on DOCIR groups at 64², 128 features.
    fn default() -> Self {
        Self {
            kind: EncoderKind::Compact,
            in_channels: 4,
            height: 64,
            width: 64,
            out_dim: 128,
        }
    }
}

impl EncoderConfig {
    /// ManiSkill's NatureCNN (256 features) on `in_channels` × `height` × `width` images.
    pub fn nature_cnn(in_channels: usize, height: usize, width: usize) -> Self {
        Self {
            kind: EncoderKind::NatureCnn,
            in_channels,
            height,
            width,
            out_dim: 256,
        }
    }

    /// `(channels, height, width)` after each convolution; an error names the layer whose
    /// kernel does not fit.
    pub fn feature_maps(&self) -> Result<Vec<(usize, usize, usize)>> {
        if self.in_channels == 0 || self.out_dim == 0 {
            bail!(
                "encoder config: in_channels ({}) and out_dim ({}) must be positive",
                self.in_channels,
                self.out_dim
            );
        }
        let (mut h, mut w) = (self.height, self.width);
        let mut maps = Vec::new();
        for (i, l) in self.kind.layers().iter().enumerate() {
            match (
                out_size(h, l.kernel, l.stride, 0),
                out_size(w, l.kernel, l.stride, 0),
            ) {
                (Some(oh), Some(ow)) => {
                    h = oh;
                    w = ow;
                }
                _ => bail!(
                    "encoder config: {:?} layer conv{i} ({}×{} kernel) does not fit its {h}×{w} \
                     input (images {}×{})",
                    self.kind,
                    l.kernel,
                    l.kernel,
                    self.height,
                    self.width
                ),
            }
            maps.push((l.out_channels, h, w));
        }
        Ok(maps)
    }

    /// Length of the flattened last feature map (the input of `fc`).
    pub fn flat_dim(&self) -> Result<usize> {
        let maps = self.feature_maps()?;
        Ok(maps.last().map_or(0, |(c, h, w)| c * h * w))
    }

    /// Number of parameters (weights and biases).
    pub fn param_count(&self) -> Result<usize> {
        let mut c = self.in_channels;
        let mut n = 0;
        for l in self.kind.layers() {
            n += l.out_channels * (c * l.kernel * l.kernel + 1);
            c = l.out_channels;
        }
        Ok(n + self.out_dim * (self.flat_dim()? + 1))
    }

    /// Multiply-adds × 2 of one image's forward pass.
    pub fn flops_per_image(&self) -> Result<usize> {
        let maps = self.feature_maps()?;
        let mut c = self.in_channels;
        let mut f = 0;
        for (l, (oc, h, w)) in self.kind.layers().iter().zip(&maps) {
            f += 2 * h * w * oc * c * l.kernel * l.kernel;
            c = *oc;
        }
        Ok(f + 2 * self.flat_dim()? * self.out_dim)
    }
}

/// The default encoder for `in_channels` × `height` × `width` group images: the compact CNN
/// (128 features) where its kernels fit, NatureCNN otherwise... and for images too small
/// for either, the compact one still (its config check then names the layer that does not
/// fit).
pub fn default_encoder(in_channels: usize, width: usize, height: usize) -> EncoderConfig {
    let compact = EncoderConfig {
        kind: EncoderKind::Compact,
        in_channels,
        height,
        width,
        out_dim: 128,
    };
    if compact.feature_maps().is_ok() {
        return compact;
    }
    let nature = EncoderConfig::nature_cnn(in_channels, height, width);
    if nature.feature_maps().is_ok() {
        nature
    } else {
        compact
    }
}

/// Kaiming-normal initialisation (gain √2, fan-in) used for the convolutions and `fc`.
pub fn kaiming_init(fan_in: usize) -> Init {
    Init::Randn {
        mean: 0.0,
        stdev: (2.0 / fan_in.max(1) as f64).sqrt(),
    }
}

/// A per-view CNN encoder. See the module docs for its layers and parameter names.
#[derive(Clone, Debug)]
pub struct Encoder {
    cfg: EncoderConfig,
    convs: Vec<Conv2d>,
    fc: Linear,
    direct: bool,
}

impl Encoder {
    /// Builds the encoder, creating or loading its parameters through `vb` (Kaiming-normal
    /// weights and zero biases when created; see [`reinit`] for a seeded initialisation).
    pub fn new(cfg: &EncoderConfig, vb: VarBuilder) -> Result<Self> {
        let flat = cfg.flat_dim()?;
        let mut c = cfg.in_channels;
        let mut convs = Vec::new();
        for (i, l) in cfg.kind.layers().iter().enumerate() {
            let vbl = vb.pp(format!("conv{i}"));
            let fan_in = c * l.kernel * l.kernel;
            let weight = vbl.get_with_hints(
                (l.out_channels, c, l.kernel, l.kernel),
                "weight",
                kaiming_init(fan_in),
            )?;
            let bias = vbl.get_with_hints(l.out_channels, "bias", Init::Const(0.0))?;
            convs.push(Conv2d {
                weight,
                bias: Some(bias),
                spec: ConvSpec {
                    stride: l.stride,
                    padding: 0,
                    relu: true,
                    // The first layer's input is the image.
                    input_grad: i > 0,
                },
            });
            c = l.out_channels;
        }
        let vbf = vb.pp("fc");
        let w = vbf.get_with_hints((cfg.out_dim, flat), "weight", kaiming_init(flat))?;
        let b = vbf.get_with_hints(cfg.out_dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            cfg: cfg.clone(),
            convs,
            fc: Linear::new(w, Some(b)),
            direct: true,
        })
    }

    /// The configuration this encoder was built from.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// Feature size of the output.
    pub fn out_dim(&self) -> usize {
        self.cfg.out_dim
    }
}

impl Encoder {
    /// Chooses the CPU convolution: `true` (the default) the direct channels-last kernel
    /// ([`crate::conv::direct::conv2d_nhwc`]), `false` im2col + gemm ([`crate::conv::conv2d`]).
    /// Both give the same result up to rounding; off the CPU candle's own conv runs either way.
    pub fn set_direct(&mut self, on: bool) {
        self.direct = on;
    }

    /// The forward through the direct kernel, channels-last between the layers.
    fn forward_direct(&self, xs: &Tensor) -> Result<Tensor> {
        // Channels-last between the layers (the direct kernel's natural output), as one op.
        let x = match self.stack_layers() {
            Some(layers) => conv_stack_nhwc(xs, &layers)?,
            None => {
                let mut x = xs.clone();
                let mut layout = ActLayout::Nchw;
                for conv in &self.convs {
                    x = conv2d_nhwc(&x, layout, &conv.weight, conv.bias.as_ref(), conv.spec)?;
                    layout = ActLayout::Nhwc;
                }
                x
            }
        };
        self.head(&x)
    }

    /// The convolutions as `(weight, bias, spec)` for the stacked op (`None` if one has no
    /// bias).
    fn stack_layers(&self) -> Option<Vec<(&Tensor, &Tensor, ConvSpec)>> {
        self.convs
            .iter()
            .map(|c| c.bias.as_ref().map(|b| (&c.weight, b, c.spec)))
            .collect()
    }

    /// This encoder's current weights for [`EncoderRows`] (copied: training them later
    /// does not change it). Errors for an encoder whose convolutions have no bias.
    pub fn rows(&self) -> Result<EncoderRows> {
        let Some(layers) = self.stack_layers() else {
            bail!("encoder: the batch-independent forward needs every convolution's bias");
        };
        let layers = layers
            .into_iter()
            .map(|(w, b, spec)| Ok((w.copy()?, b.copy()?, spec)))
            .collect::<Result<Vec<_>>>()?;
        let (c, h, w) = self
            .cfg
            .feature_maps()?
            .last()
            .copied()
            .unwrap_or((0, 0, 0));
        // The last map is channels-last, (h, w, c); fc was trained on (c, h, w).
        let order: Vec<usize> = (0..h * w * c)
            .map(|i| {
                let (hw, ci) = (i / c, i % c);
                (ci * h + hw / w) * w + hw % w
            })
            .collect();
        let out = self.fc.weight().dim(0)?;
        let fw: Vec<f32> = self.fc.weight().flatten_all()?.to_vec1()?;
        let fb: Vec<f32> = match self.fc.bias() {
            Some(b) => b.to_vec1()?,
            None => vec![0.0; out],
        };
        Ok(EncoderRows {
            layers,
            fc: DenseRows::new(&fw, &fb, out, Some(&order))?,
        })
    }

    /// `fc` + ReLU on the last channels-last map `[N, H, W, C]`: `fc` (and every checkpoint)
    /// reads it in (c, h, w) order.
    fn head(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        let x = x.permute((0, 3, 1, 2))?.reshape((n, ()))?;
        self.fc.forward(&x)?.relu()
    }
}

impl Encoder {
    /// The features `[N·groups, out_dim]` of view `view` of `u8 [N, views, groups, C, H, W]`
    /// images (0–255): as [`Module::forward`] on [`crate::obs::view_images_f32`]'s images,
    /// bit for bit, with the conversion inside the first convolution on the CPU.
    ///
    /// # Errors
    /// Images of another shape than configured, and candle errors.
    pub fn forward_view(&self, images: &Tensor, view: usize) -> Result<Tensor> {
        let dims = images.dims();
        let cfg = &self.cfg;
        if dims.len() != 6 || dims[3..] != [cfg.in_channels, cfg.height, cfg.width] {
            bail!(
                "encoder: got images {dims:?}, configured for [N, views, groups, {}, {}, {}]",
                cfg.in_channels,
                cfg.height,
                cfg.width
            );
        }
        match self.stack_layers() {
            Some(layers) if self.direct && images.device().is_cpu() => {
                self.head(&conv_stack_images(images, view, &layers)?)
            }
            _ => {
                let x = crate::obs::view_images_f32(images, view)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
                self.forward(&x)
            }
        }
    }
}

impl Module for Encoder {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (n, c, h, w) = xs.dims4()?;
        let cfg = &self.cfg;
        if (c, h, w) != (cfg.in_channels, cfg.height, cfg.width) {
            bail!(
                "encoder: got images {c}×{h}×{w}, configured for {}×{}×{}",
                cfg.in_channels,
                cfg.height,
                cfg.width
            );
        }
        if self.direct && xs.device().is_cpu() && xs.dtype() == DType::F32 {
            return self.forward_direct(xs);
        }
        let mut x = xs.clone();
        for conv in &self.convs {
            x = conv.forward(&x)?;
        }
        self.fc.forward(&x.reshape((n, ()))?)?.relu()
    }
}

/// An [`Encoder`]'s weights for inference whose rows do not depend on the batch: the
/// convolutions' direct kernel and `fc` as a [`DenseRows`] reading the last map
/// channels-last, so an image's features are the same bit for bit in a batch of any size
/// (as [`Encoder::forward_view`]'s up to rounding). CPU only.
#[derive(Debug)]
pub struct EncoderRows {
    layers: Vec<(Tensor, Tensor, ConvSpec)>,
    fc: DenseRows,
}

impl EncoderRows {
    /// The features `[N·groups × out_dim]` (flat, row-major) of view `view` of `u8 [N,
    /// views, groups, C, H, W]` images.
    ///
    /// # Errors
    /// Images of another shape than the encoder's, and candle errors.
    pub fn forward_view(&self, images: &Tensor, view: usize) -> Result<Vec<f32>> {
        let layers: Vec<(&Tensor, &Tensor, ConvSpec)> =
            self.layers.iter().map(|(w, b, s)| (w, b, *s)).collect();
        let x = conv_stack_images(images, view, &layers)?;
        let x: Vec<f32> = x.flatten_all()?.to_vec1()?;
        self.fc.forward(&x, true)
    }

    /// Features per image.
    pub fn out_dim(&self) -> usize {
        self.fc.outputs()
    }
}

/// Overwrites every `*.weight` under `prefix` in `varmap` with seeded Kaiming-normal values
/// (std √(2 / fan-in)) and every `*.bias` with zeros, so initialisation is reproducible
/// (candle's CPU random generator cannot be seeded). `prefix` is the encoder's `VarBuilder`
/// prefix, e.g. `"enc_base"`; the empty prefix matches every variable.
pub fn reinit(varmap: &VarMap, prefix: &str, seed: u64) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| {
        candle_core::Error::Msg("encoder reinit: the VarMap lock is poisoned".into())
    })?;
    let mut names: Vec<&String> = data
        .keys()
        .filter(|k| prefix.is_empty() || k.starts_with(&format!("{prefix}.")))
        .collect();
    // HashMap order varies between runs; sort so the seed gives the same values.
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n = var.elem_count();
        let values = if name.ends_with(".bias") {
            vec![0f32; n]
        } else if name.ends_with(".weight") {
            let fan_in: usize = dims.iter().skip(1).product();
            let std = (2.0 / fan_in.max(1) as f32).sqrt();
            let normal = Normal::new(0.0f32, std)
                .map_err(|e| candle_core::Error::Msg(format!("encoder reinit {name}: {e}")))?;
            (0..n).map(|_| normal.sample(&mut rng)).collect()
        } else {
            continue;
        };
        let t = Tensor::from_vec(values, dims, var.device())?.to_dtype(var.dtype())?;
        var.set(&t)?;
    }
    Ok(())
}

/// Convenience for tests and benchmarks: an encoder with fresh f32 parameters in `varmap`.
pub fn new_in(
    cfg: &EncoderConfig,
    varmap: &VarMap,
    prefix: &str,
    device: &candle_core::Device,
) -> Result<Encoder> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, device);
    Encoder::new(cfg, if prefix.is_empty() { vb } else { vb.pp(prefix) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn shapes_and_counts_of_both_kinds() {
        let nat = EncoderConfig::nature_cnn(4, 64, 64);
        assert_eq!(
            nat.feature_maps().unwrap(),
            vec![(32, 15, 15), (64, 6, 6), (64, 4, 4)]
        );
        assert_eq!(nat.flat_dim().unwrap(), 1024);
        let cmp = EncoderConfig::default();
        assert_eq!(
            cmp.feature_maps().unwrap(),
            vec![(16, 16, 16), (32, 7, 7), (32, 5, 5)]
        );
        assert!(cmp.flops_per_image().unwrap() * 4 < nat.flops_per_image().unwrap());
        let vm = VarMap::new();
        let enc = new_in(&nat, &vm, "enc", &Device::Cpu).unwrap();
        let n_vars: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
        assert_eq!(n_vars, nat.param_count().unwrap());
        let x = Tensor::rand(0f32, 1.0, (3, 4, 64, 64), &Device::Cpu).unwrap();
        assert_eq!(enc.forward(&x).unwrap().dims(), [3, 256]);
        let mut keys: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                "enc.conv0.bias",
                "enc.conv0.weight",
                "enc.conv1.bias",
                "enc.conv1.weight",
                "enc.conv2.bias",
                "enc.conv2.weight",
                "enc.fc.bias",
                "enc.fc.weight"
            ]
        );
    }

    #[test]
    fn rejects_wrong_images_and_tiny_configs() {
        let vm = VarMap::new();
        let enc = new_in(&EncoderConfig::default(), &vm, "", &Device::Cpu).unwrap();
        let x = Tensor::zeros((1, 3, 64, 64), DType::F32, &Device::Cpu).unwrap();
        assert!(enc.forward(&x).is_err());
        let tiny = EncoderConfig {
            height: 8,
            width: 8,
            ..EncoderConfig::default()
        };
        let err = tiny.feature_maps().unwrap_err().to_string();
        assert!(err.contains("conv1"), "{err}");
    }

    #[test]
    fn reinit_is_seeded_and_gradients_reach_every_parameter() {
        let cfg = EncoderConfig {
            height: 32,
            width: 32,
            ..EncoderConfig::default()
        };
        let values = |seed| {
            let vm = VarMap::new();
            let enc = new_in(&cfg, &vm, "e", &Device::Cpu).unwrap();
            reinit(&vm, "e", seed).unwrap();
            let x = Tensor::rand(0f32, 1.0, (2, 4, 32, 32), &Device::Cpu).unwrap();
            let y = enc.forward(&x).unwrap();
            let grads = y.sum_all().unwrap().backward().unwrap();
            for v in vm.all_vars() {
                assert!(grads.get(&v).is_some(), "no gradient for a parameter");
            }
            let w = vm.data().lock().unwrap()["e.conv0.weight"].clone();
            w.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        assert_eq!(values(3), values(3));
        assert_ne!(values(3), values(4));
    }

    #[test]
    fn direct_kernel_and_gemm_agree() {
        let cfg = EncoderConfig::nature_cnn(4, 44, 44);
        let vm = VarMap::new();
        let mut enc = new_in(&cfg, &vm, "e", &Device::Cpu).unwrap();
        reinit(&vm, "e", 5).unwrap();
        let x = Tensor::rand(0f32, 1.0, (7, 4, 44, 44), &Device::Cpu).unwrap();
        let run = |enc: &Encoder| {
            let y = enc.forward(&x).unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let w = vm.data().lock().unwrap()["e.conv1.weight"].clone();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (flat(&y), flat(g.get(&w).unwrap()))
        };
        let close = |a: &[f32], b: &[f32]| {
            let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
            a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-4 * scale)
        };
        let direct = run(&enc);
        enc.set_direct(false);
        let gemm = run(&enc);
        assert!(close(&direct.0, &gemm.0), "features differ");
        assert!(close(&direct.1, &gemm.1), "conv1 weight gradients differ");
    }

    #[test]
    fn config_round_trips_through_toml() {
        let cfg = EncoderConfig::nature_cnn(3, 128, 96);
        let s = toml::to_string(&cfg).unwrap();
        assert!(s.contains("nature_cnn"), "{s}");
        assert_eq!(toml::from_str::<EncoderConfig>(&s).unwrap(), cfg);
    }
}
