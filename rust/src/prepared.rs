//! The prepared cache: frames decoded and resized to the base size (stage 1, `transform`) kept
//! on disk between runs, so that a second run on the same data, and every epoch after the
//! first, read a small file instead of decoding a photograph. Augmentation (stage 2) runs after
//! it, so crops, flips and jitter still vary per epoch.
//!
//! One file per frame, named by a hash of its key: the source file's path, the stream's kind
//! and every stage-1 setting (size, depth and flow scaling). The file holds the whole key, the
//! size and modification time of each source file it was made from, and a CRC of its pixels.
//! A frame is served only when all of them match, so a changed source file is decoded again
//! (and its entry rewritten in place), and a damaged entry (cut short, bits flipped, another
//! key) is decoded again rather than served. Entries are written to a temporary file and
//! renamed, so concurrent runs filling one folder never see half an entry, and the folder's
//! size is bounded: once it holds `budget` bytes, no new entry is written.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::UNIX_EPOCH;

use crate::error::{LoaderError, Result};
use crate::index::StreamKind;
use crate::transform::{PlanarFrame, Planes, TransformConfig};

/// The first bytes of an entry; the digit is the format's version.
const MAGIC: &[u8; 8] = b"CMPSPRP1";
/// File name suffix of entries.
const SUFFIX: &str = "prep";
/// Bound on a key's length in a file (a longer one is damage, not a key).
const MAX_KEY: usize = 1 << 16;

/// Counters of one loader's use of the prepared cache.
#[derive(Debug, Default)]
pub struct PreparedStats {
    pub hits: AtomicUsize,
    pub misses: AtomicUsize,
    pub written: AtomicUsize,
    /// Entries found damaged (and decoded again).
    pub damaged: AtomicUsize,
}

/// A folder of prepared frames (see the module's documentation).
#[derive(Debug)]
pub struct PreparedCache {
    dir: PathBuf,
    budget: u64,
    /// Bytes in the folder: what was there when it was opened, plus what this loader wrote.
    used: AtomicU64,
    /// The stage-1 settings, part of every key.
    settings: String,
    pub stats: PreparedStats,
}

/// What identifies one source file's state: its size and modification time (ns).
fn stamp(path: &Path) -> Option<(u64, i128)> {
    let meta = fs::metadata(path).ok()?;
    let mtime = meta.modified().ok()?;
    let ns = match mtime.duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_nanos() as i128,
        Err(e) => -(e.duration().as_nanos() as i128),
    };
    Some((meta.len(), ns))
}

/// FNV-1a, 64 bits: a stable name for a key (the key itself is checked in the file).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn folder_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    let Ok(subs) = fs::read_dir(dir) else {
        return 0;
    };
    for sub in subs.flatten() {
        if let Ok(files) = fs::read_dir(sub.path()) {
            for f in files.flatten() {
                total += f.metadata().map_or(0, |m| m.len());
            }
        }
    }
    total
}

/// Reads little-endian fields from an entry's bytes.
struct Fields<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let out = self.bytes.get(self.at..self.at.checked_add(n)?)?;
        self.at += n;
        Some(out)
    }
    fn u32(&mut self) -> Option<u32> {
        Some(u32::from_le_bytes(self.take(4)?.try_into().ok()?))
    }
    fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    fn i128(&mut self) -> Option<i128> {
        Some(i128::from_le_bytes(self.take(16)?.try_into().ok()?))
    }
}

/// Why an entry is not served.
enum Miss {
    /// Absent, or made from another state of its sources: decode (and write it again).
    Stale,
    /// Not an entry this format can read: decode, count it, write it again.
    Damaged,
}

