//! Cross-module tests: the backbone, weight loading in both namings, checkpoints.

use candle_core::{Device, IndexOp, Tensor};

use crate::weights::{self, backbone_specs, init_params, to_hugging_face, to_scheme};
use crate::*;

pub(crate) fn tiny_vit() -> VitConfig {
    VitConfig {
        patch_size: 4,
        embed_dim: 16,
        depth: 2,
        num_heads: 2,
        mlp_ratio: 2.0,
        pos_grid: 4,
        layer_norm_eps: 1e-6,
        interpolate_offset: None,
    }
}

pub(crate) fn tiny_classes() -> ClassList {
    ClassList::new([
        ("background".to_string(), ClassKind::Background, [0, 0, 0]),
        ("robot".to_string(), ClassKind::Robot, [255, 200, 0]),
        ("red".to_string(), ClassKind::Object, [255, 0, 0]),
    ])
    .unwrap()
}

pub(crate) fn tiny_config() -> SegmenterConfig {
    SegmenterConfig {
        backbone: tiny_vit(),
        input_width: 16,
        input_height: 16,
        feature_layers: vec![0, 1],
        decoder: DecoderConfig {
            feat_channels: 8,
            stem_channels: 4,
            fuse_channels: 8,
        },
        mean: IMAGENET_MEAN,
        std: IMAGENET_STD,
        classes: tiny_classes(),
    }
}

pub(crate) fn tmp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("docir-seg-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub(crate) fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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

fn vit(seed: u64) -> Vit {
    let map = init_params(&backbone_specs(&tiny_vit()), seed, &Device::Cpu).unwrap();
    Vit::new(&tiny_vit(), &map).unwrap()
}

#[test]
fn batch_of_two_equals_two_batches_of_one() {
    let v = vit(1);
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (1, 3, 12, 20), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (1, 3, 12, 20), &dev).unwrap();
    let ab = Tensor::cat(&[&a, &b], 0).unwrap();
    let fab = v.features(&ab, &[0, 1]).unwrap();
    let fa = v.features(&a, &[0, 1]).unwrap();
    let fb = v.features(&b, &[0, 1]).unwrap();
    for l in 0..2 {
        assert_eq!(fab[l].dims(), &[2, 3, 5, 16]);
        assert!(max_abs_diff(&fab[l].i(0..1).unwrap(), &fa[l]) < 1e-5);
        assert!(max_abs_diff(&fab[l].i(1..2).unwrap(), &fb[l]) < 1e-5);
    }
    // Different inputs give different features (the test can fail).
    assert!(max_abs_diff(&fa[1], &fb[1]) > 1e-3);
}

#[test]
fn non_square_grid_has_rows_along_height() {
    let v = vit(2);
    let x = Tensor::zeros((1, 3, 8, 24), candle_core::DType::F32, &Device::Cpu).unwrap();
    let f = v.features(&x, &[1]).unwrap();
    assert_eq!(
        f[0].dims(),
        &[1, 2, 6, 16],
        "rows = H/p = 2, cols = W/p = 6"
    );
    assert!(v
        .features(
            &Tensor::zeros((1, 3, 9, 8), candle_core::DType::F32, &Device::Cpu).unwrap(),
            &[0]
        )
        .is_err());
}

