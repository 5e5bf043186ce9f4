//! Readers for the small text files of the layouts: pose lists, timestamps, calibration.

use std::path::Path;

use crate::error::{LoaderError, Result};
use crate::pose::{normalize, Pose};

/// Reads a text file, naming it in the error: a regular file only, within the file-size limit
/// (a pose file that is a FIFO would block the index forever).
pub fn read_text(path: &Path) -> Result<String> {
    let mut bytes = crate::page_buf::PageBuf::default();
    crate::decode::read_into(path, &mut bytes)?;
    match std::str::from_utf8(bytes.as_slice()) {
        Ok(text) => Ok(text.to_owned()),
        Err(e) => Err(LoaderError::parse(
            path,
            1,
            format!("not UTF-8 text (byte {})", e.valid_up_to()),
        )),
    }
}

/// Non-blank lines with their 1-based line numbers, each split into finite floats.
fn float_rows(path: &Path, text: &str) -> Result<Vec<(usize, Vec<f64>)>> {
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut values = Vec::new();
        for token in line.split_whitespace() {
            let v: f64 = token
                .parse()
                .map_err(|_| LoaderError::parse(path, i + 1, format!("not a number: {token:?}")))?;
            if !v.is_finite() {
                return Err(LoaderError::parse(
                    path,
                    i + 1,
                    format!("non-finite value {token}"),
                ));
            }
            values.push(v);
        }
        rows.push((i + 1, values));
    }
    Ok(rows)
}

/// TartanAir poses: `tx ty tz qx qy qz qw` per line.
pub fn read_tartanair_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = read_text(path)?;
    float_rows(path, &text)?
        .into_iter()
        .map(|(line, v)| {
            if v.len() != 7 {
                return Err(LoaderError::parse(
                    path,
                    line,
                    format!(
                        "expected 7 numbers (tx ty tz qx qy qz qw), found {}",
                        v.len()
                    ),
                ));
            }
            let q = normalize([v[3], v[4], v[5], v[6]])
                .ok_or_else(|| LoaderError::parse(path, line, "zero quaternion"))?;
            Ok(Pose {
                t: [v[0], v[1], v[2]],
                q,
            })
        })
        .collect()
}

/// KITTI poses: 12 numbers per line, a 3x4 row-major `[R | t]`.
pub fn read_kitti_poses(path: &Path) -> Result<Vec<Pose>> {
    let text = read_text(path)?;
    float_rows(path, &text)?
        .into_iter()
        .map(|(line, v)| {
            let m: [f64; 12] = v.as_slice().try_into().map_err(|_| {
                LoaderError::parse(
                    path,
                    line,
                    format!("expected 12 numbers (3x4 matrix), found {}", v.len()),
                )
            })?;
            Pose::from_matrix_3x4(&m)
                .ok_or_else(|| LoaderError::parse(path, line, "degenerate rotation"))
        })
        .collect()
}

/// One time (seconds) per line, strictly increasing.
pub fn read_times(path: &Path) -> Result<Vec<f64>> {
    let text = read_text(path)?;
    let rows = float_rows(path, &text)?;
    let mut times = Vec::with_capacity(rows.len());
    for (line, v) in rows {
        if v.len() != 1 {
            return Err(LoaderError::parse(
                path,
                line,
                "expected one timestamp per line",
            ));
        }
        if let Some(&last) = times.last() {
            if v[0] <= last {
                return Err(LoaderError::parse(path, line, "timestamps must increase"));
            }
        }
        times.push(v[0]);
    }
    Ok(times)
}

/// KITTI `calib.txt`: `P0: 12 numbers` ... Returns the 3x4 projection of `label`, if present.
pub fn read_kitti_projection(path: &Path, label: &str) -> Result<Option<[f64; 12]>> {
    let text = read_text(path)?;
    for (i, line) in text.lines().enumerate() {
        let Some((name, rest)) = line.split_once(':') else {
            continue;
        };
        if name.trim() != label {
            continue;
        }
        let values: Vec<f64> = rest
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| LoaderError::parse(path, i + 1, format!("bad number in {label}")))?;
        let m: [f64; 12] = values.as_slice().try_into().map_err(|_| {
            LoaderError::parse(
                path,
                i + 1,
                format!("{label} needs 12 numbers, found {}", values.len()),
            )
        })?;
        return Ok(Some(m));
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    #[test]
    fn pose_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("pose_left.txt");
        fs::write(&p, "0 0 0 0 0 0 1\n1 2 3 0 0 0\n").unwrap();
        let err = read_tartanair_poses(&p).unwrap_err();
        assert!(err.to_string().contains("pose_left.txt:2"), "{err}");
        fs::write(&p, "0 0 0 0 0 0 1\n1 2 x 0 0 0 1\n").unwrap();
        assert!(read_tartanair_poses(&p).is_err());
        fs::write(&p, "0 0 0 0 0 0 2\n").unwrap();
        assert_eq!(read_tartanair_poses(&p).unwrap()[0].q, [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn times_must_increase() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("times.txt");
        fs::write(&p, "0.0\n0.1\n0.1\n").unwrap();
        assert!(read_times(&p)
            .unwrap_err()
            .to_string()
            .contains("times.txt:3"));
    }

    #[test]
    fn calib_projection() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        fs::write(
            &p,
            "P0: 1 0 2 0 0 3 4 0 0 0 1 0\nP2: 7 0 6 0 0 7 5 0 0 0 1 0\n",
        )
        .unwrap();
        let m = read_kitti_projection(&p, "P2").unwrap().unwrap();
        assert_eq!((m[0], m[2], m[5], m[6]), (7.0, 6.0, 7.0, 5.0));
        assert!(read_kitti_projection(&p, "P3").unwrap().is_none());
    }
}
