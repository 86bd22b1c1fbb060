//! Scene timing: LiDAR sweeps at 20 Hz with a keyframe every 0.5 s, camera frames at keyframes or 12 Hz, and
//! the microsecond timestamps and log names derived from them.

use crate::config::{CameraRate, LidarConfig, Location};

/// Seconds between keyframes (2 Hz).
pub const KEYFRAME_INTERVAL_S: f64 = 0.5;
/// Unix time (µs) of the first scene: 2018-08-01 05:06:40 UTC.
pub const BASE_TIMESTAMP_US: i64 = 1_533_100_000_000_000;

/// One sensor reading time of a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// Scene time (s since the first sweep).
    pub t_s: f64,
    /// Absolute timestamp (µs).
    pub timestamp_us: i64,
    /// Whether this reading is a keyframe.
    pub is_key: bool,
    /// Index of the sample it belongs to: its own for a keyframe, the next one for a sweep.
    pub sample: usize,
}

/// The timing of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Timeline {
    /// Absolute timestamp of scene time 0 (µs).
    pub t0_us: i64,
    /// LiDAR sweeps in time order.
    pub lidar: Vec<Frame>,
    /// Camera frames in time order (empty without cameras).
    pub camera: Vec<Frame>,
    /// Keyframe scene times (s).
    pub keyframes_s: Vec<f64>,
}

impl Timeline {
    /// The timeline of a scene with `keyframes` samples starting at absolute time `t0_us`.
    pub fn new(t0_us: i64, keyframes: usize, lidar: &LidarConfig, cameras: Option<CameraRate>) -> Timeline {
        let spk = lidar.sweeps_per_keyframe;
        let dt = KEYFRAME_INTERVAL_S / spk as f64;
        let lead = lidar.lead_in_sweeps;
        let stamp = |t: f64| t0_us + (t * 1e6).round() as i64;
        let n = lead + (keyframes - 1) * spk + 1;
        let lidar_frames: Vec<Frame> = (0..n)
            .map(|m| {
                let t_s = m as f64 * dt;
                let rel = m as i64 - lead as i64;
                let sample = if rel <= 0 { 0 } else { (rel as usize).div_ceil(spk) };
                Frame {
                    t_s,
                    timestamp_us: stamp(t_s),
                    is_key: rel >= 0 && (rel as usize).is_multiple_of(spk),
                    sample,
                }
            })
            .collect();
        let key0 = lead as f64 * dt;
        // Keyframe times are those of the keyframe sweeps, so every sensor of a sample shares one timestamp.
        let keyframes_s: Vec<f64> = lidar_frames.iter().filter(|f| f.is_key).map(|f| f.t_s).collect();
        let last = keyframes_s.last().copied().unwrap_or(key0);
        let camera = match cameras {
            None => Vec::new(),
            Some(CameraRate::KeyframesOnly) => keyframes_s
                .iter()
                .enumerate()
                .map(|(k, &t_s)| Frame {
                    t_s,
                    timestamp_us: stamp(t_s),
                    is_key: true,
                    sample: k,
                })
                .collect(),
            Some(CameraRate::Hz12) => {
                let per_key = 6i64;
                let first = -((key0 * 12.0 + 1e-9).floor() as i64);
                let lastj = (keyframes as i64 - 1) * per_key;
                (first..=lastj)
                    .map(|j| {
                        let t_s = key0 + j as f64 / 12.0;
                        let sample = if j <= 0 {
                            0
                        } else {
                            (j as usize).div_ceil(per_key as usize)
                        };
                        let t_s = if j >= 0 && j % per_key == 0 {
                            keyframes_s[(j / per_key) as usize]
                        } else {
                            t_s
                        };
                        Frame {
                            t_s,
                            timestamp_us: stamp(t_s),
                            is_key: j >= 0 && j % per_key == 0,
                            sample,
                        }
                    })
                    .filter(|f| f.t_s >= 0.0 && f.t_s <= last + 1e-9)
                    .collect()
            }
        };
        Timeline {
            t0_us,
            lidar: lidar_frames,
            camera,
            keyframes_s,
        }
    }

