//! Linear layers in bf16 with f32 sums, for inference and, opt-in, mixed-precision training:
//! on Intel AMX tiles, or with AVX-512 BF16 dot products where there are no tiles.
//!
//! Sapphire Rapids and later Xeons multiply 16×32 bf16 tiles by 32×16 bf16 tiles into 16×16
//! f32 tiles (`tdpbf16ps`) at many times the AVX-512 f32 FMA rate. CPUs with AVX-512 BF16 and
//! no AMX (AMD Zen 4 and later, Intel Cooper Lake) have `vdpbf16ps`, which multiplies 16
//! pairs of bf16 values per register into f32 sums at the f32 FMA's issue rate: twice its
//! FLOPs (measured on an AMD EPYC Zen 4: 203–215 against 97–107 GFLOP/s on one core). The
//! ViT's four products per block (qkv, proj, fc1, fc2) take most of a forward; here they
//! run in bf16:
//! - the weight is packed once per layer ([`PackedBf16`]): rounded to bf16, padded to whole
//!   tiles, in the pair-interleaved ("VNNI") layout both instructions read their second
//!   operand in (a tile row is one 16-column register of `vdpbf16ps`);
//! - each call rounds the activations to bf16 into row blocks of 32, and computes 32×32 output
//!   blocks: with four accumulator tiles, two A and two B tiles per 32-deep step, or with 8
//!   rows × 32 columns in 16 registers at a time, one broadcast pair of each row per two
//!   dot products.
//!
//! Rounding the inputs to bf16 (8 bits of mantissa) changes the outputs by about 1e-2
//! relative: an opt-in for segmentation, whose argmax rarely moves (tests and `bench_vit`
//! measure the agreement), and for training only where asked ([`crate::Vit::set_bf16_training`]:
//! the operands of both the forward's and the gradients' products are packed per call); never
//! for the reference tests.
//!
//! The tile instructions are issued with `asm!` (stable Rust has no AMX intrinsics); the CPU is
//! checked with CPUID and Linux is asked for the tile state (`arch_prctl`) once, so
//! [`available`] is false on other CPUs and systems and the callers keep the f32 products.
// The tile loads and stores and the permission request are `asm!`: each block says what it
// touches. The AVX-512 kernel reads through raw pointers within the same extents.
#![allow(unsafe_code)]

use rayon::prelude::*;

/// Rows and 32-bit columns of every tile used here (the largest tile: 16 rows of 64 bytes).
const TILE_ROWS: usize = 16;
/// bf16 values in a tile row (64 bytes).
const TILE_K: usize = 32;
/// Output rows (and columns) of one kernel call: 2×2 accumulator tiles.
const BLOCK: usize = 32;
/// Rows of `a` the AVX-512 kernel takes per block of the weight: 128 rows at depth 1536 are
/// 384 KiB of bf16, inside a core's L2.
const PANEL_ROWS: usize = 128;

/// Which bf16 product kernel this CPU runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    /// AMX tiles (`tdpbf16ps`), the tile state granted by the OS.
    Amx,
    /// AVX-512 BF16 dot products (`vdpbf16ps`).
    Avx512Bf16,
}

/// The kernel for this CPU (checked once): AMX where the CPU has it and the OS grants the
/// tile state, else AVX-512 BF16 (with AVX-512F and BW for the conversions), else none.
fn kernel() -> Option<Kernel> {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        use std::sync::OnceLock;
        static K: OnceLock<Option<Kernel>> = OnceLock::new();
        *K.get_or_init(|| {
            // CPUID leaf 7 (structured extended features) sub-leaf 0: EDX bit 22 AMX-BF16,
            // bit 24 AMX-TILE.
            let r = core::arch::x86_64::__cpuid_count(7, 0);
            let amx = r.edx & (1 << 22) != 0 && r.edx & (1 << 24) != 0;
            if amx && request_tile_permission() {
                return Some(Kernel::Amx);
            }
            (std::arch::is_x86_feature_detected!("avx512bf16")
                && std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512bw"))
            .then_some(Kernel::Avx512Bf16)
        })
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    {
        None
    }
}

/// Whether this CPU runs bf16 products here: AMX-BF16 with the tile state granted, or
/// AVX-512 BF16 (checked once).
pub(crate) fn available() -> bool {
    kernel().is_some()
}

/// The name of the bf16 kernel this CPU runs (`"amx"` or `"avx512_bf16"`), `None` without
/// one: what benchmarks report beside their bf16 figures.
pub(crate) fn kernel_name() -> Option<&'static str> {
    kernel().map(|k| match k {
        Kernel::Amx => "amx",
        Kernel::Avx512Bf16 => "avx512_bf16",
    })
}

/// Asks Linux for the AMX tile data state (`ARCH_REQ_XCOMP_PERM`, `XFEATURE_XTILEDATA`); a
/// kernel without it refuses, and the tiles are then not used.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_permission() -> bool {
    const SYS_ARCH_PRCTL: usize = 158;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let ret: isize;
    // SAFETY: the `arch_prctl` system call with a request that only changes this process's
    // permitted extended state; it reads and writes no memory of ours. `syscall` clobbers rcx
    // and r11, declared.
    unsafe {
        core::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

/// A linear layer's weight `wᵀ[k × n]` rounded to bf16 and packed into B tiles: for each
/// 16-column block and 32-deep step, 16 rows of 16 `(w[2r], w[2r+1])` pairs.
#[derive(Debug, Clone)]
pub(crate) struct PackedBf16 {
    k: usize,
    n: usize,
    /// `k` rounded up to a multiple of 32.
    kp: usize,
    /// `n` rounded up to a multiple of 32 (two B tiles per block).
    np: usize,
    data: Vec<u16>,
}

/// Round-to-nearest-even f32 → bf16 (NaN stays NaN). Branch-free (a select), so the
/// conversion loops vectorise.
#[inline(always)]
fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) >> 16;
    let nan = (b >> 16) | 0x40;
    (if b & 0x7FFF_FFFF > 0x7F80_0000 {
        nan
    } else {
        rounded
    }) as u16
}

