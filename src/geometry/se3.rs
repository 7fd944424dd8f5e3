//! Rigid transforms (SE(3)) with the project's conventions (METHOD.md §0).
//!
//! A transform is named after what it maps: `camera_from_lidar` maps a LiDAR point into the
//! camera frame, `p_c = R p_l + t`. Euler angles are ZYX, `R = Rz(a) Ry(b) Rx(c)`, in
//! degrees, returned as `(a, b, c)` (about z, about y, about x). In camera axes (OpenCV:
//! x right, y down, z forward) that is `(roll, yaw, pitch)`.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `a_from_b`. Thin wrapper over nalgebra's isometry, with the
/// conversions the calibration world uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Se3 {
    pub iso: Isometry3<f64>,
}

/// Why a matrix is not a rigid transform.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum Se3Error {
    #[error("the matrix has a non-finite entry")]
    NonFinite,
    #[error("the rotation part is not orthonormal (|R R^T - I| = {0:.3e}, expected < 1e-3)")]
    NotOrthonormal(f64),
    #[error("the rotation part is a reflection (det = {0:.4})")]
    Reflection(f64),
    #[error("the bottom row of a 4x4 transform must be 0 0 0 1, found {0:?}")]
    BadBottomRow([f64; 4]),
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    pub fn identity() -> Self {
        Self { iso: Isometry3::identity() }
    }

    pub fn from_parts(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Self { iso: Isometry3::from_parts(Translation3::from(translation), rotation) }
    }

    /// From a 3x3 rotation and a translation. The rotation is checked (orthonormal within
    /// 1e-3, determinant +1) and then re-orthonormalised, because calibration files carry
    /// 6-7 significant digits.
    pub fn from_rt(rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Result<Self, Se3Error> {
        if rotation.iter().chain(translation.iter()).any(|v| !v.is_finite()) {
            return Err(Se3Error::NonFinite);
        }
        let err = (rotation * rotation.transpose() - Matrix3::identity()).abs().max();
        if err > 1e-3 {
            return Err(Se3Error::NotOrthonormal(err));
        }
        let det = rotation.determinant();
        if det < 0.0 {
            return Err(Se3Error::Reflection(det));
        }
        let rot = Rotation3::from_matrix_eps(rotation, 1e-12, 100, Rotation3::identity());
        Ok(Self::from_parts(UnitQuaternion::from_rotation_matrix(&rot), *translation))
    }

    /// From a row-major 3x4 `[R | t]`.
    pub fn from_3x4_row_major(v: &[f64; 12]) -> Result<Self, Se3Error> {
        let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        Self::from_rt(&r, &Vector3::new(v[3], v[7], v[11]))
    }

    /// From a homogeneous 4x4 matrix.
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self, Se3Error> {
        let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if bottom.iter().any(|v| !v.is_finite()) {
            return Err(Se3Error::NonFinite);
        }
        let ok = bottom[0].abs() < 1e-9
            && bottom[1].abs() < 1e-9
            && bottom[2].abs() < 1e-9
            && (bottom[3] - 1.0).abs() < 1e-9;
        if !ok {
            return Err(Se3Error::BadBottomRow(bottom));
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        Self::from_rt(&r, &t)
    }

    pub fn to_matrix4(&self) -> Matrix4<f64> {
        self.iso.to_homogeneous()
    }

    /// Row-major 4x4 as nested arrays (for result files).
    pub fn to_rows(&self) -> [[f64; 4]; 4] {
        let m = self.to_matrix4();
        let mut out = [[0.0; 4]; 4];
        for (r, row) in out.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        out
    }

    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.iso.rotation.to_rotation_matrix().into_inner()
    }

    pub fn translation(&self) -> Vector3<f64> {
        self.iso.translation.vector
    }

    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.iso.rotation
    }

    /// Quaternion in the order (w, x, y, z), with w >= 0.
    pub fn quaternion_wxyz(&self) -> [f64; 4] {
        let q = self.iso.rotation.quaternion();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [s * q.w, s * q.i, s * q.j, s * q.k]
    }

    /// From a quaternion (w, x, y, z), normalised, and a translation.
    pub fn from_quaternion_wxyz(q: [f64; 4], translation: Vector3<f64>) -> Self {
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        Self::from_parts(uq, translation)
    }

    /// Axis-angle as a rotation vector (axis * angle, radians).
    pub fn rotation_vector(&self) -> Vector3<f64> {
        self.iso.rotation.scaled_axis()
    }

    pub fn from_rotation_vector(rotvec: Vector3<f64>, translation: Vector3<f64>) -> Self {
        Self::from_parts(UnitQuaternion::from_scaled_axis(rotvec), translation)
    }

    /// ZYX Euler angles `(a, b, c)` in degrees with `R = Rz(a) Ry(b) Rx(c)`.
    pub fn euler_zyx_deg(&self) -> [f64; 3] {
        // nalgebra: from_euler_angles(roll, pitch, yaw) = Rz(yaw) Ry(pitch) Rx(roll).
        let (x, y, z) = self.iso.rotation.euler_angles();
        [z.to_degrees(), y.to_degrees(), x.to_degrees()]
    }

    /// From ZYX Euler angles `(a, b, c)` in degrees, `R = Rz(a) Ry(b) Rx(c)`.
    pub fn from_euler_zyx_deg(zyx_deg: [f64; 3], translation: Vector3<f64>) -> Self {
        let [a, b, c] = zyx_deg;
        let q = UnitQuaternion::from_euler_angles(c.to_radians(), b.to_radians(), a.to_radians());
        Self::from_parts(q, translation)
    }

    /// `self * other`: first `other`, then `self` (`a_from_c = a_from_b * b_from_c`).
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 { iso: self.iso * other.iso }
    }

    pub fn inverse(&self) -> Se3 {
        Se3 { iso: self.iso.inverse() }
    }

    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.iso * Point3::from(*p)).coords
    }

    /// Geodesic rotation angle of this transform, degrees.
    pub fn angle_deg(&self) -> f64 {
        self.iso.rotation.angle().to_degrees()
    }

    /// Row-major 3x4 in f32, for hot loops over points.
    pub fn to_f32_3x4(&self) -> [f32; 12] {
        let m = self.to_matrix4();
        let mut out = [0.0f32; 12];
        for r in 0..3 {
            for c in 0..4 {
                out[r * 4 + c] = m[(r, c)] as f32;
            }
        }
        out
    }
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        self.compose(&rhs)
    }
}

