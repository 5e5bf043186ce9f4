//! A derived stream's sample, computed in the worker thread where a file would be decoded:
//! flow (or its mask) from two depth frames and the poses at their times. The result goes
//! through the same resize, crop and flip as a flow file's, so derived and read flow agree.

use crate::align::pose_at;
use crate::decode::{decode_file_into, Frame, Pixels, PixelsRef, Scratch};
use crate::error::{LoaderError, Result};
use crate::flow::{flow_and_mask, PoseFrame, View};
use crate::index::{Derived, Stream, Trajectory};

/// One derived sample: flow (H x W x 2: u right, v down, pixels) and its mask (H x W).
pub(crate) struct DerivedFlow {
    pub flow: Vec<f32>,
    pub mask: Vec<u8>,
    pub height: usize,
    pub width: usize,
}

impl DerivedFlow {
    /// The frame a derived stream returns: its mask (with `mask`) or its flow.
    pub(super) fn into_frame(self, mask: bool) -> Frame {
        let (channels, pixels) = if mask {
            (1, Pixels::U8(self.mask))
        } else {
            (2, Pixels::F32(self.flow))
        };
        Frame {
            height: self.height,
            width: self.width,
            channels,
            pixels,
        }
    }
}

/// The flow and mask of sample `sample` of the derived `stream`.
///
/// # Errors
/// The depth files' read and decode errors; `Content` for depth that is not one float32
/// channel of the trajectory's size; `Alignment` when no pose covers a depth frame's time.
pub(crate) fn derive_flow_and_mask(
    traj: &Trajectory,
    stream: &Stream,
    how: &Derived,
    sample: usize,
    pose_tolerance: f64,
    scratch: &mut Scratch,
) -> Result<DerivedFlow> {
    let depth = traj
        .streams
        .get(&how.depth)
        .ok_or_else(|| LoaderError::Alignment {
            path: traj.path.clone(),
            reason: format!(
                "flow is derived from stream {:?}, which the trajectory lacks",
                how.depth
            ),
        })?;
    let (h, w) = traj.size.ok_or_else(|| no_camera(traj))?;
    let k = traj.intrinsics.ok_or_else(|| no_camera(traj))?;
    let frame = PoseFrame::parse(&traj.pose_frame).ok_or_else(|| no_camera(traj))?;
    let first = read_depth(depth, sample, (h, w), scratch)?;
    let second = read_depth(depth, sample + 1, (h, w), scratch)?;
    let pose = |t: f64| {
        pose_at(&traj.pose_times, &traj.poses, t, pose_tolerance).ok_or_else(|| {
            LoaderError::Alignment {
                path: depth.files.path(sample),
                reason: format!(
                    "no pose within {pose_tolerance} s of t = {t} s, so its flow cannot be derived"
                ),
            }
        })
    };
    let t1 = stream
        .end_times
        .as_ref()
        .map_or(depth.times[sample + 1], |e| e[sample]);
    let (a, b) = (pose(stream.times[sample])?, pose(t1)?);
    let view = View {
        width: w,
        height: h,
        k,
        frame,
    };
    let (flow, mask) = flow_and_mask(&view, &first, &second, &a, &b);
    Ok(DerivedFlow {
        flow,
        mask,
        height: h,
        width: w,
    })
}

fn no_camera(traj: &Trajectory) -> LoaderError {
    LoaderError::Alignment {
        path: traj.path.clone(),
        reason: "flow cannot be derived without intrinsics, a frame size and NED or camera poses"
            .into(),
    }
}

/// Depth sample `i`, which must be one float32 channel of the trajectory's size.
fn read_depth(
    depth: &Stream,
    i: usize,
    (h, w): (usize, usize),
    scratch: &mut Scratch,
) -> Result<Vec<f32>> {
    let path = depth.files.path(i);
    let frame = decode_file_into(&path, scratch)?;
    match frame.pixels {
        PixelsRef::F32(v) if frame.channels == 1 && (frame.height, frame.width) == (h, w) => Ok(v.to_vec()),
        PixelsRef::F32(_) if frame.channels == 1 => Err(LoaderError::content(
            &path,
            format!(
                "depth frame is {}x{}, but the trajectory's first frame is {h}x{w}: flow cannot be derived from it",
                frame.height, frame.width
            ),
        )),
        other => Err(LoaderError::content(
            &path,
            format!(
                "flow is derived from float32 depth in metres (one channel); this file holds {} with {} channel(s)",
                other.dtype_name(),
                frame.channels
            ),
        )),
    }
}