/// Rounds 16 f32 lanes to bf16 as [`bf16`] does, each result in its lane's low 16 bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn bf16_lanes(v: core::arch::x86_64::__m512) -> core::arch::x86_64::__m512i {
    use core::arch::x86_64::*;
    let b = _mm512_castps_si512(v);
    let high = _mm512_srli_epi32::<16>(b);
    let lsb = _mm512_and_si512(high, _mm512_set1_epi32(1));
    let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(
        _mm512_add_epi32(b, _mm512_set1_epi32(0x7FFF)),
        lsb,
    ));
    let nan = _mm512_or_si512(high, _mm512_set1_epi32(0x40));
    let is_nan = _mm512_cmpgt_epu32_mask(
        _mm512_and_si512(b, _mm512_set1_epi32(0x7FFF_FFFF)),
        _mm512_set1_epi32(0x7F80_0000),
    );
    _mm512_mask_blend_epi32(is_nan, rounded, nan)
}

/// Tile rows `0..pairs` of the whole 16-column tile with `w[i][j]` for `i` from `i0`, `j`
/// from `j0`, at `w[i · rs + j · cs]` (`rs == 1` or `cs == 1`): row `p` is the 16 columns'
/// `(w[i0 + 2p][j], w[i0 + 2p + 1][j])`, rounded as [`bf16`].
///
/// # Safety
/// AVX-512F and BW; `t` is a tile (`16 · 32` values); `rs == 1` or `cs == 1`; every
/// `(i0 + d) · rs + (j0 + j) · cs` for `d < 2 · pairs`, `j < 16` is inside `w`, whose length
/// fits in an `i32`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pack_tile_pairs(
    t: &mut [u16],
    w: &[f32],
    (i0, j0): (usize, usize),
    rs: usize,
    cs: usize,
    pairs: usize,
) {
    use core::arch::x86_64::*;
    debug_assert!(t.len() >= TILE_ROWS * TILE_K && pairs <= TILE_ROWS);
    // SAFETY: the reads are the values the contract makes valid; the stores are tile row
    // `p < 16` (64 bytes at `32 p`), inside `t`.
    unsafe {
        let base = w.as_ptr();
        let out = t.as_mut_ptr();
        if cs == 1 {
            // The two rows' 16 columns are contiguous: the first row's values in the low
            // halves of the 32-bit lanes, the second's in the high.
            for p in 0..pairs {
                let r0 = base.add((i0 + 2 * p) * rs + j0);
                let lo = bf16_lanes(_mm512_loadu_ps(r0));
                let hi = bf16_lanes(_mm512_loadu_ps(r0.add(rs)));
                let row = _mm512_or_si512(lo, _mm512_slli_epi32::<16>(hi));
                _mm512_storeu_si512(out.add(p * TILE_K).cast(), row);
            }
        } else {
            // Each column's pair of depths is contiguous: gathered as one 64-bit value per
            // column, eight columns per gather, then narrowed to bf16 in place.
            let cols = |j: i32| {
                _mm256_mullo_epi32(
                    _mm256_add_epi32(
                        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                        _mm256_set1_epi32(j),
                    ),
                    _mm256_set1_epi32(cs as i32),
                )
            };
            let (c0, c1) = (cols(j0 as i32), cols(j0 as i32 + 8));
            for p in 0..pairs {
                let at = _mm256_set1_epi32((i0 + 2 * p) as i32);
                let g0 = _mm512_i32gather_epi64::<4>(_mm256_add_epi32(c0, at), base.cast());
                let g1 = _mm512_i32gather_epi64::<4>(_mm256_add_epi32(c1, at), base.cast());
                let v0 = _mm512_cvtepi32_epi16(bf16_lanes(_mm512_castsi512_ps(g0)));
                let v1 = _mm512_cvtepi32_epi16(bf16_lanes(_mm512_castsi512_ps(g1)));
                let row = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(v0), v1);
                _mm512_storeu_si512(out.add(p * TILE_K).cast(), row);
            }
        }
    }
}

impl PackedBf16 {
    /// Packs `w` given as `w[i][j]` at `w[i · rs + j · cs]` for `i < k` (input), `j < n`
    /// (output): PyTorch's `[out × in]` is `rs = 1, cs = in`; a transpose `[in × out]` is
    /// `rs = out, cs = 1`. `None` if `w` is too short.
    pub(crate) fn pack(w: &[f32], k: usize, n: usize, rs: usize, cs: usize) -> Option<Self> {
        Self::pack_into(w, k, n, rs, cs, Vec::new())
    }

    /// [`Self::pack`] into `data`'s allocation, whatever it holds: every value of a whole tile
    /// is written, and partial tiles are zeroed first (the attention packs K and V per head
    /// into reused buffers, [`crate::scratch`]). [`Self::into_data`] gives it back.
    pub(crate) fn pack_into(
        w: &[f32],
        k: usize,
        n: usize,
        rs: usize,
        cs: usize,
        mut data: Vec<u16>,
    ) -> Option<Self> {
        if k == 0 || n == 0 || w.len() <= (k - 1) * rs + (n - 1) * cs {
            return None;
        }
        let kp = k.div_ceil(TILE_K) * TILE_K;
        let np = n.div_ceil(BLOCK) * BLOCK;
        let tile = TILE_ROWS * TILE_K;
        if data.len() >= kp * np {
            data.truncate(kp * np);
        } else {
            data.clear();
            data.resize(kp * np, 0);
        }
        // Whether the whole pairs of whole 16-column tiles go through `pack_tile_pairs`: with
        // AVX-512 (every bf16 CPU here has it) and one of the two layouts with a contiguous
        // axis (the attention packs K and V per head, per call).
        #[cfg(target_arch = "x86_64")]
        let wide = available() && (rs == 1 || cs == 1) && i32::try_from(w.len()).is_ok();
        for nb in 0..np / TILE_ROWS {
            let cols = TILE_ROWS.min(n.saturating_sub(nb * TILE_ROWS));
            for kb in 0..kp / TILE_K {
                let t = &mut data[(nb * (kp / TILE_K) + kb) * tile..][..tile];
                let depth = TILE_K.min(k.saturating_sub(kb * TILE_K));
                let (i0, j0) = (kb * TILE_K, nb * TILE_ROWS);
                if cols < TILE_ROWS || depth < TILE_K {
                    t.fill(0);
                }
                #[cfg(target_arch = "x86_64")]
                let from = if wide && cols == TILE_ROWS {
                    let from = depth / 2 * 2;
                    // SAFETY: AVX-512F and BW (checked by `available`); rows i0..i0 + from
                    // and columns j0..j0 + 16 exist (i < k, j < n), so every value read
                    // lies at most at `(k - 1)·rs + (n - 1)·cs`, inside `w` (checked above),
                    // whose length fits the gathers' 32-bit indices.
                    unsafe { pack_tile_pairs(t, w, (i0, j0), rs, cs, from / 2) };
                    from
                } else {
                    0
                };
                #[cfg(not(target_arch = "x86_64"))]
                let from = 0;
                // Column by column, so a column's inputs are read in order (contiguous for
                // PyTorch's layout and for the attention's K); the tile is 1 KiB.
                for j in 0..cols {
                    let col = j0 + j;
                    for d in from..depth {
                        let i = i0 + d;
                        t[(d / 2) * TILE_K + 2 * j + d % 2] = bf16(w[i * rs + col * cs]);
                    }
                }
            }
        }
        Some(Self { k, n, kp, np, data })
    }

