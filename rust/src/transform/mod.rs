//! Resize, crop, flip and colour jitter: one geometric transform applied to every modality of a
//! clip, each resampled the way its values need.
//!
//! Two stages, so that a cache can keep the first:
//! 1. `to_base`: the decoded frame (any size) is resampled to the base size (the output size,
//!    or larger when random crops are on) and becomes planar (C x H x W).
//! 2. `augment`: a crop window of the base is resampled to the output size, optionally flipped,
//!    and RGB is colour-jittered. Without crops and flips this stage is the identity.
//!
//! Resampling per kind: images use the area filter when shrinking (as OpenCV's INTER_AREA) and
//! bilinear when enlarging; depth uses nearest (or `min`, the nearest surface in the footprint,
//! so the sky at 10 000 m never blends into a foreground edge); flow is area-filtered and its
//! vectors scaled by the size ratio per axis (u by the width ratio, v by the height ratio) and
//! u negated by a horizontal flip; masks and segmentation use nearest.

use std::path::Path;
use std::sync::Arc;

use crate::decode::{FrameRef, PixelsRef};
use crate::error::{LoaderError, Result};
use crate::index::StreamKind;

#[cfg(target_arch = "x86_64")]
mod area_avx2;
mod geometry;
mod photometric;
mod resample;

pub use geometry::{draw_augment, flip_horizontal, output_intrinsics, Augment};
use photometric::jitter;
use resample::{filter, footprint_min, nearest, round_u8, whole, window_of};

/// How depth is resampled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthMode {
    Nearest,
    Min,
}

impl DepthMode {
    pub fn parse(name: &str) -> Option<DepthMode> {
        match name {
            "nearest" => Some(DepthMode::Nearest),
            "min" => Some(DepthMode::Min),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DepthMode::Nearest => "nearest",
            DepthMode::Min => "min",
        }
    }
}

/// The transform settings of a loader.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformConfig {
    /// Output (height, width).
    pub size: (usize, usize),
    /// Random crop area as a fraction of the frame, (min, max); (1, 1) turns crops off.
    pub crop_scale: (f64, f64),
    /// Random crop aspect ratio (width / height relative to the output's), (min, max).
    pub crop_ratio: (f64, f64),
    /// Probability of a horizontal flip per clip.
    pub hflip: f64,
    /// Colour jitter strengths (brightness, contrast, saturation), each factor drawn from
    /// `[1 - s, 1 + s]`; RGB only.
    pub color_jitter: (f64, f64, f64),
    pub depth_mode: DepthMode,
    /// Depth is clamped to `depth_max` (if set), then multiplied by `depth_scale`.
    pub depth_scale: f32,
    pub depth_max: Option<f32>,
    /// Flow vectors are multiplied by `flow_scale` after resizing (0.05 gives PWC-Net's scale).
    pub flow_scale: f32,
    /// Refuse depth and flow with NaN or inf.
    pub check_finite: bool,
}

impl Default for TransformConfig {
    fn default() -> Self {
        TransformConfig {
            size: (128, 128),
            crop_scale: (1.0, 1.0),
            crop_ratio: (3.0 / 4.0, 4.0 / 3.0),
            hflip: 0.0,
            color_jitter: (0.0, 0.0, 0.0),
            depth_mode: DepthMode::Nearest,
            depth_scale: 1.0,
            depth_max: None,
            flow_scale: 1.0,
            check_finite: true,
        }
    }
}

