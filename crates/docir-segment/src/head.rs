//! The light decoder: projected patch features and patch-level logits, bilinearly upsampled,
//! fused with two 3×3 convolutions over the full-resolution RGB. The RGB branch keeps small
//! objects and boundaries that patch-sized logits alone would make blocky.

use candle_core::{DType, Device, Tensor};

use crate::config::SegmenterConfig;
use crate::error::Result;
use crate::fused;
use crate::interp;
use crate::vit::{take, Lin, TensorMap};

/// A 3×3 "same" convolution on pixel-major `(B, H, W, C)` tensors as one matrix product:
/// the im2col is a single `index_select` of padded pixel rows, so the forward pass is one
/// gemm and the backward pass two gemms and one `index_add`. (Shifted views concatenated
/// along channels, or one product per sample, make candle's backward allocate and add a
/// full-size zero tensor per view or sample; that was 90% of a training step.)
#[derive(Debug, Clone)]
struct Conv3 {
    /// `(out, in, 3, 3)` as stored; reordered on every forward so a training `Var` behind it
    /// is read at its current value.
    w: Tensor,
    b: Tensor,
}

impl Conv3 {
    fn new(map: &TensorMap, prefix: &str, inp: usize, out: usize) -> Result<Self> {
        Ok(Self {
            w: take(map, &format!("{prefix}.weight"), &[out, inp, 3, 3])?,
            b: take(map, &format!("{prefix}.bias"), &[out])?,
        })
    }

    /// `idx` is [`im2col_index`] of `x`'s batch and size (shared by every layer of a pass).
    fn forward(&self, x: &Tensor, idx: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let (out, inp, _, _) = self.w.dims4()?;
        let p = x.pad_with_zeros(1, 1, 1)?.pad_with_zeros(2, 1, 1)?;
        let rows = p.reshape((b * (h + 2) * (w + 2), c))?;
        let cols = rows.index_select(idx, 0)?.reshape((b * h * w, 9 * c))?;
        // Column order (ky, kx, in): weight (out, in, ky, kx) -> (ky, kx, in, out).
        let wm = self.w.permute((2, 3, 1, 0))?.reshape((9 * inp, out))?;
        let y = cols.matmul(&wm)?.broadcast_add(&self.b)?;
        Ok(y.reshape((b, h, w, out))?)
    }
}

/// Row indices into the padded `(B·(H+2)·(W+2), C)` pixel rows, pixel by pixel, its nine
/// neighbours in `(ky, kx)` order.
fn im2col_index(b: usize, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    let (ph, pw) = (h + 2, w + 2);
    let mut idx = Vec::with_capacity(9 * b * h * w);
    for bi in 0..b {
        for y in 0..h {
            for x in 0..w {
                for dy in 0..3 {
                    for dx in 0..3 {
                        idx.push(((bi * ph + y + dy) * pw + x + dx) as u32);
                    }
                }
            }
        }
    }
    let n = idx.len();
    Ok(Tensor::from_vec(idx, n, dev)?)
}

/// A 1×1 convolution on pixel-major `(B, H, W, C)` tensors (weight `(out, in)`).
fn conv1x1(x: &Tensor, w: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (b, h, wd, c) = x.dims4()?;
    let out = w.dim(0)?;
    let y = x
        .reshape((b * h * wd, c))?
        .matmul(&w.t()?)?
        .broadcast_add(bias)?;
    Ok(y.reshape((b, h, wd, out))?)
}

/// Upsamples a pixel-major patch grid `(B, rows, cols, C)` to `(B, H, W, C)`; with `direct`
/// (inference on f32 CPU tensors) in one pass over the output ([`upsample_nhwc_direct`]).
fn upsample_nhwc(x: &Tensor, rm: &Tensor, cm: &Tensor, direct: bool) -> Result<Tensor> {
    let cpu_f32 = |t: &Tensor| !t.track_op() && t.device().is_cpu() && t.dtype() == DType::F32;
    if direct && [x, rm, cm].into_iter().all(cpu_f32) {
        let (b, rows, cols, c) = x.dims4()?;
        let (big_h, big_w) = (rm.dim(0)?, cm.dim(0)?);
        let x = x.contiguous()?;
        let guards = [&x, rm, cm].map(|t| t.storage_and_layout());
        if let Some(s) = fused::cpu_f32_slices(&guards) {
            if rm.dim(1)? == rows && cm.dim(1)? == cols {
                let up = upsample_nhwc_direct(s[0], (b, rows, cols, c), s[1], big_h, s[2], big_w);
                drop(guards);
                return Ok(Tensor::from_vec(up, (b, big_h, big_w, c), x.device())?);
            }
        }
    }
    // The patch grids are small: resample in NCHW, then one copy back to pixel-major.
    let up = interp::resample_nchw(&x.permute((0, 3, 1, 2))?.contiguous()?, rm, cm)?;
    Ok(up.permute((0, 2, 3, 1))?.contiguous()?)
}

