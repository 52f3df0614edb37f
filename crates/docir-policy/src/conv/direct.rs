//! Direct (implicit-im2col) convolution with channels-last outputs.
//!
//! im2col + gemm copies each receptive field out (3.5× the image for NatureCNN's first layer)
//! and then packs it again inside gemm; at these small channel counts the copies cost as much
//! as the arithmetic. Here one register-blocked kernel reads the receptive fields in place:
//! a tile of `R` output rows × `V` 16-float vectors is accumulated as
//!
//! `acc[r][v] += a[rows[r] + steps[t]] · b[t·b_stride + 16v ..]` for every step `t`,
//!
//! with `a` broadcast from memory and `b` loaded as vectors. With the output channels-last
//! (NHWC) the same kernel computes all three products of a convolution:
//! - forward: rows = positions (their window's corner), steps = taps, b = packed weight `[K, O]`;
//! - weight gradient: rows = taps, steps = positions, b = output gradient `[P, O]`;
//! - input gradient: rows = positions, steps = output channels, b = weight `[O, K]`, each tile
//!   added onto the input-gradient rows its window covers (one kernel row of taps at a time).
//!
//! The kernel is AVX-512 where the CPU has it (detected at run time) and plain Rust, which the
//! compiler vectorises for the baseline target, elsewhere.
// The AVX-512 kernel works on raw pointers: `tiles` checks every extent against its slice
// before the first call.
#![allow(unsafe_code)]

use candle_core::{bail, CpuStorage, CustomOp3, DType, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

use super::{cpu_f32, grads_to_tensors, with_bwd_slices, ConvSpec, Geom};

/// Memory order of a 4-d activation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActLayout {
    /// `[N, C, H, W]` (candle's and PyTorch's default; the encoders' image input).
    Nchw,
    /// `[N, H, W, C]` (channels last; what [`conv2d_nhwc`] returns).
    Nhwc,
}

/// A layer's input: f32 images one after the other, or one view of a `u8
/// [N, views, groups, C, H, W]` batch converted (`x · scale`) a block at a time, so the f32
/// images never exist whole (they would be written to memory and read back: 8 % of a
/// training run).
#[derive(Clone, Copy)]
enum Src<'a> {
    F32(&'a [f32]),
    U8 {
        data: &'a [u8],
        scale: f32,
        views: usize,
        view: usize,
        groups: usize,
    },
}

/// One image of a [`Src`], as stored.
#[derive(Clone, Copy)]
enum Image<'a> {
    F32(&'a [f32]),
    /// The bytes and the scale they are multiplied by.
    U8(&'a [u8], f32),
}

impl<'a> Src<'a> {
    /// Image `i` (of `img` values) in place.
    fn image(&self, i: usize, img: usize) -> Image<'a> {
        match *self {
            Src::F32(x) => Image::F32(&x[i * img..(i + 1) * img]),
            Src::U8 {
                data,
                scale,
                views,
                view,
                groups,
            } => {
                let (n, g) = (i / groups, i % groups);
                let off = ((n * views + view) * groups + g) * img;
                Image::U8(&data[off..off + img], scale)
            }
        }
    }

    /// Images `i0..i0 + nb` (of `img` values each), contiguous.
    fn block(&self, i0: usize, nb: usize, img: usize) -> alloc::borrow::Cow<'a, [f32]> {
        match *self {
            Src::F32(x) => alloc::borrow::Cow::Borrowed(&x[i0 * img..(i0 + nb) * img]),
            Src::U8 { .. } => {
                // Appended image by image: zeroing the block first was a pass as long as
                // the conversion.
                let mut out = Vec::with_capacity(nb * img);
                for k in 0..nb {
                    match self.image(i0 + k, img) {
                        Image::U8(data, scale) => u8_to_f32_append(&mut out, data, scale),
                        Image::F32(x) => out.extend_from_slice(x),
                    }
                }
                alloc::borrow::Cow::Owned(out)
            }
        }
    }
}

/// `src[i] · scale` appended to `out`, 16 or 8 lanes at a time on AVX-512 or AVX2 CPUs (the baseline
/// target's version of the same loop ran at ~2 cycles per value, 8 % of a training run);
/// written in place, without zeroing the floats first.
fn u8_to_f32_append(out: &mut Vec<f32>, src: &[u8], scale: f32) {
    let start = out.len();
    out.reserve(src.len());
    let spare = &mut out.spare_capacity_mut()[..src.len()];
    #[cfg(target_arch = "x86_64")]
    match Simd::detect() {
        Some(Simd::Avx512(cpu)) => u8_to_f32_avx512_uninit(cpu, spare, src, scale),
        Some(Simd::Avx2(cpu)) => u8_to_f32_avx2_uninit(cpu, spare, src, scale),
        None => {
            for (d, s) in spare.iter_mut().zip(src) {
                d.write(f32::from(*s) * scale);
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    for (d, s) in spare.iter_mut().zip(src) {
        d.write(f32::from(*s) * scale);
    }
    // SAFETY: the loop above wrote all `src.len()` floats after `start`, within capacity.
    unsafe { out.set_len(start + src.len()) };
}

/// The loop of [`u8_to_f32_append`] compiled for a wider instruction set (the same values,
/// bit for bit), callable only with the proof that the CPU has it.
macro_rules! u8_to_f32_for {
    ($name:ident, $proof:ty, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        fn $name(_cpu: $proof, dst: &mut [core::mem::MaybeUninit<f32>], src: &[u8], scale: f32) {
            #[target_feature(enable = $features)]
            fn convert(dst: &mut [core::mem::MaybeUninit<f32>], src: &[u8], scale: f32) {
                for (d, s) in dst.iter_mut().zip(src) {
                    d.write(f32::from(*s) * scale);
                }
            }
            // SAFETY: the proof type exists only where run-time detection found the features.
            unsafe { convert(dst, src, scale) }
        }
    };
}

u8_to_f32_for!(u8_to_f32_avx512_uninit, Avx512, "avx512f");
u8_to_f32_for!(u8_to_f32_avx2_uninit, Avx2Fma, "avx2");

/// Floats per vector of the kernel.
const LANES: usize = 16;

/// Output positions per weight-gradient pass (see [`Plan::backward`]).
const DW_POSITIONS: usize = 256;

/// `labels` in `n` chunks of `chunk` (the output's blocks), or `n` empty slices when empty.
fn label_blocks(labels: &mut [u64], n: usize, chunk: usize) -> Vec<&mut [u64]> {
    if labels.is_empty() {
        (0..n).map(|_| <&mut [u64]>::default()).collect()
    } else {
        labels.chunks_mut(chunk).collect()
    }
}

/// Bits `4j..4j + 4` set when the 4 × 4 window `j` of the 32 bytes at `at` (rows `w`
/// apart) holds one value, its first byte: eight of the first layer's windows per call.
///
/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn uniform4_avx2(img: &[u8], at: usize, w: usize) -> u32 {
    use core::arch::x86_64::*;
    assert!(
        at + 3 * w + 32 <= img.len(),
        "uniform4_avx2: band past the image"
    );
    let first = _mm256_setr_epi8(
        0, 0, 0, 0, 4, 4, 4, 4, 8, 8, 8, 8, 12, 12, 12, 12, 0, 0, 0, 0, 4, 4, 4, 4, 8, 8, 8, 8, 12,
        12, 12, 12,
    );
    let p = img.as_ptr().wrapping_add(at);
    // SAFETY: the four 32-byte rows at p + ky·w lie inside `img` (asserted above).
    unsafe {
        let r0 = _mm256_loadu_si256(p.cast());
        let spread = _mm256_shuffle_epi8(r0, first);
        let mut eq = _mm256_cmpeq_epi8(r0, spread);
        for ky in 1..4 {
            let r = _mm256_loadu_si256(p.add(ky * w).cast());
            eq = _mm256_and_si256(eq, _mm256_cmpeq_epi8(r, spread));
        }
        _mm256_movemask_epi8(eq) as u32
    }
}

/// A layer's rows in the shared labels' slots, for its backward (see [`ConvStack`]'s).
struct SharedRows<'a> {
    /// Per row (window), its slot, or [`NO_SLOT`].
    slot: &'a [u8],
    /// Per slot, one of its rows (`usize::MAX`: none in this layer).
    reps: &'a [usize],
    /// Per slot, the output gradient summed over its rows (`o` floats each).
    sums: &'a [f32],
}

/// A row in no shared slot.
const NO_SLOT: u8 = u8::MAX;
/// Labels shared in a stack's backward (the most common ones of its first layer).
const MAX_SHARED: usize = 64;

/// The label of a window not known to equal any other (see [`Plan::row_labels`]).
const NO_LABEL: u64 = u64::MAX;
/// Distinct labels a block computes once each; windows of further labels are computed.
const MAX_LABELS: usize = 16;

/// What the kernel does with a finished tile.
#[derive(Clone, Copy)]
struct Epilogue<'a> {
    /// Added per output column (length: the tile's vectors × 16).
    bias: Option<&'a [f32]>,
    relu: bool,
    /// Add onto the output instead of overwriting it.
    accumulate: bool,
}

/// Rows of the kernel's tile for `v` vectors: as many accumulators as the 32 vector registers
/// leave room for, and no more rows than general registers can point at (one per row; beyond
/// ten they spill and every step reloads them).
const fn tile_rows(v: usize) -> usize {
    match v {
        1 | 2 => 10,
        3 => 8,
        _ => 6,
    }
}

/// Portable kernel: same contract as [`avx512::micro`], bounds-checked.
#[allow(clippy::too_many_arguments)]
fn micro_portable<const R: usize, const V: usize>(
    a: &[f32],
    rows: &[usize; R],
    steps: &[usize],
    b: &[f32],
    b_stride: usize,
    out: &mut [f32],
    rows_out: &[usize; R],
    nr: usize,
    epi: Epilogue<'_>,
) {
    let mut acc = [[[0f32; LANES]; V]; R];
    for (t, &s) in steps.iter().enumerate() {
        let brow = &b[t * b_stride..t * b_stride + V * LANES];
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let x = a[rows[r] + s];
            for (v, acc_rv) in acc_r.iter_mut().enumerate() {
                for (l, acc_l) in acc_rv.iter_mut().enumerate() {
                    *acc_l += x * brow[v * LANES + l];
                }
            }
        }
    }
    for r in 0..nr {
        let o = &mut out[rows_out[r]..rows_out[r] + V * LANES];
        for (i, (dst, &val)) in o.iter_mut().zip(acc[r].as_flattened()).enumerate() {
            let mut y = val + epi.bias.map_or(0.0, |b| b[i]);
            if epi.accumulate {
                y += *dst;
            }
            *dst = if epi.relu { y.max(0.0) } else { y };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Epilogue, Geom, LANES};
    use core::arch::x86_64::*;
    use core::mem::MaybeUninit;

    /// Transposes the 16 × 16 block `r` (row i, lane j → row j, lane i) in registers.
    #[target_feature(enable = "avx512f")]
    fn transpose16(r: &mut [__m512; 16]) {
        let mut u = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            u[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            u[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        // Per 128-bit lane L: r[4g + m] = rows 4g..4g+4 of column 4L + m.
        for g in 0..4 {
            let (a, b, c, d) = (u[4 * g], u[4 * g + 1], u[4 * g + 2], u[4 * g + 3]);
            r[4 * g] = _mm512_shuffle_ps::<0x44>(a, c);
            r[4 * g + 1] = _mm512_shuffle_ps::<0xEE>(a, c);
            r[4 * g + 2] = _mm512_shuffle_ps::<0x44>(b, d);
            r[4 * g + 3] = _mm512_shuffle_ps::<0xEE>(b, d);
        }
        for h in 0..2 {
            for m in 0..4 {
                let (a, b) = (r[8 * h + m], r[8 * h + 4 + m]);
                u[8 * h + m] = _mm512_shuffle_f32x4::<0x88>(a, b);
                u[8 * h + 4 + m] = _mm512_shuffle_f32x4::<0xDD>(a, b);
            }
        }
        for m in 0..8 {
            r[m] = _mm512_shuffle_f32x4::<0x88>(u[m], u[8 + m]);
            r[8 + m] = _mm512_shuffle_f32x4::<0xDD>(u[m], u[8 + m]);
        }
    }

    /// One NCHW image `xi` through a layer with kernel = stride = 4 and 16 output channels
    /// (`w` OIHW, `K = C·16` taps in `(c, ky, kx)` order), output channels-last:
    /// `out[(oy·OW + ox)·16 + o] = act(Σ_t w[o·K + t] · x_t(oy, ox) + bias[o])`.
    ///
    /// A tile is 16 positions (a vector) × the 16 channels (16 accumulators): per window row
    /// `(c, ky)` four loads give the 64 inputs of the 16 windows, two permutes and a blend per
    /// `kx` give each tap's input vector, and 16 multiply-adds with the weights broadcast from
    /// memory use it; the finished tile is transposed in registers and stored channels-last.
    /// The taps are summed in the order of the general kernel (t = 0, 1, …, from zero, then
    /// the bias, then ReLU), so the result is the same bit for bit.
    pub(super) fn patch_forward(
        _cpu: super::Avx512,
        xi: super::Image<'_>,
        g: &Geom,
        w: &[f32],
        bias: &[f32],
        relu: bool,
        out: &mut [MaybeUninit<f32>],
    ) {
        #[target_feature(enable = "avx512f")]
        #[allow(clippy::needless_range_loop, clippy::too_many_arguments)]
        fn run<const U8: bool>(
            xf: &[f32],
            xu: &[u8],
            scale: f32,
            g: &Geom,
            w: &[f32],
            bias: &[f32],
            relu: bool,
            out: &mut [MaybeUninit<f32>],
        ) {
            let (c, h, wd, oh, ow) = (g.c, g.h, g.w, g.oh, g.ow);
            let k = c * 16;
            assert!(g.o == LANES && g.kh == 4 && g.kw == 4 && g.stride == 4);
            assert!(ow.is_multiple_of(LANES) && 4 * oh <= h && 4 * ow <= wd);
            let img_len = if U8 { xu.len() } else { xf.len() };
            assert!(img_len >= c * h * wd && w.len() >= LANES * k && bias.len() >= LANES);
            assert!(out.len() >= oh * ow * LANES);
            // For kx, lane j picks element 4(j mod 8) + kx of the 32 in (lo, hi).
            let idx: [__m512i; 4] = core::array::from_fn(|kx| {
                let v: [i32; 16] = core::array::from_fn(|j| (4 * (j % 8) + kx) as i32);
                // SAFETY: 16 i32s are 64 bytes; unaligned loads are allowed.
                unsafe { _mm512_loadu_si512(v.as_ptr().cast()) }
            });
            // SAFETY: bias has 16 floats (asserted).
            let bv = unsafe { _mm512_loadu_ps(bias.as_ptr()) };
            let zero = _mm512_setzero_ps();
            let sv = _mm512_set1_ps(scale);
            let (xp, up) = (xf.as_ptr(), xu.as_ptr());
            let (wp, op) = (w.as_ptr(), out.as_mut_ptr().cast::<f32>());
            for oy in 0..oh {
                for ox0 in (0..ow).step_by(LANES) {
                    let mut acc = [zero; 16];
                    for ci in 0..c {
                        for ky in 0..4 {
                            let row = (ci * h + 4 * oy + ky) * wd + 4 * ox0;
                            // SAFETY: 4·ox0 + 64 ≤ 4·OW ≤ W, so the 64 values from `row` lie
                            // in image row (ci, 4oy + ky), inside the image (asserted extents).
                            let z: [__m512; 4] = core::array::from_fn(|q| unsafe {
                                if U8 {
                                    // x · scale exactly as `f32::from(x) * scale`.
                                    let b = _mm_loadu_si128(up.add(row + 16 * q).cast());
                                    let v = _mm512_cvtepi32_ps(_mm512_cvtepu8_epi32(b));
                                    _mm512_mul_ps(v, sv)
                                } else {
                                    _mm512_loadu_ps(xp.add(row + 16 * q))
                                }
                            });
                            for kx in 0..4 {
                                let lo = _mm512_permutex2var_ps(z[0], idx[kx], z[1]);
                                let hi = _mm512_permutex2var_ps(z[2], idx[kx], z[3]);
                                let b = _mm512_mask_blend_ps(0xFF00, lo, hi);
                                let t = (ci * 4 + ky) * 4 + kx;
                                for o in 0..16 {
                                    // SAFETY: o·K + t < 16·K ≤ w.len().
                                    let wv = unsafe { _mm512_set1_ps(*wp.add(o * k + t)) };
                                    acc[o] = _mm512_fmadd_ps(b, wv, acc[o]);
                                }
                            }
                        }
                    }
                    // acc[o] lane j: channel o of position ox0 + j; after the transpose
                    // acc[j] holds the 16 channels of position ox0 + j.
                    transpose16(&mut acc);
                    for (j, a) in acc.iter().enumerate() {
                        let mut y = _mm512_add_ps(*a, bv);
                        if relu {
                            y = _mm512_max_ps(y, zero);
                        }
                        // SAFETY: (oy·OW + ox0 + j)·16 + 16 ≤ OH·OW·16 ≤ out.len().
                        unsafe { _mm512_storeu_ps(op.add((oy * ow + ox0 + j) * LANES), y) };
                    }
                }
            }
        }
        // SAFETY: an `Avx512` exists only where the CPU has AVX-512F.
        unsafe {
            match xi {
                super::Image::F32(x) => run::<false>(x, &[], 0.0, g, w, bias, relu, out),
                super::Image::U8(x, scale) => run::<true>(&[], x, scale, g, w, bias, relu, out),
            }
        }
    }

    /// `acc[r][v] = Σ_t a[rows[r] + steps[t]] · b[t·b_stride + 16v .. +16]`, then for the
    /// first `nr` rows `out[rows_out[r] + 16v ..] = act((out +) acc + bias)`.
    ///
    /// # Safety
    /// The CPU has AVX-512F; every `a`, `b` and `out` offset named above (for `r < R`,
    /// `t < steps.len()`, `v < V`) lies inside the allocation its pointer points into; `out`
    /// aliases neither `a` nor `b`.
    #[target_feature(enable = "avx512f")]
    // Indexing acc[r][v] by both loop counters is what keeps the tile in registers.
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub(super) unsafe fn micro<const R: usize, const V: usize>(
        a: *const f32,
        rows: &[usize; R],
        steps: &[usize],
        b: *const f32,
        b_stride: usize,
        out: *mut f32,
        rows_out: &[usize; R],
        nr: usize,
        epi: Epilogue<'_>,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        let ar: [*const f32; R] = core::array::from_fn(|r| a.wrapping_add(rows[r]));
        let mut bp = b;
        for &s in steps {
            let bv: [__m512; V] = core::array::from_fn(|v| {
                // SAFETY: b + t·b_stride + 16v .. +16 is in bounds by the function's contract.
                unsafe { _mm512_loadu_ps(bp.add(v * LANES)) }
            });
            for r in 0..R {
                // SAFETY: a + rows[r] + steps[t] is in bounds by the function's contract.
                let x = unsafe { _mm512_set1_ps(*ar[r].add(s)) };
                for v in 0..V {
                    acc[r][v] = _mm512_fmadd_ps(x, bv[v], acc[r][v]);
                }
            }
            bp = bp.wrapping_add(b_stride);
        }
        let zero = _mm512_setzero_ps();
        for r in 0..nr.min(R) {
            for v in 0..V {
                // SAFETY: in bounds by the contract; bias has V·16 elements when present.
                unsafe {
                    let o = out.add(rows_out[r] + v * LANES);
                    let mut y = acc[r][v];
                    if let Some(bias) = epi.bias {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(bias.as_ptr().add(v * LANES)));
                    }
                    if epi.accumulate {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(o));
                    }
                    if epi.relu {
                        y = _mm512_max_ps(y, zero);
                    }
                    _mm512_storeu_ps(o, y);
                }
            }
        }
    }
}

/// The general kernel for AVX2 + FMA CPUs (AMD Zen, Intel before AVX-512): a tile of
/// [`AVX2_ROWS`] rows × one 16-float vector (two 8-float registers), 12 accumulators of the 16
/// registers. Each element is summed in the same order with the same fused multiply-adds as
/// [`avx512::micro`], so both give the same results bit for bit.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Epilogue;
    use core::arch::x86_64::*;

    /// `acc[r] = Σ_t a[rows[r] + steps[t]] · b[t·b_stride .. +16]`, then for the first `nr`
    /// rows `out[rows_out[r] ..+16] = act((out +) acc + bias)`.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; every `a`, `b` and `out` offset named above (for `r < R`,
    /// `t < steps.len()`) lies inside the allocation its pointer points into; `out` aliases
    /// neither `a` nor `b`.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
    pub(super) unsafe fn micro<const R: usize>(
        a: *const f32,
        rows: &[usize; R],
        steps: &[usize],
        b: *const f32,
        b_stride: usize,
        out: *mut f32,
        rows_out: &[usize; R],
        nr: usize,
        epi: Epilogue<'_>,
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let ar: [*const f32; R] = core::array::from_fn(|r| a.wrapping_add(rows[r]));
        let mut bp = b;
        for &s in steps {
            // SAFETY: b + t·b_stride .. +16 is in bounds by the function's contract.
            let (b0, b1) = unsafe { (_mm256_loadu_ps(bp), _mm256_loadu_ps(bp.add(8))) };
            for r in 0..R {
                // SAFETY: a + rows[r] + steps[t] is in bounds by the function's contract.
                let x = unsafe { _mm256_broadcast_ss(&*ar[r].add(s)) };
                acc[r][0] = _mm256_fmadd_ps(x, b0, acc[r][0]);
                acc[r][1] = _mm256_fmadd_ps(x, b1, acc[r][1]);
            }
            bp = bp.wrapping_add(b_stride);
        }
        let zero = _mm256_setzero_ps();
        for r in 0..nr.min(R) {
            for h in 0..2 {
                // SAFETY: in bounds by the contract; bias has 16 elements when present.
                unsafe {
                    let o = out.add(rows_out[r] + 8 * h);
                    let mut y = acc[r][h];
                    if let Some(bias) = epi.bias {
                        y = _mm256_add_ps(y, _mm256_loadu_ps(bias.as_ptr().add(8 * h)));
                    }
                    if epi.accumulate {
                        y = _mm256_add_ps(y, _mm256_loadu_ps(o));
                    }
                    if epi.relu {
                        y = _mm256_max_ps(y, zero);
                    }
                    _mm256_storeu_ps(o, y);
                }
            }
        }
    }
}

