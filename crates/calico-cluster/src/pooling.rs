//! Semantic pooling: BEV-range clip, ground removal, 2-D DBSCAN and cluster filters, giving every point a
//! region id (docs/method.md §3.2, §11 items 4–5).
//!
//! Output: one `i32` per input point, aligned with the input order: `0..K` for the points of the K kept
//! clusters (renumbered in the order of the DBSCAN cluster ids, i.e. of each cluster's smallest core-point
//! index), `-1` for points outside the BEV range, ground, DBSCAN noise and points of dropped clusters.

use serde::{Deserialize, Serialize};

use crate::dbscan::{Clustering, Dbscan, DbscanParams};
use crate::filter::{HullScratch, Rejection, SegmentFilter};
use crate::ground::{GpfConfig, GroundFilter, GroundRemoval};
use crate::points::{Points, check_finite};
use crate::{Error, Result};

/// Everything semantic pooling needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoolingConfig {
    /// Points with x outside `[min, max)` get `-1` before anything else runs.
    pub x_range_m: [f32; 2],
    /// Points with y outside `[min, max)` get `-1` before anything else runs.
    pub y_range_m: [f32; 2],
    /// Ground removal on the clipped points.
    pub ground: GroundRemoval,
    /// DBSCAN on the non-ground points.
    pub dbscan: DbscanParams,
    /// Cluster filters.
    pub filter: SegmentFilter,
}

impl PoolingConfig {
    /// nuScenes defaults: ±54 m, GPF, (x, y) DBSCAN eps 0.75 m / 5 samples, the development code's filters.
    pub fn nuscenes() -> Self {
        Self {
            x_range_m: [-54.0, 54.0],
            y_range_m: [-54.0, 54.0],
            ground: GroundRemoval::Gpf(GpfConfig::nuscenes()),
            dbscan: DbscanParams::pooling(),
            filter: SegmentFilter::nuscenes(),
        }
    }

    /// Checks the ranges.
    pub fn validate(&self) -> Result<()> {
        for (name, r) in [("x_range_m", self.x_range_m), ("y_range_m", self.y_range_m)] {
            if r[0].is_nan() || r[1].is_nan() || r[0] >= r[1] {
                return Err(Error::invalid(name, format!("{r:?} is not an increasing range")));
            }
        }
        self.dbscan.validate()
    }
}

/// Counts from one pooling run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct PoolingStats {
    /// Input points.
    pub points: usize,
    /// Points inside the BEV range.
    pub in_range: usize,
    /// Points removed as ground.
    pub ground: usize,
    /// DBSCAN clusters before filtering.
    pub clusters: usize,
    /// Clusters kept (regions).
    pub regions: usize,
    /// Points with a region id.
    pub region_points: usize,
    /// Dropped clusters by reason, in the order of [`Rejection::ALL`].
    pub rejected: [usize; 6],
}

/// Semantic pooling with reusable scratch buffers (one per thread).
///
/// ```
/// use calico_cluster::synthetic::{SceneConfig, driving_scene};
/// use calico_cluster::{PoolingConfig, SemanticPooling};
/// let cloud = driving_scene(&SceneConfig::sweep(0));
/// let mut pooling = SemanticPooling::new(PoolingConfig::nuscenes()).unwrap();
/// let regions = pooling.run(&cloud.points).unwrap();
/// assert_eq!(regions.len(), cloud.points.len());
/// let k = regions.iter().copied().max().unwrap() + 1;
/// assert!(k > 10 && (0..k).all(|r| regions.contains(&r)));
/// ```
#[derive(Debug)]
pub struct SemanticPooling {
    config: PoolingConfig,
    ground: GroundFilter,
    dbscan: Dbscan,
    kept_index: Vec<u32>,
    kept_points: Vec<[f32; 3]>,
    is_ground: Vec<bool>,
    ng_index: Vec<u32>,
    ng_points: Vec<[f32; 3]>,
    clustering: Clustering,
    member_start: Vec<u32>,
    members: Vec<u32>,
    cluster_points: Vec<[f32; 3]>,
    hull: HullScratch,
}