#[test]
fn position_embedding_interpolation_keeps_rows_and_columns_apart() {
    // Channel 0 holds the row index, channel 1 the column index of the stored 4x4 grid; after
    // resizing to 3x7, channel 0 must vary down the rows only and channel 1 along the columns.
    let cfg = tiny_vit();
    let dev = Device::Cpu;
    let mut map = init_params(&backbone_specs(&cfg), 3, &dev).unwrap();
    let m = cfg.pos_grid;
    let d = cfg.embed_dim;
    let mut pos = vec![0f32; (1 + m * m) * d];
    for r in 0..m {
        for c in 0..m {
            let t = 1 + r * m + c;
            pos[t * d] = r as f32;
            pos[t * d + 1] = c as f32;
        }
    }
    map.insert(
        "pos_embed".into(),
        Tensor::from_vec(pos, (1, 1 + m * m, d), &dev).unwrap(),
    );
    let v = Vit::new(&cfg, &map).unwrap();
    let (rows, cols) = (3, 7);
    let p = v.interpolate_pos_embed(rows, cols).unwrap();
    assert_eq!(p.dims(), &[1, 1 + rows * cols, d]);
    let p: Vec<Vec<f32>> = p.squeeze(0).unwrap().to_vec2().unwrap();
    let at = |r: usize, c: usize, ch: usize| p[1 + r * cols + c][ch];
    for r in 0..rows {
        for c in 0..cols {
            assert!(
                (at(r, c, 0) - at(r, 0, 0)).abs() < 1e-4,
                "row channel varies along a row"
            );
            assert!(
                (at(r, c, 1) - at(0, c, 1)).abs() < 1e-4,
                "col channel varies down a column"
            );
        }
    }
    for r in 1..rows {
        assert!(at(r, 0, 0) > at(r - 1, 0, 0));
    }
    for c in 1..cols {
        assert!(at(0, c, 1) > at(0, c - 1, 1));
    }
    // Same grid: identity (DINOv2 skips interpolation).
    let same = v.interpolate_pos_embed(m, m).unwrap();
    assert!(max_abs_diff(&same, &map["pos_embed"]) == 0.0);
}

#[test]
fn original_and_hugging_face_files_load_to_the_same_model() {
    let dev = Device::Cpu;
    let cfg = tiny_vit();
    let map = init_params(&backbone_specs(&cfg), 4, &dev).unwrap();
    let dir = tmp_dir("namings");
    let mut orig = map.clone();
    // Real files carry a mask token and a classifier; both are ignored.
    orig.insert(
        "mask_token".into(),
        Tensor::zeros((1, 16), candle_core::DType::F32, &dev).unwrap(),
    );
    weights::save_safetensors(&orig, dir.join("orig.safetensors")).unwrap();
    let mut hf = to_hugging_face(&map).unwrap();
    assert!(hf.contains_key("encoder.layer.1.attention.attention.value.bias"));
    assert!(hf.contains_key("encoder.layer.0.layer_scale2.lambda1"));
    assert!(hf.contains_key("embeddings.patch_embeddings.projection.weight"));
    hf.insert(
        "embeddings.mask_token".into(),
        Tensor::zeros((1, 16), candle_core::DType::F32, &dev).unwrap(),
    );
    weights::save_safetensors(&hf, dir.join("hf.safetensors")).unwrap();
    let v5 = to_scheme(&map, NamingScheme::Transformers5).unwrap();
    assert!(v5.contains_key("encoder.layer.1.attention.k_proj.weight"));
    assert!(v5.contains_key("encoder.layer.0.attention.o_proj.bias"));
    weights::save_safetensors(&v5, dir.join("v5.safetensors")).unwrap();
    let a = read_backbone(dir.join("orig.safetensors"), &cfg, &dev).unwrap();
    let b = read_backbone(dir.join("hf.safetensors"), &cfg, &dev).unwrap();
    let c = read_backbone(dir.join("v5.safetensors"), &cfg, &dev).unwrap();
    assert_eq!(a.scheme, NamingScheme::Original);
    assert_eq!(b.scheme, NamingScheme::HuggingFace);
    assert_eq!(c.scheme, NamingScheme::Transformers5);
    // One offset for all three, so only the tensors are compared here.
    let fixed = cfg.clone().with_interpolate_offset(Some(0.1));
    let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 12), &dev).unwrap();
    let feats = |m: &TensorMap| Vit::new(&fixed, m).unwrap().features(&x, &[1]).unwrap();
    let f0 = feats(&map);
    for f in [feats(&a.params), feats(&b.params), feats(&c.params)] {
        assert!(max_abs_diff(&f[0], &f0[0]) < 1e-6);
    }
}

