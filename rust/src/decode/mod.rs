//! PNG, JPEG and `.npy` bytes to typed pixel buffers; nothing else (no resizing, no colour
//! conversion beyond what the format needs to yield RGB). This module holds the limits, the
//! pixel types and the dispatch by extension; each format is its own file, and reading within
//! the limits is `files.rs`.

mod files;
mod jpeg;
mod npy;
mod png;
pub(crate) mod png_fast;

use files::open_regular;
pub use files::{read_into, read_into_limited};
use jpeg::decode_jpeg;
pub use npy::encode_npy;
use npy::{decode_npy, read_npy_into};
use png::decode_png;
pub use png::encode_png;

use std::path::Path;
use std::sync::OnceLock;

use crate::error::{LoaderError, Result};
use crate::page_buf::PageBuf;

/// Caps on what one file may make the loader read or allocate, checked before anything is
/// allocated, so that a header that lies (a 74-byte PNG claiming 100000x100000) or a file that
/// never ends (`/dev/zero`) is an error naming the file, not an aborted process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Bytes of one file read from disk (`COMPASS_MAX_FILE_BYTES`, default 1 GiB).
    pub max_file_bytes: u64,
    /// Bytes of one decoded frame, any dtype (`COMPASS_MAX_FRAME_BYTES`, default 1 GiB: a
    /// 16384x16384 RGBA float frame).
    pub max_frame_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_file_bytes: 1 << 30,
            max_frame_bytes: 1 << 30,
        }
    }
}

impl Limits {
    /// The process's limits: the defaults, raised or lowered by the environment variables
    /// `COMPASS_MAX_FILE_BYTES` and `COMPASS_MAX_FRAME_BYTES` (read once).
    pub fn get() -> Limits {
        static LIMITS: OnceLock<Limits> = OnceLock::new();
        *LIMITS.get_or_init(|| {
            let read = |name: &str| {
                std::env::var(name)
                    .ok()
                    .and_then(|v| v.trim().parse::<u64>().ok())
            };
            let d = Limits::default();
            Limits {
                max_file_bytes: read("COMPASS_MAX_FILE_BYTES").unwrap_or(d.max_file_bytes),
                max_frame_bytes: read("COMPASS_MAX_FRAME_BYTES")
                    .and_then(|v| usize::try_from(v).ok())
                    .unwrap_or(d.max_frame_bytes),
            }
        })
    }

    /// Checks that a frame of `dims` samples of `itemsize` bytes fits, with overflow-safe
    /// arithmetic; `what` says where the dimensions came from.
    pub fn check_frame(
        &self,
        path: &Path,
        what: &str,
        dims: &[usize],
        itemsize: usize,
    ) -> Result<usize> {
        let bytes = dims
            .iter()
            .try_fold(itemsize, |acc, &d| acc.checked_mul(d))
            .filter(|&b| b <= self.max_frame_bytes);
        bytes.ok_or_else(|| {
            let shape: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
            LoaderError::content(
                path,
                format!(
                    "{what} {} ({itemsize}-byte samples) is over the limit of {} bytes per frame \
                     (raise COMPASS_MAX_FRAME_BYTES if the file is right)",
                    shape.join("x"),
                    self.max_frame_bytes
                ),
            )
        })
    }
}

/// Decoded samples, interleaved height x width x channels.
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

impl Pixels {
    pub fn len(&self) -> usize {
        match self {
            Pixels::U8(v) => v.len(),
            Pixels::U16(v) => v.len(),
            Pixels::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn dtype_name(&self) -> &'static str {
        match self {
            Pixels::U8(_) => "uint8",
            Pixels::U16(_) => "uint16",
            Pixels::F32(_) => "float32",
        }
    }
}

/// One decoded image or array: `height x width x channels`, interleaved (HWC).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub pixels: Pixels,
}

/// Borrowed decoded samples: what the hot path works on, so that buffers are reused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PixelsRef<'a> {
    U8(&'a [u8]),
    U16(&'a [u16]),
    F32(&'a [f32]),
}

impl PixelsRef<'_> {
    pub fn dtype_name(&self) -> &'static str {
        match self {
            PixelsRef::U8(_) => "uint8",
            PixelsRef::U16(_) => "uint16",
            PixelsRef::F32(_) => "float32",
        }
    }
}

/// A decoded frame that borrows its samples (from a [`Scratch`] or a [`Frame`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRef<'a> {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub pixels: PixelsRef<'a>,
}

impl Frame {
    pub fn as_ref(&self) -> FrameRef<'_> {
        FrameRef {
            height: self.height,
            width: self.width,
            channels: self.channels,
            pixels: match &self.pixels {
                Pixels::U8(v) => PixelsRef::U8(v),
                Pixels::U16(v) => PixelsRef::U16(v),
                Pixels::F32(v) => PixelsRef::F32(v),
            },
        }
    }
}

