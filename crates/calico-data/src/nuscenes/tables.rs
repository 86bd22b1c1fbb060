//! The 13 nuScenes v1.0 tables as typed serde records, read and written as the devkit lays them out.
//!
//! Field names are exactly those on disk (nuscenes-devkit's `nuscenes-devkit/docs/schema_nuscenes.md`). Every
//! struct denies unknown fields, so a typo or a schema change fails at load time with the file, line and
//! field; the only optional field in released data is `category.index` (lidarseg-era `category.json`). An
//! empty string `""` is a null foreign key (`prev`/`next` at a chain end, a missing `visibility_token`).
//!
//! [`Tables`] holds all 13 tables of one version folder (`<root>/v1.0-mini/`, ...). [`Tables::read_dir`] reads
//! them and [`Tables::write_dir`] writes them (each file atomically: temp file in the same folder, then rename),
//! which is how the synthetic world (calico-sim) writes a genuine dataset.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::limits::{MAX_TABLE_BYTES, read_capped};

/// `attribute.json`: a property of an instance that can change (`vehicle.moving`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Attribute {
    /// Unique token.
    pub token: String,
    /// One of [`ATTRIBUTE_NAMES`] in released data.
    pub name: String,
    /// Free text.
    pub description: String,
}

/// `calibrated_sensor.json`: the sensor → ego extrinsic (and camera intrinsic) of one sensor in one log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibratedSensor {
    /// Unique token.
    pub token: String,
    /// → `sensor`.
    pub sensor_token: String,
    /// Sensor origin in the ego frame (m).
    pub translation: [f64; 3],
    /// Sensor → ego rotation, quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// 3×3 camera matrix K (row major) for cameras, `[]` otherwise.
    pub camera_intrinsic: Vec<Vec<f64>>,
}

/// `category.json`: an object category (`vehicle.car`, ...).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Category {
    /// Unique token.
    pub token: String,
    /// Dotted category name, one of [`CATEGORY_NAMES`] in released data.
    pub name: String,
    /// Free text.
    pub description: String,
    /// lidarseg class index; only in the lidarseg-era `category.json`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub index: Option<u32>,
}

/// `ego_pose.json`: the ego → global pose at one timestamp (one per sample_data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoPose {
    /// Unique token.
    pub token: String,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// Ego → global rotation, quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// Ego origin in the global frame (m); z is 0 in released data.
    pub translation: [f64; 3],
}

/// `instance.json`: one tracked object of a scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instance {
    /// Unique token.
    pub token: String,
    /// → `category`.
    pub category_token: String,
    /// Number of annotations of this instance.
    pub nbr_annotations: u32,
    /// → `sample_annotation`, first of the chain.
    pub first_annotation_token: String,
    /// → `sample_annotation`, last of the chain.
    pub last_annotation_token: String,
}

/// `log.json`: one drive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Log {
    /// Unique token.
    pub token: String,
    /// Log name (`n015-2018-07-24-11-22-45+0800`).
    pub logfile: String,
    /// Vehicle name.
    pub vehicle: String,
    /// `YYYY-MM-DD`.
    pub date_captured: String,
    /// One of [`LOCATIONS`]; names the map expansion file.
    pub location: String,
}

/// `map.json`: a semantic-prior raster covering some logs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapRecord {
    /// Unique token.
    pub token: String,
    /// → `log`, every log must appear in some map (the devkit requires it).
    pub log_tokens: Vec<String>,
    /// `"semantic_prior"` in released data.
    pub category: String,
    /// `maps/<token>.png`, relative to the dataset root; the file must exist for the devkit.
    pub filename: String,
}

/// `sample.json`: one annotated keyframe (2 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NuSample {
    /// Unique token.
    pub token: String,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// → `sample`, previous keyframe of the scene or `""`.
    pub prev: String,
    /// → `sample`, next keyframe of the scene or `""`.
    pub next: String,
    /// → `scene`.
    pub scene_token: String,
}

