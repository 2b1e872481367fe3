//! The few OpenCV drawing calls NAVSIM's target builder uses, on a `u8` mask: `cv2.fillPoly` (integer
//! vertices) and `cv2.polylines` with thickness 2, both with OpenCV's default 8-connected lines.
//!
//! They reproduce OpenCV 4.9 (the version NAVSIM pins, `opencv-python==4.9.0.80`) pixel for pixel,
//! fixed-point arithmetic, rounding and clipping included, because the BEV targets are compared with
//! NAVSIM's: a filled polygon is its edges drawn as Bresenham lines plus rows scanned between 16.16
//! fixed-point edge walkers; a thick line is a filled quadrilateral (corners rounded to 1/65536 px,
//! edges drawn with the fixed-point line) plus a filled radius-1 circle at each joint. OpenCV 5 fills
//! differently (its rows round the other way), so the test against `cv2` pins 4.9.
//!
//! Both work in OpenCV's image space (column = first coordinate, row = second) and never touch a pixel
//! outside the mask, however far away the geometry lies.

/// OpenCV's fixed-point shift (`XY_SHIFT`): coordinates in 1/65536 px.
const SHIFT: u32 = 16;
const ONE: i64 = 1 << SHIFT;
const HALF: i64 = ONE >> 1;

/// A single-channel mask, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Mask {
    /// Width (columns).
    pub width: usize,
    /// Height (rows).
    pub height: usize,
    /// `width · height` values; non-zero = set.
    pub data: Vec<u8>,
}