impl TransformConfig {
    pub fn validate(&self) -> Result<()> {
        let (h, w) = self.size;
        if h == 0 || w == 0 {
            return Err(LoaderError::config("size must be positive"));
        }
        let (lo, hi) = self.crop_scale;
        if !(0.0 < lo && lo <= hi && hi <= 1.0) {
            return Err(LoaderError::config(format!(
                "crop_scale must satisfy 0 < min <= max <= 1, got ({lo}, {hi})"
            )));
        }
        let (rlo, rhi) = self.crop_ratio;
        if !(0.0 < rlo && rlo <= rhi && rhi.is_finite()) {
            return Err(LoaderError::config(format!(
                "crop_ratio must satisfy 0 < min <= max (finite), got ({rlo}, {rhi})"
            )));
        }
        if !(0.0..=1.0).contains(&self.hflip) {
            return Err(LoaderError::config("hflip is a probability in [0, 1]"));
        }
        let (b, c, s) = self.color_jitter;
        if [b, c, s].iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(LoaderError::config(
                "color_jitter strengths must be in [0, 1]",
            ));
        }
        // The largest frame is the stage-1 base (the output size, enlarged when cropping) with 4
        // float channels.
        let (bh, bw) = self.base_size();
        let limit = crate::decode::Limits::get().max_frame_bytes;
        let fits = bh
            .checked_mul(bw)
            .and_then(|p| p.checked_mul(16))
            .is_some_and(|b| b <= limit);
        if !fits {
            return Err(LoaderError::config(format!(
                "size ({h}, {w}) needs frames over the limit of {limit} bytes (4 float channels of {bh}x{bw} \
                 before cropping); raise COMPASS_MAX_FRAME_BYTES to allow it"
            )));
        }
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Err(LoaderError::config(format!(
                "depth_scale must be finite and positive, got {}",
                self.depth_scale
            )));
        }
        if !self.flow_scale.is_finite() || self.flow_scale == 0.0 {
            return Err(LoaderError::config(format!(
                "flow_scale must be finite and non-zero, got {}",
                self.flow_scale
            )));
        }
        if let Some(m) = self.depth_max {
            if !(m.is_finite() && m > 0.0) {
                return Err(LoaderError::config(format!(
                    "depth_max must be finite and positive, got {m}"
                )));
            }
        }
        Ok(())
    }

    fn crops(&self) -> bool {
        self.crop_scale.0 < 1.0
    }

    /// The base size of stage 1: the output size, enlarged so that the smallest crop still
    /// covers the output at full resolution.
    pub fn base_size(&self) -> (usize, usize) {
        let (h, w) = self.size;
        if !self.crops() {
            return (h, w);
        }
        let f = 1.0 / self.crop_scale.0.sqrt();
        (
            (h as f64 * f).ceil() as usize,
            (w as f64 * f).ceil() as usize,
        )
    }
}

/// A planar frame (C x H x W).
#[derive(Debug, Clone, PartialEq)]
pub enum Planes {
    U8(Vec<u8>),
    F32(Vec<f32>),
}

#[derive(Debug, Clone, PartialEq)]
pub struct PlanarFrame {
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    pub data: Planes,
}

impl PlanarFrame {
    /// Bytes held, for the cache's budget.
    pub fn nbytes(&self) -> usize {
        match &self.data {
            Planes::U8(v) => v.len(),
            Planes::F32(v) => v.len() * 4,
        }
    }
}

// ------------------------------------------------------------------ stage 1

/// Stage 1: a decoded frame of stream `kind` to planar at the base size, with the value
/// conversions of its kind (RGB to 3 channels, depth clamped and scaled, flow vectors scaled).
///
/// # Errors
/// `Content` when the frame's dtype or channels do not suit the kind, or depth/flow hold NaN or
/// inf while `check_finite` is on.
pub fn to_base(
    path: &Path,
    frame: &FrameRef<'_>,
    kind: StreamKind,
    cfg: &TransformConfig,
) -> Result<PlanarFrame> {
    let (bh, bw) = cfg.base_size();
    let (h, w, c) = (frame.height, frame.width, frame.channels);
    if h == 0 || w == 0 || c == 0 {
        return Err(LoaderError::content(path, "empty image"));
    }
    let wrong = |what: &str| {
        LoaderError::content(
            path,
            format!(
                "a {} stream needs {what}, got {} with {c} channel(s)",
                kind.name(),
                frame.pixels.dtype_name()
            ),
        )
    };
    let planar = |channels, data| PlanarFrame {
        channels,
        height: bh,
        width: bw,
        data,
    };
    match kind {
        StreamKind::Image | StreamKind::Gray => {
            let take = if c >= 3 { 3 } else { 1 };
            let (mut values, unit) = match frame.pixels {
                PixelsRef::U8(v) => (filter(&whole(v, h, w, c), take, bh, bw), 1.0),
                PixelsRef::U16(v) => (filter(&whole(v, h, w, c), take, bh, bw), 1.0 / 257.0),
                PixelsRef::F32(_) => return Err(wrong("uint8 or uint16 pixels")),
            };
            if unit != 1.0 {
                values.iter_mut().for_each(|v| *v *= unit);
            }
            let n = bh * bw;
            let values = match (kind, take) {
                (StreamKind::Image, 1) => values.repeat(3),
                (StreamKind::Gray, 3) => (0..n)
                    .map(|i| 0.299 * values[i] + 0.587 * values[n + i] + 0.114 * values[2 * n + i])
                    .collect(),
                _ => values,
            };
            Ok(planar(kind.channels(), Planes::U8(round_u8(&values))))
        }
        StreamKind::Depth => {
            let converted: Vec<f32>;
            let values: &[f32] = match frame.pixels {
                PixelsRef::F32(v) => v,
                PixelsRef::U8(v) => {
                    converted = v.iter().map(|&x| x as f32).collect();
                    &converted
                }
                PixelsRef::U16(v) => {
                    converted = v.iter().map(|&x| x as f32).collect();
                    &converted
                }
            };
            depth_base(path, values, h, w, c, cfg)
        }
        StreamKind::Flow => {
            let PixelsRef::F32(v) = frame.pixels else {
                return Err(wrong("float32 or float16 values"));
            };
            if c < 2 {
                return Err(wrong("2 channels (u, v)"));
            }
            let mut values = filter(&whole(v, h, w, c), 2, bh, bw);
            // Every source value reaches some output through a tap (a NaN or inf times any
            // weight, zero included, stays non-finite), so the small output is checked and only
            // a failure pays for the search through the frame that names the pixel.
            if cfg.check_finite && !values.iter().fold(true, |ok, v| ok & v.is_finite()) {
                check_finite(path, v, c, 2)?;
            }
            let (su, sv) = (
                bw as f32 / w as f32 * cfg.flow_scale,
                bh as f32 / h as f32 * cfg.flow_scale,
            );
            let n = bh * bw;
            values[..n].iter_mut().for_each(|x| *x *= su);
            values[n..].iter_mut().for_each(|x| *x *= sv);
            Ok(planar(2, Planes::F32(values)))
        }
        StreamKind::Mask | StreamKind::Seg => {
            let PixelsRef::U8(v) = frame.pixels else {
                return Err(wrong("uint8 values"));
            };
            Ok(planar(1, Planes::U8(nearest(&whole(v, h, w, c), bh, bw))))
        }
    }
}

