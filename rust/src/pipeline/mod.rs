//! The loader: its own worker threads, a bounded prefetch queue, batches in plan order, clean
//! shutdown.
//!
//! This file holds the loader's lifecycle (built, started, stopped, closed) and what it shares
//! with its threads; its settings are `config.rs`, its batches `batch.rs`, the scheduling of an
//! epoch `coordinator.rs`.
//!
//! One coordinator thread per running epoch walks the epoch plan. Each batch becomes one task
//! per clip frame (all modalities of that frame) in a FIFO queue that the workers drain; the
//! coordinator keeps two batches queued, so workers never idle at the end of a batch, and FIFO
//! order finishes the older batch first. (A work-stealing pool did worse here: a worker
//! blocked in a join of batch k would pick up batch k+1 and delay k.) Each task writes its
//! frame's planes straight into the batch's contiguous arrays, one per modality,
//! `[B, N, C, SL, H, W]` (`batch_out.rs`); once all have reported, the coordinator adds the
//! metadata and queues the batch. The consumer takes batches with a timeout so that the Python
//! side can check for Ctrl-C.

mod assemble;
mod batch;
mod batch_out;
mod config;
mod coordinator;
mod derived_frame;
mod memory;
mod pool;
mod recycle;
mod stream_copy;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossbeam_channel::RecvTimeoutError;

use crate::align::{align_trajectory, AlignedTrajectory};
use crate::cache::FrameCache;
use crate::error::{LoaderError, Result};
use crate::index::{derivable_flow, with_derived_flow, Dataset, FlowSource, StreamKind};
use crate::prepared::PreparedCache;
use crate::sample::{batches_per_epoch, candidates, plan_epoch, Candidates, Cursor};
pub use batch::{ArrayData, Batch, LoaderStats, NamedArray, Recv};
pub use config::{LoaderConfig, OnError, MAX_THREADS};
use coordinator::{Running, BATCHES_IN_FLIGHT};
#[cfg(feature = "python")]
pub(crate) use derived_frame::{derive_flow_and_mask, DerivedFlow};
use memory::{largest_array_bytes, stream_batch_bytes, warm_allocator};
use pool::WorkerPool;
use recycle::BufferPool;
pub use recycle::{Recycled, Reusable};

/// A stream the loader returns.
#[derive(Debug, Clone)]
struct OutStream {
    name: String,
    kind: StreamKind,
}

/// What a loader keeps between epochs and shares with its threads.
struct Shared {
    dataset: Arc<Dataset>,
    config: LoaderConfig,
    streams: Vec<OutStream>,
    /// Dataset indices of the trajectories in use, and their alignment (same order).
    trajectories: Vec<usize>,
    aligned: Vec<AlignedTrajectory>,
    candidates: Candidates,
    skipped_trajectories: Vec<String>,
    cache: Option<FrameCache>,
    prepared: Option<PreparedCache>,
    batches: AtomicUsize,
    clips: AtomicUsize,
    skipped_errors: AtomicUsize,
    errors: Mutex<Vec<String>>,
    /// The stream arrays' buffers, back from the consumer (`recycle.rs`).
    buffers: Arc<BufferPool>,
}

/// Iterates batches of clips of a dataset, epoch after epoch.
pub struct ClipLoader {
    shared: Arc<Shared>,
    cursor: Cursor,
    running: Option<Running>,
    // Declared after `running`: the coordinator stops before the workers are joined. `None`
    // after `close()`: the threads are joined, and started again by the next epoch.
    pool: Option<WorkerPool>,
    threads: usize,
    pid: u32,
}

/// The trajectories a loader reads (those with every stream it needs), aligned to the anchor.
struct UsedTrajectories {
    streams: Vec<OutStream>,
    /// Dataset indices, and their alignment in the same order.
    trajectories: Vec<usize>,
    aligned: Vec<AlignedTrajectory>,
    /// Ids of the trajectories left out for a missing stream.
    skipped: Vec<String>,
}