impl Mask {
    /// An empty mask.
    pub fn new(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0; width * height] }
    }

    /// Whether pixel (column `x`, row `y`) is set; `false` outside.
    pub fn get(&self, x: i64, y: i64) -> bool {
        self.inside(x, y) && self.data[y as usize * self.width + x as usize] != 0
    }

    fn inside(&self, x: i64, y: i64) -> bool {
        x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height
    }

    fn set(&mut self, x: i64, y: i64) {
        if self.inside(x, y) {
            self.data[y as usize * self.width + x as usize] = 255;
        }
    }

    /// Sets columns `x0..=x1` of row `y`, clipped to the mask.
    fn span(&mut self, y: i64, x0: i64, x1: i64) {
        if y < 0 || y as usize >= self.height || x1 < 0 || x0 >= self.width as i64 {
            return;
        }
        let (a, b) = (x0.max(0) as usize, (x1.min(self.width as i64 - 1)) as usize);
        if a <= b {
            let row = y as usize * self.width;
            self.data[row + a..=row + b].fill(255);
        }
    }

    /// Sets columns `x0..=x1` of row `y` where they fall inside the mask.
    fn span_clipped(&mut self, y: i64, x0: i64, x1: i64) {
        if x0 <= x1 {
            self.span(y, x0, x1);
        }
    }

    /// OpenCV's `Line` (8-connected `LineIterator`, left to right): the segment is clipped to the mask
    /// with `clipLine`, then walked along its major axis, stepping the minor axis while the error is
    /// negative.
    fn line(&mut self, a: [i64; 2], b: [i64; 2]) {
        let (w, h) = (self.width as i64, self.height as i64);
        let (mut p1, mut p2) = (a, b);
        let outside = |p: [i64; 2]| p[0] < 0 || p[0] >= w || p[1] < 0 || p[1] >= h;
        if (outside(p1) || outside(p2)) && !clip_line(w, h, &mut p1, &mut p2) {
            return;
        }
        let (mut dx, mut dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        if dx < 0 {
            dx = -dx;
            dy = -dy;
            p1 = p2;
        }
        let sy = if dy < 0 { -1 } else { 1 };
        dy = dy.abs();
        // (major step, minor step) in (column, row).
        let (major, minor, big, small) = if dy > dx { ([0, sy], [1, 0], dy, dx) } else { ([1, 0], [0, sy], dx, dy) };
        let mut err = big - 2 * small;
        let mut p = p1;
        for _ in 0..=big {
            self.set(p[0], p[1]);
            let step_minor = err < 0;
            err += -2 * small + if step_minor { 2 * big } else { 0 };
            p[0] += major[0] + if step_minor { minor[0] } else { 0 };
            p[1] += major[1] + if step_minor { minor[1] } else { 0 };
        }
    }

    /// `cv2.fillPoly(mask, [pts], 255)` (one contour, integer vertices, 8-connected), as OpenCV 4.9 (the
    /// version NAVSIM pins) draws it. `CollectPolyEdges` draws every edge, the closing one included, with
    /// [`Mask::line`], and records it for the scan in 16.16 fixed point: an edge inside the mask from its
    /// end points shifted by half a pixel; an edge that leaves the mask from its end points clipped to the
    /// mask (`clipLine`, unshifted), its slope taken from the clipped part and its x extrapolated back to
    /// its unclipped first row. `FillEdgeCollection` then fills each row `y` between pairs of the edges
    /// with `y0 <= y < y1`, sorted by x (the first row's x plus `y - y0` truncated steps), from the left
    /// x to the right x, both rounded down.
    pub fn fill_poly(&mut self, pts: &[[i64; 2]]) {
        struct Edge {
            y0: i64,
            y1: i64,
            x: i64,
            dx: i64,
        }
        let Some(&last) = pts.last() else { return };
        let (w, h) = (self.width as i64, self.height as i64);
        let outside = |p: [i64; 2]| p[0] < 0 || p[0] >= w || p[1] < 0 || p[1] >= h;
        let mut edges = Vec::with_capacity(pts.len());
        let mut p0 = last;
        for &p1 in pts {
            self.line(p0, p1);
            let (mut c0, mut c1) = ([p0[0] << SHIFT, p0[1]], [p1[0] << SHIFT, p1[1]]);
            if outside(p0) || outside(p1) {
                let (mut t0, mut t1) = (p0, p1);
                // OpenCV ignores whether anything is left: a segment wholly outside keeps its end points.
                clip_line(w, h, &mut t0, &mut t1);
                if t0[1] != t1[1] {
                    (c0, c1) = ([t0[0] << SHIFT, t0[1]], [t1[0] << SHIFT, t1[1]]);
                }
            } else {
                c0[0] += HALF;
                c1[0] += HALF;
            }
            if p0[1] != p1[1] {
                let dx = (c1[0] - c0[0]) / (c1[1] - c0[1]);
                let (y0, y1, x) = if p0[1] < p1[1] {
                    (p0[1], p1[1], c0[0] + (p0[1] - c0[1]) * dx)
                } else {
                    (p1[1], p0[1], c1[0] + (p1[1] - c1[1]) * dx)
                };
                edges.push(Edge { y0, y1, x, dx });
            }
            p0 = p1;
        }
        if edges.len() < 2 {
            return;
        }
        let y_min = edges.iter().map(|e| e.y0).min().unwrap_or(0);
        let y_max = edges.iter().map(|e| e.y1).max().unwrap_or(0);
        let x_at_end = |e: &Edge| e.x + (e.y1 - e.y0) * e.dx;
        let x_min = edges.iter().map(|e| e.x.min(x_at_end(e))).min().unwrap_or(0);
        let x_max = edges.iter().map(|e| e.x.max(x_at_end(e))).max().unwrap_or(0);
        if y_max < 0 || y_min >= h || x_max < 0 || x_min >= w << SHIFT {
            return;
        }
        let mut xs: Vec<i64> = Vec::new();
        for y in y_min.max(0)..y_max.min(h) {
            xs.clear();
            xs.extend(edges.iter().filter(|e| e.y0 <= y && y < e.y1).map(|e| e.x + (y - e.y0) * e.dx));
            xs.sort_unstable();
            for pair in xs.chunks_exact(2) {
                let (x1, x2) = (pair[0] >> SHIFT, pair[1] >> SHIFT);
                if x1 < w && x2 >= 0 {
                    self.span_clipped(y, x1.max(0), x2.min(w - 1));
                }
            }
        }
    }

    /// `cv2.polylines(mask, [pts], isClosed=False, 255, thickness=2)`: OpenCV's `PolyLine` calls
    /// `ThickLine` per segment, a quadrilateral one pixel to each side filled by [`Mask::fill_convex_fixed`],
    /// and a filled radius-1 circle at the first segment's start and at every segment's end.
    pub fn polyline2(&mut self, pts: &[[i64; 2]]) {
        for (i, seg) in pts.windows(2).enumerate() {
            let (p0, p1) = ([seg[0][0] << SHIFT, seg[0][1] << SHIFT], [seg[1][0] << SHIFT, seg[1][1] << SHIFT]);
            let dx = (p0[0] - p1[0]) as f64 / ONE as f64;
            let dy = (p1[1] - p0[1]) as f64 / ONE as f64;
            let r2 = dx * dx + dy * dy;
            if r2.abs() > f64::EPSILON {
                // Half the thickness (2 px) in fixed point over the length.
                let r = ONE as f64 / r2.sqrt();
                let d = [(dy * r).round_ties_even() as i64, (dx * r).round_ties_even() as i64];
                self.fill_convex_fixed(&[
                    [p0[0] + d[0], p0[1] + d[1]],
                    [p0[0] - d[0], p0[1] - d[1]],
                    [p1[0] - d[0], p1[1] - d[1]],
                    [p1[0] + d[0], p1[1] + d[1]],
                ]);
            }
            let caps: &[[i64; 2]] = if i == 0 { &[p0, p1] } else { &[p1] };
            for c in caps {
                self.circle_filled([(c[0] + HALF) >> SHIFT, (c[1] + HALF) >> SHIFT], 1);
            }
        }
    }

    /// OpenCV's `FillConvexPoly` for 16.16 vertices and 8-connected lines: the edges drawn with
    /// [`Mask::line_fixed`], then two edge walkers (one forward, one backward from the topmost vertex)
    /// whose x starts at a vertex's x and steps by a rounded per-row slope, each row filled between the
    /// two x's rounded to the nearest pixel.
    fn fill_convex_fixed(&mut self, v: &[[i64; 2]]) {
        #[derive(Clone, Copy)]
        struct Walker {
            idx: usize,
            di: usize,
            x: i64,
            dx: i64,
            ye: i64,
        }
        let n = v.len();
        if n == 0 {
            return;
        }
        let (w, h) = (self.width as i64, self.height as i64);
        let mut imin = 0;
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (v[0][0], v[0][0], v[0][1], v[0][1]);
        let mut p0 = v[n - 1];
        for (i, &p) in v.iter().enumerate() {
            if p[1] < ymin {
                ymin = p[1];
                imin = i;
            }
            ymax = ymax.max(p[1]);
            xmax = xmax.max(p[0]);
            xmin = xmin.min(p[0]);
            self.line_fixed(p0, p);
            p0 = p;
        }
        let round = |t: i64| (t + HALF) >> SHIFT;
        let (xmin, xmax, ymin, ymax) = (round(xmin), round(xmax), round(ymin), round(ymax));
        if n < 3 || xmax < 0 || ymax < 0 || xmin >= w || ymin >= h {
            return;
        }
        let ymax = ymax.min(h - 1);
        let mut edge = [
            Walker { idx: imin, di: 1, x: -ONE, dx: 0, ye: ymin },
            Walker { idx: imin, di: n - 1, x: -ONE, dx: 0, ye: ymin },
        ];
        let mut edges = n as i64;
        let mut y = ymin;
        loop {
            for e in &mut edge {
                if y >= e.ye {
                    let mut idx0 = e.idx;
                    let mut idx = (idx0 + e.di) % n;
                    loop {
                        let more = edges > 0;
                        edges -= 1;
                        if !more {
                            break;
                        }
                        let ty = round(v[idx][1]);
                        if ty > y {
                            let (xs, xe) = (v[idx0][0], v[idx][0]);
                            e.ye = ty;
                            e.dx = ((xe - xs) * 2 + (ty - y)) / (2 * (ty - y));
                            e.x = xs;
                            e.idx = idx;
                            break;
                        }
                        idx0 = idx;
                        idx = (idx + e.di) % n;
                    }
                }
            }
            if edges < 0 {
                break;
            }
            if y >= 0 {
                let (l, r) = if edge[0].x > edge[1].x { (1, 0) } else { (0, 1) };
                let (x1, x2) = (round(edge[l].x), round(edge[r].x));
                if x2 >= 0 && x1 < w {
                    self.span_clipped(y, x1.max(0), x2.min(w - 1));
                }
            }
            edge[0].x += edge[0].dx;
            edge[1].x += edge[1].dx;
            y += 1;
            if y > ymax {
                break;
            }
        }
    }

    /// OpenCV's `Line2`: a line between 16.16 points, clipped to the mask's fixed-point extent, walked
    /// one pixel per step along the major axis with a truncated fixed-point slope; the end point is set
    /// first, rounded.
    fn line_fixed(&mut self, a: [i64; 2], b: [i64; 2]) {
        let (mut p1, mut p2) = (a, b);
        if !clip_line((self.width as i64) << SHIFT, (self.height as i64) << SHIFT, &mut p1, &mut p2) {
            return;
        }
        let (dx, dy) = (p2[0] - p1[0], p2[1] - p1[1]);
        let (ax, ay) = (dx.abs(), dy.abs());
        let x_major = ax > ay;
        if (x_major && dx < 0) || (!x_major && dy < 0) {
            std::mem::swap(&mut p1, &mut p2);
        }
        // The minor axis's signed extent, in the walking direction.
        let (step, count) = if x_major {
            let d = if dx < 0 { -dy } else { dy };
            ((d << SHIFT) / (ax | 1), (p2[0] - p1[0]) >> SHIFT)
        } else {
            let d = if dy < 0 { -dx } else { dx };
            ((d << SHIFT) / (ay | 1), (p2[1] - p1[1]) >> SHIFT)
        };
        self.set((p2[0] + HALF) >> SHIFT, (p2[1] + HALF) >> SHIFT);
        let (mut x, mut y) = (p1[0] + HALF, p1[1] + HALF);
        if x_major {
            x >>= SHIFT;
            for _ in 0..=count {
                self.set(x, y >> SHIFT);
                x += 1;
                y += step;
            }
        } else {
            y >>= SHIFT;
            for _ in 0..=count {
                self.set(x >> SHIFT, y);
                x += step;
                y += 1;
            }
        }
    }

    /// OpenCV's filled `Circle` (midpoint algorithm, integer centre and radius), clipped.
    fn circle_filled(&mut self, c: [i64; 2], radius: i64) {
        let (mut err, mut dx, mut dy, mut plus, mut minus) = (0i64, radius, 0i64, 1i64, 2 * radius - 1);
        while dx >= dy {
            for (row, x0, x1) in [
                (c[1] - dy, c[0] - dx, c[0] + dx),
                (c[1] + dy, c[0] - dx, c[0] + dx),
                (c[1] - dx, c[0] - dy, c[0] + dy),
                (c[1] + dx, c[0] - dy, c[0] + dy),
            ] {
                self.span_clipped(row, x0, x1);
            }
            dy += 1;
            err += plus;
            plus += 2;
            if err > 0 {
                err -= minus;
                dx -= 1;
                minus -= 2;
            }
        }
    }
}

