//! The loader: its own worker threads, a bounded prefetch queue, batches in plan order, clean
//! shutdown.
//!
//! One coordinator thread per running epoch walks the epoch plan. Each batch becomes one task
//! per clip frame (all modalities of that frame) in a FIFO queue that the workers drain; the
//! coordinator keeps two batches queued, so workers never idle at the end of a batch, and FIFO
//! order finishes the older batch first. (A work-stealing pool did worse here: a worker
//! blocked in a join of batch k would pick up batch k+1 and delay k.) The coordinator assembles
//! each batch into one contiguous array per modality, `[B, N, C, SL, H, W]`, and queues it. The
//! consumer takes batches with a timeout so that the Python side can check for Ctrl-C.

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, unbounded, Receiver, RecvTimeoutError, Sender};

use crate::align::{align_trajectory, pose_at, AlignOptions, AlignedTrajectory};
use crate::cache::FrameCache;
use crate::decode::{decode_file_into, Scratch};
use crate::error::{LoaderError, Result};
use crate::index::{Dataset, StreamKind};
use crate::sample::{
    batches_per_epoch, candidates, plan_epoch, same_moment, Candidates, ClipRef, Cursor, Rng,
    SampleConfig,
};
use crate::transform::{
    augment, draw_augment, output_intrinsics, to_base, Augment, PlanarFrame, Planes,
    TransformConfig,
};

/// Batches whose frame tasks are queued at the same time.
const BATCHES_IN_FLIGHT: usize = 2;

/// A unit of work for a worker thread.
type Task = Box<dyn FnOnce() + Send>;

/// Worker threads draining one FIFO queue of tasks. Dropping it closes the queue and joins
/// the threads once the queued tasks are done.
struct WorkerPool {
    tasks: Option<Sender<Task>>,
    threads: Vec<JoinHandle<()>>,
}

impl WorkerPool {
    fn new(count: usize) -> Result<WorkerPool> {
        let (tx, rx) = unbounded::<Task>();
        let mut threads = Vec::with_capacity(count);
        for i in 0..count {
            let rx = rx.clone();
            let handle = std::thread::Builder::new()
                .name(format!("compass-loader-{i}"))
                .spawn(move || {
                    while let Ok(task) = rx.recv() {
                        task();
                    }
                })
                .map_err(|e| LoaderError::config(format!("cannot start worker thread {i}: {e}")))?;
            threads.push(handle);
        }
        Ok(WorkerPool {
            tasks: Some(tx),
            threads,
        })
    }

    fn sender(&self) -> Option<Sender<Task>> {
        self.tasks.clone()
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        self.tasks = None;
        for handle in self.threads.drain(..) {
            let _ = handle.join();
        }
    }
}

/// What to do when a clip's file is missing or broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnError {
    /// Stop the epoch and report the error.
    Raise,
    /// Leave the clip out of its batch (the batch is smaller), count it, go on.
    Skip,
}

impl OnError {
    pub fn parse(name: &str) -> Option<OnError> {
        match name {
            "raise" => Some(OnError::Raise),
            "skip" => Some(OnError::Skip),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            OnError::Raise => "raise",
            OnError::Skip => "skip",
        }
    }
}

/// Everything a loader is configured with.
#[derive(Debug, Clone)]
pub struct LoaderConfig {
    /// Streams to return, by name (`rgb`, `depth`, `flow`, ...).
    pub modalities: Vec<String>,
    /// The stream whose clock the clip follows; `None` picks `rgb` if requested, else the first
    /// requested stream.
    pub anchor: Option<String>,
    pub sample: SampleConfig,
    pub transform: TransformConfig,
    pub align: AlignOptions,
    /// Worker threads; 0 means the available cores.
    pub num_threads: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    pub on_error: OnError,
    /// Byte budget of the decoded-frame cache; 0 turns it off.
    pub cache_bytes: usize,
    /// Keep the cache in a memory-mapped file in this folder instead of process memory.
    pub cache_dir: Option<PathBuf>,
}

