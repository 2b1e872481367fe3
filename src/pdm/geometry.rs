//! Planar geometry with shapely/GEOS semantics where the scorer depends on them: `contains` is strict (a
//! point on an edge is outside), `intersects` counts touching, distances are GEOS point–segment distances.
//! Polygons are open rings (`[[x, y], ...]`, first point not repeated).

/// A 2-D point.
pub type P2 = [f64; 2];

/// Axis-aligned bounding box `[min_x, min_y, max_x, max_y]`.
pub type Aabb = [f64; 4];

/// Bounding box of a point set (empty sets give an inverted box that overlaps nothing).
pub fn aabb(points: &[P2]) -> Aabb {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for p in points {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

/// Whether two boxes overlap (touching counts).
#[inline]
pub fn aabb_overlap(a: &Aabb, b: &Aabb) -> bool {
    a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3]
}

/// Whether a point lies in a box (boundary included).
#[inline]
pub fn aabb_contains(a: &Aabb, p: P2) -> bool {
    p[0] >= a[0] && p[0] <= a[2] && p[1] >= a[1] && p[1] <= a[3]
}

#[inline]
fn cross(o: P2, a: P2, b: P2) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

#[inline]
fn on_segment(p: P2, a: P2, b: P2) -> bool {
    cross(a, b, p) == 0.0
        && p[0] >= a[0].min(b[0])
        && p[0] <= a[0].max(b[0])
        && p[1] >= a[1].min(b[1])
        && p[1] <= a[1].max(b[1])
}

/// Whether `p` lies on the boundary of the ring.
pub fn on_boundary(ring: &[P2], p: P2) -> bool {
    let n = ring.len();
    (0..n).any(|i| on_segment(p, ring[i], ring[(i + 1) % n]))
}

/// Even-odd crossing test (boundary points give an arbitrary answer; callers check the boundary first).
fn crossing_inside(ring: &[P2], p: P2) -> bool {
    let n = ring.len();
    let mut inside = false;
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (a, b) = (ring[i], ring[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0];
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

/// shapely `polygon.contains(point)`: strictly inside (a point on an edge is outside).
pub fn contains_strict(ring: &[P2], p: P2) -> bool {
    ring.len() >= 3 && !on_boundary(ring, p) && crossing_inside(ring, p)
}

/// shapely `polygon.intersects(point)`: inside or on the boundary.
pub fn covers_point(ring: &[P2], p: P2) -> bool {
    ring.len() >= 3 && (on_boundary(ring, p) || crossing_inside(ring, p))
}

/// Whether closed segments `a–b` and `c–d` share a point.
pub fn segments_intersect(a: P2, b: P2, c: P2, d: P2) -> bool {
    let d1 = cross(c, d, a);
    let d2 = cross(c, d, b);
    let d3 = cross(a, b, c);
    let d4 = cross(a, b, d);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0)) {
        return true;
    }
    (d1 == 0.0 && on_segment(a, c, d))
        || (d2 == 0.0 && on_segment(b, c, d))
        || (d3 == 0.0 && on_segment(c, a, b))
        || (d4 == 0.0 && on_segment(d, a, b))
}

/// shapely `intersects` of two polygons (touching counts).
pub fn polygons_intersect(a: &[P2], b: &[P2]) -> bool {
    if a.len() < 3 || b.len() < 3 {
        return false;
    }
    let (na, nb) = (a.len(), b.len());
    for i in 0..na {
        let (p, q) = (a[i], a[(i + 1) % na]);
        for j in 0..nb {
            if segments_intersect(p, q, b[j], b[(j + 1) % nb]) {
                return true;
            }
        }
    }
    covers_point(b, a[0]) || covers_point(a, b[0])
}

/// shapely `LineString([p, q]).intersects(polygon)`.
pub fn segment_intersects_polygon(p: P2, q: P2, poly: &[P2]) -> bool {
    let n = poly.len();
    if n < 3 {
        return false;
    }
    (0..n).any(|j| segments_intersect(p, q, poly[j], poly[(j + 1) % n])) || covers_point(poly, p)
}

/// GEOS `Distance::pointToSegment`.
pub fn point_segment_distance(p: P2, a: P2, b: P2) -> f64 {
    // Coordinate::distance is sqrt(dx² + dy²)
    let dist = |q: P2| ((p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1])).sqrt();
    if a == b {
        return dist(a);
    }
    let len2 = (b[0] - a[0]) * (b[0] - a[0]) + (b[1] - a[1]) * (b[1] - a[1]);
    let r = ((p[0] - a[0]) * (b[0] - a[0]) + (p[1] - a[1]) * (b[1] - a[1])) / len2;
    if r <= 0.0 {
        return dist(a);
    }
    if r >= 1.0 {
        return dist(b);
    }
    let s = ((a[1] - p[1]) * (b[0] - a[0]) - (a[0] - p[0]) * (b[1] - a[1])) / len2;
    s.abs() * len2.sqrt()
}

