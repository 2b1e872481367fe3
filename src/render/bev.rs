//! The bird's-eye view itself: map, route, LiDAR, agents, ego, reference and plan, in the ego frame, with a
//! scale bar.

use std::borrow::Cow;

use tiny_skia::{Color, FillRule, LineCap, LineJoin, Paint, Path, PathBuilder, Pixmap, Stroke, StrokeDash, Transform};

use super::{BEV_PX, Drawing, EGO_ROW_PX, PX_PER_M, RenderError, text};
use crate::{
    pdm::{self, closed},
    scene::{
        context::{Agent, AgentType, MapLayer, Pose, ScoringScene},
        sensors::LidarPointCloud,
    },
};

/// The palette, one place (the panel's legend reads it too).
pub(super) mod colour {
    /// Background outside the map.
    pub const BACKGROUND: [u8; 3] = [246, 246, 244];
    /// Roadblocks, roadblock connectors, carpark areas: the drivable area.
    pub const DRIVABLE: [u8; 3] = [214, 216, 222];
    /// Intersections.
    pub const INTERSECTION: [u8; 3] = [198, 200, 212];
    /// Lane outlines.
    pub const LANE: [u8; 3] = [150, 152, 166];
    /// Crosswalks.
    pub const CROSSWALK: [u8; 3] = [236, 190, 110];
    /// Walkways.
    pub const WALKWAY: [u8; 3] = [196, 226, 196];
    /// Stop lines.
    pub const STOP_LINE: [u8; 3] = [210, 60, 60];
    /// The route centerline.
    pub const ROUTE: [u8; 3] = [90, 150, 250];
    /// LiDAR points.
    pub const LIDAR: [u8; 3] = [40, 40, 48];
    /// Vehicles.
    pub const VEHICLE: [u8; 3] = [52, 96, 196];
    /// Pedestrians.
    pub const PEDESTRIAN: [u8; 3] = [236, 128, 20];
    /// Bicycles.
    pub const BICYCLE: [u8; 3] = [146, 72, 200];
    /// Static objects (cones, barriers, signs, generic objects).
    pub const STATIC: [u8; 3] = [110, 110, 110];
    /// The ego.
    pub const EGO: [u8; 3] = [214, 40, 40];
    /// The plan.
    pub const PLAN: [u8; 3] = [16, 150, 64];
    /// The reference the plan was scored against.
    pub const REFERENCE: [u8; 3] = [196, 0, 196];
}

/// Maps the global frame and the ego frame to view pixels.
struct View {
    origin: [f64; 2],
    cos: f64,
    sin: f64,
}

impl View {
    fn new(scene: Option<&ScoringScene>) -> Self {
        let (x, y, h) = scene.map_or((0.0, 0.0, 0.0), |s| (s.ego.x, s.ego.y, s.ego.heading));
        Self { origin: [x, y], cos: h.cos(), sin: h.sin() }
    }

    /// Ego-frame metres (x forward, y left) → pixels (x forward is up, y left is left).
    fn ego_px(&self, x: f64, y: f64) -> (f32, f32) {
        (BEV_PX as f32 / 2.0 - y as f32 * PX_PER_M, EGO_ROW_PX - x as f32 * PX_PER_M)
    }

    /// Global metres → ego frame.
    fn to_ego(&self, p: [f64; 2]) -> [f64; 2] {
        let (dx, dy) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        [self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy]
    }

    /// Global metres → pixels.
    fn px(&self, p: [f64; 2]) -> (f32, f32) {
        let e = self.to_ego(p);
        self.ego_px(e[0], e[1])
    }
}

fn paint(rgb: [u8; 3], alpha: u8) -> Paint<'static> {
    let mut p = Paint { anti_alias: true, ..Paint::default() };
    p.set_color(Color::from_rgba8(rgb[0], rgb[1], rgb[2], alpha));
    p
}

fn stroke(width: f32, dash: Option<[f32; 2]>) -> Stroke {
    Stroke {
        width,
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        dash: dash.and_then(|d| StrokeDash::new(d.to_vec(), 0.0)),
        ..Stroke::default()
    }
}

/// A path through pixel points (closed as a polygon when `close`); `None` when it has under two points.
fn path<I: IntoIterator<Item = (f32, f32)>>(points: I, close: bool) -> Option<Path> {
    let mut pb = PathBuilder::new();
    let mut n = 0;
    for (x, y) in points {
        if n == 0 {
            pb.move_to(x, y)
        } else {
            pb.line_to(x, y)
        }
        n += 1;
    }
    if n < 2 {
        return None;
    }
    if close {
        pb.close();
    }
    pb.finish()
}