impl SemanticPooling {
    /// Validates `config` and allocates empty buffers.
    pub fn new(config: PoolingConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            ground: GroundFilter::new(config.ground.clone())?,
            dbscan: Dbscan::new(config.dbscan.clone())?,
            config,
            kept_index: Vec::new(),
            kept_points: Vec::new(),
            is_ground: Vec::new(),
            ng_index: Vec::new(),
            ng_points: Vec::new(),
            clustering: Clustering::default(),
            member_start: Vec::new(),
            members: Vec::new(),
            cluster_points: Vec::new(),
            hull: HullScratch::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PoolingConfig {
        &self.config
    }

    /// Region ids of `points` (NaN or infinite coordinates are an error).
    pub fn run<P: Points + ?Sized>(&mut self, points: &P) -> Result<Vec<i32>> {
        let mut out = Vec::new();
        self.run_into(points, &mut out)?;
        Ok(out)
    }

    /// Region ids of `points` into `regions` (resized to the number of points), with counts.
    pub fn run_into<P: Points + ?Sized>(
        &mut self,
        points: &P,
        regions: &mut Vec<i32>,
    ) -> Result<PoolingStats> {
        check_finite(points)?;
        let n = points.len();
        regions.clear();
        regions.resize(n, -1);
        let mut stats = PoolingStats {
            points: n,
            ..PoolingStats::default()
        };
        self.clip(points);
        stats.in_range = self.kept_points.len();
        self.ground.segment(&self.kept_points, &mut self.is_ground);
        self.ng_index.clear();
        self.ng_points.clear();
        for ((&i, p), &g) in self.kept_index.iter().zip(&self.kept_points).zip(&self.is_ground) {
            if !g {
                self.ng_index.push(i);
                self.ng_points.push(*p);
            }
        }
        stats.ground = stats.in_range - self.ng_points.len();
        self.dbscan.run_into(&self.ng_points, &mut self.clustering)?;
        stats.clusters = self.clustering.n_clusters;
        self.group_members();
        let mut next = 0i32;
        for c in 0..self.clustering.n_clusters {
            let members = &self.members[self.member_start[c] as usize..self.member_start[c + 1] as usize];
            self.cluster_points.clear();
            self.cluster_points
                .extend(members.iter().map(|&m| self.ng_points[m as usize]));
            match self.config.filter.check(&self.cluster_points, &mut self.hull) {
                Some(reason) => stats.rejected[reason.index()] += 1,
                None => {
                    for &m in members {
                        regions[self.ng_index[m as usize] as usize] = next;
                    }
                    stats.region_points += members.len();
                    next += 1;
                }
            }
        }
        stats.regions = next as usize;
        Ok(stats)
    }

    /// Keeps the points inside the BEV range, with their input indices.
    fn clip<P: Points + ?Sized>(&mut self, points: &P) {
        let ([x0, x1], [y0, y1]) = (self.config.x_range_m, self.config.y_range_m);
        self.kept_index.clear();
        self.kept_points.clear();
        for i in 0..points.len() {
            let p = points.xyz(i);
            if p[0] >= x0 && p[0] < x1 && p[1] >= y0 && p[1] < y1 {
                self.kept_index.push(i as u32);
                self.kept_points.push(p);
            }
        }
    }

    /// Groups the non-ground points by cluster (counting sort; members in index order).
    fn group_members(&mut self) {
        let k = self.clustering.n_clusters;
        self.member_start.clear();
        self.member_start.resize(k + 1, 0);
        for &l in &self.clustering.labels {
            if l >= 0 {
                self.member_start[l as usize + 1] += 1;
            }
        }
        for c in 0..k {
            self.member_start[c + 1] += self.member_start[c];
        }
        self.members.clear();
        self.members.resize(self.member_start[k] as usize, 0);
        // Fill using the starts as cursors, then shift them back.
        for (i, &l) in self.clustering.labels.iter().enumerate() {
            if l >= 0 {
                let slot = &mut self.member_start[l as usize];
                self.members[*slot as usize] = i as u32;
                *slot += 1;
            }
        }
        for c in (1..=k).rev() {
            self.member_start[c] = self.member_start[c - 1];
        }
        self.member_start[0] = 0;
    }
}

/// Names of [`Rejection::ALL`], for reports.
pub fn rejection_names() -> [&'static str; 6] {
    Rejection::ALL.map(|r| match r {
        Rejection::Ego => "ego",
        Rejection::TooLow => "too_low",
        Rejection::TooHigh => "too_high",
        Rejection::Thin => "thin",
        Rejection::TooSmall => "too_small",
        Rejection::TooLarge => "too_large",
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneConfig, driving_scene};

    #[test]
    fn regions_capture_the_objects_of_a_synthetic_scene() {
        let cloud = driving_scene(&SceneConfig::sweep(2));
        let mut pooling = SemanticPooling::new(PoolingConfig::nuscenes()).unwrap();
        let mut regions = Vec::new();
        let stats = pooling.run_into(&cloud.points, &mut regions).unwrap();
        assert_eq!(stats.regions as i32, regions.iter().copied().max().unwrap() + 1);
        // Purity: most points of a region come from one object; ground points rarely get a region.
        let k = stats.regions;
        let mut pure = 0;
        for r in 0..k as i32 {
            let objs: Vec<i32> = (0..regions.len())
                .filter(|&i| regions[i] == r)
                .map(|i| cloud.object[i])
                .collect();
            let top = objs.iter().filter(|&&o| o == objs[0]).count();
            if objs[0] >= 0 && top * 10 >= objs.len() * 9 {
                pure += 1;
            }
        }
        assert!(pure * 10 >= k * 8, "{pure} of {k} regions are >= 90% one object");
        let ground_labelled = (0..regions.len())
            .filter(|&i| cloud.object[i] < 0 && regions[i] >= 0)
            .count();
        assert!(
            ground_labelled * 100 < stats.region_points,
            "{ground_labelled} ground points in regions"
        );
        // Walls are too large and get dropped.
        assert!(
            stats.rejected[Rejection::TooLarge.index()] + stats.rejected[Rejection::TooHigh.index()] >= 1
        );
    }

    #[test]
    fn points_outside_the_range_are_minus_one() {
        let mut pooling = SemanticPooling::new(PoolingConfig::nuscenes()).unwrap();
        let mut pts = driving_scene(&SceneConfig::sweep(1)).points;
        let far: Vec<[f32; 3]> = (0..50).map(|i| [60.0 + 0.05 * i as f32, 5.0, 0.0]).collect();
        pts.extend_from_slice(&far);
        let regions = pooling.run(&pts).unwrap();
        assert!(regions[regions.len() - 50..].iter().all(|&r| r == -1));
        assert!(pooling.run(&vec![[0.0f32, f32::NAN, 0.0]]).is_err());
        assert_eq!(pooling.run(&Vec::<[f32; 3]>::new()).unwrap(), Vec::<i32>::new());
    }
}