/// `sample_annotation.json`: one 3-D box of one instance in one sample, in the global frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleAnnotation {
    /// Unique token.
    pub token: String,
    /// → `sample`.
    pub sample_token: String,
    /// → `instance`.
    pub instance_token: String,
    /// → `visibility` (`"1"`..`"4"`) or `""`.
    pub visibility_token: String,
    /// → `attribute`, 0 or 1 entries in released data.
    pub attribute_tokens: Vec<String>,
    /// Box centre in the global frame (m).
    pub translation: [f64; 3],
    /// Box size `[w, l, h]` (m).
    pub size: [f64; 3],
    /// Box → global rotation, quaternion `[w, x, y, z]`.
    pub rotation: [f64; 4],
    /// → `sample_annotation` of the same instance, or `""`.
    pub prev: String,
    /// → `sample_annotation` of the same instance, or `""`.
    pub next: String,
    /// LiDAR points inside the box.
    pub num_lidar_pts: u32,
    /// Radar points inside the box.
    pub num_radar_pts: u32,
}

/// `sample_data.json`: one sensor reading (a file), keyframe or sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SampleData {
    /// Unique token.
    pub token: String,
    /// → `sample`: its own sample for a keyframe, the **following** sample for a sweep.
    pub sample_token: String,
    /// → `ego_pose` at this reading's timestamp.
    pub ego_pose_token: String,
    /// → `calibrated_sensor`.
    pub calibrated_sensor_token: String,
    /// Microseconds since the Unix epoch.
    pub timestamp: i64,
    /// `"pcd"` (lidar, radar) or `"jpg"` (camera).
    pub fileformat: String,
    /// Whether this reading belongs to its sample (2 Hz keyframe).
    pub is_key_frame: bool,
    /// Image height in pixels, 0 for non-images.
    pub height: u32,
    /// Image width in pixels, 0 for non-images.
    pub width: u32,
    /// Path of the blob relative to the dataset root.
    pub filename: String,
    /// → `sample_data` of the same sensor, or `""`.
    pub prev: String,
    /// → `sample_data` of the same sensor, or `""`.
    pub next: String,
}

/// `scene.json`: a 20 s sequence of one log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Unique token.
    pub token: String,
    /// → `log`.
    pub log_token: String,
    /// Number of samples.
    pub nbr_samples: u32,
    /// → `sample`.
    pub first_sample_token: String,
    /// → `sample`.
    pub last_sample_token: String,
    /// `scene-0061`, ...; what the splits list.
    pub name: String,
    /// Free text.
    pub description: String,
}

/// `sensor.json`: one sensor channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sensor {
    /// Unique token.
    pub token: String,
    /// `LIDAR_TOP`, `CAM_FRONT`, ...
    pub channel: String,
    /// `camera`, `lidar` or `radar`.
    pub modality: String,
}

/// `visibility.json`: the fraction of an annotation visible in the cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Visibility {
    /// `"1"`..`"4"`.
    pub token: String,
    /// `v0-40`, `v40-60`, `v60-80` or `v80-100`.
    pub level: String,
    /// Free text.
    pub description: String,
}

/// All 13 tables of one nuScenes version folder, in file order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Tables {
    /// `attribute.json`.
    pub attribute: Vec<Attribute>,
    /// `calibrated_sensor.json`.
    pub calibrated_sensor: Vec<CalibratedSensor>,
    /// `category.json`.
    pub category: Vec<Category>,
    /// `ego_pose.json`.
    pub ego_pose: Vec<EgoPose>,
    /// `instance.json`.
    pub instance: Vec<Instance>,
    /// `log.json`.
    pub log: Vec<Log>,
    /// `map.json`.
    pub map: Vec<MapRecord>,
    /// `sample.json`.
    pub sample: Vec<NuSample>,
    /// `sample_annotation.json`.
    pub sample_annotation: Vec<SampleAnnotation>,
    /// `sample_data.json`.
    pub sample_data: Vec<SampleData>,
    /// `scene.json`.
    pub scene: Vec<Scene>,
    /// `sensor.json`.
    pub sensor: Vec<Sensor>,
    /// `visibility.json`.
    pub visibility: Vec<Visibility>,
}

/// The 13 table names, which are also the file stems.
pub const TABLE_NAMES: [&str; 13] = [
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
];

/// The 8 attribute names of nuScenes v1.0 (`eval/detection/constants.py: ATTRIBUTE_NAMES`).
pub const ATTRIBUTE_NAMES: [&str; 8] = [
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
];