impl FrameRef<'_> {
    pub fn to_owned(&self) -> Frame {
        Frame {
            height: self.height,
            width: self.width,
            channels: self.channels,
            pixels: match self.pixels {
                PixelsRef::U8(v) => Pixels::U8(v.to_vec()),
                PixelsRef::U16(v) => Pixels::U16(v.to_vec()),
                PixelsRef::F32(v) => Pixels::F32(v.to_vec()),
            },
        }
    }
}

/// Buffers reused from frame to frame by one worker thread. Reading into fresh multi-megabyte
/// allocations costs a page fault per 4 KiB each time (a 2.4 MB flow file read 8x slower than
/// it decoded); reused buffers cost that once.
///
/// (Mapping files instead of reading them was measured slower: 3.4 against 3.2 ms per
/// RGB + depth + flow frame, the unmapping costing more than the copy it saves.) The read
/// buffer starts on a page: see [`PageBuf`] for why the kernel's copy needs that.
#[derive(Debug, Default)]
pub struct Scratch {
    bytes: PageBuf,
    samples: Samples,
}

/// Output buffers of the decoders.
#[derive(Debug, Default)]
struct Samples {
    u8s: Vec<u8>,
    u16s: Vec<u16>,
    f32s: Vec<f32>,
    /// Scratch of the fast PNG path: the inflated rows, the concatenated IDAT data.
    png_raw: Vec<u8>,
    png_idat: Vec<u8>,
}

/// Reads and decodes `path` using `scratch`'s buffers; the frame borrows them.
///
/// # Errors
/// As [`decode_file`].
pub fn decode_file_into<'a>(path: &Path, scratch: &'a mut Scratch) -> Result<FrameRef<'a>> {
    let Scratch { bytes, samples } = scratch;
    read_file(path, bytes)?;
    decode_slice(path, bytes.as_slice(), samples)
}

/// Reads what decoding `path` needs: a `.npy` up to the end of the data its header describes,
/// any other file whole (within the limits).
fn read_file(path: &Path, buf: &mut PageBuf) -> Result<()> {
    if extension(path) == "npy" {
        read_npy_into(path, buf, &Limits::get())
    } else {
        read_into(path, buf)
    }
}

/// Reads and decodes a file, choosing the decoder by its extension (`.png`, `.jpg`/`.jpeg`,
/// `.npy`).
///
/// # Errors
/// `NotFound`/`Io` when the file cannot be read, `Decode` when its bytes are not valid for the
/// format, `Content` for a `.npy` of an unsupported dtype or layout.
pub fn decode_file(path: &Path) -> Result<Frame> {
    thread_local! {
        /// The read buffer of `decode_file`, kept between calls on a thread: a fresh one of
        /// megabytes each call costs a page fault per 4 KiB (3.7 against 0.5 ms per 2.4 MB flow
        /// file, `benches/decode_speed.py`), which `compass.data.verify` pays per file.
        static READ_BUF: std::cell::RefCell<PageBuf> = std::cell::RefCell::new(PageBuf::default());
    }
    /// A buffer grown past this by a large file is freed rather than kept.
    const KEEP_BYTES: usize = 64 << 20;
    let read_and_decode = |bytes: &mut PageBuf| {
        read_file(path, bytes)?;
        decode_bytes(path, bytes.as_slice())
    };
    READ_BUF.with(|cell| match cell.try_borrow_mut() {
        Ok(mut bytes) => {
            let frame = read_and_decode(&mut bytes);
            if bytes.capacity() > KEEP_BYTES {
                *bytes = PageBuf::default();
            }
            frame
        }
        Err(_) => read_and_decode(&mut PageBuf::default()),
    })
}

/// Decodes `bytes` that were read from `path` (the path chooses the format and names errors).
pub fn decode_bytes(path: &Path, bytes: &[u8]) -> Result<Frame> {
    let mut samples = Samples::default();
    Ok(decode_slice(path, bytes, &mut samples)?.to_owned())
}

fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default()
}

fn decode_slice<'a>(path: &Path, bytes: &'a [u8], out: &'a mut Samples) -> Result<FrameRef<'a>> {
    match extension(path).as_str() {
        "png" => decode_png(path, bytes, out),
        "jpg" | "jpeg" => decode_jpeg(path, bytes, out),
        "npy" => decode_npy(path, bytes, out),
        other => Err(LoaderError::decode(
            path,
            format!("unsupported file extension {other:?} (expected .png, .jpg, .jpeg or .npy)"),
        )),
    }
}

/// What a file's header says it holds, as the decoder would return it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Probe {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub dtype: &'static str,
}

/// The (height, width) of an image or array file, from its header alone.
///
/// # Errors
/// As [`probe`].
pub fn probe_size(path: &Path) -> Result<(usize, usize)> {
    probe(path).map(|p| (p.height, p.width))
}

