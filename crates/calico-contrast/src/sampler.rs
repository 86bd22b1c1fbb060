//! Region-aware point sampling (docs/method.md §4.2) and the random BEV grid partition of the PLRC-grid
//! baseline.
//!
//! The sampler draws indices into a scene's point array; the same indices are used for both augmented views,
//! so sample `i` is the same physical point in each. Output order: the semantic-rich samples first, then the
//! semantic-less ones, each group in draw order.

use rand::Rng;
use rand::SeedableRng;
use rand::seq::index;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// What to do when a scene has fewer points of a kind than requested (docs/method.md §4.2: use them all, or
/// fill up with replacement).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Shortfall {
    /// Take every available point once (fewer samples than requested; the losses handle any count).
    UseAll,
    /// Take every available point once, then fill up to the requested count by drawing with replacement.
    /// Duplicates of a semantic-less point are negatives of each other in RAPC, so prefer `UseAll`.
    FillWithReplacement,
}

/// Sampler settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// Semantic-rich points (region id ≥ 0) per scene, N.
    pub n_rich: usize,
    /// Semantic-less points (region id < 0) per scene, M.
    pub n_less: usize,
    /// Policy when fewer points are available.
    pub shortfall: Shortfall,
}

impl SamplerConfig {
    /// CALICO: N = M = 1024, use all when short.
    pub fn calico() -> Self {
        SamplerConfig {
            n_rich: 1024,
            n_less: 1024,
            shortfall: Shortfall::UseAll,
        }
    }

    /// A small preset for tests: N = M = 64.
    pub fn tiny() -> Self {
        SamplerConfig {
            n_rich: 64,
            n_less: 64,
            shortfall: Shortfall::UseAll,
        }
    }
}

/// The sampled points of one scene.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SampledPoints {
    /// Indices into the scene's points, rich first.
    pub indices: Vec<u32>,
    /// Region id of every sample (`−1` = semantic-less).
    pub regions: Vec<i32>,
    /// How many leading samples are semantic-rich.
    pub n_rich: usize,
}

fn draw(pool: &[u32], want: usize, policy: Shortfall, rng: &mut ChaCha8Rng) -> Vec<u32> {
    if pool.len() >= want {
        return index::sample(rng, pool.len(), want)
            .into_iter()
            .map(|i| pool[i])
            .collect();
    }
    let mut out: Vec<u32> = index::sample(rng, pool.len(), pool.len())
        .into_iter()
        .map(|i| pool[i])
        .collect();
    if policy == Shortfall::FillWithReplacement && !pool.is_empty() {
        while out.len() < want {
            out.push(pool[rng.random_range(0..pool.len())]);
        }
    }
    out
}

/// Samples N semantic-rich and M semantic-less points of a scene from its per-point region ids, seeded.
///
/// The same `seed` gives the same indices, independent of thread count. A scene with no semantic-rich point
/// gives only semantic-less samples (PLRC is then 0 and RAPC degenerates to InfoNCE).
pub fn sample_points(regions: &[i32], cfg: &SamplerConfig, seed: u64) -> Result<SampledPoints> {
    if regions.len() > u32::MAX as usize {
        return Err(Error::InvalidArgument(format!(
            "scene has {} points, more than u32 indices",
            regions.len()
        )));
    }
    let rich: Vec<u32> = (0..regions.len() as u32)
        .filter(|&i| regions[i as usize] >= 0)
        .collect();
    let less: Vec<u32> = (0..regions.len() as u32)
        .filter(|&i| regions[i as usize] < 0)
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut indices = draw(&rich, cfg.n_rich, cfg.shortfall, &mut rng);
    let n_rich = indices.len();
    indices.extend(draw(&less, cfg.n_less, cfg.shortfall, &mut rng));
    let regions_out = indices.iter().map(|&i| regions[i as usize].max(-1)).collect();
    Ok(SampledPoints {
        indices,
        regions: regions_out,
        n_rich,
    })
}