#[test]
fn interpolation_offset_follows_the_weights_unless_set() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let map = init_params(&backbone_specs(&cfg.backbone), 12, &dev).unwrap();
    let dir = tmp_dir("offset");
    let files = [
        ("orig", map.clone(), 0.1),
        ("hf", to_hugging_face(&map).unwrap(), 0.0),
        (
            "v5",
            to_scheme(&map, NamingScheme::Transformers5).unwrap(),
            0.0,
        ),
    ];
    for (name, tensors, want) in &files {
        let path = dir.join(format!("{name}.safetensors"));
        weights::save_safetensors(tensors, &path).unwrap();
        let s = Segmenter::with_backbone(cfg.clone(), &path, 0, &dev).unwrap();
        assert_eq!(
            s.config().backbone.interpolate_offset,
            Some(*want),
            "{name}"
        );
        assert_eq!(s.backbone().config().interpolate_offset, Some(*want));
        let v = Vit::load(&cfg.backbone, &path, &dev).unwrap();
        assert_eq!(v.config().interpolate_offset, Some(*want), "{name}");
        // A value in the configuration wins over the file's.
        let forced = SegmenterConfig {
            backbone: cfg.backbone.clone().with_interpolate_offset(Some(0.25)),
            ..cfg.clone()
        };
        let s = Segmenter::with_backbone(forced, &path, 0, &dev).unwrap();
        assert_eq!(s.config().backbone.interpolate_offset, Some(0.25));
    }
    // Off the stored grid the two conventions give other embeddings, so the setting matters.
    let orig = Vit::new(
        &cfg.backbone.clone().with_interpolate_offset(Some(0.1)),
        &map,
    )
    .unwrap();
    let hf = Vit::new(
        &cfg.backbone.clone().with_interpolate_offset(Some(0.0)),
        &map,
    )
    .unwrap();
    let d = max_abs_diff(
        &orig.interpolate_pos_embed(3, 6).unwrap(),
        &hf.interpolate_pos_embed(3, 6).unwrap(),
    );
    assert!(d > 1e-3, "{d}");
    // Without a file the offset is the one before the setting existed.
    let r = Segmenter::random(cfg.clone(), 1, &dev).unwrap();
    assert_eq!(r.config().backbone.interpolate_offset, Some(0.1));
    let bad = cfg.backbone.clone().with_interpolate_offset(Some(1.5));
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("interpolate_offset"));
}

#[test]
fn checkpoints_store_the_offset_and_old_ones_keep_theirs() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let dir = tmp_dir("ckpt-offset");
    let map = init_params(&backbone_specs(&cfg.backbone), 13, &dev).unwrap();
    let hf = dir.join("hf.safetensors");
    weights::save_safetensors(&to_hugging_face(&map).unwrap(), &hf).unwrap();
    let s = Segmenter::with_backbone(cfg.clone(), &hf, 0, &dev).unwrap();
    let ck = dir.join("ck");
    s.save(&ck).unwrap();
    let text = std::fs::read_to_string(ck.join(CONFIG_FILE)).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        json["backbone"]["interpolate_offset"],
        serde_json::json!(0.0)
    );
    let t = Segmenter::load(&ck, &dev).unwrap();
    assert_eq!(t.config().backbone.interpolate_offset, Some(0.0));
    // A 3x6 patch grid is not the stored 4x4 one, so the features change if the offset does.
    let x = Tensor::randn(0f32, 1.0, (1, 3, 12, 24), &dev).unwrap();
    let grid = |m: &Segmenter| m.features(&x).unwrap().remove(1);
    assert!(max_abs_diff(&grid(&s), &grid(&t)) == 0.0);
    // A checkpoint written before the field existed has none: it loads with offset 0.1.
    let mut old = json.clone();
    old["backbone"]
        .as_object_mut()
        .unwrap()
        .remove("interpolate_offset");
    std::fs::write(ck.join(CONFIG_FILE), old.to_string()).unwrap();
    let u = Segmenter::load(&ck, &dev).unwrap();
    assert_eq!(u.config().backbone.interpolate_offset, Some(0.1));
    let before = Vit::new(
        &cfg.backbone.clone().with_interpolate_offset(Some(0.1)),
        &u.params().clone(),
    )
    .unwrap();
    let xb = before.features(&x, &[1]).unwrap();
    assert!(max_abs_diff(&xb[0], &grid(&u)) == 0.0);
    assert!(max_abs_diff(&grid(&u), &grid(&t)) > 1e-4);
}