/// `out[b, Y, X, :] = Σ_r rm[Y, r] · Σ_c cm[X, c] · x[b, r, c, :]` for pixel-major `x[B ×
/// rows × cols × C]` and dense weights `rm[H × rows]`, `cm[W × cols]`, as
/// `interp::resample_nchw` sums them (columns first) without its transposes and copies of
/// the full-size result: the columns pass makes the small `B × rows × W × C`, the rows pass
/// writes each output row once, skipping zero weights (bilinear has two per row).
fn upsample_nhwc_direct(
    x: &[f32],
    (b, rows, cols, c): (usize, usize, usize, usize),
    rm: &[f32],
    big_h: usize,
    cm: &[f32],
    big_w: usize,
) -> Vec<f32> {
    use rayon::prelude::*;
    let mut t = vec![0f32; b * rows * big_w * c];
    for (bi, tb) in t.chunks_mut(rows * big_w * c).enumerate() {
        for (r, tr) in tb.chunks_mut(big_w * c).enumerate() {
            let xr = &x[(bi * rows + r) * cols * c..][..cols * c];
            for (xo, to) in tr.chunks_mut(c).enumerate() {
                for (ci, &wt) in cm[xo * cols..][..cols].iter().enumerate() {
                    if wt != 0.0 {
                        for (d, v) in to.iter_mut().zip(&xr[ci * c..][..c]) {
                            *d += wt * v;
                        }
                    }
                }
            }
        }
    }
    let mut out = vec![0f32; b * big_h * big_w * c];
    let row = |(row, dst): (usize, &mut [f32])| {
        let (bi, y) = (row / big_h, row % big_h);
        for (r, &wt) in rm[y * rows..][..rows].iter().enumerate() {
            if wt != 0.0 {
                let src = &t[(bi * rows + r) * big_w * c..][..big_w * c];
                for (d, v) in dst.iter_mut().zip(src) {
                    *d += wt * v;
                }
            }
        }
    };
    // On one thread on the caller's (a segmenter per view runs on its own thread).
    if crate::fused::threads() <= 1 {
        out.chunks_mut(big_w * c).enumerate().for_each(row);
    } else {
        out.par_chunks_mut(big_w * c).enumerate().for_each(row);
    }
    out
}

/// The segmentation head.
#[derive(Debug, Clone)]
pub(crate) struct Decoder {
    proj: Lin,
    patch_logits: Lin,
    stem1: Conv3,
    stem2: Conv3,
    fuse: Conv3,
    cls_w: Tensor,
    cls_b: Tensor,
    /// Whether inference on the CPU runs the convolutions through [`fused::conv3x3`].
    fused: bool,
    /// Whether those run in bf16 ([`fused::conv3x3_bf16`]) where available.
    bf16: bool,
    /// stem1, stem2 and fuse packed for the bf16 path, made at its first use.
    packed: std::sync::OnceLock<Option<[[crate::amx::PackedBf16; 3]; 3]>>,
}

impl Decoder {
    pub(crate) fn new(cfg: &SegmenterConfig, map: &TensorMap) -> Result<Self> {
        let d = &cfg.decoder;
        let k = cfg.num_classes();
        let feat_in = cfg.backbone.embed_dim * cfg.feature_layers.len();
        Ok(Self {
            proj: Lin::new(map, "decoder.proj", feat_in, d.feat_channels)?,
            patch_logits: Lin::new(map, "decoder.patch_logits", d.feat_channels, k)?,
            stem1: Conv3::new(map, "decoder.stem1", 3, d.stem_channels)?,
            stem2: Conv3::new(map, "decoder.stem2", d.stem_channels, d.stem_channels)?,
            fuse: Conv3::new(
                map,
                "decoder.fuse",
                d.feat_channels + d.stem_channels,
                d.fuse_channels,
            )?,
            cls_w: take(map, "decoder.classifier.weight", &[k, d.fuse_channels])?,
            cls_b: take(map, "decoder.classifier.bias", &[k])?,
            fused: true,
            bf16: false,
            packed: std::sync::OnceLock::new(),
        })
    }

