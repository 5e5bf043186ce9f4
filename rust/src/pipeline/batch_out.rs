//! The arrays of a batch while its frame tasks write into them: each task copies the planes of
//! its own clip frame straight into every stream's array, so that no thread gathers them
//! afterwards.
//!
//! The coordinator used to collect every decoded frame of a batch and then copy them into the
//! arrays itself: ~2 MB per clip, out of memory that had gone cold since the worker wrote it,
//! on one thread (two with a helper). A worker copies its frame while the frame is still in its
//! cache, and the copies of a batch run on as many threads as there are workers.

use std::mem::MaybeUninit;
use std::sync::Arc;

use super::recycle::{BufferPool, Recycled, Reusable};
use super::stream_copy;
use super::ArrayData;
use crate::error::Result;
use crate::transform::{PlanarFrame, Planes};

/// Where the planes of clip frame `(slot, j)` go in a `[count, N, C, SL, H, W]` array.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    /// Clip slots.
    pub count: usize,
    pub num_blocks: usize,
    pub block_len: usize,
    pub channels: usize,
    /// Values per plane (`H * W`).
    pub plane: usize,
}

impl Layout {
    /// Values per clip slot.
    pub fn per_slot(&self) -> usize {
        self.num_blocks * self.channels * self.block_len * self.plane
    }

    /// Offset of (clip `slot`, frame `j = n * SL + k`, channel `ch`) in the array.
    pub fn offset(&self, slot: usize, j: usize, ch: usize) -> usize {
        let (n, k) = (j / self.block_len, j % self.block_len);
        (((slot * self.num_blocks + n) * self.channels + ch) * self.block_len + k) * self.plane
    }
}

/// A buffer that several threads write at once, each into its own ranges, and that becomes a
/// `Vec` once they are done.
struct SharedBuf<T> {
    /// Owns the memory (at least `capacity` values); its length stays 0 until `into_kept`.
    buf: Vec<T>,
    /// `buf`'s memory, taken once so that writers need no reference to `buf`.
    ptr: *mut T,
    capacity: usize,
}

// SAFETY: `SharedBuf` owns its memory like a `Vec<T>`; shared access only writes, through
// `write_plane`, whose callers guarantee that no two threads write one value and that nothing
// reads before `into_kept`, which takes the buffer by value.
unsafe impl<T: Send> Send for SharedBuf<T> {}
unsafe impl<T: Send> Sync for SharedBuf<T> {}

impl<T: Reusable + Default> SharedBuf<T> {
    /// `capacity` values, in a buffer from `pool`.
    fn new(pool: &BufferPool, capacity: usize) -> Result<SharedBuf<T>> {
        let mut buf = pool.take(capacity)?;
        let ptr = buf.as_mut_ptr();
        Ok(SharedBuf { buf, ptr, capacity })
    }

    /// Writes `src` (or zeros, where `None`) at `[at, at + len)`.
    ///
    /// # Safety
    /// No other thread writes any of those values at the same time.
    unsafe fn write_plane(&self, at: usize, len: usize, src: Option<&[T]>) {
        assert!(
            at + len <= self.capacity,
            "a plane past the end of its array"
        );
        // SAFETY: in bounds (above) and, by the caller's promise, written by this thread alone.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(self.ptr.add(at).cast::<MaybeUninit<T>>(), len)
        };
        match src {
            Some(src) => stream_copy::copy(dst, src),
            None => dst.fill(MaybeUninit::new(T::default())),
        }
    }

    /// The buffer of blocks `kept` (of `block` values each), moved to the front in that order.
    ///
    /// # Safety
    /// Every value of the kept blocks was written, and no writer is left.
    unsafe fn into_kept(self, block: usize, kept: &[usize], pool: &Arc<BufferPool>) -> Recycled<T> {
        let mut buf = self.buf;
        for (to, &from) in kept.iter().enumerate() {
            assert!(
                to <= from && (from + 1) * block <= self.capacity,
                "kept blocks out of order"
            );
            if to != from {
                // SAFETY: both ranges lie in the buffer (above); `copy` allows them to overlap.
                unsafe {
                    std::ptr::copy(self.ptr.add(from * block), self.ptr.add(to * block), block)
                };
            }
        }
        // SAFETY: the first `kept.len()` blocks now hold the kept ones, all written.
        unsafe { buf.set_len(kept.len() * block) };
        Recycled::new(buf, pool)
    }
}

/// One stream's array, of its element type.
enum StreamBuf {
    U8(SharedBuf<u8>),
    F32(SharedBuf<f32>),
}

