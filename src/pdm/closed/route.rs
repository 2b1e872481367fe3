//! The map side of PDM-Closed over NAVSIM's lane graph: route roadblock correction
//! (`utils/route_utils.py: route_roadblock_correction`, `graph_search/bfs_roadblock.py`), route dictionaries
//! (`abstract_pdm_planner.py: _load_route_dicts`), the starting lane (`_get_starting_lane`), the Dijkstra
//! centerline (`_get_discrete_centerline`, `graph_search/dijkstra.py`) and the drivable map
//! (`pdm_occupancy_map.py: PDMDrivableMap.from_simulation`).

use crate::pdm::geometry::{
    P2, aabb, aabb_overlap, covers_point, intersection_area, point_polygon_distance, polygon_distance,
    polygons_intersect,
};
use crate::pdm::util::normalize_angle;
use crate::scene::context::{GraphLane, GraphRoadblock, LaneGraph, MapLayer, MapPolygon, Pose};
use std::collections::{HashMap, VecDeque};

/// Id lookups over a lane graph (the parts of nuPlan's map API PDM-Closed uses).
pub struct MapApi<'a> {
    /// The graph.
    pub graph: &'a LaneGraph,
    lanes: HashMap<&'a str, usize>,
    blocks: HashMap<&'a str, usize>,
}

fn square(p: P2, r: f64) -> [P2; 4] {
    [[p[0] - r, p[1] - r], [p[0] + r, p[1] - r], [p[0] + r, p[1] + r], [p[0] - r, p[1] + r]]
}

fn meets_square(poly: &[P2], p: P2, r: f64) -> bool {
    let sq = square(p, r);
    aabb_overlap(&aabb(poly), &aabb(&sq)) && polygons_intersect(poly, &sq)
}

impl<'a> MapApi<'a> {
    /// Indexes the graph.
    pub fn new(graph: &'a LaneGraph) -> Self {
        let lanes = graph.lanes.iter().enumerate().map(|(i, l)| (l.id.as_str(), i)).collect();
        let blocks = graph.roadblocks.iter().enumerate().map(|(i, b)| (b.id.as_str(), i)).collect();
        Self { graph, lanes, blocks }
    }

    /// A lane or lane connector by id.
    pub fn lane(&self, id: &str) -> Option<&'a GraphLane> {
        self.lanes.get(id).map(|&i| &self.graph.lanes[i])
    }

    /// A roadblock or roadblock connector by id.
    pub fn block(&self, id: &str) -> Option<&'a GraphRoadblock> {
        self.blocks.get(id).map(|&i| &self.graph.roadblocks[i])
    }

    /// `get_proximal_map_objects` for one roadblock layer: polygons meeting the ±r square, in map order.
    pub fn proximal_blocks(&self, p: P2, r: f64, layer: MapLayer) -> Vec<&'a GraphRoadblock> {
        self.graph.roadblocks.iter().filter(|b| b.layer == layer && meets_square(&b.polygon, p, r)).collect()
    }
}

/// `get_current_roadblock_candidates`: (best roadblock, candidates).
fn current_roadblock_candidates<'a>(
    pose: Pose,
    api: &MapApi<'a>,
    route: &[&'a GraphRoadblock],
) -> Option<(&'a GraphRoadblock, Vec<&'a GraphRoadblock>)> {
    let p = [pose[0], pose[1]];
    let mut cands: Vec<&GraphRoadblock> = api.proximal_blocks(p, 1.0, MapLayer::Roadblock);
    cands.extend(api.proximal_blocks(p, 1.0, MapLayer::RoadblockConnector));
    if cands.is_empty() {
        for layer in [MapLayer::Roadblock, MapLayer::RoadblockConnector] {
            let best = api
                .graph
                .roadblocks
                .iter()
                .filter(|b| b.layer == layer && b.polygon.len() >= 3)
                .map(|b| (point_polygon_distance(p, &b.polygon), b))
                .min_by(|a, b| a.0.partial_cmp(&b.0).unwrap_or(std::cmp::Ordering::Equal));
            if let Some((_, b)) = best {
                cands.push(b);
            }
        }
    }
    if cands.is_empty() {
        return None;
    }
    let (mut on_route, mut on_route_d) = (Vec::new(), Vec::new());
    let (mut others, mut others_d) = (Vec::new(), Vec::new());
    let mut block_d = Vec::new();
    for b in &cands {
        let mut lane_d = f64::INFINITY;
        for lid in &b.lane_ids {
            let Some(lane) = api.lane(lid) else { continue };
            let Some((argmin, d)) = nearest_point(&lane.baseline_path, p) else { continue };
            let heading_error = normalize_angle(lane.baseline_path[argmin][2] - pose[2]).abs();
            if d < lane_d {
                lane_d = d;
            }
            if heading_error < std::f64::consts::PI / 4.0 && d < 3.0 {
                if route.iter().any(|r| r.id == b.id) {
                    on_route.push(*b);
                    on_route_d.push(d);
                } else {
                    others.push(*b);
                    others_d.push(d);
                }
            }
        }
        block_d.push(lane_d);
    }
    let argmin = |v: &[f64]| {
        v.iter().enumerate().fold((0, f64::INFINITY), |acc, (i, &d)| if d < acc.1 { (i, d) } else { acc }).0
    };
    if !on_route.is_empty() {
        return Some((on_route[argmin(&on_route_d)], on_route));
    }
    if !others.is_empty() {
        return Some((others[argmin(&others_d)], others));
    }
    Some((cands[argmin(&block_d)], cands))
}

