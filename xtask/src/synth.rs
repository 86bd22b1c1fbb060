//! `cargo xtask synth`: write the procedural driving world (calico-sim) as a genuine nuScenes v1.0 dataset, or
//! with `--format waymo` as a Waymo Open Dataset v1 folder (one TFRecord of `Frame` protos per segment; scenes
//! are segments and `--keyframes-per-scene` counts its 10 Hz frames).

use std::path::PathBuf;

use anyhow::Context;
use calico_sim::SimConfig;
use calico_sim::config::{CameraRate, CarPaint};

use crate::info::DatasetKind;

/// Which preset the options start from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// Small and fast (2 x 2 blocks, 4 keyframes a scene, 400 x 225 images).
    Tiny,
    /// Closer to nuScenes (5 x 5 blocks, 4 locations, 40 keyframes a scene, 1600 x 900 at 12 Hz).
    NuscenesLike,
}

/// Camera rate on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Rate {
    /// Keyframe images only.
    Keyframes,
    /// 12 Hz: keyframe images plus 5 sweeps per keyframe interval.
    Hz12,
}

/// Car paint reflectivity on the command line ([`CarPaint`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Paint {
    /// 0.18 whatever the colour (the presets).
    Uniform,
    /// From the colour: black 0.05, white 0.36.
    ByColour,
}

impl Paint {
    /// The simulator's paint law.
    pub fn car_paint(self) -> CarPaint {
        match self {
            Paint::Uniform => CarPaint::Uniform,
            Paint::ByColour => CarPaint::ByColour,
        }
    }
}

/// Arguments of `cargo xtask synth`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Number of scenes.
    #[arg(long)]
    pub scenes: usize,
    /// Output folder (must be empty or not exist).
    #[arg(long)]
    pub out: PathBuf,
    /// On-disk format: nuScenes v1.0 tables and blobs, or Waymo v1 TFRecords (`--version` and
    /// `--camera-rate` do not apply to Waymo).
    #[arg(long, value_enum, default_value_t = DatasetKind::Nuscenes)]
    pub format: DatasetKind,
    /// Master seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Preset the other options override.
    #[arg(long, value_enum, default_value_t = Preset::Tiny)]
    pub preset: Preset,
    /// Image size as a fraction of 1600 x 900.
    #[arg(long)]
    pub image_scale: Option<f32>,
    /// Keyframes (annotated samples at 2 Hz) per scene.
    #[arg(long)]
    pub keyframes_per_scene: Option<usize>,
    /// Every N-th scene goes to the validation split (`synth_val`); 1 makes an evaluation-only world.
    #[arg(long)]
    pub val_every: Option<usize>,
    /// Camera rate.
    #[arg(long, value_enum)]
    pub camera_rate: Option<Rate>,
    /// LiDAR detection limit: the range (m) at which a 10 % reflective target at normal incidence still
    /// returns; darker, farther and more grazing hits give no point (default: none, every hit returns).
    #[arg(long)]
    pub lidar_range_10pct_m: Option<f32>,
    /// LiDAR reflectivity of car paint (default uniform; by-colour: dark cars reflect less).
    #[arg(long, value_enum)]
    pub car_paint: Option<Paint>,
    /// Write no camera images (LiDAR only).
    #[arg(long)]
    pub no_cameras: bool,
    /// Table folder name.
    #[arg(long)]
    pub version: Option<String>,
    /// Also write the resolved config and the generation summary (with the per-keyframe truth) as JSON here
    /// (outside the dataset folder).
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
}

impl Args {
    fn config(&self) -> SimConfig {
        let mut cfg = match self.preset {
            Preset::Tiny => SimConfig::tiny(),
            Preset::NuscenesLike => SimConfig::nuscenes_like(),
        };
        cfg.seed = self.seed;
        cfg.scenes = self.scenes;
        if let Some(s) = self.image_scale {
            cfg.cameras.image_scale = s;
        }
        if let Some(k) = self.keyframes_per_scene {
            cfg.keyframes_per_scene = k;
        }
        if let Some(n) = self.val_every {
            cfg.val_every = n;
        }
        if let Some(r) = self.camera_rate {
            cfg.cameras.rate = match r {
                Rate::Keyframes => CameraRate::KeyframesOnly,
                Rate::Hz12 => CameraRate::Hz12,
            };
        }
        if self.lidar_range_10pct_m.is_some() {
            cfg.lidar.detection_range_10pct_m = self.lidar_range_10pct_m;
        }
        if let Some(p) = self.car_paint {
            cfg.traffic.car_paint = p.car_paint();
        }
        if self.no_cameras {
            cfg.cameras.enabled = false;
        }
        if let Some(v) = &self.version {
            cfg.version = v.clone();
        }
        cfg
    }
}

