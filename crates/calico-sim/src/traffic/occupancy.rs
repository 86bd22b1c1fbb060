//! Space-time occupancy: oriented footprints of every accepted object over the scene's time steps, used to
//! reject spawn candidates that would overlap the ego or another object at any instant.

use super::{Actor, EGO_CENTER_AHEAD_M, EGO_LWH_M, Ego};

/// An oriented rectangle in the xy plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Obb {
    /// Centre.
    pub c: [f32; 2],
    /// Half length (along the heading) and half width.
    pub half: [f32; 2],
    /// cos and sin of the heading.
    pub cs: [f32; 2],
}

impl Obb {
    /// A rectangle of `length x width` at `c` with heading `yaw_rad`, grown by `margin` per side.
    pub fn new(c: [f32; 2], length: f32, width: f32, yaw_rad: f32, margin: f32) -> Obb {
        Obb {
            c,
            half: [0.5 * length + margin, 0.5 * width + margin],
            cs: [yaw_rad.cos(), yaw_rad.sin()],
        }
    }

    fn radius(&self) -> f32 {
        self.half[0].hypot(self.half[1])
    }

    fn axes(&self) -> [[f32; 2]; 2] {
        [[self.cs[0], self.cs[1]], [-self.cs[1], self.cs[0]]]
    }

    fn projected_radius(&self, axis: [f32; 2]) -> f32 {
        let [a0, a1] = self.axes();
        self.half[0] * (a0[0] * axis[0] + a0[1] * axis[1]).abs()
            + self.half[1] * (a1[0] * axis[0] + a1[1] * axis[1]).abs()
    }

    /// Separating-axis overlap test.
    pub fn overlaps(&self, other: &Obb) -> bool {
        let d = [other.c[0] - self.c[0], other.c[1] - self.c[1]];
        if d[0].hypot(d[1]) > self.radius() + other.radius() {
            return false;
        }
        for axis in self.axes().into_iter().chain(other.axes()) {
            let dist = (d[0] * axis[0] + d[1] * axis[1]).abs();
            if dist > self.projected_radius(axis) + other.projected_radius(axis) {
                return false;
            }
        }
        true
    }
}

/// Footprints of one object: one for stationary objects, one per time step for moving ones.
#[derive(Debug, Clone)]
pub enum Track {
    /// Stationary.
    Fixed(Obb),
    /// One footprint per time step.
    Moving(Vec<Obb>),
}

impl Track {
    fn at(&self, i: usize) -> &Obb {
        match self {
            Track::Fixed(o) => o,
            Track::Moving(v) => &v[i.min(v.len().saturating_sub(1))],
        }
    }
}

/// The accepted tracks over a fixed set of time steps.
#[derive(Debug, Clone)]
pub struct Occupancy {
    times: Vec<f32>,
    tracks: Vec<Track>,
}

/// Clearance kept around every footprint (m).
pub const CLEARANCE_M: f32 = 0.35;

impl Occupancy {
    /// Time steps every `dt_s` over `[0, duration_s]`, with the ego's track already inserted.
    pub fn new(duration_s: f32, dt_s: f32, ego: &Ego) -> Occupancy {
        let n = (duration_s / dt_s).ceil().max(0.0) as usize + 1;
        let times: Vec<f32> = (0..n).map(|i| (i as f32 * dt_s).min(duration_s)).collect();
        let ego_track = Track::Moving(
            times
                .iter()
                .map(|&t| {
                    let s = ego.state_at(t);
                    let c = [
                        s.xy[0] + EGO_CENTER_AHEAD_M * s.yaw_rad.cos(),
                        s.xy[1] + EGO_CENTER_AHEAD_M * s.yaw_rad.sin(),
                    ];
                    Obb::new(c, EGO_LWH_M[0], EGO_LWH_M[1], s.yaw_rad, 0.5)
                })
                .collect(),
        );
        Occupancy {
            times,
            tracks: vec![ego_track],
        }
    }

