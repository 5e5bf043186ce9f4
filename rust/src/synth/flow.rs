//! Exact optical flow and its mask from depth and the two poses: each pixel's 3-D point is
//! reprojected into the next frame. Mask values as TartanAir's: 0 valid, 10 occluded in the
//! next frame (a depth test against its depth), 100 out of view.

use super::render::{mat_t_vec, mat_vec, rotation, Camera};
use crate::pose::Pose;

pub const MASK_VALID: u8 = 0;
pub const MASK_OCCLUDED: u8 = 10;
pub const MASK_OUT_OF_VIEW: u8 = 100;

/// Where pixel (u, v) at z-depth `z` of the camera at `a` lands in the camera at `b`:
/// (u', v', depth in b), or `None` behind the camera.
pub fn reproject(
    cam: &Camera,
    a: &Pose,
    b: &Pose,
    u: f64,
    v: f64,
    z: f64,
) -> Option<(f64, f64, f64)> {
    let (ra, rb) = (rotation(a.q), rotation(b.q));
    let body = [z, z * (u - cam.cx) / cam.fx, z * (v - cam.cy) / cam.fy];
    let world = mat_vec(&ra, body);
    let world = [world[0] + a.t[0], world[1] + a.t[1], world[2] + a.t[2]];
    let p = mat_t_vec(
        &rb,
        [world[0] - b.t[0], world[1] - b.t[1], world[2] - b.t[2]],
    );
    if p[0] <= 1e-9 {
        return None;
    }
    Some((
        cam.cx + cam.fx * p[1] / p[0],
        cam.cy + cam.fy * p[2] / p[0],
        p[0],
    ))
}

/// Flow (H x W x 2: u right, v down, pixels) from frame `a` to `b`, and its mask.
pub fn flow_and_mask(
    cam: &Camera,
    depth_a: &[f32],
    depth_b: &[f32],
    a: &Pose,
    b: &Pose,
) -> (Vec<f32>, Vec<u8>) {
    let (w, h) = (cam.width, cam.height);
    let mut flow = Vec::with_capacity(w * h * 2);
    let mut mask = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let z = depth_a[v * w + u] as f64;
            match reproject(cam, a, b, u as f64, v as f64, z) {
                None => {
                    flow.extend([0.0, 0.0]);
                    mask.push(MASK_OUT_OF_VIEW);
                }
                Some((u2, v2, z2)) => {
                    flow.extend([(u2 - u as f64) as f32, (v2 - v as f64) as f32]);
                    let inside =
                        u2 >= -0.5 && v2 >= -0.5 && u2 < w as f64 - 0.5 && v2 < h as f64 - 0.5;
                    mask.push(if !inside {
                        MASK_OUT_OF_VIEW
                    } else {
                        // Occluded when all four pixels around the landing point see
                        // something nearer (1 % + 5 cm slack): one pixel alone would flag
                        // steep surfaces (the ground near the horizon) by grid rounding.
                        let (u0, v0) = (u2.floor().max(0.0) as usize, v2.floor().max(0.0) as usize);
                        let mut farthest = 0f64;
                        for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            let (qu, qv) = ((u0 + du).min(w - 1), (v0 + dv).min(h - 1));
                            farthest = farthest.max(depth_b[qv * w + qu] as f64);
                        }
                        if farthest < z2 * 0.99 - 0.05 {
                            MASK_OCCLUDED
                        } else {
                            MASK_VALID
                        }
                    });
                }
            }
        }
    }
    (flow, mask)
}
