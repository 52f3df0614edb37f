//! Fused CPU inference kernels for the ViT blocks and the decoder's convolutions (f32, no
//! gradient).
//!
//! candle's ops make every step its own pass over memory with its own allocation: the bias
//! add, layer scale and residual after each product, a contiguous copy for each of q, k and v
//! and for the attention output, the scale, the softmax, and an erf GELU computed one value
//! at a time. Here a whole block runs on flat slices:
//! - layer norm: one row at a time, mean and variance in two passes over the row (in cache);
//! - products: `gemm` (the crate candle calls) straight on strided views: the weight's
//!   transpose, q, k and v read in place inside the qkv output, the bias written into the
//!   destination first so the product adds onto it;
//! - attention: per (image, head) `S = scale · Q Kᵀ`, a row softmax with a vectorised `exp`,
//!   `S V`, heads in parallel;
//! - GELU (erf, a rational approximation accurate to float precision), layer scale and
//!   residual in one pass each.
//!
//! The element-wise loops are written so that LLVM vectorises them; on CPUs with AVX-512F or
//! AVX2 (detected at run time) they are compiled for it as well.
// Only the `gemm` calls are unsafe: [`matmul`] checks every extent against its slices first.
#![allow(unsafe_code)]

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

use crate::scratch::Scratch;

/// Whether the CPU has AVX-512F (checked once, at run time).
fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static HAS: OnceLock<bool> = OnceLock::new();
        *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx512f"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether the CPU has AVX2 (checked once, at run time).
#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static HAS: OnceLock<bool> = OnceLock::new();
    *HAS.get_or_init(|| std::arch::is_x86_feature_detected!("avx2"))
}

/// Runs `$body` (an expression over locals) compiled for AVX-512F or AVX2 when the CPU has
/// it and for the baseline target otherwise: the same source (no fused multiply-adds are
/// introduced), so the same results.
macro_rules! dispatch {
    (fn $name:ident($($arg:ident: $ty:ty),*) $body:block) => {
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($arg: $ty),*) {
                    generic($($arg),*)
                }
                if has_avx512() {
                    // SAFETY: the CPU has AVX-512F (detected at run time).
                    unsafe { wide($($arg),*) };
                    return;
                }
                #[target_feature(enable = "avx2")]
                fn avx2($($arg: $ty),*) {
                    generic($($arg),*)
                }
                if has_avx2() {
                    // SAFETY: the CPU has AVX2 (detected at run time).
                    unsafe { avx2($($arg),*) };
                    return;
                }
            }
            generic($($arg),*)
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Scalar building blocks (written per lane; the callers' loops vectorise them).

/// `erf(x)` to float precision (a rational approximation on `[-4, 4]`, ±1 outside; absolute
/// error below 5e-7, a few ulps of 1: see the tests).
#[inline(always)]
fn erf(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let mut p = x2 * -2.726_142_3e-10 + 2.770_681_4e-8;
    p = x2 * p + -2.101_024e-6;
    p = x2 * p + -5.692_506_4e-5;
    p = x2 * p + -7.349_906_3e-4;
    p = x2 * p + -2.954_600_1e-3;
    p = x2 * p + -1.609_603_3e-2;
    let mut q = x2 * -1.456_607_2e-5 + -2.133_740_6e-4;
    q = x2 * q + -1.682_827e-3;
    q = x2 * q + -7.373_329e-3;
    q = x2 * q + -1.426_474e-2;
    x * p / q
}

/// The erf GELU, `x/2 · (1 + erf(x/√2))`.
#[inline(always)]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * core::f32::consts::FRAC_1_SQRT_2))
}

/// `exp(x)` for `x ≤ 0` (softmax after subtracting the row maximum): relative error ~2e-7;
/// inputs below -87 give `exp(-87)` (1.6e-38, nothing next to the row maximum's 1).
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let x = x.max(-87.0);
    // Round to nearest by adding 1.5·2^23: `t`'s low mantissa bits then hold `n` (two's
    // complement), which gives 2^n by integer arithmetic: no float-to-int conversion, which
    // the compiler would not vectorise (it saturates and checks for NaN).
    let t = x * core::f32::consts::LOG2_E + 12_582_912.0;
    let n = t - 12_582_912.0;
    // Cody-Waite: ln 2 in two parts so that n · ln2_hi is exact.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let mut p = r * 1.987_569_1e-4 + 1.398_199_9e-3;
    p = r * p + 8.333_452e-3;
    p = r * p + 4.166_579_6e-2;
    p = r * p + 0.166_666_66;
    p = r * p + 0.5;
    let e = r * r * p + r + 1.0;
    // 2^n: n is in [-126, 0], so the biased exponent n + 127 stays in range.
    e * f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23)
}

// ---------------------------------------------------------------------------------------------
// Vectorised passes.

const LANES: usize = 16;

/// Sum of a slice, 16 partial sums (vectorised).
#[inline(always)]
fn sum(x: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += *v;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for v in chunks.remainder() {
        s += *v;
    }
    s
}

/// Maximum of a non-empty slice (vectorised).
#[inline(always)]
fn max(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a = a.max(*v);
        }
    }
    let mut m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for v in chunks.remainder() {
        m = m.max(*v);
    }
    m
}

/// Mean and `1/√(variance + eps)` of a non-empty row, the variance in a second pass over the
/// row (vectorised).
#[inline(always)]
fn mean_rstd(s: &[f32], eps: f32) -> (f32, f32) {
    let c = s.len() as f32;
    let mean = sum(s) / c;
    let mut acc = [0f32; LANES];
    let mut chunks = s.chunks_exact(LANES);
    for ch in &mut chunks {
        for (a, v) in acc.iter_mut().zip(ch) {
            let t = *v - mean;
            *a += t * t;
        }
    }
    let mut var: f32 = acc.iter().sum();
    for v in chunks.remainder() {
        let t = *v - mean;
        var += t * t;
    }
    (mean, 1.0 / (var / c + eps).sqrt())
}

/// `Σ a·b` over two slices of the same length, 16 partial sums (vectorised).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let mut ac = a.chunks_exact(LANES);
    let mut bc = b.chunks_exact(LANES);
    for (x, y) in (&mut ac).zip(&mut bc) {
        for ((o, p), q) in acc.iter_mut().zip(x).zip(y) {
            *o += *p * *q;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (p, q) in ac.remainder().iter().zip(bc.remainder()) {
        s += *p * *q;
    }
    s
}

dispatch! {
    fn gelu_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = gelu(*v);
        }
    }
}

dispatch! {
    fn gelu_into(dst: &mut [f32], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = gelu(*s);
        }
    }
}

dispatch! {
    fn layer_norm_rows(dst: &mut [f32], src: &[f32], w: &[f32], b: &[f32], eps: f32) {
        let c = w.len();
        if c == 0 {
            return;
        }
        for (d, s) in dst.chunks_exact_mut(c).zip(src.chunks_exact(c)) {
            let (mean, inv) = mean_rstd(s, eps);
            for (((o, v), w), b) in d.iter_mut().zip(s).zip(w).zip(b) {
                *o = (*v - mean) * inv * *w + *b;
            }
        }
    }
}

dispatch! {
    fn softmax_rows(x: &mut [f32], n: usize) {
        if n == 0 {
            return;
        }
        for row in x.chunks_exact_mut(n) {
            let m = max(row);
            for v in row.iter_mut() {
                *v = exp_neg(*v - m);
            }
            let inv = 1.0 / sum(row);
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
    }
}

dispatch! {
    fn residual_rows(x: &mut [f32], y: &[f32], bias: &[f32], scale: &[f32]) {
        // x += scale · (y + bias), row by row.
        let c = bias.len();
        if c == 0 {
            return;
        }
        for (xr, yr) in x.chunks_exact_mut(c).zip(y.chunks_exact(c)) {
            for (((xv, yv), b), s) in xr.iter_mut().zip(yr).zip(bias).zip(scale) {
                *xv += (*yv + *b) * *s;
            }
        }
    }
}

fn fill_rows(dst: &mut [f32], row: &[f32]) {
    if row.is_empty() {
        return;
    }
    for d in dst.chunks_exact_mut(row.len()) {
        d.copy_from_slice(row);
    }
}

// ---------------------------------------------------------------------------------------------
// Products.

/// A matrix inside a slice: element `(i, j)` at `rs · i + cs · j`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

/// The error of a kernel called with inconsistent extents (a bug, reported, never UB).
fn extent_error(what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("fused ViT kernel: {what} out of bounds"))
}

/// `dst[m × n] (row stride dst_rs) = (acc ? dst : 0) + scale · a[m × k] · b[k × n]`.
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    acc: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    (m, n, k): (usize, usize, usize),
    scale: f32,
    par: Parallelism,
) -> candle_core::Result<()> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    let last = |rows: usize, rs: usize, cols: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs;
    if dst.len() <= last(m, dst_rs, n, 1) || dst_rs < n {
        return Err(extent_error("destination"));
    }
    if k > 0 && (a.data.len() <= last(m, a.rs, k, a.cs) || b.data.len() <= last(k, b.rs, n, b.cs)) {
        return Err(extent_error("operand"));
    }
    // SAFETY: every element read or written is inside its slice (checked above: the largest
    // offsets `(rows-1)·rs + (cols-1)·cs` are below the lengths, strides are non-negative);
    // `dst` is an exclusive borrow, so it overlaps neither operand, and `dst_rs ≥ n` keeps
    // its rows apart. All strides fit `isize` because they index allocations.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            scale,
            false,
            false,
            false,
            par,
        );
    }
    Ok(())
}

