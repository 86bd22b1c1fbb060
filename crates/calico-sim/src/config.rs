//! Typed simulator configuration with named presets ([`SimConfig::tiny`], [`SimConfig::nuscenes_like`]).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Everything that determines a generated dataset (together with the number of scenes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Master seed: the same seed and config give byte-identical files.
    pub seed: u64,
    /// Name of the table folder (`v1.0-trainval`).
    pub version: String,
    /// Number of scenes.
    pub scenes: usize,
    /// Keyframes (annotated samples, 2 Hz) per scene; the real data has about 40.
    pub keyframes_per_scene: usize,
    /// Every `val_every`-th scene (index `k*val_every + val_every-1`) goes to the validation split.
    pub val_every: usize,
    /// Map locations the scenes cycle through (scene `i` drives in `locations[i % len]`).
    pub locations: Vec<Location>,
    /// Road network and static scenery.
    pub world: WorldConfig,
    /// Other road users and street furniture around the ego route.
    pub traffic: TrafficConfig,
    /// The spinning LiDAR.
    pub lidar: LidarConfig,
    /// The six cameras.
    pub cameras: CameraConfig,
}

/// One of the four nuScenes map locations (map-expansion file stems).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Location {
    /// `singapore-onenorth`.
    SingaporeOnenorth,
    /// `singapore-hollandvillage`.
    SingaporeHollandvillage,
    /// `singapore-queenstown`.
    SingaporeQueenstown,
    /// `boston-seaport`.
    BostonSeaport,
}

impl Location {
    /// All four, in the devkit's order.
    pub const ALL: [Location; 4] = [
        Location::SingaporeOnenorth,
        Location::SingaporeHollandvillage,
        Location::SingaporeQueenstown,
        Location::BostonSeaport,
    ];

    /// The location name written to `log.location` and used as the map-expansion file stem.
    pub fn name(self) -> &'static str {
        match self {
            Location::SingaporeOnenorth => "singapore-onenorth",
            Location::SingaporeHollandvillage => "singapore-hollandvillage",
            Location::SingaporeQueenstown => "singapore-queenstown",
            Location::BostonSeaport => "boston-seaport",
        }
    }

    /// Vehicle name as in the log names (`n015` in Singapore, `n008` in Boston).
    pub fn vehicle(self) -> &'static str {
        match self {
            Location::BostonSeaport => "n008",
            _ => "n015",
        }
    }

    /// UTC offset of the local time in hours (+8 Singapore, -4 Boston summer time).
    pub fn utc_offset_h(self) -> i64 {
        match self {
            Location::BostonSeaport => -4,
            _ => 8,
        }
    }

    /// Index in [`Location::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// A Manhattan grid of two-way roads with sidewalks, crossings, stop lines and car parks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// Blocks along global x (there are `blocks_x + 1` north-south roads).
    pub blocks_x: usize,
    /// Blocks along global y.
    pub blocks_y: usize,
    /// Distance between neighbouring parallel road centre lines (m).
    pub block_pitch_m: f32,
    /// Lanes in each direction.
    pub lanes_per_direction: usize,
    /// Lane width (m).
    pub lane_width_m: f32,
    /// Sidewalk width (m).
    pub sidewalk_width_m: f32,
    /// Zebra crossing width along the road (m).
    pub crossing_width_m: f32,
    /// Probability that a block holds a car park.
    pub carpark_probability: f32,
    /// Mean spacing of street trees along the verges (m).
    pub tree_spacing_m: f32,
    /// Spacing of street lights along the curbs (m).
    pub pole_spacing_m: f32,
    /// Building height range (m).
    pub building_height_m: [f32; 2],
}

/// How many road users of each kind are spawned around the ego route of a scene.
///
/// Counts are attempts: a candidate whose box would overlap the ego or an accepted object at any time of the
/// scene is dropped, so the written numbers can be lower.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrafficConfig {
    /// Ego speed range (m/s).
    pub ego_speed_mps: [f32; 2],
    /// Objects are spawned within this distance of the ego route (m).
    pub spawn_radius_m: f32,
    /// Objects within this xy distance of the ego at a keyframe are annotated (m).
    pub annotation_range_m: f32,
    /// Moving cars.
    pub moving_cars: usize,
    /// Moving trucks (some tow a trailer).
    pub moving_trucks: usize,
    /// Moving buses.
    pub moving_buses: usize,
    /// Cars waiting at stop lines (`vehicle.stopped`).
    pub stopped_cars: usize,
    /// Fraction of car-park bays near the route that hold a parked vehicle.
    pub parked_fill: f32,
    /// Road work zones (cones, barriers, a construction vehicle, workers).
    pub work_zones: usize,
    /// Pedestrians walking along sidewalks.
    pub walking_pedestrians: usize,
    /// Pedestrians standing on sidewalks.
    pub standing_pedestrians: usize,
    /// Pedestrians walking over zebra crossings.
    pub crossing_pedestrians: usize,
    /// Cyclists riding in the road.
    pub cyclists: usize,
    /// Motorcyclists riding in the road.
    pub motorcyclists: usize,
    /// Bicycle racks with parked bicycles on sidewalks.
    pub bicycle_racks: usize,
    /// Parked motorcycles on sidewalks.
    pub parked_motorcycles: usize,
    /// Loose traffic cones and barriers on sidewalks and car parks.
    pub loose_cones_barriers: usize,
    /// LiDAR reflectivity of car paint (absent: [`CarPaint::Uniform`]).
    #[serde(default, skip_serializing_if = "CarPaint::is_uniform")]
    pub car_paint: CarPaint,
}