/// The view plus a margin, in pixels: what lines are clipped to and polygons culled by. tiny-skia lays a dash
/// pattern along a whole path before it clips, so a stroke must not reach far outside the view (a hostile
/// polygon 100 km wide would be millions of dashes).
pub(super) const CLIP: (f32, f32) = (-16.0, BEV_PX as f32 + 16.0);

/// The part of segment `a`-`b` inside [`CLIP`] (Liang-Barsky); `None` when none is, or a point is not finite.
pub(super) fn clip_segment(a: (f32, f32), b: (f32, f32)) -> Option<((f32, f32), (f32, f32))> {
    if ![a.0, a.1, b.0, b.1].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (lo, hi) = CLIP;
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f32, 1.0f32);
    for (p, q) in [(-dx, a.0 - lo), (dx, hi - a.0), (-dy, a.1 - lo), (dy, hi - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                if r > t1 {
                    return None;
                }
                t0 = t0.max(r);
            } else {
                if r < t0 {
                    return None;
                }
                t1 = t1.min(r);
            }
        }
    }
    Some(((a.0 + t0 * dx, a.1 + t0 * dy), (a.0 + t1 * dx, a.1 + t1 * dy)))
}

/// A line through pixel points (back to the first when `close`), clipped to the view: what every stroke draws.
pub(super) fn line<I: IntoIterator<Item = (f32, f32)>>(points: I, close: bool) -> Option<Path> {
    let pts: Vec<(f32, f32)> = points.into_iter().collect();
    let n = pts.len();
    let segments = if close && n > 2 { n } else { n.saturating_sub(1) };
    let mut pb = PathBuilder::new();
    let mut end = None;
    for i in 0..segments {
        let Some((a, b)) = clip_segment(pts[i], pts[(i + 1) % n]) else {
            end = None;
            continue;
        };
        if end != Some(a) {
            pb.move_to(a.0, a.1);
        }
        pb.line_to(b.0, b.1);
        end = Some(b);
    }
    pb.finish()
}

/// Whether a polygon's pixel bounding box meets the view (the rest is not filled at all).
fn visible(points: &[(f32, f32)]) -> bool {
    let (lo, hi) = CLIP;
    let (mut x0, mut y0, mut x1, mut y1) = (f32::INFINITY, f32::INFINITY, f32::NEG_INFINITY, f32::NEG_INFINITY);
    for &(x, y) in points {
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
    }
    x1 >= lo && x0 <= hi && y1 >= lo && y0 <= hi
}

/// Stops a drawing whose request's deadline has passed (the map's items are checked one by one).
fn in_time() -> Result<(), RenderError> {
    if closed::budget::expired() { Err(RenderError::DeadlinePassed) } else { Ok(()) }
}

/// Draws the view of `d`.
pub(super) fn draw(d: &Drawing) -> Result<Pixmap, RenderError> {
    let mut pm = Pixmap::new(BEV_PX, BEV_PX).ok_or(RenderError::Allocation(BEV_PX, BEV_PX))?;
    let bg = colour::BACKGROUND;
    pm.fill(Color::from_rgba8(bg[0], bg[1], bg[2], 255));
    // A scene given as a lane graph only gets the polygons PDM-Closed derives from it (as the scorer sees it).
    let scene: Option<Cow<ScoringScene>> = d.scene.map(|s| {
        if closed::needs_derivation(s) {
            closed::derive_map(s).map(Cow::Owned).unwrap_or(Cow::Borrowed(s))
        } else {
            Cow::Borrowed(s)
        }
    });
    let scene = scene.as_deref();
    let view = View::new(scene);
    if let Some(s) = scene {
        map(&mut pm, &view, s)?;
    }
    if let Some(l) = d.lidar {
        lidar(&mut pm, &view, l);
    }
    if let Some(s) = scene {
        for a in &s.agents {
            in_time()?;
            agent(&mut pm, &view, a);
        }
    }
    if let Some(r) = d.reference {
        let pts = r.iter().map(|p| view.px([p[0], p[1]]));
        if let Some(p) = line(pts, false) {
            // wider than the plan, so it shows on both sides where the two coincide
            pm.stroke_path(
                &p,
                &paint(colour::REFERENCE, 200),
                &stroke(6.0, Some([8.0, 6.0])),
                Transform::identity(),
                None,
            );
        }
    }
    ego(&mut pm, &view);
    if let Some(plan) = d.plan {
        let pts = std::iter::once(view.ego_px(0.0, 0.0)).chain(plan.iter().map(|p| view.ego_px(p[0], p[1])));
        if let Some(p) = line(pts, false) {
            pm.stroke_path(&p, &paint(colour::PLAN, 240), &stroke(3.5, None), Transform::identity(), None);
        }
        for p in plan {
            let (x, y) = view.ego_px(p[0], p[1]);
            if let Some(c) = PathBuilder::from_circle(x, y, 4.0) {
                pm.fill_path(&c, &paint(colour::PLAN, 255), FillRule::Winding, Transform::identity(), None);
                pm.stroke_path(&c, &paint([255, 255, 255], 255), &stroke(1.2, None), Transform::identity(), None);
            }
        }
    }
    scale_bar(&mut pm);
    Ok(pm)
}

