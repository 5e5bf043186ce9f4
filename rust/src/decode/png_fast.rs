//! The common PNG, decoded fast: 8-bit, non-interlaced gray, gray+alpha, RGB or RGBA with no
//! transparency chunk (what OpenCV, PIL and the built-in world write). The IDAT stream is
//! inflated by libdeflate in one call into a buffer of the exact size the header implies, then
//! unfiltered row by row with the left neighbour kept in registers (Sub, Avg and Paeth rows in
//! SIMD).
//! Measured on 640x480 RGB frames written by OpenCV, this takes about 60 % of the `png` crate's
//! time, bit-exact. On TartanAir's own frames (zlib's fastest level, rows mostly Paeth and Avg)
//! inflating is a tenth of the work and the Paeth rows most of the rest (`benches/RESULTS.md`).
//!
//! Anything else (palette, 16-bit or sub-byte samples, interlacing, `tRNS`, an unknown critical
//! chunk) and anything malformed returns `None`: the caller then decodes with the `png` crate,
//! which handles every PNG and names what is wrong with a broken one.

use std::cell::RefCell;

/// Decodes `bytes` into `out` (height x width x channels, row-major) when the file is a PNG
/// of the common kind; `raw` and `idat` are scratch. Returns (height, width, channels), or
/// `None` to fall back. `check` sees (height, width, channels) before anything is allocated
/// and may refuse the frame (the process's limits).
pub fn decode<E>(
    bytes: &[u8],
    out: &mut Vec<u8>,
    raw: &mut Vec<u8>,
    idat: &mut Vec<u8>,
    check: impl FnOnce(usize, usize, usize) -> Result<(), E>,
) -> Option<Result<(usize, usize, usize), E>> {
    let (h, w, c) = header(bytes)?;
    if let Err(e) = check(h, w, c) {
        return Some(Err(e));
    }
    if !collect_idat(bytes, idat) {
        return None;
    }
    let stride = w.checked_mul(c)?;
    let raw_len = h.checked_mul(stride.checked_add(1)?)?;
    raw.resize(raw_len, 0);
    let inflated = INFLATE.with(|d| d.borrow_mut().zlib_decompress(idat, raw).ok())?;
    if inflated != raw_len {
        return None;
    }
    // Every byte is written by `unfilter`: a buffer of the right length needs no zeroing.
    if out.len() != h * stride {
        out.clear();
        out.resize(h * stride, 0);
    }
    unfilter(raw, out, stride, c).then_some(Ok((h, w, c)))
}

thread_local! {
    /// One decompressor per thread: its state is reused from frame to frame.
    static INFLATE: RefCell<libdeflater::Decompressor> = RefCell::new(libdeflater::Decompressor::new());
}

const SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";

/// (height, width, channels) of an IHDR this path decodes (its CRC checked), else `None`.
fn header(bytes: &[u8]) -> Option<(usize, usize, usize)> {
    if bytes.get(..8)? != SIGNATURE || bytes.get(12..16)? != b"IHDR" {
        return None;
    }
    if u32::from_be_bytes(bytes.get(8..12)?.try_into().ok()?) != 13 {
        return None;
    }
    let data = bytes.get(16..29)?;
    let crc = u32::from_be_bytes(bytes.get(29..33)?.try_into().ok()?);
    if crc32fast::hash(bytes.get(12..29)?) != crc {
        return None;
    }
    let w = u32::from_be_bytes(data[0..4].try_into().ok()?) as usize;
    let h = u32::from_be_bytes(data[4..8].try_into().ok()?) as usize;
    let (depth, color, compression, filter, interlace) =
        (data[8], data[9], data[10], data[11], data[12]);
    if depth != 8 || compression != 0 || filter != 0 || interlace != 0 || w == 0 || h == 0 {
        return None;
    }
    let c = match color {
        0 => 1,
        2 => 3,
        4 => 2,
        6 => 4,
        _ => return None, // palette
    };
    Some((h, w, c))
}

