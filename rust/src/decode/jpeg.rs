//! JPEG: baseline or progressive, to 8-bit RGB; a file cut short is an error, not an image
//! whose lost part comes back grey (what the decoder alone would give).

use std::path::Path;

use super::{frame, FrameRef, Limits, PixelsRef, Samples};
use crate::error::{LoaderError, Result};

/// Decodes a baseline or progressive JPEG to 8-bit RGB (gray JPEGs come back with 3 equal
/// channels).
pub(super) fn decode_jpeg<'a>(
    path: &Path,
    bytes: &[u8],
    out: &'a mut Samples,
) -> Result<FrameRef<'a>> {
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
    if !ends_after_its_scans(bytes) {
        return Err(LoaderError::decode(
            path,
            "truncated: no end-of-image marker after the image data (the file was cut short)",
        ));
    }
    out.u8s = decoder
        .decode()
        .map_err(|e| LoaderError::decode(path, format!("JPEG: {e:?}")))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| LoaderError::decode(path, "JPEG without dimensions"))?;
    frame(path, PixelsRef::U8(&out.u8s), height, width, 3)
}

/// Start of scan, end of image, and the markers that stand alone (no length follows).
const SOS: u8 = 0xDA;
const EOI: u8 = 0xD9;

/// Whether an end-of-image marker follows the first start of scan: the segments before it are
/// walked by their lengths (so an EXIF thumbnail's own markers inside APP1 are skipped), then
/// the last `FF D9` is looked for after it. In entropy-coded data a 0xFF byte is always followed
/// by 0x00 or a restart marker, so `FF D9` there is the real end; bytes after it (padding, an
/// appended video) do not matter.
fn ends_after_its_scans(bytes: &[u8]) -> bool {
    let mut pos = 2; // after SOI
    let sos = loop {
        // Fill bytes (0xFF repeated) may precede a marker.
        while bytes.get(pos) == Some(&0xFF) && bytes.get(pos + 1) == Some(&0xFF) {
            pos += 1;
        }
        match (bytes.get(pos), bytes.get(pos + 1)) {
            (Some(0xFF), Some(&SOS)) => break pos,
            (Some(0xFF), Some(&m)) if (0xD0..=0xD8).contains(&m) || m == 0x01 => pos += 2,
            (Some(0xFF), Some(_)) => match (bytes.get(pos + 2), bytes.get(pos + 3)) {
                (Some(&hi), Some(&lo)) => pos += 2 + usize::from(u16::from_be_bytes([hi, lo])),
                _ => return false,
            },
            _ => return false, // not a marker where one must be: the decoder has said why
        }
    };
    bytes[sos..]
        .windows(2)
        .rposition(|w| w == [0xFF, EOI])
        .is_some()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A JPEG of two segments and a scan: SOI, APP0 (4 bytes), SOS (its header, then data), EOI.
    fn minimal(with_eoi: bool) -> Vec<u8> {
        let mut b = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x04, 0xFF, 0xD9];
        b.extend([0xFF, SOS, 0x00, 0x03, 0x01, 0x12, 0xFF, 0x00, 0x34]);
        if with_eoi {
            b.extend([0xFF, EOI, 0x00]);
        }
        b
    }

    #[test]
    fn the_end_marker_is_looked_for_after_the_scan_only() {
        assert!(ends_after_its_scans(&minimal(true)));
        // The APP0 segment holds FF D9 (as an EXIF thumbnail would): not the image's end.
        assert!(!ends_after_its_scans(&minimal(false)));
        assert!(!ends_after_its_scans(&[0xFF, 0xD8, 0xFF]));
        assert!(!ends_after_its_scans(&[]));
    }
}