/// Reads only a file's header (PNG up to its first image data, a `.npy` header; a JPEG is read
/// whole) and checks it as decoding would: a regular file, a frame within the limits, a `.npy`
/// long enough for its shape.
///
/// # Errors
/// `NotFound`/`Io` when it cannot be read, `Decode` for a bad header, `Content` for an
/// unsupported dtype or layout, or a frame over the limits.
pub fn probe(path: &Path) -> Result<Probe> {
    let limits = Limits::get();
    let (file, meta) = open_regular(path, &limits)?;
    match extension(path).as_str() {
        "png" => png::probe(path, file, &limits),
        "npy" => npy::probe(path, file, meta.len(), &limits),
        _ => {
            let f = decode_file(path)?;
            Ok(Probe {
                height: f.height,
                width: f.width,
                channels: f.channels,
                dtype: f.pixels.dtype_name(),
            })
        }
    }
}

fn frame<'a>(
    path: &Path,
    pixels: PixelsRef<'a>,
    h: usize,
    w: usize,
    c: usize,
) -> Result<FrameRef<'a>> {
    let len = match pixels {
        PixelsRef::U8(v) => v.len(),
        PixelsRef::U16(v) => v.len(),
        PixelsRef::F32(v) => v.len(),
    };
    if len != h * w * c {
        return Err(LoaderError::decode(
            path,
            format!("decoded {len} samples, expected {h}x{w}x{c}"),
        ));
    }
    Ok(FrameRef {
        height: h,
        width: w,
        channels: c,
        pixels,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::fs;

    pub(crate) fn f32_bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }
    #[test]
    fn unknown_extension_is_refused() {
        assert!(decode_bytes(Path::new("a.bmp"), b"").is_err());
    }
    /// A PNG whose IHDR claims `w x h` but holds one tiny IDAT (valid chunk CRCs).
    fn lying_png(w: u32, h: u32) -> Vec<u8> {
        let mut png = encode_png(1, 1, 3, &[1, 2, 3]).unwrap();
        // IHDR data starts at byte 16 (8 signature + 4 length + 4 type): width, height.
        png[16..20].copy_from_slice(&w.to_be_bytes());
        png[20..24].copy_from_slice(&h.to_be_bytes());
        let crc = crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        png
    }
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    #[test]
    fn a_header_that_claims_a_huge_frame_is_refused_before_allocating() {
        let err = decode_bytes(Path::new("big.png"), &lying_png(100_000, 100_000))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("big.png")
                && err.contains("100000x100000x3")
                && err.contains("COMPASS_MAX_FRAME_BYTES"),
            "{err}"
        );
        // A shape whose product overflows usize.
        let huge = usize::MAX / 2 + 1;
        let bytes = encode_npy(&[huge, 4, 2], "<f4", &[0; 64]);
        let err = decode_bytes(Path::new("d.npy"), &bytes)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("d.npy") && err.contains("over the limit"),
            "{err}"
        );
        let bytes = encode_npy(&[1 << 20, 1 << 20], "<f2", &[0; 64]);
        assert!(decode_bytes(Path::new("h.npy"), &bytes)
            .unwrap_err()
            .to_string()
            .contains("h.npy"));
        let limits = Limits {
            max_file_bytes: 10,
            max_frame_bytes: 8,
        };
        assert!(limits
            .check_frame(Path::new("x"), "shape", &[2, 2], 2)
            .is_ok());
        assert!(limits
            .check_frame(Path::new("x"), "shape", &[3, 2], 2)
            .is_err());
    }
    #[test]
    fn probe_reads_headers_and_agrees_with_decode() {
        let dir = tempfile::tempdir().unwrap();
        let png = dir.path().join("a.png");
        fs::write(&png, encode_png(5, 3, 3, &[7; 45]).unwrap()).unwrap();
        let p = probe(&png).unwrap();
        assert_eq!((p.height, p.width, p.channels, p.dtype), (3, 5, 3, "uint8"));
        let npy = dir.path().join("d.npy");
        let data = f32_bytes(&[1.0; 12]);
        fs::write(&npy, encode_npy(&[3, 4], "<f4", &data)).unwrap();
        let p = probe(&npy).unwrap();
        let f = decode_file(&npy).unwrap();
        assert_eq!(
            (p.height, p.width, p.channels, p.dtype),
            (f.height, f.width, f.channels, "float32")
        );
        let bytes = encode_npy(&[3, 4], "<f4", &data);
        fs::write(&npy, &bytes[..bytes.len() - 4]).unwrap();
        assert!(probe(&npy).unwrap_err().to_string().contains("truncated"));
        fs::write(dir.path().join("big.png"), lying_png(100_000, 100_000)).unwrap();
        assert!(probe(&dir.path().join("big.png")).is_err());
    }
}