/// Concatenates the IDAT chunks into `idat`; false for a chunk this path leaves to the `png`
/// crate (`tRNS`, which adds an alpha channel; an unknown critical chunk) or a truncated file.
fn collect_idat(bytes: &[u8], idat: &mut Vec<u8>) -> bool {
    idat.clear();
    let mut pos = 33; // signature + IHDR
    loop {
        let Some(head) = bytes.get(pos..pos + 8) else {
            return false; // no IEND
        };
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let kind = &head[4..8];
        // The chunk's data and its CRC must be there (the CRC itself is left to zlib's Adler-32
        // of the inflated data: a damaged IDAT fails that, a damaged header its own CRC).
        let Some(end) = pos.checked_add(12 + len).filter(|&end| end <= bytes.len()) else {
            return false;
        };
        let data = &bytes[pos + 8..end - 4];
        match kind {
            b"IDAT" => idat.extend_from_slice(data),
            b"IEND" => return !idat.is_empty(),
            b"tRNS" => return false,
            // Critical chunks have an upper-case first letter; PLTE is a mere suggestion for
            // true-colour images.
            k if k[0].is_ascii_uppercase() && k != b"PLTE" => return false,
            _ => {}
        }
        pos = end;
    }
}

/// Undoes the per-row filters of `raw` (each row: a filter byte, then `stride` bytes) into
/// `out`; false for an unknown filter type. Two Paeth rows in a row go through
/// [`paeth_pair`] together.
fn unfilter(raw: &[u8], out: &mut [u8], stride: usize, bpp: usize) -> bool {
    let rows = raw.len() / (stride + 1);
    // The caller sizes both buffers from the header.
    if out.len() != rows * stride {
        return false;
    }
    if stride == 0 {
        return true; // no pixels
    }
    let line = |r: usize| &raw[r * (stride + 1)..(r + 1) * (stride + 1)];
    let mut r = 0;
    while r < rows {
        let (done, rest) = out.split_at_mut(r * stride);
        let prev = r.checked_sub(1).map(|p| &done[p * stride..]);
        if let Some(p) = prev {
            if r + 1 < rows && line(r)[0] == 4 && line(r + 1)[0] == 4 {
                let (l0, l1) = (&line(r)[1..], &line(r + 1)[1..]);
                let pair = &mut rest[..2 * stride];
                let ok = match bpp {
                    3 => paeth_pair::<3>(l0, l1, p, pair),
                    4 => paeth_pair::<4>(l0, l1, p, pair),
                    _ => false,
                };
                if ok {
                    r += 2;
                    continue;
                }
            }
        }
        let cur = &mut rest[..stride];
        let filter = line(r)[0];
        let src = &line(r)[1..];
        let ok = match bpp {
            1 => row::<1>(filter, src, prev, cur),
            2 => row::<2>(filter, src, prev, cur),
            3 => row::<3>(filter, src, prev, cur),
            _ => row::<4>(filter, src, prev, cur),
        };
        if !ok {
            return false;
        }
        r += 1;
    }
    true
}

#[inline(always)]
fn paeth_predictor(a: u8, b: u8, c: u8) -> u8 {
    let (a16, b16, c16) = (i16::from(a), i16::from(b), i16::from(c));
    let pa = (b16 - c16).abs();
    let pb = (a16 - c16).abs();
    let pc = (a16 + b16 - 2 * c16).abs();
    if pa <= pb && pa <= pc {
        a
    } else if pb <= pc {
        b
    } else {
        c
    }
}

/// One row of `N`-byte pixels. A missing row above counts as zeros (PNG's rule), so Up is a
/// copy and Paeth is Sub on the first row.
fn row<const N: usize>(filter: u8, src: &[u8], prev: Option<&[u8]>, cur: &mut [u8]) -> bool {
    match (filter, prev) {
        (0, _) | (2, None) => cur.copy_from_slice(src),
        (1, _) | (4, None) => sub::<N>(src, cur),
        (2, Some(p)) => {
            for ((d, s), b) in cur.iter_mut().zip(src).zip(p) {
                *d = s.wrapping_add(*b);
            }
        }
        (3, None) => {
            let mut a = [0u8; N];
            for (d, s) in cur.chunks_exact_mut(N).zip(src.chunks_exact(N)) {
                for k in 0..N {
                    a[k] = s[k].wrapping_add(a[k] / 2);
                    d[k] = a[k];
                }
            }
        }
        (3, Some(p)) => avg::<N>(src, p, cur),
        (4, Some(p)) => paeth::<N>(src, p, cur),
        _ => return false,
    }
    true
}