/// LiDAR reflectivity of car paint.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CarPaint {
    /// 0.18 whatever the colour (the presets: the world of every figure measured before the detection limit).
    #[default]
    Uniform,
    /// `0.02 + 0.4 · mean albedo`: black paint 0.05, white 0.36, the palette's mean 0.18. With a detection
    /// limit ([`LidarConfig::detection_range_10pct_m`]) dark cars then thin out first, as on real sensors.
    ByColour,
}

impl CarPaint {
    /// Whether this is the default, [`CarPaint::Uniform`].
    pub fn is_uniform(&self) -> bool {
        *self == CarPaint::Uniform
    }
}

/// HDL-32E-like spinning LiDAR (nuScenes `LIDAR_TOP`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarConfig {
    /// Number of beams (rings), evenly spread over `elevation_deg`.
    pub beams: usize,
    /// Lowest and highest beam elevation (deg); HDL-32E: -30.67, +10.67.
    pub elevation_deg: [f32; 2],
    /// Firings per revolution; 1084 gives 32 x 1084 = 34,688 rays a sweep.
    pub azimuth_steps: usize,
    /// Maximum range (m); rays that hit nothing closer give no point.
    pub max_range_m: f32,
    /// Range noise: uniform in `[-range_noise_m, range_noise_m]` along the ray (m).
    pub range_noise_m: f32,
    /// LiDAR sweeps per keyframe interval (20 Hz sweeps, 2 Hz keyframes: 10).
    pub sweeps_per_keyframe: usize,
    /// Sweeps recorded before the first keyframe of a scene (so multisweep has history at the first sample).
    pub lead_in_sweeps: usize,
    /// Detection limit: the range (m) at which a Lambertian target of 10 % reflectivity seen at normal
    /// incidence still returns reliably. A hit of reflectivity `ρ` at incidence cosine `c` and range `t`
    /// returns with probability `min(1, snr)`, `snr = R10² ρ (0.3 + 0.7 c) / (0.1 t²)` (the received power
    /// falls as 1/t², with the intensity's angular law), so dark, distant and grazing surfaces (black paint,
    /// tyres, far asphalt) thin out first, as on real sensors. `None` (the HDL-32E preset): every hit within
    /// `max_range_m` returns.
    /// Applies to the nuScenes `LIDAR_TOP`; the Waymo writer's lasers ignore it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection_range_10pct_m: Option<f32>,
}

/// When the cameras write images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraRate {
    /// Only the keyframe images (what BEVFusion and the devkit's detection tools use).
    KeyframesOnly,
    /// 12 Hz: the keyframe image plus 5 sweeps per keyframe interval, as in the real data.
    Hz12,
}

/// The six-camera nuScenes rig.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Whether images are rendered at all (without cameras the tables hold no camera rows).
    pub enabled: bool,
    /// Image size as a fraction of the real 1600 x 900 (intrinsics scale with it).
    pub image_scale: f32,
    /// Keyframes only or 12 Hz.
    pub rate: CameraRate,
    /// JPEG quality (1..=100).
    pub jpeg_quality: u8,
}