/// Regions of the PLRC-grid baseline: cells of a `cells_per_axis²` grid over the BEV extent, shifted by a
/// seeded random offset in `[0, cell)` per axis (so partitions differ between scenes); points outside the
/// extent get `−1`.
pub fn random_grid_regions(
    xy_m: &[[f32; 2]],
    x_range_m: [f32; 2],
    y_range_m: [f32; 2],
    cells_per_axis: usize,
    seed: u64,
) -> Result<Vec<i32>> {
    let ok = x_range_m[1] > x_range_m[0] && y_range_m[1] > y_range_m[0];
    if !ok || cells_per_axis == 0 || cells_per_axis > 1 << 14 {
        return Err(Error::InvalidArgument(format!(
            "grid partition needs min < max and 1..=16384 cells, got {x_range_m:?} {y_range_m:?} {cells_per_axis}"
        )));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = cells_per_axis as f32;
    let (cx, cy) = (
        (x_range_m[1] - x_range_m[0]) / n,
        (y_range_m[1] - y_range_m[0]) / n,
    );
    let (ox, oy): (f32, f32) = (rng.random::<f32>() * cx, rng.random::<f32>() * cy);
    let stride = cells_per_axis as i32 + 1;
    Ok(xy_m
        .iter()
        .map(|&[x, y]| {
            let inside = x >= x_range_m[0] && x < x_range_m[1] && y >= y_range_m[0] && y < y_range_m[1];
            if !inside {
                return -1;
            }
            let ix = ((x - x_range_m[0] + ox) / cx).floor() as i32;
            let iy = ((y - y_range_m[0] + oy) / cy).floor() as i32;
            ix * stride + iy
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Vec<i32> {
        (0..500).map(|i| if i % 3 == 0 { -1 } else { i % 7 }).collect()
    }

    #[test]
    fn samples_requested_counts_without_replacement() {
        let cfg = SamplerConfig {
            n_rich: 100,
            n_less: 50,
            shortfall: Shortfall::UseAll,
        };
        let s = sample_points(&scene(), &cfg, 3).unwrap();
        assert_eq!(s.n_rich, 100);
        assert_eq!(s.indices.len(), 150);
        assert!(s.regions[..100].iter().all(|&r| r >= 0));
        assert!(s.regions[100..].iter().all(|&r| r == -1));
        let mut u = s.indices.clone();
        u.sort_unstable();
        u.dedup();
        assert_eq!(u.len(), 150);
        assert_eq!(s, sample_points(&scene(), &cfg, 3).unwrap());
        assert_ne!(s.indices, sample_points(&scene(), &cfg, 4).unwrap().indices);
    }

    #[test]
    fn shortfall_policies() {
        let regions = vec![-1, 5, -1, 5, 6];
        let all = SamplerConfig {
            n_rich: 8,
            n_less: 8,
            shortfall: Shortfall::UseAll,
        };
        let s = sample_points(&regions, &all, 1).unwrap();
        assert_eq!((s.n_rich, s.indices.len()), (3, 5));
        let fill = SamplerConfig {
            shortfall: Shortfall::FillWithReplacement,
            ..all
        };
        let s = sample_points(&regions, &fill, 1).unwrap();
        assert_eq!((s.n_rich, s.indices.len()), (8, 16));
        let none = sample_points(&[-1, -1, -1], &fill, 1).unwrap();
        assert_eq!((none.n_rich, none.indices.len()), (0, 8));
    }

    #[test]
    fn grid_regions_cover_the_extent() {
        let pts: Vec<[f32; 2]> = (0..100).map(|i| [i as f32 - 50.0, 49.9 - i as f32]).collect();
        let r = random_grid_regions(&pts, [-50.0, 50.0], [-50.0, 50.0], 4, 9).unwrap();
        assert!(r.iter().all(|&v| (0..25).contains(&v)));
        let outside = random_grid_regions(&[[60.0, 0.0]], [-50.0, 50.0], [-50.0, 50.0], 4, 9).unwrap();
        assert_eq!(outside, vec![-1]);
    }
}
