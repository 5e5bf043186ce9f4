//! Ray casting of the scene: one primary ray per pixel, Lambertian shading with a sun (and its
//! shadow), ambient light, distance fog and a sky gradient. Depth is z-depth (along the optical
//! axis) in metres, 10 000 for the sky as in TartanAir; segmentation is the object id, 0 the sky.
//!
//! Camera: TartanAir's pinhole model and NED body frame (x forward, y right, z down). Pixel
//! (u, v), u the column, sees the ray through body direction (1, (u - cx) / fx, (v - cy) / fy):
//! pixel centres sit at integer coordinates, so reprojection is exact in the same convention.

use super::scene::{Material, Object, Scene, Shape, Texture, V3};
use crate::flow::{rotation, PoseFrame, View};
use crate::index::Intrinsics;
use crate::pose::Pose;

/// The sky's depth, as TartanAir stores it.
pub const SKY_DEPTH: f32 = 10_000.0;

/// Pinhole intrinsics and image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// TartanAir's camera scaled to `width x height`: fx = fy = W/2, cx = W/2, cy = H/2.
    pub fn tartanair(width: usize, height: usize) -> Camera {
        Camera {
            width,
            height,
            fx: width as f64 / 2.0,
            fy: width as f64 / 2.0,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// The camera as the flow geometry sees it (poses in TartanAir's NED body frame).
    pub fn view(&self) -> View {
        View {
            width: self.width,
            height: self.height,
            k: Intrinsics {
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            frame: PoseFrame::Ned,
        }
    }
}

/// One rendered frame: RGB (H x W x 3, sRGB), z-depth and segmentation (H x W).
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub seg: Vec<u8>,
}

fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn add(a: V3, b: V3, s: f64) -> V3 {
    [a[0] + b[0] * s, a[1] + b[1] * s, a[2] + b[2] * s]
}

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn mat_vec(m: &[[f64; 3]; 3], v: V3) -> V3 {
    [dot(m[0], v), dot(m[1], v), dot(m[2], v)]
}

/// A ray hit: distance parameter, surface normal (facing the ray), object.
struct Hit {
    t: f64,
    normal: V3,
    object: usize,
}

const EPS: f64 = 1e-6;

/// The nearest intersection of `o + t d` (t > EPS) with one shape.
fn intersect(shape: &Shape, o: V3, d: V3) -> Option<(f64, V3)> {
    match *shape {
        Shape::Plane { normal, offset } => {
            let denom = dot(normal, d);
            if denom.abs() < 1e-12 {
                return None;
            }
            let t = -(dot(normal, o) + offset) / denom;
            (t > EPS).then_some((t, normal))
        }
        Shape::Sphere { center, radius } => {
            let oc = sub(o, center);
            let a = dot(d, d);
            let b = dot(oc, d);
            let c = dot(oc, oc) - radius * radius;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let s = disc.sqrt();
            let t = [(-b - s) / a, (-b + s) / a]
                .into_iter()
                .find(|&t| t > EPS)?;
            let p = add(o, d, t);
            let n = sub(p, center);
            Some((t, [n[0] / radius, n[1] / radius, n[2] / radius]))
        }
        Shape::Box { center, half, yaw } => {
            let (s, c) = yaw.sin_cos();
            // Into the box frame: rotate by -yaw about z.
            let lo = sub(o, center);
            let lo = [c * lo[0] + s * lo[1], -s * lo[0] + c * lo[1], lo[2]];
            let ld = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
            let (mut axis0, mut axis1) = (0usize, 0usize);
            for a in 0..3 {
                if ld[a].abs() < 1e-15 {
                    if lo[a].abs() > half[a] {
                        return None;
                    }
                    continue;
                }
                let mut ta = (-half[a] - lo[a]) / ld[a];
                let mut tb = (half[a] - lo[a]) / ld[a];
                if ta > tb {
                    std::mem::swap(&mut ta, &mut tb);
                }
                if ta > t0 {
                    t0 = ta;
                    axis0 = a;
                }
                if tb < t1 {
                    t1 = tb;
                    axis1 = a;
                }
                if t0 > t1 {
                    return None;
                }
            }
            let (t, axis) = if t0 > EPS {
                (t0, axis0)
            } else if t1 > EPS {
                (t1, axis1)
            } else {
                return None;
            };
            let mut n = [0.0; 3];
            n[axis] = if ld[axis] > 0.0 { -1.0 } else { 1.0 };
            if t == t1 && t0 <= EPS {
                n[axis] = -n[axis]; // leaving the box from inside
            }
            // Back to the world frame: rotate by +yaw.
            Some((t, [c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]]))
        }
        Shape::Cylinder {
            x,
            y,
            radius,
            z0,
            z1,
        } => {
            let (ox, oy) = (o[0] - x, o[1] - y);
            let a = d[0] * d[0] + d[1] * d[1];
            let mut best: Option<(f64, V3)> = None;
            let mut consider = |t: f64, n: V3| {
                if t > EPS && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, n));
                }
            };
            if a > 1e-15 {
                let b = ox * d[0] + oy * d[1];
                let c = ox * ox + oy * oy - radius * radius;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let s = disc.sqrt();
                    for t in [(-b - s) / a, (-b + s) / a] {
                        let z = o[2] + t * d[2];
                        if z >= z0 && z <= z1 {
                            let (px, py) = (ox + t * d[0], oy + t * d[1]);
                            consider(t, [px / radius, py / radius, 0.0]);
                        }
                    }
                }
            }
            if d[2].abs() > 1e-15 {
                for (zc, nz) in [(z0, -1.0), (z1, 1.0)] {
                    let t = (zc - o[2]) / d[2];
                    let (px, py) = (ox + t * d[0], oy + t * d[1]);
                    if px * px + py * py <= radius * radius {
                        consider(t, [0.0, 0.0, nz]);
                    }
                }
            }
            best
        }
    }
}