    /// Scene duration (s): the time of the last LiDAR sweep.
    pub fn duration_s(&self) -> f64 {
        self.lidar.last().map_or(0.0, |f| f.t_s)
    }
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// Local calendar date and time of a timestamp at `location`: (`YYYY-MM-DD`, `YYYY-MM-DD-HH-MM-SS`).
pub fn local_time_strings(timestamp_us: i64, location: Location) -> (String, String) {
    let secs = timestamp_us.div_euclid(1_000_000) + location.utc_offset_h() * 3600;
    let (y, m, d) = civil_from_days(secs.div_euclid(86_400));
    let sod = secs.rem_euclid(86_400);
    let date = format!("{y:04}-{m:02}-{d:02}");
    let full = format!("{date}-{:02}-{:02}-{:02}", sod / 3600, (sod / 60) % 60, sod % 60);
    (date, full)
}

/// nuScenes log name: `n015-2018-07-24-11-22-45+0800`.
pub fn log_name(timestamp_us: i64, location: Location) -> String {
    let (_, full) = local_time_strings(timestamp_us, location);
    let off = location.utc_offset_h();
    let sign = if off >= 0 { '+' } else { '-' };
    format!("{}-{full}{sign}{:02}00", location.vehicle(), off.abs())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweeps_point_to_the_next_sample() {
        let tl = Timeline::new(1_000_000, 3, &LidarConfig::hdl32e(), Some(CameraRate::Hz12));
        assert_eq!(tl.lidar.len(), 9 + 2 * 10 + 1);
        let keys: Vec<&Frame> = tl.lidar.iter().filter(|f| f.is_key).collect();
        assert_eq!(keys.len(), 3);
        assert_eq!(keys.iter().map(|f| f.sample).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert!(tl.lidar[..9].iter().all(|f| !f.is_key && f.sample == 0));
        assert_eq!(tl.lidar[10].sample, 1);
        assert_eq!(keys[1].timestamp_us - keys[0].timestamp_us, 500_000);
        let ck: Vec<&Frame> = tl.camera.iter().filter(|f| f.is_key).collect();
        assert_eq!(ck.len(), 3);
        for (c, l) in ck.iter().zip(&keys) {
            assert_eq!(c.timestamp_us, l.timestamp_us);
        }
        // 12 Hz: 5 sweeps between keyframes plus the lead-in frames after t = 0.
        assert_eq!(tl.camera.len(), 3 + 2 * 5 + 5);
        for w in tl.camera.windows(2) {
            assert!(w[1].timestamp_us > w[0].timestamp_us);
            assert!(w[0].sample <= w[1].sample);
        }
        for f in tl.camera.iter().filter(|f| !f.is_key) {
            assert!(
                tl.keyframes_s[f.sample] > f.t_s,
                "a sweep points to the following sample"
            );
        }
    }

    #[test]
    fn log_names_use_local_time() {
        // 2018-08-01 05:06:40 UTC is 13:06:40 in Singapore and 01:06:40 in Boston.
        assert_eq!(
            log_name(BASE_TIMESTAMP_US, Location::SingaporeOnenorth),
            "n015-2018-08-01-13-06-40+0800"
        );
        assert_eq!(
            log_name(BASE_TIMESTAMP_US, Location::BostonSeaport),
            "n008-2018-08-01-01-06-40-0400"
        );
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
    }

    proptest::proptest! {
        #[test]
        fn every_reading_points_to_its_own_or_the_next_sample(
            keyframes in 1usize..12, lead in 0usize..12, spk in 1usize..12, hz12 in proptest::bool::ANY
        ) {
            let mut lidar = LidarConfig::hdl32e();
            lidar.lead_in_sweeps = lead;
            lidar.sweeps_per_keyframe = spk;
            let rate = if hz12 { CameraRate::Hz12 } else { CameraRate::KeyframesOnly };
            let tl = Timeline::new(BASE_TIMESTAMP_US, keyframes, &lidar, Some(rate));
            proptest::prop_assert_eq!(tl.keyframes_s.len(), keyframes);
            for frames in [&tl.lidar, &tl.camera] {
                proptest::prop_assert_eq!(frames.iter().filter(|f| f.is_key).count(), keyframes);
                for f in frames.iter() {
                    let ks = tl.keyframes_s[f.sample];
                    if f.is_key {
                        proptest::prop_assert!((ks - f.t_s).abs() < 1e-9);
                    } else {
                        proptest::prop_assert!(ks > f.t_s);
                        proptest::prop_assert!(f.sample == 0 || tl.keyframes_s[f.sample - 1] < f.t_s);
                    }
                }
                for w in frames.windows(2) {
                    proptest::prop_assert!(w[0].timestamp_us < w[1].timestamp_us);
                }
            }
        }
    }
}
