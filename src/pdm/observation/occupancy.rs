//! The drivable-area map the scorer tests ego points against (`pdm_occupancy_map.py: PDMDrivableMap`),
//! with bounding boxes as a cheap prefilter and a uniform grid over polygons for large maps.

use crate::pdm::geometry::{Aabb, P2, aabb, aabb_contains};
use crate::scene::context::{MapLayer, MapPolygon};

/// One polygon of the drivable map.
#[derive(Debug, Clone)]
pub struct DrivablePolygon {
    /// Map object id.
    pub token: String,
    /// Layer.
    pub layer: MapLayer,
    /// Exterior (open ring).
    pub ring: Vec<P2>,
    /// Bounding box.
    pub aabb: Aabb,
    /// Horizontal bands of edge indices, for rings with many vertices.
    bands: Option<Bands>,
}

/// Edges bucketed by the horizontal band their y-range overlaps: a point query only needs the edges of its
/// band (an edge the crossing test counts, or one the point lies on, spans the point's y).
#[derive(Debug, Clone)]
struct Bands {
    y0: f64,
    inv_h: f64,
    buckets: Vec<Vec<u32>>,
}

impl Bands {
    fn build(ring: &[P2], bb: &Aabb) -> Option<Self> {
        let n = ring.len();
        let nb = (n / 2).clamp(1, 1024);
        let h = (bb[3] - bb[1]) / nb as f64;
        if h.is_nan() || h <= 0.0 || !h.is_finite() {
            return None;
        }
        let inv_h = 1.0 / h;
        let mut buckets = vec![Vec::new(); nb];
        for i in 0..n {
            let (a, b) = (ring[i], ring[(i + 1) % n]);
            let lo = (((a[1].min(b[1]) - bb[1]) * inv_h).floor().max(0.0) as usize).min(nb - 1);
            let hi = (((a[1].max(b[1]) - bb[1]) * inv_h).floor().max(0.0) as usize).min(nb - 1);
            for bucket in &mut buckets[lo..=hi] {
                bucket.push(i as u32);
            }
        }
        Some(Self { y0: bb[1], inv_h, buckets })
    }
}

/// shapely `contains` (strict) testing only the given edges (all edges spanning `p.y` must be among them).
fn contains_edges(ring: &[P2], p: P2, edges: impl Iterator<Item = usize>) -> bool {
    let n = ring.len();
    let mut inside = false;
    for i in edges {
        let (a, b) = (ring[i], ring[(i + 1) % n]);
        // on the boundary: outside
        let cr = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        if cr == 0.0
            && p[0] >= a[0].min(b[0])
            && p[0] <= a[0].max(b[0])
            && p[1] >= a[1].min(b[1])
            && p[1] <= a[1].max(b[1])
        {
            return false;
        }
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = (a[0] - b[0]) * (p[1] - b[1]) / (a[1] - b[1]) + b[0];
            if p[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// Polygons with layer and id, plus a grid index.
#[derive(Debug, Clone, Default)]
pub struct DrivableMap {
    /// The polygons, in map order.
    pub polygons: Vec<DrivablePolygon>,
    grid: Option<Grid>,
}

#[derive(Debug, Clone)]
struct Grid {
    origin: P2,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
}

impl DrivableMap {
    /// Builds the map from scene polygons.
    pub fn new(polys: &[MapPolygon]) -> Self {
        let polygons: Vec<DrivablePolygon> = polys
            .iter()
            .map(|p| {
                let bb = aabb(&p.exterior);
                let bands = if p.exterior.len() > 16 { Bands::build(&p.exterior, &bb) } else { None };
                DrivablePolygon { token: p.token.clone(), layer: p.layer, ring: p.exterior.clone(), aabb: bb, bands }
            })
            .collect();
        let grid = if polygons.len() > 32 { Grid::build(&polygons) } else { None };
        Self { polygons, grid }
    }

    /// Indices of polygons whose box holds `p` (candidates for containment), in map order.
    pub fn candidates(&self, p: P2, out: &mut Vec<u32>) {
        out.clear();
        if let Some(g) = &self.grid {
            let cx = ((p[0] - g.origin[0]) / g.cell).floor();
            let cy = ((p[1] - g.origin[1]) / g.cell).floor();
            if cx >= 0.0 && cy >= 0.0 && (cx as usize) < g.nx && (cy as usize) < g.ny {
                for &i in &g.cells[cy as usize * g.nx + cx as usize] {
                    if aabb_contains(&self.polygons[i as usize].aabb, p) {
                        out.push(i);
                    }
                }
            }
            return;
        }
        for (i, poly) in self.polygons.iter().enumerate() {
            if aabb_contains(&poly.aabb, p) {
                out.push(i as u32);
            }
        }
    }

    /// shapely `contains` of polygon `i` and `p` (strict).
    pub fn contains(&self, i: usize, p: P2) -> bool {
        let poly = &self.polygons[i];
        if poly.ring.len() < 3 {
            return false;
        }
        match &poly.bands {
            Some(b) => {
                let k = ((p[1] - b.y0) * b.inv_h).floor();
                if k.is_nan() || k < 0.0 {
                    return false;
                }
                let k = (k as usize).min(b.buckets.len() - 1);
                contains_edges(&poly.ring, p, b.buckets[k].iter().map(|&e| e as usize))
            }
            None => contains_edges(&poly.ring, p, 0..poly.ring.len()),
        }
    }

    /// `is_in_layer(point, layer)`: `p` strictly within some polygon of `layer`.
    pub fn is_in_layer(&self, p: P2, layer: MapLayer) -> bool {
        let mut c = Vec::new();
        self.candidates(p, &mut c);
        c.iter().any(|&i| self.polygons[i as usize].layer == layer && self.contains(i as usize, p))
    }
}

impl Grid {
    fn build(polys: &[DrivablePolygon]) -> Option<Self> {
        let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for p in polys {
            b[0] = b[0].min(p.aabb[0]);
            b[1] = b[1].min(p.aabb[1]);
            b[2] = b[2].max(p.aabb[2]);
            b[3] = b[3].max(p.aabb[3]);
        }
        if !b.iter().all(|v| v.is_finite()) {
            return None;
        }
        let (w, h) = ((b[2] - b[0]).max(1e-6), (b[3] - b[1]).max(1e-6));
        let cell = (w.max(h) / 64.0).max(1.0);
        let nx = ((w / cell).floor() as usize + 1).min(256);
        let ny = ((h / cell).floor() as usize + 1).min(256);
        let cell = cell.max(w / nx as f64).max(h / ny as f64) * (1.0 + 1e-9);
        let mut cells = vec![Vec::new(); nx * ny];
        for (i, p) in polys.iter().enumerate() {
            let x0 = (((p.aabb[0] - b[0]) / cell).floor() as usize).min(nx - 1);
            let x1 = (((p.aabb[2] - b[0]) / cell).floor() as usize).min(nx - 1);
            let y0 = (((p.aabb[1] - b[1]) / cell).floor() as usize).min(ny - 1);
            let y1 = (((p.aabb[3] - b[1]) / cell).floor() as usize).min(ny - 1);
            for y in y0..=y1 {
                for x in x0..=x1 {
                    cells[y * nx + x].push(i as u32);
                }
            }
        }
        Some(Self { origin: [b[0], b[1]], cell, nx, ny, cells })
    }
}