    /// How many values a packed `k × n` weight holds (its tiles' padding included).
    pub(crate) fn packed_len(k: usize, n: usize) -> usize {
        k.div_ceil(TILE_K) * TILE_K * n.div_ceil(BLOCK) * BLOCK
    }

    /// The packed values' buffer, for reuse ([`Self::pack_into`]).
    pub(crate) fn into_data(self) -> Vec<u16> {
        self.data
    }

    /// Input width.
    pub(crate) fn k(&self) -> usize {
        self.k
    }

    /// Output width.
    pub(crate) fn n(&self) -> usize {
        self.n
    }

    /// Input width rounded up to whole tiles: the row stride of an operand for [`matmul`].
    pub(crate) fn kp(&self) -> usize {
        self.kp
    }

    /// The B tile of 16-column block `nb` at 32-deep step `kb`.
    fn tile(&self, nb: usize, kb: usize) -> &[u16] {
        let tile = TILE_ROWS * TILE_K;
        &self.data[(nb * (self.kp / TILE_K) + kb) * tile..][..tile]
    }
}

/// The 64-byte tile configuration: palette 1, tiles 0–7 all 16 rows × 64 bytes.
#[repr(C, align(64))]
struct TileConfig([u8; 64]);

impl TileConfig {
    fn new() -> Self {
        let mut c = [0u8; 64];
        c[0] = 1;
        for t in 0..8 {
            c[16 + 2 * t..18 + 2 * t].copy_from_slice(&64u16.to_le_bytes());
            c[48 + t] = TILE_ROWS as u8;
        }
        Self(c)
    }
}

/// `C[32 × 32] (+)= a · B` for one 32-column block `nb` of `w`: row `r` of `a` is the `kp`
/// bf16 values from `a[r · a_rs]` on (rows may overlap); `C` is 32 rows of 32 f32 at `c`,
/// `c_rs` values apart, read first when `acc` (else overwritten).
///
/// # Safety
/// [`available`] is true and the tile configuration of [`TileConfig::new`] is loaded on
/// this thread; `a.len() ≥ 31 · a_rs + kp` where `kp` is `w`'s padded depth, `nb < np / 32`;
/// `c` is valid for reads and writes of 32 rows of 32 f32 `c_rs ≥ 32` values apart, and
/// overlaps neither `a` nor `w`.
#[cfg(target_arch = "x86_64")]
unsafe fn block_32x32(
    a: &[u16],
    a_rs: usize,
    w: &PackedBf16,
    nb: usize,
    c: *mut f32,
    c_rs: usize,
    acc: bool,
) {
    let kp = w.kp;
    debug_assert!(a.len() >= (BLOCK - 1) * a_rs + kp && c_rs >= BLOCK);
    let a_stride = a_rs * 2;
    let c_stride = c_rs * 4;
    // SAFETY: every tile load reads 16 rows of 64 bytes at its stride: from `a`, rows 0–15
    // or 16–31 from column `kb · 32` (the last byte read is below `31 · a_rs + kp` values,
    // inside `a` by the contract); from a packed tile of `w` (512 values, rows of 64 bytes,
    // `2·nb + 1 < np / 16`); the accumulator loads and stores touch 16 rows of 64 bytes of
    // `C` each (the 16-column halves at 0 and 16 values, rows 0–15 and 16–31), inside the
    // 32 × 32 block the contract makes valid. The caller configured the tiles.
    unsafe {
        let (c00, c01) = (c, c.add(TILE_ROWS));
        let (c10, c11) = (c.add(TILE_ROWS * c_rs), c.add(TILE_ROWS * c_rs + TILE_ROWS));
        if acc {
            core::arch::asm!(
                "tileloadd tmm0, [{c00} + {sc}*1]",
                "tileloadd tmm1, [{c01} + {sc}*1]",
                "tileloadd tmm2, [{c10} + {sc}*1]",
                "tileloadd tmm3, [{c11} + {sc}*1]",
                c00 = in(reg) c00,
                c01 = in(reg) c01,
                c10 = in(reg) c10,
                c11 = in(reg) c11,
                sc = in(reg) c_stride,
                options(nostack, readonly)
            );
        } else {
            core::arch::asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            );
        }
        for kb in 0..kp / TILE_K {
            let a0 = a.as_ptr().add(kb * TILE_K);
            let a1 = a.as_ptr().add(TILE_ROWS * a_rs + kb * TILE_K);
            let b0 = w.tile(2 * nb, kb).as_ptr();
            let b1 = w.tile(2 * nb + 1, kb).as_ptr();
            core::arch::asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm6, [{b0} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tileloadd tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a0,
                a1 = in(reg) a1,
                b0 = in(reg) b0,
                b1 = in(reg) b1,
                sa = in(reg) a_stride,
                sb = in(reg) 64usize,
                options(nostack, readonly)
            );
        }
        core::arch::asm!(
            "tilestored [{c00} + {sc}*1], tmm0",
            "tilestored [{c01} + {sc}*1], tmm1",
            "tilestored [{c10} + {sc}*1], tmm2",
            "tilestored [{c11} + {sc}*1], tmm3",
            c00 = in(reg) c00,
            c01 = in(reg) c01,
            c10 = in(reg) c10,
            c11 = in(reg) c11,
            sc = in(reg) c_stride,
            options(nostack)
        );
    }
}

