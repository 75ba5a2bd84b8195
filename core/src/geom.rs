//! Rigid transforms and rotation helpers. Names follow `x_from_y`: `cam_from_model` maps
//! model-frame points into the camera frame (BOP's `cam_R_m2c`, `cam_t_m2c`).

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

/// A rigid transform `x ↦ R·x + t` (t in mm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Pose {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Self {
        Pose { r, t }
    }

    /// From BOP's row-major 9 rotation values and 3 translation values.
    pub fn from_bop(r: &[f64; 9], t: &[f64; 3]) -> Self {
        Pose {
            r: Matrix3::from_row_slice(r),
            t: Vector3::new(t[0], t[1], t[2]),
        }
    }

    /// From a row-major 4x4 `[R t; 0 0 0 1]` (as in `symmetries_discrete`).
    pub fn from_row_major_4x4(m: &[f64; 16]) -> Self {
        Pose {
            r: Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]),
            t: Vector3::new(m[3], m[7], m[11]),
        }
    }

    pub fn to_row_major_4x4(&self) -> [f64; 16] {
        let r = &self.r;
        let t = &self.t;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
    }

    /// Row-major rotation, as BOP writes it.
    pub fn r_row_major(&self) -> [f64; 9] {
        let r = &self.r;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
        ]
    }

    pub fn t_array(&self) -> [f64; 3] {
        [self.t.x, self.t.y, self.t.z]
    }

    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// `self ∘ other`: apply `other` first.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose {
            r: self.r * other.r,
            t: self.r * other.t + self.t,
        }
    }

    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose {
            r: rt,
            t: -(rt * self.t),
        }
    }
}

/// Rotation by `angle` (radians) about `axis` (normalised here), Rodrigues' formula.
pub fn axis_angle(axis: Vector3<f64>, angle: f64) -> Matrix3<f64> {
    Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle).into_inner()
}

/// The rotation vector (axis × angle, radians) of `r`: SO(3)'s logarithm.
pub fn so3_log(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix_unchecked(*r).scaled_axis()
}

/// The rotation of rotation vector `w`: SO(3)'s exponential.
pub fn so3_exp(w: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::from_scaled_axis(*w).into_inner()
}

/// Angle of the rotation `a⁻¹·b` in radians.
pub fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let m = a.transpose() * b;
    ((m.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// A uniformly distributed random rotation (Shoemake's method from three uniforms).
pub fn random_rotation(rng: &mut crate::rng::Rng) -> Matrix3<f64> {
    let (u1, u2, u3) = (rng.f64(), rng.f64(), rng.f64());
    let a = (1.0 - u1).sqrt();
    let b = u1.sqrt();
    let (x, y, z, w) = (
        a * (std::f64::consts::TAU * u2).sin(),
        a * (std::f64::consts::TAU * u2).cos(),
        b * (std::f64::consts::TAU * u3).sin(),
        b * (std::f64::consts::TAU * u3).cos(),
    );
    nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
        .to_rotation_matrix()
        .into_inner()
}

/// Camera-from-world rotation and translation for a camera at `eye` looking at `target`,
/// OpenCV axes (x right, y down, z forward); `up` is the world's up direction.
pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Pose {
    let z = (target - eye).normalize();
    let mut x = z.cross(&up);
    if x.norm() < 1e-9 {
        x = z.cross(&Vector3::new(1.0, 0.0, 0.0));
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    Pose { r, t: -(r * eye) }
}

/// Nearest rotation to `m` in the Frobenius sense (SVD with the sign fixed so det = +1), and
/// the Frobenius distance `‖m − R‖`.
pub fn nearest_rotation(m: &Matrix3<f64>) -> (Matrix3<f64>, f64) {
    let svd = m.svd(true, true);
    let u = svd.u.expect("svd u");
    let v_t = svd.v_t.expect("svd v_t");
    let d = (u * v_t).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    let dist = (m - r).norm();
    (r, dist)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn pose_inverse_and_compose() {
        let mut rng = Rng::new(3);
        let p = Pose::new(random_rotation(&mut rng), Vector3::new(1.0, -2.0, 30.0));
        let q = p.compose(&p.inverse());
        assert!((q.r - Matrix3::identity()).norm() < 1e-12);
        assert!(q.t.norm() < 1e-12);
        let m = p.to_row_major_4x4();
        assert_eq!(Pose::from_row_major_4x4(&m), p);
        assert_eq!(Pose::from_bop(&p.r_row_major(), &p.t_array()), p);
    }

    #[test]
    fn random_rotations_are_rotations() {
        let mut rng = Rng::new(5);
        for _ in 0..100 {
            let r = random_rotation(&mut rng);
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn nearest_rotation_projects_and_fixes_reflections() {
        let mut rng = Rng::new(9);
        let r = random_rotation(&mut rng);
        let noisy = r + Matrix3::from_fn(|_, _| 1e-3 * rng.normal());
        let (p, d) = nearest_rotation(&noisy);
        assert!((p.determinant() - 1.0).abs() < 1e-12);
        assert!((p - r).norm() < 1e-2);
        assert!(d > 0.0 && d < 1e-2);
        let reflect = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let (p2, d2) = nearest_rotation(&reflect);
        assert!((p2.determinant() - 1.0).abs() < 1e-12);
        assert!((d2 - 2.0).abs() < 1e-12);
    }

    #[test]
    fn look_at_points_z_at_target() {
        let cam = look_at(
            Vector3::new(500.0, 0.0, 300.0),
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, 1.0),
        );
        let p = cam.apply(&Vector3::zeros());
        assert!(p.x.abs() < 1e-9 && p.y.abs() < 1e-9 && p.z > 0.0);
        // World up appears as image up (negative y).
        let up = cam.apply(&Vector3::new(0.0, 0.0, 10.0)) - p;
        assert!(up.y < 0.0);
    }
}
