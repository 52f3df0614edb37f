//! Parameter lists, seeded initialisation, and loading DINOv2 weights in the original or the
//! Hugging Face naming.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{SegmenterConfig, VitConfig};
use crate::error::{Result, SegmentError};
use crate::vit::TensorMap;

/// How a parameter is initialised for training from scratch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Normal with this standard deviation, truncated at two deviations.
    Normal(f64),
    /// All zeros.
    Zeros,
    /// A constant.
    Const(f64),
}

/// One named parameter with its shape.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamSpec {
    /// Canonical name (original DINOv2 naming for the backbone, `decoder.` for the head).
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Initialisation from scratch.
    pub init: Init,
}

fn spec(name: String, shape: &[usize], init: Init) -> ParamSpec {
    ParamSpec {
        name,
        shape: shape.to_vec(),
        init,
    }
}

fn lin(out: &mut Vec<ParamSpec>, prefix: &str, inp: usize, o: usize) {
    out.push(spec(
        format!("{prefix}.weight"),
        &[o, inp],
        Init::Normal(0.02),
    ));
    out.push(spec(format!("{prefix}.bias"), &[o], Init::Zeros));
}

fn norm(out: &mut Vec<ParamSpec>, prefix: &str, d: usize) {
    out.push(spec(format!("{prefix}.weight"), &[d], Init::Const(1.0)));
    out.push(spec(format!("{prefix}.bias"), &[d], Init::Zeros));
}

/// Every backbone tensor the configuration needs, in the original DINOv2 names.
pub fn backbone_specs(cfg: &VitConfig) -> Vec<ParamSpec> {
    let d = cfg.embed_dim;
    let p = cfg.patch_size;
    let m = cfg.pos_grid;
    let mut v = vec![
        spec("cls_token".into(), &[1, 1, d], Init::Normal(0.02)),
        spec("pos_embed".into(), &[1, 1 + m * m, d], Init::Normal(0.02)),
        spec(
            "patch_embed.proj.weight".into(),
            &[d, 3, p, p],
            Init::Normal((1.0 / (3 * p * p) as f64).sqrt()),
        ),
        spec("patch_embed.proj.bias".into(), &[d], Init::Zeros),
    ];
    for i in 0..cfg.depth {
        let b = format!("blocks.{i}");
        norm(&mut v, &format!("{b}.norm1"), d);
        lin(&mut v, &format!("{b}.attn.qkv"), d, 3 * d);
        lin(&mut v, &format!("{b}.attn.proj"), d, d);
        v.push(spec(format!("{b}.ls1.gamma"), &[d], Init::Const(1.0)));
        norm(&mut v, &format!("{b}.norm2"), d);
        lin(&mut v, &format!("{b}.mlp.fc1"), d, cfg.mlp_hidden());
        lin(&mut v, &format!("{b}.mlp.fc2"), cfg.mlp_hidden(), d);
        v.push(spec(format!("{b}.ls2.gamma"), &[d], Init::Const(1.0)));
    }
    norm(&mut v, "norm", d);
    v
}

fn conv(out: &mut Vec<ParamSpec>, prefix: &str, inp: usize, o: usize) {
    out.push(spec(
        format!("{prefix}.weight"),
        &[o, inp, 3, 3],
        Init::Normal((2.0 / (9 * inp) as f64).sqrt()),
    ));
    out.push(spec(format!("{prefix}.bias"), &[o], Init::Zeros));
}

/// Every decoder tensor (all under `decoder.`).
pub fn decoder_specs(cfg: &SegmenterConfig) -> Vec<ParamSpec> {
    let d = &cfg.decoder;
    let k = cfg.num_classes();
    let feat_in = cfg.backbone.embed_dim * cfg.feature_layers.len();
    let mut v = Vec::new();
    v.push(spec(
        "decoder.proj.weight".into(),
        &[d.feat_channels, feat_in],
        Init::Normal((2.0 / feat_in as f64).sqrt()),
    ));
    v.push(spec(
        "decoder.proj.bias".into(),
        &[d.feat_channels],
        Init::Zeros,
    ));
    lin(&mut v, "decoder.patch_logits", d.feat_channels, k);
    conv(&mut v, "decoder.stem1", 3, d.stem_channels);
    conv(&mut v, "decoder.stem2", d.stem_channels, d.stem_channels);
    conv(
        &mut v,
        "decoder.fuse",
        d.feat_channels + d.stem_channels,
        d.fuse_channels,
    );
    lin(&mut v, "decoder.classifier", d.fuse_channels, k);
    v
}