fn check_finite(path: &Path, values: &[f32], channels: usize, take: usize) -> Result<()> {
    // Fast path: a branch-free scan per chunk vectorises; only a failure pays for the precise
    // search.
    if values
        .chunks(4096)
        .all(|c| c.iter().fold(true, |ok, v| ok & v.is_finite()))
    {
        return Ok(());
    }
    let bad = values
        .chunks_exact(channels)
        .position(|px| px[..take].iter().any(|v| !v.is_finite()));
    match bad {
        Some(i) => Err(LoaderError::content(
            path,
            format!("NaN or inf at pixel {i} (row-major); these are not allowed here"),
        )),
        None => Ok(()),
    }
}

fn depth_base(
    path: &Path,
    values: &[f32],
    h: usize,
    w: usize,
    c: usize,
    cfg: &TransformConfig,
) -> Result<PlanarFrame> {
    let (bh, bw) = cfg.base_size();
    if cfg.check_finite {
        check_finite(path, values, c, 1)?;
    }
    let src = whole(values, h, w, c);
    let mut out = match cfg.depth_mode {
        DepthMode::Nearest => nearest(&src, bh, bw),
        DepthMode::Min => footprint_min(&src, bh, bw),
    };
    scale_depth(&mut out, cfg);
    Ok(PlanarFrame {
        channels: 1,
        height: bh,
        width: bw,
        data: Planes::F32(out),
    })
}

fn scale_depth(values: &mut [f32], cfg: &TransformConfig) {
    if cfg.depth_max.is_none() && cfg.depth_scale == 1.0 {
        return;
    }
    let max = cfg.depth_max.unwrap_or(f32::INFINITY);
    for v in values {
        *v = v.min(max) * cfg.depth_scale;
    }
}

/// [`augment`] of a shared base frame: the base itself (no copy) when the augmentation leaves it
/// as it is (no crop, no flip, no jitter, the base already at the output size) — every frame of
/// an unaugmented run, and every hit of the decoded-frame cache in one.
pub fn augment_shared(
    base: &Arc<PlanarFrame>,
    kind: StreamKind,
    aug: &Augment,
    cfg: &TransformConfig,
) -> Arc<PlanarFrame> {
    let whole =
        aug.crop == (0, 0, base.height, base.width) && (base.height, base.width) == cfg.size;
    let recolour = aug.jitter.is_some() && matches!(kind, StreamKind::Image | StreamKind::Gray);
    if whole && !aug.flip && !recolour {
        return Arc::clone(base);
    }
    Arc::new(augment(base, kind, aug, cfg))
}

