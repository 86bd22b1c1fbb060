//! LiDAR blobs: `.pcd.bin` parsing and the devkit's multi-sweep aggregation.
//!
//! A `.pcd.bin` is raw little-endian `f32`, 5 per point (x, y, z, intensity, ring). Its length must be a
//! multiple of 20 bytes ([`Error::BadPointFile`] otherwise) and at most [`MAX_PCD_BIN_BYTES`]. Points that are
//! not [`plausible_point`]s (a NaN or infinite x, y, z or intensity, or a coordinate beyond
//! [`crate::limits::MAX_POINT_COORD_M`]) are **dropped and counted**
//! ([`SweepStats::invalid_dropped`], summed into `Sample::invalid_points_dropped`); the devkit would keep them,
//! but no real nuScenes file has any, and one NaN would poison voxelisation downstream. The bound on the
//! coordinates, with the bound on pose translations checked at open, keeps every transformed point finite.

use std::io::Read;
use std::path::Path;

use nalgebra::{Matrix4, Quaternion, UnitQuaternion, Vector3};

use crate::error::{Error, Result};
use crate::limits::{MAX_PCD_BIN_BYTES, check_file_size, plausible_point};
use crate::sample::LidarPoint;

/// Floats per point in a `.pcd.bin` file.
pub const PCD_BIN_FLOATS: usize = 5;

/// What was read from one or more LiDAR files, besides the points.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SweepStats {
    /// Points in the files (length / 20), before any removal.
    pub raw_points: usize,
    /// Points dropped because they are not [`plausible_point`]s (NaN or infinite values, absurd coordinates).
    pub invalid_dropped: usize,
    /// Points dropped by close-point removal.
    pub close_dropped: usize,
}

/// Reads a `.pcd.bin` file into 5 floats per point (validated length, little-endian).
pub fn read_pcd_bin_floats(path: &Path) -> Result<Vec<f32>> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len_bytes = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut floats = vec![0f32; float_count(path, len_bytes)?];
    file.read_exact(bytemuck::cast_slice_mut(&mut floats))
        .map_err(|e| Error::io(path, e))?;
    // The file may have grown between metadata and read; what was read is a whole number of points anyway.
    if cfg!(target_endian = "big") {
        for v in &mut floats {
            *v = f32::from_bits(u32::from_le(v.to_bits()));
        }
    }
    Ok(floats)
}

/// Parses the bytes of a `.pcd.bin` (`origin` names it in errors) into 5 floats per point.
pub fn pcd_bin_floats(bytes: &[u8], origin: &Path) -> Result<Vec<f32>> {
    let n = float_count(origin, bytes.len() as u64)?;
    Ok(bytes
        .chunks_exact(4)
        .take(n)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

/// The number of floats of a `.pcd.bin` of `len_bytes` (a multiple of 20, [`Error::BadPointFile`] otherwise).
fn float_count(path: &Path, len_bytes: u64) -> Result<usize> {
    let bad = || Error::BadPointFile {
        path: path.to_path_buf(),
        len_bytes,
    };
    check_file_size(path, ".pcd.bin", len_bytes, MAX_PCD_BIN_BYTES)?;
    if !len_bytes.is_multiple_of(4 * PCD_BIN_FLOATS as u64) {
        return Err(bad());
    }
    usize::try_from(len_bytes / 4).map_err(|_| bad())
}

/// Reads one `.pcd.bin` into points in its own sensor frame (`time_lag_s` = 0), dropping non-finite points.
pub fn read_pcd_bin(path: &Path) -> Result<(Vec<LidarPoint>, SweepStats)> {
    let floats = read_pcd_bin_floats(path)?;
    let mut stats = SweepStats::default();
    let points = transform_sweep(&floats, &Matrix4::identity(), 0.0, 0.0, &mut stats);
    Ok((points, stats))
}

/// The devkit's `transform_matrix(translation, Quaternion(rotation), inverse)`: a 4×4 in f64 built from the
/// normalised quaternion's rotation matrix (inverse: `[Rᵀ, -Rᵀ t]`).
pub fn transform_matrix(translation: [f64; 3], rotation_wxyz: [f64; 4], inverse: bool) -> Matrix4<f64> {
    let [w, x, y, z] = rotation_wxyz;
    let r = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
        .to_rotation_matrix()
        .into_inner();
    let t = Vector3::from(translation);
    let mut m = Matrix4::identity();
    if inverse {
        let rt = r.transpose();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&rt);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&(rt * -t));
    } else {
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    }
    m
}

