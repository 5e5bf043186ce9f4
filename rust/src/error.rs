//! The one error type of the loader. Every variant names the file (or the dataset root) and the
//! reason, so that the Python exception a user sees says what to fix.

use std::fmt;
use std::io;
use std::path::{Path, PathBuf};

/// Every failure the loader can report. The Python bindings map each variant to one class of
/// `compass.errors` (see `python/errors.rs`).
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum LoaderError {
    /// A file or directory that the index or a clip needs does not exist.
    #[error("{}: not found ({reason})", path.display())]
    NotFound { path: PathBuf, reason: String },

    /// Reading a file failed for a reason other than its absence (permissions, I/O).
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },

    /// A file exists but its bytes are not a valid PNG, JPEG or `.npy` (truncated, corrupt).
    #[error("{}: cannot decode: {reason}", path.display())]
    Decode { path: PathBuf, reason: String },

    /// A file decoded but holds the wrong dtype, shape or values (NaN, inf) for its stream.
    #[error("{}: invalid content: {reason}", path.display())]
    Content { path: PathBuf, reason: String },

    /// A text file of the dataset (poses, calibration, times, manifest) cannot be parsed.
    #[error("{}:{line}: {reason}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        reason: String,
    },

    /// The dataset's layout is inconsistent: streams whose frame counts disagree, a missing
    /// stream, an unknown layout.
    #[error("{}: {reason}", path.display())]
    Layout { path: PathBuf, reason: String },

    /// Streams cannot be aligned as asked (no clip survives, an anchor stream is missing).
    #[error("{}: alignment: {reason}", path.display())]
    Alignment { path: PathBuf, reason: String },

    /// An argument is out of range or inconsistent with the dataset.
    #[error("invalid argument: {0}")]
    Config(String),

    /// The loader was created in another process and used after `fork()`.
    #[error("{0}")]
    Forked(String),

    /// A failure that is not the input's fault (a panic, a lost worker): a bug to report. `at`
    /// names what was being worked on (the files of a frame), when known.
    #[error("internal error (please report it): {reason}{}", if at.is_empty() { String::new() } else { format!(", while reading {at}") })]
    Internal { at: String, reason: String },
}

/// The loader's result type.
pub type Result<T> = std::result::Result<T, LoaderError>;

impl LoaderError {
    /// Wraps an `io::Error` from opening or reading `path`: a missing file becomes `NotFound`.
    pub fn io(path: &Path, source: io::Error) -> Self {
        if source.kind() == io::ErrorKind::NotFound {
            LoaderError::NotFound {
                path: path.to_path_buf(),
                reason: "no such file or directory".into(),
            }
        } else {
            LoaderError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }

    pub fn decode(path: &Path, reason: impl fmt::Display) -> Self {
        LoaderError::Decode {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        }
    }

    pub fn content(path: &Path, reason: impl fmt::Display) -> Self {
        LoaderError::Content {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        }
    }

    pub fn parse(path: &Path, line: usize, reason: impl fmt::Display) -> Self {
        LoaderError::Parse {
            path: path.to_path_buf(),
            line,
            reason: reason.to_string(),
        }
    }

    pub fn layout(path: &Path, reason: impl fmt::Display) -> Self {
        LoaderError::Layout {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        }
    }

    pub fn internal(at: impl fmt::Display, reason: impl fmt::Display) -> Self {
        LoaderError::Internal {
            at: at.to_string(),
            reason: reason.to_string(),
        }
    }

    /// The message of a caught panic.
    pub fn from_panic(at: impl fmt::Display, panic: &(dyn std::any::Any + Send)) -> Self {
        let what = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "unknown panic".into());
        LoaderError::internal(at, format!("a panic: {what}"))
    }

    pub fn config(reason: impl fmt::Display) -> Self {
        LoaderError::Config(reason.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn internal_errors_say_so_and_name_the_files() {
        let panic: Box<dyn std::any::Any + Send> = Box::new("index out of bounds");
        let e =
            LoaderError::from_panic("a/000001_left.png, a/000001_left_depth.npy", panic.as_ref());
        assert_eq!(
            e.to_string(),
            "internal error (please report it): a panic: index out of bounds, while reading a/000001_left.png, a/000001_left_depth.npy"
        );
        assert!(!LoaderError::internal("", "lost")
            .to_string()
            .contains("while"));
    }

    #[test]
    fn messages_name_the_file_and_the_reason() {
        let e = LoaderError::decode(Path::new("a/b/000001_left.png"), "truncated PNG");
        assert_eq!(
            e.to_string(),
            "a/b/000001_left.png: cannot decode: truncated PNG"
        );
        let e = LoaderError::io(
            Path::new("x.npy"),
            io::Error::new(io::ErrorKind::NotFound, "gone"),
        );
        assert!(matches!(e, LoaderError::NotFound { .. }));
        assert!(e.to_string().starts_with("x.npy: not found"));
    }
}