/// All parameters of a segmenter: backbone then decoder.
pub fn segmenter_specs(cfg: &SegmenterConfig) -> Vec<ParamSpec> {
    let mut v = backbone_specs(&cfg.backbone);
    v.extend(decoder_specs(cfg));
    v
}

/// Draws every parameter from its [`Init`] with a seeded generator (same seed, same tensors).
///
/// # Errors
/// Tensor errors only.
pub fn init_params(specs: &[ParamSpec], seed: u64, dev: &Device) -> Result<TensorMap> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut map = HashMap::new();
    for s in specs {
        let n: usize = s.shape.iter().product();
        let data: Vec<f32> = match s.init {
            Init::Zeros => vec![0.0; n],
            Init::Const(c) => vec![c as f32; n],
            Init::Normal(std) => (0..n)
                .map(|_| loop {
                    // Box-Muller, rejecting beyond two deviations.
                    let u1: f64 = rng.random::<f64>().max(1e-12);
                    let u2: f64 = rng.random();
                    let z = (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos();
                    if z.abs() <= 2.0 {
                        break (z * std) as f32;
                    }
                })
                .collect(),
        };
        map.insert(
            s.name.clone(),
            Tensor::from_vec(data, s.shape.as_slice(), dev)?,
        );
    }
    Ok(map)
}

/// Tensor naming of a DINOv2 weight file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum NamingScheme {
    /// `facebookresearch/dinov2` (`cls_token`, `blocks.0.attn.qkv.weight`, ...), as in
    /// candle's `dinov2_vits14.safetensors`.
    Original,
    /// Hugging Face `transformers` (`embeddings.cls_token`,
    /// `encoder.layer.0.attention.attention.query.weight`, ...), as in `facebook/dinov2-small`
    /// and in every file `save_pretrained` writes, also from transformers 5.
    HuggingFace,
    /// The module names of transformers ≥ 5 (`encoder.layer.0.attention.q_proj.weight`,
    /// `...attention.o_proj.weight`; the rest as [`NamingScheme::HuggingFace`]), which a file
    /// written straight from the model's `state_dict()` carries.
    Transformers5,
}

impl NamingScheme {
    /// The position-embedding interpolation offset of the code these weights come from: 0.1
    /// for the original release, 0 for transformers (which resizes to the target size).
    pub fn interpolate_offset(self) -> f64 {
        match self {
            Self::Original => crate::config::ORIGINAL_INTERPOLATE_OFFSET,
            Self::HuggingFace | Self::Transformers5 => {
                crate::config::HUGGING_FACE_INTERPOLATE_OFFSET
            }
        }
    }
}

impl core::fmt::Display for NamingScheme {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Original => "original DINOv2",
            Self::HuggingFace => "Hugging Face",
            Self::Transformers5 => "Hugging Face transformers >= 5 module",
        })
    }
}

/// One way a weight file differs from what the configuration needs.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum TensorProblem {
    /// A tensor the configuration needs is not in the file.
    Missing {
        /// Its name in the file's naming.
        name: String,
        /// The shape it should have.
        expected: Vec<usize>,
    },
    /// The file holds a tensor the configuration has no place for.
    Unexpected {
        /// Its name.
        name: String,
        /// Its shape in the file.
        shape: Vec<usize>,
    },
    /// A tensor has another shape than the configuration needs.
    MisShaped {
        /// Its name.
        name: String,
        /// Its shape in the file.
        found: Vec<usize>,
        /// The shape the configuration needs.
        expected: Vec<usize>,
    },
}

