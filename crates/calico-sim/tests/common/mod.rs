//! Shared helpers of the integration tests.

use calico_sim::SimConfig;

/// A small, fast configuration: 2 scenes (two locations) of 3 keyframes with 3 lead-in sweeps and 160 x 90
/// images; full HDL-32E geometry.
pub fn small_config(seed: u64) -> SimConfig {
    let mut cfg = SimConfig::tiny();
    cfg.seed = seed;
    cfg.scenes = 2;
    cfg.keyframes_per_scene = 3;
    cfg.lidar.lead_in_sweeps = 3;
    cfg.lidar.sweeps_per_keyframe = 4;
    cfg.cameras.image_scale = 0.1;
    cfg
}
