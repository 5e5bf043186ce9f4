//! Rust buffers -> numpy arrays without a copy: numpy takes over the `Vec` (rust-numpy's
//! `into_pyarray` on an owned ndarray), so the array's base is Rust's allocation. A stream
//! array's base is an [`ArrayOwner`] instead, which hands the buffer back to its loader when
//! numpy (and torch, through `from_numpy`) let go of it.

use ndarray::{ArrayD, ArrayViewD, IxDyn};
use numpy::{Element, IntoPyArray, PyArray};
use pyo3::prelude::*;

use crate::decode::Pixels;
use crate::error::LoaderError;
use crate::pipeline::{ArrayData, Recycled, Reusable};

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

/// The base object of a stream array: it owns the values, and gives the buffer back to its
/// loader when dropped.
#[pyclass(frozen, module = "compass._loader")]
pub struct ArrayOwner {
    values: OwnedValues,
}

enum OwnedValues {
    U8(Recycled<u8>),
    F32(Recycled<f32>),
}

/// The element types of stream arrays, which an [`ArrayOwner`] holds.
trait OwnedElement: Element + Reusable {
    fn wrap(values: Recycled<Self>) -> OwnedValues;
    fn values(owned: &OwnedValues) -> &[Self];
}

impl OwnedElement for u8 {
    fn wrap(values: Recycled<u8>) -> OwnedValues {
        OwnedValues::U8(values)
    }
    fn values(owned: &OwnedValues) -> &[u8] {
        match owned {
            OwnedValues::U8(v) => v,
            OwnedValues::F32(_) => &[],
        }
    }
}

impl OwnedElement for f32 {
    fn wrap(values: Recycled<f32>) -> OwnedValues {
        OwnedValues::F32(values)
    }
    fn values(owned: &OwnedValues) -> &[f32] {
        match owned {
            OwnedValues::F32(v) => v,
            OwnedValues::U8(_) => &[],
        }
    }
}

/// An array of `shape` over `values`, whose [`ArrayOwner`] becomes its base.
fn recycled_to_numpy<'py, T: OwnedElement>(
    py: Python<'py>,
    shape: &[usize],
    values: Recycled<T>,
) -> PyResult<Bound<'py, PyAny>> {
    let owner = Bound::new(
        py,
        ArrayOwner {
            values: T::wrap(values),
        },
    )?;
    let view = ArrayViewD::from_shape(IxDyn(shape), T::values(&owner.get().values))
        .map_err(|e| to_pyerr(LoaderError::config(format!("array shape {shape:?}: {e}"))))?;
    // SAFETY: the values belong to `owner`, which is frozen (they never move or change from
    // Rust) and is the array's base, so it lives as long as the array.
    let array = unsafe { PyArray::borrow_from_array(&view, owner.clone().into_any()) };
    Ok(array.into_any())
}

pub fn array_to_numpy<'py>(
    py: Python<'py>,
    shape: &[usize],
    data: ArrayData,
) -> PyResult<Bound<'py, PyAny>> {
    match data {
        ArrayData::U8(v) => recycled_to_numpy(py, shape, v),
        ArrayData::F32(v) => recycled_to_numpy(py, shape, v),
        ArrayData::F64(v) => vec_to_numpy(py, shape, v),
        ArrayData::I64(v) => vec_to_numpy(py, shape, v),
        ArrayData::Bool(v) => vec_to_numpy(py, shape, v),
    }
}
