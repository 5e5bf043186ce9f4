//! A manifest: one JSON file that lists, per trajectory and per stream, the files and their
//! timestamps, so that any dataset with its own clocks and rates can be read. The format is
//! documented in the README ("Manifest format"). Relative paths are relative to the manifest.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use super::text::read_text;
use super::{
    probe_trajectory_size, skipped_note, FileList, Found, IndexOptions, Intrinsics, Stream,
    StreamKind, Trajectory,
};
use crate::error::{LoaderError, Result};
use crate::pose::{normalize, Pose};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestFile {
    #[serde(default = "one")]
    version: u32,
    trajectories: Vec<ManifestTrajectory>,
}

fn one() -> u32 {
    1
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestTrajectory {
    id: String,
    #[serde(default)]
    env: String,
    #[serde(default)]
    difficulty: String,
    streams: BTreeMap<String, ManifestStream>,
    #[serde(default)]
    poses: Option<ManifestPoses>,
    #[serde(default)]
    intrinsics: Option<ManifestIntrinsics>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestStream {
    kind: String,
    files: Vec<PathBuf>,
    timestamps: Vec<f64>,
    #[serde(default)]
    end_timestamps: Option<Vec<f64>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestPoses {
    timestamps: Vec<f64>,
    /// `[tx, ty, tz, qx, qy, qz, qw]` per timestamp.
    values: Vec<[f64; 7]>,
    #[serde(default = "ned")]
    frame: String,
}

fn ned() -> String {
    "ned".into()
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestIntrinsics {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
}

/// Whether `file` stays inside the folder it is relative to: no root, drive prefix or `..`.
fn inside(file: &Path) -> bool {
    use std::path::Component;
    file.components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
}

/// Reads the manifest at `root` (a `.json` file, or a folder holding `manifest.json`).
pub fn index(root: &Path, options: &IndexOptions) -> Result<Found> {
    let path = if root.is_dir() {
        root.join("manifest.json")
    } else {
        root.to_path_buf()
    };
    let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let text = read_text(&path)?;
    index_text(&path, &base, &text, options)
}

/// Indexes the manifest `text`, whose files are relative to `base`; `path` names it in errors.
/// Lets a caller index a subset of a dataset (a split, a sample of clips) without writing a
/// manifest into the dataset's folder.
pub fn index_text(path: &Path, base: &Path, text: &str, options: &IndexOptions) -> Result<Found> {
    let path = path.to_path_buf();
    let manifest: ManifestFile = serde_json::from_str(text)
        .map_err(|e| LoaderError::parse(&path, e.line(), e.to_string()))?;
    if manifest.version != 1 {
        return Err(LoaderError::layout(
            &path,
            format!(
                "unsupported manifest version {} (expected 1)",
                manifest.version
            ),
        ));
    }
    let mut found = Found::default();
    for t in manifest.trajectories {
        if !(options.keeps_env(&t.env)
            && options.keeps_difficulty(&t.difficulty)
            && options.keeps_trajectory(&t.id))
        {
            continue;
        }
        let id = t.id.clone();
        let result = build(&path, base, t, options);
        found.add(&id, result, options)?;
    }
    if found.trajectories.is_empty() {
        return Err(LoaderError::layout(
            &path,
            format!(
                "the manifest lists no trajectory (or none passed the filters){}",
                skipped_note(&found)
            ),
        ));
    }
    Ok(found)
}

fn check_increasing(path: &Path, what: &str, times: &[f64]) -> Result<()> {
    for (i, w) in times.windows(2).enumerate() {
        if w[1] <= w[0] || w[0].is_nan() || w[1].is_nan() || !w[0].is_finite() || !w[1].is_finite()
        {
            return Err(LoaderError::layout(
                path,
                format!(
                    "{what}: timestamps must be finite and increasing (index {})",
                    i + 1
                ),
            ));
        }
    }
    Ok(())
}

fn build(
    path: &Path,
    base: &Path,
    t: ManifestTrajectory,
    options: &IndexOptions,
) -> Result<Trajectory> {
    let mut streams = BTreeMap::new();
    for (name, s) in t.streams {
        if !options.keeps_modality(&name) {
            continue;
        }
        let what = format!("trajectory {:?} stream {name:?}", t.id);
        let kind = StreamKind::parse(&s.kind).ok_or_else(|| {
            LoaderError::layout(
                path,
                format!(
                    "{what}: unknown kind {:?} (image, gray, depth, flow, mask, seg)",
                    s.kind
                ),
            )
        })?;
        if s.files.len() != s.timestamps.len() {
            return Err(LoaderError::layout(
                path,
                format!(
                    "{what}: {} files but {} timestamps",
                    s.files.len(),
                    s.timestamps.len()
                ),
            ));
        }
        check_increasing(path, &what, &s.timestamps)?;
        if let Some(ends) = &s.end_timestamps {
            if ends.len() != s.timestamps.len() {
                return Err(LoaderError::layout(
                    path,
                    format!(
                        "{what}: {} end_timestamps for {} files",
                        ends.len(),
                        s.files.len()
                    ),
                ));
            }
            if ends
                .iter()
                .zip(&s.timestamps)
                .any(|(e, s)| e <= s || e.is_nan())
            {
                return Err(LoaderError::layout(
                    path,
                    format!("{what}: each end_timestamp must come after its timestamp"),
                ));
            }
        } else if kind == StreamKind::Flow {
            return Err(LoaderError::layout(
                path,
                format!(
                    "{what}: a flow stream needs end_timestamps (the time each flow field ends)"
                ),
            ));
        }
        if let Some(bad) = s.files.iter().find(|f| !inside(f)) {
            return Err(LoaderError::layout(
                path,
                format!(
                    "{what}: file {} is outside the manifest's folder (paths must be relative, without '..')",
                    bad.display()
                ),
            ));
        }
        let files = s.files.iter().map(|f| base.join(f)).collect();
        streams.insert(
            name,
            Stream {
                kind,
                files: FileList::Explicit(files),
                times: s.timestamps.into(),
                end_times: s.end_timestamps.map(Arc::from),
                derived: None,
            },
        );
    }
    let (poses, pose_times, pose_frame) = match t.poses {
        Some(p) => {
            let what = format!("trajectory {:?} poses", t.id);
            if p.values.len() != p.timestamps.len() {
                return Err(LoaderError::layout(
                    path,
                    format!(
                        "{what}: {} values for {} timestamps",
                        p.values.len(),
                        p.timestamps.len()
                    ),
                ));
            }
            check_increasing(path, &what, &p.timestamps)?;
            let poses = p
                .values
                .iter()
                .map(|v| {
                    let q = normalize([v[3], v[4], v[5], v[6]]).ok_or_else(|| {
                        LoaderError::layout(path, format!("{what}: zero quaternion"))
                    })?;
                    Ok(Pose {
                        t: [v[0], v[1], v[2]],
                        q,
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            (poses, Arc::from(p.timestamps), p.frame)
        }
        None => (Vec::new(), Arc::from(Vec::new()), ned()),
    };
    // Probed with or without intrinsics: the loader holds every RGB and depth frame to it.
    let size = probe_trajectory_size(&streams)?;
    Ok(Trajectory {
        size,
        id: t.id,
        env: t.env,
        difficulty: t.difficulty,
        path: path.to_path_buf(),
        streams,
        pose_times,
        poses,
        pose_frame,
        intrinsics: t.intrinsics.map(|k| Intrinsics {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::super::{Dataset, IndexOptions, Layout};
    use std::fs;

    const MANIFEST: &str = r#"{
      "version": 1,
      "trajectories": [{
        "id": "run1", "env": "lab",
        "streams": {
          "rgb": {"kind": "image", "files": ["a.png", "b.png"], "timestamps": [0.0, 0.1]},
          "flow": {"kind": "flow", "files": ["f.npy"], "timestamps": [0.0], "end_timestamps": [0.1]}
        },
        "poses": {"timestamps": [0.0, 0.1], "values": [[0,0,0,0,0,0,1],[1,0,0,0,0,0,1]]},
        "intrinsics": {"fx": 100, "fy": 100, "cx": 50, "cy": 40}
      }]
    }"#;

    #[test]
    fn reads_streams_poses_and_intrinsics() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("data.json");
        fs::write(&path, MANIFEST).unwrap();
        super::super::testutil::write_png(&dir.path().join("a.png"), 100, 80, 0);
        let ds = Dataset::open(&path, &IndexOptions::default()).unwrap();
        assert_eq!(ds.trajectories[0].size, Some((80, 100)));
        assert_eq!(ds.layout, Layout::Manifest);
        let t = &ds.trajectories[0];
        assert_eq!(t.streams["rgb"].files.path(1), dir.path().join("b.png"));
        assert_eq!(t.poses[1].t, [1.0, 0.0, 0.0]);
        assert_eq!(t.intrinsics.unwrap().cx, 50.0);
    }

    #[test]
    fn an_in_memory_manifest_is_relative_to_its_root_and_stays_inside() {
        let dir = tempfile::tempdir().unwrap();
        super::super::testutil::write_png(&dir.path().join("a.png"), 100, 80, 0);
        let ds = Dataset::from_manifest(dir.path(), MANIFEST, &IndexOptions::default()).unwrap();
        assert_eq!(ds.layout, Layout::Manifest);
        assert_eq!(
            ds.trajectories[0].streams["rgb"].files.path(0),
            dir.path().join("a.png")
        );
        let escaping = MANIFEST.replace("\"b.png\"", "\"../b.png\"");
        let err =
            Dataset::from_manifest(dir.path(), &escaping, &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("outside"), "{err}");
        let missing = dir.path().join("nope");
        let err = Dataset::from_manifest(&missing, MANIFEST, &IndexOptions::default()).unwrap_err();
        assert!(err.to_string().contains("nope"), "{err}");
    }

    #[test]
    fn bad_manifests_name_the_file_and_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.json");
        fs::write(&path, MANIFEST.replace("[0.0, 0.1]}", "[0.1, 0.0]}")).unwrap();
        let err = Dataset::open(&path, &IndexOptions::default()).unwrap_err();
        assert!(
            err.to_string().contains("m.json") && err.to_string().contains("increasing"),
            "{err}"
        );
        fs::write(&path, MANIFEST.replace(", \"end_timestamps\": [0.1]", "")).unwrap();
        assert!(Dataset::open(&path, &IndexOptions::default())
            .unwrap_err()
            .to_string()
            .contains("end_timestamps"));
        fs::write(&path, "{\"trajectories\": [}").unwrap();
        assert!(Dataset::open(&path, &IndexOptions::default())
            .unwrap_err()
            .to_string()
            .contains("m.json:1"));
    }

    #[test]
    fn files_outside_the_manifest_folder_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.json");
        for bad in ["../secret.png", "/etc/passwd.png", "sub/../../x.png"] {
            fs::write(&path, MANIFEST.replace("\"b.png\"", &format!("{bad:?}"))).unwrap();
            let err = Dataset::open(&path, &IndexOptions::default())
                .unwrap_err()
                .to_string();
            assert!(
                err.contains("m.json") && err.contains("outside the manifest"),
                "{err}"
            );
        }
        assert!(
            super::inside(std::path::Path::new("./a/b.png"))
                && !super::inside(std::path::Path::new("a/../../b.png"))
        );
    }
}
