//! Linear layers in f32 on AVX2 + FMA with the weight packed once, for inference only.
//!
//! At the deploy size (112², 65 tokens per image) a ViT-S/14 product has a few dozen rows and
//! `gemm` packs the weight (up to 1536 × 384 floats) on every call: a sixth of a 112²
//! forward on an AVX2 CPU went to that packing. Here the weight is laid out once per layer in
//! panels of 16 output columns (`[in × 16]` contiguous each, [`PackedF32`]) and a
//! register-tiled kernel reads them in place: a tile of 6 rows × 16 columns in 12
//! accumulators, one broadcast input value per two FMAs, each panel streamed once per block
//! of rows while the block's inputs stay in L2.
//!
//! The sums run over the input features in order, one FMA each: the same values, up to
//! rounding, as `gemm` (tests here, in `vit.rs` and in `head.rs` compare them). Taken where
//! the CPU has AVX2 and FMA but not AVX-512 (there `gemm`'s AVX-512 kernels and AMX are
//! used): for the ViT blocks' four products up to [`MAX_ROWS`] rows (measured faster than
//! `gemm` from 65 to 514 rows; larger batches keep `gemm`, whose cache blocking was not
//! measured against), and for the decoder's 3×3 convolutions, whose weights fit in L1.
// The kernel works on raw pointers: `linear` checks every extent against its slice first.
#![allow(unsafe_code)]

use rayon::prelude::*;

/// Output columns per panel (two 8-float registers).
const COLS: usize = 16;
/// Rows per register tile.
const ROWS: usize = 6;
/// Rows per block: a block's inputs (≤ 48 × 1536 floats) stay in L2 while every panel
/// passes over them.
const BLOCK_ROWS: usize = 48;
/// Largest row count the kernel takes; more rows go to `gemm`.
pub(crate) const MAX_ROWS: usize = 1024;

/// Whether the panel kernel runs on this CPU (AVX2 and FMA, no AVX-512; checked once).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::OnceLock;
        static OK: OnceLock<bool> = OnceLock::new();
        *OK.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && !std::arch::is_x86_feature_detected!("avx512f")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A linear layer's weight in panels of 16 output columns: element (input `i`, output
/// `16p + j`) at `p · in · 16 + i · 16 + j`.
#[derive(Debug, Clone)]
pub(crate) struct PackedF32 {
    data: Vec<f32>,
    inp: usize,
    out: usize,
}

impl PackedF32 {
    /// Packs PyTorch's `w[out × in]`; `None` if `out` is not a multiple of 16 or the
    /// lengths disagree.
    pub(crate) fn pack(w: &[f32], inp: usize, out: usize) -> Option<Self> {
        if inp == 0 || out == 0 || !out.is_multiple_of(COLS) || w.len() != inp * out {
            return None;
        }
        let mut data = vec![0f32; inp * out];
        for (p, panel) in data.chunks_exact_mut(inp * COLS).enumerate() {
            for (i, row) in panel.chunks_exact_mut(COLS).enumerate() {
                for (j, d) in row.iter_mut().enumerate() {
                    *d = w[(p * COLS + j) * inp + i];
                }
            }
        }
        Some(Self { data, inp, out })
    }

    /// Input features.
    pub(crate) fn inp(&self) -> usize {
        self.inp
    }

    /// Output features.
    pub(crate) fn out(&self) -> usize {
        self.out
    }