    /// The track of an actor (its annotated box footprint plus [`CLEARANCE_M`]).
    pub fn track_of(&self, actor: &Actor) -> Track {
        let [w, l, _] = actor.model.box_wlh_m();
        let obb = |t: f32| {
            let s = actor.state_at(t);
            Obb::new(s.xy, l, w, s.yaw_rad, CLEARANCE_M)
        };
        if actor.motion.is_moving() {
            Track::Moving(self.times.iter().map(|&t| obb(t)).collect())
        } else {
            Track::Fixed(obb(0.0))
        }
    }

    /// Inserts a group of actors (which may touch each other, e.g. a rack and its bicycles) if none of them
    /// overlaps an accepted track at any time step; returns whether it did.
    pub fn try_insert(&mut self, group: &[Actor]) -> bool {
        let tracks: Vec<Track> = group.iter().map(|a| self.track_of(a)).collect();
        for cand in &tracks {
            for existing in &self.tracks {
                let steps = match (cand, existing) {
                    (Track::Fixed(_), Track::Fixed(_)) => 1,
                    _ => self.times.len(),
                };
                if (0..steps).any(|i| cand.at(i).overlaps(existing.at(i))) {
                    return false;
                }
            }
        }
        self.tracks.extend(tracks);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sat_overlap_handles_rotation() {
        let a = Obb::new([0.0, 0.0], 4.0, 2.0, 0.0, 0.0);
        assert!(a.overlaps(&Obb::new([3.9, 0.0], 4.0, 2.0, 0.0, 0.0)));
        assert!(!a.overlaps(&Obb::new([4.1, 0.0], 4.0, 2.0, 0.0, 0.0)));
        // Rotated 45 deg: the lowest corner sits sqrt(2) below the centre (y = 1.086 > 1).
        let r = Obb::new([0.0, 2.5], 2.0, 2.0, std::f32::consts::FRAC_PI_4, 0.0);
        assert!(!a.overlaps(&r));
        assert!(a.overlaps(&Obb::new([0.0, 2.3], 2.0, 2.0, std::f32::consts::FRAC_PI_4, 0.0)));
        let r = Obb::new([0.0, 2.3], 2.0, 2.0, 0.0, 0.0);
        assert!(!a.overlaps(&r));
        let r = Obb::new([0.0, 1.9], 2.0, 2.0, 0.0, 0.0);
        assert!(a.overlaps(&r));
        let r = Obb::new([0.0, 2.5], 2.0, 2.0, std::f32::consts::FRAC_PI_4, 0.2);
        assert!(a.overlaps(&r));
    }

    proptest::proptest! {
        #[test]
        fn overlap_is_symmetric_and_matches_dense_sampling(
            ax in -5.0f32..5.0, ay in -5.0f32..5.0, ayaw in -3.2f32..3.2, al in 0.5f32..5.0, aw in 0.5f32..3.0,
            byaw in -3.2f32..3.2, bl in 0.5f32..5.0, bw in 0.5f32..3.0,
        ) {
            let a = Obb::new([ax, ay], al, aw, ayaw, 0.0);
            let b = Obb::new([0.0, 0.0], bl, bw, byaw, 0.0);
            proptest::prop_assert_eq!(a.overlaps(&b), b.overlaps(&a));
            // A point of a inside b implies an overlap.
            let inside = |o: &Obb, p: [f32; 2]| {
                let d = [p[0] - o.c[0], p[1] - o.c[1]];
                let u = d[0] * o.cs[0] + d[1] * o.cs[1];
                let v = -d[0] * o.cs[1] + d[1] * o.cs[0];
                u.abs() <= o.half[0] && v.abs() <= o.half[1]
            };
            let mut any = false;
            for i in 0..=20 {
                for j in 0..=20 {
                    let (u, v) = (a.half[0] * (i as f32 / 10.0 - 1.0), a.half[1] * (j as f32 / 10.0 - 1.0));
                    let p = [a.c[0] + u * a.cs[0] - v * a.cs[1], a.c[1] + u * a.cs[1] + v * a.cs[0]];
                    any |= inside(&b, p);
                }
            }
            if any {
                proptest::prop_assert!(a.overlaps(&b));
            }
        }
    }
}