/// `C[nr × nc] = start + Σ_t a[off_t..] · B_t` for one 32-column block `nb` of each term's
/// weight (1–3 terms, [`matmul_terms`]) with AVX-512 BF16 dot products (no tiles): up to 8
/// rows × 32 columns at a time in 16 accumulators, every term into the same ones; per pair of
/// depths, each row's two bf16 values broadcast as one 32-bit lane and one `vdpbf16ps` per
/// 16-column half (a B tile row: 16 columns of pairs). Unlike the tiles it computes only
/// the rows and 16-column halves that exist (a last group of fewer than 8 rows is its own
/// kernel: a 65-token image is 65 rows, not 72), to the weight's depth `k` (rounded up to a
/// pair) rather than the padded one, and writes `C` in place with masked stores.
///
/// # Safety
/// The CPU has AVX-512F and AVX-512 BF16; `nr ≥ 1`, `1 ≤ nc ≤ 32`, 1–3 terms whose weights
/// share `np`, `nb < np / 32`; `a.len() ≥ off + (nr - 1) · a_rs + kp` for every term; a bias
/// has at least `nb · 32 + nc` values; `c` is valid for reads and writes of `nr` rows of `nc`
/// f32 `c_rs` values apart and overlaps neither `a` nor the weights.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn block_avx512(
    a: &[u16],
    a_rs: usize,
    terms: &[(usize, &PackedBf16)],
    nb: usize,
    c: *mut f32,
    c_rs: usize,
    start: Start<'_>,
    (nr, nc): (usize, usize),
) {
    const R: usize = 8;
    debug_assert!(
        nr >= 1
            && (1..=MAX_TERMS).contains(&terms.len())
            && terms
                .iter()
                .all(|(off, w)| a.len() >= off + (nr - 1) * a_rs + w.kp)
    );
    let mut t = [Term {
        a_off: 0,
        b: [core::ptr::null(); 2],
        pairs: 0,
    }; MAX_TERMS];
    for (slot, &(a_off, w)) in t.iter_mut().zip(terms) {
        // Column block nb's two B tile columns, each `kp / 2` rows of 32 values (its tiles
        // for consecutive 32-deep steps are adjacent in `data`).
        let col = (w.kp / TILE_K) * TILE_ROWS * TILE_K;
        *slot = Term {
            a_off,
            // SAFETY: `2·nb + 1 < np / 16` (contract), so both columns of `kp / 2 · 32`
            // values lie inside `data` (`kp · np` values).
            b: unsafe {
                [
                    w.data.as_ptr().add(2 * nb * col),
                    w.data.as_ptr().add((2 * nb + 1) * col),
                ]
            },
            // Pairs past the weight's depth meet zero weights (as in the tiles' padding).
            pairs: w.k.div_ceil(2),
        };
    }
    let g = RowGroup {
        a_rs,
        terms: t,
        n_terms: terms.len(),
        c_rs,
        start: match start {
            Start::Overwrite => Epilogue::Overwrite,
            Start::Accumulate => Epilogue::Accumulate,
            // SAFETY: the bias has `n ≥ nb · 32 + nc` values (checked by `matmul_terms`).
            Start::Bias(b) => Epilogue::Bias(unsafe { b.as_ptr().add(nb * BLOCK) }),
        },
        nc,
    };
    for r0 in (0..nr).step_by(R) {
        // SAFETY: rows r0.. of `a` start at `r0 · a_rs`, inside `a` (r0 < nr); the group's
        // rows (< nr - r0) and `pairs ≤ kp / 2` of each term stay inside `a` by the
        // contract; `c` at row r0 keeps the contract's extent for the group's rows.
        unsafe {
            let ap = a.as_ptr().add(r0 * a_rs);
            let cp = c.add(r0 * c_rs);
            match nr - r0 {
                1 => g.run::<1, 4>(ap, cp),
                2 => g.run::<2, 4>(ap, cp),
                3 => g.run::<3, 2>(ap, cp),
                4 => g.run::<4, 2>(ap, cp),
                5 => g.run::<5, 1>(ap, cp),
                6 => g.run::<6, 1>(ap, cp),
                7 => g.run::<7, 1>(ap, cp),
                _ => g.run::<R, 1>(ap, cp),
            }
        }
    }
}

/// Products summed into one output by one kernel call (the decoder's three kernel rows).
const MAX_TERMS: usize = 3;

/// One product of a block: its rows start `a_off` values into the operand.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Term {
    a_off: usize,
    /// The block's two B tile columns (16 output columns each).
    b: [*const u16; 2],
    pairs: usize,
}

/// What the sums start from: nothing, the output's values, or the bias of each column.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Start<'a> {
    /// The output is overwritten.
    Overwrite,
    /// The sums are added onto the output.
    Accumulate,
    /// The output is `bias[col] + sums` (`bias` has one value per output column).
    Bias(&'a [f32]),
}

/// [`Start`] for one column block, the bias at the block's first column.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum Epilogue {
    Overwrite,
    Accumulate,
    Bias(*const f32),
}

/// One 32-column block's operands for [`block_avx512`]'s row groups.
#[cfg(target_arch = "x86_64")]
struct RowGroup {
    a_rs: usize,
    terms: [Term; MAX_TERMS],
    n_terms: usize,
    c_rs: usize,
    start: Epilogue,
    /// Output columns that exist (1..=32): the second half is skipped at 16 or fewer.
    nc: usize,
}

