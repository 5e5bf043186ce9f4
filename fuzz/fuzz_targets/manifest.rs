//! Any bytes as a manifest beside one real PNG: indexed or an error naming the manifest (or a
//! file it lists), never a panic, and never a file outside the manifest's folder.
#![no_main]

use libfuzzer_sys::fuzz_target;

use compass_loader::{Dataset, IndexOptions};

fuzz_target!(|data: &[u8]| {
    let Ok(dir) = tempfile::tempdir() else { return };
    let root = dir.path().join("data");
    if std::fs::create_dir(&root).is_err() {
        return;
    }
    let png = compass_loader::decode::encode_png(4, 3, 3, &[9; 36]).unwrap_or_default();
    let _ = std::fs::write(root.join("a.png"), png);
    let path = root.join("manifest.json");
    if std::fs::write(&path, data).is_err() {
        return;
    }
    if let Ok(ds) = Dataset::open(&path, &IndexOptions::default()) {
        for t in &ds.trajectories {
            for s in t.streams.values() {
                for i in 0..s.files.len() {
                    assert!(s.files.path(i).starts_with(&root), "{}", s.files.path(i).display());
                }
            }
        }
    }
});
