//! An optional cache of decoded and stage-1-resized frames (see `transform`), so that epochs
//! after the first cost a copy, not a decode. Augmentation (stage 2) runs after the cache, so it
//! still varies per epoch. Bounded by a byte budget: once full, new frames are decoded every
//! time. Frames live in memory, or in a memory-mapped file (`cache_dir`): page cache rather than
//! process memory, which the kernel may write out when memory is short.

use std::collections::HashMap;
use std::fs::OpenOptions;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

use crate::error::{LoaderError, Result};
use crate::transform::{PlanarFrame, Planes};

/// (trajectory, stream, sample) in the loader's numbering.
pub type FrameKey = (u32, u16, u32);

const SHARDS: usize = 16;

/// Where a cached frame is.
#[derive(Debug, Clone)]
enum Entry {
    Memory(Arc<PlanarFrame>),
    /// Bytes at `offset` of the cache file.
    File {
        offset: usize,
        channels: usize,
        height: usize,
        width: usize,
        float: bool,
    },
}

/// Gives the cache file its `bytes` up front, so that a write through the mapping can never
/// find the disk full: a mapped page the filesystem cannot back is SIGBUS, not an error. The
/// free space is checked first (a budget larger than the disk fails at once, touching nothing),
/// then the blocks are allocated (`posix_fallocate`, where the filesystem supports it: another
/// writer may take the space in between).
///
/// # Errors
/// `Io` naming `dir` when the space is not there or cannot be reserved.
fn reserve(file: &std::fs::File, dir: &Path, bytes: u64) -> Result<()> {
    let fail = |reason: String| {
        LoaderError::Io {
        path: dir.to_path_buf(),
        source: std::io::Error::other(format!(
            "cannot reserve {bytes} bytes for the frame cache: {reason}; free space there, or lower \
             cache_bytes (or leave cache_dir unset for a cache in memory)"
        )),
    }
    };
    if let Some(free) = free_bytes(file) {
        if free < bytes {
            return Err(fail(format!("{free} bytes are free")));
        }
    }
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        let len = libc::off_t::try_from(bytes).map_err(|_| fail("too large a file".into()))?;
        // SAFETY: the descriptor belongs to `file`, open for writing, for this whole call.
        match unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, len) } {
            0 => return Ok(()),
            // The filesystem cannot preallocate: the free-space check above is what is left.
            libc::EOPNOTSUPP | libc::EINVAL => {}
            errno => return Err(fail(std::io::Error::from_raw_os_error(errno).to_string())),
        }
    }
    file.set_len(bytes).map_err(|e| fail(e.to_string()))
}

/// Bytes an unprivileged writer may still use on the filesystem of `file` (None if unknown).
fn free_bytes(file: &std::fs::File) -> Option<u64> {
    #[cfg(unix)]
    {
        use std::os::fd::AsRawFd;
        let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
        // SAFETY: `st` is written by fstatvfs before it is read, and only when it returns 0.
        if unsafe { libc::fstatvfs(file.as_raw_fd(), st.as_mut_ptr()) } == 0 {
            // SAFETY: fstatvfs returned 0, so it filled `st`.
            let st = unsafe { st.assume_init() };
            #[allow(clippy::unnecessary_cast)] // 32-bit on some platforms
            return Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64));
        }
    }
    let _ = file;
    None
}

/// A sharded map from frame to its stage-1 planes.
pub struct FrameCache {
    budget: usize,
    used: AtomicUsize,
    shards: Vec<Mutex<HashMap<FrameKey, Entry>>>,
    file: Option<Mutex<memmap2::MmapMut>>,
    pub hits: AtomicUsize,
    pub misses: AtomicUsize,
}

impl FrameCache {
    /// A cache of at most `budget_bytes`, in memory, or in a file created in `dir`.
    ///
    /// # Errors
    /// `Io`/`NotFound` when the cache file cannot be created, its space reserved (a full disk)
    /// or mapped; the error names `dir`.
    pub fn new(budget_bytes: usize, dir: Option<&Path>) -> Result<FrameCache> {
        let file = match dir {
            None => None,
            Some(dir) => {
                let path = dir.join(format!(
                    ".compass-cache-{}-{:p}",
                    std::process::id(),
                    &budget_bytes
                ));
                let file = OpenOptions::new()
                    .read(true)
                    .write(true)
                    .create_new(true)
                    .open(&path)
                    .map_err(|e| LoaderError::io(&path, e))?;
                // Nothing is left on disk, even after a crash: the open file keeps the space.
                let _ = std::fs::remove_file(&path);
                reserve(&file, dir, budget_bytes as u64)?;
                // SAFETY: the file was just created by this process (create_new) and unlinked,
                // so no other process or handle can change it under the mapping.
                let map = unsafe { memmap2::MmapMut::map_mut(&file) }
                    .map_err(|e| LoaderError::io(&path, e))?;
                Some(Mutex::new(map))
            }
        };
        Ok(FrameCache {
            budget: budget_bytes,
            used: AtomicUsize::new(0),
            shards: (0..SHARDS).map(|_| Mutex::new(HashMap::new())).collect(),
            file,
            hits: AtomicUsize::new(0),
            misses: AtomicUsize::new(0),
        })
    }

