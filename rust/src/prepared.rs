//! The prepared cache: frames decoded and resized to the base size (stage 1, `transform`) kept
//! on disk between runs, so that a second run on the same data, and every epoch after the
//! first, read a small file instead of decoding a photograph. Augmentation (stage 2) runs after
//! it, so crops, flips and jitter still vary per epoch.
//!
//! One file per frame, named by a hash of its key: the source file's path, the stream's kind
//! and every stage-1 setting (size, depth and flow scaling). The file holds the whole key, the
//! size and modification time of each source file it was made from, and a CRC of its pixels.
//! A frame is served only when all of them match, so a changed source file is decoded again
//! (and its entry replaced), and a damaged entry (cut short, bits flipped, another
//! key) is decoded again rather than served. Entries are written to a temporary file and
//! renamed, so concurrent runs filling one folder never see half an entry, and the folder's
//! size is bounded: once it holds `budget` bytes, no new entry is written.
//!
//! A source file is stamped (its size and modification time read) once per cache, that is once
//! per loader: a file rewritten while a run reads it is seen by the next run, as the in-memory
//! cache of decoded frames sees it. The entry itself is read on every use, and its CRC checked
//! on the first: an entry is only ever replaced by a rename (another inode), so one whose device,
//! inode, size and times are those of an entry already checked holds the bytes that were
//! checked. (Damage done to an entry on disk during a run, after its first use, is seen by the
//! next run.)

use std::collections::{HashMap, HashSet};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{OnceLock, RwLock};
use std::time::UNIX_EPOCH;

use crate::error::{LoaderError, Result};
use crate::index::StreamKind;
use crate::transform::{PlanarFrame, Planes, TransformConfig};

/// The first bytes of an entry; the digit is the format's version.
const MAGIC: &[u8; 8] = b"CMPSPRP1";
/// File name suffix of entries.
const SUFFIX: &str = "prep";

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
    /// The 256 subfolders, opened once each as they are first found: entries are opened
    /// relative to them (`openat`), not by a path walked from the root every time.
    subdirs: Vec<OnceLock<fs::File>>,
    /// Each source's stamp when this cache first looked (by a hash of its path): a stat is a
    /// path walk, about a tenth of reading an entry.
    stamps: RwLock<HashMap<u64, Option<Stamp>>>,
    /// The entries whose CRC this cache has checked, by a hash of their file's identity.
    checked: RwLock<HashSet<u64>>,
    pub stats: PreparedStats,
}

/// What identifies one source file's state: its size and modification time (ns).
type Stamp = (u64, i128);