    /// Packs any `b[k × n]`, element `(t, j)` at `b[rs · t + cs · j]` (a product's right
    /// operand in place: an activation, a weight either way round), the last panel padded
    /// with zeros; `None` if an extent is zero or the slice is too short.
    pub(crate) fn pack_mat(
        b: &[f32],
        (rs, cs): (usize, usize),
        (k, n): (usize, usize),
    ) -> Option<Self> {
        if k == 0 || n == 0 || b.len() <= (k - 1) * rs + (n - 1) * cs {
            return None;
        }
        let panels = n.div_ceil(COLS);
        let mut data = vec![0f32; panels * k * COLS];
        // Groups of 4 panels (64 columns) on every thread where the pool has several (a
        // serial copy beside an idle core cost 3 % of a two-thread fine-tuning step); inside
        // a group, `b` is read in its contiguous direction.
        const GROUP: usize = 4;
        let fill = |(gi, group): (usize, &mut [f32])| {
            let p0 = gi * GROUP;
            let np = group.len() / (k * COLS);
            if rs <= cs {
                // Columns of `b` are contiguous (`wᵀ` of a weight): read them in order; a
                // panel's writes (one 64-byte line per input) stay in L1 across its columns.
                for j in p0 * COLS..((p0 + np) * COLS).min(n) {
                    let panel = &mut group[(j / COLS - p0) * k * COLS..][..k * COLS];
                    for (t, d) in panel.chunks_exact_mut(COLS).enumerate() {
                        d[j % COLS] = b[rs * t + cs * j];
                    }
                }
            } else {
                // Rows of `b` are contiguous: row by row across the group's panels.
                for t in 0..k {
                    for q in 0..np {
                        let p = p0 + q;
                        let d = &mut group[(q * k + t) * COLS..][..COLS];
                        for (j, d) in d.iter_mut().enumerate().take(n - p * COLS) {
                            *d = b[rs * t + cs * (p * COLS + j)];
                        }
                    }
                }
            }
        };
        if rayon::current_num_threads() < 2 {
            data.chunks_mut(GROUP * k * COLS).enumerate().for_each(fill);
        } else {
            data.par_chunks_mut(GROUP * k * COLS)
                .enumerate()
                .for_each(fill);
        }
        Some(Self {
            data,
            inp: k,
            out: n,
        })
    }
}

/// `dst[rows × out] (+)= x[rows × in] · wᵀ`, adding onto `dst` if `accumulate` (the bias
/// written there first), on up to `threads` threads (blocks of rows). Errors name an extent
/// that does not fit, or a CPU without the kernel.
pub(crate) fn linear(
    dst: &mut [f32],
    x: &[f32],
    w: &PackedF32,
    accumulate: bool,
    threads: usize,
) -> Result<(), String> {
    let rows = x.len().checked_div(w.inp).unwrap_or(0);
    if !x.len().is_multiple_of(w.inp) {
        return Err(format!(
            "panel kernel: x has {} floats, not rows of {}",
            x.len(),
            w.inp
        ));
    }
    rows_product(dst, x, (rows, w.inp), &[0], w, accumulate, threads)
}

/// The general product: row `r`'s input is the concatenation of the `segs.len()` runs of
/// `w.inp() / segs.len()` floats at `x[r · row_stride + seg ..]` (rows may overlap: a 3×3
/// convolution over padded pixel rows reads its three kernel rows this way), and
/// `dst[r × out] (+)= input_r · wᵀ`. Errors name an extent that does not fit.
pub(crate) fn rows_product(
    dst: &mut [f32],
    x: &[f32],
    (rows, row_stride): (usize, usize),
    segs: &[usize],
    w: &PackedF32,
    accumulate: bool,
    threads: usize,
) -> Result<(), String> {
    if !available() {
        return Err("panel kernel: this CPU has no AVX2 + FMA (or has AVX-512)".into());
    }
    let (inp, out) = (w.inp, w.out);
    if segs.is_empty() || !inp.is_multiple_of(segs.len()) || dst.len() != rows * out {
        return Err(format!(
            "panel kernel: dst has {} floats for {rows} rows of {out}, {} segments for {inp} inputs",
            dst.len(),
            segs.len()
        ));
    }
    if rows == 0 {
        return Ok(());
    }
    let seg_len = inp / segs.len();
    let reach = (rows - 1) * row_stride + segs.iter().max().copied().unwrap_or(0) + seg_len;
    if reach > x.len() {
        return Err(format!(
            "panel kernel: the rows reach {reach} floats of x, which has {}",
            x.len()
        ));
    }
    // Several segments: every input's offset from its row's start, one table read per
    // step (a loop over the segments around the loop over their values kept the
    // accumulators in memory).
    let steps: Vec<usize> = if segs.len() > 1 {
        segs.iter().flat_map(|s| *s..s + seg_len).collect()
    } else {
        Vec::new()
    };
    let block = |r0: usize, d: &mut [f32]| {
        let nb = d.len() / out;
        // SAFETY: `available` found AVX2 and FMA; rows r0..r0+nb read x up to
        // (r0+nb-1)·row_stride + max(seg) + seg_len ≤ reach ≤ x.len() (checked above); `d`
        // holds those rows of `dst`, an exclusive borrow; `w.data` holds `out / 16` panels
        // of `inp × 16` (by construction in `pack`).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx2::block(
                d,
                x,
                (r0, nb, row_stride),
                segs[0],
                &steps,
                inp,
                &w.data,
                out,
                accumulate,
            )
        }
    };
    row_blocks(dst, out, rows, BLOCK_ROWS, threads, block);
    Ok(())
}