impl TensorProblem {
    /// The tensor's name (in the file's naming).
    pub fn name(&self) -> &str {
        match self {
            Self::Missing { name, .. }
            | Self::Unexpected { name, .. }
            | Self::MisShaped { name, .. } => name,
        }
    }
}

impl core::fmt::Display for TensorProblem {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Missing { name, expected } => write!(f, "missing `{name}` {expected:?}"),
            Self::Unexpected { name, shape } => write!(f, "extra `{name}` {shape:?}"),
            Self::MisShaped {
                name,
                found,
                expected,
            } => write!(
                f,
                "mis-shaped `{name}`: {found:?} in the file, {expected:?} expected"
            ),
        }
    }
}

/// Tensors a DINOv2 file may carry that a backbone does not use (mask token, classifier).
fn ignorable(scheme: NamingScheme, name: &str) -> bool {
    match scheme {
        NamingScheme::Original => name == "mask_token" || name.starts_with("head."),
        NamingScheme::HuggingFace | NamingScheme::Transformers5 => {
            name == "embeddings.mask_token" || name.starts_with("classifier.")
        }
    }
}

/// The name(s) of a canonical backbone tensor in `scheme`; `qkv` splits into three in both
/// Hugging Face namings.
fn scheme_names(canonical: &str, scheme: NamingScheme) -> Vec<String> {
    if scheme == NamingScheme::Original {
        return vec![canonical.to_string()];
    }
    let v5 = scheme == NamingScheme::Transformers5;
    let fixed = match canonical {
        "cls_token" => Some("embeddings.cls_token"),
        "pos_embed" => Some("embeddings.position_embeddings"),
        "patch_embed.proj.weight" => Some("embeddings.patch_embeddings.projection.weight"),
        "patch_embed.proj.bias" => Some("embeddings.patch_embeddings.projection.bias"),
        "norm.weight" => Some("layernorm.weight"),
        "norm.bias" => Some("layernorm.bias"),
        _ => None,
    };
    if let Some(f) = fixed {
        return vec![f.to_string()];
    }
    let Some(rest) = canonical.strip_prefix("blocks.") else {
        return vec![canonical.to_string()];
    };
    let (i, tail) = rest.split_once('.').unwrap_or((rest, ""));
    let l = format!("encoder.layer.{i}");
    let (module, wb) = match tail.rsplit_once('.') {
        Some((m, wb @ ("weight" | "bias"))) => (m, wb),
        _ => (tail, ""),
    };
    match (module, v5) {
        ("attn.qkv", false) => ["query", "key", "value"]
            .iter()
            .map(|q| format!("{l}.attention.attention.{q}.{wb}"))
            .collect(),
        ("attn.qkv", true) => ["q_proj", "k_proj", "v_proj"]
            .iter()
            .map(|q| format!("{l}.attention.{q}.{wb}"))
            .collect(),
        ("attn.proj", false) => vec![format!("{l}.attention.output.dense.{wb}")],
        ("attn.proj", true) => vec![format!("{l}.attention.o_proj.{wb}")],
        _ => match tail {
            "ls1.gamma" => vec![format!("{l}.layer_scale1.lambda1")],
            "ls2.gamma" => vec![format!("{l}.layer_scale2.lambda1")],
            other => vec![format!("{l}.{other}")],
        },
    }
}

/// Renames canonical backbone tensors to `scheme` (splitting `qkv` for both Hugging Face
/// namings).
///
/// # Errors
/// Tensor errors only.
pub fn to_scheme(map: &TensorMap, scheme: NamingScheme) -> Result<TensorMap> {
    let mut out = HashMap::new();
    for (name, t) in map {
        let names = scheme_names(name, scheme);
        if let [only] = names.as_slice() {
            out.insert(only.clone(), t.clone());
        } else {
            let part = t.dim(0)? / names.len();
            for (k, n) in names.into_iter().enumerate() {
                out.insert(n, t.narrow(0, k * part, part)?.contiguous()?);
            }
        }
    }
    Ok(out)
}