/// The Avg filter (each byte plus the floor of the mean of its left and upper neighbours), for
/// 3- and 4-byte pixels in SSE4.1 where the CPU has it; the byte loop elsewhere.
fn avg<const N: usize>(src: &[u8], prev: &[u8], cur: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if N >= 3 && std::is_x86_feature_detected!("sse4.1") {
        // SAFETY: the CPU supports SSE4.1, checked just above.
        unsafe { avg_sse41::<N>(src, prev, cur) };
        return;
    }
    let mut a = [0u8; N];
    for ((d, s), b) in cur
        .chunks_exact_mut(N)
        .zip(src.chunks_exact(N))
        .zip(prev.chunks_exact(N))
    {
        for k in 0..N {
            a[k] = s[k].wrapping_add(((u16::from(a[k]) + u16::from(b[k])) / 2) as u8);
            d[k] = a[k];
        }
    }
}

/// The Avg filter one pixel per step in 16-bit lanes. The byte loop keeps three or four running
/// values and their row pointers in registers it does not have (the compiler spills them: on
/// TartanAir's frames, a third of whose rows are Avg, that loop was an eighth of the loader's
/// time); here the chain from a pixel to the next is an add, a shift and a byte add.
///
/// # Safety
/// The CPU must support SSE4.1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse4.1")]
unsafe fn avg_sse41<const N: usize>(src: &[u8], prev: &[u8], cur: &mut [u8]) {
    use std::arch::x86_64::{
        _mm_add_epi16, _mm_add_epi8, _mm_cvtsi128_si32, _mm_packus_epi16, _mm_setzero_si128,
        _mm_srli_epi16,
    };
    let n = cur.len().min(src.len()).min(prev.len()) / N;
    // As in `paeth_sse41`: four bytes a step, so RGB's last pixel is done below.
    let vector = if N == 3 { n.saturating_sub(1) } else { n };
    let mut a = _mm_setzero_si128();
    for i in 0..vector {
        let at = i * N;
        // Four bytes from `at` lie inside each slice (see `paeth_sse41`).
        let b = load4(prev.as_ptr().add(at));
        let x = load4(src.as_ptr().add(at));
        // Lanes hold bytes zero-extended: the sum cannot overflow, and after the shift the high
        // bytes are zero, so a byte add wraps modulo 256 as the filter does.
        a = _mm_add_epi8(_mm_srli_epi16(_mm_add_epi16(a, b), 1), x);
        let bytes = _mm_cvtsi128_si32(_mm_packus_epi16(a, a));
        cur.as_mut_ptr()
            .add(at)
            .cast::<i32>()
            .write_unaligned(bytes);
    }
    for i in vector..n {
        let at = i * N;
        for k in at..at + N {
            let left = if at == 0 { 0 } else { u16::from(cur[k - N]) };
            cur[k] = src[k].wrapping_add(((left + u16::from(prev[k])) / 2) as u8);
        }
    }
}

/// The Paeth predictor of each 16-bit lane: `a` (left), `b` (up) or `c` (up-left), whichever
/// is nearest a + b - c, ties to a, then b, then c (as the specification breaks them): b unless
/// pb > pc; a unless pa > min(pb, pc).
///
/// # Safety
/// The CPU must support SSE4.1.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "sse4.1")]
unsafe fn paeth_nearest(
    a: std::arch::x86_64::__m128i,
    b: std::arch::x86_64::__m128i,
    c: std::arch::x86_64::__m128i,
) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::{
        _mm_abs_epi16, _mm_add_epi16, _mm_blendv_epi8, _mm_cmpgt_epi16, _mm_min_epi16,
        _mm_sub_epi16,
    };
    let b_c = _mm_sub_epi16(b, c);
    let a_c = _mm_sub_epi16(a, c);
    let pa = _mm_abs_epi16(b_c);
    let pb = _mm_abs_epi16(a_c);
    let pc = _mm_abs_epi16(_mm_add_epi16(b_c, a_c));
    let inner = _mm_blendv_epi8(b, c, _mm_cmpgt_epi16(pb, pc));
    _mm_blendv_epi8(a, inner, _mm_cmpgt_epi16(pa, _mm_min_epi16(pb, pc)))
}

