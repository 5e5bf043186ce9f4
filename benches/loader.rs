//! Criterion benches of the loader's stages: decode per format, resize, clip assembly and
//! indexing. `cargo bench` runs them; figures go to benches/RESULTS.md.

mod common;

use std::fs;
use std::hint::black_box;
use std::path::Path;
use std::sync::Arc;

use compass_loader::decode::{
    decode_bytes, decode_file_into, encode_npy, encode_png, Frame, Scratch,
};
use compass_loader::index::{Dataset, IndexOptions, StreamKind};
use compass_loader::pipeline::{ClipLoader, LoaderConfig};
use compass_loader::sample::{ClipSpec, SampleConfig};
use compass_loader::transform::{to_base, TransformConfig};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

const W: usize = 640;
const H: usize = 480;

fn decode(c: &mut Criterion) {
    let png = encode_png(W as u32, H as u32, 3, &common::rgb_image(W, H, 1)).expect("encode");
    let depth = encode_npy(
        &[H, W],
        "<f4",
        &common::f32_bytes((0..W * H).map(|p| p as f32)),
    );
    let flow = encode_npy(
        &[H, W, 2],
        "<f4",
        &common::f32_bytes((0..W * H * 2).map(|p| p as f32)),
    );
    let mut group = c.benchmark_group("decode_640x480");
    group.throughput(Throughput::Elements(1));
    group.bench_function("png_rgb8", |b| {
        b.iter(|| decode_bytes(Path::new("a.png"), black_box(&png)))
    });
    group.bench_function("npy_depth_f32", |b| {
        b.iter(|| decode_bytes(Path::new("d.npy"), black_box(&depth)))
    });
    group.bench_function("npy_flow_f32x2", |b| {
        b.iter(|| decode_bytes(Path::new("f.npy"), black_box(&flow)))
    });
    group.finish();

    // The same from files (page-cached): what reading adds to decoding.
    let dir = tempfile::tempdir().expect("tmp");
    let paths = [
        ("png_rgb8", "a.png", png),
        ("npy_depth_f32", "d.npy", depth),
        ("npy_flow_f32x2", "f.npy", flow),
    ];
    let mut group = c.benchmark_group("decode_file_640x480");
    group.throughput(Throughput::Elements(1));
    for (name, file, bytes) in paths {
        let path = dir.path().join(file);
        fs::write(&path, bytes).expect("write");
        let mut scratch = Scratch::default();
        group.bench_function(name, |b| {
            b.iter(|| decode_file_into(black_box(&path), &mut scratch).map(|f| f.height))
        });
    }
    group.finish();
}

/// A decoded RGB frame and a decoded flow frame of `w` x `h`, as the resize benches take them.
fn rgb_and_flow(w: usize, h: usize) -> (Frame, Frame) {
    let png = encode_png(w as u32, h as u32, 3, &common::rgb_image(w, h, 2)).expect("encode");
    let flow = encode_npy(
        &[h, w, 2],
        "<f4",
        &common::f32_bytes((0..w * h * 2).map(|p| (p % 13) as f32)),
    );
    (
        decode_bytes(Path::new("a.png"), &png).expect("decode"),
        decode_bytes(Path::new("f.npy"), &flow).expect("decode"),
    )
}