    /// Runs the convolutions in bf16 where the CPU can (AMX or AVX-512 BF16; inference only).
    pub(crate) fn set_bf16_products(&mut self, on: bool) {
        self.bf16 = on;
    }

    /// The same decoder on candle's ops only (`false`) or with the fused CPU convolutions
    /// where they apply (`true`, the default); for comparisons.
    #[cfg(test)]
    pub(crate) fn with_fused_kernels(mut self, on: bool) -> Self {
        self.fused = on;
        self
    }

    /// The three convolutions (stem1, stem2, fuse over `[up_f, stem]`, each with its ReLU)
    /// through [`fused::conv3x3`] when no gradient is needed and every tensor is contiguous
    /// f32 on the CPU; `None` otherwise. `up_f` and `img` are pixel-major `(B, H, W, C)`.
    fn fused_convs(&self, up_f: &Tensor, img: &Tensor) -> Result<Option<Tensor>> {
        let tensors = [
            up_f,
            img,
            &self.stem1.w,
            &self.stem1.b,
            &self.stem2.w,
            &self.stem2.b,
            &self.fuse.w,
            &self.fuse.b,
        ];
        if !self.fused
            || tensors
                .iter()
                .any(|t| t.track_op() || !t.device().is_cpu() || t.dtype() != DType::F32)
        {
            return Ok(None);
        }
        let (b, h, w, feat) = up_f.dims4()?;
        let stem = self.stem1.b.dim(0)?;
        let out = self.fuse.b.dim(0)?;
        let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
        let Some(s) = fused::cpu_f32_slices(&guards) else {
            return Ok(None);
        };
        let px = b * h * w;
        if self.bf16 && crate::amx::available() {
            let packed = self
                .packed
                .get_or_init(|| {
                    Some([
                        fused::pack_conv3x3(s[2], 3, stem)?,
                        fused::pack_conv3x3(s[4], stem, stem)?,
                        fused::pack_conv3x3(s[6], feat + stem, out)?,
                    ])
                })
                .as_ref();
            if let Some([p1, p2, p3]) = packed {
                // Both written whole by the convolutions.
                let mut s1 = crate::scratch::Scratch::<f32>::stale(px * stem);
                fused::conv3x3_bf16(&mut s1, &[(s[1], 3)], p1, s[3], (b, h, w), true)?;
                let mut s2 = crate::scratch::Scratch::<f32>::stale(px * stem);
                fused::conv3x3_bf16(&mut s2, &[(&s1, stem)], p2, s[5], (b, h, w), true)?;
                drop(s1);
                let mut x = vec![0f32; px * out];
                fused::conv3x3_bf16(
                    &mut x,
                    &[(s[0], feat), (&s2, stem)],
                    p3,
                    s[7],
                    (b, h, w),
                    true,
                )?;
                drop(guards);
                return Ok(Some(Tensor::from_vec(x, (b, h, w, out), up_f.device())?));
            }
        }
        let mut s1 = vec![0f32; px * stem];
        fused::conv3x3(&mut s1, &[(s[1], 3)], s[2], s[3], (b, h, w), true)?;
        let mut s2 = vec![0f32; px * stem];
        fused::conv3x3(&mut s2, &[(&s1, stem)], s[4], s[5], (b, h, w), true)?;
        drop(s1);
        let mut x = vec![0f32; px * out];
        fused::conv3x3(
            &mut x,
            &[(s[0], feat), (&s2, stem)],
            s[6],
            s[7],
            (b, h, w),
            true,
        )?;
        drop(guards);
        Ok(Some(Tensor::from_vec(x, (b, h, w, out), up_f.device())?))
    }

