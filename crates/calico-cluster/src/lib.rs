//! Ground removal, exact grid DBSCAN and semantic pooling of LiDAR points on the CPU.
//!
//! # Overview
//!
//! * [`Dbscan`] ([`DbscanParams`], [`Clustering`]): exact DBSCAN with scikit-learn's semantics in 2-D or 3-D,
//!   on an eps-grid (Wang, Gu and Shun, SIGMOD 2020), with reusable buffers and rayon.
//! * [`ground`]: Ground Plane Fitting ([`GpfConfig`]) and RANSAC ([`RansacConfig`]) behind [`GroundRemoval`].
//! * [`SegmentFilter`]: the cluster filters (ego, too low, too high, thin, hull area).
//! * [`SemanticPooling`] ([`PoolingConfig`]): clip → ground removal → (x, y) DBSCAN → filters → one `i32`
//!   region id per point (`-1` semantic-less), kept clusters renumbered `0..K`.
//! * [`Points`] / [`StridedPoints`]: the input views (`[[f32; 3]]`, `[Point3<f32>]`, `.pcd.bin` buffers).
//! * [`reference`](mod@reference): a brute-force DBSCAN that follows scikit-learn's code, the tests' oracle.
//! * [`synthetic`]: seeded LiDAR-like scenes for tests and benchmarks.
//!
//! Key design decision: clustering runs on point slices on the CPU and never sees a tensor, so it can be
//! property-tested against a brute-force oracle and benchmarked without a device. The DBSCAN never builds
//! neighbour lists: it sorts the points into cells of side eps/√d (so a cell's points are pairwise within
//! eps), marks whole dense cells core, counts neighbours with early exit only in sparse cells, and unites
//! neighbouring core cells as soon as one pair of core points is within eps. Its cost is O(n) in memory and
//! close to O(n) in time on dense multi-sweep clouds, where neighbour-list DBSCANs (scikit-learn, Open3D)
//! spend seconds and gigabytes. Distances are computed in f64 from the f32 coordinates, summing squared
//! differences in axis order and testing `<= eps^2`, as scikit-learn's kd-tree does on the same points given as
//! float64, so core points and clusters are identical (checked by `tests/sklearn.rs`); cluster ids are ordered
//! by each cluster's smallest core-point index, independent of threads. kiddo is not used: on these clouds
//! any k-d tree radius query is output-bound (about 1000 neighbours a point on ten sweeps), and the grid needs
//! no neighbour enumeration at all.
//!
//! # Example
//!
//! ```
//! use calico_cluster::{BorderRule, Dbscan, DbscanParams, Dims};
//! let params = DbscanParams { eps_m: 0.75, min_samples: 3, dims: Dims::Xy, border: BorderRule::NearestCore };
//! let mut dbscan = Dbscan::new(params).unwrap();
//! // Two groups of three points 0.5 m apart, 10 m between the groups, and one lone point.
//! let pts = vec![
//!     [0.0f32, 0.0, 0.0], [0.5, 0.0, 1.0], [1.0, 0.0, 2.0],
//!     [10.0, 0.0, 0.0], [10.5, 0.0, 0.0], [11.0, 0.0, 0.0],
//!     [20.0, 20.0, 0.0],
//! ];
//! let out = dbscan.run(&pts).unwrap();
//! assert_eq!(out.labels, vec![0, 0, 0, 1, 1, 1, -1]);
//! assert_eq!(out.n_clusters, 2);
//! ```
//!
//! # Invariants
//!
//! * Labels are aligned with the input; cluster ids are `0..n_clusters` ordered by smallest core index.
//! * With [`BorderRule::NearestCore`] the partition does not depend on the input order or the thread count;
//!   with [`BorderRule::SklearnOrder`] the labels equal scikit-learn's.
//! * NaN or infinite coordinates are rejected with [`Error::NonFinitePoint`].
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;

pub mod dbscan;
pub mod filter;
pub mod ground;
pub mod points;
pub mod pooling;
pub mod reference;
pub mod synthetic;

pub use dbscan::{BorderRule, Clustering, Dbscan, DbscanParams, Dims, canonical_labels};
pub use error::{Error, Result};
pub use filter::{EgoExclusion, Rejection, SegmentFilter};
pub use ground::{GpfConfig, GroundFilter, GroundRemoval, Plane, RansacConfig};
pub use points::{Points, StridedPoints};
pub use pooling::{PoolingConfig, PoolingStats, SemanticPooling};
