//! Separable resampling as matrix products, so it runs on gemm and has a gradient (candle's
//! bilinear upsampling has no backward).

use candle_core::{DType, Device, Tensor};

use crate::error::Result;

/// Cubic convolution weight with PyTorch's `A = -0.75`.
fn cubic(x: f64) -> f64 {
    const A: f64 = -0.75;
    let x = x.abs();
    if x <= 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
    } else {
        0.0
    }
}

/// Row-major `(out, inp)` weights of PyTorch's bicubic resampling with `align_corners=False`,
/// source coordinate `(dst + 0.5) * ratio - 0.5`, taps clamped at the borders.
pub(crate) fn bicubic_weights(out: usize, inp: usize, ratio: f64) -> Vec<f32> {
    let mut w = vec![0f32; out * inp];
    let last = inp as i64 - 1;
    for o in 0..out {
        let src = (o as f64 + 0.5) * ratio - 0.5;
        let f = src.floor();
        let t = src - f;
        for k in -1i64..=2 {
            let idx = (f as i64 + k).clamp(0, last) as usize;
            w[o * inp + idx] += cubic(t - k as f64) as f32;
        }
    }
    w
}

/// The two taps `(i0, i1, w0, w1)` of each of `out` outputs of PyTorch's bilinear resampling
/// of `inp` values, `align_corners=False` (`i0 == i1` at a border).
fn bilinear_taps(out: usize, inp: usize) -> impl Iterator<Item = (usize, usize, f32, f32)> {
    let ratio = inp as f64 / out as f64;
    (0..out).map(move |o| {
        let src = ((o as f64 + 0.5) * ratio - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let l = (src - i0 as f64) as f32;
        (i0, i1, 1.0 - l, l)
    })
}

/// Row-major `(out, inp)` weights of PyTorch's bilinear resampling, `align_corners=False`.
pub(crate) fn bilinear_weights(out: usize, inp: usize) -> Vec<f32> {
    let mut w = vec![0f32; out * inp];
    for (o, (i0, i1, w0, w1)) in bilinear_taps(out, inp).enumerate() {
        w[o * inp + i0] += w0;
        w[o * inp + i1] += w1;
    }
    w
}

/// The first largest of `v`'s values (as candle's `argmax`: a later equal value does not win).
fn first_max(v: &[f32]) -> u16 {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate().skip(1) {
        if x > v[best] {
            best = i;
        }
    }
    best as u16
}

/// Class ids `[out_h × out_w]` from pixel-major logits `[h × w × k]`: each class's map
/// resampled bilinearly (as [`bilinear_weights`]) and the first largest class per pixel, in
/// one pass without the resampled logits (rows blended first, then the two columns of each
/// output pixel). The deploy loop's frames (64²) are smaller than the segmenter's input
/// (112²), and the resampling as matrix products with NCHW copies around them cost more than
/// the decoder's last layer.
pub(crate) fn resample_argmax_nhwc(
    logits: &[f32],
    (h, w, k): (usize, usize, usize),
    (out_h, out_w): (usize, usize),
) -> Vec<u16> {
    if k == 0 || h == 0 || w == 0 || logits.len() < h * w * k {
        return vec![0; out_h * out_w];
    }
    if (h, w) == (out_h, out_w) {
        return logits.chunks_exact(k).take(h * w).map(first_max).collect();
    }
    let cols: Vec<_> = bilinear_taps(out_w, w).collect();
    let row = w * k;
    let mut blended = vec![0f32; row];
    let mut px = vec![0f32; k];
    let mut ids = Vec::with_capacity(out_h * out_w);
    for (y0, y1, a0, a1) in bilinear_taps(out_h, h) {
        let (r0, r1) = (&logits[y0 * row..][..row], &logits[y1 * row..][..row]);
        for ((b, p), q) in blended.iter_mut().zip(r0).zip(r1) {
            *b = a0 * p + a1 * q;
        }
        for &(x0, x1, b0, b1) in &cols {
            let (c0, c1) = (&blended[x0 * k..][..k], &blended[x1 * k..][..k]);
            for ((v, p), q) in px.iter_mut().zip(c0).zip(c1) {
                *v = b0 * p + b1 * q;
            }
            ids.push(first_max(&px));
        }
    }
    ids
}

pub(crate) fn matrix(w: Vec<f32>, out: usize, inp: usize, dev: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(w, (out, inp), dev)?)
}