/// Renames canonical backbone tensors to the Hugging Face scheme (splitting `qkv`).
///
/// # Errors
/// Tensor errors only.
pub fn to_hugging_face(map: &TensorMap) -> Result<TensorMap> {
    to_scheme(map, NamingScheme::HuggingFace)
}

fn expect_in_scheme(specs: &[ParamSpec], scheme: NamingScheme) -> BTreeMap<String, Vec<usize>> {
    let mut want = BTreeMap::new();
    for s in specs {
        let names = scheme_names(&s.name, scheme);
        let mut shape = s.shape.clone();
        if let Some(first) = shape.first_mut() {
            *first /= names.len();
        }
        for n in names {
            want.insert(n, shape.clone());
        }
    }
    want
}

/// Compares a file's tensors with what the configuration needs; lists every missing, extra
/// and mis-shaped tensor.
fn check_names(
    path: &Path,
    scheme: NamingScheme,
    file: &TensorMap,
    want: &BTreeMap<String, Vec<usize>>,
    allow_ignorable: bool,
) -> Result<()> {
    let mut problems = Vec::new();
    for (n, shape) in want {
        match file.get(n) {
            None => problems.push(TensorProblem::Missing {
                name: n.clone(),
                expected: shape.clone(),
            }),
            Some(t) if t.dims() != shape.as_slice() => problems.push(TensorProblem::MisShaped {
                name: n.clone(),
                found: t.dims().to_vec(),
                expected: shape.clone(),
            }),
            Some(_) => {}
        }
    }
    let mut extra: Vec<(&String, &Tensor)> = file
        .iter()
        .filter(|(n, _)| !(want.contains_key(*n) || (allow_ignorable && ignorable(scheme, n))))
        .collect();
    extra.sort_by_key(|(n, _)| *n);
    problems.extend(extra.into_iter().map(|(n, t)| TensorProblem::Unexpected {
        name: n.clone(),
        shape: t.dims().to_vec(),
    }));
    if problems.is_empty() {
        return Ok(());
    }
    Err(SegmentError::WeightsMismatch {
        path: path.to_path_buf(),
        scheme,
        problems,
    })
}

/// Reads a safetensors file as f32 tensors.
///
/// # Errors
/// [`SegmentError::Io`] if missing, [`SegmentError::Parse`] if not a safetensors file.
pub fn read_safetensors(path: &Path, dev: &Device) -> Result<TensorMap> {
    if !path.is_file() {
        return Err(SegmentError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such weight file"),
        ));
    }
    let raw = candle_core::safetensors::load(path, dev)
        .map_err(|e| SegmentError::parse(path, format!("not a readable safetensors file: {e}")))?;
    raw.into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect()
}

/// Detects the naming scheme of a DINOv2 tensor table (a `dinov2.` prefix, as in
/// `Dinov2ForImageClassification`, is stripped first). A Hugging Face table with any
/// `attention.q_proj` / `attention.o_proj` tensor is [`NamingScheme::Transformers5`].
pub fn detect_scheme(map: &TensorMap) -> Option<NamingScheme> {
    if map.contains_key("embeddings.cls_token") || map.contains_key("dinov2.embeddings.cls_token") {
        let v5 = map.keys().any(|k| {
            k.starts_with("encoder.layer.") || k.starts_with("dinov2.encoder.layer.")
        } && (k.contains(".attention.q_proj.") || k.contains(".attention.o_proj.")));
        Some(if v5 {
            NamingScheme::Transformers5
        } else {
            NamingScheme::HuggingFace
        })
    } else if map.contains_key("cls_token") {
        Some(NamingScheme::Original)
    } else {
        None
    }
}

/// Backbone tensors read from a DINOv2 weight file, in canonical names, with the naming the
/// file used (which decides the position-embedding convention).
#[derive(Debug, Clone)]
pub struct BackboneFile {
    /// The tensors in canonical (original DINOv2) names.
    pub params: TensorMap,
    /// The file's naming.
    pub scheme: NamingScheme,
}

