//! Same seed and config give byte-identical datasets, whatever the thread count; another seed does not.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

fn read_tree(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_same_bytes_across_thread_counts() {
    let mut cfg = common::small_config(11);
    cfg.scenes = 1;
    cfg.keyframes_per_scene = 2;
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    calico_sim::generate(&cfg, a.path(), &|_| {}).unwrap();
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    one_thread.install(|| calico_sim::generate(&cfg, b.path(), &|_| {}).unwrap());
    let ta = read_tree(a.path());
    let tb = read_tree(b.path());
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (name, bytes) in &ta {
        assert!(bytes == &tb[name], "{name} differs between runs");
    }
    assert!(ta.keys().any(|k| k.ends_with(".pcd.bin")) && ta.keys().any(|k| k.ends_with(".jpg")));
    assert!(ta.keys().any(|k| k.ends_with(".png")) && ta.contains_key("v1.0-trainval/splits.json"));

    let mut other = cfg.clone();
    other.seed = 12;
    calico_sim::generate(&other, c.path(), &|_| {}).unwrap();
    let tc = read_tree(c.path());
    let name = "v1.0-trainval/sample_annotation.json";
    assert_ne!(ta[name], tc[name], "a different seed must give a different world");
}

#[test]
fn refuses_a_non_empty_output_folder() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keep.txt"), b"x").unwrap();
    let err = calico_sim::generate(&common::small_config(1), dir.path(), &|_| {}).unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
    assert_eq!(std::fs::read(dir.path().join("keep.txt")).unwrap(), b"x");
}
