use serde::{Deserialize, Serialize};

use crate::classes::ClassList;
use crate::error::{Result, SegmentError};

/// Shape of a DINOv2-layout vision transformer.
///
/// The tensor layout (and names) are those of the original DINOv2 checkpoints, so one set of
/// code runs ViT-S/14 and the small configurations trained from scratch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    /// Side of the square patches in pixels.
    pub patch_size: usize,
    /// Token width.
    pub embed_dim: usize,
    /// Number of transformer blocks.
    pub depth: usize,
    /// Attention heads (must divide `embed_dim`).
    pub num_heads: usize,
    /// MLP hidden width as a multiple of `embed_dim`.
    pub mlp_ratio: f64,
    /// Side of the square grid the stored position embedding covers (37 for DINOv2's 518 px).
    pub pos_grid: usize,
    /// LayerNorm epsilon (DINOv2 uses 1e-6).
    pub layer_norm_eps: f64,
    /// How the position embedding is resized to another patch grid: bicubic with the scale
    /// factor `(n + offset) / pos_grid` for a target of `n` patches. The original DINOv2
    /// release uses 0.1 ([`ORIGINAL_INTERPOLATE_OFFSET`]); Hugging Face transformers resizes
    /// to the target size, which is offset 0 ([`HUGGING_FACE_INTERPOLATE_OFFSET`]). The two
    /// give other embeddings at every grid but the stored one, so the features match a
    /// reference only with the offset that reference uses.
    ///
    /// `None` (the presets) follows the weights: a backbone read from a file gets the
    /// offset of its naming ([`crate::NamingScheme::interpolate_offset`]); without a file
    /// (random initialisation, a checkpoint that predates this field) it is 0.1, as before
    /// the setting existed. A segmenter fixes the value when it is built, so its checkpoint
    /// stores the number.
    #[serde(default)]
    pub interpolate_offset: Option<f64>,
}

/// The position-embedding interpolation offset of the original DINOv2 release.
pub const ORIGINAL_INTERPOLATE_OFFSET: f64 = 0.1;
/// The offset that reproduces Hugging Face transformers (resizing to the target size).
pub const HUGGING_FACE_INTERPOLATE_OFFSET: f64 = 0.0;

impl VitConfig {
    /// DINOv2 ViT-S/14 (`dinov2_vits14`, `facebook/dinov2-small`): depth 12, width 384, 6
    /// heads, patch 14, a 37×37 position grid (518 px).
    pub fn vit_small_14() -> Self {
        Self {
            patch_size: 14,
            embed_dim: 384,
            depth: 12,
            num_heads: 6,
            mlp_ratio: 4.0,
            pos_grid: 37,
            layer_norm_eps: 1e-6,
            interpolate_offset: None,
        }
    }

    /// The configuration deployed in the 20 Hz loop: patch 8, depth 4, width 128, 4 heads,
    /// position grid for 64×64 frames (8×8).
    pub fn deploy_small() -> Self {
        Self {
            patch_size: 8,
            embed_dim: 128,
            depth: 4,
            num_heads: 4,
            mlp_ratio: 4.0,
            pos_grid: 8,
            layer_norm_eps: 1e-6,
            interpolate_offset: None,
        }
    }

    /// The same configuration with the position-embedding interpolation offset set (`Some`)
    /// or left to follow the weights (`None`); see [`VitConfig::interpolate_offset`].
    #[must_use]
    pub fn with_interpolate_offset(mut self, offset: Option<f64>) -> Self {
        self.interpolate_offset = offset;
        self
    }

    /// The offset a model built from this configuration uses when no weight file decides it:
    /// the configured one, else [`ORIGINAL_INTERPOLATE_OFFSET`].
    pub fn effective_interpolate_offset(&self) -> f64 {
        self.interpolate_offset
            .unwrap_or(ORIGINAL_INTERPOLATE_OFFSET)
    }

    /// Hidden width of each block's MLP.
    pub fn mlp_hidden(&self) -> usize {
        (self.embed_dim as f64 * self.mlp_ratio).round() as usize
    }