/// [`matmul`] with `b` packed in panels for the AVX2 kernel where it runs and `a` is read row
/// by row ([`crate::panels::matmul`]): training's `x · wᵀ` and `g · w`, whose operands all
/// change every step, so `b` is packed per call (a `k × n` copy against `m · k · n`
/// multiply-adds). Measured 1.0–1.25× `gemm` at a 224² batch's shapes (`panels`'
/// `training_product_rates`); the transposed products stay on `gemm`.
#[allow(clippy::too_many_arguments)]
fn matmul_train(
    dst: &mut [f32],
    dst_rs: usize,
    acc: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    (m, n, k): (usize, usize, usize),
    scale: f32,
    par: Parallelism,
) -> candle_core::Result<()> {
    if crate::panels::available() && a.cs == 1 && m >= 48 && k > 0 {
        if let Some(p) = crate::panels::PackedF32::pack_mat(b.data, (b.rs, b.cs), (k, n)) {
            let threads = threads_of(par);
            return crate::panels::matmul(dst, dst_rs, acc, a.data, a.rs, m, &p, scale, threads)
                .map_err(candle_core::Error::Msg);
        }
    }
    matmul(dst, dst_rs, acc, a, b, (m, n, k), scale, par)
}

/// Threads a kernel may use: candle's count (`RAYON_NUM_THREADS`), but no more than the
/// rayon pool it runs in has (a caller's one-thread pool keeps everything on its thread).
pub(crate) fn threads() -> usize {
    candle_core::utils::get_num_threads()
        .min(rayon::current_num_threads())
        .max(1)
}

/// The thread count a [`Parallelism`] stands for.
fn threads_of(par: Parallelism) -> usize {
    match par {
        Parallelism::Rayon(t) => t.max(1),
        Parallelism::None => 1,
    }
}

fn parallelism() -> Parallelism {
    match threads() {
        0 | 1 => Parallelism::None,
        t => Parallelism::Rayon(t),
    }
}

/// A linear layer's weight: PyTorch's layout `w[out × in]`, or its transpose `[in × out]`
/// stored contiguously (which `gemm` reads in place: with PyTorch's layout it packs the
/// weight on every call, a third of a 112² forward).
#[derive(Clone, Copy)]
pub(crate) enum Weight<'a> {
    /// `w[out × in]`.
    Torch(&'a [f32]),
    /// `wᵀ[in × out]`.
    Transposed(&'a [f32]),
    /// Rounded to bf16 and packed for the bf16 kernels ([`crate::amx`]); the product then runs in
    /// bf16 with f32 sums.
    Bf16(&'a crate::amx::PackedBf16),
    /// Packed in f32 panels for the AVX2 kernel ([`crate::panels`]), with the transpose for
    /// products of more rows than that kernel takes.
    Panels(&'a crate::panels::PackedF32, &'a [f32]),
}

impl Weight<'_> {
    fn len(&self) -> usize {
        match self {
            Weight::Torch(w) | Weight::Transposed(w) | Weight::Panels(_, w) => w.len(),
            Weight::Bf16(p) => p.k() * p.n(),
        }
    }
}

/// `x[rows × in] · wᵀ (+ bias)` into `dst[rows × out]`.
fn linear(
    dst: &mut [f32],
    x: &[f32],
    w: Weight<'_>,
    bias: Option<&[f32]>,
    inp: usize,
) -> candle_core::Result<()> {
    let out = w.len().checked_div(inp).unwrap_or(0);
    let rows = dst.len().checked_div(out).unwrap_or(0);
    if let Weight::Bf16(p) = w {
        if p.k() != inp {
            return Err(extent_error("bf16 weight"));
        }
        let threads = threads();
        // The bias enters as each output is stored.
        let start = bias.map_or(crate::amx::Start::Overwrite, crate::amx::Start::Bias);
        return crate::amx::linear(dst, x, p, start, threads).map_err(candle_core::Error::Msg);
    }
    if let Some(b) = bias {
        fill_rows(dst, b);
    }
    if let Weight::Panels(p, _) = w {
        if p.inp() != inp || p.out() != out {
            return Err(extent_error("panel weight"));
        }
        if rows <= crate::panels::MAX_ROWS {
            let threads = threads();
            return crate::panels::linear(dst, x, p, bias.is_some(), threads)
                .map_err(candle_core::Error::Msg);
        }
    }
    let rhs = match w {
        Weight::Torch(data) => Mat {
            data,
            rs: 1,
            cs: inp,
        },
        Weight::Transposed(data) | Weight::Panels(_, data) => Mat {
            data,
            rs: out,
            cs: 1,
        },
        Weight::Bf16(_) => return Err(extent_error("bf16 weight")),
    };
    matmul(
        dst,
        out,
        bias.is_some(),
        Mat {
            data: x,
            rs: inp,
            cs: 1,
        },
        rhs,
        (rows, out, inp),
        1.0,
        parallelism(),
    )
}

/// Multi-head self-attention of a `qkv[b·n × 3c]` buffer (q, k, v of each head side by side,
/// as the qkv projection writes them) into `out[b·n × c]`, heads before projection.
fn attention(
    out: &mut [f32],
    qkv: &[f32],
    b: usize,
    n: usize,
    c: usize,
    heads: usize,
    bf16: bool,
) -> candle_core::Result<()> {
    if heads == 0 || n == 0 || c == 0 {
        return Ok(());
    }
    let hd = c / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    let bf16 = bf16 && crate::amx::available();
    if qkv.len() < b * n * 3 * c || out.len() < b * n * c {
        return Err(extent_error("attention"));
    }
    let head = |job: usize| {
        if bf16 {
            let (q, k, v) = head_qkv(qkv, job, (n, c), heads);
            return attention_head_bf16(q, k, v, n, hd, 3 * c, scale);
        }
        head_forward(qkv, job, (n, c), heads).map(|(o, _)| Scratch::from_vec(o))
    };
    // On one thread the heads run on the caller's: a segmenter per camera view runs each on
    // its own thread, and handing the heads to rayon's single worker would queue both views'
    // heads behind each other.
    let per: Vec<candle_core::Result<Scratch<f32>>> = if threads() <= 1 {
        (0..b * heads).map(head).collect()
    } else {
        (0..b * heads).into_par_iter().map(head).collect()
    };
    let per = per.into_iter().collect::<candle_core::Result<Vec<_>>>()?;
    scatter_heads(out, &per, (n, c), heads);
    Ok(())
}

/// One head's `(O, P)` (job `image · heads + head`): `P = softmax(Q Kᵀ / √hd)`, `O = P V`
/// (`n × hd`).
fn head_forward(
    qkv: &[f32],
    job: usize,
    (n, c): (usize, usize),
    heads: usize,
) -> candle_core::Result<(Vec<f32>, Vec<f32>)> {
    let hd = c / heads;
    let (q, k, v) = head_qkv(qkv, job, (n, c), heads);
    let p = head_probs(q, k, n, hd, c)?;
    let mut o = vec![0f32; n * hd];
    matmul(
        &mut o,
        hd,
        false,
        m(&p, n, 1),
        m(v, 3 * c, 1),
        (n, hd, n),
        1.0,
        Parallelism::None,
    )?;
    Ok((o, p))
}

/// The heads' outputs (`n × hd` each, in job order) into `out [b·n × c]`.
fn scatter_heads<O: core::ops::Deref<Target = [f32]>>(
    out: &mut [f32],
    per: &[O],
    (n, c): (usize, usize),
    heads: usize,
) {
    let hd = c / heads;
    for (job, o) in per.iter().enumerate() {
        let (img, h) = (job / heads, job % heads);
        for (t, row) in o.chunks_exact(hd).enumerate() {
            let at = (img * n + t) * c + h * hd;
            out[at..at + hd].copy_from_slice(row);
        }
    }
}

/// One head's `softmax(scale · Q Kᵀ) V` with both products in bf16 ([`crate::amx`]): `q`, `k`,
/// `v` hold `n` rows of `hd` values `rs` apart; returns `[n × hd]`. Kᵀ and V are packed per
/// call (O(n·hd), against O(n²·hd) for the products).
fn attention_head_bf16(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    n: usize,
    hd: usize,
    rs: usize,
    scale: f32,
) -> candle_core::Result<Scratch<f32>> {
    use crate::amx::{matmul, operand_len, to_bf16, PackedBf16};
    let last = (n - 1) * rs + hd;
    if q.len() < last || k.len() < last || v.len() < last {
        return Err(extent_error("attention operand"));
    }
    let msg = candle_core::Error::Msg;
    // Kᵀ: element (i < hd, token j) at k[j · rs + i].
    let buf = Scratch::<u16>::stale(PackedBf16::packed_len(hd, n)).into_vec();
    let kt = PackedBf16::pack_into(k, hd, n, 1, rs, buf).ok_or_else(|| extent_error("k"))?;
    let kp = hd.div_ceil(32) * 32;
    // Rows past `n` feed only dropped outputs; each row's padding past `hd` must be zero.
    let mut qa = Scratch::<u16>::stale(operand_len(n, kp, &kt));
    for (t, row) in qa.chunks_mut(kp).take(n).enumerate() {
        to_bf16(row, &q[t * rs..t * rs + hd]);
        row[hd..].fill(0);
    }
    let mut s = Scratch::<f32>::stale(n * n);
    matmul(&mut s, &qa, kp, &kt, false, 1).map_err(msg)?;
    recycle(kt);
    for x in s.iter_mut() {
        *x *= scale;
    }
    softmax_rows(&mut s, n);
    // V: element (token i, j < hd) at v[i · rs + j].
    drop(qa);
    let buf = Scratch::<u16>::stale(PackedBf16::packed_len(n, hd)).into_vec();
    let vp = PackedBf16::pack_into(v, n, hd, rs, 1, buf).ok_or_else(|| extent_error("v"))?;
    let np = n.div_ceil(32) * 32;
    let mut sa = Scratch::<u16>::stale(operand_len(n, np, &vp));
    for (row, src) in sa.chunks_mut(np).zip(s.chunks_exact(n)) {
        to_bf16(row, src);
        row[n..].fill(0);
    }
    let mut o = Scratch::<f32>::stale(n * hd);
    matmul(&mut o, &sa, np, &vp, false, 1).map_err(msg)?;
    recycle(vp);
    Ok(o)
}

/// A per-call packed operand's buffer back to this thread's pool.
fn recycle(p: crate::amx::PackedBf16) {
    drop(Scratch::from_vec(p.into_data()));
}

/// One pre-norm block's parameters as flat slices (PyTorch layouts).
pub(crate) struct BlockParams<'a> {
    pub norm1_w: &'a [f32],
    pub norm1_b: &'a [f32],
    pub qkv_w: Weight<'a>,
    pub qkv_b: &'a [f32],
    pub proj_w: Weight<'a>,
    pub proj_b: &'a [f32],
    pub ls1: &'a [f32],
    pub norm2_w: &'a [f32],
    pub norm2_b: &'a [f32],
    pub fc1_w: Weight<'a>,
    pub fc1_b: &'a [f32],
    pub fc2_w: Weight<'a>,
    pub fc2_b: &'a [f32],
    pub ls2: &'a [f32],
    pub eps: f32,
    pub heads: usize,
    /// The attention's two products in bf16 (where available: [`crate::amx`]).
    pub attn_bf16: bool,
}