/// OpenCV's `clipLine` on a `w × h` extent (pixels, or 16.16 units for the fixed-point line): each
/// end outside is moved onto the border along the segment, first in y then in x, the intersection
/// computed in f64 and truncated. Returns whether anything of the segment is left.
fn clip_line(w: i64, h: i64, p1: &mut [i64; 2], p2: &mut [i64; 2]) -> bool {
    if w <= 0 || h <= 0 {
        return false;
    }
    let (right, bottom) = (w - 1, h - 1);
    let code = |p: &[i64; 2]| {
        i32::from(p[0] < 0) + i32::from(p[0] > right) * 2 + i32::from(p[1] < 0) * 4 + i32::from(p[1] > bottom) * 8
    };
    let (mut c1, mut c2) = (code(p1), code(p2));
    let x_code = |x: i64| i32::from(x < 0) + i32::from(x > right) * 2;
    if (c1 & c2) == 0 && (c1 | c2) != 0 {
        if c1 & 12 != 0 {
            let a = if c1 < 8 { 0 } else { bottom };
            p1[0] += ((a - p1[1]) as f64 * (p2[0] - p1[0]) as f64 / (p2[1] - p1[1]) as f64) as i64;
            p1[1] = a;
            c1 = x_code(p1[0]);
        }
        if c2 & 12 != 0 {
            let a = if c2 < 8 { 0 } else { bottom };
            p2[0] += ((a - p2[1]) as f64 * (p2[0] - p1[0]) as f64 / (p2[1] - p1[1]) as f64) as i64;
            p2[1] = a;
            c2 = x_code(p2[0]);
        }
        if (c1 & c2) == 0 && (c1 | c2) != 0 {
            if c1 != 0 {
                let a = if c1 == 1 { 0 } else { right };
                p1[1] += ((a - p1[0]) as f64 * (p2[1] - p1[1]) as f64 / (p2[0] - p1[0]) as f64) as i64;
                p1[0] = a;
                c1 = 0;
            }
            if c2 != 0 {
                let a = if c2 == 1 { 0 } else { right };
                p2[1] += ((a - p2[0]) as f64 * (p2[1] - p1[1]) as f64 / (p2[0] - p1[0]) as f64) as i64;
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

    fn count(m: &Mask) -> usize {
        m.data.iter().filter(|&&v| v != 0).count()
    }

    #[test]
    fn fill_poly_includes_the_boundary_like_opencv() {
        // cv2.fillPoly of the square (1,1)-(3,3) sets the 3×3 pixels 1..=3.
        let mut m = Mask::new(6, 6);
        m.fill_poly(&[[1, 1], [3, 1], [3, 3], [1, 3]]);
        assert_eq!(count(&m), 9);
        assert!(m.get(1, 1) && m.get(3, 3) && !m.get(4, 3) && !m.get(0, 0));
        // A triangle: its hypotenuse pixels are included, the far corner is not.
        let mut t = Mask::new(8, 8);
        t.fill_poly(&[[0, 0], [6, 0], [0, 6]]);
        assert!(t.get(0, 6) && t.get(3, 3) && t.get(6, 0) && !t.get(4, 4));
    }

    #[test]
    fn far_away_and_partly_outside_geometry_is_clipped() {
        let mut m = Mask::new(10, 10);
        m.fill_poly(&[
            [-1_000_000, -1_000_000],
            [1_000_000, -1_000_000],
            [1_000_000, 1_000_000],
            [-1_000_000, 1_000_000],
        ]);
        assert_eq!(count(&m), 100);
        let mut n = Mask::new(10, 10);
        n.fill_poly(&[[5_000, 5_000], [6_000, 5_000], [6_000, 6_000]]);
        assert_eq!(count(&n), 0);
        let mut l = Mask::new(10, 10);
        l.polyline2(&[[-100, 5], [100, 5]]);
        assert_eq!(count(&l), 30, "rows 4, 5 and 6 across");
    }

    #[test]
    fn thick_polyline_covers_one_pixel_each_side() {
        let mut m = Mask::new(12, 12);
        m.polyline2(&[[2, 6], [9, 6]]);
        assert!(m.get(2, 5) && m.get(5, 7) && m.get(1, 6) && m.get(10, 6));
        assert!(!m.get(5, 8) && !m.get(5, 4) && !m.get(11, 6));
    }
}
