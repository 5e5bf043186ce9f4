//! What a loader hands out: batches of named arrays, the end of an epoch, and its counters.

use super::Recycled;

/// A named array of a batch, row-major.
#[derive(Debug, PartialEq)]
pub struct NamedArray {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: ArrayData,
}

/// The element buffer of a batch array; the Python side hands it to numpy without a copy.
#[derive(Debug, PartialEq)]
pub enum ArrayData {
    /// Stream arrays, whose buffers go back to their loader when dropped.
    U8(Recycled<u8>),
    F32(Recycled<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl ArrayData {
    pub fn nbytes(&self) -> usize {
        match self {
            ArrayData::U8(v) => v.len(),
            ArrayData::F32(v) => v.len() * 4,
            ArrayData::F64(v) => v.len() * 8,
            ArrayData::I64(v) => v.len() * 8,
            ArrayData::Bool(v) => v.len(),
        }
    }
}

/// One batch: arrays per modality and metadata, plus the trajectory id of each clip.
#[derive(Debug)]
pub struct Batch {
    pub arrays: Vec<NamedArray>,
    pub trajectories: Vec<String>,
    pub epoch: u64,
    pub index: usize,
    /// Clips of this batch left out under `on_error = skip`.
    pub skipped: usize,
}

impl Batch {
    pub fn get(&self, name: &str) -> Option<&NamedArray> {
        self.arrays.iter().find(|a| a.name == name)
    }

    pub fn nbytes(&self) -> usize {
        self.arrays.iter().map(|a| a.data.nbytes()).sum()
    }
}

/// What `ClipLoader::recv` found.
#[derive(Debug)]
pub enum Recv {
    Batch(Batch),
    EndOfEpoch,
    Timeout,
}

/// Counters a loader keeps.
#[derive(Debug, Clone, Default)]
pub struct LoaderStats {
    pub batches: usize,
    pub clips: usize,
    pub skipped_errors: usize,
    pub skipped_unaligned: usize,
    pub skipped_no_negative: usize,
    pub skipped_trajectories: Vec<String>,
    pub cache_hits: usize,
    pub cache_misses: usize,
    pub cache_bytes: usize,
    /// The prepared cache's hits, misses, entries written and damaged entries decoded again.
    pub prepared: [usize; 4],
    pub errors: Vec<String>,
}
