//! The two harnesses: the spoofing attack over budgets ([`attack_run`]) and the corruption sweep
//! ([`corrupt_run`]), against any model behind the [`Detector`] trait, and the corruption error
//! ([`corruption_errors`]) of one sweep against a reference (Rand. Init.) sweep.

use std::time::Instant;

use calico_data::Sample;
use calico_models::heads::Detection;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::corrupt::{BeamLayout, Corruption, CorruptionContext, EgoMotion, MAX_SEVERITY};
use crate::error::{Error, Result};
use crate::spoof::{
    AttackConfig, TraceLibrary, best_car_score_at, car_detected_at, spoof, target_is_clear, target_xy,
};

/// A 3-D detector under test: predictions in the keyframe LiDAR frame and the nuScenes detection score of a
/// set of predictions.
pub trait Detector {
    /// A name for reports.
    fn name(&self) -> String;
    /// The class index of `car` in [`Detection::label`].
    fn car_label(&self) -> usize;
    /// One list of detections per sample.
    fn predict(&self, samples: &[Sample]) -> Result<Vec<Vec<Detection>>>;
    /// NDS of `detections` on `samples` (their ground truth, tokens and poses).
    fn nds(&self, samples: &[Sample], detections: &[Vec<Detection>]) -> Result<f64>;
    /// For each point of `sample.lidar.points`, whether the model's voxelisation keeps it (`None`, the
    /// default, when the model cannot say): how many spoofed points reach the network.
    fn kept_points(&self, _sample: &Sample) -> Result<Option<Vec<bool>>> {
        Ok(None)
    }
}

/// Samples handed to [`Detector::predict`] at once (bounds the memory of corrupted copies).
const CHUNK: usize = 8;

/// A seed derived from `seed` and `tags` (splitmix64 steps), so every (corruption, frame) has its own stream.
pub fn derive_seed(seed: u64, tags: &[u64]) -> u64 {
    let mut x = seed ^ 0x9E37_79B9_7F4A_7C15;
    for &t in tags {
        x = x
            .wrapping_add(t.wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add(0x9E37_79B9_7F4A_7C15);
        x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        x ^= x >> 31;
    }
    x
}

fn predict_chunked(model: &dyn Detector, samples: &[Sample]) -> Result<Vec<Vec<Detection>>> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(CHUNK) {
        out.extend(model.predict(chunk)?);
    }
    if out.len() != samples.len() {
        return Err(Error::Model {
            model: model.name(),
            reason: format!("{} detection lists for {} samples", out.len(), samples.len()),
        });
    }
    Ok(out)
}

/// The attack at one budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BudgetResult {
    /// Spoofed points per frame (K).
    pub budget: usize,
    /// Frames attacked.
    pub frames: usize,
    /// Frames where a car was detected at the spoofed centre.
    pub successes: usize,
    /// `successes / frames`.
    pub asr: f64,
    /// Mean point count of the traces used, before resampling to K.
    pub mean_trace_points: f64,
    /// Mean over the attacked frames of the best car score within the success radius of the spoofed centre
    /// (0 for a frame without such a box): how near the attack came, whatever the threshold. Reports written
    /// before this field existed read as 0.
    #[serde(default)]
    pub mean_best_car_score: f64,
    /// Mean over the attacked frames of the spoofed points the model's voxelisation keeps (of K), when the
    /// model can say ([`Detector::kept_points`]); absent in older reports.
    #[serde(default)]
    pub mean_spoofed_points_kept: Option<f64>,
}

/// The result of [`attack_run`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AttackReport {
    /// The model.
    pub model: String,
    /// The attack settings.
    pub config: AttackConfig,
    /// One entry per budget, in the order asked.
    pub budgets: Vec<BudgetResult>,
    /// Mean of the per-budget ASRs.
    pub mean_asr: f64,
    /// Tokens of the attacked frames.
    pub frames_used: Vec<String>,
    /// Frames not attacked because a ground-truth object is at the target spot.
    pub skipped_occupied: Vec<String>,
    /// Frames not attacked because the clean model already reports a car at the target spot.
    pub skipped_clean_detection: Vec<String>,
    /// Mean over the attacked frames of the best car score within the success radius of the target spot on
    /// the clean frame: the baseline of [`BudgetResult::mean_best_car_score`] (0 in reports written before
    /// this field existed).
    #[serde(default)]
    pub clean_mean_best_car_score: f64,
    /// Traces in the library.
    pub library_traces: usize,
    /// Wall time of the harness (s).
    pub wall_s: f64,
}

