//! Pinhole cameras in OpenCV convention (x right, y down, z forward) and
//! camera-to-world poses.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::{Error, Result};

/// Pinhole intrinsics of an image of `width` x `height` pixels.
/// Pixel (u, v) has its centre at coordinates (u, v).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl Intrinsics {
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: usize, height: usize) -> Result<Self> {
        let k = Intrinsics { fx, fy, cx, cy, width, height };
        k.validate()?;
        Ok(k)
    }

    /// ScanNet-like intrinsics (the depth camera of ScanNet, 640x480), scaled to the size asked for.
    pub fn scannet_like(width: usize, height: usize) -> Self {
        let sx = width as f64 / 640.0;
        let sy = height as f64 / 480.0;
        Intrinsics {
            fx: 577.87 * sx,
            fy: 577.87 * sy,
            cx: (319.5 + 0.5) * sx - 0.5,
            cy: (239.5 + 0.5) * sy - 0.5,
            width,
            height,
        }
    }

    pub fn validate(&self) -> Result<()> {
        let ok = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite()) && self.fx > 0.0 && self.fy > 0.0;
        if !ok {
            return Err(Error::invalid(format!(
                "intrinsics must be finite with fx, fy > 0, got fx={} fy={} cx={} cy={}",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(Error::invalid(format!(
                "image size must be between 1x1 and 16384x16384, got {}x{}",
                self.width, self.height
            )));
        }
        Ok(())
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Direction (z = 1) of the ray through pixel coordinates (u, v).
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }
}

/// A camera-to-world rigid transform.
pub type Pose = Isometry3<f64>;

/// Builds a pose from a row-major 4x4 matrix, refusing non-finite or non-rigid ones.
pub fn pose_from_matrix(m: &Matrix4<f64>) -> Result<Pose> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid("pose has non-finite entries"));
    }
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-6 {
        return Err(Error::invalid(format!("pose's last row must be [0, 0, 0, 1], got {bottom:?}")));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let orth = (r.transpose() * r - Matrix3::identity()).abs().max();
    if orth > 1e-4 || r.determinant() < 0.0 {
        return Err(Error::invalid(format!(
            "pose is not rigid: its rotation part deviates from orthonormal by {orth:.2e} (det {:.4})",
            r.determinant()
        )));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), rot))
}

/// A camera at `eye` looking along `forward` with world z up (OpenCV camera axes).
pub fn look_along(eye: Point3<f64>, forward: Vector3<f64>) -> Pose {
    let f = forward.normalize();
    let up = Vector3::z();
    let right = f.cross(&up).normalize();
    let down = f.cross(&right);
    let r = Matrix3::from_columns(&[right, down, f]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::from(eye.coords), rot)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_along_has_opencv_axes() {
        let pose = look_along(Point3::new(1.0, 2.0, 1.5), Vector3::new(1.0, 0.0, 0.0));
        // Camera z is the viewing direction, camera y points down, camera x to the right (-y world).
        let z = pose.rotation * Vector3::z();
        let y = pose.rotation * Vector3::y();
        let x = pose.rotation * Vector3::x();
        assert!((z - Vector3::x()).norm() < 1e-12);
        assert!((y + Vector3::z()).norm() < 1e-12);
        assert!((x + Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn non_rigid_pose_is_refused() {
        let mut m = Matrix4::identity();
        m[(0, 0)] = 2.0;
        assert!(pose_from_matrix(&m).unwrap_err().to_string().contains("not rigid"));
        let mut m = Matrix4::identity();
        m[(1, 3)] = f64::NAN;
        assert!(pose_from_matrix(&m).is_err());
        let p = pose_from_matrix(&look_along(Point3::origin(), Vector3::y()).to_homogeneous()).unwrap();
        assert!((p.rotation * Vector3::z() - Vector3::y()).norm() < 1e-9);
    }

    #[test]
    fn scannet_like_scales_principal_point() {
        let k = Intrinsics::scannet_like(320, 240);
        assert!((k.cx - 159.5).abs() < 1e-9 && (k.cy - 119.5).abs() < 1e-9);
        assert!((k.fx - 577.87 / 2.0).abs() < 1e-9);
    }
}
