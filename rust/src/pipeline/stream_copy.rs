//! Copies into a batch array with non-temporal (streaming) stores where the CPU has them.
//!
//! A batch is megabytes that the loader writes once and does not read again; by the time a
//! training step reads it, later batches have been written, so it is no longer in the cache.
//! Ordinary stores first read every destination cache line from memory (to own it) and then
//! write it back; streaming stores write whole lines without that read. In epochs served from the
//! decoded-frame cache, where copying is all the loader does, that read is one of every three
//! transfers; measured, such epochs ran 17 % faster (`benches/cache_epochs.py`, RESULTS.md).

use std::mem::MaybeUninit;

/// Copies `src` into `dst` (same length); call [`fence`] before the array is handed on.
pub(super) fn copy<T: Copy>(dst: &mut [MaybeUninit<T>], src: &[T]) {
    assert_eq!(dst.len(), src.len(), "copy: lengths differ");
    let bytes = std::mem::size_of_val(src);
    // SAFETY: `dst` and `src` are distinct slices (one is borrowed mutably) of `bytes` bytes
    // each, and `T: Copy` values may be copied bytewise.
    unsafe {
        copy_bytes(
            dst.as_mut_ptr().cast::<u8>(),
            src.as_ptr().cast::<u8>(),
            bytes,
        )
    }
}

/// Orders the streaming stores of this thread before whatever it does next (such as handing
/// the array to another thread); they are weakly ordered otherwise.
pub(super) fn fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of x86_64.
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// # Safety
/// `dst` and `src` are valid for `n` bytes and do not overlap.
#[cfg(target_arch = "x86_64")]
unsafe fn copy_bytes(dst: *mut u8, src: *const u8, n: usize) {
    use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_stream_si128};
    const LINE: usize = 16;
    // The head up to the first 16-byte aligned destination byte, and the tail, by ordinary
    // copies; the aligned middle by streaming stores.
    let head = dst.align_offset(LINE).min(n);
    let body = (n - head) / LINE * LINE;
    unsafe {
        std::ptr::copy_nonoverlapping(src, dst, head);
        let (mut d, mut s) = (dst.add(head), src.add(head));
        let end = d.add(body);
        while d < end {
            _mm_stream_si128(d.cast::<__m128i>(), _mm_loadu_si128(s.cast::<__m128i>()));
            d = d.add(LINE);
            s = s.add(LINE);
        }
        std::ptr::copy_nonoverlapping(s, d, n - head - body);
    }
}

/// # Safety
/// `dst` and `src` are valid for `n` bytes and do not overlap.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn copy_bytes(dst: *mut u8, src: *const u8, n: usize) {
    unsafe { std::ptr::copy_nonoverlapping(src, dst, n) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_length_and_offset_is_copied_exactly() {
        let src: Vec<u8> = (0..300u32).map(|i| (i * 7 + 3) as u8).collect();
        for offset in 0..17 {
            for len in [0, 1, 15, 16, 17, 31, 32, 33, 100, 255, 283] {
                let mut buf = vec![MaybeUninit::new(0xAAu8); 320];
                copy(&mut buf[offset..offset + len], &src[..len]);
                fence();
                let got: Vec<u8> = buf.iter().map(|b| unsafe { b.assume_init() }).collect();
                assert_eq!(
                    &got[offset..offset + len],
                    &src[..len],
                    "offset {offset} len {len}"
                );
                assert!(
                    got[..offset].iter().all(|&b| b == 0xAA),
                    "before, offset {offset}"
                );
                assert!(
                    got[offset + len..].iter().all(|&b| b == 0xAA),
                    "after, len {len}"
                );
            }
        }
        let floats: Vec<f32> = (0..1000).map(|i| i as f32 * 0.5).collect();
        let mut out = vec![MaybeUninit::new(0f32); 1000];
        copy(&mut out, &floats);
        fence();
        assert!(out
            .iter()
            .zip(&floats)
            .all(|(o, f)| unsafe { o.assume_init() } == *f));
    }
}