/// Spoofs every usable frame of `samples` at each budget and counts the frames where the model reports a car
/// at the spoofed centre. A frame is used when no ground-truth box is at the target spot and the model does
/// not already report a car there on the clean frame, so a success is caused by the spoofed points.
pub fn attack_run(
    model: &dyn Detector,
    samples: &[Sample],
    library: &TraceLibrary,
    budgets: &[usize],
    cfg: &AttackConfig,
) -> Result<AttackReport> {
    let start = Instant::now();
    cfg.validate()?;
    if budgets.is_empty() || budgets.contains(&0) {
        return Err(Error::InvalidArgument(
            "budgets must be a non-empty list of point counts >= 1".into(),
        ));
    }
    if library.is_empty() {
        return Err(Error::NoTraces {
            reason: "the library given to the attack has no trace".into(),
        });
    }
    let (clear, occupied): (Vec<&Sample>, Vec<&Sample>) =
        samples.iter().partition(|s| target_is_clear(s, cfg));
    let clear: Vec<Sample> = clear.into_iter().cloned().collect();
    let clean = predict_chunked(model, &clear)?;
    let car = model.car_label();
    let (mut used, mut hit_clean, mut clean_best) = (Vec::new(), Vec::new(), 0f64);
    for (s, dets) in clear.into_iter().zip(&clean) {
        let target = target_xy(&s, cfg.distance_ahead_m);
        if car_detected_at(dets, target, car, cfg) {
            hit_clean.push(s.token);
        } else {
            clean_best += f64::from(best_car_score_at(dets, target, car, cfg.success_radius_m));
            used.push(s);
        }
    }
    if used.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "no frame can be attacked: {} with an object at the target, {} already detected there",
            occupied.len(),
            hit_clean.len()
        )));
    }
    let mut results = Vec::with_capacity(budgets.len());
    for &k in budgets {
        let traces = library.for_budget(k, cfg.traces_per_budget);
        let (mut successes, mut trace_points, mut best_sum) = (0, 0usize, 0f64);
        let mut kept_sum = Some(0usize);
        for (c, chunk) in used.chunks(CHUNK).enumerate() {
            let attacked = chunk
                .iter()
                .enumerate()
                .map(|(j, s)| {
                    let frame = c * CHUNK + j;
                    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, &[k as u64, frame as u64]));
                    spoof(s, traces[frame % traces.len()], k, cfg, &mut rng)
                })
                .collect::<Result<Vec<_>>>()?;
            let inputs: Vec<Sample> = attacked.iter().map(|a| a.sample.clone()).collect();
            let dets = predict_chunked(model, &inputs)?;
            for (a, d) in attacked.iter().zip(&dets) {
                if let Some(sum) = kept_sum {
                    kept_sum = model.kept_points(&a.sample)?.map(|kept| {
                        sum + a
                            .spoofed_indices
                            .iter()
                            .filter(|&&i| kept.get(i) == Some(&true))
                            .count()
                    });
                }
                trace_points += a.trace_points;
                let c = a.placed_box.center;
                successes += usize::from(car_detected_at(d, [c.x, c.y], car, cfg));
                best_sum += f64::from(best_car_score_at(d, [c.x, c.y], car, cfg.success_radius_m));
            }
        }
        results.push(BudgetResult {
            budget: k,
            frames: used.len(),
            successes,
            asr: successes as f64 / used.len() as f64,
            mean_trace_points: trace_points as f64 / used.len() as f64,
            mean_best_car_score: best_sum / used.len() as f64,
            mean_spoofed_points_kept: kept_sum.map(|n| n as f64 / used.len() as f64),
        });
    }
    Ok(AttackReport {
        model: model.name(),
        config: cfg.clone(),
        mean_asr: results.iter().map(|r| r.asr).sum::<f64>() / results.len() as f64,
        budgets: results,
        clean_mean_best_car_score: clean_best / used.len() as f64,
        frames_used: used.into_iter().map(|s| s.token).collect(),
        skipped_occupied: occupied.into_iter().map(|s| s.token.clone()).collect(),
        skipped_clean_detection: hit_clean,
        library_traces: library.len(),
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// What [`corrupt_run`] evaluates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorruptConfig {
    /// The corruptions, in table order.
    pub corruptions: Vec<Corruption>,
    /// Severities evaluated (each in `1..=5`).
    pub severities: Vec<u8>,
    /// Seed of every corruption's random numbers.
    pub seed: u64,
    /// The LiDAR's rings.
    pub beams: BeamLayout,
}

impl CorruptConfig {
    /// All 13 corruptions at severities 1..=5 on an HDL-32E.
    pub fn full() -> Self {
        CorruptConfig {
            corruptions: Corruption::ALL.to_vec(),
            severities: (1..=MAX_SEVERITY).collect(),
            seed: 0,
            beams: BeamLayout::hdl32e(),
        }
    }
}

/// NDS of one corruption at each severity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorruptionResult {
    /// The corruption.
    pub corruption: Corruption,
    /// NDS at each severity of [`CorruptConfig::severities`].
    pub nds: Vec<f64>,
}