impl PreparedCache {
    /// The prepared cache in `dir` (created if needed) for frames made with `transform`'s
    /// stage-1 settings, holding at most `budget` bytes.
    ///
    /// # Errors
    /// `Io` naming `dir` when it cannot be created.
    pub fn open(dir: &Path, budget: u64, transform: &TransformConfig) -> Result<PreparedCache> {
        fs::create_dir_all(dir).map_err(|e| LoaderError::io(dir, e))?;
        let (bh, bw) = transform.base_size();
        let settings = format!(
            "base={bh}x{bw};depth={},{:08x},{:?};flow={:08x};finite={}",
            transform.depth_mode.name(),
            transform.depth_scale.to_bits(),
            transform.depth_max.map(f32::to_bits),
            transform.flow_scale.to_bits(),
            transform.check_finite,
        );
        Ok(PreparedCache {
            dir: dir.to_path_buf(),
            budget,
            used: AtomicU64::new(folder_bytes(dir)),
            settings,
            stats: PreparedStats::default(),
        })
    }

    /// The key of a frame of kind `kind` made from `sources` (its files; a derived frame names
    /// every file it is computed from) and `extra` (what else it depends on).
    fn key(&self, sources: &[PathBuf], kind: StreamKind, extra: &str) -> String {
        let mut key = format!("{}|{}|{extra}", kind.name(), self.settings);
        for s in sources {
            // Absolute paths: two datasets' `P000/image_left/000000_left.png` are other frames.
            let full = std::path::absolute(s).unwrap_or_else(|_| s.clone());
            key.push('|');
            key.push_str(&full.to_string_lossy());
        }
        key
    }

    fn entry_path(&self, key: &str) -> PathBuf {
        let h = fnv1a(key.as_bytes());
        self.dir
            .join(format!("{:02x}", h >> 56))
            .join(format!("{h:016x}.{SUFFIX}"))
    }

    /// The prepared frame, if a sound entry made from the sources as they are now exists.
    pub fn get(&self, sources: &[PathBuf], kind: StreamKind, extra: &str) -> Option<PlanarFrame> {
        let key = self.key(sources, kind, extra);
        let outcome = read_entry(&self.entry_path(&key), &key, sources);
        let counter = match &outcome {
            Ok(_) => &self.stats.hits,
            Err(Miss::Stale) => &self.stats.misses,
            Err(Miss::Damaged) => {
                self.stats.misses.fetch_add(1, Ordering::Relaxed);
                &self.stats.damaged
            }
        };
        counter.fetch_add(1, Ordering::Relaxed);
        outcome.ok()
    }

    /// Writes `frame` as the entry of (`sources`, `kind`, `extra`), unless the folder is full.
    /// (A source rewritten with the same size within the filesystem's timestamp resolution is
    /// indistinguishable; any other change makes the entry stale.)
    ///
    /// # Errors
    /// `Io` naming the entry when it cannot be written (a full disk); the frame itself is fine,
    /// so a caller may go on without the cache.
    pub fn put(
        &self,
        sources: &[PathBuf],
        kind: StreamKind,
        extra: &str,
        frame: &PlanarFrame,
    ) -> Result<()> {
        let key = self.key(sources, kind, extra);
        let stamps: Option<Vec<(u64, i128)>> = sources.iter().map(|s| stamp(s)).collect();
        let Some(stamps) = stamps else {
            return Ok(()); // a source vanished: nothing to vouch for
        };
        let (pixels, float): (&[u8], bool) = match &frame.data {
            Planes::U8(v) => (v, false),
            Planes::F32(v) => (bytemuck::cast_slice(v), true),
        };
        let mut out = Vec::with_capacity(64 + key.len() + 24 * stamps.len() + pixels.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(key.len() as u32).to_le_bytes());
        out.extend_from_slice(key.as_bytes());
        out.extend_from_slice(&(stamps.len() as u32).to_le_bytes());
        for (len, mtime) in &stamps {
            out.extend_from_slice(&len.to_le_bytes());
            out.extend_from_slice(&mtime.to_le_bytes());
        }
        for d in [frame.channels, frame.height, frame.width] {
            out.extend_from_slice(&(d as u32).to_le_bytes());
        }
        out.push(u8::from(float));
        out.extend_from_slice(&(pixels.len() as u64).to_le_bytes());
        out.extend_from_slice(&crc32fast::hash(pixels).to_le_bytes());
        out.extend_from_slice(pixels);
        let size = out.len() as u64;
        if self
            .used
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |u| {
                (u + size <= self.budget).then_some(u + size)
            })
            .is_err()
        {
            return Ok(());
        }
        let path = self.entry_path(&key);
        write_atomic(&path, &out)?;
        self.stats.written.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }
}

