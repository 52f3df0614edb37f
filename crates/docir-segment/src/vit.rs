//! A DINOv2-layout vision transformer written for this crate (candle-transformers' `dinov2`
//! cannot batch, resizes the position embedding nearest-neighbour and swaps H and W for
//! non-square inputs). Tensor names are those of the original DINOv2 checkpoints.

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use candle_core::{DType, IndexOp, Tensor, D};

use crate::config::VitConfig;
use crate::error::{Result, SegmentError};
use crate::fused;
use crate::interp;

/// A name → tensor table in canonical (original DINOv2) names.
pub type TensorMap = HashMap<String, Tensor>;

pub(crate) fn take(map: &TensorMap, name: &str, shape: &[usize]) -> Result<Tensor> {
    let t = map.get(name).ok_or_else(|| {
        SegmentError::InvalidConfig(format!("tensor `{name}` is missing from the parameters"))
    })?;
    if t.dims() != shape {
        return Err(SegmentError::InvalidConfig(format!(
            "tensor `{name}` has shape {:?}, expected {shape:?}",
            t.dims()
        )));
    }
    Ok(t.clone())
}

/// A fully connected layer on the last dimension; weight `(out, in)` as in PyTorch.
#[derive(Debug, Clone)]
pub(crate) struct Lin {
    w: Tensor,
    b: Option<Tensor>,
}

impl Lin {
    pub(crate) fn new(map: &TensorMap, prefix: &str, inp: usize, out: usize) -> Result<Self> {
        Ok(Self {
            w: take(map, &format!("{prefix}.weight"), &[out, inp])?,
            b: Some(take(map, &format!("{prefix}.bias"), &[out])?),
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true)
    }

    /// With `fused`, a layer with a bias that needs a gradient is [`fused::LinearTrain`] (f32
    /// CPU tensors: one node of the graph), else candle's product and broadcast.
    pub(crate) fn forward_with(&self, x: &Tensor, fused: bool) -> Result<Tensor> {
        if let Some(b) = &self.b {
            let needs_grad = x.track_op() || self.w.track_op() || b.track_op();
            if fused && needs_grad && cpu_f32(&[x, &self.w, b]) {
                return Ok(x.contiguous()?.apply_op3(
                    &self.w.contiguous()?,
                    b,
                    fused::LinearTrain,
                )?);
            }
        }
        let dims = x.dims().to_vec();
        let inp = dims[dims.len() - 1];
        let lead = x.elem_count() / inp.max(1);
        let y = x.reshape((lead, inp))?.matmul(&self.w.t()?)?;
        let y = match &self.b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out_dims = dims;
        let n = out_dims.len();
        out_dims[n - 1] = self.w.dim(0)?;
        Ok(y.reshape(out_dims)?)
    }
}

/// LayerNorm that takes candle's fused kernel when no gradient is needed (that kernel has no
/// backward) and the differentiable formula otherwise.
#[derive(Debug, Clone)]
pub(crate) struct Norm {
    w: Tensor,
    b: Tensor,
    eps: f32,
}

impl Norm {
    pub(crate) fn new(map: &TensorMap, prefix: &str, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            w: take(map, &format!("{prefix}.weight"), &[dim])?,
            b: take(map, &format!("{prefix}.bias"), &[dim])?,
            eps: eps as f32,
        })
    }

    /// With `fused`, a gradient goes through [`fused::LayerNormTrain`] (one pass each way)
    /// for f32 CPU tensors, else through candle's formula.
    pub(crate) fn forward(&self, x: &Tensor, fused: bool) -> Result<Tensor> {
        let needs_grad = x.track_op() || self.w.track_op() || self.b.track_op();
        Ok(if needs_grad {
            if fused && cpu_f32(&[x, &self.w, &self.b]) {
                x.contiguous()?.apply_op3(
                    &self.w,
                    &self.b,
                    fused::LayerNormTrain { eps: self.eps },
                )?
            } else {
                candle_nn::ops::layer_norm_slow(x, &self.w, &self.b, self.eps)?
            }
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.w, &self.b, self.eps)?
        })
    }
}

/// Whether every tensor is f32 on the CPU (what the fused ops take).
fn cpu_f32(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

fn softmax_last(x: &Tensor) -> Result<Tensor> {
    Ok(if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)?
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)?
    })
}

#[derive(Debug, Clone)]
struct Block {
    norm1: Norm,
    qkv: Lin,
    proj: Lin,
    ls1: Tensor,
    norm2: Norm,
    fc1: Lin,
    fc2: Lin,
    ls2: Tensor,
    heads: usize,
    /// qkv, proj, fc1 and fc2 weights transposed (`[in × out]`, contiguous) for
    /// [`fused`], made at the first fused forward: the tensors are constants there, as
    /// variables always take candle's ops. `None` if they could not be made.
    weights_t: OnceLock<Option<[Tensor; 4]>>,
    /// The same four weights packed in bf16 for AMX ([`crate::amx`]), made at the first
    /// forward that asks for bf16 products; `None` if they could not be made.
    weights_bf16: OnceLock<Option<[crate::amx::PackedBf16; 4]>>,
    /// The same four weights in f32 panels for the AVX2 kernel ([`crate::panels`]), made at
    /// the first fused forward on a CPU that takes it; `None` if they could not be made.
    weights_panels: OnceLock<Option<[crate::panels::PackedF32; 4]>>,
    /// The 14 parameters as one 1-D tensor whose slices they are ([`Vit::set_flat_block_params`]):
    /// the training op takes it as is, where otherwise it concatenates them every call.
    flat: Option<Tensor>,
}

/// Block `i`'s 14 parameter names in the order of [`fused::block_param_lens`] (and of
/// [`Vit::set_flat_block_params`]).
pub(crate) fn block_param_names(i: usize) -> [String; 14] {
    [
        "norm1.weight",
        "norm1.bias",
        "attn.qkv.weight",
        "attn.qkv.bias",
        "attn.proj.weight",
        "attn.proj.bias",
        "ls1.gamma",
        "norm2.weight",
        "norm2.bias",
        "mlp.fc1.weight",
        "mlp.fc1.bias",
        "mlp.fc2.weight",
        "mlp.fc2.bias",
        "ls2.gamma",
    ]
    .map(|n| format!("blocks.{i}.{n}"))
}

