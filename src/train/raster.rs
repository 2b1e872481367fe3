//! The few OpenCV drawing calls NAVSIM's target builder uses, on a `u8` mask: `fillPoly` (integer
//! vertices, boundary included) and `polylines` with thickness 2.
//!
//! Both work in OpenCV's image space (column = first coordinate, row = second) and never touch a pixel
//! outside the mask, however far away the geometry lies.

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

    /// A one-pixel line (Bresenham, both ends included), clipped to the mask; far-off segments cost
    /// only the rows and columns they cross inside it.
    fn line(&mut self, a: [i64; 2], b: [i64; 2]) {
        let Some((a, b)) = clip_segment(a, b, self.width as i64, self.height as i64) else { return };
        let (dx, dy) = ((b[0] - a[0]).abs(), -(b[1] - a[1]).abs());
        let (sx, sy) = (if a[0] < b[0] { 1 } else { -1 }, if a[1] < b[1] { 1 } else { -1 });
        let (mut x, mut y, mut err) = (a[0], a[1], dx + dy);
        loop {
            self.set(x, y);
            if x == b[0] && y == b[1] {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// `cv2.fillPoly(mask, [pts], 255)`: every pixel inside the polygon (even-odd rule on pixel centres,
    /// which are the integer points here) and every pixel its edges pass through.
    pub fn fill_poly(&mut self, pts: &[[i64; 2]]) {
        if pts.len() < 2 {
            if let Some(p) = pts.first() {
                self.set(p[0], p[1]);
            }
            return;
        }
        let ymin = pts.iter().map(|p| p[1]).min().unwrap_or(0).max(0);
        let ymax = pts.iter().map(|p| p[1]).max().unwrap_or(-1).min(self.height as i64 - 1);
        let mut xs: Vec<f64> = Vec::new();
        for y in ymin..=ymax {
            xs.clear();
            let yc = y as f64;
            for i in 0..pts.len() {
                let (p, q) = (pts[i], pts[(i + 1) % pts.len()]);
                let (y0, y1) = (p[1] as f64, q[1] as f64);
                // Half-open in y so that a vertex shared by two edges counts once.
                if (y0 <= yc && yc < y1) || (y1 <= yc && yc < y0) {
                    xs.push(p[0] as f64 + (yc - y0) * (q[0] - p[0]) as f64 / (y1 - y0));
                }
            }
            xs.sort_by(f64::total_cmp);
            for pair in xs.chunks_exact(2) {
                self.span(y, pair[0].ceil() as i64, pair[1].floor() as i64);
            }
        }
        for i in 0..pts.len() {
            self.line(pts[i], pts[(i + 1) % pts.len()]);
        }
    }

    /// `cv2.polylines(mask, [pts], isClosed=False, 255, thickness=2)`: every pixel within one pixel of
    /// the segments (a round-capped stroke of width 2).
    pub fn polyline2(&mut self, pts: &[[i64; 2]]) {
        let r = 1.0f64;
        for w in pts.windows(2) {
            let (a, b) = ([w[0][0] as f64, w[0][1] as f64], [w[1][0] as f64, w[1][1] as f64]);
            let x0 = (a[0].min(b[0]) - r).floor().max(0.0);
            let x1 = (a[0].max(b[0]) + r).ceil().min(self.width as f64 - 1.0);
            let y0 = (a[1].min(b[1]) - r).floor().max(0.0);
            let y1 = (a[1].max(b[1]) + r).ceil().min(self.height as f64 - 1.0);
            if x0 > x1 || y0 > y1 {
                continue;
            }
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len2 = dx * dx + dy * dy;
            for y in y0 as i64..=y1 as i64 {
                for x in x0 as i64..=x1 as i64 {
                    let (px, py) = (x as f64 - a[0], y as f64 - a[1]);
                    let t = if len2 > 0.0 { ((px * dx + py * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
                    let (ex, ey) = (px - t * dx, py - t * dy);
                    if ex * ex + ey * ey <= r * r + 1e-9 {
                        self.set(x, y);
                    }
                }
            }
        }
    }
}

/// Liang–Barsky clipping of an integer segment to `[0, w) × [0, h)`, rounded back to pixels.
fn clip_segment(a: [i64; 2], b: [i64; 2], w: i64, h: i64) -> Option<([i64; 2], [i64; 2])> {
    let (x0, y0) = (a[0] as f64, a[1] as f64);
    let (dx, dy) = ((b[0] - a[0]) as f64, (b[1] - a[1]) as f64);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [(-dx, x0), (dx, (w - 1) as f64 - x0), (-dy, y0), (dy, (h - 1) as f64 - y0)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 {
        return None;
    }
    let at = |t: f64| [(x0 + t * dx).round() as i64, (y0 + t * dy).round() as i64];
    Some((at(t0), at(t1)))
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
