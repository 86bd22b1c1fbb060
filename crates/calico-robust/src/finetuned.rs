//! The harnesses on a fine-tune run folder (calico-finetune's [`FinetunedModel`]): the [`Detector`] adapter,
//! the trace library of the run's training split, and [`attack_dir`] / [`corrupt_dir`], which write their
//! JSON, Markdown and PNG files into the run folder.

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use calico_data::Sample;
use calico_data::nuscenes::{NuScenes, NuScenesSplit, Split};
use calico_finetune::{DeviceSpec, FinetunedModel};
use calico_models::config::NUSCENES_CLASSES;
use calico_models::heads::Detection;

use crate::corrupt::Corruption;
use crate::error::{Error, Result};
use crate::harness::{
    AttackReport, CeTable, CorruptConfig, CorruptionReport, Detector, attack_run, corrupt_run,
    corruption_errors,
};
use crate::report::{
    attack_curves, attack_markdown, corrupt_markdown, corruption_curves, load_json, plot_curves, save_json,
};
use crate::spoof::{AttackConfig, TraceLibrary};
use calico_io::write_atomic;

/// Files the harnesses write into a run folder.
pub const ATTACK_JSON: &str = "attack.json";
/// The attack table.
pub const ATTACK_MD: &str = "attack.md";
/// The attack plot.
pub const ATTACK_PNG: &str = "attack.png";
/// The corruption sweep.
pub const CORRUPT_JSON: &str = "corrupt.json";
/// The corruption table.
pub const CORRUPT_MD: &str = "corrupt.md";
/// The corruption plot.
pub const CORRUPT_PNG: &str = "corrupt.png";
/// The reference's sweep when it was computed for this run (the reference folder is never written).
pub const REFERENCE_JSON: &str = "corrupt_reference.json";

/// A fine-tuned detection model as a [`Detector`].
#[derive(Debug)]
pub struct FinetunedDetector {
    model: FinetunedModel,
    name: String,
    run_dir: PathBuf,
    eval_set: NuScenes,
    eval_split: Split,
}

fn model_err(name: &str) -> impl FnOnce(calico_finetune::Error) -> Error + '_ {
    move |e| Error::Model {
        model: name.to_string(),
        reason: e.to_string(),
    }
}

impl FinetunedDetector {
    /// Opens a fine-tune run folder (named after the folder in reports) on the device the run trained on.
    pub fn load(run_dir: &Path) -> Result<Self> {
        Self::load_on(run_dir, None)
    }

    /// [`FinetunedDetector::load`] on `device` when given instead of the run's own
    /// ([`FinetunedModel::load_on`]).
    pub fn load_on(run_dir: &Path, device: Option<DeviceSpec>) -> Result<Self> {
        let name = run_dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| run_dir.display().to_string());
        let model = FinetunedModel::load_on(run_dir, device).map_err(model_err(&name))?;
        if model.config().model.heads.object.is_none() {
            return Err(Error::Model {
                model: name,
                reason: "has no detection head (a segmentation run?)".into(),
            });
        }
        let cfg = model.config();
        let eval_set = NuScenes::open(cfg.eval_root(), &cfg.data.version)?;
        let eval_split = Split::parse(&cfg.data.eval_split);
        Ok(Self {
            model,
            name,
            run_dir: run_dir.to_path_buf(),
            eval_set,
            eval_split,
        })
    }

    /// The wrapped model.
    pub fn model(&self) -> &FinetunedModel {
        &self.model
    }

    /// The run folder.
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    /// The evaluation split's samples, as evaluation feeds them.
    pub fn eval_samples(&self) -> Result<Vec<Sample>> {
        self.model.eval_samples().map_err(model_err(&self.name))
    }

    /// The car traces of the run's whole training split (keyframe sweep only; not limited to the label
    /// fraction: the attacker's traces need no labels of the victim).
    pub fn training_traces(&self, min_points: usize) -> Result<TraceLibrary> {
        let cfg = self.model.config();
        let nusc = Arc::new(NuScenes::open(&cfg.data.root, &cfg.data.version)?);
        let options = calico_data::LoadOptions {
            sweeps: 1,
            min_distance_m: cfg.data.min_distance_m,
            load_images: false,
        };
        let split = NuScenesSplit::new(nusc, &Split::parse(&cfg.data.train_split), options)?;
        TraceLibrary::from_dataset(&split, min_points)
    }
}