/// Close-point removal, transform and time lag for one sweep, exactly as `from_file_multisweep` does per sweep:
/// drop `|x| < r && |y| < r` in the sensor frame (a square), transform in f64, store f32.
pub fn transform_sweep(
    floats: &[f32],
    ref_from_current: &Matrix4<f64>,
    min_distance_m: f32,
    time_lag_s: f32,
    stats: &mut SweepStats,
) -> Vec<LidarPoint> {
    let n = floats.len() / PCD_BIN_FLOATS;
    stats.raw_points += n;
    let mut out = Vec::with_capacity(n);
    let m = ref_from_current;
    for p in floats.chunks_exact(PCD_BIN_FLOATS) {
        let (x, y, z, intensity) = (p[0], p[1], p[2], p[3]);
        if !plausible_point(p) {
            stats.invalid_dropped += 1;
            continue;
        }
        if x.abs() < min_distance_m && y.abs() < min_distance_m {
            stats.close_dropped += 1;
            continue;
        }
        let (xd, yd, zd) = (f64::from(x), f64::from(y), f64::from(z));
        out.push(LidarPoint {
            x_m: (m[(0, 0)] * xd + m[(0, 1)] * yd + m[(0, 2)] * zd + m[(0, 3)]) as f32,
            y_m: (m[(1, 0)] * xd + m[(1, 1)] * yd + m[(1, 2)] * zd + m[(1, 3)]) as f32,
            z_m: (m[(2, 0)] * xd + m[(2, 1)] * yd + m[(2, 2)] * zd + m[(2, 3)]) as f32,
            intensity,
            time_lag_s,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_points(dir: &Path, name: &str, floats: &[f32]) -> std::path::PathBuf {
        let path = dir.join(name);
        let bytes: Vec<u8> = floats.iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(&path, bytes).unwrap();
        path
    }

    #[test]
    fn bad_length_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = write_points(dir.path(), "bad.pcd.bin", &[1.0; 7]);
        let err = read_pcd_bin(&path).unwrap_err();
        assert!(matches!(err, Error::BadPointFile { len_bytes: 28, .. }), "{err}");
        assert!(err.to_string().contains("bad.pcd.bin"));
    }

    #[test]
    fn invalid_points_are_dropped_and_counted() {
        let dir = tempfile::tempdir().unwrap();
        let floats = [
            5.0,
            0.0,
            0.0,
            1.0,
            0.0, //
            f32::NAN,
            0.0,
            0.0,
            1.0,
            0.0, //
            0.0,
            f32::INFINITY,
            0.0,
            1.0,
            0.0, //
            0.5,
            0.5,
            0.0,
            1.0,
            0.0, // close
        ];
        let path = write_points(dir.path(), "nan.pcd.bin", &floats);
        let floats = read_pcd_bin_floats(&path).unwrap();
        let mut stats = SweepStats::default();
        let pts = transform_sweep(&floats, &Matrix4::identity(), 1.0, 0.25, &mut stats);
        assert_eq!(pts.len(), 1);
        assert_eq!(pts[0].time_lag_s, 0.25);
        assert_eq!(
            stats,
            SweepStats {
                raw_points: 4,
                invalid_dropped: 2,
                close_dropped: 1
            }
        );
    }

    #[test]
    fn close_removal_is_a_square() {
        let floats = [
            0.9, 0.9, 0.0, 0.0, 0.0, 0.9, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let mut stats = SweepStats::default();
        let pts = transform_sweep(&floats, &Matrix4::identity(), 1.0, 0.0, &mut stats);
        assert_eq!(
            pts.len(),
            2,
            "the corner point at radius 1.27 is removed, the edge points are kept"
        );
    }

    #[test]
    fn transform_matrix_inverse_is_inverse() {
        let t = [1.0, -2.0, 0.5];
        let q = [0.7, 0.1, 0.0, -0.7];
        let m = transform_matrix(t, q, false) * transform_matrix(t, q, true);
        assert!((m - Matrix4::identity()).abs().max() < 1e-12);
    }
}