/// The size and modification time of `path` now.
fn stamp(path: &Path) -> Option<Stamp> {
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

/// What names one frame's entry: its key (kind, settings, extra, sources), and the sources whose
/// stamps it holds.
#[derive(Debug)]
pub struct EntryKey {
    key: String,
    sources: Vec<PathBuf>,
    kind: StreamKind,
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
            subdirs: (0..256).map(|_| OnceLock::new()).collect(),
            stamps: RwLock::default(),
            checked: RwLock::default(),
            stats: PreparedStats::default(),
        })
    }

    /// `path`'s stamp as this cache first saw it (`None`: it could not be read).
    fn stamp(&self, path: &Path) -> Option<Stamp> {
        let id = fnv1a(path.as_os_str().as_encoded_bytes());
        if let Some(&kept) = self.stamps.read().ok()?.get(&id) {
            return kept;
        }
        let now = stamp(path);
        if let Ok(mut map) = self.stamps.write() {
            map.insert(id, now);
        }
        now
    }

    /// The entry of a frame of kind `kind` made from `sources` (its files; a derived frame names
    /// every file it is computed from) and `extra` (what else it depends on): built once per
    /// frame, for `get` and, on a miss, `put`.
    pub fn entry(&self, sources: Vec<PathBuf>, kind: StreamKind, extra: &str) -> EntryKey {
        let mut key = format!("{}|{}|{extra}", kind.name(), self.settings);
        for s in &sources {
            // Absolute paths: two datasets' `P000/image_left/000000_left.png` are other frames.
            let full = std::path::absolute(s).unwrap_or_else(|_| s.clone());
            key.push('|');
            key.push_str(&full.to_string_lossy());
        }
        EntryKey { key, sources, kind }
    }

    /// The entry's subfolder (the hash's top byte) and file name.
    fn entry_name(key: &str) -> (usize, String) {
        let h = fnv1a(key.as_bytes());
        ((h >> 56) as usize, format!("{h:016x}.{SUFFIX}"))
    }

    fn entry_path(&self, key: &str) -> PathBuf {
        let (sub, name) = Self::entry_name(key);
        self.dir.join(format!("{sub:02x}")).join(name)
    }

    /// The entry of `key`, opened for reading (`None`: there is none).
    fn open_entry(&self, key: &str) -> Option<fs::File> {
        use std::os::fd::{AsRawFd, FromRawFd};
        let (sub, name) = Self::entry_name(key);
        let slot = self.subdirs.get(sub)?;
        let dir = match slot.get() {
            Some(dir) => dir,
            // Not kept until it exists: another run may create it later.
            None => {
                let dir = fs::File::open(self.dir.join(format!("{sub:02x}"))).ok()?;
                slot.get_or_init(|| dir)
            }
        };
        let name = std::ffi::CString::new(name).ok()?;
        // SAFETY: a valid directory descriptor and a NUL-terminated name; the descriptor
        // returned is owned by the File made from it.
        let fd = unsafe {
            libc::openat(
                dir.as_raw_fd(),
                name.as_ptr(),
                libc::O_RDONLY | libc::O_CLOEXEC,
            )
        };
        // SAFETY: `fd` is a descriptor just opened, owned by nothing else.
        (fd >= 0).then(|| unsafe { fs::File::from_raw_fd(fd) })
    }

    /// The prepared frame of `entry`, if a sound one made from its sources as they are now exists.
    pub fn get(&self, entry: &EntryKey) -> Option<PlanarFrame> {
        let EntryKey { key, sources, kind } = entry;
        let outcome = match self.open_entry(key) {
            None => Err(Miss::Stale),
            Some(file) => read_entry(file, key, sources, *kind, &self.checked, |s| self.stamp(s)),
        };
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

    /// Writes `frame` as `entry`, unless the folder is full.
    /// (A source rewritten with the same size within the filesystem's timestamp resolution is
    /// indistinguishable; any other change makes the entry stale.)
    ///
    /// # Errors
    /// `Io` naming the entry when it cannot be written (a full disk); the frame itself is fine,
    /// so a caller may go on without the cache.
    pub fn put(&self, entry: &EntryKey, frame: &PlanarFrame) -> Result<()> {
        let EntryKey { key, sources, .. } = entry;
        let stamps: Option<Vec<Stamp>> = sources.iter().map(|s| self.stamp(s)).collect();
        let Some(stamps) = stamps else {
            return Ok(()); // a source vanished: nothing to vouch for
        };
        let (pixels, float): (&[u8], bool) = match &frame.data {
            Planes::U8(v) => (v, false),
            Planes::F32(v) => (bytemuck::cast_slice(v), true),
        };
        let head_len = header_len(key, stamps.len());
        let mut out = Vec::with_capacity(head_len + pixels.len());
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
        // The reader takes the header's length from the key alone (`read_entry`).
        debug_assert_eq!(out.len(), head_len);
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
        let path = self.entry_path(key);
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

/// The length of the header of an entry of `key` made from `sources` files.
fn header_len(key: &str, sources: usize) -> usize {
    // magic, key length, key, source count, (size, mtime) per source, c h w, float, length, CRC
    MAGIC.len() + 4 + key.len() + 4 + 24 * sources + 12 + 1 + 8 + 4
}

/// Fills `parts` (each a pointer and a length) from `file` in order, in as few `readv` calls as
/// the kernel allows (one, for a regular file read whole); false when the file ends first or a
/// read fails.
///
/// # Safety
/// Each part must be writable for its length, and no part may overlap another.
unsafe fn read_parts(file: &fs::File, parts: &mut [(*mut u8, usize)]) -> bool {
    use std::os::fd::AsRawFd;
    let mut first = 0;
    while first < parts.len() {
        let iov: Vec<libc::iovec> = parts[first..]
            .iter()
            .map(|&(p, n)| libc::iovec {
                iov_base: p.cast(),
                iov_len: n,
            })
            .collect();
        // SAFETY: the caller's promise; the kernel writes at most each part's length into it.
        let got = unsafe { libc::readv(file.as_raw_fd(), iov.as_ptr(), iov.len() as libc::c_int) };
        let mut got = match got {
            n if n > 0 => n as usize,
            0 => return false,
            _ if std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted => 0,
            _ => return false,
        };
        // Skip what was filled; a part filled in part goes on from where it stopped.
        while first < parts.len() && got > 0 {
            let (p, n) = parts[first];
            if got >= n {
                got -= n;
                first += 1;
            } else {
                // SAFETY: `got < n`: still inside the part.
                parts[first] = (unsafe { p.add(got) }, n - got);
                got = 0;
            }
        }
        while first < parts.len() && parts[first].1 == 0 {
            first += 1;
        }
    }
    true
}

/// A buffer of `n` values whose bytes `file` gives after `head` (one `readv` for both), not
/// zeroed first; `None` when the file has fewer.
fn read_with_head<T: bytemuck::Pod>(file: &fs::File, head: &mut [u8], n: usize) -> Option<Vec<T>> {
    let mut v = Vec::<T>::with_capacity(n);
    let pixels = v.spare_capacity_mut().as_mut_ptr().cast::<u8>();
    let mut parts = [
        (head.as_mut_ptr(), head.len()),
        (pixels, n * std::mem::size_of::<T>()),
    ];
    // SAFETY: `head` is borrowed mutably and `v` has room for `n` values: two writable,
    // separate buffers of those lengths.
    if !unsafe { read_parts(file, &mut parts) } {
        return None;
    }
    // SAFETY: every byte of the `n` values was written by the read (any bit pattern is a
    // value of a Pod type).
    unsafe { v.set_len(n) };
    Some(v)
}

/// The frame of the entry open in `file`, if it is a sound entry of `key` made from `sources`
/// as they are now (`now` gives a source's stamp; the CRC is checked unless `checked` holds the
/// file's identity, which is added once it is). The file's size says how many pixel bytes
/// follow the header (whose length the key fixes), and `kind` whether they are float32, so the
/// header and the pixels come in one read, the pixels straight into the frame's buffer (the
/// kernel's copy, into memory not zeroed first).
fn read_entry(
    file: fs::File,
    key: &str,
    sources: &[PathBuf],
    kind: StreamKind,
    checked: &RwLock<HashSet<u64>>,
    now: impl Fn(&Path) -> Option<Stamp>,
) -> std::result::Result<PlanarFrame, Miss> {
    use std::os::unix::fs::MetadataExt;
    let meta = file.metadata().map_err(|_| Miss::Damaged)?;
    let total = meta.len();
    let identity = [
        meta.dev(),
        meta.ino(),
        total,
        meta.mtime() as u64,
        meta.mtime_nsec() as u64,
        meta.ctime() as u64,
        meta.ctime_nsec() as u64,
    ];
    let identity = fnv1a(bytemuck::cast_slice(&identity));
    let head_len = header_len(key, sources.len());
    let Some(bytes) = usize::try_from(total)
        .ok()
        .and_then(|t| t.checked_sub(head_len))
    else {
        return Err(Miss::Damaged);
    };
    let float = kind.is_float();
    let size = if float { 4 } else { 1 };
    if bytes % size != 0 || bytes > crate::decode::Limits::get().max_frame_bytes {
        return Err(Miss::Damaged);
    }
    let n = bytes / size;
    let mut head = vec![0u8; head_len];
    let data = if float {
        read_with_head::<f32>(&file, &mut head, n).map(Planes::F32)
    } else {
        read_with_head::<u8>(&file, &mut head, n).map(Planes::U8)
    };
    let data = data.ok_or(Miss::Damaged)?;
    let h = parse_header(&head, key, sources, now)?;
    let pixels: &[u8] = match &data {
        Planes::U8(v) => v,
        Planes::F32(v) => bytemuck::cast_slice(v),
    };
    let (c, hh, w) = h.shape;
    let consistent = h.offset == head_len
        && h.float == float
        && c.checked_mul(hh).and_then(|x| x.checked_mul(w)) == Some(n);
    if !consistent {
        return Err(Miss::Damaged);
    }
    if !checked.read().is_ok_and(|c| c.contains(&identity)) {
        if crc32fast::hash(pixels) != h.crc {
            return Err(Miss::Damaged);
        }
        if let Ok(mut c) = checked.write() {
            c.insert(identity);
        }
    }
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

/// The header at the start of `bytes`, if it is one of `key` made from `sources` as they are now
/// (`now` gives a source's stamp).
fn parse_header(
    bytes: &[u8],
    key: &str,
    sources: &[PathBuf],
    now: impl Fn(&Path) -> Option<Stamp>,
) -> std::result::Result<Header, Miss> {
    let mut f = Fields { bytes, at: 0 };
    if f.take(8) != Some(MAGIC) {
        return Err(Miss::Damaged);
    }
    let stored_key = f
        .u32()
        .and_then(|n| f.take(n as usize))
        .ok_or(Miss::Damaged)?;
    if stored_key != key.as_bytes() {
        // Another key under the same name (a hash collision): not this frame's entry.
        return Err(Miss::Stale);
    }
    let fields = (|| {
        let n = f.u32()? as usize;
        let mut stamps = Vec::with_capacity(n.min(16));
        for _ in 0..n {
            stamps.push((f.u64()?, f.i128()?));
        }
        let (c, h, w) = (f.u32()? as usize, f.u32()? as usize, f.u32()? as usize);
        let float = f.take(1)?[0] != 0;
        let len = f.u64()? as usize;
        let crc = f.u32()?;
        Some((stamps, (c, h, w), float, len, crc))
    })();
    let (stamps, shape, float, len, crc) = fields.ok_or(Miss::Damaged)?;
    let expected = shape
        .0
        .checked_mul(shape.1)
        .and_then(|n| n.checked_mul(shape.2))
        .and_then(|n| n.checked_mul(if float { 4 } else { 1 }));
    if expected != Some(len) {
        return Err(Miss::Damaged);
    }
    let current = stamps.len() == sources.len()
        && stamps
            .iter()
            .zip(sources)
            .all(|(&kept, s)| now(s) == Some(kept));
    if !current {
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

    /// A cache in `dir`'s `prep` folder, with the default transform.
    fn open(dir: &Path, budget: u64) -> PreparedCache {
        PreparedCache::open(&dir.join("prep"), budget, &TransformConfig::default()).unwrap()
    }

    /// `cache`'s frame of `sources` as a `kind` frame.
    fn get(cache: &PreparedCache, sources: &[PathBuf], kind: StreamKind) -> Option<PlanarFrame> {
        cache.get(&cache.entry(sources.to_vec(), kind, ""))
    }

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
        let cache = open(dir.path(), 1 << 20);
        let sources = [source.clone()];
        assert!(get(&cache, &sources, StreamKind::Image).is_none());
        cache
            .put(
                &cache.entry(sources.to_vec(), StreamKind::Image, ""),
                &frame(3),
            )
            .unwrap();
        assert_eq!(get(&cache, &sources, StreamKind::Image), Some(frame(3)));
        // Another kind or setting is another key.
        assert!(get(&cache, &sources, StreamKind::Gray).is_none());
        // A damaged entry: counted, not served.
        let entry = cache.entry_path(&cache.entry(sources.to_vec(), StreamKind::Image, "").key);
        // (Written beside it and renamed over it: another inode, as a replaced entry is. Damage
        // in place is seen by the next run: see the test below.)
        let replace = |bytes: &[u8]| {
            let tmp = entry.with_extension("tmp");
            fs::write(&tmp, bytes).unwrap();
            fs::rename(&tmp, &entry).unwrap();
        };
        let mut bytes = fs::read(&entry).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x55;
        replace(&bytes);
        assert!(get(&cache, &sources, StreamKind::Image).is_none());
        assert_eq!(cache.stats.damaged.load(Ordering::Relaxed), 1);
        // Cut short (in the header, in the pixels) or one byte too long: damaged.
        let sound = {
            bytes[last] ^= 0x55;
            bytes
        };
        for cut in [
            &sound[..20],
            &sound[..sound.len() - 1],
            &[&sound[..], &[0]].concat(),
        ] {
            replace(cut);
            assert!(get(&cache, &sources, StreamKind::Image).is_none());
        }
        assert_eq!(cache.stats.damaged.load(Ordering::Relaxed), 4);
        replace(&sound);
        assert_eq!(get(&cache, &sources, StreamKind::Image), Some(frame(3)));
        // A source of another size: stale for the next loader (this one stamped it already).
        fs::write(&source, b"second version").unwrap();
        assert_eq!(get(&cache, &sources, StreamKind::Image), Some(frame(3)));
        let next = open(dir.path(), 1 << 20);
        assert!(get(&next, &sources, StreamKind::Image).is_none());
        assert_eq!(next.stats.damaged.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn a_checked_entry_damaged_in_place_is_caught_by_the_next_run() {
        let dir = tempfile::tempdir().unwrap();
        let source = dir.path().join("a.npy");
        fs::write(&source, b"x").unwrap();
        let float = PlanarFrame {
            channels: 2,
            height: 3,
            width: 4,
            data: Planes::F32((0..24).map(|i| i as f32 * 0.5 - 3.0).collect()),
        };
        let sources = [source];
        let cache = open(dir.path(), 1 << 20);
        cache
            .put(&cache.entry(sources.to_vec(), StreamKind::Flow, ""), &float)
            .unwrap();
        assert_eq!(get(&cache, &sources, StreamKind::Flow), Some(float.clone()));
        let entry = cache.entry_path(&cache.entry(sources.to_vec(), StreamKind::Flow, "").key);
        let mut bytes = fs::read(&entry).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x01;
        fs::write(&entry, &bytes).unwrap();
        let next = open(dir.path(), 1 << 20);
        assert!(get(&next, &sources, StreamKind::Flow).is_none());
        assert_eq!(next.stats.damaged.load(Ordering::Relaxed), 1);
    }

    #[test]
    fn nothing_is_written_past_the_budget() {
        let dir = tempfile::tempdir().unwrap();
        let cache = open(dir.path(), 300);
        for i in 0..10 {
            let source = dir.path().join(format!("{i}.png"));
            fs::write(&source, b"x").unwrap();
            cache
                .put(&cache.entry(vec![source], StreamKind::Image, ""), &frame(i))
                .unwrap();
        }
        let written = cache.stats.written.load(Ordering::Relaxed);
        assert!((1..10).contains(&written), "{written}");
        assert!(folder_bytes(&dir.path().join("prep")) <= 300);
    }
}
