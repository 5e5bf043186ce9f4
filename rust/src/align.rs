//! Time alignment: every frame of a clip is taken on the anchor stream's clock, and each other
//! stream contributes the sample that the policy matches to that time. Pure functions.
//!
//! Policies for point streams (images, depth, segmentation):
//! - `exact`: a sample whose time equals the anchor time within [`EXACT_EPSILON`] seconds;
//! - `nearest`: the nearest sample within the tolerance (default: half the anchor's median
//!   frame period);
//! - `previous`: the latest sample at or before the anchor time, at most the tolerance old
//!   (default: the stream's own median period), which suits a stream at a lower rate.
//!
//! Interval streams (flow from t to t') match when their start is within the tolerance of the
//! anchor frame's time and their end within the tolerance of the next anchor frame's time.
//! A frame with any unmatched stream is unmatched; clips that contain one are skipped (and
//! counted by the sampler), never filled with a wrong sample.

use crate::error::{LoaderError, Result};
use crate::index::Trajectory;
use crate::pose::{interpolate, Pose};

/// Two times closer than this (seconds) are equal for the `exact` policy.
pub const EXACT_EPSILON: f64 = 1e-6;

/// How a point stream's samples are matched to anchor times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AlignPolicy {
    Exact,
    Nearest,
    Previous,
}

impl AlignPolicy {
    pub fn parse(name: &str) -> Option<AlignPolicy> {
        Some(match name {
            "exact" => AlignPolicy::Exact,
            "nearest" => AlignPolicy::Nearest,
            "previous" => AlignPolicy::Previous,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            AlignPolicy::Exact => "exact",
            AlignPolicy::Nearest => "nearest",
            AlignPolicy::Previous => "previous",
        }
    }
}

/// Alignment settings of a loader.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignOptions {
    pub policy: AlignPolicy,
    /// Seconds; `None` picks the policy's default (see the module docs).
    pub tolerance: Option<f64>,
}

impl Default for AlignOptions {
    fn default() -> Self {
        AlignOptions {
            policy: AlignPolicy::Nearest,
            tolerance: None,
        }
    }
}

/// The median gap between consecutive times, or `None` for fewer than two.
pub fn median_period(times: &[f64]) -> Option<f64> {
    if times.len() < 2 {
        return None;
    }
    let mut gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    Some(gaps[gaps.len() / 2])
}

/// The index of the sample of `times` (sorted) nearest to `t`, if within `tol`.
fn nearest(times: &[f64], t: f64, tol: f64) -> Option<u32> {
    let i = times.partition_point(|&x| x < t);
    let mut best: Option<(usize, f64)> = None;
    for j in [i.wrapping_sub(1), i] {
        if let Some(&x) = times.get(j) {
            let d = (x - t).abs();
            if d <= tol && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((j, d));
            }
        }
    }
    best.map(|(j, _)| j as u32)
}

/// For each anchor time, the matched sample index of a point stream, by `policy`.
pub fn match_points(
    anchor: &[f64],
    times: &[f64],
    policy: AlignPolicy,
    tol: f64,
) -> Vec<Option<u32>> {
    anchor
        .iter()
        .map(|&t| match policy {
            AlignPolicy::Exact => nearest(times, t, EXACT_EPSILON),
            AlignPolicy::Nearest => nearest(times, t, tol),
            AlignPolicy::Previous => {
                let i = times.partition_point(|&x| x <= t + EXACT_EPSILON);
                (i > 0 && t - times[i - 1] <= tol + EXACT_EPSILON).then(|| (i - 1) as u32)
            }
        })
        .collect()
}

/// For each anchor frame `f`, the interval sample that starts at `anchor[f]` and ends at
/// `anchor[f + 1]`, each within `tol`.
pub fn match_intervals(anchor: &[f64], starts: &[f64], ends: &[f64], tol: f64) -> Vec<Option<u32>> {
    (0..anchor.len())
        .map(|f| {
            let next = *anchor.get(f + 1)?;
            let j = nearest(starts, anchor[f], tol)?;
            ((ends[j as usize] - next).abs() <= tol).then_some(j)
        })
        .collect()
}

/// The pose at time `t`: slerp between the bracketing samples; the end pose within `tol` of
/// either end; `None` further out.
pub fn pose_at(times: &[f64], poses: &[Pose], t: f64, tol: f64) -> Option<Pose> {
    let (first, last) = (*times.first()?, *times.last()?);
    if t <= first {
        return (first - t <= tol).then_some(poses[0]);
    }
    if t >= last {
        return (t - last <= tol).then(|| poses[poses.len() - 1]);
    }
    let i = times.partition_point(|&x| x <= t);
    let (t0, t1) = (times[i - 1], times[i]);
    Some(interpolate(&poses[i - 1], &poses[i], (t - t0) / (t1 - t0)))
}