    /// Logits `(B, H, W, K)` from feature grids `(B, rows, cols, D)` (one per layer) and the
    /// normalised image `(B, 3, H, W)`.
    pub(crate) fn forward(&self, feats: &[Tensor], image: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = image.dims4()?;
        let f = if feats.len() == 1 {
            feats[0].clone()
        } else {
            Tensor::cat(feats, 3)?
        };
        let f = self.proj.forward(&f)?.gelu_erf()?;
        let pl = self.patch_logits.forward(&f)?;
        let (_, rows, cols, _) = f.dims4()?;
        let dev = f.device();
        let rm = interp::matrix(interp::bilinear_weights(h, rows), h, rows, dev)?;
        let cm = interp::matrix(interp::bilinear_weights(w, cols), w, cols, dev)?;
        let up_f = upsample_nhwc(&f, &rm, &cm, self.fused)?;
        let up_pl = upsample_nhwc(&pl, &rm, &cm, self.fused)?;
        let img = image.permute((0, 2, 3, 1))?.contiguous()?;
        let x = match self.fused_convs(&up_f, &img)? {
            Some(x) => x,
            None => {
                let idx = im2col_index(img.dim(0)?, h, w, dev)?;
                let s = self.stem1.forward(&img, &idx)?.relu()?;
                let s = self.stem2.forward(&s, &idx)?.relu()?;
                self.fuse
                    .forward(&Tensor::cat(&[&up_f, &s], 3)?, &idx)?
                    .relu()?
            }
        };
        Ok((conv1x1(&x, &self.cls_w, &self.cls_b)? + up_pl)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// `c` on NCHW `x` (permuted to channels-last and back), as the decoder runs it.
    fn conv3_nchw(c: &Conv3, x: &Tensor) -> Tensor {
        let (n, _, h, w) = x.dims4().unwrap();
        let nhwc = x.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap();
        let idx = im2col_index(n, h, w, x.device()).unwrap();
        c.forward(&nhwc, &idx)
            .unwrap()
            .permute((0, 3, 1, 2))
            .unwrap()
    }

    /// candle's own 3×3 "same" convolution plus bias.
    fn reference(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        let out = w.dim(0).unwrap();
        x.conv2d(w, 1, 1, 1, 1)
            .unwrap()
            .broadcast_add(&b.reshape((1, out, 1, 1)).unwrap())
            .unwrap()
    }

    #[test]
    fn direct_upsampling_is_the_matrix_products() {
        let dev = Device::Cpu;
        // Batch 2, non-square grid and output, channels not a multiple of the vector width.
        let (b, rows, cols, c, big_h, big_w) = (2, 3, 5, 7, 11, 13);
        let x = Tensor::randn(0f32, 1.0, (b, rows, cols, c), &dev).unwrap();
        let rm = interp::matrix(interp::bilinear_weights(big_h, rows), big_h, rows, &dev).unwrap();
        let cm = interp::matrix(interp::bilinear_weights(big_w, cols), big_w, cols, &dev).unwrap();
        let want = upsample_nhwc(&x, &rm, &cm, false).unwrap();
        let got = upsample_nhwc(&x, &rm, &cm, true).unwrap();
        assert_eq!(got.dims(), &[b, big_h, big_w, c]);
        let diff = crate::tests::max_abs_diff(&got, &want);
        assert!(diff < 1e-6, "{diff}");
    }

    #[test]
    fn conv3_matches_a_direct_convolution() {
        let dev = Device::Cpu;
        let (inp, out, h, w) = (2, 3, 4, 5);
        let wt = Tensor::randn(0f32, 1.0, (out, inp, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, out, &dev).unwrap();
        let mut map = TensorMap::new();
        map.insert("c.weight".into(), wt.clone());
        map.insert("c.bias".into(), b.clone());
        let c = Conv3::new(&map, "c", inp, out).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, inp, h, w), &dev).unwrap();
        let diff = crate::tests::max_abs_diff(&conv3_nchw(&c, &x), &reference(&x, &wt, &b));
        assert!(diff < 1e-4, "{diff}");
    }

    #[test]
    fn fused_conv_matches_a_direct_convolution() {
        // Two parts concatenated along channels, batch 2, non-square, with ReLU.
        let dev = Device::Cpu;
        let (n, h, w, c1, c2, out) = (2, 5, 7, 3, 4, 6);
        let a = Tensor::randn(0f32, 1.0, (n, c1, h, w), &dev).unwrap();
        let bb = Tensor::randn(0f32, 1.0, (n, c2, h, w), &dev).unwrap();
        let wt = Tensor::randn(0f32, 1.0, (out, c1 + c2, 3, 3), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, out, &dev).unwrap();
        let want = reference(&Tensor::cat(&[&a, &bb], 1).unwrap(), &wt, &bias)
            .relu()
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        let nhwc = |t: &Tensor| {
            t.permute((0, 2, 3, 1))
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let (av, bv) = (nhwc(&a), nhwc(&bb));
        let mut got = vec![0f32; n * h * w * out];
        fused::conv3x3(
            &mut got,
            &[(&av, c1), (&bv, c2)],
            &wt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            &bias.to_vec1::<f32>().unwrap(),
            (n, h, w),
            true,
        )
        .unwrap();
        let got = Tensor::from_vec(got, (n, h, w, out), &dev).unwrap();
        let diff = crate::tests::max_abs_diff(&got, &want);
        assert!(diff < 1e-4, "{diff}");
        // Inconsistent extents are an error, not a panic.
        assert!(fused::conv3x3(
            &mut [0f32; 3],
            &[(&av, c1)],
            &[0.0; 9],
            &[0.0],
            (n, h, w),
            false
        )
        .is_err());
        // The bf16 path: the same convolution to bf16 precision.
        if crate::amx::available() {
            let wv = wt.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let packed = fused::pack_conv3x3(&wv, c1 + c2, out).unwrap();
            let mut got = vec![0f32; n * h * w * out];
            fused::conv3x3_bf16(
                &mut got,
                &[(&av, c1), (&bv, c2)],
                &packed,
                &bias.to_vec1::<f32>().unwrap(),
                (n, h, w),
                true,
            )
            .unwrap();
            let got = Tensor::from_vec(got, (n, h, w, out), &dev).unwrap();
            let diff = crate::tests::max_abs_diff(&got, &want);
            let scale = crate::tests::max_abs_diff(&want, &want.zeros_like().unwrap());
            assert!(diff > 0.0 && diff < 2e-2 * scale, "{diff} of {scale}");
        }
    }

    #[test]
    fn fused_decoder_matches_candle_ops() {
        let dev = Device::Cpu;
        let cfg = crate::tests::tiny_config();
        let mut params =
            crate::weights::init_params(&crate::weights::decoder_specs(&cfg), 3, &dev).unwrap();
        // Random biases too, so the padding and the ReLU are exercised.
        for (name, t) in params.iter_mut() {
            if name.ends_with(".bias") {
                *t = Tensor::randn(0f32, 0.5, t.dims(), &dev).unwrap();
            }
        }
        let fast = Decoder::new(&cfg, &params).unwrap();
        let slow = Decoder::new(&cfg, &params)
            .unwrap()
            .with_fused_kernels(false);
        let d = cfg.backbone.embed_dim;
        let feats: Vec<Tensor> = (0..cfg.feature_layers.len())
            .map(|_| Tensor::randn(0f32, 1.0, (2, 3, 5, d), &dev).unwrap())
            .collect();
        let img = Tensor::randn(0f32, 1.0, (2, 3, 12, 20), &dev).unwrap();
        let a = fast.forward(&feats, &img).unwrap();
        let b = slow.forward(&feats, &img).unwrap();
        assert_eq!(a.dims(), &[2, 12, 20, cfg.num_classes()]);
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let diff = crate::tests::max_abs_diff(&a, &b) / scale.to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "relative difference {diff}");
    }

    #[test]
    fn conv3_gradients_match_candles_conv2d() {
        let dev = Device::Cpu;
        let (inp, out, h, w) = (3, 2, 5, 4);
        let wt =
            Var::from_tensor(&Tensor::randn(0f32, 1.0, (out, inp, 3, 3), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, out, &dev).unwrap()).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, inp, h, w), &dev).unwrap()).unwrap();
        let probe = Tensor::randn(0f32, 1.0, (2, out, h, w), &dev).unwrap();
        let c = Conv3 {
            w: wt.as_tensor().clone(),
            b: b.as_tensor().clone(),
        };
        let grads = |y: Tensor| (y * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let g1 = grads(conv3_nchw(&c, x.as_tensor()));
        let g2 = grads(reference(x.as_tensor(), wt.as_tensor(), b.as_tensor()));
        for v in [&wt, &b, &x] {
            let a = g1.get(v.as_tensor()).unwrap();
            let r = g2.get(v.as_tensor()).unwrap();
            let d = crate::tests::max_abs_diff(a, r);
            assert!(d < 1e-3, "gradient differs by {d}");
        }
    }
}
