//! Sizing a loader's memory before it starts: the bytes of each batch array, and the allocator
//! warmed with the largest of them.

use super::{LoaderConfig, OutStream};

/// Bytes of each stream's array `[B, copies, N, C, SL, H, W]`, in the order of `streams`.
pub(super) fn stream_array_bytes<'a>(
    config: &LoaderConfig,
    streams: &'a [OutStream],
    copies: usize,
) -> impl Iterator<Item = usize> + 'a {
    let s = &config.sample;
    let (h, w) = config.transform.size;
    let per_channel = [
        s.batch_size,
        copies,
        s.clip.num_blocks,
        s.clip.block_len,
        h,
        w,
    ]
    .iter()
    .fold(1usize, |acc, &d| acc.saturating_mul(d));
    streams.iter().map(move |st| {
        per_channel.saturating_mul(st.kind.channels() * if st.kind.is_float() { 4 } else { 1 })
    })
}

/// Bytes of a batch's stream arrays, negatives included.
pub(super) fn stream_batch_bytes(config: &LoaderConfig, streams: &[OutStream]) -> usize {
    stream_array_bytes(config, streams, 1 + config.sample.hard_negatives)
        .fold(0usize, usize::saturating_add)
}

/// Bytes of the largest stream array of a batch: `[B, N, C, SL, H, W]`, or its negatives'
/// `[B, K, N, C, SL, H, W]` when K > 1.
pub(super) fn largest_array_bytes(config: &LoaderConfig, streams: &[OutStream]) -> usize {
    stream_array_bytes(config, streams, config.sample.hard_negatives.max(1))
        .max()
        .unwrap_or(0)
}

/// Largest block glibc's dynamic mmap threshold follows (`DEFAULT_MMAP_THRESHOLD_MAX` on 64-bit).
pub(super) const MMAP_THRESHOLD_MAX: usize = 32 << 20;

/// Allocates and frees one block of `bytes` (at most 32 MiB) before the first batch.
///
/// glibc serves a block above its mmap threshold (128 KiB when a process starts) with a fresh
/// mapping, and raises the threshold to the size of the first such block freed. Until a batch's
/// arrays are freed, the workers' per-frame buffers of 128 KiB and more (a frame's resized RGB
/// before rounding, its flow) are mapped and unmapped frame after frame, and the heap is trimmed
/// under them: the first batch of a process took 0.14-0.17 s where a later loader's takes 0.10 s
/// (`benches/first_batch.py`, benches/RESULTS.md). Freeing one block of a batch array's size here
/// moves the threshold where freed batches would have left it; since batch arrays go back to the
/// loader's pool (`recycle.rs`), not to glibc, nothing else moves it. Other allocators ignore this.
pub(super) fn warm_allocator(bytes: usize) {
    let bytes = bytes.min(MMAP_THRESHOLD_MAX);
    if bytes < 1 << 17 {
        return; // under glibc's starting threshold: nothing to move
    }
    let mut block: Vec<u8> = Vec::with_capacity(bytes);
    block.push(1); // one page touched, and the allocation not optimised away
    drop(std::hint::black_box(block));
}