/// Rows of the AVX2 kernel's tile: 6 × 2 accumulators, two registers for `b` and one for the
/// broadcast input leave one of the 16 free.
const AVX2_ROWS: usize = 6;

/// Proof that this CPU has AVX2 and FMA (see [`Avx512`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Avx2Fma(());

impl Avx2Fma {
    /// `Some` when the CPU has AVX2 and FMA.
    pub fn detect() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        {
            (std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma"))
            .then_some(Avx2Fma(()))
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            None
        }
    }
}

/// The vector instruction set the kernels run with, proven present by run-time detection.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Simd {
    /// 16-float registers: the general kernel and the fused first-layer forward.
    Avx512(Avx512),
    /// 8-float registers: the general kernel (same sums as AVX-512, bit for bit, also where
    /// overlapping rows are added onto the output: the input gradient).
    Avx2(Avx2Fma),
}

impl Simd {
    /// The widest set this CPU has: AVX-512F, else AVX2 + FMA, else `None` (the portable
    /// kernel).
    pub fn detect() -> Option<Self> {
        Avx512::detect()
            .map(Simd::Avx512)
            .or_else(|| Avx2Fma::detect().map(Simd::Avx2))
    }

    fn avx512(self) -> Option<Avx512> {
        match self {
            Simd::Avx512(c) => Some(c),
            Simd::Avx2(_) => None,
        }
    }
}

/// Proof that this CPU has AVX-512F: only [`Avx512::detect`] makes one (the field is
/// private), so no call site reaches the AVX-512 kernels without run-time detection having
/// succeeded first. Copying it around is fine: the CPU does not change.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Avx512(());

impl Avx512 {
    /// `Some` when the CPU has AVX-512F.
    pub fn detect() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f").then_some(Avx512(()))
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            None
        }
    }
}

/// Whether the AVX-512 kernel runs on this CPU.
pub fn has_avx512() -> bool {
    Avx512::detect().is_some()
}

/// Where [`tiles`] writes: `len` floats at `ptr`, exclusively borrowed for `'a`. Built from
/// initialised floats, or from not yet written memory that only the AVX-512 kernel fills (its
/// first pass over a tile stores before any pass loads).
struct OutBuf<'a> {
    ptr: *mut f32,
    len: usize,
    init: bool,
    _borrow: core::marker::PhantomData<&'a mut [f32]>,
}

impl<'a> OutBuf<'a> {
    fn init(s: &'a mut [f32]) -> Self {
        Self {
            ptr: s.as_mut_ptr(),
            len: s.len(),
            init: true,
            _borrow: core::marker::PhantomData,
        }
    }

    fn uninit(s: &'a mut [core::mem::MaybeUninit<f32>]) -> Self {
        Self {
            ptr: s.as_mut_ptr().cast(),
            len: s.len(),
            init: false,
            _borrow: core::marker::PhantomData,
        }
    }

    /// The floats as possibly uninitialised memory (for code that only writes them).
    fn as_uninit(&mut self) -> &mut [core::mem::MaybeUninit<f32>] {
        // SAFETY: built from an exclusive borrow of `len` floats (initialised or not) at `ptr`
        // that lives for 'a; `MaybeUninit` asks nothing of the values, and `self` is borrowed
        // mutably for the slice's lifetime.
        unsafe { core::slice::from_raw_parts_mut(self.ptr.cast(), self.len) }
    }

    /// The floats as a slice, for the portable kernel.
    fn as_slice(&mut self) -> &mut [f32] {
        assert!(
            self.init,
            "conv kernel: the portable kernel needs initialised output"
        );
        // SAFETY: built from an exclusive borrow of `len` initialised floats at `ptr` that
        // lives for 'a, and `self` is borrowed mutably for the slice's lifetime.
        unsafe { core::slice::from_raw_parts_mut(self.ptr, self.len) }
    }
}

/// For `i < rows_a.len()` and each of the `vecs` vectors `v`:
/// `out[rows_out[i] + 16v ..] = epi(Σ_t a[rows_a[i] + steps[t]] · b[t·b_stride + 16v ..])`,
/// tiled over rows and over groups of up to four vectors. Panics if an extent does not fit
/// its slice (a bug in the caller, checked before any unsafe access).
#[allow(clippy::too_many_arguments)]
fn tiles(
    a: &[f32],
    rows_a: &[usize],
    steps: &[usize],
    b: &[f32],
    b_stride: usize,
    vecs: usize,
    out: &mut OutBuf<'_>,
    rows_out: &[usize],
    epi: Epilogue<'_>,
    fast: Option<Simd>,
) {
    assert_eq!(
        rows_a.len(),
        rows_out.len(),
        "conv kernel: row tables differ"
    );
    if rows_a.is_empty() || vecs == 0 {
        return;
    }
    let max = |v: &[usize]| v.iter().copied().max().unwrap_or(0);
    let (ra, ro) = (max(rows_a), max(rows_out));
    if !steps.is_empty() {
        assert!(ra + max(steps) < a.len(), "conv kernel: a too small");
        assert!(
            (steps.len() - 1) * b_stride + vecs * LANES <= b.len(),
            "conv kernel: b too small"
        );
    }
    assert!(ro + vecs * LANES <= out.len, "conv kernel: out too small");
    if let Some(bias) = epi.bias {
        assert!(bias.len() >= vecs * LANES, "conv kernel: bias too small");
    }
    let mut v0 = 0;
    while v0 < vecs {
        let vg = (vecs - v0).min(4);
        let e = Epilogue {
            bias: epi.bias.map(|b| &b[v0 * LANES..]),
            ..epi
        };
        match vg {
            // A few rows that 10 does not divide but 8 does (the first layer's 64 taps in its
            // weight gradient): tiles of 8, none repeated.
            1 if rows_a.len() <= 128
                && rows_a.len().is_multiple_of(8)
                && !rows_a.len().is_multiple_of(10) =>
            {
                group::<8, 1>(a, rows_a, steps, b, b_stride, v0, out, rows_out, e, fast)
            }
            1 => group::<{ tile_rows(1) }, 1>(
                a, rows_a, steps, b, b_stride, v0, out, rows_out, e, fast,
            ),
            2 => group::<{ tile_rows(2) }, 2>(
                a, rows_a, steps, b, b_stride, v0, out, rows_out, e, fast,
            ),
            3 => group::<{ tile_rows(3) }, 3>(
                a, rows_a, steps, b, b_stride, v0, out, rows_out, e, fast,
            ),
            _ => group::<{ tile_rows(4) }, 4>(
                a, rows_a, steps, b, b_stride, v0, out, rows_out, e, fast,
            ),
        }
        v0 += vg;
    }
}

