//! Any bytes as a pose list (TartanAir or KITTI), a `times.txt` or a `calib.txt`: parsed or
//! an error naming the file, never a panic. The first byte picks the parser.
#![no_main]

use libfuzzer_sys::fuzz_target;

use compass_loader::index::text;

fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else { return };
    let Ok(dir) = tempfile::tempdir() else { return };
    let path = dir.path().join("file.txt");
    if std::fs::write(&path, body).is_err() {
        return;
    }
    let named = |e: compass_loader::LoaderError| assert!(e.to_string().contains("file.txt"), "{e}");
    match which % 4 {
        0 => text::read_tartanair_poses(&path).map(|_| ()).unwrap_or_else(named),
        1 => text::read_kitti_poses(&path).map(|_| ()).unwrap_or_else(named),
        2 => text::read_times(&path).map(|_| ()).unwrap_or_else(named),
        _ => text::read_kitti_projection(&path, "P2").map(|_| ()).unwrap_or_else(named),
    }
});