/// The contiguous `f32` data of CPU tensors, borrowed from their storage guards (taken with
/// `Tensor::storage_and_layout`); `None` when any is on another device, of another dtype or
/// not contiguous, and the caller falls back to candle's ops.
pub(crate) fn cpu_f32_slices<'a, G: core::ops::Deref<Target = candle_core::Storage>>(
    guards: &'a [(G, &Layout)],
) -> Option<Vec<&'a [f32]>> {
    guards
        .iter()
        .map(
            |(storage, layout)| match (&**storage, layout.contiguous_offsets()) {
                (candle_core::Storage::Cpu(CpuStorage::F32(v)), Some((from, to))) => {
                    v.get(from..to)
                }
                _ => None,
            },
        )
        .collect()
}

/// A DINOv2 block on `x[b × n × c]`: `x + ls1·attn(norm1 x)`, then `+ ls2·mlp(norm2 ·)`.
pub(crate) fn block_forward(
    x: &[f32],
    b: usize,
    n: usize,
    c: usize,
    p: &BlockParams<'_>,
) -> candle_core::Result<Vec<f32>> {
    let rows = b * n;
    let hidden = p.fc1_b.len();
    let shapes_ok = x.len() == rows * c
        && [
            p.norm1_w, p.norm1_b, p.proj_b, p.ls1, p.norm2_w, p.norm2_b, p.fc2_b, p.ls2,
        ]
        .iter()
        .all(|s| s.len() == c)
        && p.qkv_w.len() == 3 * c * c
        && p.qkv_b.len() == 3 * c
        && p.proj_w.len() == c * c
        && p.fc1_w.len() == hidden * c
        && p.fc2_w.len() == c * hidden
        && p.heads > 0
        && c.is_multiple_of(p.heads);
    if !shapes_ok {
        return Err(extent_error("block parameters"));
    }
    // Each temporary is written whole before it is read (layer norm, the products, the
    // heads), so it comes from this thread's pool as it is.
    let mut y = Scratch::<f32>::stale(rows * c);
    layer_norm_rows(&mut y, x, p.norm1_w, p.norm1_b, p.eps);
    let mut qkv = Scratch::<f32>::stale(rows * 3 * c);
    linear(&mut qkv, &y, p.qkv_w, Some(p.qkv_b), c)?;
    attention(&mut y, &qkv, b, n, c, p.heads, p.attn_bf16)?;
    drop(qkv);
    let mut proj = Scratch::<f32>::stale(rows * c);
    linear(&mut proj, &y, p.proj_w, None, c)?;
    let mut x1 = x.to_vec();
    residual_rows(&mut x1, &proj, p.proj_b, p.ls1);
    layer_norm_rows(&mut y, &x1, p.norm2_w, p.norm2_b, p.eps);
    let mut h = Scratch::<f32>::stale(rows * hidden);
    linear(&mut h, &y, p.fc1_w, Some(p.fc1_b), c)?;
    gelu_in_place(&mut h);
    linear(&mut proj, &h, p.fc2_w, None, hidden)?;
    residual_rows(&mut x1, &proj, p.fc2_b, p.ls2);
    Ok(x1)
}

// ---------------------------------------------------------------------------------------------
// The decoder's 3×3 convolutions.

/// A 3×3 "same" (zero-padded) convolution of pixel-major images `[b × h × w × Σc]`, given as
/// parts concatenated along channels (`(data, c)`, each `[b × h × w × c]`), with a PyTorch
/// weight `[out × Σc × 3 × 3]`, into `dst[b × h × w × out]`, ReLU applied when `relu`.
///
/// The parts are copied once into one zero-padded buffer; for an output pixel at padded
/// offset `o` the three taps of kernel row `ky` are the `3·Σc` values from pixel
/// `o + ky·(w + 2)` on, so each kernel row is one product over every padded position with
/// `k = 3·Σc` (rows of `a` overlapping), three in all, instead of an im2col copy nine times
/// the input's size. Outputs at the two padding columns and rows are computed and dropped
/// (`(h+2)(w+2) / hw`, 4 % more at 112²).
pub(crate) fn conv3x3(
    dst: &mut [f32],
    parts: &[(&[f32], usize)],
    weight: &[f32],
    bias: &[f32],
    (b, h, w): (usize, usize, usize),
    relu: bool,
) -> candle_core::Result<()> {
    let cin: usize = parts.iter().map(|p| p.1).sum();
    let out = bias.len();
    let pixels = b * h * w;
    if parts.iter().any(|(d, c)| d.len() != pixels * c)
        || weight.len() != out * cin * 9
        || dst.len() != pixels * out
    {
        return Err(extent_error("convolution"));
    }
    if pixels == 0 || out == 0 || cin == 0 {
        return Ok(());
    }
    let (ph, pw) = (h + 2, w + 2);
    let m = b * ph * pw;
    // The taps of the last padded position reach 2·pw + 2 pixels past it.
    let mut padded = vec![0f32; (m + 2 * pw + 2) * cin];
    pad_parts(&mut padded, parts, (b, h, w), |d, s| d.copy_from_slice(s));
    if out.is_multiple_of(16) && crate::panels::available() {
        // All nine taps in one pass of the panel kernel: row o's input is the three runs of
        // 3·cin values (one per kernel row) at o, o + pw, o + 2·pw, in (ky, kx, in) order.
        let mut wk = vec![0f32; out * 9 * cin];
        for o in 0..out {
            for ci in 0..cin {
                for t in 0..9 {
                    wk[(o * 9 + t) * cin + ci] = weight[(o * cin + ci) * 9 + t];
                }
            }
        }
        if let Some(p) = crate::panels::PackedF32::pack(&wk, 9 * cin, out) {
            let mut acc = vec![0f32; m * out];
            fill_rows(&mut acc, bias);
            let segs = [0, pw * cin, 2 * pw * cin];
            let threads = threads();
            crate::panels::rows_product(&mut acc, &padded, (m, cin), &segs, &p, true, threads)
                .map_err(candle_core::Error::Msg)?;
            unpad_out(dst, &acc, (b, h, w), relu);
            return Ok(());
        }
    }
    // [ky][kx][in][out], so the rows of kernel row ky are one contiguous (3·cin × out) block.
    let mut wt = vec![0f32; 9 * cin * out];
    for o in 0..out {
        for ci in 0..cin {
            for t in 0..9 {
                wt[(t * cin + ci) * out + o] = weight[(o * cin + ci) * 9 + t];
            }
        }
    }
    let mut acc = vec![0f32; m * out];
    fill_rows(&mut acc, bias);
    for ky in 0..3 {
        let a = padded
            .get(ky * pw * cin..)
            .ok_or_else(|| extent_error("convolution input"))?;
        let wk = wt
            .get(ky * 3 * cin * out..(ky + 1) * 3 * cin * out)
            .ok_or_else(|| extent_error("convolution weight"))?;
        matmul(
            &mut acc,
            out,
            true,
            Mat {
                data: a,
                rs: cin,
                cs: 1,
            },
            Mat {
                data: wk,
                rs: out,
                cs: 1,
            },
            (m, out, 3 * cin),
            1.0,
            parallelism(),
        )?;
    }
    unpad_out(dst, &acc, (b, h, w), relu);
    Ok(())
}

/// Zeroes what [`pad_parts`] does not write in a padded buffer of `cin` values per position
/// (`b` images of `ph × pw` positions, then a tail): the border positions and the tail.
fn zero_padding<T: Copy + Default>(
    padded: &mut [T],
    cin: usize,
    (b, ph, pw): (usize, usize, usize),
) {
    let row = pw * cin;
    for (i, r) in padded.chunks_mut(row).take(b * ph).enumerate() {
        if i % ph == 0 || i % ph == ph - 1 {
            r.fill(T::default());
        } else {
            r[..cin].fill(T::default());
            r[row - cin..].fill(T::default());
        }
    }
    if let Some(tail) = padded.get_mut(b * ph * row..) {
        tail.fill(T::default());
    }
}