/// Writes `bytes` to a temporary file beside `path` and renames it over `path`.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    static SEQUENCE: AtomicU64 = AtomicU64::new(0);
    let dir = path.parent().unwrap_or(Path::new("."));
    fs::create_dir_all(dir).map_err(|e| LoaderError::io(dir, e))?;
    let tmp = dir.join(format!(
        ".tmp-{}-{}",
        std::process::id(),
        SEQUENCE.fetch_add(1, Ordering::Relaxed)
    ));
    let written = fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes))
        .and_then(|()| fs::rename(&tmp, path));
    written.map_err(|e| {
        let _ = fs::remove_file(&tmp);
        LoaderError::io(path, e)
    })
}

/// Bytes read first: an entry's header (its key is a path and a few settings) and, for small
/// frames, the whole entry.
const HEAD: usize = 4096;

/// The frame of the entry at `path`, if it is a sound entry of `key` made from `sources` as they
/// are now. The pixels are read straight into the frame's buffer (one copy, the kernel's).
fn read_entry(
    path: &Path,
    key: &str,
    sources: &[PathBuf],
) -> std::result::Result<PlanarFrame, Miss> {
    use std::io::Read;
    let mut file = fs::File::open(path).map_err(|_| Miss::Stale)?;
    let mut head = vec![0u8; HEAD];
    let mut got = 0;
    while got < HEAD {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return Err(Miss::Damaged),
        }
    }
    head.truncate(got);
    let h = parse_header(&head, key, sources)?;
    let (c, hh, w) = h.shape;
    let n = c * hh * w;
    // The pixels in `head` already, then the rest from the file.
    let already = head.len() - h.offset;
    let mut fill = |dst: &mut [u8]| -> std::result::Result<(), Miss> {
        if dst.len() < already {
            return Err(Miss::Damaged); // more bytes than the header says: not this format
        }
        dst[..already].copy_from_slice(&head[h.offset..]);
        file.read_exact(&mut dst[already..])
            .map_err(|_| Miss::Damaged)?;
        let mut probe = [0u8; 1];
        if !matches!(file.read(&mut probe), Ok(0)) {
            return Err(Miss::Damaged);
        }
        if crc32fast::hash(dst) != h.crc {
            return Err(Miss::Damaged);
        }
        Ok(())
    };
    let data = if h.float {
        let mut v = vec![0f32; n];
        fill(bytemuck::cast_slice_mut(&mut v))?;
        Planes::F32(v)
    } else {
        let mut v = vec![0u8; n];
        fill(&mut v)?;
        Planes::U8(v)
    };
    Ok(PlanarFrame {
        channels: c,
        height: hh,
        width: w,
        data,
    })
}

/// What an entry's header says about its pixels.
struct Header {
    shape: (usize, usize, usize),
    float: bool,
    crc: u32,
    /// Where the pixels start.
    offset: usize,
}