/// Index and distance of the baseline point nearest to `p` (first minimum, as `np.argmin`).
fn nearest_point(path: &[Pose], p: P2) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, q) in path.iter().enumerate() {
        let d = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt();
        if best.is_none_or(|b| d < b.1) {
            best = Some((i, d));
        }
    }
    best
}

/// `BreadthFirstSearchRoadBlock.search`: (path ids, found).
fn bfs(api: &MapApi, start: &str, targets: &[String], max_depth: usize, forward: bool) -> (Vec<String>, bool) {
    let Some(start_block) = api.block(start) else { return (vec![start.to_string()], false) };
    let mut queue: VecDeque<Option<&GraphRoadblock>> = VecDeque::from([Some(start_block), None]);
    let mut parent: HashMap<(String, usize), Option<String>> = HashMap::new();
    let mut depth = 1usize;
    parent.insert((start_block.id.clone(), depth), None);
    let mut end = start_block.id.clone();
    let mut end_depth = 1usize;
    let mut found = false;
    let mut guard = 0usize;
    while let Some(cur) = queue.pop_front() {
        guard += 1;
        if guard > 1_000_000 || depth > max_depth || (guard.is_multiple_of(256) && super::budget::expired()) {
            break;
        }
        let Some(cur) = cur else {
            depth += 1;
            queue.push_back(None);
            if matches!(queue.front(), Some(None)) {
                break;
            }
            continue;
        };
        if targets.contains(&cur.id) && depth <= max_depth {
            end = cur.id.clone();
            end_depth = depth;
            found = true;
            break;
        }
        let neighbors = if forward { &cur.outgoing } else { &cur.incoming };
        for n in neighbors {
            let Some(nb) = api.block(n) else { continue };
            queue.push_back(Some(nb));
            parent.insert((nb.id.clone(), depth + 1), Some(cur.id.clone()));
            end = nb.id.clone();
            end_depth = depth + 1;
        }
    }
    // _construct_path
    let mut path = vec![end.clone()];
    let mut d = end_depth;
    let mut node = end;
    while let Some(Some(p)) = parent.get(&(node.clone(), d)) {
        path.push(p.clone());
        node = p.clone();
        d -= 1;
        if d == 0 {
            break;
        }
    }
    if forward {
        path.reverse();
    }
    (path, found)
}