/// Four bytes at `p`, zero-extended into the low four 16-bit lanes.
///
/// # Safety
/// Four bytes from `p` must be readable; the CPU must support SSE4.1.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "sse4.1")]
unsafe fn load4(p: *const u8) -> std::arch::x86_64::__m128i {
    use std::arch::x86_64::{_mm_cvtsi32_si128, _mm_setzero_si128, _mm_unpacklo_epi8};
    _mm_unpacklo_epi8(
        _mm_cvtsi32_si128(p.cast::<i32>().read_unaligned()),
        _mm_setzero_si128(),
    )
}

/// The Paeth filter for 3- and 4-byte pixels, where the CPU has SSE4.1 (x86-64 CPUs since
/// 2008); the scalar loop elsewhere.
fn paeth<const N: usize>(src: &[u8], prev: &[u8], cur: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    if N >= 3 && std::is_x86_feature_detected!("sse4.1") {
        // SAFETY: the CPU supports SSE4.1 (and so SSSE3), checked just above.
        unsafe { paeth_sse41::<N>(src, prev, cur) };
        return;
    }
    let (mut a, mut c) = ([0u8; N], [0u8; N]);
    for ((d, s), b) in cur
        .chunks_exact_mut(N)
        .zip(src.chunks_exact(N))
        .zip(prev.chunks_exact(N))
    {
        for k in 0..N {
            a[k] = s[k].wrapping_add(paeth_predictor(a[k], b[k], c[k]));
            d[k] = a[k];
            c[k] = b[k];
        }
    }
}

