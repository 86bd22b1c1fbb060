//! Rigid transforms between the nuScenes frames (sensor, ego, global), on nalgebra `Isometry3<f64>`.
//!
//! Calibrations and poses are composed in `f64` and applied to `f32` points at the end.
//! Names follow `target_from_source` and compose right to left:
//! `global_from_lidar = global_from_ego * ego_from_lidar`.
//! nuScenes quaternions are `[w, x, y, z]` (pyquaternion order).

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};

use crate::error::{Error, Result};

/// Builds a rigid transform from a nuScenes `translation` and `rotation` (`[w, x, y, z]`).
///
/// The quaternion is normalised. A zero or non-finite quaternion yields NaNs; use
/// [`try_isometry_from_wxyz`] for untrusted input.
pub fn isometry_from_wxyz(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Isometry3<f64> {
    let [w, x, y, z] = rotation_wxyz;
    let rotation = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    Isometry3::from_parts(
        Translation3::new(translation[0], translation[1], translation[2]),
        rotation,
    )
}

/// Like [`isometry_from_wxyz`], but refuses a quaternion that is zero, non-finite, or far from unit norm
/// (|norm - 1| > 1e-3), and a non-finite translation.
pub fn try_isometry_from_wxyz(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Result<Isometry3<f64>> {
    let norm = rotation_wxyz.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() || (norm - 1.0).abs() > 1e-3 {
        return Err(Error::BadQuaternion { wxyz: rotation_wxyz });
    }
    if let Some(bad) = translation.iter().find(|v| !v.is_finite()) {
        return Err(Error::NotRigid {
            reason: "non-finite translation",
            deviation: *bad,
        });
    }
    Ok(isometry_from_wxyz(translation, rotation_wxyz))
}

/// The rotation of `iso` as a nuScenes `[w, x, y, z]` quaternion (with `w >= 0`).
pub fn wxyz_from_rotation(rotation: &UnitQuaternion<f64>) -> [f64; 4] {
    let q = rotation.quaternion();
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    [s * q.w, s * q.i, s * q.j, s * q.k]
}

/// Yaw (rad, in `(-pi, pi]`) of a rotation: `atan2` of the rotated +x axis, as nuScenes `quaternion_yaw`.
pub fn yaw_from_rotation(rotation: &UnitQuaternion<f64>) -> f64 {
    let x_axis = rotation * Vector3::x();
    x_axis.y.atan2(x_axis.x)
}

/// A rotation of `yaw_rad` about +z (counter-clockwise seen from above).
pub fn rotation_from_yaw(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_rad)
}

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_angle(angle_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = angle_rad.rem_euclid(two_pi);
    if a > std::f64::consts::PI {
        a -= two_pi;
    }
    a
}

/// The homogeneous 4x4 matrix of a rigid transform (`[R t; 0 0 0 1]`).
pub fn matrix4_from_isometry(iso: &Isometry3<f64>) -> Matrix4<f64> {
    iso.to_homogeneous()
}

/// Converts a homogeneous 4x4 matrix back into a rigid transform.
///
/// Fails when the last row is not `0 0 0 1`, the upper-left 3x3 block is not orthonormal with determinant +1
/// (tolerance 1e-6), or an entry is non-finite.
pub fn isometry_from_matrix4(m: &Matrix4<f64>) -> Result<Isometry3<f64>> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::NotRigid {
            reason: "non-finite entry",
            deviation: f64::NAN,
        });
    }
    let last_row_dev = m[(3, 0)].abs() + m[(3, 1)].abs() + m[(3, 2)].abs() + (m[(3, 3)] - 1.0).abs();
    if last_row_dev > 1e-9 {
        return Err(Error::NotRigid {
            reason: "last row is not 0 0 0 1",
            deviation: last_row_dev,
        });
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let ortho_dev = (r.transpose() * r - Matrix3::identity()).abs().max();
    if ortho_dev > 1e-6 {
        return Err(Error::NotRigid {
            reason: "rotation block is not orthonormal",
            deviation: ortho_dev,
        });
    }
    let det = r.determinant();
    if (det - 1.0).abs() > 1e-6 {
        return Err(Error::NotRigid {
            reason: "rotation block has determinant != 1",
            deviation: det - 1.0,
        });
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Isometry3::from_parts(t, rotation))
}

/// An `f32` copy of a calibration (cast after composing in `f64`).
pub fn isometry_f32(iso: &Isometry3<f64>) -> Isometry3<f32> {
    iso.cast::<f32>()
}

/// Applies `target_from_source` to one `f32` point, computing in `f64`.
pub fn transform_point(target_from_source: &Isometry3<f64>, p: &Point3<f32>) -> Point3<f32> {
    (target_from_source * p.cast::<f64>()).cast::<f32>()
}

