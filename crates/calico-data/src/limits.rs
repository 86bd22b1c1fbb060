//! The documented limits on what the readers accept from untrusted files, in one place.
//!
//! calico reads datasets, checkpoints and results files that come from elsewhere. No length, count or
//! dimension read from a file sizes an allocation before it is checked against the bytes really there or one
//! of these limits, and no number read from a file reaches training unchecked:
//!
//! | input | limit | beyond it |
//! | --- | --- | --- |
//! | a nuScenes table file | [`MAX_TABLE_BYTES`] | [`Error::TooLarge`] naming the file |
//! | a map expansion file | [`MAX_MAP_EXPANSION_BYTES`] | [`Error::TooLarge`] |
//! | JSON nesting (tables, map expansion, results) | serde_json's recursion limit (128 levels) | [`Error::Json`] |
//! | a `.pcd.bin` file | [`MAX_PCD_BIN_BYTES`] | [`Error::TooLarge`] |
//! | a LiDAR point | finite, each coordinate within [`MAX_POINT_COORD_M`] ([`plausible_point`]) | dropped and counted |
//! | a ground-truth box | finite centre, size > 0 and yaw, no infinite velocity ([`check_box`]) | [`Error::BadRecord`] / [`Error::BadFrame`] |
//! | a pose or extrinsic translation | within [`MAX_TRANSLATION_M`] | [`Error::BadRecord`] / [`Error::BadFrame`] |
//! | a camera image file | [`crate::camera_image::MAX_IMAGE_DECODE_BYTES`] | [`Error::TooLarge`] |
//! | a camera image | [`crate::camera_image::MAX_IMAGE_SIDE_PX`], [`crate::camera_image::MAX_IMAGE_DECODE_BYTES`] | [`Error::ImageDecode`] |
//! | a TFRecord record | [`crate::waymo::tfrecord::DEFAULT_MAX_RECORD_BYTES`], and never more than the bytes that arrive | [`Error::TfRecord`] |
//! | a protobuf length or repeated field | the bytes of its (capped) record | [`Error::BadFrame`] |
//! | an inflated range image | [`crate::waymo::matrix::MAX_INFLATED_BYTES`] | [`Error::BadFrame`] |
//!
//! `docs/results/reliability.md` lists the tests that feed each of them an absurd value.

use std::path::Path;

use crate::error::{Error, Result};

/// Largest nuScenes table file read (the largest released table, trainval `sample_data.json`, is about 1 GB).
pub const MAX_TABLE_BYTES: u64 = 4 << 30;

/// Largest map expansion file read (the released ones are about 100 MB each).
pub const MAX_MAP_EXPANSION_BYTES: u64 = 2 << 30;

/// Largest `.pcd.bin` read (a nuScenes sweep is about 0.7 MB; 64 MiB is 3.3 million points).
pub const MAX_PCD_BIN_BYTES: u64 = 64 << 20;

/// Largest `|x|`, `|y|` or `|z|` (m) of a LiDAR point the readers keep (no LiDAR measures 100 km).
pub const MAX_POINT_COORD_M: f32 = 1e5;

/// Largest translation component (m) of a pose, calibration or extrinsic (the Earth's circumference is 4e7 m).
/// With [`MAX_POINT_COORD_M`] it keeps every transformed point finite in `f32`.
pub const MAX_TRANSLATION_M: f64 = 1e8;

/// The readers' validity rule for one stored point `[x, y, z, intensity, ..]`: every value finite and each
/// coordinate within [`MAX_POINT_COORD_M`]. Both readers drop (and count) the points it refuses.
pub fn plausible_point(p: &[f32]) -> bool {
    p.len() >= 4
        && p[3].is_finite()
        && p[..3]
            .iter()
            .all(|v| v.is_finite() && v.abs() <= MAX_POINT_COORD_M)
}

/// Refuses a translation with a component beyond [`MAX_TRANSLATION_M`] (or a non-finite one); the error is the
/// reason, for the caller to wrap with the record.
pub fn check_translation(translation: &[f64]) -> std::result::Result<(), String> {
    match translation
        .iter()
        .find(|v| !(v.is_finite() && v.abs() <= MAX_TRANSLATION_M))
    {
        Some(v) => Err(format!(
            "translation component {v} m is not finite or beyond {MAX_TRANSLATION_M:e} m"
        )),
        None => Ok(()),
    }
}

/// A box the readers accept: finite centre, yaw and size, sizes > 0 (velocity may be NaN: unknown).
pub fn check_box(b: &calico_geometry::Box3d) -> std::result::Result<(), String> {
    let finite = b.center.iter().all(|v| v.is_finite()) && b.yaw_rad.is_finite();
    if !finite || !b.size_wlh_m.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(format!(
            "box centre {:?}, size {:?} or yaw {} is not finite (or a size is not > 0)",
            b.center.coords.as_slice(),
            b.size_wlh_m,
            b.yaw_rad
        ));
    }
    if b.velocity_mps.iter().any(|v| v.is_infinite()) {
        return Err(format!("box velocity {:?} is infinite", b.velocity_mps));
    }
    Ok(())
}

/// Refuses a file larger than `max` bytes before it is read ([`Error::TooLarge`] naming it as `what`).
pub fn check_file_size(path: &Path, what: &'static str, size_bytes: u64, max_bytes: u64) -> Result<()> {
    if size_bytes > max_bytes {
        return Err(Error::TooLarge {
            path: path.to_path_buf(),
            what,
            size_bytes,
            max_bytes,
        });
    }
    Ok(())
}

/// Reads a whole file after checking its size against `max_bytes`.
pub fn read_capped(path: &Path, what: &'static str, max_bytes: u64) -> Result<Vec<u8>> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let size = file.metadata().map_err(|e| Error::io(path, e))?.len();
    check_file_size(path, what, size, max_bytes)?;
    let mut bytes = Vec::new();
    // `take` bounds the read even if the file grows after the size check.
    std::io::Read::read_to_end(
        &mut std::io::Read::take(file, max_bytes.saturating_add(1)),
        &mut bytes,
    )
    .map_err(|e| Error::io(path, e))?;
    check_file_size(path, what, bytes.len() as u64, max_bytes)?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_point_rule_and_the_translation_bound() {
        assert!(plausible_point(&[1.0, -2.0, 0.5, 7.0, 0.0]));
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 2e5] {
            assert!(!plausible_point(&[bad, 0.0, 0.0, 1.0]), "{bad}");
            assert!(!plausible_point(&[0.0, 0.0, bad, 1.0]), "{bad}");
        }
        assert!(!plausible_point(&[0.0, 0.0, 0.0, f32::NAN]));
        assert!(
            plausible_point(&[0.0, 0.0, 0.0, 1e30]),
            "intensity has no range bound"
        );
        assert!(check_translation(&[1e7, -3.0, 0.0]).is_ok());
        assert!(
            check_translation(&[0.0, 1e9, 0.0])
                .unwrap_err()
                .contains("1000000000")
        );
        assert!(check_translation(&[f64::NAN]).is_err());
    }

    #[test]
    fn a_file_over_its_cap_is_refused_before_it_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.json");
        std::fs::write(&path, vec![b' '; 100]).unwrap();
        assert_eq!(read_capped(&path, "table", 100).unwrap().len(), 100);
        let err = read_capped(&path, "table", 99).unwrap_err();
        assert!(
            matches!(
                err,
                Error::TooLarge {
                    size_bytes: 100,
                    max_bytes: 99,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("big.json"), "{err}");
    }
}
