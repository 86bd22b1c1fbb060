//! A one-channel `u8` canvas with the OpenCV drawing rules that the nuScenes map explorer relies on.
//!
//! Re-implemented from the behaviour of OpenCV's `drawing.cpp` (8-connected lines, `fillPoly` with integer
//! vertices, `polylines` of thickness 2 with round caps), so that map masks match the devkit's pixel for pixel
//! in the common cases: `fill_poly` fills with the even-odd rule and also draws every edge (edges are
//! inclusive), and `polyline_thick2` draws each segment as a 2 px wide convex quad in 1/65536-pixel fixed
//! point plus a radius-1 disc at the segment ends.

const XY_SHIFT: i64 = 16;
const XY_ONE: i64 = 1 << XY_SHIFT;

/// A `height × width` mask, row major (`[row = y][col = x]`, as an OpenCV image).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Canvas {
    width: i64,
    height: i64,
    data: Vec<u8>,
}

/// One edge of a polygon in fixed point (x in 1/65536 px), as OpenCV's `PolyEdge`.
#[derive(Debug, Clone, Copy)]
struct Edge {
    y0: i64,
    y1: i64,
    x: i64,
    dx: i64,
}

impl Canvas {
    /// A zeroed canvas.
    pub fn new(width: usize, height: usize) -> Canvas {
        Canvas {
            width: width as i64,
            height: height as i64,
            data: vec![0; width * height],
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width as usize
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height as usize
    }

    /// The pixels, row major.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Pixel value at column `x`, row `y` (0 outside).
    pub fn get(&self, x: i64, y: i64) -> u8 {
        if x < 0 || y < 0 || x >= self.width || y >= self.height {
            0
        } else {
            self.data[(y * self.width + x) as usize]
        }
    }

    fn put(&mut self, x: i64, y: i64, value: u8) {
        if x >= 0 && y >= 0 && x < self.width && y < self.height {
            self.data[(y * self.width + x) as usize] = value;
        }
    }

    /// Horizontal run `[x1, x2]` on row `y`, clipped.
    fn hline(&mut self, x1: i64, x2: i64, y: i64, value: u8) {
        if y < 0 || y >= self.height || x2 < 0 || x1 >= self.width {
            return;
        }
        let (a, b) = (x1.max(0), x2.min(self.width - 1));
        if a <= b {
            let row = (y * self.width) as usize;
            self.data[row + a as usize..=row + b as usize].fill(value);
        }
    }

    /// An 8-connected line between integer points (OpenCV `Line` with `LineIterator(.., 8, left_to_right)`).
    pub fn line8(&mut self, p0: [i64; 2], p1: [i64; 2], value: u8) {
        let (mut a, mut b) = (p0, p1);
        let outside = |p: [i64; 2]| p[0] < 0 || p[1] < 0 || p[0] >= self.width || p[1] >= self.height;
        if (outside(a) || outside(b)) && !clip_line(self.width, self.height, &mut a, &mut b) {
            return;
        }
        if b[0] < a[0] {
            std::mem::swap(&mut a, &mut b);
        }
        let (mut dx, mut dy) = (b[0] - a[0], b[1] - a[1]);
        let sy = if dy < 0 { -1 } else { 1 };
        dy = dy.abs();
        // Major axis steps along x unless the line is steep.
        let steep = dy > dx;
        if steep {
            std::mem::swap(&mut dx, &mut dy);
        }
        let (mut err, plus, minus) = (dx - 2 * dy, 2 * dx, -2 * dy);
        let (mut x, mut y) = (a[0], a[1]);
        for _ in 0..=dx {
            self.put(x, y, value);
            let step_minor = err < 0;
            err += minus + if step_minor { plus } else { 0 };
            if steep {
                y += sy;
                if step_minor {
                    x += 1;
                }
            } else {
                x += 1;
                if step_minor {
                    y += sy;
                }
            }
        }
    }

    /// `cv2.fillPoly(mask, contours, value)` with integer vertices: all contours in one even-odd fill, every
    /// edge drawn as an 8-connected line.
    pub fn fill_poly(&mut self, contours: &[Vec<[i64; 2]>], value: u8) {
        let mut edges = Vec::new();
        for contour in contours {
            let Some(&last) = contour.last() else { continue };
            let mut p0 = last;
            for &p1 in contour {
                self.line8(p0, p1, value);
                // Edge endpoints in fixed point; an edge leaving the image is re-anchored on its clipped part.
                let (mut c0, mut c1) = ([p0[0] << XY_SHIFT, p0[1]], [p1[0] << XY_SHIFT, p1[1]]);
                let outside = |p: [i64; 2]| p[0] < 0 || p[1] < 0 || p[0] >= self.width || p[1] >= self.height;
                if outside(p0) || outside(p1) {
                    let (mut t0, mut t1) = (p0, p1);
                    clip_line(self.width, self.height, &mut t0, &mut t1);
                    if t0[1] != t1[1] {
                        c0 = [t0[0] << XY_SHIFT, t0[1]];
                        c1 = [t1[0] << XY_SHIFT, t1[1]];
                    }
                }
                if p0[1] != p1[1] {
                    let dx = (c1[0] - c0[0]) / (c1[1] - c0[1]);
                    let edge = if p0[1] < p1[1] {
                        Edge {
                            y0: p0[1],
                            y1: p1[1],
                            x: c0[0] + (p0[1] - c0[1]) * dx,
                            dx,
                        }
                    } else {
                        Edge {
                            y0: p1[1],
                            y1: p0[1],
                            x: c1[0] + (p1[1] - c1[1]) * dx,
                            dx,
                        }
                    };
                    edges.push(edge);
                }
                p0 = p1;
            }
        }
        self.fill_edges(&edges, value);
    }

    /// Scanline fill of a set of edges with the even-odd rule: on row `y` the active edges are those with
    /// `y0 <= y < y1`; spans between pairs cover `[ceil(x_left), floor(x_right)]`.
    fn fill_edges(&mut self, edges: &[Edge], value: u8) {
        if edges.len() < 2 {
            return;
        }
        let y_min = edges.iter().map(|e| e.y0).min().unwrap_or(0).max(0);
        let y_max = edges.iter().map(|e| e.y1).max().unwrap_or(0).min(self.height);
        let mut xs: Vec<i64> = Vec::with_capacity(edges.len());
        for y in y_min..y_max {
            xs.clear();
            xs.extend(
                edges
                    .iter()
                    .filter(|e| e.y0 <= y && y < e.y1)
                    .map(|e| e.x + (y - e.y0) * e.dx),
            );
            xs.sort_unstable();
            for pair in xs.chunks_exact(2) {
                self.hline((pair[0] + XY_ONE - 1) >> XY_SHIFT, pair[1] >> XY_SHIFT, y, value);
            }
        }
    }

    /// `cv2.polylines(mask, [points], False, value, 2)` (thickness 2, 8-connected, integer points).
    pub fn polyline_thick2(&mut self, points: &[[i64; 2]], value: u8) {
        let Some(&first) = points.first() else { return };
        let mut p0 = first;
        let mut flags = 3;
        for &p in &points[1..] {
            self.thick_line2(p0, p, flags, value);
            p0 = p;
            flags = 2;
        }
        if points.len() == 1 {
            self.thick_line2(first, first, 3, value);
        }
    }

    /// One segment of thickness 2: a quad offset by ±1 px along the normal, plus discs of radius 1 at the ends
    /// selected by `flags` (bit 0: start, bit 1: end).
    fn thick_line2(&mut self, a: [i64; 2], b: [i64; 2], flags: u8, value: u8) {
        let p0 = [a[0] << XY_SHIFT, a[1] << XY_SHIFT];
        let p1 = [b[0] << XY_SHIFT, b[1] << XY_SHIFT];
        let dx = (p0[0] - p1[0]) as f64 / XY_ONE as f64;
        let dy = (p1[1] - p0[1]) as f64 / XY_ONE as f64;
        let r2 = dx * dx + dy * dy;
        let half_thickness = XY_ONE as f64; // thickness 2 << (XY_SHIFT - 1)
        if r2.abs() > f64::EPSILON {
            let r = half_thickness / r2.sqrt();
            let dp = [
                (dy * r).round_ties_even() as i64,
                (dx * r).round_ties_even() as i64,
            ];
            let quad = [
                [p0[0] + dp[0], p0[1] + dp[1]],
                [p0[0] - dp[0], p0[1] - dp[1]],
                [p1[0] - dp[0], p1[1] - dp[1]],
                [p1[0] + dp[0], p1[1] + dp[1]],
            ];
            self.fill_convex_fixed(&quad, value);
        }
        for (i, p) in [p0, p1].into_iter().enumerate() {
            if flags & (1 << i) != 0 {
                let center = [
                    (p[0] + (XY_ONE >> 1)) >> XY_SHIFT,
                    (p[1] + (XY_ONE >> 1)) >> XY_SHIFT,
                ];
                self.disc(center, 1, value);
            }
        }
    }

    /// OpenCV `FillConvexPoly` for vertices in 1/65536 px: outline, then two-chain scanline fill.
    fn fill_convex_fixed(&mut self, v: &[[i64; 2]], value: u8) {
        let n = v.len();
        let delta = XY_ONE >> 1;
        let mut p0 = v[n - 1];
        for &p in v {
            self.line_fixed(p0, p, value);
            p0 = p;
        }
        let imin = (0..n).fold(0, |m, i| if v[i][1] < v[m][1] { i } else { m });
        let xmin = (v.iter().map(|p| p[0]).min().unwrap_or(0) + delta) >> XY_SHIFT;
        let xmax = (v.iter().map(|p| p[0]).max().unwrap_or(0) + delta) >> XY_SHIFT;
        let ymin = (v[imin][1] + delta) >> XY_SHIFT;
        let ymax = (v.iter().map(|p| p[1]).max().unwrap_or(0) + delta) >> XY_SHIFT;
        if n < 3 || xmax < 0 || ymax < 0 || xmin >= self.width || ymin >= self.height {
            return;
        }
        let ymax = ymax.min(self.height - 1);
        // Two chains walk from the top vertex: forward (di = 1) and backward (di = n - 1).
        let mut idx = [imin, imin];
        let di = [1, n - 1];
        let mut ye = [ymin, ymin];
        let mut x = [-XY_ONE, -XY_ONE];
        let mut dxs = [0i64, 0];
        let mut edges_left = n as i64;
        let mut y = ymin;
        loop {
            for i in 0..2 {
                if y >= ye[i] {
                    let mut idx0 = idx[i];
                    let mut j = (idx0 + di[i]) % n;
                    loop {
                        let more = edges_left > 0;
                        edges_left -= 1;
                        if !more {
                            break;
                        }
                        let ty = (v[j][1] + delta) >> XY_SHIFT;
                        if ty > y {
                            let (xs, xe) = (v[idx0][0], v[j][0]);
                            ye[i] = ty;
                            dxs[i] = ((xe - xs) * 2 + (ty - y)) / (2 * (ty - y));
                            x[i] = xs;
                            idx[i] = j;
                            break;
                        }
                        idx0 = j;
                        j = (j + di[i]) % n;
                    }
                }
            }
            if edges_left < 0 {
                break;
            }
            if y >= 0 {
                let (l, r) = if x[0] > x[1] { (1, 0) } else { (0, 1) };
                self.hline((x[l] + delta) >> XY_SHIFT, (x[r] + delta) >> XY_SHIFT, y, value);
            }
            x[0] += dxs[0];
            x[1] += dxs[1];
            y += 1;
            if y > ymax {
                break;
            }
        }
    }

    /// OpenCV `Line2`: a DDA line between points in 1/65536 px.
    fn line_fixed(&mut self, a: [i64; 2], b: [i64; 2], value: u8) {
        let (mut p1, mut p2) = (a, b);
        if !clip_line(self.width << XY_SHIFT, self.height << XY_SHIFT, &mut p1, &mut p2) {
            return;
        }
        let (dx, dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let x_major = dx.abs() > dy.abs();
        let swap = if x_major { dx < 0 } else { dy < 0 };
        if swap {
            std::mem::swap(&mut p1, &mut p2);
        }
        let (dx, dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let half = XY_ONE >> 1;
        self.put((p2[0] + half) >> XY_SHIFT, (p2[1] + half) >> XY_SHIFT, value);
        let (mut x, mut y) = (p1[0] + half, p1[1] + half);
        if x_major {
            let y_step = (dy << XY_SHIFT) / (dx | 1);
            let mut count = dx >> XY_SHIFT;
            x >>= XY_SHIFT;
            while count >= 0 {
                self.put(x, y >> XY_SHIFT, value);
                x += 1;
                y += y_step;
                count -= 1;
            }
        } else {
            let x_step = (dx << XY_SHIFT) / (dy | 1);
            let mut count = dy >> XY_SHIFT;
            y >>= XY_SHIFT;
            while count >= 0 {
                self.put(x >> XY_SHIFT, y, value);
                x += x_step;
                y += 1;
                count -= 1;
            }
        }
    }

    /// OpenCV's filled `Circle` (midpoint algorithm), clipped.
    fn disc(&mut self, c: [i64; 2], radius: i64, value: u8) {
        let (mut err, mut dx, mut dy, mut plus, mut minus) = (0i64, radius, 0i64, 1i64, 2 * radius - 1);
        while dx >= dy {
            self.hline(c[0] - dx, c[0] + dx, c[1] - dy, value);
            self.hline(c[0] - dx, c[0] + dx, c[1] + dy, value);
            self.hline(c[0] - dy, c[0] + dy, c[1] - dx, value);
            self.hline(c[0] - dy, c[0] + dy, c[1] + dx, value);
            dy += 1;
            err += plus;
            plus += 2;
            let mask = if err <= 0 { 0 } else { -1 };
            err -= minus & mask;
            dx += mask;
            minus -= mask & 2;
        }
    }
}

/// OpenCV `clipLine`: clips a segment to `[0, w-1] × [0, h-1]` in integer arithmetic; false when it misses.
fn clip_line(w: i64, h: i64, p1: &mut [i64; 2], p2: &mut [i64; 2]) -> bool {
    let (right, bottom) = (w - 1, h - 1);
    if w <= 0 || h <= 0 {
        return false;
    }
    let code = |p: &[i64; 2]| {
        i64::from(p[0] < 0)
            + i64::from(p[0] > right) * 2
            + i64::from(p[1] < 0) * 4
            + i64::from(p[1] > bottom) * 8
    };
    let (mut c1, mut c2) = (code(p1), code(p2));
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 12 != 0 {
            let a = if c1 < 8 { 0 } else { bottom };
            p1[0] += (a - p1[1]) * (p2[0] - p1[0]) / (p2[1] - p1[1]);
            p1[1] = a;
            c1 = i64::from(p1[0] < 0) + i64::from(p1[0] > right) * 2;
        }
        if c2 & 12 != 0 {
            let a = if c2 < 8 { 0 } else { bottom };
            p2[0] += (a - p2[1]) * (p2[0] - p1[0]) / (p2[1] - p1[1]);
            p2[1] = a;
            c2 = i64::from(p2[0] < 0) + i64::from(p2[0] > right) * 2;
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let a = if c1 == 1 { 0 } else { right };
                p1[1] += (a - p1[0]) * (p2[1] - p1[1]) / (p2[0] - p1[0]);
                p1[0] = a;
                c1 = 0;
            }
            if c2 != 0 {
                let a = if c2 == 1 { 0 } else { right };
                p2[1] += (a - p2[0]) * (p2[1] - p1[1]) / (p2[0] - p1[0]);
                p2[0] = a;
                c2 = 0;
            }
        }
    }
    (c1 | c2) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(c: &Canvas) -> usize {
        c.data().iter().filter(|&&v| v != 0).count()
    }

    #[test]
    fn axis_aligned_rectangle_is_inclusive() {
        let mut c = Canvas::new(200, 200);
        c.fill_poly(&[vec![[140, 10], [180, 10], [180, 20], [140, 20], [140, 10]]], 1);
        assert_eq!(count(&c), 41 * 11);
        assert_eq!(c.get(140, 10), 1);
        assert_eq!(c.get(180, 20), 1);
        assert_eq!(c.get(181, 20), 0);
    }

    #[test]
    fn holes_are_cleared_by_a_second_fill() {
        let mut c = Canvas::new(50, 50);
        c.fill_poly(&[vec![[0, 0], [40, 0], [40, 40], [0, 40]]], 1);
        c.fill_poly(&[vec![[10, 10], [20, 10], [20, 20], [10, 20]]], 0);
        assert_eq!(count(&c), 41 * 41 - 11 * 11);
    }

    #[test]
    fn horizontal_thick_line_is_three_rows() {
        let mut c = Canvas::new(30, 30);
        c.polyline_thick2(&[[5, 10], [20, 10]], 1);
        for x in 5..=20 {
            assert_eq!((c.get(x, 9), c.get(x, 10), c.get(x, 11)), (1, 1, 1), "x = {x}");
        }
        assert_eq!(c.get(12, 8), 0);
        assert_eq!(c.get(12, 12), 0);
        assert_eq!(c.get(4, 10), 1, "round cap");
    }

    #[test]
    fn clipped_drawing_never_panics() {
        let mut c = Canvas::new(10, 10);
        c.fill_poly(&[vec![[-100, -50], [300, 4], [5, 900]]], 1);
        c.polyline_thick2(&[[-20, -20], [40, 40], [-5, 30]], 1);
        c.line8([-1000, 5], [1000, 6], 1);
        assert!(count(&c) > 0);
    }
}

#[cfg(test)]
mod proptests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn rectangles_fill_inclusively(x0 in 0i64..40, y0 in 0i64..40, w in 0i64..20, h in 1i64..20) {
            let (x1, y1) = ((x0 + w).min(63), (y0 + h).min(63));
            let mut c = Canvas::new(64, 64);
            c.fill_poly(&[vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]]], 1);
            let n = c.data().iter().filter(|&&v| v == 1).count() as i64;
            prop_assert_eq!(n, (x1 - x0 + 1) * (y1 - y0 + 1));
        }

        #[test]
        fn drawing_anything_stays_in_bounds(pts in proptest::collection::vec((-1000i64..1000, -1000i64..1000), 1..8)) {
            let pts: Vec<[i64; 2]> = pts.into_iter().map(|(x, y)| [x, y]).collect();
            let mut c = Canvas::new(33, 17);
            c.fill_poly(std::slice::from_ref(&pts), 1);
            c.polyline_thick2(&pts, 1);
            prop_assert_eq!(c.data().len(), 33 * 17);
        }
    }
}
