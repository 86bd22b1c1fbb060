//! The six-camera nuScenes rig and a ray-casting renderer (Lambertian shading, sky, fog, textures).
//!
//! Extrinsics and intrinsics follow the real rig (values of a released `calibrated_sensor` record, rounded,
//! with pitch and roll set to zero): camera frame x right, y down, z forward (OpenCV), pixel centres at
//! integer coordinates. Intrinsics scale with the image size; at scale 1.0 the images are 1600 x 900.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use parry3d::math::Vec3;
use rayon::prelude::*;

use crate::raycast::{Scene, Surface};
use crate::rng::{mix64, unit_from_hash};

/// Static description of one camera of the rig at 1600 x 900.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraSpec {
    /// Channel name (`CAM_FRONT`, ...).
    pub channel: &'static str,
    /// Position in the ego frame (m).
    pub translation_m: [f64; 3],
    /// Viewing direction: yaw about the ego z axis (deg, 0 = forward, + = left).
    pub yaw_deg: f64,
    /// Focal length (px at 1600 x 900).
    pub focal_px: f64,
    /// Principal point (px at 1600 x 900).
    pub principal_px: [f64; 2],
}

/// Full-resolution width and height of the nuScenes cameras.
pub const FULL_SIZE_PX: [u32; 2] = [1600, 900];

/// The rig, in BEVFusion's camera order.
pub const RIG: [CameraSpec; 6] = [
    CameraSpec {
        channel: "CAM_FRONT",
        translation_m: [1.70079, 0.01594, 1.51095],
        yaw_deg: 0.0,
        focal_px: 1266.42,
        principal_px: [816.27, 491.51],
    },
    CameraSpec {
        channel: "CAM_FRONT_RIGHT",
        translation_m: [1.55085, -0.4934, 1.49575],
        yaw_deg: -55.0,
        focal_px: 1260.85,
        principal_px: [807.97, 495.33],
    },
    CameraSpec {
        channel: "CAM_FRONT_LEFT",
        translation_m: [1.521, 0.49463, 1.50932],
        yaw_deg: 55.0,
        focal_px: 1272.6,
        principal_px: [826.62, 479.75],
    },
    CameraSpec {
        channel: "CAM_BACK",
        translation_m: [0.02832, 0.00345, 1.5791],
        yaw_deg: 180.0,
        focal_px: 809.22,
        principal_px: [829.22, 481.77],
    },
    CameraSpec {
        channel: "CAM_BACK_LEFT",
        translation_m: [1.0357, 0.4848, 1.59097],
        yaw_deg: 110.0,
        focal_px: 1256.75,
        principal_px: [817.79, 451.95],
    },
    CameraSpec {
        channel: "CAM_BACK_RIGHT",
        translation_m: [1.01482, -0.4801, 1.5624],
        yaw_deg: -110.0,
        focal_px: 1259.51,
        principal_px: [807.25, 501.2],
    },
];

/// A camera of the rig at a given image scale.
#[derive(Debug, Clone)]
pub struct CameraModel {
    /// The rig entry.
    pub spec: CameraSpec,
    /// Image width (px).
    pub width: u32,
    /// Image height (px).
    pub height: u32,
    /// Intrinsic matrix K (row major).
    pub intrinsic: Matrix3<f64>,
    /// Camera to ego.
    pub ego_from_camera: Isometry3<f64>,
}

