//! Bindings of the built-in world's renderer (`rust/src/synth`).

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::error::LoaderError;
use crate::pose::{normalize, Pose};
use crate::synth::render::{render_frame, Camera, Prepared};
use crate::synth::scene::Scene;
use crate::synth::{write_frames, FrameLayout};

use super::arrays::vec_to_numpy;
use super::{run_detached, to_pyerr};

fn pose_of(v: [f64; 7]) -> PyResult<Pose> {
    let q = normalize([v[3], v[4], v[5], v[6]])
        .ok_or_else(|| to_pyerr(LoaderError::config("pose quaternion must be non-zero")))?;
    Ok(Pose {
        t: [v[0], v[1], v[2]],
        q,
    })
}

fn camera(size: (usize, usize)) -> PyResult<Camera> {
    let (h, w) = size;
    if h == 0 || w == 0 {
        return Err(to_pyerr(LoaderError::config("size must be positive")));
    }
    Ok(Camera::tartanair(w, h))
}

/// Renders one frame of a scene (JSON, see `compass.synth.scenes`) from `pose`
/// (`tx ty tz qx qy qz qw`, camera-to-world, NED) at `size` = (height, width) with TartanAir's
/// intrinsics scaled to the size.
///
/// Returns:
///     {"rgb": uint8 (H, W, 3), "depth": float32 (H, W) z-depth in metres (sky 10000),
///      "seg": uint8 (H, W) object ids (sky 0)}.
#[pyfunction]
pub fn synth_render<'py>(
    py: Python<'py>,
    scene: &str,
    pose: [f64; 7],
    size: (usize, usize),
) -> PyResult<Bound<'py, PyDict>> {
    let scene = Prepared::new(Scene::from_json(scene).map_err(to_pyerr)?);
    let (pose, cam) = (pose_of(pose)?, camera(size)?);
    let frame = run_detached(py, move || Ok(render_frame(&scene, &cam, &pose)))?;
    let (h, w) = size;
    let d = PyDict::new(py);
    d.set_item("rgb", vec_to_numpy(py, &[h, w, 3], frame.rgb)?)?;
    d.set_item("depth", vec_to_numpy(py, &[h, w], frame.depth)?)?;
    d.set_item("seg", vec_to_numpy(py, &[h, w], frame.seg)?)?;
    Ok(d)
}

/// Renders frames `start..end` of a trajectory and writes them under `out_dir` in `layout`:
/// "tartanair" (image_left, depth_left, seg_left, flow with masks), "kitti" (image_2, flow with
/// masks) or "rgb" (NNNNNN.png alone), on `num_threads` threads (0: every core) with the GIL
/// released. Poses, times and calibration files are the caller's.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (scene, poses, size, out_dir, layout="tartanair", start=0, end=None, num_threads=0))]
pub fn synth_write_frames(
    py: Python<'_>,
    scene: &str,
    poses: Vec<[f64; 7]>,
    size: (usize, usize),
    out_dir: PathBuf,
    layout: &str,
    start: usize,
    end: Option<usize>,
    num_threads: usize,
) -> PyResult<()> {
    let layout = FrameLayout::parse(layout).ok_or_else(|| {
        to_pyerr(LoaderError::config(format!(
            "unknown layout {layout:?} (tartanair, kitti or rgb)"
        )))
    })?;
    let scene = Prepared::new(Scene::from_json(scene).map_err(to_pyerr)?);
    let poses = poses
        .into_iter()
        .map(pose_of)
        .collect::<PyResult<Vec<_>>>()?;
    let cam = camera(size)?;
    let end = end.unwrap_or(poses.len());
    let threads = if num_threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        num_threads
    };
    run_detached(py, move || {
        write_frames(&scene, &cam, &poses, &out_dir, layout, start, end, threads)
    })
}