/// A bounding sphere for quick rejection (`None` for unbounded planes).
fn bounds(shape: &Shape) -> Option<(V3, f64)> {
    match *shape {
        Shape::Plane { .. } => None,
        Shape::Sphere { center, radius } => Some((center, radius)),
        Shape::Box { center, half, .. } => Some((center, dot(half, half).sqrt())),
        Shape::Cylinder {
            x,
            y,
            radius,
            z0,
            z1,
        } => {
            let h = 0.5 * (z1 - z0);
            Some(([x, y, 0.5 * (z0 + z1)], (radius * radius + h * h).sqrt()))
        }
    }
}

/// A scene ready to render: objects with their bounding spheres.
pub struct Prepared {
    pub scene: Scene,
    bounds: Vec<Option<(V3, f64)>>,
}

impl Prepared {
    pub fn new(scene: Scene) -> Prepared {
        let bounds = scene.objects.iter().map(|o| bounds(&o.shape)).collect();
        Prepared { scene, bounds }
    }

    /// Objects that can be seen from `eye`: all, or those within the scene's `max_distance`
    /// (fog hides the rest), which keeps large scenes fast.
    fn visible_from(&self, eye: V3) -> Vec<usize> {
        let limit = self.scene.lighting.max_distance;
        (0..self.scene.objects.len())
            .filter(|&i| match (self.bounds[i], limit) {
                (Some((c, r)), Some(limit)) => dot(sub(c, eye), sub(c, eye)).sqrt() - r <= limit,
                _ => true,
            })
            .collect()
    }

    fn trace(&self, o: V3, d: V3, max_t: f64, objects: &[usize]) -> Option<Hit> {
        let dd = dot(d, d);
        let mut best: Option<Hit> = None;
        for &i in objects {
            let obj = &self.scene.objects[i];
            if let Some((c, r)) = self.bounds[i] {
                // Reject when the ray misses the bounding sphere.
                let oc = sub(o, c);
                let b = dot(oc, d);
                let q = dot(oc, oc) - r * r;
                if q > 0.0 && (b > 0.0 || b * b < dd * q) {
                    continue;
                }
            }
            if let Some((t, n)) = intersect(&obj.shape, o, d) {
                let limit = best.as_ref().map_or(max_t, |h| h.t);
                if t < limit {
                    best = Some(Hit {
                        t,
                        normal: n,
                        object: i,
                    });
                }
            }
        }
        best
    }

    /// Colour of the first surface along `o + t d`, its depth parameter and id.
    fn shade(&self, o: V3, d: V3, objects: &[usize]) -> ([f32; 3], f64, u8) {
        let light = &self.scene.lighting;
        let Some(hit) = self.trace(o, d, f64::INFINITY, objects) else {
            let elevation = (-d[2] / dot(d, d).sqrt()).clamp(0.0, 1.0).sqrt() as f32;
            let sky = mix(light.sky_horizon, light.sky_top, elevation);
            return (sky, f64::INFINITY, 0);
        };
        let obj: &Object = &self.scene.objects[hit.object];
        let p = add(o, d, hit.t);
        let mut n = hit.normal;
        if dot(n, d) > 0.0 {
            n = [-n[0], -n[1], -n[2]];
        }
        let albedo = texture(&obj.material, p, n);
        let lambert = dot(n, light.sun_dir).max(0.0);
        let lit = if lambert > 0.0 && light.shadows {
            let origin = add(p, n, 1e-4);
            if self.trace(origin, light.sun_dir, 1e4, objects).is_some() {
                0.0
            } else {
                lambert
            }
        } else {
            lambert
        } as f32;
        let mut c = [0f32; 3];
        for k in 0..3 {
            c[k] = albedo[k] * (light.ambient[k] + light.sun_color[k] * lit);
        }
        if light.fog_density > 0.0 {
            let dist = hit.t * dot(d, d).sqrt();
            let f = (-light.fog_density * dist).exp() as f32;
            c = mix(light.fog_color, c, f);
        }
        (c, hit.t, obj.id)
    }
}

fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Hash of a lattice point to [0, 1).
fn hash3(x: i64, y: i64, z: i64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B1_85EB_CA87)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth value noise in [0, 1].
fn value_noise(p: V3) -> f32 {
    let (fx, fy, fz) = (p[0].floor(), p[1].floor(), p[2].floor());
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let s = |t: f64| (t * t * (3.0 - 2.0 * t)) as f32;
    let (ux, uy, uz) = (s(p[0] - fx), s(p[1] - fy), s(p[2] - fz));
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let mut acc = [0f32; 2];
    for (k, dz) in [0i64, 1].into_iter().enumerate() {
        let c00 = lerp(hash3(ix, iy, iz + dz), hash3(ix + 1, iy, iz + dz), ux);
        let c10 = lerp(
            hash3(ix, iy + 1, iz + dz),
            hash3(ix + 1, iy + 1, iz + dz),
            ux,
        );
        acc[k] = lerp(c00, c10, uy);
    }
    lerp(acc[0], acc[1], uz)
}

/// The two coordinates of `p` across the surface (the axis closest to the normal dropped).
fn surface_coords(p: V3, n: V3) -> (f64, f64) {
    let (ax, ay, az) = (n[0].abs(), n[1].abs(), n[2].abs());
    if az >= ax && az >= ay {
        (p[0], p[1])
    } else if ax >= ay {
        (p[1], p[2])
    } else {
        (p[0], p[2])
    }
}

/// Albedo of a material at the world point `p` with normal `n`.
fn texture(m: &Material, p: V3, n: V3) -> [f32; 3] {
    let s = m.scale;
    match m.texture {
        Texture::Solid => m.color,
        Texture::Checker => {
            let (u, v) = surface_coords(p, n);
            let k = (u / s).floor() as i64 + (v / s).floor() as i64;
            if k.rem_euclid(2) == 0 {
                m.color
            } else {
                m.color2
            }
        }
        Texture::Stripes => {
            let (u, v) = surface_coords(p, n);
            let t = (0.5 + 0.5 * ((u + 0.3 * v) / s * std::f64::consts::TAU).sin()) as f32;
            mix(m.color, m.color2, t)
        }
        Texture::Noise => {
            let q = [p[0] / s, p[1] / s, p[2] / s];
            let t =
                0.65 * value_noise(q) + 0.35 * value_noise([q[0] * 2.7, q[1] * 2.7, q[2] * 2.7]);
            mix(m.color, m.color2, t)
        }
        Texture::Bricks => {
            let (u, v) = surface_coords(p, n);
            let row_h = 0.5 * s;
            let row = (v / row_h).floor();
            let u = u + if (row as i64).rem_euclid(2) == 1 {
                0.5 * s
            } else {
                0.0
            };
            let (fu, fv) = ((u / s).fract().abs(), (v / row_h).fract().abs());
            if fu < 0.05 || fv < 0.1 {
                m.color2
            } else {
                let shade = 0.85 + 0.3 * hash3((u / s).floor() as i64, row as i64, 7);
                [m.color[0] * shade, m.color[1] * shade, m.color[2] * shade]
            }
        }
    }
}

/// Linear [0, 1] to sRGB 8-bit.
fn to_srgb(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Renders one frame seen from `pose` (camera-to-world, NED).
pub fn render_frame(scene: &Prepared, cam: &Camera, pose: &Pose) -> RenderedFrame {
    let r = rotation(pose.q);
    let objects = scene.visible_from(pose.t);
    let (w, h) = (cam.width, cam.height);
    let mut rgb = Vec::with_capacity(w * h * 3);
    let mut depth = Vec::with_capacity(w * h);
    let mut seg = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let body = [
                1.0,
                (u as f64 - cam.cx) / cam.fx,
                (v as f64 - cam.cy) / cam.fy,
            ];
            let d = mat_vec(&r, body);
            let (c, t, id) = scene.shade(pose.t, d, &objects);
            rgb.extend(c.map(to_srgb));
            // With body x = 1 the ray parameter is the z-depth.
            depth.push(if t.is_finite() {
                (t as f32).min(SKY_DEPTH)
            } else {
                SKY_DEPTH
            });
            seg.push(id);
        }
    }
    RenderedFrame { rgb, depth, seg }
}
