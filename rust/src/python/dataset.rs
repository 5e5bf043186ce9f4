//! `compass._loader.Dataset`: an indexed dataset.

use std::path::PathBuf;
use std::sync::Arc;

use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};

use crate::decode::{Pixels, Scratch};
use crate::error::LoaderError;
use crate::index::{
    derivable_flow, derived_flow_stream, Dataset, IndexOptions, Layout, Stream, Trajectory,
};
use crate::pipeline::{derive_flow_and_mask, DerivedFlow};

use super::{arrays, run_detached, to_pyerr};

/// How far (seconds) a depth frame's time may lie outside the poses' span when flow is derived
/// outside a loader: the poses of TartanAir and the built-in world are at the frame times.
const POSE_TOLERANCE: f64 = 1e-6;

/// Indexes a dataset: TartanAir (`ENV/{Easy,Hard}/PXXX/`), KITTI odometry (`sequences/XX/`) or
/// a manifest (`.json`). Indexing costs directory listings, not a stat per file.
///
/// Args:
///     root: The dataset folder, one environment or trajectory of it, or a manifest file.
///     layout: "tartanair", "kitti" or "manifest"; None detects it.
///     envs: Keep only these environments (None keeps all).
///     difficulties: Keep only these difficulties ("Easy", "Hard"; case-insensitive).
///     trajectories: Keep only these trajectory ids (full, e.g. "office/Easy/P000", or the last
///         part, "P000").
///     modalities: Index only these streams (None indexes every stream found).
///     rate: Frame rate (Hz) that turns frame numbers into times where a layout has no clock.
///     exclude: Leave out these trajectory ids (full or last part), e.g. those that
///         `python -m compass.data.verify` reported as damaged.
///     on_error: "raise" (a trajectory that cannot be indexed fails the whole index) or "skip"
///         (it is left out; `skipped` says which and why).
///     manifest: The JSON text of a manifest whose paths are relative to the folder `root`;
///         indexes a subset of a dataset (a split, a sample of clips) without writing a file.
///         The layout is then "manifest".
///
/// Raises:
///     MissingFileError: The root does not exist.
///     LayoutError: No layout is recognised, or streams of a trajectory disagree.
///     ParseError: A pose, times or calibration file cannot be read.
#[pyclass(name = "Dataset", module = "compass._loader", frozen)]
pub struct PyDataset {
    pub(crate) inner: Arc<Dataset>,
    args: IndexArgs,
}

#[derive(Clone)]
struct IndexArgs {
    root: PathBuf,
    layout: Option<String>,
    envs: Option<Vec<String>>,
    difficulties: Option<Vec<String>>,
    trajectories: Option<Vec<String>>,
    modalities: Option<Vec<String>>,
    rate: f64,
    exclude: Option<Vec<String>>,
    on_error: String,
    manifest: Option<String>,
}

impl PyDataset {
    fn trajectory(&self, index: usize) -> PyResult<&Trajectory> {
        self.inner.trajectories.get(index).ok_or_else(|| {
            to_pyerr(LoaderError::config(format!(
                "trajectory {index} out of range ({} trajectories)",
                self.inner.trajectories.len()
            )))
        })
    }

    fn stream(&self, trajectory: usize, name: &str) -> PyResult<&Stream> {
        let t = self.trajectory(trajectory)?;
        t.streams.get(name).ok_or_else(|| {
            to_pyerr(LoaderError::config(format!(
                "trajectory {} has no stream {name:?}",
                t.id
            )))
        })
    }
}

