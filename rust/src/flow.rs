//! Optical flow and its mask from depth and two poses, for static scenes: each pixel's 3-D
//! point is reprojected into the next frame. This is how TartanAir derives its flow, how the
//! built-in world writes its exact flow files, and how the loader derives flow for a trajectory
//! that has depth and poses but no flow files (`flow_source`). Mask values are TartanAir's:
//! 0 valid, 10 occluded in the next frame (a depth test against its depth), 100 out of view.

use crate::index::Intrinsics;
use crate::pose::Pose;

pub const MASK_VALID: u8 = 0;
pub const MASK_OCCLUDED: u8 = 10;
pub const MASK_OUT_OF_VIEW: u8 = 100;

/// How a pose's body frame is laid out: TartanAir's `ned` (x forward, y right, z down) or the
/// optical `camera` frame (x right, y down, z forward; KITTI).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseFrame {
    Ned,
    Camera,
}

impl PoseFrame {
    pub fn parse(name: &str) -> Option<PoseFrame> {
        match name {
            "ned" => Some(PoseFrame::Ned),
            "camera" => Some(PoseFrame::Camera),
            _ => None,
        }
    }
}

/// A pinhole camera of `width x height` pixels and how its poses are written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub width: usize,
    pub height: usize,
    pub k: Intrinsics,
    pub frame: PoseFrame,
}

/// The rotation matrix (body to world) of a unit quaternion `[x, y, z, w]`.
pub fn rotation(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The rigid motion from the body frame of pose `a` to that of pose `b`: `p_b = r p_a + t`.
struct Relative {
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

impl Relative {
    fn new(a: &Pose, b: &Pose) -> Relative {
        let (ra, rb) = (rotation(a.q), rotation(b.q));
        // r = rb^T ra, t = rb^T (ta - tb).
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, cell) in row.iter_mut().enumerate() {
                *cell = (0..3).map(|k| rb[k][i] * ra[k][j]).sum();
            }
        }
        let d = [a.t[0] - b.t[0], a.t[1] - b.t[1], a.t[2] - b.t[2]];
        let t = [0, 1, 2].map(|i| (0..3).map(|k| rb[k][i] * d[k]).sum());
        Relative { r, t }
    }

    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        [0, 1, 2]
            .map(|i| self.r[i][0] * p[0] + self.r[i][1] * p[1] + self.r[i][2] * p[2] + self.t[i])
    }
}

/// (forward, right, down) of a body-frame point.
fn optical(frame: PoseFrame, p: [f64; 3]) -> [f64; 3] {
    match frame {
        PoseFrame::Ned => p,
        PoseFrame::Camera => [p[2], p[0], p[1]],
    }
}

fn body(frame: PoseFrame, forward: f64, right: f64, down: f64) -> [f64; 3] {
    match frame {
        PoseFrame::Ned => [forward, right, down],
        PoseFrame::Camera => [right, down, forward],
    }
}

/// Where pixel (u, v) at z-depth `z` of the camera at `a` lands in the camera at `b`:
/// (u', v', depth in b), or `None` behind the camera.
pub fn reproject(
    view: &View,
    a: &Pose,
    b: &Pose,
    u: f64,
    v: f64,
    z: f64,
) -> Option<(f64, f64, f64)> {
    project(view, &Relative::new(a, b), u, v, z)
}

fn project(view: &View, rel: &Relative, u: f64, v: f64, z: f64) -> Option<(f64, f64, f64)> {
    let k = &view.k;
    let p = body(view.frame, z, z * (u - k.cx) / k.fx, z * (v - k.cy) / k.fy);
    let [fwd, right, down] = optical(view.frame, rel.apply(p));
    if fwd <= 1e-9 {
        return None;
    }
    Some((k.cx + k.fx * right / fwd, k.cy + k.fy * down / fwd, fwd))
}

