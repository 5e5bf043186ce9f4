//! `compass._loader.ClipLoader`: batches of multimodal clips as dicts of numpy arrays.

use std::time::Duration;

use pyo3::exceptions::PyKeyError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::align::{AlignOptions, AlignPolicy};
use crate::error::LoaderError;
use crate::pipeline::{Batch, ClipLoader, LoaderConfig, OnError, Recv};
use crate::sample::{ClipSpec, Cursor, SampleConfig};
use crate::transform::{DepthMode, TransformConfig};

use super::arrays::array_to_numpy;
use super::dataset::PyDataset;
use super::{run_detached, to_pyerr};

/// Iterates batches of time-aligned multimodal clips, decoded and resized by its own worker
/// threads with the GIL released. One pass of `for batch in loader` is one epoch; the next pass
/// is the next epoch. It replaces DataLoader worker processes (use it in the process that
/// trains).
///
/// Each batch is a dict: per modality an array [B, N, C, SL, H, W] and the clips' metadata
/// (trajectories, frames, times, poses, intrinsics, flips, which clips share a moment, hard
/// negatives); the table "A batch" of docs/loader.md lists every key with its dtype and shape.
#[pyclass(name = "ClipLoader", module = "compass._loader")]
pub struct PyClipLoader {
    inner: ClipLoader,
}

fn parse<T>(what: &str, value: &str, f: impl Fn(&str) -> Option<T>, expected: &str) -> PyResult<T> {
    f(value).ok_or_else(|| {
        to_pyerr(LoaderError::config(format!(
            "unknown {what} {value:?} (expected {expected})"
        )))
    })
}

/// The loader's defaults, from the Rust core (`LoaderConfig::default()`), by keyword of
/// `ClipLoader` (with "modalities"): what `compass.data.LoaderConfig` takes as its defaults, and
/// what a test holds `ClipLoader`'s signature and the stub to.
#[pyfunction]
pub fn loader_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let c = LoaderConfig::default();
    let (s, t, clip) = (&c.sample, &c.transform, &c.sample.clip);
    let d = PyDict::new(py);
    d.set_item("modalities", c.modalities.clone())?;
    d.set_item("batch_size", s.batch_size)?;
    d.set_item("num_blocks", clip.num_blocks)?;
    d.set_item("block_len", clip.block_len)?;
    d.set_item("frame_stride", clip.frame_stride)?;
    d.set_item("start_step", clip.start_step)?;
    d.set_item("size", t.size)?;
    d.set_item("shuffle", s.shuffle)?;
    d.set_item("seed", s.seed)?;
    d.set_item("rank", s.rank)?;
    d.set_item("world_size", s.world_size)?;
    d.set_item("drop_last", s.drop_last)?;
    d.set_item("allow_overlap", s.allow_overlap)?;
    d.set_item("hard_negatives", s.hard_negatives)?;
    d.set_item("min_gap", s.min_gap)?;
    d.set_item("anchor", c.anchor.clone())?;
    d.set_item("align", c.align.policy.name())?;
    d.set_item("tolerance", c.align.tolerance)?;
    d.set_item("crop_scale", t.crop_scale)?;
    d.set_item("crop_ratio", t.crop_ratio)?;
    d.set_item("hflip", t.hflip)?;
    d.set_item("color_jitter", t.color_jitter)?;
    d.set_item("depth_mode", t.depth_mode.name())?;
    d.set_item("depth_scale", t.depth_scale)?;
    d.set_item("depth_max", t.depth_max)?;
    d.set_item("flow_scale", t.flow_scale)?;
    d.set_item("check_finite", t.check_finite)?;
    d.set_item("num_threads", c.num_threads)?;
    d.set_item("prefetch", c.prefetch)?;
    d.set_item("on_error", c.on_error.name())?;
    d.set_item("cache_bytes", c.cache_bytes)?;
    d.set_item("cache_dir", c.cache_dir.clone())?;
    Ok(d)
}

