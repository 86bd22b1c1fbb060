//! Range images to points, following the official `frame_utils.convert_range_image_to_point_cloud`.
//!
//! For every laser calibration (sorted by laser name) and every selected return: row inclinations are the explicit
//! `beam_inclinations` or uniform `min + (i + 0.5) / H * (max - min)`, **reversed** so that row 0 is the highest
//! beam; column azimuths are `((W - j - 0.5) / W * 2 - 1) * pi - atan2(E[1,0], E[0,0])`; the sensor point
//! `r (cos az cos inc, sin az cos inc, sin inc)` goes to the vehicle frame through the extrinsic `E`; for the TOP
//! laser the per-pixel pose `Rz(yaw) Ry(pitch) Rx(roll)`, `t` (the TOP return-1 `range_image_pose`, shared by both
//! returns) takes it to the global frame at the pixel's capture time and `inv(Frame.pose)` brings it back to the
//! frame's vehicle frame (rolling-shutter compensation). Pixels with `range > 0` are kept in row-major order.
//! Everything is computed in f64 and stored as f32. A point that is not a [`plausible_point`] (NaN or infinite
//! range, intensity or pose) is dropped and counted ([`PointConverter::invalid_dropped`]).
//!
//! Output order: all lasers' first returns (TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR), then all second returns.
//! The work is split into one task per (laser, return) and run with rayon; [`PointConverter`] keeps one set of
//! buffers per task so that converting frame after frame allocates nothing once the buffers have grown.

use nalgebra::{Matrix3, Matrix4, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::matrix::{FloatMatrix, MatrixDecoder};
use super::proto::{self, LaserName};
use crate::limits::plausible_point;

/// Which returns to convert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReturnSelection {
    /// The first (strongest) return only.
    First,
    /// First and second returns.
    Both,
}

/// Options of the range image conversion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointOptions {
    /// Which returns to convert.
    pub returns: ReturnSelection,
    /// Drop points whose `is_in_no_label_zone` channel is set (the official conversion keeps them).
    pub drop_no_label_zone: bool,
}

impl PointOptions {
    /// Both returns, no-label-zone points kept: what the official conversion of both returns produces.
    pub fn official() -> Self {
        Self {
            returns: ReturnSelection::Both,
            drop_no_label_zone: false,
        }
    }

    /// First return only, no-label-zone points kept.
    pub fn first_return() -> Self {
        Self {
            returns: ReturnSelection::First,
            drop_no_label_zone: false,
        }
    }
}

impl Default for PointOptions {
    fn default() -> Self {
        Self::official()
    }
}

/// One Waymo lidar point in the frame's vehicle frame (x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaymoPoint {
    /// x (m, vehicle frame).
    pub x_m: f32,
    /// y (m).
    pub y_m: f32,
    /// z (m).
    pub z_m: f32,
    /// Range from the laser (m), channel 0 of the range image.
    pub range_m: f32,
    /// Intensity (raw, uncalibrated), channel 1.
    pub intensity: f32,
    /// Elongation (pulse stretch), channel 2.
    pub elongation: f32,
    /// Which laser measured it.
    pub laser: LaserName,
    /// 0 for the first return, 1 for the second.
    pub return_index: u8,
    /// Channel 3 (`is_in_no_label_zone`) is positive.
    pub in_no_label_zone: bool,
    /// Range image row (0 = highest beam).
    pub row: u16,
    /// Range image column.
    pub col: u16,
}

/// Point counts per return (pixels with range > 0, all lasers), as `cargo xtask info` prints them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct PointCounts {
    /// First-return points.
    pub first_return: usize,
    /// First plus second return points.
    pub both_returns: usize,
}

/// One (laser, return) task's buffers.
#[derive(Debug, Default)]
struct Slot {
    decoder: MatrixDecoder,
    image: FloatMatrix,
    points: Vec<WaymoPoint>,
    /// Pixels with a return whose point was not plausible (dropped).
    invalid: usize,
    azimuth_sin_cos: Vec<(f64, f64)>,
}

/// Reusable state of the conversion (one slot per (laser, return) task plus the TOP pose).
#[derive(Debug, Default)]
pub struct PointConverter {
    slots: Vec<Slot>,
    /// Slots used by the last conversion.
    used: usize,
    pose_slot: Slot,
}

