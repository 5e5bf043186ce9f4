//! The area filter's two passes for CPUs with AVX2, eight output rows at a time.
//!
//! The portable passes (`filter_passes` in the parent module) run the vertical pass over whole
//! rows, which vectorises, and the horizontal pass one output pixel at a time, which does not:
//! its taps are a few neighbouring pixels of interleaved channels. Here a block of eight output
//! rows is computed together: the vertical pass as the portable one, into eight rows; an 8 x 8
//! transpose puts element `i` of all eight rows in one register, so that the horizontal pass
//! is a weighted sum of registers like the vertical one, eight rows per instruction; a last
//! transpose puts the rows back.
//!
//! The operations per value are those of the portable passes, in the same order (a product for
//! the first tap, then one product and one sum per tap; no fused multiply-add), so both give
//! identical bits.

use std::arch::x86_64::{
    __m256, _mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_permute2f128_ps, _mm256_set1_ps,
    _mm256_setzero_ps, _mm256_shuffle_ps, _mm256_storeu_ps, _mm256_unpackhi_ps, _mm256_unpacklo_ps,
};

use super::resample::{Taps, Window};

/// Resamples the first `TAKE` of `C` interleaved channels of `src` to planar `out`
/// (`TAKE x dh x dw`, `dh`/`dw` the lengths of `ty`/`tx`). `block`, `cols` and `sums` are
/// scratch.
///
/// Returns false, leaving `out` untouched, when a tap reaches outside the window or the window
/// outside its data (the portable passes then run and report it as they do).
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn filter<T: Copy + Into<f32>, const C: usize, const TAKE: usize>(
    src: &Window<'_, T>,
    tx: &Taps,
    ty: &Taps,
    out: &mut [f32],
    block: &mut Vec<f32>,
    cols: &mut Vec<f32>,
    sums: &mut Vec<f32>,
) -> bool {
    let (dh, dw) = (ty.spans.len(), tx.spans.len());
    let row_len = src.width * C;
    let fits = src.channels == C
        && TAKE <= C
        && out.len() == TAKE * dh * dw
        && ty.spans.iter().all(|&(f, n)| n > 0 && f + n <= src.height)
        && tx.spans.iter().all(|&(f, n)| n > 0 && f + n <= src.width)
        && src.x0 + src.width <= src.row_width
        && (src.y0 + src.height) * src.row_width * C <= src.data.len();
    if !fits || dh == 0 || dw == 0 {
        return false;
    }
    let yt: Vec<(usize, &[f32])> = ty.iter().collect();
    let xt: Vec<(usize, &[f32])> = tx.iter().collect();
    block.resize(row_len * 8, 0.0);
    cols.resize(row_len * 8, 0.0);
    sums.resize(TAKE * dw * 8, 0.0);
    let row_start = |y: usize| ((src.y0 + y) * src.row_width + src.x0) * C;
    let plane = dh * dw;
    for top in (0..dh).step_by(8) {
        let rows = 8.min(dh - top);
        // The block's last row stands in for missing ones; only `rows` rows are stored.
        let taps = |r: usize| yt[top + r.min(rows - 1)];
        // Vertical, one output row at a time over whole source rows (a few sequential streams
        // through memory, as the portable pass: summing a column of eight rows at once walks
        // thirty rows in parallel and measured slower on frames not in cache).
        for r in 0..8 {
            let (first, w) = taps(r);
            let acc = &mut block[r * row_len..(r + 1) * row_len];
            for (j, &wt) in w.iter().enumerate() {
                let start = row_start(first + j);
                let srow = &src.data[start..start + row_len];
                if j == 0 {
                    for (a, &v) in acc.iter_mut().zip(srow) {
                        *a = wt * v.into();
                    }
                } else {
                    for (a, &v) in acc.iter_mut().zip(srow) {
                        *a += wt * v.into();
                    }
                }
            }
        }
        // Element i of the eight rows -> cols[8 i .. 8 i + 8].
        let mut i = 0;
        while i + 8 <= row_len {
            let mut v = [_mm256_setzero_ps(); 8];
            for (r, lane) in v.iter_mut().enumerate() {
                // SAFETY: block holds 8 rows of row_len values and i + 8 <= row_len.
                *lane = unsafe { _mm256_loadu_ps(block.as_ptr().add(r * row_len + i)) };
            }
            // SAFETY: AVX2, as this function requires.
            for (k, x) in unsafe { transpose(v) }.into_iter().enumerate() {
                // SAFETY: cols holds 8 * row_len values and i + k < row_len.
                unsafe { _mm256_storeu_ps(cols.as_mut_ptr().add((i + k) * 8), x) };
            }
            i += 8;
        }
        for i in i..row_len {
            for r in 0..8 {
                cols[i * 8 + r] = block[r * row_len + i];
            }
        }
        // Horizontal, eight rows per register.
        for (dx, &(first, w)) in xt.iter().enumerate() {
            let mut acc = [_mm256_setzero_ps(); TAKE];
            for (j, &wt) in w.iter().enumerate() {
                let wv = _mm256_set1_ps(wt);
                let base = (first + j) * C;
                for (k, a) in acc.iter_mut().enumerate() {
                    // SAFETY: (first + j) < src.width (checked above), so base + k < row_len.
                    let x = unsafe { _mm256_loadu_ps(cols.as_ptr().add((base + k) * 8)) };
                    *a = _mm256_add_ps(*a, _mm256_mul_ps(wv, x));
                }
            }
            for (k, a) in acc.into_iter().enumerate() {
                // SAFETY: sums holds TAKE * dw * 8 values.
                unsafe { _mm256_storeu_ps(sums.as_mut_ptr().add((k * dw + dx) * 8), a) };
            }
        }
        // Back to rows: sums[k][dx][row] -> out[k][top + row][dx].
        for k in 0..TAKE {
            let mut dx = 0;
            while dx + 8 <= dw {
                let mut v = [_mm256_setzero_ps(); 8];
                for (q, lane) in v.iter_mut().enumerate() {
                    // SAFETY: dx + q < dw.
                    *lane = unsafe { _mm256_loadu_ps(sums.as_ptr().add((k * dw + dx + q) * 8)) };
                }
                // SAFETY: AVX2, as this function requires.
                for (r, x) in unsafe { transpose(v) }.into_iter().take(rows).enumerate() {
                    let at = k * plane + (top + r) * dw + dx;
                    // SAFETY: at + 8 <= (k + 1) * plane: dx + 8 <= dw and top + r < dh.
                    unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(at), x) };
                }
                dx += 8;
            }
            for dx in dx..dw {
                for r in 0..rows {
                    out[k * plane + (top + r) * dw + dx] = sums[(k * dw + dx) * 8 + r];
                }
            }
        }
    }
    true
}