/// Flow (H x W x 2: u right, v down, pixels) from frame `a` to `b`, and its mask. `depth_a`
/// and `depth_b` are z-depths of `view`'s size, row-major.
pub fn flow_and_mask(
    view: &View,
    depth_a: &[f32],
    depth_b: &[f32],
    a: &Pose,
    b: &Pose,
) -> (Vec<f32>, Vec<u8>) {
    let (w, h) = (view.width, view.height);
    let k = &view.k;
    let rel = Relative::new(a, b);
    // A pixel's point in b's optical axes (forward, right, down) is linear in its unit-depth
    // ray (1, (u - cx) / fx, (v - cy) / fy): p = z (e_f + x e_r + y e_d) + t. Precomputing the
    // columns and the ray coordinates leaves one division per pixel (divisions dominated).
    let column = |f: f64, r: f64, d: f64| {
        let p = rel.apply(body(view.frame, f, r, d));
        optical(
            view.frame,
            [p[0] - rel.t[0], p[1] - rel.t[1], p[2] - rel.t[2]],
        )
    };
    let (e_f, e_r, e_d) = (
        column(1.0, 0.0, 0.0),
        column(0.0, 1.0, 0.0),
        column(0.0, 0.0, 1.0),
    );
    let t = optical(view.frame, rel.t);
    let xs: Vec<f64> = (0..w).map(|u| (u as f64 - k.cx) / k.fx).collect();
    let mut flow = vec![0f32; w * h * 2];
    let mut mask = vec![MASK_VALID; w * h];
    // One row's landing points and depths in b: computed without branches first (so that the
    // compiler can vectorise it), then masked.
    let (mut lu, mut lv, mut lz) = (vec![0f64; w], vec![0f64; w], vec![0f64; w]);
    for v in 0..h {
        let y = (v as f64 - k.cy) / k.fy;
        let row = [0, 1, 2].map(|i| e_f[i] + y * e_d[i]);
        let depths = &depth_a[v * w..(v + 1) * w];
        project_row_dispatch(
            &xs,
            depths,
            RowGeometry { row, e_r, t, k },
            &mut lu,
            &mut lv,
            &mut lz,
        );
        let flow_row = &mut flow[2 * v * w..2 * (v + 1) * w];
        let mask_row = &mut mask[v * w..(v + 1) * w];
        for u in 0..w {
            let (u2, v2, fwd) = (lu[u], lv[u], lz[u]);
            if fwd <= 1e-9 {
                mask_row[u] = MASK_OUT_OF_VIEW;
                continue;
            }
            flow_row[2 * u] = (u2 - u as f64) as f32;
            flow_row[2 * u + 1] = (v2 - v as f64) as f32;
            mask_row[u] = landing_mask(depth_b, w, h, u2, v2, fwd);
        }
    }
    (flow, mask)
}

/// One row's projection: a pixel's point in b is p = z (row + x e_r) + t.
#[derive(Clone, Copy)]
struct RowGeometry<'a> {
    row: [f64; 3],
    e_r: [f64; 3],
    t: [f64; 3],
    k: &'a Intrinsics,
}

/// The landing points (u', v') and depths in b of one row of pixels.
#[inline(always)]
fn project_row(
    xs: &[f64],
    depths: &[f32],
    g: RowGeometry<'_>,
    lu: &mut [f64],
    lv: &mut [f64],
    lz: &mut [f64],
) {
    let RowGeometry { row, e_r, t, k } = g;
    for ((((&x, &z), u2), v2), fwd) in xs
        .iter()
        .zip(depths)
        .zip(lu.iter_mut())
        .zip(lv.iter_mut())
        .zip(lz.iter_mut())
    {
        let z = z as f64;
        let f = z * (row[0] + x * e_r[0]) + t[0];
        let inv = 1.0 / f;
        *u2 = k.cx + k.fx * (z * (row[1] + x * e_r[1]) + t[1]) * inv;
        *v2 = k.cy + k.fy * (z * (row[2] + x * e_r[2]) + t[2]) * inv;
        *fwd = f;
    }
}

/// `project_row` in AVX2 (four lanes) where the CPU has it. FMA stays off, so both paths round
/// alike: the built-in world writes the same bytes on every machine.
fn project_row_dispatch(
    xs: &[f64],
    depths: &[f32],
    g: RowGeometry<'_>,
    lu: &mut [f64],
    lv: &mut [f64],
    lz: &mut [f64],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, the only feature the function is compiled for.
        unsafe { project_row_avx2(xs, depths, g, lu, lv, lz) };
        return;
    }
    project_row(xs, depths, g, lu, lv, lz);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn project_row_avx2(
    xs: &[f64],
    depths: &[f32],
    g: RowGeometry<'_>,
    lu: &mut [f64],
    lv: &mut [f64],
    lz: &mut [f64],
) {
    project_row(xs, depths, g, lu, lv, lz);
}