/// What one task needs from the frame.
struct Job<'a> {
    laser: LaserName,
    return_index: u8,
    calibration: &'a proto::LaserCalibration,
    compressed: Option<&'a [u8]>,
    fallback: Option<&'a proto::MatrixFloat>,
}

fn matrix4(t: Option<&proto::Transform>, what: &str) -> Result<Matrix4<f64>, String> {
    match t {
        Some(t) if t.transform.len() == 16 => Ok(Matrix4::from_row_slice(&t.transform)),
        Some(t) => Err(format!("{what} has {} values, expected 16", t.transform.len())),
        None => Err(format!("{what} is missing")),
    }
}

/// Collects the (laser, return) jobs: calibrations sorted by name, lasers without a calibration ignored.
fn jobs<'a>(frame: &'a proto::Frame, returns: ReturnSelection) -> Result<Vec<Job<'a>>, String> {
    let context = frame.context.as_ref().ok_or("frame has no context")?;
    let mut calibrations: Vec<&proto::LaserCalibration> = context.laser_calibrations.iter().collect();
    calibrations.sort_by_key(|c| c.name.unwrap_or(0));
    let n_returns = if returns == ReturnSelection::Both { 2 } else { 1 };
    let mut jobs = Vec::with_capacity(calibrations.len() * n_returns);
    for return_index in 0..n_returns as u8 {
        for c in &calibrations {
            let Some(laser) = frame.lasers.iter().find(|l| l.name == c.name) else {
                continue;
            };
            let ri = if return_index == 0 {
                laser.ri_return1.as_ref()
            } else {
                laser.ri_return2.as_ref()
            };
            let Some(ri) = ri else { continue };
            jobs.push(Job {
                laser: c.name(),
                return_index,
                calibration: c,
                compressed: ri.range_image_compressed.as_deref(),
                fallback: ri.range_image.as_ref(),
            });
        }
    }
    Ok(jobs)
}

fn decode_job(job: &Job<'_>, slot: &mut Slot) -> Result<(), String> {
    let ctx = |e: String| {
        format!(
            "{:?} return {}: range image: {e}",
            job.laser,
            job.return_index + 1
        )
    };
    match (job.compressed, job.fallback) {
        (Some(c), _) => slot.decoder.decode_compressed(c, &mut slot.image).map_err(ctx)?,
        (None, Some(m)) => {
            slot.image.data.clear();
            slot.image.data.extend_from_slice(&m.data);
            slot.image.dims.clear();
            let dims = m.shape.as_ref().map(|s| s.dims.as_slice()).unwrap_or(&[]);
            for &d in dims {
                slot.image
                    .dims
                    .push(usize::try_from(d).map_err(|_| ctx(format!("negative dimension {d}")))?);
            }
            let n: usize = slot.image.dims.iter().product();
            if n != slot.image.data.len() {
                return Err(ctx(format!(
                    "shape {:?} does not match {} values",
                    dims,
                    m.data.len()
                )));
            }
        }
        (None, None) => {
            slot.image.data.clear();
            slot.image.dims.clear();
            slot.image.dims.extend_from_slice(&[0, 0, 4]);
        }
    }
    slot.image.hwc(4).map(|_| ()).map_err(ctx)
}

/// Row inclinations (rad), already reversed (row 0 = highest beam).
fn inclinations(c: &proto::LaserCalibration, height: usize, laser: LaserName) -> Result<Vec<f64>, String> {
    let mut inc: Vec<f64> = if c.beam_inclinations.is_empty() {
        let (lo, hi) = (c.beam_inclination_min(), c.beam_inclination_max());
        (0..height)
            .map(|i| lo + (i as f64 + 0.5) / height as f64 * (hi - lo))
            .collect()
    } else if c.beam_inclinations.len() == height {
        c.beam_inclinations.clone()
    } else {
        return Err(format!(
            "{laser:?}: {} beam inclinations for a range image of {height} rows",
            c.beam_inclinations.len()
        ));
    };
    inc.reverse();
    Ok(inc)
}

/// `Rz(yaw) Ry(pitch) Rx(roll)` as in `transform_utils.get_rotation_matrix`.
#[inline]
fn rotation_rpy(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    Matrix3::new(
        cy * cp,
        cy * sp * sr - sy * cr,
        cy * sp * cr + sy * sr,
        sy * cp,
        sy * sp * sr + cy * cr,
        sy * sp * cr - cy * sr,
        -sp,
        cp * sr,
        cp * cr,
    )
}