/// Stage 2: crop, resize to the output size, flip and jitter one base frame of `kind`.
pub fn augment(
    base: &PlanarFrame,
    kind: StreamKind,
    aug: &Augment,
    cfg: &TransformConfig,
) -> PlanarFrame {
    let (oh, ow) = cfg.size;
    let (y0, x0, ch, cw) = aug.crop;
    let identity = (y0, x0, ch, cw) == (0, 0, base.height, base.width) && (ch, cw) == (oh, ow);
    let n_in = base.height * base.width;
    let mut out = if identity {
        base.clone()
    } else {
        let data = match (&base.data, kind) {
            (Planes::U8(v), StreamKind::Image | StreamKind::Gray) => {
                let mut all = Vec::with_capacity(base.channels * oh * ow);
                for c in 0..base.channels {
                    let win = window_of(&v[c * n_in..(c + 1) * n_in], base.width, aug.crop);
                    all.extend(round_u8(&filter(&win, 1, oh, ow)));
                }
                Planes::U8(all)
            }
            (Planes::U8(v), _) => {
                let win = window_of(&v[..n_in], base.width, aug.crop);
                Planes::U8(nearest(&win, oh, ow))
            }
            (Planes::F32(v), StreamKind::Flow) => {
                let mut all = Vec::with_capacity(2 * oh * ow);
                let scales = [ow as f32 / cw as f32, oh as f32 / ch as f32];
                for (c, s) in scales.iter().enumerate() {
                    let win = window_of(&v[c * n_in..(c + 1) * n_in], base.width, aug.crop);
                    all.extend(filter(&win, 1, oh, ow).into_iter().map(|x| x * s));
                }
                Planes::F32(all)
            }
            (Planes::F32(v), _) => {
                let win = window_of(&v[..n_in], base.width, aug.crop);
                Planes::F32(match cfg.depth_mode {
                    DepthMode::Nearest => nearest(&win, oh, ow),
                    DepthMode::Min => footprint_min(&win, oh, ow),
                })
            }
        };
        PlanarFrame {
            channels: base.channels,
            height: oh,
            width: ow,
            data,
        }
    };
    if aug.flip {
        flip_horizontal(&mut out, kind);
    }
    if let (Some(j), StreamKind::Image | StreamKind::Gray) = (aug.jitter, kind) {
        if let Planes::U8(v) = &mut out.data {
            jitter(v, out.channels, j);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::{Frame, Pixels};
    use crate::index::Intrinsics;
    use crate::rng::Rng;

    fn frame_f32(h: usize, w: usize, c: usize, f: impl Fn(usize, usize, usize) -> f32) -> Frame {
        let mut v = Vec::new();
        for y in 0..h {
            for x in 0..w {
                for ch in 0..c {
                    v.push(f(y, x, ch));
                }
            }
        }
        Frame {
            height: h,
            width: w,
            channels: c,
            pixels: Pixels::F32(v),
        }
    }

    fn cfg(h: usize, w: usize) -> TransformConfig {
        TransformConfig {
            size: (h, w),
            ..Default::default()
        }
    }

    #[test]
    fn area_downscale_averages_blocks() {
        let v: Vec<u8> = (0..16).map(|i| (i * 10) as u8).collect();
        let f = Frame {
            height: 4,
            width: 4,
            channels: 1,
            pixels: Pixels::U8(v),
        };
        let out = to_base(
            Path::new("a.png"),
            &f.as_ref(),
            StreamKind::Gray,
            &cfg(2, 2),
        )
        .unwrap();
        // Means of 2x2 blocks: (0,10,40,50) -> 25, (20,30,60,70) -> 45, ...
        assert_eq!(out.data, Planes::U8(vec![25, 45, 105, 125]));
    }

    #[test]
    fn flow_vectors_scale_per_axis() {
        let f = frame_f32(8, 16, 2, |_, _, c| if c == 0 { 4.0 } else { 2.0 });
        let out = to_base(
            Path::new("f.npy"),
            &f.as_ref(),
            StreamKind::Flow,
            &cfg(4, 4),
        )
        .unwrap();
        let Planes::F32(v) = out.data else { panic!() };
        // Width shrinks 4x, height 2x.
        assert!(v[..16].iter().all(|&u| (u - 1.0).abs() < 1e-6));
        assert!(v[16..].iter().all(|&x| (x - 1.0).abs() < 1e-6));
    }

    #[test]
    fn flip_negates_u_and_mirrors() {
        let f = frame_f32(2, 4, 2, |_, x, c| if c == 0 { x as f32 } else { 7.0 });
        let mut out = to_base(
            Path::new("f.npy"),
            &f.as_ref(),
            StreamKind::Flow,
            &cfg(2, 4),
        )
        .unwrap();
        flip_horizontal(&mut out, StreamKind::Flow);
        let Planes::F32(v) = out.data else { panic!() };
        assert_eq!(&v[..4], &[-3.0, -2.0, -1.0, -0.0]);
        assert_eq!(&v[8..12], &[7.0; 4]);
    }

    #[test]
    fn depth_min_keeps_the_foreground_edge() {
        // Column 0 sky, the rest a wall at 2 m; 6 -> 4 columns, so output column 0 covers
        // source columns 0 and 1.
        let f = frame_f32(2, 6, 1, |_, x, _| if x < 1 { 10000.0 } else { 2.0 });
        let mut c = cfg(1, 4);
        let near = to_base(Path::new("d.npy"), &f.as_ref(), StreamKind::Depth, &c).unwrap();
        c.depth_mode = DepthMode::Min;
        let min = to_base(Path::new("d.npy"), &f.as_ref(), StreamKind::Depth, &c).unwrap();
        let (Planes::F32(a), Planes::F32(b)) = (near.data, min.data) else {
            panic!()
        };
        // Every value is a real surface (no blend of 10000 and 2).
        assert!(a.iter().chain(&b).all(|&d| d == 2.0 || d == 10000.0));
        assert_eq!(a[0], 10000.0);
        assert_eq!(b[0], 2.0); // the nearest surface in the footprint wins
    }

    #[test]
    fn non_finite_depth_is_refused() {
        let f = frame_f32(
            2,
            2,
            1,
            |y, x, _| if y == 1 && x == 1 { f32::NAN } else { 1.0 },
        );
        let err = to_base(
            Path::new("d.npy"),
            &f.as_ref(),
            StreamKind::Depth,
            &cfg(2, 2),
        )
        .unwrap_err();
        assert!(err.to_string().contains("NaN or inf"));
    }

    #[test]
    fn non_finite_flow_is_refused_wherever_it_is() {
        // The check reads the resampled output: a NaN or inf at any source pixel, shrinking or
        // enlarging, must still reach it, and the error names the source pixel.
        let (h, w) = (7, 9);
        for (bh, bw) in [(3, 4), (7, 9), (10, 12)] {
            let c = cfg(bh, bw);
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                for at in 0..h * w * 2 {
                    let f = frame_f32(h, w, 2, |y, x, k| {
                        if (y * w + x) * 2 + k == at {
                            bad
                        } else {
                            1.0e30
                        }
                    });
                    let err = to_base(Path::new("f.npy"), &f.as_ref(), StreamKind::Flow, &c)
                        .unwrap_err()
                        .to_string();
                    assert!(err.contains(&format!("at pixel {} ", at / 2)), "{err}");
                }
            }
        }
        // A third channel is not flow: a NaN there is no error.
        let f = frame_f32(h, w, 3, |_, _, k| if k == 2 { f32::NAN } else { 1.0 });
        assert!(to_base(
            Path::new("f.npy"),
            &f.as_ref(),
            StreamKind::Flow,
            &cfg(3, 4)
        )
        .is_ok());
    }

    #[test]
    fn crop_resize_and_intrinsics_agree() {
        let mut c = cfg(4, 4);
        c.crop_scale = (0.25, 0.25);
        c.crop_ratio = (1.0, 1.0);
        assert_eq!(c.base_size(), (8, 8));
        let aug = Augment {
            crop: (2, 4, 4, 4),
            flip: false,
            jitter: None,
        };
        let f = frame_f32(8, 8, 2, |_, x, ch| if ch == 0 { x as f32 } else { 0.0 });
        let base = to_base(Path::new("f.npy"), &f.as_ref(), StreamKind::Flow, &c).unwrap();
        let out = augment(&base, StreamKind::Flow, &aug, &c);
        let Planes::F32(v) = out.data else { panic!() };
        assert_eq!(&v[..4], &[4.0, 5.0, 6.0, 7.0]);
        let k = Intrinsics {
            fx: 4.0,
            fy: 4.0,
            cx: 4.0,
            cy: 4.0,
        };
        let o = output_intrinsics(&k, (8, 8), &aug, &c);
        assert_eq!((o.fx, o.cx, o.cy), (4.0, 0.0, 2.0));
    }

    #[test]
    fn identity_augment_is_a_copy() {
        let c = cfg(2, 2);
        let base = PlanarFrame {
            channels: 3,
            height: 2,
            width: 2,
            data: Planes::U8((0..12).collect()),
        };
        let aug = draw_augment(&mut Rng::new(1), &c);
        assert_eq!(augment(&base, StreamKind::Image, &aug, &c), base);
    }
}
