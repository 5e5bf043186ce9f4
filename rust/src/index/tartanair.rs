//! TartanAir: `ROOT/ENV/{Easy,Hard}/PXXX/` with `image_left/NNNNNN_left.png`,
//! `depth_left/NNNNNN_left_depth.npy`, `flow/NNNNNN_MMMMMM_{flow,mask}.npy`,
//! `seg_left/NNNNNN_left_seg.npy`, `pose_left.txt` (and the `_right` twins). The root may also
//! be one environment or one trajectory folder; `ENV/ENV/Easy` (how the archives unpack) works.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::text::read_tartanair_poses;
use super::{
    list_dirs, numbered_streams, probe_trajectory_size, skipped_note, Found, IndexOptions,
    Intrinsics, NumberedSpec, Stream, StreamKind, Trajectory,
};
use crate::error::{LoaderError, Result};

/// The streams of a trajectory folder: (name, folder, file suffix, kind, pair of frames).
pub(crate) const STREAMS: &[NumberedSpec] = &[
    ("rgb", "image_left", "_left.png", StreamKind::Image, false),
    (
        "depth",
        "depth_left",
        "_left_depth.npy",
        StreamKind::Depth,
        false,
    ),
    ("seg", "seg_left", "_left_seg.npy", StreamKind::Seg, false),
    ("flow", "flow", "_flow.npy", StreamKind::Flow, true),
    ("flow_mask", "flow", "_mask.npy", StreamKind::Mask, true),
    (
        "rgb_right",
        "image_right",
        "_right.png",
        StreamKind::Image,
        false,
    ),
    (
        "depth_right",
        "depth_right",
        "_right_depth.npy",
        StreamKind::Depth,
        false,
    ),
    (
        "seg_right",
        "seg_right",
        "_right_seg.npy",
        StreamKind::Seg,
        false,
    ),
];

/// TartanAir's camera (fx = fy = 320, cx = 320, cy = 240 at 640x480, a 90 degree field of
/// view), scaled to the stored size: fx = fy = W/2, cx = W/2, cy = H/2.
pub fn intrinsics(height: usize, width: usize) -> Intrinsics {
    Intrinsics {
        fx: width as f64 / 2.0,
        fy: width as f64 / 2.0,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
    }
}

fn is_trajectory_dir(dir: &Path) -> bool {
    dir.join("image_left").is_dir() || dir.join("pose_left.txt").is_file()
}

fn is_difficulty(name: &str) -> bool {
    name.eq_ignore_ascii_case("easy") || name.eq_ignore_ascii_case("hard")
}

/// Whether `root` looks like (part of) a TartanAir tree.
pub fn looks_like(root: &Path) -> bool {
    if is_trajectory_dir(root) {
        return true;
    }
    let Ok(dirs) = list_dirs(root) else {
        return false;
    };
    dirs.iter().any(|(name, path)| {
        is_difficulty(name)
            || is_trajectory_dir(path)
            || list_dirs(path)
                .map(|sub| {
                    sub.iter()
                        .any(|(n, p)| is_difficulty(n) || p.join(n).is_dir())
                })
                .unwrap_or(false)
    })
}

/// Finds trajectory folders as (env, difficulty, name, path).
fn discover(root: &Path) -> Result<Vec<(String, String, String, PathBuf)>> {
    let name_of = |p: &Path| {
        p.file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_string()
    };
    if is_trajectory_dir(root) {
        let difficulty_dir = root.parent().unwrap_or(root);
        let env_dir = difficulty_dir.parent().unwrap_or(difficulty_dir);
        return Ok(vec![(
            name_of(env_dir),
            name_of(difficulty_dir),
            name_of(root),
            root.to_path_buf(),
        )]);
    }
    let mut found = Vec::new();
    let mut add_env = |env: &str, env_dir: &Path| -> Result<()> {
        for (difficulty, diff_dir) in list_dirs(env_dir)? {
            if !is_difficulty(&difficulty) {
                continue;
            }
            for (traj, traj_dir) in list_dirs(&diff_dir)? {
                if is_trajectory_dir(&traj_dir) {
                    found.push((env.to_string(), difficulty.clone(), traj, traj_dir));
                }
            }
        }
        Ok(())
    };
    let top = list_dirs(root)?;
    if top.iter().any(|(n, _)| is_difficulty(n)) {
        add_env(&name_of(root), root)?;
    } else {
        for (env, env_dir) in top {
            // The archives unpack as ENV/ENV/Easy/...; accept both.
            let nested = env_dir.join(&env);
            if nested.is_dir() {
                add_env(&env, &nested)?;
            } else {
                add_env(&env, &env_dir)?;
            }
        }
    }
    Ok(found)
}

/// Indexes every TartanAir trajectory below `root` that the filters keep.
pub fn index(root: &Path, options: &IndexOptions) -> Result<Found> {
    let mut found = Found::default();
    for (env, difficulty, name, dir) in discover(root)? {
        let id = format!("{env}/{difficulty}/{name}");
        if !(options.keeps_env(&env)
            && options.keeps_difficulty(&difficulty)
            && options.keeps_trajectory(&id))
        {
            continue;
        }
        let result = index_trajectory(&dir, id.clone(), env, difficulty, options);
        found.add(&id, result, options)?;
    }
    if found.trajectories.is_empty() {
        return Err(LoaderError::layout(
            root,
            format!(
                "no TartanAir trajectory found (or none passed the filters){}",
                skipped_note(&found)
            ),
        ));
    }
    Ok(found)
}