impl StreamBuf {
    fn new(pool: &BufferPool, float: bool, capacity: usize) -> Result<StreamBuf> {
        Ok(if float {
            StreamBuf::F32(SharedBuf::new(pool, capacity)?)
        } else {
            StreamBuf::U8(SharedBuf::new(pool, capacity)?)
        })
    }

    /// Copies the planes of `frame` for clip frame `(slot, j)`; zeros where the frame's values
    /// are not of the array's type.
    ///
    /// # Safety
    /// No other thread writes clip frame `(slot, j)` of this array at the same time.
    unsafe fn write_frame(&self, layout: &Layout, slot: usize, j: usize, frame: &PlanarFrame) {
        let plane = layout.plane;
        for ch in 0..layout.channels {
            let at = layout.offset(slot, j, ch);
            let range = ch * plane..(ch + 1) * plane;
            // SAFETY: passed on from the caller.
            match (self, &frame.data) {
                (StreamBuf::U8(b), Planes::U8(v)) => unsafe {
                    b.write_plane(at, plane, Some(&v[range]))
                },
                (StreamBuf::F32(b), Planes::F32(v)) => unsafe {
                    b.write_plane(at, plane, Some(&v[range]))
                },
                (StreamBuf::U8(b), _) => unsafe { b.write_plane(at, plane, None) },
                (StreamBuf::F32(b), _) => unsafe { b.write_plane(at, plane, None) },
            }
        }
    }

    /// # Safety
    /// As [`SharedBuf::into_kept`].
    unsafe fn into_kept(self, block: usize, kept: &[usize], pool: &Arc<BufferPool>) -> ArrayData {
        match self {
            StreamBuf::U8(b) => ArrayData::U8(unsafe { b.into_kept(block, kept, pool) }),
            StreamBuf::F32(b) => ArrayData::F32(unsafe { b.into_kept(block, kept, pool) }),
        }
    }
}

/// Every stream's positives `[B, N, C, SL, H, W]` and hard negatives `[B * K, N, C, SL, H, W]`
/// (`B * K` slots in the order of the batch's items: clip b's k-th at `b * K + k`).
pub(super) struct BatchOut {
    streams: Vec<(Layout, StreamBuf, Layout, StreamBuf)>,
    positives: usize,
    negatives_per_clip: usize,
    /// Where the buffers came from, and go back to once the consumer drops the arrays.
    pool: Arc<BufferPool>,
}

impl BatchOut {
    /// Unwritten arrays for `positives` clips with `negatives_per_clip` hard negatives each;
    /// `streams` gives each stream's channels and whether its values are floats; the buffers
    /// come from `pool`.
    ///
    /// # Errors
    /// `Config` naming the size when an array cannot be allocated.
    pub fn new(
        pool: &Arc<BufferPool>,
        streams: impl IntoIterator<Item = (usize, bool)>,
        positives: usize,
        negatives_per_clip: usize,
        (num_blocks, block_len): (usize, usize),
        plane: usize,
    ) -> Result<BatchOut> {
        let streams = streams
            .into_iter()
            .map(|(channels, float)| {
                let layout = |count| Layout {
                    count,
                    num_blocks,
                    block_len,
                    channels,
                    plane,
                };
                let (pos, neg) = (layout(positives), layout(positives * negatives_per_clip));
                let pos_buf = StreamBuf::new(pool, float, pos.count * pos.per_slot())?;
                let neg_buf = StreamBuf::new(pool, float, neg.count * neg.per_slot())?;
                Ok((pos, pos_buf, neg, neg_buf))
            })
            .collect::<Result<_>>()?;
        Ok(BatchOut {
            streams,
            positives,
            negatives_per_clip,
            pool: pool.clone(),
        })
    }

    /// Writes the frames (one per stream) of frame `j` of item `item`: a positive below
    /// `positives`, else hard negative `item - positives`. Its streaming stores are fenced.
    ///
    /// # Safety
    /// No other thread writes frame `j` of `item` at the same time.
    pub unsafe fn write(&self, item: usize, j: usize, frames: &[std::sync::Arc<PlanarFrame>]) {
        for ((pos, pos_buf, neg, neg_buf), frame) in self.streams.iter().zip(frames) {
            // SAFETY: passed on from the caller.
            unsafe {
                if item < self.positives {
                    pos_buf.write_frame(pos, item, j, frame);
                } else {
                    neg_buf.write_frame(neg, item - self.positives, j, frame);
                }
            }
        }
        stream_copy::fence();
    }