/// A trajectory's streams matched onto its anchor stream's frames.
#[derive(Debug, Clone)]
pub struct AlignedTrajectory {
    /// Anchor frame times.
    pub times: std::sync::Arc<[f64]>,
    /// Per requested stream (in the loader's order), the sample index at each anchor frame.
    pub matches: Vec<Vec<Option<u32>>>,
    /// Whether every stream matched at each anchor frame.
    pub frame_ok: Vec<bool>,
    /// Tolerance used for poses (half the anchor period).
    pub pose_tolerance: f64,
}

/// Aligns `streams` of `traj` onto `anchor`.
///
/// # Errors
/// `Alignment` if the anchor or a stream is missing from the trajectory.
pub fn align_trajectory(
    traj: &Trajectory,
    anchor: &str,
    streams: &[String],
    options: &AlignOptions,
) -> Result<AlignedTrajectory> {
    let missing = |name: &str| LoaderError::Alignment {
        path: traj.path.clone(),
        reason: format!(
            "trajectory {} has no stream {name:?} (it has: {})",
            traj.id,
            traj.streams.keys().cloned().collect::<Vec<_>>().join(", ")
        ),
    };
    let anchor_stream = traj.streams.get(anchor).ok_or_else(|| missing(anchor))?;
    let times = anchor_stream.times.clone();
    let period = median_period(&times).unwrap_or(1.0);
    let mut matches = Vec::with_capacity(streams.len());
    for name in streams {
        let stream = traj.streams.get(name).ok_or_else(|| missing(name))?;
        let m = if name == anchor {
            (0..times.len() as u32).map(Some).collect()
        } else if let Some(ends) = &stream.end_times {
            let tol = options.tolerance.unwrap_or(0.5 * period);
            match_intervals(&times, &stream.times, ends, tol)
        } else {
            let tol = options.tolerance.unwrap_or(match options.policy {
                AlignPolicy::Previous => median_period(&stream.times).unwrap_or(period),
                _ => 0.5 * period,
            });
            match_points(&times, &stream.times, options.policy, tol)
        };
        matches.push(m);
    }
    let frame_ok = (0..times.len())
        .map(|f| matches.iter().all(|m| m[f].is_some()))
        .collect();
    Ok(AlignedTrajectory {
        times,
        matches,
        frame_ok,
        pose_tolerance: 0.5 * period,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_with_jitter_and_tolerance() {
        let anchor = [0.0, 0.1, 0.2, 0.3];
        let jittered = [0.003, 0.098, 0.26, 0.301];
        let m = match_points(&anchor, &jittered, AlignPolicy::Nearest, 0.02);
        assert_eq!(m, vec![Some(0), Some(1), None, Some(3)]);
        let exact = match_points(&anchor, &[0.0, 0.1000000001, 0.25], AlignPolicy::Exact, 1.0);
        assert_eq!(exact, vec![Some(0), Some(1), None, None]);
    }

    #[test]
    fn half_rate_stream_by_policy() {
        let anchor: Vec<f64> = (0..6).map(|i| i as f64 * 0.1).collect();
        let half: Vec<f64> = (0..3).map(|i| i as f64 * 0.2).collect();
        assert_eq!(
            match_points(&anchor, &half, AlignPolicy::Exact, 0.0),
            vec![Some(0), None, Some(1), None, Some(2), None]
        );
        assert_eq!(
            match_points(&anchor, &half, AlignPolicy::Previous, 0.2),
            vec![Some(0), Some(0), Some(1), Some(1), Some(2), Some(2)]
        );
        // Nearest within half the anchor period leaves the in-between frames unmatched.
        assert_eq!(
            match_points(&anchor, &half, AlignPolicy::Nearest, 0.05),
            vec![Some(0), None, Some(1), None, Some(2), None]
        );
    }

    #[test]
    fn intervals_match_start_and_end() {
        let anchor = [0.0, 0.1, 0.2, 0.3];
        let starts = [0.0, 0.1, 0.2];
        let ends = [0.1, 0.2, 0.35];
        let m = match_intervals(&anchor, &starts, &ends, 0.01);
        // The last anchor frame has no successor; the third interval ends too late.
        assert_eq!(m, vec![Some(0), Some(1), None, None]);
    }

    #[test]
    fn poses_are_interpolated_with_slerp() {
        let h = (0.5f64).sqrt();
        let poses = [
            Pose {
                t: [0.0, 0.0, 0.0],
                q: [0.0, 0.0, 0.0, 1.0],
            },
            Pose {
                t: [2.0, 0.0, 0.0],
                q: [0.0, 0.0, h, h],
            },
        ];
        let p = pose_at(&[0.0, 1.0], &poses, 0.5, 0.1).unwrap();
        assert!((p.t[0] - 1.0).abs() < 1e-12);
        assert!((2.0 * p.q[3].acos() - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        assert!(pose_at(&[0.0, 1.0], &poses, 1.5, 0.1).is_none());
        assert_eq!(pose_at(&[0.0, 1.0], &poses, 1.05, 0.1).unwrap().t[0], 2.0);
    }
}