/// `route_roadblock_correction`: the corrected route roadblock ids.
pub fn route_roadblock_correction(pose: Pose, api: &MapApi, route_ids: &[String]) -> Vec<String> {
    let route: Vec<&GraphRoadblock> = route_ids.iter().filter_map(|id| api.block(id)).collect();
    let mut ids: Vec<String> = route.iter().map(|b| b.id.clone()).collect();
    let Some((start, cands)) = current_roadblock_candidates(pose, api, &route) else { return ids };
    let cand_ids: Vec<String> = cands.iter().map(|b| b.id.clone()).collect();
    if !ids.contains(&start.id) && !ids.is_empty() {
        let (path, found) = bfs(api, &ids[0].clone(), &cand_ids, 15, false);
        if found {
            let mut pre: Vec<String> = path[..path.len().saturating_sub(1)].to_vec();
            pre.extend(ids);
            ids = pre;
        } else {
            let targets: Vec<String> = ids.iter().take(3).cloned().collect();
            let (path, found) = bfs(api, &start.id, &targets, 30, true);
            if found && let Some(last) = path.last() {
                let end_idx = ids.iter().position(|i| i == last).unwrap_or(0);
                let mut new = path.clone();
                new.extend(ids[end_idx + 1..].iter().cloned());
                ids = new;
            }
        }
    }
    // Fix 2: fill missing links
    let mut to_insert: Vec<(usize, Vec<String>)> = Vec::new();
    for i in 0..ids.len().saturating_sub(1) {
        if super::budget::expired() {
            break;
        }
        let linked = api.block(&ids[i + 1]).is_some_and(|b| b.incoming.iter().any(|x| *x == ids[i]));
        if linked {
            continue;
        }
        let (path, found) = bfs(api, &ids[i], std::slice::from_ref(&ids[i + 1]), 30, true);
        if found && path.len() >= 3 {
            to_insert.push((i, path[1..path.len() - 1].to_vec()));
        }
    }
    let mut offset = 1;
    for (i, path) in to_insert {
        let at = (i + offset).min(ids.len());
        let n = path.len();
        ids.splice(at..at, path);
        offset += n;
    }
    // Fix 3: cut loops through roadblock connectors
    let mut seen: Vec<&GraphRoadblock> = Vec::new();
    let mut loop_idx = None;
    for (idx, id) in ids.iter().enumerate() {
        let Some(b) = api.block(id) else { continue };
        if b.layer != MapLayer::RoadblockConnector {
            continue;
        }
        if seen.is_empty() {
            seen.push(b);
            continue;
        }
        let hit = seen.iter().any(|s| {
            aabb_overlap(&aabb(&s.polygon), &aabb(&b.polygon))
                && polygons_intersect(&s.polygon, &b.polygon)
                && intersection_area(&s.polygon, &b.polygon) > 1.0
        });
        if hit {
            loop_idx = Some(idx);
            break;
        }
        seen.push(b);
    }
    if let Some(i) = loop_idx
        && i > 0
    {
        ids.truncate(i);
    }
    ids
}

/// The route as PDM-Closed loads it: roadblock ids (deduplicated, unknown ids dropped) and lane ids.
pub fn load_route(api: &MapApi, ids: &[String]) -> (Vec<String>, Vec<String>) {
    let mut blocks: Vec<String> = Vec::new();
    let mut lanes: Vec<String> = Vec::new();
    for id in ids {
        if blocks.contains(id) {
            continue;
        }
        let Some(b) = api.block(id) else { continue };
        blocks.push(b.id.clone());
        for l in &b.lane_ids {
            if !lanes.contains(l) {
                lanes.push(l.clone());
            }
        }
    }
    (blocks, lanes)
}

/// `PDMDrivableMap.from_simulation`: roadblocks meeting the ±radius square around `center`, their lanes,
/// the lane connectors of roadblock connectors there, intersections, car parks.
pub fn drivable_polygons(api: &MapApi, center: P2, radius: f64) -> Vec<MapPolygon> {
    let g = api.graph;
    let rbs = api.proximal_blocks(center, radius, MapLayer::Roadblock);
    let rbcs = api.proximal_blocks(center, radius, MapLayer::RoadblockConnector);
    let mut out: Vec<MapPolygon> = rbs
        .iter()
        .map(|b| MapPolygon { token: b.id.clone(), layer: MapLayer::Roadblock, exterior: b.polygon.clone() })
        .collect();
    for (blocks, layer) in [(&rbs, MapLayer::Lane), (&rbcs, MapLayer::LaneConnector)] {
        for b in blocks.iter() {
            for lid in &b.lane_ids {
                if let Some(l) = api.lane(lid) {
                    out.push(MapPolygon { token: l.id.clone(), layer, exterior: l.polygon.clone() });
                }
            }
        }
    }
    for a in &g.intersections {
        if a.polygon.len() >= 3 && meets_square(&a.polygon, center, radius) {
            out.push(MapPolygon { token: a.id.clone(), layer: MapLayer::Intersection, exterior: a.polygon.clone() });
        }
    }
    for a in &g.carpark_areas {
        if a.polygon.len() >= 3 && meets_square(&a.polygon, center, radius) {
            out.push(MapPolygon { token: a.id.clone(), layer: MapLayer::CarparkArea, exterior: a.polygon.clone() });
        }
    }
    out
}