impl UsedTrajectories {
    fn select(dataset: &Dataset, config: &LoaderConfig, anchor: &str) -> Result<UsedTrajectories> {
        let mut used = UsedTrajectories {
            streams: Vec::new(),
            trajectories: Vec::new(),
            aligned: Vec::new(),
            skipped: Vec::new(),
        };
        let mut needed = config.modalities.clone();
        if !needed.iter().any(|m| m == anchor) {
            needed.push(anchor.to_string());
        }
        for (ti, traj) in dataset.trajectories.iter().enumerate() {
            if needed.iter().any(|m| !traj.streams.contains_key(m)) {
                used.skipped.push(traj.id.clone());
                continue;
            }
            if used.streams.is_empty() {
                used.streams = config
                    .modalities
                    .iter()
                    .map(|m| OutStream {
                        name: m.clone(),
                        kind: traj.streams[m].kind,
                    })
                    .collect();
            }
            used.aligned.push(align_trajectory(
                traj,
                anchor,
                &config.modalities,
                &config.align,
            )?);
            used.trajectories.push(ti);
        }
        if used.trajectories.is_empty() {
            return Err(LoaderError::Alignment {
                path: dataset.root.clone(),
                reason: format!(
                    "no trajectory has all of the streams {needed:?} (skipped: {}){}",
                    used.skipped.join(", "),
                    flow_remedy(dataset, config, &needed)
                ),
            });
        }
        Ok(used)
    }
}

/// What to do when flow is needed and missing: derive it, or write it.
fn flow_remedy(dataset: &Dataset, config: &LoaderConfig, needed: &[String]) -> String {
    let wants_flow = needed.iter().any(|m| m == "flow" || m == "flow_mask");
    let lacking = |t: &&crate::index::Trajectory| needed.iter().any(|m| !t.streams.contains_key(m));
    if !wants_flow
        || !dataset
            .trajectories
            .iter()
            .filter(lacking)
            .any(|t| !t.streams.contains_key("flow"))
    {
        return String::new();
    }
    if config.flow_source == FlowSource::Files
        && dataset
            .trajectories
            .iter()
            .any(|t| derivable_flow(t).is_some())
    {
        "; flow can be derived from this data's depth and poses: set flow_source to 'auto'".into()
    } else {
        "; flow is derived from depth and poses (which these trajectories lack): write flow files with `python -m compass.data.flow ROOT --method dis`, or choose streams the data has".into()
    }
}

impl ClipLoader {
    /// Aligns the dataset's trajectories, enumerates clips and builds the worker pool.
    ///
    /// # Errors
    /// `Config` for inconsistent settings (or too few clips for one batch per rank),
    /// `Alignment` when no trajectory has all requested streams.
    pub fn new(dataset: Arc<Dataset>, config: LoaderConfig) -> Result<ClipLoader> {
        config.validate()?;
        let anchor = match &config.anchor {
            Some(a) => a.clone(),
            None if config.modalities.iter().any(|m| m == "rgb") => "rgb".into(),
            None => config.modalities[0].clone(),
        };
        let dataset = match with_derived_flow(&dataset, config.flow_source, &config.modalities) {
            Some(d) => Arc::new(d),
            None => dataset,
        };
        let used = UsedTrajectories::select(&dataset, &config, &anchor)?;
        let candidates = candidates(&used.aligned, &config.sample);
        if batches_per_epoch(candidates.clips.len(), &config.sample) == 0 {
            return Err(LoaderError::config(format!(
                "{} clips ({} skipped as unaligned, {} without a hard negative) make no batch of {} on each of {} rank(s)",
                candidates.clips.len(),
                candidates.skipped_unaligned,
                candidates.skipped_no_negative,
                config.sample.batch_size,
                config.sample.world_size
            )));
        }
        let threads = match config.num_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        // One batch's arrays, allocated once and freed: a batch that cannot be allocated (under
        // a memory limit) is refused here, naming its size, rather than aborting the process at
        // the first batch. Later batches are allocated fallibly too (`recycle::allocate`).
        drop(recycle::allocate::<u8>(stream_batch_bytes(
            &config,
            &used.streams,
        ))?);
        warm_allocator(largest_array_bytes(&config, &used.streams));
        // Free buffers kept for the batches that can be written or waiting at once.
        let buffers = BufferPool::new(
            stream_batch_bytes(&config, &used.streams)
                .saturating_mul(BATCHES_IN_FLIGHT + config.prefetch),
        );
        let pool = WorkerPool::new(threads)?;
        let cache = match config.cache_bytes {
            0 => None,
            n => Some(FrameCache::new(n, config.cache_dir.as_deref())?),
        };
        let prepared = match &config.prepared_dir {
            None => None,
            Some(dir) => Some(PreparedCache::open(
                dir,
                config.prepared_bytes as u64,
                &config.transform,
            )?),
        };
        Ok(ClipLoader {
            shared: Arc::new(Shared {
                dataset,
                config,
                streams: used.streams,
                trajectories: used.trajectories,
                aligned: used.aligned,
                candidates,
                skipped_trajectories: used.skipped,
                cache,
                prepared,
                batches: AtomicUsize::new(0),
                clips: AtomicUsize::new(0),
                skipped_errors: AtomicUsize::new(0),
                errors: Mutex::new(Vec::new()),
                buffers,
            }),
            cursor: Cursor::default(),
            running: None,
            pool: Some(pool),
            threads,
            pid: std::process::id(),
        })
    }

