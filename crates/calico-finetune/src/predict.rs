//! A fine-tuned model opened from its run folder: evaluation samples, predictions, the official submission,
//! and the metrics (nuScenes detection, BEV map segmentation, Waymo detection AP/APH).

use calico_train::RunConfig as _;
use std::path::{Path, PathBuf};

use calico_data::nuscenes::{MapClass, NuScenes, Split};
use calico_data::{AnyDataset, DatasetKind, DetectionClass, Sample, SceneDataset};
use calico_eval::waymo::{WaymoEvalConfig, WaymoFrameKey, WaymoPrediction, WaymoReport};
use calico_eval::{PredictedBox, Report, Results, SegmentationMetric, Submission};
use calico_models::config::NUSCENES_CLASSES;
use calico_models::heads::Detection;
use calico_train::{DeviceSpec, LoadedCheckpoint};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

use crate::config::{FinetuneConfig, Task};
use crate::data::{dataset_spec, eval_input};
use crate::error::{Error, Result};
use crate::model::{Network, submission_meta};

/// A fine-tuned model and its config.
#[derive(Debug)]
pub struct FinetunedModel {
    cfg: FinetuneConfig,
    net: Network,
    checkpoint: PathBuf,
}

/// BEV map segmentation metrics with BEVFusion's protocol (`metrics.json` of a segmentation run).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SegmentationReport {
    /// Mean over classes of the per-class best IoU (`map/mean/iou@max`).
    #[serde(rename = "mIoU")]
    pub miou: f64,
    /// Per class: IoU at every threshold and the best.
    pub per_class: Vec<ClassIou>,
    /// The thresholds.
    pub thresholds: Vec<f32>,
    /// Samples evaluated.
    pub samples: usize,
}

/// One map class's IoUs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClassIou {
    /// Class name (`drivable_area`, ...).
    pub class: String,
    /// IoU at each threshold.
    pub iou: Vec<f64>,
    /// The best over thresholds (`iou@max`).
    pub iou_max: f64,
}

/// The map classes' names in target channel order.
pub const MAP_CLASS_NAMES: [&str; 6] = [
    "drivable_area",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "divider",
];

impl FinetunedModel {
    /// Opens a finished (or resumable: its last checkpoint) fine-tune run folder: its config.toml and weights,
    /// on the device the run trained on (its config's `device`).
    pub fn load(run_dir: &Path) -> Result<FinetunedModel> {
        Self::load_on(run_dir, None)
    }

    /// [`FinetunedModel::load`] on `device` when given instead of the run's own (checkpoints are
    /// device-independent: a run trained on a GPU evaluates on the CPU and the other way round). The returned
    /// model's [`FinetunedModel::config`] names the device it runs on.
    pub fn load_on(run_dir: &Path, device: Option<DeviceSpec>) -> Result<FinetunedModel> {
        let mut cfg = FinetuneConfig::load(&run_dir.join("config.toml"))?;
        if let Some(device) = device {
            cfg.device = device;
        }
        let ckpts = run_dir.join("checkpoints");
        let checkpoint = ["final", "last"]
            .iter()
            .map(|n| ckpts.join(format!("{n}.safetensors")))
            .find(|p| p.is_file())
            .ok_or_else(|| Error::Run {
                path: run_dir.to_path_buf(),
                reason: "has no checkpoints/final.safetensors or last.safetensors".into(),
            })?;
        let net = Network::new(&cfg)?;
        LoadedCheckpoint::read(&checkpoint, &net.device)?.restore_model(&net.varmap)?;
        Ok(FinetunedModel { cfg, net, checkpoint })
    }

    /// Wraps a network trained in this process.
    pub(crate) fn from_parts(cfg: FinetuneConfig, net: Network, checkpoint: PathBuf) -> Self {
        Self { cfg, net, checkpoint }
    }

    /// The run's config.
    pub fn config(&self) -> &FinetuneConfig {
        &self.cfg
    }

    /// The checkpoint the weights came from.
    pub fn checkpoint(&self) -> &Path {
        &self.checkpoint
    }

    /// The network.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// The evaluation split in the run's `data.format` (nuScenes split, or the Waymo sub-folder), opened with
    /// the run's load options.
    pub fn eval_dataset(&self) -> Result<AnyDataset> {
        let spec = dataset_spec(&self.cfg, self.cfg.eval_root(), &self.cfg.data.eval_split);
        Ok(calico_data::open_dataset(&spec)?)
    }