/// The header at the start of `bytes`, if it is one of `key` made from `sources` as they are now.
fn parse_header(bytes: &[u8], key: &str, sources: &[PathBuf]) -> std::result::Result<Header, Miss> {
    let mut f = Fields { bytes, at: 0 };
    let fields = (|| {
        if f.take(8)? != MAGIC {
            return None;
        }
        let key_len = f.u32()? as usize;
        if key_len > MAX_KEY {
            return None;
        }
        let stored_key = f.take(key_len)?;
        let n = f.u32()? as usize;
        let mut stamps = Vec::with_capacity(n.min(16));
        for _ in 0..n {
            stamps.push((f.u64()?, f.i128()?));
        }
        let (c, h, w) = (f.u32()? as usize, f.u32()? as usize, f.u32()? as usize);
        let float = f.take(1)?[0] != 0;
        let len = f.u64()? as usize;
        let crc = f.u32()?;
        Some((stored_key, stamps, (c, h, w), float, len, crc))
    })();
    let (stored_key, stamps, shape, float, len, crc) = fields.ok_or(Miss::Damaged)?;
    if stored_key != key.as_bytes() {
        // Another key under the same name (a hash collision): not this frame's entry.
        return Err(Miss::Stale);
    }
    let expected = shape
        .0
        .checked_mul(shape.1)
        .and_then(|n| n.checked_mul(shape.2))
        .and_then(|n| n.checked_mul(if float { 4 } else { 1 }));
    if expected != Some(len) || len > crate::decode::Limits::get().max_frame_bytes {
        return Err(Miss::Damaged);
    }
    let now: Option<Vec<(u64, i128)>> = sources.iter().map(|s| stamp(s)).collect();
    if now.as_deref() != Some(&stamps[..]) {
        return Err(Miss::Stale);
    }
    Ok(Header {
        shape,
        float,
        crc,
        offset: f.at,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seed: u8) -> PlanarFrame {
        PlanarFrame {
            channels: 3,
            height: 4,
            width: 5,
            data: Planes::U8((0..60).map(|i| (i as u8).wrapping_mul(seed)).collect()),
        }
    }

    #[test]
    fn a_hit_then_a_miss_once_the_source_changes_and_damage_is_not_served() {
        let dir = tempfile::tempdir().unwrap();
        let source = dir.path().join("a.png");
        fs::write(&source, b"first").unwrap();
        let cache = PreparedCache::open(
            &dir.path().join("prep"),
            1 << 20,
            &TransformConfig::default(),
        )
        .unwrap();
        let sources = [source.clone()];
        assert!(cache.get(&sources, StreamKind::Image, "").is_none());
        cache
            .put(&sources, StreamKind::Image, "", &frame(3))
            .unwrap();
        assert_eq!(cache.get(&sources, StreamKind::Image, ""), Some(frame(3)));
        // Another kind or setting is another key.
        assert!(cache.get(&sources, StreamKind::Gray, "").is_none());
        // A damaged entry: counted, not served.
        let entry = cache.entry_path(&cache.key(&sources, StreamKind::Image, ""));
        let mut bytes = fs::read(&entry).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x55;
        fs::write(&entry, &bytes).unwrap();
        assert!(cache.get(&sources, StreamKind::Image, "").is_none());
        assert_eq!(cache.stats.damaged.load(Ordering::Relaxed), 1);
        fs::write(&entry, &bytes[..20]).unwrap();
        assert!(cache.get(&sources, StreamKind::Image, "").is_none());
        // A source of another size: stale.
        cache
            .put(&sources, StreamKind::Image, "", &frame(3))
            .unwrap();
        fs::write(&source, b"second version").unwrap();
        assert!(cache.get(&sources, StreamKind::Image, "").is_none());
    }

    #[test]
    fn nothing_is_written_past_the_budget() {
        let dir = tempfile::tempdir().unwrap();
        let cache = PreparedCache::open(&dir.path().join("prep"), 300, &TransformConfig::default())
            .unwrap();
        for i in 0..10 {
            let source = dir.path().join(format!("{i}.png"));
            fs::write(&source, b"x").unwrap();
            cache
                .put(&[source], StreamKind::Image, "", &frame(i))
                .unwrap();
        }
        let written = cache.stats.written.load(Ordering::Relaxed);
        assert!((1..10).contains(&written), "{written}");
        assert!(folder_bytes(&dir.path().join("prep")) <= 300);
    }
}