/// Resamples `(B, C, h, w)` to `(B, C, rows_m.dim(0), cols_m.dim(0))` with `rows_m` of shape
/// `(H, h)` and `cols_m` of shape `(W, w)`.
pub(crate) fn resample_nchw(x: &Tensor, rows_m: &Tensor, cols_m: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let big_h = rows_m.dim(0)?;
    let big_w = cols_m.dim(0)?;
    // Columns: (B*C*h, w) x (w, W).
    let t = x
        .reshape((b * c * h, w))?
        .matmul(&cols_m.t()?)?
        .reshape((b * c, h, big_w))?;
    // Rows: (H, h) x (B*C, h, W).
    // Rows as one product: (B*C*W, h) x (h, H), then back to (B*C, H, W).
    let t = t
        .transpose(1, 2)?
        .reshape((b * c * big_w, h))?
        .matmul(&rows_m.t()?)?
        .reshape((b * c, big_w, big_h))?
        .transpose(1, 2)?;
    Ok(t.reshape((b, c, big_h, big_w))?)
}

/// Bilinear resize of an NCHW tensor (differentiable).
#[cfg(test)]
pub(crate) fn bilinear_nchw(x: &Tensor, out_h: usize, out_w: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if (h, w) == (out_h, out_w) {
        return Ok(x.clone());
    }
    let dev = x.device();
    let rm = matrix(bilinear_weights(out_h, h), out_h, h, dev)?.to_dtype(x.dtype())?;
    let cm = matrix(bilinear_weights(out_w, w), out_w, w, dev)?.to_dtype(x.dtype())?;
    resample_nchw(x, &rm, &cm)
}