    /// Per stream, the arrays of the `kept` positives (in batch order) and of their negatives
    /// (empty without negatives).
    ///
    /// # Safety
    /// Every frame of every kept positive and of its negatives was written, and no writer is
    /// left.
    pub unsafe fn into_kept(self, kept: &[usize]) -> Vec<(ArrayData, ArrayData)> {
        let (k, pool) = (self.negatives_per_clip, &self.pool);
        self.streams
            .into_iter()
            .map(|(pos, pos_buf, neg, neg_buf)| {
                // SAFETY: passed on from the caller; a kept clip's negatives are the block of
                // `k` slots at `b * k`.
                unsafe {
                    (
                        pos_buf.into_kept(pos.per_slot(), kept, pool),
                        neg_buf.into_kept(k * neg.per_slot(), kept, pool),
                    )
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A frame of `c` planes of `plane` values, every value naming its (id, channel, index).
    fn frame(id: usize, c: usize, plane: usize) -> Arc<PlanarFrame> {
        let values = (0..c * plane).map(|i| (id * 100_000 + i) as f32).collect();
        Arc::new(PlanarFrame {
            channels: c,
            height: 1,
            width: plane,
            data: Planes::F32(values),
        })
    }

    #[test]
    fn frames_written_from_several_threads_land_in_place_and_dropped_clips_close_up() {
        // 4 clips x 1 negative each, N = 2 blocks of SL = 3, one 2-channel float stream and a
        // 1-channel byte stream whose frames are floats (zeros), planes of 5 values.
        let (b, k, n, sl, plane) = (4, 1, 2, 3, 5);
        let pool = BufferPool::new(1 << 20);
        let out = BatchOut::new(&pool, [(2, true), (1, false)], b, k, (n, sl), plane).unwrap();
        let items = b * (1 + k);
        let frames: Vec<Vec<Arc<PlanarFrame>>> = (0..items * n * sl)
            .map(|t| vec![frame(t, 2, plane), frame(t, 1, plane)])
            .collect();
        std::thread::scope(|s| {
            for half in 0..2 {
                let (out, frames) = (&out, &frames);
                s.spawn(move || {
                    for t in (half..items * n * sl).step_by(2) {
                        // SAFETY: each task (t) is written once, by one of the two threads.
                        unsafe { out.write(t / (n * sl), t % (n * sl), &frames[t]) };
                    }
                });
            }
        });
        // Clip 1 (and its negative, item 5) dropped.
        let kept = [0, 2, 3];
        // SAFETY: every frame was written, the threads have ended.
        let arrays = unsafe { out.into_kept(&kept) };
        let layout = Layout {
            count: kept.len(),
            num_blocks: n,
            block_len: sl,
            channels: 2,
            plane,
        };
        let (ArrayData::F32(pos), ArrayData::F32(neg)) = &arrays[0] else {
            panic!("stream 0 is not float");
        };
        assert_eq!(
            (pos.len(), neg.len()),
            (3 * layout.per_slot(), 3 * layout.per_slot())
        );
        for (slot, &clip) in kept.iter().enumerate() {
            for j in 0..n * sl {
                for ch in 0..2 {
                    for (array, item) in [(pos, clip), (neg, b + clip)] {
                        let at = layout.offset(slot, j, ch);
                        let want = ((item * n * sl + j) * 100_000 + ch * plane) as f32;
                        assert_eq!(array[at], want, "item {item} frame {j} channel {ch}");
                        assert_eq!(array[at + plane - 1], want + (plane - 1) as f32);
                    }
                }
            }
        }
        let (ArrayData::U8(pos), ArrayData::U8(_)) = &arrays[1] else {
            panic!("stream 1 is not bytes");
        };
        assert!(pos.len() == 3 * n * sl * plane && pos.iter().all(|&v| v == 0));
    }

    #[test]
    fn a_batch_without_negatives_has_empty_negative_arrays() {
        let out = BatchOut::new(&BufferPool::new(0), [(1, true)], 2, 0, (1, 1), 4).unwrap();
        for item in 0..2 {
            // SAFETY: one thread, each frame once.
            unsafe { out.write(item, 0, &[frame(item, 1, 4)]) };
        }
        // SAFETY: all written.
        let arrays = unsafe { out.into_kept(&[0, 1]) };
        assert!(
            matches!(&arrays[0], (ArrayData::F32(p), ArrayData::F32(n)) if p.len() == 8 && n.is_empty())
        );
    }
}
