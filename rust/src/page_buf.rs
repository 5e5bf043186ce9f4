//! A growable byte buffer that starts on a page boundary, for reading files.
//!
//! Why: the kernel copies a file out of the page cache with `rep movsb`, and on this project's
//! AMD EPYC machines that copy runs about six times slower (1.6 against 0.27 ms for a 2.4 MB
//! flow `.npy`) when the destination sits 8 to 24 bytes past a page boundary relative to the
//! source (a load stalls on the store just before it that shares its low address bits, "4K
//! aliasing"). The page cache is page-aligned, and glibc hands out every allocation that it
//! maps (all large ones below its threshold for the heap) 16 bytes past a page boundary:
//! exactly the slow case. A buffer that starts on a page keeps file offset and buffer offset
//! congruent, so the copy runs at the aligned speed whatever the allocator does.
//! (`python benches/read_alignment.py` measures the effect on a machine.)

use std::io::{ErrorKind, Read};

use bytemuck::{Pod, Zeroable};

const PAGE: usize = 4096;

/// One page of bytes, aligned to a page.
#[derive(Clone, Copy, Pod, Zeroable)]
#[repr(C, align(4096))]
struct Page([u8; PAGE]);

/// Bytes `0..len` of page-aligned storage; the storage is kept across [`PageBuf::clear`].
#[derive(Default)]
pub struct PageBuf {
    pages: Vec<Page>,
    len: usize,
}

impl std::fmt::Debug for PageBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PageBuf")
            .field("len", &self.len)
            .field("capacity", &self.capacity())
            .finish()
    }
}

impl PageBuf {
    /// The bytes held.
    pub fn as_slice(&self) -> &[u8] {
        &bytemuck::cast_slice::<Page, u8>(&self.pages)[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes of storage.
    pub fn capacity(&self) -> usize {
        self.pages.len() * PAGE
    }

    /// Empties the buffer, keeping its storage.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Keeps the first `len` bytes (no-op if it holds fewer).
    pub fn truncate(&mut self, len: usize) {
        self.len = self.len.min(len);
    }

    /// Makes room for at least `additional` more bytes after the held ones. New storage is
    /// zeroed once (page-aligned storage from the allocator holds no initialised bytes).
    pub fn reserve(&mut self, additional: usize) {
        let need = self.len.saturating_add(additional).div_ceil(PAGE);
        if need > self.pages.len() {
            self.pages.resize(need, Page::zeroed());
        }
    }

    /// Appends everything `reader` yields until its end, growing as needed, and returns the
    /// number of bytes appended (as `Read::read_to_end`).
    ///
    /// # Errors
    /// The reader's error other than `Interrupted` (which is retried); the bytes read before it
    /// stay in the buffer.
    pub fn read_to_end(&mut self, reader: &mut impl Read) -> std::io::Result<usize> {
        let start = self.len;
        loop {
            if self.len == self.capacity() {
                // Doubling, as a Vec grows: a file longer than its metadata said still reads in
                // a logarithmic number of steps.
                self.reserve(self.capacity().max(PAGE));
            }
            let spare = &mut bytemuck::cast_slice_mut::<Page, u8>(&mut self.pages)[self.len..];
            match reader.read(spare) {
                Ok(0) => return Ok(self.len - start),
                Ok(n) => self.len += n,
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reader that yields `data` a few bytes at a time, with an interruption first.
    struct Trickle<'a> {
        data: &'a [u8],
        interrupted: bool,
    }

    impl Read for Trickle<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            if !self.interrupted {
                self.interrupted = true;
                return Err(std::io::Error::from(ErrorKind::Interrupted));
            }
            let n = buf.len().min(self.data.len()).min(1000);
            buf[..n].copy_from_slice(&self.data[..n]);
            self.data = &self.data[n..];
            Ok(n)
        }
    }

    #[test]
    fn reads_append_whole_streams_from_a_page_boundary() {
        let data: Vec<u8> = (0..3 * PAGE + 123).map(|i| (i * 7 % 251) as u8).collect();
        let mut buf = PageBuf::default();
        let mut head = Trickle {
            data: &data[..10],
            interrupted: false,
        };
        assert_eq!(buf.read_to_end(&mut head).unwrap(), 10);
        let mut rest = Trickle {
            data: &data[10..],
            interrupted: false,
        };
        assert_eq!(buf.read_to_end(&mut rest).unwrap(), data.len() - 10);
        assert_eq!(buf.as_slice(), &data[..]);
        assert_eq!(buf.as_slice().as_ptr() as usize % PAGE, 0);
        // Cleared, the storage is kept and refilled from its start.
        let capacity = buf.capacity();
        buf.clear();
        assert!(buf.is_empty());
        buf.read_to_end(&mut &data[..5]).unwrap();
        assert_eq!((buf.as_slice(), buf.capacity()), (&data[..5], capacity));
        buf.truncate(2);
        assert_eq!(buf.len(), 2);
    }

    #[test]
    fn a_reserved_buffer_reads_without_growing() {
        let mut buf = PageBuf::default();
        buf.reserve(PAGE + 1);
        assert_eq!(buf.capacity(), 2 * PAGE);
        buf.read_to_end(&mut &[1u8; PAGE][..]).unwrap();
        assert_eq!(buf.capacity(), 2 * PAGE);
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
