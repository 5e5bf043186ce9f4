//! Batch array buffers that come back to their loader when the consumer lets go of them, to be
//! written again without fresh pages.
//!
//! A batch of the default workload is ~16 MB in three arrays. Freed to glibc, such blocks come
//! back as fresh memory now and then: a per-thread arena grows in heaps of 64 MiB and unmaps a
//! heap that empties, and its top is trimmed, so a batch written later faults its pages in
//! again, one 4 KiB page at a time, zeroed by the kernel. In epochs served from the decoded
//! cache, where copying is all the loader does, that was 400-900 page faults a batch in some
//! runs and none in others, and 2,300-3,300 clips/s against 5,000-7,300
//! (`benches/cache_epochs.py`, benches/RESULTS.md). Which runs did depended on the order of
//! allocations and frees, not on anything a user sets. Kept here, a buffer stays mapped.
//! A new loader starts with none and faults in the pages of the batches it first holds at once
//! (about five), as the first loader of a process does with glibc too.

use std::ops::Deref;
use std::sync::{Arc, Mutex, Weak};

use crate::error::{LoaderError, Result};

/// A loader's free buffers of each element type, up to a byte budget.
#[derive(Debug)]
pub struct BufferPool {
    state: Mutex<PoolState>,
}

/// What a pool holds (its fields are its own; the type is named by [`Reusable`]).
#[derive(Debug, Default)]
pub struct PoolState {
    /// Taking buffers back; a closed pool drops what it is given.
    open: bool,
    budget: usize,
    kept: usize,
    u8s: Vec<Vec<u8>>,
    f32s: Vec<Vec<f32>>,
}

/// The element types of batch arrays that a pool keeps.
pub trait Reusable: Copy + Sized {
    fn free_list(state: &mut PoolState) -> &mut Vec<Vec<Self>>;
}

impl Reusable for u8 {
    fn free_list(state: &mut PoolState) -> &mut Vec<Vec<u8>> {
        &mut state.u8s
    }
}

impl Reusable for f32 {
    fn free_list(state: &mut PoolState) -> &mut Vec<Vec<f32>> {
        &mut state.f32s
    }
}

/// A new, empty `Vec` with room for `capacity` values, or an error naming its size.
///
/// # Errors
/// `Config` when the allocation fails.
pub fn allocate<T>(capacity: usize) -> Result<Vec<T>> {
    let mut buf = Vec::new();
    buf.try_reserve_exact(capacity).map_err(|_| {
        LoaderError::config(format!(
            "cannot allocate a batch array of {} bytes: out of memory (use a smaller batch_size, size, \
             hard_negatives or prefetch)",
            capacity.saturating_mul(std::mem::size_of::<T>())
        ))
    })?;
    Ok(buf)
}

impl BufferPool {
    /// A pool that keeps up to `budget` bytes of free buffers.
    pub fn new(budget: usize) -> Arc<BufferPool> {
        Arc::new(BufferPool {
            state: Mutex::new(PoolState {
                open: true,
                budget,
                ..PoolState::default()
            }),
        })
    }

    /// An empty `Vec` with room for at least `capacity` values: the smallest free buffer that
    /// has it, or a new one. For no values, no buffer: an empty array (a batch's negatives
    /// without `hard_negatives`) would otherwise hold a whole array's buffer for nothing.
    ///
    /// # Errors
    /// `Config` naming the size when a new buffer cannot be allocated (under a memory limit),
    /// where the allocator would otherwise abort the process.
    pub fn take<T: Reusable>(&self, capacity: usize) -> Result<Vec<T>> {
        if capacity == 0 {
            return Ok(Vec::new());
        }
        if let Ok(mut state) = self.state.lock() {
            let list = T::free_list(&mut state);
            let best = (0..list.len())
                .filter(|&i| list[i].capacity() >= capacity)
                .min_by_key(|&i| list[i].capacity());
            if let Some(i) = best {
                let buf = list.swap_remove(i);
                state.kept -= bytes(&buf);
                return Ok(buf);
            }
        }
        allocate(capacity)
    }

    /// Keeps `buf` for a later `take`, unless the pool is closed or would go over its budget.
    fn give<T: Reusable>(&self, mut buf: Vec<T>) {
        let Ok(mut state) = self.state.lock() else {
            return;
        };
        let size = bytes(&buf);
        if state.open && size > 0 && state.kept + size <= state.budget {
            buf.clear();
            state.kept += size;
            T::free_list(&mut state).push(buf);
        }
    }

    /// Drops every free buffer, and every buffer given back until [`BufferPool::open`].
    pub fn close(&self) {
        if let Ok(mut state) = self.state.lock() {
            let budget = state.budget;
            *state = PoolState {
                budget,
                ..PoolState::default()
            };
        }
    }

