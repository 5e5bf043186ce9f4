//! KITTI odometry: `ROOT/sequences/XX/image_{0,1,2,3}/NNNNNN.png`, `times.txt`, `calib.txt`,
//! and `ROOT/poses/XX.txt` (3x4 row-major camera-to-world, camera frame). A `flow/` folder with
//! TartanAir-style `NNNNNN_MMMMMM_flow.npy` (and `_mask.npy`) files is indexed too: the built-in
//! odometry set writes one.

use std::path::Path;
use std::sync::Arc;

use super::text::{read_kitti_poses, read_kitti_projection, read_times};
use super::{
    list_dirs, numbered_streams, probe_trajectory_size, skipped_note, Found, IndexOptions,
    Intrinsics, NumberedSpec, StreamKind, Trajectory,
};
use crate::error::{LoaderError, Result};

const STREAMS: &[NumberedSpec] = &[
    ("gray", "image_0", ".png", StreamKind::Gray, false),
    ("gray_right", "image_1", ".png", StreamKind::Gray, false),
    ("rgb", "image_2", ".png", StreamKind::Image, false),
    ("rgb_right", "image_3", ".png", StreamKind::Image, false),
    ("flow", "flow", "_flow.npy", StreamKind::Flow, true),
    ("flow_mask", "flow", "_mask.npy", StreamKind::Mask, true),
];

/// Indexes every KITTI sequence below `root` that the filters keep.
pub fn index(root: &Path, options: &IndexOptions) -> Result<Found> {
    let (sequences, poses_dir) = if root.file_name().is_some_and(|n| n == "sequences") {
        (
            root.to_path_buf(),
            root.parent().unwrap_or(root).join("poses"),
        )
    } else {
        (root.join("sequences"), root.join("poses"))
    };
    let mut found = Found::default();
    for (name, dir) in list_dirs(&sequences)? {
        if !(options.keeps_env("kitti") && options.keeps_trajectory(&name)) {
            continue;
        }
        let result = index_sequence(&dir, &name, &poses_dir, options);
        found.add(&name, result, options)?;
    }
    if found.trajectories.is_empty() {
        return Err(LoaderError::layout(
            &sequences,
            format!(
                "no KITTI sequence found (or none passed the filters){}",
                skipped_note(&found)
            ),
        ));
    }
    Ok(found)
}

fn index_sequence(
    dir: &Path,
    name: &str,
    poses_dir: &Path,
    options: &IndexOptions,
) -> Result<Trajectory> {
    let times_path = dir.join("times.txt");
    let clock: Option<Vec<f64>> = if times_path.is_file() {
        Some(read_times(&times_path)?)
    } else {
        None
    };
    let rate = options.rate;
    let at = |folder: &str, n: u32| -> Result<f64> {
        match &clock {
            Some(c) => c.get(n as usize).copied().ok_or_else(|| {
                LoaderError::layout(
                    &times_path,
                    format!("{} timestamps, but {folder} has frame {n:06}", c.len()),
                )
            }),
            None => Ok(n as f64 / rate),
        }
    };
    let streams = numbered_streams(dir, STREAMS, options, false, &at)?;

    let calib_path = dir.join("calib.txt");
    let intrinsics = if calib_path.is_file() {
        let p = match read_kitti_projection(&calib_path, "P2")? {
            Some(p) => Some(p),
            None => read_kitti_projection(&calib_path, "P0")?,
        };
        p.map(|p| Intrinsics {
            fx: p[0],
            cx: p[2],
            fy: p[5],
            cy: p[6],
        })
    } else {
        None
    };

    let pose_path = poses_dir.join(format!("{name}.txt"));
    let (poses, pose_times) = if pose_path.is_file() {
        let poses = read_kitti_poses(&pose_path)?;
        let frames = clock
            .as_ref()
            .map(|c| c.len())
            .or_else(|| streams.values().map(|s| s.files.len()).max())
            .unwrap_or(0);
        if poses.len() != frames {
            return Err(LoaderError::layout(
                &pose_path,
                format!("{} poses for {frames} frames", poses.len()),
            ));
        }
        let times: Arc<[f64]> = match &clock {
            Some(c) => c.clone().into(),
            None => (0..poses.len()).map(|i| i as f64 / options.rate).collect(),
        };
        (poses, times)
    } else {
        (Vec::new(), Arc::from(Vec::new()))
    };

    let size = probe_trajectory_size(&streams)?;
    Ok(Trajectory {
        size,
        id: name.to_string(),
        env: "kitti".into(),
        difficulty: String::new(),
        path: dir.to_path_buf(),
        streams,
        pose_times,
        poses,
        pose_frame: "camera".into(),
        intrinsics,
    })
}

#[cfg(test)]
mod tests {
    use super::super::testutil::{write_f32_npy, write_png};
    use super::super::{Dataset, IndexOptions, Layout};
    use std::fs;

    #[test]
    fn indexes_sequences_times_calib_and_poses() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("sequences/09");
        for i in 0..3 {
            write_png(&seq.join(format!("image_2/{i:06}.png")), 6, 4, i as u8);
        }
        write_f32_npy(&seq.join("flow/000000_000001_flow.npy"), &[4, 6, 2], |_| {
            0.5
        });
        fs::write(seq.join("times.txt"), "0.0\n0.1036\n0.2072\n").unwrap();
        fs::write(
            seq.join("calib.txt"),
            "P0: 700 0 600 0 0 700 180 0 0 0 1 0\nP2: 707 0 601 46 0 707 183 0 0 0 1 0\n",
        )
        .unwrap();
        fs::create_dir_all(dir.path().join("poses")).unwrap();
        let mut poses = String::new();
        for i in 0..3 {
            poses.push_str(&format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", i as f64));
        }
        fs::write(dir.path().join("poses/09.txt"), poses).unwrap();

        let ds = Dataset::open(dir.path(), &IndexOptions::default()).unwrap();
        assert_eq!(ds.layout, Layout::Kitti);
        let t = &ds.trajectories[0];
        assert_eq!(t.id, "09");
        assert_eq!(t.streams["rgb"].times[2], 0.2072);
        assert_eq!(t.streams["flow"].end_times.as_ref().unwrap()[0], 0.1036);
        let k = t.intrinsics.unwrap();
        assert_eq!((k.fx, k.cx, k.cy), (707.0, 601.0, 183.0));
        assert_eq!(t.poses[2].t, [0.0, 0.0, 2.0]);
        assert_eq!(t.pose_frame, "camera");

        fs::write(dir.path().join("poses/09.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        let err = Dataset::open(dir.path(), &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("09.txt"), "{err}");
    }
}
