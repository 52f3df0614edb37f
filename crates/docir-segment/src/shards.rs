//! Data-parallel gradient steps: a batch split into shards, each shard's forward and
//! backward on its own thread, the gradients summed.
//!
//! Splitting every product of one batch over two threads hands work between the threads
//! hundreds of times per step (each product, each element-wise pass), and at a 112² batch's
//! 520 tokens those products are too small to keep both threads busy: a ViT-S/14 fine-tuning
//! step gained 1.3–1.5× from the second thread that way. A shard per thread hands off once per
//! step; two 1-thread processes side by side each ran as fast as one alone on this machine.
//!
//! The shards are fixed by the caller (not by the thread count) and their gradients are added
//! in shard order, so a step gives the same bits on one thread (the shards in turn) as on
//! several.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::{Result, SegmentError};

/// A fixed number of shards, and a one-thread rayon pool for each when the process has a
/// thread per shard.
#[derive(Debug)]
pub struct Shards {
    n: usize,
    pools: Vec<rayon::ThreadPool>,
}

impl Shards {
    /// `n` shards (at least 1). When there are at least `n` threads (candle's count,
    /// `RAYON_NUM_THREADS` else the cores, and no more than the caller's rayon pool has), each
    /// shard gets a pool of `threads / n` threads and the shards run side by side; otherwise
    /// they run one after the other on the caller's thread.
    ///
    /// Two habits of the process matter for the side-by-side shards (`segment finetune` and
    /// `bench_vit` set both): glibc's allocator limited to one arena (with a thread's own
    /// arena, each step's buffers were unmapped and faulted in again: ~4,000 page faults a
    /// step against ~70), and candle's element-wise ops on the calling thread
    /// (`CANDLE_NUM_THREADS=1`), whose shared pool otherwise serialises the shards' ops.
    ///
    /// # Errors
    /// [`SegmentError::InvalidConfig`] for `n == 0` or when a thread pool cannot be started.
    pub fn new(n: usize) -> Result<Self> {
        if n == 0 {
            return Err(SegmentError::InvalidConfig("shards must be > 0".into()));
        }
        let threads = crate::fused::threads();
        let pools = if n > 1 && threads >= n {
            (0..n)
                .map(|i| {
                    rayon::ThreadPoolBuilder::new()
                        .num_threads(threads / n)
                        .thread_name(move |t| format!("docir-shard-{i}-{t}"))
                        .build()
                        .map_err(|e| SegmentError::InvalidConfig(format!("shard pool: {e}")))
                })
                .collect::<Result<Vec<_>>>()?
        } else {
            Vec::new()
        };
        Ok(Self { n, pools })
    }

    /// How many shards.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false: there is at least one shard.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Whether the shards run side by side (a pool per shard).
    pub fn parallel(&self) -> bool {
        !self.pools.is_empty()
    }

    /// Item ranges of `len` items split into the shards: contiguous, in order, sizes differing
    /// by at most one; empty ranges where `len < n`.
    pub fn ranges(&self, len: usize) -> Vec<core::ops::Range<usize>> {
        let (q, r) = (len / self.n, len % self.n);
        let mut start = 0;
        (0..self.n)
            .map(|i| {
                let end = start + q + usize::from(i < r);
                let range = start..end;
                start = end;
                range
            })
            .collect()
    }

