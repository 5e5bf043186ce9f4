//! `.npy` arrays: the header parsed and checked, then only the data bytes its shape needs read,
//! borrowed in place when aligned; and the encoder the tests, benches and fixtures use.

use std::fs;
use std::path::Path;

use super::files::open_regular;
use super::{frame, FrameRef, Limits, PixelsRef, Probe, Samples};
use crate::error::{LoaderError, Result};
use crate::page_buf::PageBuf;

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
pub(super) fn read_npy_into(path: &Path, buf: &mut PageBuf, limits: &Limits) -> Result<()> {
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
pub(super) fn decode_npy<'a>(
    path: &Path,
    bytes: &'a [u8],
    out: &'a mut Samples,
) -> Result<FrameRef<'a>> {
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

/// What a `.npy` header says, read without its data and checked against `limits`: a file of
/// `len` bytes must be long enough for its shape.
pub(super) fn probe(path: &Path, mut file: fs::File, len: u64, limits: &Limits) -> Result<Probe> {
    let mut bytes = PageBuf::default();
    let (header, need) = npy_header_and_size(path, &mut file, &mut bytes, limits)?;
    let (h, w, c) = header.hwc(path)?;
    let have = len.saturating_sub(header.data_offset as u64);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::tests::f32_bytes;
    use crate::decode::{decode_bytes, decode_file, Pixels};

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
