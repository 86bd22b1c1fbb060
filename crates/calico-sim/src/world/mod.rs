//! The static world of one map location: road grid, scenery and their map-expansion export.

pub mod layout;
pub mod map_expansion;
pub mod statics;

use crate::config::{Location, WorldConfig};
use crate::raycast::Layer;
use crate::rng::{Domain, rng_for};
use layout::RoadGrid;

/// One location's road grid and the BVH of its static scenery.
pub struct World {
    /// Which location.
    pub location: Location,
    /// Roads, sidewalks, crossings, car parks.
    pub grid: RoadGrid,
    /// Buildings, walls, trees, poles, bushes.
    pub statics: Layer,
}

impl World {
    /// Generates the world of `location` deterministically from `seed`.
    pub fn generate(cfg: &WorldConfig, location: Location, seed: u64) -> World {
        let mut rng = rng_for(seed, Domain::World, &[location.index() as u64]);
        let grid = RoadGrid::new(cfg, &mut rng);
        let parts = statics::build_statics(&grid, cfg, &mut rng);
        let statics = Layer::new(parts.into_iter().map(|p| (p, None)).collect());
        World {
            location,
            grid,
            statics,
        }
    }
}
