//! The loader's settings as Python sees them: one table from a setting's name to its field of
//! `LoaderConfig`. `ClipLoader(dataset, settings, **overrides)` reads a mapping through it,
//! `loader_defaults()` writes `LoaderConfig::default()` through it, and `check_settings` runs
//! the core's validation on it, so the names, the conversions and the checks live here and in
//! the core only (`compass.data.LoaderConfig` mirrors the names; a test holds it to this table).

use std::path::PathBuf;

use pyo3::prelude::*;
use pyo3::types::PyDict;
use pyo3::IntoPyObjectExt;

use crate::align::AlignPolicy;
use crate::error::LoaderError;
use crate::index::FlowSource;
use crate::pipeline::{LoaderConfig, OnError};
use crate::transform::DepthMode;

use super::to_pyerr;

/// A value a setting can hold: read from a Python object (None when it is not one), written back.
trait Setting: Sized {
    /// What the value must be, for the error that names the setting.
    fn expected() -> String;
    fn read(value: &Bound<'_, PyAny>) -> Option<Self>;
    fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>>;
}

macro_rules! plain_setting {
    ($($ty:ty => $what:literal),* $(,)?) => {$(
        impl Setting for $ty {
            fn expected() -> String {
                $what.into()
            }
            fn read(value: &Bound<'_, PyAny>) -> Option<Self> {
                value.extract().ok()
            }
            fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
                self.clone().into_bound_py_any(py)
            }
        }
    )*};
}

plain_setting! {
    usize => "an integer >= 0",
    u64 => "an integer >= 0",
    bool => "True or False",
    f64 => "a number",
    f32 => "a number",
    String => "a string",
    // A bare str is refused: PyO3 does not read a str as a list of names.
    Vec<String> => "a list of stream names",
}

/// Tuples are read from any sequence of their length (a config read back from JSON holds lists).
macro_rules! tuple_setting {
    ($($ty:ty => ($t:ty; $n:literal), $what:literal);* $(;)?) => {$(
        impl Setting for $ty {
            fn expected() -> String {
                $what.into()
            }
            fn read(value: &Bound<'_, PyAny>) -> Option<Self> {
                let items: Vec<$t> = value.extract().ok()?;
                <[$t; $n]>::try_from(items).ok().map(Into::into)
            }
            fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
                (*self).into_bound_py_any(py)
            }
        }
    )*};
}

tuple_setting! {
    (usize, usize) => (usize; 2), "a pair (height, width) of integers >= 0";
    (f64, f64) => (f64; 2), "a pair (min, max) of numbers";
    (f64, f64, f64) => (f64; 3), "three numbers";
}

impl Setting for PathBuf {
    fn expected() -> String {
        "a path".into()
    }
    fn read(value: &Bound<'_, PyAny>) -> Option<Self> {
        value.extract().ok()
    }
    fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.to_string_lossy().into_owned().into_bound_py_any(py)
    }
}

impl<T: Setting> Setting for Option<T> {
    fn expected() -> String {
        format!("None or {}", T::expected())
    }
    fn read(value: &Bound<'_, PyAny>) -> Option<Self> {
        if value.is_none() {
            Some(None)
        } else {
            T::read(value).map(Some)
        }
    }
    fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        match self {
            None => Ok(py.None().into_bound(py)),
            Some(v) => v.write(py),
        }
    }
}

/// Settings chosen by name from a few words.
macro_rules! named_setting {
    ($($ty:ty => $names:literal),* $(,)?) => {$(
        impl Setting for $ty {
            fn expected() -> String {
                $names.into()
            }
            fn read(value: &Bound<'_, PyAny>) -> Option<Self> {
                <$ty>::parse(&value.extract::<String>().ok()?)
            }
            fn write<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
                self.name().into_bound_py_any(py)
            }
        }
    )*};
}

named_setting! {
    AlignPolicy => "one of 'exact', 'nearest', 'previous'",
    DepthMode => "one of 'nearest', 'min'",
    OnError => "one of 'raise', 'skip'",
    FlowSource => "one of 'auto', 'files', 'depth_pose'",
}

fn read<T: Setting>(name: &str, value: &Bound<'_, PyAny>) -> PyResult<T> {
    T::read(value).ok_or_else(|| {
        let shown = value.repr().map_or_else(|_| "?".into(), |r| r.to_string());
        to_pyerr(LoaderError::config(format!(
            "{name} must be {}, got {shown}",
            T::expected()
        )))
    })
}