#[cfg(target_arch = "x86_64")]
impl RowGroup {
    /// `C[N × nc] (+)= A[N rows from a] · B` in `2N · CH` accumulators: `CH` chains over the
    /// pairs (pair `p` into chain `p % CH`, summed at the end), so that few rows still have
    /// enough independent dot products in flight to hide `vdpbf16ps`'s latency.
    ///
    /// # Safety
    /// As [`block_avx512`] for `N` rows from `a` (`a_rs` apart; for each term, `pairs` pairs
    /// from `a_off` readable) and `c` (`c_rs` apart); a bias pointer has the block's `nc`
    /// values.
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn run<const N: usize, const CH: usize>(&self, a: *const u16, c: *mut f32) {
        use core::arch::x86_64::*;
        let lanes = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as __mmask16 };
        let (m0, m1) = (lanes(self.nc), lanes(self.nc.saturating_sub(TILE_ROWS)));
        let mut s0 = [[_mm512_setzero_ps(); CH]; N];
        let mut s1 = [[_mm512_setzero_ps(); CH]; N];
        let two = self.nc > TILE_ROWS;
        // SAFETY: every A read is the pair at `a_off + r · a_rs + 2p` for r < N, p < pairs
        // of a term, and every B read the 32 values at `p · 32` of a column, inside their
        // extents by the contract; C and the bias are read and written only at rows < N and,
        // through the masks, columns < nc.
        unsafe {
            // One pair into chain `ch` of every row (both halves when `TWO`).
            #[inline(always)]
            unsafe fn step<const N: usize, const CH: usize, const TWO: bool>(
                a: *const u16,
                a_rs: usize,
                b: [*const u16; 2],
                p: usize,
                ch: usize,
                s0: &mut [[__m512; CH]; N],
                s1: &mut [[__m512; CH]; N],
            ) {
                // SAFETY: as the caller's block.
                unsafe {
                    let v0: __m512bh =
                        core::mem::transmute(_mm512_loadu_si512(b[0].add(p * 32).cast()));
                    // One half only: the second register is never used.
                    let v1 = if TWO {
                        core::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(
                            b[1].add(p * 32).cast(),
                        ))
                    } else {
                        v0
                    };
                    for r in 0..N {
                        let pair = a.add(r * a_rs + 2 * p).cast::<i32>().read_unaligned();
                        let x: __m512bh = core::mem::transmute(_mm512_set1_epi32(pair));
                        s0[r][ch] = _mm512_dpbf16_ps(s0[r][ch], x, v0);
                        if TWO {
                            s1[r][ch] = _mm512_dpbf16_ps(s1[r][ch], x, v1);
                        }
                    }
                }
            }
            // Every pair of one term: whole rounds of `CH` chains, then the rest from chain 0.
            #[inline(always)]
            unsafe fn term<const N: usize, const CH: usize, const TWO: bool>(
                a: *const u16,
                a_rs: usize,
                b: [*const u16; 2],
                pairs: usize,
                s0: &mut [[__m512; CH]; N],
                s1: &mut [[__m512; CH]; N],
            ) {
                let whole = pairs / CH * CH;
                // SAFETY: as the caller's block.
                unsafe {
                    for p0 in (0..whole).step_by(CH) {
                        for ch in 0..CH {
                            step::<N, CH, TWO>(a, a_rs, b, p0 + ch, ch, s0, s1);
                        }
                    }
                    for p in whole..pairs {
                        step::<N, CH, TWO>(a, a_rs, b, p, p - whole, s0, s1);
                    }
                }
            }
            for t in &self.terms[..self.n_terms] {
                let (a, b, pairs) = (a.add(t.a_off), t.b, t.pairs);
                if two {
                    term::<N, CH, true>(a, self.a_rs, b, pairs, &mut s0, &mut s1);
                } else {
                    term::<N, CH, false>(a, self.a_rs, b, pairs, &mut s0, &mut s1);
                }
            }
            for r in 0..N {
                for ch in 1..CH {
                    s0[r][0] = _mm512_add_ps(s0[r][0], s0[r][ch]);
                    s1[r][0] = _mm512_add_ps(s1[r][0], s1[r][ch]);
                }
            }
            // The second half's pointers may lie past the output or the bias when `nc ≤ 16`:
            // formed with `wrapping_add`, only ever used under an all-zero mask then.
            let bias = match self.start {
                Epilogue::Bias(b) => Some((
                    _mm512_maskz_loadu_ps(m0, b),
                    _mm512_maskz_loadu_ps(m1, b.wrapping_add(TILE_ROWS)),
                )),
                _ => None,
            };
            for r in 0..N {
                let cr = c.add(r * self.c_rs);
                let (mut y0, mut y1) = (s0[r][0], s1[r][0]);
                if let Epilogue::Accumulate = self.start {
                    y0 = _mm512_add_ps(y0, _mm512_maskz_loadu_ps(m0, cr));
                    y1 = _mm512_add_ps(y1, _mm512_maskz_loadu_ps(m1, cr.wrapping_add(TILE_ROWS)));
                }
                if let Some((b0, b1)) = bias {
                    y0 = _mm512_add_ps(b0, y0);
                    y1 = _mm512_add_ps(b1, y1);
                }
                _mm512_mask_storeu_ps(cr, m0, y0);
                _mm512_mask_storeu_ps(cr.wrapping_add(TILE_ROWS), m1, y1);
            }
        }
    }
}

/// Rounds `src` to bf16 into `dst` (the shorter length).
pub(crate) fn to_bf16(dst: &mut [u16], src: &[f32]) {
    #[inline(always)]
    fn generic(dst: &mut [u16], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d = bf16(*s);
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw")]
        fn wide(dst: &mut [u16], src: &[f32]) {
            generic(dst, src)
        }
        if available() {
            // SAFETY: AMX-BF16 CPUs (Sapphire Rapids on) have AVX-512F and AVX-512BW, and
            // `kernel` checked both for the AVX-512 BF16 one.
            unsafe { wide(dst, src) };
            return;
        }
    }
    generic(dst, src)
}

/// `dst[j · dst_rs + r] = bf16(src[r · cols + j])` for `r < rows`, `j < cols`, and zero
/// from `rows` to `dst_rs` in each of the `cols` rows of `dst`: `src[rows × cols]` transposed
/// into the padded operand rows [`matmul`] reads (a weight gradient's `gᵀ`). Blocks of 16 × 16
/// so that both sides are read and written in runs of cache lines.
pub(crate) fn to_bf16_transposed(
    dst: &mut [u16],
    dst_rs: usize,
    src: &[f32],
    rows: usize,
    cols: usize,
) -> Result<(), String> {
    if dst_rs < rows || src.len() < rows * cols || dst.len() < cols * dst_rs {
        return Err(format!(
            "bf16 transpose: {} values for {cols} rows of {dst_rs} from {} for {rows} × {cols}",
            dst.len(),
            src.len()
        ));
    }
    const T: usize = 16;
    let band = |(jb, out): (usize, &mut [u16])| {
        let j0 = jb * T;
        let nj = T.min(cols - j0);
        for r0 in (0..rows).step_by(T) {
            let nr = T.min(rows - r0);
            for j in 0..nj {
                let d = &mut out[j * dst_rs + r0..][..nr];
                for (i, d) in d.iter_mut().enumerate() {
                    *d = bf16(src[(r0 + i) * cols + j0 + j]);
                }
            }
        }
        for j in 0..nj {
            out[j * dst_rs + rows..(j + 1) * dst_rs].fill(0);
        }
    };
    let dst = &mut dst[..cols * dst_rs];
    if rayon::current_num_threads() < 2 {
        dst.chunks_mut(T * dst_rs).enumerate().for_each(band);
    } else {
        dst.par_chunks_mut(T * dst_rs).enumerate().for_each(band);
    }
    Ok(())
}