impl Detector for FinetunedDetector {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn car_label(&self) -> usize {
        NUSCENES_CLASSES.iter().position(|c| *c == "car").unwrap_or(0)
    }

    fn predict(&self, samples: &[Sample]) -> Result<Vec<Vec<Detection>>> {
        self.model.predict(samples).map_err(model_err(&self.name))
    }

    /// The points the LiDAR branch's voxelisation (pillars or VoxelNet's hard voxels) keeps of the sweep as
    /// evaluation feeds it (identity augmentation: the points in `sample.lidar.points` order); `None` for a
    /// camera-only model.
    fn kept_points(&self, sample: &Sample) -> Result<Option<Vec<bool>>> {
        let Some(lidar) = &self.model.config().model.lidar else {
            return Ok(None);
        };
        let points: Vec<[f32; calico_models::lidar::POINT_DIMS]> = sample
            .lidar
            .points
            .iter()
            .map(|p| [p.x_m, p.y_m, p.z_m, p.intensity, p.time_lag_s])
            .collect();
        let kept = lidar.kept_points(&points, false).map_err(|e| Error::Model {
            model: self.name.clone(),
            reason: e.to_string(),
        })?;
        Ok(Some(kept))
    }

    /// NDS as calico-eval (= nuscenes-devkit) computes it on the given samples. The devkit evaluates whole
    /// splits; when `samples` is a part of the evaluation split, the other samples are added without boxes
    /// and then left out of the evaluated set, so the metric is that of exactly these samples.
    fn nds(&self, samples: &[Sample], detections: &[Vec<Detection>]) -> Result<f64> {
        let mut sub = self
            .model
            .submission(samples, detections)
            .map_err(model_err(&self.name))?;
        let given: HashSet<&str> = samples.iter().map(|s| s.token.as_str()).collect();
        let table = &self.eval_set.tables().sample;
        for i in calico_eval::boxes::split_samples(&self.eval_set, &self.eval_split)? {
            if !given.contains(table[i].token.as_str()) {
                sub.results.0.push((table[i].token.clone(), Vec::new()));
            }
        }
        let origin = self.run_dir.join("<robustness submission>");
        let (mut set, _, _) = calico_eval::load_eval_set(&self.eval_set, &self.eval_split, &sub, &origin)?;
        set.samples.retain(|s| given.contains(s.token.as_str()));
        Ok(calico_eval::evaluate(&set).nds)
    }
}

/// Runs the attack on the run in `run_dir` (traces from its training split, frames from its evaluation split)
/// and writes `attack.json`, `attack.md` and `attack.png` there. The model runs on `device` when given, else
/// on the run's own.
pub fn attack_dir(
    run_dir: &Path,
    budgets: &[usize],
    cfg: &AttackConfig,
    device: Option<DeviceSpec>,
) -> Result<AttackReport> {
    let det = FinetunedDetector::load_on(run_dir, device)?;
    let library = det.training_traces(cfg.min_trace_points)?;
    let samples = det.eval_samples()?;
    let report = attack_run(&det, &samples, &library, budgets, cfg)?;
    write_attack(run_dir, &report)?;
    Ok(report)
}

/// Writes the attack's JSON, Markdown and PNG into `dir`.
pub fn write_attack(dir: &Path, report: &AttackReport) -> Result<()> {
    save_json(&dir.join(ATTACK_JSON), report)?;
    write_atomic(&dir.join(ATTACK_MD), attack_markdown(report).as_bytes())?;
    plot_curves(
        &dir.join(ATTACK_PNG),
        &format!("LiDAR spoofing: ASR, {}", report.model),
        ("spoofed points K", "attack success rate %"),
        &attack_curves(&[(report.model.as_str(), report)]),
    )
}