/// The 23 raw category names of nuScenes v1.0 `category.json`.
pub const CATEGORY_NAMES: [&str; 23] = [
    "animal",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
    "movable_object.barrier",
    "movable_object.debris",
    "movable_object.pushable_pullable",
    "movable_object.trafficcone",
    "static_object.bicycle_rack",
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
];

/// The 4 visibility levels, index `i` is token `"{i+1}"`.
pub const VISIBILITY_LEVELS: [&str; 4] = ["v0-40", "v40-60", "v60-80", "v80-100"];

/// The 4 map locations (also the map expansion file stems).
pub const LOCATIONS: [&str; 4] = [
    "singapore-onenorth",
    "singapore-hollandvillage",
    "singapore-queenstown",
    "boston-seaport",
];

/// The 10 classes of the nuScenes detection benchmark, in the devkit's `DETECTION_NAMES` order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DetectionClass {
    /// `vehicle.car`.
    Car,
    /// `vehicle.truck`.
    Truck,
    /// `vehicle.bus.bendy`, `vehicle.bus.rigid`.
    Bus,
    /// `vehicle.trailer`.
    Trailer,
    /// `vehicle.construction`.
    ConstructionVehicle,
    /// `human.pedestrian.{adult,child,construction_worker,police_officer}`.
    Pedestrian,
    /// `vehicle.motorcycle`.
    Motorcycle,
    /// `vehicle.bicycle`.
    Bicycle,
    /// `movable_object.trafficcone`.
    TrafficCone,
    /// `movable_object.barrier`.
    Barrier,
}

impl DetectionClass {
    /// All 10 classes in benchmark order (index = class id).
    pub const ALL: [DetectionClass; 10] = [
        DetectionClass::Car,
        DetectionClass::Truck,
        DetectionClass::Bus,
        DetectionClass::Trailer,
        DetectionClass::ConstructionVehicle,
        DetectionClass::Pedestrian,
        DetectionClass::Motorcycle,
        DetectionClass::Bicycle,
        DetectionClass::TrafficCone,
        DetectionClass::Barrier,
    ];

    /// The benchmark name (`"car"`, `"construction_vehicle"`, ...).
    pub fn name(self) -> &'static str {
        match self {
            DetectionClass::Car => "car",
            DetectionClass::Truck => "truck",
            DetectionClass::Bus => "bus",
            DetectionClass::Trailer => "trailer",
            DetectionClass::ConstructionVehicle => "construction_vehicle",
            DetectionClass::Pedestrian => "pedestrian",
            DetectionClass::Motorcycle => "motorcycle",
            DetectionClass::Bicycle => "bicycle",
            DetectionClass::TrafficCone => "traffic_cone",
            DetectionClass::Barrier => "barrier",
        }
    }

    /// The class of a benchmark name, `None` for anything else.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Position in [`DetectionClass::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Maps a raw category name to its detection class (`eval/detection/utils.py:
    /// category_to_detection_name`); `None` for ignored categories (animal, stroller, bicycle_rack, ...).
    pub fn from_category(category: &str) -> Option<Self> {
        Some(match category {
            "vehicle.car" => DetectionClass::Car,
            "vehicle.truck" => DetectionClass::Truck,
            "vehicle.bus.bendy" | "vehicle.bus.rigid" => DetectionClass::Bus,
            "vehicle.trailer" => DetectionClass::Trailer,
            "vehicle.construction" => DetectionClass::ConstructionVehicle,
            "human.pedestrian.adult"
            | "human.pedestrian.child"
            | "human.pedestrian.construction_worker"
            | "human.pedestrian.police_officer" => DetectionClass::Pedestrian,
            "vehicle.motorcycle" => DetectionClass::Motorcycle,
            "vehicle.bicycle" => DetectionClass::Bicycle,
            "movable_object.trafficcone" => DetectionClass::TrafficCone,
            "movable_object.barrier" => DetectionClass::Barrier,
            _ => return None,
        })
    }

    /// Evaluation range in metres (`configs/detection_cvpr_2019.json: class_range`).
    pub fn range_m(self) -> f32 {
        match self {
            DetectionClass::Car
            | DetectionClass::Truck
            | DetectionClass::Bus
            | DetectionClass::Trailer
            | DetectionClass::ConstructionVehicle => 50.0,
            DetectionClass::Pedestrian | DetectionClass::Motorcycle | DetectionClass::Bicycle => 40.0,
            DetectionClass::TrafficCone | DetectionClass::Barrier => 30.0,
        }
    }

    /// The attribute names this class may carry (empty for cones and barriers).
    pub fn attributes(self) -> &'static [&'static str] {
        match self {
            DetectionClass::Car
            | DetectionClass::Truck
            | DetectionClass::Bus
            | DetectionClass::Trailer
            | DetectionClass::ConstructionVehicle => &ATTRIBUTE_NAMES[5..8],
            DetectionClass::Pedestrian => &ATTRIBUTE_NAMES[0..3],
            DetectionClass::Motorcycle | DetectionClass::Bicycle => &ATTRIBUTE_NAMES[3..5],
            DetectionClass::TrafficCone | DetectionClass::Barrier => &[],
        }
    }
}