/// The table: each setting's name and its field of `LoaderConfig`. The order is the docs'.
macro_rules! loader_settings {
    ($($name:literal => $($field:ident).+;)*) => {
        /// Every setting's name, in the table's order.
        pub const NAMES: &[&str] = &[$($name),*];

        fn set_one(config: &mut LoaderConfig, key: &str, value: &Bound<'_, PyAny>) -> PyResult<()> {
            match key {
                $($name => config.$($field).+ = read($name, value)?,)*
                _ => {
                    return Err(to_pyerr(LoaderError::config(format!(
                        "unknown loader setting {key:?} (known: {})",
                        NAMES.join(", ")
                    ))))
                }
            }
            Ok(())
        }

        fn write_all(config: &LoaderConfig, d: &Bound<'_, PyDict>) -> PyResult<()> {
            $(d.set_item($name, config.$($field).+.write(d.py())?)?;)*
            Ok(())
        }
    };
}

loader_settings! {
    "modalities" => modalities;
    "batch_size" => sample.batch_size;
    "num_blocks" => sample.clip.num_blocks;
    "block_len" => sample.clip.block_len;
    "frame_stride" => sample.clip.frame_stride;
    "start_step" => sample.clip.start_step;
    "size" => transform.size;
    "shuffle" => sample.shuffle;
    "seed" => sample.seed;
    "rank" => sample.rank;
    "world_size" => sample.world_size;
    "drop_last" => sample.drop_last;
    "allow_overlap" => sample.allow_overlap;
    "hard_negatives" => sample.hard_negatives;
    "min_gap" => sample.min_gap;
    "anchor" => anchor;
    "align" => align.policy;
    "tolerance" => align.tolerance;
    "crop_scale" => transform.crop_scale;
    "crop_ratio" => transform.crop_ratio;
    "hflip" => transform.hflip;
    "color_jitter" => transform.color_jitter;
    "depth_mode" => transform.depth_mode;
    "depth_scale" => transform.depth_scale;
    "depth_max" => transform.depth_max;
    "flow_scale" => transform.flow_scale;
    "check_finite" => transform.check_finite;
    "num_threads" => num_threads;
    "prefetch" => prefetch;
    "on_error" => on_error;
    "cache_bytes" => cache_bytes;
    "cache_dir" => cache_dir;
    "flow_source" => flow_source;
    "prepared_dir" => prepared_dir;
    "prepared_bytes" => prepared_bytes;
}

/// `LoaderConfig::default()` with `settings` (a mapping of names to values), then `overrides`,
/// applied: each value converted, a wrong name or type refused with the setting's name. Ranges
/// are the core's to check (`LoaderConfig::validate`).
pub(crate) fn read_config(
    settings: Option<&Bound<'_, PyDict>>,
    overrides: Option<&Bound<'_, PyDict>>,
) -> PyResult<LoaderConfig> {
    let mut config = LoaderConfig::default();
    for d in [settings, overrides].into_iter().flatten() {
        for (key, value) in d.iter() {
            let key: String = key.extract().map_err(|_| {
                to_pyerr(LoaderError::config("loader setting names must be strings"))
            })?;
            set_one(&mut config, &key, &value)?;
        }
    }
    Ok(config)
}

/// The loader's defaults, from the Rust core (`LoaderConfig::default()`), by setting name:
/// what `compass.data.LoaderConfig` takes as its defaults, and what a test holds it to.
#[pyfunction]
pub fn loader_defaults(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    write_all(&LoaderConfig::default(), &d)?;
    Ok(d)
}

/// Checks loader settings (a mapping, then keywords) as `ClipLoader` would before it reads
/// any data: every name known, every value of its type and in range.
///
/// Raises:
///     LoaderConfigError: naming the setting and what it must be.
#[pyfunction]
#[pyo3(signature = (settings=None, /, **overrides))]
pub fn check_settings(
    settings: Option<&Bound<'_, PyDict>>,
    overrides: Option<&Bound<'_, PyDict>>,
) -> PyResult<()> {
    read_config(settings, overrides)?
        .validate()
        .map_err(to_pyerr)
}