    /// For every shard `i`, `loss(i)` (a scalar; `None` for a shard with nothing to do) and its
    /// backward, on the shard's pool; returns the sum of the shards' losses and a gradient
    /// store whose entries for `vars` are the sums of the shards' gradients, added in shard
    /// order. The losses should be the shards' parts of the batch's loss (a mean divided by
    /// the whole batch's count, not the shard's), so that the sum is the batch's gradient.
    ///
    /// # Errors
    /// The first shard's error, in shard order; [`SegmentError::InvalidConfig`] when no shard
    /// has a loss, or a variable has a gradient in some shards only.
    pub fn backward<F>(&self, vars: &[Var], loss: F) -> Result<(f32, GradStore)>
    where
        F: Fn(usize) -> Result<Option<Tensor>> + Sync,
    {
        let one = |i: usize| -> Result<Option<(f32, GradStore)>> {
            let Some(l) = loss(i)? else {
                return Ok(None);
            };
            let g = l.backward()?;
            Ok(Some((l.to_scalar::<f32>()?, g)))
        };
        let results: Vec<Result<Option<(f32, GradStore)>>> = if self.pools.is_empty() {
            (0..self.n).map(one).collect()
        } else {
            let one = &one;
            std::thread::scope(|s| {
                let handles: Vec<_> = self.pools[1..]
                    .iter()
                    .enumerate()
                    .map(|(i, pool)| s.spawn(move || pool.install(|| one(i + 1))))
                    .collect();
                let first = self.pools[0].install(|| one(0));
                core::iter::once(first)
                    .chain(handles.into_iter().map(|h| {
                        h.join().unwrap_or_else(|_| {
                            Err(SegmentError::InvalidConfig(
                                "a shard's thread panicked".into(),
                            ))
                        })
                    }))
                    .collect()
            })
        };
        let mut parts = Vec::with_capacity(self.n);
        for r in results {
            if let Some(p) = r? {
                parts.push(p);
            }
        }
        let mut it = parts.into_iter();
        let Some((mut total, mut grads)) = it.next() else {
            return Err(SegmentError::InvalidConfig("no shard had a loss".into()));
        };
        for (l, g) in it {
            total += l;
            for v in vars {
                match (grads.get(v.as_tensor()), g.get(v.as_tensor())) {
                    (Some(a), Some(b)) => {
                        let sum = (a + b)?;
                        grads.insert(v.as_tensor(), sum);
                    }
                    (None, None) => {}
                    _ => {
                        return Err(SegmentError::InvalidConfig(
                            "a variable has a gradient in some shards only".into(),
                        ))
                    }
                }
            }
        }
        Ok((total, grads))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn ranges_cover_the_items_in_order() {
        let s = Shards::new(3).unwrap();
        assert_eq!(s.ranges(8), vec![0..3, 3..6, 6..8]);
        assert_eq!(s.ranges(2), vec![0..1, 1..2, 2..2]);
        assert!(Shards::new(0).is_err());
    }

    #[test]
    fn sharded_gradients_are_the_batch_gradient_on_any_thread_count() {
        // loss = Σ (x·w)² / rows over a batch of 7 rows: two shards' parts against the whole
        // batch (equal to float rounding), and the shards on one thread against two (bits).
        let dev = Device::Cpu;
        let w = Var::from_tensor(
            &Tensor::arange(0f32, 12.0, &dev)
                .unwrap()
                .reshape((4, 3))
                .unwrap(),
        )
        .unwrap();
        let x = (Tensor::arange(0f32, 28.0, &dev)
            .unwrap()
            .reshape((7, 4))
            .unwrap()
            / 10.0)
            .unwrap();
        let part = |r: core::ops::Range<usize>| -> Result<Option<Tensor>> {
            if r.is_empty() {
                return Ok(None);
            }
            let xs = x.narrow(0, r.start, r.len())?;
            let y = xs.matmul(w.as_tensor())?;
            Ok(Some((y.sqr()?.sum_all()? / 7.0)?))
        };
        let grad_of = |g: &GradStore| -> Vec<f32> {
            g.get(w.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let whole = part(0..7).unwrap().unwrap();
        let want = grad_of(&whole.backward().unwrap());
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let s = Shards::new(2).unwrap();
                    let ranges = s.ranges(7);
                    let (l, g) = s
                        .backward(core::slice::from_ref(&w), |i| part(ranges[i].clone()))
                        .unwrap();
                    (l, grad_of(&g))
                })
        };
        let (l1, g1) = run(1);
        let (l2, g2) = run(2);
        let lw = whole.to_scalar::<f32>().unwrap();
        assert!((l1 - lw).abs() <= 1e-5 * lw.abs());
        for (a, b) in g1.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} against {b}");
        }
        assert_eq!(
            g1.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            g2.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        assert_eq!(l1.to_bits(), l2.to_bits());
    }
}
