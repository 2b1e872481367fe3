//! Loader for NAVSIM case files into the domain types; their format is written down in
//! `tests/data/pdms/SCHEMA.md`, `PDM_CLOSED.md` and `EPDMS.md`. `expected` and `debug` are not read. In PDMS
//! cases the reference's row 0 is replaced by the ego state; in PDM-Closed cases (with a `pdm_closed` key) it
//! is kept, as the real metric cache keeps it.
//!
//! The JSON is read by serde into the `Raw*` mirror types below, so a field of the wrong type is an error that
//! names its path (`route.speed_limit_mps: invalid type: string ...`), never silently skipped. Objects whose
//! keys are all documented (the ego state, past states, map polygons, the lane graph) refuse unknown keys, so a
//! misspelt optional key cannot fall back to its default; the rest tolerate the extra keys NAVSIM's exporter
//! writes (timings, notes, `states_10hz`).

use std::path::Path;

use serde::{Deserialize, Deserializer, de::IgnoredAny};

use crate::scene::context::{
    Agent, AgentKeyframe, AgentType, EgoState, EpdmsInputs, FrameId, GraphArea, GraphLane, GraphRoadblock, LaneGraph,
    MapLayer, MapPolygon, PastEgoState, ReferenceTrajectory, Route, SceneType, ScoringScene, TrafficLightStatus,
    Trajectory,
};

/// Why a case file could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseError(pub String);

impl std::fmt::Display for CaseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "bad NAVSIM case: {}", self.0)
    }
}

impl std::error::Error for CaseError {}

/// A case: the scene, and the plan under test if the file has one (a case that is only planned needs none).
#[derive(Debug, Clone)]
pub struct Case {
    /// Everything the scorer and PDM-Closed read.
    pub scene: ScoringScene,
    /// `trajectory.poses`, the plan to score.
    pub trajectory: Option<Trajectory>,
}

/// Reads and converts a case file that has a plan to score.
pub fn load(path: impl AsRef<Path>) -> Result<(ScoringScene, Trajectory), CaseError> {
    with_trajectory(load_case(path)?)
}

/// Reads and converts a case file, with or without a plan.
pub fn load_case(path: impl AsRef<Path>) -> Result<Case, CaseError> {
    let text =
        std::fs::read_to_string(path.as_ref()).map_err(|e| CaseError(format!("{}: {e}", path.as_ref().display())))?;
    parse(&text)
}

/// Converts a case with a plan to score from JSON text.
pub fn from_str(text: &str) -> Result<(ScoringScene, Trajectory), CaseError> {
    with_trajectory(parse(text)?)
}

fn with_trajectory(case: Case) -> Result<(ScoringScene, Trajectory), CaseError> {
    match case.trajectory {
        Some(t) => Ok((case.scene, t)),
        None => Err(CaseError("trajectory: missing (a case to score needs the plan under test)".into())),
    }
}

/// Converts a case from JSON text; errors name the field's path.
pub fn parse(text: &str) -> Result<Case, CaseError> {
    let mut de = serde_json::Deserializer::from_str(text);
    let raw: RawCase = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        CaseError(if path == "." { format!("JSON: {inner}") } else { format!("{path}: {inner}") })
    })?;
    de.end().map_err(|e| CaseError(format!("JSON: {e}")))?;
    Ok(raw.into_case())
}

// ---------------------------------------------------------------------------------------------------------------
// The file's shape.