    fn shard(&self, key: &FrameKey) -> &Mutex<HashMap<FrameKey, Entry>> {
        let h = (key.0 as usize).wrapping_mul(31)
            ^ (key.1 as usize)
            ^ (key.2 as usize).wrapping_mul(0x9E37);
        &self.shards[h % SHARDS]
    }

    pub fn get(&self, key: &FrameKey) -> Option<Arc<PlanarFrame>> {
        let entry = self
            .shard(key)
            .lock()
            .ok()
            .and_then(|map| map.get(key).cloned());
        let found = entry.and_then(|e| self.load(e));
        let counter = if found.is_some() {
            &self.hits
        } else {
            &self.misses
        };
        counter.fetch_add(1, Ordering::Relaxed);
        found
    }

    fn load(&self, entry: Entry) -> Option<Arc<PlanarFrame>> {
        match entry {
            Entry::Memory(frame) => Some(frame),
            Entry::File {
                offset,
                channels,
                height,
                width,
                float,
            } => {
                let map = self.file.as_ref()?.lock().ok()?;
                let n = channels * height * width;
                let data = if float {
                    let bytes = map.get(offset..offset + 4 * n)?;
                    Planes::F32(bytemuck::pod_collect_to_vec(bytes))
                } else {
                    Planes::U8(map.get(offset..offset + n)?.to_vec())
                };
                Some(Arc::new(PlanarFrame {
                    channels,
                    height,
                    width,
                    data,
                }))
            }
        }
    }

    /// Reserves `size` bytes of the budget; returns the offset of the reservation.
    fn reserve(&self, size: usize) -> Option<usize> {
        self.used
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |used| {
                (used + size <= self.budget).then_some(used + size)
            })
            .ok()
    }

    /// Stores `frame` if the budget allows; returns whether it was stored.
    pub fn insert(&self, key: FrameKey, frame: Arc<PlanarFrame>) -> bool {
        // File slots start on 64-byte boundaries, so float planes read back aligned.
        let size = frame.nbytes().div_ceil(64) * 64;
        let Some(offset) = self.reserve(size) else {
            return false;
        };
        let entry = match &self.file {
            None => Entry::Memory(frame.clone()),
            Some(file) => {
                let Ok(mut map) = file.lock() else {
                    return false;
                };
                let (bytes, float): (&[u8], bool) = match &frame.data {
                    Planes::U8(v) => (v, false),
                    Planes::F32(v) => (bytemuck::cast_slice(v), true),
                };
                let Some(slot) = map.get_mut(offset..offset + bytes.len()) else {
                    return false;
                };
                slot.copy_from_slice(bytes);
                Entry::File {
                    offset,
                    channels: frame.channels,
                    height: frame.height,
                    width: frame.width,
                    float,
                }
            }
        };
        match self.shard(&key).lock() {
            // A frame stored twice (two workers raced) wastes its slot; the budget stays exact.
            Ok(mut map) => {
                map.insert(key, entry);
                true
            }
            Err(_) => false,
        }
    }

    pub fn used_bytes(&self) -> usize {
        self.used.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cache_file_larger_than_the_free_space_is_an_error_naming_the_folder() {
        let dir = tempfile::tempdir().unwrap();
        // More than any disk: refused by the free-space check before a byte is allocated.
        let err = FrameCache::new(1 << 60, Some(dir.path()))
            .err()
            .expect("a cache larger than the disk");
        let msg = err.to_string();
        assert!(matches!(err, LoaderError::Io { .. }), "{msg}");
        assert!(
            msg.contains(&dir.path().display().to_string()) && msg.contains("cannot reserve"),
            "{msg}"
        );
        // Nothing is left in the folder.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        // A budget that fits is reserved and mapped.
        assert!(FrameCache::new(1 << 20, Some(dir.path())).is_ok());
    }

    fn frame(float: bool) -> Arc<PlanarFrame> {
        let data = if float {
            Planes::F32(vec![1.5; 6])
        } else {
            Planes::U8(vec![7; 6])
        };
        Arc::new(PlanarFrame {
            channels: 1,
            height: 2,
            width: 3,
            data,
        })
    }

    #[test]
    fn memory_cache_respects_the_budget() {
        let cache = FrameCache::new(100, None).unwrap();
        assert!(cache.insert((0, 0, 0), frame(false)));
        assert!(!cache.insert((0, 0, 1), frame(false)));
        assert_eq!(cache.used_bytes(), 64);
        assert!(cache.get(&(0, 0, 0)).is_some());
        assert!(cache.get(&(0, 0, 1)).is_none());
        assert_eq!(cache.hits.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn file_cache_round_trips_and_leaves_no_file() {
        let dir = tempfile::tempdir().unwrap();
        let cache = FrameCache::new(256, Some(dir.path())).unwrap();
        assert!(cache.insert((0, 0, 0), frame(true)));
        assert!(cache.insert((0, 1, 0), frame(false)));
        assert_eq!(*cache.get(&(0, 0, 0)).unwrap(), *frame(true));
        assert_eq!(*cache.get(&(0, 1, 0)).unwrap(), *frame(false));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        assert!(FrameCache::new(16, Some(&dir.path().join("missing"))).is_err());
    }
}
