//! Reading a file within the process's limits: only regular files (a FIFO would block, a
//! device never end), at most `COMPASS_MAX_FILE_BYTES` of them.

use std::fs;
use std::path::Path;

use super::Limits;
use crate::error::{LoaderError, Result};
use crate::page_buf::PageBuf;

/// Reads `path` into `buf` (reusing its capacity), within the process's [`Limits`].
pub fn read_into(path: &Path, buf: &mut PageBuf) -> Result<()> {
    read_into_limited(path, buf, &Limits::get())
}

/// Reads `path` into `buf`: only a regular file (a FIFO would block, a device never end), and
/// at most `limits.max_file_bytes` of it.
///
/// # Errors
/// `NotFound`/`Io` when it cannot be read, `Content` for a non-regular file or one over the
/// limit.
pub fn read_into_limited(path: &Path, buf: &mut PageBuf, limits: &Limits) -> Result<()> {
    use std::io::Read;
    let (file, meta) = open_regular(path, limits)?;
    buf.clear_for(meta.len());
    // A file that grows while it is read is still cut at the limit.
    let read = buf
        .read_to_end(&mut file.take(limits.max_file_bytes.saturating_add(1)))
        .map_err(|e| LoaderError::io(path, e))?;
    if read as u64 > limits.max_file_bytes {
        return Err(too_large(path, read as u64, limits));
    }
    Ok(())
}

/// Opens `path` if it is a regular file within the file-size limit: checked before opening
/// (following links; opening a FIFO for reading blocks until a writer comes) and again on the
/// open file, in case the path changed in between.
pub(super) fn open_regular(path: &Path, limits: &Limits) -> Result<(fs::File, fs::Metadata)> {
    check_regular(
        path,
        &fs::metadata(path).map_err(|e| LoaderError::io(path, e))?,
        limits,
    )?;
    let file = fs::File::open(path).map_err(|e| LoaderError::io(path, e))?;
    let meta = file.metadata().map_err(|e| LoaderError::io(path, e))?;
    check_regular(path, &meta, limits)?;
    Ok((file, meta))
}

fn check_regular(path: &Path, meta: &fs::Metadata, limits: &Limits) -> Result<()> {
    if !meta.is_file() {
        let kind = if meta.is_dir() {
            "a directory"
        } else {
            "not a regular file (a pipe, socket or device)"
        };
        // An I/O error (OSError in Python), as reading a directory would give.
        return Err(LoaderError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("{kind}: only regular files are read"),
            ),
        });
    }
    if meta.len() > limits.max_file_bytes {
        return Err(too_large(path, meta.len(), limits));
    }
    Ok(())
}

fn too_large(path: &Path, len: u64, limits: &Limits) -> LoaderError {
    LoaderError::content(
        path,
        format!(
            "{len} bytes is over the limit of {} bytes per file (raise COMPASS_MAX_FILE_BYTES if the file is right)",
            limits.max_file_bytes
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn only_regular_files_are_read_and_reads_are_capped() {
        let dir = tempfile::tempdir().unwrap();
        let limits = Limits {
            max_file_bytes: 100,
            max_frame_bytes: 1 << 20,
        };
        // The error of reading `path`, which must contain every one of `words`.
        let refused = |path: &Path, words: &[&str]| {
            let err = read_into_limited(path, &mut PageBuf::default(), &limits)
                .unwrap_err()
                .to_string();
            assert!(words.iter().all(|w| err.contains(w)), "{err}");
        };
        refused(dir.path(), &["directory"]);
        let big = dir.path().join("big.npy");
        fs::write(&big, vec![0u8; 101]).unwrap();
        refused(&big, &["big.npy", "COMPASS_MAX_FILE_BYTES"]);
        #[cfg(unix)]
        {
            // A link to a device that never ends, and a FIFO that would block forever.
            let zero = dir.path().join("zero.npy");
            std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
            refused(&zero, &["zero.npy", "not a regular file"]);
            let fifo = dir.path().join("pipe.png");
            let made = std::process::Command::new("mkfifo").arg(&fifo).status();
            if made.is_ok_and(|s| s.success()) {
                refused(&fifo, &["pipe.png", "not a regular file"]);
            }
        }
    }
}