#[pymethods]
impl PyDataset {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (root, layout=None, envs=None, difficulties=None, trajectories=None, modalities=None, rate=10.0, exclude=None, on_error="raise", manifest=None))]
    fn py_new(
        py: Python<'_>,
        root: PathBuf,
        layout: Option<String>,
        envs: Option<Vec<String>>,
        difficulties: Option<Vec<String>>,
        trajectories: Option<Vec<String>>,
        modalities: Option<Vec<String>>,
        rate: f64,
        exclude: Option<Vec<String>>,
        on_error: &str,
        manifest: Option<String>,
    ) -> PyResult<Self> {
        let skip_damaged = match on_error {
            "raise" => false,
            "skip" => true,
            other => {
                return Err(to_pyerr(LoaderError::config(format!(
                    "on_error must be \"raise\" or \"skip\", got {other:?}"
                ))))
            }
        };
        let args = IndexArgs {
            root,
            layout,
            envs,
            difficulties,
            trajectories,
            modalities,
            rate,
            exclude,
            on_error: on_error.to_string(),
            manifest,
        };
        let layout = match &args.layout {
            None => None,
            Some(name) => Some(Layout::parse(name).ok_or_else(|| {
                to_pyerr(LoaderError::config(format!(
                    "unknown layout {name:?} (expected tartanair, kitti or manifest)"
                )))
            })?),
        };
        let options = IndexOptions {
            layout,
            envs: args.envs.clone().unwrap_or_default(),
            difficulties: args.difficulties.clone().unwrap_or_default(),
            trajectories: args.trajectories.clone().unwrap_or_default(),
            modalities: args.modalities.clone().unwrap_or_default(),
            rate: args.rate,
            exclude: args.exclude.clone().unwrap_or_default(),
            skip_damaged,
        };
        if args.manifest.is_some() && !matches!(layout, None | Some(Layout::Manifest)) {
            return Err(to_pyerr(LoaderError::config(
                "manifest= indexes a manifest: layout must be None or \"manifest\"",
            )));
        }
        let root = args.root.clone();
        let text = args.manifest.clone();
        let inner = run_detached(py, move || match text {
            Some(text) => Dataset::from_manifest(&root, &text, &options),
            None => Dataset::open(&root, &options),
        })?;
        Ok(PyDataset {
            inner: Arc::new(inner),
            args,
        })
    }

    /// The dataset root as given.
    #[getter]
    fn root(&self) -> PathBuf {
        self.inner.root.clone()
    }

    /// The layout read: "tartanair", "kitti" or "manifest".
    #[getter]
    fn layout(&self) -> &'static str {
        self.inner.layout.name()
    }

    /// Trajectories left out as damaged (`on_error="skip"`): a list of (id, reason).
    #[getter]
    fn skipped(&self) -> Vec<(String, String)> {
        self.inner
            .skipped
            .iter()
            .map(|s| (s.id.clone(), s.reason.clone()))
            .collect()
    }

    /// Seconds the index took to build.
    #[getter]
    fn index_seconds(&self) -> f64 {
        self.inner.index_seconds
    }

    /// Frames over all trajectories (each counted by its longest stream).
    #[getter]
    fn num_frames(&self) -> usize {
        self.inner.num_frames()
    }

    fn __len__(&self) -> usize {
        self.inner.trajectories.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Dataset(root={:?}, layout={:?}, trajectories={}, frames={})",
            self.inner.root,
            self.inner.layout.name(),
            self.inner.trajectories.len(),
            self.inner.num_frames()
        )
    }

    /// One dict per trajectory: id, env, difficulty, path, streams ({name: {"kind", "count"}}),
    /// num_poses, pose_frame ("ned" or "camera") and intrinsics (fx, fy, cx, cy) or None.
    fn trajectories<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        let list = PyList::empty(py);
        for t in &self.inner.trajectories {
            let d = PyDict::new(py);
            d.set_item("id", &t.id)?;
            d.set_item("env", &t.env)?;
            d.set_item("difficulty", &t.difficulty)?;
            d.set_item("path", &t.path)?;
            let streams = PyDict::new(py);
            for (name, s) in &t.streams {
                let sd = PyDict::new(py);
                sd.set_item("kind", s.kind.name())?;
                sd.set_item("count", s.files.len())?;
                streams.set_item(name, sd)?;
            }
            d.set_item("streams", streams)?;
            d.set_item("num_poses", t.poses.len())?;
            d.set_item("pose_frame", &t.pose_frame)?;
            d.set_item("intrinsics", t.intrinsics.map(|k| (k.fx, k.fy, k.cx, k.cy)))?;
            // The streams the loader can compute when they are not on disk (`flow_source`).
            let derivable: Vec<&str> = if derivable_flow(t).is_some() {
                vec!["flow", "flow_mask"]
            } else {
                vec![]
            };
            d.set_item("derivable", derivable)?;
            list.append(d)?;
        }
        Ok(list)
    }

    /// Flow and its mask from depth sample `sample` to `sample + 1` of trajectory number
    /// `trajectory`, derived from its depth, poses and intrinsics at the stored size, exactly as
    /// the loader derives them (`flow_source`): a float32 (H, W, 2) array (u right, v down, in
    /// pixels) and a uint8 (H, W) mask in TartanAir's values (0 valid, 10 occluded, 100 out of
    /// view).
    ///
    /// Raises:
    ///     LoaderConfigError: the trajectory cannot derive flow, or `sample` is past its last pair.
    ///     MissingFileError, DecodeError, InvalidDataError: a depth file, named.
    fn derive_flow<'py>(
        &self,
        py: Python<'py>,
        trajectory: usize,
        sample: usize,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
        let t = self.trajectory(trajectory)?;
        let stream = derived_flow_stream(t, false).ok_or_else(|| {
            to_pyerr(LoaderError::config(format!(
                "trajectory {} cannot derive flow: it needs depth (two frames or more), poses and intrinsics",
                t.id
            )))
        })?;
        if sample >= stream.files.len() {
            return Err(to_pyerr(LoaderError::config(format!(
                "trajectory {} has {} flow pairs; sample {sample} is past the last",
                t.id,
                stream.files.len()
            ))));
        }
        let how = stream.derived.clone().ok_or_else(|| {
            to_pyerr(LoaderError::Internal {
                at: "Dataset.derive_flow".into(),
                reason: "a derived stream without its derivation".into(),
            })
        })?;
        let DerivedFlow {
            flow,
            mask,
            height: h,
            width: w,
        } = run_detached(py, || {
            derive_flow_and_mask(
                t,
                &stream,
                &how,
                sample,
                POSE_TOLERANCE,
                &mut Scratch::default(),
            )
        })?;
        Ok((
            arrays::pixels_to_numpy(py, &[h, w, 2], Pixels::F32(flow))?,
            arrays::pixels_to_numpy(py, &[h, w], Pixels::U8(mask))?,
        ))
    }

    /// The files of one stream of trajectory number `trajectory`, in sample order.
    fn stream_files(&self, trajectory: usize, stream: &str) -> PyResult<Vec<PathBuf>> {
        let s = self.stream(trajectory, stream)?;
        Ok((0..s.files.len()).map(|i| s.files.path(i)).collect())
    }

    /// The timestamps (seconds) of one stream of trajectory number `trajectory`.
    fn stream_times(&self, trajectory: usize, stream: &str) -> PyResult<Vec<f64>> {
        Ok(self.stream(trajectory, stream)?.times.to_vec())
    }

    /// The poses of trajectory number `trajectory` as rows `tx ty tz qx qy qz qw`.
    fn poses(&self, trajectory: usize) -> PyResult<Vec<[f64; 7]>> {
        Ok(self
            .trajectory(trajectory)?
            .poses
            .iter()
            .map(|p| p.to_array())
            .collect())
    }

    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyTuple>)> {
        let py = slf.py();
        let a = &slf.get().args;
        let args = (
            a.root.clone(),
            a.layout.clone(),
            a.envs.clone(),
            a.difficulties.clone(),
            a.trajectories.clone(),
            a.modalities.clone(),
            a.rate,
            a.exclude.clone(),
            a.on_error.clone(),
            a.manifest.clone(),
        )
            .into_pyobject(py)?;
        Ok((slf.get_type().into_any(), args))
    }
}
