//! Ray casting against the scene: the analytic ground plane plus BVH-backed parry `Compound` layers.
//!
//! A scene at one instant is the ground (z = 0, classified by the road grid) and up to three layers: the
//! location's static scenery, the scene's stationary objects and the moving objects at that instant. Each
//! layer is one `Compound` (a BVH over its parts), so a ray walks the BVH instead of being cast against the
//! parts one by one.

use parry3d::math::{Pose, Vec3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::Compound;

use crate::material::{Material, ground_material};
use crate::objects::Part;
use crate::world::layout::{Ground, RoadGrid};

/// What a part belongs to.
#[derive(Debug, Clone, Copy)]
pub struct PartInfo {
    /// Its look.
    pub material: Material,
    /// Index of the scene actor it belongs to, `None` for scenery.
    pub owner: Option<u32>,
    /// Global pose of the part (for texture coordinates).
    pub pose: Pose,
}

/// A set of parts in the global frame behind one BVH.
pub struct Layer {
    compound: Option<Compound>,
    info: Vec<PartInfo>,
}

impl Layer {
    /// Builds the BVH over parts given in the global frame.
    pub fn new(parts: Vec<(Part, Option<u32>)>) -> Layer {
        if parts.is_empty() {
            return Layer::empty();
        }
        let info = parts
            .iter()
            .map(|(p, owner)| PartInfo {
                material: p.material,
                owner: *owner,
                pose: p.pose,
            })
            .collect();
        let shapes = parts.into_iter().map(|(p, _)| (p.pose, p.shape)).collect();
        Layer {
            compound: Some(Compound::new(shapes)),
            info,
        }
    }

    /// A layer with nothing in it.
    pub fn empty() -> Layer {
        Layer {
            compound: None,
            info: Vec::new(),
        }
    }

    /// Number of parts.
    pub fn len(&self) -> usize {
        self.info.len()
    }

    /// Whether the layer has no parts.
    pub fn is_empty(&self) -> bool {
        self.info.is_empty()
    }

    /// Nearest hit: `(t, outward normal, part index)`.
    pub fn cast(&self, ray: &Ray, max_t: f32) -> Option<(f32, Vec3, u32)> {
        let c = self.compound.as_ref()?;
        c.cast_local_ray_and_get_normal(ray, max_t, true)
            .map(|h| (h.time_of_impact, h.normal, h.subshape))
    }

    /// Info of a part.
    pub fn info(&self, index: u32) -> Option<&PartInfo> {
        self.info.get(index as usize)
    }
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    /// The ground, with its class.
    Ground(Ground),
    /// Part `index` of layer `layer`.
    Part {
        /// Layer index in [`Scene::layers`].
        layer: u8,
        /// Part index in that layer.
        index: u32,
    },
}

/// A ray hit.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f32,
    /// Outward unit normal.
    pub normal: Vec3,
    /// What was hit.
    pub surface: Surface,
}

/// The scene at one instant.
pub struct Scene<'a> {
    /// Ground classifier.
    pub grid: &'a RoadGrid,
    /// Static scenery, stationary objects, moving objects.
    pub layers: [&'a Layer; 3],
}

impl Scene<'_> {
    /// Nearest hit of the ray `origin + t * dir` (dir of unit length) with `t < max_t`.
    pub fn cast(&self, origin: Vec3, dir: Vec3, max_t: f32) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut limit = max_t;
        if dir.z < -1e-6 && origin.z > 0.0 {
            let t = -origin.z / dir.z;
            if t < limit {
                let p = origin + dir * t;
                best = Some(Hit {
                    t,
                    normal: Vec3::Z,
                    surface: Surface::Ground(self.grid.ground_at(p.x, p.y)),
                });
                limit = t;
            }
        }
        let ray = Ray::new(origin, dir);
        for (li, layer) in self.layers.iter().enumerate() {
            if let Some((t, normal, index)) = layer.cast(&ray, limit)
                && t < limit
            {
                limit = t;
                best = Some(Hit {
                    t,
                    normal,
                    surface: Surface::Part {
                        layer: li as u8,
                        index,
                    },
                });
            }
        }
        best
    }

    /// Material and albedo at a hit point.
    pub fn shade_info(&self, hit: &Hit, point: Vec3) -> (Material, [f32; 3]) {
        match hit.surface {
            Surface::Ground(g) => {
                let m = ground_material(g);
                (m, m.albedo)
            }
            Surface::Part { layer, index } => match self.layers[layer as usize].info(index) {
                Some(info) => {
                    let local = info.pose.inverse_transform_point(point);
                    let up = point.z - info.pose.translation.z;
                    (
                        info.material,
                        info.material.albedo_at([local.x, local.y, local.z], up),
                    )
                }
                None => (ground_material(Ground::Grass), [0.0; 3]),
            },
        }
    }

    /// The actor a hit belongs to, if any.
    pub fn owner(&self, hit: &Hit) -> Option<u32> {
        match hit.surface {
            Surface::Ground(_) => None,
            Surface::Part { layer, index } => self.layers[layer as usize].info(index).and_then(|i| i.owner),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use parry3d::shape::SharedShape;
    use rand::SeedableRng;

    #[test]
    fn nearest_of_ground_and_layers_wins() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let grid = RoadGrid::new(&SimConfig::tiny().world, &mut rng);
        let m = Material::plain([1.0, 0.0, 0.0], 0.5);
        let wall = Part {
            pose: Pose::from_translation(Vec3::new(10.0, 0.0, 1.0)),
            shape: SharedShape::cuboid(0.5, 5.0, 1.0),
            material: m,
        };
        let layer = Layer::new(vec![(wall, Some(7))]);
        let empty = Layer::empty();
        let scene = Scene {
            grid: &grid,
            layers: [&empty, &layer, &empty],
        };
        let o = Vec3::new(0.0, 0.0, 1.0);
        let hit = scene.cast(o, Vec3::X, 100.0).unwrap();
        assert!((hit.t - 9.5).abs() < 1e-4 && scene.owner(&hit) == Some(7));
        assert!((hit.normal - Vec3::new(-1.0, 0.0, 0.0)).length() < 1e-4);
        let down = Vec3::new(1.0, 0.0, -1.0).normalize();
        let g = scene.cast(o, down, 100.0).unwrap();
        assert!(matches!(g.surface, Surface::Ground(_)) && (g.t - 2f32.sqrt()).abs() < 1e-4);
        assert!(scene.cast(o, Vec3::Z, 100.0).is_none());
    }
}
