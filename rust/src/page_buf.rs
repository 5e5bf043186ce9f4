//! A growable byte buffer whose bytes start on a page boundary, for reading files.
//!
//! Why: the kernel copies a file out of the page cache with `rep movsb`, and on this project's
//! AMD EPYC machines that copy runs about six times slower (1.6 against 0.27 ms for a 2.4 MB
//! flow `.npy`) when the destination sits 8 to 24 bytes past a page boundary relative to the
//! source (a load stalls on the store just before it that shares its low address bits, "4K
//! aliasing"). The page cache is page-aligned, and glibc hands out every allocation that it
//! maps (those above its mmap threshold, 128 KiB until the process frees a larger block)
//! 16 bytes past a page boundary: exactly the slow case. Bytes that start on a page keep file offset and buffer offset
//! congruent, so the copy runs at the aligned speed whatever the allocator does.
//! (`python benches/read_alignment.py` measures the effect on a machine.)
//!
//! How: a `Vec<u8>` with a page of slack, whose first `start` bytes are padding up to the
//! first page boundary. Reads append through `Read::read_to_end`, which fills spare capacity
//! without zeroing it first.

use std::io::Read;

const PAGE: usize = 4096;

/// Bytes `start..` of `bytes`; `bytes[start..]` begins on a page unless the vector had to grow
/// during a read (then it is only slower, never wrong).
#[derive(Debug, Default)]
pub struct PageBuf {
    bytes: Vec<u8>,
    start: usize,
}

impl PageBuf {
    /// The bytes held.
    pub fn as_slice(&self) -> &[u8] {
        &self.bytes[self.start..]
    }

    pub fn len(&self) -> usize {
        self.bytes.len() - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of storage, padding included.
    pub fn capacity(&self) -> usize {
        self.bytes.capacity()
    }

    /// Empties the buffer, keeping its storage (and where its bytes start).
    pub fn clear(&mut self) {
        self.bytes.truncate(self.start);
    }

    /// Keeps the first `len` bytes (no-op if it holds fewer).
    pub fn truncate(&mut self, len: usize) {
        self.bytes.truncate(self.start.saturating_add(len));
    }

    /// Empties the buffer and makes room for a file of `file_len` bytes (and the read that
    /// finds its end), its first byte on a page: call it before reading a file.
    pub fn clear_for(&mut self, file_len: u64) {
        self.clear();
        self.reserve(
            usize::try_from(file_len)
                .unwrap_or(usize::MAX)
                .saturating_add(1),
        );
    }

    /// Makes room for at least `additional` more bytes. Reserve before the first read of a
    /// file: an empty buffer re-aligns its start to the new storage, a non-empty one cannot.
    pub fn reserve(&mut self, additional: usize) {
        if self.bytes.capacity() - self.bytes.len() >= additional {
            return;
        }
        if self.is_empty() {
            self.bytes.clear();
            self.bytes.reserve(additional.saturating_add(PAGE));
            self.align_start();
        } else {
            self.bytes.reserve(additional);
        }
    }

    /// Pads an empty buffer up to the first page boundary of its storage.
    fn align_start(&mut self) {
        self.bytes.clear();
        let pad = self.bytes.as_ptr().align_offset(PAGE).min(PAGE - 1);
        self.bytes.resize(pad, 0);
        self.start = pad;
    }

    /// Appends everything `reader` yields until its end and returns the number of bytes
    /// appended (as `Read::read_to_end`).
    ///
    /// # Errors
    /// The reader's error; the bytes read before it stay in the buffer.
    pub fn read_to_end(&mut self, reader: &mut impl Read) -> std::io::Result<usize> {
        if self.is_empty() {
            self.reserve(PAGE);
            self.align_start();
        }
        reader.read_to_end(&mut self.bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn starts_on_a_page(buf: &PageBuf) -> bool {
        buf.as_slice().as_ptr() as usize % PAGE == 0
    }

    #[test]
    fn reserved_reads_start_on_a_page_and_append() {
        let data: Vec<u8> = (0..3 * PAGE + 123).map(|i| (i * 7 % 251) as u8).collect();
        let mut buf = PageBuf::default();
        buf.reserve(data.len() + 1);
        assert_eq!(buf.read_to_end(&mut &data[..10]).unwrap(), 10);
        assert_eq!(buf.read_to_end(&mut &data[10..]).unwrap(), data.len() - 10);
        assert_eq!(buf.as_slice(), &data[..]);
        assert!(starts_on_a_page(&buf));
        // Cleared, it refills from the same start, without growing.
        let capacity = buf.capacity();
        buf.clear();
        assert!(buf.is_empty());
        buf.read_to_end(&mut &data[..5]).unwrap();
        assert_eq!(buf.as_slice(), &data[..5]);
        assert!(starts_on_a_page(&buf));
        assert_eq!(buf.capacity(), capacity);
        buf.truncate(2);
        assert_eq!(buf.len(), 2);
    }

    #[test]
    fn unreserved_reads_are_right_and_small_ones_aligned() {
        let mut buf = PageBuf::default();
        buf.read_to_end(&mut &b"header"[..]).unwrap();
        assert!(starts_on_a_page(&buf));
        // Growing past the storage moves the bytes: still right, if no longer aligned.
        let big = vec![9u8; 5 * PAGE];
        buf.read_to_end(&mut &big[..]).unwrap();
        assert_eq!(&buf.as_slice()[..6], b"header");
        assert_eq!(buf.len(), 6 + big.len());
        // A larger file after clear(): reserve re-aligns the empty buffer to new storage.
        buf.clear();
        buf.reserve(40 * PAGE);
        buf.read_to_end(&mut &vec![1u8; 40 * PAGE][..]).unwrap();
        assert!(starts_on_a_page(&buf));
    }

    #[test]
    fn errors_keep_what_was_read() {
        struct Fails(bool);
        impl Read for Fails {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                if self.0 {
                    return Err(std::io::Error::other("disk gone"));
                }
                self.0 = true;
                buf[..3].copy_from_slice(b"abc");
                Ok(3)
            }
        }
        let mut buf = PageBuf::default();
        assert!(buf.read_to_end(&mut Fails(false)).is_err());
        assert_eq!(buf.as_slice(), b"abc");
    }
}
