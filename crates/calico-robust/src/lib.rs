//! Robustness evaluation of fine-tuned 3-D detectors: the black-box LiDAR spoofing attack of Sun et al.
//! (USENIX Security 2020) and nuScenes-C-style common corruptions with the corruption error (CE / mCE).
//!
//! # Overview
//!
//! - [`spoof`]: [`TraceLibrary`] (real car point traces from a split's ground truth, taken with
//!   [`calico_geometry::Box3d::contains`]), [`target_xy`] (10 m ahead along the ego +x axis, from the
//!   calibration), [`place_trace`] (rotate about the sensor to the target azimuth, shift radially to the target
//!   range), [`resample`] (exactly K points), [`inject`] (added to the keyframe sweep in scan order by default,
//!   [`Insertion`]) and the success test
//!   [`car_detected_at`].
//! - [`corrupt`]: the [`Corruption`] enum, 13 corruptions of the LiDAR (fog, rain, snow, beam dropping,
//!   crosstalk, incomplete echo, motion blur), the cameras (motion blur, brightness, darkness, dropout) and their
//!   alignment (spatial, temporal), each `apply(sample, severity, context, rng)` with severity 0 the identity.
//! - [`harness`]: the [`Detector`] trait a fine-tuned model implements, [`attack_run`] (ASR per budget and its
//!   mean), [`corrupt_run`] (NDS per corruption and severity) and [`corruption_errors`] (CE against the Rand.
//!   Init. model, mCE).
//! - [`report`]: Markdown tables, PNG plots and JSON files, and [`robustness_markdown`], the comparison of
//!   pre-training methods.
//! - [`fixture`]: a small hand-made keyframe for tests and benches.
//!
//! A key design decision: every corruption draws the same random numbers at every severity and compares them
//! with thresholds (or scales them by magnitudes) that grow with the severity, and the harness seeds a frame's
//! generator from (seed, corruption, frame) only. So with one seed a higher severity damages a superset of
//! what a lower one damages, severity 0 is exactly the identity, and a CE compares two models on identical
//! corrupted inputs. Likewise the attack seeds each frame from (seed, budget, frame) and excludes frames where
//! the clean model already reports a car at the target, so every counted success is caused by the spoof.
//!
//! # Example
//!
//! ```
//! use calico_robust::{Corruption, CorruptionContext, EgoMotion, TraceLibrary, fixture, spoof};
//! use rand::SeedableRng;
//! use rand_chacha::ChaCha8Rng;
//!
//! let sample = fixture::sample(0, false);
//! // Fog at severity 0 changes nothing; at 4 it removes points.
//! let ctx = CorruptionContext::hdl32e(EgoMotion::stationary());
//! let clear = Corruption::Fog.apply(&sample, 0, &ctx, &mut ChaCha8Rng::seed_from_u64(1))?;
//! let foggy = Corruption::Fog.apply(&sample, 4, &ctx, &mut ChaCha8Rng::seed_from_u64(1))?;
//! assert_eq!(clear.lidar, sample.lidar);
//! assert!(foggy.lidar.len() < sample.lidar.len());
//!
//! // A 60-point spoofed car 10 m ahead of the ego vehicle.
//! let library = TraceLibrary::from_samples([&sample], 10);
//! let cfg = spoof::AttackConfig::paper();
//! let attacked = spoof::spoof(&sample, &library.traces()[0], 60, &cfg, &mut ChaCha8Rng::seed_from_u64(2))?;
//! assert_eq!(attacked.sample.lidar.len(), sample.lidar.len() + 60);
//! assert_eq!(attacked.sample.keyframe_points, sample.keyframe_points + 60);
//! # Ok::<(), calico_robust::Error>(())
//! ```
//!
//! # Invariants
//!
//! - Every corruption at severity 0 returns the sample unchanged; strength never decreases with severity.
//! - The keyframe's points stay first in [`calico_data::Sample::lidar`] and `keyframe_points` counts them after
//!   every corruption and injection.
//! - Everything random comes from a seeded `ChaCha8Rng`; results do not depend on the thread count.
//!
//! Sibling crates: calico-data ([`calico_data::Sample`]), calico-geometry (boxes), calico-models
//! ([`calico_models::heads::Detection`]); calico-finetune's fine-tuned model implements [`Detector`] in xtask.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

pub mod corrupt;
mod error;
pub mod finetuned;
pub mod fixture;
pub mod harness;
pub mod report;
pub mod spoof;

pub use corrupt::{BeamLayout, Corruption, CorruptionContext, EgoMotion, MAX_SEVERITY, Sensor};
pub use error::{Error, Result};
pub use harness::{
    AttackReport, BudgetResult, CeRow, CeTable, CorruptConfig, CorruptionReport, CorruptionResult, Detector,
    attack_run, corrupt_run, corruption_errors, derive_seed,
};
pub use report::{RobustnessRow, attack_markdown, corrupt_markdown, robustness_markdown};
pub use spoof::{
    AttackConfig, Insertion, Trace, TraceLibrary, car_detected_at, inject, place_trace, resample, target_xy,
};
