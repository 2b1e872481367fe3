//! Synthetic driving for training and evaluation: procedural scenes whose scoring part PDM-Closed can plan
//! ([`world`]) and sensors rendered from them ([`sensors`]), so that what the network sees is the scene it
//! is scored on. A NAVSIM case's scene can be rendered the same way ([`world_from_scene`]).

mod furniture;
pub mod sensors;
pub mod world;

use crate::pdm::principal_value as wrap;
use crate::scene::context::{AgentType, MapLayer, Pose, ScoringScene};
use crate::scene::sensors::DrivingCommand;
use world::{Marking, Solid, Surface, World};

/// The scenes' generator: the project's [`Prng`](crate::prng::Prng) with a seed of its own.
pub type Rng = crate::prng::Prng;

/// The generator of scene `seed`.
fn scene_rng(seed: u64) -> Rng {
    Rng::new(seed ^ 0x5eed_5eed_5eed_5eed)
}

/// The driving command a route implies: left or right when its heading turns by more than 30° within the
/// next 40 m of the centerline (ego frame), otherwise straight.
pub fn command_from_route(local: &[Pose]) -> DrivingCommand {
    let Some(start) = local.iter().position(|p| p[0] >= 0.0) else { return DrivingCommand::Straight };
    let h0 = local[start][2];
    let mut dist = 0.0;
    let mut turn = 0.0f64;
    for w in local[start..].windows(2) {
        dist += ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        if dist > 40.0 {
            break;
        }
        let t = wrap(w[1][2] - h0);
        if t.abs() > turn.abs() {
            turn = t;
        }
    }
    if turn > 30f64.to_radians() {
        DrivingCommand::Left
    } else if turn < -30f64.to_radians() {
        DrivingCommand::Right
    } else {
        DrivingCommand::Straight
    }
}

/// The world of a scene given only its scoring part (a NAVSIM case): drivable polygons as road, walkways,
/// lane polygons' edges as painted lines, the agents at t = 0 as boxes, and lamp posts along the drivable
/// area's outer edge. Nothing else (no buildings).
pub fn world_from_scene(scene: &ScoringScene) -> World {
    let e = &scene.ego;
    let (s, c) = (-e.heading).sin_cos();
    let local = |p: [f64; 2]| -> [f64; 2] {
        let (dx, dy) = (p[0] - e.x, p[1] - e.y);
        [dx * c - dy * s, dx * s + dy * c]
    };
    let mut surfaces = Vec::new();
    let mut markings = Vec::new();
    let mut rings: Vec<(MapLayer, Vec<[f64; 2]>)> =
        scene.polygons.iter().map(|p| (p.layer, p.exterior.iter().map(|&q| local(q)).collect())).collect();
    if let Some(g) = &scene.lane_graph {
        rings.extend(g.lanes.iter().map(|l| (l.layer, l.polygon.iter().map(|&q| local(q)).collect())));
        rings.extend(g.roadblocks.iter().map(|b| (b.layer, b.polygon.iter().map(|&q| local(q)).collect())));
        rings.extend(
            g.intersections.iter().map(|a| (MapLayer::Intersection, a.polygon.iter().map(|&q| local(q)).collect())),
        );
    }
    for (layer, ring) in &rings {
        match layer {
            MapLayer::Walkway => surfaces.push((Surface::Walkway, ring.clone())),
            l if l.is_drivable() || *l == MapLayer::RoadblockConnector => surfaces.push((Surface::Road, ring.clone())),
            _ => {}
        }
    }
    for (layer, ring) in &rings {
        if *layer == MapLayer::Lane && ring.len() > 2 {
            let mut closed = ring.clone();
            closed.push(ring[0]);
            markings.push(Marking { points: closed, yellow: false, dashed: false });
        }
    }
    let mut solids: Vec<Solid> = scene
        .agents
        .iter()
        .filter_map(|a| {
            let k = a.keyframes.first().copied().flatten()?;
            let p = local([k.x, k.y]);
            let rgb = match a.agent_type {
                AgentType::Vehicle => [120, 120, 130],
                AgentType::Pedestrian => [70, 50, 110],
                AgentType::Bicycle => [40, 90, 160],
                AgentType::TrafficCone => [240, 110, 20],
                _ => [150, 150, 90],
            };
            Some(Solid {
                x: p[0],
                y: p[1],
                heading: wrap(k.heading - e.heading),
                length: a.length,
                width: a.width,
                height: a.height.max(0.3),
                rgb,
            })
        })
        .collect();
    solids.extend(furniture::posts_on_boundaries(&rings));
    let route: Vec<Pose> = scene
        .route
        .centerline
        .iter()
        .map(|p| {
            let q = local([p[0], p[1]]);
            [q[0], q[1], wrap(p[2] - e.heading)]
        })
        .collect();
    World {
        scene: scene.clone(),
        command: command_from_route(&route),
        surfaces,
        markings,
        solids,
        ego_velocity: [e.vx, e.vy],
        ego_acceleration: [e.ax, e.ay],
        layout: "navsim-case",
    }
}

#[cfg(test)]
mod tests;
