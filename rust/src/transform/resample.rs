//! The resampling filters: area (coverage) when shrinking, bilinear when enlarging, nearest,
//! and the footprint minimum for depth; separable passes over a window of an interleaved or
//! planar source, with AVX2 passes (`area_avx2.rs`) that give the portable passes' bits.

#[cfg(target_arch = "x86_64")]
use super::area_avx2;

thread_local! {
    /// The intermediate rows of `filter_portable`, reused: a fresh megabyte per frame costs
    /// page faults.
    static ROWS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// The transposed columns and sums of the AVX2 passes, reused likewise.
    #[cfg(target_arch = "x86_64")]
    static AVX2_SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new(), Vec::new())) };
}

/// Separable filter taps: for each output index, `(first source index, weights)`.
pub(super) struct Taps {
    pub(super) spans: Vec<(usize, usize)>,
    pub(super) weights: Vec<f32>,
}

impl Taps {
    /// Area (coverage) weights when shrinking, bilinear (half-pixel centres) when enlarging.
    pub(super) fn resample(src: usize, dst: usize) -> Taps {
        if src >= dst {
            Taps::area(src, dst)
        } else {
            Taps::bilinear(src, dst)
        }
    }

    pub(super) fn area(src: usize, dst: usize) -> Taps {
        let scale = src as f64 / dst as f64;
        let mut spans = Vec::with_capacity(dst);
        let mut weights = Vec::new();
        for d in 0..dst {
            let (a, b) = (d as f64 * scale, (d + 1) as f64 * scale);
            let first = a.floor() as usize;
            let last = (b.ceil() as usize).min(src);
            let start = weights.len();
            for s in first..last {
                let cover = (b.min((s + 1) as f64) - a.max(s as f64)).max(0.0);
                weights.push((cover / scale) as f32);
            }
            spans.push((first, weights.len() - start));
        }
        Taps { spans, weights }
    }

    pub(super) fn bilinear(src: usize, dst: usize) -> Taps {
        let scale = src as f64 / dst as f64;
        let mut spans = Vec::with_capacity(dst);
        let mut weights = Vec::with_capacity(dst * 2);
        for d in 0..dst {
            let x = ((d as f64 + 0.5) * scale - 0.5).max(0.0);
            let i = (x.floor() as usize).min(src - 1);
            let f = (x - i as f64) as f32;
            if i + 1 < src {
                spans.push((i, 2));
                weights.extend([1.0 - f, f]);
            } else {
                spans.push((i, 1));
                weights.push(1.0);
            }
        }
        Taps { spans, weights }
    }

    pub(super) fn iter(&self) -> impl Iterator<Item = (usize, &[f32])> {
        let mut offset = 0;
        self.spans.iter().map(move |&(first, n)| {
            let w = &self.weights[offset..offset + n];
            offset += n;
            (first, w)
        })
    }
}

/// A window of an interleaved source: `channels` values per pixel, rows of `row_width` pixels.
pub(super) struct Window<'a, T> {
    pub(super) data: &'a [T],
    pub(super) row_width: usize,
    pub(super) channels: usize,
    pub(super) y0: usize,
    pub(super) x0: usize,
    pub(super) height: usize,
    pub(super) width: usize,
}

/// Resamples the first `take` channels of a window to `dh x dw` planar float planes.
///
/// Where the CPU has AVX2, eight output rows at a time (`area_avx2`); elsewhere the portable
/// passes below. Both give identical bits (tested).
pub(super) fn filter<T: Copy + Into<f32>>(
    src: &Window<T>,
    take: usize,
    dh: usize,
    dw: usize,
) -> Vec<f32> {
    let tx = Taps::resample(src.width, dw);
    let ty = Taps::resample(src.height, dh);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        let mut out = vec![0f32; take * dh * dw];
        let done = AVX2_SCRATCH.with(|scratch| {
            let (block, cols, sums) = &mut *scratch.borrow_mut();
            let (tx, ty, o) = (&tx, &ty, &mut out);
            // SAFETY (every arm): the CPU supports AVX2 (checked just above).
            match (src.channels, take) {
                (1, 1) => unsafe {
                    area_avx2::filter::<T, 1, 1>(src, tx, ty, o, block, cols, sums)
                },
                (2, 2) => unsafe {
                    area_avx2::filter::<T, 2, 2>(src, tx, ty, o, block, cols, sums)
                },
                (3, 3) => unsafe {
                    area_avx2::filter::<T, 3, 3>(src, tx, ty, o, block, cols, sums)
                },
                (4, 3) => unsafe {
                    area_avx2::filter::<T, 4, 3>(src, tx, ty, o, block, cols, sums)
                },
                (4, 4) => unsafe {
                    area_avx2::filter::<T, 4, 4>(src, tx, ty, o, block, cols, sums)
                },
                _ => false,
            }
        });
        if done {
            return out;
        }
    }
    filter_portable(src, take, dh, dw, &tx, &ty)
}

/// [`filter`] by the portable passes: the vertical pass first, a weighted sum of whole source
/// rows (contiguous, so it vectorises), leaving only `dh` rows for the strided horizontal pass.
pub(super) fn filter_portable<T: Copy + Into<f32>>(
    src: &Window<T>,
    take: usize,
    dh: usize,
    dw: usize,
    tx: &Taps,
    ty: &Taps,
) -> Vec<f32> {
    let row_len = src.width * src.channels;
    ROWS.with(|rows| {
        let mut rows = rows.borrow_mut();
        // No zeroing: the first tap of each row overwrites it.
        rows.resize(dh * row_len, 0.0);
        filter_passes(src, take, dh, dw, tx, ty, &mut rows)
    })
}