impl std::fmt::Display for DetectionClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Tables {
    /// Reads the 13 `<name>.json` files of a version folder (`<root>/v1.0-mini`).
    ///
    /// A missing file is [`Error::MissingTable`]; a file that does not parse into the typed records is
    /// [`Error::Json`] naming the file, line and column. Token links are not checked here
    /// (see [`crate::nuscenes::NuScenes::open`]).
    pub fn read_dir(dir: &Path) -> Result<Tables> {
        Ok(Tables {
            attribute: read_table(dir, "attribute")?,
            calibrated_sensor: read_table(dir, "calibrated_sensor")?,
            category: read_table(dir, "category")?,
            ego_pose: read_table(dir, "ego_pose")?,
            instance: read_table(dir, "instance")?,
            log: read_table(dir, "log")?,
            map: read_table(dir, "map")?,
            sample: read_table(dir, "sample")?,
            sample_annotation: read_table(dir, "sample_annotation")?,
            sample_data: read_table(dir, "sample_data")?,
            scene: read_table(dir, "scene")?,
            sensor: read_table(dir, "sensor")?,
            visibility: read_table(dir, "visibility")?,
        })
    }

    /// Writes the 13 tables as `<dir>/<name>.json` (creating `dir`), each atomically.
    ///
    /// Refuses non-finite numbers (JSON has none; serde_json would write `null`, which the devkit rejects).
    pub fn write_dir(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        self.check_finite()?;
        write_table(dir, "attribute", &self.attribute)?;
        write_table(dir, "calibrated_sensor", &self.calibrated_sensor)?;
        write_table(dir, "category", &self.category)?;
        write_table(dir, "ego_pose", &self.ego_pose)?;
        write_table(dir, "instance", &self.instance)?;
        write_table(dir, "log", &self.log)?;
        write_table(dir, "map", &self.map)?;
        write_table(dir, "sample", &self.sample)?;
        write_table(dir, "sample_annotation", &self.sample_annotation)?;
        write_table(dir, "sample_data", &self.sample_data)?;
        write_table(dir, "scene", &self.scene)?;
        write_table(dir, "sensor", &self.sensor)?;
        write_table(dir, "visibility", &self.visibility)
    }

    fn check_finite(&self) -> Result<()> {
        let bad = |table: &'static str, token: &str| Error::BadRecord {
            table,
            token: token.to_string(),
            reason: "non-finite number cannot be written as json".to_string(),
        };
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        for r in &self.calibrated_sensor {
            let k_ok = r.camera_intrinsic.iter().all(|row| finite(row));
            if !(finite(&r.translation) && finite(&r.rotation) && k_ok) {
                return Err(bad("calibrated_sensor", &r.token));
            }
        }
        for r in &self.ego_pose {
            if !(finite(&r.translation) && finite(&r.rotation)) {
                return Err(bad("ego_pose", &r.token));
            }
        }
        for r in &self.sample_annotation {
            if !(finite(&r.translation) && finite(&r.rotation) && finite(&r.size)) {
                return Err(bad("sample_annotation", &r.token));
            }
        }
        Ok(())
    }
}

/// Path of table `name` in version folder `dir`.
pub fn table_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.json"))
}

