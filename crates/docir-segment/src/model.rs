use std::path::Path;

use candle_core::{DType, Device, Tensor, D};
use docir_mask::IdMap;

use crate::classes::ClassList;
use crate::config::SegmenterConfig;
use crate::error::{Result, SegmentError};
use crate::head::Decoder;
use crate::interp;
use crate::vit::{TensorMap, Vit};
use crate::weights;

/// File names inside a checkpoint folder.
pub const CONFIG_FILE: &str = "config.json";
/// Parameters of a checkpoint (canonical names; backbone as original DINOv2).
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// One segmented frame: class ids (one per pixel, row-major) and the id map saying which ids
/// are background, table, robot and which object.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Class index per pixel (the id `docir-mask` consumes).
    pub ids: Vec<u16>,
    /// Kinds of the ids (from the class list).
    pub id_map: IdMap,
}

/// A ViT backbone plus decoder that maps RGB frames to class ids.
#[derive(Debug)]
pub struct Segmenter {
    cfg: SegmenterConfig,
    vit: Vit,
    decoder: Decoder,
    params: TensorMap,
    id_map: IdMap,
    device: Device,
}

impl Segmenter {
    /// Builds a segmenter from parameters in canonical names. An `interpolate_offset` left
    /// `None` becomes 0.1 (the parameters' origin is unknown here; see
    /// [`Segmenter::with_backbone`]), and is stored so in the configuration.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] for a bad configuration or a missing or mis-shaped
    /// tensor; [`SegmentError::Mask`] if the class list does not fit an id map.
    pub fn from_params(
        mut cfg: SegmenterConfig,
        params: TensorMap,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        cfg.backbone.interpolate_offset = Some(cfg.backbone.effective_interpolate_offset());
        let vit = Vit::new(&cfg.backbone, &params)?;
        let decoder = Decoder::new(&cfg, &params)?;
        let id_map = cfg.classes.id_map()?;
        Ok(Self {
            cfg,
            vit,
            decoder,
            params,
            id_map,
            device: device.clone(),
        })
    }

    /// A randomly initialised segmenter (same seed, same weights).
    ///
    /// # Errors
    /// As [`Segmenter::from_params`].
    pub fn random(cfg: SegmenterConfig, seed: u64, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let params = weights::init_params(&weights::segmenter_specs(&cfg), seed, device)?;
        Self::from_params(cfg, params, device)
    }

    /// A segmenter with the backbone read from a DINOv2 weight file (any
    /// [`crate::NamingScheme`]) and a randomly initialised decoder. The position-embedding
    /// convention follows the file unless `cfg.backbone.interpolate_offset` sets it: offset
    /// 0.1 for the original release's names, 0 (resize to the target size) for Hugging
    /// Face's. [`Segmenter::save`] stores the value used.
    ///
    /// # Errors
    /// As [`weights::load_backbone`] and [`Segmenter::from_params`].
    pub fn with_backbone(
        cfg: SegmenterConfig,
        backbone: impl AsRef<Path>,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let file = weights::read_backbone(backbone, &cfg.backbone, device)?;
        let cfg = SegmenterConfig {
            backbone: file.config_for(&cfg.backbone),
            ..cfg
        };
        let mut params = file.params;
        params.extend(weights::init_params(
            &weights::decoder_specs(&cfg),
            seed,
            device,
        )?);
        Self::from_params(cfg, params, device)
    }