/// An 8 x 8 transpose of `f32` lanes.
///
/// # Safety
/// The CPU must support AVX2.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn transpose(r: [__m256; 8]) -> [__m256; 8] {
    // Register shuffles only (an unsafe context: the caller guarantees AVX2).
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ]
}

#[cfg(test)]
mod tests {
    use super::super::resample::{filter, filter_portable, Taps, Window};

    fn check<T: Copy + Into<f32>>(
        data: &[T],
        (h, w, c): (usize, usize, usize),
        take: usize,
        win: (usize, usize, usize, usize),
        (dh, dw): (usize, usize),
    ) {
        let (y0, x0, wh, ww) = win;
        let src = Window {
            data,
            row_width: w,
            channels: c,
            y0,
            x0,
            height: wh,
            width: ww,
        };
        let _ = h;
        let fast = filter(&src, take, dh, dw);
        let (tx, ty) = (Taps::resample(ww, dw), Taps::resample(wh, dh));
        let portable = filter_portable(&src, take, dh, dw, &tx, &ty);
        assert_eq!(fast.len(), portable.len());
        let same = fast
            .iter()
            .zip(&portable)
            .all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(
            same,
            "{c} channels, take {take}, window {win:?} -> {dh}x{dw}"
        );
    }

    #[test]
    fn avx2_passes_give_the_portable_bits() {
        if !std::is_x86_feature_detected!("avx2") {
            return; // only the portable passes run on this CPU
        }
        let value = |i: usize| ((i * 2654435761) >> 7) % 251;
        for (c, take) in [(1, 1), (2, 2), (3, 3), (4, 3), (4, 4)] {
            for (h, w, dh, dw) in [
                (48, 64, 16, 16), // whole blocks
                (37, 53, 11, 13), // every tail: rows, columns, elements
                (30, 41, 7, 9),   // fewer rows than a block
                (9, 11, 20, 30),  // enlarging (bilinear taps)
                (17, 5, 3, 5),    // a source narrower than a register
            ] {
                let n = h * w * c;
                let u8s: Vec<u8> = (0..n).map(|i| value(i) as u8).collect();
                let u16s: Vec<u16> = (0..n).map(|i| (value(i) * 257) as u16).collect();
                let f32s: Vec<f32> = (0..n).map(|i| value(i) as f32 / 7.0 - 12.0).collect();
                let whole = (0, 0, h, w);
                check(&u8s, (h, w, c), take, whole, (dh, dw));
                check(&u16s, (h, w, c), take, whole, (dh, dw));
                check(&f32s, (h, w, c), take, whole, (dh, dw));
                // A crop window inside the frame.
                let win = (h / 4, w / 5, h - h / 4 - 1, w - w / 5 - 2);
                check(&f32s, (h, w, c), take, win, (dh, dw));
            }
        }
    }
}
