//! [`SceneDataset`] for [`WaymoDataset`]: Waymo frames as calico [`Sample`]s.
//!
//! For Waymo the sample's "LiDAR frame" is the frame's **vehicle frame** (x forward, y left, z up): the range
//! image conversion already puts every laser's points there, so `ego_from_lidar` is the identity and
//! `global_from_ego` is `Frame.pose`. Boxes stay in that frame; cameras get calico's optical axes
//! (see [`super::waymo_camera_from_optical`]); `lidar_from_camera` includes the ego motion between the image's
//! own pose and the frame pose. With `sweeps > 1`, the points of up to `sweeps - 1` previous frames of the same
//! segment (file) are appended, moved into the keyframe's vehicle frame through the global frame, with
//! `time_lag_s = (t_key - t_prev) * 1e-6`. Close-point removal (`min_distance_m`, square as the devkit's) is
//! applied in each sweep's own vehicle frame, the Waymo counterpart of the sensor frame; points that are not
//! [`crate::limits::plausible_point`]s are dropped at conversion and counted in
//! `Sample::invalid_points_dropped`, as the nuScenes reader does.

use calico_geometry::frames::transform_point;
use nalgebra::{Isometry3, Point3};

use super::dataset::WaymoDataset;
use super::frame::{WaymoFrame, label_type_name};
use super::proto::CameraName;
use crate::camera_image::decode_image_bytes;
use crate::sample::{
    Annotation, CameraFrame, CameraId, ClassLabel, LidarPoint, LoadOptions, PointCloud, Sample, SceneDataset,
};
use crate::{Error, Result};

/// The calico camera id of a Waymo camera (`None` for the cameras v1 frames do not have).
pub fn camera_id(name: CameraName) -> Option<CameraId> {
    match name {
        CameraName::Front => Some(CameraId::WaymoFront),
        CameraName::FrontLeft => Some(CameraId::WaymoFrontLeft),
        CameraName::FrontRight => Some(CameraId::WaymoFrontRight),
        CameraName::SideLeft => Some(CameraId::WaymoSideLeft),
        CameraName::SideRight => Some(CameraId::WaymoSideRight),
        _ => None,
    }
}

fn push_points(
    cloud: &mut Vec<LidarPoint>,
    frame: &WaymoFrame,
    key_from_sweep: &Isometry3<f64>,
    lag_s: f32,
    d: f32,
) {
    let identity = lag_s == 0.0;
    for p in &frame.points {
        if !crate::dataset::keeps_point(&[p.x_m, p.y_m, p.z_m, p.intensity], d) {
            continue;
        }
        let q = Point3::new(p.x_m, p.y_m, p.z_m);
        let q = if identity {
            q
        } else {
            transform_point(key_from_sweep, &q)
        };
        cloud.push(LidarPoint {
            x_m: q.x,
            y_m: q.y,
            z_m: q.z,
            intensity: p.intensity,
            time_lag_s: lag_s,
        });
    }
}

fn cameras(frame: &WaymoFrame, path: &std::path::Path, offset: u64) -> Result<Vec<CameraFrame>> {
    let vehicle_from_global = frame.global_from_vehicle.inverse();
    let mut out = Vec::with_capacity(frame.images.len());
    for im in &frame.images {
        let Some(camera) = camera_id(im.camera) else {
            continue;
        };
        let calibration = frame
            .camera_calibrations
            .iter()
            .find(|c| c.camera == im.camera)
            .ok_or_else(|| Error::BadFrame {
                path: path.to_path_buf(),
                offset,
                reason: format!("{:?} image has no calibration", im.camera),
            })?;
        let origin = path.join(format!("@{offset}/{:?}", im.camera));
        let image = decode_image_bytes(&im.jpeg, Some(image::ImageFormat::Jpeg), &origin)?;
        let ego_from_camera = calibration.vehicle_from_optical_camera();
        let lidar_from_camera = match im.global_from_vehicle {
            Some(global_from_vehicle_c) => vehicle_from_global * global_from_vehicle_c * ego_from_camera,
            None => ego_from_camera,
        };
        out.push(CameraFrame {
            camera,
            image,
            intrinsics: calibration.intrinsic_matrix(),
            ego_from_camera,
            lidar_from_camera,
        });
    }
    Ok(out)
}

fn annotations(frame: &WaymoFrame) -> Vec<Annotation> {
    frame
        .labels
        .iter()
        .filter_map(|l| {
            let class = l.class?;
            Some(Annotation {
                box_in_lidar: l.box_in_vehicle,
                label: ClassLabel::Waymo(class),
                category: label_type_name(l.label_type).to_string(),
                attribute: None,
                num_lidar_pts: u32::try_from(l.num_lidar_points_in_box).unwrap_or(0),
                num_radar_pts: 0,
                instance_token: l.id.clone(),
                visibility: None,
            })
        })
        .collect()
}

impl WaymoDataset {
    /// Builds the calico sample of frame `index` with explicit load options.
    pub fn sample(&self, index: usize, load: &LoadOptions) -> Result<Sample> {
        self.sample_and_frame(index, load).map(|(s, _)| s)
    }

    /// [`WaymoDataset::sample`] and the decoded keyframe it was built from (one conversion for both).
    pub fn sample_and_frame(&self, index: usize, load: &LoadOptions) -> Result<(Sample, WaymoFrame)> {
        if load.sweeps == 0 {
            return Err(Error::InvalidArgument(
                "sweeps must be at least 1 (it includes the keyframe)".to_string(),
            ));
        }
        let key = self.frame(index)?;
        let (path, offset) = self.record_location(index)?;
        let mut points = Vec::with_capacity(key.points.len() * load.sweeps);
        push_points(
            &mut points,
            &key,
            &Isometry3::identity(),
            0.0,
            load.min_distance_m,
        );
        let keyframe_points = points.len();
        let mut invalid_points_dropped = key.invalid_points_dropped;
        let segment = self.segment_of(index)?;
        let key_from_global = key.global_from_vehicle.inverse();
        for back in 1..load.sweeps {
            let Some(prev) = index.checked_sub(back) else {
                break;
            };
            if self.segment_of(prev)? != segment {
                break;
            }
            let sweep = self.frame(prev)?;
            let key_from_sweep = key_from_global * sweep.global_from_vehicle;
            let lag_s = ((key.timestamp_micros - sweep.timestamp_micros) as f64 * 1e-6) as f32;
            push_points(&mut points, &sweep, &key_from_sweep, lag_s, load.min_distance_m);
            invalid_points_dropped += sweep.invalid_points_dropped;
        }
        let cameras = if load.load_images {
            cameras(&key, &path, offset)?
        } else {
            Vec::new()
        };
        let sample = Sample {
            token: format!("{}_{}", key.context_name, key.timestamp_micros),
            scene_name: key.context_name.clone(),
            timestamp_us: key.timestamp_micros,
            lidar: PointCloud { points },
            keyframe_points,
            invalid_points_dropped,
            ego_from_lidar: Isometry3::identity(),
            global_from_ego: key.global_from_vehicle,
            cameras,
            annotations: annotations(&key),
        };
        Ok((sample, key))
    }
}

impl SceneDataset for WaymoDataset {
    fn len(&self) -> usize {
        WaymoDataset::len(self)
    }

    fn get(&self, index: usize) -> Result<Sample> {
        self.sample(index, &self.config().load)
    }
}