/// Applies `target_from_source` in place to the first three floats (x, y, z) of every point of a flat
/// buffer with `stride` floats per point (5 for nuScenes `.pcd.bin`: x, y, z, intensity, ring/time-lag).
///
/// Other channels are left untouched. Computes in `f64`; allocation-free.
/// Fails when `stride < 3` or the length is not a multiple of `stride`.
pub fn transform_points_in_place(
    target_from_source: &Isometry3<f64>,
    points: &mut [f32],
    stride: usize,
) -> Result<()> {
    check_stride(points.len(), stride)?;
    let r = target_from_source.rotation.to_rotation_matrix().into_inner();
    let t = target_from_source.translation.vector;
    for p in points.chunks_exact_mut(stride) {
        let v = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        let out = r * v + t;
        p[0] = out.x as f32;
        p[1] = out.y as f32;
        p[2] = out.z as f32;
    }
    Ok(())
}

/// Checks that a flat buffer of `len` floats holds whole points of `stride >= 3` floats.
pub(crate) fn check_stride(len: usize, stride: usize) -> Result<()> {
    if stride < 3 || !len.is_multiple_of(stride) {
        return Err(Error::PointStride { len, stride });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_1_SQRT_2, FRAC_PI_2, PI};

    #[test]
    fn lidar_top_rotation_is_minus_90_degrees_yaw() {
        // nuScenes LIDAR_TOP calibration is about [0.7071, 0, 0, -0.7071]: lidar x points to the right.
        let ego_from_lidar = isometry_from_wxyz([0.94, 0.0, 1.84], [FRAC_1_SQRT_2, 0.0, 0.0, -FRAC_1_SQRT_2]);
        assert!((yaw_from_rotation(&ego_from_lidar.rotation) + FRAC_PI_2).abs() < 1e-12);
        // Lidar +y (forward) maps to ego +x (forward).
        let forward = ego_from_lidar * Point3::new(0.0, 10.0, 0.0);
        assert!((forward - Point3::new(10.94, 0.0, 1.84)).norm() < 1e-9);
    }

    #[test]
    fn yaw_round_trip_and_wrap() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.9, PI] {
            assert!(
                (yaw_from_rotation(&rotation_from_yaw(yaw)) - yaw).abs() < 1e-12,
                "{yaw}"
            );
        }
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn matrix_round_trip_and_refusals() {
        let iso = isometry_from_wxyz([1.0, -2.0, 3.0], [0.9, 0.1, -0.3, 0.2]);
        let back = isometry_from_matrix4(&matrix4_from_isometry(&iso)).unwrap();
        assert!((back.to_homogeneous() - iso.to_homogeneous()).abs().max() < 1e-12);
        let mut scaled = matrix4_from_isometry(&iso);
        scaled[(0, 0)] *= 1.1;
        assert!(matches!(
            isometry_from_matrix4(&scaled),
            Err(Error::NotRigid { .. })
        ));
        let mut mirrored = Matrix4::identity();
        mirrored[(0, 0)] = -1.0;
        assert!(matches!(
            isometry_from_matrix4(&mirrored),
            Err(Error::NotRigid { .. })
        ));
        assert!(try_isometry_from_wxyz([0.0; 3], [0.0; 4]).is_err());
        assert!(try_isometry_from_wxyz([0.0; 3], [1.0, 0.0, 0.0, 0.0]).is_ok());
    }

    #[test]
    fn wxyz_round_trip() {
        let q = [0.5f64, -0.5, 0.5, 0.5];
        let iso = isometry_from_wxyz([0.0; 3], q);
        assert_eq!(
            wxyz_from_rotation(&iso.rotation).map(|v| (v * 1e9).round()),
            q.map(|v| (v * 1e9).round())
        );
    }

    #[test]
    fn in_place_transform_keeps_extra_channels() {
        let iso = isometry_from_wxyz([1.0, 2.0, 3.0], [FRAC_1_SQRT_2, 0.0, 0.0, FRAC_1_SQRT_2]);
        let mut pts = vec![1.0f32, 0.0, 0.0, 7.0, 0.5, 0.0, 1.0, 0.0, 8.0, 0.25];
        transform_points_in_place(&iso, &mut pts, 5).unwrap();
        let expect = [1.0f32, 3.0, 3.0, 7.0, 0.5, 0.0, 2.0, 3.0, 8.0, 0.25];
        for (a, b) in pts.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{pts:?}");
        }
        assert!(matches!(
            transform_points_in_place(&iso, &mut pts, 4),
            Err(Error::PointStride { len: 10, stride: 4 })
        ));
        assert!(transform_points_in_place(&iso, &mut pts, 2).is_err());
    }
}