pub(super) fn filter_passes<T: Copy + Into<f32>>(
    src: &Window<T>,
    take: usize,
    dh: usize,
    dw: usize,
    tx: &Taps,
    ty: &Taps,
    rows: &mut [f32],
) -> Vec<f32> {
    let row_len = src.width * src.channels;
    for (acc, (first, w)) in rows.chunks_exact_mut(row_len).zip(ty.iter()) {
        for (j, &wt) in w.iter().enumerate() {
            let start = ((src.y0 + first + j) * src.row_width + src.x0) * src.channels;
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
    debug_assert!(take <= 4 && take <= src.channels);
    let mut out = vec![0f32; take * dh * dw];
    // The channel count as a constant: the tap loop unrolls over whole pixels.
    match (src.channels, take) {
        (1, 1) => horizontal::<1, 1>(rows, row_len, tx, dw, &mut out),
        (2, 2) => horizontal::<2, 2>(rows, row_len, tx, dw, &mut out),
        (3, 3) => horizontal::<3, 3>(rows, row_len, tx, dw, &mut out),
        (4, 3) => horizontal::<4, 3>(rows, row_len, tx, dw, &mut out),
        (4, 4) => horizontal::<4, 4>(rows, row_len, tx, dw, &mut out),
        (c, t) => horizontal_any(rows, row_len, tx, dw, c, t, &mut out),
    }
    out
}

/// The horizontal pass over `C`-channel rows, the first `TAKE` channels kept, to planar output.
#[inline(always)]
pub(super) fn horizontal<const C: usize, const TAKE: usize>(
    rows: &[f32],
    row_len: usize,
    tx: &Taps,
    dw: usize,
    out: &mut [f32],
) {
    let plane = out.len() / TAKE;
    for (dy, row) in rows.chunks_exact(row_len).enumerate() {
        let pixels = &row[..row_len / C * C];
        for (dx, (first, w)) in tx.iter().enumerate() {
            let mut acc = [0f32; TAKE];
            let taps = &pixels[first * C..(first + w.len()) * C];
            for (px, &wt) in taps.chunks_exact(C).zip(w) {
                for k in 0..TAKE {
                    acc[k] += wt * px[k];
                }
            }
            for (k, &a) in acc.iter().enumerate() {
                out[k * plane + dy * dw + dx] = a;
            }
        }
    }
}

/// [`horizontal`] for any other channel layout.
pub(super) fn horizontal_any(
    rows: &[f32],
    row_len: usize,
    tx: &Taps,
    dw: usize,
    channels: usize,
    take: usize,
    out: &mut [f32],
) {
    let plane = out.len() / take.max(1);
    for (dy, row) in rows.chunks_exact(row_len).enumerate() {
        for (dx, (first, w)) in tx.iter().enumerate() {
            let mut acc = [0f32; 4];
            for (j, &wt) in w.iter().enumerate() {
                let px = &row[(first + j) * channels..(first + j) * channels + take];
                for (a, &v) in acc.iter_mut().zip(px) {
                    *a += wt * v;
                }
            }
            for (c, &a) in acc.iter().take(take).enumerate() {
                out[c * plane + dy * dw + dx] = a;
            }
        }
    }
}

/// Nearest-neighbour source index for each of `dst` outputs of a `src`-long axis.
pub(super) fn nearest_index(src: usize, dst: usize) -> Vec<usize> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| (((d as f64 + 0.5) * scale) as usize).min(src - 1))
        .collect()
}

/// Channel 0 of a window, nearest-resampled to `dh x dw`.
pub(super) fn nearest<T: Copy>(src: &Window<T>, dh: usize, dw: usize) -> Vec<T> {
    let xs = nearest_index(src.width, dw);
    let ys = nearest_index(src.height, dh);
    let mut out = Vec::with_capacity(dh * dw);
    for &y in &ys {
        let row = (src.y0 + y) * src.row_width + src.x0;
        out.extend(xs.iter().map(|&x| src.data[(row + x) * src.channels]));
    }
    out
}

/// Channel 0 of a window: the minimum over each output pixel's footprint.
pub(super) fn footprint_min(src: &Window<f32>, dh: usize, dw: usize) -> Vec<f32> {
    let span = |d: usize, n: usize, s: usize| {
        let a = d * s / n;
        let b = ((d + 1) * s).div_ceil(n).max(a + 1).min(s);
        a..b
    };
    let mut out = Vec::with_capacity(dh * dw);
    for dy in 0..dh {
        for dx in 0..dw {
            let mut m = f32::INFINITY;
            for y in span(dy, dh, src.height) {
                let row = (src.y0 + y) * src.row_width + src.x0;
                for x in span(dx, dw, src.width) {
                    m = m.min(src.data[(row + x) * src.channels]);
                }
            }
            out.push(m);
        }
    }
    out
}

pub(super) fn round_u8(values: &[f32]) -> Vec<u8> {
    values
        .iter()
        .map(|&v| (v + 0.5).clamp(0.0, 255.0) as u8)
        .collect()
}

pub(super) fn whole<T>(data: &[T], height: usize, width: usize, channels: usize) -> Window<'_, T> {
    Window {
        data,
        row_width: width,
        channels,
        y0: 0,
        x0: 0,
        height,
        width,
    }
}

/// The crop window `(y0, x0, h, w)` of one plane of width `row_width`.
pub(super) fn window_of<T>(
    plane: &[T],
    row_width: usize,
    (y0, x0, height, width): (usize, usize, usize, usize),
) -> Window<'_, T> {
    Window {
        data: plane,
        row_width,
        channels: 1,
        y0,
        x0,
        height,
        width,
    }
}
