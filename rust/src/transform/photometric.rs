//! The photometric part of an augmentation: colour jitter of RGB (and gray) frames.

use super::resample::round_u8;

/// Brightness, contrast and saturation, in that order, on planar uint8 (1 or 3 channels).
pub(super) fn jitter(v: &mut [u8], channels: usize, (b, c, s): (f32, f32, f32)) {
    let n = v.len() / channels;
    let mut f: Vec<f32> = v.iter().map(|&x| x as f32 * b).collect();
    let gray = |f: &[f32], i: usize| {
        if channels == 3 {
            0.299 * f[i] + 0.587 * f[n + i] + 0.114 * f[2 * n + i]
        } else {
            f[i]
        }
    };
    let mean = (0..n).map(|i| gray(&f, i)).sum::<f32>() / n.max(1) as f32;
    f.iter_mut().for_each(|x| *x = mean + (*x - mean) * c);
    if channels == 3 {
        for i in 0..n {
            let g = gray(&f, i);
            for ch in 0..3 {
                let x = &mut f[ch * n + i];
                *x = g + (*x - g) * s;
            }
        }
    }
    v.copy_from_slice(&round_u8(&f));
}