fn fill(pm: &mut Pixmap, p: &Path, rgb: [u8; 3], alpha: u8) {
    pm.fill_path(p, &paint(rgb, alpha), FillRule::EvenOdd, Transform::identity(), None);
}

fn map(pm: &mut Pixmap, view: &View, s: &ScoringScene) -> Result<(), RenderError> {
    let pixels = |pts: &[[f64; 2]]| pts.iter().map(|&p| view.px(p)).collect::<Vec<_>>();
    // a polygon off the view is skipped; one on it is filled whole (fills are clipped cheaply) and outlined
    // along its clipped edges
    let polygon = |pts: &[[f64; 2]]| {
        let px = pixels(pts);
        if visible(&px) { path(px.iter().copied(), true).map(|p| (p, px)) } else { None }
    };
    // areas first, then lanes over them, then the markings
    for layer in [MapLayer::Roadblock, MapLayer::RoadblockConnector, MapLayer::CarparkArea, MapLayer::Intersection] {
        let rgb = if layer == MapLayer::Intersection { colour::INTERSECTION } else { colour::DRIVABLE };
        for p in s.polygons.iter().filter(|p| p.layer == layer) {
            in_time()?;
            if let Some((path, _)) = polygon(&p.exterior) {
                fill(pm, &path, rgb, 255);
            }
        }
    }
    let lane_stroke = stroke(1.0, None);
    let connector_stroke = stroke(1.0, Some([4.0, 4.0]));
    for p in s.polygons.iter().filter(|p| matches!(p.layer, MapLayer::Lane | MapLayer::LaneConnector)) {
        in_time()?;
        if let Some((path, px)) = polygon(&p.exterior) {
            fill(pm, &path, colour::DRIVABLE, 255);
            let st = if p.layer == MapLayer::Lane { &lane_stroke } else { &connector_stroke };
            if let Some(outline) = line(px, true) {
                pm.stroke_path(&outline, &paint(colour::LANE, 255), st, Transform::identity(), None);
            }
        }
    }
    if let Some(g) = &s.lane_graph {
        for l in &g.lanes {
            in_time()?;
            if let Some(outline) = line(pixels(&l.polygon), true) {
                let st = if l.layer == MapLayer::Lane { &lane_stroke } else { &connector_stroke };
                pm.stroke_path(&outline, &paint(colour::LANE, 200), st, Transform::identity(), None);
            }
        }
    }
    for (layer, rgb, alpha) in [
        (MapLayer::Walkway, colour::WALKWAY, 200),
        (MapLayer::Crosswalk, colour::CROSSWALK, 190),
        (MapLayer::StopLine, colour::STOP_LINE, 200),
    ] {
        for p in s.polygons.iter().filter(|p| p.layer == layer) {
            in_time()?;
            if let Some((path, _)) = polygon(&p.exterior) {
                fill(pm, &path, rgb, alpha);
            }
        }
    }
    let centerline = s.route.centerline.iter().map(|p| view.px([p[0], p[1]]));
    if let Some(p) = line(centerline, false) {
        pm.stroke_path(&p, &paint(colour::ROUTE, 170), &stroke(3.0, None), Transform::identity(), None);
    }
    Ok(())
}

/// Points are splatted straight into the pixels (a sweep has 10^5 of them: one path each would cost far more).
fn lidar(pm: &mut Pixmap, view: &View, l: &LidarPointCloud) {
    let stride = l.stride_floats;
    if stride == 0 || l.xyz_offsets.iter().any(|&o| o >= stride) {
        return;
    }
    let read = |rec: &[u8], k: usize| {
        let b = &rec[4 * k..4 * k + 4];
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    };
    let size = BEV_PX as i32;
    let pixels = pm.pixels_mut();
    for rec in l.data.chunks_exact(4 * stride) {
        let (x, y, z) = (read(rec, l.xyz_offsets[0]), read(rec, l.xyz_offsets[1]), read(rec, l.xyz_offsets[2]));
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let (u, v) = view.ego_px(x as f64, y as f64);
        let (u, v) = (u.floor() as i32, v.floor() as i32);
        if u < 0 || v < 0 || u >= size || v >= size {
            continue;
        }
        // ground returns faint, returns above it darker
        let a = if z < 0.2 { 0.18 } else { 0.55 };
        let dst = &mut pixels[(v * size + u) as usize];
        *dst = text::blend(*dst, colour::LIDAR, a);
    }
}

