//! Clips, negatives, epochs, seeded shuffling, rank sharding and the resumable cursor.
//!
//! A clip is `num_blocks` blocks of `block_len` frames, `frame_stride` anchor frames apart
//! (frame `(n * block_len + k) * frame_stride` after its start, as in DPC). Candidate starts are
//! every `start_step` frames of each trajectory. An epoch is a pure function of
//! `(seed, epoch, rank, world_size)`: the same numbers give the same batches whatever the
//! thread count.

use std::collections::VecDeque;

use crate::align::AlignedTrajectory;
use crate::error::{LoaderError, Result};
use crate::rng::{key, Rng};

/// The shape of a clip in anchor frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClipSpec {
    pub num_blocks: usize,
    pub block_len: usize,
    pub frame_stride: usize,
    /// Frames between candidate starts; 0 means one clip span (non-overlapping tiling).
    pub start_step: usize,
}

impl Default for ClipSpec {
    /// Four time steps of one frame, consecutive anchor frames, clips tiled without overlap.
    fn default() -> Self {
        ClipSpec {
            num_blocks: 4,
            block_len: 1,
            frame_stride: 1,
            start_step: 0,
        }
    }
}

impl ClipSpec {
    pub fn frames_per_clip(&self) -> usize {
        self.num_blocks * self.block_len
    }

    /// Anchor frames from the first to the last frame of a clip, inclusive.
    pub fn span(&self) -> usize {
        (self.frames_per_clip() - 1) * self.frame_stride + 1
    }

    /// The anchor frame of block `n`, frame `k` of a clip starting at `start`.
    pub fn frame(&self, start: usize, n: usize, k: usize) -> usize {
        start + (n * self.block_len + k) * self.frame_stride
    }

    fn step(&self) -> usize {
        if self.start_step == 0 {
            self.span()
        } else {
            self.start_step
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.num_blocks == 0 || self.block_len == 0 || self.frame_stride == 0 {
            return Err(LoaderError::config(
                "num_blocks, block_len and frame_stride must be at least 1",
            ));
        }
        // Frame numbers are u32: a clip must span fewer frames than that.
        let span = self
            .num_blocks
            .checked_mul(self.block_len)
            .and_then(|f| f.checked_mul(self.frame_stride))
            .and_then(|f| f.checked_add(self.start_step));
        if span.is_none_or(|f| f > u32::MAX as usize) {
            return Err(LoaderError::config(format!(
                "num_blocks x block_len x frame_stride (+ start_step) must be below {} frames",
                u32::MAX
            )));
        }
        Ok(())
    }
}

/// A clip: a trajectory (index into the loader's trajectories) and its first anchor frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ClipRef {
    pub traj: u32,
    pub start: u32,
}

/// Whether two clips share a moment: same trajectory and overlapping frame ranges.
pub fn same_moment(a: ClipRef, b: ClipRef, span: usize) -> bool {
    a.traj == b.traj && (a.start as i64 - b.start as i64).unsigned_abs() < span as u64
}

/// Sampling settings of a loader.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleConfig {
    pub clip: ClipSpec,
    pub batch_size: usize,
    pub shuffle: bool,
    pub seed: u64,
    pub rank: usize,
    pub world_size: usize,
    pub drop_last: bool,
    /// Let clips that share a moment into one batch (the mask still marks them).
    pub allow_overlap: bool,
    /// Hard negatives per clip: clips of the same trajectory far enough away.
    pub hard_negatives: usize,
    /// Frames that must separate a hard negative from its clip (beyond not overlapping).
    pub min_gap: usize,
}

impl Default for SampleConfig {
    /// Batches of 8 shuffled clips, one process, a last smaller batch dropped, no overlap in a
    /// batch, no hard negatives.
    fn default() -> Self {
        SampleConfig {
            clip: ClipSpec::default(),
            batch_size: 8,
            shuffle: true,
            seed: 0,
            rank: 0,
            world_size: 1,
            drop_last: true,
            allow_overlap: false,
            hard_negatives: 0,
            min_gap: 0,
        }
    }
}