    /// Loads the evaluation split's samples exactly as evaluation feeds them (same LoadOptions: sweeps, images).
    pub fn eval_samples(&self) -> Result<Vec<Sample>> {
        let split = self.eval_dataset()?;
        (0..split.len()).map(|i| Ok(split.get(i)?)).collect()
    }

    /// Detections in each sample's LiDAR frame (no test-time augmentation), batched internally.
    pub fn predict(&self, samples: &[Sample]) -> Result<Vec<Vec<Detection>>> {
        if self.cfg.model.heads.object.is_none() {
            return Err(Error::InvalidArgument("the model has no detection head".into()));
        }
        let mut out = Vec::with_capacity(samples.len());
        for chunk in samples.chunks(self.cfg.eval.batch_size.max(1)) {
            let input = eval_input(chunk, &self.cfg)?;
            let o = self.net.forward(&input, false)?;
            out.extend(self.net.model.detections(&o, self.cfg.eval.score_threshold)?);
        }
        Ok(out)
    }

    /// Map probabilities (sigmoid of the logits) per sample, `[class, x, y]` row-major on the head's grid.
    pub fn predict_map(&self, samples: &[Sample]) -> Result<Vec<Vec<f32>>> {
        if self.cfg.model.heads.map.is_none() {
            return Err(Error::InvalidArgument("the model has no map head".into()));
        }
        let mut out = Vec::with_capacity(samples.len());
        for chunk in samples.chunks(self.cfg.eval.batch_size.max(1)) {
            let input = eval_input(chunk, &self.cfg)?;
            let o = self.net.forward(&input, false)?;
            let logits = o
                .map
                .ok_or_else(|| Error::InvalidArgument("forward pass returned no map".into()))?;
            let probs = candle_nn::ops::sigmoid(&logits)?;
            let b = probs.dim(0)?;
            for i in 0..b {
                out.push(probs.get(i)?.flatten_all()?.to_vec1::<f32>()?);
            }
        }
        Ok(out)
    }

    /// The official submission of those detections (global frame, class names, attributes), for calico_eval.
    pub fn submission(&self, samples: &[Sample], dets: &[Vec<Detection>]) -> Result<Submission> {
        if self.cfg.data.format != DatasetKind::NuScenes {
            return Err(Error::InvalidArgument(format!(
                "the nuScenes submission needs a nuscenes run, this one is {} (use waymo_predictions)",
                self.cfg.data.format.name()
            )));
        }
        if samples.len() != dets.len() {
            return Err(Error::InvalidArgument(format!(
                "{} samples but {} detection lists",
                samples.len(),
                dets.len()
            )));
        }
        let mut results = Vec::with_capacity(samples.len());
        for (s, d) in samples.iter().zip(dets) {
            let mut boxes: Vec<PredictedBox> = d.iter().filter_map(|det| predicted_box(s, det)).collect();
            boxes.sort_by(|a, b| b.detection_score.total_cmp(&a.detection_score));
            boxes.truncate(calico_eval::submission::MAX_BOXES_PER_SAMPLE);
            results.push((s.token.clone(), boxes));
        }
        Ok(Submission {
            meta: submission_meta(self.cfg.modality()),
            results: Results(results),
        })
    }

    /// The Waymo predictions of those detections (one per detection of a [`crate::WAYMO_CLASSES`] class with a
    /// valid box, keyed by [`WaymoFrameKey::of_sample`], by descending score within a frame).
    pub fn waymo_predictions(
        &self,
        samples: &[Sample],
        dets: &[Vec<Detection>],
    ) -> Result<Vec<WaymoPrediction>> {
        if self.cfg.data.format != DatasetKind::Waymo {
            return Err(Error::InvalidArgument(format!(
                "waymo predictions need a waymo run, this one is {}",
                self.cfg.data.format.name()
            )));
        }
        if samples.len() != dets.len() {
            return Err(Error::InvalidArgument(format!(
                "{} samples but {} detection lists",
                samples.len(),
                dets.len()
            )));
        }
        let mut out = Vec::new();
        for (s, d) in samples.iter().zip(dets) {
            let key = WaymoFrameKey::of_sample(s);
            let mut frame: Vec<WaymoPrediction> = d
                .iter()
                .filter_map(|det| crate::waymo::waymo_prediction(&key, det))
                .collect();
            frame.sort_by(|a, b| b.score.total_cmp(&a.score));
            out.extend(frame);
        }
        Ok(out)
    }

