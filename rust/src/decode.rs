//! PNG, JPEG and `.npy` bytes to typed pixel buffers; nothing else (no resizing, no colour
//! conversion beyond what the format needs to yield RGB).

use std::fs;
use std::io::Cursor;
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

/// Reads `path` into `buf` (reusing its capacity), within the process's [`Limits`].
pub fn read_into(path: &Path, buf: &mut PageBuf) -> Result<()> {
    read_into_limited(path, buf, &Limits::get())
}

/// Reads `path` into `buf`: only a regular file (a FIFO would block, a device never end), and
/// at most `limits.max_file_bytes` of it.
///
/// # Errors
/// `NotFound`/`Io` when it cannot be read, `Content` for a non-regular file or one over the
/// limit.
pub fn read_into_limited(path: &Path, buf: &mut PageBuf, limits: &Limits) -> Result<()> {
    use std::io::Read;
    let (file, meta) = open_regular(path, limits)?;
    buf.clear_for(meta.len());
    // A file that grows while it is read is still cut at the limit.
    let read = buf
        .read_to_end(&mut file.take(limits.max_file_bytes.saturating_add(1)))
        .map_err(|e| LoaderError::io(path, e))?;
    if read as u64 > limits.max_file_bytes {
        return Err(too_large(path, read as u64, limits));
    }
    Ok(())
}

/// Opens `path` if it is a regular file within the file-size limit: checked before opening
/// (following links; opening a FIFO for reading blocks until a writer comes) and again on the
/// open file, in case the path changed in between.
fn open_regular(path: &Path, limits: &Limits) -> Result<(fs::File, fs::Metadata)> {
    check_regular(
        path,
        &fs::metadata(path).map_err(|e| LoaderError::io(path, e))?,
        limits,
    )?;
    let file = fs::File::open(path).map_err(|e| LoaderError::io(path, e))?;
    let meta = file.metadata().map_err(|e| LoaderError::io(path, e))?;
    check_regular(path, &meta, limits)?;
    Ok((file, meta))
}

/// Reads the header of the open `.npy` `file` into `buf`, parses it and checks its frame against
/// `limits`; returns the header and the data bytes its shape needs.
fn npy_header_and_size(
    path: &Path,
    file: &mut fs::File,
    buf: &mut PageBuf,
    limits: &Limits,
) -> Result<(NpyHeader, usize)> {
    read_npy_head(path, file, buf)?;
    let header = parse_npy_header(path, buf.as_slice())?;
    let need = limits.check_frame(
        path,
        ".npy header claims shape",
        &header.shape,
        header.dtype.itemsize(),
    )?;
    Ok((header, need))
}

/// Reads a `.npy` file's magic, version, header length and header text into `buf` (a header is a
/// few hundred bytes; more than 1 MiB is refused), and nothing of its data.
fn read_npy_head(path: &Path, file: &mut fs::File, buf: &mut PageBuf) -> Result<()> {
    use std::io::Read;
    buf.clear();
    buf.read_to_end(&mut file.take(12))
        .map_err(|e| LoaderError::io(path, e))?;
    let b = buf.as_slice();
    let end = match b.get(6) {
        Some(1) if b.len() >= 10 => u16::from_le_bytes([b[8], b[9]]) as u64 + 10,
        Some(2 | 3) if b.len() >= 12 => u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as u64 + 12,
        _ => return Ok(()), // too short or no version: parse_npy_header says why
    };
    if end > 1 << 20 {
        return Err(LoaderError::decode(
            path,
            format!(".npy header of {end} bytes (at most 1 MiB)"),
        ));
    }
    let have = buf.len() as u64;
    if end > have {
        buf.read_to_end(&mut file.take(end - have))
            .map_err(|e| LoaderError::io(path, e))?;
    } else {
        buf.truncate(end as usize);
    }
    Ok(())
}