/// Replaces block `i`'s 14 parameters in `map` by contiguous slices of one new variable
/// holding their values (in the order of [`Vit::set_flat_block_params`]) and returns it: train
/// that variable, and give it to [`Vit::set_flat_block_params`] (or
/// [`crate::Segmenter::set_flat_block_params`]) of a model built from `map`. `finetune` does
/// this for every trained block.
///
/// # Errors
/// [`SegmentError::InvalidConfig`] naming a missing parameter; tensor errors.
pub fn flatten_block_params(map: &mut TensorMap, i: usize) -> Result<candle_core::Var> {
    let names = block_param_names(i);
    let parts = names
        .iter()
        .map(|n| {
            map.get(n)
                .ok_or_else(|| SegmentError::InvalidConfig(format!("{n} missing")))
                .and_then(|t| Ok(t.detach().flatten_all()?))
        })
        .collect::<Result<Vec<_>>>()?;
    let flat = candle_core::Var::from_tensor(&Tensor::cat(&parts, 0)?)?;
    let mut off = 0;
    for (n, part) in names.iter().zip(&parts) {
        let len = part.elem_count();
        let shape = map[n].shape().clone();
        let view = flat.as_tensor().narrow(0, off, len)?.reshape(shape)?;
        map.insert(n.clone(), view);
        off += len;
    }
    Ok(flat)
}

impl Block {
    fn new(map: &TensorMap, i: usize, cfg: &VitConfig) -> Result<Self> {
        let p = format!("blocks.{i}");
        let d = cfg.embed_dim;
        let h = cfg.mlp_hidden();
        Ok(Self {
            norm1: Norm::new(map, &format!("{p}.norm1"), d, cfg.layer_norm_eps)?,
            qkv: Lin::new(map, &format!("{p}.attn.qkv"), d, 3 * d)?,
            proj: Lin::new(map, &format!("{p}.attn.proj"), d, d)?,
            ls1: take(map, &format!("{p}.ls1.gamma"), &[d])?,
            norm2: Norm::new(map, &format!("{p}.norm2"), d, cfg.layer_norm_eps)?,
            fc1: Lin::new(map, &format!("{p}.mlp.fc1"), d, h)?,
            fc2: Lin::new(map, &format!("{p}.mlp.fc2"), h, d)?,
            ls2: take(map, &format!("{p}.ls2.gamma"), &[d])?,
            heads: cfg.num_heads,
            weights_t: OnceLock::new(),
            weights_bf16: OnceLock::new(),
            weights_panels: OnceLock::new(),
            flat: None,
        })
    }

    fn attention(&self, x: &Tensor, fused: bool) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = self.qkv.forward_with(x, fused)?;
        if fused && qkv.track_op() && cpu_f32(&[&qkv]) {
            let y = qkv
                .contiguous()?
                .apply_op1(fused::AttentionTrain::new(self.heads))?;
            return self.proj.forward_with(&y, fused);
        }
        let qkv = qkv
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let scale = 1.0 / (hd as f64).sqrt();
        let q = (qkv.i(0)?.contiguous()? * scale)?;
        let k = qkv.i(1)?.contiguous()?;
        let v = qkv.i(2)?.contiguous()?;
        let att = softmax_last(&q.matmul(&k.t()?)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward_with(&y, fused)
    }

    fn forward(&self, x: &Tensor, fused: bool, prec: Precision, block_op: bool) -> Result<Tensor> {
        if fused {
            if let Some(y) = self.forward_fused(x, prec.bf16)? {
                return Ok(y);
            }
            if block_op {
                if let Some(y) = self.forward_train_op(x, prec.bf16_training)? {
                    return Ok(y);
                }
            }
        }
        let a = self.attention(&self.norm1.forward(x, fused)?, fused)?;
        let x = scaled_residual(x, &a, &self.ls1, fused)?;
        let m = self.fc2.forward_with(
            &gelu_erf(
                &self
                    .fc1
                    .forward_with(&self.norm2.forward(&x, fused)?, fused)?,
                fused,
            )?,
            fused,
        )?;
        scaled_residual(&x, &m, &self.ls2, fused)
    }

    /// The block's 14 parameters in the order of [`fused::block_param_lens`]; `None` if a
    /// layer has no bias.
    fn params(&self) -> Option<[&Tensor; 14]> {
        Some([
            &self.norm1.w,
            &self.norm1.b,
            &self.qkv.w,
            self.qkv.b.as_ref()?,
            &self.proj.w,
            self.proj.b.as_ref()?,
            &self.ls1,
            &self.norm2.w,
            &self.norm2.b,
            &self.fc1.w,
            self.fc1.b.as_ref()?,
            &self.fc2.w,
            self.fc2.b.as_ref()?,
            &self.ls2,
        ])
    }

    /// The block as one differentiable node ([`fused::BlockTrain`]) when a gradient is needed
    /// and the input and every parameter are f32 on the CPU (all biases present, one layer
    /// norm epsilon); `None` otherwise. With `bf16` its four products and their gradients run
    /// in bf16 with f32 sums where the CPU can.
    fn forward_train_op(&self, x: &Tensor, bf16: bool) -> Result<Option<Tensor>> {
        let Some(params) = self.params() else {
            return Ok(None);
        };
        let mut all = params.to_vec();
        all.push(x);
        if !all.iter().any(|t| t.track_op())
            || !cpu_f32(&all)
            || self.norm1.eps != self.norm2.eps
            || x.rank() != 3
        {
            return Ok(None);
        }
        let hidden = self.fc1.w.dim(0)?;
        let flat = match &self.flat {
            Some(f) => f.clone(),
            None => Tensor::cat(
                &params
                    .iter()
                    .map(|t| t.flatten_all())
                    .collect::<candle_core::Result<Vec<_>>>()?,
                0,
            )?,
        };
        let op = fused::BlockTrain::new(self.heads, hidden, self.norm1.eps, bf16);
        Ok(Some(x.contiguous()?.apply_op2(&flat, op)?))
    }

    /// The whole block in [`fused::block_forward`] when the input and every parameter are
    /// contiguous f32 on the CPU and no gradient is needed; `None` otherwise.
    /// With `bf16` (and AMX [`crate::amx::available`]) the four products run in bf16.
    /// qkv, proj, fc1 and fc2's weights (PyTorch's `[out × in]`), each through `pack(w, in,
    /// out)`; `None` if one cannot be read or packed.
    fn pack_weights<T>(&self, pack: impl Fn(&[f32], usize, usize) -> Option<T>) -> Option<[T; 4]> {
        let one = |l: &Lin| {
            let (out, inp) = l.w.dims2().ok()?;
            let w = l.w.flatten_all().ok()?.to_vec1::<f32>().ok()?;
            pack(&w, inp, out)
        };
        Some([
            one(&self.qkv)?,
            one(&self.proj)?,
            one(&self.fc1)?,
            one(&self.fc2)?,
        ])
    }

