//! `compass._loader.ClipLoader`: batches of multimodal clips as dicts of numpy arrays.

use std::time::Duration;

use pyo3::exceptions::PyKeyError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use crate::error::LoaderError;
use crate::pipeline::{Batch, ClipLoader, Recv};
use crate::sample::Cursor;

use super::arrays::array_to_numpy;
use super::dataset::PyDataset;
use super::settings::read_config;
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
    /// `settings`: a mapping of setting names to values (for example
    /// `dataclasses.asdict(compass.data.LoaderConfig(...))`); `overrides`: the same as keywords,
    /// applied after it. A setting not given keeps its default (`loader_defaults()`); every
    /// setting is documented in docs/loader.md and on `compass.data.LoaderConfig`.
    #[new]
    #[pyo3(signature = (dataset, settings=None, /, **overrides))]
    fn py_new(
        py: Python<'_>,
        dataset: &Bound<'_, PyDataset>,
        settings: Option<&Bound<'_, PyDict>>,
        overrides: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        let config = read_config(settings, overrides)?;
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

    /// Frames that `prepare` covers: every sample of every returned stream of every trajectory.
    fn frame_count(&self) -> usize {
        self.inner.frame_count()
    }

    /// Decodes frames `start..stop` (of `frame_count()`) into the prepared folder
    /// (`prepared_dir`) and the decoded-frame cache, in parallel, with the GIL released; frames
    /// already prepared are only checked. Returns the frames done.
    ///
    /// Raises:
    ///     MissingFileError, DecodeError, InvalidDataError: a frame that cannot be read, named.
    fn prepare(&mut self, py: Python<'_>, start: usize, stop: usize) -> PyResult<usize> {
        let inner = &mut self.inner;
        run_detached(py, || inner.prepare(start, stop))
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
    /// cache_bytes, prepared_hits, prepared_misses, prepared_written, prepared_damaged (the
    /// prepared cache's counters), errors (messages of skipped clips).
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
        for (name, n) in [
            "prepared_hits",
            "prepared_misses",
            "prepared_written",
            "prepared_damaged",
        ]
        .into_iter()
        .zip(s.prepared)
        {
            d.set_item(name, n)?;
        }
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
