//! Times `NuScenes::load` (10 sweeps + 6 decoded images + boxes) per keyframe:
//! `cargo run --release -p calico-data --example bench_reader -- ROOT VERSION ROUNDS`.
//! Prints one JSON object: the per-keyframe times of every round (ms) and their median.

use std::time::Instant;

use calico_data::LoadOptions;
use calico_data::nuscenes::NuScenes;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [root, version, rounds] = args.as_slice() else {
        return Err("usage: bench_reader ROOT VERSION ROUNDS".into());
    };
    let rounds: usize = rounds.parse()?;
    let t_open = Instant::now();
    let nusc = NuScenes::open(root, version)?;
    let open_ms = t_open.elapsed().as_secs_f64() * 1e3;
    let samples: Vec<usize> = nusc.ordered_samples().collect();
    let options = LoadOptions::nuscenes();
    let mut times_ms = Vec::new();
    let mut points = 0;
    for _ in 0..rounds {
        for &s in &samples {
            let t = Instant::now();
            let sample = nusc.load(s, &options)?;
            times_ms.push(t.elapsed().as_secs_f64() * 1e3);
            points = sample.lidar.len();
            assert_eq!(sample.cameras.len(), 6);
        }
    }
    // Component times on the last keyframe (same options), to see where a keyframe's time goes.
    let last = *samples.last().ok_or("empty dataset")?;
    let component = |f: &dyn Fn() -> calico_data::Result<()>| -> Result<f64, calico_data::Error> {
        let t = Instant::now();
        for _ in 0..rounds {
            f()?;
        }
        Ok(t.elapsed().as_secs_f64() * 1e3 / rounds as f64)
    };
    let multisweep_ms = component(&|| nusc.multisweep(last, 10, 1.0).map(|_| ()))?;
    let cameras_ms = component(&|| nusc.cameras(last).map(|_| ()))?;
    let boxes_ms = component(&|| nusc.annotations(last).map(|_| ()))?;
    let mut sorted = times_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
    println!(
        "{}",
        serde_json::json!({
            "open_ms": open_ms,
            "keyframes": samples.len(),
            "threads": rayon::current_num_threads(),
            "points_last": points,
            "median_ms": median,
            "multisweep_ms": multisweep_ms,
            "cameras_ms": cameras_ms,
            "boxes_ms": boxes_ms,
            "times_ms": times_ms,
        })
    );
    Ok(())
}
