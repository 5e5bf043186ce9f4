//! The built-in world: a ray-casting renderer of analytic scenes that writes exact RGB, depth,
//! optical flow (with TartanAir's mask) and segmentation in TartanAir's or KITTI's layout. Scenes
//! and camera paths are built in Python (`compass.synth`); the pixels are made here, in
//! parallel.

pub mod render;
pub mod scene;

use std::fs;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::decode::encode_npy;
use crate::error::{LoaderError, Result};
use crate::flow;
use crate::pose::Pose;
use render::{render_frame, Camera, Prepared, RenderedFrame};

/// Runs `f(i)` for `i in 0..n` on `threads` threads; results in order.
fn parallel_map<T: Send>(n: usize, threads: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let slots: Vec<Mutex<Option<T>>> = (0..n).map(|_| Mutex::new(None)).collect();
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, n.max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let value = f(i);
                if let Ok(mut slot) = slots[i].lock() {
                    *slot = Some(value);
                }
            });
        }
    });
    slots
        .into_iter()
        .filter_map(|m| m.into_inner().ok().flatten())
        .collect()
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    fs::write(path, bytes).map_err(|e| LoaderError::io(path, e))
}

fn png_rgb(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder
        .write_header()
        .map_err(|e| LoaderError::decode(path, format!("PNG encode: {e}")))?;
    writer
        .write_image_data(rgb)
        .map_err(|e| LoaderError::decode(path, format!("PNG encode: {e}")))?;
    drop(writer);
    Ok(out)
}

fn f32_bytes(values: &[f32]) -> &[u8] {
    bytemuck::cast_slice(values)
}

/// Which files a trajectory gets, and their names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameLayout {
    /// `image_left/NNNNNN_left.png`, `depth_left/NNNNNN_left_depth.npy`,
    /// `seg_left/NNNNNN_left_seg.npy`, `flow/NNNNNN_MMMMMM_{flow,mask}.npy`.
    TartanAir,
    /// KITTI odometry's `image_2/NNNNNN.png`, plus `flow/NNNNNN_MMMMMM_{flow,mask}.npy`.
    Kitti,
    /// RGB alone, `NNNNNN.png` (the racing and drone sets).
    Rgb,
}

impl FrameLayout {
    pub fn parse(name: &str) -> Option<FrameLayout> {
        match name {
            "tartanair" => Some(FrameLayout::TartanAir),
            "kitti" => Some(FrameLayout::Kitti),
            "rgb" => Some(FrameLayout::Rgb),
            _ => None,
        }
    }

    fn folders(self) -> &'static [&'static str] {
        match self {
            FrameLayout::TartanAir => &["image_left", "depth_left", "seg_left", "flow"],
            FrameLayout::Kitti => &["image_2", "flow"],
            FrameLayout::Rgb => &[],
        }
    }

    fn image(self, t: usize) -> String {
        match self {
            FrameLayout::TartanAir => format!("image_left/{t:06}_left.png"),
            FrameLayout::Kitti => format!("image_2/{t:06}.png"),
            FrameLayout::Rgb => format!("{t:06}.png"),
        }
    }

    fn flow(self) -> bool {
        self != FrameLayout::Rgb
    }
}