    /// Loads a checkpoint folder written by [`Segmenter::save`] (`config.json` +
    /// `model.safetensors`).
    ///
    /// # Errors
    /// Read and parse errors naming the file; [`SegmentError::WeightsMismatch`] when the
    /// parameters do not match the configuration.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<Self> {
        let dir = dir.as_ref();
        let cfg_path = dir.join(CONFIG_FILE);
        let text =
            std::fs::read_to_string(&cfg_path).map_err(|e| SegmentError::io(&cfg_path, e))?;
        let cfg: SegmenterConfig = serde_json::from_str(&text)
            .map_err(|e| SegmentError::parse(&cfg_path, e.to_string()))?;
        cfg.validate()
            .map_err(|e| SegmentError::parse(&cfg_path, e.to_string()))?;
        let params = weights::load_segmenter_params(dir.join(WEIGHTS_FILE), &cfg, device)?;
        Self::from_params(cfg, params, device)
    }

    /// Writes `config.json`, `model.safetensors` and `classes.toml` into `dir` (created).
    ///
    /// # Errors
    /// [`SegmentError::Io`] naming the file.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|e| SegmentError::io(dir, e))?;
        let cfg_path = dir.join(CONFIG_FILE);
        let text = serde_json::to_string_pretty(&self.cfg)
            .map_err(|e| SegmentError::parse(&cfg_path, e.to_string()))?;
        std::fs::write(&cfg_path, text).map_err(|e| SegmentError::io(&cfg_path, e))?;
        let detached: TensorMap = self
            .params
            .iter()
            .map(|(k, v)| (k.clone(), v.detach()))
            .collect();
        weights::save_safetensors(&detached, dir.join(WEIGHTS_FILE))?;
        self.cfg.classes.save_toml(dir.join("classes.toml"))
    }

    /// Runs the backbone's products and the decoder's convolutions in bf16 where the CPU can
    /// (Intel AMX tiles or AVX-512 BF16: [`Vit::set_bf16_products`]); returns whether they
    /// will (false without either, when nothing changes). Off by default.
    pub fn set_bf16_products(&mut self, on: bool) -> bool {
        self.vit.set_bf16_products(on);
        self.decoder.set_bf16_products(on);
        on && Vit::bf16_available()
    }

    /// Runs the backbone's trained blocks' products in bf16 with f32 sums where the CPU can
    /// ([`Vit::set_bf16_training`]); returns whether they will.
    pub fn set_bf16_training(&mut self, on: bool) -> bool {
        self.vit.set_bf16_training(on);
        on && Vit::bf16_available()
    }

    /// The configuration.
    pub fn config(&self) -> &SegmenterConfig {
        &self.cfg
    }

    /// The classes in logit order.
    pub fn classes(&self) -> &ClassList {
        &self.cfg.classes
    }

    /// The id map of every output (class `i` is id `i`).
    pub fn id_map(&self) -> &IdMap {
        &self.id_map
    }

    /// The backbone.
    pub fn backbone(&self) -> &Vit {
        &self.vit
    }

    /// [`Vit::set_flat_block_params`] on the backbone.
    ///
    /// # Errors
    /// As [`Vit::set_flat_block_params`].
    pub fn set_flat_block_params(&mut self, block: usize, flat: &Tensor) -> Result<()> {
        self.vit.set_flat_block_params(block, flat)
    }

    /// The device the parameters live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// All parameters in canonical names (the tensors share storage with the model, so a
    /// training `Var` made from them updates the model in place).
    pub fn params(&self) -> &TensorMap {
        &self.params
    }

    /// Backbone feature grids `(B, rows, cols, D)` of the configured layers.
    ///
    /// # Errors
    /// Tensor errors or a bad input size.
    pub fn features(&self, images: &Tensor) -> Result<Vec<Tensor>> {
        self.vit.features(images, &self.cfg.feature_layers)
    }

    /// Decoder logits `(B, H, W, K)` from precomputed feature grids and the normalised images.
    ///
    /// # Errors
    /// Tensor errors only.
    pub fn decode(&self, feats: &[Tensor], images: &Tensor) -> Result<Tensor> {
        self.decoder.forward(feats, images)
    }

    /// Logits `(B, H, W, K)` of normalised images `(B, 3, H, W)`.
    ///
    /// # Errors
    /// Tensor errors or a bad input size.
    pub fn logits(&self, images: &Tensor) -> Result<Tensor> {
        let feats = self.features(images)?;
        self.decode(&feats, images)
    }

    /// Normalised input tensor `(1, 3, h, w)` of an RGB u8 HWC frame, resized to the input
    /// size.
    ///
    /// # Errors
    /// [`SegmentError::BufferSize`] if `rgb` is not `3 · width · height` bytes.
    pub fn preprocess(&self, rgb: &[u8], width: usize, height: usize) -> Result<Tensor> {
        check_rgb(rgb, width, height)?;
        let (iw, ih) = (self.cfg.input_width, self.cfg.input_height);
        let resized = interp::resize_rgb(rgb, width, height, iw, ih);
        interp::rgb_to_tensor(&resized, iw, ih, self.cfg.mean, self.cfg.std, &self.device)
    }

    /// Segments one RGB u8 HWC frame of any size into class ids at the frame's size.
    ///
    /// # Errors
    /// [`SegmentError::BufferSize`] for a wrong buffer length; tensor errors.
    pub fn segment(&self, rgb: &[u8], width: usize, height: usize) -> Result<Segmentation> {
        let mut v = self.segment_batch(&[(rgb, width, height)])?;
        Ok(v.remove(0))
    }

    /// Segments several frames (e.g. base and wrist views) in one batch.
    ///
    /// # Errors
    /// As [`Segmenter::segment`].
    pub fn segment_batch(&self, frames: &[(&[u8], usize, usize)]) -> Result<Vec<Segmentation>> {
        if frames.is_empty() {
            return Ok(Vec::new());
        }
        let inputs = frames
            .iter()
            .map(|&(rgb, w, h)| self.preprocess(rgb, w, h))
            .collect::<Result<Vec<_>>>()?;
        let x = Tensor::cat(&inputs, 0)?;
        let logits = self.logits(&x)?;
        let (iw, ih) = (self.cfg.input_width, self.cfg.input_height);
        if logits.device().is_cpu() && logits.dtype() == DType::F32 {
            let k = logits.dim(3)?;
            let l = logits.contiguous()?;
            let guard = [l.storage_and_layout()];
            if let Some(s) = crate::fused::cpu_f32_slices(&guard) {
                return Ok(frames
                    .iter()
                    .zip(s[0].chunks_exact(ih * iw * k))
                    .map(|(&(_, w, h), l)| Segmentation {
                        width: w,
                        height: h,
                        ids: interp::resample_argmax_nhwc(l, (ih, iw, k), (h, w)),
                        id_map: self.id_map.clone(),
                    })
                    .collect());
            }
        }
        let mut out = Vec::with_capacity(frames.len());
        for (i, &(_, w, h)) in frames.iter().enumerate() {
            let l = logits.narrow(0, i, 1)?;
            let l = if (w, h) == (iw, ih) {
                l
            } else {
                let rm = interp::matrix(interp::bilinear_weights(h, ih), h, ih, &self.device)?;
                let cm = interp::matrix(interp::bilinear_weights(w, iw), w, iw, &self.device)?;
                let nchw = l.permute((0, 3, 1, 2))?.contiguous()?;
                interp::resample_nchw(&nchw, &rm, &cm)?.permute((0, 2, 3, 1))?
            };
            let ids: Vec<u16> = l
                .argmax(D::Minus1)?
                .flatten_all()?
                .to_vec1::<u32>()?
                .into_iter()
                .map(|v| v as u16)
                .collect();
            out.push(Segmentation {
                width: w,
                height: h,
                ids,
                id_map: self.id_map.clone(),
            });
        }
        Ok(out)
    }
}

pub(crate) fn check_rgb(rgb: &[u8], width: usize, height: usize) -> Result<()> {
    if rgb.len() != 3 * width * height || width == 0 || height == 0 {
        return Err(SegmentError::BufferSize {
            got: rgb.len(),
            expected: 3 * width * height,
            width,
            height,
            channels: 3,
        });
    }
    Ok(())
}
