//! Loader for NAVSIM case files (`shared/pdms/SCHEMA.md`, `shared/pdms/PDM_CLOSED.md`) into the domain
//! types. `expected` and `debug` are ignored. In PDMS cases the reference's row 0 is replaced by the ego
//! state; in PDM-Closed cases (with a `pdm_closed` key) it is kept, as the real metric cache keeps it.

use crate::scene::scoring::{
    AGENT_KEYFRAMES, Agent, AgentKeyframe, AgentType, EgoState, EpdmsInputs, FrameId, GraphArea, GraphLane,
    GraphRoadblock, LaneGraph, MapLayer, MapPolygon, PastEgoState, Pose, ReferenceTrajectory, Route, SceneType,
    ScoringScene, TrafficLightStatus, Trajectory,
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
    let epdms = epdms_inputs(v)?;
    Ok((ScoringScene { ego, polygons, lane_graph, route, agents, reference, epdms }, Trajectory { poses }))
}

/// The NAVSIM v2 fields (`EPDMS.md`); every one is optional, so a v1 case stays valid.
fn epdms_inputs(v: &Value) -> Result<EpdmsInputs, CaseError> {
    let scene_type = match v.get("scene_type") {
        None | Some(Value::Null) => SceneType::Original,
        Some(_) => {
            let s = string(v, "scene_type")?;
            SceneType::from_name(&s).ok_or_else(|| CaseError(format!("scene_type: unknown {s}")))?
        }
    };
    let mut past_states = Vec::new();
    for (i, p) in arr_or_empty(v, "ego_past_states").iter().enumerate() {
        let f = |name: &str| num(p, name).map_err(|e| CaseError(format!("ego_past_states[{i}].{}", e.0)));
        let zero = |name: &str| num_or(p, name, 0.0).map_err(|e| CaseError(format!("ego_past_states[{i}].{}", e.0)));
        past_states.push(PastEgoState {
            t: f("t")?,
            x: f("x")?,
            y: f("y")?,
            heading: f("heading")?,
            vx: zero("vx")?,
            vy: zero("vy")?,
            ax: zero("ax")?,
            ay: zero("ay")?,
        });
    }
    let human_trajectory = match v.get("human_trajectory") {
        Some(h) if h.is_object() => Some(Trajectory { poses: rows::<3>(arr(h, "poses")?, "human_trajectory.poses")? }),
        _ => None,
    };
    let mut traffic_lights = Vec::new();
    // `{"keyframes_2hz": [...]}` (EPDMS cases) or a bare list of keyframes (PDM-Closed cases: `[]`)
    let keyframes: &[Value] = match v.get("traffic_lights") {
        None | Some(Value::Null) => &[],
        Some(Value::Array(a)) => a,
        Some(tl) => arr(tl, "keyframes_2hz").map_err(|e| CaseError(format!("traffic_lights.{}", e.0)))?,
    };
    {
        for (k, frame) in keyframes.iter().enumerate() {
            let what = format!("traffic_lights.keyframes_2hz[{k}]");
            let entries = frame.as_array().ok_or_else(|| CaseError(format!("{what}: not an array")))?;
            let mut statuses = Vec::with_capacity(entries.len());
            for (j, e) in entries.iter().enumerate() {
                let pair = e.as_array().filter(|a| a.len() == 2);
                let Some([id, red]) = pair.map(|a| [&a[0], &a[1]]) else {
                    return err(format!("{what}[{j}]: needs [lane_connector_id, is_red]"));
                };
                let lane_connector_id = match id {
                    Value::String(s) => s.clone(),
                    Value::Number(n) => n.to_string(),
                    _ => return err(format!("{what}[{j}][0]: not a lane connector id")),
                };
                let is_red = match red {
                    Value::Bool(b) => *b,
                    Value::Number(n) if n.as_f64() == Some(0.0) || n.as_f64() == Some(1.0) => n.as_f64() == Some(1.0),
                    _ => return err(format!("{what}[{j}][1]: not a boolean")),
                };
                statuses.push(TrafficLightStatus { lane_connector_id, is_red });
            }
            traffic_lights.push(statuses);
        }
    }
    let frame = match (v.get("log_name"), v.get("start_time_s")) {
        (Some(Value::String(log)), Some(_)) => Some(FrameId {
            token: v.get("token").and_then(Value::as_str).unwrap_or_default().to_string(),
            log_name: log.clone(),
            start_time_s: num(v, "start_time_s")?,
        }),
        _ => None,
    };
    Ok(EpdmsInputs { scene_type, past_states, human_trajectory, traffic_lights, frame })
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