    /// Waymo AP / APH at LEVEL_1 and LEVEL_2 ([`WaymoEvalConfig::official`]: vehicle, pedestrian, cyclist) of
    /// predictions against the labels of the run's evaluation split (calico_eval).
    pub fn evaluate_waymo(&self, predictions: &[WaymoPrediction]) -> Result<WaymoReport> {
        let gts = calico_eval::waymo::waymo_ground_truth(&self.eval_dataset()?)?;
        Ok(calico_eval::waymo::evaluate_waymo(
            &gts,
            predictions,
            &WaymoEvalConfig::official(),
        )?)
    }

    /// nuScenes detection metrics of a submission on the run's evaluation split (calico_eval).
    pub fn evaluate(&self, submission: &Submission) -> Result<Report> {
        let nusc = NuScenes::open(self.cfg.eval_root(), &self.cfg.data.version)?;
        let origin = self.checkpoint.with_file_name("<submission>");
        submission.validate(&origin)?;
        let (set, gt, pred) = calico_eval::load_eval_set(
            &nusc,
            &Split::parse(&self.cfg.data.eval_split),
            submission,
            &origin,
        )?;
        Ok(calico_eval::report(&set, gt, pred))
    }

    /// BEV map segmentation IoU of the model on `samples` (the evaluation split's, from [`Self::eval_samples`])
    /// against each keyframe's rasterised map target on the head's grid, BEVFusion's thresholds.
    pub fn evaluate_segmentation(&self, samples: &[Sample]) -> Result<SegmentationReport> {
        let head = self
            .cfg
            .model
            .heads
            .map
            .as_ref()
            .ok_or_else(|| Error::InvalidArgument("the model has no map head".into()))?;
        let g = head.output_grid;
        let grid = calico_geometry::BevGrid::new(g.x_range_m, g.y_range_m, g.cell_m)?;
        let nusc = NuScenes::open(self.cfg.eval_root(), &self.cfg.data.version)?;
        let probs = self.predict_map(samples)?;
        let mut metric = SegmentationMetric::new(MapClass::ALL.len());
        for (s, p) in samples.iter().zip(&probs) {
            let target = nusc.map_target(nusc.sample_index(&s.token)?, &grid)?;
            metric.update(p, &target.masks)?;
        }
        let sum = metric.summary();
        Ok(SegmentationReport {
            miou: sum.miou,
            per_class: MAP_CLASS_NAMES
                .iter()
                .zip(sum.iou.iter().zip(&sum.iou_max))
                .map(|(n, (iou, m))| ClassIou {
                    class: (*n).to_string(),
                    iou: iou.clone(),
                    iou_max: *m,
                })
                .collect(),
            thresholds: sum.thresholds,
            samples: samples.len(),
        })
    }

    /// Evaluates the run on its evaluation split and writes `results_nusc.json` (nuScenes detection, the
    /// official format) or `results_waymo.json` (Waymo detection), each written before the metrics are computed
    /// from it, and `metrics.json` into `run_dir`.
    pub fn evaluate_into(&self, run_dir: &Path) -> Result<EvalOutcome> {
        let samples = self.eval_samples()?;
        let outcome = match self.cfg.task {
            Task::Detection if self.cfg.data.format == DatasetKind::Waymo => {
                let dets = self.predict(&samples)?;
                let preds = self.waymo_predictions(&samples, &dets)?;
                let path = run_dir.join("results_waymo.json");
                crate::waymo::WaymoResults::new(&preds).write(&path)?;
                let preds = crate::waymo::WaymoResults::read(&path)?.predictions();
                EvalOutcome::Waymo(Box::new(self.evaluate_waymo(&preds)?))
            }
            Task::Detection => {
                let dets = self.predict(&samples)?;
                let sub = self.submission(&samples, &dets)?;
                let path = run_dir.join("results_nusc.json");
                calico_eval::write_results(&path, &sub)?;
                let sub = calico_eval::read_results(&path)?;
                EvalOutcome::Detection(Box::new(self.evaluate(&sub)?))
            }
            Task::Segmentation => EvalOutcome::Segmentation(self.evaluate_segmentation(&samples)?),
        };
        let json = match &outcome {
            EvalOutcome::Detection(r) => serde_json::to_string_pretty(r.as_ref()),
            EvalOutcome::Waymo(r) => serde_json::to_string_pretty(r.as_ref()),
            EvalOutcome::Segmentation(r) => serde_json::to_string_pretty(r),
        }
        .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        calico_io::write_atomic(&run_dir.join("metrics.json"), json.as_bytes())?;
        Ok(outcome)
    }
}

