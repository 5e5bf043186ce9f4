//! Batch assembly: the frame tasks of a batch (every stream of one clip frame per task, each
//! writing its planes into the batch's arrays `[B, N, C, SL, H, W]`), and the batch built from
//! those arrays, with its metadata, once every task has reported.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use crossbeam_channel::{bounded, Receiver, Sender};

use super::batch_out::BatchOut;
use super::derived_frame::derive_flow_and_mask;
use super::pool::Task;
use super::{ArrayData, Batch, NamedArray, OnError, OutStream, Shared};
use crate::align::pose_at;
use crate::decode::{decode_file_into, Scratch};
use crate::error::{LoaderError, Result};
use crate::index::{Stream, StreamKind, Trajectory};
use crate::rng::{key, Rng};
use crate::sample::{same_moment, ClipRef, EpochPlan, PlannedClip};
use crate::transform::{
    augment_shared, draw_augment, output_intrinsics, to_base, Augment, PlanarFrame, TransformConfig,
};

thread_local! {
    /// Each worker thread reuses its read and decode buffers from frame to frame.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// A clip to decode: a positive (its position in the batch) or one of its hard negatives.
struct Item {
    clip: ClipRef,
    aug: Augment,
}

/// Whether the frames of one (item, frame) were decoded and written into the batch's arrays.
type FrameResult = Result<()>;

fn load_frame(
    shared: &Shared,
    traj_pos: usize,
    stream_pos: usize,
    anchor_frame: usize,
    aug: &Augment,
) -> Result<Arc<PlanarFrame>> {
    let s = &shared.streams[stream_pos];
    let traj = &shared.dataset.trajectories[shared.trajectories[traj_pos]];
    let sample = shared.aligned[traj_pos].matches[stream_pos][anchor_frame].ok_or_else(|| {
        LoaderError::Alignment {
            path: traj.path.clone(),
            reason: format!("frame {anchor_frame} of stream {} has no sample", s.name),
        }
    })? as usize;
    let base = base_frame(shared, traj_pos, stream_pos, sample)?;
    Ok(augment_shared(&base, s.kind, aug, &shared.config.transform))
}

/// Sample `sample` of a stream at the base size (stage 1): from the decoded-frame cache, the
/// prepared cache, or decoded (or derived) and then kept in both.
pub(super) fn base_frame(
    shared: &Shared,
    traj_pos: usize,
    stream_pos: usize,
    sample: usize,
) -> Result<Arc<PlanarFrame>> {
    let key = (traj_pos as u32, stream_pos as u16, sample as u32);
    if let Some(hit) = shared.cache.as_ref().and_then(|c| c.get(&key)) {
        return Ok(hit);
    }
    let s = &shared.streams[stream_pos];
    let traj = &shared.dataset.trajectories[shared.trajectories[traj_pos]];
    let stream = &traj.streams[&s.name];
    let tolerance = shared.aligned[traj_pos].pose_tolerance;
    let decode = || {
        SCRATCH.with(|scratch| {
            let cfg = &shared.config.transform;
            decode_base(
                traj,
                stream,
                s,
                sample,
                tolerance,
                cfg,
                &mut scratch.borrow_mut(),
            )
        })
    };
    let base = match &shared.prepared {
        None => decode()?,
        Some(p) => {
            // Keyed only when the prepared cache is on: the key costs a few allocations.
            let extra = prepared_extra(traj, stream, sample, tolerance);
            let entry = p.entry(prepared_sources(traj, stream, sample), s.kind, &extra);
            match p.get(&entry) {
                Some(frame) => frame,
                None => {
                    let base = decode()?;
                    // A full disk costs the cache, not the run: the frame itself is sound.
                    let _ = p.put(&entry, &base);
                    base
                }
            }
        }
    };
    let base = Arc::new(base);
    if let Some(c) = &shared.cache {
        c.insert(key, base.clone());
    }
    Ok(base)
}

/// The files a sample is made from: its own, or for a derived sample the depth frames.
fn prepared_sources(traj: &Trajectory, stream: &Stream, sample: usize) -> Vec<PathBuf> {
    match &stream.derived {
        None => vec![stream.files.path(sample)],
        Some(how) => match traj.streams.get(&how.depth) {
            Some(depth) => vec![depth.files.path(sample), depth.files.path(sample + 1)],
            None => vec![stream.files.path(sample)],
        },
    }
}

/// What a derived sample depends on besides its files: the derivation, the two poses and the
/// camera (as bits, so that any change is another key).
fn prepared_extra(traj: &Trajectory, stream: &Stream, sample: usize, tolerance: f64) -> String {
    let Some(how) = &stream.derived else {
        return String::new();
    };
    let t0 = stream.times[sample];
    let t1 = stream.end_times.as_ref().map_or(t0, |e| e[sample]);
    let bits = |t: f64| {
        pose_at(&traj.pose_times, &traj.poses, t, tolerance).map(|p| p.to_array().map(f64::to_bits))
    };
    format!(
        "derived={}:{};poses={:x?},{:x?};camera={:x?},{:?},{}",
        how.depth,
        how.mask,
        bits(t0),
        bits(t1),
        traj.intrinsics
            .map(|k| [k.fx, k.fy, k.cx, k.cy].map(f64::to_bits)),
        traj.size,
        traj.pose_frame
    )
}

/// Decodes (or derives) sample `sample` of `stream` (returned as `s`) and takes it to the base
/// size.
fn decode_base(
    traj: &Trajectory,
    stream: &Stream,
    s: &OutStream,
    sample: usize,
    pose_tolerance: f64,
    cfg: &TransformConfig,
    scratch: &mut Scratch,
) -> Result<PlanarFrame> {
    let path: PathBuf = stream.files.path(sample);
    let derived;
    let frame = match &stream.derived {
        None => decode_file_into(&path, scratch)?,
        Some(how) => {
            derived = derive_flow_and_mask(traj, stream, how, sample, pose_tolerance, scratch)?
                .into_frame(how.mask);
            derived.as_ref()
        }
    };
    // The trajectory's intrinsics describe the size of its first RGB frame: an RGB frame of
    // another size would be resized with the wrong camera, and a depth frame of another size
    // is not registered to the camera (stretched onto the RGB, its pixels would land on the
    // wrong surfaces).
    let held = s.name == "rgb" || s.kind == StreamKind::Depth;
    if let (Some((h, w)), true) = (traj.size, held) {
        if (frame.height, frame.width) != (h, w) {
            let what = if s.name == "rgb" {
                "frame"
            } else {
                "depth frame"
            };
            return Err(LoaderError::content(
                &path,
                format!(
                    "{what} is {}x{}, but the trajectory's first frame is {h}x{w} (one camera size per trajectory)",
                    frame.height, frame.width
                ),
            ));
        }
    }
    to_base(&path, &frame, s.kind, cfg)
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

/// A batch whose frame tasks are queued: its items, the arrays the tasks write and where their
/// results arrive.
pub(super) struct PendingBatch {
    index: usize,
    items: Arc<Vec<Item>>,
    out: Arc<BatchOut>,
    results: Receiver<(usize, FrameResult)>,
    tasks: usize,
}

/// Queues the frame tasks of batch `index`: positives first, then the negatives of clip b at
/// `B + b * K + k`, each frame of each item one task.
pub(super) fn submit(
    shared: &Arc<Shared>,
    queue: &Sender<Task>,
    plan: &Arc<EpochPlan>,
    index: usize,
    stop: &Arc<AtomicBool>,
) -> Result<PendingBatch> {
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
            let aug = draw_augment(&mut Rng::new(key(&[p.key, 1 + k as u64])), &cfg.transform);
            items.push(Item { clip: *neg, aug });
        }
    }
    let items = Arc::new(items);
    let (oh, ow) = cfg.transform.size;
    let out = Arc::new(BatchOut::new(
        &shared.buffers,
        shared
            .streams
            .iter()
            .map(|s| (s.kind.channels(), s.kind.is_float())),
        planned.len(),
        k_neg,
        (spec.num_blocks, spec.block_len),
        oh * ow,
    )?);
    let tasks = items.len() * per_item;
    let (result_tx, results) = bounded(tasks);
    for task in 0..tasks {
        let (shared, items, result_tx) = (shared.clone(), items.clone(), result_tx.clone());
        let out = out.clone();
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
                let frames = (0..shared.streams.len())
                    .map(|s| load_frame(&shared, item.clip.traj as usize, s, frame, &item.aug))
                    .collect::<Result<Vec<_>>>()?;
                // SAFETY: this task is the only one of frame j of its item.
                unsafe { out.write(task / per_item, j, &frames) };
                Ok(())
            }))
            .unwrap_or_else(|panic| {
                Err(LoaderError::from_panic(
                    frame_files(&shared, item.clip.traj as usize, frame),
                    panic.as_ref(),
                ))
            });
            // Let go of the arrays before reporting: once every task has reported, the
            // coordinator holds them alone and can take them.
            drop(out);
            let _ = result_tx.send((task, result));
        });
        if queue.send(job).is_err() {
            break;
        }
    }
    Ok(PendingBatch {
        index,
        items,
        out,
        results,
        tasks,
    })
}