#[derive(Deserialize)]
struct RawCase {
    ego_initial_state: RawEgo,
    map: Option<RawMap>,
    route: Option<RawRoute>,
    #[serde(default)]
    agents: Vec<RawAgent>,
    reference_trajectory: Option<RawReference>,
    trajectory: Option<RawPoses>,
    /// Present (not null) in PDM-Closed cases; its content is the expected output.
    pdm_closed: Option<IgnoredAny>,
    // NAVSIM v2 (EPDMS); every one optional, so a v1 case stays valid
    scene_type: Option<Named<SceneType>>,
    #[serde(default)]
    ego_past_states: Vec<RawPastState>,
    human_trajectory: Option<RawPoses>,
    traffic_lights: Option<RawTrafficLights>,
    token: Option<Id>,
    log_name: Option<String>,
    start_time_s: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEgo {
    x: f64,
    y: f64,
    heading: f64,
    vx: Option<f64>,
    vy: Option<f64>,
    ax: Option<f64>,
    ay: Option<f64>,
    steering_angle: Option<f64>,
    steering_rate: Option<f64>,
    angular_velocity: Option<f64>,
    angular_acceleration: Option<f64>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawMap {
    #[serde(default)]
    polygons: Vec<RawPolygon>,
    lane_graph: Option<RawLaneGraph>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPolygon {
    token: Id,
    layer: Named<MapLayer>,
    polygon: Vec<Row<2>>,
}

#[derive(Deserialize, Default)]
struct RawRoute {
    #[serde(default)]
    centerline: Vec<Row<3>>,
    #[serde(default)]
    route_lane_ids: Vec<Id>,
    speed_limit_mps: Option<f64>,
    #[serde(default)]
    roadblock_ids: Vec<Id>,
}

#[derive(Deserialize)]
struct RawAgent {
    token: Id,
    #[serde(rename = "type")]
    agent_type: Named<AgentType>,
    length: f64,
    width: f64,
    height: Option<f64>,
    keyframes_2hz: Vec<Option<Row<5>>>,
}

#[derive(Deserialize)]
struct RawReference {
    states_10hz: Vec<Row<4>>,
}

#[derive(Deserialize)]
struct RawPoses {
    poses: Vec<Row<3>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPastState {
    t: f64,
    x: f64,
    y: f64,
    heading: f64,
    vx: Option<f64>,
    vy: Option<f64>,
    ax: Option<f64>,
    ay: Option<f64>,
}

/// `{"keyframes_2hz": [...]}` (EPDMS cases) or a bare list of keyframes (PDM-Closed cases write `[]`); each
/// keyframe a list of `[lane_connector_id, is_red]`.
#[derive(Deserialize)]
#[serde(untagged)]
enum RawTrafficLights {
    Keyed { keyframes_2hz: Vec<Vec<(Id, Red)>> },
    Bare(Vec<Vec<(Id, Red)>>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLaneGraph {
    #[serde(default)]
    lanes: Vec<RawLane>,
    #[serde(default)]
    roadblocks: Vec<RawRoadblock>,
    #[serde(default)]
    intersections: Vec<RawArea>,
    #[serde(default)]
    carpark_areas: Vec<RawArea>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLane {
    id: Id,
    layer: Named<MapLayer>,
    roadblock_id: Id,
    speed_limit_mps: Option<f64>,
    #[serde(default)]
    polygon: Vec<Row<2>>,
    #[serde(default)]
    baseline_path: Vec<Row<3>>,
    #[serde(default)]
    incoming: Vec<Id>,
    #[serde(default)]
    outgoing: Vec<Id>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRoadblock {
    id: Id,
    layer: Named<MapLayer>,
    #[serde(default)]
    polygon: Vec<Row<2>>,
    #[serde(default)]
    lane_ids: Vec<Id>,
    #[serde(default)]
    incoming: Vec<Id>,
    #[serde(default)]
    outgoing: Vec<Id>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawArea {
    id: Id,
    #[serde(default)]
    polygon: Vec<Row<2>>,
}

// ---------------------------------------------------------------------------------------------------------------
// Leaf types.

/// An id: NAVSIM writes map ids as strings, some exporters as numbers.
#[derive(Deserialize)]
#[serde(untagged)]
enum Id {
    Text(String),
    Number(serde_json::Number),
}

impl From<Id> for String {
    fn from(id: Id) -> Self {
        match id {
            Id::Text(s) => s,
            Id::Number(n) => n.to_string(),
        }
    }
}

fn ids(v: Vec<Id>) -> Vec<String> {
    v.into_iter().map(String::from).collect()
}

/// A row of at least `N` numbers (extra columns are not read).
struct Row<const N: usize>([f64; N]);

impl<'de, const N: usize> Deserialize<'de> for Row<N> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        let Some(head) = v.get(..N) else {
            return Err(serde::de::Error::custom(format!("needs {N} numbers, has {}", v.len())));
        };
        let mut out = [0.0; N];
        out.copy_from_slice(head);
        Ok(Self(out))
    }
}

fn rows<const N: usize>(v: Vec<Row<N>>) -> Vec<[f64; N]> {
    v.into_iter().map(|r| r.0).collect()
}

/// A domain enum written by its NAVSIM name (`LANE`, `VEHICLE`, `ORIGINAL`).
struct Named<T>(T);

/// The enums a case names.
trait FromName: Sized {
    const WHAT: &'static str;
    fn from_name(name: &str) -> Option<Self>;
}

impl FromName for MapLayer {
    const WHAT: &'static str = "map layer";
    fn from_name(name: &str) -> Option<Self> {
        MapLayer::from_name(name)
    }
}

impl FromName for AgentType {
    const WHAT: &'static str = "agent type";
    fn from_name(name: &str) -> Option<Self> {
        AgentType::from_name(name)
    }
}

impl FromName for SceneType {
    const WHAT: &'static str = "scene type";
    fn from_name(name: &str) -> Option<Self> {
        SceneType::from_name(name)
    }
}

impl<'de, T: FromName> Deserialize<'de> for Named<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        T::from_name(&s).map(Named).ok_or_else(|| serde::de::Error::custom(format!("unknown {} {s:?}", T::WHAT)))
    }
}

/// A traffic light's state: a boolean, or 0/1.
struct Red(bool);

impl<'de> Deserialize<'de> for Red {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Flag {
            Bool(bool),
            Number(f64),
        }
        match Flag::deserialize(d)? {
            Flag::Bool(b) => Ok(Red(b)),
            Flag::Number(n) if n == 0.0 || n == 1.0 => Ok(Red(n == 1.0)),
            Flag::Number(n) => Err(serde::de::Error::custom(format!("is_red must be a boolean (or 0/1), got {n}"))),
        }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// Into the domain.

impl RawCase {
    fn into_case(self) -> Case {
        let e = self.ego_initial_state;
        let zero = |v: Option<f64>| v.unwrap_or(0.0);
        let ego = EgoState {
            x: e.x,
            y: e.y,
            heading: e.heading,
            vx: zero(e.vx),
            vy: zero(e.vy),
            ax: zero(e.ax),
            ay: zero(e.ay),
            steering_angle: zero(e.steering_angle),
            steering_rate: zero(e.steering_rate),
            angular_velocity: zero(e.angular_velocity),
            angular_acceleration: zero(e.angular_acceleration),
        };
        let map = self.map.unwrap_or_default();
        let polygons = map
            .polygons
            .into_iter()
            .map(|p| MapPolygon { token: p.token.into(), layer: p.layer.0, exterior: rows(p.polygon) })
            .collect();
        let r = self.route.unwrap_or_default();
        let route = Route {
            centerline: rows(r.centerline),
            route_lane_ids: ids(r.route_lane_ids),
            speed_limit_mps: r.speed_limit_mps,
            roadblock_ids: ids(r.roadblock_ids),
        };
        let agents = self
            .agents
            .into_iter()
            .map(|a| Agent {
                token: a.token.into(),
                agent_type: a.agent_type.0,
                length: a.length,
                width: a.width,
                height: zero(a.height),
                keyframes: a
                    .keyframes_2hz
                    .into_iter()
                    .map(|k| k.map(|Row([x, y, heading, vx, vy])| AgentKeyframe { x, y, heading, vx, vy }))
                    .collect(),
            })
            .collect();
        let reference = self.reference_trajectory.map(|rt| ReferenceTrajectory {
            states: rows(rt.states_10hz),
            replace_first_with_ego: self.pdm_closed.is_none(),
        });
        let past_states = self
            .ego_past_states
            .into_iter()
            .map(|p| PastEgoState {
                t: p.t,
                x: p.x,
                y: p.y,
                heading: p.heading,
                vx: zero(p.vx),
                vy: zero(p.vy),
                ax: zero(p.ax),
                ay: zero(p.ay),
            })
            .collect();
        let keyframes = match self.traffic_lights {
            None => Vec::new(),
            Some(RawTrafficLights::Keyed { keyframes_2hz: k } | RawTrafficLights::Bare(k)) => k,
        };
        let traffic_lights = keyframes
            .into_iter()
            .map(|frame| {
                frame
                    .into_iter()
                    .map(|(id, red)| TrafficLightStatus { lane_connector_id: id.into(), is_red: red.0 })
                    .collect()
            })
            .collect();
        let frame = match (self.log_name, self.start_time_s) {
            (Some(log_name), Some(start_time_s)) => {
                Some(FrameId { token: self.token.map(String::from).unwrap_or_default(), log_name, start_time_s })
            }
            _ => None,
        };
        let epdms = EpdmsInputs {
            scene_type: self.scene_type.map(|s| s.0).unwrap_or_default(),
            past_states,
            human_trajectory: self.human_trajectory.map(|h| Trajectory { poses: rows(h.poses) }),
            traffic_lights,
            frame,
        };
        let scene = ScoringScene {
            ego,
            polygons,
            lane_graph: map.lane_graph.map(RawLaneGraph::into_graph),
            route,
            agents,
            reference,
            epdms,
        };
        Case { scene, trajectory: self.trajectory.map(|t| Trajectory { poses: rows(t.poses) }) }
    }
}

impl RawLaneGraph {
    fn into_graph(self) -> LaneGraph {
        let areas = |v: Vec<RawArea>| -> Vec<GraphArea> {
            v.into_iter().map(|a| GraphArea { id: a.id.into(), polygon: rows(a.polygon) }).collect()
        };
        LaneGraph {
            lanes: self
                .lanes
                .into_iter()
                .map(|l| GraphLane {
                    id: l.id.into(),
                    layer: l.layer.0,
                    roadblock_id: l.roadblock_id.into(),
                    speed_limit_mps: l.speed_limit_mps,
                    polygon: rows(l.polygon),
                    baseline_path: rows(l.baseline_path),
                    incoming: ids(l.incoming),
                    outgoing: ids(l.outgoing),
                })
                .collect(),
            roadblocks: self
                .roadblocks
                .into_iter()
                .map(|b| GraphRoadblock {
                    id: b.id.into(),
                    layer: b.layer.0,
                    polygon: rows(b.polygon),
                    lane_ids: ids(b.lane_ids),
                    incoming: ids(b.incoming),
                    outgoing: ids(b.outgoing),
                })
                .collect(),
            intersections: areas(self.intersections),
            carpark_areas: areas(self.carpark_areas),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0},
        "trajectory": {"poses": [[1, 0, 0]]}}"#;

    fn error(text: &str) -> String {
        parse(text).unwrap_err().0
    }

    #[test]
    fn a_minimal_case_loads_with_defaults() {
        let (scene, plan) = from_str(MINIMAL).unwrap();
        assert_eq!(plan.poses, vec![[1.0, 0.0, 0.0]]);
        assert!(scene.polygons.is_empty() && scene.agents.is_empty() && scene.reference.is_none());
        assert_eq!(scene.route.speed_limit_mps, None);
    }

    #[test]
    fn a_planning_case_needs_no_trajectory() {
        let case = parse(r#"{"ego_initial_state": {"x": 1, "y": 2, "heading": 0}}"#).unwrap();
        assert!(case.trajectory.is_none());
        assert_eq!(case.scene.ego.y, 2.0);
        let e = from_str(r#"{"ego_initial_state": {"x": 1, "y": 2, "heading": 0}}"#).unwrap_err().0;
        assert!(e.starts_with("trajectory: missing"), "{e}");
    }

    #[test]
    fn every_bad_field_is_named() {
        let with = |extra: &str| format!(r#"{{"ego_initial_state": {{"x": 0, "y": 0, "heading": 0}}, {extra}}}"#);
        let cases = [
            (with(r#""route": {"speed_limit_mps": "fast"}"#), "route.speed_limit_mps: invalid type: string"),
            (with(r#""route": {"centerline": [[0, 0]]}"#), "route.centerline[0]: needs 3 numbers, has 2"),
            (
                with(r#""map": {"polygons": [{"token": "a", "layer": "LANES", "polygon": []}]}"#),
                "map.polygons[0].layer: unknown map layer \"LANES\"",
            ),
            (
                with(r#""agents": [{"token": "a", "type": "CAR", "length": 1, "width": 1, "keyframes_2hz": []}]}"#),
                "agents[0].type: unknown agent type \"CAR\"",
            ),
            (with(r#""scene_type": "REAL""#), "scene_type: unknown scene type \"REAL\""),
            (with(r#""ego_past_states": [{"t": 0, "x": 0, "y": 0}]"#), "ego_past_states[0]: missing field `heading`"),
            (with(r#""trajectory": {"poses": [[0, 0, "north"]]}"#), "trajectory.poses[0][2]: invalid type: string"),
        ];
        for (text, want) in cases {
            let e = error(&text);
            assert!(e.starts_with(want), "{text}\n  got {e}\n  want {want}");
        }
        assert!(error(r#"{"ego_initial_state": {"x": 0, "y": 0}}"#).starts_with("ego_initial_state: missing field"));
        assert!(error(r#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0, "vX": 1}}"#).contains("unknown field"));
        assert!(error(&format!("{MINIMAL} trailing")).starts_with("JSON: trailing characters"));
        assert!(error("[1, 2]").contains("invalid type"), "{}", error("[1, 2]"));
    }

    #[test]
    fn ids_may_be_numbers_and_lights_booleans_or_bits() {
        let text = r#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0},
            "route": {"route_lane_ids": ["a", 7], "speed_limit_mps": null},
            "traffic_lights": {"keyframes_2hz": [[["lc", true], [12, 0]]]}}"#;
        let scene = parse(text).unwrap().scene;
        assert_eq!(scene.route.route_lane_ids, ["a", "7"]);
        let lights = &scene.epdms.traffic_lights[0];
        assert_eq!((lights[0].lane_connector_id.as_str(), lights[0].is_red), ("lc", true));
        assert_eq!((lights[1].lane_connector_id.as_str(), lights[1].is_red), ("12", false));
        let bare = r#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0}, "traffic_lights": []}"#;
        assert!(parse(bare).unwrap().scene.epdms.traffic_lights.is_empty());
        let bad = r#"{"ego_initial_state": {"x": 0, "y": 0, "heading": 0}, "traffic_lights": [[["lc", 2]]]}"#;
        assert!(error(bad).starts_with("traffic_lights"), "{}", error(bad));
    }
}