/// TartanAir's mask value of a point landing at (u2, v2) at depth `fwd` in frame b.
#[inline(always)]
fn landing_mask(depth_b: &[f32], w: usize, h: usize, u2: f64, v2: f64, fwd: f64) -> u8 {
    if !(u2 >= -0.5 && v2 >= -0.5 && u2 < w as f64 - 0.5 && v2 < h as f64 - 0.5) {
        return MASK_OUT_OF_VIEW;
    }
    // Occluded when all four pixels around the landing point see something nearer (1 % + 5 cm
    // slack): one pixel alone would flag steep surfaces (the ground near the horizon) by grid
    // rounding. (Truncation is the floor here: a point left of 0 is clamped to 0 either way.)
    let (u0, v0) = (u2.max(0.0) as usize, v2.max(0.0) as usize);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let farthest = depth_b[v0 * w + u0]
        .max(depth_b[v0 * w + u1])
        .max(depth_b[v1 * w + u0])
        .max(depth_b[v1 * w + u1]) as f64;
    if farthest < fwd * 0.99 - 0.05 {
        MASK_OCCLUDED
    } else {
        MASK_VALID
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(frame: PoseFrame) -> View {
        View {
            width: 8,
            height: 6,
            k: Intrinsics {
                fx: 4.0,
                fy: 4.0,
                cx: 4.0,
                cy: 3.0,
            },
            frame,
        }
    }

    #[test]
    fn a_sideways_step_shifts_a_wall_by_focal_times_step_over_depth() {
        // A wall 2 m ahead, the camera moves 0.5 m to its right: the image moves left by
        // fx * 0.5 / 2 = 1 pixel, in both pose conventions.
        let depth = vec![2.0f32; 48];
        let still = Pose {
            t: [0.0; 3],
            q: [0.0, 0.0, 0.0, 1.0],
        };
        for (frame, step) in [
            (PoseFrame::Ned, [0.0, 0.5, 0.0]),
            (PoseFrame::Camera, [0.5, 0.0, 0.0]),
        ] {
            let moved = Pose {
                t: step,
                q: still.q,
            };
            let (flow, mask) = flow_and_mask(&view(frame), &depth, &depth, &still, &moved);
            let i = 3 * 8 + 4;
            assert!(
                (flow[2 * i] + 1.0).abs() < 1e-6 && flow[2 * i + 1].abs() < 1e-6,
                "{frame:?}"
            );
            assert_eq!(mask[i], MASK_VALID);
            // The left column leaves the view.
            assert_eq!(mask[3 * 8], MASK_OUT_OF_VIEW);
        }
    }

    #[test]
    fn the_avx2_rows_round_as_the_portable_ones() {
        let k = Intrinsics {
            fx: 320.0,
            fy: 320.0,
            cx: 320.0,
            cy: 240.0,
        };
        let xs: Vec<f64> = (0..37).map(|u| (u as f64 - k.cx) / k.fx).collect();
        let depths: Vec<f32> = (0..37)
            .map(|i| 0.5 + (i * 7919 % 101) as f32 * 0.37)
            .collect();
        let (row, e_r, t) = ([0.99, 0.01, -0.02], [0.03, 0.98, 0.01], [0.1, -0.2, 0.05]);
        let run = |avx2: bool| {
            let (mut u, mut v, mut z) = (vec![0.0; 37], vec![0.0; 37], vec![0.0; 37]);
            let g = RowGeometry { row, e_r, t, k: &k };
            if avx2 {
                project_row_dispatch(&xs, &depths, g, &mut u, &mut v, &mut z);
            } else {
                project_row(&xs, &depths, g, &mut u, &mut v, &mut z);
            }
            [u, v, z].map(|c| c.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
        };
        assert_eq!(run(true), run(false));
    }

    #[test]
    fn a_point_behind_a_nearer_surface_is_occluded() {
        let still = Pose {
            t: [0.0; 3],
            q: [0.0, 0.0, 0.0, 1.0],
        };
        let depth_a = vec![5.0f32; 48];
        let depth_b = vec![1.0f32; 48];
        let (_, mask) = flow_and_mask(&view(PoseFrame::Ned), &depth_a, &depth_b, &still, &still);
        assert!(mask.iter().all(|&m| m == MASK_OCCLUDED));
    }
}