    /// Checks the values are usable.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(SegmentError::InvalidConfig(m));
        if self.patch_size == 0 || self.embed_dim == 0 || self.depth == 0 || self.pos_grid == 0 {
            return bad(format!(
                "patch_size {}, embed_dim {}, depth {}, pos_grid {} must all be > 0",
                self.patch_size, self.embed_dim, self.depth, self.pos_grid
            ));
        }
        if self.num_heads == 0 || !self.embed_dim.is_multiple_of(self.num_heads) {
            return bad(format!(
                "num_heads {} must divide embed_dim {}",
                self.num_heads, self.embed_dim
            ));
        }
        if self.mlp_ratio.is_nan() || self.mlp_ratio <= 0.0 || self.mlp_hidden() == 0 {
            return bad(format!("mlp_ratio {} must be > 0", self.mlp_ratio));
        }
        if self.layer_norm_eps.is_nan() || self.layer_norm_eps <= 0.0 {
            return bad(format!(
                "layer_norm_eps {} must be > 0",
                self.layer_norm_eps
            ));
        }
        // Outside [0, 1) the scale factor no longer rounds down to the target grid.
        if let Some(o) = self.interpolate_offset {
            if !(0.0..1.0).contains(&o) {
                return bad(format!("interpolate_offset {o} must be in [0, 1)"));
            }
        }
        Ok(())
    }
}

/// Widths of the light decoder that turns patch features into full-resolution logits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    /// Channels the patch features are projected to before upsampling.
    pub feat_channels: usize,
    /// Channels of the two 3×3 convolutions that read the full-resolution RGB.
    pub stem_channels: usize,
    /// Channels of the 3×3 fusion convolution.
    pub fuse_channels: usize,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        Self {
            feat_channels: 32,
            stem_channels: 16,
            fuse_channels: 32,
        }
    }
}

/// Everything needed to rebuild a segmenter: backbone, input size, decoder and classes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmenterConfig {
    /// The ViT backbone.
    pub backbone: VitConfig,
    /// Width the network runs at (multiple of the patch size); frames are resized to it.
    pub input_width: usize,
    /// Height the network runs at (multiple of the patch size).
    pub input_height: usize,
    /// Blocks (0-based) whose normalised patch tokens feed the decoder.
    pub feature_layers: Vec<usize>,
    /// The decoder widths.
    pub decoder: DecoderConfig,
    /// Per-channel mean subtracted from RGB in [0, 1].
    pub mean: [f32; 3],
    /// Per-channel standard deviation RGB in [0, 1] is divided by.
    pub std: [f32; 3],
    /// The classes the head predicts, in logit order.
    pub classes: ClassList,
}

/// ImageNet mean, as DINOv2 was trained with.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

impl SegmenterConfig {
    /// ViT-S/14 at 224×224, features from the last four blocks.
    pub fn vit_small_14(classes: ClassList) -> Self {
        Self {
            backbone: VitConfig::vit_small_14(),
            input_width: 224,
            input_height: 224,
            feature_layers: vec![8, 9, 10, 11],
            decoder: DecoderConfig::default(),
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            classes,
        }
    }

    /// The deployable configuration ([`VitConfig::deploy_small`]) at 64×64, features from the
    /// last two blocks, a slim decoder (16/8/16 channels).
    pub fn deploy_small(classes: ClassList) -> Self {
        Self {
            backbone: VitConfig::deploy_small(),
            input_width: 64,
            input_height: 64,
            feature_layers: vec![2, 3],
            decoder: DecoderConfig {
                feat_channels: 16,
                stem_channels: 8,
                fuse_channels: 16,
            },
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            classes,
        }
    }

    /// Rows and columns of the patch grid at the input size.
    pub fn grid(&self) -> (usize, usize) {
        (
            self.input_height / self.backbone.patch_size,
            self.input_width / self.backbone.patch_size,
        )
    }

    /// Number of classes (logits per pixel).
    pub fn num_classes(&self) -> usize {
        self.classes.len()
    }

    /// Checks the values are usable.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] naming the bad field.
    pub fn validate(&self) -> Result<()> {
        self.backbone.validate()?;
        let p = self.backbone.patch_size;
        if self.input_width == 0
            || self.input_height == 0
            || !self.input_width.is_multiple_of(p)
            || !self.input_height.is_multiple_of(p)
        {
            return Err(SegmentError::InvalidConfig(format!(
                "input size {}x{} must be a non-zero multiple of the patch size {p}",
                self.input_width, self.input_height
            )));
        }
        if self.feature_layers.is_empty() {
            return Err(SegmentError::InvalidConfig(
                "feature_layers must name at least one block".into(),
            ));
        }
        if let Some(&l) = self
            .feature_layers
            .iter()
            .find(|&&l| l >= self.backbone.depth)
        {
            return Err(SegmentError::InvalidConfig(format!(
                "feature layer {l} does not exist: the backbone has {} blocks",
                self.backbone.depth
            )));
        }
        let d = &self.decoder;
        if d.feat_channels == 0 || d.stem_channels == 0 || d.fuse_channels == 0 {
            return Err(SegmentError::InvalidConfig(
                "decoder channel counts must be > 0".into(),
            ));
        }
        if self.std.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(SegmentError::InvalidConfig(format!(
                "std {:?} must be > 0",
                self.std
            )));
        }
        self.classes.validate()
    }
}
