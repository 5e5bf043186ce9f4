//! PNG: the common 8-bit non-interlaced kind through the fast path (`png_fast.rs`), every other
//! kind and every broken file through the `png` crate; and the encoder the tests, benches and
//! fixtures use.

use std::io::Cursor;
use std::path::Path;

use super::{frame, FrameRef, Limits, PixelsRef, Probe, Samples};
use crate::error::{LoaderError, Result};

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
pub(super) fn decode_png<'a>(
    path: &Path,
    bytes: &[u8],
    out: &'a mut Samples,
) -> Result<FrameRef<'a>> {
    let limits = Limits::get();
    let check = |h: usize, w: usize, c: usize| {
        limits
            .check_frame(path, "PNG header claims", &[h, w, c], 1)
            .map(|_| ())
    };
    if let Some(shape) = super::png_fast::decode(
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

/// What a PNG's header says, read up to its first image data and checked against `limits`.
pub(super) fn probe(path: &Path, file: std::fs::File, limits: &Limits) -> Result<Probe> {
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::EXPAND);
    let reader = decoder
        .read_info()
        .map_err(|e| LoaderError::decode(path, format!("PNG header: {e}")))?;
    let (h, w, c, sixteen) = png_frame(path, &reader, limits)?;
    Ok(Probe {
        height: h,
        width: w,
        channels: c,
        dtype: if sixteen { "uint16" } else { "uint8" },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::{decode_bytes, Pixels};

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
}