/// The result of [`corrupt_run`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorruptionReport {
    /// The model.
    pub model: String,
    /// What was evaluated.
    pub config: CorruptConfig,
    /// Tokens of the evaluated frames.
    pub frames: Vec<String>,
    /// NDS on the clean frames.
    pub clean_nds: f64,
    /// One entry per evaluated corruption.
    pub results: Vec<CorruptionResult>,
    /// Corruptions of the config not evaluated because they change nothing in these samples (camera
    /// corruptions on samples without images).
    pub not_applicable: Vec<Corruption>,
    /// Wall time of the harness (s).
    pub wall_s: f64,
}

/// The harness's severities are `1..=MAX_SEVERITY`: severity 0 is the clean data, evaluated always.
fn check_severities(severities: &[u8]) -> Result<()> {
    match severities.iter().find(|&&s| s == 0 || s > MAX_SEVERITY) {
        Some(&severity) => Err(Error::Severity {
            severity,
            min: 1,
            max: MAX_SEVERITY,
            note: if severity == 0 {
                ": severity 0 is the clean data, which is always evaluated"
            } else {
                ""
            },
        }),
        None => Ok(()),
    }
}

/// Evaluates the model on every corruption and severity of `cfg`. The random numbers of a frame depend on the
/// seed, the corruption and the frame only (not the severity), so higher severities damage a superset.
pub fn corrupt_run(
    model: &dyn Detector,
    samples: &[Sample],
    cfg: &CorruptConfig,
    progress: &dyn Fn(Corruption, u8, f64),
) -> Result<CorruptionReport> {
    let start = Instant::now();
    if samples.is_empty() {
        return Err(Error::InvalidArgument("no samples to corrupt".into()));
    }
    check_severities(&cfg.severities)?;
    let clean_nds = model.nds(samples, &predict_chunked(model, samples)?)?;
    let has_cameras = samples.iter().all(|s| !s.cameras.is_empty());
    let motions = EgoMotion::for_sequence(samples);
    let (mut results, mut not_applicable) = (Vec::new(), Vec::new());
    for (ci, &c) in cfg.corruptions.iter().enumerate() {
        if !c.applies_to(has_cameras) {
            not_applicable.push(c);
            continue;
        }
        let mut nds = Vec::with_capacity(cfg.severities.len());
        for &sev in &cfg.severities {
            let mut dets = Vec::with_capacity(samples.len());
            for (k, chunk) in samples.chunks(CHUNK).enumerate() {
                let corrupted = chunk
                    .par_iter()
                    .enumerate()
                    .map(|(j, s)| {
                        let i = k * CHUNK + j;
                        let ctx = CorruptionContext {
                            beams: cfg.beams,
                            motion: motions[i],
                        };
                        let mut rng =
                            ChaCha8Rng::seed_from_u64(derive_seed(cfg.seed, &[ci as u64, i as u64]));
                        c.apply(s, sev, &ctx, &mut rng)
                    })
                    .collect::<Result<Vec<_>>>()?;
                dets.extend(model.predict(&corrupted)?);
            }
            let v = model.nds(samples, &dets)?;
            progress(c, sev, v);
            nds.push(v);
        }
        results.push(CorruptionResult { corruption: c, nds });
    }
    Ok(CorruptionReport {
        model: model.name(),
        config: cfg.clone(),
        frames: samples.iter().map(|s| s.token.clone()).collect(),
        clean_nds,
        results,
        not_applicable,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// Corruption error of one corruption.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CeRow {
    /// The corruption.
    pub corruption: Corruption,
    /// `Σ_s (1 − NDS_model) / Σ_s (1 − NDS_reference)`.
    pub ce: f64,
}

/// Corruption errors of a model against a reference (docs/method.md §7.2, after Hendrycks & Dietterich).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CeTable {
    /// The model.
    pub model: String,
    /// The reference (the Rand. Init. model = 100 %).
    pub reference: String,
    /// One row per corruption both reports evaluated.
    pub rows: Vec<CeRow>,
    /// Mean of the rows' CE.
    pub mce: f64,
    /// Corruptions left out because the reference scored NDS 1 at every severity (CE undefined).
    pub undefined: Vec<Corruption>,
}

/// The corruption errors of `model` against `reference`; both must cover the same frames, seed and severities.
pub fn corruption_errors(model: &CorruptionReport, reference: &CorruptionReport) -> Result<CeTable> {
    if model.frames != reference.frames
        || model.config.seed != reference.config.seed
        || model.config.severities != reference.config.severities
        || model.config.beams != reference.config.beams
    {
        return Err(Error::Mismatch(format!(
            "{} and {} were not evaluated on the same frames, seed, severities and beams",
            model.model, reference.model
        )));
    }
    let (mut rows, mut undefined) = (Vec::new(), Vec::new());
    for r in &model.results {
        let Some(base) = reference.results.iter().find(|b| b.corruption == r.corruption) else {
            continue;
        };
        let num: f64 = r.nds.iter().map(|v| 1.0 - v).sum();
        let den: f64 = base.nds.iter().map(|v| 1.0 - v).sum();
        if den <= 0.0 {
            undefined.push(r.corruption);
            continue;
        }
        rows.push(CeRow {
            corruption: r.corruption,
            ce: num / den,
        });
    }
    if rows.is_empty() {
        return Err(Error::Mismatch(format!(
            "{} and {} share no evaluated corruption with a defined CE",
            model.model, reference.model
        )));
    }
    Ok(CeTable {
        model: model.model.clone(),
        reference: reference.model.clone(),
        mce: rows.iter().map(|r| r.ce).sum::<f64>() / rows.len() as f64,
        rows,
        undefined,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn severity_errors_state_the_range_they_check() {
        assert!(check_severities(&[1, 3, MAX_SEVERITY]).is_ok());
        let zero = check_severities(&[1, 0]).unwrap_err().to_string();
        assert!(
            zero.contains("out of range 1..=5") && zero.contains("clean data"),
            "{zero}"
        );
        let six = check_severities(&[6]).unwrap_err().to_string();
        assert_eq!(six, "severity 6 is out of range 1..=5");
        let ctx = CorruptionContext::hdl32e(EgoMotion::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let sample = crate::fixture::sample(1, false);
        let err = Corruption::ALL[0]
            .apply(&sample, 6, &ctx, &mut rng)
            .unwrap_err()
            .to_string();
        assert_eq!(err, "severity 6 is out of range 0..=5");
    }
}