impl SampleConfig {
    pub fn validate(&self) -> Result<()> {
        self.clip.validate()?;
        if self.batch_size == 0 {
            return Err(LoaderError::config("batch_size must be at least 1"));
        }
        if self.world_size == 0 || self.rank >= self.world_size {
            return Err(LoaderError::config(format!(
                "rank {} is not below world_size {}",
                self.rank, self.world_size
            )));
        }
        Ok(())
    }

    /// Least start distance of a hard negative from its clip.
    fn negative_distance(&self) -> usize {
        self.clip.span() + self.min_gap
    }
}

/// The clips an epoch draws from, with what was skipped on the way.
#[derive(Debug, Clone, Default)]
pub struct Candidates {
    pub clips: Vec<ClipRef>,
    /// Per trajectory, every valid start (step 1), sorted: the pool of hard negatives.
    pub valid_starts: Vec<Vec<u32>>,
    /// Candidate clips skipped because a stream had no sample for one of their frames.
    pub skipped_unaligned: usize,
    /// Candidate clips skipped because no hard negative is far enough away in their trajectory.
    pub skipped_no_negative: usize,
}

/// Enumerates candidate clips of aligned trajectories (index = position in `aligned`).
pub fn candidates(aligned: &[AlignedTrajectory], cfg: &SampleConfig) -> Candidates {
    let spec = cfg.clip;
    let span = spec.span();
    let mut out = Candidates::default();
    for (ti, al) in aligned.iter().enumerate() {
        let n = al.frame_ok.len();
        let valid = |s: usize| {
            (0..spec.num_blocks)
                .all(|b| (0..spec.block_len).all(|k| al.frame_ok[spec.frame(s, b, k)]))
        };
        let all_valid: Vec<u32> = if cfg.hard_negatives > 0 && n >= span {
            (0..=n - span)
                .filter(|&s| valid(s))
                .map(|s| s as u32)
                .collect()
        } else {
            Vec::new()
        };
        if n >= span {
            for s in (0..=n - span).step_by(spec.step()) {
                if !valid(s) {
                    out.skipped_unaligned += 1;
                    continue;
                }
                // Each clip needs as many distinct hard negatives as asked for.
                if cfg.hard_negatives > 0
                    && eligible_negatives(&all_valid, s as u32, cfg.negative_distance())
                        < cfg.hard_negatives
                {
                    out.skipped_no_negative += 1;
                    continue;
                }
                out.clips.push(ClipRef {
                    traj: ti as u32,
                    start: s as u32,
                });
            }
        }
        out.valid_starts.push(all_valid);
    }
    out
}

/// The ranges of `starts` (sorted) at least `distance` away from `s`: (left end, right start).
fn negative_ranges(starts: &[u32], s: u32, distance: usize) -> (usize, usize) {
    let lo = starts.partition_point(|&t| (t as usize) + distance <= s as usize);
    let hi = starts.partition_point(|&t| (t as usize) < s as usize + distance);
    (lo, hi)
}

fn eligible_negatives(starts: &[u32], s: u32, distance: usize) -> usize {
    let (lo, hi) = negative_ranges(starts, s, distance);
    lo + (starts.len() - hi)
}

/// A clip of an epoch, with the key of its augmentation stream and its hard negatives.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedClip {
    pub clip: ClipRef,
    pub key: u64,
    pub negatives: Vec<ClipRef>,
}

/// The batches of one epoch on one rank, in delivery order.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochPlan {
    pub batches: Vec<Vec<PlannedClip>>,
}

/// Batches per epoch on each rank.
pub fn batches_per_epoch(num_clips: usize, cfg: &SampleConfig) -> usize {
    let per_rank = num_clips / cfg.world_size;
    if cfg.drop_last {
        per_rank / cfg.batch_size
    } else {
        per_rank.div_ceil(cfg.batch_size)
    }
}