impl Default for LoaderConfig {
    /// The defaults of every front end (`compass._loader.ClipLoader`'s keywords, the stub,
    /// `compass.data.LoaderConfig`), which a test holds to these: RGB, depth and flow; every
    /// core; two batches ahead; errors raised; no cache.
    fn default() -> Self {
        LoaderConfig {
            modalities: vec!["rgb".into(), "depth".into(), "flow".into()],
            anchor: None,
            sample: SampleConfig::default(),
            transform: TransformConfig::default(),
            align: AlignOptions::default(),
            num_threads: 0,
            prefetch: 2,
            on_error: OnError::Raise,
            cache_bytes: 0,
            cache_dir: None,
        }
    }
}

/// A named array of a batch, row-major.
#[derive(Debug, PartialEq)]
pub struct NamedArray {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

/// The element buffer of a batch array; the Python side hands it to numpy without a copy.
#[derive(Debug, PartialEq)]
pub enum ArrayData {
    U8(Vec<u8>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl ArrayData {
    pub fn nbytes(&self) -> usize {
        match self {
            ArrayData::U8(v) => v.len(),
            ArrayData::F32(v) => v.len() * 4,
            ArrayData::F64(v) => v.len() * 8,
            ArrayData::I64(v) => v.len() * 8,
            ArrayData::Bool(v) => v.len(),
        }
    }
}

/// One batch: arrays per modality and metadata, plus the trajectory id of each clip.
#[derive(Debug)]
pub struct Batch {
    pub arrays: Vec<NamedArray>,
    pub trajectories: Vec<String>,
    pub epoch: u64,
    pub index: usize,
    /// Clips of this batch left out under `on_error = skip`.
    pub skipped: usize,
}

impl Batch {
    pub fn get(&self, name: &str) -> Option<&NamedArray> {
        self.arrays.iter().find(|a| a.name == name)
    }

    pub fn nbytes(&self) -> usize {
        self.arrays.iter().map(|a| a.data.nbytes()).sum()
    }
}

/// What `ClipLoader::recv` found.
#[derive(Debug)]
pub enum Recv {
    Batch(Batch),
    EndOfEpoch,
    Timeout,
}

/// Counters a loader keeps.
#[derive(Debug, Clone, Default)]
pub struct LoaderStats {
    pub batches: usize,
    pub clips: usize,
    pub skipped_errors: usize,
    pub skipped_unaligned: usize,
    pub skipped_no_negative: usize,
    pub skipped_trajectories: Vec<String>,
    pub cache_hits: usize,
    pub cache_misses: usize,
    pub cache_bytes: usize,
    pub errors: Vec<String>,
}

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
    batches: AtomicUsize,
    clips: AtomicUsize,
    skipped_errors: AtomicUsize,
    errors: Mutex<Vec<String>>,
}

struct Running {
    rx: Receiver<Result<Batch>>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Running {
    fn shutdown(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receiver unblocks a coordinator waiting to send.
        drop(std::mem::replace(&mut self.rx, bounded(0).1));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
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

/// Most worker threads a loader starts: more than this only adds contention (and a typo such as
/// 1000 would start a thread each).
pub const MAX_THREADS: usize = 256;

/// Checks the settings that are the pipeline's own (threads, tolerance, batch size in bytes)
/// before anything is started or allocated.
fn validate_runtime(config: &LoaderConfig) -> Result<()> {
    if config.num_threads > MAX_THREADS {
        return Err(LoaderError::config(format!(
            "num_threads must be at most {MAX_THREADS} (0: one per core), got {}",
            config.num_threads
        )));
    }
    if let Some(t) = config.align.tolerance {
        if !(t.is_finite() && t >= 0.0) {
            return Err(LoaderError::config(format!(
                "tolerance must be finite and >= 0 seconds, got {t}"
            )));
        }
    }
    // A batch holds batch_size x (1 + hard negatives) clips of num_blocks x block_len frames per
    // modality, at most 4 float channels each; it and the prefetched ones must fit the limit.
    let (h, w) = config.transform.size;
    let s = &config.sample;
    let frames = [
        s.batch_size,
        1 + s.hard_negatives,
        s.clip.num_blocks,
        s.clip.block_len,
        config.modalities.len(),
        h,
        w,
        16,
    ]
    .iter()
    .try_fold(1usize, |acc, &d| acc.checked_mul(d));
    let limit = crate::decode::Limits::get()
        .max_frame_bytes
        .saturating_mul(16);
    match frames {
        Some(bytes) if bytes <= limit => Ok(()),
        _ => Err(LoaderError::config(format!(
            "a batch of {} clips ({} hard negatives each) of {}x{} frames of {:?} at {h}x{w} is over the limit of {limit} bytes \
             (16 x COMPASS_MAX_FRAME_BYTES); use a smaller batch or size",
            s.batch_size, s.hard_negatives, s.clip.num_blocks, s.clip.block_len, config.modalities
        ))),
    }
}

impl ClipLoader {
    /// Aligns the dataset's trajectories, enumerates clips and builds the worker pool.
    ///
    /// # Errors
    /// `Config` for inconsistent settings (or too few clips for one batch per rank),
    /// `Alignment` when no trajectory has all requested streams.
    pub fn new(dataset: Arc<Dataset>, config: LoaderConfig) -> Result<ClipLoader> {
        config.sample.validate()?;
        config.transform.validate()?;
        validate_runtime(&config)?;
        if config.modalities.is_empty() {
            return Err(LoaderError::config(
                "modalities must name at least one stream",
            ));
        }
        let anchor = match &config.anchor {
            Some(a) => a.clone(),
            None if config.modalities.iter().any(|m| m == "rgb") => "rgb".into(),
            None => config.modalities[0].clone(),
        };
        let mut streams: Vec<OutStream> = Vec::new();
        let mut trajectories = Vec::new();
        let mut aligned = Vec::new();
        let mut skipped_trajectories = Vec::new();
        let mut needed = config.modalities.clone();
        if !needed.contains(&anchor) {
            needed.push(anchor.clone());
        }
        for (ti, traj) in dataset.trajectories.iter().enumerate() {
            if needed.iter().any(|m| !traj.streams.contains_key(m)) {
                skipped_trajectories.push(traj.id.clone());
                continue;
            }
            if streams.is_empty() {
                streams = config
                    .modalities
                    .iter()
                    .map(|m| OutStream {
                        name: m.clone(),
                        kind: traj.streams[m].kind,
                    })
                    .collect();
            }
            aligned.push(align_trajectory(
                traj,
                &anchor,
                &config.modalities,
                &config.align,
            )?);
            trajectories.push(ti);
        }
        if trajectories.is_empty() {
            return Err(LoaderError::Alignment {
                path: dataset.root.clone(),
                reason: format!(
                    "no trajectory has all of the streams {needed:?} (skipped: {})",
                    skipped_trajectories.join(", ")
                ),
            });
        }
        let candidates = candidates(&aligned, &config.sample);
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
        let threads = if config.num_threads == 0 {
            std::thread::available_parallelism()
                .map(|n| n.get())
                .unwrap_or(1)
        } else {
            config.num_threads
        };
        let pool = WorkerPool::new(threads)?;
        let cache = match config.cache_bytes {
            0 => None,
            n => Some(FrameCache::new(n, config.cache_dir.as_deref())?),
        };
        Ok(ClipLoader {
            shared: Arc::new(Shared {
                dataset,
                config,
                streams,
                trajectories,
                aligned,
                candidates,
                skipped_trajectories,
                cache,
                batches: AtomicUsize::new(0),
                clips: AtomicUsize::new(0),
                skipped_errors: AtomicUsize::new(0),
                errors: Mutex::new(Vec::new()),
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
        }
        let tasks = self
            .pool
            .as_ref()
            .and_then(WorkerPool::sender)
            .ok_or_else(|| LoaderError::internal("", "the loader's workers have stopped"))?;
        // The queue holds what `prefetch` leaves beyond the batches in flight.
        let (tx, rx) = bounded(shared.config.prefetch.saturating_sub(1).max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let stop_flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name("compass-loader-coordinator".into())
            .spawn(move || {
                let mut inflight: VecDeque<PendingBatch> = VecDeque::new();
                let mut next = cursor.batch;
                loop {
                    while inflight.len() < BATCHES_IN_FLIGHT
                        && next < plan.batches.len()
                        && !stop_flag.load(Ordering::Relaxed)
                    {
                        inflight.push_back(submit(&shared, &tasks, &plan, next, &stop_flag));
                        next += 1;
                    }
                    let Some(pending) = inflight.pop_front() else {
                        return;
                    };
                    let batch = pending.finish(&shared, cursor.epoch, &plan);
                    let failed = batch.is_err();
                    if stop_flag.load(Ordering::Relaxed) || tx.send(batch).is_err() || failed {
                        return;
                    }
                }
            })
            .map_err(|e| LoaderError::config(format!("cannot start the loader thread: {e}")))?;
        self.running = Some(Running {
            rx,
            stop,
            handle: Some(handle),
        });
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

// ------------------------------------------------------------------ batch assembly

thread_local! {
    /// Each worker thread reuses its read and decode buffers from frame to frame.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// A clip to decode: a positive (its position in the batch) or one of its hard negatives.
struct Item {
    clip: ClipRef,
    aug: Augment,
}

/// The decoded frames of one (item, frame): one planar frame per stream.
type FrameResult = Result<Vec<PlanarFrame>>;

fn load_frame(
    shared: &Shared,
    traj_pos: usize,
    stream_pos: usize,
    anchor_frame: usize,
    aug: &Augment,
) -> Result<PlanarFrame> {
    let s = &shared.streams[stream_pos];
    let traj = &shared.dataset.trajectories[shared.trajectories[traj_pos]];
    let stream = &traj.streams[&s.name];
    let sample = shared.aligned[traj_pos].matches[stream_pos][anchor_frame].ok_or_else(|| {
        LoaderError::Alignment {
            path: traj.path.clone(),
            reason: format!("frame {anchor_frame} of stream {} has no sample", s.name),
        }
    })? as usize;
    let key = (traj_pos as u32, stream_pos as u16, sample as u32);
    let cfg = &shared.config.transform;
    let base = match shared.cache.as_ref().and_then(|c| c.get(&key)) {
        Some(hit) => hit,
        None => {
            let path: PathBuf = stream.files.path(sample);
            let base = SCRATCH.with(|scratch| -> Result<PlanarFrame> {
                let mut scratch = scratch.borrow_mut();
                let frame = decode_file_into(&path, &mut scratch)?;
                // The trajectory's intrinsics describe the size of its first RGB frame: an RGB
                // frame of another size would be resized with the wrong camera.
                if let (Some((h, w)), "rgb") = (traj.size, s.name.as_str()) {
                    if (frame.height, frame.width) != (h, w) {
                        return Err(LoaderError::content(
                            &path,
                            format!(
                                "frame is {}x{}, but the trajectory's first frame is {h}x{w} (one camera size per trajectory)",
                                frame.height, frame.width
                            ),
                        ));
                    }
                }
                to_base(&path, &frame, s.kind, cfg)
            })?;
            let base = Arc::new(base);
            if let Some(c) = &shared.cache {
                c.insert(key, base.clone());
            }
            base
        }
    };
    Ok(augment(&base, s.kind, aug, cfg))
}

/// The files of every stream at `anchor_frame` of a trajectory, for an error message.
fn frame_files(shared: &Shared, traj_pos: usize, anchor_frame: usize) -> String {
    let traj = &shared.dataset.trajectories[shared.trajectories[traj_pos]];
    let files: Vec<String> = shared
        .streams
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let sample = shared.aligned[traj_pos].matches[i]
                .get(anchor_frame)
                .copied()
                .flatten()?;
            let stream = traj.streams.get(&s.name)?;
            Some(stream.files.path(sample as usize).display().to_string())
        })
        .collect();
    files.join(", ")
}

/// A batch whose frame tasks are queued: its items and where their results arrive.
struct PendingBatch {
    index: usize,
    items: Arc<Vec<Item>>,
    results: Receiver<(usize, FrameResult)>,
    tasks: usize,
}

/// Queues the frame tasks of batch `index`: positives first, then the negatives of clip b at
/// `B + b * K + k`, each frame of each item one task.
fn submit(
    shared: &Arc<Shared>,
    queue: &Sender<Task>,
    plan: &Arc<crate::sample::EpochPlan>,
    index: usize,
    stop: &Arc<AtomicBool>,
) -> PendingBatch {
    let cfg = &shared.config;
    let spec = cfg.sample.clip;
    let per_item = spec.frames_per_clip();
    let planned = &plan.batches[index];
    let k_neg = cfg.sample.hard_negatives;
    let mut items: Vec<Item> = Vec::with_capacity(planned.len() * (1 + k_neg));
    for p in planned {
        let aug = draw_augment(&mut Rng::new(p.key), &cfg.transform);
        items.push(Item { clip: p.clip, aug });
    }
    for p in planned {
        for (k, neg) in p.negatives.iter().enumerate() {
            let aug = draw_augment(
                &mut Rng::new(crate::sample::key(&[p.key, 1 + k as u64])),
                &cfg.transform,
            );
            items.push(Item { clip: *neg, aug });
        }
    }
    let items = Arc::new(items);
    let tasks = items.len() * per_item;
    let (result_tx, results) = bounded(tasks);
    for task in 0..tasks {
        let (shared, items, result_tx) = (shared.clone(), items.clone(), result_tx.clone());
        let stop = stop.clone();
        let job: Task = Box::new(move || {
            if stop.load(Ordering::Relaxed) {
                // The epoch was stopped: nobody waits for this frame.
                return;
            }
            let item = &items[task / per_item];
            let j = task % per_item;
            let frame = spec.frame(
                item.clip.start as usize,
                j / spec.block_len,
                j % spec.block_len,
            );
            let result = catch_unwind(AssertUnwindSafe(|| {
                (0..shared.streams.len())
                    .map(|s| load_frame(&shared, item.clip.traj as usize, s, frame, &item.aug))
                    .collect::<Result<Vec<_>>>()
            }))
            .unwrap_or_else(|panic| {
                Err(LoaderError::from_panic(
                    frame_files(&shared, item.clip.traj as usize, frame),
                    panic.as_ref(),
                ))
            });
            let _ = result_tx.send((task, result));
        });
        if queue.send(job).is_err() {
            break;
        }
    }
    PendingBatch {
        index,
        items,
        results,
        tasks,
    }
}

impl PendingBatch {
    /// Waits for every frame of the batch and assembles it.
    fn finish(self, shared: &Shared, epoch: u64, plan: &crate::sample::EpochPlan) -> Result<Batch> {
        let mut slots: Vec<Option<FrameResult>> = (0..self.tasks).map(|_| None).collect();
        for _ in 0..self.tasks {
            match self.results.recv() {
                Ok((task, result)) => slots[task] = Some(result),
                Err(_) => return Err(LoaderError::internal("", "a loader worker stopped")),
            }
        }
        let results: Vec<FrameResult> = slots
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err(LoaderError::internal("", "a frame task was lost"))))
            .collect();
        assemble(
            shared,
            epoch,
            self.index,
            &plan.batches[self.index],
            &self.items,
            results,
        )
    }
}

/// Where the planes of each clip frame go in a `[count, N, C, SL, H, W]` array.
struct Scatter<'a> {
    count: usize,
    per_item: usize,
    channels: usize,
    plane: usize,
    /// Offset of (slot * per_item + frame, channel) in the array.
    offset: &'a dyn Fn(usize, usize) -> usize,
}

impl Scatter<'_> {
    /// The array, with the planes of `frame_of(slot, j)` copied in (zeros where absent).
    fn gather<'f, T: Copy + Default + 'f>(
        &self,
        frame_of: &dyn Fn(usize, usize) -> Option<&'f PlanarFrame>,
        planes: impl Fn(&'f PlanarFrame) -> Option<&'f Vec<T>>,
    ) -> Vec<T> {
        let mut out = vec![T::default(); self.count * self.per_item * self.channels * self.plane];
        for slot in 0..self.count {
            for j in 0..self.per_item {
                let Some(v) = frame_of(slot, j).and_then(&planes) else {
                    continue;
                };
                for ch in 0..self.channels {
                    let o = (self.offset)(slot * self.per_item + j, ch);
                    out[o..o + self.plane]
                        .copy_from_slice(&v[ch * self.plane..(ch + 1) * self.plane]);
                }
            }
        }
        out
    }
}

/// Assembles a batch from the decoded frames of its items (`results[item * per_item + j]`).
fn assemble(
    shared: &Shared,
    epoch: u64,
    index: usize,
    planned: &[crate::sample::PlannedClip],
    items: &[Item],
    results: Vec<FrameResult>,
) -> Result<Batch> {
    let cfg = &shared.config;
    let spec = cfg.sample.clip;
    let (n_blocks, sl) = (spec.num_blocks, spec.block_len);
    let k_neg = cfg.sample.hard_negatives;
    let per_item = n_blocks * sl;

    // Which positives survive: under `skip`, a clip with any failed frame (its own or one of
    // its negatives') is left out.
    let b_in = planned.len();
    let mut keep = vec![true; b_in];
    let mut first_error = None;
    for (task, r) in results.iter().enumerate() {
        if let Err(e) = r {
            let item = task / per_item;
            let owner = if item < b_in {
                item
            } else {
                (item - b_in) / k_neg.max(1)
            };
            keep[owner] = false;
            if first_error.is_none() {
                first_error = Some((task, e.to_string()));
            }
        }
    }
    if let Some((task, message)) = first_error {
        if cfg.on_error == OnError::Raise {
            // Return the first failure in task order: deterministic whatever the threads.
            return Err(results
                .into_iter()
                .nth(task)
                .and_then(|r| r.err())
                .unwrap_or_else(|| LoaderError::config(message)));
        }
        let skipped = keep.iter().filter(|k| !**k).count();
        shared.skipped_errors.fetch_add(skipped, Ordering::Relaxed);
        if let Ok(mut errors) = shared.errors.lock() {
            if errors.len() < 32 {
                errors.push(message);
            }
        }
    }
    let kept: Vec<usize> = (0..b_in).filter(|&b| keep[b]).collect();
    let b = kept.len();
    let (oh, ow) = cfg.transform.size;
    let plane = oh * ow;

    let mut arrays = Vec::new();
    // Per stream: [B, N, C, SL, H, W], and [B, K, N, C, SL, H, W] for negatives.
    for (s, stream) in shared.streams.iter().enumerate() {
        let c = stream.kind.channels();
        let shape_pos = vec![b, n_blocks, c, sl, oh, ow];
        let shape_neg = vec![b, k_neg, n_blocks, c, sl, oh, ow];
        // Offset of (clip slot, frame j = n * SL + k, channel ch) in [.., N, C, SL, H, W].
        let offset = move |slot_frame: usize, ch: usize| {
            let (slot, j) = (slot_frame / per_item, slot_frame % per_item);
            let (n, k) = (j / sl, j % sl);
            (((slot * n_blocks + n) * c + ch) * sl + k) * plane
        };
        // `count` clip slots, slot i filled from item `source(i)`.
        let fill = |count: usize, source: &dyn Fn(usize) -> usize| -> ArrayData {
            let frame_of = |slot: usize, j: usize| {
                results[source(slot) * per_item + j]
                    .as_ref()
                    .ok()
                    .map(|f| &f[s])
            };
            let layout = Scatter {
                count,
                per_item,
                channels: c,
                plane,
                offset: &offset,
            };
            if stream.kind.is_float() {
                ArrayData::F32(layout.gather(&frame_of, |f| match &f.data {
                    Planes::F32(v) => Some(v),
                    Planes::U8(_) => None,
                }))
            } else {
                ArrayData::U8(layout.gather(&frame_of, |f| match &f.data {
                    Planes::U8(v) => Some(v),
                    Planes::F32(_) => None,
                }))
            }
        };
        let data = fill(b, &|slot| kept[slot]);
        arrays.push(NamedArray {
            name: stream.name.clone(),
            shape: shape_pos,
            data,
        });
        if k_neg > 0 {
            let data = fill(b * k_neg, &|slot| {
                b_in + kept[slot / k_neg] * k_neg + slot % k_neg
            });
            arrays.push(NamedArray {
                name: format!("neg_{}", stream.name),
                shape: shape_neg,
                data,
            });
        }
    }

    // Metadata.
    let kept_items: Vec<&Item> = kept.iter().map(|&i| &items[i]).collect();
    let mut traj_index = Vec::with_capacity(b);
    let mut frames = Vec::with_capacity(b * per_item);
    let mut times = Vec::with_capacity(b * per_item);
    let mut poses = Vec::with_capacity(b * per_item * 7);
    let mut intrinsics = Vec::with_capacity(b * 4);
    let mut flipped = Vec::with_capacity(b);
    let mut ids = Vec::with_capacity(b);
    for item in &kept_items {
        let tp = item.clip.traj as usize;
        let traj = &shared.dataset.trajectories[shared.trajectories[tp]];
        let al = &shared.aligned[tp];
        traj_index.push(shared.trajectories[tp] as i64);
        ids.push(traj.id.clone());
        flipped.push(item.aug.flip);
        for j in 0..per_item {
            let f = spec.frame(item.clip.start as usize, j / sl, j % sl);
            frames.push(f as i64);
            let t = al.times[f];
            times.push(t);
            match pose_at(&traj.pose_times, &traj.poses, t, al.pose_tolerance) {
                Some(p) => poses.extend(p.to_array()),
                None => poses.extend([f64::NAN; 7]),
            }
        }
        let k = traj
            .intrinsics
            .zip(traj.size)
            .map(|(k, size)| output_intrinsics(&k, size, &item.aug, &cfg.transform));
        match k {
            Some(k) => intrinsics.extend([k.fx, k.fy, k.cx, k.cy]),
            None => intrinsics.extend([f64::NAN; 4]),
        }
    }
    let span = spec.span();
    let mut mask = Vec::with_capacity(b * b);
    for x in &kept_items {
        for y in &kept_items {
            mask.push(same_moment(x.clip, y.clip, span));
        }
    }
    let meta_shape = vec![b, n_blocks, sl];
    arrays.push(NamedArray {
        name: "traj_index".into(),
        shape: vec![b],
        data: ArrayData::I64(traj_index),
    });
    arrays.push(NamedArray {
        name: "frames".into(),
        shape: meta_shape.clone(),
        data: ArrayData::I64(frames),
    });
    arrays.push(NamedArray {
        name: "timestamps".into(),
        shape: meta_shape.clone(),
        data: ArrayData::F64(times),
    });
    arrays.push(NamedArray {
        name: "poses".into(),
        shape: vec![b, n_blocks, sl, 7],
        data: ArrayData::F64(poses),
    });
    arrays.push(NamedArray {
        name: "intrinsics".into(),
        shape: vec![b, 4],
        data: ArrayData::F64(intrinsics),
    });
    arrays.push(NamedArray {
        name: "flipped".into(),
        shape: vec![b],
        data: ArrayData::Bool(flipped),
    });
    arrays.push(NamedArray {
        name: "same_moment".into(),
        shape: vec![b, b],
        data: ArrayData::Bool(mask),
    });
    if k_neg > 0 {
        let mut neg_frames = Vec::with_capacity(b * k_neg * per_item);
        for &slot in &kept {
            for k in 0..k_neg {
                let item = &items[b_in + slot * k_neg + k];
                for j in 0..per_item {
                    neg_frames.push(spec.frame(item.clip.start as usize, j / sl, j % sl) as i64);
                }
            }
        }
        arrays.push(NamedArray {
            name: "neg_frames".into(),
            shape: vec![b, k_neg, n_blocks, sl],
            data: ArrayData::I64(neg_frames),
        });
    }
    shared.batches.fetch_add(1, Ordering::Relaxed);
    shared.clips.fetch_add(b, Ordering::Relaxed);
    Ok(Batch {
        arrays,
        trajectories: ids,
        epoch,
        index,
        skipped: b_in - b,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::testutil::write_tartanair_trajectory;
    use crate::index::IndexOptions;
    use crate::sample::ClipSpec;
    use crate::transform::DepthMode;

    fn fixture() -> (tempfile::TempDir, Arc<Dataset>) {
        let dir = tempfile::tempdir().unwrap();
        write_tartanair_trajectory(&dir.path().join("env/Easy/P000"), 13, 16, 12);
        write_tartanair_trajectory(&dir.path().join("env/Hard/P001"), 13, 16, 12);
        let ds = Dataset::open(dir.path(), &IndexOptions::default()).unwrap();
        (dir, Arc::new(ds))
    }

    fn config(threads: usize) -> LoaderConfig {
        LoaderConfig {
            modalities: vec!["rgb".into(), "depth".into(), "flow".into()],
            anchor: None,
            sample: SampleConfig {
                clip: ClipSpec {
                    num_blocks: 3,
                    block_len: 1,
                    frame_stride: 1,
                    start_step: 1,
                },
                batch_size: 3,
                shuffle: true,
                seed: 11,
                rank: 0,
                world_size: 1,
                drop_last: true,
                allow_overlap: false,
                hard_negatives: 1,
                min_gap: 1,
            },
            transform: TransformConfig {
                size: (8, 8),
                crop_scale: (0.5, 1.0),
                hflip: 0.5,
                color_jitter: (0.2, 0.2, 0.2),
                depth_mode: DepthMode::Min,
                ..Default::default()
            },
            align: AlignOptions::default(),
            num_threads: threads,
            prefetch: 2,
            on_error: OnError::Raise,
            cache_bytes: 0,
            cache_dir: None,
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
