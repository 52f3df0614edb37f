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
    if threads > 1 && rows > ROWS {
        // Blocks of whole tiles, at least one per thread.
        let per = rows.div_ceil(threads).div_ceil(ROWS) * ROWS;
        let rb = per.min(BLOCK_ROWS);
        dst.par_chunks_mut(rb * out)
            .enumerate()
            .for_each(|(bi, d)| block(bi * rb, d));
    } else {
        dst.chunks_mut(BLOCK_ROWS * out)
            .enumerate()
            .for_each(|(bi, d)| block(bi * BLOCK_ROWS, d));
    }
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