/// How long an `a` operand of `rows` rows `a_rs` apart must be for [`matmul`]: the last
/// 32-row block is read whole (rows past `rows` are computed and dropped).
pub(crate) fn operand_len(rows: usize, a_rs: usize, w: &PackedBf16) -> usize {
    (rows.div_ceil(BLOCK).max(1) * BLOCK - 1) * a_rs + w.kp
}

/// `dst[rows × n] (+)= A · W` (adding onto `dst` when `acc`, else overwriting), row `r` of
/// `A` being the padded-depth (`k` rounded up to 32) bf16 values from `a[r · a_rs]` on (rows
/// may overlap); values past `w`'s depth `k` meet zero weights. Row blocks of 32 are spread
/// over `threads` rayon tasks.
///
/// # Errors
/// As [`matmul_terms`].
pub(crate) fn matmul(
    dst: &mut [f32],
    a: &[u16],
    a_rs: usize,
    w: &PackedBf16,
    acc: bool,
    threads: usize,
) -> Result<(), String> {
    let start = if acc {
        Start::Accumulate
    } else {
        Start::Overwrite
    };
    matmul_terms(dst, a, a_rs, &[(0, w)], start, threads)
}

/// `dst[rows × n] = start + Σ_t A_t · W_t` for up to three products over one operand: term
/// `(off, w)` reads row `r` from `a[off + r · a_rs]` on (the decoder's three kernel rows are
/// the same padded copy at three offsets), all weights with the same `n`. On AVX-512 BF16 the
/// terms sum in the kernel's registers and each output is stored once, with the bias added
/// there; on AMX the terms run one after the other onto the output.
///
/// # Errors
/// A message naming the mismatch when the extents disagree (an operand too short, weights of
/// different widths, a short bias, no term or more than three), or when no bf16 kernel is
/// [`available`] (the callers check first).
pub(crate) fn matmul_terms(
    dst: &mut [f32],
    a: &[u16],
    a_rs: usize,
    terms: &[(usize, &PackedBf16)],
    start: Start<'_>,
    threads: usize,
) -> Result<(), String> {
    let Some(kernel) = kernel() else {
        return Err("no bf16 products on this CPU (neither AMX-BF16 nor AVX-512 BF16)".into());
    };
    let Some(&(_, first)) = terms.first() else {
        return Err("bf16 product: no term".into());
    };
    if terms.len() > MAX_TERMS {
        return Err(format!(
            "bf16 product: {} terms, at most {MAX_TERMS}",
            terms.len()
        ));
    }
    let n = first.n;
    let rows = dst.len() / n;
    if dst.len() != rows * n {
        return Err(format!(
            "bf16 product: output of {} values for a {}×{n} weight",
            dst.len(),
            first.k
        ));
    }
    for &(off, w) in terms {
        if w.n != n || (rows > 0 && a.len() < off + operand_len(rows, a_rs, w)) {
            return Err(format!(
                "bf16 product: operand of {} values for {rows} rows {a_rs} apart from {off}, \
                 output {} for a {}×{} weight",
                a.len(),
                dst.len(),
                w.k,
                w.n
            ));
        }
    }
    if let Start::Bias(b) = start {
        if b.len() < n {
            return Err(format!(
                "bf16 product: bias of {} values for {n} outputs",
                b.len()
            ));
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        let blocks = rows.div_ceil(BLOCK);
        let per_task = blocks.div_ceil(threads.max(1)).max(1);
        let amx = kernel == Kernel::Amx;
        let task = |(task, out): (usize, &mut [f32])| {
            let row0 = task * per_task * BLOCK;
            let task_rows = out.len() / n;
            if !amx {
                // Column blocks outer, over panels of rows: a block of the weight (32 columns,
                // 24 KiB at depth 384) is read from memory once per panel and stays in cache
                // for the panel's rows. A ViT's weights (44 MB for ViT-S/14 in bf16) do not fit
                // in the last-level cache, and 32-row blocks outer read each one again for
                // every 32 rows.
                for r0 in (0..task_rows).step_by(PANEL_ROWS) {
                    let nr = PANEL_ROWS.min(task_rows - r0);
                    let ab = &a[(row0 + r0) * a_rs..];
                    for nb in 0..first.np / BLOCK {
                        let nc = BLOCK.min(n - nb * BLOCK);
                        let d = out[r0 * n + nb * BLOCK..].as_mut_ptr();
                        // SAFETY: `kernel` found AVX-512F and AVX-512 BF16; for every term
                        // `ab` holds `off + (nr - 1) · a_rs + kp` values (`a.len() ≥ off +
                        // operand_len`, checked above, and these rows are below `rows`);
                        // `nb < np / 32` (the same `np` for every term: the same `n`); at
                        // most three terms; the bias has `n` values (checked above); the
                        // `nr × nc` block of `out` at row `r0`, column `nb · 32`, rows `n`
                        // apart, is inside `out` and borrowed exclusively.
                        unsafe { block_avx512(ab, a_rs, terms, nb, d, n, start, (nr, nc)) };
                    }
                }
                return;
            }
            let cfg = TileConfig::new();
            // SAFETY: loads a valid palette-1 configuration (`TileConfig::new`) from a
            // 64-byte aligned buffer; AMX is available (checked above).
            unsafe {
                core::arch::asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly))
            };
            // The tiles' scratch block for partial blocks.
            let mut c = vec![0f32; BLOCK * BLOCK];
            if let Start::Bias(b) = start {
                for row in out.chunks_exact_mut(n) {
                    row.copy_from_slice(&b[..n]);
                }
            }
            // Each term in turn: the first as `start` says, the others onto the output.
            for (ti, &(off, w)) in terms.iter().enumerate() {
                let acc = ti > 0 || !matches!(start, Start::Overwrite);
                for rb in (0..task_rows).step_by(BLOCK) {
                    let nr = BLOCK.min(task_rows - rb);
                    let ab = &a[off + (row0 + rb) * a_rs..];
                    for nb in 0..w.np / BLOCK {
                        let nc = BLOCK.min(n - nb * BLOCK);
                        let d = out[rb * n + nb * BLOCK..].as_mut_ptr();
                        if nr == BLOCK && nc == BLOCK {
                            // SAFETY: the configuration above is loaded on this thread; `ab`
                            // holds `31 · a_rs + kp` values (`a.len() ≥ off + operand_len`,
                            // checked above, and this block starts at a multiple of 32 rows
                            // below `rows`); `nb < np / 32`; the 32 × 32 block of `out` at
                            // row `rb`, column `nb · 32`, rows `n ≥ 32` apart, is inside `out`
                            // (32 whole rows and columns remain) and borrowed exclusively.
                            unsafe { block_32x32(ab, a_rs, w, nb, d, n, acc) };
                            continue;
                        }
                        // SAFETY: as above, into the 32 × 32 scratch `c` (rows 32 apart).
                        unsafe { block_32x32(ab, a_rs, w, nb, c.as_mut_ptr(), BLOCK, false) };
                        for r in 0..nr {
                            let d = &mut out[(rb + r) * n + nb * BLOCK..][..nc];
                            let s = &c[r * BLOCK..][..nc];
                            if acc {
                                for (d, s) in d.iter_mut().zip(s) {
                                    *d += *s;
                                }
                            } else {
                                d.copy_from_slice(s);
                            }
                        }
                    }
                }
            }
            // SAFETY: releases this thread's tile state (no operands).
            unsafe { core::arch::asm!("tilerelease", options(nostack, nomem)) };
        };
        let chunk = per_task * BLOCK * n;
        if threads <= 1 {
            dst.chunks_mut(chunk).enumerate().for_each(task);
        } else {
            dst.par_chunks_mut(chunk).enumerate().for_each(task);
        }
    }
    Ok(())
}