/// Plans epoch `epoch` for `cfg.rank`.
///
/// Every rank shuffles the same permutation, drops the tail that does not divide by
/// `world_size` (so every rank gets the same number of batches) and takes every
/// `world_size`-th clip from its rank on: shards are disjoint. Unless `allow_overlap`, a clip
/// that shares a moment with one already in the batch waits for a later batch; only when no
/// other clip is left does it join (and the mask marks the pair).
pub fn plan_epoch(c: &Candidates, cfg: &SampleConfig, epoch: u64) -> EpochPlan {
    let m = c.clips.len();
    let mut order: Vec<u32> = (0..m as u32).collect();
    if cfg.shuffle {
        let mut rng = Rng::new(key(&[cfg.seed, epoch, 0x5348_5546]));
        for i in (1..m).rev() {
            order.swap(i, rng.below(i + 1));
        }
    }
    let per_rank = m / cfg.world_size;
    let mine: Vec<u32> = (0..per_rank)
        .map(|i| order[i * cfg.world_size + cfg.rank])
        .collect();
    let nb = batches_per_epoch(m, cfg);
    let span = cfg.clip.span();
    let mut pending: VecDeque<u32> = VecDeque::new();
    let mut next = 0usize;
    let mut batches = Vec::with_capacity(nb);
    let mut used = 0usize;
    for _ in 0..nb {
        let size = cfg.batch_size.min(per_rank - used);
        let mut batch: Vec<u32> = Vec::with_capacity(size);
        let fits = |batch: &[u32], i: u32| {
            cfg.allow_overlap
                || batch
                    .iter()
                    .all(|&j| !same_moment(c.clips[i as usize], c.clips[j as usize], span))
        };
        let mut p = 0;
        while p < pending.len() && batch.len() < size {
            if fits(&batch, pending[p]) {
                if let Some(i) = pending.remove(p) {
                    batch.push(i);
                }
            } else {
                p += 1;
            }
        }
        while batch.len() < size && next < mine.len() {
            let i = mine[next];
            next += 1;
            if fits(&batch, i) {
                batch.push(i);
            } else {
                pending.push_back(i);
            }
        }
        while batch.len() < size {
            match pending.pop_front() {
                Some(i) => batch.push(i),
                None => break,
            }
        }
        used += batch.len();
        batches.push(
            batch
                .into_iter()
                .map(|i| plan_clip(c, cfg, epoch, i))
                .collect(),
        );
    }
    EpochPlan { batches }
}

fn plan_clip(c: &Candidates, cfg: &SampleConfig, epoch: u64, index: u32) -> PlannedClip {
    let clip = c.clips[index as usize];
    let clip_key = key(&[cfg.seed, epoch, index as u64]);
    let mut negatives = Vec::with_capacity(cfg.hard_negatives);
    if cfg.hard_negatives > 0 {
        let starts = &c.valid_starts[clip.traj as usize];
        let (lo, hi) = negative_ranges(starts, clip.start, cfg.negative_distance());
        let count = lo + (starts.len() - hi);
        let mut rng = Rng::new(key(&[clip_key, 0x004E_4547]));
        // `candidates` kept only clips with at least `hard_negatives` eligible starts: draw that
        // many distinct ones (Floyd's sampling, no repeats).
        let k = cfg.hard_negatives.min(count);
        let mut picked: Vec<usize> = Vec::with_capacity(k);
        for j in count - k..count {
            let t = rng.below(j + 1);
            picked.push(if picked.contains(&t) { j } else { t });
        }
        for r in picked {
            let idx = if r < lo { r } else { hi + (r - lo) };
            if let Some(&start) = starts.get(idx) {
                negatives.push(ClipRef {
                    traj: clip.traj,
                    start,
                });
            }
        }
    }
    PlannedClip {
        clip,
        key: clip_key,
        negatives,
    }
}