    fn forward_fused(&self, x: &Tensor, bf16: bool) -> Result<Option<Tensor>> {
        let Some(params) = self.params() else {
            return Ok(None);
        };
        let (b, n, c) = x.dims3()?;
        // x, then the parameters: `s[1..]` below follows `fused::block_param_lens`.
        let mut tensors = [x; 15];
        tensors[1..].copy_from_slice(&params);
        if tensors
            .iter()
            .any(|t| t.track_op() || !t.device().is_cpu() || t.dtype() != DType::F32)
        {
            return Ok(None);
        }
        let wt = self
            .weights_t
            .get_or_init(|| {
                let t = |w: &Tensor| w.t().and_then(|t| t.contiguous()).ok();
                Some([
                    t(&self.qkv.w)?,
                    t(&self.proj.w)?,
                    t(&self.fc1.w)?,
                    t(&self.fc2.w)?,
                ])
            })
            .as_ref();
        if let Some(wt) = wt {
            for (i, w) in [3, 5, 10, 12].into_iter().zip(wt) {
                tensors[i] = w;
            }
        }
        let transposed = wt.is_some();
        let packed = if bf16 && crate::amx::available() {
            self.weights_bf16
                .get_or_init(|| {
                    // PyTorch's `[out × in]`: element (input i, output j) at `j · in + i`.
                    self.pack_weights(|w, inp, out| {
                        crate::amx::PackedBf16::pack(w, inp, out, 1, inp)
                    })
                })
                .as_ref()
        } else {
            None
        };
        let panels = if packed.is_none() && transposed && crate::panels::available() {
            self.weights_panels
                .get_or_init(|| self.pack_weights(crate::panels::PackedF32::pack))
                .as_ref()
        } else {
            None
        };
        let weight = |i: usize, w| match panels {
            Some(p) => fused::Weight::Panels(&p[i], w),
            None if transposed => fused::Weight::Transposed(w),
            None => fused::Weight::Torch(w),
        };
        let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
        let Some(s) = fused::cpu_f32_slices(&guards) else {
            return Ok(None);
        };
        let p = fused::BlockParams {
            norm1_w: s[1],
            norm1_b: s[2],
            qkv_w: packed.map_or(weight(0, s[3]), |p| fused::Weight::Bf16(&p[0])),
            qkv_b: s[4],
            proj_w: packed.map_or(weight(1, s[5]), |p| fused::Weight::Bf16(&p[1])),
            proj_b: s[6],
            ls1: s[7],
            norm2_w: s[8],
            norm2_b: s[9],
            fc1_w: packed.map_or(weight(2, s[10]), |p| fused::Weight::Bf16(&p[2])),
            fc1_b: s[11],
            fc2_w: packed.map_or(weight(3, s[12]), |p| fused::Weight::Bf16(&p[3])),
            fc2_b: s[13],
            ls2: s[14],
            eps: self.norm1.eps,
            heads: self.heads,
            attn_bf16: packed.is_some(),
        };
        if self.norm2.eps != self.norm1.eps {
            return Ok(None);
        }
        let out = fused::block_forward(s[0], b, n, c, &p)?;
        drop(guards);
        Ok(Some(Tensor::from_vec(out, (b, n, c), x.device())?))
    }
}

/// `x + a · ls` (layer scale, residual): [`fused::ScaledResidualTrain`] with `fused` when a
/// gradient is needed (f32 CPU tensors), candle's broadcast otherwise.
fn scaled_residual(x: &Tensor, a: &Tensor, ls: &Tensor, fused: bool) -> Result<Tensor> {
    let needs_grad = x.track_op() || a.track_op() || ls.track_op();
    Ok(if fused && needs_grad && cpu_f32(&[x, a, ls]) {
        x.contiguous()?
            .apply_op3(&a.contiguous()?, ls, fused::ScaledResidualTrain)?
    } else {
        (x + a.broadcast_mul(ls)?)?
    })
}

/// The erf GELU: with `fast`, for f32 CPU tensors, [`fused::GeluErf`] (one vectorised pass)
/// or, when a gradient is needed, [`fused::GeluErfTrain`]; candle's `gelu_erf` otherwise.
fn gelu_erf(x: &Tensor, fast: bool) -> Result<Tensor> {
    Ok(if fast && cpu_f32(&[x]) {
        if x.track_op() {
            x.contiguous()?.apply_op1(fused::GeluErfTrain)?
        } else {
            x.contiguous()?.apply_op1_no_bwd(&fused::GeluErf)?
        }
    } else {
        x.gelu_erf()?
    })
}

/// The DINOv2 vision transformer: patch embedding, class token, interpolated position
/// embedding, pre-norm blocks with layer scale, final LayerNorm.
#[derive(Debug)]
pub struct Vit {
    cfg: VitConfig,
    patch_w: Tensor,
    patch_b: Tensor,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: Norm,
    pos_cache: Mutex<Vec<((usize, usize), Tensor)>>,
    fused: bool,
    prec: Precision,
    block_op: bool,
}

/// Where the blocks' products may run in bf16 (see [`Vit::set_bf16_products`] and
/// [`Vit::set_bf16_training`]).
#[derive(Clone, Copy, Debug, Default)]
struct Precision {
    /// Inference (no gradient).
    bf16: bool,
    /// Trained blocks, forward and backward.
    bf16_training: bool,
}

