//! Exact DBSCAN with scikit-learn's semantics on an eps-grid (Wang, Gu and Shun, SIGMOD 2020), in 2-D and 3-D.
//!
//! A point is core when at least `min_samples` points, itself included, lie within `eps` (distance `<= eps`);
//! core points within eps of each other share a cluster; a non-core point within eps of a core point is a
//! border point of one such cluster; every other point is noise (`-1`).
//!
//! The algorithm ([`Dbscan::run`]):
//! 1. sort the points by grid cell (side `eps / sqrt(d)`, radix sort on linear cell keys);
//! 2. a cell with at least `min_samples` points is all core (its points are pairwise within eps); in the other
//!    cells each point counts neighbours in the `5^(d-1)` neighbour rows, stopping at `min_samples`;
//! 3. neighbouring core cells are united (concurrent union-find) when some pair of their core points lies
//!    within eps, with early exit, a bounding-box prune and a skip when the cells are already united;
//! 4. clusters are numbered by their smallest core-point index, so ids do not depend on threads;
//! 5. border points are assigned by the [`BorderRule`].
//!
//! Nothing here builds neighbour lists, so time and memory stay O(n) on dense multi-sweep clouds where
//! neighbour-list DBSCANs (scikit-learn, Open3D) are output-bound. The phases run on rayon's current pool,
//! in blocks of cells balanced by point count; with one thread they run inline.

mod grid;
mod phases;
mod union_find;

use serde::{Deserialize, Serialize};

use crate::points::Points;
use crate::{Error, Result};
use grid::Workspace;

/// Which coordinates DBSCAN clusters on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dims {
    /// Bird's-eye view: x and y only (the semantic-pooling default).
    Xy,
    /// All three coordinates.
    Xyz,
}

impl Dims {
    /// Number of coordinates (2 or 3).
    pub fn count(self) -> usize {
        match self {
            Dims::Xy => 2,
            Dims::Xyz => 3,
        }
    }
}

/// How a border point (non-core, within eps of core points of several clusters) picks its cluster.
///
/// Core points and noise never depend on the rule; only border points reachable from two or more clusters do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BorderRule {
    /// The cluster of the nearest core point; equal distances go to the core point with the lexicographically
    /// smallest (x, y, z). It depends on positions only, so the partition is invariant to the input order.
    NearestCore,
    /// scikit-learn's outcome: the cluster with the smallest smallest-core-index. scikit-learn expands clusters
    /// in index order and a border point keeps the first cluster that reaches it, which is exactly this; the
    /// labels then equal scikit-learn's (ids included), but depend on the input order.
    SklearnOrder,
}

/// DBSCAN parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DbscanParams {
    /// Neighbourhood radius in metres (inclusive: `distance <= eps_m`).
    pub eps_m: f64,
    /// Minimum neighbourhood size for a core point, the point itself included.
    pub min_samples: usize,
    /// Coordinates clustered on.
    pub dims: Dims,
    /// Border-point rule.
    pub border: BorderRule,
}

impl DbscanParams {
    /// Semantic pooling's DBSCAN (docs/method.md §3.2): (x, y) only, eps 0.75 m, 5 samples, nearest-core
    /// borders.
    pub fn pooling() -> Self {
        Self {
            eps_m: 0.75,
            min_samples: 5,
            dims: Dims::Xy,
            border: BorderRule::NearestCore,
        }
    }

    /// Checks the ranges: `eps_m` finite and positive, `min_samples >= 1`.
    pub fn validate(&self) -> Result<()> {
        if !(self.eps_m.is_finite() && self.eps_m > 0.0) {
            return Err(Error::invalid(
                "eps_m",
                format!("{} is not a finite positive radius", self.eps_m),
            ));
        }
        if self.min_samples == 0 {
            return Err(Error::invalid(
                "min_samples",
                "0 (the point itself counts, so use at least 1)",
            ));
        }
        Ok(())
    }
}