impl SimConfig {
    /// Small and fast: a 2 x 2 block grid per location, 2 locations, 4 keyframes per scene, 400 x 225 images.
    pub fn tiny() -> Self {
        SimConfig {
            seed: 0,
            version: "v1.0-trainval".to_string(),
            scenes: 2,
            keyframes_per_scene: 4,
            val_every: 4,
            locations: vec![Location::SingaporeOnenorth, Location::BostonSeaport],
            world: WorldConfig {
                blocks_x: 2,
                blocks_y: 2,
                block_pitch_m: 75.0,
                lanes_per_direction: 1,
                lane_width_m: 3.5,
                sidewalk_width_m: 3.5,
                crossing_width_m: 3.0,
                carpark_probability: 0.5,
                tree_spacing_m: 14.0,
                pole_spacing_m: 30.0,
                building_height_m: [6.0, 24.0],
            },
            traffic: TrafficConfig {
                ego_speed_mps: [4.0, 9.0],
                spawn_radius_m: 55.0,
                annotation_range_m: 70.0,
                moving_cars: 8,
                moving_trucks: 3,
                moving_buses: 2,
                stopped_cars: 1,
                parked_fill: 0.5,
                work_zones: 1,
                walking_pedestrians: 8,
                standing_pedestrians: 3,
                crossing_pedestrians: 2,
                cyclists: 2,
                motorcyclists: 1,
                bicycle_racks: 1,
                parked_motorcycles: 1,
                loose_cones_barriers: 3,
                car_paint: CarPaint::Uniform,
            },
            lidar: LidarConfig::hdl32e(),
            cameras: CameraConfig {
                enabled: true,
                image_scale: 0.25,
                rate: CameraRate::KeyframesOnly,
                jpeg_quality: 90,
            },
        }
    }

    /// Closer to the real data: 4 locations with 5 x 5 blocks of two-lane roads, 40 keyframes (20 s) per
    /// scene, denser traffic, full 1600 x 900 images at 12 Hz.
    pub fn nuscenes_like() -> Self {
        let mut cfg = SimConfig::tiny();
        cfg.scenes = 10;
        cfg.keyframes_per_scene = 40;
        cfg.val_every = 5;
        cfg.locations = Location::ALL.to_vec();
        cfg.world.blocks_x = 5;
        cfg.world.blocks_y = 5;
        cfg.world.block_pitch_m = 100.0;
        cfg.world.lanes_per_direction = 2;
        cfg.world.building_height_m = [8.0, 40.0];
        cfg.traffic = TrafficConfig {
            ego_speed_mps: [3.0, 11.0],
            spawn_radius_m: 70.0,
            annotation_range_m: 80.0,
            moving_cars: 30,
            moving_trucks: 6,
            moving_buses: 3,
            stopped_cars: 4,
            parked_fill: 0.7,
            work_zones: 3,
            walking_pedestrians: 30,
            standing_pedestrians: 10,
            crossing_pedestrians: 8,
            cyclists: 5,
            motorcyclists: 4,
            bicycle_racks: 3,
            parked_motorcycles: 4,
            loose_cones_barriers: 8,
            car_paint: CarPaint::Uniform,
        };
        cfg.cameras = CameraConfig {
            enabled: true,
            image_scale: 1.0,
            rate: CameraRate::Hz12,
            jpeg_quality: 90,
        };
        cfg
    }

    /// Checks every documented range; the error names the field and the fault.
    pub fn validate(&self) -> Result<()> {
        let bad =
            |field: &str, why: &str| Err(Error::InvalidArgument(format!("config field {field}: {why}")));
        if self.scenes == 0 || self.scenes > 9999 {
            return bad("scenes", "must be in 1..=9999");
        }
        if self.keyframes_per_scene == 0 || self.keyframes_per_scene > 400 {
            return bad("keyframes_per_scene", "must be in 1..=400");
        }
        if self.val_every == 0 {
            return bad("val_every", "must be at least 1");
        }
        if self.locations.is_empty() {
            return bad("locations", "must name at least one location");
        }
        if self.version.is_empty() || self.version.contains(['/', '\\']) || self.version.starts_with('.') {
            return bad("version", "must be a plain folder name");
        }
        self.world.validate()?;
        self.lidar.validate()?;
        let c = &self.cameras;
        if !(c.image_scale > 0.01 && c.image_scale <= 4.0) {
            return bad("cameras.image_scale", "must be in (0.01, 4]");
        }
        if c.jpeg_quality == 0 || c.jpeg_quality > 100 {
            return bad("cameras.jpeg_quality", "must be in 1..=100");
        }
        let t = &self.traffic;
        if !(t.ego_speed_mps[0] >= 0.0
            && t.ego_speed_mps[1] >= t.ego_speed_mps[0]
            && t.ego_speed_mps[1] < 40.0)
        {
            return bad("traffic.ego_speed_mps", "must be an ordered range in [0, 40)");
        }
        if !(t.parked_fill >= 0.0 && t.parked_fill <= 1.0) {
            return bad("traffic.parked_fill", "must be in [0, 1]");
        }
        if !(t.spawn_radius_m > 0.0 && t.annotation_range_m > 0.0) {
            return bad("traffic.spawn_radius_m", "radii must be positive");
        }
        Ok(())
    }
}

