//! `compass-loader`: the native multimodal clip loader of COMPASS.
//!
//! Data flows one way: [`index`] (dataset layouts) -> [`align`] (streams on one clock) ->
//! [`sample`] (clips, negatives, epochs, shards) -> [`decode`] + [`transform`] (pixels) ->
//! [`pipeline`] (worker pool, prefetch, ordered batches). The PyO3 bindings live in `python/`
//! behind the `python` feature; nothing else here knows about Python.

pub mod align;
pub mod cache;
pub mod decode;
pub mod error;
pub mod flow;
pub mod index;
pub mod page_buf;
pub mod pipeline;
pub mod pose;
pub mod prepared;
pub mod rng;
pub mod sample;
pub mod synth;
pub mod transform;

#[cfg(feature = "python")]
mod python;

pub use error::{LoaderError, Result};
pub use index::{Dataset, IndexOptions, Layout, Stream, StreamKind, Trajectory};
pub use pipeline::{Batch, ClipLoader, LoaderConfig};