/// Renders frames `start..end` of a trajectory seen from `poses` and writes them under `dir`
/// in `layout` (for every frame with a successor, flow and mask too, where the layout has
/// them). Poses, times and calibration files are the caller's.
///
/// # Errors
/// `Config` for a bad range, `Io` when a file cannot be written.
#[allow(clippy::too_many_arguments)]
pub fn write_frames(
    scene: &Prepared,
    cam: &Camera,
    poses: &[Pose],
    dir: &Path,
    layout: FrameLayout,
    start: usize,
    end: usize,
    threads: usize,
) -> Result<()> {
    if start > end || end > poses.len() {
        return Err(LoaderError::config(format!(
            "frame range {start}..{end} outside the {} poses",
            poses.len()
        )));
    }
    for sub in std::iter::once(&"").chain(layout.folders()) {
        let d = dir.join(sub);
        fs::create_dir_all(&d).map_err(|e| LoaderError::io(&d, e))?;
    }
    // One frame past the range, so that its last frame gets its flow.
    let last = if layout.flow() {
        (end + 1).min(poses.len())
    } else {
        end
    };
    let frames: Vec<RenderedFrame> = parallel_map(last - start, threads, |i| {
        render_frame(scene, cam, &poses[start + i])
    });
    let (w, h) = (cam.width, cam.height);
    let results = parallel_map(end - start, threads, |i| -> Result<()> {
        let t = start + i;
        let f = &frames[i];
        let p = dir.join(layout.image(t));
        write(&p, &png_rgb(&p, w, h, &f.rgb)?)?;
        if layout == FrameLayout::TartanAir {
            let p = dir.join(format!("depth_left/{t:06}_left_depth.npy"));
            write(&p, &encode_npy(&[h, w], "<f4", f32_bytes(&f.depth)))?;
            let p = dir.join(format!("seg_left/{t:06}_left_seg.npy"));
            write(&p, &encode_npy(&[h, w], "|u1", &f.seg))?;
        }
        if layout.flow() && t + 1 < poses.len() {
            let next = &frames[i + 1];
            let (flow, mask) =
                flow::flow_and_mask(&cam.view(), &f.depth, &next.depth, &poses[t], &poses[t + 1]);
            let p = dir.join(format!("flow/{t:06}_{:06}_flow.npy", t + 1));
            write(&p, &encode_npy(&[h, w, 2], "<f4", f32_bytes(&flow)))?;
            let p = dir.join(format!("flow/{t:06}_{:06}_mask.npy", t + 1));
            write(&p, &encode_npy(&[h, w], "|u1", &mask))?;
        }
        Ok(())
    });
    results.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::render::*;
    use super::scene::Scene;
    use super::*;

    const SCENE: &str = r#"{
      "objects": [
        {"shape": {"type": "plane", "normal": [0, 0, -1], "offset": 0}, "id": 1,
         "material": {"texture": "checker", "color": [0.8, 0.8, 0.8], "color2": [0.2, 0.2, 0.2], "scale": 1.0}},
        {"shape": {"type": "box", "center": [6, 0, -1], "half": [0.5, 0.5, 1], "yaw": 0.3}, "id": 2,
         "material": {"texture": "bricks", "color": [0.7, 0.3, 0.2], "color2": [0.9, 0.9, 0.9], "scale": 0.5}},
        {"shape": {"type": "sphere", "center": [8, 2, -1.5], "radius": 1}, "id": 3,
         "material": {"texture": "noise", "color": [0.1, 0.5, 0.2], "color2": [0.6, 0.8, 0.3], "scale": 0.3}},
        {"shape": {"type": "cylinder", "x": 7, "y": -2, "radius": 0.4, "z0": -3, "z1": 0}, "id": 4,
         "material": {"texture": "stripes", "color": [0.2, 0.2, 0.8], "color2": [0.9, 0.9, 0.2], "scale": 0.4}}
      ],
      "lighting": {"sun_dir": [0.3, 0.2, -1], "sun_color": [0.9, 0.85, 0.8], "ambient": [0.25, 0.25, 0.3],
                   "sky_top": [0.3, 0.5, 0.9], "sky_horizon": [0.8, 0.85, 0.9], "fog_color": [0.7, 0.7, 0.75],
                   "fog_density": 0.01}
    }"#;

    fn pose(x: f64, y: f64) -> Pose {
        Pose {
            t: [x, y, -1.5],
            q: [0.0, 0.0, 0.0, 1.0],
        }
    }

    #[test]
    fn ground_depth_matches_geometry() {
        let scene = Prepared::new(Scene::from_json(SCENE).unwrap());
        let cam = Camera::tartanair(64, 48);
        let f = render_frame(&scene, &cam, &pose(0.0, 0.0));
        // The bottom row looks down at (v - cy) / fy = 23 / 32: the ground 1.5 m below is hit at
        // z-depth 1.5 / (23 / 32).
        let z = f.depth[47 * 64 + 5];
        assert!((z as f64 - 1.5 * 32.0 / 23.0).abs() < 1e-4, "{z}");
        assert_eq!(f.seg[47 * 64 + 5], 1);
        // The top row looks at the sky.
        assert_eq!(f.depth[0], SKY_DEPTH);
        assert_eq!(f.seg[0], 0);
        assert!(f.seg.contains(&2) && f.seg.contains(&3) && f.seg.contains(&4));
    }

    #[test]
    fn flow_of_a_forward_step_and_out_of_view_mask() {
        let scene = Prepared::new(Scene::from_json(SCENE).unwrap());
        let cam = Camera::tartanair(64, 48);
        let (a, b) = (pose(0.0, 0.0), pose(0.5, 0.0));
        let fa = render_frame(&scene, &cam, &a);
        let fb = render_frame(&scene, &cam, &b);
        let (flow, mask) = flow::flow_and_mask(&cam.view(), &fa.depth, &fb.depth, &a, &b);
        // Moving forward, ground pixels below the centre move down and out.
        let i = 47 * 64 + 5;
        assert!(flow[2 * i + 1] > 0.0 && flow[2 * i] < 0.0);
        assert_eq!(mask[i], flow::MASK_OUT_OF_VIEW);
        assert!(mask.contains(&flow::MASK_VALID));
    }

    #[test]
    fn writes_the_tartanair_layout() {
        let scene = Prepared::new(Scene::from_json(SCENE).unwrap());
        let cam = Camera::tartanair(32, 24);
        let poses: Vec<Pose> = (0..4).map(|i| pose(0.2 * i as f64, 0.0)).collect();
        let dir = tempfile::tempdir().unwrap();
        write_frames(
            &scene,
            &cam,
            &poses,
            dir.path(),
            FrameLayout::TartanAir,
            0,
            2,
            2,
        )
        .unwrap();
        write_frames(
            &scene,
            &cam,
            &poses,
            dir.path(),
            FrameLayout::TartanAir,
            2,
            4,
            2,
        )
        .unwrap();
        assert!(dir.path().join("image_left/000003_left.png").is_file());
        assert!(dir.path().join("flow/000002_000003_flow.npy").is_file());
        assert!(!dir.path().join("flow/000003_000004_flow.npy").exists());
        assert!(write_frames(
            &scene,
            &cam,
            &poses,
            dir.path(),
            FrameLayout::TartanAir,
            3,
            9,
            1
        )
        .is_err());
        let kitti = dir.path().join("kitti");
        write_frames(&scene, &cam, &poses, &kitti, FrameLayout::Kitti, 0, 4, 2).unwrap();
        assert!(kitti.join("image_2/000003.png").is_file());
        assert!(kitti.join("flow/000002_000003_mask.npy").is_file());
        assert!(!kitti.join("depth_left").exists());
        let rgb = dir.path().join("rgb");
        write_frames(&scene, &cam, &poses, &rgb, FrameLayout::Rgb, 0, 4, 2).unwrap();
        assert_eq!(fs::read_dir(&rgb).unwrap().count(), 4);
    }

    #[test]
    fn bad_scenes_are_refused() {
        assert!(Scene::from_json("{}").is_err());
        let bad = SCENE.replace("\"radius\": 1}", "\"radius\": -1}");
        assert!(Scene::from_json(&bad)
            .unwrap_err()
            .to_string()
            .contains("object 2"));
    }
}