/// `dst[rows × n] (+)= x[rows × k] · W` with `x` in f32 (rounded to bf16 here), as
/// [`matmul`].
///
/// # Errors
/// As [`matmul`].
pub(crate) fn linear(
    dst: &mut [f32],
    x: &[f32],
    w: &PackedBf16,
    start: Start<'_>,
    threads: usize,
) -> Result<(), String> {
    let k = w.k;
    let rows = x.len() / k;
    if x.len() != rows * k {
        return Err(format!(
            "bf16 linear: input of {} values for depth {k}",
            x.len()
        ));
    }
    let kp = w.kp;
    // Rows past `rows` (in the last block of 32) feed only outputs that are dropped.
    let mut a = crate::scratch::Scratch::<u16>::stale(operand_len(rows, kp, w));
    for (ar, xr) in a.chunks_mut(kp).zip(x.chunks_exact(k)) {
        to_bf16(ar, xr);
        ar[k..].fill(0);
    }
    matmul_terms(dst, &a, kp, &[(0, w)], start, threads)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], w: &[f32], k: usize, n: usize) -> Vec<f32> {
        let rows = x.len() / k;
        let mut y = vec![0f32; rows * n];
        for r in 0..rows {
            for j in 0..n {
                let mut s = 0f64;
                for i in 0..k {
                    s += f64::from(x[r * k + i]) * f64::from(w[j * k + i]);
                }
                y[r * n + j] = s as f32;
            }
        }
        y
    }

    #[test]
    fn bf16_rounds_to_nearest_even() {
        assert_eq!(bf16(1.0), 0x3F80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1).
        assert_eq!(bf16(f32::from_bits(0x3F80_8000)), 0x3F80);
        assert_eq!(bf16(f32::from_bits(0x3F81_8000)), 0x3F82);
        assert_eq!(bf16(f32::from_bits(0x3F80_8001)), 0x3F81);
        assert!(f32::from_bits(u32::from(bf16(f32::NAN)) << 16).is_nan());
    }

    #[test]
    fn bf16_linear_matches_f64_products_to_bf16_precision() {
        if !available() {
            eprintln!("no bf16 kernel here (AMX-BF16 or AVX-512 BF16): not exercised");
            return;
        }
        // Odd sizes: rows, k and n not multiples of the tiles (an odd depth, a last column
        // block of one 16-column half, of both halves partly); PyTorch layout.
        for (rows, k, n, threads) in [
            (65, 384, 1152, 1),
            (130, 384, 384, 2),
            (7, 40, 19, 3),
            (9, 33, 13, 1),
            (65, 65, 64, 2),
            (40, 64, 45, 1),
        ] {
            let x: Vec<f32> = (0..rows * k)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
                .collect();
            let w: Vec<f32> = (0..n * k)
                .map(|i| ((i * 53 % 97) as f32 - 48.0) / 200.0)
                .collect();
            let p = PackedBf16::pack(&w, k, n, 1, k).unwrap();
            let want = reference(&x, &w, k, n);
            let mut got = vec![1f32; rows * n];
            linear(&mut got, &x, &p, Start::Overwrite, threads).unwrap();
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0f32, |m, (g, w)| m.max((g - w).abs()));
            assert!(
                err <= 2e-2 * scale,
                "{rows}x{k}x{n}: error {err} of {scale}"
            );
            // Accumulating adds onto what is there.
            let mut twice = got.clone();
            linear(&mut twice, &x, &p, Start::Accumulate, threads).unwrap();
            for (t, g) in twice.iter().zip(&got) {
                assert!((t - 2.0 * g).abs() <= 1e-5 * g.abs().max(1.0));
            }
        }
    }

    #[test]
    fn terms_and_bias_sum_as_separate_products() {
        if !available() {
            return;
        }
        // Small integers: every product and sum is exact, so the orders cannot differ.
        // Three overlapping windows of one operand (as the decoder's kernel rows), odd sizes.
        let (rows, k, n, step): (usize, usize, usize, usize) = (37, 21, 45, 5);
        let kp = k.div_ceil(TILE_K) * TILE_K;
        let ws: Vec<PackedBf16> = (0..3)
            .map(|t| {
                let w: Vec<f32> = (0..n * k).map(|i| ((i * 7 + t) % 5) as f32 - 2.0).collect();
                PackedBf16::pack(&w, k, n, 1, k).unwrap()
            })
            .collect();
        let bias: Vec<f32> = (0..n).map(|j| j as f32 - 20.0).collect();
        let len = 2 * step * kp + operand_len(rows, kp, &ws[0]);
        let a: Vec<u16> = (0..len)
            .map(|i| {
                bf16(if i % kp < k {
                    (i % 7) as f32 - 3.0
                } else {
                    0.0
                })
            })
            .collect();
        let terms = [(0, &ws[0]), (step * kp, &ws[1]), (2 * step * kp, &ws[2])];
        for threads in [1, 2] {
            let mut want = vec![0f32; rows * n];
            for r in want.chunks_mut(n) {
                r.copy_from_slice(&bias);
            }
            for &(off, w) in &terms {
                matmul(&mut want, &a[off..], kp, w, true, threads).unwrap();
            }
            let mut got = vec![f32::NAN; rows * n];
            matmul_terms(&mut got, &a, kp, &terms, Start::Bias(&bias), threads).unwrap();
            assert_eq!(got, want);
        }
        let mut dst = vec![0f32; rows * n];
        assert!(matmul_terms(&mut dst, &a, kp, &terms, Start::Bias(&bias[..3]), 1).is_err());
        assert!(matmul_terms(&mut dst, &a[..len - 1], kp, &terms, Start::Overwrite, 1).is_err());
        assert!(matmul_terms(&mut dst, &a, kp, &[], Start::Overwrite, 1).is_err());
    }

    #[test]
    fn exact_bf16_values_give_exact_products() {
        if !available() {
            return;
        }
        // Small integers are exact in bf16 and their sums in f32.
        let (rows, k, n) = (33, 64, 33);
        let x: Vec<f32> = (0..rows * k).map(|i| (i % 7) as f32 - 3.0).collect();
        let wt: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 - 2.0).collect();
        // Transposed layout `[k × n]`.
        let p = PackedBf16::pack(&wt, k, n, n, 1).unwrap();
        // NaN: an output the kernel leaves unwritten fails.
        let mut got = vec![f32::NAN; rows * n];
        linear(&mut got, &x, &p, Start::Overwrite, 1).unwrap();
        for r in 0..rows {
            for j in 0..n {
                let want: f32 = (0..k).map(|i| x[r * k + i] * wt[i * n + j]).sum();
                assert_eq!(got[r * n + j], want, "({r}, {j})");
            }
        }
    }

    #[test]
    fn packing_is_the_same_for_every_layout() {
        // W[i][j] for depth k = 45 and 37 outputs (partial tiles on both axes).
        let (k, n) = (45, 37);
        let v = |i: usize, j: usize| ((i * 31 + j * 17) % 23) as f32 / 7.0 - 1.5;
        let torch: Vec<f32> = (0..n * k).map(|x| v(x % k, x / k)).collect();
        let transposed: Vec<f32> = (0..k * n).map(|x| v(x / n, x % n)).collect();
        // Neither axis contiguous: W[i][j] at 2i + 3kj.
        let mut strided = vec![f32::NAN; 3 * k * n];
        for i in 0..k {
            for j in 0..n {
                strided[2 * i + 3 * k * j] = v(i, j);
            }
        }
        let a = PackedBf16::pack(&torch, k, n, 1, k).unwrap();
        let b = PackedBf16::pack(&transposed, k, n, n, 1).unwrap();
        let c = PackedBf16::pack(&strided, k, n, 2, 3 * k).unwrap();
        assert_eq!(a.data, b.data);
        assert_eq!(a.data, c.data);
        // Where each value lands: tile (column block, 32-deep step), row = pair, column pair.
        for i in 0..k {
            for j in 0..n {
                let t = a.tile(j / TILE_ROWS, i / TILE_K);
                let d = i % TILE_K;
                assert_eq!(
                    t[(d / 2) * TILE_K + 2 * (j % TILE_ROWS) + d % 2],
                    bf16(v(i, j))
                );
            }
        }
    }

    #[test]
    fn the_vector_packing_rounds_as_the_scalar_one() {
        // Whole tiles (the vector paths) and partial ones, with the values where rounding
        // differs: ties, NaN (quieted), infinities, subnormals, signed zeros.
        let special = [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7F80_0001),
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::from_bits(1),
            f32::from_bits(0x8000_8000),
            -0.0,
            f32::from_bits(0x3F80_8000),
            f32::from_bits(0x3F81_8000),
            f32::MAX,
        ];
        let (k, n) = (70, 50);
        let v = |i: usize, j: usize| {
            let h = i * 131 + j * 71;
            if h.is_multiple_of(5) {
                special[h / 5 % special.len()]
            } else {
                ((h % 211) as f32 - 105.0) / 7.3
            }
        };
        let torch: Vec<f32> = (0..n * k).map(|x| v(x % k, x / k)).collect();
        let transposed: Vec<f32> = (0..k * n).map(|x| v(x / n, x % n)).collect();
        let a = PackedBf16::pack(&torch, k, n, 1, k).unwrap();
        let b = PackedBf16::pack(&transposed, k, n, n, 1).unwrap();
        for i in 0..k {
            for j in 0..n {
                let d = i % TILE_K;
                let at = (d / 2) * TILE_K + 2 * (j % TILE_ROWS) + d % 2;
                let want = bf16(v(i, j));
                assert_eq!(a.tile(j / TILE_ROWS, i / TILE_K)[at], want, "({i}, {j})");
                assert_eq!(b.tile(j / TILE_ROWS, i / TILE_K)[at], want, "({i}, {j})");
            }
        }
        // Everything else is padding, and stays zero.
        assert_eq!(a.data, b.data);
        let mut rest = a.data.clone();
        let tiles_k = a.kp / TILE_K;
        for i in 0..k {
            for j in 0..n {
                let d = i % TILE_K;
                let tile = (j / TILE_ROWS * tiles_k + i / TILE_K) * TILE_ROWS * TILE_K;
                rest[tile + (d / 2) * TILE_K + 2 * (j % TILE_ROWS) + d % 2] = 0;
            }
        }
        assert!(rest.iter().all(|&x| x == 0));
    }

    #[test]
    fn bad_extents_are_errors() {
        let p = PackedBf16::pack(&[0.0; 6], 2, 3, 1, 2).unwrap();
        assert!(PackedBf16::pack(&[0.0; 5], 2, 3, 1, 2).is_none());
        if available() {
            let mut dst = vec![0f32; 4];
            assert!(linear(&mut dst, &[0.0; 4], &p, Start::Overwrite, 1).is_err());
        }
    }
}