impl PendingBatch {
    /// Waits for every frame of the batch and assembles it.
    pub(super) fn finish(self, shared: &Shared, epoch: u64, plan: &EpochPlan) -> Result<Batch> {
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
        // Every task has reported, and let go of the arrays before it did.
        let out = Arc::into_inner(self.out)
            .ok_or_else(|| LoaderError::internal("", "a frame task still holds its batch"))?;
        assemble(
            shared,
            epoch,
            self.index,
            &plan.batches[self.index],
            &self.items,
            results,
            out,
        )
    }
}

/// An array of a batch.
fn named(name: &str, shape: Vec<usize>, data: ArrayData) -> NamedArray {
    NamedArray {
        name: name.into(),
        shape,
        data,
    }
}

/// Assembles a batch from the decoded frames of its items (`results[item * per_item + j]`).
fn assemble(
    shared: &Shared,
    epoch: u64,
    index: usize,
    planned: &[PlannedClip],
    items: &[Item],
    results: Vec<FrameResult>,
    out: BatchOut,
) -> Result<Batch> {
    let b_in = planned.len();
    let kept = match surviving_clips(shared, b_in, &results) {
        Ok(kept) => kept,
        Err(task) => return Err(first_error(results, task)),
    };
    let mut arrays = stream_arrays(shared, &kept, out);
    arrays.extend(metadata_arrays(shared, items, &kept));
    if shared.config.sample.hard_negatives > 0 {
        arrays.push(negative_frames(shared, items, b_in, &kept));
    }
    let ids = kept
        .iter()
        .map(|&i| {
            let tp = items[i].clip.traj as usize;
            shared.dataset.trajectories[shared.trajectories[tp]]
                .id
                .clone()
        })
        .collect();
    shared.batches.fetch_add(1, Ordering::Relaxed);
    shared.clips.fetch_add(kept.len(), Ordering::Relaxed);
    Ok(Batch {
        arrays,
        trajectories: ids,
        epoch,
        index,
        skipped: b_in - kept.len(),
    })
}