#[test]
fn mismatched_weight_files_name_the_tensors() {
    let dev = Device::Cpu;
    let cfg = tiny_vit();
    let dir = tmp_dir("mismatch");
    let mut map = init_params(&backbone_specs(&cfg), 5, &dev).unwrap();
    map.remove("blocks.1.mlp.fc2.bias");
    map.insert(
        "blocks.0.ls1.gamma".into(),
        Tensor::ones(7, candle_core::DType::F32, &dev).unwrap(),
    );
    map.insert(
        "surprise".into(),
        Tensor::ones(2, candle_core::DType::F32, &dev).unwrap(),
    );
    let p = dir.join("bad.safetensors");
    weights::save_safetensors(&map, &p).unwrap();
    let err = load_backbone(&p, &cfg, &dev).unwrap_err();
    let SegmentError::WeightsMismatch {
        scheme, problems, ..
    } = &err
    else {
        panic!("{err}");
    };
    assert_eq!(*scheme, NamingScheme::Original);
    assert!(problems.contains(&TensorProblem::Missing {
        name: "blocks.1.mlp.fc2.bias".into(),
        expected: vec![16],
    }));
    assert!(problems.contains(&TensorProblem::MisShaped {
        name: "blocks.0.ls1.gamma".into(),
        found: vec![7],
        expected: vec![16],
    }));
    assert!(problems.contains(&TensorProblem::Unexpected {
        name: "surprise".into(),
        shape: vec![2],
    }));
    assert_eq!(problems.len(), 3);
    let e = err.to_string();
    assert!(e.contains("bad.safetensors"), "{e}");
    assert!(e.contains("missing `blocks.1.mlp.fc2.bias`"), "{e}");
    assert!(e.contains("mis-shaped `blocks.0.ls1.gamma`: [7]"), "{e}");
    assert!(e.contains("extra `surprise`"), "{e}");
    // HF file with a missing query: named in HF terms.
    let mut hf = to_hugging_face(&init_params(&backbone_specs(&cfg), 5, &dev).unwrap()).unwrap();
    hf.remove("encoder.layer.0.attention.attention.query.weight");
    let p = dir.join("badhf.safetensors");
    weights::save_safetensors(&hf, &p).unwrap();
    let e = load_backbone(&p, &cfg, &dev).unwrap_err().to_string();
    assert!(
        e.contains("missing `encoder.layer.0.attention.attention.query.weight`"),
        "{e}"
    );
    // transformers >= 5 names with the key projection missing and a legacy name mixed in.
    let mut v5 = to_scheme(
        &init_params(&backbone_specs(&cfg), 5, &dev).unwrap(),
        NamingScheme::Transformers5,
    )
    .unwrap();
    let k = v5.remove("encoder.layer.1.attention.k_proj.bias").unwrap();
    v5.insert("encoder.layer.1.attention.attention.key.bias".into(), k);
    let p = dir.join("badv5.safetensors");
    weights::save_safetensors(&v5, &p).unwrap();
    let err = load_backbone(&p, &cfg, &dev).unwrap_err();
    let SegmentError::WeightsMismatch {
        scheme, problems, ..
    } = &err
    else {
        panic!("{err}");
    };
    assert_eq!(*scheme, NamingScheme::Transformers5);
    let names: Vec<&str> = problems.iter().map(TensorProblem::name).collect();
    assert_eq!(
        names,
        [
            "encoder.layer.1.attention.k_proj.bias",
            "encoder.layer.1.attention.attention.key.bias"
        ]
    );
    // A deeper configuration than the file.
    let deeper = VitConfig {
        depth: 3,
        ..cfg.clone()
    };
    let e = load_backbone(dir.join("bad.safetensors"), &deeper, &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains("blocks.2."), "{e}");
    // Not a weight file at all, and no file.
    std::fs::write(dir.join("junk.safetensors"), b"junk").unwrap();
    let e = load_backbone(dir.join("junk.safetensors"), &cfg, &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains("junk.safetensors"), "{e}");
    assert!(load_backbone(dir.join("none.safetensors"), &cfg, &dev).is_err());
}

