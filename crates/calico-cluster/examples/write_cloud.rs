//! Writes the seeded synthetic driving clouds of the benchmarks as `.pcd.bin` files (5 float32 a point).
//!
//! `cargo run -p calico-cluster --example write_cloud -- OUT_DIR` writes `sweep_34k.bin` (one sweep) and
//! `sweeps_340k.bin` (ten sweeps), seed 0, the clouds of `benches/dbscan.rs`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    use calico_cluster::synthetic::{SceneConfig, driving_scene};
    let dir = std::path::PathBuf::from(std::env::args().nth(1).ok_or("usage: write_cloud OUT_DIR")?);
    std::fs::create_dir_all(&dir)?;
    for (name, cfg) in [
        ("sweep_34k.bin", SceneConfig::sweep(0)),
        ("sweeps_340k.bin", SceneConfig::ten_sweeps(0)),
    ] {
        let cloud = driving_scene(&cfg);
        let bytes: Vec<u8> = cloud.to_pcd_bin().iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(dir.join(name), bytes)?;
        println!("{name}: {} points", cloud.points.len());
    }
    Ok(())
}