impl WorldConfig {
    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| {
            Err(Error::InvalidArgument(format!(
                "config field world.{field}: {why}"
            )))
        };
        if self.blocks_x == 0 || self.blocks_y == 0 || self.blocks_x > 40 || self.blocks_y > 40 {
            return bad("blocks_x", "blocks must be in 1..=40 along each axis");
        }
        if self.lanes_per_direction == 0 || self.lanes_per_direction > 4 {
            return bad("lanes_per_direction", "must be in 1..=4");
        }
        if !(self.lane_width_m >= 2.5 && self.lane_width_m <= 5.0) {
            return bad("lane_width_m", "must be in [2.5, 5]");
        }
        if !(self.sidewalk_width_m >= 2.0 && self.sidewalk_width_m <= 8.0) {
            return bad("sidewalk_width_m", "must be in [2, 8]");
        }
        if !(self.crossing_width_m >= 1.0 && self.crossing_width_m <= self.sidewalk_width_m) {
            return bad("crossing_width_m", "must be in [1, sidewalk_width_m]");
        }
        let road_m = 2.0 * (self.lanes_per_direction as f32 * self.lane_width_m + self.sidewalk_width_m);
        if !(self.block_pitch_m >= road_m + 30.0 && self.block_pitch_m <= 400.0) {
            return bad(
                "block_pitch_m",
                "must leave at least 30 m of block between sidewalks and be <= 400",
            );
        }
        if !(self.carpark_probability >= 0.0 && self.carpark_probability <= 1.0) {
            return bad("carpark_probability", "must be in [0, 1]");
        }
        if !(self.tree_spacing_m >= 4.0 && self.pole_spacing_m >= 4.0) {
            return bad("tree_spacing_m", "tree and pole spacings must be at least 4 m");
        }
        let [lo, hi] = self.building_height_m;
        if !(lo >= 2.0 && hi >= lo && hi <= 200.0) {
            return bad("building_height_m", "must be an ordered range in [2, 200]");
        }
        Ok(())
    }
}

impl LidarConfig {
    /// The nuScenes Velodyne HDL-32E: 32 beams from -30.67 to +10.67 deg, 1084 firings a turn, 20 Hz.
    pub fn hdl32e() -> Self {
        LidarConfig {
            beams: 32,
            elevation_deg: [-30.67, 10.67],
            azimuth_steps: 1084,
            max_range_m: 100.0,
            range_noise_m: 0.01,
            sweeps_per_keyframe: 10,
            lead_in_sweeps: 9,
            detection_range_10pct_m: None,
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |field: &str, why: &str| {
            Err(Error::InvalidArgument(format!(
                "config field lidar.{field}: {why}"
            )))
        };
        if self.beams < 2 || self.beams > 256 {
            return bad("beams", "must be in 2..=256");
        }
        let [lo, hi] = self.elevation_deg;
        if !(lo >= -89.0 && hi > lo && hi <= 89.0) {
            return bad("elevation_deg", "must be an ordered range in [-89, 89]");
        }
        if self.azimuth_steps < 4 || self.azimuth_steps > 20_000 {
            return bad("azimuth_steps", "must be in 4..=20000");
        }
        if !(self.max_range_m > 1.0 && self.max_range_m <= 500.0) {
            return bad("max_range_m", "must be in (1, 500]");
        }
        if !(self.range_noise_m >= 0.0 && self.range_noise_m <= 0.02) {
            return bad(
                "range_noise_m",
                "must be in [0, 0.02] (boxes keep a 3 cm margin around shapes)",
            );
        }
        if self.sweeps_per_keyframe == 0 || self.sweeps_per_keyframe > 50 {
            return bad("sweeps_per_keyframe", "must be in 1..=50");
        }
        if self.lead_in_sweeps > 50 {
            return bad("lead_in_sweeps", "must be at most 50");
        }
        if let Some(r) = self.detection_range_10pct_m
            && !(r > 1.0 && r <= 1000.0)
        {
            return bad("detection_range_10pct_m", "must be in (1, 1000]");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_bad_values_are_named() {
        SimConfig::tiny().validate().unwrap();
        SimConfig::nuscenes_like().validate().unwrap();
        let mut c = SimConfig::tiny();
        c.lidar.range_noise_m = 0.5;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("lidar.range_noise_m"), "{e}");
        let mut c = SimConfig::tiny();
        c.version = "../x".into();
        assert!(c.validate().is_err());
    }

    #[test]
    fn config_round_trips_through_json_and_refuses_unknown_fields() {
        let c = SimConfig::nuscenes_like();
        let s = serde_json::to_string(&c).unwrap();
        let back: SimConfig = serde_json::from_str(&s).unwrap();
        assert_eq!(back, c);
        let typo = s.replacen("\"scenes\"", "\"scenez\"", 1);
        assert!(serde_json::from_str::<SimConfig>(&typo).is_err());
    }
}