/// `_get_starting_lane`: among on-route lanes whose polygon (in the drivable map) meets the rear axle, the
/// one with the smallest heading error at its nearest baseline point; else the on-route lane containing the
/// centre, else the closest to the ego footprint.
pub fn starting_lane<'a>(
    api: &MapApi<'a>,
    drivable: &[MapPolygon],
    route_lanes: &[String],
    pose: Pose,
    center: P2,
    footprint: &[P2],
) -> Option<&'a GraphLane> {
    let p = [pose[0], pose[1]];
    let mut best: Option<(&GraphLane, f64)> = None;
    for poly in drivable {
        if !route_lanes.contains(&poly.token) || !covers_point(&poly.exterior, p) {
            continue;
        }
        let Some(lane) = api.lane(&poly.token) else { continue };
        let Some((i, _)) = nearest_point(&lane.baseline_path, p) else { continue };
        let err = normalize_angle(lane.baseline_path[i][2] - pose[2]).abs();
        if best.is_none_or(|b| err < b.1) {
            best = Some((lane, err));
        }
    }
    if let Some((l, _)) = best {
        return Some(l);
    }
    let mut closest: Option<(&GraphLane, f64)> = None;
    for id in route_lanes {
        let Some(lane) = api.lane(id) else { continue };
        if lane.polygon.len() >= 3 && crate::pdm::geometry::contains_strict(&lane.polygon, center) {
            return Some(lane);
        }
        if lane.polygon.len() >= 3 {
            let d = polygon_distance(&lane.polygon, footprint);
            if closest.is_none_or(|c| d < c.1) {
                closest = Some((lane, d));
            }
        }
    }
    closest.map(|c| c.0)
}

/// `Dijkstra.search` from `start` over on-route lanes to any lane of `target_block`; returns the lane chain.
pub fn dijkstra<'a>(
    api: &MapApi<'a>,
    start: &'a GraphLane,
    candidates: &[String],
    target_block: &str,
) -> Vec<&'a GraphLane> {
    let mut queue: Vec<&GraphLane> = vec![start];
    let mut frontier: Vec<String> = vec![start.id.clone()];
    let mut dist: Vec<f64> = vec![1.0];
    let mut depth: Vec<usize> = vec![1];
    let mut parent: HashMap<String, Option<&GraphLane>> = HashMap::new();
    parent.insert(start.id.clone(), None);
    let mut expanded: Vec<&GraphLane> = Vec::new();
    let mut expanded_id: Vec<String> = Vec::new();
    let mut expanded_dist: Vec<f64> = Vec::new();
    let mut expanded_depth: Vec<usize> = Vec::new();
    let mut end: &GraphLane = start;
    let mut found = false;
    while !queue.is_empty() {
        if super::budget::expired() {
            break;
        }
        let mut idx = 0;
        for i in 1..dist.len() {
            if dist[i] < dist[idx] {
                idx = i;
            }
        }
        let d = dist.remove(idx);
        let cur = queue.remove(idx);
        frontier.remove(idx);
        let cur_depth = depth.remove(idx);
        if cur.roadblock_id == target_block {
            end = cur;
            found = true;
            break;
        }
        expanded.push(cur);
        expanded_id.push(cur.id.clone());
        expanded_dist.push(d);
        expanded_depth.push(cur_depth);
        for nid in &cur.outgoing {
            if !candidates.iter().any(|c| c == nid) {
                continue;
            }
            let Some(next) = api.lane(nid) else { continue };
            let alt = d + baseline_length(next);
            if !expanded_id.contains(&next.id) && !frontier.contains(&next.id) {
                parent.insert(next.id.clone(), Some(cur));
                queue.push(next);
                frontier.push(next.id.clone());
                dist.push(alt);
                depth.push(cur_depth + 1);
                end = next;
            } else if let Some(fi) = frontier.iter().position(|f| *f == next.id)
                && alt < dist[fi]
            {
                parent.insert(next.id.clone(), Some(cur));
                dist[fi] = alt;
                depth[fi] = cur_depth + 1;
            }
        }
    }
    if !found && !expanded.is_empty() {
        let max_depth = *expanded_depth.iter().max().unwrap_or(&1);
        let mut best: Option<(f64, usize)> = None;
        for (i, &dp) in expanded_depth.iter().enumerate() {
            if dp == max_depth && best.is_none_or(|b| expanded_dist[i] < b.0) {
                best = Some((expanded_dist[i], i));
            }
        }
        if let Some((_, i)) = best {
            end = expanded[i];
        }
    }
    let mut path = vec![end];
    let mut node = end;
    let mut guard = 0;
    while let Some(Some(p)) = parent.get(&node.id) {
        path.push(p);
        node = p;
        guard += 1;
        if guard > 100_000 {
            break;
        }
    }
    path.reverse();
    path
}

/// nuPlan `baseline_path.length` (sum of segment lengths).
fn baseline_length(l: &GraphLane) -> f64 {
    l.baseline_path.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).sum()
}