impl Vit {
    /// Builds the model from tensors in canonical names (see [`crate::weights`]). Nothing says
    /// where the tensors come from, so an `interpolate_offset` left `None` is 0.1; [`Vit::load`]
    /// follows a file's naming instead.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] for a bad configuration or a missing or mis-shaped
    /// tensor (named).
    pub fn new(cfg: &VitConfig, map: &TensorMap) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.embed_dim;
        let p = cfg.patch_size;
        let m = cfg.pos_grid;
        let blocks = (0..cfg.depth)
            .map(|i| Block::new(map, i, cfg))
            .collect::<Result<Vec<_>>>()?;
        let norm = Norm::new(map, "norm", d, cfg.layer_norm_eps)?;
        let mut cfg = cfg.clone();
        cfg.interpolate_offset = Some(cfg.effective_interpolate_offset());
        Ok(Self {
            cfg,
            patch_w: take(map, "patch_embed.proj.weight", &[d, 3, p, p])?,
            patch_b: take(map, "patch_embed.proj.bias", &[d])?,
            cls_token: take(map, "cls_token", &[1, 1, d])?,
            pos_embed: take(map, "pos_embed", &[1, 1 + m * m, d])?,
            blocks,
            norm,
            pos_cache: Mutex::new(Vec::new()),
            fused: true,
            prec: Precision::default(),
            block_op: true,
        })
    }

    /// Reads a DINOv2 weight file (any [`crate::NamingScheme`]) and builds the model; an
    /// `interpolate_offset` left `None` follows the file's naming (see
    /// [`VitConfig::interpolate_offset`]), and [`Vit::config`] shows the value used.
    ///
    /// # Errors
    /// As [`crate::weights::read_backbone`] and [`Vit::new`].
    pub fn load(
        cfg: &VitConfig,
        path: impl AsRef<std::path::Path>,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let file = crate::weights::read_backbone(path, cfg, dev)?;
        Self::new(&file.config_for(cfg), &file.params)
    }

    /// Whether inference on the CPU takes the fused kernels of [`crate::vit`] (layer norm,
    /// attention, GELU; the default) or candle's own ops, which are always used on other
    /// devices and whenever a gradient is needed. For comparisons and benchmarks: both give
    /// the same outputs to float precision.
    #[must_use]
    pub fn with_fused_kernels(mut self, on: bool) -> Self {
        self.fused = on;
        self
    }

    /// Whether a block whose parameters or input need a gradient runs, with the fused
    /// kernels, as one node of candle's graph (the default) or as a node per layer: the same
    /// values bit for bit; for comparisons and benchmarks.
    #[must_use]
    pub fn with_block_training_op(mut self, on: bool) -> Self {
        self.block_op = on;
        self
    }

    /// Whether the fused CPU path runs the blocks' four products (qkv, proj, fc1, fc2) and
    /// the attention in bf16 (f32 sums) where the CPU can: on Intel AMX tiles, or with
    /// AVX-512 BF16 dot products (AMD Zen 4 and later, Intel Cooper Lake). Off by default:
    /// inputs rounded to bf16 move the outputs by about 1e-2 relative, so the reference tests
    /// stay f32; a segmenter's ids are rarely affected (`bench_vit --bf16` measures the
    /// agreement). Without either ([`Vit::bf16_available`]) this changes nothing.
    pub fn set_bf16_products(&mut self, on: bool) {
        self.prec.bf16 = on;
    }

    /// Whether trained blocks (whose parameters need a gradient) run their four products,
    /// forward and backward, in bf16 with f32 sums where the CPU can ([`Vit::bf16_available`]):
    /// mixed-precision fine-tuning, as PyTorch's `torch.autocast("cpu", torch.bfloat16)` runs
    /// its linear layers. The parameters, their gradients, the layer norms, softmax and GELU
    /// stay f32; the products' inputs are rounded to bf16 (8 bits of mantissa), so gradients
    /// differ from f32's by about 1e-2 relative. Off by default (the reference tests and the
    /// checkpoints' bit-for-bit determinism are f32); the attention's per-head products stay f32.
    pub fn set_bf16_training(&mut self, on: bool) {
        self.prec.bf16_training = on;
    }

    /// Tells block `i` that its 14 parameters are contiguous slices of `flat`, a 1-D tensor
    /// (typically a training variable), in the order norm1 weight and bias, qkv weight and
    /// bias, proj weight and bias, ls1, norm2 weight and bias, fc1 weight and bias, fc2 weight
    /// and bias, ls2. Its training op then takes `flat` as its input: no concatenation per
    /// step, and candle's backprop adds the block's parameter gradient once, onto `flat`,
    /// instead of through a node per parameter (3 passes over the 1.8 M values of a ViT-S
    /// block, with a zeroed buffer each). Gradients and updates are the same bits.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] when `i` is not a block, a parameter is missing, or a
    /// parameter is not the slice of `flat`'s storage it should be (checked by storage and
    /// offset, not by value).
    pub fn set_flat_block_params(&mut self, i: usize, flat: &Tensor) -> Result<()> {
        let bad = |what: String| SegmentError::InvalidConfig(format!("block {i}: {what}"));
        let block = self
            .blocks
            .get_mut(i)
            .ok_or_else(|| bad("no such block".into()))?;
        let params = block
            .params()
            .ok_or_else(|| bad("a layer has no bias".into()))?;
        let (c, hidden) = (block.norm1.w.elem_count(), block.fc1.w.dim(0)?);
        let lens = fused::block_param_lens(c, hidden);
        if flat.rank() != 1 || flat.elem_count() != lens.iter().sum::<usize>() {
            return Err(bad(format!(
                "flat parameters of shape {:?}, want [{}]",
                flat.dims(),
                lens.iter().sum::<usize>()
            )));
        }
        let at = |t: &Tensor| {
            let (s, l) = t.storage_and_layout();
            (
                &*s as *const candle_core::Storage as usize,
                l.start_offset(),
                l.is_contiguous(),
            )
        };
        let (base, start, _) = at(flat);
        let mut off = start;
        for (k, (t, len)) in params.iter().zip(lens).enumerate() {
            let (p, o, contiguous) = at(t);
            if p != base || o != off || !contiguous || t.elem_count() != len {
                return Err(bad(format!(
                    "parameter {k} is not flat[{}..{}]",
                    off - start,
                    off - start + len
                )));
            }
            off += len;
        }
        block.flat = Some(flat.clone());
        Ok(())
    }

    /// Whether this CPU and OS run the bf16 products (AMX tiles or AVX-512 BF16).
    pub fn bf16_available() -> bool {
        crate::amx::available()
    }

    /// The bf16 kernel this CPU runs: `"amx"`, `"avx512_bf16"`, or `None` (f32 only).
    pub fn bf16_kernel() -> Option<&'static str> {
        crate::amx::kernel_name()
    }

    /// The configuration.
    pub fn config(&self) -> &VitConfig {
        &self.cfg
    }

    /// Position embedding for a `rows × cols` patch grid, `(1, 1 + rows·cols, D)`.
    ///
    /// Bicubic as in DINOv2 (`align_corners=False`, scale `(n + offset) / M`), rows along the
    /// image height and columns along its width.
    ///
    /// # Errors
    /// Tensor errors only.
    pub fn interpolate_pos_embed(&self, rows: usize, cols: usize) -> Result<Tensor> {
        let m = self.cfg.pos_grid;
        if (rows, cols) == (m, m) {
            return Ok(self.pos_embed.clone());
        }
        let cacheable = !self.pos_embed.track_op();
        if cacheable {
            if let Ok(cache) = self.pos_cache.lock() {
                if let Some((_, t)) = cache.iter().find(|(k, _)| *k == (rows, cols)) {
                    return Ok(t.clone());
                }
            }
        }
        let d = self.cfg.embed_dim;
        let dev = self.pos_embed.device();
        let off = self.cfg.effective_interpolate_offset();
        let rm = interp::matrix(
            interp::bicubic_weights(rows, m, m as f64 / (rows as f64 + off)),
            rows,
            m,
            dev,
        )?;
        let cm = interp::matrix(
            interp::bicubic_weights(cols, m, m as f64 / (cols as f64 + off)),
            cols,
            m,
            dev,
        )?;
        let cls = self.pos_embed.i((.., ..1, ..))?;
        let grid = self.pos_embed.i((0, 1.., ..))?.reshape((m, m * d))?;
        let t = rm.matmul(&grid)?.reshape((rows, m, d))?;
        let t = cm.broadcast_matmul(&t)?.reshape((1, rows * cols, d))?;
        let out = Tensor::cat(&[&cls, &t], 1)?;
        if cacheable {
            if let Ok(mut cache) = self.pos_cache.lock() {
                cache.push(((rows, cols), out.clone()));
            }
        }
        Ok(out)
    }

    /// Tokens `(B, 1 + rows·cols, D)` of a normalised image batch `(B, 3, H, W)`, before the
    /// blocks. `H` and `W` must be multiples of the patch size.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] if the size is not a multiple of the patch size.
    pub fn embed(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let p = self.cfg.patch_size;
        if c != 3 || h % p != 0 || w % p != 0 || h == 0 || w == 0 {
            return Err(SegmentError::InvalidConfig(format!(
                "input {c}x{h}x{w} (CxHxW) must have 3 channels and H, W multiples of the patch size {p}"
            )));
        }
        let (gh, gw) = (h / p, w / p);
        let d = self.cfg.embed_dim;
        // A stride-p convolution is a matrix product over non-overlapping patches.
        let patches = x
            .reshape((b, 3, gh, p, gw, p))?
            .permute([0, 2, 4, 1, 3, 5])?
            .reshape((b * gh * gw, 3 * p * p))?;
        let tok = patches
            .matmul(&self.patch_w.reshape((d, 3 * p * p))?.t()?)?
            .broadcast_add(&self.patch_b)?
            .reshape((b, gh * gw, d))?;
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let tok = Tensor::cat(&[&cls, &tok], 1)?;
        Ok(tok.broadcast_add(&self.interpolate_pos_embed(gh, gw)?)?)
    }

    /// Runs blocks `from..to` on `tokens`, returning the output and the outputs of the blocks
    /// listed in `take` (in the order of `take`; blocks outside the range are skipped).
    ///
    /// # Errors
    /// Tensor errors only.
    pub fn run_blocks(
        &self,
        tokens: &Tensor,
        from: usize,
        to: usize,
        take: &[usize],
    ) -> Result<(Tensor, Vec<(usize, Tensor)>)> {
        let mut x = tokens.clone();
        let mut taken = Vec::new();
        for i in from..to.min(self.blocks.len()) {
            x = self.blocks[i].forward(&x, self.fused, self.prec, self.block_op)?;
            if take.contains(&i) {
                taken.push((i, x.clone()));
            }
        }
        taken.sort_by_key(|(i, _)| take.iter().position(|t| t == i));
        Ok((x, taken))
    }

    /// Normalised patch tokens of block outputs as a grid `(B, rows, cols, D)` (the class
    /// token dropped), as DINOv2's `get_intermediate_layers(norm=True, reshape=True)` but in
    /// NHWC order.
    ///
    /// # Errors
    /// Tensor errors only.
    pub fn to_grid(&self, block_out: &Tensor, rows: usize, cols: usize) -> Result<Tensor> {
        let (b, n, d) = block_out.dims3()?;
        if n != 1 + rows * cols {
            return Err(SegmentError::InvalidConfig(format!(
                "{n} tokens do not make a {rows}x{cols} grid plus a class token"
            )));
        }
        let x = self.norm.forward(block_out, self.fused)?;
        Ok(x.i((.., 1.., ..))?.reshape((b, rows, cols, d))?)
    }

    /// Normalised patch-token grids `(B, rows, cols, D)` of the blocks in `layers`.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] for a bad input size or a layer that does not exist.
    pub fn features(&self, x: &Tensor, layers: &[usize]) -> Result<Vec<Tensor>> {
        if let Some(l) = layers.iter().find(|&&l| l >= self.blocks.len()) {
            return Err(SegmentError::InvalidConfig(format!(
                "layer {l} does not exist: the backbone has {} blocks",
                self.blocks.len()
            )));
        }
        let (_, _, h, w) = x.dims4()?;
        let p = self.cfg.patch_size;
        let last = layers.iter().copied().max().unwrap_or(0) + 1;
        let tok = self.embed(x)?;
        let (_, taken) = self.run_blocks(&tok, 0, last, layers)?;
        taken
            .iter()
            .map(|(_, t)| self.to_grid(t, h / p, w / p))
            .collect()
    }

    /// Number of blocks.
    pub fn depth(&self) -> usize {
        self.blocks.len()
    }
}

