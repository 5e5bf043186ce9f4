//! An optional in-memory cache of decoded and stage-1-resized frames (see `transform`), so that
//! epochs after the first cost a copy, not a decode. Augmentation (stage 2) runs after the
//! cache, so it still varies per epoch. Bounded by a byte budget: once full, new frames are
//! decoded every time.

use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::transform::PlanarFrame;

/// (trajectory, stream, sample) in the loader's numbering.
pub type FrameKey = (u32, u16, u32);

const SHARDS: usize = 16;

/// A sharded map from frame to its stage-1 planes.
pub struct FrameCache {
    budget: usize,
    used: AtomicUsize,
    shards: Vec<Mutex<HashMap<FrameKey, Arc<PlanarFrame>>>>,
    pub hits: AtomicUsize,
    pub misses: AtomicUsize,
}

impl FrameCache {
    pub fn new(budget_bytes: usize) -> FrameCache {
        FrameCache {
            budget: budget_bytes,
            used: AtomicUsize::new(0),
            shards: (0..SHARDS).map(|_| Mutex::new(HashMap::new())).collect(),
            hits: AtomicUsize::new(0),
            misses: AtomicUsize::new(0),
        }
    }

    fn shard(&self, key: &FrameKey) -> &Mutex<HashMap<FrameKey, Arc<PlanarFrame>>> {
        let h = (key.0 as usize).wrapping_mul(31)
            ^ (key.1 as usize)
            ^ (key.2 as usize).wrapping_mul(0x9E37);
        &self.shards[h % SHARDS]
    }

    pub fn get(&self, key: &FrameKey) -> Option<Arc<PlanarFrame>> {
        let found = self
            .shard(key)
            .lock()
            .ok()
            .and_then(|map| map.get(key).cloned());
        let counter = if found.is_some() {
            &self.hits
        } else {
            &self.misses
        };
        counter.fetch_add(1, Ordering::Relaxed);
        found
    }

    /// Stores `frame` if the budget allows; returns whether it was stored.
    pub fn insert(&self, key: FrameKey, frame: Arc<PlanarFrame>) -> bool {
        let size = frame.nbytes();
        let reserved = self
            .used
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |used| {
                (used + size <= self.budget).then_some(used + size)
            })
            .is_ok();
        if !reserved {
            return false;
        }
        match self.shard(&key).lock() {
            Ok(mut map) => {
                if map.insert(key, frame).is_some() {
                    // Another worker stored the same frame first: give the bytes back.
                    self.used.fetch_sub(size, Ordering::Relaxed);
                }
                true
            }
            Err(_) => {
                self.used.fetch_sub(size, Ordering::Relaxed);
                false
            }
        }
    }

    pub fn used_bytes(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::transform::Planes;

    #[test]
    fn respects_the_budget() {
        let cache = FrameCache::new(10);
        let frame = Arc::new(PlanarFrame {
            channels: 1,
            height: 2,
            width: 3,
            data: Planes::U8(vec![0; 6]),
        });
        assert!(cache.insert((0, 0, 0), frame.clone()));
        assert!(!cache.insert((0, 0, 1), frame.clone()));
        assert_eq!(cache.used_bytes(), 6);
        assert!(cache.get(&(0, 0, 0)).is_some());
        assert!(cache.get(&(0, 0, 1)).is_none());
        assert_eq!(cache.hits.load(Ordering::Relaxed), 1);
    }
}
