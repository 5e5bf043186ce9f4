//! The geometric part of a clip's augmentation: its random crop window and flip, drawn once per
//! clip, what they do to the camera intrinsics, and the flip itself.

use super::{PlanarFrame, Planes, TransformConfig};
use crate::index::{Intrinsics, StreamKind};
use crate::rng::Rng;

/// The random part of a clip's transform, shared by all its frames and modalities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augment {
    /// Crop window in base pixels: (y0, x0, height, width).
    pub crop: (usize, usize, usize, usize),
    pub flip: bool,
    /// (brightness, contrast, saturation) factors; `None` when jitter is off.
    pub jitter: Option<(f32, f32, f32)>,
}

/// Draws a clip's augmentation from its RNG stream.
pub fn draw_augment(rng: &mut Rng, cfg: &TransformConfig) -> Augment {
    let (bh, bw) = cfg.base_size();
    let crop = if cfg.crops() {
        let area = rng.uniform(cfg.crop_scale.0, cfg.crop_scale.1);
        let (rlo, rhi) = cfg.crop_ratio;
        let ratio = rng.uniform(rlo.ln(), rhi.ln()).exp();
        let ch = ((bh as f64 * (area / ratio).sqrt()).round() as usize).clamp(1, bh);
        let cw = ((bw as f64 * (area * ratio).sqrt()).round() as usize).clamp(1, bw);
        let y0 = rng.below(bh - ch + 1);
        let x0 = rng.below(bw - cw + 1);
        (y0, x0, ch, cw)
    } else {
        (0, 0, bh, bw)
    };
    let flip = cfg.hflip > 0.0 && rng.unit() < cfg.hflip;
    let (b, c, s) = cfg.color_jitter;
    let jitter = (b > 0.0 || c > 0.0 || s > 0.0).then(|| {
        let mut factor = |strength: f64| rng.uniform(1.0 - strength, 1.0 + strength) as f32;
        (factor(b), factor(c), factor(s))
    });
    Augment { crop, flip, jitter }
}

/// Intrinsics of the output image, given those of the stored frame of `src` size.
pub fn output_intrinsics(
    k: &Intrinsics,
    src: (usize, usize),
    aug: &Augment,
    cfg: &TransformConfig,
) -> Intrinsics {
    let (bh, bw) = cfg.base_size();
    let (y0, x0, ch, cw) = aug.crop;
    let (oh, ow) = cfg.size;
    let (sxa, sya) = (bw as f64 / src.1 as f64, bh as f64 / src.0 as f64);
    let (sxb, syb) = (ow as f64 / cw as f64, oh as f64 / ch as f64);
    let mut cx = (k.cx * sxa - x0 as f64) * sxb;
    if aug.flip {
        cx = ow as f64 - cx;
    }
    Intrinsics {
        fx: k.fx * sxa * sxb,
        fy: k.fy * sya * syb,
        cx,
        cy: (k.cy * sya - y0 as f64) * syb,
    }
}

/// Mirrors every row; flow's u component changes sign.
pub fn flip_horizontal(frame: &mut PlanarFrame, kind: StreamKind) {
    let w = frame.width;
    match &mut frame.data {
        Planes::U8(v) => v.chunks_exact_mut(w).for_each(|row| row.reverse()),
        Planes::F32(v) => {
            v.chunks_exact_mut(w).for_each(|row| row.reverse());
            if kind == StreamKind::Flow {
                let n = frame.height * w;
                v[..n].iter_mut().for_each(|u| *u = -*u);
            }
        }
    }
}
