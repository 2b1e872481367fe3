//! Loader for NAVSIM case files (`shared/pdms/SCHEMA.md`, `shared/pdms/PDM_CLOSED.md`) into the domain
//! types. `expected` and `debug` are ignored. In PDMS cases the reference's row 0 is replaced by the ego
//! state; in PDM-Closed cases (with a `pdm_closed` key) it is kept, as the real metric cache keeps it.

use crate::scene::scoring::{
    AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, GraphArea, GraphLane, GraphRoadblock, LaneGraph,
    MapLayer, MapPolygon, Pose, ReferenceTrajectory, Route, ScoringScene, Trajectory,
};
use serde_json::Value;
use std::path::Path;

/// Why a case file could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseError(pub String);

impl std::fmt::Display for CaseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "bad NAVSIM case: {}", self.0)
    }
}

impl std::error::Error for CaseError {}

fn err<T>(msg: impl Into<String>) -> Result<T, CaseError> {
    Err(CaseError(msg.into()))
}

/// Reads and converts a case file.
pub fn load(path: impl AsRef<Path>) -> Result<(ScoringScene, Trajectory), CaseError> {
    let text =
        std::fs::read_to_string(path.as_ref()).map_err(|e| CaseError(format!("{}: {e}", path.as_ref().display())))?;
    from_str(&text)
}

/// Converts a case from JSON text.
pub fn from_str(text: &str) -> Result<(ScoringScene, Trajectory), CaseError> {
    let v: Value = serde_json::from_str(text).map_err(|e| CaseError(format!("JSON: {e}")))?;
    from_value(&v)
}

fn num(v: &Value, field: &str) -> Result<f64, CaseError> {
    match v.get(field) {
        Some(Value::Number(n)) => n.as_f64().ok_or_else(|| CaseError(format!("{field}: not a number"))),
        Some(Value::Null) | None => err(format!("{field}: missing")),
        Some(_) => err(format!("{field}: not a number")),
    }
}

fn num_or(v: &Value, field: &str, default: f64) -> Result<f64, CaseError> {
    match v.get(field) {
        None | Some(Value::Null) => Ok(default),
        Some(_) => num(v, field),
    }
}

fn string(v: &Value, field: &str) -> Result<String, CaseError> {
    match v.get(field) {
        Some(Value::String(s)) => Ok(s.clone()),
        Some(Value::Number(n)) => Ok(n.to_string()),
        _ => err(format!("{field}: missing or not a string")),
    }
}

fn arr<'a>(v: &'a Value, field: &str) -> Result<&'a Vec<Value>, CaseError> {
    v.get(field).and_then(Value::as_array).ok_or_else(|| CaseError(format!("{field}: missing or not an array")))
}

fn arr_or_empty<'a>(v: &'a Value, field: &str) -> &'a [Value] {
    v.get(field).and_then(Value::as_array).map(|a| a.as_slice()).unwrap_or(&[])
}

fn row<const N: usize>(v: &Value, what: &str) -> Result<[f64; N], CaseError> {
    let a = v.as_array().ok_or_else(|| CaseError(format!("{what}: not an array")))?;
    if a.len() < N {
        return err(format!("{what}: needs {N} numbers, has {}", a.len()));
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().ok_or_else(|| CaseError(format!("{what}: not a number")))?;
    }
    Ok(out)
}

fn rows<const N: usize>(v: &[Value], what: &str) -> Result<Vec<[f64; N]>, CaseError> {
    v.iter().enumerate().map(|(i, r)| row::<N>(r, &format!("{what}[{i}]"))).collect()
}

fn strings(v: &Value, field: &str) -> Vec<String> {
    arr_or_empty(v, field)
        .iter()
        .filter_map(|x| x.as_str().map(str::to_string).or_else(|| x.as_number().map(|n| n.to_string())))
        .collect()
}

fn layer(v: &Value, field: &str) -> Result<MapLayer, CaseError> {
    let s = string(v, field)?;
    MapLayer::from_name(&s).ok_or_else(|| CaseError(format!("{field}: unknown layer {s}")))
}

