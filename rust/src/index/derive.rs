//! Streams a trajectory can compute instead of reading: optical flow and its mask from depth,
//! poses and intrinsics (static scenes, as TartanAir derives its own flow). Many users fetch a
//! TartanAir trajectory's images, depth and poses but not its flow, its largest download; the
//! loader's `flow_source` decides whether flow comes from files, from depth and poses, or from
//! files where present and depth and poses elsewhere.

use std::sync::Arc;

use super::{Dataset, Stream, StreamKind, Trajectory};
use crate::flow::PoseFrame;

/// Where a loader's `flow` and `flow_mask` come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlowSource {
    /// The flow files only; a trajectory without them lacks flow.
    Files,
    /// Always derived from depth and poses, even where files exist.
    DepthPose,
    /// The files where a trajectory has them, derived from depth and poses elsewhere.
    Auto,
}

impl FlowSource {
    pub fn parse(name: &str) -> Option<FlowSource> {
        match name {
            "files" => Some(FlowSource::Files),
            "depth_pose" => Some(FlowSource::DepthPose),
            "auto" => Some(FlowSource::Auto),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            FlowSource::Files => "files",
            FlowSource::DepthPose => "depth_pose",
            FlowSource::Auto => "auto",
        }
    }
}

/// How a derived stream is computed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Derived {
    /// The depth stream whose samples i and i + 1 give sample i.
    pub depth: String,
    /// The flow mask (TartanAir's values) instead of the flow.
    pub mask: bool,
}

/// The derived streams' names and kinds.
const DERIVED: [(&str, StreamKind, bool); 2] = [
    ("flow", StreamKind::Flow, false),
    ("flow_mask", StreamKind::Mask, true),
];

/// The depth stream flow can be derived from: `depth` (else the only depth stream), when the
/// trajectory also has poses, intrinsics, its frame size and a pose convention the geometry
/// knows. `None` when flow cannot be derived. (Whether the poses cover every depth sample's
/// time is found when a sample is derived.)
pub fn derivable_flow(traj: &Trajectory) -> Option<&str> {
    if traj.poses.len() < 2 || traj.intrinsics.is_none() || traj.size.is_none() {
        return None;
    }
    PoseFrame::parse(&traj.pose_frame)?;
    let depth = match traj.streams.get_key_value("depth") {
        Some((name, s)) if s.kind == StreamKind::Depth && s.derived.is_none() => name,
        _ => {
            let mut depths = traj
                .streams
                .iter()
                .filter(|(_, s)| s.kind == StreamKind::Depth && s.derived.is_none());
            match (depths.next(), depths.next()) {
                (Some((name, _)), None) => name,
                _ => return None,
            }
        }
    };
    (traj.streams[depth].files.len() >= 2).then_some(depth.as_str())
}

/// The flow stream (or its mask, with `mask`) a trajectory can derive, if it can: sample i
/// runs from depth sample i to i + 1, and names depth file i in errors.
pub fn derived_flow_stream(traj: &Trajectory, mask: bool) -> Option<Stream> {
    let depth = derivable_flow(traj)?;
    let kind = if mask {
        StreamKind::Mask
    } else {
        StreamKind::Flow
    };
    Some(derived_stream(depth, &traj.streams[depth], mask, kind))
}

fn derived_stream(depth_name: &str, depth: &Stream, mask: bool, kind: StreamKind) -> Stream {
    let n = depth.files.len() - 1;
    Stream {
        kind,
        files: depth.files.first(n),
        times: depth.times[..n].into(),
        end_times: Some(Arc::from(&depth.times[1..])),
        derived: Some(Derived {
            depth: depth_name.to_string(),
            mask,
        }),
    }
}

/// `dataset` with flow derived wherever `source` asks for it, for the loader's `needed`
/// streams; `None` when nothing changes. With `DepthPose`, a trajectory that cannot derive flow
/// has no flow (its files are not used).
pub fn with_derived_flow(
    dataset: &Dataset,
    source: FlowSource,
    needed: &[String],
) -> Option<Dataset> {
    let wanted: Vec<_> = DERIVED
        .iter()
        .filter(|(name, _, _)| needed.iter().any(|m| m == name))
        .collect();
    if source == FlowSource::Files || wanted.is_empty() {
        return None;
    }
    let mut out = dataset.clone();
    let mut changed = false;
    for traj in &mut out.trajectories {
        let derivable = derivable_flow(traj).is_some();
        for &&(name, _, mask) in &wanted {
            let has_files = traj.streams.get(name).is_some_and(|s| s.derived.is_none());
            if source == FlowSource::Auto && has_files {
                continue;
            }
            changed = true;
            match derived_flow_stream(traj, mask).filter(|_| derivable) {
                Some(stream) => {
                    traj.streams.insert(name.to_string(), stream);
                }
                None => {
                    traj.streams.remove(name);
                }
            }
        }
    }
    changed.then_some(out)
}
