//! Bad input gets an error naming the file (or table, field and token) and the fault, never a panic.

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};
use calico_data::nuscenes::{NuScenes, Tables};
use calico_data::{Error, LoadOptions};

struct Fixture {
    dir: tempfile::TempDir,
    version: String,
}

impl Fixture {
    fn new() -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let spec = FixtureSpec::tiny();
        write_fixture(dir.path(), &spec).unwrap();
        Fixture {
            dir,
            version: spec.version,
        }
    }

    fn tables_dir(&self) -> std::path::PathBuf {
        self.dir.path().join(&self.version)
    }

    fn edit(&self, f: impl FnOnce(&mut Tables)) {
        let mut t = Tables::read_dir(&self.tables_dir()).unwrap();
        f(&mut t);
        t.write_dir(&self.tables_dir()).unwrap();
    }

    fn open(&self) -> calico_data::Result<NuScenes> {
        NuScenes::open(self.dir.path(), &self.version)
    }

    /// The keyframe LIDAR_TOP file of the first sample.
    fn first_lidar_file(&self, nusc: &NuScenes) -> std::path::PathBuf {
        let sd = nusc.keyframe(nusc.scene_samples(0)[0], "LIDAR_TOP").unwrap();
        nusc.root().join(&nusc.tables().sample_data[sd].filename)
    }
}

#[test]
fn point_file_with_a_partial_point_is_refused() {
    let f = Fixture::new();
    let nusc = f.open().unwrap();
    let path = f.first_lidar_file(&nusc);
    let mut bytes = std::fs::read(&path).unwrap();
    bytes.truncate(bytes.len() - 3);
    std::fs::write(&path, &bytes).unwrap();
    let err = nusc
        .load(nusc.scene_samples(0)[0], &LoadOptions::nuscenes())
        .unwrap_err();
    assert!(matches!(err, Error::BadPointFile { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains(path.to_str().unwrap()) && msg.contains("multiple of 20"),
        "{msg}"
    );
}

#[test]
fn non_finite_points_are_dropped_and_counted() {
    let f = Fixture::new();
    let nusc = f.open().unwrap();
    let sample = nusc.scene_samples(0)[0];
    let before = nusc.multisweep(sample, 1, 1.0).unwrap();
    let path = f.first_lidar_file(&nusc);
    let mut floats: Vec<f32> = std::fs::read(&path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    // Point 1 gets a NaN x, point 2 an infinite z (neither is a close point in the fixture).
    floats[5] = f32::NAN;
    floats[12] = f32::INFINITY;
    let bytes: Vec<u8> = floats.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&path, bytes).unwrap();
    let after = nusc.multisweep(sample, 1, 1.0).unwrap();
    assert_eq!(after.stats.invalid_dropped, 2);
    assert_eq!(after.cloud.len(), before.cloud.len() - 2);
    assert!(after.cloud.as_flat().iter().all(|v| v.is_finite()));
}

#[test]
fn missing_table_is_named() {
    let f = Fixture::new();
    std::fs::remove_file(f.tables_dir().join("sample_annotation.json")).unwrap();
    let err = f.open().unwrap_err();
    assert!(
        matches!(
            err,
            Error::MissingTable {
                table: "sample_annotation",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("sample_annotation.json"));
}

#[test]
fn malformed_table_names_file_and_line() {
    let f = Fixture::new();
    std::fs::write(f.tables_dir().join("scene.json"), "[{\"token\": 3}]").unwrap();
    let err = f.open().unwrap_err();
    assert!(matches!(err, Error::Json { .. }), "{err}");
    assert!(
        err.to_string().contains("scene.json") && err.to_string().contains("line 1"),
        "{err}"
    );
}

#[test]
fn missing_blob_is_named() {
    let f = Fixture::new();
    let nusc = f.open().unwrap();
    let path = f.first_lidar_file(&nusc);
    std::fs::remove_file(&path).unwrap();
    let err = nusc
        .load(nusc.scene_samples(0)[0], &LoadOptions::nuscenes())
        .unwrap_err();
    assert!(matches!(err, Error::Io { .. }), "{err}");
    assert!(err.to_string().contains(path.to_str().unwrap()));
}

#[test]
fn dangling_token_names_table_field_and_token() {
    let f = Fixture::new();
    f.edit(|t| t.sample_annotation[3].instance_token = "no-such-instance".into());
    let err = f.open().unwrap_err();
    match &err {
        Error::DanglingToken {
            table,
            field,
            token,
            target,
        } => {
            assert_eq!(
                (*table, *field, token.as_str(), *target),
                (
                    "sample_annotation",
                    "instance_token",
                    "no-such-instance",
                    "instance"
                )
            );
        }
        other => panic!("unexpected {other}"),
    }
    let f = Fixture::new();
    f.edit(|t| t.sample_data[5].prev = "gone".into());
    let err = f.open().unwrap_err();
    assert!(
        matches!(
            err,
            Error::DanglingToken {
                table: "sample_data",
                field: "prev",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn filenames_escaping_the_root_are_refused() {
    for bad in [
        "../outside.pcd.bin",
        "samples/../../outside.pcd.bin",
        "/etc/passwd",
    ] {
        let f = Fixture::new();
        f.edit(|t| t.sample_data[0].filename = bad.into());
        let err = f.open().unwrap_err();
        assert!(
            matches!(
                err,
                Error::PathEscapesRoot {
                    table: "sample_data",
                    ..
                }
            ),
            "{bad}: {err}"
        );
        assert!(err.to_string().contains(bad));
    }
    let f = Fixture::new();
    f.edit(|t| t.map[0].filename = "../map.png".into());
    assert!(matches!(
        f.open().unwrap_err(),
        Error::PathEscapesRoot { table: "map", .. }
    ));
    let f = Fixture::new();
    assert!(matches!(
        NuScenes::open(f.dir.path(), "../x"),
        Err(Error::InvalidArgument(_))
    ));
}

#[test]
fn undecodable_image_is_named() {
    let f = Fixture::new();
    let nusc = f.open().unwrap();
    let sample = nusc.scene_samples(0)[0];
    let sd = nusc.keyframe(sample, "CAM_BACK").unwrap();
    let path = nusc.root().join(&nusc.tables().sample_data[sd].filename);
    std::fs::write(&path, b"\xff\xd8\xff\xe0 this is not a jpeg").unwrap();
    let err = nusc.load(sample, &LoadOptions::nuscenes()).unwrap_err();
    assert!(matches!(err, Error::ImageDecode { .. }), "{err}");
    assert!(err.to_string().contains("CAM_BACK"));
    // Without images the same sample loads.
    assert!(nusc.load(sample, &LoadOptions::keyframe_lidar_only()).is_ok());
}

#[test]
fn broken_pose_and_duplicate_tokens_are_refused() {
    let f = Fixture::new();
    f.edit(|t| t.ego_pose[2].rotation = [0.0; 4]);
    assert!(matches!(
        f.open().unwrap_err(),
        Error::BadRecord {
            table: "ego_pose",
            ..
        }
    ));
    let f = Fixture::new();
    f.edit(|t| {
        let dup = t.sample[0].clone();
        t.sample.push(dup);
    });
    assert!(matches!(
        f.open().unwrap_err(),
        Error::DuplicateToken { table: "sample", .. }
    ));
    let f = Fixture::new();
    f.edit(|t| t.calibrated_sensor[1].camera_intrinsic = vec![vec![1.0, 2.0]]);
    assert!(matches!(
        f.open().unwrap_err(),
        Error::BadRecord {
            table: "calibrated_sensor",
            ..
        }
    ));
}
