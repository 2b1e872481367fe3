//! Street furniture: lamp posts near the kerb, hedges and barriers at the back of the walkway.
//!
//! Roads in logged data are lined with things that stand above the ground, and those are what a LiDAR raster
//! of points above 0.2 m shows of the road's shape (the road surface itself falls in the ground channel,
//! which NAVSIM's default drops). Without them a curve is visible only in the cameras. Furniture is seen by
//! the sensors only: it is not an agent, so it is neither scored nor drawn into the BEV targets (NAVSIM
//! annotates no lamp posts either).

use super::Rng;
use super::world::{Solid, WALKWAY_WIDTH};
use crate::pdm::geometry::covers_point;
use crate::scene::context::{MapLayer, Pose};

/// Post section (m): a lamp post or a sign pole.
const POST: f64 = 0.35;
/// How far the posts stand outside the drivable edge (m).
const POST_SETBACK: f64 = 0.6;
/// Length of one hedge or barrier box (m). 3 m follows a 40 m curve within 3 cm, and stays at the length
/// up to which the renderer does not draw a vehicle's window band.
const SEGMENT: f64 = 3.0;
const POST_GREY: [u8; 3] = [105, 105, 112];

/// Furniture along one side of a road. `at(s, d)` is the road's pose at arc length `s`, offset `d` to the
/// left; `edge` is the drivable edge's offset and `side` the outward sign (+1 left, −1 right); `walkway`
/// says whether a walkway lies beyond the edge. `keep(s, len)` says whether a piece from `s` to `s + len`
/// may stand there (not across a junction). Each side draws its own style: posts on three sides in four,
/// a hedge or a barrier on one in three.
#[allow(clippy::too_many_arguments)]
pub(super) fn along_side(
    at: &dyn Fn(f64, f64) -> Pose,
    sa: f64,
    sb: f64,
    edge: f64,
    side: f64,
    walkway: bool,
    rng: &mut Rng,
    keep: &dyn Fn(f64, f64) -> bool,
) -> Vec<Solid> {
    let mut out = Vec::new();
    if rng.uniform() < 0.75 {
        let spacing = 12.0 + 18.0 * rng.uniform();
        let height = 5.0 + 3.0 * rng.uniform();
        let mut s = sa + spacing * rng.uniform();
        while s < sb {
            if keep(s - POST / 2.0, POST) {
                let p = at(s, edge + side * POST_SETBACK);
                out.push(Solid { x: p[0], y: p[1], heading: p[2], length: POST, width: POST, height, rgb: POST_GREY });
            }
            s += spacing;
        }
    }
    if rng.uniform() < 0.35 {
        let hedge = rng.uniform() < 0.5;
        let (height, width, rgb) = if hedge {
            (1.0 + 0.8 * rng.uniform(), 0.8, [45, 95 + rng.below(40) as u8, 40])
        } else {
            (0.9, 0.4, [170, 170, 165])
        };
        // Behind the walkway (clear of the buildings 1 m beyond it), or behind the posts where there is none.
        let setback = if walkway { WALKWAY_WIDTH + 0.1 } else { 1.2 };
        let d = edge + side * (setback + width / 2.0);
        let mut s = sa;
        while s + SEGMENT <= sb {
            // A gap now and then: a driveway or a path.
            if rng.uniform() < 0.08 {
                s += 3.0 + 6.0 * rng.uniform();
                continue;
            }
            if keep(s, SEGMENT) {
                let p = at(s + SEGMENT / 2.0, d);
                out.push(Solid { x: p[0], y: p[1], heading: p[2], length: SEGMENT, width, height, rgb });
            }
            s += SEGMENT;
        }
    }
    out
}

/// Lamp posts along the outer boundary of a case's drivable area (ego frame), every 15 m of each drivable
/// polygon's perimeter within 60 m of the ego, where one side of the edge is drivable and the other is not,
/// no closer than 6 m to another post. Deterministic: a case has no seed.
pub(super) fn posts_on_boundaries(rings: &[(MapLayer, Vec<[f64; 2]>)]) -> Vec<Solid> {
    const SPACING: f64 = 15.0;
    const RANGE: f64 = 60.0;
    let drivable: Vec<&Vec<[f64; 2]>> = rings
        .iter()
        .filter(|(l, r)| (l.is_drivable() || *l == MapLayer::RoadblockConnector) && r.len() >= 3)
        .map(|(_, r)| r)
        .collect();
    let on_road = |p: [f64; 2]| drivable.iter().any(|r| covers_point(r, p));
    let mut posts: Vec<[f64; 2]> = Vec::new();
    for ring in &drivable {
        let mut to_next = SPACING / 2.0;
        for i in 0..ring.len() {
            let (a, b) = (ring[i], ring[(i + 1) % ring.len()]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            if len < 1e-9 {
                continue;
            }
            let u = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
            let mut t = to_next;
            while t <= len {
                let p = [a[0] + t * u[0], a[1] + t * u[1]];
                t += SPACING;
                if p[0].hypot(p[1]) > RANGE {
                    continue;
                }
                let q = [p[0] - u[1] * POST_SETBACK, p[1] + u[0] * POST_SETBACK];
                let r = [p[0] + u[1] * POST_SETBACK, p[1] - u[0] * POST_SETBACK];
                let post = match (on_road(q), on_road(r)) {
                    (false, true) => q,
                    (true, false) => r,
                    _ => continue,
                };
                if posts.iter().all(|o| (o[0] - post[0]).hypot(o[1] - post[1]) >= 6.0) {
                    posts.push(post);
                }
            }
            to_next = t - len;
        }
    }
    posts
        .into_iter()
        .map(|p| Solid { x: p[0], y: p[1], heading: 0.0, length: POST, width: POST, height: 6.0, rgb: POST_GREY })
        .collect()
}
