//! Writes the hand-made nuScenes fixture: `cargo run -p calico-data --example write_fixture -- OUT_DIR
//! [tiny | realistic SCENES SAMPLES_PER_SCENE [WIDTH HEIGHT]]` (realistic: 34k points per sweep, 20 Hz, 1600x900
//! JPEGs unless WIDTH HEIGHT are given).

use calico_data::nuscenes::fixture::{FixtureSpec, write_fixture};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = args
        .first()
        .ok_or("usage: write_fixture OUT_DIR [tiny | realistic SCENES SAMPLES]")?;
    let spec = match args.get(1).map(String::as_str) {
        None | Some("tiny") => FixtureSpec::tiny(),
        Some("realistic") => {
            let scenes = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
            let samples = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(4);
            let mut spec = FixtureSpec::realistic(scenes, samples);
            if let (Some(w), Some(h)) = (args.get(4), args.get(5)) {
                spec.image_size = Some([w.parse()?, h.parse()?]);
            }
            spec
        }
        Some(other) => return Err(format!("unknown preset {other}").into()),
    };
    let t0 = std::time::Instant::now();
    let tables = write_fixture(std::path::Path::new(out), &spec)?;
    eprintln!(
        "wrote {} scenes, {} samples, {} sample_data to {out}/{} in {:.1} s",
        tables.scene.len(),
        tables.sample.len(),
        tables.sample_data.len(),
        spec.version,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