#[test]
fn checkpoint_round_trip_gives_identical_segmentation() {
    let dev = Device::Cpu;
    let s = Segmenter::random(tiny_config(), 6, &dev).unwrap();
    let dir = tmp_dir("ckpt");
    s.save(&dir).unwrap();
    let t = Segmenter::load(&dir, &dev).unwrap();
    let rgb: Vec<u8> = (0..16 * 16 * 3).map(|i| (i * 37 % 251) as u8).collect();
    let a = s.segment(&rgb, 16, 16).unwrap();
    let b = t.segment(&rgb, 16, 16).unwrap();
    assert_eq!(a, b);
    // A frame of another size is segmented at its own size.
    let big: Vec<u8> = (0..40 * 24 * 3).map(|i| (i * 13 % 253) as u8).collect();
    let c = t.segment(&big, 40, 24).unwrap();
    assert_eq!(c.ids.len(), 40 * 24);
    assert!(c.ids.iter().all(|&i| i < 3));
    assert!(t.segment(&big, 40, 25).is_err());
}

#[test]
fn backbone_file_plugs_into_a_segmenter() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let dir = tmp_dir("withbb");
    let map = init_params(&backbone_specs(&cfg.backbone), 8, &dev).unwrap();
    weights::save_safetensors(&to_hugging_face(&map).unwrap(), dir.join("b.safetensors")).unwrap();
    let s = Segmenter::with_backbone(cfg, dir.join("b.safetensors"), 0, &dev).unwrap();
    let got = s.params()["blocks.1.attn.qkv.weight"].clone();
    assert!(max_abs_diff(&got, &map["blocks.1.attn.qkv.weight"]) == 0.0);
}

#[test]
fn presets_are_valid_and_have_the_published_shape() {
    let v = VitConfig::vit_small_14();
    v.validate().unwrap();
    let n: usize = backbone_specs(&v)
        .iter()
        .map(|s| s.shape.iter().product::<usize>())
        .sum();
    // ViT-S/14 has about 22 M parameters (21.6 M without the mask token).
    assert!((21_000_000..23_000_000).contains(&n), "{n}");
    SegmenterConfig::vit_small_14(tiny_classes())
        .validate()
        .unwrap();
    SegmenterConfig::deploy_small(tiny_classes())
        .validate()
        .unwrap();
    let mut bad = tiny_config();
    bad.feature_layers = vec![5];
    assert!(bad.validate().unwrap_err().to_string().contains("layer 5"));
}

#[test]
fn bf16_segmenter_logits_stay_within_bf16_precision() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let f32_seg = Segmenter::random(cfg.clone(), 5, &dev).unwrap();
    let mut bf16_seg = Segmenter::random(cfg.clone(), 5, &dev).unwrap();
    let active = bf16_seg.set_bf16_products(true);
    assert_eq!(active, crate::amx::available());
    let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 16), &dev).unwrap();
    let a = f32_seg.logits(&x).unwrap();
    let b = bf16_seg.logits(&x).unwrap();
    let diff = max_abs_diff(&a, &b);
    let scale = max_abs_diff(&a, &a.zeros_like().unwrap());
    if active {
        assert!(diff > 0.0 && diff < 5e-2 * scale, "{diff} of {scale}");
    } else {
        assert_eq!(diff, 0.0);
    }
    // Off again: f32, bit for bit.
    bf16_seg.set_bf16_products(false);
    assert_eq!(
        max_abs_diff(&f32_seg.logits(&x).unwrap(), &bf16_seg.logits(&x).unwrap()),
        0.0
    );
}