/// Per-pixel pose of the TOP laser with the frame's `vehicle_from_global`.
struct PixelPose<'a> {
    pose: &'a [f32],
    vehicle_from_global: Matrix4<f64>,
}

fn convert_job(
    job: &Job<'_>,
    slot: &mut Slot,
    pose: Option<&PixelPose<'_>>,
    drop_nlz: bool,
) -> Result<(), String> {
    let (h, w) = slot.image.hwc(4)?;
    slot.points.clear();
    slot.invalid = 0;
    if h == 0 || w == 0 {
        return Ok(());
    }
    if h > usize::from(u16::MAX) + 1 || w > usize::from(u16::MAX) + 1 {
        return Err(format!("{:?}: range image {h}x{w} is too large", job.laser));
    }
    let inc = inclinations(job.calibration, h, job.laser)?;
    let e = matrix4(job.calibration.extrinsic.as_ref(), "laser extrinsic")?;
    let (r_e, t_e) = (
        e.fixed_view::<3, 3>(0, 0).into_owned(),
        Vector3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]),
    );
    let az_corr = e[(1, 0)].atan2(e[(0, 0)]);
    let pose = match pose {
        Some(p) if job.laser == LaserName::Top => {
            if p.pose.len() != h * w * 6 {
                return Err(format!(
                    "TOP pixel pose has {} values for a {h}x{w} range image",
                    p.pose.len()
                ));
            }
            Some(p)
        }
        _ => None,
    };
    slot.azimuth_sin_cos.clear();
    slot.azimuth_sin_cos.extend((0..w).map(|col| {
        let ratio = ((w - col) as f64 - 0.5) / w as f64;
        ((ratio * 2.0 - 1.0) * std::f64::consts::PI - az_corr).sin_cos()
    }));
    let data = &slot.image.data;
    for (row, &inc_r) in inc.iter().enumerate() {
        let (sin_inc, cos_inc) = inc_r.sin_cos();
        for col in 0..w {
            let px = (row * w + col) * 4;
            let range = data[px];
            if range <= 0.0 || (drop_nlz && data[px + 3] > 0.0) {
                continue;
            }
            let (sin_az, cos_az) = slot.azimuth_sin_cos[col];
            let r = f64::from(range);
            let ps = Vector3::new(r * cos_az * cos_inc, r * sin_az * cos_inc, r * sin_inc);
            let mut p = r_e * ps + t_e;
            if let Some(pp) = pose {
                let q = &pp.pose[(row * w + col) * 6..][..6];
                let rot = rotation_rpy(f64::from(q[0]), f64::from(q[1]), f64::from(q[2]));
                let g = rot * p + Vector3::new(f64::from(q[3]), f64::from(q[4]), f64::from(q[5]));
                p = pp.vehicle_from_global.fixed_view::<3, 3>(0, 0) * g
                    + pp.vehicle_from_global.fixed_view::<3, 1>(0, 3);
            }
            let xyz = [p.x as f32, p.y as f32, p.z as f32];
            if !plausible_point(&[xyz[0], xyz[1], xyz[2], data[px + 1]]) {
                slot.invalid += 1;
                continue;
            }
            slot.points.push(WaymoPoint {
                x_m: xyz[0],
                y_m: xyz[1],
                z_m: xyz[2],
                range_m: range,
                intensity: data[px + 1],
                elongation: data[px + 2],
                laser: job.laser,
                return_index: job.return_index,
                in_no_label_zone: data[px + 3] > 0.0,
                row: row as u16,
                col: col as u16,
            });
        }
    }
    Ok(())
}

impl PointConverter {
    /// A converter with no buffers yet.
    pub fn new() -> Self {
        Self::default()
    }

