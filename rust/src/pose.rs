//! Rigid poses: translation + unit quaternion (scalar last, as TartanAir writes them), the
//! conversion from a 3x4 matrix (KITTI) and spherical interpolation.

/// A camera pose in its dataset's world frame: `t = [tx, ty, tz]`, `q = [qx, qy, qz, qw]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub t: [f64; 3],
    pub q: [f64; 4],
}

impl Pose {
    /// The 7 numbers in TartanAir's order: `tx ty tz qx qy qz qw`.
    pub fn to_array(&self) -> [f64; 7] {
        [
            self.t[0], self.t[1], self.t[2], self.q[0], self.q[1], self.q[2], self.q[3],
        ]
    }

    /// A pose from a 3x4 row-major `[R | t]` (KITTI). The rotation need not be exactly
    /// orthonormal; the quaternion is normalised.
    pub fn from_matrix_3x4(m: &[f64; 12]) -> Option<Pose> {
        let (r00, r01, r02) = (m[0], m[1], m[2]);
        let (r10, r11, r12) = (m[4], m[5], m[6]);
        let (r20, r21, r22) = (m[8], m[9], m[10]);
        let trace = r00 + r11 + r22;
        // Shepperd's method: divide by the largest of the four candidates for stability.
        let q = if trace > 0.0 {
            let s = (trace + 1.0).sqrt() * 2.0;
            [(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, 0.25 * s]
        } else if r00 > r11 && r00 > r22 {
            let s = (1.0 + r00 - r11 - r22).sqrt() * 2.0;
            [0.25 * s, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s]
        } else if r11 > r22 {
            let s = (1.0 + r11 - r00 - r22).sqrt() * 2.0;
            [(r01 + r10) / s, 0.25 * s, (r12 + r21) / s, (r02 - r20) / s]
        } else {
            let s = (1.0 + r22 - r00 - r11).sqrt() * 2.0;
            [(r02 + r20) / s, (r12 + r21) / s, 0.25 * s, (r10 - r01) / s]
        };
        let q = normalize(q)?;
        Some(Pose {
            t: [m[3], m[7], m[11]],
            q,
        })
    }
}

/// `q / |q|`, or `None` for a zero or non-finite quaternion.
pub fn normalize(q: [f64; 4]) -> Option<[f64; 4]> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    Some([q[0] / n, q[1] / n, q[2] / n, q[3] / n])
}

/// Interpolates between two poses at fraction `u` in [0, 1]: linear in translation, slerp
/// (shortest arc) in rotation.
pub fn interpolate(a: &Pose, b: &Pose, u: f64) -> Pose {
    let t = [
        a.t[0] + (b.t[0] - a.t[0]) * u,
        a.t[1] + (b.t[1] - a.t[1]) * u,
        a.t[2] + (b.t[2] - a.t[2]) * u,
    ];
    Pose {
        t,
        q: slerp(a.q, b.q, u),
    }
}

/// Spherical linear interpolation of unit quaternions along the shorter arc.
pub fn slerp(a: [f64; 4], b: [f64; 4], u: f64) -> [f64; 4] {
    let mut dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
    let mut b = b;
    if dot < 0.0 {
        dot = -dot;
        b = [-b[0], -b[1], -b[2], -b[3]];
    }
    let (wa, wb) = if dot > 0.9995 {
        // Nearly parallel: linear interpolation is exact to rounding and avoids 0/0.
        (1.0 - u, u)
    } else {
        let theta = dot.acos();
        let s = theta.sin();
        (((1.0 - u) * theta).sin() / s, (u * theta).sin() / s)
    };
    let q = [
        wa * a[0] + wb * b[0],
        wa * a[1] + wb * b[1],
        wa * a[2] + wb * b[2],
        wa * a[3] + wb * b[3],
    ];
    normalize(q).unwrap_or(a)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_to_quaternion_about_z() {
        let a = std::f64::consts::FRAC_PI_2;
        let m = [
            a.cos(),
            -a.sin(),
            0.0,
            1.0,
            a.sin(),
            a.cos(),
            0.0,
            2.0,
            0.0,
            0.0,
            1.0,
            3.0,
        ];
        let p = Pose::from_matrix_3x4(&m).unwrap();
        let h = (0.5f64).sqrt();
        for (x, y) in p.q.iter().zip([0.0, 0.0, h, h]) {
            assert!((x - y).abs() < 1e-12);
        }
        assert_eq!(p.t, [1.0, 2.0, 3.0]);
    }

    #[test]
    fn slerp_halfway_is_half_the_angle() {
        let id = [0.0, 0.0, 0.0, 1.0];
        let h = (0.5f64).sqrt();
        let z90 = [0.0, 0.0, h, h];
        let q = slerp(id, z90, 0.5);
        let angle = 2.0 * q[3].acos();
        assert!((angle - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        // The shorter arc is taken even when the second quaternion has the opposite sign.
        let q2 = slerp(id, [0.0, 0.0, -h, -h], 0.5);
        for (x, y) in q.iter().zip(q2) {
            assert!((x - y).abs() < 1e-12);
        }
    }
}