impl BackboneFile {
    /// `cfg` with the interpolation offset decided: kept when set, else the one of the
    /// file's naming ([`NamingScheme::interpolate_offset`]).
    pub fn config_for(&self, cfg: &VitConfig) -> VitConfig {
        let mut cfg = cfg.clone();
        cfg.interpolate_offset
            .get_or_insert(self.scheme.interpolate_offset());
        cfg
    }
}

/// Reads DINOv2 backbone weights (any [`NamingScheme`]) from a local safetensors file,
/// checks they match `cfg` exactly, and returns them in canonical names with the naming
/// found. Nothing is downloaded.
///
/// The mask token and an ImageNet classifier head, when present, are ignored; every other
/// unexpected tensor is an error.
///
/// # Errors
/// [`SegmentError::UnknownNaming`], [`SegmentError::WeightsMismatch`] listing each missing,
/// extra or mis-shaped tensor, or a read error naming the file.
pub fn read_backbone(
    path: impl AsRef<Path>,
    cfg: &VitConfig,
    dev: &Device,
) -> Result<BackboneFile> {
    let path = path.as_ref();
    cfg.validate()?;
    let mut file = read_safetensors(path, dev)?;
    let scheme = detect_scheme(&file).ok_or_else(|| SegmentError::UnknownNaming {
        path: path.to_path_buf(),
    })?;
    if scheme != NamingScheme::Original && file.contains_key("dinov2.embeddings.cls_token") {
        file = file
            .into_iter()
            .map(|(k, v)| match k.strip_prefix("dinov2.") {
                Some(s) => (s.to_string(), v),
                None => (k, v),
            })
            .collect();
    }
    let specs = backbone_specs(cfg);
    let want = expect_in_scheme(&specs, scheme);
    check_names(path, scheme, &file, &want, true)?;
    let mut params = HashMap::new();
    for s in &specs {
        let names = scheme_names(&s.name, scheme);
        let mut parts = Vec::with_capacity(names.len());
        for n in names {
            // Checked above; a miss here would be a naming bug, reported as the file's.
            let t = file
                .remove(&n)
                .ok_or_else(|| SegmentError::WeightsMismatch {
                    path: path.to_path_buf(),
                    scheme,
                    problems: vec![TensorProblem::Missing {
                        name: n.clone(),
                        expected: s.shape.clone(),
                    }],
                })?;
            parts.push(t);
        }
        let t = match parts.as_slice() {
            [only] => only.clone(),
            _ => Tensor::cat(&parts, 0)?,
        };
        params.insert(s.name.clone(), t);
    }
    Ok(BackboneFile { params, scheme })
}

/// [`read_backbone`] without the naming: the tensors alone. A model built from them with a
/// configuration whose `interpolate_offset` is `None` uses 0.1, whatever the file's
/// naming; [`read_backbone`] + [`BackboneFile::config_for`] (or [`crate::Vit::load`],
/// [`crate::Segmenter::with_backbone`]) follow the file.
///
/// # Errors
/// As [`read_backbone`].
pub fn load_backbone(path: impl AsRef<Path>, cfg: &VitConfig, dev: &Device) -> Result<TensorMap> {
    Ok(read_backbone(path, cfg, dev)?.params)
}

/// Loads a full segmenter parameter file (canonical names) and checks it holds exactly the
/// parameters of `cfg`.
///
/// # Errors
/// As [`load_backbone`].
pub fn load_segmenter_params(
    path: impl AsRef<Path>,
    cfg: &SegmenterConfig,
    dev: &Device,
) -> Result<TensorMap> {
    let path = path.as_ref();
    let file = read_safetensors(path, dev)?;
    let want = expect_in_scheme(&segmenter_specs(cfg), NamingScheme::Original);
    check_names(path, NamingScheme::Original, &file, &want, false)?;
    Ok(file)
}

/// Writes tensors to a safetensors file.
///
/// # Errors
/// [`SegmentError::Io`] naming the file.
pub fn save_safetensors(map: &TensorMap, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    candle_core::safetensors::save(map, path)
        .map_err(|e| SegmentError::io(path, std::io::Error::other(e.to_string())))
}
