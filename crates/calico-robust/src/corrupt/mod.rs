//! nuScenes-C-style common corruptions (after Dong et al., CVPR 2023) of the LiDAR, the cameras and their
//! alignment, each a pure seeded function of a [`Sample`] and a severity in `0..=5` (0 = the identity).
//!
//! Every corruption draws the same random numbers whatever the severity and compares them with thresholds
//! that grow with it, so with one seed the damage at severity `s + 1` contains the damage at `s` (a point
//! dropped at 2 is dropped at 3; a point jittered moves farther): strength is monotone by construction, not
//! only on average. The parameters of each severity are listed by [`Corruption::parameter`].

mod align;
mod camera;
mod lidar;

use calico_data::Sample;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use align::EgoMotion;

use crate::error::{Error, Result};

/// The largest severity.
pub const MAX_SEVERITY: u8 = 5;

/// The LiDAR's beam layout, needed to tell a point's ring from its elevation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BeamLayout {
    /// Number of rings.
    pub beams: usize,
    /// Lowest and highest ring elevation (deg), rings evenly spread between.
    pub elevation_deg: [f32; 2],
}

impl BeamLayout {
    /// The Velodyne HDL-32E of nuScenes (and of the synthetic world): 32 rings from −30.67° to +10.67°.
    pub fn hdl32e() -> Self {
        BeamLayout {
            beams: 32,
            elevation_deg: [-30.67, 10.67],
        }
    }

    /// The ring of a point of the sensor frame (nearest ring to its elevation, clamped to the layout).
    pub fn ring(&self, x: f32, y: f32, z: f32) -> usize {
        let elev = z.atan2(x.hypot(y)).to_degrees();
        let [lo, hi] = self.elevation_deg;
        let t = (elev - lo) / (hi - lo) * (self.beams.saturating_sub(1)) as f32;
        (t.round().max(0.0) as usize).min(self.beams.saturating_sub(1))
    }
}

/// What a corruption needs besides the sample: the sensor layout and the ego motion at the keyframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CorruptionContext {
    /// The LiDAR beams (beam dropping).
    pub beams: BeamLayout,
    /// The ego motion (temporal misalignment).
    pub motion: EgoMotion,
}

impl CorruptionContext {
    /// HDL-32E beams and the given ego motion.
    pub fn hdl32e(motion: EgoMotion) -> Self {
        CorruptionContext {
            beams: BeamLayout::hdl32e(),
            motion,
        }
    }
}

/// Which sensor a corruption touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sensor {
    /// The point cloud only.
    Lidar,
    /// The images only.
    Camera,
    /// The camera calibration given to the model.
    CameraCalibration,
}

/// One nuScenes-C-style corruption.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Corruption {
    /// Fog: range-dependent loss (two-way attenuation `exp(−2βr)`), back-scatter returns, dimmer intensity.
    Fog,
    /// Rain: random loss, range noise, near splash returns, dimmer intensity.
    Rain,
    /// Snow: random loss, flake returns along the ray, range noise.
    Snow,
    /// Whole rings missing (rings from each point's elevation angle).
    BeamDropping,
    /// Crosstalk with another LiDAR: some returns at a random range on their ray.
    Crosstalk,
    /// Incomplete echo: part of the returns of vehicles (dark paint) missing.
    IncompleteEcho,
    /// LiDAR motion blur: Gaussian jitter of every point.
    LidarMotionBlur,
    /// Camera motion blur: horizontal box blur.
    CameraMotionBlur,
    /// Over-exposure: every pixel brighter.
    Brightness,
    /// Low light: every pixel darker, with sensor noise.
    Darkness,
    /// Cameras failing: some images entirely black.
    CameraDropout,
    /// Spatial misalignment: the camera extrinsics given to the model rotated and shifted.
    SpatialMisalignment,
    /// Temporal misalignment: the LiDAR frame delayed (points as the sensor saw them `Δt` earlier).
    TemporalMisalignment,
}

impl Corruption {
    /// Every corruption, in table order.
    pub const ALL: [Corruption; 13] = [
        Corruption::Fog,
        Corruption::Rain,
        Corruption::Snow,
        Corruption::BeamDropping,
        Corruption::Crosstalk,
        Corruption::IncompleteEcho,
        Corruption::LidarMotionBlur,
        Corruption::CameraMotionBlur,
        Corruption::Brightness,
        Corruption::Darkness,
        Corruption::CameraDropout,
        Corruption::SpatialMisalignment,
        Corruption::TemporalMisalignment,
    ];

