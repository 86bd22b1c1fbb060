//! Arc-length parametrised 2-D polylines along which the ego and the road users move.

/// A polyline with cumulative arc lengths; poses beyond either end extrapolate along the end segment.
#[derive(Debug, Clone, PartialEq)]
pub struct Path {
    pts: Vec<[f32; 2]>,
    cum: Vec<f32>,
}

impl Path {
    /// Builds a path from at least two points; consecutive duplicates are dropped. `None` if fewer than two
    /// distinct points remain.
    pub fn new(points: &[[f32; 2]]) -> Option<Path> {
        let mut pts: Vec<[f32; 2]> = Vec::with_capacity(points.len());
        for &p in points {
            if pts.last().is_none_or(|q| (p[0] - q[0]).hypot(p[1] - q[1]) > 1e-3) {
                pts.push(p);
            }
        }
        if pts.len() < 2 {
            return None;
        }
        let mut cum = Vec::with_capacity(pts.len());
        cum.push(0.0);
        for w in pts.windows(2) {
            let d = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            let last = *cum.last().unwrap_or(&0.0);
            cum.push(last + d);
        }
        Some(Path { pts, cum })
    }

    /// A straight path through `p` along the unit direction `d`, `half_len_m` either side; arc length
    /// `half_len_m` is at `p`.
    pub fn straight(p: [f32; 2], d: [f32; 2], half_len_m: f32) -> Option<Path> {
        Path::new(&[
            [p[0] - d[0] * half_len_m, p[1] - d[1] * half_len_m],
            [p[0] + d[0] * half_len_m, p[1] + d[1] * half_len_m],
        ])
    }

    /// Total length (m).
    pub fn length(&self) -> f32 {
        *self.cum.last().unwrap_or(&0.0)
    }

    /// Position and heading (rad, atan2 of the direction) at arc length `s`.
    pub fn pose_at(&self, s: f32) -> ([f32; 2], f32) {
        let n = self.pts.len();
        // Segment index: the last k with cum[k] <= s, clamped to a valid segment.
        let k = match self.cum.binary_search_by(|c| c.total_cmp(&s)) {
            Ok(i) => i,
            Err(i) => i.saturating_sub(1),
        }
        .min(n - 2);
        let (a, b) = (self.pts[k], self.pts[k + 1]);
        let len = (self.cum[k + 1] - self.cum[k]).max(1e-6);
        let u = (s - self.cum[k]) / len;
        let p = [a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])];
        (p, (b[1] - a[1]).atan2(b[0] - a[0]))
    }

    /// Points of the polyline.
    pub fn points(&self) -> &[[f32; 2]] {
        &self.pts
    }
}

/// Samples a quadratic Bézier from `p0` to `p2` with control `c` (`n` points, endpoints included).
pub fn bezier(p0: [f32; 2], c: [f32; 2], p2: [f32; 2], n: usize) -> Vec<[f32; 2]> {
    (0..n)
        .map(|i| {
            let t = i as f32 / (n - 1).max(1) as f32;
            let (a, b, d) = ((1.0 - t) * (1.0 - t), 2.0 * (1.0 - t) * t, t * t);
            [a * p0[0] + b * c[0] + d * p2[0], a * p0[1] + b * c[1] + d * p2[1]]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_interpolate_and_extrapolate() {
        let p = Path::new(&[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]).unwrap();
        assert_eq!(p.length(), 20.0);
        let (q, yaw) = p.pose_at(5.0);
        assert!((q[0] - 5.0).abs() < 1e-5 && yaw.abs() < 1e-6);
        let (q, yaw) = p.pose_at(15.0);
        assert!((q[1] - 5.0).abs() < 1e-5 && (yaw - std::f32::consts::FRAC_PI_2).abs() < 1e-6);
        let (q, _) = p.pose_at(-3.0);
        assert!((q[0] + 3.0).abs() < 1e-5);
        let (q, _) = p.pose_at(25.0);
        assert!((q[1] - 15.0).abs() < 1e-5);
        assert!(Path::new(&[[1.0, 1.0], [1.0, 1.0]]).is_none());
    }

    #[test]
    fn bezier_hits_its_endpoints() {
        let b = bezier([0.0, 0.0], [5.0, 0.0], [5.0, 5.0], 8);
        assert_eq!(b.len(), 8);
        assert_eq!(b[0], [0.0, 0.0]);
        assert!((b[7][0] - 5.0).abs() < 1e-6 && (b[7][1] - 5.0).abs() < 1e-6);
    }
}