fn resize(c: &mut Criterion) {
    let (image, flow) = rgb_and_flow(W, H);
    let depth_bytes = encode_npy(
        &[H, W],
        "<f4",
        &common::f32_bytes((0..W * H).map(|p| p as f32)),
    );
    let depth = decode_bytes(Path::new("d.npy"), &depth_bytes).expect("decode");
    let cfg = TransformConfig {
        size: (128, 128),
        ..Default::default()
    };
    let mut group = c.benchmark_group("resize_640x480_to_128x128");
    group.throughput(Throughput::Elements(1));
    group.bench_function("rgb_area", |b| {
        b.iter(|| {
            to_base(
                Path::new("a.png"),
                black_box(&image.as_ref()),
                StreamKind::Image,
                &cfg,
            )
        })
    });
    group.bench_function("flow_area", |b| {
        b.iter(|| {
            to_base(
                Path::new("f.npy"),
                black_box(&flow.as_ref()),
                StreamKind::Flow,
                &cfg,
            )
        })
    });
    group.bench_function("depth_nearest", |b| {
        b.iter(|| {
            to_base(
                Path::new("d.npy"),
                black_box(&depth.as_ref()),
                StreamKind::Depth,
                &cfg,
            )
        })
    });
    group.finish();

    // A quarter of the frame (640x120 -> 128x32), whose source fits in a core's L2 cache where
    // a whole frame does not: four times its time against the whole frame's says what decoding
    // straight into the resize (rows filtered while still in cache) could save at most.
    let (strip, flow_strip) = rgb_and_flow(W, H / 4);
    let cfg = TransformConfig {
        size: (32, 128),
        ..Default::default()
    };
    let mut group = c.benchmark_group("resize_640x120_to_128x32");
    group.throughput(Throughput::Elements(1));
    for (name, file, frame, kind) in [
        ("rgb_area", "a.png", &strip, StreamKind::Image),
        ("flow_area", "f.npy", &flow_strip, StreamKind::Flow),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| to_base(Path::new(file), black_box(&frame.as_ref()), kind, &cfg))
        });
    }
    group.finish();
}

fn config(threads: usize) -> LoaderConfig {
    LoaderConfig {
        sample: SampleConfig {
            clip: ClipSpec {
                num_blocks: 8,
                start_step: 1,
                ..Default::default()
            },
            allow_overlap: true,
            ..Default::default()
        },
        num_threads: threads,
        ..Default::default()
    }
}

fn clips(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tmp");
    common::write_trajectory(&dir.path().join("env/Easy/P000"), 24, W, H);
    let ds = Arc::new(Dataset::open(dir.path(), &IndexOptions::default()).expect("index"));
    let mut group = c.benchmark_group("clip_batch_8x8_rgb_depth_flow_128");
    group.sample_size(10);
    group.throughput(Throughput::Elements(8));
    for threads in [1, 2] {
        let mut loader = ClipLoader::new(ds.clone(), config(threads)).expect("loader");
        group.bench_function(format!("threads_{threads}"), |b| {
            b.iter(|| match loader.next_blocking().expect("batch") {
                Some(batch) => batch,
                None => loader
                    .next_blocking()
                    .expect("batch")
                    .expect("a batch after the epoch"),
            })
        });
    }
    group.finish();
}

fn index(c: &mut Criterion) {
    // 10 trajectories x 2000 frames x 5 files per frame = 100,000 files; only the first frame
    // of each trajectory holds data (the index opens one file per trajectory).
    let dir = tempfile::tempdir().expect("tmp");
    let png = encode_png(8, 8, 3, &[0; 192]).expect("encode");
    let frames = 2000;
    for t in 0..10 {
        let traj = dir.path().join(format!("env/Easy/P{t:03}"));
        for sub in ["image_left", "depth_left", "seg_left", "flow"] {
            fs::create_dir_all(traj.join(sub)).expect("mkdir");
        }
        let mut poses = String::new();
        for i in 0..frames {
            let img = if i == 0 { png.clone() } else { Vec::new() };
            fs::write(traj.join(format!("image_left/{i:06}_left.png")), img).expect("write");
            fs::write(traj.join(format!("depth_left/{i:06}_left_depth.npy")), b"").expect("write");
            fs::write(traj.join(format!("seg_left/{i:06}_left_seg.npy")), b"").expect("write");
            if i + 1 < frames {
                fs::write(traj.join(format!("flow/{i:06}_{:06}_flow.npy", i + 1)), b"")
                    .expect("write");
                fs::write(traj.join(format!("flow/{i:06}_{:06}_mask.npy", i + 1)), b"")
                    .expect("write");
            }
            poses.push_str("0 0 0 0 0 0 1\n");
        }
        fs::write(traj.join("pose_left.txt"), poses).expect("write");
    }
    let mut group = c.benchmark_group("index_tartanair_100k_files");
    group.sample_size(10);
    group.throughput(Throughput::Elements(10 * frames as u64));
    group.bench_function("open", |b| {
        b.iter(|| Dataset::open(dir.path(), &IndexOptions::default()).expect("index"))
    });
    group.finish();
}

criterion_group!(benches, decode, resize, clips, index);
criterion_main!(benches);