/// Where a loader is: a checkpoint stores it, a restart restores it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Cursor {
    pub epoch: u64,
    /// Batches of `epoch` already delivered.
    pub batch: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;
    use std::sync::Arc;

    fn aligned(frames: usize, bad: &[usize]) -> AlignedTrajectory {
        AlignedTrajectory {
            times: Arc::from((0..frames).map(|i| i as f64).collect::<Vec<_>>()),
            matches: Vec::new(),
            frame_ok: (0..frames).map(|f| !bad.contains(&f)).collect(),
            pose_tolerance: 0.5,
        }
    }

    fn config(batch: usize) -> SampleConfig {
        SampleConfig {
            batch_size: batch,
            seed: 7,
            ..Default::default()
        }
    }

    #[test]
    fn clip_frames_follow_blocks_and_stride() {
        let spec = ClipSpec {
            num_blocks: 3,
            block_len: 2,
            frame_stride: 2,
            start_step: 0,
        };
        assert_eq!(spec.span(), 11);
        let frames: Vec<_> = (0..3)
            .flat_map(|n| (0..2).map(move |k| spec.frame(5, n, k)))
            .collect();
        assert_eq!(frames, [5, 7, 9, 11, 13, 15]);
    }

    #[test]
    fn unaligned_clips_are_skipped_and_counted() {
        let c = candidates(&[aligned(16, &[5])], &config(2));
        // Tiles 0..4, 4..8 (holds frame 5), 8..12, 12..16.
        assert_eq!(
            c.clips.iter().map(|c| c.start).collect::<Vec<_>>(),
            [0, 8, 12]
        );
        assert_eq!(c.skipped_unaligned, 1);
    }

    #[test]
    fn same_seed_same_plan_other_epoch_other_order() {
        let c = candidates(&[aligned(400, &[]), aligned(300, &[])], &config(4));
        let cfg = config(4);
        assert_eq!(plan_epoch(&c, &cfg, 3), plan_epoch(&c, &cfg, 3));
        assert_ne!(plan_epoch(&c, &cfg, 3), plan_epoch(&c, &cfg, 4));
    }

    #[test]
    fn shards_are_disjoint_cover_and_have_equal_lengths() {
        let c = candidates(&[aligned(403, &[]), aligned(197, &[])], &config(3));
        let mut seen = HashSet::new();
        let mut lengths = Vec::new();
        for rank in 0..3 {
            let cfg = SampleConfig {
                rank,
                world_size: 3,
                ..config(3)
            };
            let plan = plan_epoch(&c, &cfg, 0);
            lengths.push(plan.batches.len());
            for clip in plan.batches.iter().flatten() {
                assert!(seen.insert(clip.clip), "clip on two ranks");
            }
        }
        assert!(lengths.iter().all(|&l| l == lengths[0] && l > 0));
        // Everything but the tail that does not divide among ranks and batches is covered.
        assert!(c.clips.len() - seen.len() < 3 * 3);
    }

    #[test]
    fn overlapping_clips_never_share_a_batch_unless_asked() {
        let mut cfg = config(8);
        cfg.clip.start_step = 1;
        let c = candidates(&[aligned(40, &[]), aligned(40, &[])], &cfg);
        let span = cfg.clip.span();
        let plan = plan_epoch(&c, &cfg, 0);
        let mut conflicts = 0;
        for batch in &plan.batches[..plan.batches.len() - 2] {
            for (i, a) in batch.iter().enumerate() {
                for b in &batch[i + 1..] {
                    conflicts += same_moment(a.clip, b.clip, span) as usize;
                }
            }
        }
        assert_eq!(conflicts, 0);
        cfg.allow_overlap = true;
        let plan = plan_epoch(&c, &cfg, 0);
        let any = plan.batches.iter().any(|b| {
            b.iter()
                .enumerate()
                .any(|(i, x)| b[i + 1..].iter().any(|y| same_moment(x.clip, y.clip, span)))
        });
        assert!(any);
    }

    #[test]
    fn hard_negatives_are_far_from_their_clip() {
        let mut cfg = config(2);
        cfg.hard_negatives = 3;
        cfg.min_gap = 12;
        let c = candidates(&[aligned(30, &[])], &cfg);
        // The clip starting at 12 has no start 16 frames away in 30 frames: skipped.
        assert!(c.skipped_no_negative > 0);
        for clip in plan_epoch(&c, &cfg, 0).batches.iter().flatten() {
            assert_eq!(clip.negatives.len(), 3);
            for n in &clip.negatives {
                assert!((n.start as i64 - clip.clip.start as i64).abs() >= 16);
                assert_eq!(n.traj, clip.clip.traj);
            }
        }
    }
}
