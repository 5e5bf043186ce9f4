//! The dataset index: trajectories, their per-modality streams with timestamps, poses and
//! intrinsics. One file per on-disk layout; building an index costs directory listings and the
//! small text files (poses, times, calibration), never a stat or an open per frame.

mod derive;
mod kitti;
mod manifest;
mod tartanair;
pub mod text;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::error::{LoaderError, Result};
use crate::pose::Pose;
pub use derive::{derivable_flow, derived_flow_stream, with_derived_flow, Derived, FlowSource};

/// What a stream's samples are, which decides how they are resized, flipped and returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StreamKind {
    /// Colour image, returned as uint8 RGB (3 channels).
    Image,
    /// Gray image, returned as uint8 (1 channel).
    Gray,
    /// Depth in metres (or the file's unit), returned as float32 (1 channel).
    Depth,
    /// Optical flow in pixels from this sample's time to its end time, float32 (u, v).
    Flow,
    /// A categorical per-pixel mask (flow validity), uint8 (1 channel), resized nearest.
    Mask,
    /// Segmentation ids, uint8 (1 channel), resized nearest.
    Seg,
}

impl StreamKind {
    /// Parses the manifest's / Python's name for a kind.
    pub fn parse(name: &str) -> Option<StreamKind> {
        Some(match name {
            "image" | "rgb" => StreamKind::Image,
            "gray" => StreamKind::Gray,
            "depth" => StreamKind::Depth,
            "flow" => StreamKind::Flow,
            "mask" => StreamKind::Mask,
            "seg" | "segmentation" => StreamKind::Seg,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            StreamKind::Image => "image",
            StreamKind::Gray => "gray",
            StreamKind::Depth => "depth",
            StreamKind::Flow => "flow",
            StreamKind::Mask => "mask",
            StreamKind::Seg => "seg",
        }
    }

    /// Channels of the returned array.
    pub fn channels(self) -> usize {
        match self {
            StreamKind::Image => 3,
            StreamKind::Flow => 2,
            _ => 1,
        }
    }

    /// Whether the returned array is float32 (else uint8).
    pub fn is_float(self) -> bool {
        matches!(self, StreamKind::Depth | StreamKind::Flow)
    }
}

/// Where a stream's files are. Numbered streams store only numbers, so an index of a million
/// frames stays small.
#[derive(Debug, Clone)]
pub enum FileList {
    /// `dir/{n:0width}{suffix}`, or `dir/{n:0width}_{n+1:0width}{suffix}` when `pair` is set
    /// (TartanAir's flow files).
    Numbered {
        dir: PathBuf,
        width: usize,
        suffix: String,
        pair: bool,
        numbers: Vec<u32>,
    },
    /// Explicit paths (manifests).
    Explicit(Vec<PathBuf>),
}

impl FileList {
    pub fn len(&self) -> usize {
        match self {
            FileList::Numbered { numbers, .. } => numbers.len(),
            FileList::Explicit(paths) => paths.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The list of the first `n` samples.
    pub fn first(&self, n: usize) -> FileList {
        match self {
            FileList::Numbered {
                dir,
                width,
                suffix,
                pair,
                numbers,
            } => FileList::Numbered {
                dir: dir.clone(),
                width: *width,
                suffix: suffix.clone(),
                pair: *pair,
                numbers: numbers[..n.min(numbers.len())].to_vec(),
            },
            FileList::Explicit(paths) => FileList::Explicit(paths[..n.min(paths.len())].to_vec()),
        }
    }

    /// The path of sample `i` (`i < len()`).
    pub fn path(&self, i: usize) -> PathBuf {
        match self {
            FileList::Numbered {
                dir,
                width,
                suffix,
                pair,
                numbers,
            } => {
                let n = numbers[i];
                if *pair {
                    dir.join(format!("{n:0w$}_{:0w$}{suffix}", n + 1, w = *width))
                } else {
                    dir.join(format!("{n:0w$}{suffix}", w = *width))
                }
            }
            FileList::Explicit(paths) => paths[i].clone(),
        }
    }
}

/// One modality of one trajectory: its files and when each sample was taken.
#[derive(Debug, Clone)]
pub struct Stream {
    pub kind: StreamKind,
    pub files: FileList,
    /// Sample times in seconds, strictly increasing.
    pub times: Arc<[f64]>,
    /// For interval samples (flow from t to t'), the end time t' of each sample.
    pub end_times: Option<Arc<[f64]>>,
    /// Computed from other streams of the trajectory instead of read from `files` (which then
    /// names the source files, for errors); see `derive.rs`.
    pub derived: Option<Derived>,
}

/// Pinhole intrinsics of the stream images at their stored size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// One recorded sequence: streams sharing a clock, poses and intrinsics.
#[derive(Debug, Clone)]
pub struct Trajectory {
    /// Unique id inside the dataset, e.g. `abandonedfactory/Easy/P001` or `09`.
    pub id: String,
    pub env: String,
    pub difficulty: String,
    /// The folder (or manifest) the trajectory came from; errors name it.
    pub path: PathBuf,
    pub streams: BTreeMap<String, Stream>,
    pub pose_times: Arc<[f64]>,
    pub poses: Vec<Pose>,
    /// The frame the poses are expressed in: `ned` (TartanAir) or `camera` (KITTI).
    pub pose_frame: String,
    pub intrinsics: Option<Intrinsics>,
    /// Stored (height, width) of the frames that `intrinsics` describe, read from the header
    /// of the first frame (one file per trajectory).
    pub size: Option<(usize, usize)>,
}

/// The stored size of a trajectory's frames: the header of the first file of its first image
/// stream (`rgb`, then any image, depth or flow stream).
pub(crate) fn probe_trajectory_size(
    streams: &BTreeMap<String, Stream>,
) -> Result<Option<(usize, usize)>> {
    let preferred = streams
        .get("rgb")
        .or_else(|| {
            streams
                .values()
                .find(|s| matches!(s.kind, StreamKind::Image | StreamKind::Gray))
        })
        .or_else(|| streams.values().next());
    match preferred {
        Some(s) if !s.files.is_empty() => Ok(Some(crate::decode::probe_size(&s.files.path(0))?)),
        _ => Ok(None),
    }
}

/// The numbered streams of a TartanAir trajectory folder, as the index reads them: (name,
/// folder, file suffix, kind, whether a file covers a pair of frames). What a check of a
/// folder that cannot be indexed walks (`compass.data.verify`).
pub fn tartanair_streams() -> Vec<(&'static str, &'static str, &'static str, &'static str, bool)> {
    tartanair::STREAMS
        .iter()
        .map(|&(name, folder, suffix, kind, pair)| (name, folder, suffix, kind.name(), pair))
        .collect()
}

/// The layouts the index reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    TartanAir,
    Kitti,
    Manifest,
}

impl Layout {
    pub fn parse(name: &str) -> Option<Layout> {
        Some(match name {
            "tartanair" => Layout::TartanAir,
            "kitti" => Layout::Kitti,
            "manifest" => Layout::Manifest,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Layout::TartanAir => "tartanair",
            Layout::Kitti => "kitti",
            Layout::Manifest => "manifest",
        }
    }
}

/// Which part of a dataset to index. Empty filters keep everything.
#[derive(Debug, Clone)]
pub struct IndexOptions {
    /// `None` detects the layout from the root.
    pub layout: Option<Layout>,
    pub envs: Vec<String>,
    pub difficulties: Vec<String>,
    pub trajectories: Vec<String>,
    pub modalities: Vec<String>,
    /// Nominal frame rate (Hz) for layouts without timestamps (TartanAir).
    pub rate: f64,
    /// Trajectory ids to leave out (full or the last part, as `trajectories`), e.g. the damaged
    /// ones a verification found.
    pub exclude: Vec<String>,
    /// Leave out a trajectory whose files cannot be indexed (a broken pose file, streams that
    /// disagree) and record why in `Dataset::skipped`, instead of failing the whole index.
    pub skip_damaged: bool,
}

/// A trajectory the index left out (`IndexOptions::skip_damaged`), and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Skipped {
    pub id: String,
    pub reason: String,
}

/// ", N left out as damaged: first reason" when trajectories were skipped, else nothing.
pub fn skipped_note(found: &Found) -> String {
    match found.skipped.first() {
        None => String::new(),
        Some(s) => format!(
            "; {} left out as damaged, e.g. {}: {}",
            found.skipped.len(),
            s.id,
            s.reason
        ),
    }
}

/// What a layout's index found: the trajectories, and those left out as damaged.
#[derive(Debug, Default)]
pub struct Found {
    pub trajectories: Vec<Trajectory>,
    pub skipped: Vec<Skipped>,
}

impl Found {
    /// Keeps the trajectory `id` just indexed, or, if it failed and damaged trajectories are
    /// skipped, records the error.
    ///
    /// # Errors
    /// The indexing error, unless `options.skip_damaged`.
    pub fn add(
        &mut self,
        id: &str,
        result: Result<Trajectory>,
        options: &IndexOptions,
    ) -> Result<()> {
        match result {
            Ok(t) => self.trajectories.push(t),
            Err(e) if options.skip_damaged => self.skipped.push(Skipped {
                id: id.to_string(),
                reason: e.to_string(),
            }),
            Err(e) => return Err(e),
        }
        Ok(())
    }
}

impl Default for IndexOptions {
    fn default() -> Self {
        IndexOptions {
            layout: None,
            envs: Vec::new(),
            difficulties: Vec::new(),
            trajectories: Vec::new(),
            modalities: Vec::new(),
            rate: 10.0,
            exclude: Vec::new(),
            skip_damaged: false,
        }
    }
}

impl IndexOptions {
    fn keeps_env(&self, env: &str) -> bool {
        self.envs.is_empty() || self.envs.iter().any(|e| e == env)
    }

