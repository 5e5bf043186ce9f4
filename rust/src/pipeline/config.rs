//! Everything a loader is configured with, its defaults (those of every front end) and the
//! checks that need no dataset.

use std::path::PathBuf;

use crate::align::AlignOptions;
use crate::error::{LoaderError, Result};
use crate::index::FlowSource;
use crate::sample::SampleConfig;
use crate::transform::TransformConfig;

/// What to do when a clip's file is missing or broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnError {
    /// Stop the epoch and report the error.
    Raise,
    /// Leave the clip out of its batch (the batch is smaller), count it, go on.
    Skip,
}

impl OnError {
    pub fn parse(name: &str) -> Option<OnError> {
        match name {
            "raise" => Some(OnError::Raise),
            "skip" => Some(OnError::Skip),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            OnError::Raise => "raise",
            OnError::Skip => "skip",
        }
    }
}

/// Everything a loader is configured with.
#[derive(Debug, Clone)]
pub struct LoaderConfig {
    /// Streams to return, by name (`rgb`, `depth`, `flow`, ...).
    pub modalities: Vec<String>,
    /// The stream whose clock the clip follows; `None` picks `rgb` if requested, else the first
    /// requested stream.
    pub anchor: Option<String>,
    pub sample: SampleConfig,
    pub transform: TransformConfig,
    pub align: AlignOptions,
    /// Worker threads; 0 means the available cores.
    pub num_threads: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    pub on_error: OnError,
    /// Byte budget of the decoded-frame cache; 0 turns it off.
    pub cache_bytes: usize,
    /// Keep the cache in a memory-mapped file in this folder instead of process memory.
    pub cache_dir: Option<PathBuf>,
    /// Where `flow` and `flow_mask` come from: files, depth and poses, or files where present.
    pub flow_source: FlowSource,
    /// Keep decoded, stage-1-resized frames in this folder between runs (`prepared.rs`).
    pub prepared_dir: Option<PathBuf>,
    /// Bytes the prepared folder may hold; no entry is written beyond it.
    pub prepared_bytes: usize,
}

impl LoaderConfig {
    /// Checks every setting that does not depend on a dataset, naming the setting: what
    /// `ClipLoader::new` checks first, and what a front end may check before it reads data.
    pub fn validate(&self) -> Result<()> {
        if self.modalities.is_empty() {
            return Err(LoaderError::config(
                "modalities must name at least one stream",
            ));
        }
        self.sample.validate()?;
        self.transform.validate()?;
        validate_runtime(self)
    }
}

impl Default for LoaderConfig {
    /// The defaults of every front end (`compass._loader.ClipLoader`'s keywords, the stub,
    /// `compass.data.LoaderConfig`), which a test holds to these: RGB, depth and flow; every
    /// core; two batches ahead; errors raised; no cache.
    fn default() -> Self {
        LoaderConfig {
            modalities: vec!["rgb".into(), "depth".into(), "flow".into()],
            anchor: None,
            sample: SampleConfig::default(),
            transform: TransformConfig::default(),
            align: AlignOptions::default(),
            num_threads: 0,
            prefetch: 2,
            on_error: OnError::Raise,
            cache_bytes: 0,
            cache_dir: None,
            flow_source: FlowSource::Auto,
            prepared_dir: None,
            prepared_bytes: 16 << 30,
        }
    }
}

/// Most worker threads a loader starts: more than this only adds contention (and a typo such as
/// 1000 would start a thread each).
pub const MAX_THREADS: usize = 256;

/// Checks the settings that are the pipeline's own (threads, tolerance, batch size in bytes)
/// before anything is started or allocated.
fn validate_runtime(config: &LoaderConfig) -> Result<()> {
    if config.num_threads > MAX_THREADS {
        return Err(LoaderError::config(format!(
            "num_threads must be at most {MAX_THREADS} (0: one per core), got {}",
            config.num_threads
        )));
    }
    if let Some(t) = config.align.tolerance {
        if !(t.is_finite() && t >= 0.0) {
            return Err(LoaderError::config(format!(
                "tolerance must be finite and >= 0 seconds, got {t}"
            )));
        }
    }
    // A batch holds batch_size x (1 + hard negatives) clips of num_blocks x block_len frames per
    // modality, at most 4 float channels each; it and the prefetched ones must fit the limit.
    let (h, w) = config.transform.size;
    let s = &config.sample;
    let frames = [
        s.batch_size,
        1 + s.hard_negatives,
        s.clip.num_blocks,
        s.clip.block_len,
        config.modalities.len(),
        h,
        w,
        16,
    ]
    .iter()
    .try_fold(1usize, |acc, &d| acc.checked_mul(d));
    let limit = crate::decode::Limits::get()
        .max_frame_bytes
        .saturating_mul(16);
    match frames {
        Some(bytes) if bytes <= limit => Ok(()),
        _ => Err(LoaderError::config(format!(
            "a batch of {} clips ({} hard negatives each) of {}x{} frames of {:?} at {h}x{w} is over the limit of {limit} bytes \
             (16 x COMPASS_MAX_FRAME_BYTES); use a smaller batch or size",
            s.batch_size, s.hard_negatives, s.clip.num_blocks, s.clip.block_len, config.modalities
        ))),
    }
}
