//! A discrete path (route centerline or an offset of it) with NAVSIM's `PDMPath` semantics: cumulative
//! progress, linear interpolation of (x, y, unwrapped heading) by progress, shapely `project`, and the
//! vertex-only `substring` the driving corridor is built from.

use super::geometry::P2;
use super::util::{normalize_angle, unwrap};
use crate::scene::context::Pose;

/// Mirrors `navsim/.../utils/pdm_path.py: PDMPath`.
#[derive(Debug, Clone)]
pub struct PdmPath {
    poses: Vec<Pose>,
    xy: Vec<P2>,
    heading_unwrapped: Vec<f64>,
    progress: Vec<f64>,
    seg_len: Vec<f64>,
    /// Bounding boxes of chunks of `CHUNK` segments, to skip far segments in `project`.
    chunks: Vec<super::geometry::Aabb>,
}

const CHUNK: usize = 16;

impl PdmPath {
    /// Builds the path from its discrete poses (at least one; two for a meaningful polyline).
    pub fn new(poses: Vec<Pose>) -> Self {
        let xy: Vec<P2> = poses.iter().map(|p| [p[0], p[1]]).collect();
        let headings: Vec<f64> = poses.iter().map(|p| p[2]).collect();
        let heading_unwrapped = unwrap(&headings);
        // calculate_progress: cumsum of sqrt(dx² + dy²) (numpy norm), 0 prepended.
        let mut progress = Vec::with_capacity(xy.len());
        let mut seg_len = Vec::with_capacity(xy.len().saturating_sub(1));
        let mut acc = 0.0;
        progress.push(0.0);
        for w in xy.windows(2) {
            let dx = w[1][0] - w[0][0];
            let dy = w[1][1] - w[0][1];
            let l = (dx * dx + dy * dy).sqrt();
            seg_len.push(l);
            acc += l;
            progress.push(acc);
        }
        let nseg = xy.len().saturating_sub(1);
        let chunks = (0..nseg.div_ceil(CHUNK))
            .map(|c| super::geometry::aabb(&xy[c * CHUNK..((c + 1) * CHUNK + 1).min(xy.len())]))
            .collect();
        Self { poses, xy, heading_unwrapped, progress, seg_len, chunks }
    }

    /// The discrete poses the path was built from.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// The (x, y) vertices.
    pub fn points(&self) -> &[P2] {
        &self.xy
    }

    /// Cumulative progress at each vertex.
    pub fn progress(&self) -> &[f64] {
        &self.progress
    }

    /// Path length (`progress[-1]`), also shapely's `linestring.length`.
    pub fn length(&self) -> f64 {
        self.progress.last().copied().unwrap_or(0.0)
    }

    /// shapely `LineString.project(point)`: GEOS `LengthIndexOfPoint::indexOf` (first segment with the
    /// strictly smallest distance; the projection factor clamped to the segment).
    pub fn project(&self, p: P2) -> f64 {
        if self.xy.len() < 2 {
            return 0.0;
        }
        let mut min_d = f64::INFINITY;
        let mut best = 0.0;
        let nseg = self.seg_len.len();
        for (c, bb) in self.chunks.iter().enumerate() {
            let (i0, i1) = (c * CHUNK, ((c + 1) * CHUNK).min(nseg));
            // lower bound of the distance to any segment of the chunk; skipping is exact up to the margin
            let dx = (bb[0] - p[0]).max(p[0] - bb[2]).max(0.0);
            let dy = (bb[1] - p[1]).max(p[1] - bb[3]).max(0.0);
            if (dx * dx + dy * dy).sqrt() > min_d + 1e-9 {
                continue;
            }
            for i in i0..i1 {
                // GEOS's running segment start measure: the same sequential sum as `progress`
                let start = self.progress[i];
                let (a, b) = (self.xy[i], self.xy[i + 1]);
                let d = super::geometry::point_segment_distance(p, a, b);
                if d < min_d {
                    min_d = d;
                    let len = self.seg_len[i];
                    // LineSegment::projectionFactor
                    let f = if p == a {
                        0.0
                    } else if p == b {
                        1.0
                    } else {
                        let dx = b[0] - a[0];
                        let dy = b[1] - a[1];
                        let len2 = dx * dx + dy * dy;
                        ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2
                    };
                    best = if f.is_nan() || f <= 0.0 {
                        start
                    } else if f <= 1.0 {
                        start + f * len
                    } else {
                        start + len
                    };
                }
            }
        }
        best
    }

    /// `PDMPath.interpolate`: distances clipped to [1e-5, length], scipy `interp1d` (linear) of x, y and the
    /// unwrapped heading, heading normalised with atan2, NaN replaced by 0.
    pub fn interpolate(&self, distance: f64) -> Pose {
        let n = self.progress.len();
        if n == 0 {
            return [0.0; 3];
        }
        if n == 1 {
            return [self.xy[0][0], self.xy[0][1], normalize_angle(self.heading_unwrapped[0])];
        }
        let d = distance.max(1e-5).min(self.length());
        let i = self.progress.partition_point(|&v| v < d).clamp(1, n - 1);
        let (lo, hi) = (i - 1, i);
        let dx = self.progress[hi] - self.progress[lo];
        let t = d - self.progress[lo];
        let lerp = |a: f64, b: f64| (b - a) / dx * t + a;
        let mut out = [
            lerp(self.xy[lo][0], self.xy[hi][0]),
            lerp(self.xy[lo][1], self.xy[hi][1]),
            normalize_angle(lerp(self.heading_unwrapped[lo], self.heading_unwrapped[hi])),
        ];
        for v in &mut out {
            if v.is_nan() {
                *v = 0.0;
            }
        }
        out
    }

    /// `PDMPath.substring`'s fast branch: the vertices whose progress lies in [start, end] (clipped to the
    /// path); when fewer than two vertices qualify, shapely's interpolating `substring` (the fallback).
    pub fn substring(&self, start: f64, end: f64) -> Vec<P2> {
        let len = self.length();
        let s = start.max(0.0).min(len);
        let e = end.max(0.0).min(len);
        let pts: Vec<P2> =
            self.progress.iter().zip(&self.xy).filter(|(p, _)| s <= **p && **p <= e).map(|(_, xy)| *xy).collect();
        if pts.len() > 1 {
            return pts;
        }
        // shapely.ops.substring: start point, interior vertices, end point.
        let a = self.interpolate_xy(s);
        let b = self.interpolate_xy(e);
        let mut out = vec![a];
        out.extend(pts.iter().copied().filter(|p| *p != a && *p != b));
        out.push(b);
        out
    }

    fn interpolate_xy(&self, d: f64) -> P2 {
        let n = self.progress.len();
        if n < 2 {
            return self.xy.first().copied().unwrap_or([0.0, 0.0]);
        }
        let i = self.progress.partition_point(|&v| v < d).clamp(1, n - 1);
        let (lo, hi) = (i - 1, i);
        let dx = self.progress[hi] - self.progress[lo];
        if dx <= 0.0 {
            return self.xy[lo];
        }
        let t = (d - self.progress[lo]) / dx;
        [self.xy[lo][0] + t * (self.xy[hi][0] - self.xy[lo][0]), self.xy[lo][1] + t * (self.xy[hi][1] - self.xy[lo][1])]
    }
}