fn batch_to_dict<'py>(py: Python<'py>, batch: Batch) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for a in batch.arrays {
        d.set_item(&a.name, array_to_numpy(py, &a.shape, a.data)?)?;
    }
    d.set_item("trajectories", PyList::new(py, &batch.trajectories)?)?;
    d.set_item("epoch", batch.epoch)?;
    d.set_item("index", batch.index)?;
    d.set_item("skipped", batch.skipped)?;
    Ok(d)
}

#[pymethods]
impl PyClipLoader {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (dataset, modalities, *, batch_size=8, num_blocks=4, block_len=1, frame_stride=1, start_step=0, size=(128, 128), shuffle=true, seed=0, rank=0, world_size=1, drop_last=true, allow_overlap=false, hard_negatives=0, min_gap=0, anchor=None, align="nearest", tolerance=None, crop_scale=(1.0, 1.0), crop_ratio=(0.75, 4.0 / 3.0), hflip=0.0, color_jitter=(0.0, 0.0, 0.0), depth_mode="nearest", depth_scale=1.0, depth_max=None, flow_scale=1.0, check_finite=true, num_threads=0, prefetch=2, on_error="raise", cache_bytes=0, cache_dir=None), text_signature = "(dataset, modalities, *, batch_size=8, num_blocks=4, block_len=1, frame_stride=1, start_step=0, size=(128, 128), shuffle=True, seed=0, rank=0, world_size=1, drop_last=True, allow_overlap=False, hard_negatives=0, min_gap=0, anchor=None, align='nearest', tolerance=None, crop_scale=(1.0, 1.0), crop_ratio=(0.75, 1.3333333333333333), hflip=0.0, color_jitter=(0.0, 0.0, 0.0), depth_mode='nearest', depth_scale=1.0, depth_max=None, flow_scale=1.0, check_finite=True, num_threads=0, prefetch=2, on_error='raise', cache_bytes=0, cache_dir=None)")]
    fn py_new(
        py: Python<'_>,
        dataset: &Bound<'_, PyDataset>,
        modalities: Vec<String>,
        batch_size: usize,
        num_blocks: usize,
        block_len: usize,
        frame_stride: usize,
        start_step: usize,
        size: (usize, usize),
        shuffle: bool,
        seed: u64,
        rank: usize,
        world_size: usize,
        drop_last: bool,
        allow_overlap: bool,
        hard_negatives: usize,
        min_gap: usize,
        anchor: Option<String>,
        align: &str,
        tolerance: Option<f64>,
        crop_scale: (f64, f64),
        crop_ratio: (f64, f64),
        hflip: f64,
        color_jitter: (f64, f64, f64),
        depth_mode: &str,
        depth_scale: f32,
        depth_max: Option<f32>,
        flow_scale: f32,
        check_finite: bool,
        num_threads: usize,
        prefetch: usize,
        on_error: &str,
        cache_bytes: usize,
        cache_dir: Option<std::path::PathBuf>,
    ) -> PyResult<Self> {
        let config = LoaderConfig {
            modalities,
            anchor,
            sample: SampleConfig {
                clip: ClipSpec {
                    num_blocks,
                    block_len,
                    frame_stride,
                    start_step,
                },
                batch_size,
                shuffle,
                seed,
                rank,
                world_size,
                drop_last,
                allow_overlap,
                hard_negatives,
                min_gap,
            },
            transform: TransformConfig {
                size,
                crop_scale,
                crop_ratio,
                hflip,
                color_jitter,
                depth_mode: parse("depth_mode", depth_mode, DepthMode::parse, "nearest or min")?,
                depth_scale,
                depth_max,
                flow_scale,
                check_finite,
            },
            align: AlignOptions {
                policy: parse(
                    "align",
                    align,
                    AlignPolicy::parse,
                    "exact, nearest or previous",
                )?,
                tolerance,
            },
            num_threads,
            prefetch,
            on_error: parse("on_error", on_error, OnError::parse, "raise or skip")?,
            cache_bytes,
            cache_dir,
        };
        let dataset = dataset.get().inner.clone();
        let inner = run_detached(py, move || ClipLoader::new(dataset, config))?;
        Ok(PyClipLoader { inner })
    }

    /// Batches per epoch on this rank.
    fn __len__(&self) -> usize {
        self.inner.len()
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        loop {
            let inner = &mut self.inner;
            match run_detached(py, || inner.recv(Duration::from_millis(100)))? {
                Recv::Batch(batch) => return Ok(Some(batch_to_dict(py, batch)?)),
                Recv::EndOfEpoch => return Ok(None),
                // Between waits: let Ctrl-C (KeyboardInterrupt) through.
                Recv::Timeout => py.check_signals()?,
            }
        }
    }

    /// The epoch the next batch belongs to.
    #[getter]
    fn epoch(&self) -> u64 {
        self.inner.cursor().epoch
    }

    /// Candidate clips per epoch over all ranks (after alignment and negative checks).
    #[getter]
    fn num_clips(&self) -> usize {
        self.inner.num_clips()
    }

    /// Worker threads in the pool.
    #[getter]
    fn num_threads(&self) -> usize {
        self.inner.num_threads()
    }

    /// {"epoch": e, "batch": b}: the position of the next batch. Store it in a checkpoint.
    fn state_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let c = self.inner.cursor();
        let d = PyDict::new(py);
        d.set_item("epoch", c.epoch)?;
        d.set_item("batch", c.batch)?;
        Ok(d)
    }

    /// Continues exactly where `state_dict()` was taken: the same next batch, the same sequence.
    fn load_state_dict(&mut self, state: &Bound<'_, PyDict>) -> PyResult<()> {
        let get = |k: &str| -> PyResult<u64> {
            state
                .get_item(k)?
                .ok_or_else(|| PyKeyError::new_err(format!("loader state has no {k:?}")))?
                .extract()
        };
        let cursor = Cursor {
            epoch: get("epoch")?,
            batch: get("batch")? as usize,
        };
        if cursor.batch > self.inner.len() {
            return Err(to_pyerr(LoaderError::config(format!(
                "loader state batch {} is past the {} batches of an epoch",
                cursor.batch,
                self.inner.len()
            ))));
        }
        self.inner.set_cursor(cursor);
        Ok(())
    }

    /// Starts `epoch` from its first batch (as DistributedSampler.set_epoch).
    fn set_epoch(&mut self, epoch: u64) {
        self.inner.set_cursor(Cursor { epoch, batch: 0 });
    }

    /// Counters: batches, clips, skipped_errors, skipped_unaligned, skipped_no_negative,
    /// skipped_trajectories (ids without every requested stream), cache_hits, cache_misses,
    /// cache_bytes, errors (messages of skipped clips).
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.stats();
        let d = PyDict::new(py);
        d.set_item("batches", s.batches)?;
        d.set_item("clips", s.clips)?;
        d.set_item("skipped_errors", s.skipped_errors)?;
        d.set_item("skipped_unaligned", s.skipped_unaligned)?;
        d.set_item("skipped_no_negative", s.skipped_no_negative)?;
        d.set_item("skipped_trajectories", s.skipped_trajectories)?;
        d.set_item("cache_hits", s.cache_hits)?;
        d.set_item("cache_misses", s.cache_misses)?;
        d.set_item("cache_bytes", s.cache_bytes)?;
        d.set_item("errors", s.errors)?;
        Ok(d)
    }

    /// Stops the running epoch, drops prefetched batches and joins every worker thread (they are
    /// released). Iterating again starts new ones and restarts from the current position.
    fn close(&mut self, py: Python<'_>) {
        let inner = &mut self.inner;
        py.detach(|| inner.close());
    }
}