    /// The kebab-case name (`beam-dropping`).
    pub fn name(self) -> &'static str {
        match self {
            Corruption::Fog => "fog",
            Corruption::Rain => "rain",
            Corruption::Snow => "snow",
            Corruption::BeamDropping => "beam-dropping",
            Corruption::Crosstalk => "crosstalk",
            Corruption::IncompleteEcho => "incomplete-echo",
            Corruption::LidarMotionBlur => "lidar-motion-blur",
            Corruption::CameraMotionBlur => "camera-motion-blur",
            Corruption::Brightness => "brightness",
            Corruption::Darkness => "darkness",
            Corruption::CameraDropout => "camera-dropout",
            Corruption::SpatialMisalignment => "spatial-misalignment",
            Corruption::TemporalMisalignment => "temporal-misalignment",
        }
    }

    /// The corruption of a [`Corruption::name`].
    pub fn from_name(name: &str) -> Option<Corruption> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Which sensor it touches.
    pub fn sensor(self) -> Sensor {
        match self {
            Corruption::CameraMotionBlur
            | Corruption::Brightness
            | Corruption::Darkness
            | Corruption::CameraDropout => Sensor::Camera,
            Corruption::SpatialMisalignment => Sensor::CameraCalibration,
            _ => Sensor::Lidar,
        }
    }

    /// Whether it changes anything in a sample with (or without) camera images.
    pub fn applies_to(self, has_cameras: bool) -> bool {
        has_cameras || self.sensor() == Sensor::Lidar
    }

    /// The parameter of `severity` and its meaning (0 at severity 0 for every corruption).
    pub fn parameter(self, severity: u8) -> Result<(f64, &'static str)> {
        let s = check(severity)?;
        Ok(match self {
            Corruption::Fog => (lidar::FOG_BETA[s], "attenuation β (1/m)"),
            Corruption::Rain => (lidar::RAIN_DROP[s], "loss probability"),
            Corruption::Snow => (lidar::SNOW_DROP[s], "loss probability"),
            Corruption::BeamDropping => (lidar::BEAM_FRACTION[s], "fraction of rings dropped"),
            Corruption::Crosstalk => (lidar::CROSSTALK[s], "fraction of returns displaced"),
            Corruption::IncompleteEcho => (lidar::ECHO_DROP[s], "loss probability on vehicles"),
            Corruption::LidarMotionBlur => (lidar::JITTER_M[s], "jitter std (m)"),
            Corruption::CameraMotionBlur => (camera::BLUR_FRACTION[s], "kernel length / image width"),
            Corruption::Brightness => (camera::BRIGHTNESS[s], "added intensity / 255"),
            Corruption::Darkness => (1.0 - camera::DARK_FACTOR[s], "1 − intensity factor"),
            Corruption::CameraDropout => (s as f64, "black cameras of 6"),
            Corruption::SpatialMisalignment => (align::ROTATION_DEG[s], "rotation (deg), 0.04 m/deg shift"),
            Corruption::TemporalMisalignment => (align::DELAY_S[s], "LiDAR delay (s)"),
        })
    }

    /// The corrupted copy of `sample` at `severity` (0 returns an identical copy). The random numbers come from
    /// `rng` only; the same `rng` state gives the same output, and more damage at a higher severity.
    pub fn apply(
        &self,
        sample: &Sample,
        severity: u8,
        ctx: &CorruptionContext,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let s = check(severity)?;
        let mut out = sample.clone();
        if s == 0 {
            return Ok(out);
        }
        match self {
            Corruption::Fog => lidar::fog(&mut out, s, rng),
            Corruption::Rain => lidar::rain(&mut out, s, rng),
            Corruption::Snow => lidar::snow(&mut out, s, rng),
            Corruption::BeamDropping => lidar::beam_dropping(&mut out, s, &ctx.beams, rng),
            Corruption::Crosstalk => lidar::crosstalk(&mut out, s, rng),
            Corruption::IncompleteEcho => lidar::incomplete_echo(&mut out, s, rng),
            Corruption::LidarMotionBlur => lidar::jitter(&mut out, s, rng),
            Corruption::CameraMotionBlur => camera::motion_blur(&mut out, s),
            Corruption::Brightness => camera::brightness(&mut out, s),
            Corruption::Darkness => camera::darkness(&mut out, s, rng),
            Corruption::CameraDropout => camera::dropout(&mut out, s, rng),
            Corruption::SpatialMisalignment => align::spatial(&mut out, s, rng),
            Corruption::TemporalMisalignment => align::temporal(&mut out, s, &ctx.motion),
        }
        Ok(out)
    }
}

fn check(severity: u8) -> Result<usize> {
    if severity > MAX_SEVERITY {
        return Err(Error::Severity {
            severity,
            min: 0,
            max: MAX_SEVERITY,
            note: "",
        });
    }
    Ok(usize::from(severity))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_severity_is_checked() {
        for c in Corruption::ALL {
            assert_eq!(Corruption::from_name(c.name()), Some(c));
            assert_eq!(c.parameter(0).unwrap().0, 0.0, "{c:?}");
            assert!(c.parameter(6).is_err());
        }
    }

    #[test]
    fn rings_follow_elevation() {
        let b = BeamLayout::hdl32e();
        assert_eq!(b.ring(10.0, 0.0, 10.0 * (-30.67f32).to_radians().tan()), 0);
        assert_eq!(b.ring(0.0, 10.0, 10.0 * (10.67f32).to_radians().tan()), 31);
        assert_eq!(b.ring(5.0, 5.0, 0.0), 23); // (0 + 30.67) / 1.3333 = 23.0
    }
}
