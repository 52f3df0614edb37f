//! Process settings for binaries that train or evaluate: the allocator, candle's thread pool.
// mallopt is the only way to set glibc's allocator parameters.
#![allow(unsafe_code)]

/// Keeps glibc from handing every large block back to the kernel, for a process that trains
/// or evaluates: call it first thing in `main` (it changes the allocator for the whole
/// process, so a library never calls it for you).
///
/// By default glibc serves allocations above 32 MiB at most with their own `mmap` and unmaps
/// them on free. A PPO minibatch's images, activations and gradients are 12–100 MB tensors
/// made afresh every step, so each one page-faulted in again: a quarter of a training run's
/// time went to the kernel (sys 10.8 s of 43.7 s for 20k env steps on one thread). This
/// serves every allocation from the heap (`M_MMAP_MAX = 0`) and never trims it, so freed
/// blocks are reused: sys 0.35 s, wall −15 % (docs/BENCHMARKS.md). The heap keeps its peak
/// size for the life of the process. Idempotent; a no-op off glibc.
pub fn tune_allocator() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only sets allocator parameters and takes plain integers; glibc
        // serialises it against concurrent allocations.
        unsafe {
            libc::mallopt(libc::M_MMAP_MAX, 0);
            libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        }
    });
}

/// Limits glibc's allocator to one arena (the main one, which [`tune_allocator`] keeps from
/// unmapping freed blocks). For a process whose threads each make large buffers afresh, as
/// the segmenter's data-parallel fine-tuning shards do: with an arena per thread, every step's
/// buffers were unmapped and faulted in again (about 4,000 page faults a step against 70, a
/// ViT-S/14 step at 112², docs/BENCHMARKS.md). A no-op on other allocators.
pub fn one_malloc_arena() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters and takes plain integers.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, 1);
    }
}

/// Runs candle's element-wise ops on the calling thread (`CANDLE_NUM_THREADS=1`) unless the
/// environment already sets that variable: for a process that trains or evaluates, first
/// thing in `main`, before any tensor op (candle reads it once).
///
/// Candle runs its element-wise ops on a thread pool of its own (by default one thread per
/// core, like rayon's), whose workers spin between ops. This crate's heavy work (the
/// convolutions, the products, the rollout) runs on rayon's threads, and on the same cores
/// candle's spinning takes their time: one DOCIR run on two threads trained at 668–708 env
/// steps/s with candle's pool and 692–760 without it, alternated on an idle machine, and the
/// gap was wider beside other work (docs/BENCHMARKS.md). Candle's matrix products use rayon's
/// threads and are not affected. A no-op where the variable is set.
pub fn candle_ops_inline() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}
