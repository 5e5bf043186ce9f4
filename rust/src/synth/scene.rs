//! The scene description the renderer reads: analytic primitives with solid procedural
//! materials, a sun, ambient light, fog and a sky gradient. Built in Python
//! (`compass.synth.scenes`) and passed as JSON. World frame: NED (x north, y east, z down), so
//! "up" is -z and the ground is the plane z = 0.

use serde::Deserialize;

use crate::error::{LoaderError, Result};

/// A 3-vector.
pub type V3 = [f64; 3];

/// Procedural textures, evaluated at the 3-D hit point (solid textures move with geometry).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum Texture {
    Solid,
    Checker,
    Stripes,
    Noise,
    Bricks,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    pub texture: Texture,
    /// Base colour, linear RGB in [0, 1].
    pub color: [f32; 3],
    /// Second colour of the pattern.
    #[serde(default)]
    pub color2: [f32; 3],
    /// Pattern period in metres.
    #[serde(default = "one")]
    pub scale: f64,
}

fn one() -> f64 {
    1.0
}

/// Primitive shapes. Boxes may turn about the vertical axis (`yaw`, radians); cylinders stand
/// upright.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Shape {
    /// Points p with `normal . p + offset = 0`.
    Plane {
        normal: V3,
        offset: f64,
    },
    Sphere {
        center: V3,
        radius: f64,
    },
    Box {
        center: V3,
        half: V3,
        #[serde(default)]
        yaw: f64,
    },
    /// Upright cylinder: axis through (x, y) from z0 to z1 (z0 < z1).
    Cylinder {
        x: f64,
        y: f64,
        radius: f64,
        z0: f64,
        z1: f64,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
    /// Segmentation id of the object (0 is the sky).
    pub id: u8,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Lighting {
    /// Direction towards the sun (normalised on load).
    pub sun_dir: V3,
    pub sun_color: [f32; 3],
    pub ambient: [f32; 3],
    pub sky_top: [f32; 3],
    pub sky_horizon: [f32; 3],
    pub fog_color: [f32; 3],
    /// Fog extinction per metre (0: none).
    pub fog_density: f64,
    #[serde(default = "yes")]
    pub shadows: bool,
    /// Objects farther than this (metres) from the camera are not drawn; pair it with fog
    /// dense enough to hide them. `None` draws everything.
    #[serde(default)]
    pub max_distance: Option<f64>,
}

fn yes() -> bool {
    true
}

/// Finite and above zero (NaN is not).
fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub objects: Vec<Object>,
    pub lighting: Lighting,
}

impl Scene {
    /// Parses and checks a scene from JSON.
    ///
    /// # Errors
    /// `Config` naming the problem when the JSON does not describe a valid scene.
    pub fn from_json(text: &str) -> Result<Scene> {
        let mut scene: Scene = serde_json::from_str(text)
            .map_err(|e| LoaderError::config(format!("scene JSON: {e}")))?;
        let sun = scene.lighting.sun_dir;
        let n = (sun[0] * sun[0] + sun[1] * sun[1] + sun[2] * sun[2]).sqrt();
        if !positive(n) {
            return Err(LoaderError::config(
                "scene: sun_dir must be a non-zero vector",
            ));
        }
        scene.lighting.sun_dir = [sun[0] / n, sun[1] / n, sun[2] / n];
        for (i, o) in scene.objects.iter_mut().enumerate() {
            let bad = |what: &str| LoaderError::config(format!("scene object {i}: {what}"));
            match &mut o.shape {
                Shape::Plane { normal, .. } => {
                    let n = (normal[0] * normal[0] + normal[1] * normal[1] + normal[2] * normal[2])
                        .sqrt();
                    if !positive(n) {
                        return Err(bad("plane normal must be non-zero"));
                    }
                    *normal = [normal[0] / n, normal[1] / n, normal[2] / n];
                }
                Shape::Sphere { radius, .. } if !positive(*radius) => {
                    return Err(bad("radius must be positive"))
                }
                Shape::Box { half, .. } if !half.iter().all(|h| positive(*h)) => {
                    return Err(bad("box half sizes must be positive"))
                }
                Shape::Cylinder { radius, z0, z1, .. } if !(positive(*radius) && *z0 < *z1) => {
                    return Err(bad("cylinder needs radius > 0 and z0 < z1"))
                }
                _ => {}
            }
            if !positive(o.material.scale) {
                return Err(bad("material scale must be positive"));
            }
        }
        Ok(scene)
    }
}