fn read_table<T: DeserializeOwned>(dir: &Path, name: &'static str) -> Result<Vec<T>> {
    let path = table_path(dir, name);
    // The whole file is read at once: serde_json parses a slice several times faster than a reader, and the
    // largest real table (trainval sample_data.json) is about 1 GB of text.
    let bytes = match read_capped(&path, "table", MAX_TABLE_BYTES) {
        Ok(b) => b,
        Err(Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            return Err(Error::MissingTable { table: name, path });
        }
        Err(e) => return Err(e),
    };
    parse_table(&bytes, &path)
}

/// Parses the bytes of one table file (`origin` names it in errors, [`Error::Json`] with line and column).
///
/// Allocation follows the bytes parsed (serde_json sizes nothing from the input), and nesting deeper than
/// serde_json's recursion limit (128) is an error, not a stack overflow.
pub fn parse_table<T: DeserializeOwned>(bytes: &[u8], origin: &Path) -> Result<Vec<T>> {
    serde_json::from_slice(bytes).map_err(|source| Error::Json {
        path: origin.to_path_buf(),
        source,
    })
}

fn write_table<T: Serialize>(dir: &Path, name: &str, records: &[T]) -> Result<()> {
    let path = table_path(dir, name);
    write_atomic(&path, |w| {
        serde_json::to_writer_pretty(&mut *w, records).map_err(std::io::Error::other)?;
        w.write_all(b"\n")
    })
}

/// Writes `path` atomically through calico-io (a temporary sibling, synced, then renamed; the folder is created
/// first), with calico-data's error naming `path`.
pub fn write_atomic(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    calico_io::write_atomic_with(path, fill).map_err(|e| match e {
        calico_io::Error::Io { source, .. } => Error::io(path, source),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_round_trip_names_and_categories() {
        for c in DetectionClass::ALL {
            assert_eq!(DetectionClass::from_name(c.name()), Some(c));
            assert_eq!(DetectionClass::ALL[c.index()], c);
        }
        let mapped = CATEGORY_NAMES
            .iter()
            .filter(|n| DetectionClass::from_category(n).is_some())
            .count();
        assert_eq!(mapped, 14);
        assert_eq!(DetectionClass::from_category("human.pedestrian.stroller"), None);
        assert_eq!(
            DetectionClass::from_category("vehicle.bus.bendy"),
            Some(DetectionClass::Bus)
        );
    }

    #[test]
    fn unknown_field_is_refused() {
        let json = r#"[{"token": "a", "name": "x", "description": "", "extra": 1}]"#;
        let r: std::result::Result<Vec<Attribute>, _> = serde_json::from_str(json);
        assert!(r.is_err());
        let json = r#"[{"token": "a", "name": "x", "description": "", "index": 3}]"#;
        let r: Vec<Category> = serde_json::from_str(json).unwrap();
        assert_eq!(r[0].index, Some(3));
    }

    #[test]
    fn write_then_read_is_identity_and_missing_table_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut t = Tables::default();
        t.sensor.push(Sensor {
            token: "s".into(),
            channel: "LIDAR_TOP".into(),
            modality: "lidar".into(),
        });
        t.category.push(Category {
            token: "c".into(),
            name: "vehicle.car".into(),
            description: String::new(),
            index: None,
        });
        t.write_dir(dir.path()).unwrap();
        assert_eq!(Tables::read_dir(dir.path()).unwrap(), t);
        std::fs::remove_file(dir.path().join("ego_pose.json")).unwrap();
        let err = Tables::read_dir(dir.path()).unwrap_err();
        assert!(
            matches!(
                err,
                Error::MissingTable {
                    table: "ego_pose",
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("ego_pose.json"));
    }

    #[test]
    fn non_finite_is_not_written() {
        let dir = tempfile::tempdir().unwrap();
        let mut t = Tables::default();
        t.ego_pose.push(EgoPose {
            token: "e".into(),
            timestamp: 0,
            rotation: [1.0, 0.0, 0.0, 0.0],
            translation: [f64::NAN, 0.0, 0.0],
        });
        assert!(matches!(
            t.write_dir(dir.path()),
            Err(Error::BadRecord {
                table: "ego_pose",
                ..
            })
        ));
    }
}