#[cfg(test)]
mod fused_tests {
    //! The fused CPU kernels against candle's ops (the implementation before them) on random
    //! inputs.
    use candle_core::{Device, Tensor};

    use super::*;
    use crate::fused::test_access as k;
    use crate::weights;

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .unwrap_or_default();
        let b = b
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .unwrap_or_default();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    fn randn(shape: &[usize], std: f32, seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        // A small LCG + Box-Muller: deterministic without touching candle's global RNG.
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f64 + 0.5) / (1u64 << 24) as f64
        };
        let v: Vec<f32> = (0..n)
            .map(|_| {
                let (u1, u2) = (next(), next());
                ((-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()) as f32 * std
            })
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn erf_is_float_accurate() {
        let mut worst = 0f64;
        for i in -100_000..=100_000 {
            let x = (i as f64 * 6e-5) as f32;
            let e = (k::erf(x) as f64 - candle_core::cpu::erf::erf_f64(x as f64)).abs();
            worst = worst.max(e);
        }
        // A few float ulps of 1 (measured 4.4e-7 at the most).
        assert!(worst < 5e-7, "max |erf error| {worst}");
        assert!((k::erf(10.0) - 1.0).abs() < 2e-7);
        assert!((k::erf(-10.0) + 1.0).abs() < 2e-7);
    }

    #[test]
    fn exp_is_float_accurate() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = (-(i as f64) * 4e-4) as f32;
            let r = (x as f64).exp();
            let e = ((k::exp_neg(x) as f64 - r) / r).abs();
            worst = worst.max(e);
        }
        assert!(worst < 5e-7, "max relative exp error {worst}");
        assert!(k::exp_neg(-200.0) < 2e-38);
        assert_eq!(k::exp_neg(0.0), 1.0);
    }

    #[test]
    fn gelu_op_matches_candle() {
        let x = randn(&[37, 129], 3.0, 1);
        let fast = gelu_erf(&x, true).unwrap();
        let slow = x.gelu_erf().unwrap();
        assert!(max_rel(&fast, &slow) < 1e-6);
        // Elementwise: absolute error at float precision even where GELU is tiny.
        let d = (fast - slow).unwrap().abs().unwrap().max_all().unwrap();
        assert!(d.to_scalar::<f32>().unwrap() < 1e-6);
    }

    #[test]
    fn layer_norm_matches_candle() {
        let (rows, c) = (23, 384);
        let x = (randn(&[rows, c], 2.0, 2) + 0.7).unwrap();
        let w = randn(&[c], 1.0, 3);
        let b = randn(&[c], 1.0, 4);
        let want = candle_nn::ops::layer_norm(&x, &w, &b, 1e-6).unwrap();
        let mut got = vec![0f32; rows * c];
        k::layer_norm_rows(
            &mut got,
            &x.flatten_all().unwrap().to_vec1().unwrap(),
            &w.to_vec1::<f32>().unwrap(),
            &b.to_vec1::<f32>().unwrap(),
            1e-6,
        );
        let got = Tensor::from_vec(got, (rows, c), &Device::Cpu).unwrap();
        assert!(max_rel(&got, &want) < 1e-5);
    }

    #[test]
    fn linear_matches_candle() {
        // Odd row counts, with and without bias.
        for (rows, inp, out, bias) in [(1, 8, 32, true), (13, 300, 64, false), (37, 384, 96, true)]
        {
            for transposed in [false, true] {
                let x = randn(&[rows, inp], 1.0, rows as u64);
                let w = randn(&[out, inp], 0.1, inp as u64);
                let b = randn(&[out], 1.0, out as u64);
                let mut want = x.matmul(&w.t().unwrap()).unwrap();
                if bias {
                    want = want.broadcast_add(&b).unwrap();
                }
                let bv = b.to_vec1::<f32>().unwrap();
                let wv = if transposed {
                    w.t().unwrap().contiguous().unwrap()
                } else {
                    w.clone()
                };
                let mut got = vec![0f32; rows * out];
                k::linear(
                    &mut got,
                    &x.flatten_all().unwrap().to_vec1().unwrap(),
                    &wv.flatten_all().unwrap().to_vec1().unwrap(),
                    bias.then_some(bv.as_slice()),
                    inp,
                    transposed,
                )
                .unwrap();
                let got = Tensor::from_vec(got, (rows, out), &Device::Cpu).unwrap();
                assert!(max_rel(&got, &want) < 1e-5, "{rows}x{inp} -> {out}");
            }
        }
    }

    #[test]
    fn softmax_matches_candle() {
        let (rows, n) = (19, 257);
        let x = randn(&[rows, n], 4.0, 5);
        let want = candle_nn::ops::softmax_last_dim(&x).unwrap();
        let mut got = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        k::softmax_rows(&mut got, n);
        let got = Tensor::from_vec(got, (rows, n), &Device::Cpu).unwrap();
        assert!(max_rel(&got, &want) < 1e-5);
    }

    #[test]
    fn attention_matches_candle() {
        let (b, n, heads, hd) = (2, 37, 6, 64);
        let c = heads * hd;
        let qkv = randn(&[b, n, 3 * c], 1.5, 6);
        // The candle formulation of `Block::attention` before the projection.
        let t = qkv
            .reshape((b, n, 3, heads, hd))
            .unwrap()
            .permute((2, 0, 3, 1, 4))
            .unwrap();
        let scale = 1.0 / (hd as f64).sqrt();
        let q = (t.i(0).unwrap().contiguous().unwrap() * scale).unwrap();
        let kk = t.i(1).unwrap().contiguous().unwrap();
        let v = t.i(2).unwrap().contiguous().unwrap();
        let att = softmax_last(&q.matmul(&kk.t().unwrap()).unwrap()).unwrap();
        let want = att
            .matmul(&v)
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .reshape((b, n, c))
            .unwrap();
        let qkv = qkv.flatten_all().unwrap().to_vec1().unwrap();
        let run = |bf16| {
            let mut got = vec![0f32; b * n * c];
            k::attention(&mut got, &qkv, (b, n, c), heads, bf16).unwrap();
            Tensor::from_vec(got, (b, n, c), &Device::Cpu).unwrap()
        };
        assert!(max_rel(&run(false), &want) < 1e-5);
        if crate::amx::available() {
            let e = max_rel(&run(true), &want);
            assert!(
                e > 0.0 && e < 3e-2,
                "bf16 attention: relative difference {e}"
            );
        }
    }

    fn randomised_params(cfg: &VitConfig) -> TensorMap {
        // The initialiser's layer norms are identities and its biases zero: randomise them
        // all so every term of the block is exercised.
        let mut map = weights::init_params(&weights::backbone_specs(cfg), 7, &Device::Cpu).unwrap();
        for (i, (_, t)) in map.iter_mut().enumerate() {
            let r = randn(t.dims(), 0.05, 100 + i as u64);
            *t = (&*t + r).unwrap();
        }
        map
    }

    #[test]
    fn fused_vit_matches_candle_ops() {
        // ViT-S/14 shapes on a small non-square input, batch 2.
        let cfg = VitConfig::vit_small_14();
        let map = randomised_params(&cfg);
        let fast = Vit::new(&cfg, &map).unwrap();
        let slow = Vit::new(&cfg, &map).unwrap().with_fused_kernels(false);
        let x = randn(&[2, 3, 56, 70], 1.0, 9);
        let layers = [3, cfg.depth - 1];
        let a = fast.features(&x, &layers).unwrap();
        let b = slow.features(&x, &layers).unwrap();
        for (a, b) in a.iter().zip(&b) {
            let e = max_rel(a, b);
            assert!(e < 1e-5, "relative difference {e}");
        }
    }

    #[test]
    fn bf16_products_stay_within_bf16_precision_of_f32() {
        if !Vit::bf16_available() {
            eprintln!("no AMX-BF16 here: the bf16 path is not exercised");
            return;
        }
        let cfg = VitConfig::vit_small_14();
        let map = randomised_params(&cfg);
        let f32_vit = Vit::new(&cfg, &map).unwrap();
        let mut bf16_vit = Vit::new(&cfg, &map).unwrap();
        bf16_vit.set_bf16_products(true);
        let x = randn(&[2, 3, 112, 112], 1.0, 9);
        let layers = [cfg.depth - 1];
        let a = f32_vit.features(&x, &layers).unwrap();
        let b = bf16_vit.features(&x, &layers).unwrap();
        let e = max_rel(&a[0], &b[0]);
        // Twelve blocks of bf16-rounded inputs: percent-level, never more.
        assert!(e > 0.0 && e < 0.05, "relative difference {e}");
    }

    /// The fused training ops (layer norm and GELU with their backwards) give the values
    /// and gradients of candle's formulas: each op on its own, and a ViT whose last block and
    /// final norm are trained, to float rounding.
    #[test]
    fn training_ops_match_candle_gradients() {
        let var = |shape: &[usize], std: f32, seed: u64| {
            candle_core::Var::from_tensor(&randn(shape, std, seed)).unwrap()
        };
        let probe = |t: &Tensor, seed: u64| randn(t.dims(), 1.0, seed);
        // Each op: loss = Σ probe · op(x); gradients of x (and of the norm's weight and bias).
        let (x, w, b) = (
            var(&[6, 5, 40], 2.0, 1),
            var(&[40], 1.0, 2),
            var(&[40], 1.0, 3),
        );
        let norm = Norm {
            w: w.as_tensor().clone(),
            b: b.as_tensor().clone(),
            eps: 1e-6,
        };
        type Op<'a> = Box<dyn Fn(&Tensor, bool) -> Result<Tensor> + 'a>;
        let cases: [(&str, Op<'_>); 2] = [
            ("layer norm", Box::new(|x, f| norm.forward(x, f))),
            ("gelu", Box::new(gelu_erf)),
        ];
        for (name, op) in &cases {
            let run = |fused: bool| {
                let y = op(x.as_tensor(), fused).unwrap();
                let g = (&y * probe(&y, 4))
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                (y, g)
            };
            let ((yf, gf), (ys, gs)) = (run(true), run(false));
            assert!(max_rel(&yf, &ys) < 1e-5, "{name}: values differ");
            for (what, v) in [("input", &x), ("weight", &w), ("bias", &b)] {
                match (gf.get(v.as_tensor()), gs.get(v.as_tensor())) {
                    (Some(a), Some(c)) => {
                        let e = max_rel(a, c);
                        assert!(e < 1e-4, "{name}: {what} gradient differs by {e}");
                    }
                    (None, None) => {}
                    _ => panic!("{name}: {what} gradient on one path only"),
                }
            }
        }
        // A ViT with its last block and final norm trained, as fine-tuning runs it.
        let cfg = VitConfig::deploy_small();
        let mut map = randomised_params(&cfg);
        let last = format!("blocks.{}.", cfg.depth - 1);
        let mut vars = Vec::new();
        for (name, t) in map.iter_mut() {
            if name.starts_with(&last) || name.starts_with("norm.") {
                let v = candle_core::Var::from_tensor(t).unwrap();
                *t = v.as_tensor().clone();
                vars.push((name.clone(), v));
            }
        }
        let img = randn(&[2, 3, 32, 32], 1.0, 12);
        let run = |fused: bool| {
            let vit = Vit::new(&cfg, &map).unwrap().with_fused_kernels(fused);
            let f = vit.features(&img, &[cfg.depth - 1]).unwrap();
            let g = (&f[0] * probe(&f[0], 13))
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            (f, g)
        };
        let ((ff, gf), (fs, gs)) = (run(true), run(false));
        assert!(max_rel(&ff[0], &fs[0]) < 1e-5);
        assert!(vars.len() > 10);
        for (name, v) in &vars {
            let e = max_rel(
                gf.get(v.as_tensor()).unwrap(),
                gs.get(v.as_tensor()).unwrap(),
            );
            assert!(e < 1e-4, "{name}: gradient differs by {e}");
        }
    }

    /// Block `layer`'s output features of `img` and the gradients of their sum against a
    /// fixed random probe (seed `seed`): what the training tests compare.
    fn probed_grads(
        vit: &Vit,
        img: &Tensor,
        layer: usize,
        seed: u64,
    ) -> (Tensor, candle_core::backprop::GradStore) {
        let f = vit.features(img, &[layer]).unwrap();
        let probe = randn(f[0].dims(), 1.0, seed);
        let g = (&f[0] * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        (f[0].clone(), g)
    }

    /// Random parameters of `cfg` with the last two blocks and the final norm as variables.
    fn last_two_blocks_trained(cfg: &VitConfig) -> (TensorMap, Vec<(String, candle_core::Var)>) {
        let mut map = randomised_params(cfg);
        let trained = [
            format!("blocks.{}.", cfg.depth - 2),
            format!("blocks.{}.", cfg.depth - 1),
        ];
        let mut vars = Vec::new();
        for (name, t) in map.iter_mut() {
            if trained.iter().any(|p| name.starts_with(p)) || name.starts_with("norm.") {
                let v = candle_core::Var::from_tensor(t).unwrap();
                *t = v.as_tensor().clone();
                vars.push((name.clone(), v));
            }
        }
        (map, vars)
    }

    #[test]
    fn a_trained_block_as_one_op_is_the_ops_of_its_layers() {
        // The last two blocks and the final norm trained: the first of them takes a frozen
        // input (no input gradient), the second a trained one. Same values and gradients,
        // bit for bit, through one node per block and through a node per layer, except where
        // the block op takes another route to the same gradient: the first block's qkv weight
        // and norm1 (no `dn1` product for a frozen input), equal to float rounding.
        let cfg = VitConfig::deploy_small();
        let (map, vars) = last_two_blocks_trained(&cfg);
        let img = randn(&[2, 3, 32, 32], 1.0, 31);
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        let run = |block_op: bool| {
            let vit = Vit::new(&cfg, &map)
                .unwrap()
                .with_block_training_op(block_op);
            let (f, g) = probed_grads(&vit, &img, cfg.depth - 1, 32);
            (bits(&f), g)
        };
        // On two threads a layer's two backward products run side by side, on one in turn:
        // the same bits either way.
        let on = |threads: usize, block_op: bool| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| run(block_op))
        };
        let (fa, ga) = on(2, true);
        assert!(vars.len() > 20);
        let first = cfg.depth - 2;
        let rerouted = [
            format!("blocks.{first}.norm1.weight"),
            format!("blocks.{first}.norm1.bias"),
            format!("blocks.{first}.attn.qkv.weight"),
        ];
        let mut checked = 0;
        for (what, (fb, gb), per_layer) in [
            ("a node per layer", on(2, false), true),
            ("one thread", on(1, true), false),
            ("a node per layer on one thread", on(1, false), true),
        ] {
            assert_eq!(fa, fb, "block outputs differ ({what})");
            for (name, v) in &vars {
                let (a, b) = (
                    ga.get(v.as_tensor()).unwrap(),
                    gb.get(v.as_tensor()).unwrap(),
                );
                if per_layer && rerouted.contains(name) {
                    let e = max_rel(a, b);
                    assert!(e <= 1e-5, "{name}: gradient off by {e} relative ({what})");
                    checked += 1;
                    continue;
                }
                assert_eq!(bits(a), bits(b), "{name}: gradient differs ({what})");
            }
        }
        assert_eq!(checked, 6);
    }

    #[test]
    fn a_block_on_one_flat_variable_gets_the_same_gradients() {
        // The last block's 14 parameters as slices of one variable against a variable each:
        // the same outputs and gradients, bit for bit; a tensor that is not their storage is
        // refused.
        let cfg = VitConfig::deploy_small();
        let i = cfg.depth - 1;
        let map = randomised_params(&cfg);
        let names = block_param_names(i);
        let img = randn(&[2, 3, 32, 32], 1.0, 51);
        let run = |map: &TensorMap, flat: Option<&Tensor>| {
            let mut vit = Vit::new(&cfg, map).unwrap();
            if let Some(f) = flat {
                vit.set_flat_block_params(i, f).unwrap();
            }
            let (f, g) = probed_grads(&vit, &img, i, 52);
            (f.flatten_all().unwrap().to_vec1::<f32>().unwrap(), g)
        };
        let mut each = map.clone();
        let vars: Vec<candle_core::Var> = names
            .iter()
            .map(|n| {
                let v = candle_core::Var::from_tensor(&map[n]).unwrap();
                each.insert(n.clone(), v.as_tensor().clone());
                v
            })
            .collect();
        let mut sliced = map.clone();
        let flat = flatten_block_params(&mut sliced, i).unwrap();
        let (fa, ga) = run(&each, None);
        let (fb, gb) = run(&sliced, Some(flat.as_tensor()));
        assert_eq!(fa, fb);

        let whole: Vec<f32> = gb.get(flat.as_tensor()).unwrap().to_vec1().unwrap();
        let mut off = 0;
        for (n, v) in names.iter().zip(&vars) {
            let a: Vec<f32> = ga
                .get(v.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let b = &whole[off..off + a.len()];
            assert!(
                a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{n}"
            );
            off += a.len();
        }
        // Not the parameters' storage: refused, naming the block.
        let mut vit = Vit::new(&cfg, &sliced).unwrap();
        vit.set_flat_block_params(i, flat.as_tensor()).unwrap();
        assert!(vit.blocks[i].flat.is_some());
        let mut vit = Vit::new(&cfg, &sliced).unwrap();
        let other = flat.as_tensor().copy().unwrap();
        let e = vit
            .set_flat_block_params(i, &other)
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("block {i}")), "{e}");
        assert!(vit
            .set_flat_block_params(cfg.depth, flat.as_tensor())
            .is_err());
    }

    #[test]
    fn bf16_training_stays_within_bf16_precision_of_f32() {
        if !Vit::bf16_available() {
            eprintln!("no bf16 kernel here: bf16 training is not exercised");
            return;
        }
        // The last two blocks and the final norm trained, as above; odd token counts (65 per
        // image, two images: 130 rows) so that the tiles' partial blocks are exercised.
        let cfg = VitConfig::deploy_small();
        let (map, vars) = last_two_blocks_trained(&cfg);
        let p = cfg.patch_size;
        let img = randn(&[2, 3, 8 * p, 8 * p], 1.0, 41);
        let run = |bf16: bool| {
            let mut vit = Vit::new(&cfg, &map).unwrap();
            vit.set_bf16_training(bf16);
            let (f, g) = probed_grads(&vit, &img, cfg.depth - 1, 42);
            (f, g)
        };
        let ((f32_out, f32_g), (bf_out, bf_g)) = (run(false), run(true));
        let e = max_rel(&bf_out, &f32_out);
        assert!(
            e > 0.0 && e < 1e-2,
            "block outputs: relative difference {e}"
        );
        let mut worst = 0f32;
        for (name, v) in &vars {
            let (a, b) = (f32_g.get(v.as_tensor()), bf_g.get(v.as_tensor()));
            let e = max_rel(b.unwrap(), a.unwrap());
            assert!(e < 2e-2, "{name}: gradient's relative difference {e}");
            worst = worst.max(e);
        }
        eprintln!("bf16 training: outputs {e:.2e}, worst gradient {worst:.2e}");
        // Rounded, not left out: the products did run in bf16.
        assert!(worst > 1e-4, "bf16 gradients equal f32's: bf16 did not run");
    }

    #[test]
    fn attention_backward_with_kept_probabilities_is_the_recomputed_one() {
        use candle_core::CustomOp1;
        // 2 images, 7 tokens, 2 heads of 8: the backward of a graph (probabilities kept by
        // the forward) against a fresh op's (recomputed), bit for bit.
        let qkv = candle_core::Var::from_tensor(&randn(&[2, 7, 48], 1.0, 21)).unwrap();
        let y = qkv
            .as_tensor()
            .apply_op1(fused::AttentionTrain::new(2))
            .unwrap();
        let probe = randn(y.dims(), 1.0, 22);
        let grads = (&y * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let kept = grads.get(qkv.as_tensor()).unwrap();
        let fresh = fused::AttentionTrain::new(2)
            .bwd(qkv.as_tensor(), &y, &probe)
            .unwrap()
            .unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(kept), bits(&fresh));
        assert!(bits(kept).iter().any(|&b| b != 0));
    }

    #[test]
    fn gradients_take_candle_ops() {
        // A trained block's parameters are variables: the fused path must step aside.
        let cfg = VitConfig::deploy_small();
        let map = randomised_params(&cfg);
        let mut vars = map.clone();
        let qkv = candle_core::Var::from_tensor(&map["blocks.0.attn.qkv.weight"]).unwrap();
        vars.insert("blocks.0.attn.qkv.weight".into(), qkv.as_tensor().clone());
        let vit = Vit::new(&cfg, &vars).unwrap();
        let x = randn(&[1, 3, 32, 32], 1.0, 11);
        let f = vit.features(&x, &[cfg.depth - 1]).unwrap();
        let g = f[0].sqr().unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(qkv.as_tensor()).is_some());
        let plain = Vit::new(&cfg, &map)
            .unwrap()
            .features(&x, &[cfg.depth - 1])
            .unwrap();
        assert!(max_rel(&f[0], &plain[0]) < 1e-5);
    }
}