    /// Batches per epoch on this rank.
    pub fn len(&self) -> usize {
        batches_per_epoch(
            self.shared.candidates.clips.len(),
            &self.shared.config.sample,
        )
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Candidate clips of an epoch (all ranks together).
    pub fn num_clips(&self) -> usize {
        self.shared.candidates.clips.len()
    }

    pub fn num_threads(&self) -> usize {
        self.threads
    }

    pub fn cursor(&self) -> Cursor {
        self.cursor
    }

    /// Moves to `cursor` (a restored checkpoint); batches already decoded ahead are dropped.
    pub fn set_cursor(&mut self, cursor: Cursor) {
        self.stop();
        self.cursor = cursor;
    }

    /// Stops the running epoch, if any; the cursor stays where the consumer is.
    pub fn stop(&mut self) {
        if let Some(r) = self.running.take() {
            r.shutdown();
        }
    }

    /// Stops the running epoch and joins the worker threads, releasing them; iterating again
    /// starts new ones where the cursor is.
    pub fn close(&mut self) {
        self.stop();
        self.pool = None;
        self.shared.buffers.close();
    }

    /// The frames `prepare` covers: every sample of every stream the loader returns, of every
    /// trajectory it reads (a frame that no clip visits included).
    pub fn frame_count(&self) -> usize {
        self.frame_list().last().map_or(0, |&(_, _, end)| end)
    }

    /// (trajectory position, stream position, end of its samples in the flat numbering).
    fn frame_list(&self) -> Vec<(usize, usize, usize)> {
        let s = &self.shared;
        let mut out = Vec::new();
        let mut end = 0;
        for (tp, &ti) in s.trajectories.iter().enumerate() {
            let traj = &s.dataset.trajectories[ti];
            for (sp, stream) in s.streams.iter().enumerate() {
                end += traj
                    .streams
                    .get(&stream.name)
                    .map_or(0, |st| st.files.len());
                out.push((tp, sp, end));
            }
        }
        out
    }

    /// Decodes frames `start..stop` of the `frame_count` numbering into the caches (the prepared
    /// folder, and the decoded-frame cache if on), on as many threads as the loader has, while no
    /// epoch runs; what is already prepared is only checked. Returns the frames done.
    ///
    /// # Errors
    /// The first frame that cannot be read or decoded (named).
    pub fn prepare(&mut self, start: usize, stop: usize) -> Result<usize> {
        self.stop();
        let list = self.frame_list();
        let stop = stop.min(list.last().map_or(0, |&(_, _, end)| end));
        if start >= stop {
            return Ok(0);
        }
        let next = AtomicUsize::new(start);
        let failure: Mutex<Option<LoaderError>> = Mutex::new(None);
        let shared = &self.shared;
        std::thread::scope(|scope| {
            for _ in 0..self.threads.min(stop - start) {
                scope.spawn(|| loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= stop {
                        break;
                    }
                    let at = list.partition_point(|&(_, _, end)| end <= i);
                    let (tp, sp, end) = list[at];
                    let first = if at == 0 { 0 } else { list[at - 1].2 };
                    debug_assert!(i < end);
                    if let Err(e) = assemble::base_frame(shared, tp, sp, i - first) {
                        if let Ok(mut f) = failure.lock() {
                            f.get_or_insert(e);
                        }
                        next.store(stop, Ordering::Relaxed);
                        break;
                    }
                });
            }
        });
        match failure.into_inner().ok().flatten() {
            Some(e) => Err(e),
            None => Ok(stop - start),
        }
    }

