//! Per-thread reused buffers for the inference kernels' temporaries.
//!
//! A bf16 ViT-S/14 forward at 112² made about 2 MB of temporaries per block (the normalised
//! rows, qkv, the MLP's hidden rows, each product's bf16 operand, each head's packed K and V)
//! with `vec![0; n]`, and zeroing them took 4 % of a deploy step. Each of them is written whole
//! before it is read, so here they come from a small per-thread pool with whatever an earlier
//! use left in them ([`Scratch::stale`]). A segmenter per camera view runs on its own thread,
//! so each view keeps its own few buffers.
//!
//! Stale contents are only safe where every value is written before it is read. The crate's
//! own tests fill every buffer with NaN on the way out, so a kernel that reads a value it did
//! not write fails them rather than passing on a leftover zero.

use core::cell::RefCell;
use core::ops::{Deref, DerefMut};
use std::thread::LocalKey;

/// Buffers kept per thread and element type; more are dropped.
const KEEP: usize = 16;
/// Bytes kept per thread and element type: a buffer that would take the pool past this is
/// freed (a forward at 224² with a large batch makes temporaries of tens of MB, which a
/// thread need not hold between calls).
const KEEP_BYTES: usize = 64 << 20;

/// An element type with a per-thread pool.
pub(crate) trait Pooled: Copy + Default + 'static {
    /// This type's pool on the current thread.
    fn pool() -> &'static LocalKey<RefCell<Vec<Vec<Self>>>>;
    /// A value no kernel may leave in an output it claims to write (NaN, or a bf16 NaN).
    #[cfg(test)]
    fn poison() -> Self;
}

thread_local! {
    static F32: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
    static U16: RefCell<Vec<Vec<u16>>> = const { RefCell::new(Vec::new()) };
}

impl Pooled for f32 {
    fn pool() -> &'static LocalKey<RefCell<Vec<Vec<Self>>>> {
        &F32
    }
    #[cfg(test)]
    fn poison() -> Self {
        f32::NAN
    }
}

impl Pooled for u16 {
    fn pool() -> &'static LocalKey<RefCell<Vec<Vec<Self>>>> {
        &U16
    }
    #[cfg(test)]
    fn poison() -> Self {
        0x7FC1
    }
}

/// A buffer from this thread's pool, returned to it when dropped.
pub(crate) struct Scratch<T: Pooled> {
    v: Vec<T>,
}

impl<T: Pooled> Scratch<T> {
    /// `len` values with unspecified contents (left by an earlier use on this thread, or
    /// zero): for a buffer its user writes whole before reading it. Takes the smallest kept
    /// buffer that holds `len`, so a step's temporaries settle on one buffer each.
    pub(crate) fn stale(len: usize) -> Self {
        let kept = T::pool()
            .try_with(|p| {
                let mut p = p.borrow_mut();
                let best = p
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.capacity() >= len)
                    .min_by_key(|(_, v)| v.capacity())
                    .map(|(i, _)| i);
                best.map(|i| p.swap_remove(i))
            })
            .ok()
            .flatten();
        let mut v = kept.unwrap_or_default();
        if v.len() >= len {
            v.truncate(len);
        } else {
            // Growing copies nothing stale: the values before `len` are written anyway.
            v.clear();
            v.resize(len, T::default());
        }
        #[cfg(test)]
        v.fill(T::poison());
        Self { v }
    }

    /// `v` as a buffer that goes to this thread's pool when dropped.
    pub(crate) fn from_vec(v: Vec<T>) -> Self {
        Self { v }
    }

    /// The buffer itself, leaving the pool (for data that outlives the call).
    pub(crate) fn into_vec(mut self) -> Vec<T> {
        core::mem::take(&mut self.v)
    }
}

impl<T: Pooled> Drop for Scratch<T> {
    fn drop(&mut self) {
        let v = core::mem::take(&mut self.v);
        if v.capacity() == 0 {
            return;
        }
        // A thread being torn down has no pool left: the buffer is freed.
        let _ = T::pool().try_with(|p| {
            if let Ok(mut p) = p.try_borrow_mut() {
                let held: usize = p.iter().map(Vec::capacity).sum::<usize>() + v.capacity();
                if p.len() < KEEP && held * core::mem::size_of::<T>() <= KEEP_BYTES {
                    p.push(v);
                }
            }
        });
    }
}

impl<T: Pooled> Deref for Scratch<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.v
    }
}

impl<T: Pooled> DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_come_back_and_are_reused() {
        let p = {
            let mut a = Scratch::<f32>::stale(1000);
            a[0] = 1.0;
            a.as_ptr()
        };
        // The smallest kept buffer that fits is the one just dropped.
        let b = Scratch::<f32>::stale(600);
        assert_eq!(b.as_ptr(), p);
        assert_eq!(b.len(), 600);
        // Under test every stale buffer is poisoned.
        assert!(b.iter().all(|x| x.is_nan()));
        drop(b);
        // None kept is large enough: a new one, which then leaves the pool.
        let big = Scratch::<f32>::stale(2000);
        assert_ne!(big.as_ptr(), p);
        assert_eq!(big.into_vec().len(), 2000);
        assert_eq!(Scratch::<f32>::stale(900).as_ptr(), p);
        // A buffer past the pool's byte budget is freed, not kept.
        let kept = || u16::pool().with(|p| p.borrow().iter().map(Vec::capacity).sum::<usize>());
        let before = kept();
        drop(Scratch::<u16>::stale(KEEP_BYTES));
        assert_eq!(kept(), before);
        drop(Scratch::<u16>::stale(1000));
        assert!(kept() >= before + 1000);
    }
}