fn index_trajectory(
    dir: &Path,
    id: String,
    env: String,
    difficulty: String,
    options: &IndexOptions,
) -> Result<Trajectory> {
    let rate = options.rate;
    let streams = numbered_streams(dir, STREAMS, options, true, &|_, n| Ok(n as f64 / rate))?;
    check_counts(dir, &streams)?;

    let pose_path = dir.join("pose_left.txt");
    let (poses, pose_times) = if pose_path.is_file() {
        let poses = read_tartanair_poses(&pose_path)?;
        if let Some(rgb) = streams.get("rgb").or_else(|| streams.get("depth")) {
            if poses.len() != rgb.files.len() {
                return Err(LoaderError::layout(
                    &pose_path,
                    format!(
                        "{} poses for {} frames (expected one pose per image)",
                        poses.len(),
                        rgb.files.len()
                    ),
                ));
            }
        }
        let times: Arc<[f64]> = (0..poses.len()).map(|i| i as f64 / options.rate).collect();
        (poses, times)
    } else {
        (Vec::new(), Arc::from(Vec::new()))
    };
    let size = probe_trajectory_size(&streams)?;
    Ok(Trajectory {
        id,
        env,
        difficulty,
        path: dir.to_path_buf(),
        streams,
        pose_times,
        poses,
        pose_frame: "ned".into(),
        intrinsics: size.map(|(h, w)| intrinsics(h, w)),
        size,
    })
}

/// Per-frame streams must have as many files as the RGB stream; flow one fewer.
fn check_counts(dir: &Path, streams: &BTreeMap<String, Stream>) -> Result<()> {
    let frames = streams
        .iter()
        .filter(|(_, s)| s.end_times.is_none())
        .map(|(n, s)| (n.as_str(), s.files.len()))
        .max_by_key(|&(n, c)| (n == "rgb", c));
    let Some((reference, count)) = frames else {
        return Ok(());
    };
    for (name, stream) in streams {
        let expected = if stream.end_times.is_some() {
            count.saturating_sub(1)
        } else {
            count
        };
        if stream.files.len() != expected {
            let folder = STREAMS
                .iter()
                .find(|s| s.0 == name)
                .map(|s| s.1)
                .unwrap_or(name);
            return Err(LoaderError::layout(
                &dir.join(folder),
                format!(
                    "stream {name} has {} files but {reference} has {count} frames (expected {expected})",
                    stream.files.len()
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::testutil::write_tartanair_trajectory;
    use super::super::{Dataset, IndexOptions, Layout};
    use std::fs;

    #[test]
    fn indexes_envs_difficulties_and_streams() {
        let dir = tempfile::tempdir().unwrap();
        write_tartanair_trajectory(&dir.path().join("office/Easy/P000"), 3, 8, 6);
        write_tartanair_trajectory(&dir.path().join("office/Hard/P001"), 4, 8, 6);
        // The archive's nested layout.
        write_tartanair_trajectory(&dir.path().join("ocean/ocean/Easy/P002"), 2, 8, 6);
        let ds = Dataset::open(dir.path(), &IndexOptions::default()).unwrap();
        assert_eq!(ds.layout, Layout::TartanAir);
        let ids: Vec<_> = ds.trajectories.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(
            ids,
            ["ocean/Easy/P002", "office/Easy/P000", "office/Hard/P001"]
        );
        let t = &ds.trajectories[2];
        assert_eq!(t.streams["rgb"].files.len(), 4);
        assert_eq!(t.streams["flow"].files.len(), 3);
        assert_eq!(
            t.streams["flow"].files.path(1),
            dir.path()
                .join("office/Hard/P001/flow/000001_000002_flow.npy")
        );
        assert_eq!(t.streams["flow"].end_times.as_ref().unwrap()[1], 0.2);
        assert_eq!(t.poses.len(), 4);
        assert_eq!(ds.num_frames(), 9);

        let only = IndexOptions {
            envs: vec!["office".into()],
            difficulties: vec!["hard".into()],
            modalities: vec!["rgb".into(), "flow".into()],
            ..Default::default()
        };
        let ds = Dataset::open(dir.path(), &only).unwrap();
        assert_eq!(ds.trajectories.len(), 1);
        let names: Vec<_> = ds.trajectories[0].streams.keys().cloned().collect();
        assert_eq!(names, ["flow", "rgb"]);
        let one = IndexOptions {
            trajectories: vec!["P000".into()],
            ..Default::default()
        };
        assert_eq!(
            Dataset::open(dir.path(), &one).unwrap().trajectories.len(),
            1
        );
        // A trajectory folder as the root.
        let ds = Dataset::open(
            &dir.path().join("office/Easy/P000"),
            &IndexOptions::default(),
        )
        .unwrap();
        assert_eq!(ds.trajectories[0].id, "office/Easy/P000");
    }

    #[test]
    fn disagreeing_counts_and_gaps_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let traj = dir.path().join("env/Easy/P000");
        write_tartanair_trajectory(&traj, 4, 8, 6);
        fs::remove_file(traj.join("depth_left/000003_left_depth.npy")).unwrap();
        let err = Dataset::open(dir.path(), &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("depth_left"), "{err}");
        fs::remove_file(traj.join("depth_left/000001_left_depth.npy")).unwrap();
        let err = Dataset::open(dir.path(), &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("000001_left_depth.npy"), "{err}");
        fs::remove_dir_all(traj.join("depth_left")).unwrap();
        fs::write(traj.join("pose_left.txt"), "0 0 0 0 0 0 1\n").unwrap();
        let err = Dataset::open(dir.path(), &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("pose_left.txt"), "{err}");
    }
}