/// Runs `cargo xtask synth`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = args.config();
    cfg.validate()?;
    if args.format == DatasetKind::Waymo {
        return run_waymo(&args, &cfg);
    }
    let total = calico_sim::work_units(&cfg);
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} sweeps+frames ({per_sec}, eta {eta})",
        )
        .context("progress bar template")?,
    );
    let summary = calico_sim::generate(&cfg, &args.out, &|n| bar.inc(n))
        .with_context(|| format!("generating the synthetic dataset into {}", args.out.display()))?;
    bar.finish_and_clear();
    let keyframes = summary.samples.max(1) as f64;
    println!(
        "wrote {} ({}): {} scenes, {} samples, {} sample_data ({} LiDAR sweeps, {} images), {} annotations",
        summary.root.display(),
        summary.version,
        summary.scenes,
        summary.samples,
        summary.sample_data,
        summary.lidar_sweeps,
        summary.camera_images,
        summary.annotations
    );
    println!(
        "mean {:.0} LiDAR points per keyframe; {:.2} s wall, {:.3} s per keyframe on {} threads",
        summary.mean_points_per_keyframe,
        summary.wall_s,
        summary.wall_s / keyframes,
        rayon::current_num_threads()
    );
    let per_cat: Vec<String> = summary
        .per_category
        .iter()
        .map(|(k, v)| format!("{k}: {v}"))
        .collect();
    println!("annotations per category: {}", per_cat.join(", "));
    if let Some(path) = &args.summary_json {
        let json = serde_json::json!({ "config": cfg, "summary": summary });
        std::fs::write(path, serde_json::to_vec_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// `cargo xtask synth --format waymo`.
fn run_waymo(args: &Args, cfg: &SimConfig) -> anyhow::Result<()> {
    if args.version.is_some() || args.camera_rate.is_some() {
        anyhow::bail!("--version and --camera-rate apply to the nuScenes format only");
    }
    let bar = indicatif::ProgressBar::new(calico_sim::waymo_work_units(cfg));
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames ({per_sec}, eta {eta})",
        )
        .context("progress bar template")?,
    );
    let summary = calico_sim::generate_waymo(cfg, &args.out, &calico_sim::WaymoOptions::default(), &|n| {
        bar.inc(n)
    })
    .with_context(|| {
        format!(
            "generating the synthetic Waymo dataset into {}",
            args.out.display()
        )
    })?;
    bar.finish_and_clear();
    println!(
        "wrote {} (waymo): {} segments, {} frames, {} lasers, {} cameras, {} laser labels",
        summary.root.display(),
        summary.files.len(),
        summary.frames,
        summary.lasers.len(),
        summary.cameras.len(),
        summary.labels_per_type.values().sum::<usize>()
    );
    println!(
        "mean {:.0} points per frame (first return, all lasers); {:.2} s wall, {:.3} s per frame on {} threads",
        summary.mean_points_per_frame,
        summary.wall_s,
        summary.wall_s / summary.frames.max(1) as f64,
        rayon::current_num_threads()
    );
    let per_type: Vec<String> = summary
        .labels_per_type
        .iter()
        .map(|(k, v)| format!("{k}: {v}"))
        .collect();
    println!("labels per type: {}", per_type.join(", "));
    if let Some(path) = &args.summary_json {
        let files: Vec<String> = summary.files.iter().map(|f| f.display().to_string()).collect();
        let json = serde_json::json!({
            "config": cfg,
            "summary": {"files": files, "frames": summary.frames, "labels_per_type": summary.labels_per_type,
                        "mean_points_per_frame": summary.mean_points_per_frame, "wall_s": summary.wall_s},
        });
        std::fs::write(path, serde_json::to_vec_pretty(&json)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::parse_args;

    fn config(flags: &[&str]) -> SimConfig {
        let mut argv = vec!["synth", "--scenes", "3", "--out", "/tmp/w"];
        argv.extend_from_slice(flags);
        parse_args::<Args>(&argv).unwrap().config()
    }

    #[test]
    fn val_every_sets_the_validation_split_and_zero_is_refused() {
        assert_eq!(config(&[]).val_every, SimConfig::tiny().val_every);
        let eval_only = config(&["--val-every", "1"]);
        assert_eq!((eval_only.val_every, eval_only.scenes), (1, 3));
        assert!(eval_only.validate().is_ok());
        assert!(config(&["--val-every", "0"]).validate().is_err());
    }

    #[test]
    fn lidar_range_sets_the_detection_limit_and_bad_values_are_refused() {
        assert_eq!(config(&[]).lidar.detection_range_10pct_m, None);
        let weak = config(&["--lidar-range-10pct-m", "25"]);
        assert_eq!(weak.lidar.detection_range_10pct_m, Some(25.0));
        assert!(weak.validate().is_ok());
        let e = config(&["--lidar-range-10pct-m", "0.5"])
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("lidar.detection_range_10pct_m"), "{e}");
    }
}