    pub fn stats(&self) -> LoaderStats {
        let s = &self.shared;
        LoaderStats {
            batches: s.batches.load(Ordering::Relaxed),
            clips: s.clips.load(Ordering::Relaxed),
            skipped_errors: s.skipped_errors.load(Ordering::Relaxed),
            skipped_unaligned: s.candidates.skipped_unaligned,
            skipped_no_negative: s.candidates.skipped_no_negative,
            skipped_trajectories: s.skipped_trajectories.clone(),
            cache_hits: s
                .cache
                .as_ref()
                .map_or(0, |c| c.hits.load(Ordering::Relaxed)),
            cache_misses: s
                .cache
                .as_ref()
                .map_or(0, |c| c.misses.load(Ordering::Relaxed)),
            cache_bytes: s.cache.as_ref().map_or(0, |c| c.used_bytes()),
            prepared: s.prepared.as_ref().map_or([0; 4], |p| {
                let st = &p.stats;
                [&st.hits, &st.misses, &st.written, &st.damaged].map(|c| c.load(Ordering::Relaxed))
            }),
            errors: s.errors.lock().map(|e| e.clone()).unwrap_or_default(),
        }
    }

    fn ensure_running(&mut self) -> Result<()> {
        if std::process::id() != self.pid {
            return Err(LoaderError::Forked(
                "this ClipLoader was created in another process and cannot be used after fork(); \
                 create the loader in the process that iterates it (it replaces DataLoader \
                 worker processes: use num_workers=0)"
                    .into(),
            ));
        }
        if self.running.is_some() {
            return Ok(());
        }
        let shared = self.shared.clone();
        let cursor = self.cursor;
        let plan = Arc::new(plan_epoch(
            &shared.candidates,
            &shared.config.sample,
            cursor.epoch,
        ));
        if self.pool.is_none() {
            self.pool = Some(WorkerPool::new(self.threads)?);
            self.shared.buffers.open();
        }
        let tasks = self
            .pool
            .as_ref()
            .and_then(WorkerPool::sender)
            .ok_or_else(|| LoaderError::internal("", "the loader's workers have stopped"))?;
        self.running = Some(Running::start(shared, tasks, plan, cursor)?);
        Ok(())
    }

    /// Waits up to `timeout` for the next batch of the current epoch.
    ///
    /// # Errors
    /// The error of the batch under `on_error = raise` (the epoch stops there; receiving again
    /// retries the same batch), or `Forked` in a child process.
    pub fn recv(&mut self, timeout: Duration) -> Result<Recv> {
        if self.cursor.batch >= self.len() {
            self.stop();
            self.cursor = Cursor {
                epoch: self.cursor.epoch + 1,
                batch: 0,
            };
            return Ok(Recv::EndOfEpoch);
        }
        self.ensure_running()?;
        let Some(running) = &self.running else {
            return Ok(Recv::Timeout);
        };
        match running.rx.recv_timeout(timeout) {
            Ok(Ok(batch)) => {
                self.cursor.batch += 1;
                Ok(Recv::Batch(batch))
            }
            Ok(Err(e)) => {
                self.stop();
                Err(e)
            }
            Err(RecvTimeoutError::Timeout) => Ok(Recv::Timeout),
            Err(RecvTimeoutError::Disconnected) => {
                self.stop();
                Err(LoaderError::config(
                    "the loader's coordinator thread stopped before the end of the epoch",
                ))
            }
        }
    }

