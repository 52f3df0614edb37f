//! The light decoder: projected patch features and patch-level logits, bilinearly upsampled,
//! fused with two 3×3 convolutions over the full-resolution RGB. The RGB branch keeps small
//! objects and boundaries that patch-sized logits alone would make blocky.

use candle_core::{Device, Tensor};

use crate::config::SegmenterConfig;
use crate::error::Result;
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

/// Upsamples a pixel-major patch grid `(B, rows, cols, C)` to `(B, H, W, C)`.
fn upsample_nhwc(x: &Tensor, rm: &Tensor, cm: &Tensor) -> Result<Tensor> {
    // The patch grids are small: resample in NCHW, then one copy back to pixel-major.
    let up = interp::resample_nchw(&x.permute((0, 3, 1, 2))?.contiguous()?, rm, cm)?;
    Ok(up.permute((0, 2, 3, 1))?.contiguous()?)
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
        })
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
        let up_f = upsample_nhwc(&f, &rm, &cm)?;
        let up_pl = upsample_nhwc(&pl, &rm, &cm)?;
        let img = image.permute((0, 2, 3, 1))?.contiguous()?;
        let idx = im2col_index(img.dim(0)?, h, w, dev)?;
        let s = self.stem1.forward(&img, &idx)?.relu()?;
        let s = self.stem2.forward(&s, &idx)?.relu()?;
        let x = self
            .fuse
            .forward(&Tensor::cat(&[&up_f, &s], 3)?, &idx)?
            .relu()?;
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