/// Copies the channel parts of pixel-major images `[b × h × w × c]` side by side into the
/// zero-padded pixel rows of `padded` (`(h + 2) × (w + 2)` per image, `Σc` per pixel), each
/// pixel's part through `put` (a copy, or a rounding to bf16).
fn pad_parts<T>(
    padded: &mut [T],
    parts: &[(&[f32], usize)],
    (b, h, w): (usize, usize, usize),
    put: impl Fn(&mut [T], &[f32]),
) {
    let cin: usize = parts.iter().map(|p| p.1).sum();
    let (ph, pw) = (h + 2, w + 2);
    let mut c0 = 0;
    for &(data, c) in parts {
        for (i, px) in data.chunks_exact(c).take(b * h * w).enumerate() {
            let (bi, y, x) = (i / (h * w), i / w % h, i % w);
            let q = ((bi * ph + y + 1) * pw + x + 1) * cin + c0;
            put(&mut padded[q..q + c], px);
        }
        c0 += c;
    }
}

/// The interior of the padded-position products `acc` (`out = dst.len() / (b·h·w)` values
/// per position) into `dst[b × h × w × out]`, ReLU applied when `relu`.
fn unpad_out(dst: &mut [f32], acc: &[f32], (b, h, w): (usize, usize, usize), relu: bool) {
    let out = dst.len() / (b * h * w).max(1);
    let (ph, pw) = (h + 2, w + 2);
    for (i, d) in dst.chunks_exact_mut(out.max(1)).enumerate() {
        let (bi, y, x) = (i / (h * w), i / w % h, i % w);
        let q = ((bi * ph + y) * pw + x) * out;
        let src = &acc[q..q + out];
        if relu {
            for (d, s) in d.iter_mut().zip(src) {
                *d = s.max(0.0);
            }
        } else {
            d.copy_from_slice(src);
        }
    }
}

/// A 3×3 convolution's weight `[out × cin × 3 × 3]` as three bf16 operands, one per kernel
/// row `ky`, each `(3·cin) × out` in the `(kx, in)` order of [`conv3x3`]'s padded rows.
pub(crate) fn pack_conv3x3(
    weight: &[f32],
    cin: usize,
    out: usize,
) -> Option<[crate::amx::PackedBf16; 3]> {
    if weight.len() != out * cin * 9 {
        return None;
    }
    let pack = |ky: usize| {
        let mut wk = vec![0f32; 3 * cin * out];
        for o in 0..out {
            for ci in 0..cin {
                for kx in 0..3 {
                    wk[(kx * cin + ci) * out + o] = weight[(o * cin + ci) * 9 + ky * 3 + kx];
                }
            }
        }
        crate::amx::PackedBf16::pack(&wk, 3 * cin, out, out, 1)
    };
    Some([pack(0)?, pack(1)?, pack(2)?])
}

/// [`conv3x3`] with its three products in bf16 ([`crate::amx`]; `w` from [`pack_conv3x3`]):
/// the padded copy is made in bf16, and each kernel row's product reads its overlapping rows
/// in place (values past a row's `3·cin` meet zero weights).
pub(crate) fn conv3x3_bf16(
    dst: &mut [f32],
    parts: &[(&[f32], usize)],
    w: &[crate::amx::PackedBf16; 3],
    bias: &[f32],
    (b, h, wd): (usize, usize, usize),
    relu: bool,
) -> candle_core::Result<()> {
    let cin: usize = parts.iter().map(|p| p.1).sum();
    let out = bias.len();
    let pixels = b * h * wd;
    if parts.iter().any(|(d, c)| d.len() != pixels * c) || dst.len() != pixels * out {
        return Err(extent_error("convolution"));
    }
    if pixels == 0 || out == 0 || cin == 0 {
        return Ok(());
    }
    let (ph, pw) = (h + 2, wd + 2);
    let m = b * ph * pw;
    let mut padded = Scratch::<u16>::stale(2 * pw * cin + crate::amx::operand_len(m, cin, &w[0]));
    zero_padding(&mut padded, cin, (b, ph, pw));
    pad_parts(&mut padded, parts, (b, h, wd), crate::amx::to_bf16);
    let mut acc = Scratch::<f32>::stale(m * out);
    let threads = threads();
    // The three kernel rows are the same padded copy `pw` positions apart, summed in one pass
    // with the bias.
    let terms = [(0, &w[0]), (pw * cin, &w[1]), (2 * pw * cin, &w[2])];
    crate::amx::matmul_terms(
        &mut acc,
        &padded,
        cin,
        &terms,
        crate::amx::Start::Bias(bias),
        threads,
    )
    .map_err(candle_core::Error::Msg)?;
    unpad_out(dst, &acc, (b, h, wd), relu);
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The GELU as a candle op (CPU f32; the caller falls back to candle's own op elsewhere).

/// The erf GELU in one vectorised pass ([`gelu`]); CPU, f32 only.
pub(crate) struct GeluErf;

impl CustomOp1 for GeluErf {
    fn name(&self) -> &'static str {
        "docir-gelu-erf"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(v) = s else {
            candle_core::bail!("docir-gelu-erf: f32 only, got {:?}", s.dtype());
        };
        let Some((a, e)) = l.contiguous_offsets() else {
            candle_core::bail!("docir-gelu-erf: contiguous input only");
        };
        let src = v.get(a..e).ok_or_else(|| extent_error("gelu input"))?;
        let mut out = vec![0f32; src.len()];
        gelu_into(&mut out, src);
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------------
// Differentiable ops for fine-tuning (the trained blocks' parameters are variables, so the
// fused block above steps aside). candle states layer norm, softmax and the erf GELU as chains
// of element-wise ops, each a pass over memory with its own allocation, forward and again
// backward (layer norm: 9 ops forward, about twice as many backward). Each op here is one pass
// forward and one backward, with the formulas written out.

/// The contiguous f32 data of one argument of a custom op.
fn op_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{what}: f32 only, got {:?}", s.dtype());
    };
    let Some((a, e)) = l.contiguous_offsets() else {
        candle_core::bail!("{what}: contiguous input only");
    };
    v.get(a..e).ok_or_else(|| extent_error(what))
}

/// `v` as a tensor of `t`'s shape on `t`'s device (a gradient of `t`).
fn like(v: Vec<f32>, t: &Tensor) -> candle_core::Result<Tensor> {
    Tensor::from_vec(v, t.shape(), t.device())
}

/// Runs `f` on the contiguous f32 CPU data of `ts` (made contiguous first where needed).
fn with_slices<R>(
    ts: &[&Tensor],
    what: &str,
    f: impl FnOnce(&[&[f32]]) -> candle_core::Result<R>,
) -> candle_core::Result<R> {
    let ts: Vec<Tensor> = ts
        .iter()
        .map(|t| t.contiguous())
        .collect::<candle_core::Result<_>>()?;
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let Some(s) = cpu_f32_slices(&guards) else {
        candle_core::bail!("{what}: f32 CPU tensors only");
    };
    f(&s)
}

dispatch! {
    fn layer_norm_backward_rows(
        dx: &mut [f32],
        dw: &mut [f32],
        db: &mut [f32],
        x: &[f32],
        g: &[f32],
        w: &[f32],
        eps: f32
    ) {
        // x̂ = (x − μ)·r, y = x̂·w + b: dx = r·(d − mean(d) − x̂·mean(d·x̂)) with d = g·w;
        // dw = Σ_rows g·x̂, db = Σ_rows g, summed in row order.
        let c = w.len();
        if c == 0 {
            return;
        }
        let mut d = vec![0f32; c];
        let mut xh = vec![0f32; c];
        for ((dxr, xr), gr) in dx.chunks_exact_mut(c).zip(x.chunks_exact(c)).zip(g.chunks_exact(c)) {
            let (mean, r) = mean_rstd(xr, eps);
            for ((((xhv, dv), xv), gv), wv) in xh.iter_mut().zip(d.iter_mut()).zip(xr).zip(gr).zip(w) {
                *xhv = (*xv - mean) * r;
                *dv = *gv * *wv;
            }
            let (md, mdx) = (sum(&d) / c as f32, dot(&d, &xh) / c as f32);
            for ((o, dv), xhv) in dxr.iter_mut().zip(&d).zip(&xh) {
                *o = r * (*dv - md - *xhv * mdx);
            }
            for (((dwv, dbv), gv), xhv) in dw.iter_mut().zip(db.iter_mut()).zip(gr).zip(&xh) {
                *dwv += *gv * *xhv;
                *dbv += *gv;
            }
        }
    }
}

dispatch! {
    fn softmax_backward_rows(dx: &mut [f32], y: &[f32], g: &[f32], n: usize) {
        // dx = y·(g − Σ g·y), row by row.
        if n == 0 {
            return;
        }
        for ((dr, yr), gr) in dx.chunks_exact_mut(n).zip(y.chunks_exact(n)).zip(g.chunks_exact(n)) {
            let yg = dot(yr, gr);
            for ((o, yv), gv) in dr.iter_mut().zip(yr).zip(gr) {
                *o = *yv * (*gv - yg);
            }
        }
    }
}

dispatch! {
    fn gelu_backward_into(dx: &mut [f32], x: &[f32], g: &[f32]) {
        // d/dx [x·Φ(x)] = Φ(x) + x·φ(x), φ(x) = exp(−x²/2)/√(2π).
        const INV_SQRT_2PI: f32 = 0.398_942_3;
        for ((o, xv), gv) in dx.iter_mut().zip(x).zip(g) {
            let v = *xv;
            let cdf = 0.5 * (1.0 + erf(v * core::f32::consts::FRAC_1_SQRT_2));
            let pdf = exp_neg(-0.5 * v * v) * INV_SQRT_2PI;
            *o = *gv * (cdf + v * pdf);
        }
    }
}

/// Layer norm over the last dimension, `(x, weight, bias)`, with its backward.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LayerNormTrain {
    pub(crate) eps: f32,
}

