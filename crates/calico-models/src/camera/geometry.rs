//! Per-camera calibration and augmentation that the LSS view transform needs, and the lifting of an
//! augmented-image pixel at a depth into the augmented LiDAR (BEV) frame.

use calico_geometry::BevAugmentation;
use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Vector3};

use crate::{Error, Result};

/// One camera of one sample: intrinsics, extrinsics and the image augmentation it went through.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    /// Pinhole intrinsics `K` of the *original* image (`[u, v, 1]^T ~ K * p_camera`).
    pub intrinsics: Matrix3<f64>,
    /// Camera frame (x right, y down, z forward) to LiDAR frame (BEVFusion's `camera2lidar`).
    pub lidar_from_camera: Isometry3<f64>,
    /// BEVFusion's 4x4 `img_aug_matrix` on `[u, v, depth, 1]`: original pixel -> augmented pixel
    /// ([`ImageAugmentation::matrix4`]); the view transform undoes it.
    pub img_aug_from_image: Matrix4<f64>,
}

impl CameraView {
    /// The view of `camera` after `aug`.
    pub fn new(camera: &PinholeCamera, aug: &ImageAugmentation) -> Self {
        Self {
            intrinsics: *camera.intrinsics(),
            lidar_from_camera: camera.lidar_from_camera(),
            img_aug_from_image: aug.matrix4(),
        }
    }

    /// The matrices of BEVFusion's `get_geometry` for this camera: `(post_rot⁻¹, post_trans,
    /// camera2lidar_rot · K⁻¹, camera2lidar_trans)`; fails when `K` or `post_rot` is singular.
    pub(crate) fn lift_matrices(&self) -> Result<LiftMatrices> {
        let post_rot: Matrix3<f64> = self.img_aug_from_image.fixed_view::<3, 3>(0, 0).into_owned();
        let post_trans: Vector3<f64> = self.img_aug_from_image.fixed_view::<3, 1>(0, 3).into_owned();
        let post_rot_inv = post_rot.try_inverse().ok_or_else(|| {
            Error::InvalidArgument("camera view: image augmentation matrix is singular".into())
        })?;
        let k_inv = self
            .intrinsics
            .try_inverse()
            .ok_or_else(|| Error::InvalidArgument("camera view: intrinsics are singular".into()))?;
        let rot = self.lidar_from_camera.rotation.to_rotation_matrix().into_inner();
        Ok(LiftMatrices {
            post_rot_inv,
            post_trans,
            combine: rot * k_inv,
            trans: self.lidar_from_camera.translation.vector,
        })
    }
}

/// Precomputed lifting matrices of one camera (see [`CameraView::lift_matrices`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct LiftMatrices {
    post_rot_inv: Matrix3<f64>,
    post_trans: Vector3<f64>,
    combine: Matrix3<f64>,
    trans: Vector3<f64>,
}

impl LiftMatrices {
    /// LiDAR-frame (not BEV-augmented) point seen at augmented pixel `(u, v)` at camera depth `depth_m`.
    pub(crate) fn lift(&self, u_px: f64, v_px: f64, depth_m: f64) -> Vector3<f64> {
        let p = self.post_rot_inv * (Vector3::new(u_px, v_px, depth_m) - self.post_trans);
        let p = Vector3::new(p.x * p.z, p.y * p.z, p.z);
        self.combine * p + self.trans
    }
}

/// All cameras of one sample and the BEV augmentation its LiDAR points went through.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleGeometry {
    /// One view per camera, in the order of the image tensor's camera axis.
    pub cameras: Vec<CameraView>,
    /// BEVFusion's `lidar_aug_matrix` ([`BevAugmentation::lidar_aug_from_lidar_f64`]); applied to the
    /// lifted points so the camera BEV lives in the same augmented frame as the LiDAR BEV.
    pub lidar_aug_from_lidar: Matrix4<f64>,
}

impl SampleGeometry {
    /// A sample with the given views and BEV augmentation.
    pub fn new(cameras: Vec<CameraView>, bev_aug: &BevAugmentation) -> Self {
        Self {
            cameras,
            lidar_aug_from_lidar: bev_aug.lidar_aug_from_lidar_f64(),
        }
    }

    /// The point seen by camera `cam` at augmented pixel `(u, v)` and depth `depth_m`, in the augmented
    /// LiDAR frame (what the view transform pools); fails for an unknown camera or singular matrices.
    pub fn lift(&self, cam: usize, u_px: f64, v_px: f64, depth_m: f64) -> Result<Point3<f64>> {
        let view = self.cameras.get(cam).ok_or_else(|| {
            Error::InvalidArgument(format!("sample geometry: camera {cam} of {}", self.cameras.len()))
        })?;
        let p = view.lift_matrices()?.lift(u_px, v_px, depth_m);
        Ok(self.lidar_aug_from_lidar.transform_point(&Point3::from(p)))
    }
}

/// The geometry of a batch: one [`SampleGeometry`] per sample.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraGeometry {
    /// One entry per sample of the batch.
    pub samples: Vec<SampleGeometry>,
}

impl CameraGeometry {
    /// Checks that the batch has `b` samples of `n` cameras each.
    pub fn check(&self, b: usize, n: usize) -> Result<()> {
        if self.samples.len() != b || self.samples.iter().any(|s| s.cameras.len() != n) {
            let got: Vec<usize> = self.samples.iter().map(|s| s.cameras.len()).collect();
            return Err(Error::ShapeMismatch {
                what: "camera geometry (cameras per sample)",
                expected: format!("{:?}", vec![n; b]),
                got: format!("{got:?}"),
            });
        }
        Ok(())
    }
}
