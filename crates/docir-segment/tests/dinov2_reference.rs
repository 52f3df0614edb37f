//! The backbone against PyTorch + transformers on a tiny random DINOv2, without Python: the
//! weights (three namings) and the reference outputs are files in `tests/fixtures/`, written
//! by `scripts/dinov2_reference.py` (its header says how to regenerate them). Both inputs are
//! off the trained 4x4 patch grid (5x5 and 3x6), so the position-embedding convention shows.

use std::path::{Path, PathBuf};

use candle_core::{Device, IndexOp, Tensor};
use docir_segment::weights::read_safetensors;
use docir_segment::{
    read_backbone, ClassKind, ClassList, DecoderConfig, NamingScheme, Segmenter, SegmenterConfig,
    TensorMap, Vit, VitConfig,
};

/// Largest absolute difference allowed from the PyTorch outputs (values are of order 1-10).
const TOL: f32 = 1e-4;
const SIZES: [&str; 2] = ["70x70", "42x84"];

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The model's shape, read from the transformers config the script saved.
fn config() -> VitConfig {
    let text = std::fs::read_to_string(fixture("dinov2_tiny_config.json")).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    let int = |k: &str| j[k].as_u64().unwrap_or_else(|| panic!("{k}")) as usize;
    assert_eq!(j["hidden_act"], "gelu");
    assert_eq!(j["use_swiglu_ffn"], false);
    assert_eq!(j["qkv_bias"], true);
    let grid = int("image_size") / int("patch_size");
    VitConfig {
        patch_size: int("patch_size"),
        embed_dim: int("hidden_size"),
        depth: int("num_hidden_layers"),
        num_heads: int("num_attention_heads"),
        mlp_ratio: j["mlp_ratio"].as_f64().unwrap(),
        pos_grid: grid,
        layer_norm_eps: j["layer_norm_eps"].as_f64().unwrap(),
        interpolate_offset: None,
    }
}

fn expected() -> TensorMap {
    read_safetensors(&fixture("dinov2_tiny_expected.safetensors"), &Device::Cpu).unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The largest difference of any block output (all tokens) and of the normalised patch
/// tokens of the last block from the reference outputs of `convention`, over both sizes.
fn worst_error(vit: &Vit, convention: &str, exp: &TensorMap) -> f32 {
    let depth = vit.depth();
    let p = vit.config().patch_size;
    let mut worst = 0f32;
    for size in SIZES {
        let x = &exp[&format!("input.{size}")];
        let (_, _, h, w) = x.dims4().unwrap();
        let layers: Vec<usize> = (0..depth).collect();
        let tokens = vit.embed(x).unwrap();
        let (_, blocks) = vit.run_blocks(&tokens, 0, depth, &layers).unwrap();
        for (i, out) in blocks {
            let want = &exp[&format!("{convention}.{size}.block.{i}")];
            worst = worst.max(max_abs_diff(&out, want));
        }
        let feats = vit.features(x, &[depth - 1]).unwrap();
        let last = &exp[&format!("{convention}.{size}.last_hidden_state")];
        let (b, _, d) = last.dims3().unwrap();
        let want = last
            .i((.., 1.., ..))
            .unwrap()
            .reshape((b, h / p, w / p, d))
            .unwrap();
        worst = worst.max(max_abs_diff(&feats[0], &want));
    }
    worst
}

/// The error on the fused CPU kernels and on candle's own ops.
fn both_paths(path: &Path, cfg: &VitConfig, convention: &str, exp: &TensorMap) -> [f32; 2] {
    let fused = Vit::load(cfg, path, &Device::Cpu).unwrap();
    let plain = Vit::load(cfg, path, &Device::Cpu)
        .unwrap()
        .with_fused_kernels(false);
    [
        worst_error(&fused, convention, exp),
        worst_error(&plain, convention, exp),
    ]
}

#[test]
fn original_release_names_match_the_original_convention() {
    let cfg = config();
    let exp = expected();
    let path = fixture("dinov2_tiny_original.safetensors");
    let file = read_backbone(&path, &cfg, &Device::Cpu).unwrap();
    assert_eq!(file.scheme, NamingScheme::Original);
    let vit = Vit::load(&cfg, &path, &Device::Cpu).unwrap();
    assert_eq!(vit.config().interpolate_offset, Some(0.1));
    for e in both_paths(&path, &cfg, "original", &exp) {
        assert!(e <= TOL, "max |difference| {e}");
    }
}

#[test]
fn hugging_face_names_match_transformers() {
    let cfg = config();
    let exp = expected();
    for (name, scheme) in [
        ("dinov2_tiny_hf.safetensors", NamingScheme::HuggingFace),
        (
            "dinov2_tiny_transformers5.safetensors",
            NamingScheme::Transformers5,
        ),
    ] {
        let path = fixture(name);
        let file = read_backbone(&path, &cfg, &Device::Cpu).unwrap();
        assert_eq!(file.scheme, scheme, "{name}");
        let vit = Vit::load(&cfg, &path, &Device::Cpu).unwrap();
        assert_eq!(vit.config().interpolate_offset, Some(0.0), "{name}");
        for e in both_paths(&path, &cfg, "hf", &exp) {
            assert!(e <= TOL, "{name}: max |difference| {e}");
        }
    }
}

#[test]
fn the_setting_overrides_the_weights_origin() {
    let exp = expected();
    let orig = fixture("dinov2_tiny_original.safetensors");
    let hf = fixture("dinov2_tiny_hf.safetensors");
    let as_hf = config().with_interpolate_offset(Some(0.0));
    let as_orig = config().with_interpolate_offset(Some(0.1));
    for e in both_paths(&orig, &as_hf, "hf", &exp) {
        assert!(e <= TOL, "original names, offset 0: {e}");
    }
    for e in both_paths(&hf, &as_orig, "original", &exp) {
        assert!(e <= TOL, "Hugging Face names, offset 0.1: {e}");
    }
    // The fixtures tell the conventions apart: the wrong one is far off.
    let [wrong, _] = both_paths(&hf, &as_orig, "hf", &exp);
    assert!(wrong > 1e-2, "conventions differ by only {wrong}");
}

#[test]
fn a_segmenter_built_on_hugging_face_weights_gives_transformers_features() {
    let cfg = config();
    let exp = expected();
    let classes = ClassList::new([
        ("background".to_string(), ClassKind::Background, [0, 0, 0]),
        ("robot".to_string(), ClassKind::Robot, [255, 200, 0]),
    ])
    .unwrap();
    let last = cfg.depth - 1;
    let scfg = SegmenterConfig {
        backbone: cfg,
        input_width: 84,
        input_height: 42,
        feature_layers: vec![last],
        decoder: DecoderConfig::default(),
        mean: docir_segment::IMAGENET_MEAN,
        std: docir_segment::IMAGENET_STD,
        classes,
    };
    let path = fixture("dinov2_tiny_transformers5.safetensors");
    let seg = Segmenter::with_backbone(scfg, &path, 0, &Device::Cpu).unwrap();
    assert_eq!(seg.config().backbone.interpolate_offset, Some(0.0));
    let x = &exp["input.42x84"];
    let got = seg.features(x).unwrap().remove(0);
    let want = exp["hf.42x84.last_hidden_state"]
        .i((.., 1.., ..))
        .unwrap()
        .reshape(got.dims())
        .unwrap();
    let e = max_abs_diff(&got, &want);
    assert!(e <= TOL, "max |difference| {e}");
}