/// The corruption sweep of the run in `run_dir` on its evaluation split (the first `frames` samples when
/// given), with the corruption errors against `reference` (the Rand. Init. run) when given. The reference's
/// own `corrupt.json` is reused when it matches (same frames and config, newer than its checkpoint); otherwise
/// its sweep is computed and kept in this run's `corrupt_reference.json` (the reference folder is not written). Both
/// models run on `device` when given, else each on its run's own. Writes `corrupt.json`, `corrupt.md` and
/// `corrupt.png`.
pub fn corrupt_dir(
    run_dir: &Path,
    reference: Option<&Path>,
    cfg: &CorruptConfig,
    frames: Option<usize>,
    device: Option<DeviceSpec>,
    progress: &dyn Fn(&str, Corruption, u8, f64),
) -> Result<(CorruptionReport, Option<CeTable>)> {
    let det = FinetunedDetector::load_on(run_dir, device)?;
    let mut samples = det.eval_samples()?;
    if let Some(n) = frames {
        samples.truncate(n.max(1));
    }
    let name = det.name();
    let report = corrupt_run(&det, &samples, cfg, &|c, s, v| progress(&name, c, s, v))?;
    save_json(&run_dir.join(CORRUPT_JSON), &report)?;
    let ce = match reference {
        None => None,
        Some(ref_dir) => {
            let rdet = FinetunedDetector::load_on(ref_dir, device)?;
            let ckpt = rdet.model().checkpoint();
            let cached = cached_sweep(&ref_dir.join(CORRUPT_JSON), ckpt, &samples, cfg)
                .or_else(|| cached_sweep(&run_dir.join(REFERENCE_JSON), ckpt, &samples, cfg));
            let base = match cached {
                Some(b) => b,
                None => {
                    let rname = rdet.name();
                    let b = corrupt_run(&rdet, &samples, cfg, &|c, s, v| progress(&rname, c, s, v))?;
                    save_json(&run_dir.join(REFERENCE_JSON), &b)?;
                    b
                }
            };
            Some(corruption_errors(&report, &base)?)
        }
    };
    write_corrupt(run_dir, &report, ce.as_ref())?;
    Ok((report, ce))
}

/// A report saved at `path` when it is newer than the model's `checkpoint` (so it describes these weights).
pub fn fresh_json<T: serde::de::DeserializeOwned>(path: &Path, checkpoint: &Path) -> Option<T> {
    let modified = |p: &Path| std::fs::metadata(p).and_then(|m| m.modified()).ok();
    if modified(path)? < modified(checkpoint)? {
        return None;
    }
    load_json(path).ok()
}

/// A sweep saved at `path`, newer than `checkpoint`, that covers exactly these frames with this config.
pub fn cached_sweep(
    path: &Path,
    checkpoint: &Path,
    samples: &[Sample],
    cfg: &CorruptConfig,
) -> Option<CorruptionReport> {
    let r: CorruptionReport = fresh_json(path, checkpoint)?;
    let same_frames =
        r.frames.len() == samples.len() && r.frames.iter().zip(samples).all(|(t, s)| *t == s.token);
    (same_frames && r.config == *cfg).then_some(r)
}

/// Writes the sweep's Markdown and PNG into `dir`.
pub fn write_corrupt(dir: &Path, report: &CorruptionReport, ce: Option<&CeTable>) -> Result<()> {
    write_atomic(&dir.join(CORRUPT_MD), corrupt_markdown(report, ce).as_bytes())?;
    plot_curves(
        &dir.join(CORRUPT_PNG),
        &format!("Common corruptions: NDS, {}", report.model),
        ("severity (0 = clean)", "NDS"),
        &corruption_curves(report),
    )
}