/// One group of `V` vectors starting at vector `v0`, all row tiles. Extents checked by
/// [`tiles`].
#[allow(clippy::too_many_arguments)]
fn group<const R: usize, const V: usize>(
    a: &[f32],
    rows_a: &[usize],
    steps: &[usize],
    b: &[f32],
    b_stride: usize,
    v0: usize,
    out: &mut OutBuf<'_>,
    rows_out: &[usize],
    epi: Epilogue<'_>,
    fast: Option<Simd>,
) {
    let col = v0 * LANES;
    // Steps in chunks whose rows of `b` (16 KiB) stay in L1 while every row tile passes over
    // them; partial sums go through `out`, the bias on the first chunk, ReLU on the last.
    let kc = (4096 / (V * LANES)).max(1);
    let n_steps = steps.len();
    if n_steps <= kc {
        let bp = b.get(col..).unwrap_or(&[]);
        tile_rows_pass::<R, V>(
            a, rows_a, steps, bp, b_stride, out, rows_out, col, epi, fast,
        );
        return;
    }
    for (ci, chunk) in steps.chunks(kc).enumerate() {
        let first = ci == 0;
        let last = (ci + 1) * kc >= n_steps;
        let e = Epilogue {
            bias: if first { epi.bias } else { None },
            accumulate: epi.accumulate || !first,
            relu: epi.relu && last,
        };
        let bp = &b[col + ci * kc * b_stride..];
        tile_rows_pass::<R, V>(a, rows_a, chunk, bp, b_stride, out, rows_out, col, e, fast);
    }
}

/// All row tiles of one vector group over `steps`, `b` starting at the group's first step
/// and column, the output at column `col` of each of `rows_out`'s rows. Extents checked by
/// [`tiles`].
#[allow(clippy::too_many_arguments)]
fn tile_rows_pass<const R: usize, const V: usize>(
    a: &[f32],
    rows_a: &[usize],
    steps: &[usize],
    b: &[f32],
    b_stride: usize,
    out: &mut OutBuf<'_>,
    rows_out: &[usize],
    col: usize,
    epi: Epilogue<'_>,
    fast: Option<Simd>,
) {
    #[cfg(target_arch = "x86_64")]
    if let Some(Simd::Avx2(_)) = fast {
        if epi.accumulate && out.init {
            // Added onto `out`, whose rows may overlap (the input gradient's windows; a
            // forward's output, which may start uninitialised, has distinct rows): every
            // vector of a tile of rows into a scratch block, then added row by row, each row's
            // vectors in order, as the AVX-512 kernel stores them; so an element that several
            // rows reach gets their sums in the same order on both kernels, bit for bit.
            let mut tmp = [0f32; AVX2_ROWS * 4 * LANES];
            let plain = Epilogue {
                bias: None,
                relu: false,
                accumulate: false,
            };
            let zero_relu = |y: f32| if epi.relu { y.max(0.0) } else { y };
            for (ta, to) in rows_a.chunks(AVX2_ROWS).zip(rows_out.chunks(AVX2_ROWS)) {
                let nr = ta.len();
                let ra: [usize; AVX2_ROWS] = core::array::from_fn(|r| ta[r.min(nr - 1)]);
                for v in 0..V {
                    let rt: [usize; AVX2_ROWS] = core::array::from_fn(|r| (r * V + v) * LANES);
                    // SAFETY: `fast` holds an [`Avx2Fma`], which only run-time detection
                    // makes; `tiles` checked every a/b offset of the group's V vectors (this
                    // is vector v of them); `tmp` holds AVX2_ROWS rows of V ≤ 4 vectors, and
                    // row r's vector v is at (r·V + v)·16.
                    unsafe {
                        avx2::micro::<AVX2_ROWS>(
                            a.as_ptr(),
                            &ra,
                            steps,
                            b[v * LANES..].as_ptr(),
                            b_stride,
                            tmp.as_mut_ptr(),
                            &rt,
                            AVX2_ROWS,
                            plain,
                        );
                    }
                }
                let o = out.as_slice();
                for (r, &row) in to.iter().enumerate() {
                    for v in 0..V {
                        let dst = &mut o[row + col + v * LANES..][..LANES];
                        let src = &tmp[(r * V + v) * LANES..][..LANES];
                        for (l, (d, &y)) in dst.iter_mut().zip(src).enumerate() {
                            // The AVX-512 kernel's order: (sum + bias) + out, then ReLU.
                            let y = match epi.bias {
                                Some(bias) => y + bias[v * LANES + l],
                                None => y,
                            };
                            *d = zero_relu(y + *d);
                        }
                    }
                }
            }
            return;
        }
        // One vector at a time: sixteen registers hold one vector's tile of rows.
        for v in 0..V {
            let e = Epilogue {
                bias: epi.bias.map(|bias| &bias[v * LANES..]),
                ..epi
            };
            let bv = &b[v * LANES..];
            for (ta, to) in rows_a.chunks(AVX2_ROWS).zip(rows_out.chunks(AVX2_ROWS)) {
                let nr = ta.len();
                let ra: [usize; AVX2_ROWS] = core::array::from_fn(|r| ta[r.min(nr - 1)]);
                let ro: [usize; AVX2_ROWS] =
                    core::array::from_fn(|r| to[r.min(nr - 1)] + col + v * LANES);
                // SAFETY: `fast` holds an [`Avx2Fma`], which only run-time detection makes;
                // `tiles` checked every a/b/out offset of the group's V vectors (this is
                // vector v of them); the output is written as in the AVX-512 case below.
                unsafe {
                    avx2::micro::<AVX2_ROWS>(
                        a.as_ptr(),
                        &ra,
                        steps,
                        bv.as_ptr(),
                        b_stride,
                        out.ptr,
                        &ro,
                        nr,
                        e,
                    );
                }
            }
        }
        return;
    }
    for (ta, to) in rows_a.chunks(R).zip(rows_out.chunks(R)) {
        let nr = ta.len();
        // Short tiles repeat their last row; only the first `nr` are stored.
        let ra: [usize; R] = core::array::from_fn(|r| ta[r.min(nr - 1)]);
        let ro: [usize; R] = core::array::from_fn(|r| to[r.min(nr - 1)] + col);
        #[cfg(target_arch = "x86_64")]
        if let Some(Simd::Avx512(_)) = fast {
            // SAFETY: `fast` holds an [`Avx512`], which only run-time detection makes; `tiles`
            // checked that every a/b/out offset the kernel forms is inside its slice (`b`
            // here starts at step t0 and column `col`: (T-1-t0)·b_stride + 16V ≤ b.len());
            // `out` is an exclusive borrow; where it is not yet initialised the kernel's
            // first pass stores every element of the tile before a later pass loads it.
            unsafe {
                avx512::micro::<R, V>(
                    a.as_ptr(),
                    &ra,
                    steps,
                    b.as_ptr(),
                    b_stride,
                    out.ptr,
                    &ro,
                    nr,
                    epi,
                );
            }
            continue;
        }
        let _ = fast;
        micro_portable::<R, V>(a, &ra, steps, b, b_stride, out.as_slice(), &ro, nr, epi);
    }
}

/// The labels a stack's backward shares (see [`SharedRows`]): its first layer's with two
/// windows or more, the most common first (ties by value), at most [`MAX_SHARED`].
fn shared_labels(labels: &[u64]) -> Vec<u64> {
    let mut counts: std::collections::HashMap<u64, usize> = std::collections::HashMap::new();
    // Counted run by run (the fill's windows come in long runs).
    for run in labels.chunk_by(|a, b| a == b) {
        if run[0] != NO_LABEL {
            *counts.entry(run[0]).or_default() += run.len();
        }
    }
    let mut by_count: Vec<(u64, usize)> = counts.into_iter().filter(|&(_, n)| n >= 2).collect();
    by_count.sort_unstable_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    by_count
        .into_iter()
        .take(MAX_SHARED)
        .map(|(l, _)| l)
        .collect()
}

/// A layer's rows for its backward's [`SharedRows`]: each row's slot (`lab`: the layer's
/// window labels), one row per slot, and per slot the output gradient `g` (`o` floats a row)
/// summed over its rows, plus `from_above` (what the layer above's shared windows give the
/// slot) through this layer's ReLU mask where it has one (`relu_out`: its output; the
/// slot's rows hold one value, so one mask).
fn shared_rows(
    lab: &[u64],
    slot_of: &std::collections::HashMap<u64, u8>,
    slots: usize,
    g: &[f32],
    o: usize,
    from_above: Option<&[f32]>,
    relu_out: Option<&[f32]>,
) -> (Vec<u8>, Vec<usize>, Vec<f32>) {
    // Runs of one label are the rule (the fill): look up each new one once.
    let mut run = (NO_LABEL, NO_SLOT);
    let slot: Vec<u8> = lab
        .iter()
        .map(|&lv| {
            if lv != run.0 {
                run = (lv, slot_of.get(&lv).copied().unwrap_or(NO_SLOT));
            }
            run.1
        })
        .collect();
    let mut reps = vec![usize::MAX; slots];
    let mut sums = vec![0f32; slots * o];
    for (r, &sl) in slot.iter().enumerate().filter(|(_, &s)| s != NO_SLOT) {
        let si = usize::from(sl);
        if reps[si] == usize::MAX {
            reps[si] = r;
        }
        let sum = &mut sums[si * o..(si + 1) * o];
        sum.iter_mut()
            .zip(&g[r * o..(r + 1) * o])
            .for_each(|(s, v)| *s += v);
    }
    if let Some(t) = from_above {
        for (si, &rep) in reps.iter().enumerate().filter(|(_, &r)| r != usize::MAX) {
            for oc in 0..o {
                if relu_out.is_none_or(|y| y[rep * o + oc] > 0.0) {
                    sums[si * o + oc] += t[si * o + oc];
                }
            }
        }
    }
    (slot, reps, sums)
}

/// What a layer's shared windows give each slot one layer down. A shared window's input
/// positions all carry its label (that is how the label was given), so the layer below needs
/// only their sum: the slot's gradient sum times the weight (`w`, OIHW, `o × c × per`) summed
/// over the kernel's positions.
fn passed_down(
    reps: &[usize],
    sums: &[f32],
    w: &[f32],
    (o, c, per): (usize, usize, usize),
) -> Vec<f32> {
    let wsum: Vec<f32> = w
        .chunks_exact(per)
        .take(o * c)
        .map(|k| k.iter().sum())
        .collect();
    let mut t = vec![0f32; reps.len() * c];
    for (si, _) in reps.iter().enumerate().filter(|(_, &r)| r != usize::MAX) {
        for oc in 0..o {
            let sv = sums[si * o + oc];
            if sv == 0.0 {
                continue;
            }
            for ci in 0..c {
                t[si * c + ci] += sv * wsum[oc * c + ci];
            }
        }
    }
    t
}

/// Sizes of a channels-last convolution and the offset tables of its windows.
#[derive(Clone, Debug)]
struct Plan {
    g: Geom,
    input: ActLayout,
    /// Offset of each tap (in the packed weight's `k` order) from its window's corner.
    taps: Vec<usize>,
    /// Offset of each output position's window corner within one image.
    corners: Vec<usize>,
    /// [`Plan::k_order`].
    k_order: Vec<usize>,
    /// The fused forward of an image layer with 16 output channels (see [`Plan::patch`]).
    patch: bool,
    fast: Option<Simd>,
}