/// The metrics of a fine-tuned run.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum EvalOutcome {
    /// nuScenes detection metrics (the JSON of `cargo xtask eval`).
    Detection(Box<Report>),
    /// Map segmentation IoU.
    Segmentation(SegmentationReport),
    /// Waymo detection AP / APH at LEVEL_1 and LEVEL_2 (the JSON of `calico_eval::waymo::WaymoReport`).
    Waymo(Box<WaymoReport>),
}

impl EvalOutcome {
    /// `(NDS, mAP)` of a detection run.
    pub fn detection(&self) -> Option<(f64, f64)> {
        match self {
            EvalOutcome::Detection(r) => Some((r.nds, r.map)),
            EvalOutcome::Segmentation(_) | EvalOutcome::Waymo(_) => None,
        }
    }

    /// The Waymo metrics of a Waymo detection run.
    pub fn waymo(&self) -> Option<&WaymoReport> {
        match self {
            EvalOutcome::Waymo(r) => Some(r),
            EvalOutcome::Detection(_) | EvalOutcome::Segmentation(_) => None,
        }
    }

    /// mIoU of a segmentation run.
    pub fn miou(&self) -> Option<f64> {
        match self {
            EvalOutcome::Segmentation(r) => Some(r.miou),
            EvalOutcome::Detection(_) | EvalOutcome::Waymo(_) => None,
        }
    }
}

/// The samples' own labels as score-1 detections (the boxes with at least one LiDAR point, of the classes the
/// head predicts): an oracle for the path from LiDAR-frame boxes to a submission and its metrics, which must
/// score AP 1 with no translation, scale or orientation error.
pub fn label_detections(samples: &[Sample]) -> Vec<Vec<Detection>> {
    samples
        .iter()
        .map(|s| {
            s.annotations
                .iter()
                .filter(|a| a.num_lidar_pts > 0)
                .filter_map(|a| {
                    Some(Detection {
                        bbox: a.box_in_lidar,
                        label: crate::data::class_index(&a.label)?,
                        score: 1.0,
                    })
                })
                .collect()
        })
        .collect()
}

/// The nuScenes attribute of a detection (mmdet3d's rule: moving above 0.2 m/s, else the class default).
pub fn default_attribute(class: DetectionClass, speed_mps: f64) -> &'static str {
    use DetectionClass as C;
    let moving = speed_mps > 0.2;
    match class {
        C::Car | C::Truck | C::Trailer | C::ConstructionVehicle if moving => "vehicle.moving",
        C::Car | C::Truck | C::Trailer | C::ConstructionVehicle => "vehicle.parked",
        C::Bus if moving => "vehicle.moving",
        C::Bus => "vehicle.stopped",
        C::Bicycle | C::Motorcycle if moving => "cycle.with_rider",
        C::Bicycle | C::Motorcycle => "cycle.without_rider",
        C::Pedestrian if moving => "pedestrian.moving",
        C::Pedestrian => "pedestrian.standing",
        C::TrafficCone | C::Barrier => "",
    }
}

/// One detection of sample `s` in the global frame; `None` for a class outside the benchmark or a degenerate
/// (non-finite or non-positive size) box.
fn predicted_box(s: &Sample, det: &Detection) -> Option<PredictedBox> {
    let class = DetectionClass::from_name(NUSCENES_CLASSES.get(det.label)?)?;
    let b = &det.bbox;
    let global_from_lidar = s.global_from_lidar();
    let c = global_from_lidar.transform_point(&nalgebra::Point3::new(
        f64::from(b.center.x),
        f64::from(b.center.y),
        f64::from(b.center.z),
    ));
    let rot = global_from_lidar.rotation
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f64::from(b.yaw_rad));
    let v = b
        .velocity_mps
        .map(|x| if x.is_finite() { f64::from(x) } else { 0.0 });
    let vg = global_from_lidar.rotation * Vector3::new(v[0], v[1], 0.0);
    let size = b.size_wlh_m.map(f64::from);
    let score = f64::from(det.score);
    let finite = c.coords.iter().all(|x| x.is_finite()) && vg.iter().all(|x| x.is_finite());
    if !finite || !score.is_finite() || size.iter().any(|&x| !(x.is_finite() && x > 0.0)) {
        return None;
    }
    let q = rot.quaternion();
    Some(PredictedBox {
        sample_token: s.token.clone(),
        translation: [c.x, c.y, c.z],
        size,
        rotation: [q.w, q.i, q.j, q.k],
        velocity: [vg.x, vg.y],
        detection_name: class,
        detection_score: score,
        attribute_name: default_attribute(class, vg.xy().norm()).to_string(),
        num_pts: None,
        ego_translation: None,
    })
}