/// Reads a `.npy` file: its header, then only the data bytes its shape needs (a file longer
/// than its header says is not read to the end), within `limits`.
fn read_npy_into(path: &Path, buf: &mut PageBuf, limits: &Limits) -> Result<()> {
    use std::io::Read;
    let (mut file, meta) = open_regular(path, limits)?;
    // Room for the whole file before its header is read, so that the data lands at the same
    // offset from the buffer's page as from the file's (growing later would move it).
    buf.clear_for(meta.len());
    let (_, need) = npy_header_and_size(path, &mut file, buf, limits)?;
    buf.read_to_end(&mut file.take(need as u64))
        .map_err(|e| LoaderError::io(path, e))?;
    Ok(())
}

fn check_regular(path: &Path, meta: &fs::Metadata, limits: &Limits) -> Result<()> {
    if !meta.is_file() {
        let kind = if meta.is_dir() {
            "a directory"
        } else {
            "not a regular file (a pipe, socket or device)"
        };
        // An I/O error (OSError in Python), as reading a directory would give.
        return Err(LoaderError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{kind}: only regular files are read"),
            ),
        });
    }
    if meta.len() > limits.max_file_bytes {
        return Err(too_large(path, meta.len(), limits));
    }
    Ok(())
}

fn too_large(path: &Path, len: u64, limits: &Limits) -> LoaderError {
    LoaderError::content(
        path,
        format!(
            "{len} bytes is over the limit of {} bytes per file (raise COMPASS_MAX_FILE_BYTES if the file is right)",
            limits.max_file_bytes
        ),
    )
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
    use std::io::BufReader;
    let limits = Limits::get();
    let (file, meta) = open_regular(path, &limits)?;
    match extension(path).as_str() {
        "png" => {
            let mut decoder = png::Decoder::new(BufReader::new(file));
            decoder.set_transformations(png::Transformations::EXPAND);
            let reader = decoder
                .read_info()
                .map_err(|e| LoaderError::decode(path, format!("PNG header: {e}")))?;
            let (h, w, c, sixteen) = png_frame(path, &reader, &limits)?;
            Ok(Probe {
                height: h,
                width: w,
                channels: c,
                dtype: if sixteen { "uint16" } else { "uint8" },
            })
        }
        "npy" => {
            let mut file = file;
            let mut bytes = PageBuf::default();
            let (header, need) = npy_header_and_size(path, &mut file, &mut bytes, &limits)?;
            let (h, w, c) = header.hwc(path)?;
            let have = meta.len().saturating_sub(header.data_offset as u64);
            if have < need as u64 {
                return Err(LoaderError::decode(
                    path,
                    format!(
                        "truncated: {have} data bytes for shape {:?}, expected {need}",
                        header.shape
                    ),
                ));
            }
            let dtype = match header.dtype {
                NpyDtype::U8 => "uint8",
                NpyDtype::U16 => "uint16",
                NpyDtype::F16 | NpyDtype::F32 => "float32",
            };
            Ok(Probe {
                height: h,
                width: w,
                channels: c,
                dtype,
            })
        }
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

/// (height, width, channels, 16-bit) of the frame a PNG reader (with `EXPAND`) will output,
/// checked against `limits` before any pixel buffer is allocated.
fn png_frame<R: std::io::BufRead + std::io::Seek>(
    path: &Path,
    reader: &png::Reader<R>,
    limits: &Limits,
) -> Result<(usize, usize, usize, bool)> {
    let (w, h) = reader.info().size();
    let (color, depth) = reader.output_color_type();
    let sixteen = depth == png::BitDepth::Sixteen;
    let (h, w, c) = (h as usize, w as usize, color.samples());
    limits.check_frame(
        path,
        "PNG header claims",
        &[h, w, c],
        if sixteen { 2 } else { 1 },
    )?;
    Ok((h, w, c, sixteen))
}

/// Decodes a PNG of 1-16 bits, gray, gray+alpha, RGB, RGBA or palette. Palette and sub-byte
/// images are expanded to 8 bits; 16-bit samples are kept (as `U16`).
fn decode_png<'a>(path: &Path, bytes: &[u8], out: &'a mut Samples) -> Result<FrameRef<'a>> {
    let limits = Limits::get();
    let check = |h: usize, w: usize, c: usize| {
        limits
            .check_frame(path, "PNG header claims", &[h, w, c], 1)
            .map(|_| ())
    };
    if let Some(shape) = crate::png_fast::decode(
        bytes,
        &mut out.u8s,
        &mut out.png_raw,
        &mut out.png_idat,
        check,
    ) {
        let (height, width, channels) = shape?;
        return frame(path, PixelsRef::U8(&out.u8s), height, width, channels);
    }
    // Everything else, and every broken file, through the `png` crate.
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder
        .read_info()
        .map_err(|e| LoaderError::decode(path, format!("PNG header: {e}")))?;
    png_frame(path, &reader, &limits)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| LoaderError::decode(path, "PNG too large"))?;
    let buf = &mut out.u8s;
    // The decoder writes every byte: a buffer of the right length needs no zeroing.
    if buf.len() != size {
        buf.clear();
        buf.resize(size, 0);
    }
    let info = reader
        .next_frame(buf)
        .map_err(|e| LoaderError::decode(path, format!("PNG data: {e}")))?;
    let channels = info.color_type.samples();
    let (width, height) = (info.width as usize, info.height as usize);
    buf.truncate(info.buffer_size());
    let pixels = match info.bit_depth {
        png::BitDepth::Sixteen => {
            out.u16s.clear();
            out.u16s.extend(
                buf.chunks_exact(2)
                    .map(|b| u16::from_be_bytes([b[0], b[1]])),
            );
            PixelsRef::U16(&out.u16s)
        }
        png::BitDepth::Eight => PixelsRef::U8(buf),
        other => {
            return Err(LoaderError::decode(
                path,
                format!("unexpected PNG bit depth {other:?} after expansion"),
            ))
        }
    };
    frame(path, pixels, height, width, channels)
}