impl Plan {
    fn new(
        x: &[usize],
        input: ActLayout,
        w: &[usize],
        spec: ConvSpec,
        fast: Option<Simd>,
    ) -> Result<Self> {
        let nchw = match (input, x) {
            (ActLayout::Nchw, _) => x.to_vec(),
            (ActLayout::Nhwc, &[n, h, wd, c]) => vec![n, c, h, wd],
            (ActLayout::Nhwc, _) => bail!("conv2d_nhwc: expected a 4-d input, got {x:?}"),
        };
        let g = Geom::new(&nchw, w, spec)?;
        if g.pad != 0 {
            bail!("conv2d_nhwc: the direct kernel takes no padding");
        }
        let (c, h, wd) = (g.c, g.h, g.w);
        let mut taps = Vec::with_capacity(g.k());
        let mut corners = Vec::with_capacity(g.p());
        match input {
            ActLayout::Nchw => {
                for ci in 0..c {
                    for ky in 0..g.kh {
                        for kx in 0..g.kw {
                            taps.push((ci * h + ky) * wd + kx);
                        }
                    }
                }
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        corners.push(oy * g.stride * wd + ox * g.stride);
                    }
                }
            }
            ActLayout::Nhwc => {
                for ky in 0..g.kh {
                    for kx in 0..g.kw {
                        for ci in 0..c {
                            taps.push((ky * wd + kx) * c + ci);
                        }
                    }
                }
                for oy in 0..g.oh {
                    for ox in 0..g.ow {
                        corners.push((oy * g.stride * wd + ox * g.stride) * c);
                    }
                }
            }
        }
        Ok(Self {
            k_order: Self::k_order(&g, input),
            patch: Self::patch(&g, input, spec, fast),
            g,
            input,
            taps,
            corners,
            fast,
        })
    }

    /// Images per parallel block: at most 2,048 output positions and 512 KiB of input (both
    /// stay in L2 while every tile passes over them). Not a function of the thread count: the
    /// weight gradient sums the blocks' partial sums in block order, so the same blocks on 1
    /// or 8 threads give the same gradient bit for bit.
    fn block(&self) -> usize {
        let g = &self.g;
        let by_cache = (2048 / g.p().max(1)).min((128 * 1024) / g.img().max(1));
        by_cache.clamp(1, g.n.max(1))
    }

    /// Window corners of `nb` consecutive images, relative to the first.
    fn corners_of(&self, nb: usize) -> Vec<usize> {
        let img = self.g.img();
        (0..nb)
            .flat_map(|i| self.corners.iter().map(move |c| i * img + c))
            .collect()
    }

    /// Weight `[O, C, KH, KW]` with `k` in the taps' order: `[K, O]` if `k_major`, else
    /// `[O, K]`.
    fn pack(&self, w: &[f32], k_major: bool) -> Vec<f32> {
        let (o, k) = (self.g.o, self.g.k());
        let mut p = vec![0f32; k * o];
        for (oc, wo) in w.chunks_exact(k).take(o).enumerate() {
            for (ki, &kk) in self.k_order.iter().enumerate() {
                let at = if k_major { ki * o + oc } else { oc * k + ki };
                p[at] = wo[kk];
            }
        }
        p
    }

    /// For each packed `k`, its index in the OIHW weight's `(c, ky, kx)` order (a table: the
    /// two divisions per weight of computing it cost 4 % of a training run).
    fn k_order(g: &Geom, input: ActLayout) -> Vec<usize> {
        let (c, kh, kw) = (g.c, g.kh, g.kw);
        let nhwc = input == ActLayout::Nhwc;
        (0..g.k())
            .map(move |ki| {
                if nhwc {
                    let (tap, ci) = (ki / c, ki % c);
                    let (ky, kx) = (tap / kw, tap % kw);
                    (ci * kh + ky) * kw + kx
                } else {
                    ki
                }
            })
            .collect()
    }

    /// Whether the forward takes [`avx512::patch_forward`] (the same sums as the general
    /// kernel, bit for bit): on AVX-512 CPUs, an NCHW input (the images) with kernel = stride
    /// = 4, 16 output channels and whole 16-position rows of output (the compact encoder's
    /// first layer at 64² or 128²). With the output channels as the general kernel's vectors
    /// (one vector) every multiply-add there needs its own broadcast input value, and that
    /// layer ran at a quarter of the FMA peak. (Its weight gradient stays on the general
    /// kernel: a vectors-over-positions version, summing in another order, was only ~3 %
    /// faster, the pass being bound by reading the images and gradients.)
    fn patch(g: &Geom, input: ActLayout, spec: ConvSpec, fast: Option<Simd>) -> bool {
        fast.and_then(Simd::avx512).is_some()
            && input == ActLayout::Nchw
            && !spec.input_grad
            && g.o == LANES
            && g.kh == 4
            && g.kw == 4
            && g.stride == 4
            && g.ow.is_multiple_of(LANES)
    }

    fn forward(&self, x: &[f32], w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
        self.forward_src(Src::F32(x), w, bias, relu)
    }

    fn forward_src(&self, x: Src<'_>, w: &[f32], bias: &[f32], relu: bool) -> Vec<f32> {
        self.forward_labelled(x, None, w, bias, relu).0
    }

    /// [`Plan::forward_src`] that computes each distinct uniform window once (see
    /// [`Plan::row_labels`]) and copies its output to the other windows of the same label:
    /// they have the same inputs in the same order, so the same output bit for bit. The
    /// masked images are mostly fill (83–99 % of the first layer's 4×4 windows in DOCIR's
    /// and OCR's groups), and so are the next layers' windows over it. `labels_in` labels
    /// the input's positions (the previous layer's output labels); the output's labels are
    /// returned for the next layer, `None` where nothing is labelled.
    fn forward_labelled(
        &self,
        x: Src<'_>,
        labels_in: Option<&[u64]>,
        w: &[f32],
        bias: &[f32],
        relu: bool,
    ) -> (Vec<f32>, Option<Vec<u64>>) {
        let g = &self.g;
        let (o, p) = (g.o, g.p());
        let wp = self.pack(w, true);
        let len = g.n * p * o;
        let bsz = self.block();
        let block_len = bsz * p * o;
        let epi = Epilogue {
            bias: Some(bias),
            relu,
            accumulate: false,
        };
        let labelled = self.labels_apply(x, labels_in);
        let block = |bi: usize, mut out_b: OutBuf<'_>, lab_b: &mut [u64]| {
            let nb = out_b.len / (p * o);
            let i0 = bi * bsz;
            if labelled {
                self.row_labels(x, labels_in, i0, nb, lab_b);
            }
            #[cfg(target_arch = "x86_64")]
            if let (true, Some(cpu)) = (self.patch, self.fast.and_then(Simd::avx512)) {
                // Images read in place (u8 converted in the kernel, no f32 block).
                let out = out_b.as_uninit();
                for (i, oi) in out.chunks_exact_mut(p * o).enumerate() {
                    avx512::patch_forward(cpu, x.image(i0 + i, g.img()), g, w, bias, relu, oi);
                }
                return;
            }
            let xb = x.block(i0, nb, g.img());
            let xb: &[f32] = &xb;
            let rows_a = self.corners_of(nb);
            let rows_out: Vec<usize> = (0..nb * p).map(|i| i * o).collect();
            if !labelled {
                tiles(
                    xb,
                    &rows_a,
                    &self.taps,
                    &wp,
                    o,
                    o / LANES,
                    &mut out_b,
                    &rows_out,
                    epi,
                    self.fast,
                );
                return;
            }
            // One row computed per label, the rest copied from it.
            let mut reps: Vec<(u64, usize)> = Vec::new();
            let mut dups: Vec<(usize, usize)> = Vec::new();
            let (mut ca, mut co) = (Vec::with_capacity(nb * p), Vec::with_capacity(nb * p));
            for (r, &l) in lab_b.iter().enumerate() {
                if l != NO_LABEL {
                    if let Some(&(_, rep)) = reps.iter().find(|(k, _)| *k == l) {
                        dups.push((r, rep));
                        continue;
                    }
                    if reps.len() < MAX_LABELS {
                        reps.push((l, r));
                    }
                }
                ca.push(rows_a[r]);
                co.push(rows_out[r]);
            }
            tiles(
                xb,
                &ca,
                &self.taps,
                &wp,
                o,
                o / LANES,
                &mut out_b,
                &co,
                epi,
                self.fast,
            );
            // Initialised or not, the rows copied from were stored by the tiles above.
            let out = out_b.as_uninit();
            for &(r, rep) in &dups {
                out.copy_within(rows_out[rep]..rows_out[rep] + o, rows_out[r]);
            }
        };
        let mut labels = vec![NO_LABEL; if labelled { g.n * p } else { 0 }];
        let nblocks = g.n.div_ceil(bsz.max(1));
        let lab_chunk = (bsz * p).max(1);
        if self.fast.is_none() {
            let mut out = vec![0f32; len];
            out.par_chunks_mut(block_len)
                .zip(label_blocks(&mut labels, nblocks, lab_chunk))
                .enumerate()
                .for_each(|(bi, (ob, lb))| block(bi, OutBuf::init(ob), lb));
            return (out, labelled.then_some(labels));
        }
        // The output is written once, so it is not zeroed first (that pass cost ~6 % of an
        // inference step).
        let mut out: Vec<f32> = Vec::with_capacity(len);
        out.spare_capacity_mut()[..len]
            .par_chunks_mut(block_len)
            .zip(label_blocks(&mut labels, nblocks, lab_chunk))
            .enumerate()
            .for_each(|(bi, (ob, lb))| block(bi, OutBuf::uninit(ob), lb));
        // SAFETY: the blocks cover 0..len, and in each every element is stored: the tiles
        // store rows i·o of the positions they compute × all o/16 vectors (the first pass over
        // the steps without accumulation), and each other position's row is copied from a
        // computed one after the tiles; `patch_forward` stores all p·16 of each image (a
        // panic before this line leaves the Vec empty).
        unsafe { out.set_len(len) };
        (out, labelled.then_some(labels))
    }

    /// Whether [`Plan::row_labels`] labels this layer's windows: the images' layer read as
    /// `u8` (at most 7 channels, a label packs one byte each), or a channels-last layer whose
    /// input positions are labelled.
    fn labels_apply(&self, x: Src<'_>, labels_in: Option<&[u64]>) -> bool {
        let g = &self.g;
        if !SHARE_WINDOWS.with(core::cell::Cell::get) {
            return false;
        }
        match (self.input, x, labels_in) {
            (ActLayout::Nchw, Src::U8 { .. }, _) => g.c <= 7,
            (ActLayout::Nhwc, _, Some(l)) => l.len() == g.n * g.h * g.w,
            _ => false,
        }
    }

    /// The label of each window of images `i0..i0 + nb` (`out`: `nb · p` of them): equal
    /// labels mean equal window contents, [`NO_LABEL`] that the window is not known to
    /// equal any other. On the images (`u8`, NCHW), a window whose every channel holds one
    /// value is labelled with those values; on a labelled channels-last input, a window
    /// whose every position has the same label takes that label (the previous layer gave
    /// those positions the same output, so the window holds the same values).
    fn row_labels(
        &self,
        x: Src<'_>,
        labels_in: Option<&[u64]>,
        i0: usize,
        nb: usize,
        out: &mut [u64],
    ) {
        let g = &self.g;
        let p = g.p();
        match (self.input, x, labels_in) {
            #[cfg(target_arch = "x86_64")]
            (ActLayout::Nchw, Src::U8 { .. }, _)
                if g.kw == 4
                    && g.kh == 4
                    && g.stride == 4
                    && g.w == 4 * g.ow
                    && g.w.is_multiple_of(32)
                    && std::arch::is_x86_feature_detected!("avx2") =>
            {
                // The compact encoder's first layer: eight windows' rows at a time.
                let plane = g.h * g.w;
                for (i, lab) in out.chunks_exact_mut(p).enumerate().take(nb) {
                    let Image::U8(img, _) = x.image(i0 + i, g.img()) else {
                        lab.fill(NO_LABEL);
                        continue;
                    };
                    lab.fill(0);
                    for ci in 0..g.c {
                        for oy in 0..g.oh {
                            let base = ci * plane + oy * 4 * g.w;
                            for q in 0..g.w / 32 {
                                let at = base + 32 * q;
                                // SAFETY: the arm's guard checked that the CPU has AVX2.
                                let m = unsafe { uniform4_avx2(img, at, g.w) };
                                for j in 0..8 {
                                    let l = &mut lab[oy * g.ow + 8 * q + j];
                                    if *l == NO_LABEL {
                                        continue;
                                    }
                                    *l = if (m >> (4 * j)) & 0xF == 0xF {
                                        *l | u64::from(img[at + 4 * j]) << (8 * ci)
                                    } else {
                                        NO_LABEL
                                    };
                                }
                            }
                        }
                    }
                }
            }
            (ActLayout::Nchw, Src::U8 { .. }, _) => {
                let plane = g.h * g.w;
                for (i, lab) in out.chunks_exact_mut(p).enumerate().take(nb) {
                    let Image::U8(img, _) = x.image(i0 + i, g.img()) else {
                        lab.fill(NO_LABEL);
                        continue;
                    };
                    for (l, &corner) in lab.iter_mut().zip(&self.corners) {
                        let mut key = 0u64;
                        let mut uniform = true;
                        'ch: for ci in 0..g.c {
                            let first = img[corner + ci * plane];
                            for ky in 0..g.kh {
                                let at = corner + ci * plane + ky * g.w;
                                if img[at..at + g.kw].iter().any(|&v| v != first) {
                                    uniform = false;
                                    break 'ch;
                                }
                            }
                            key |= u64::from(first) << (8 * ci);
                        }
                        *l = if uniform { key } else { NO_LABEL };
                    }
                }
            }
            (ActLayout::Nhwc, _, Some(lin)) => {
                let (h, w) = (g.h, g.w);
                for (i, lab) in out.chunks_exact_mut(p).enumerate().take(nb) {
                    let li = &lin[(i0 + i) * h * w..(i0 + i + 1) * h * w];
                    for (r, l) in lab.iter_mut().enumerate() {
                        let (oy, ox) = (r / g.ow, r % g.ow);
                        let base = oy * g.stride * w + ox * g.stride;
                        let first = li[base];
                        let same = first != NO_LABEL
                            && (0..g.kh).all(|ky| {
                                li[base + ky * w..base + ky * w + g.kw]
                                    .iter()
                                    .all(|&v| v == first)
                            });
                        *l = if same { first } else { NO_LABEL };
                    }
                }
            }
            _ => out.fill(NO_LABEL),
        }
    }

    /// (dx if asked, dW `[O, C, KH, KW]`, db) from the output gradient `gm` (ReLU mask applied).
    fn backward(
        &self,
        x: &[f32],
        w: &[f32],
        gm: &[f32],
        input_grad: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
        self.backward_skipping(Src::F32(x), w, gm, input_grad, None, None)
    }

    /// [`Plan::backward`] on any source. With `dx_mask`, the input gradient is zeroed where
    /// `dx_mask` (the previous layer's ReLU output, the input) is not positive, block by
    /// block while the block is in cache (the same values as masking afterwards).
    ///
    /// With `shared`, the rows (windows) in a shared label's slot are left out: their output
    /// gradients are not read (`shared.sums` has each slot's sum), the weight gradient gets
    /// the slot's window times that sum once and the bias gradient the sum, and the input
    /// gradient skips them (the caller adds their part to the slot's sum one layer down: see
    /// [`ConvStack`]'s backward). The same products summed in another order: the gradients
    /// differ from the unshared ones by float rounding, and are still the same for the same
    /// inputs on any thread count.
    fn backward_skipping(
        &self,
        x: Src<'_>,
        w: &[f32],
        gm: &[f32],
        input_grad: bool,
        dx_mask: Option<&[f32]>,
        shared: Option<&SharedRows<'_>>,
    ) -> (Option<Vec<f32>>, Vec<f32>, Vec<f32>) {
        let g = &self.g;
        let (o, p, k) = (g.o, g.p(), g.k());
        let bsz = self.block();
        let n_blocks = g.n.div_ceil(bsz);
        let wq = input_grad.then(|| self.pack(w, false));
        let mut dx = input_grad.then(|| vec![0f32; g.n * g.img()]);
        let dw_rows: Vec<usize> = (0..k).map(|i| i * o).collect();
        let chan_steps: Vec<usize> = (0..o).collect();
        let acc_epi = Epilogue {
            bias: None,
            relu: false,
            accumulate: true,
        };
        // Per-block partial sums of dWp [K, O] and db, reduced below.
        let work = |bi: usize, dxb: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
            let i0 = bi * bsz;
            let nb = bsz.min(g.n - i0);
            let xb = x.block(i0, nb, g.img());
            let xb: &[f32] = &xb;
            let gb = &gm[i0 * p * o..(i0 + nb) * p * o];
            let corners = self.corners_of(nb);
            let mut dwp = vec![0f32; k * o];
            let mut db = vec![0f32; o];
            // The rows outside the shared slots (all rows without `shared`).
            let kept: Option<Vec<usize>> = shared.map(|s| {
                let slot = &s.slot[i0 * p..(i0 + nb) * p];
                (0..nb * p).filter(|&r| slot[r] == NO_SLOT).collect()
            });
            // Every tile of taps streams the positions' inputs and gradients: a few hundred
            // positions at a time keep both in L2.
            match &kept {
                None => {
                    for (pi, cs) in corners.chunks(DW_POSITIONS).enumerate() {
                        tiles(
                            xb,
                            &self.taps,
                            cs,
                            &gb[pi * DW_POSITIONS * o..],
                            o,
                            o / LANES,
                            &mut OutBuf::init(&mut dwp),
                            &dw_rows,
                            acc_epi,
                            self.fast,
                        );
                    }
                    for row in gb.chunks_exact(o) {
                        db.iter_mut().zip(row).for_each(|(d, v)| *d += v);
                    }
                }
                Some(kept) => {
                    let mut gk = Vec::with_capacity(DW_POSITIONS.min(kept.len()) * o);
                    for rows in kept.chunks(DW_POSITIONS) {
                        let cs: Vec<usize> = rows.iter().map(|&r| corners[r]).collect();
                        gk.clear();
                        for &r in rows {
                            gk.extend_from_slice(&gb[r * o..(r + 1) * o]);
                        }
                        tiles(
                            xb,
                            &self.taps,
                            &cs,
                            &gk,
                            o,
                            o / LANES,
                            &mut OutBuf::init(&mut dwp),
                            &dw_rows,
                            acc_epi,
                            self.fast,
                        );
                    }
                    for &r in kept {
                        let row = &gb[r * o..(r + 1) * o];
                        db.iter_mut().zip(row).for_each(|(d, v)| *d += v);
                    }
                }
            }
            if let (Some(dxb), Some(wq)) = (dxb, wq.as_ref()) {
                // One kernel row of taps (KW·C contiguous floats in NHWC) at a time.
                let span = g.kw * g.c;
                let every: Vec<usize>;
                let rows: &[usize] = match &kept {
                    Some(kept) => kept,
                    None => {
                        every = (0..nb * p).collect();
                        &every
                    }
                };
                let rows_a: Vec<usize> = rows.iter().map(|&r| r * o).collect();
                let mut out = OutBuf::init(dxb);
                for ky in 0..g.kh {
                    let rows_out: Vec<usize> =
                        rows.iter().map(|&r| corners[r] + ky * g.w * g.c).collect();
                    tiles(
                        gb,
                        &rows_a,
                        &chan_steps,
                        &wq[ky * span..],
                        k,
                        span / LANES,
                        &mut out,
                        &rows_out,
                        acc_epi,
                        self.fast,
                    );
                }
            }
            (dwp, db)
        };
        let partials: Vec<(Vec<f32>, Vec<f32>)> = match dx.as_mut() {
            Some(dx) => dx
                .par_chunks_mut(bsz * g.img())
                .enumerate()
                .map(|(bi, dxb)| {
                    let r = work(bi, Some(&mut *dxb));
                    if let Some(y) = dx_mask {
                        let y = &y[bi * bsz * g.img()..][..dxb.len()];
                        for (d, yi) in dxb.iter_mut().zip(y) {
                            *d = if *yi > 0.0 { *d } else { 0.0 };
                        }
                    }
                    r
                })
                .collect(),
            None => (0..n_blocks)
                .into_par_iter()
                .map(|bi| work(bi, None))
                .collect(),
        };
        // Summed in block order, not in whatever tree work stealing made: the same inputs
        // give the same gradient bit for bit.
        let (mut dwp, mut db) = (vec![0f32; k * o], vec![0f32; o]);
        for (pw, pb) in &partials {
            dwp.iter_mut().zip(pw).for_each(|(x, y)| *x += y);
            db.iter_mut().zip(pb).for_each(|(x, y)| *x += y);
        }
        // Each shared slot once: its window (the same in all its rows) times its sum.
        if let Some(s) = shared {
            for (si, &rep) in s.reps.iter().enumerate() {
                if rep == usize::MAX {
                    continue;
                }
                let sum = &s.sums[si * o..(si + 1) * o];
                let corner = self.corners[rep % p];
                let img = x.image(rep / p, g.img());
                let value = |t: usize| match img {
                    Image::F32(v) => v[corner + self.taps[t]],
                    Image::U8(v, scale) => f32::from(v[corner + self.taps[t]]) * scale,
                };
                for t in 0..k {
                    let xv = value(t);
                    if xv != 0.0 {
                        let row = &mut dwp[t * o..(t + 1) * o];
                        row.iter_mut().zip(sum).for_each(|(d, v)| *d += xv * v);
                    }
                }
                db.iter_mut().zip(sum).for_each(|(d, v)| *d += v);
            }
        }
        let mut dw = vec![0f32; o * k];
        for (ki, &kk) in self.k_order.iter().enumerate() {
            for oc in 0..o {
                dw[oc * k + kk] = dwp[ki * o + oc];
            }
        }
        (dx, dw, db)
    }

    /// Whether the direct kernel handles this problem (else [`conv2d_nhwc`] falls back).
    fn supported(&self, spec: ConvSpec) -> bool {
        let g = &self.g;
        // The input gradient is written channels-last, one kernel row (KW·C floats) at a time.
        g.o.is_multiple_of(LANES)
            && (!spec.input_grad
                || (self.input == ActLayout::Nhwc && (g.kw * g.c).is_multiple_of(LANES)))
    }
}

