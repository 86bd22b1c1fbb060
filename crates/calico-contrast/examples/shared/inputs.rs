//! Seeded inputs shared by the benches and the PyTorch comparison (included with `#[path]`).
#![allow(dead_code)]

use calico_contrast::{BevBox, BevFrame, foreground_weights, random_grid_regions};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// Feature width of every bench.
pub const D: usize = 128;

/// Everything one point count needs.
pub struct Inputs {
    /// Points P = N + M.
    pub p: usize,
    /// View-1, view-2 and camera features `[P, D]`, L2-normalised rows.
    pub z1: Vec<f32>,
    pub z2: Vec<f32>,
    pub zc: Vec<f32>,
    /// Semantic-pooling regions: N = P/2 rich points in 48 regions of skewed sizes, then M = P/2 semantic-less.
    pub regions: Vec<i32>,
    /// PLRC-grid regions (4 x 4 randomly shifted grid over ±51.2 m).
    pub grid_regions: Vec<i32>,
    /// BEVDistill maps `[1, D, X, Y]` with `X · Y = P`, and their foreground weights `[X · Y]`.
    pub map_dims: [usize; 2],
    pub student_map: Vec<f32>,
    pub teacher_map: Vec<f32>,
    pub fg_weights: Vec<f32>,
    /// The boxes behind `fg_weights` and the BEV frame of the maps.
    pub boxes: Vec<BevBox>,
    pub frame: BevFrame,
}

fn normal(n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

fn unit_rows(mut v: Vec<f32>) -> Vec<f32> {
    for row in v.chunks_mut(D) {
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    v
}

/// Correlated views: `z2 = normalise(z1 + 0.5 · noise)`.
pub fn make(p: usize, seed: u64) -> Inputs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let base = normal(p * D, &mut rng);
    let z1 = unit_rows(base.clone());
    let z2 = unit_rows(
        base.iter()
            .zip(normal(p * D, &mut rng))
            .map(|(a, b)| a + 0.5 * b)
            .collect(),
    );
    let zc = unit_rows(
        base.iter()
            .zip(normal(p * D, &mut rng))
            .map(|(a, b)| a + 1.0 * b)
            .collect(),
    );
    let n = p / 2;
    let regions: Vec<i32> = (0..p)
        .map(|i| {
            if i < n {
                ((i as f64 / n as f64).powi(2) * 48.0) as i32
            } else {
                -1
            }
        })
        .collect();
    let xy: Vec<[f32; 2]> = (0..p)
        .map(|_| {
            [
                rng.random::<f32>() * 102.4 - 51.2,
                rng.random::<f32>() * 102.4 - 51.2,
            ]
        })
        .collect();
    let grid_regions = random_grid_regions(&xy, [-51.2, 51.2], [-51.2, 51.2], 4, seed).unwrap_or_default();
    let map_dims = if p == 4096 { [64, 64] } else { [64, p / 64] };
    let cells = map_dims[0] * map_dims[1];
    let student_map = normal(D * cells, &mut rng);
    let teacher_map = normal(D * cells, &mut rng);
    let frame = BevFrame {
        x_min_m: -51.2,
        y_min_m: -51.2,
        cell_m: 102.4 / map_dims[0] as f32,
    };
    let boxes: Vec<BevBox> = (0..12)
        .map(|_| BevBox {
            center_xy_m: [
                rng.random::<f32>() * 90.0 - 45.0,
                rng.random::<f32>() * 40.0 - 45.0,
            ],
            length_m: 2.0 + 10.0 * rng.random::<f32>(),
            width_m: 1.5 + 2.0 * rng.random::<f32>(),
            yaw_rad: rng.random::<f32>() * std::f32::consts::TAU,
        })
        .collect();
    let fg_weights = foreground_weights(&boxes, &frame, map_dims[0], map_dims[1], 0.1, 1);
    Inputs {
        p,
        z1,
        z2,
        zc,
        regions,
        grid_regions,
        map_dims,
        student_map,
        teacher_map,
        fg_weights,
        boxes,
        frame,
    }
}