/// Decodes a baseline or progressive JPEG to 8-bit RGB (gray JPEGs come back with 3 equal
/// channels).
fn decode_jpeg<'a>(path: &Path, bytes: &[u8], out: &'a mut Samples) -> Result<FrameRef<'a>> {
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(bytes, options);
    decoder
        .decode_headers()
        .map_err(|e| LoaderError::decode(path, format!("JPEG header: {e:?}")))?;
    let (w, h) = decoder
        .dimensions()
        .ok_or_else(|| LoaderError::decode(path, "JPEG without dimensions"))?;
    Limits::get().check_frame(path, "JPEG header claims", &[h, w, 3], 1)?;
    out.u8s = decoder
        .decode()
        .map_err(|e| LoaderError::decode(path, format!("JPEG: {e:?}")))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| LoaderError::decode(path, "JPEG without dimensions"))?;
    frame(path, PixelsRef::U8(&out.u8s), height, width, 3)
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

/// The dtypes a `.npy` stream may hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NpyDtype {
    U8,
    U16,
    F16,
    F32,
}

impl NpyDtype {
    fn itemsize(self) -> usize {
        match self {
            NpyDtype::U8 => 1,
            NpyDtype::U16 | NpyDtype::F16 => 2,
            NpyDtype::F32 => 4,
        }
    }
}

/// The parsed header of a `.npy` file.
#[derive(Debug)]
struct NpyHeader {
    dtype: NpyDtype,
    shape: Vec<usize>,
    data_offset: usize,
}

impl NpyHeader {
    /// (height, width, channels) of an `(H, W)` or `(H, W, C)` array.
    fn hwc(&self, path: &Path) -> Result<(usize, usize, usize)> {
        match self.shape.as_slice() {
            [h, w] => Ok((*h, *w, 1)),
            [h, w, c] => Ok((*h, *w, *c)),
            other => Err(LoaderError::content(
                path,
                format!("expected a 2-D (H, W) or 3-D (H, W, C) array, got shape {other:?}"),
            )),
        }
    }
}

