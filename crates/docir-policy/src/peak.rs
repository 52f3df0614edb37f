//! This CPU's fused multiply-add peak, measured: what the benchmarks express the update's
//! arithmetic rate against.
//!
//! A loop of independent vector FMAs on registers (no memory traffic), on `threads` threads
//! at once for a fixed time: AVX-512 (16 lanes) where the CPU has it, else AVX2 + FMA (8),
//! else a scalar `mul_add` loop the compiler may vectorise for the baseline target.
// The vector loops are intrinsics behind run-time feature detection.
#![allow(unsafe_code)]

use core::time::Duration;
use std::time::Instant;

/// What [`fma_peak`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FmaPeak {
    /// Threads run at once.
    pub threads: usize,
    /// GFLOP/s of all threads together (an FMA is 2 FLOP per lane).
    pub gflops: f64,
    /// Vector lanes of the loop (16: AVX-512, 8: AVX2, 1: scalar).
    pub lanes: usize,
}

/// Independent accumulators: enough to cover the FMA latency on two ports (4 cycles × 2).
const ACC: usize = 12;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::*;

    use super::ACC;

    /// `iters` rounds of `ACC` 16-lane FMAs; returns a value that depends on all of them.
    #[target_feature(enable = "avx512f")]
    pub(super) fn loop512(iters: u64, seed: f32) -> f32 {
        let a = _mm512_set1_ps(0.999_999);
        let b = _mm512_set1_ps(1e-7);
        let mut acc = [_mm512_set1_ps(seed); ACC];
        for _ in 0..iters {
            for x in &mut acc {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm512_setzero_ps();
        for x in acc {
            s = _mm512_add_ps(s, x);
        }
        _mm512_reduce_add_ps(s)
    }

    /// As [`loop512`] with 8-lane AVX2 FMAs.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn loop256(iters: u64, seed: f32) -> f32 {
        let a = _mm256_set1_ps(0.999_999);
        let b = _mm256_set1_ps(1e-7);
        let mut acc = [_mm256_set1_ps(seed); ACC];
        for _ in 0..iters {
            for x in &mut acc {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm256_setzero_ps();
        for x in acc {
            s = _mm256_add_ps(s, x);
        }
        let q = _mm_add_ps(_mm256_extractf128_ps::<1>(s), _mm256_castps256_ps128(s));
        let q = _mm_hadd_ps(q, q);
        _mm_cvtss_f32(_mm_hadd_ps(q, q))
    }
}

fn lanes() -> usize {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return 16;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return 8;
        }
    }
    1
}

/// `iters` rounds of [`ACC`] FMAs of `lanes` lanes.
fn fma_rounds(lanes: usize, iters: u64, seed: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if lanes == 16 {
            // SAFETY: `lanes` came from `lanes()`, which detected AVX-512F for 16.
            return unsafe { x86::loop512(iters, seed) };
        }
        if lanes == 8 {
            // SAFETY: `lanes` came from `lanes()`, which detected AVX2 and FMA for 8.
            return unsafe { x86::loop256(iters, seed) };
        }
    }
    let mut acc = [seed; ACC];
    for _ in 0..iters {
        for x in &mut acc {
            *x = x.mul_add(0.999_999, 1e-7);
        }
    }
    acc.iter().sum()
}

/// Runs the FMA loop on `threads` threads at once for about `time` and returns their
/// combined rate. Run it on an otherwise idle machine: it measures what the cores give.
pub fn fma_peak(threads: usize, time: Duration) -> FmaPeak {
    let threads = threads.max(1);
    let lanes = lanes();
    // Calibrate a chunk of ~10 ms on this thread.
    let mut chunk = 1u64 << 12;
    loop {
        let t = Instant::now();
        core::hint::black_box(fma_rounds(lanes, chunk, 1.0));
        if t.elapsed() > Duration::from_millis(10) || chunk > 1 << 32 {
            break;
        }
        chunk *= 2;
    }
    let t0 = Instant::now();
    let rounds: u64 = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|i| {
                s.spawn(move || {
                    let mut n = 0u64;
                    while t0.elapsed() < time {
                        core::hint::black_box(fma_rounds(lanes, chunk, 1.0 + i as f32));
                        n += chunk;
                    }
                    n
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or(0)).sum()
    });
    let secs = t0.elapsed().as_secs_f64();
    FmaPeak {
        threads,
        gflops: rounds as f64 * (ACC * lanes * 2) as f64 / secs / 1e9,
        lanes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_peak_is_positive_and_the_loops_agree() {
        let p = fma_peak(1, Duration::from_millis(30));
        assert!(p.gflops > 0.1, "{p:?}");
        // The vector loops compute what the scalar one does, lane for lane (up to the order
        // of the final sum).
        let l = lanes();
        let v = fma_rounds(l, 1000, 1.0) / l as f32;
        let s = fma_rounds(1, 1000, 1.0);
        assert!((v - s).abs() < 1e-3 * s.abs(), "{v} vs {s}");
    }
}