/// The error of task `task`, taken out of the results.
fn first_error(results: Vec<FrameResult>, task: usize) -> LoaderError {
    match results.into_iter().nth(task) {
        Some(Err(e)) => e,
        _ => LoaderError::internal("", "a failed frame task lost its error"),
    }
}

/// The positives that survive, in batch order. Under `skip`, a clip with any failed frame (its
/// own or one of its negatives') is left out and counted; under `raise`, `Err` gives the first
/// failed task in task order (deterministic whatever the threads).
fn surviving_clips(
    shared: &Shared,
    b_in: usize,
    results: &[FrameResult],
) -> std::result::Result<Vec<usize>, usize> {
    let cfg = &shared.config;
    let per_item = cfg.sample.clip.frames_per_clip();
    let k_neg = cfg.sample.hard_negatives;
    let mut keep = vec![true; b_in];
    let mut first = None;
    for (task, r) in results.iter().enumerate() {
        if let Err(e) = r {
            let item = task / per_item;
            let owner = if item < b_in {
                item
            } else {
                (item - b_in) / k_neg.max(1)
            };
            keep[owner] = false;
            if first.is_none() {
                first = Some((task, e.to_string()));
            }
        }
    }
    if let Some((task, message)) = first {
        if cfg.on_error == OnError::Raise {
            return Err(task);
        }
        let skipped = keep.iter().filter(|k| !**k).count();
        shared.skipped_errors.fetch_add(skipped, Ordering::Relaxed);
        if let Ok(mut errors) = shared.errors.lock() {
            if errors.len() < 32 {
                errors.push(message);
            }
        }
    }
    Ok((0..b_in).filter(|&b| keep[b]).collect())
}

