//! Surface looks: albedo, LiDAR reflectivity and a few procedural patterns, for objects and the ground.

use crate::rng::{mix64, unit_from_hash};
use crate::world::layout::Ground;

/// A procedural pattern evaluated at a hit point in the part's local frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// Uniform albedo.
    Plain,
    /// Facade windows: a grid of `cell_m` with darker glass panes.
    Windows {
        /// Window pitch (m).
        cell_m: f32,
    },
    /// A horizontal band of `color` between local heights `z0..z1` (bus windows, cone reflector).
    Band {
        /// Band bottom, local z (m).
        z0: f32,
        /// Band top, local z (m).
        z1: f32,
        /// Band colour.
        color: [f32; 3],
    },
    /// Alternating stripes of `color` along the local y axis (barriers).
    Stripes {
        /// Stripe period (m).
        period_m: f32,
        /// Second colour.
        color: [f32; 3],
    },
    /// Fine speckle noise of relative `amount` (foliage, bark).
    Speckle {
        /// Relative amplitude (0..1).
        amount: f32,
    },
}

/// What a surface looks like to the cameras and the LiDAR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear RGB albedo in `[0, 1]`.
    pub albedo: [f32; 3],
    /// LiDAR reflectivity in `[0, 1]` (intensity 255 at normal incidence for 1).
    pub reflectivity: f32,
    /// Procedural pattern.
    pub pattern: Pattern,
}

impl Material {
    /// A plain material.
    pub const fn plain(albedo: [f32; 3], reflectivity: f32) -> Self {
        Material {
            albedo,
            reflectivity,
            pattern: Pattern::Plain,
        }
    }

    /// The same material with a pattern.
    pub const fn with(self, pattern: Pattern) -> Self {
        Material { pattern, ..self }
    }

    /// Albedo at a local point (`local` in the part frame, `up` = height above the part centre).
    pub fn albedo_at(&self, local: [f32; 3], up: f32) -> [f32; 3] {
        match self.pattern {
            Pattern::Plain => self.albedo,
            Pattern::Windows { cell_m } => {
                let u = (local[0] + local[1]).rem_euclid(cell_m) / cell_m;
                let v = up.rem_euclid(cell_m) / cell_m;
                if (0.2..0.8).contains(&u) && (0.3..0.8).contains(&v) {
                    [0.12, 0.15, 0.2]
                } else {
                    self.albedo
                }
            }
            Pattern::Band { z0, z1, color } => {
                if (z0..z1).contains(&up) {
                    color
                } else {
                    self.albedo
                }
            }
            Pattern::Stripes { period_m, color } => {
                if (local[1] / period_m).floor() as i64 % 2 == 0 {
                    color
                } else {
                    self.albedo
                }
            }
            Pattern::Speckle { amount } => {
                let h = mix64(((local[0] * 8.0) as i64 as u64) ^ mix64(((up * 8.0) as i64 as u64) ^ 0x55));
                let f = 1.0 - amount + 2.0 * amount * unit_from_hash(h ^ ((local[1] * 8.0) as i64 as u64));
                self.albedo.map(|c| (c * f).clamp(0.0, 1.0))
            }
        }
    }
}

/// Albedo and reflectivity of a ground class.
pub fn ground_material(g: Ground) -> Material {
    match g {
        Ground::Grass => Material::plain([0.22, 0.36, 0.14], 0.12),
        Ground::Asphalt => Material::plain([0.2, 0.2, 0.21], 0.04),
        Ground::WhitePaint => Material::plain([0.85, 0.85, 0.82], 0.45),
        Ground::YellowPaint => Material::plain([0.85, 0.7, 0.15], 0.4),
        Ground::Sidewalk => Material::plain([0.55, 0.53, 0.5], 0.09),
        Ground::CarparkAsphalt => Material::plain([0.28, 0.28, 0.29], 0.05),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns_vary_and_stay_in_range() {
        let m = Material::plain([0.5, 0.5, 0.5], 0.1).with(Pattern::Stripes {
            period_m: 0.5,
            color: [1.0, 0.0, 0.0],
        });
        assert_ne!(
            m.albedo_at([0.0, 0.1, 0.0], 0.0),
            m.albedo_at([0.0, 0.6, 0.0], 0.0)
        );
        let s = Material::plain([0.5, 0.5, 0.5], 0.1).with(Pattern::Speckle { amount: 0.3 });
        for k in 0..100 {
            let a = s.albedo_at([k as f32 * 0.37, 0.2, 0.0], k as f32 * 0.11);
            assert!(a.iter().all(|c| (0.0..=1.0).contains(c)));
        }
        assert_ne!(
            ground_material(Ground::WhitePaint).reflectivity,
            ground_material(Ground::Asphalt).reflectivity
        );
    }
}