    fn decode_all<'a>(
        &mut self,
        frame: &'a proto::Frame,
        returns: ReturnSelection,
    ) -> Result<Vec<Job<'a>>, String> {
        let jobs = jobs(frame, returns)?;
        if self.slots.len() < jobs.len() {
            self.slots.resize_with(jobs.len(), Slot::default);
        }
        let top_pose = frame
            .lasers
            .iter()
            .find(|l| l.name() == LaserName::Top)
            .and_then(|l| l.ri_return1.as_ref())
            .and_then(|ri| ri.range_image_pose_compressed.as_deref());
        let (decoded, pose) = rayon::join(
            || {
                self.slots[..jobs.len()]
                    .par_iter_mut()
                    .zip(jobs.par_iter())
                    .try_for_each(|(slot, job)| decode_job(job, slot))
            },
            || match top_pose {
                Some(c) => {
                    let s = &mut self.pose_slot;
                    s.decoder
                        .decode_compressed(c, &mut s.image)
                        .map_err(|e| format!("TOP pixel pose: {e}"))?;
                    s.image
                        .hwc(6)
                        .map(|_| true)
                        .map_err(|e| format!("TOP pixel pose: {e}"))
                }
                None => Ok(false),
            },
        );
        decoded?;
        if !pose? {
            self.pose_slot.image.data.clear();
            self.pose_slot.image.dims.clear();
        }
        Ok(jobs)
    }

    /// Counts the pixels with range > 0 of all lasers, per return, without computing coordinates.
    pub fn count(&mut self, frame: &proto::Frame) -> Result<PointCounts, String> {
        let jobs = self.decode_all(frame, ReturnSelection::Both)?;
        let mut counts = PointCounts::default();
        for (job, slot) in jobs.iter().zip(&self.slots) {
            let n = slot.image.data.chunks_exact(4).filter(|px| px[0] > 0.0).count();
            if job.return_index == 0 {
                counts.first_return += n;
            }
            counts.both_returns += n;
        }
        Ok(counts)
    }

    /// Pixels with a return (range > 0) that the last [`PointConverter::convert`] dropped because their point
    /// was not a [`plausible_point`] (a NaN or infinite range, intensity or pixel pose, or an absurd
    /// coordinate); the official conversion would have kept them.
    pub fn invalid_dropped(&self) -> usize {
        self.slots[..self.used.min(self.slots.len())]
            .iter()
            .map(|s| s.invalid)
            .sum()
    }

    /// Converts the frame's range images to points appended to `out` (cleared first); points that are not
    /// [`plausible_point`]s are dropped and counted ([`PointConverter::invalid_dropped`]).
    pub fn convert(
        &mut self,
        frame: &proto::Frame,
        options: &PointOptions,
        out: &mut Vec<WaymoPoint>,
    ) -> Result<(), String> {
        out.clear();
        self.used = 0;
        let jobs = self.decode_all(frame, options.returns)?;
        let has_pose = !self.pose_slot.image.data.is_empty();
        let pose = if has_pose {
            let frame_pose = matrix4(frame.pose.as_ref(), "frame pose")?;
            let vehicle_from_global = frame_pose.try_inverse().ok_or("frame pose is not invertible")?;
            Some(PixelPose {
                pose: &self.pose_slot.image.data,
                vehicle_from_global,
            })
        } else {
            None
        };
        let drop_nlz = options.drop_no_label_zone;
        self.slots[..jobs.len()]
            .par_iter_mut()
            .zip(jobs.par_iter())
            .try_for_each(|(slot, job)| convert_job(job, slot, pose.as_ref(), drop_nlz))?;
        self.used = jobs.len();
        out.reserve(self.slots[..jobs.len()].iter().map(|s| s.points.len()).sum());
        for slot in &self.slots[..jobs.len()] {
            out.extend_from_slice(&slot.points);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_matches_composition() {
        let (r, p, y): (f64, f64, f64) = (0.1, -0.2, 0.7);
        let rz = Matrix3::new(y.cos(), -y.sin(), 0.0, y.sin(), y.cos(), 0.0, 0.0, 0.0, 1.0);
        let ry = Matrix3::new(p.cos(), 0.0, p.sin(), 0.0, 1.0, 0.0, -p.sin(), 0.0, p.cos());
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, r.cos(), -r.sin(), 0.0, r.sin(), r.cos());
        assert!((rotation_rpy(r, p, y) - rz * ry * rx).norm() < 1e-12);
    }

    #[test]
    fn uniform_inclinations_are_reversed_cell_centres() {
        let c = proto::LaserCalibration {
            beam_inclination_min: Some(-1.0),
            beam_inclination_max: Some(1.0),
            ..Default::default()
        };
        let inc = inclinations(&c, 4, LaserName::Front).unwrap();
        assert_eq!(inc, vec![0.75, 0.25, -0.25, -0.75]);
        let explicit = proto::LaserCalibration {
            beam_inclinations: vec![-0.3, 0.1],
            ..Default::default()
        };
        assert_eq!(
            inclinations(&explicit, 2, LaserName::Top).unwrap(),
            vec![0.1, -0.3]
        );
        assert!(inclinations(&explicit, 3, LaserName::Top).is_err());
    }
}