impl CustomOp3 for LayerNormTrain {
    fn name(&self) -> &'static str {
        "docir-layer-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_slice(s1, l1, "layer norm input")?;
        let w = op_slice(s2, l2, "layer norm weight")?;
        let b = op_slice(s3, l3, "layer norm bias")?;
        if w.is_empty() || b.len() != w.len() || l1.dims().last() != Some(&w.len()) {
            candle_core::bail!(
                "layer norm: input {:?}, weight {}, bias {}",
                l1.dims(),
                w.len(),
                b.len()
            );
        }
        let mut out = zeros(x.len());
        layer_norm_rows_par(&mut out, x, w, b, self.eps);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = w.elem_count();
        let (dx, dw, db) = with_slices(&[x, g, w], "layer norm backward", |s| {
            let (mut dx, mut dw, mut db) = (zeros(s[0].len()), vec![0f32; c], vec![0f32; c]);
            layer_norm_backward_par(&mut dx, &mut dw, &mut db, s[0], s[1], s[2], self.eps);
            Ok((dx, dw, db))
        })?;
        let dx = if x.track_op() {
            Some(like(dx, x)?)
        } else {
            None
        };
        Ok((dx, Some(like(dw, w)?), Some(like(db, w)?)))
    }
}

/// The erf GELU with its backward.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GeluErfTrain;

impl CustomOp1 for GeluErfTrain {
    fn name(&self) -> &'static str {
        "docir-gelu-erf-train"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        GeluErf.cpu_fwd(s, l)
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let dx = with_slices(&[x, g], "gelu backward", |s| {
            let mut dx = zeros(s[0].len());
            gelu_backward_par(&mut dx, s[0], s[1]);
            Ok(dx)
        })?;
        Ok(Some(like(dx, x)?))
    }
}

dispatch! {
    fn column_sums(dst: &mut [f32], g: &[f32]) {
        // dst[j] += Σ_rows g[i, j], in row order.
        let c = dst.len();
        if c == 0 {
            return;
        }
        for row in g.chunks_exact(c) {
            for (o, v) in dst.iter_mut().zip(row) {
                *o += *v;
            }
        }
    }
}

dispatch! {
    fn scaled_residual_rows(out: &mut [f32], x: &[f32], a: &[f32], s: &[f32]) {
        let c = s.len();
        if c == 0 {
            return;
        }
        for ((o, xr), ar) in out.chunks_exact_mut(c).zip(x.chunks_exact(c)).zip(a.chunks_exact(c)) {
            for (((o, xv), av), sv) in o.iter_mut().zip(xr).zip(ar).zip(s) {
                *o = *xv + *av * *sv;
            }
        }
    }
}

dispatch! {
    fn scaled_residual_backward(da: &mut [f32], ds: &mut [f32], a: &[f32], g: &[f32], s: &[f32]) {
        // da = g·s, ds = Σ_rows g·a.
        let c = s.len();
        if c == 0 {
            return;
        }
        for ((dr, ar), gr) in da.chunks_exact_mut(c).zip(a.chunks_exact(c)).zip(g.chunks_exact(c)) {
            for ((((d, dsv), av), gv), sv) in dr.iter_mut().zip(ds.iter_mut()).zip(ar).zip(gr).zip(s) {
                *d = *gv * *sv;
                *dsv += *gv * *av;
            }
        }
    }
}

/// Checks that `v` (a vector) matches the last dimension of `l` (rows of it).
fn check_rows(l: &Layout, v: usize, what: &str) -> candle_core::Result<()> {
    if v == 0 || l.dims().last() != Some(&v) {
        candle_core::bail!("{what}: rows of {:?} against a vector of {v}", l.dims());
    }
    Ok(())
}

/// `x + a · s`, the vector `s` scaling every row of `a` (a block's layer scale and residual),
/// with its backward.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ScaledResidualTrain;

impl CustomOp3 for ScaledResidualTrain {
    fn name(&self) -> &'static str {
        "docir-scaled-residual-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_slice(s1, l1, "residual input")?;
        let a = op_slice(s2, l2, "residual branch")?;
        let s = op_slice(s3, l3, "layer scale")?;
        check_rows(l1, s.len(), "scaled residual")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!("scaled residual: {:?} against {:?}", l1.dims(), l2.dims());
        }
        let mut out = zeros(x.len());
        scaled_residual_rows_par(&mut out, x, a, s);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        a: &Tensor,
        s: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let c = s.elem_count();
        let (da, ds) = with_slices(&[a, g, s], "scaled residual backward", |v| {
            let (mut da, mut ds) = (vec![0f32; v[0].len()], vec![0f32; c]);
            scaled_residual_backward_par(&mut da, &mut ds, v[0], v[1], v[2]);
            Ok((da, ds))
        })?;
        let dx = if x.track_op() { Some(g.clone()) } else { None };
        Ok((dx, Some(like(da, a)?), Some(like(ds, s)?)))
    }
}

/// `y = x · wᵀ + b` over the rows of `x` (`w` in PyTorch's `[out × in]` layout), with its
/// backward: one node in candle's graph instead of the reshape, transpose, product and bias
/// (each of which candle's backward gives a zeroed gradient buffer and an add).
#[derive(Debug, Clone, Copy)]
pub(crate) struct LinearTrain;

impl CustomOp3 for LinearTrain {
    fn name(&self) -> &'static str {
        "docir-linear-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_slice(s1, l1, "linear input")?;
        let w = op_slice(s2, l2, "linear weight")?;
        let b = op_slice(s3, l3, "linear bias")?;
        let (out, inp) = l2.shape().dims2()?;
        check_rows(l1, inp, "linear")?;
        if b.len() != out {
            candle_core::bail!("linear: bias {} for {out} outputs", b.len());
        }
        let rows = x.len() / inp;
        let mut y = zeros(rows * out);
        linear_train_forward(&mut y, x, w, b, (rows, inp, out), false)?;
        let mut dims = l1.dims().to_vec();
        if let Some(d) = dims.last_mut() {
            *d = out;
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (out, inp) = w.dims2()?;
        // dx only where x leads to a variable: a frozen layer's output has no use for it.
        let need_x = x.track_op();
        let (dx, dw, db) = with_slices(&[x, w, g], "linear backward", |s| {
            let (x, w, g) = (s[0], s[1], s[2]);
            let rows = x.len() / inp.max(1);
            let mut dx = zeros(if need_x { rows * inp } else { 0 });
            let (mut dw, mut db) = (vec![0f32; out * inp], vec![0f32; out]);
            let dxs = need_x.then_some(dx.as_mut_slice());
            linear_train_backward(dxs, &mut dw, &mut db, x, w, g, (rows, inp, out), false)?;
            Ok((dx, dw, db))
        })?;
        let dx = if need_x { Some(like(dx, x)?) } else { None };
        Ok((dx, Some(like(dw, w)?), Some(like(db, b)?)))
    }
}

/// `dst (+)= x · W` in bf16 with f32 sums, on `threads`, `W[k × n]` read from `w` as
/// [`crate::amx::PackedBf16::pack`] reads it (`w[i · rs + j · cs]`) and packed for this call.
fn linear_bf16_per_call(
    dst: &mut [f32],
    x: &[f32],
    w: &[f32],
    (k, n, rs, cs): (usize, usize, usize, usize),
    start: crate::amx::Start<'_>,
    threads: usize,
) -> candle_core::Result<()> {
    use crate::amx::{linear, PackedBf16};
    let buf = Scratch::<u16>::stale(PackedBf16::packed_len(k, n)).into_vec();
    let p =
        PackedBf16::pack_into(w, k, n, rs, cs, buf).ok_or_else(|| extent_error("linear weight"))?;
    linear(dst, x, &p, start, threads).map_err(candle_core::Error::Msg)?;
    recycle(p);
    Ok(())
}

/// `y[rows × out] = x · wᵀ + b` (`w` in PyTorch's `[out × in]`), the bias written first.
/// With `bf16` the product runs in bf16 with f32 sums ([`crate::amx`]).
fn linear_train_forward(
    y: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    (rows, inp, out): (usize, usize, usize),
    bf16: bool,
) -> candle_core::Result<()> {
    if bf16 {
        let start = crate::amx::Start::Bias(b);
        return linear_bf16_per_call(y, x, w, (inp, out, 1, inp), start, threads());
    }
    fill_rows(y, b);
    matmul_train(
        y,
        out,
        true,
        m(x, inp, 1),
        m(w, 1, inp),
        (rows, out, inp),
        1.0,
        parallelism(),
    )
}

/// `dw[out × inp] = gᵀ · x` in bf16 with f32 sums, on `threads`: `x` packed as the second
/// operand, `g` transposed into the first.
fn weight_grad_bf16(
    dw: &mut [f32],
    x: &[f32],
    g: &[f32],
    (rows, inp, out): (usize, usize, usize),
    threads: usize,
) -> candle_core::Result<()> {
    use crate::amx::{matmul, operand_len, to_bf16_transposed, PackedBf16};
    let msg = candle_core::Error::Msg;
    // x[r < rows][j < inp] at x[r · inp + j].
    let buf = Scratch::<u16>::stale(PackedBf16::packed_len(rows, inp)).into_vec();
    let p = PackedBf16::pack_into(x, rows, inp, inp, 1, buf)
        .ok_or_else(|| extent_error("linear input"))?;
    let kp = p.kp();
    // Rows past `out` feed only dropped outputs; each row's padding past `rows` is zeroed.
    let mut a = Scratch::<u16>::stale(operand_len(out, kp, &p));
    to_bf16_transposed(&mut a, kp, g, rows, out).map_err(msg)?;
    matmul(dw, &a, kp, &p, false, threads).map_err(msg)?;
    recycle(p);
    Ok(())
}