    /// Takes buffers back again (after [`BufferPool::close`]).
    pub fn open(&self) {
        if let Ok(mut state) = self.state.lock() {
            state.open = true;
        }
    }

    /// Bytes of free buffers held.
    pub fn kept_bytes(&self) -> usize {
        self.state.lock().map(|s| s.kept).unwrap_or(0)
    }
}

fn bytes<T>(buf: &Vec<T>) -> usize {
    buf.capacity() * std::mem::size_of::<T>()
}

/// A batch array's values; dropped, its buffer goes back to the pool it came from (if the pool
/// is still there).
#[derive(Debug)]
pub struct Recycled<T: Reusable> {
    buf: Vec<T>,
    pool: Weak<BufferPool>,
}

impl<T: Reusable> Recycled<T> {
    pub fn new(buf: Vec<T>, pool: &Arc<BufferPool>) -> Recycled<T> {
        Recycled {
            buf,
            pool: Arc::downgrade(pool),
        }
    }
}

impl<T: Reusable> From<Vec<T>> for Recycled<T> {
    /// Values that belong to no pool: dropped, they are freed.
    fn from(buf: Vec<T>) -> Recycled<T> {
        Recycled {
            buf,
            pool: Weak::new(),
        }
    }
}

impl<T: Reusable> Deref for Recycled<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf
    }
}

impl<T: Reusable + PartialEq> PartialEq for Recycled<T> {
    fn eq(&self, other: &Recycled<T>) -> bool {
        self.buf == other.buf
    }
}

impl<T: Reusable> Drop for Recycled<T> {
    fn drop(&mut self) {
        if let Some(pool) = self.pool.upgrade() {
            pool.give(std::mem::take(&mut self.buf));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_allocation_that_cannot_be_made_is_an_error_naming_its_size() {
        let err = allocate::<f32>(usize::MAX / 8).unwrap_err();
        assert!(matches!(err, LoaderError::Config(_)));
        assert!(
            err.to_string()
                .contains(&format!("{} bytes", (usize::MAX / 8) * 4)),
            "{err}"
        );
        assert_eq!(allocate::<u8>(10).unwrap().capacity(), 10);
    }

    #[test]
    fn a_dropped_array_gives_its_buffer_back_for_the_next_take() {
        let pool = BufferPool::new(1 << 20);
        let first: Vec<f32> = pool.take(1000).unwrap();
        let address = first.as_ptr();
        drop(Recycled::new(first, &pool));
        assert_eq!(pool.kept_bytes(), 4000);
        // An empty array takes nothing.
        assert_eq!(pool.take::<f32>(0).unwrap().capacity(), 0);
        assert_eq!(pool.kept_bytes(), 4000);
        // A byte buffer is another list; the float one comes back, empty, same memory.
        assert_eq!(pool.take::<u8>(10).unwrap().capacity(), 10);
        let again: Vec<f32> = pool.take(900).unwrap();
        assert!(again.is_empty() && again.as_ptr() == address);
        assert_eq!(pool.kept_bytes(), 0);
        // Too small for what is asked: a new buffer, the small one stays.
        drop(Recycled::new(again, &pool));
        assert_eq!(pool.take::<f32>(2000).unwrap().capacity(), 2000);
        assert_eq!(pool.kept_bytes(), 4000);
    }

    #[test]
    fn the_budget_a_closed_pool_and_a_dropped_one_free_what_comes_back() {
        let pool = BufferPool::new(1000);
        drop(Recycled::new(pool.take::<u8>(600).unwrap(), &pool));
        drop(Recycled::new(pool.take::<u8>(600).unwrap(), &pool)); // the first, taken back and given again
        let (a, b) = (pool.take::<u8>(600).unwrap(), pool.take::<u8>(600).unwrap());
        drop(Recycled::new(a, &pool));
        drop(Recycled::new(b, &pool)); // over the budget: freed
        assert_eq!(pool.kept_bytes(), 600);
        pool.close();
        assert_eq!(pool.kept_bytes(), 0);
        drop(Recycled::new(vec![0u8; 10], &pool));
        assert_eq!(pool.kept_bytes(), 0);
        pool.open();
        drop(Recycled::new(vec![0u8; 10], &pool));
        assert_eq!(pool.kept_bytes(), 10);
        let orphan = Recycled::new(vec![0u8; 10], &BufferPool::new(100));
        drop(orphan); // its pool is gone
        let plain: Recycled<u8> = vec![1, 2].into();
        assert_eq!(&plain[..], &[1, 2]);
    }
}