/// `block(first_row, its rows of dst)` over blocks of at most `max` of the `rows` rows of `dst`
/// (`stride` floats apart), on `threads` threads when there are several: blocks of whole tiles,
/// at least one per thread.
fn row_blocks(
    dst: &mut [f32],
    stride: usize,
    rows: usize,
    max: usize,
    threads: usize,
    block: impl Fn(usize, &mut [f32]) + Sync + Send,
) {
    if threads > 1 && rows > ROWS {
        let rb = (rows.div_ceil(threads).div_ceil(ROWS) * ROWS).min(max);
        dst.par_chunks_mut(rb * stride)
            .enumerate()
            .for_each(|(bi, d)| block(bi * rb, d));
    } else {
        dst.chunks_mut(max * stride)
            .enumerate()
            .for_each(|(bi, d)| block(bi * max, d));
    }
}

/// Input features per pass of the general product: a tile's panel slice (`KC × 16` floats,
/// 32 KiB) stays in L1 and a block's rows (`GENERAL_ROWS × KC`, 48 KiB) in L2 however long
/// the sum.
const KC: usize = 512;
/// Rows per block of the general product (half of [`BLOCK_ROWS`]: its passes are longer).
const GENERAL_ROWS: usize = 24;

/// The general product for training: `dst[m × n] (row stride dst_rs) = (accumulate ? dst :
/// 0) + scale · a[m × k] · b[k × n]`, `a`'s rows `rs` apart and `b` packed by
/// [`PackedF32::pack_mat`], on up to `threads` threads (blocks of rows). Errors name an
/// extent that does not fit, or a CPU without the kernel.
///
/// A transposed `a` (a weight gradient `gᵀ · x`, attention's `Pᵀ · dO`) is not taken: read in
/// place or copied into tiles per pass, it measured 0.74–0.98× `gemm`'s speed.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    a: &[f32],
    rs: usize,
    m: usize,
    b: &PackedF32,
    scale: f32,
    threads: usize,
) -> Result<(), String> {
    if !available() {
        return Err("panel kernel: this CPU has no AVX2 + FMA (or has AVX-512)".into());
    }
    let (k, n) = (b.inp, b.out);
    if m == 0 {
        return Ok(());
    }
    let dst_len = (m - 1) * dst_rs + n;
    if dst_rs < n || dst.len() < dst_len {
        return Err(format!(
            "panel kernel: dst has {} floats for {m} rows of {n}, {dst_rs} apart",
            dst.len()
        ));
    }
    if rs < k || a.len() < (m - 1) * rs + k {
        return Err(format!(
            "panel kernel: a has {} floats for {m} rows of {k}, {rs} apart",
            a.len()
        ));
    }
    let dst = &mut dst[..dst_len];
    let block = |r0: usize, d: &mut [f32]| {
        let nb = (d.len() - n) / dst_rs + 1;
        // SAFETY: `available` found AVX2 and FMA; rows r0..r0+nb of `a` read up to
        // (r0+nb-1)·rs + k ≤ a.len() (checked above); `d` holds those rows of `dst`
        // (nb-1 strides and n floats), an exclusive borrow; `b.data` holds ⌈n/16⌉ panels of
        // `k × 16` (by construction in `pack_mat`).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx2::general(
                d,
                dst_rs,
                a.as_ptr().wrapping_add(r0 * rs),
                rs,
                nb,
                b,
                accumulate,
                scale,
            )
        }
    };
    row_blocks(dst, dst_rs, m, GENERAL_ROWS, threads, block);
    Ok(())
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{COLS, ROWS};
    use core::arch::x86_64::*;

    /// All panels over rows `r0..r0 + nb`, written to `dst` (those rows only). A row's
    /// inputs are the `inp` floats at `seg` from its start when `steps` is empty, else the
    /// floats at `steps` from its start.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; for every row `r` of the block, the `inp` floats from
    /// `x[r · row_stride + seg]` (or every `x[r · row_stride + steps[t]]`) are in bounds;
    /// `dst` holds `nb · out` floats; `w` holds `out / 16` panels of `inp × 16`; `steps` is
    /// empty or has `inp` entries.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn block(
        dst: &mut [f32],
        x: &[f32],
        (r0, nb, row_stride): (usize, usize, usize),
        seg: usize,
        steps: &[usize],
        inp: usize,
        w: &[f32],
        out: usize,
        accumulate: bool,
    ) {
        for p in 0..out / COLS {
            let panel = w.as_ptr().wrapping_add(p * inp * COLS);
            let mut t0 = 0;
            while t0 < nb {
                let nr = (nb - t0).min(ROWS);
                // Short tiles repeat their last row; only the first `nr` are stored.
                let rows: [*const f32; ROWS] = core::array::from_fn(|r| {
                    x.as_ptr()
                        .wrapping_add((r0 + t0 + r.min(nr - 1)) * row_stride + seg)
                });
                let d = dst.as_mut_ptr().wrapping_add(t0 * out + p * COLS);
                // SAFETY: the tile's rows are rows of the block (in bounds by the caller's
                // contract), its outputs rows t0..t0+nr of `dst`, and `panel` panel p of `w`.
                unsafe {
                    let acc = if steps.is_empty() {
                        sums(&rows, 0..inp, panel)
                    } else {
                        sums(&rows, steps.iter().copied(), panel)
                    };
                    store(acc, d, out, nr, accumulate);
                }
                t0 += nr;
            }
        }
    }

    /// Rows `0..nb` of the general product (`a` at the block's first row, `dst` its rows),
    /// in passes of [`KC`](super::KC) inputs; only the first `b.out` columns are written.
    ///
    /// # Safety
    /// AVX2 + FMA; rows `0..nb` of `a` (`rs` apart, `k` floats each) are in bounds; `dst`
    /// holds `(nb-1)·dst_rs + n` floats; `b.data` holds ⌈n/16⌉ panels of `k × 16`.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn general(
        dst: &mut [f32],
        dst_rs: usize,
        a: *const f32,
        rs: usize,
        nb: usize,
        b: &super::PackedF32,
        accumulate: bool,
        scale: f32,
    ) {
        let (k, n) = (b.inp, b.out);
        let mut k0 = 0;
        while k0 < k {
            let kc = (k - k0).min(super::KC);
            let add = accumulate || k0 > 0;
            for p in 0..n.div_ceil(COLS) {
                let panel = b.data.as_ptr().wrapping_add((p * k + k0) * COLS);
                let nc = (n - p * COLS).min(COLS);
                let mut t0 = 0;
                while t0 < nb {
                    let nr = (nb - t0).min(ROWS);
                    let rows: [*const f32; ROWS] =
                        core::array::from_fn(|r| a.wrapping_add((t0 + r.min(nr - 1)) * rs + k0));
                    let d = dst.as_mut_ptr().wrapping_add(t0 * dst_rs + p * COLS);
                    // SAFETY: the tile's rows are rows of the block and its inputs k0..k0+kc
                    // (in bounds by the contract), `panel` rows k0..k0+kc of panel p, and
                    // the outputs rows t0..t0+nr, columns p·16..p·16+nc of `dst`.
                    unsafe {
                        let acc = sums(&rows, 0..kc, panel);
                        store_general(acc, d, (dst_rs, nr, nc), add, scale);
                    }
                    t0 += nr;
                }
            }
            k0 += kc;
        }
    }

    /// `scale · acc` into the first `nr` rows and `nc` columns at `dst` (rows `stride`
    /// apart), added onto what is there if `add`.
    ///
    /// # Safety
    /// AVX2; `dst` points at `nr` rows of `nc` floats `stride` apart.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store_general(
        acc: Acc,
        dst: *mut f32,
        (stride, nr, nc): (usize, usize, usize),
        add: bool,
        scale: f32,
    ) {
        let s = _mm256_set1_ps(scale);
        for (r, a) in acc.iter().enumerate().take(nr) {
            let o = dst.wrapping_add(r * stride);
            if nc == COLS {
                for (h, v) in a.iter().enumerate() {
                    // SAFETY: row r < nr, 16 floats from its start (nc = 16).
                    unsafe {
                        let o = o.add(8 * h);
                        let y = _mm256_mul_ps(*v, s);
                        let y = if add {
                            _mm256_add_ps(y, _mm256_loadu_ps(o))
                        } else {
                            y
                        };
                        _mm256_storeu_ps(o, y);
                    }
                }
            } else {
                let mut t = [0f32; COLS];
                // SAFETY: `t` holds 16 floats.
                unsafe {
                    _mm256_storeu_ps(t.as_mut_ptr(), _mm256_mul_ps(a[0], s));
                    _mm256_storeu_ps(t.as_mut_ptr().add(8), _mm256_mul_ps(a[1], s));
                }
                for (j, v) in t.iter().enumerate().take(nc) {
                    // SAFETY: row r < nr, column j < nc.
                    unsafe {
                        let o = o.add(j);
                        *o = if add { *o + v } else { *v };
                    }
                }
            }
        }
    }

    type Acc = [[__m256; 2]; ROWS];

    /// `Σ_t rows[r][offsets[t]] · panel[t][0..16]` per row: the offsets `0..inp` for a
    /// plain product (no table read per step), or a table.
    ///
    /// # Safety
    /// AVX2 + FMA; each `rows[r] + offset` is in bounds, `panel` points at one 16-float row
    /// per offset.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::needless_range_loop)]
    unsafe fn sums(
        rows: &[*const f32; ROWS],
        offsets: impl Iterator<Item = usize>,
        panel: *const f32,
    ) -> Acc {
        let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
        let mut b = panel;
        for s in offsets {
            // SAFETY: inside the panel and every row, by the contract.
            let (b0, b1) = unsafe { (_mm256_loadu_ps(b), _mm256_loadu_ps(b.add(8))) };
            for r in 0..ROWS {
                // SAFETY: as above.
                let v = unsafe { _mm256_broadcast_ss(&*rows[r].add(s)) };
                acc[r][0] = _mm256_fmadd_ps(v, b0, acc[r][0]);
                acc[r][1] = _mm256_fmadd_ps(v, b1, acc[r][1]);
            }
            b = b.wrapping_add(COLS);
        }
        acc
    }

    /// The first `nr` rows of `acc` into `dst` (rows `stride` apart), added onto it if
    /// `accumulate`.
    ///
    /// # Safety
    /// AVX2; `dst` points at `nr` rows of 16 floats `stride` apart.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store(acc: Acc, dst: *mut f32, stride: usize, nr: usize, accumulate: bool) {
        for (r, a) in acc.iter().enumerate().take(nr) {
            for (h, v) in a.iter().enumerate() {
                // SAFETY: row r < nr of `dst`, 16 floats from its start.
                unsafe {
                    let o = dst.add(r * stride + 8 * h);
                    let y = if accumulate {
                        _mm256_add_ps(*v, _mm256_loadu_ps(o))
                    } else {
                        *v
                    };
                    _mm256_storeu_ps(o, y);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / 16_777_216.0 - 0.5
            })
            .collect()
    }

    #[test]
    fn the_panel_product_is_the_plain_product() {
        if !available() {
            return;
        }
        // Row counts around the tile (6) and block (48) sizes, widths of the ViT and a small one.
        for (rows, inp, out) in [
            (1, 3, 16),
            (7, 20, 32),
            (65, 384, 1152),
            (130, 1536, 384),
            (49, 8, 48),
        ] {
            let x = values(rows * inp, 1);
            let w = values(out * inp, 2);
            let bias = values(out, 3);
            let packed = PackedF32::pack(&w, inp, out).unwrap();
            for (threads, accumulate) in [(1, false), (2, true)] {
                let mut dst: Vec<f32> = if accumulate {
                    (0..rows).flat_map(|_| bias.iter().copied()).collect()
                } else {
                    vec![f32::NAN; rows * out]
                };
                linear(&mut dst, &x, &packed, accumulate, threads).unwrap();
                for r in 0..rows {
                    for o in 0..out {
                        let mut e = if accumulate { bias[o] as f64 } else { 0.0 };
                        for i in 0..inp {
                            e += x[r * inp + i] as f64 * w[o * inp + i] as f64;
                        }
                        let got = dst[r * out + o] as f64;
                        assert!(
                            (got - e).abs() < 1e-4 * (1.0 + e.abs()),
                            "{rows}x{inp}->{out} [{r},{o}]: {got} vs {e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn overlapping_rows_in_segments_are_the_plain_product() {
        if !available() {
            return;
        }
        // A 3×3 convolution's layout: rows `c` floats apart, three runs of `3c` at 0, pw·c, 2·pw·c.
        let (rows, c, pw, out) = (50, 5, 9, 32);
        let segs = [0, pw * c, 2 * pw * c];
        let x = values((rows + 2 * pw + 2) * c, 4);
        let w = values(out * 9 * c, 5);
        let packed = PackedF32::pack(&w, 9 * c, out).unwrap();
        let mut dst = vec![0f32; rows * out];
        rows_product(&mut dst, &x, (rows, c), &segs, &packed, false, 2).unwrap();
        for r in 0..rows {
            for o in 0..out {
                let mut e = 0f64;
                for (si, s) in segs.iter().enumerate() {
                    for i in 0..3 * c {
                        e += x[r * c + s + i] as f64 * w[o * 9 * c + si * 3 * c + i] as f64;
                    }
                }
                let got = dst[r * out + o] as f64;
                assert!(
                    (got - e).abs() < 1e-4 * (1.0 + e.abs()),
                    "[{r},{o}]: {got} vs {e}"
                );
            }
        }
        // One float short of the last row's reach.
        let short = &x[..x.len() - 1];
        assert!(rows_product(&mut dst, short, (rows, c), &segs, &packed, false, 1).is_err());
    }

    /// `Σ_t a(i, t) · b(t, j)` in f64.
    fn plain(
        a: &[f32],
        (rs, cs): (usize, usize),
        b: &[f32],
        bs: (usize, usize),
        (m, n, k): (usize, usize, usize),
    ) -> Vec<f64> {
        let mut y = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                y[i * n + j] = (0..k)
                    .map(|t| a[rs * i + cs * t] as f64 * b[bs.0 * t + bs.1 * j] as f64)
                    .sum();
            }
        }
        y
    }

    #[test]
    fn the_general_product_is_the_plain_product() {
        if !available() {
            return;
        }
        // Training's products y = x·wᵀ and dx = g·w (`b` either way round in memory) at sizes
        // around the tile (6), block (24), panel (16) and pass (512) sizes; columns not a
        // multiple of 16; `a` rows and destination rows wider than their extents.
        for (m, n, k) in [
            (1, 1, 1),
            (7, 20, 300),
            (65, 48, 17),
            (50, 33, 513),
            (30, 40, 1100),
            (13, 16, 512),
        ] {
            let a = values(m * (k + 5), 7);
            let b = values(k * n, 8);
            for (a_strides, b_strides) in [((k, 1), (n, 1)), ((k + 5, 1), (1, k))] {
                let want = plain(&a, a_strides, &b, b_strides, (m, n, k));
                let packed = PackedF32::pack_mat(&b, b_strides, (k, n)).unwrap();
                for (threads, accumulate, scale, dst_rs) in
                    [(1, false, 1.0, n), (2, true, 0.5, n + 3)]
                {
                    let base = values(m * dst_rs, 9);
                    let mut dst = base.clone();
                    matmul(
                        &mut dst,
                        dst_rs,
                        accumulate,
                        &a,
                        a_strides.0,
                        m,
                        &packed,
                        scale,
                        threads,
                    )
                    .unwrap();
                    for i in 0..m {
                        for j in 0..dst_rs {
                            let got = dst[i * dst_rs + j] as f64;
                            let old = base[i * dst_rs + j] as f64;
                            let e = if j >= n {
                                old
                            } else {
                                scale as f64 * want[i * n + j] + if accumulate { old } else { 0.0 }
                            };
                            assert!(
                                (got - e).abs() < 1e-4 * (1.0 + e.abs()),
                                "{m}x{k}->{n} {a_strides:?} [{i},{j}]: {got} vs {e}"
                            );
                        }
                    }
                }
            }
        }
        // One float short of `a`'s reach, of the destination's, and of `b`'s.
        let p = PackedF32::pack_mat(&[1.0; 12], (4, 1), (3, 4)).unwrap();
        let mut dst = vec![0f32; 8];
        assert!(matmul(&mut dst, 4, false, &[1.0; 5], 3, 2, &p, 1.0, 1).is_err());
        assert!(matmul(&mut dst, 4, false, &[1.0; 6], 2, 2, &p, 1.0, 1).is_err());
        assert!(matmul(&mut dst[..7], 4, false, &[1.0; 6], 3, 2, &p, 1.0, 1).is_err());
        assert!(matmul(&mut dst, 3, false, &[1.0; 6], 3, 2, &p, 1.0, 1).is_err());
        assert!(PackedF32::pack_mat(&[1.0; 11], (4, 1), (3, 4)).is_none());
    }

    /// The general product against `gemm` at the fine-tuning backward's shapes (224², batch
    /// 8: 2,056 tokens), calls alternated, median ms of each, with this thread's FMA peak:
    /// `RAYON_NUM_THREADS=1 cargo test --release -p docir-segment --lib training_product_rates -- --ignored --nocapture`
    #[test]
    #[ignore = "timing: run by hand"]
    fn training_product_rates() {
        if !available() {
            return;
        }
        let threads = rayon::current_num_threads();
        // This thread's FMA peak now (the machine's speed swings): 12 chains of 8-float FMAs.
        #[target_feature(enable = "avx2,fma")]
        unsafe fn fma_peak() -> f64 {
            use core::arch::x86_64::*;
            let mut acc = [_mm256_set1_ps(0.0); 12];
            let (x, y) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
            let n = 20_000_000usize;
            let t = std::time::Instant::now();
            for _ in 0..n {
                for a in acc.iter_mut() {
                    *a = _mm256_fmadd_ps(*a, x, y);
                }
            }
            let s = t.elapsed().as_secs_f64();
            core::hint::black_box(acc);
            (n * 12 * 16) as f64 / s * 1e-9
        }
        // SAFETY: `available` found AVX2 and FMA.
        println!("FMA peak, one thread: {:.1} GFLOP/s", unsafe { fma_peak() });
        let rows = 2056;
        // (name, m, n, k, a strides, b strides): forward x·wᵀ and dx = g·w at the block's
        // four products.
        let mut shapes = Vec::new();
        for (inp, out) in [(384, 1152), (384, 384), (384, 1536), (1536, 384)] {
            shapes.push((
                format!("fwd {inp}->{out}"),
                rows,
                out,
                inp,
                (inp, 1),
                (1, inp),
            ));
            shapes.push((
                format!("dx  {out}->{inp}"),
                rows,
                inp,
                out,
                (out, 1),
                (inp, 1),
            ));
        }
        // One attention head's products with `a` read row by row (257 tokens: 224²; 65:
        // 112²; hd 64, rows of qkv 1,152 apart): S = Q·Kᵀ, O = P·V, dP = dO·Vᵀ, dQ = dS·K.
        for t in [257, 65] {
            shapes.push((format!("S = QKt n{t}"), t, t, 64, (1152, 1), (1, 1152)));
            shapes.push((format!("O = PV n{t}"), t, 64, t, (t, 1), (1152, 1)));
            shapes.push((format!("dP = dOVt n{t}"), t, t, 64, (384, 1), (1, 1152)));
            shapes.push((format!("dQ = dSK n{t}"), t, 64, t, (t, 1), (1152, 1)));
        }
        for (name, m, n, k, (ars, acs), (brs, bcs)) in shapes {
            let a = values((m - 1) * ars + (k - 1) * acs + 1, 1);
            let b = values((k - 1) * brs + (n - 1) * bcs + 1, 2);
            let mut dst = vec![0f32; m * n];
            let (mut tg, mut tp, mut tk) = (Vec::new(), Vec::new(), Vec::new());
            let pre = PackedF32::pack_mat(&b, (brs, bcs), (k, n)).unwrap();
            let reps = if m * n * k < 1 << 24 { 301 } else { 15 };
            for _ in 0..reps {
                let t = std::time::Instant::now();
                matmul(&mut dst, n, false, &a, ars, m, &pre, 1.0, threads).unwrap();
                tk.push(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                // SAFETY: the extents are those of the slices above.
                unsafe {
                    gemm::gemm(
                        m,
                        n,
                        k,
                        dst.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        a.as_ptr(),
                        acs as isize,
                        ars as isize,
                        b.as_ptr(),
                        bcs as isize,
                        brs as isize,
                        1.0,
                        1.0,
                        false,
                        false,
                        false,
                        if threads > 1 {
                            gemm::Parallelism::Rayon(threads)
                        } else {
                            gemm::Parallelism::None
                        },
                    );
                }
                tg.push(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                let p = PackedF32::pack_mat(&b, (brs, bcs), (k, n)).unwrap();
                matmul(&mut dst, n, false, &a, ars, m, &p, 1.0, threads).unwrap();
                tp.push(t.elapsed().as_secs_f64());
            }
            let med = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let (g, p, kk) = (med(&mut tg), med(&mut tp), med(&mut tk));
            let gf = 2.0 * (m * n * k) as f64 * 1e-9;
            println!(
                "{name:>16}: gemm {:6.3} ms ({:5.1} GFLOP/s), panels {:6.3} ms ({:5.1}), speed-up {:.2}; prepacked {:.1} GFLOP/s",
                g * 1e3, gf / g, p * 1e3, gf / p, g / p, gf / kk
            );
            // SAFETY: as above.
            println!("FMA peak, one thread: {:.1} GFLOP/s", unsafe { fma_peak() });
        }
    }

    #[test]
    fn bad_extents_are_errors() {
        assert!(PackedF32::pack(&[0.0; 30], 3, 10).is_none());
        assert!(PackedF32::pack(&[0.0; 47], 3, 16).is_none());
        if !available() {
            return;
        }
        let p = PackedF32::pack(&[0.0; 48], 3, 16).unwrap();
        let mut dst = vec![0f32; 32];
        assert!(linear(&mut dst, &[0.0; 7], &p, false, 1).is_err());
        assert!(linear(&mut dst, &[0.0; 3], &p, false, 1).is_err());
    }
}