fn agent_colour(t: AgentType) -> [u8; 3] {
    match t {
        AgentType::Vehicle => colour::VEHICLE,
        AgentType::Pedestrian => colour::PEDESTRIAN,
        AgentType::Bicycle => colour::BICYCLE,
        _ => colour::STATIC,
    }
}

fn agent(pm: &mut Pixmap, view: &View, a: &Agent) {
    let rgb = agent_colour(a.agent_type);
    let Some(Some(now)) = a.keyframes.first() else { return };
    // the future keyframes: a thin line with a dot at each
    let future: Vec<(f32, f32)> = a.keyframes.iter().flatten().map(|k| view.px([k.x, k.y])).collect();
    if let Some(p) = line(future.iter().copied(), false) {
        pm.stroke_path(&p, &paint(rgb, 140), &stroke(1.5, None), Transform::identity(), None);
        for &(x, y) in &future[1..] {
            if let Some(c) = PathBuilder::from_circle(x, y, 1.8) {
                pm.fill_path(&c, &paint(rgb, 170), FillRule::Winding, Transform::identity(), None);
            }
        }
    }
    let corners = pdm::box_corners([now.x, now.y], now.heading, a.length / 2.0, a.width / 2.0);
    let corners: Vec<(f32, f32)> = corners.iter().map(|&c| view.px(c)).collect();
    if !visible(&corners) {
        return;
    }
    if let Some(b) = path(corners, true) {
        fill(pm, &b, rgb, 200);
        pm.stroke_path(&b, &paint(rgb, 255), &stroke(1.2, None), Transform::identity(), None);
    }
    heading_tick(pm, view.px([now.x, now.y]), view.px(nose([now.x, now.y], now.heading, a.length / 2.0)));
}

fn nose(centre: [f64; 2], heading: f64, half_length: f64) -> [f64; 2] {
    [centre[0] + half_length * heading.cos(), centre[1] + half_length * heading.sin()]
}

fn heading_tick(pm: &mut Pixmap, from: (f32, f32), to: (f32, f32)) {
    if let Some(p) = line([from, to], false) {
        pm.stroke_path(&p, &paint([255, 255, 255], 230), &stroke(1.5, None), Transform::identity(), None);
    }
}

fn ego(pm: &mut Pixmap, view: &View) {
    let centre = [pdm::REAR_AXLE_TO_CENTER, 0.0];
    let corners = pdm::box_corners(centre, 0.0, pdm::HALF_LENGTH, pdm::HALF_WIDTH);
    if let Some(b) = path(corners.iter().map(|c| view.ego_px(c[0], c[1])), true) {
        fill(pm, &b, colour::EGO, 220);
        pm.stroke_path(&b, &paint([120, 0, 0], 255), &stroke(1.5, None), Transform::identity(), None);
    }
    let front = nose(centre, 0.0, pdm::HALF_LENGTH);
    heading_tick(pm, view.ego_px(centre[0], centre[1]), view.ego_px(front[0], front[1]));
}

/// A 10 m bar in the bottom left corner, with the frame's orientation.
fn scale_bar(pm: &mut Pixmap) {
    let (x0, y) = (16.0, BEV_PX as f32 - 18.0);
    let x1 = x0 + 10.0 * PX_PER_M;
    let dark = paint([30, 30, 30], 255);
    if let Some(p) = path([(x0, y - 5.0), (x0, y), (x1, y), (x1, y - 5.0)], false) {
        pm.stroke_path(&p, &dark, &stroke(2.0, None), Transform::identity(), None);
    }
    text::draw(pm, "10 m", x0 + 34.0, y - 8.0, 13.0, [30, 30, 30]);
    text::draw(pm, "ego frame: x forward (up), y left", x1 + 14.0, y, 12.0, [90, 90, 90]);
}

/// The pixel where the ego frame's point (`x`, `y`) lands, for tests and callers that annotate the view.
pub fn ego_pixel(x: f64, y: f64) -> (f32, f32) {
    View::new(None).ego_px(x, y)
}

/// Poses → pixels (global frame, seen from `scene`'s ego), for tests.
pub fn global_pixel(scene: &ScoringScene, p: Pose) -> (f32, f32) {
    View::new(Some(scene)).px([p[0], p[1]])
}