/// Bilinear resize of an RGB u8 HWC image (for frames whose size differs from the input size).
pub(crate) fn resize_rgb(rgb: &[u8], w: usize, h: usize, out_w: usize, out_h: usize) -> Vec<u8> {
    if (w, h) == (out_w, out_h) {
        return rgb.to_vec();
    }
    let rw = bilinear_weights(out_h, h);
    let cw = bilinear_weights(out_w, w);
    let taps = |m: &[f32], o: usize, n: usize| -> Vec<(usize, f32)> {
        (0..n)
            .filter_map(|i| {
                let v = m[o * n + i];
                (v != 0.0).then_some((i, v))
            })
            .collect()
    };
    let col_taps: Vec<_> = (0..out_w).map(|o| taps(&cw, o, w)).collect();
    let mut out = vec![0u8; out_w * out_h * 3];
    for oy in 0..out_h {
        let rt = taps(&rw, oy, h);
        for (ox, ct) in col_taps.iter().enumerate() {
            let mut acc = [0f32; 3];
            for &(y, wy) in &rt {
                for &(x, wx) in ct {
                    let p = (y * w + x) * 3;
                    for (c, a) in acc.iter_mut().enumerate() {
                        *a += wy * wx * f32::from(rgb[p + c]);
                    }
                }
            }
            let q = (oy * out_w + ox) * 3;
            for c in 0..3 {
                out[q + c] = acc[c].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// Nearest-neighbour resize of a label image (pixel centres).
pub(crate) fn resize_nearest<T: Copy>(
    src: &[T],
    w: usize,
    h: usize,
    out_w: usize,
    out_h: usize,
) -> Vec<T> {
    let mut out = Vec::with_capacity(out_w * out_h);
    for oy in 0..out_h {
        let y = (((oy as f64 + 0.5) * h as f64 / out_h as f64) as usize).min(h - 1);
        for ox in 0..out_w {
            let x = (((ox as f64 + 0.5) * w as f64 / out_w as f64) as usize).min(w - 1);
            out.push(src[y * w + x]);
        }
    }
    out
}

/// A float `(1, C, H, W)` tensor from u8 HWC RGB, normalised with `mean`/`std` over [0, 1].
pub(crate) fn rgb_to_tensor(
    rgb: &[u8],
    w: usize,
    h: usize,
    mean: [f32; 3],
    std: [f32; 3],
    dev: &Device,
) -> Result<Tensor> {
    let mut chw = vec![0f32; 3 * w * h];
    let n = w * h;
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * n + i] = (f32::from(px[c]) / 255.0 - mean[c]) / std[c];
        }
    }
    Ok(Tensor::from_vec(chw, (1, 3, h, w), dev)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_partitions_of_unity() {
        for (o, i) in [(5, 3), (16, 37), (37, 37), (3, 8)] {
            for w in [
                bicubic_weights(o, i, i as f64 / o as f64),
                bilinear_weights(o, i),
            ] {
                for r in w.chunks(i) {
                    let s: f32 = r.iter().sum();
                    assert!((s - 1.0).abs() < 1e-5, "{o}x{i}: {s}");
                }
            }
        }
    }

    #[test]
    fn identity_sizes_are_identity() {
        let w = bicubic_weights(6, 6, 1.0);
        for o in 0..6 {
            for i in 0..6 {
                let want = if o == i { 1.0 } else { 0.0 };
                assert!((w[o * 6 + i] - want).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn bilinear_matches_a_hand_computed_value() {
        // 2 -> 4: output 1 samples source 0.25 -> 0.75*a + 0.25*b.
        let w = bilinear_weights(4, 2);
        assert_eq!(&w[2..4], &[0.75, 0.25]);
        assert_eq!(&w[0..2], &[1.0, 0.0]);
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[[0f32, 4.0], [8.0, 12.0]]]], &dev).unwrap();
        let y = bilinear_nchw(&x, 4, 4).unwrap();
        let v: Vec<Vec<f32>> = y.squeeze(0).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        assert!(
            (v[1][1] - (0.75 * (0.75 * 0.0 + 0.25 * 4.0) + 0.25 * (0.75 * 8.0 + 0.25 * 12.0)))
                .abs()
                < 1e-5
        );
    }

    #[test]
    fn fused_resample_argmax_is_the_argmax_of_the_resampled_logits() {
        let dev = Device::Cpu;
        for ((h, w, k), (oh, ow)) in [
            ((12, 10, 5), (7, 6)),
            ((9, 9, 3), (9, 9)),
            ((5, 8, 4), (11, 13)),
        ] {
            let v: Vec<f32> = (0..h * w * k)
                .map(|i| ((i * 7919 % 1013) as f32 / 101.3).sin() * 3.0)
                .collect();
            let nhwc = Tensor::from_vec(v.clone(), (1, h, w, k), &dev).unwrap();
            let want: Vec<u32> = bilinear_nchw(
                &nhwc.permute((0, 3, 1, 2)).unwrap().contiguous().unwrap(),
                oh,
                ow,
            )
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap()
            .argmax(candle_core::D::Minus1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
            let got = resample_argmax_nhwc(&v, (h, w, k), (oh, ow));
            assert_eq!(got.len(), oh * ow);
            let same = got
                .iter()
                .zip(&want)
                .filter(|(g, w)| u32::from(**g) == **w)
                .count();
            // The two orders of the separable products round differently: a near tie may flip.
            assert!(
                same + same / 50 >= got.len(),
                "{same} of {} agree",
                got.len()
            );
        }
        // Ties go to the first class, as candle's argmax.
        assert_eq!(
            resample_argmax_nhwc(&[1.0, 3.0, 3.0, 0.0], (1, 1, 4), (1, 1)),
            vec![1]
        );
    }

    #[test]
    fn resize_rgb_keeps_constant_images() {
        let img = vec![77u8; 5 * 3 * 3];
        let out = resize_rgb(&img, 5, 3, 9, 7);
        assert!(out.iter().all(|&v| v == 77));
        let lab: Vec<u16> = (0..15).collect();
        let o = resize_nearest(&lab, 5, 3, 10, 6);
        assert_eq!(o[0], 0);
        assert_eq!(o[10 * 6 - 1], 14);
    }
}
