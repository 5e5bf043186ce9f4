//! The PyO3 bindings: the only module that uses `pyo3`. Arguments are converted into owned Rust
//! values with the GIL held, the work runs detached (GIL released), and results come back as
//! numpy arrays that own Rust's buffers.

mod arrays;
mod dataset;
mod errors;
mod loader;
mod settings;
mod synth;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use pyo3::prelude::*;

use crate::decode::{decode_file as decode_file_core, Pixels};
use crate::error::{LoaderError, Result};
use crate::index::StreamKind;
use crate::transform::{to_base, DepthMode, Planes, TransformConfig};

pub(crate) use errors::to_pyerr;

/// Runs `f` with the GIL released, turning its error (or a panic) into a Python exception.
pub(crate) fn run_detached<T, F>(py: Python<'_>, f: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> Result<T> + Send,
{
    let outcome = py.detach(|| catch_unwind(AssertUnwindSafe(f)));
    match outcome {
        Ok(result) => result.map_err(to_pyerr),
        Err(panic) => Err(to_pyerr(LoaderError::from_panic("", panic.as_ref()))),
    }
}

/// Decodes one PNG, JPEG or .npy file as stored: an array of shape (H, W, C), dtype uint8,
/// uint16 or float32 (float16 .npy is widened). RGB stays RGB (OpenCV would give BGR).
///
/// Raises:
///     MissingFileError, DecodeError, InvalidDataError: naming the file and the reason.
#[pyfunction]
fn decode_file<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyAny>> {
    let frame = run_detached(py, move || decode_file_core(&path))?;
    let shape = [frame.height, frame.width, frame.channels];
    arrays::pixels_to_numpy(py, &shape, frame.pixels)
}

/// The numbered streams of a TartanAir trajectory folder as the index reads them: a list of
/// (name, folder, file suffix, kind, pair) where `pair` marks files that cover two frames
/// (`NNNNNN_MMMMMM_flow.npy`).
#[pyfunction]
fn tartanair_streams() -> Vec<(&'static str, &'static str, &'static str, &'static str, bool)> {
    crate::index::tartanair_streams()
}

/// Reads only a file's header and says what decoding it would return, checked as decoding
/// would check it (a regular file, within the size limits, a .npy long enough for its shape).
///
/// Returns:
///     A dict with ``height``, ``width``, ``channels`` and ``dtype``.
///
/// Raises:
///     MissingFileError, LoaderIOError, DecodeError, InvalidDataError: naming the file.
#[pyfunction]
fn probe_file<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let p = run_detached(py, move || crate::decode::probe(&path))?;
    let d = pyo3::types::PyDict::new(py);
    d.set_item("height", p.height)?;
    d.set_item("width", p.width)?;
    d.set_item("channels", p.channels)?;
    d.set_item("dtype", p.dtype)?;
    Ok(d)
}

/// Decodes one file and resizes it as the loader does for a stream of `kind` ("image", "gray",
/// "depth", "flow", "mask", "seg"), without augmentation.
///
/// Returns:
///     A planar array (C, H, W): uint8 for images, masks and segmentation, float32 for depth
///     and flow (flow vectors scaled by the size ratio).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
#[pyo3(signature = (path, kind, size, depth_mode="nearest", depth_scale=1.0, depth_max=None, flow_scale=1.0))]
fn load_frame<'py>(
    py: Python<'py>,
    path: PathBuf,
    kind: &str,
    size: (usize, usize),
    depth_mode: &str,
    depth_scale: f32,
    depth_max: Option<f32>,
    flow_scale: f32,
) -> PyResult<Bound<'py, PyAny>> {
    let kind = StreamKind::parse(kind)
        .ok_or_else(|| to_pyerr(LoaderError::config(format!("unknown kind {kind:?}"))))?;
    let depth_mode = DepthMode::parse(depth_mode).ok_or_else(|| {
        to_pyerr(LoaderError::config(format!(
            "unknown depth_mode {depth_mode:?}"
        )))
    })?;
    let cfg = TransformConfig {
        size,
        depth_mode,
        depth_scale,
        depth_max,
        flow_scale,
        ..Default::default()
    };
    cfg.validate().map_err(to_pyerr)?;
    let planar = run_detached(py, move || {
        let frame = decode_file_core(&path)?;
        to_base(&path, &frame.as_ref(), kind, &cfg)
    })?;
    let shape = [planar.channels, planar.height, planar.width];
    let pixels = match planar.data {
        Planes::U8(v) => Pixels::U8(v),
        Planes::F32(v) => Pixels::F32(v),
    };
    arrays::pixels_to_numpy(py, &shape, pixels)
}

/// The extension module `compass._loader`: its classes and functions are declared here once;
/// every entry point releases the GIL while it works (`run_detached`), so the module declares
/// that it does not need the GIL on a free-threaded Python.
#[pymodule(gil_used = false)]
#[pyo3(name = "_loader")]
mod loader_module {
    #[pymodule_export]
    use super::dataset::PyDataset;
    #[pymodule_export]
    use super::loader::PyClipLoader;
    #[pymodule_export]
    use super::settings::{check_settings, loader_defaults};
    #[pymodule_export]
    use super::synth::{synth_render, synth_write_frames};
    #[pymodule_export]
    use super::{decode_file, load_frame, probe_file, tartanair_streams};

    use pyo3::prelude::*;

    #[pymodule_init]
    fn init(m: &Bound<'_, PyModule>) -> PyResult<()> {
        m.add("__version__", env!("CARGO_PKG_VERSION"))?;
        // Set by rust/build.rs: the provenance of a run whose Python has no checkout beside it.
        m.add("__build_commit__", env!("COMPASS_BUILD_COMMIT"))?;
        Ok(())
    }
}