/// The backward of [`linear_train_forward`] for the output gradient `g[rows × out]`:
/// `dx = g · w` (if asked), `dw = gᵀ · x` (written), `db += Σ_rows g`; with `bf16` both
/// products in bf16 with f32 sums.
///
/// With several threads the two products run side by side, each on one thread: they have the
/// same multiply-adds, and neither then splits its rows or columns, which at a 112² batch's
/// 520 rows gained the second thread only 1.3–1.5× (`gemm`'s split). Each product's values do
/// not depend on how many threads compute it, so the result is the same bits either way.
#[allow(clippy::too_many_arguments)]
fn linear_train_backward(
    dx: Option<&mut [f32]>,
    dw: &mut [f32],
    db: &mut [f32],
    x: &[f32],
    w: &[f32],
    g: &[f32],
    (rows, inp, out): (usize, usize, usize),
    bf16: bool,
) -> candle_core::Result<()> {
    let input_grad = |dx: &mut [f32], par| {
        if bf16 {
            // w[i < out][j < inp] at w[i · inp + j].
            let start = crate::amx::Start::Overwrite;
            return linear_bf16_per_call(dx, g, w, (out, inp, inp, 1), start, threads_of(par));
        }
        matmul_train(
            dx,
            inp,
            false,
            m(g, out, 1),
            m(w, inp, 1),
            (rows, inp, out),
            1.0,
            par,
        )
    };
    // gᵀ · x reads g transposed: always `gemm` in f32 (see `matmul_train`).
    let weight_grad = |dw: &mut [f32], par| {
        if bf16 {
            return weight_grad_bf16(dw, x, g, (rows, inp, out), threads_of(par));
        }
        matmul(
            dw,
            inp,
            false,
            m(g, 1, out),
            m(x, inp, 1),
            (out, inp, rows),
            1.0,
            par,
        )
    };
    match (dx, parallelism()) {
        (Some(dx), Parallelism::Rayon(t)) if t >= 2 && rayon::current_num_threads() >= 2 => {
            let (a, b) = rayon::join(
                || input_grad(dx, Parallelism::None),
                || weight_grad(dw, Parallelism::None),
            );
            a?;
            b?;
        }
        (dx, par) => {
            if let Some(dx) = dx {
                input_grad(dx, par)?;
            }
            weight_grad(dw, par)?;
        }
    }
    column_sums_par(db, g);
    Ok(())
}

/// A matrix view (see [`Mat`]).
fn m(data: &[f32], rs: usize, cs: usize) -> Mat<'_> {
    Mat { data, rs, cs }
}

/// Image `job / heads`, head `job % heads`'s q, k and v in `qkv [b·n × 3c]` (rows `3c` apart).
fn head_qkv(
    qkv: &[f32],
    job: usize,
    (n, c): (usize, usize),
    heads: usize,
) -> (&[f32], &[f32], &[f32]) {
    let hd = c / heads;
    let base = (job / heads) * n * 3 * c + (job % heads) * hd;
    (&qkv[base..], &qkv[base + c..], &qkv[base + 2 * c..])
}

/// One head's `P = softmax(Q Kᵀ / √hd)` (`n × n`).
fn head_probs(
    q: &[f32],
    k: &[f32],
    n: usize,
    hd: usize,
    c: usize,
) -> candle_core::Result<Vec<f32>> {
    let mut p = vec![0f32; n * n];
    matmul(
        &mut p,
        n,
        false,
        m(q, 3 * c, 1),
        m(k, 1, 3 * c),
        (n, n, hd),
        1.0 / (hd as f32).sqrt(),
        Parallelism::None,
    )?;
    softmax_rows(&mut p, n);
    Ok(p)
}

/// Multi-head self-attention from the packed `qkv [b, n, 3c]` (timm's `(3, heads, hd)` order
/// in the last dimension) to the heads' outputs `[b, n, c]`, `softmax(Q Kᵀ / √hd) V` per
/// image and head, with its backward. The forward keeps each head's probabilities for the
/// backward (`n²` floats per image and head: 12.7 MB per block at 224², batch 8), which then
/// skips a product and a softmax per head; without them (a backward of another instance) it
/// recomputes them, as flash attention does.
#[derive(Debug)]
pub(crate) struct AttentionTrain {
    heads: usize,
    probs: std::sync::Mutex<Option<Vec<Vec<f32>>>>,
}

impl AttentionTrain {
    pub(crate) fn new(heads: usize) -> Self {
        Self {
            heads,
            probs: std::sync::Mutex::new(None),
        }
    }

    fn dims(&self, l: &[usize]) -> candle_core::Result<(usize, usize, usize)> {
        match *l {
            [b, n, c3] if c3 % 3 == 0 && self.heads > 0 && (c3 / 3) % self.heads == 0 => {
                Ok((b, n, c3 / 3))
            }
            _ => candle_core::bail!("attention: qkv {l:?} for {} heads", self.heads),
        }
    }
}

impl CustomOp1 for AttentionTrain {
    fn name(&self) -> &'static str {
        "docir-attention-train"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let qkv = op_slice(s, l, "attention qkv")?;
        let (b, n, c) = self.dims(l.dims())?;
        let (out, probs) = attention_train_forward(qkv, (b, n, c), self.heads)?;
        if let Ok(mut kept) = self.probs.lock() {
            *kept = Some(probs);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, n, c))))
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (b, n, c) = self.dims(qkv.dims())?;
        let dqkv = with_slices(&[qkv, g], "attention backward", |s| {
            let kept = self.probs.lock().ok();
            let kept = kept.as_ref().and_then(|k| k.as_deref());
            attention_backward(s[0], s[1], (b, n, c), self.heads, kept)
        })?;
        Ok(Some(like(dqkv, qkv)?))
    }
}

/// The attention's forward for training: as [`attention`] (the same calls, so the same
/// values), with each head's probabilities (image-major, then head) for the backward.
fn attention_train_forward(
    qkv: &[f32],
    (b, n, c): (usize, usize, usize),
    heads: usize,
) -> candle_core::Result<(Vec<f32>, Vec<Vec<f32>>)> {
    if qkv.len() != b * n * 3 * c {
        return Err(extent_error("attention qkv"));
    }
    let per: Vec<candle_core::Result<(Vec<f32>, Vec<f32>)>> = (0..b * heads)
        .into_par_iter()
        .map(|job| head_forward(qkv, job, (n, c), heads))
        .collect();
    let (outs, probs): (Vec<_>, Vec<_>) = per
        .into_iter()
        .collect::<candle_core::Result<Vec<_>>>()?
        .into_iter()
        .unzip();
    let mut out = vec![0f32; b * n * c];
    scatter_heads(&mut out, &outs, (n, c), heads);
    Ok((out, probs))
}

/// `dqkv` from the heads' output gradient `g [b·n × c]`, with the forward's probabilities
/// where given (else recomputed).
fn attention_backward(
    qkv: &[f32],
    g: &[f32],
    (b, n, c): (usize, usize, usize),
    heads: usize,
    kept: Option<&[Vec<f32>]>,
) -> candle_core::Result<Vec<f32>> {
    let hd = c / heads;
    let scale = 1.0 / (hd as f32).sqrt();
    if qkv.len() != b * n * 3 * c || g.len() != b * n * c {
        return Err(extent_error("attention backward"));
    }
    let kept = kept.filter(|k| k.len() == b * heads && k.iter().all(|p| p.len() == n * n));
    let per: Vec<candle_core::Result<[Vec<f32>; 3]>> = (0..b * heads)
        .into_par_iter()
        .map(|job| {
            let img = job / heads;
            let h = job % heads;
            let (q, k, v) = head_qkv(qkv, job, (n, c), heads);
            let go = &g[img * n * c + h * hd..];
            let none = Parallelism::None;
            // P = softmax(scale · Q Kᵀ), from the forward or recomputed.
            let recomputed;
            let p: &[f32] = match kept {
                Some(k) => &k[job],
                None => {
                    recomputed = head_probs(q, k, n, hd, c)?;
                    &recomputed
                }
            };
            // dV = Pᵀ dO, dP = dO Vᵀ, dS = P ⊙ (dP − rowsum(dP ⊙ P)).
            let mut dv = vec![0f32; n * hd];
            matmul(
                &mut dv,
                hd,
                false,
                m(p, 1, n),
                m(go, c, 1),
                (n, hd, n),
                1.0,
                none,
            )?;
            let mut dp = vec![0f32; n * n];
            matmul(
                &mut dp,
                n,
                false,
                m(go, c, 1),
                m(v, 1, 3 * c),
                (n, n, hd),
                1.0,
                none,
            )?;
            let mut ds = vec![0f32; n * n];
            softmax_backward_rows(&mut ds, p, &dp, n);
            // dQ = scale · dS K, dK = scale · dSᵀ Q.
            let mut dq = vec![0f32; n * hd];
            matmul(
                &mut dq,
                hd,
                false,
                m(&ds, n, 1),
                m(k, 3 * c, 1),
                (n, hd, n),
                scale,
                none,
            )?;
            let mut dk = vec![0f32; n * hd];
            matmul(
                &mut dk,
                hd,
                false,
                m(&ds, 1, n),
                m(q, 3 * c, 1),
                (n, hd, n),
                scale,
                none,
            )?;
            Ok([dq, dk, dv])
        })
        .collect();
    let mut dqkv = vec![0f32; b * n * 3 * c];
    for (job, parts) in per.into_iter().enumerate() {
        let (img, h) = (job / heads, job % heads);
        for (part, d) in parts?.iter().enumerate() {
            for (t, row) in d.chunks_exact(hd).enumerate() {
                let at = (img * n + t) * 3 * c + part * c + h * hd;
                dqkv[at..at + hd].copy_from_slice(row);
            }
        }
    }
    Ok(dqkv)
}

