//! Rust buffers -> numpy arrays without a copy: numpy takes over the `Vec` (rust-numpy's
//! `into_pyarray` on an owned ndarray), so the array's base is Rust's allocation.

use ndarray::{ArrayD, IxDyn};
use numpy::{Element, IntoPyArray};
use pyo3::prelude::*;

use crate::decode::Pixels;
use crate::error::LoaderError;
use crate::pipeline::ArrayData;

use super::to_pyerr;

/// Moves `data` into a numpy array of `shape`.
pub fn vec_to_numpy<'py, T: Element>(
    py: Python<'py>,
    shape: &[usize],
    data: Vec<T>,
) -> PyResult<Bound<'py, PyAny>> {
    let array = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| to_pyerr(LoaderError::config(format!("array shape {shape:?}: {e}"))))?;
    Ok(array.into_pyarray(py).into_any())
}

pub fn pixels_to_numpy<'py>(
    py: Python<'py>,
    shape: &[usize],
    pixels: Pixels,
) -> PyResult<Bound<'py, PyAny>> {
    match pixels {
        Pixels::U8(v) => vec_to_numpy(py, shape, v),
        Pixels::U16(v) => vec_to_numpy(py, shape, v),
        Pixels::F32(v) => vec_to_numpy(py, shape, v),
    }
}

pub fn array_to_numpy<'py>(
    py: Python<'py>,
    shape: &[usize],
    data: ArrayData,
) -> PyResult<Bound<'py, PyAny>> {
    match data {
        ArrayData::U8(v) => vec_to_numpy(py, shape, v),
        ArrayData::F32(v) => vec_to_numpy(py, shape, v),
        ArrayData::F64(v) => vec_to_numpy(py, shape, v),
        ArrayData::I64(v) => vec_to_numpy(py, shape, v),
        ArrayData::Bool(v) => vec_to_numpy(py, shape, v),
    }
}