/// Per stream, `[B, N, C, SL, H, W]` of the kept clips, and `[B, K, N, C, SL, H, W]` of their
/// hard negatives.
fn stream_arrays(shared: &Shared, kept: &[usize], out: BatchOut) -> Vec<NamedArray> {
    let cfg = &shared.config;
    let spec = cfg.sample.clip;
    let (n_blocks, sl) = (spec.num_blocks, spec.block_len);
    let k_neg = cfg.sample.hard_negatives;
    let b = kept.len();
    let (oh, ow) = cfg.transform.size;
    // SAFETY: the tasks have all reported (`PendingBatch::finish`), and a kept clip is one whose
    // every frame task, and its negatives' every one, succeeded and so wrote its planes.
    let data = unsafe { out.into_kept(kept) };
    let mut arrays = Vec::new();
    for (stream, (positives, negatives)) in shared.streams.iter().zip(data) {
        let c = stream.kind.channels();
        arrays.push(named(
            &stream.name,
            vec![b, n_blocks, c, sl, oh, ow],
            positives,
        ));
        if k_neg > 0 {
            let shape = vec![b, k_neg, n_blocks, c, sl, oh, ow];
            arrays.push(named(&format!("neg_{}", stream.name), shape, negatives));
        }
    }
    arrays
}

/// `traj_index`, `frames`, `timestamps`, `poses`, `intrinsics`, `flipped` and `same_moment` of
/// the kept clips.
fn metadata_arrays(shared: &Shared, items: &[Item], kept: &[usize]) -> Vec<NamedArray> {
    let cfg = &shared.config;
    let spec = cfg.sample.clip;
    let (n_blocks, sl) = (spec.num_blocks, spec.block_len);
    let per_item = n_blocks * sl;
    let b = kept.len();
    let kept_items: Vec<&Item> = kept.iter().map(|&i| &items[i]).collect();
    let mut traj_index = Vec::with_capacity(b);
    let mut frames = Vec::with_capacity(b * per_item);
    let mut times = Vec::with_capacity(b * per_item);
    let mut poses = Vec::with_capacity(b * per_item * 7);
    let mut intrinsics = Vec::with_capacity(b * 4);
    let mut flipped = Vec::with_capacity(b);
    for item in &kept_items {
        let tp = item.clip.traj as usize;
        let traj = &shared.dataset.trajectories[shared.trajectories[tp]];
        let al = &shared.aligned[tp];
        traj_index.push(shared.trajectories[tp] as i64);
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
    let mask = kept_items
        .iter()
        .flat_map(|x| {
            kept_items
                .iter()
                .map(move |y| same_moment(x.clip, y.clip, span))
        })
        .collect();
    vec![
        named("traj_index", vec![b], ArrayData::I64(traj_index)),
        named("frames", vec![b, n_blocks, sl], ArrayData::I64(frames)),
        named("timestamps", vec![b, n_blocks, sl], ArrayData::F64(times)),
        named("poses", vec![b, n_blocks, sl, 7], ArrayData::F64(poses)),
        named("intrinsics", vec![b, 4], ArrayData::F64(intrinsics)),
        named("flipped", vec![b], ArrayData::Bool(flipped)),
        named("same_moment", vec![b, b], ArrayData::Bool(mask)),
    ]
}

/// `neg_frames` `[B, K, N, SL]`: the anchor frames of the kept clips' hard negatives.
fn negative_frames(shared: &Shared, items: &[Item], b_in: usize, kept: &[usize]) -> NamedArray {
    let spec = shared.config.sample.clip;
    let (n_blocks, sl) = (spec.num_blocks, spec.block_len);
    let per_item = n_blocks * sl;
    let k_neg = shared.config.sample.hard_negatives;
    let mut neg_frames = Vec::with_capacity(kept.len() * k_neg * per_item);
    for &slot in kept {
        for k in 0..k_neg {
            let item = &items[b_in + slot * k_neg + k];
            for j in 0..per_item {
                neg_frames.push(spec.frame(item.clip.start as usize, j / sl, j % sl) as i64);
            }
        }
    }
    named(
        "neg_frames",
        vec![kept.len(), k_neg, n_blocks, sl],
        ArrayData::I64(neg_frames),
    )
}