impl CameraModel {
    /// The camera at `image_scale` (1.0 = 1600 x 900).
    pub fn new(spec: CameraSpec, image_scale: f32) -> Self {
        let s = f64::from(image_scale);
        let width = ((f64::from(FULL_SIZE_PX[0]) * s).round() as u32).max(1);
        let height = ((f64::from(FULL_SIZE_PX[1]) * s).round() as u32).max(1);
        let sx = f64::from(width) / f64::from(FULL_SIZE_PX[0]);
        let sy = f64::from(height) / f64::from(FULL_SIZE_PX[1]);
        let intrinsic = Matrix3::new(
            spec.focal_px * sx,
            0.0,
            spec.principal_px[0] * sx,
            0.0,
            spec.focal_px * sy,
            spec.principal_px[1] * sy,
            0.0,
            0.0,
            1.0,
        );
        // Columns: the camera x (right), y (down) and z (forward) axes in the ego frame of a forward camera.
        let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let yaw = Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), spec.yaw_deg.to_radians());
        let rot = UnitQuaternion::from_rotation_matrix(&(yaw * Rotation3::from_matrix_unchecked(base)));
        let t = spec.translation_m;
        let ego_from_camera = Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rot);
        CameraModel {
            spec,
            width,
            height,
            intrinsic,
            ego_from_camera,
        }
    }

    /// The six cameras at `image_scale`.
    pub fn rig(image_scale: f32) -> Vec<CameraModel> {
        RIG.iter().map(|s| CameraModel::new(*s, image_scale)).collect()
    }

    /// K as nested rows (the `camera_intrinsic` field).
    pub fn intrinsic_rows(&self) -> Vec<Vec<f64>> {
        (0..3)
            .map(|r| (0..3).map(|c| self.intrinsic[(r, c)]).collect())
            .collect()
    }

    /// Renders an RGB8 image; `global_from_camera` places the camera in the global frame.
    pub fn render(
        &self,
        scene: &Scene<'_>,
        global_from_camera: &Isometry3<f64>,
        max_range_m: f32,
    ) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let k = self.intrinsic;
        let (fx, fy, cx, cy) = (
            k[(0, 0)] as f32,
            k[(1, 1)] as f32,
            k[(0, 2)] as f32,
            k[(1, 2)] as f32,
        );
        let q = global_from_camera.rotation;
        let rot = glamx::Rot3::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32);
        let t = global_from_camera.translation.vector;
        let origin = Vec3::new(t.x as f32, t.y as f32, t.z as f32);
        let mut rgb = vec![0u8; w * h * 3];
        rgb.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
            for u in 0..w {
                let d = Vec3::new((u as f32 - cx) / fx, (v as f32 - cy) / fy, 1.0).normalize();
                let c = shade(scene, origin, rot * d, max_range_m);
                for (ch, value) in c.iter().enumerate() {
                    row[u * 3 + ch] = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        });
        rgb
    }
}

const SUN: Vec3 = Vec3::new(0.38, 0.28, 0.88);

fn sky(dir: Vec3) -> [f32; 3] {
    let a = dir.z.clamp(0.0, 1.0).sqrt();
    [0.78 - 0.4 * a, 0.84 - 0.27 * a, 0.92 - 0.06 * a]
}

/// Colour seen along one ray.
fn shade(scene: &Scene<'_>, origin: Vec3, dir: Vec3, max_range_m: f32) -> [f32; 3] {
    let Some(hit) = scene.cast(origin, dir, max_range_m) else {
        return sky(dir);
    };
    let p = origin + dir * hit.t;
    let (_, mut albedo) = scene.shade_info(&hit, p);
    if let Surface::Ground(_) = hit.surface {
        let cell =
            mix64((p.x * 6.0).floor() as i64 as u64) ^ mix64(((p.y * 6.0).floor() as i64 as u64) ^ 0xabcd);
        let f = 0.9 + 0.2 * unit_from_hash(mix64(cell));
        albedo = albedo.map(|c| c * f);
    }
    let sun = SUN.normalize();
    let lambert = hit.normal.dot(sun).max(0.0);
    let light = 0.42 + 0.62 * lambert;
    let fog = 1.0 - (-hit.t / 350.0).exp();
    let s = sky(dir);
    let mut out = [0.0f32; 3];
    for i in 0..3 {
        out[i] = albedo[i] * light * (1.0 - fog) + s[i] * fog;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_looks_where_its_yaw_says_and_scales_intrinsics() {
        for cam in CameraModel::rig(0.25) {
            assert_eq!((cam.width, cam.height), (400, 225));
            // The optical axis (camera +z) in the ego frame has the spec's yaw and no pitch.
            let z = cam.ego_from_camera.rotation * nalgebra::Vector3::z();
            assert!(z.z.abs() < 1e-9);
            let yaw = z.y.atan2(z.x).to_degrees();
            let diff = (yaw - cam.spec.yaw_deg + 540.0).rem_euclid(360.0) - 180.0;
            assert!(diff.abs() < 1e-6, "{} yaw {yaw}", cam.spec.channel);
            // Image y points down in the ego frame.
            let y = cam.ego_from_camera.rotation * nalgebra::Vector3::y();
            assert!((y.z + 1.0).abs() < 1e-9);
            assert!((cam.intrinsic[(0, 0)] - cam.spec.focal_px * 0.25).abs() < 1e-9);
        }
        let front = CameraModel::new(RIG[0], 1.0);
        assert_eq!((front.width, front.height), (1600, 900));
        let q = front.ego_from_camera.rotation;
        // The released CAM_FRONT rotation is about [0.4998, -0.5030, 0.4997, -0.4974].
        let dot = q.w * 0.4998 - q.i * 0.5030 + q.j * 0.4997 - q.k * 0.4974;
        assert!(dot.abs() > 0.999, "{q:?}");
    }
}