// ---------------------------------------------------------------------------------------------
// The training ops' element-wise passes over rows, in parallel. Chunks are fixed (`PAR_ROWS`
// rows), and a reduction's partial sums are added in chunk order, so the values do not
// depend on the thread count. Run on the main thread alone, they left the other core idle:
// at 112² on two threads they were a third of the step.

/// Rows per chunk of the parallel passes.
const PAR_ROWS: usize = 64;

/// A zeroed buffer, filled on every thread when it is large (the zeroing of reused memory was
/// a serial pass).
fn zeros(n: usize) -> Vec<f32> {
    if n < 1 << 16 || rayon::current_num_threads() < 2 {
        return vec![0f32; n];
    }
    let mut v: Vec<f32> = Vec::with_capacity(n);
    v.spare_capacity_mut()[..n]
        .par_chunks_mut(1 << 14)
        .for_each(|c| c.fill(core::mem::MaybeUninit::new(0.0)));
    // SAFETY: the chunks above cover the first n elements and wrote every one of them.
    unsafe { v.set_len(n) };
    v
}

/// `f(i, chunk)` over the chunks of `dst` (`len` floats each), on every thread when the pool
/// has several, else here: on one thread a hand-off to the pool's worker costs more than these
/// passes (and leaves the data in another core's cache). The results in chunk order.
fn chunked<R: Send>(
    dst: &mut [f32],
    len: usize,
    f: impl Fn(usize, &mut [f32]) -> R + Sync + Send,
) -> Vec<R> {
    let len = len.max(1);
    if rayon::current_num_threads() < 2 {
        dst.chunks_mut(len)
            .enumerate()
            .map(|(i, c)| f(i, c))
            .collect()
    } else {
        dst.par_chunks_mut(len)
            .enumerate()
            .map(|(i, c)| f(i, c))
            .collect()
    }
}

/// Chunk `i` (of `len` floats) of `src`, as long as `like`.
fn part<'a>(src: &'a [f32], i: usize, len: usize, like: &[f32]) -> &'a [f32] {
    &src[i * len..i * len + like.len()]
}

/// [`gelu_into`] in parallel (element-wise: the same values).
fn gelu_into_par(dst: &mut [f32], src: &[f32]) {
    const CHUNK: usize = 1 << 14;
    chunked(dst, CHUNK, |i, d| gelu_into(d, part(src, i, CHUNK, d)));
}

/// [`gelu_backward_into`] in parallel (element-wise: the same values).
fn gelu_backward_par(dx: &mut [f32], x: &[f32], g: &[f32]) {
    const CHUNK: usize = 1 << 14;
    chunked(dx, CHUNK, |i, d| {
        gelu_backward_into(d, part(x, i, CHUNK, d), part(g, i, CHUNK, d))
    });
}

/// [`layer_norm_rows`] in parallel (row by row: the same values).
fn layer_norm_rows_par(dst: &mut [f32], src: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let rc = PAR_ROWS * w.len();
    chunked(dst, rc, |i, d| {
        layer_norm_rows(d, part(src, i, rc, d), w, b, eps)
    });
}

/// [`scaled_residual_rows`] in parallel (row by row: the same values).
fn scaled_residual_rows_par(out: &mut [f32], x: &[f32], a: &[f32], s: &[f32]) {
    let rc = PAR_ROWS * s.len();
    chunked(out, rc, |i, o| {
        scaled_residual_rows(o, part(x, i, rc, o), part(a, i, rc, o), s)
    });
}

/// Adds chunk partial sums onto `dst` in chunk order.
fn add_partials(dst: &mut [f32], parts: impl IntoIterator<Item = Vec<f32>>) {
    for p in parts {
        for (d, v) in dst.iter_mut().zip(&p) {
            *d += *v;
        }
    }
}

/// [`layer_norm_backward_rows`] in parallel chunks: `dx` written, `dw` and `db` added onto
/// (per chunk, then in chunk order).
#[allow(clippy::too_many_arguments)]
fn layer_norm_backward_par(
    dx: &mut [f32],
    dw: &mut [f32],
    db: &mut [f32],
    x: &[f32],
    g: &[f32],
    w: &[f32],
    eps: f32,
) {
    let c = w.len();
    let rc = PAR_ROWS * c;
    let parts = chunked(dx, rc, |i, d| {
        let (mut pw, mut pb) = (vec![0f32; c], vec![0f32; c]);
        layer_norm_backward_rows(
            d,
            &mut pw,
            &mut pb,
            part(x, i, rc, d),
            part(g, i, rc, d),
            w,
            eps,
        );
        (pw, pb)
    });
    let (pw, pb): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
    add_partials(dw, pw);
    add_partials(db, pb);
}

/// [`scaled_residual_backward`] in parallel chunks: `da` written, `ds` added onto.
fn scaled_residual_backward_par(da: &mut [f32], ds: &mut [f32], a: &[f32], g: &[f32], s: &[f32]) {
    let c = s.len();
    let rc = PAR_ROWS * c;
    let parts = chunked(da, rc, |i, d| {
        let mut p = vec![0f32; c];
        scaled_residual_backward(d, &mut p, part(a, i, rc, d), part(g, i, rc, d), s);
        p
    });
    add_partials(ds, parts);
}

/// [`column_sums`] in chunks of rows (in parallel when the pool has several threads), added
/// onto `dst` in chunk order.
fn column_sums_par(dst: &mut [f32], g: &[f32]) {
    let c = dst.len();
    let rc = (PAR_ROWS * c).max(1);
    let sum = |g: &[f32]| {
        let mut p = vec![0f32; c];
        column_sums(&mut p, g);
        p
    };
    let parts: Vec<Vec<f32>> = if rayon::current_num_threads() < 2 {
        g.chunks(rc).map(sum).collect()
    } else {
        g.par_chunks(rc).map(sum).collect()
    };
    add_partials(dst, parts);
}

// ---------------------------------------------------------------------------------------------
// A trained block as one node.

/// The lengths of a block's parameters in [`BlockTrain`]'s flat vector, in its order:
/// norm1 weight and bias, qkv weight and bias, proj weight and bias, ls1, norm2 weight and
/// bias, fc1 weight and bias, fc2 weight and bias, ls2 (weights in PyTorch's `[out × in]`).
pub(crate) fn block_param_lens(c: usize, hidden: usize) -> [usize; 14] {
    [
        c,
        c,
        3 * c * c,
        3 * c,
        c * c,
        c,
        c,
        c,
        c,
        hidden * c,
        hidden,
        c * hidden,
        c,
        c,
    ]
}

/// What a trained block's forward keeps for its backward: every product's input, the
/// attention's probabilities, the residual branches and the MLP's pre-activation.
#[derive(Debug)]
struct BlockSaved {
    n1: Vec<f32>,
    qkv: Vec<f32>,
    probs: Vec<Vec<f32>>,
    att: Vec<f32>,
    a: Vec<f32>,
    x1: Vec<f32>,
    n2: Vec<f32>,
    u: Vec<f32>,
    h: Vec<f32>,
    mlp: Vec<f32>,
}

/// A pre-norm ViT block with layer scale, `x1 = x + ls1 · proj(attn(qkv(norm1(x))))`, `y =
/// x1 + ls2 · fc2(gelu(fc1(norm2(x1))))`, as one node of candle's graph whose second argument
/// is the block's parameters concatenated ([`block_param_lens`]), with its backward written
/// out. Per layer, each piece is the same kernel as its own op above (the same values, bit for
/// bit: test `a_trained_block_as_one_op_is_the_ops_of_its_layers`); as one node, candle's
/// backprop does not give each of the ten intermediate tensors a zeroed gradient buffer and
/// an add (two passes over `[tokens × 384]` to `[tokens × 1536]` each, and candle's own
/// thread pool spinning beside ours), and the intermediates are kept in the op.
#[derive(Debug)]
pub(crate) struct BlockTrain {
    heads: usize,
    hidden: usize,
    eps: f32,
    /// The four products and their gradients' in bf16 with f32 sums ([`crate::amx`]).
    bf16: bool,
    saved: std::sync::Mutex<Option<BlockSaved>>,
}

impl BlockTrain {
    /// `bf16` takes effect only where [`crate::amx::available`].
    pub(crate) fn new(heads: usize, hidden: usize, eps: f32, bf16: bool) -> Self {
        Self {
            heads,
            hidden,
            eps,
            bf16: bf16 && crate::amx::available(),
            saved: std::sync::Mutex::new(None),
        }
    }

    fn dims(&self, l: &[usize], params: usize) -> candle_core::Result<(usize, usize, usize)> {
        match *l {
            [b, n, c]
                if self.heads > 0
                    && c % self.heads == 0
                    && params == block_param_lens(c, self.hidden).iter().sum::<usize>() =>
            {
                Ok((b, n, c))
            }
            _ => candle_core::bail!(
                "block: input {l:?} with {params} parameters for {} heads, hidden {}",
                self.heads,
                self.hidden
            ),
        }
    }
}

/// `flat` cut into the block's 14 parameters.
fn split_params<'a>(flat: &'a [f32], lens: &[usize; 14]) -> [&'a [f32]; 14] {
    let mut rest = flat;
    (*lens).map(|l| {
        let (a, b) = rest.split_at(l);
        rest = b;
        a
    })
}

/// [`split_params`] for the parameters' gradient.
fn split_params_mut<'a>(flat: &'a mut [f32], lens: &[usize; 14]) -> [&'a mut [f32]; 14] {
    let mut rest = flat;
    (*lens).map(|l| {
        let (a, b) = core::mem::take(&mut rest).split_at_mut(l);
        rest = b;
        a
    })
}

