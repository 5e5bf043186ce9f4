//! `LoaderError` -> the Python exceptions of `compass.errors` (pure Python, so that they can
//! also subclass `ValueError`, `FileNotFoundError`, ...). Nothing else lives here.

use pyo3::prelude::*;

use crate::error::LoaderError;

mod classes {
    pyo3::import_exception!(compass.errors, MissingFileError);
    pyo3::import_exception!(compass.errors, LoaderIOError);
    pyo3::import_exception!(compass.errors, DecodeError);
    pyo3::import_exception!(compass.errors, InvalidDataError);
    pyo3::import_exception!(compass.errors, ParseError);
    pyo3::import_exception!(compass.errors, LayoutError);
    pyo3::import_exception!(compass.errors, AlignmentError);
    pyo3::import_exception!(compass.errors, LoaderConfigError);
    pyo3::import_exception!(compass.errors, ForkError);
    pyo3::import_exception!(compass.errors, InternalError);
}

use classes::{
    AlignmentError, DecodeError, ForkError, InternalError, InvalidDataError, LayoutError,
    LoaderConfigError, LoaderIOError, MissingFileError, ParseError,
};

/// Converts a loader error into the matching `compass.errors` exception; the message is the
/// error's `Display`, which names the file and the reason.
pub fn to_pyerr(err: LoaderError) -> PyErr {
    let msg = err.to_string();
    match err {
        LoaderError::NotFound { .. } => MissingFileError::new_err(msg),
        LoaderError::Io { .. } => LoaderIOError::new_err(msg),
        LoaderError::Decode { .. } => DecodeError::new_err(msg),
        LoaderError::Content { .. } => InvalidDataError::new_err(msg),
        LoaderError::Parse { .. } => ParseError::new_err(msg),
        LoaderError::Layout { .. } => LayoutError::new_err(msg),
        LoaderError::Alignment { .. } => AlignmentError::new_err(msg),
        LoaderError::Config(_) => LoaderConfigError::new_err(msg),
        LoaderError::Forked(_) => ForkError::new_err(msg),
        LoaderError::Internal { .. } => InternalError::new_err(msg),
    }
}