std::thread_local! {
    static FORCE_PORTABLE: core::cell::Cell<bool> = const { core::cell::Cell::new(false) };
}

std::thread_local! {
    static SHARE_WINDOWS: core::cell::Cell<bool> = const { core::cell::Cell::new(true) };
}

/// Whether later convolution stacks on this thread compute each distinct uniform window once
/// (the default, `true`; the same outputs bit for bit either way, the gradients the same up to
/// float rounding): for tests and benchmarks.
pub fn set_share_windows(on: bool) {
    SHARE_WINDOWS.with(|c| c.set(on));
}

/// Makes later [`conv2d_nhwc`] calls on this thread use the portable kernel even on AVX-512
/// CPUs (for tests and benchmarks).
pub fn set_force_portable(on: bool) {
    FORCE_PORTABLE.with(|f| f.set(on));
}

/// A dense layer `relu?(x · wᵀ + b)` on the direct kernel with its weight packed once (a 1×1
/// convolution over the rows). Each output is summed over the inputs in an order fixed by
/// the layer alone, so a row's result does not depend on the batch it is in, bit for bit,
/// and is the same on AVX-512 and AVX2 CPUs; `gemm` rounds a row differently in batches of
/// other sizes. Outputs are padded to the kernel's 16 lanes inside, with zero weights.
#[derive(Clone, Debug)]
pub struct DenseRows {
    /// `[k × o]`, `o` padded to 16.
    w: Vec<f32>,
    bias: Vec<f32>,
    steps: Vec<usize>,
    o: usize,
    out: usize,
    fast: Option<Simd>,
}

impl DenseRows {
    /// The layer with weight `w` `[out × k]` (row-major) and `bias` `[out]`; input `i`
    /// multiplies column `order[i]` of `w` (`None`: column `i`), so a layer can read its
    /// input in another order than it was trained with (a channels-last feature map for an
    /// `fc` trained on (c, h, w)). Errors name a length that does not fit.
    pub fn new(w: &[f32], bias: &[f32], out: usize, order: Option<&[usize]>) -> Result<Self> {
        let k = w.len().checked_div(out).unwrap_or(0);
        if out == 0 || k == 0 || w.len() != out * k || bias.len() != out {
            bail!(
                "dense layer: weight of {} floats and bias of {} for {out} outputs",
                w.len(),
                bias.len()
            );
        }
        if let Some(order) = order {
            let mut seen = vec![false; k];
            for &j in order {
                if j >= k || core::mem::replace(&mut seen[j], true) {
                    bail!("dense layer: the input order is not a permutation of 0..{k}");
                }
            }
            if order.len() != k {
                bail!(
                    "dense layer: an input order of {} for {k} inputs",
                    order.len()
                );
            }
        }
        let o = out.next_multiple_of(LANES);
        let mut wp = vec![0f32; k * o];
        for (i, row) in wp.chunks_exact_mut(o).enumerate() {
            let col = order.map_or(i, |ord| ord[i]);
            for (oc, d) in row.iter_mut().take(out).enumerate() {
                *d = w[oc * k + col];
            }
        }
        let mut b = vec![0f32; o];
        b[..out].copy_from_slice(bias);
        Ok(Self {
            w: wp,
            bias: b,
            steps: (0..k).collect(),
            o,
            out,
            fast: Simd::detect().filter(|_| !FORCE_PORTABLE.with(|f| f.get())),
        })
    }

    /// Inputs per row.
    pub fn inputs(&self) -> usize {
        self.steps.len()
    }

    /// Outputs per row.
    pub fn outputs(&self) -> usize {
        self.out
    }

    /// `[n × out]` for the rows of `x` (`n × k` floats). Errors when `x` is not whole rows.
    pub fn forward(&self, x: &[f32], relu: bool) -> Result<Vec<f32>> {
        let k = self.steps.len();
        if x.is_empty() || !x.len().is_multiple_of(k) {
            bail!("dense layer: {} floats are not rows of {k}", x.len());
        }
        let n = x.len() / k;
        let o = self.o;
        let mut y = vec![0f32; n * o];
        let rows_a: Vec<usize> = (0..n).map(|i| i * k).collect();
        let rows_out: Vec<usize> = (0..n).map(|i| i * o).collect();
        let epi = Epilogue {
            bias: Some(&self.bias),
            relu,
            accumulate: false,
        };
        tiles(
            x,
            &rows_a,
            &self.steps,
            &self.w,
            o,
            o / LANES,
            &mut OutBuf::init(&mut y),
            &rows_out,
            epi,
            self.fast,
        );
        if o != self.out {
            y = y
                .chunks_exact(o)
                .flat_map(|r| r[..self.out].iter().copied())
                .collect();
        }
        Ok(y)
    }
}

/// `relu?(conv2d(x, w) + b)` with a channels-last `[N, OH, OW, O]` result, for `x` in
/// `layout` (`[N, C, H, W]` or `[N, H, W, C]`), `w` `[O, C, KH, KW]` and `b` `[O]`.
///
/// On CPU f32 without padding, with `O` a multiple of 16 (and, when the input gradient is
/// wanted from a channels-last input, `KW·C` a multiple of 16), the direct kernel runs;
/// otherwise [`super::conv2d`] does, with the layouts permuted around it.
pub fn conv2d_nhwc(
    x: &Tensor,
    layout: ActLayout,
    w: &Tensor,
    b: Option<&Tensor>,
    spec: ConvSpec,
) -> Result<Tensor> {
    let (o, _, _, _) = w.dims4()?;
    let cpu_f32 = x.device().is_cpu() && x.dtype() == DType::F32 && w.dtype() == DType::F32;
    let fast = Simd::detect().filter(|_| !FORCE_PORTABLE.with(|f| f.get()));
    let plan = if cpu_f32 && spec.padding == 0 {
        Some(Plan::new(x.dims(), layout, w.dims(), spec, fast)?)
    } else {
        None
    };
    match plan {
        Some(plan) if plan.supported(spec) => {
            let b = match b {
                Some(b) => {
                    if b.dims() != [o] {
                        bail!("conv2d_nhwc: bias shape {:?}, expected [{o}]", b.dims());
                    }
                    b.contiguous()?
                }
                None => Tensor::zeros(o, DType::F32, x.device())?,
            };
            let op = DirectConv { spec, plan };
            x.contiguous()?.apply_op3(&w.contiguous()?, &b, op)
        }
        _ => {
            let xn = match layout {
                ActLayout::Nchw => x.clone(),
                ActLayout::Nhwc => x.permute((0, 3, 1, 2))?,
            };
            super::conv2d(&xn, w, b, spec)?
                .permute((0, 2, 3, 1))?
                .contiguous()
        }
    }
}

/// The op: its plan is built once, in [`conv2d_nhwc`], for the forward and the backward.
#[derive(Clone, Debug)]
struct DirectConv {
    spec: ConvSpec,
    plan: Plan,
}

impl DirectConv {
    fn check(&self, x: &[usize], w: &[usize]) -> Result<()> {
        let g = &self.plan.g;
        let want_x = match self.plan.input {
            ActLayout::Nchw => [g.n, g.c, g.h, g.w],
            ActLayout::Nhwc => [g.n, g.h, g.w, g.c],
        };
        if x != want_x || w != [g.o, g.c, g.kh, g.kw] {
            bail!(
                "conv2d_nhwc: op planned for input {want_x:?} and weight {:?}, called with \
                 {x:?} and {w:?}",
                [g.o, g.c, g.kh, g.kw]
            );
        }
        Ok(())
    }
}

