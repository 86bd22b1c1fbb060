//! Convex polygon clipping (Sutherland-Hodgman) and areas, in `f64`, for rotated-box IoU.
//!
//! Written here rather than taken from parry3d: parry's `convex_polygons_intersection_points` returns every vertex
//! twice for coincident polygons (so IoU(a, a) comes out near 9e6), and its public types are glam, not nalgebra.

use nalgebra::Point2;

/// A convex polygon of at most 8 vertices (the intersection of two rectangles has at most 8), stack allocated.
#[derive(Debug, Clone, Copy)]
pub struct SmallPolygon {
    points: [Point2<f64>; 8],
    len: usize,
}

impl SmallPolygon {
    /// An empty polygon.
    pub fn new() -> Self {
        SmallPolygon {
            points: [Point2::origin(); 8],
            len: 0,
        }
    }

    /// A polygon from up to 8 vertices (extra vertices are ignored).
    pub fn from_points(points: &[Point2<f64>]) -> Self {
        let mut out = Self::new();
        for p in points.iter().take(8) {
            out.push(*p);
        }
        out
    }

    /// The vertices.
    pub fn points(&self) -> &[Point2<f64>] {
        &self.points[..self.len]
    }

    fn push(&mut self, p: Point2<f64>) {
        if self.len < 8 {
            self.points[self.len] = p;
            self.len += 1;
        }
    }

    /// Signed area by the shoelace formula (positive for counter-clockwise order).
    pub fn signed_area(&self) -> f64 {
        signed_area(self.points())
    }
}

impl Default for SmallPolygon {
    fn default() -> Self {
        Self::new()
    }
}

/// Signed area of a polygon by the shoelace formula (positive for counter-clockwise order).
pub fn signed_area(points: &[Point2<f64>]) -> f64 {
    let n = points.len();
    if n < 3 {
        return 0.0;
    }
    let mut twice = 0.0;
    for i in 0..n {
        let (a, b) = (points[i], points[(i + 1) % n]);
        twice += a.x * b.y - b.x * a.y;
    }
    0.5 * twice
}

/// Cross product of `(b - a)` and `(p - a)`: positive when `p` is left of the directed line `a -> b`.
#[inline]
fn cross(a: &Point2<f64>, b: &Point2<f64>, p: &Point2<f64>) -> f64 {
    (b.x - a.x) * (p.y - a.y) - (b.y - a.y) * (p.x - a.x)
}

/// Intersection of two convex polygons given counter-clockwise, each of at most 4 vertices (rectangles).
///
/// Sutherland-Hodgman: the subject is clipped by each edge of `clip`. A vertex within `eps` (scaled by the edge
/// length) of a clip line counts as inside, so identical polygons return themselves and touching polygons a
/// degenerate polygon of zero area. Consecutive vertices closer than 1e-9 (relative) are merged.
pub fn convex_intersection(subject: &[Point2<f64>], clip: &[Point2<f64>]) -> SmallPolygon {
    let mut current = SmallPolygon::from_points(subject);
    let scale = subject
        .iter()
        .chain(clip)
        .map(|p| p.x.abs().max(p.y.abs()))
        .fold(1.0f64, f64::max);
    let merge_tol = 1e-9 * scale;
    for i in 0..clip.len() {
        if current.len == 0 {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        let edge_len = (b - a).norm();
        let eps = 1e-12 * scale * edge_len;
        let mut next = SmallPolygon::new();
        let pts = current.points();
        for j in 0..pts.len() {
            let (p, q) = (pts[j], pts[(j + 1) % pts.len()]);
            let (cp, cq) = (cross(&a, &b, &p), cross(&a, &b, &q));
            let (p_in, q_in) = (cp >= -eps, cq >= -eps);
            if p_in {
                push_dedup(&mut next, p, merge_tol);
            }
            if p_in != q_in && (cp - cq).abs() > 0.0 {
                let t = cp / (cp - cq);
                let x = Point2::new(p.x + t * (q.x - p.x), p.y + t * (q.y - p.y));
                push_dedup(&mut next, x, merge_tol);
            }
        }
        // Merge a closing duplicate (last vertex equal to the first).
        if next.len > 1 && (next.points[next.len - 1] - next.points[0]).norm() <= merge_tol {
            next.len -= 1;
        }
        current = next;
    }
    current
}

fn push_dedup(poly: &mut SmallPolygon, p: Point2<f64>, tol: f64) {
    if poly.len > 0 && (poly.points[poly.len - 1] - p).norm() <= tol {
        return;
    }
    poly.push(p);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x0: f64, y0: f64, s: f64) -> [Point2<f64>; 4] {
        [
            Point2::new(x0, y0),
            Point2::new(x0 + s, y0),
            Point2::new(x0 + s, y0 + s),
            Point2::new(x0, y0 + s),
        ]
    }

    #[test]
    fn identical_squares_give_four_vertices() {
        let a = square(0.0, 0.0, 2.0);
        let inter = convex_intersection(&a, &a);
        assert_eq!(inter.points().len(), 4);
        assert_eq!(inter.signed_area(), 4.0);
    }

    #[test]
    fn overlap_touch_disjoint() {
        let a = square(0.0, 0.0, 2.0);
        assert!((convex_intersection(&a, &square(1.0, 1.0, 2.0)).signed_area() - 1.0).abs() < 1e-12);
        assert_eq!(
            convex_intersection(&a, &square(2.0, 0.0, 2.0))
                .signed_area()
                .abs(),
            0.0
        );
        assert_eq!(convex_intersection(&a, &square(5.0, 0.0, 2.0)).signed_area(), 0.0);
        assert!((convex_intersection(&a, &square(0.5, 0.5, 1.0)).signed_area() - 1.0).abs() < 1e-12);
    }
}