    /// Blocks until the next batch (or the end of the epoch).
    pub fn next_blocking(&mut self) -> Result<Option<Batch>> {
        loop {
            match self.recv(Duration::from_millis(100))? {
                Recv::Batch(b) => return Ok(Some(b)),
                Recv::EndOfEpoch => return Ok(None),
                Recv::Timeout => continue,
            }
        }
    }
}

impl Drop for ClipLoader {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::testutil::write_tartanair_trajectory;
    use crate::index::IndexOptions;
    use crate::sample::{ClipSpec, SampleConfig};
    use crate::transform::{DepthMode, TransformConfig};

    fn fixture() -> (tempfile::TempDir, Arc<Dataset>) {
        let dir = tempfile::tempdir().unwrap();
        write_tartanair_trajectory(&dir.path().join("env/Easy/P000"), 13, 16, 12);
        write_tartanair_trajectory(&dir.path().join("env/Hard/P001"), 13, 16, 12);
        let ds = Dataset::open(dir.path(), &IndexOptions::default()).unwrap();
        (dir, Arc::new(ds))
    }

    fn config(threads: usize) -> LoaderConfig {
        LoaderConfig {
            sample: SampleConfig {
                clip: ClipSpec {
                    num_blocks: 3,
                    start_step: 1,
                    ..Default::default()
                },
                batch_size: 3,
                seed: 11,
                hard_negatives: 1,
                min_gap: 1,
                ..Default::default()
            },
            transform: TransformConfig {
                size: (8, 8),
                crop_scale: (0.5, 1.0),
                hflip: 0.5,
                color_jitter: (0.2, 0.2, 0.2),
                depth_mode: DepthMode::Min,
                ..Default::default()
            },
            num_threads: threads,
            ..Default::default()
        }
    }

    fn epoch(loader: &mut ClipLoader) -> Vec<Batch> {
        let mut out = Vec::new();
        while let Some(b) = loader.next_blocking().unwrap() {
            out.push(b);
        }
        out
    }

    #[test]
    fn the_allocator_is_warmed_with_a_batchs_largest_array() {
        let (_dir, ds) = fixture();
        for negatives in [0, 1, 2] {
            let mut cfg = config(1);
            cfg.sample.hard_negatives = negatives;
            cfg.modalities = vec!["rgb".into(), "flow".into()];
            let mut loader = ClipLoader::new(ds.clone(), cfg).unwrap();
            let batch = loader.next_blocking().unwrap().unwrap();
            let largest = batch.arrays.iter().map(|a| a.data.nbytes()).max().unwrap();
            let shared = &loader.shared;
            assert_eq!(
                largest_array_bytes(&shared.config, &shared.streams),
                largest,
                "{negatives} negatives"
            );
        }
    }

    #[test]
    fn dropped_stream_arrays_come_back_and_are_written_again() {
        let (_dir, ds) = fixture();
        let mut loader = ClipLoader::new(ds, config(2)).unwrap();
        let first = loader.next_blocking().unwrap().unwrap();
        let bytes = stream_batch_bytes(&loader.shared.config, &loader.shared.streams);
        let streams: usize = first
            .arrays
            .iter()
            .filter(|a| matches!(a.data, ArrayData::U8(_) | ArrayData::F32(_)))
            .map(|a| a.data.nbytes())
            .sum();
        assert_eq!(streams, bytes);
        let address = |b: &Batch| match &b.get("rgb").unwrap().data {
            ArrayData::U8(v) => v.as_ptr() as usize,
            _ => 0,
        };
        let (at, buffers) = (address(&first), loader.shared.buffers.clone());
        // Once the queue is full the coordinator waits and takes no buffer: the first batch's
        // are all kept when it is dropped, and the next batch queued is written into them.
        let assembled = || loader.shared.batches.load(Ordering::Relaxed);
        let mut waited = 0;
        loop {
            let before = assembled();
            std::thread::sleep(Duration::from_millis(100));
            waited += 1;
            if (assembled() == before && before >= 2) || waited == 100 {
                break;
            }
        }
        drop(first);
        assert_eq!(buffers.kept_bytes(), bytes);
        let mut rest = Vec::new();
        while let Some(b) = loader.next_blocking().unwrap() {
            rest.push(b);
        }
        assert!(
            rest.iter().any(|b| address(b) == at),
            "the rgb buffer was not written again"
        );
        loader.close();
        assert_eq!(buffers.kept_bytes(), 0);
    }