/// Decodes a `.npy` array of shape `(H, W)` or `(H, W, C)`: float32 and float16 become `F32`,
/// uint8 `U8`, uint16 `U16`. Big-endian, Fortran-ordered, object and other dtypes are refused.
/// float32, uint16 and uint8 data is borrowed in place when aligned (numpy pads its headers to
/// 64 bytes).
fn decode_npy<'a>(path: &Path, bytes: &'a [u8], out: &'a mut Samples) -> Result<FrameRef<'a>> {
    let header = parse_npy_header(path, bytes)?;
    let (height, width, channels) = header.hwc(path)?;
    // Checked: a header may claim a shape whose product overflows.
    let need = Limits::get().check_frame(
        path,
        ".npy header claims shape",
        &header.shape,
        header.dtype.itemsize(),
    )?;
    if header.dtype == NpyDtype::F16 {
        // float16 is widened to float32: that buffer must fit too.
        Limits::get().check_frame(path, ".npy header claims shape", &header.shape, 4)?;
    }
    let data = &bytes[header.data_offset..];
    if data.len() < need {
        return Err(LoaderError::decode(
            path,
            format!(
                "truncated: {} data bytes for shape {:?}, expected {need}",
                data.len(),
                header.shape
            ),
        ));
    }
    let data = &data[..need];
    let pixels = match header.dtype {
        NpyDtype::U8 => PixelsRef::U8(data),
        NpyDtype::U16 => match cast_le::<u16>(data) {
            Some(v) => PixelsRef::U16(v),
            None => {
                out.u16s.clear();
                out.u16s.extend(
                    data.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]])),
                );
                PixelsRef::U16(&out.u16s)
            }
        },
        NpyDtype::F16 => {
            out.f32s.clear();
            out.f32s.extend(
                data.chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32()),
            );
            PixelsRef::F32(&out.f32s)
        }
        NpyDtype::F32 => match cast_le::<f32>(data) {
            Some(v) => PixelsRef::F32(v),
            None => {
                out.f32s.clear();
                out.f32s.extend(
                    data.chunks_exact(4)
                        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                );
                PixelsRef::F32(&out.f32s)
            }
        },
    };
    frame(path, pixels, height, width, channels)
}

/// Little-endian bytes viewed as `T` without a copy, when the host is little-endian and the
/// bytes are aligned for `T`.
fn cast_le<T: bytemuck::Pod>(data: &[u8]) -> Option<&[T]> {
    if cfg!(target_endian = "little") {
        bytemuck::try_cast_slice(data).ok()
    } else {
        None
    }
}

fn parse_npy_header(path: &Path, bytes: &[u8]) -> Result<NpyHeader> {
    const MAGIC: &[u8] = b"\x93NUMPY";
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(LoaderError::decode(path, "not a .npy file (bad magic)"));
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(LoaderError::decode(path, "truncated .npy header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => {
            return Err(LoaderError::decode(
                path,
                format!("unsupported .npy format version {v}"),
            ))
        }
    };
    let end = header_len.saturating_add(start);
    if bytes.len() < end {
        return Err(LoaderError::decode(path, "truncated .npy header"));
    }
    let text = std::str::from_utf8(&bytes[start..end])
        .map_err(|_| LoaderError::decode(path, ".npy header is not text"))?;
    let descr = dict_value(text, "descr")
        .and_then(|v| v.strip_prefix('\'').or_else(|| v.strip_prefix('"')))
        .and_then(|v| v.split(['\'', '"']).next())
        .ok_or_else(|| LoaderError::decode(path, format!("no 'descr' in .npy header {text:?}")))?;
    let dtype = match descr {
        "|u1" | "<u1" | "u1" => NpyDtype::U8,
        "<u2" => NpyDtype::U16,
        "<f2" => NpyDtype::F16,
        "<f4" => NpyDtype::F32,
        other => {
            return Err(LoaderError::content(
                path,
                format!(
                    "unsupported dtype {other:?} (expected little-endian float32, float16, uint8 or uint16)"
                ),
            ))
        }
    };
    let fortran = dict_value(text, "fortran_order")
        .ok_or_else(|| LoaderError::decode(path, "no 'fortran_order' in .npy header"))?;
    if fortran.starts_with("True") {
        return Err(LoaderError::content(
            path,
            "Fortran-ordered array (expected C order; save with np.ascontiguousarray)",
        ));
    }
    let shape_text = dict_value(text, "shape")
        .and_then(|v| v.strip_prefix('('))
        .and_then(|v| v.split(')').next())
        .ok_or_else(|| LoaderError::decode(path, "no 'shape' in .npy header"))?;
    let shape = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.trim_end_matches('L').parse::<usize>())
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|_| {
            LoaderError::decode(path, format!("bad shape ({shape_text}) in .npy header"))
        })?;
    Ok(NpyHeader {
        dtype,
        shape,
        data_offset: end,
    })
}