    fn keeps_difficulty(&self, difficulty: &str) -> bool {
        self.difficulties.is_empty()
            || self
                .difficulties
                .iter()
                .any(|d| d.eq_ignore_ascii_case(difficulty))
    }

    fn keeps_trajectory(&self, id: &str) -> bool {
        let named = |t: &String| t == id || id.ends_with(&format!("/{t}"));
        (self.trajectories.is_empty() || self.trajectories.iter().any(named))
            && !self.exclude.iter().any(named)
    }

    fn keeps_modality(&self, name: &str) -> bool {
        self.modalities.is_empty() || self.modalities.iter().any(|m| m == name)
    }
}

/// An indexed dataset.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub layout: Layout,
    pub trajectories: Vec<Trajectory>,
    /// Trajectories left out as damaged (`IndexOptions::skip_damaged`).
    pub skipped: Vec<Skipped>,
    /// Seconds spent building the index.
    pub index_seconds: f64,
}

impl Dataset {
    /// Indexes the dataset at `root` (a folder, or a manifest `.json` file).
    ///
    /// # Errors
    /// `NotFound` if `root` does not exist, `Layout` if no layout is recognised or the streams
    /// of a trajectory disagree, `Parse` for unreadable pose, times or calibration files.
    pub fn open(root: &Path, options: &IndexOptions) -> Result<Dataset> {
        let started = Instant::now();
        if !root.exists() {
            return Err(LoaderError::NotFound {
                path: root.to_path_buf(),
                reason: "dataset root does not exist".into(),
            });
        }
        if !(options.rate.is_finite() && options.rate > 0.0) {
            return Err(LoaderError::config(format!(
                "rate must be positive, got {}",
                options.rate
            )));
        }
        let layout = match options.layout {
            Some(layout) => layout,
            None => detect_layout(root)?,
        };
        let found = match layout {
            Layout::TartanAir => tartanair::index(root, options)?,
            Layout::Kitti => kitti::index(root, options)?,
            Layout::Manifest => manifest::index(root, options)?,
        };
        Ok(Dataset {
            root: root.to_path_buf(),
            layout,
            trajectories: found.trajectories,
            skipped: found.skipped,
            index_seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// Indexes a manifest given as JSON `text` whose paths are relative to the folder `root`
    /// (they must stay inside it, as in a manifest file).
    ///
    /// # Errors
    /// `NotFound` if `root` is not a folder; otherwise as [`Dataset::open`] for a manifest.
    pub fn from_manifest(root: &Path, text: &str, options: &IndexOptions) -> Result<Dataset> {
        let started = Instant::now();
        if !root.is_dir() {
            return Err(LoaderError::NotFound {
                path: root.to_path_buf(),
                reason: "the root of an in-memory manifest must be an existing folder".into(),
            });
        }
        let label = root.join("<in-memory manifest>");
        let found = manifest::index_text(&label, root, text, options)?;
        Ok(Dataset {
            root: root.to_path_buf(),
            layout: Layout::Manifest,
            trajectories: found.trajectories,
            skipped: found.skipped,
            index_seconds: started.elapsed().as_secs_f64(),
        })
    }

    /// Total frames over all trajectories (of their longest stream).
    pub fn num_frames(&self) -> usize {
        self.trajectories
            .iter()
            .map(|t| t.streams.values().map(|s| s.files.len()).max().unwrap_or(0))
            .sum()
    }
}

/// Guesses the layout: a `.json` file is a manifest, a `sequences/` folder is KITTI, anything
/// with `image_left`, `Easy`/`Hard` or trajectory folders below it is TartanAir.
pub fn detect_layout(root: &Path) -> Result<Layout> {
    if root.is_file() {
        return if root.extension().is_some_and(|e| e == "json") {
            Ok(Layout::Manifest)
        } else {
            Err(LoaderError::layout(
                root,
                "a file root must be a manifest (.json)",
            ))
        };
    }
    if root.join("manifest.json").is_file() {
        return Ok(Layout::Manifest);
    }
    if root.join("sequences").is_dir() || root.file_name().is_some_and(|n| n == "sequences") {
        return Ok(Layout::Kitti);
    }
    if tartanair::looks_like(root) {
        return Ok(Layout::TartanAir);
    }
    Err(LoaderError::layout(
        root,
        "no known dataset layout (expected TartanAir ENV/{Easy,Hard}/PXXX folders, KITTI \
         sequences/, or a manifest .json)",
    ))
}

/// Sub-directories of `dir`, sorted by name (one directory listing).
pub(crate) fn list_dirs(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| LoaderError::io(dir, e))? {
        let entry = entry.map_err(|e| LoaderError::io(dir, e))?;
        // DirEntry::file_type comes from the listing itself on Linux (d_type): no stat.
        let is_dir = entry
            .file_type()
            .map(|t| t.is_dir() || (t.is_symlink() && entry.path().is_dir()))
            .unwrap_or(false);
        if is_dir {
            if let Some(name) = entry.file_name().to_str() {
                out.push((name.to_string(), entry.path()));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// File names in `dir` (one directory listing); empty if `dir` does not exist.
pub(crate) fn list_files(dir: &Path) -> Result<Vec<String>> {
    let entries = match fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(LoaderError::io(dir, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| LoaderError::io(dir, e))?;
        if let Some(name) = entry.file_name().to_str() {
            out.push(name.to_string());
        }
    }
    Ok(out)
}

/// Frame numbers of the files in `names` that look like `{digits}{suffix}` (or
/// `{digits}_{digits}{suffix}` when `pair`), sorted; a pair must be consecutive numbers.
pub(crate) fn numbered(dir: &Path, names: &[String], suffix: &str, pair: bool) -> Result<Vec<u32>> {
    let mut numbers = Vec::new();
    for name in names {
        let Some(stem) = name.strip_suffix(suffix) else {
            continue;
        };
        let first = if pair {
            let Some((a, b)) = stem.split_once('_') else {
                continue;
            };
            let (Ok(a), Ok(b)) = (a.parse::<u32>(), b.parse::<u32>()) else {
                continue;
            };
            if b != a + 1 {
                return Err(LoaderError::layout(
                    &dir.join(name),
                    "flow file does not join consecutive frames",
                ));
            }
            a
        } else {
            match stem.parse::<u32>() {
                Ok(n) if stem.bytes().all(|b| b.is_ascii_digit()) => n,
                _ => continue,
            }
        };
        numbers.push(first);
    }
    numbers.sort_unstable();
    Ok(numbers)
}

/// A stream of a numbered layout: (name, folder, file suffix, kind, whether the file names join
/// two frame numbers, as flow's `NNNNNN_MMMMMM_flow.npy`).
pub(crate) type NumberedSpec = (&'static str, &'static str, &'static str, StreamKind, bool);

/// Indexes the numbered streams of `dir` that the filters keep, one listing per folder.
/// `clock(folder, n)` is the time of frame number `n`; pairwise streams end at frame `n + 1`.
/// With `contiguous`, a gap in the numbers is a missing file.
pub(crate) fn numbered_streams(
    dir: &Path,
    specs: &[NumberedSpec],
    options: &IndexOptions,
    contiguous: bool,
    clock: &dyn Fn(&str, u32) -> Result<f64>,
) -> Result<BTreeMap<String, Stream>> {
    let mut listings: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    let mut streams = BTreeMap::new();
    for &(name, folder, suffix, kind, pair) in specs {
        if !options.keeps_modality(name) {
            continue;
        }
        if !listings.contains_key(folder) {
            listings.insert(folder, list_files(&dir.join(folder))?);
        }
        let folder_dir = dir.join(folder);
        let numbers = numbered(&folder_dir, &listings[folder], suffix, pair)?;
        if numbers.is_empty() {
            continue;
        }
        if contiguous {
            check_contiguous(&folder_dir, &numbers, suffix, pair)?;
        }
        let times: Arc<[f64]> = numbers
            .iter()
            .map(|&n| clock(folder, n))
            .collect::<Result<Vec<_>>>()?
            .into();
        let end_times: Option<Arc<[f64]>> = if pair {
            Some(
                numbers
                    .iter()
                    .map(|&n| clock(folder, n + 1))
                    .collect::<Result<Vec<_>>>()?
                    .into(),
            )
        } else {
            None
        };
        streams.insert(
            name.to_string(),
            Stream {
                kind,
                files: FileList::Numbered {
                    dir: folder_dir,
                    width: 6,
                    suffix: suffix.to_string(),
                    pair,
                    numbers,
                },
                times,
                end_times,
                derived: None,
            },
        );
    }
    Ok(streams)
}

/// Frame numbers must run 0, 1, 2, ... without gaps: a gap is a missing file.
fn check_contiguous(dir: &Path, numbers: &[u32], suffix: &str, pair: bool) -> Result<()> {
    for (i, &n) in numbers.iter().enumerate() {
        if n as usize != i {
            let name = if pair {
                format!("{i:06}_{:06}{suffix}", i + 1)
            } else {
                format!("{i:06}{suffix}")
            };
            return Err(LoaderError::NotFound {
                path: dir.join(name),
                reason: format!("frame {i} is missing from the sequence (next file is {n:06})"),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod testutil {
    //! Small on-disk fixtures for the index tests.
    use std::fs;
    use std::path::Path;

    use crate::decode::{encode_npy, encode_png};

    pub fn write_png(path: &Path, w: u32, h: u32, seed: u8) {
        let data: Vec<u8> = (0..(w * h * 3) as usize)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect();
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, encode_png(w, h, 3, &data).unwrap()).unwrap();
    }

    pub fn write_f32_npy(path: &Path, shape: &[usize], value: impl Fn(usize) -> f32) {
        let n: usize = shape.iter().product();
        let data: Vec<u8> = (0..n).flat_map(|i| value(i).to_le_bytes()).collect();
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, encode_npy(shape, "<f4", &data)).unwrap();
    }

    pub fn write_u8_npy(path: &Path, shape: &[usize], value: u8) {
        let n: usize = shape.iter().product();
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, encode_npy(shape, "|u1", &vec![value; n])).unwrap();
    }

    /// A TartanAir trajectory of `n` frames of `w x h` under `dir`.
    pub fn write_tartanair_trajectory(dir: &Path, n: usize, w: usize, h: usize) {
        let mut poses = String::new();
        for i in 0..n {
            write_png(
                &dir.join(format!("image_left/{i:06}_left.png")),
                w as u32,
                h as u32,
                i as u8,
            );
            write_f32_npy(
                &dir.join(format!("depth_left/{i:06}_left_depth.npy")),
                &[h, w],
                |p| 1.0 + (p % 7) as f32 + i as f32,
            );
            write_u8_npy(
                &dir.join(format!("seg_left/{i:06}_left_seg.npy")),
                &[h, w],
                i as u8,
            );
            if i + 1 < n {
                write_f32_npy(
                    &dir.join(format!("flow/{i:06}_{:06}_flow.npy", i + 1)),
                    &[h, w, 2],
                    |p| if p % 2 == 0 { 1.0 + i as f32 } else { -0.5 },
                );
                write_u8_npy(
                    &dir.join(format!("flow/{i:06}_{:06}_mask.npy", i + 1)),
                    &[h, w],
                    0,
                );
            }
            poses.push_str(&format!("{} 0 0 0 0 0 1\n", i as f64 * 0.5));
        }
        fs::write(dir.join("pose_left.txt"), poses).unwrap();
    }
}
