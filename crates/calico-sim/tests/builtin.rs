//! The built-in worlds: written once, whole, into their folder (`calico_sim::ensure_world`).

use calico_data::DatasetKind;

fn tfrecords(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter(|e| {
                e.as_ref()
                    .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "tfrecord"))
            })
            .count()
        })
        .unwrap_or(0)
}

#[test]
fn a_waymo_world_has_training_and_validation_segments_and_is_written_once() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("waymo-synthetic");
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = 3;
    sim.keyframes_per_scene = 1;
    sim.cameras.enabled = false;
    assert!(calico_sim::ensure_world(&sim, &root, DatasetKind::Waymo, &|_| {}).unwrap());
    assert_eq!(tfrecords(&root.join("training")), 2);
    assert_eq!(tfrecords(&root.join("validation")), 1);
    assert!(calico_sim::world_exists(DatasetKind::Waymo, &root, ""));
    assert!(!calico_sim::ensure_world(&sim, &root, DatasetKind::Waymo, &|_| {}).unwrap());
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers.len(), 1, "no temporary folder is left: {leftovers:?}");
}

#[test]
fn a_nuscenes_world_is_generated_into_an_empty_folder_and_then_reused() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("synthetic");
    std::fs::create_dir(&root).unwrap();
    let mut sim = calico_sim::SimConfig::tiny();
    sim.scenes = 1;
    sim.keyframes_per_scene = 1;
    sim.cameras.enabled = false;
    assert!(calico_sim::ensure_world(&sim, &root, DatasetKind::NuScenes, &|_| {}).unwrap());
    assert!(root.join(&sim.version).join("sample.json").is_file());
    assert!(!calico_sim::ensure_world(&sim, &root, DatasetKind::NuScenes, &|_| {}).unwrap());
}