/// Converts a parsed case.
pub fn from_value(v: &Value) -> Result<(ScoringScene, Trajectory), CaseError> {
    let e = v.get("ego_initial_state").ok_or_else(|| CaseError("ego_initial_state: missing".into()))?;
    let ego = EgoState {
        x: num(e, "x")?,
        y: num(e, "y")?,
        heading: num(e, "heading")?,
        vx: num_or(e, "vx", 0.0)?,
        vy: num_or(e, "vy", 0.0)?,
        ax: num_or(e, "ax", 0.0)?,
        ay: num_or(e, "ay", 0.0)?,
        steering_angle: num_or(e, "steering_angle", 0.0)?,
        steering_rate: num_or(e, "steering_rate", 0.0)?,
        angular_velocity: num_or(e, "angular_velocity", 0.0)?,
        angular_acceleration: num_or(e, "angular_acceleration", 0.0)?,
    };
    let map = v.get("map").cloned().unwrap_or(Value::Null);
    let mut polygons = Vec::new();
    for (i, p) in arr_or_empty(&map, "polygons").iter().enumerate() {
        polygons.push(MapPolygon {
            token: string(p, "token")?,
            layer: layer(p, "layer").map_err(|e| CaseError(format!("map.polygons[{i}].{}", e.0)))?,
            exterior: rows::<2>(arr(p, "polygon")?, &format!("map.polygons[{i}].polygon"))?,
        });
    }
    let lane_graph = match map.get("lane_graph") {
        Some(g) if g.is_object() => Some(lane_graph(g)?),
        _ => None,
    };
    let r = v.get("route").cloned().unwrap_or(Value::Null);
    let route = Route {
        centerline: rows::<3>(arr_or_empty(&r, "centerline"), "route.centerline")?,
        route_lane_ids: strings(&r, "route_lane_ids"),
        speed_limit_mps: r.get("speed_limit_mps").and_then(Value::as_f64),
        roadblock_ids: strings(&r, "roadblock_ids"),
    };
    let mut agents = Vec::new();
    for (i, a) in arr_or_empty(v, "agents").iter().enumerate() {
        let t = string(a, "type")?;
        let agent_type = AgentType::from_name(&t).ok_or_else(|| CaseError(format!("agents[{i}].type: unknown {t}")))?;
        let mut keyframes = Vec::new();
        for (j, k) in arr(a, "keyframes_2hz")?.iter().enumerate() {
            if k.is_null() {
                keyframes.push(None);
            } else {
                let r = row::<5>(k, &format!("agents[{i}].keyframes_2hz[{j}]"))?;
                keyframes.push(Some(AgentKeyframe { x: r[0], y: r[1], heading: r[2], vx: r[3], vy: r[4] }));
            }
        }
        let _ = AGENT_KEYFRAMES;
        agents.push(Agent {
            token: string(a, "token")?,
            agent_type,
            length: num(a, "length")?,
            width: num(a, "width")?,
            height: num_or(a, "height", 0.0)?,
            keyframes,
        });
    }
    let is_closed_case = v.get("pdm_closed").is_some_and(|x| !x.is_null());
    let reference = match v.get("reference_trajectory") {
        Some(rt) if rt.is_object() => Some(ReferenceTrajectory {
            states: rows::<4>(arr(rt, "states_10hz")?, "reference_trajectory.states_10hz")?,
            replace_first_with_ego: !is_closed_case,
        }),
        _ => None,
    };
    let t = v.get("trajectory").ok_or_else(|| CaseError("trajectory: missing".into()))?;
    let poses: Vec<Pose> = rows::<3>(arr(t, "poses")?, "trajectory.poses")?;
    Ok((ScoringScene { ego, polygons, lane_graph, route, agents, reference }, Trajectory { poses }))
}

fn lane_graph(g: &Value) -> Result<LaneGraph, CaseError> {
    let mut lanes = Vec::new();
    for (i, l) in arr_or_empty(g, "lanes").iter().enumerate() {
        lanes.push(GraphLane {
            id: string(l, "id")?,
            layer: layer(l, "layer")?,
            roadblock_id: string(l, "roadblock_id")?,
            speed_limit_mps: l.get("speed_limit_mps").and_then(Value::as_f64),
            polygon: rows::<2>(arr_or_empty(l, "polygon"), &format!("lane_graph.lanes[{i}].polygon"))?,
            baseline_path: rows::<3>(
                arr_or_empty(l, "baseline_path"),
                &format!("lane_graph.lanes[{i}].baseline_path"),
            )?,
            incoming: strings(l, "incoming"),
            outgoing: strings(l, "outgoing"),
        });
    }
    let mut roadblocks = Vec::new();
    for (i, b) in arr_or_empty(g, "roadblocks").iter().enumerate() {
        roadblocks.push(GraphRoadblock {
            id: string(b, "id")?,
            layer: layer(b, "layer")?,
            polygon: rows::<2>(arr_or_empty(b, "polygon"), &format!("lane_graph.roadblocks[{i}].polygon"))?,
            lane_ids: strings(b, "lane_ids"),
            incoming: strings(b, "incoming"),
            outgoing: strings(b, "outgoing"),
        });
    }
    let areas = |field: &str| -> Result<Vec<GraphArea>, CaseError> {
        arr_or_empty(g, field)
            .iter()
            .enumerate()
            .map(|(i, a)| {
                Ok(GraphArea {
                    id: string(a, "id")?,
                    polygon: rows::<2>(arr_or_empty(a, "polygon"), &format!("lane_graph.{field}[{i}]"))?,
                })
            })
            .collect()
    };
    Ok(LaneGraph { lanes, roadblocks, intersections: areas("intersections")?, carpark_areas: areas("carpark_areas")? })
}