/// A DBSCAN result, aligned with the input points.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Clustering {
    /// Cluster id per point, `0..n_clusters`, or `-1` for noise. Ids are ordered by each cluster's smallest
    /// core-point index.
    pub labels: Vec<i32>,
    /// Whether each point is a core point.
    pub core: Vec<bool>,
    /// Number of clusters.
    pub n_clusters: usize,
}

impl Clustering {
    /// Number of noise points.
    pub fn n_noise(&self) -> usize {
        self.labels.iter().filter(|&&l| l < 0).count()
    }
}

/// DBSCAN with reusable scratch buffers: build once, run on many clouds without reallocating.
///
/// ```
/// use calico_cluster::{BorderRule, Dbscan, DbscanParams, Dims};
/// let params = DbscanParams { eps_m: 0.5, min_samples: 3, dims: Dims::Xyz, border: BorderRule::NearestCore };
/// let mut dbscan = Dbscan::new(params).unwrap();
/// let pts = vec![[0.0f32, 0.0, 0.0], [0.3, 0.0, 0.0], [0.6, 0.0, 0.0], [5.0, 5.0, 5.0]];
/// let out = dbscan.run(&pts).unwrap();
/// assert_eq!(out.labels, vec![0, 0, 0, -1]);
/// assert_eq!(out.core, vec![false, true, false, false]);
/// ```
#[derive(Debug)]
pub struct Dbscan {
    params: DbscanParams,
    ws2: Workspace<2>,
    ws3: Workspace<3>,
}

impl Dbscan {
    /// Validates `params` and allocates empty scratch buffers.
    pub fn new(params: DbscanParams) -> Result<Self> {
        params.validate()?;
        Ok(Self {
            params,
            ws2: Workspace::default(),
            ws3: Workspace::default(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &DbscanParams {
        &self.params
    }

    /// Clusters `points` (NaN or infinite coordinates are an error).
    pub fn run<P: Points + ?Sized>(&mut self, points: &P) -> Result<Clustering> {
        let mut out = Clustering::default();
        self.run_into(points, &mut out)?;
        Ok(out)
    }

    /// Clusters `points` into `out`, reusing its buffers.
    pub fn run_into<P: Points + ?Sized>(&mut self, points: &P, out: &mut Clustering) -> Result<()> {
        let p = &self.params;
        out.n_clusters = match p.dims {
            Dims::Xy => run_ws(&mut self.ws2, points, p, out)?,
            Dims::Xyz => run_ws(&mut self.ws3, points, p, out)?,
        };
        Ok(())
    }
}

fn run_ws<const D: usize, P: Points + ?Sized>(
    ws: &mut Workspace<D>,
    points: &P,
    params: &DbscanParams,
    out: &mut Clustering,
) -> Result<usize> {
    ws.load(points)?;
    let n = ws.raw.len();
    out.labels.clear();
    out.labels.resize(n, -1);
    out.core.clear();
    out.core.resize(n, false);
    if n == 0 {
        return Ok(0);
    }
    let eps2 = params.eps_m * params.eps_m;
    ws.build(params.eps_m, rayon::current_num_threads())?;
    ws.mark_core(eps2, params.min_samples);
    ws.order_core_first();
    ws.connect(eps2);
    let n_clusters = ws.number_clusters();
    ws.label_points(eps2, params.border);
    ws.scatter(&mut out.labels, &mut out.core);
    Ok(n_clusters)
}

/// Relabels `labels` so that clusters are numbered by first appearance (noise stays `-1`): two labelings
/// describe the same partition exactly when their canonical forms are equal.
pub fn canonical_labels(labels: &[i32]) -> Vec<i32> {
    let mut map = std::collections::HashMap::new();
    labels
        .iter()
        .map(|&l| {
            if l < 0 {
                -1
            } else {
                let next = map.len() as i32;
                *map.entry(l).or_insert(next)
            }
        })
        .collect()
}