/// Distance from a point to a polygon (0 inside or on it), as shapely's `distance`.
pub fn point_polygon_distance(p: P2, poly: &[P2]) -> f64 {
    if covers_point(poly, p) {
        return 0.0;
    }
    ring_point_distance(poly, p)
}

fn ring_point_distance(ring: &[P2], p: P2) -> f64 {
    let n = ring.len();
    let mut d = f64::INFINITY;
    for i in 0..n {
        d = d.min(point_segment_distance(p, ring[i], ring[(i + 1) % n]));
    }
    d
}

/// shapely `polygon.distance(polygon)` (0 when they intersect).
pub fn polygon_distance(a: &[P2], b: &[P2]) -> f64 {
    if polygons_intersect(a, b) {
        return 0.0;
    }
    let mut d = f64::INFINITY;
    for &p in a {
        d = d.min(ring_point_distance(b, p));
    }
    for &p in b {
        d = d.min(ring_point_distance(a, p));
    }
    d
}

/// Signed area (positive counter-clockwise) of an open ring.
pub fn signed_area(ring: &[P2]) -> f64 {
    let n = ring.len();
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (ring[i], ring[(i + 1) % n]);
        s += a[0] * b[1] - b[0] * a[1];
    }
    0.5 * s
}

/// Area of the overlap of a convex polygon `clip` with polygon `subject` (Sutherland–Hodgman; exact when
/// `clip` is convex). Used for the route-loop test, which only asks whether it exceeds 1 m².
pub fn convex_clip_area(subject: &[P2], clip: &[P2]) -> f64 {
    let mut out: Vec<P2> = subject.to_vec();
    let n = clip.len();
    if n < 3 {
        return 0.0;
    }
    let orient = if signed_area(clip) >= 0.0 { 1.0 } else { -1.0 };
    for i in 0..n {
        let (a, b) = (clip[i], clip[(i + 1) % n]);
        let input = std::mem::take(&mut out);
        if input.is_empty() {
            break;
        }
        let inside = |p: P2| orient * cross(a, b, p) >= 0.0;
        let m = input.len();
        for j in 0..m {
            let (p, q) = (input[j], input[(j + 1) % m]);
            let (ip, iq) = (inside(p), inside(q));
            if ip {
                out.push(p);
            }
            if ip != iq {
                let (d1, d2) = (cross(a, b, p), cross(a, b, q));
                let t = d1 / (d1 - d2);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    signed_area(&out).abs()
}

/// Ear-clipping triangulation of a simple polygon (open ring, either orientation).
pub fn triangulate(ring: &[P2]) -> Vec<[P2; 3]> {
    let mut idx: Vec<usize> = (0..ring.len()).collect();
    let mut out = Vec::new();
    if ring.len() < 3 {
        return out;
    }
    let orient = if signed_area(ring) >= 0.0 { 1.0 } else { -1.0 };
    let mut guard = 0usize;
    while idx.len() > 3 && guard < ring.len() * ring.len() + 10 {
        guard += 1;
        let n = idx.len();
        let mut clipped = false;
        for k in 0..n {
            let (ia, ib, ic) = (idx[(k + n - 1) % n], idx[k], idx[(k + 1) % n]);
            let (a, b, c) = (ring[ia], ring[ib], ring[ic]);
            if orient * cross(a, b, c) <= 0.0 {
                continue; // reflex or degenerate
            }
            let inside = idx.iter().any(|&j| {
                if j == ia || j == ib || j == ic {
                    return false;
                }
                let p = ring[j];
                orient * cross(a, b, p) >= 0.0 && orient * cross(b, c, p) >= 0.0 && orient * cross(c, a, p) >= 0.0
            });
            if inside {
                continue;
            }
            out.push([a, b, c]);
            idx.remove(k);
            clipped = true;
            break;
        }
        if !clipped {
            break;
        }
    }
    if idx.len() == 3 {
        out.push([ring[idx[0]], ring[idx[1]], ring[idx[2]]]);
    }
    out
}

/// Area of the intersection of two simple polygons: `b` is triangulated and each (convex) triangle clips
/// `a`; shapely's `a.intersection(b).area` for the route-loop test.
pub fn intersection_area(a: &[P2], b: &[P2]) -> f64 {
    triangulate(b).iter().map(|t| convex_clip_area(a, t)).sum()
}