/// Wrap an angle in degrees to (-180, 180].
pub fn wrap_deg(a: f64) -> f64 {
    let mut x = a % 360.0;
    if x <= -180.0 {
        x += 360.0;
    } else if x > 180.0 {
        x -= 360.0;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn rz(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }
    fn ry(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }
    fn rx(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }

    /// Catches a swapped Euler order (XYZ vs ZYX) or a sign flip in one axis.
    #[test]
    fn euler_zyx_matches_explicit_product() {
        let (a, b, c) = (20.0f64, -35.0f64, 50.0f64);
        let t = Se3::from_euler_zyx_deg([a, b, c], Vector3::zeros());
        let explicit = rz(a.to_radians()) * ry(b.to_radians()) * rx(c.to_radians());
        assert!((t.rotation_matrix() - explicit).abs().max() < 1e-12);
        let back = t.euler_zyx_deg();
        for (x, y) in back.iter().zip([a, b, c]) {
            assert!((x - y).abs() < 1e-9, "{back:?}");
        }
    }

    #[test]
    fn reflection_and_bad_rows_are_rejected() {
        let m = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
        assert!(matches!(Se3::from_rt(&m, &Vector3::zeros()), Err(Se3Error::Reflection(_))));
        let m = Matrix3::new(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        assert!(matches!(Se3::from_rt(&m, &Vector3::zeros()), Err(Se3Error::NotOrthonormal(_))));
        let mut m4 = Matrix4::identity();
        m4[(3, 0)] = 0.5;
        assert!(matches!(Se3::from_matrix4(&m4), Err(Se3Error::BadBottomRow(_))));
        m4[(3, 0)] = f64::NAN;
        assert_eq!(Se3::from_matrix4(&m4), Err(Se3Error::NonFinite));
    }

    #[test]
    fn wrap_is_half_open() {
        assert_eq!(wrap_deg(180.0), 180.0);
        assert_eq!(wrap_deg(-180.0), 180.0);
        assert!((wrap_deg(350.0) + 10.0).abs() < 1e-12);
        assert!((wrap_deg(-190.0) - 170.0).abs() < 1e-12);
    }

    fn arb_se3() -> impl Strategy<Value = Se3> {
        (-3.0f64..3.0, -3.0f64..3.0, -3.0f64..3.0, -10.0f64..10.0, -10.0f64..10.0, -10.0f64..10.0).prop_map(
            |(a, b, c, x, y, z)| Se3::from_rotation_vector(Vector3::new(a, b, c) * 0.5, Vector3::new(x, y, z)),
        )
    }

    proptest! {
        /// Round trips through every representation we write to files.
        #[test]
        fn representations_round_trip(t in arb_se3()) {
            let m = Se3::from_matrix4(&t.to_matrix4()).unwrap();
            prop_assert!((m.to_matrix4() - t.to_matrix4()).abs().max() < 1e-9);
            let q = Se3::from_quaternion_wxyz(t.quaternion_wxyz(), t.translation());
            prop_assert!((q.to_matrix4() - t.to_matrix4()).abs().max() < 1e-9);
            let e = Se3::from_euler_zyx_deg(t.euler_zyx_deg(), t.translation());
            prop_assert!((e.to_matrix4() - t.to_matrix4()).abs().max() < 1e-9);
            let r = Se3::from_rotation_vector(t.rotation_vector(), t.translation());
            prop_assert!((r.to_matrix4() - t.to_matrix4()).abs().max() < 1e-9);
        }

        /// Catches a wrong composition order or inverse.
        #[test]
        fn compose_inverse_is_identity(a in arb_se3(), b in arb_se3()) {
            let ab = a * b;
            let p = Vector3::new(1.0, -2.0, 3.0);
            let direct = a.transform_point(&b.transform_point(&p));
            prop_assert!((ab.transform_point(&p) - direct).norm() < 1e-9);
            let id = ab * ab.inverse();
            prop_assert!((id.to_matrix4() - Matrix4::identity()).abs().max() < 1e-9);
        }
    }
}