impl CustomOp3 for DirectConv {
    fn name(&self) -> &'static str {
        "docir-conv2d-direct"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.check(l1.dims(), l2.dims())?;
        let plan = &self.plan;
        let x = cpu_f32(s1, l1, "input")?;
        let w = cpu_f32(s2, l2, "weight")?;
        let b = cpu_f32(s3, l3, "bias")?;
        if b.len() != plan.g.o {
            bail!(
                "conv2d_nhwc: bias has {} elements, expected {}",
                b.len(),
                plan.g.o
            );
        }
        let out = plan.forward(x, w, b, self.spec.relu);
        let g = plan.g;
        Ok((CpuStorage::F32(out), Shape::from((g.n, g.oh, g.ow, g.o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.check(x.dims(), w.dims())?;
        let input_grad = self.spec.input_grad && x.track_op();
        let relu = self.spec.relu;
        let grads = with_bwd_slices(x, w, res, grad, |[x, w, y, gr]| {
            // The output gradient with the fused ReLU's mask applied.
            let gm: Vec<f32> = if relu {
                gr.iter()
                    .zip(y)
                    .map(|(g, y)| if *y > 0.0 { *g } else { 0.0 })
                    .collect()
            } else {
                gr.to_vec()
            };
            Ok(self.plan.backward(x, w, &gm, input_grad))
        })?;
        grads_to_tensors(x, w, grads)
    }
}

/// A stack of convolutions from `[N, C, H, W]` images to the last layer's channels-last
/// `[N, OH, OW, O]` map, each `relu?(conv(x, w) + b)`: `layers` is `(weight, bias, spec)`
/// per layer, channels-last between them.
///
/// The same arithmetic as [`conv2d_nhwc`] layer after layer, bit for bit, as one op whose
/// backward walks the layers itself: in candle's graph each layer's output would get its
/// gradient by being zeroed and then added to (a pass of `memset` and one of `add` over every
/// activation, 8 % of a training run). The layers' outputs stay with the op until the
/// result is dropped, as the graph would hold them. The images get no gradient: a layer 0
/// with `input_grad` on an input that is a variable, or any layer the direct kernel does not
/// handle, runs [`conv2d_nhwc`] layer by layer instead.
///
/// # Errors
/// Shape mismatches between the layers, and candle errors.
pub fn conv_stack_nhwc(x: &Tensor, layers: &[(&Tensor, &Tensor, ConvSpec)]) -> Result<Tensor> {
    let chain = || -> Result<Tensor> {
        let mut y = x.clone();
        let mut layout = ActLayout::Nchw;
        for (w, b, spec) in layers {
            y = conv2d_nhwc(&y, layout, w, Some(b), *spec)?;
            layout = ActLayout::Nhwc;
        }
        Ok(y)
    };
    let Some((_, _, first)) = layers.first() else {
        bail!("conv_stack_nhwc: no layers");
    };
    if !(x.device().is_cpu() && x.dtype() == DType::F32) || (first.input_grad && x.track_op()) {
        return chain();
    }
    match ConvStack::plan(x.dims(), layers, None)? {
        Some(op) => {
            let (w, b) = ConvStack::flat_params(layers)?;
            x.contiguous()?.apply_op3(&w, &b, op)
        }
        None => chain(),
    }
}

/// [`conv_stack_nhwc`] on view `view` of `u8 [N, views, groups, C, H, W]` images in
/// `[0, 1]` (`x / 255`, as [`crate::obs::view_images_f32`]), converted a block of images at a
/// time inside the first layer: `[N·groups, OH, OW, O]`, bit for bit the same.
///
/// # Errors
/// As [`conv_stack_nhwc`]; images that are not u8 of rank 6, a view out of range.
pub fn conv_stack_images(
    images: &Tensor,
    view: usize,
    layers: &[(&Tensor, &Tensor, ConvSpec)],
) -> Result<Tensor> {
    let &[n, views, groups, c, h, w] = images.dims() else {
        bail!(
            "conv_stack_images: images of shape {:?}, expected [N, views, groups, C, H, W]",
            images.dims()
        );
    };
    if view >= views || images.dtype() != DType::U8 {
        bail!(
            "conv_stack_images: view {view} of {views} views of {:?} images (expected u8)",
            images.dtype()
        );
    }
    let fallback = || -> Result<Tensor> {
        let x = crate::obs::view_images_f32(images, view)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        conv_stack_nhwc(&x, layers)
    };
    if !images.device().is_cpu() {
        return fallback();
    }
    let source = ImageView {
        views,
        view,
        groups,
    };
    match ConvStack::plan(&[n * groups, c, h, w], layers, Some(source))? {
        Some(op) => {
            let (w, b) = ConvStack::flat_params(layers)?;
            images.contiguous()?.apply_op3(&w, &b, op)
        }
        None => fallback(),
    }
}

/// The view a [`ConvStack`] reads from `u8` images.
#[derive(Clone, Copy, Debug)]
struct ImageView {
    views: usize,
    view: usize,
    groups: usize,
}

impl ConvStack {
    /// The op for images of `dims` (`[N, C, H, W]`, per image), or `None` when the direct
    /// kernel does not take every layer.
    fn plan(
        dims: &[usize],
        layers: &[(&Tensor, &Tensor, ConvSpec)],
        images: Option<ImageView>,
    ) -> Result<Option<Self>> {
        if !layers
            .iter()
            .all(|(w, b, _)| w.dtype() == DType::F32 && b.dtype() == DType::F32)
        {
            return Ok(None);
        }
        let fast = Simd::detect().filter(|_| !FORCE_PORTABLE.with(|f| f.get()));
        let mut plans = Vec::with_capacity(layers.len());
        let mut dims = dims.to_vec();
        let mut layout = ActLayout::Nchw;
        for (i, (w, b, spec)) in layers.iter().enumerate() {
            // Only layer 0's input is the images: every later input's gradient is wanted.
            let spec = ConvSpec {
                input_grad: i > 0,
                ..*spec
            };
            if spec.padding != 0 || b.dims() != [w.dims4()?.0] {
                return Ok(None);
            }
            let plan = Plan::new(&dims, layout, w.dims(), spec, fast)?;
            if !plan.supported(spec) {
                return Ok(None);
            }
            let g = plan.g;
            dims = vec![g.n, g.oh, g.ow, g.o];
            layout = ActLayout::Nhwc;
            plans.push(plan);
        }
        Ok(Some(ConvStack {
            relu: layers.iter().map(|l| l.2.relu).collect(),
            w_off: offsets(plans.iter().map(|p| p.g.o * p.g.k())),
            b_off: offsets(plans.iter().map(|p| p.g.o)),
            plans,
            images,
            saved: std::sync::Mutex::new(Vec::new()),
            saved_labels: std::sync::Mutex::new(Vec::new()),
        }))
    }

    /// Every weight flattened and concatenated, and every bias.
    fn flat_params(layers: &[(&Tensor, &Tensor, ConvSpec)]) -> Result<(Tensor, Tensor)> {
        let flat = |ts: Vec<&Tensor>| -> Result<Tensor> {
            Tensor::cat(
                &ts.iter()
                    .map(|t| t.flatten_all())
                    .collect::<Result<Vec<_>>>()?,
                0,
            )
        };
        Ok((
            flat(layers.iter().map(|l| l.0).collect())?,
            flat(layers.iter().map(|l| l.1).collect())?,
        ))
    }

    /// The first layer's input from the op's first argument.
    fn source<'a>(&self, s: &'a CpuStorage, l: &Layout) -> Result<Src<'a>> {
        let g0 = &self.plans[0].g;
        match (self.images, s) {
            (Some(v), CpuStorage::U8(data)) => {
                let want = [g0.n / v.groups, v.views, v.groups, g0.c, g0.h, g0.w];
                if l.dims() != want {
                    bail!(
                        "conv_stack_images: op planned for images {want:?}, called with {:?}",
                        l.dims()
                    );
                }
                let Some((a, b)) = l.contiguous_offsets() else {
                    bail!("conv_stack_images: images must be contiguous");
                };
                Ok(Src::U8 {
                    data: &data[a..b],
                    scale: (1.0f64 / 255.0) as f32,
                    views: v.views,
                    view: v.view,
                    groups: v.groups,
                })
            }
            (None, _) => {
                if l.dims() != [g0.n, g0.c, g0.h, g0.w] {
                    bail!(
                        "conv_stack_nhwc: op planned for images {:?}, called with {:?}",
                        [g0.n, g0.c, g0.h, g0.w],
                        l.dims()
                    );
                }
                Ok(Src::F32(cpu_f32(s, l, "input")?))
            }
            (Some(_), _) => bail!("conv_stack_images: images must be u8"),
        }
    }
}

/// `[0, a, a + b, …]`.
fn offsets(lens: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut v = vec![0];
    for l in lens {
        v.push(v[v.len() - 1] + l);
    }
    v
}

/// [`conv_stack_nhwc`]'s op over (images, every weight flattened, every bias).
struct ConvStack {
    plans: Vec<Plan>,
    relu: Vec<bool>,
    w_off: Vec<usize>,
    b_off: Vec<usize>,
    /// Set when the first argument is `u8` images (see [`conv_stack_images`]).
    images: Option<ImageView>,
    /// The outputs of every layer but the last (the last is the op's result).
    saved: std::sync::Mutex<Vec<Vec<f32>>>,
    /// Each layer's window labels from the forward ([`Plan::row_labels`]), for the weight
    /// gradient's skipped zeros.
    saved_labels: std::sync::Mutex<Vec<Option<Vec<u64>>>>,
}

impl CustomOp3 for ConvStack {
    fn name(&self) -> &'static str {
        "docir-conv-stack-direct"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = self.source(s1, l1)?;
        let w = cpu_f32(s2, l2, "weights")?;
        let b = cpu_f32(s3, l3, "biases")?;
        let last = self.plans.len() - 1;
        if w.len() != self.w_off[last + 1] || b.len() != self.b_off[last + 1] {
            bail!(
                "conv_stack_nhwc: {} weights and {} biases, expected {} and {}",
                w.len(),
                b.len(),
                self.w_off[last + 1],
                self.b_off[last + 1]
            );
        }
        let mut saved: Vec<Vec<f32>> = Vec::with_capacity(last);
        let mut out = Vec::new();
        let mut labels: Vec<Option<Vec<u64>>> = Vec::with_capacity(last + 1);
        for (l, plan) in self.plans.iter().enumerate() {
            let input = if l == 0 { x } else { Src::F32(&saved[l - 1]) };
            let (y, lab) = plan.forward_labelled(
                input,
                labels.last().and_then(Option::as_deref),
                &w[self.w_off[l]..self.w_off[l + 1]],
                &b[self.b_off[l]..self.b_off[l + 1]],
                self.relu[l],
            );
            labels.push(lab);
            if l < last {
                saved.push(y);
            } else {
                out = y;
            }
        }
        *self
            .saved
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = saved;
        *self
            .saved_labels
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = labels;
        let g = &self.plans[last].g;
        Ok((CpuStorage::F32(out), Shape::from((g.n, g.oh, g.ow, g.o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let saved = self
            .saved
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let last = self.plans.len() - 1;
        if saved.len() != last {
            bail!("conv_stack_nhwc: backward before the forward");
        }
        let grad = grad.contiguous()?;
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (rs, rl) = res.storage_and_layout();
        let (gs, gl) = grad.storage_and_layout();
        let (Storage::Cpu(xs), Storage::Cpu(ws), Storage::Cpu(rs), Storage::Cpu(gs)) =
            (&*xs, &*ws, &*rs, &*gs)
        else {
            bail!("conv_stack_nhwc: backward got a non-CPU tensor");
        };
        let (dev, w_shape) = (x.device().clone(), w.shape().clone());
        let x = self.source(xs, xl)?;
        let w = cpu_f32(ws, wl, "weights")?;
        let y_last = cpu_f32(rs, rl, "output")?;
        // The output gradient with the fused ReLU's mask applied: the last layer's while
        // copied, the others' inside the next layer's input-gradient pass (`dx_mask`).
        let g_last = cpu_f32(gs, gl, "output gradient")?;
        let mut g: Vec<f32> = if self.relu[last] {
            g_last
                .iter()
                .zip(y_last)
                .map(|(gi, yi)| if *yi > 0.0 { *gi } else { 0.0 })
                .collect()
        } else {
            g_last.to_vec()
        };
        let mut dws: Vec<Vec<f32>> = vec![Vec::new(); last + 1];
        let mut dbs: Vec<Vec<f32>> = vec![Vec::new(); last + 1];
        let labels = self
            .saved_labels
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        // The labels shared in this backward: the first layer's most common (a later
        // layer's labels are the first layer's, carried on).
        let set = labels
            .first()
            .and_then(Option::as_deref)
            .map(shared_labels)
            .unwrap_or_default();
        let slot_of: std::collections::HashMap<u64, u8> =
            set.iter().enumerate().map(|(i, &l)| (l, i as u8)).collect();
        // Per slot, what the layer above's shared windows add to the slot's gradient here
        // (before this layer's ReLU mask).
        let mut from_above: Option<Vec<f32>> = None;
        for l in (0..=last).rev() {
            let input = if l == 0 { x } else { Src::F32(&saved[l - 1]) };
            let mask = (l > 0 && self.relu[l - 1]).then(|| saved[l - 1].as_slice());
            let wl = &w[self.w_off[l]..self.w_off[l + 1]];
            let o = self.plans[l].g.o;
            let relu_out = self.relu[l].then(|| if l < last { &saved[l][..] } else { y_last });
            let rows = labels
                .get(l)
                .and_then(Option::as_deref)
                .filter(|_| !set.is_empty())
                .map(|lab| {
                    shared_rows(
                        lab,
                        &slot_of,
                        set.len(),
                        &g,
                        o,
                        from_above.as_deref(),
                        relu_out,
                    )
                });
            let shared = rows
                .as_ref()
                .map(|(slot, reps, sums)| SharedRows { slot, reps, sums });
            let (dx, dwl, dbl) =
                self.plans[l].backward_skipping(input, wl, &g, l > 0, mask, shared.as_ref());
            from_above = rows.as_ref().filter(|_| l > 0).map(|(_, reps, sums)| {
                let pg = &self.plans[l].g;
                passed_down(reps, sums, wl, (o, pg.c, pg.kh * pg.kw))
            });
            dws[l] = dwl;
            dbs[l] = dbl;
            if let Some(dx) = dx {
                g = dx;
            }
        }
        let (dw, db) = (dws.concat(), dbs.concat());
        Ok((
            None,
            Some(Tensor::from_vec(dw, w_shape, &dev)?),
            Some(Tensor::from_vec(db, b.shape(), &dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn a_dense_layer_is_its_sums_in_any_input_order_and_refuses_bad_extents() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (n, k, out) = (7, 37, 21);
        let (w, b, x) = (
            rand_vec(out * k, &mut rng),
            rand_vec(out, &mut rng),
            rand_vec(n * k, &mut rng),
        );
        // The inputs reversed: input i multiplies column k - 1 - i.
        let order: Vec<usize> = (0..k).rev().collect();
        let xr: Vec<f32> = x
            .chunks_exact(k)
            .flat_map(|r| r.iter().rev().copied())
            .collect();
        for (d, input) in [
            (DenseRows::new(&w, &b, out, None).unwrap(), &x),
            (DenseRows::new(&w, &b, out, Some(&order)).unwrap(), &xr),
        ] {
            assert_eq!((d.inputs(), d.outputs()), (k, out));
            for relu in [false, true] {
                let y = d.forward(input, relu).unwrap();
                assert_eq!(y.len(), n * out);
                for r in 0..n {
                    for o in 0..out {
                        let mut e = f64::from(b[o]);
                        for i in 0..k {
                            e += f64::from(w[o * k + i]) * f64::from(x[r * k + i]);
                        }
                        let want = if relu { e.max(0.0) } else { e };
                        let got = f64::from(y[r * out + o]);
                        assert!(
                            (got - want).abs() < 1e-4,
                            "row {r} out {o}: {got} vs {want}"
                        );
                    }
                }
            }
        }
        assert!(DenseRows::new(&w, &b, out, Some(&order[1..])).is_err());
        let mut dup = order.clone();
        dup[0] = dup[1];
        assert!(DenseRows::new(&w, &b, out, Some(&dup)).is_err());
        assert!(DenseRows::new(&w[1..], &b, out, None).is_err());
        assert!(DenseRows::new(&w, &b[1..], out, None).is_err());
        let d = DenseRows::new(&w, &b, out, None).unwrap();
        assert!(d.forward(&x[1..], false).is_err());
        assert!(d.forward(&[], false).is_err());
    }

    fn rand_vec(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a.len(), b.len());
        let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs() / scale))
    }

    /// Forward and all gradients of [`conv2d_nhwc`] against the im2col + gemm op (itself
    /// checked against stock candle), for an NCHW-stored input given in `layout`. The input
    /// gradient is asked for on channels-last inputs (the direct kernel's case) only.
    #[allow(clippy::too_many_arguments)]
    fn check(
        layout: ActLayout,
        (n, c, h, wd): (usize, usize, usize, usize),
        o: usize,
        k: usize,
        stride: usize,
        relu: bool,
        portable: bool,
        seed: u64,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let dev = &Device::Cpu;
        let spec = ConvSpec {
            stride,
            padding: 0,
            relu,
            input_grad: layout == ActLayout::Nhwc,
        };
        let xn = Tensor::from_vec(rand_vec(n * c * h * wd, &mut rng), (n, c, h, wd), dev).unwrap();
        let w = Var::from_tensor(
            &Tensor::from_vec(rand_vec(o * c * k * k, &mut rng), (o, c, k, k), dev).unwrap(),
        )
        .unwrap();
        let b =
            Var::from_tensor(&Tensor::from_vec(rand_vec(o, &mut rng), o, dev).unwrap()).unwrap();
        let (oh, ow) = ((h - k) / stride + 1, (wd - k) / stride + 1);
        let probe =
            Tensor::from_vec(rand_vec(n * oh * ow * o, &mut rng), (n, oh, ow, o), dev).unwrap();
        let x = Var::from_tensor(&match layout {
            ActLayout::Nchw => xn.clone(),
            ActLayout::Nhwc => xn.permute((0, 2, 3, 1)).unwrap().contiguous().unwrap(),
        })
        .unwrap();
        set_force_portable(portable);
        let fast = conv2d_nhwc(&x, layout, &w, Some(&b), spec).unwrap();
        let gf = (&fast * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        set_force_portable(false);
        let xr = Var::from_tensor(&xn).unwrap();
        let slow = super::super::conv2d(&xr, &w, Some(&b), spec)
            .unwrap()
            .permute((0, 2, 3, 1))
            .unwrap();
        let gs = (&slow * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(max_rel(&fast, &slow) < 1e-4, "forward differs");
        for (name, v) in [("weight", &w), ("bias", &b)] {
            let e = max_rel(gf.get(v).unwrap(), gs.get(v).unwrap());
            assert!(e < 1e-4, "{name} gradient differs: {e}");
        }
        match layout {
            ActLayout::Nchw => assert!(gf.get(&x).is_none(), "input gradient not asked for"),
            ActLayout::Nhwc => {
                let dx_ref = gs.get(&xr).unwrap().permute((0, 2, 3, 1)).unwrap();
                let e = max_rel(gf.get(&x).unwrap(), &dx_ref);
                assert!(e < 1e-4, "input gradient differs: {e}");
            }
        }
    }

    #[test]
    fn nature_cnn_layers_match_the_gemm_op() {
        for portable in [false, true] {
            check(ActLayout::Nchw, (3, 4, 64, 64), 32, 8, 4, true, portable, 1);
            check(
                ActLayout::Nhwc,
                (2, 32, 15, 15),
                64,
                4,
                2,
                true,
                portable,
                2,
            );
            check(ActLayout::Nhwc, (5, 64, 6, 6), 64, 3, 1, true, portable, 3);
        }
    }

    #[test]
    fn compact_layers_match_the_gemm_op() {
        check(ActLayout::Nchw, (9, 4, 64, 64), 16, 4, 4, true, false, 4);
        check(ActLayout::Nhwc, (4, 16, 16, 16), 32, 3, 2, true, false, 5);
        check(ActLayout::Nhwc, (4, 32, 7, 7), 32, 3, 1, false, true, 6);
    }

    /// The AVX2 and AVX-512 kernels sum each element in the same order with fused
    /// multiply-adds, so a run gives the same curve on either CPU: both against each other
    /// where the CPU has both, and the AVX2 kernel against a scalar `mul_add` statement of the
    /// sums on any AVX2 CPU.
    #[test]
    fn the_avx2_kernel_sums_as_the_avx512_kernel() {
        let Some(avx2) = Avx2Fma::detect() else {
            return;
        };
        let mut rng = ChaCha8Rng::seed_from_u64(43);
        // Compact layers 0 (64 taps: one pass) and 1-2 (144 and 288 taps × 32 channels: the
        // steps in chunks through the output), the NHWC ones with their input gradient.
        for (dims, layout, o, k, stride) in [
            ([7, 4, 64, 64], ActLayout::Nchw, 16, 4, 4),
            ([5, 16, 16, 16], ActLayout::Nhwc, 32, 3, 2),
            ([5, 7, 7, 32], ActLayout::Nhwc, 32, 3, 1),
        ] {
            let spec = ConvSpec {
                input_grad: layout == ActLayout::Nhwc,
                ..ConvSpec::new(stride)
            };
            let c = if layout == ActLayout::Nchw {
                dims[1]
            } else {
                dims[3]
            };
            let plan = |fast| {
                let mut p = Plan::new(&dims, layout, &[o, c, k, k], spec, fast).unwrap();
                p.patch = false;
                p
            };
            let p2 = plan(Some(Simd::Avx2(avx2)));
            let g = p2.g;
            let x = rand_vec(g.n * g.img(), &mut rng);
            let w = rand_vec(o * c * k * k, &mut rng);
            let b = rand_vec(o, &mut rng);
            let gm = rand_vec(g.n * g.p() * o, &mut rng);
            let y2 = p2.forward(&x, &w, &b, true);
            let bw2 = p2.backward(&x, &w, &gm, spec.input_grad);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            if layout == ActLayout::Nchw {
                // out[(n·P + p)·O + oc] = relu(Σ_t x[corner + tap_t] · wp[t·O + oc] + b[oc]),
                // the taps summed from zero in order.
                let wp = p2.pack(&w, true);
                let mut want = vec![0f32; g.n * g.p() * o];
                for (pos, row) in want.chunks_exact_mut(o).enumerate() {
                    let corner = (pos / g.p()) * g.img() + p2.corners[pos % g.p()];
                    for (oc, dst) in row.iter_mut().enumerate() {
                        let mut acc = 0f32;
                        for (t, &tap) in p2.taps.iter().enumerate() {
                            acc = x[corner + tap].mul_add(wp[t * o + oc], acc);
                        }
                        *dst = (acc + b[oc]).max(0.0);
                    }
                }
                assert_eq!(bits(&y2), bits(&want), "AVX2 forward != mul_add sums");
            }
            if let Some(cpu) = Avx512::detect() {
                let p5 = plan(Some(Simd::Avx512(cpu)));
                assert_eq!(bits(&y2), bits(&p5.forward(&x, &w, &b, true)));
                let bw5 = p5.backward(&x, &w, &gm, spec.input_grad);
                assert_eq!(bits(&bw2.1), bits(&bw5.1), "weight gradients differ");
                assert_eq!(bits(&bw2.2), bits(&bw5.2), "bias gradients differ");
                if let (Some(a), Some(b)) = (&bw2.0, &bw5.0) {
                    assert_eq!(bits(a), bits(b), "input gradients differ");
                }
            }
            assert!(y2.iter().any(|&v| v > 0.0));
        }
    }

    #[test]
    fn the_fused_first_layer_is_the_general_kernel_bit_for_bit() {
        let Some(cpu) = Avx512::detect() else {
            return;
        };
        let cpu = Simd::Avx512(cpu);
        let mut rng = ChaCha8Rng::seed_from_u64(41);
        // 64² (one 16-position tile per output row) and 128 × 64 (two), 3 and 4 channels.
        for (n, c, h, wd) in [(5, 4, 64, 64), (3, 3, 68, 128)] {
            let spec = ConvSpec {
                input_grad: false,
                ..ConvSpec::new(4)
            };
            let plan = Plan::new(
                &[n, c, h, wd],
                ActLayout::Nchw,
                &[16, c, 4, 4],
                spec,
                Some(cpu),
            )
            .unwrap();
            assert!(plan.patch);
            let mut general = plan.clone();
            general.patch = false;
            let x = rand_vec(n * c * h * wd, &mut rng);
            let w = rand_vec(16 * c * 16, &mut rng);
            let b = rand_vec(16, &mut rng);
            for relu in [false, true] {
                let (y, z) = (
                    plan.forward(&x, &w, &b, relu),
                    general.forward(&x, &w, &b, relu),
                );
                assert!(y.iter().zip(&z).all(|(a, b)| a.to_bits() == b.to_bits()));
                assert!(y.iter().any(|&v| v != 0.0));
            }
        }
    }

    #[test]
    fn unsupported_shapes_fall_back_with_the_same_result() {
        // O = 5 is no multiple of 16; padding 1 is not taken by the direct kernel.
        check(ActLayout::Nhwc, (2, 3, 9, 9), 5, 3, 2, true, false, 7);
        let dev = &Device::Cpu;
        let x = Tensor::ones((1, 6, 6, 16), DType::F32, dev).unwrap();
        let w = Tensor::ones((16, 16, 3, 3), DType::F32, dev).unwrap();
        let spec = ConvSpec {
            padding: 1,
            ..ConvSpec::new(1)
        };
        let y = conv2d_nhwc(&x, ActLayout::Nhwc, &w, None, spec).unwrap();
        assert_eq!(y.dims(), [1, 6, 6, 16]);
        let v = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v[0], 4.0 * 16.0, "corner sees 2×2 taps of 16 channels");
    }

    #[test]
    fn gradients_are_bit_identical_across_runs() {
        let dev = &Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x = Tensor::from_vec(rand_vec(64 * 9 * 9 * 32, &mut rng), (64, 9, 9, 32), dev).unwrap();
        let x = Var::from_tensor(&x).unwrap();
        let w = Tensor::from_vec(rand_vec(32 * 32 * 9, &mut rng), (32, 32, 3, 3), dev).unwrap();
        let w = Var::from_tensor(&w).unwrap();
        let grads = || {
            let y = conv2d_nhwc(&x, ActLayout::Nhwc, &w, None, ConvSpec::new(1)).unwrap();
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            let bits = |t: &Tensor| -> Vec<u32> {
                let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                v.iter().map(|f| f.to_bits()).collect()
            };
            (bits(g.get(&w).unwrap()), bits(g.get(&x).unwrap()))
        };
        let first = grads();
        for _ in 0..4 {
            assert!(grads() == first, "gradients changed between identical runs");
        }
    }

    #[test]
    fn a_stack_is_its_layers_one_by_one_bit_for_bit() {
        let dev = &Device::Cpu;
        let bits = |t: &Tensor| -> Vec<u32> {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v.iter().map(|f| f.to_bits()).collect()
        };
        // Compact (with a last layer without ReLU) and NatureCNN.
        let stacks: [&[(usize, usize, usize, bool)]; 2] = [
            &[(16, 4, 4, true), (32, 3, 2, true), (32, 3, 1, false)],
            &[(32, 8, 4, true), (64, 4, 2, true), (64, 3, 1, true)],
        ];
        for (si, layers) in stacks.iter().enumerate() {
            for portable in [false, true] {
                let mut rng = ChaCha8Rng::seed_from_u64(20 + si as u64);
                let (n, c, h) = (5, 4, 64);
                let x =
                    Tensor::from_vec(rand_vec(n * c * h * h, &mut rng), (n, c, h, h), dev).unwrap();
                let mut vars = Vec::new();
                let mut ci = c;
                for &(o, k, _, _) in layers.iter() {
                    let w =
                        Tensor::from_vec(rand_vec(o * ci * k * k, &mut rng), (o, ci, k, k), dev)
                            .unwrap();
                    let b = Tensor::from_vec(rand_vec(o, &mut rng), o, dev).unwrap();
                    vars.push((Var::from_tensor(&w).unwrap(), Var::from_tensor(&b).unwrap()));
                    ci = o;
                }
                let specs: Vec<ConvSpec> = layers
                    .iter()
                    .enumerate()
                    .map(|(i, &(_, _, stride, relu))| ConvSpec {
                        stride,
                        padding: 0,
                        relu,
                        input_grad: i > 0,
                    })
                    .collect();
                set_force_portable(portable);
                let run = |stacked: bool| {
                    let y = if stacked {
                        let l: Vec<(&Tensor, &Tensor, ConvSpec)> = vars
                            .iter()
                            .zip(&specs)
                            .map(|((w, b), s)| (w.as_tensor(), b.as_tensor(), *s))
                            .collect();
                        conv_stack_nhwc(&x, &l).unwrap()
                    } else {
                        let mut y = x.clone();
                        let mut layout = ActLayout::Nchw;
                        for ((w, b), s) in vars.iter().zip(&specs) {
                            y = conv2d_nhwc(&y, layout, w, Some(b), *s).unwrap();
                            layout = ActLayout::Nhwc;
                        }
                        y
                    };
                    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                    let mut out = vec![bits(&y)];
                    for (w, b) in &vars {
                        out.push(bits(g.get(w).unwrap()));
                        out.push(bits(g.get(b).unwrap()));
                    }
                    out
                };
                let (stacked, chained) = (run(true), run(false));
                set_force_portable(false);
                assert_eq!(stacked.len(), chained.len());
                for (i, (a, b)) in stacked.iter().zip(&chained).enumerate() {
                    assert!(
                        a == b,
                        "stack {si}, portable {portable}: tensor {i} differs"
                    );
                }
                // Some gradient is not zero (else the comparison proves little).
                assert!(stacked[1].iter().any(|&v| v != 0));
            }
        }
    }

    #[test]
    fn a_stack_on_u8_views_is_the_stack_on_their_f32_images() {
        // Random images, and masked ones: mostly the fill (white, mask 0) with a few
        // objects, one of them a single colour, and a group that is fill alone, so the
        // forward's shared windows (`Plan::row_labels`) are taken at every layer.
        for masked in [false, true] {
            // Compact (the first layer's u64 test) and NatureCNN (the general one).
            for stack in [&[(16, 4), (32, 3), (32, 3)], &[(32, 8), (64, 4), (64, 3)]] {
                stack_on_u8_views(masked, stack);
            }
        }
    }

    #[test]
    fn image_windows_are_labelled_by_their_one_value() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (n, c, h) = (6, 4, 64);
        let data = masked_images(n, c, h, &mut rng);
        let plan = Plan::new(
            &[n, c, h, h],
            ActLayout::Nchw,
            &[16, c, 4, 4],
            ConvSpec::new(4),
            Simd::detect(),
        )
        .unwrap();
        let src = Src::U8 {
            data: &data,
            scale: 1.0 / 255.0,
            views: 1,
            view: 0,
            groups: 1,
        };
        let p = plan.g.p();
        let mut got = vec![0u64; n * p];
        plan.row_labels(src, None, 0, n, &mut got);
        let (plane, img) = (h * h, c * h * h);
        let mut uniform = 0;
        for i in 0..n {
            for oy in 0..16 {
                for ox in 0..16 {
                    let at = |ci: usize, y: usize, x: usize| {
                        data[i * img + ci * plane + (4 * oy + y) * h + 4 * ox + x]
                    };
                    let one = (0..c)
                        .all(|ci| (0..4).all(|y| (0..4).all(|x| at(ci, y, x) == at(ci, 0, 0))));
                    let want = if one {
                        uniform += 1;
                        (0..c).map(|ci| u64::from(at(ci, 0, 0)) << (8 * ci)).sum()
                    } else {
                        NO_LABEL
                    };
                    assert_eq!(
                        got[i * p + oy * 16 + ox],
                        want,
                        "image {i}, window ({oy}, {ox})"
                    );
                }
            }
        }
        // Both kinds are there.
        assert!(uniform > n * p / 2 && uniform < n * p);
    }

    /// `count` images `[c, h, h]` as the masks make them: the fill (white, mask 0) with up
    /// to two random objects, and in every third a 12 × 24 block of one colour.
    fn masked_images(count: usize, c: usize, h: usize, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let plane = h * h;
        let mut data: Vec<u8> = (0..count * c * plane)
            .map(|_| rng.random_range(0..=255u8))
            .collect();
        for (im, img) in data.chunks_exact_mut(c * plane).enumerate() {
            let keep: Vec<(usize, usize, usize)> = (0..im % 3)
                .map(|_| {
                    let s = rng.random_range(3..20);
                    (rng.random_range(0..h - s), rng.random_range(0..h - s), s)
                })
                .collect();
            let flat = rng.random_range(0..h - 12);
            for y in 0..h {
                for x in 0..h {
                    let inside = keep
                        .iter()
                        .any(|&(y0, x0, s)| (y0..y0 + s).contains(&y) && (x0..x0 + s).contains(&x));
                    let block = im % 3 == 2 && (flat..flat + 12).contains(&y) && x < 24;
                    for ci in 0..c {
                        let v = &mut img[ci * plane + y * h + x];
                        if block {
                            *v = [40, 200, 90, 255][ci % 4];
                        } else if !inside {
                            *v = if ci == 3 { 0 } else { 255 };
                        }
                    }
                }
            }
        }
        data
    }

    /// The encoder's stack on masked images, sharing windows and not, forward and backward
    /// alternated (fastest of 15 each), one view of a minibatch (256 samples × 3 groups):
    /// `cargo test --release -p docir-policy shared_windows_rates -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, not a check"]
    fn shared_windows_rates() {
        use std::time::Instant;
        crate::allocator::tune_allocator();
        let dev = &Device::Cpu;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (n, groups, c, h) = (256, 3, 4, 64);
        let images = Tensor::from_vec(
            masked_images(n * groups, c, h, &mut rng),
            (n, 1, groups, c, h, h),
            dev,
        )
        .unwrap();
        let vars = stack_vars(c, &[(16, 4), (32, 3), (32, 3)], &mut rng);
        let layers = stack_layers(&vars);
        let (mut fwd, mut bwd) = ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()]);
        for _ in 0..15 {
            for (i, share) in [true, false].into_iter().enumerate() {
                set_share_windows(share);
                let t0 = Instant::now();
                let y = conv_stack_images(&images, 0, &layers).unwrap();
                fwd[i].push(t0.elapsed().as_secs_f64());
                let t0 = Instant::now();
                core::hint::black_box(y.sum_all().unwrap().backward().unwrap());
                bwd[i].push(t0.elapsed().as_secs_f64());
            }
        }
        set_share_windows(true);
        let best = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[0] * 1e3
        };
        println!(
            "forward: shared {:.2} ms, every window {:.2} ms; backward {:.2} / {:.2} ms",
            best(&mut fwd[0]),
            best(&mut fwd[1]),
            best(&mut bwd[0]),
            best(&mut bwd[1])
        );
    }

    /// Random weights and biases of a stack on `c` input channels, `(out channels, kernel)`
    /// per layer.
    fn stack_vars(c: usize, stack: &[(usize, usize)], rng: &mut ChaCha8Rng) -> Vec<(Var, Var)> {
        let dev = &Device::Cpu;
        let mut ci = c;
        stack
            .iter()
            .map(|&(o, k)| {
                let w =
                    Tensor::from_vec(rand_vec(o * ci * k * k, rng), (o, ci, k, k), dev).unwrap();
                let b = Tensor::from_vec(rand_vec(o, rng), o, dev).unwrap();
                ci = o;
                (Var::from_tensor(&w).unwrap(), Var::from_tensor(&b).unwrap())
            })
            .collect()
    }

    /// The stack's layers at strides 4, 2, 1 (the encoders').
    fn stack_layers(vars: &[(Var, Var)]) -> Vec<(&Tensor, &Tensor, ConvSpec)> {
        let specs = [ConvSpec::new(4), ConvSpec::new(2), ConvSpec::new(1)];
        vars.iter()
            .zip(specs)
            .map(|((w, b), s)| (w.as_tensor(), b.as_tensor(), s))
            .collect()
    }

    fn stack_on_u8_views(masked: bool, stack: &[(usize, usize)]) {
        let dev = &Device::Cpu;
        let bits = |t: &Tensor| -> Vec<u32> {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v.iter().map(|f| f.to_bits()).collect()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let (n, views, groups, c, h) = (3, 2, 3, 4, 64);
        let len = n * views * groups * c * h * h;
        let data = if masked {
            masked_images(n * views * groups, c, h, &mut rng)
        } else {
            (0..len).map(|_| rng.random_range(0..=255u8)).collect()
        };
        let images = Tensor::from_vec(data, (n, views, groups, c, h, h), dev).unwrap();
        let vars = stack_vars(c, stack, &mut rng);
        let layers = stack_layers(&vars);
        for portable in [false, true] {
            set_force_portable(portable);
            for view in 0..views {
                let run = |y: Tensor| {
                    let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
                    let mut out = vec![bits(&y)];
                    for (w, b) in &vars {
                        out.push(bits(g.get(w).unwrap()));
                        out.push(bits(g.get(b).unwrap()));
                    }
                    out
                };
                let ours = run(conv_stack_images(&images, view, &layers).unwrap());
                let x = crate::obs::view_images_f32(&images, view).unwrap();
                let theirs = run(conv_stack_nhwc(&x, &layers).unwrap());
                for (i, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                    // Tensor 0 is the output, then each layer's weight and bias gradients:
                    // a shared window's products are summed in another order (see
                    // `Plan::backward_skipping`).
                    if masked && i > 0 {
                        let f = |v: &[u32]| v.iter().map(|&u| f32::from_bits(u)).collect();
                        let (a, b): (Vec<f32>, Vec<f32>) = (f(a), f(b));
                        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
                        let err = a
                            .iter()
                            .zip(&b)
                            .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
                        assert!(
                            err <= 1e-5 * scale,
                            "view {view}, portable {portable}: gradient {i} off by {err} \
                             (largest {scale})"
                        );
                        continue;
                    }
                    assert!(
                        a == b,
                        "masked {masked}, view {view}, portable {portable}: tensor {i} differs"
                    );
                }
            }
            set_force_portable(false);
        }
        assert!(conv_stack_images(&images, 2, &layers).is_err());
        let f = images.to_dtype(DType::F32).unwrap();
        assert!(conv_stack_images(&f, 0, &layers).is_err());
    }

    #[test]
    fn bad_shapes_are_errors() {
        let dev = &Device::Cpu;
        let x = Tensor::zeros((1, 4, 4, 3), DType::F32, dev).unwrap();
        let w = Tensor::zeros((16, 2, 2, 2), DType::F32, dev).unwrap();
        assert!(conv2d_nhwc(&x, ActLayout::Nhwc, &w, None, ConvSpec::new(1)).is_err());
        let w = Tensor::zeros((16, 3, 5, 5), DType::F32, dev).unwrap();
        assert!(conv2d_nhwc(&x, ActLayout::Nhwc, &w, None, ConvSpec::new(1)).is_err());
    }

    /// Per-path rates of the kernel on the encoders' layer shapes (a minibatch of 256 × 3
    /// groups), on the calling thread's pool:
    /// `cargo test --release -p docir-policy kernel_path_rates -- --ignored --nocapture`.
    #[test]
    #[ignore = "timing, not a check"]
    fn kernel_path_rates() {
        use std::time::Instant;
        // As the training binaries: blocks reused, not mapped afresh.
        crate::allocator::tune_allocator();
        let n: usize = std::env::var("KERNEL_RATES_N").map_or(768, |v| v.parse().unwrap());
        // (c, h, o, k, stride, input layout)
        let layers = [
            ("compact0", 4, 64, 16, 4, 4, ActLayout::Nchw),
            ("compact1", 16, 16, 32, 3, 2, ActLayout::Nhwc),
            ("compact2", 32, 7, 32, 3, 1, ActLayout::Nhwc),
            ("nature0", 4, 64, 32, 8, 4, ActLayout::Nchw),
            ("nature1", 32, 15, 64, 4, 2, ActLayout::Nhwc),
            ("nature2", 64, 6, 64, 3, 1, ActLayout::Nhwc),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let only = std::env::var("KERNEL_RATES_ONLY").unwrap_or_default();
        for (name, c, h, o, k, stride, layout) in layers {
            if !name.starts_with(only.as_str()) {
                continue;
            }
            let dims = match layout {
                ActLayout::Nchw => [n, c, h, h],
                ActLayout::Nhwc => [n, h, h, c],
            };
            let plan = Plan::new(
                &dims,
                layout,
                &[o, c, k, k],
                ConvSpec {
                    input_grad: layout == ActLayout::Nhwc,
                    ..ConvSpec::new(stride)
                },
                Simd::detect(),
            )
            .unwrap();
            let mut plan = plan;
            if std::env::var_os("KERNEL_RATES_GENERAL").is_some() {
                plan.patch = false;
            }
            let g = plan.g;
            let x = rand_vec(n * c * h * h, &mut rng);
            let w = rand_vec(o * c * k * k, &mut rng);
            let b = rand_vec(o, &mut rng);
            let gm = rand_vec(n * g.p() * o, &mut rng);
            let gflop = 2.0 * (n * g.p() * o * g.k()) as f64 / 1e9;
            let reps = (768 / n).max(1);
            let time = |f: &mut dyn FnMut()| {
                f();
                let mut t = Vec::new();
                for _ in 0..15 {
                    let t0 = Instant::now();
                    for _ in 0..reps {
                        f();
                    }
                    t.push(t0.elapsed().as_secs_f64() / reps as f64);
                }
                // The fastest: the machine is shared, and slower runs are other work.
                t.sort_by(f64::total_cmp);
                t[0]
            };
            let nhwc = layout == ActLayout::Nhwc;
            // The images' layer reads u8 images, as in training (f32 images this size stream
            // from memory).
            let bytes: Vec<u8> = x.iter().map(|v| (v.abs() * 255.0) as u8).collect();
            let src = if nhwc {
                Src::F32(&x)
            } else {
                Src::U8 {
                    data: &bytes,
                    scale: 1.0 / 255.0,
                    views: 1,
                    view: 0,
                    groups: 1,
                }
            };
            let tf = time(&mut || {
                core::hint::black_box(plan.forward_src(src, &w, &b, true));
            });
            let tw = time(&mut || {
                core::hint::black_box(plan.backward_skipping(src, &w, &gm, false, None, None));
            });
            let td = if nhwc {
                time(&mut || {
                    core::hint::black_box(plan.backward(&x, &w, &gm, true));
                })
            } else {
                f64::NAN
            };
            println!(
                "{name}: fwd {:.2} ms ({:.0} GFLOP/s), dW {:.2} ms ({:.0}), dW+dX {:.2} ms ({:.0}; \
                 dX alone {:.0})",
                tf * 1e3,
                gflop / tf,
                tw * 1e3,
                gflop / tw,
                td * 1e3,
                2.0 * gflop / td,
                gflop / (td - tw)
            );
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn random_shapes_match_the_gemm_op(
            n in 1usize..5, c16 in 1usize..3, extra in 0usize..6, v in 1usize..6,
            k in 1usize..5, stride in 1usize..4, relu: bool, portable: bool, seed: u64,
        ) {
            // NHWC inputs with KW·C a multiple of 16; O = 16·v exercises every tile group.
            let c = 16 * c16;
            check(ActLayout::Nhwc, (n, c, k + extra, k + (extra * 3) % 5), 16 * v, k, stride,
                relu, portable, seed);
            check(ActLayout::Nchw, (n, 3, k + extra, k + extra), 16 * v, k, stride, relu,
                portable, seed ^ 1);
        }
    }
}