/// The text after `'key':` in a `.npy` header dict, with leading spaces removed.
fn dict_value<'a>(text: &'a str, key: &str) -> Option<&'a str> {
    for quote in ['\'', '"'] {
        let pattern = format!("{quote}{key}{quote}");
        if let Some(pos) = text.find(&pattern) {
            let rest = &text[pos + pattern.len()..];
            let rest = rest.trim_start().strip_prefix(':')?;
            return Some(rest.trim_start());
        }
    }
    None
}

/// Encodes an array as a version-1 `.npy` file: used by tests, benches and the fixtures.
pub fn encode_npy(shape: &[usize], descr: &str, data: &[u8]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Pad so that the data starts on a 64-byte boundary, as numpy does.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Encodes 8-bit gray, RGB or RGBA pixels as PNG: used by tests, benches and the fixtures.
pub fn encode_png(width: u32, height: u32, channels: usize, data: &[u8]) -> Result<Vec<u8>> {
    let color = match channels {
        1 => png::ColorType::Grayscale,
        2 => png::ColorType::GrayscaleAlpha,
        3 => png::ColorType::Rgb,
        4 => png::ColorType::Rgba,
        c => {
            return Err(LoaderError::config(format!(
                "cannot encode {c} channels as PNG"
            )))
        }
    };
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(color);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder
            .write_header()
            .map_err(|e| LoaderError::config(format!("PNG encode: {e}")))?;
        writer
            .write_image_data(data)
            .map_err(|e| LoaderError::config(format!("PNG encode: {e}")))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_bytes(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn npy_float32_round_trip() {
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        let bytes = encode_npy(&[2, 3, 2], "<f4", &f32_bytes(&values));
        let frame = decode_bytes(Path::new("x.npy"), &bytes).unwrap();
        assert_eq!((frame.height, frame.width, frame.channels), (2, 3, 2));
        assert_eq!(frame.pixels, Pixels::F32(values));
    }

    #[test]
    fn npy_float16_and_uint16() {
        let h: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
            .collect();
        let frame = decode_bytes(Path::new("h.npy"), &encode_npy(&[1, 2], "<f2", &h)).unwrap();
        assert_eq!(frame.pixels, Pixels::F32(vec![1.5, -2.0]));
        let u: Vec<u8> = [7u16, 65535].iter().flat_map(|v| v.to_le_bytes()).collect();
        let frame = decode_bytes(Path::new("u.npy"), &encode_npy(&[2, 1], "<u2", &u)).unwrap();
        assert_eq!(frame.pixels, Pixels::U16(vec![7, 65535]));
    }

    #[test]
    fn npy_refuses_other_dtypes_and_layouts() {
        let bytes = encode_npy(&[1, 1], "<f8", &[0; 8]);
        let err = decode_bytes(Path::new("d.npy"), &bytes).unwrap_err();
        assert!(matches!(err, LoaderError::Content { .. }), "{err}");
        assert!(err.to_string().contains("<f8"));
        let bytes = encode_npy(&[1, 1], ">f4", &[0; 4]);
        assert!(decode_bytes(Path::new("b.npy"), &bytes).is_err());
        let mut bytes = encode_npy(&[2, 2], "<f4", &[0; 16]);
        let at = bytes.windows(5).position(|w| w == b"False").unwrap();
        bytes[at..at + 5].copy_from_slice(b"True ");
        assert!(matches!(
            decode_bytes(Path::new("f.npy"), &bytes),
            Err(LoaderError::Content { .. })
        ));
        let bytes = encode_npy(&[4], "<f4", &[0; 16]);
        assert!(decode_bytes(Path::new("s.npy"), &bytes).is_err());
    }

    #[test]
    fn npy_truncated_is_a_decode_error() {
        let bytes = encode_npy(&[4, 4], "<f4", &[0; 40]);
        let err = decode_bytes(Path::new("t.npy"), &bytes).unwrap_err();
        assert!(matches!(err, LoaderError::Decode { .. }));
        assert!(err.to_string().contains("truncated"));
        assert!(decode_bytes(Path::new("t.npy"), b"\x93NUMP").is_err());
    }

    #[test]
    fn png_round_trip_rgb_and_gray() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 7) as u8).collect();
        let bytes = encode_png(4, 3, 3, &rgb).unwrap();
        let frame = decode_bytes(Path::new("a.png"), &bytes).unwrap();
        assert_eq!((frame.height, frame.width, frame.channels), (3, 4, 3));
        assert_eq!(frame.pixels, Pixels::U8(rgb));
        let gray = vec![9u8; 6];
        let frame = decode_bytes(Path::new("g.png"), &encode_png(3, 2, 1, &gray).unwrap()).unwrap();
        assert_eq!(frame.channels, 1);
    }

    #[test]
    fn png_truncated_is_a_decode_error() {
        let rgb = vec![1u8; 16 * 16 * 3];
        let bytes = encode_png(16, 16, 3, &rgb).unwrap();
        let err = decode_bytes(Path::new("cut.png"), &bytes[..bytes.len() / 2]).unwrap_err();
        assert!(matches!(err, LoaderError::Decode { .. }));
        assert!(err.to_string().contains("cut.png"));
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
    fn only_regular_files_are_read_and_reads_are_capped() {
        let dir = tempfile::tempdir().unwrap();
        let limits = Limits {
            max_file_bytes: 100,
            max_frame_bytes: 1 << 20,
        };
        // The error of reading `path`, which must contain every one of `words`.
        let refused = |path: &Path, words: &[&str]| {
            let err = read_into_limited(path, &mut PageBuf::default(), &limits)
                .unwrap_err()
                .to_string();
            assert!(words.iter().all(|w| err.contains(w)), "{err}");
        };
        refused(dir.path(), &["directory"]);
        let big = dir.path().join("big.npy");
        fs::write(&big, vec![0u8; 101]).unwrap();
        refused(&big, &["big.npy", "COMPASS_MAX_FILE_BYTES"]);
        #[cfg(unix)]
        {
            // A link to a device that never ends, and a FIFO that would block forever.
            let zero = dir.path().join("zero.npy");
            std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
            refused(&zero, &["zero.npy", "not a regular file"]);
            let fifo = dir.path().join("pipe.png");
            let made = std::process::Command::new("mkfifo").arg(&fifo).status();
            if made.is_ok_and(|s| s.success()) {
                refused(&fifo, &["pipe.png", "not a regular file"]);
            }
        }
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

    #[test]
    fn an_npy_is_read_only_as_far_as_its_header_says() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("long.npy");
        let mut bytes = encode_npy(&[2, 2], "<f4", &f32_bytes(&[1.0, 2.0, 3.0, 4.0]));
        let header_and_data = bytes.len();
        bytes.extend(std::iter::repeat_n(7u8, 4096)); // trailing bytes no decoder needs
        fs::write(&path, &bytes).unwrap();
        let mut buf = PageBuf::default();
        read_npy_into(&path, &mut buf, &Limits::default()).unwrap();
        assert_eq!(buf.len(), header_and_data);
        assert_eq!(
            decode_file(&path).unwrap().pixels,
            Pixels::F32(vec![1.0, 2.0, 3.0, 4.0])
        );
        // Truncated data is still an error naming the file.
        fs::write(&path, &bytes[..header_and_data - 4]).unwrap();
        assert!(decode_file(&path)
            .unwrap_err()
            .to_string()
            .contains("long.npy"));
    }
}