/// The gradients of a block's `qkv(norm1(x))` for the qkv output's gradient `dqkv` when `x`
/// needs none: `[dW, db, dγ, dβ]` of qkv's weight `W [3c × c]` and bias and norm1's weight
/// `γ` and bias `β` (`params`: `W`, `γ`, `β`). With `x̂` the normalised input (`n1 = x̂ γ + β`)
/// and `s = Σ_rows dqkv` (qkv's bias gradient), `M = dqkvᵀ · x̂` gives
/// `dW[k][j] = γ_j M[k][j] + s_k β_j`, `dγ_j = Σ_k W[k][j] M[k][j]`, `dβ_j = Σ_k W[k][j] s_k`:
/// two products (`dW` and `M`) where the chain rule through norm1 takes three (`dW`,
/// `dn1 = dqkv · W`, and norm1's backward over `dn1`).
fn qkv_backward_without_input(
    [dw, db, dgamma, dbeta]: [&mut [f32]; 4],
    x: &[f32],
    [w, gamma, beta]: [&[f32]; 3],
    dqkv: &[f32],
    (rows, c, eps): (usize, usize, f32),
    bf16: bool,
) -> candle_core::Result<()> {
    let mut xhat = zeros(rows * c);
    let (ones, none) = (vec![1f32; c], vec![0f32; c]);
    layer_norm_rows_par(&mut xhat, x, &ones, &none, eps);
    // dw := M, db := s.
    linear_train_backward(None, dw, db, &xhat, w, dqkv, (rows, c, 3 * c), bf16)?;
    if w.len() != dw.len() || gamma.len() != c || beta.len() != c || db.len() * c != dw.len() {
        return Err(extent_error("qkv backward"));
    }
    for ((wk, mk), &sk) in w.chunks_exact(c).zip(dw.chunks_exact_mut(c)).zip(db.iter()) {
        for (((m, &wv), (dg, db)), (&g, &bt)) in mk
            .iter_mut()
            .zip(wk)
            .zip(dgamma.iter_mut().zip(dbeta.iter_mut()))
            .zip(gamma.iter().zip(beta))
        {
            *dg += wv * *m;
            *db += wv * sk;
            *m = g * *m + sk * bt;
        }
    }
    Ok(())
}

/// `dst += src`, element-wise on every thread (the same values).
fn add_into_par(dst: &mut [f32], src: &[f32]) {
    const CHUNK: usize = 1 << 14;
    chunked(dst, CHUNK, |i, d| {
        let src = part(src, i, CHUNK, d);
        for (d, v) in d.iter_mut().zip(src) {
            *d += *v;
        }
    });
}

impl candle_core::CustomOp2 for BlockTrain {
    fn name(&self) -> &'static str {
        "docir-block-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = op_slice(s1, l1, "block input")?;
        let flat = op_slice(s2, l2, "block parameters")?;
        let (b, n, c) = self.dims(l1.dims(), flat.len())?;
        let hid = self.hidden;
        let [n1w, n1b, qkvw, qkvb, projw, projb, ls1, n2w, n2b, fc1w, fc1b, fc2w, fc2b, ls2] =
            split_params(flat, &block_param_lens(c, hid));
        let rows = b * n;
        let mut n1 = zeros(rows * c);
        layer_norm_rows_par(&mut n1, x, n1w, n1b, self.eps);
        let mut qkv = zeros(rows * 3 * c);
        linear_train_forward(&mut qkv, &n1, qkvw, qkvb, (rows, c, 3 * c), self.bf16)?;
        let (att, probs) = attention_train_forward(&qkv, (b, n, c), self.heads)?;
        let mut a = zeros(rows * c);
        linear_train_forward(&mut a, &att, projw, projb, (rows, c, c), self.bf16)?;
        let mut x1 = zeros(rows * c);
        scaled_residual_rows_par(&mut x1, x, &a, ls1);
        let mut n2 = zeros(rows * c);
        layer_norm_rows_par(&mut n2, &x1, n2w, n2b, self.eps);
        let mut u = zeros(rows * hid);
        linear_train_forward(&mut u, &n2, fc1w, fc1b, (rows, c, hid), self.bf16)?;
        let mut h = zeros(rows * hid);
        gelu_into_par(&mut h, &u);
        let mut mlp = zeros(rows * c);
        linear_train_forward(&mut mlp, &h, fc2w, fc2b, (rows, hid, c), self.bf16)?;
        let mut y = zeros(rows * c);
        scaled_residual_rows_par(&mut y, &x1, &mlp, ls2);
        let saved = BlockSaved {
            n1,
            qkv,
            probs,
            att,
            a,
            x1,
            n2,
            u,
            h,
            mlp,
        };
        *self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("block: state poisoned".into()))? = Some(saved);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        flat: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, n, c) = self.dims(x.dims(), flat.elem_count())?;
        let (hid, heads, eps) = (self.hidden, self.heads, self.eps);
        let need_x = x.track_op();
        let guard = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("block: state poisoned".into()))?;
        let Some(sv) = guard.as_ref() else {
            candle_core::bail!("block: backward without its forward");
        };
        let (dx, dflat) = with_slices(&[x, flat, g], "block backward", |v| {
            let (x, flat, g) = (v[0], v[1], v[2]);
            let lens = block_param_lens(c, hid);
            let [n1w, n1b, qkvw, _, projw, _, ls1, n2w, _, fc1w, _, fc2w, _, ls2] =
                split_params(flat, &lens);
            let rows = b * n;
            let mut dflat = zeros(flat.len());
            let [dn1w, dn1b, dqkvw, dqkvb, dprojw, dprojb, dls1, dn2w, dn2b, dfc1w, dfc1b, dfc2w, dfc2b, dls2] =
                split_params_mut(&mut dflat, &lens);
            // y = x1 + ls2 · mlp.
            let mut dmlp = zeros(rows * c);
            scaled_residual_backward_par(&mut dmlp, dls2, &sv.mlp, g, ls2);
            let mut dh = zeros(rows * hid);
            linear_train_backward(
                Some(&mut dh),
                dfc2w,
                dfc2b,
                &sv.h,
                fc2w,
                &dmlp,
                (rows, hid, c),
                self.bf16,
            )?;
            let mut du = zeros(rows * hid);
            gelu_backward_par(&mut du, &sv.u, &dh);
            let mut dn2 = zeros(rows * c);
            linear_train_backward(
                Some(&mut dn2),
                dfc1w,
                dfc1b,
                &sv.n2,
                fc1w,
                &du,
                (rows, c, hid),
                self.bf16,
            )?;
            // x1 feeds norm2 and the residual: its gradient is the sum of both.
            let mut dx1 = zeros(rows * c);
            layer_norm_backward_par(&mut dx1, dn2w, dn2b, &sv.x1, &dn2, n2w, eps);
            add_into_par(&mut dx1, g);
            // x1 = x + ls1 · a.
            let mut da = zeros(rows * c);
            scaled_residual_backward_par(&mut da, dls1, &sv.a, &dx1, ls1);
            let mut datt = zeros(rows * c);
            linear_train_backward(
                Some(&mut datt),
                dprojw,
                dprojb,
                &sv.att,
                projw,
                &da,
                (rows, c, c),
                self.bf16,
            )?;
            let dqkv = attention_backward(&sv.qkv, &datt, (b, n, c), heads, Some(&sv.probs))?;
            if !need_x {
                // A frozen input: norm1's weight and bias are all that need `dn1 = dqkv · W`,
                // and they come from `M = dqkvᵀ · x̂` (x̂ the normalised input), which also
                // gives qkv's weight gradient, so one product of three is left out.
                qkv_backward_without_input(
                    [dqkvw, dqkvb, dn1w, dn1b],
                    x,
                    [qkvw, n1w, n1b],
                    &dqkv,
                    (rows, c, eps),
                    self.bf16,
                )?;
                return Ok((None, dflat));
            }
            let mut dn1 = zeros(rows * c);
            linear_train_backward(
                Some(&mut dn1),
                dqkvw,
                dqkvb,
                &sv.n1,
                qkvw,
                &dqkv,
                (rows, c, 3 * c),
                self.bf16,
            )?;
            // x feeds norm1 and the residual.
            let mut dxn = zeros(rows * c);
            layer_norm_backward_par(&mut dxn, dn1w, dn1b, x, &dn1, n1w, eps);
            add_into_par(&mut dxn, &dx1);
            Ok((Some(dxn), dflat))
        })?;
        drop(guard);
        let dx = match dx {
            Some(v) => Some(like(v, x)?),
            None => None,
        };
        Ok((dx, Some(like(dflat, flat)?)))
    }
}

#[cfg(test)]
pub(crate) mod test_access {
    //! The private kernels, for the tests in `vit.rs`.
    pub(crate) fn erf(x: f32) -> f32 {
        super::erf(x)
    }
    pub(crate) fn exp_neg(x: f32) -> f32 {
        super::exp_neg(x)
    }
    pub(crate) fn layer_norm_rows(dst: &mut [f32], src: &[f32], w: &[f32], b: &[f32], eps: f32) {
        super::layer_norm_rows(dst, src, w, b, eps)
    }
    pub(crate) fn linear(
        dst: &mut [f32],
        x: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        inp: usize,
        transposed: bool,
    ) -> candle_core::Result<()> {
        let w = if transposed {
            super::Weight::Transposed(w)
        } else {
            super::Weight::Torch(w)
        };
        super::linear(dst, x, w, bias, inp)
    }
    pub(crate) fn softmax_rows(x: &mut [f32], n: usize) {
        super::softmax_rows(x, n)
    }
    pub(crate) fn attention(
        out: &mut [f32],
        qkv: &[f32],
        (b, n, c): (usize, usize, usize),
        heads: usize,
        bf16: bool,
    ) -> candle_core::Result<()> {
        super::attention(out, qkv, b, n, c, heads, bf16)
    }
}