    #[test]
    fn same_batches_with_one_or_two_threads_and_with_the_cache() {
        let (_dir, ds) = fixture();
        let mut one = ClipLoader::new(ds.clone(), config(1)).unwrap();
        let mut two = ClipLoader::new(ds.clone(), config(2)).unwrap();
        let cache_dir = tempfile::tempdir().unwrap();
        let mut cached = ClipLoader::new(
            ds,
            LoaderConfig {
                cache_bytes: 1 << 28,
                cache_dir: Some(cache_dir.path().to_path_buf()),
                ..config(2)
            },
        )
        .unwrap();
        let (a, b) = (epoch(&mut one), epoch(&mut two));
        assert!(!a.is_empty());
        assert_eq!(a.len(), one.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.arrays, y.arrays);
        }
        for _ in 0..2 {
            let c = epoch(&mut cached);
            assert_eq!(c.len(), a.len());
        }
        // Epoch 1 of the cached loader equals epoch 1 of an uncached one.
        let second = epoch(&mut one);
        cached.set_cursor(Cursor { epoch: 1, batch: 0 });
        for (x, y) in second.iter().zip(epoch(&mut cached)) {
            assert_eq!(x.arrays, y.arrays);
        }
        assert!(cached.stats().cache_hits > 0);
    }

    #[test]
    fn resume_continues_the_exact_sequence() {
        let (_dir, ds) = fixture();
        let mut full = ClipLoader::new(ds.clone(), config(2)).unwrap();
        let all = epoch(&mut full);
        let mut first = ClipLoader::new(ds.clone(), config(2)).unwrap();
        first.next_blocking().unwrap();
        first.next_blocking().unwrap();
        let saved = first.cursor();
        drop(first);
        let mut resumed = ClipLoader::new(ds, config(1)).unwrap();
        resumed.set_cursor(saved);
        let rest = epoch(&mut resumed);
        assert_eq!(rest.len(), all.len() - 2);
        for (x, y) in all[2..].iter().zip(&rest) {
            assert_eq!(x.arrays, y.arrays);
            assert_eq!(x.index, y.index);
        }
    }

    #[test]
    fn broken_files_raise_or_are_skipped() {
        let (dir, ds) = fixture();
        let bad = dir
            .path()
            .join("env/Easy/P000/depth_left/000004_left_depth.npy");
        std::fs::write(&bad, b"not an npy").unwrap();
        let mut cfg = config(2);
        cfg.sample.shuffle = false;
        cfg.sample.hard_negatives = 0;
        let mut raising = ClipLoader::new(ds.clone(), cfg.clone()).unwrap();
        let err = loop {
            match raising.next_blocking() {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("no error raised"),
                Err(e) => break e,
            }
        };
        assert!(err.to_string().contains("000004_left_depth.npy"), "{err}");
        cfg.on_error = OnError::Skip;
        let mut skipping = ClipLoader::new(ds, cfg).unwrap();
        let batches = epoch(&mut skipping);
        let skipped: usize = batches.iter().map(|b| b.skipped).sum();
        assert!(skipped > 0);
        assert_eq!(skipping.stats().skipped_errors, skipped);
        assert!(skipping.stats().errors[0].contains("000004_left_depth.npy"));
    }
}
