//! A synthetic dense scene, the worst case PDM-Closed meets in a city: what its warm-up plans (so the first
//! request does not pay for cold caches), what `drama bench pdm` times, and what the tests load-test with.

use crate::scene::context::{
    AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, MapLayer, MapPolygon, Pose, ReferenceTrajectory, Route,
    ScoringScene, Trajectory,
};

/// A synthetic dense scene: a 400 m straight road cut into 50 roadblocks (each with 2 lanes and a matching
/// opposite roadblock: 200 polygons), 100 agents (vehicles, pedestrians, cones) moving or parked around
/// the ego, and a reference that follows the lane at the ego speed.
pub fn dense_scene() -> (ScoringScene, Trajectory) {
    let mut polygons = Vec::new();
    for i in 0..50 {
        let x0 = -100.0 + 8.0 * i as f64;
        let x1 = x0 + 8.0;
        let rect = |y0: f64, y1: f64| vec![[x0, y1], [x1, y1], [x1, y0], [x0, y0]];
        polygons.push(MapPolygon { token: format!("rb_{i}"), layer: MapLayer::Roadblock, exterior: rect(-1.75, 5.25) });
        polygons.push(MapPolygon { token: format!("lane_{i}_r"), layer: MapLayer::Lane, exterior: rect(-1.75, 1.75) });
        polygons.push(MapPolygon { token: format!("lane_{i}_l"), layer: MapLayer::Lane, exterior: rect(1.75, 5.25) });
        polygons.push(MapPolygon {
            token: format!("rb_{i}_opp"),
            layer: MapLayer::Roadblock,
            exterior: rect(5.25, 8.75),
        });
    }
    let route_lane_ids: Vec<String> = (0..50).flat_map(|i| [format!("lane_{i}_r"), format!("lane_{i}_l")]).collect();
    let centerline: Vec<Pose> = (0..=800).map(|k| [-100.0 + 0.5 * k as f64, 0.0, 0.0]).collect();
    let mut agents = Vec::new();
    for i in 0..100 {
        let (agent_type, len, wid) = match i % 5 {
            0..=2 => (AgentType::Vehicle, 4.8, 2.0),
            3 => (AgentType::Pedestrian, 0.6, 0.6),
            _ => (AgentType::TrafficCone, 0.5, 0.5),
        };
        let lane_y = [0.0, 3.5, 7.0, -4.0, 10.0][i % 5];
        let x = -60.0 + 3.7 * i as f64;
        let v = match agent_type {
            AgentType::Vehicle => 4.0 + (i % 7) as f64,
            AgentType::Pedestrian => 1.2,
            _ => 0.0,
        };
        let dir = if lane_y == 7.0 { -1.0 } else { 1.0 };
        let keyframes: Vec<Option<AgentKeyframe>> = (0..AGENT_KEYFRAMES)
            .map(|m| {
                let t = m as f64 * 0.5;
                Some(AgentKeyframe {
                    x: x + dir * v * t,
                    y: lane_y,
                    heading: if dir < 0.0 { std::f64::consts::PI } else { 0.0 },
                    vx: dir * v,
                    vy: 0.0,
                })
            })
            .collect();
        agents.push(Agent { token: format!("agent_{i}"), agent_type, length: len, width: wid, height: 1.5, keyframes });
    }
    let ego = EgoState { vx: 10.0, ..Default::default() };
    let reference = ReferenceTrajectory {
        states: (0..=40).map(|k| [k as f64 * 0.1, k as f64, 0.0, 0.0]).collect(),
        replace_first_with_ego: true,
    };
    let plan = Trajectory { poses: (1..=8).map(|i| [5.0 * i as f64, 0.0, 0.0]).collect() };
    let scene = ScoringScene {
        ego,
        polygons,
        lane_graph: None,
        route: Route { centerline, route_lane_ids, speed_limit_mps: Some(13.4112), roadblock_ids: Vec::new() },
        agents,
        reference: Some(reference),
        epdms: Default::default(),
    };
    (scene, plan)
}