/// Two consecutive Paeth rows (`src0`, `src1`, filtered bytes) under `prev` into `pair` (the
/// two output rows, one after the other), where the CPU has SSE4.1; false elsewhere (the caller
/// then does one row at a time).
fn paeth_pair<const N: usize>(src0: &[u8], src1: &[u8], prev: &[u8], pair: &mut [u8]) -> bool {
    let stride = prev.len();
    if src0.len() != stride || src1.len() != stride || pair.len() != 2 * stride {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("sse4.1") {
        // SAFETY: the CPU supports SSE4.1 (checked just above); the lengths were checked.
        unsafe { paeth_pair_sse41::<N>(src0, src1, prev, pair) };
        return true;
    }
    false
}

/// Pixels `from..` of a Paeth row, one byte at a time (`cur`'s pixels before `from` are done).
fn paeth_from<const N: usize>(src: &[u8], prev: &[u8], cur: &mut [u8], from: usize) {
    for k in from * N..cur.len().min(src.len()).min(prev.len()) {
        let (a, c) = if k < N {
            (0, 0)
        } else {
            (cur[k - N], prev[k - N])
        };
        cur[k] = src[k].wrapping_add(paeth_predictor(a, prev[k], c));
    }
}

/// Two Paeth rows in one register, the second a pixel behind the first: row r's pixel j in the
/// low four lanes, row r + 1's pixel j - 1 in the high four. Each row's chain (a pixel waits for
/// the one to its left) is as long as in [`paeth_sse41`], but the two run side by side, so a
/// pair of rows costs about what one did. Row r + 1's upper neighbours are row r's outputs of
/// the step before, already in the register: nothing is read back from memory.
///
/// # Safety
/// The CPU must support SSE4.1; `src0`, `src1` and `prev` hold `stride` bytes and `pair`
/// twice that.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse4.1")]
unsafe fn paeth_pair_sse41<const N: usize>(src0: &[u8], src1: &[u8], prev: &[u8], pair: &mut [u8]) {
    use std::arch::x86_64::{
        _mm_add_epi8, _mm_cvtsi128_si32, _mm_extract_epi32, _mm_packus_epi16, _mm_setzero_si128,
        _mm_unpacklo_epi64,
    };
    let stride = prev.len();
    let n = stride / N;
    let (cur0, cur1) = pair.split_at_mut(stride);
    // Steps j < m write row r's pixel j and row r + 1's pixel j - 1, four bytes each: for RGB
    // the last pixel of a row would reach past it (into the next row, already written), so
    // there m stops one short and the byte loops below finish both rows.
    let m = if N == 3 { n.saturating_sub(1) } else { n };
    let (mut a, mut c) = (_mm_setzero_si128(), _mm_setzero_si128());
    let p0 = cur0.as_mut_ptr();
    let p1 = cur1.as_mut_ptr();
    for j in 0..m {
        let at = j * N;
        // Four bytes at `at` (and at `at - N`) lie inside each row: for N = 4 by j < n; for
        // N = 3 by j < n - 1, so 3 j + 4 <= 3 n - 2.
        let b0 = load4(prev.as_ptr().add(at));
        let x0 = load4(src0.as_ptr().add(at));
        let x1 = if j == 0 {
            _mm_setzero_si128()
        } else {
            load4(src1.as_ptr().add(at - N))
        };
        // Row r + 1's upper neighbour is row r's pixel j - 1: `a`'s low half.
        let b = _mm_unpacklo_epi64(b0, a);
        let x = _mm_unpacklo_epi64(x0, x1);
        let nearest = paeth_nearest(a, b, c);
        // At j = 0 the high half is 0 (all its inputs are): row r + 1's pixel 0 starts from
        // a = c = 0, as the filter's left edge says.
        a = _mm_add_epi8(nearest, x);
        c = b;
        let bytes = _mm_packus_epi16(a, a);
        p0.add(at)
            .cast::<i32>()
            .write_unaligned(_mm_cvtsi128_si32(bytes));
        if j > 0 {
            p1.add(at - N)
                .cast::<i32>()
                .write_unaligned(_mm_extract_epi32::<1>(bytes));
        }
    }
    // Row r from pixel m, then row r + 1 from pixel m - 1 (its row above is whole by then).
    paeth_from::<N>(src0, prev, cur0, m);
    paeth_from::<N>(src1, cur0, cur1, m.saturating_sub(1));
}

/// The Paeth filter one pixel per step in 16-bit lanes, without branches, as libpng and spng
/// do: the scalar predictor branches on every byte, and on camera images (TartanAir's rows are
/// mostly Paeth) those branches are unpredictable. Each pixel waits for the one to its left,
/// so what counts is the length of that chain: the choice is made as two comparisons against
/// min(pb, pc) (ties to a, then b, then c, as the specification breaks them), with SSSE3's abs,
/// SSE4.1's blends, and a byte add that wraps without a mask.
///
/// # Safety
/// The CPU must support SSE4.1.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "sse4.1")]
unsafe fn paeth_sse41<const N: usize>(src: &[u8], prev: &[u8], cur: &mut [u8]) {
    use std::arch::x86_64::{_mm_add_epi8, _mm_cvtsi128_si32, _mm_packus_epi16, _mm_setzero_si128};
    let n = cur.len().min(src.len()).min(prev.len()) / N;
    // Each step reads and writes four bytes: for 3-byte pixels the last pixel would reach past
    // the row, so it is done below from the bytes already written.
    let vector = if N == 3 { n.saturating_sub(1) } else { n };
    let (mut a, mut c) = (_mm_setzero_si128(), _mm_setzero_si128());
    for i in 0..vector {
        let at = i * N;
        // Pixel i's four bytes at i * N lie inside each slice: for N = 4 by `i < n`; for N = 3,
        // i < n - 1 gives 3 i + 4 <= 3 n - 2. The fourth byte written for N = 3 belongs to the
        // next pixel, which is written after it.
        let b = load4(prev.as_ptr().add(at));
        let x = load4(src.as_ptr().add(at));
        let nearest = paeth_nearest(a, b, c);
        // Both high bytes are zero, so a byte add is the sum modulo 256 in the low byte.
        a = _mm_add_epi8(nearest, x);
        let bytes = _mm_cvtsi128_si32(_mm_packus_epi16(a, a));
        cur.as_mut_ptr()
            .add(at)
            .cast::<i32>()
            .write_unaligned(bytes);
        c = b;
    }
    paeth_from::<N>(src, prev, cur, vector);
}

/// The Sub filter (each byte plus the byte one pixel to its left): a running sum per channel.
/// Where the CPU has SSSE3 (every x86-64 CPU of the last fifteen years) whole groups of pixels
/// are summed in one register first: the byte loop alone is bound by one store per byte, and
/// OpenCV writes every row with Sub, so this was most of the unfiltering. The bytes after the
/// last whole group, and every byte elsewhere, go through the loop below.
fn sub<const N: usize>(src: &[u8], cur: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    let done = if std::is_x86_feature_detected!("ssse3") {
        // SAFETY: the CPU supports SSSE3 (checked just above).
        unsafe { sub_ssse3::<N>(src, cur) }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    let mut a = [0u8; N];
    if done >= N {
        a.copy_from_slice(&cur[done - N..done]);
    }
    for (d, s) in cur[done..]
        .chunks_exact_mut(N)
        .zip(src[done..].chunks_exact(N))
    {
        for k in 0..N {
            a[k] = a[k].wrapping_add(s[k]);
            d[k] = a[k];
        }
    }
}

/// The Sub filter sixteen bytes at a time: a load holds `16 / N` whole pixels (four for RGB,
/// using 12 of its bytes); shifted adds turn it into running sums within the register, and one
/// add of the previous group's last pixel, repeated across the register, completes them. That
/// pixel is the one before plus this group's own last sum, so the chain from group to group is
/// a single add. Returns the bytes written (whole groups; the rest is the caller's).
///
/// # Safety
/// The CPU must support SSSE3.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "ssse3")]
unsafe fn sub_ssse3<const N: usize>(src: &[u8], cur: &mut [u8]) -> usize {
    use std::arch::x86_64::{
        __m128i, _mm_add_epi8, _mm_loadu_si128, _mm_setr_epi8, _mm_setzero_si128, _mm_shuffle_epi8,
        _mm_slli_si128, _mm_storeu_si128,
    };
    let n = src.len().min(cur.len());
    // Whole pixels per group, a power of two for the shift ladder below: RGB takes four (12
    // bytes), not five.
    let step = if N == 3 { 12 } else { 16 };
    // The byte indices of the group's last pixel, repeated (-1: a zero byte).
    let last = step as i8 - N as i8;
    let pick: [i8; 16] = std::array::from_fn(|k| if k < step { last + (k % N) as i8 } else { -1 });
    let pick = _mm_setr_epi8(
        pick[0], pick[1], pick[2], pick[3], pick[4], pick[5], pick[6], pick[7], pick[8], pick[9],
        pick[10], pick[11], pick[12], pick[13], pick[14], pick[15],
    );
    let local = |x: __m128i| match N {
        1 => {
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 1));
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 2));
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 4));
            _mm_add_epi8(x, _mm_slli_si128(x, 8))
        }
        2 => {
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 2));
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 4));
            _mm_add_epi8(x, _mm_slli_si128(x, 8))
        }
        3 => {
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 3));
            _mm_add_epi8(x, _mm_slli_si128(x, 6))
        }
        _ => {
            let x = _mm_add_epi8(x, _mm_slli_si128(x, 4));
            _mm_add_epi8(x, _mm_slli_si128(x, 8))
        }
    };
    let mut carry = _mm_setzero_si128();
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: 16 bytes from `i` lie inside both slices (`i + 16 <= n`).
        let sums = local(unsafe { _mm_loadu_si128(src.as_ptr().add(i).cast()) });
        // Bytes past `step` (RGB's last four) are stored too and rewritten after.
        unsafe { _mm_storeu_si128(cur.as_mut_ptr().add(i).cast(), _mm_add_epi8(sums, carry)) };
        carry = _mm_add_epi8(carry, _mm_shuffle_epi8(sums, pick));
        i += step;
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A PNG written by the `png` crate with one filter for every row.
    fn encoded(w: u32, h: u32, color: png::ColorType, filter: png::Filter, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, w, h);
            e.set_color(color);
            e.set_depth(png::BitDepth::Eight);
            e.set_filter(filter);
            let mut writer = e.write_header().unwrap();
            writer.write_image_data(data).unwrap();
        }
        out
    }

    fn reference(bytes: &[u8]) -> Vec<u8> {
        let mut r = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        buf
    }

    fn fast(bytes: &[u8]) -> Option<(Vec<u8>, (usize, usize, usize))> {
        let (mut out, mut raw, mut idat) = (Vec::new(), Vec::new(), Vec::new());
        let shape = decode(bytes, &mut out, &mut raw, &mut idat, |_, _, _| {
            Ok::<(), ()>(())
        })?
        .ok()?;
        Some((out, shape))
    }

    #[test]
    fn every_filter_and_colour_type_matches_the_png_crate() {
        let (w, h) = (37u32, 23u32);
        for (color, c) in [
            (png::ColorType::Grayscale, 1),
            (png::ColorType::GrayscaleAlpha, 2),
            (png::ColorType::Rgb, 3),
            (png::ColorType::Rgba, 4),
        ] {
            let data: Vec<u8> = (0..(w * h) as usize * c)
                .map(|i| ((i * 37 + i / 7 * 11) % 251) as u8)
                .collect();
            for filter in [
                png::Filter::NoFilter,
                png::Filter::Sub,
                png::Filter::Up,
                png::Filter::Avg,
                png::Filter::Paeth,
                png::Filter::Adaptive,
            ] {
                let bytes = encoded(w, h, color, filter, &data);
                let (pixels, shape) =
                    fast(&bytes).unwrap_or_else(|| panic!("{color:?} {filter:?} fell back"));
                assert_eq!(shape, (h as usize, w as usize, c));
                assert_eq!(pixels, reference(&bytes), "{color:?} {filter:?}");
                assert_eq!(pixels, data);
            }
        }
    }

    #[test]
    fn paeth_rows_of_every_width_match_the_png_crate() {
        // The SSE2 Paeth writes four bytes a pixel and leaves RGB's last pixel to the scalar
        // predictor: every width, noise-like rows (every predictor choice and tie taken).
        for (color, c) in [(png::ColorType::Rgb, 3), (png::ColorType::Rgba, 4)] {
            for w in 1..=19u32 {
                let data: Vec<u8> = (0..(w * 5) as usize * c)
                    .map(|i| ((i * 7919 + i * i * 31 + i / 5) % 256) as u8)
                    .collect();
                let bytes = encoded(w, 5, color, png::Filter::Paeth, &data);
                let (pixels, _) = fast(&bytes).expect("fast path");
                assert_eq!(pixels, reference(&bytes), "{color:?} width {w}");
                assert_eq!(pixels, data, "{color:?} width {w}");
            }
        }
    }

    #[test]
    fn avg_rows_of_every_width_match_the_png_crate() {
        // As for Paeth: four bytes a step in SIMD, RGB's last pixel in the byte loop. Noise-like
        // rows (odd sums, so the floor matters) and bytes from 250 up (so the add wraps).
        let noise = |i: usize| ((i * 7919 + i * i * 31 + i / 5) % 256) as u8;
        let bright = |i: usize| (250 + (i * 3 + i * i * 31) % 6) as u8;
        for (color, c) in [(png::ColorType::Rgb, 3), (png::ColorType::Rgba, 4)] {
            for w in 1..=19u32 {
                for values in [&noise as &dyn Fn(usize) -> u8, &bright] {
                    let data: Vec<u8> = (0..(w * 5) as usize * c).map(values).collect();
                    let bytes = encoded(w, 5, color, png::Filter::Avg, &data);
                    let (pixels, _) = fast(&bytes).expect("fast path");
                    assert_eq!(pixels, reference(&bytes), "{color:?} width {w}");
                    assert_eq!(pixels, data, "{color:?} width {w}");
                }
            }
        }
    }

    /// A PNG of `h` rows of `w` pixels (`c` bytes each) holding `raw` as its filtered rows
    /// (each a filter byte and `w * c` bytes): any bytes are a valid image, so the filters can
    /// be chosen row by row.
    fn png_of_filtered_rows(w: u32, h: u32, c: usize, raw: &[u8]) -> Vec<u8> {
        let color = match c {
            1 => 0u8,
            2 => 4,
            3 => 2,
            _ => 6,
        };
        let mut ihdr = Vec::new();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, color, 0, 0, 0]);
        let mut z = libdeflater::Compressor::new(libdeflater::CompressionLvl::fastest());
        let mut idat = vec![0; z.zlib_compress_bound(raw.len())];
        let len = z.zlib_compress(raw, &mut idat).unwrap();
        idat.truncate(len);
        let mut out = SIGNATURE.to_vec();
        for (kind, data) in [(&b"IHDR"[..], &ihdr[..]), (b"IDAT", &idat), (b"IEND", &[])] {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            let start = out.len();
            out.extend_from_slice(kind);
            out.extend_from_slice(data);
            let crc = crc32fast::hash(&out[start..]);
            out.extend_from_slice(&crc.to_be_bytes());
        }
        out
    }

    #[test]
    fn rows_of_mixed_filters_match_the_png_crate() {
        // Runs of Paeth rows of every length (pairs, and a pair's odd one out) between rows of
        // the other filters, at every width up to 19 and a wide one; noise-like bytes.
        let filters: [u8; 16] = [4, 4, 4, 1, 4, 4, 3, 4, 2, 4, 4, 4, 4, 0, 4, 3];
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        };
        for c in 1..=4usize {
            for w in (1..=19u32).chain([301]) {
                for start in [0, 1] {
                    let h = filters.len() as u32;
                    let mut raw = Vec::new();
                    for r in 0..h as usize {
                        raw.push(filters[(r + start) % filters.len()]);
                        raw.extend((0..w as usize * c).map(|_| next()));
                    }
                    let bytes = png_of_filtered_rows(w, h, c, &raw);
                    let (pixels, _) = fast(&bytes).expect("fast path");
                    assert_eq!(
                        pixels,
                        reference(&bytes),
                        "{c} channels, width {w}, start {start}"
                    );
                }
            }
        }
    }

    #[test]
    fn paeth_ties_decode_as_the_png_crate_does() {
        // Values from a small range make pa, pb and pc tie often: every tie-break is taken.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (color, c) in [(png::ColorType::Rgb, 3), (png::ColorType::Rgba, 4)] {
            for range in [4u64, 256] {
                let (w, h) = (257u32, 48u32);
                let data: Vec<u8> = (0..(w * h) as usize * c)
                    .map(|_| (next() % range) as u8)
                    .collect();
                let bytes = encoded(w, h, color, png::Filter::Paeth, &data);
                let (pixels, _) = fast(&bytes).expect("fast path");
                assert_eq!(pixels, data, "{color:?} values below {range}");
            }
        }
    }

    #[test]
    fn sub_rows_of_every_width_match_the_png_crate() {
        // The vector loop of `sub` covers whole groups and leaves a tail of up to 15 bytes to
        // the byte loop: every width up to a few groups, every pixel size, both meet.
        for (color, c) in [
            (png::ColorType::Grayscale, 1),
            (png::ColorType::GrayscaleAlpha, 2),
            (png::ColorType::Rgb, 3),
            (png::ColorType::Rgba, 4),
        ] {
            for w in 1..=40u32 {
                let data: Vec<u8> = (0..(w * 3) as usize * c)
                    .map(|i| ((i * 7919 + i * i * 31) % 256) as u8)
                    .collect();
                let bytes = encoded(w, 3, color, png::Filter::Sub, &data);
                let (pixels, _) = fast(&bytes).expect("fast path");
                assert_eq!(pixels, data, "{color:?} width {w}");
            }
        }
    }

    #[test]
    fn other_pngs_and_broken_ones_fall_back() {
        let data = vec![7u8; 8 * 4 * 3];
        let good = encoded(8, 4, png::ColorType::Rgb, png::Filter::Sub, &data);
        assert!(fast(&good).is_some());
        // 16-bit samples.
        let sixteen = {
            let mut out = Vec::new();
            let mut e = png::Encoder::new(&mut out, 2, 2);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            e.write_header().unwrap().write_image_data(&[0; 8]).unwrap();
            out
        };
        assert!(fast(&sixteen).is_none());
        // Truncated anywhere, a flipped header byte, a corrupted stream: never a panic.
        for cut in 0..good.len() {
            assert!(fast(&good[..cut]).is_none(), "cut at {cut}");
        }
        for i in 0..good.len() {
            let mut bad = good.clone();
            bad[i] ^= 0x41;
            if let Some((pixels, _)) = fast(&bad) {
                // Only bytes that no check covers (an ancillary chunk's, the IDAT CRC) may change
                // without a fall-back, and then the pixels are the right ones.
                assert_eq!(pixels, data, "byte {i}");
            }
        }
    }

    #[test]
    fn the_limits_see_the_header_before_any_allocation() {
        let bytes = encoded(
            8,
            4,
            png::ColorType::Rgba,
            png::Filter::Up,
            &[1u8; 8 * 4 * 4],
        );
        let (mut out, mut raw, mut idat) = (Vec::new(), Vec::new(), Vec::new());
        let refused = decode(&bytes, &mut out, &mut raw, &mut idat, |h, w, c| {
            Err((h, w, c))
        });
        assert_eq!(refused, Some(Err((4, 8, 4))));
        assert!(out.is_empty() && raw.is_empty());
    }
}
