//! Fixtures for the criterion benches, generated with the crate's own encoders (never read
//! from a downloaded dataset).

use std::fs;
use std::path::Path;

use compass_loader::decode::{encode_npy, encode_png};

/// A 640x480-like RGB image: smooth gradients, blocks and mild noise, which compresses like a
/// rendered frame.
pub fn rgb_image(w: usize, h: usize, seed: u32) -> Vec<u8> {
    let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let noise = (state % 9) as i32 - 4;
            let block = (((x / 40) + (y / 30) + seed as usize) % 5) as i32 * 30;
            for c in 0..3 {
                let v = (x * (c + 1) / 5 + y / 3) as i32 + block + noise;
                out.push(v.clamp(0, 255) as u8);
            }
        }
    }
    out
}

pub fn f32_bytes(values: impl Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(|v| v.to_le_bytes()).collect()
}

/// Writes a TartanAir trajectory of `frames` frames (rgb, depth, flow + mask, poses).
pub fn write_trajectory(dir: &Path, frames: usize, w: usize, h: usize) {
    for sub in ["image_left", "depth_left", "flow"] {
        fs::create_dir_all(dir.join(sub)).expect("bench fixture folder");
    }
    let mut poses = String::new();
    for i in 0..frames {
        let png = encode_png(w as u32, h as u32, 3, &rgb_image(w, h, i as u32)).expect("encode");
        fs::write(dir.join(format!("image_left/{i:06}_left.png")), png).expect("write");
        let depth = f32_bytes((0..w * h).map(|p| 1.0 + (p % w) as f32 * 0.01 + i as f32));
        fs::write(
            dir.join(format!("depth_left/{i:06}_left_depth.npy")),
            encode_npy(&[h, w], "<f4", &depth),
        )
        .expect("write");
        if i + 1 < frames {
            let flow = f32_bytes((0..w * h * 2).map(|p| (p % 17) as f32 * 0.1));
            fs::write(
                dir.join(format!("flow/{i:06}_{:06}_flow.npy", i + 1)),
                encode_npy(&[h, w, 2], "<f4", &flow),
            )
            .expect("write");
        }
        poses.push_str(&format!("{i} 0 0 0 0 0 1\n"));
    }
    fs::write(dir.join("pose_left.txt"), poses).expect("write");
}
