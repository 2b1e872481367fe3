//! The scoring context of a scene (the wire's `ScoringContext`): what NAVSIM's PDM scorer and PDM-Closed read.
//!
//! Plain data, already validated by whoever built it (the API layer or the NAVSIM case loader).
//! Units: m, s, rad, m/s, m/s². Global map frame unless a field says otherwise.

/// The ego's initial state at t = 0, at the rear axle, in the global frame (NAVSIM's 11-number state
/// without the time and the first two, which are the pose).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoState {
    /// Rear-axle x (m, global).
    pub x: f64,
    /// Rear-axle y (m, global).
    pub y: f64,
    /// Heading (rad, global).
    pub heading: f64,
    /// Longitudinal velocity in the body frame (m/s).
    pub vx: f64,
    /// Lateral velocity in the body frame (m/s).
    pub vy: f64,
    /// Longitudinal acceleration in the body frame (m/s²).
    pub ax: f64,
    /// Lateral acceleration in the body frame (m/s²).
    pub ay: f64,
    /// Front-wheel steering angle (rad).
    pub steering_angle: f64,
    /// Steering rate (rad/s).
    pub steering_rate: f64,
    /// Yaw rate (rad/s).
    pub angular_velocity: f64,
    /// Yaw acceleration (rad/s²).
    pub angular_acceleration: f64,
}

impl EgoState {
    /// Every field with its name, for checks that treat them alike (all must be finite).
    pub fn named_fields(&self) -> [(&'static str, f64); 11] {
        [
            ("x", self.x),
            ("y", self.y),
            ("heading", self.heading),
            ("vx", self.vx),
            ("vy", self.vy),
            ("ax", self.ax),
            ("ay", self.ay),
            ("steering_angle", self.steering_angle),
            ("steering_rate", self.steering_rate),
            ("angular_velocity", self.angular_velocity),
            ("angular_acceleration", self.angular_acceleration),
        ]
    }
}

/// A pose: x (m), y (m), heading (rad).
pub type Pose = [f64; 3];

/// The map layers a scene may carry. Only ROADBLOCK, LANE, LANE_CONNECTOR, INTERSECTION and CARPARK_AREA
/// count as drivable area for NAVSIM's DAC.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MapLayer {
    /// nuPlan roadblock.
    Roadblock,
    /// nuPlan roadblock connector (not part of NAVSIM's drivable map).
    RoadblockConnector,
    /// A lane.
    Lane,
    /// A lane connector (through an intersection).
    LaneConnector,
    /// An intersection area.
    Intersection,
    /// A car park.
    CarparkArea,
    /// A crosswalk (not drivable area).
    Crosswalk,
    /// A walkway (not drivable area).
    Walkway,
    /// A stop line (not drivable area).
    StopLine,
}

impl MapLayer {
    /// Parses NAVSIM's upper-case layer name (`"LANE_CONNECTOR"`).
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "ROADBLOCK" => Self::Roadblock,
            "ROADBLOCK_CONNECTOR" => Self::RoadblockConnector,
            "LANE" => Self::Lane,
            "LANE_CONNECTOR" => Self::LaneConnector,
            "INTERSECTION" => Self::Intersection,
            "CARPARK_AREA" => Self::CarparkArea,
            "CROSSWALK" => Self::Crosswalk,
            "WALKWAY" => Self::Walkway,
            "STOP_LINE" => Self::StopLine,
            _ => return None,
        })
    }

    /// NAVSIM's upper-case name of the layer.
    pub fn name(self) -> &'static str {
        match self {
            Self::Roadblock => "ROADBLOCK",
            Self::RoadblockConnector => "ROADBLOCK_CONNECTOR",
            Self::Lane => "LANE",
            Self::LaneConnector => "LANE_CONNECTOR",
            Self::Intersection => "INTERSECTION",
            Self::CarparkArea => "CARPARK_AREA",
            Self::Crosswalk => "CROSSWALK",
            Self::Walkway => "WALKWAY",
            Self::StopLine => "STOP_LINE",
        }
    }

    /// Whether NAVSIM's drivable-area check counts this layer.
    pub fn is_drivable(self) -> bool {
        matches!(self, Self::Roadblock | Self::Lane | Self::LaneConnector | Self::Intersection | Self::CarparkArea)
    }
}

/// One map polygon (open ring: the first point is not repeated at the end).
#[derive(Debug, Clone, PartialEq)]
pub struct MapPolygon {
    /// The map object's id (lane ids are matched against [`Route::route_lane_ids`]).
    pub token: String,
    /// Its layer.
    pub layer: MapLayer,
    /// Exterior ring, [x, y] in m.
    pub exterior: Vec<[f64; 2]>,
}

/// A lane or lane connector of NAVSIM's lane graph (for deriving the centerline as PDM-Closed does).
#[derive(Debug, Clone, PartialEq)]
pub struct GraphLane {
    /// Lane id.
    pub id: String,
    /// `Lane` or `LaneConnector`.
    pub layer: MapLayer,
    /// The roadblock (or roadblock connector) this lane belongs to.
    pub roadblock_id: String,
    /// Speed limit (m/s), if the map has one.
    pub speed_limit_mps: Option<f64>,
    /// Lane polygon (open ring).
    pub polygon: Vec<[f64; 2]>,
    /// Baseline path in driving direction, [x, y, heading].
    pub baseline_path: Vec<Pose>,
    /// Ids of the lanes that lead into this one.
    pub incoming: Vec<String>,
    /// Ids of the lanes this one leads to.
    pub outgoing: Vec<String>,
}

/// A roadblock or roadblock connector of the lane graph.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphRoadblock {
    /// Roadblock id.
    pub id: String,
    /// `Roadblock` or `RoadblockConnector`.
    pub layer: MapLayer,
    /// Polygon (open ring).
    pub polygon: Vec<[f64; 2]>,
    /// Interior lane ids, in order.
    pub lane_ids: Vec<String>,
    /// Roadblocks that lead into this one.
    pub incoming: Vec<String>,
    /// Roadblocks this one leads to.
    pub outgoing: Vec<String>,
}

/// An area of the lane graph with only an id and a polygon (intersections, car parks).
#[derive(Debug, Clone, PartialEq)]
pub struct GraphArea {
    /// Area id.
    pub id: String,
    /// Polygon (open ring).
    pub polygon: Vec<[f64; 2]>,
}

/// NAVSIM's lane graph, as `map.lane_graph` in the PDM-Closed case files.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LaneGraph {
    /// Lanes and lane connectors.
    pub lanes: Vec<GraphLane>,
    /// Roadblocks and roadblock connectors.
    pub roadblocks: Vec<GraphRoadblock>,
    /// Intersections.
    pub intersections: Vec<GraphArea>,
    /// Car parks.
    pub carpark_areas: Vec<GraphArea>,
}

/// The route the ego should follow.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Route {
    /// Route centerline, [x, y, heading]; EP projects onto its x, y polyline. May be empty when a lane graph
    /// and roadblock ids are given (it is then derived as PDM-Closed derives it).
    pub centerline: Vec<Pose>,
    /// Ids of the on-route LANE / LANE_CONNECTOR polygons.
    pub route_lane_ids: Vec<String>,
    /// Speed limit on the route (m/s); `None` means NAVSIM's 15 m/s fallback.
    pub speed_limit_mps: Option<f64>,
    /// Route roadblock ids as the scenario gives them (for the lane-graph path).
    pub roadblock_ids: Vec<String>,
}

/// The kinds of other agents NAVSIM distinguishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AgentType {
    /// Cars, trucks, buses.
    Vehicle,
    /// Pedestrians.
    Pedestrian,
    /// Bicycles.
    Bicycle,
    /// Traffic cones (static).
    TrafficCone,
    /// Barriers (static).
    Barrier,
    /// Construction-zone signs (static).
    CzoneSign,
    /// Anything else (static).
    GenericObject,
}

impl AgentType {
    /// Parses NAVSIM's upper-case type name (`"TRAFFIC_CONE"`).
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "VEHICLE" => Self::Vehicle,
            "PEDESTRIAN" => Self::Pedestrian,
            "BICYCLE" => Self::Bicycle,
            "TRAFFIC_CONE" => Self::TrafficCone,
            "BARRIER" => Self::Barrier,
            "CZONE_SIGN" => Self::CzoneSign,
            "GENERIC_OBJECT" => Self::GenericObject,
            _ => return None,
        })
    }

    /// NAVSIM's upper-case name of the type.
    pub fn name(self) -> &'static str {
        match self {
            Self::Vehicle => "VEHICLE",
            Self::Pedestrian => "PEDESTRIAN",
            Self::Bicycle => "BICYCLE",
            Self::TrafficCone => "TRAFFIC_CONE",
            Self::Barrier => "BARRIER",
            Self::CzoneSign => "CZONE_SIGN",
            Self::GenericObject => "GENERIC_OBJECT",
        }
    }

    /// Static objects (cones, barriers, signs, generic objects).
    pub fn is_static(self) -> bool {
        matches!(self, Self::TrafficCone | Self::Barrier | Self::CzoneSign | Self::GenericObject)
    }
}

/// One observation of an agent: box centre (m, global), heading (rad), global velocity (m/s).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AgentKeyframe {
    /// Box centre x (m).
    pub x: f64,
    /// Box centre y (m).
    pub y: f64,
    /// Heading (rad).
    pub heading: f64,
    /// Global velocity x (m/s).
    pub vx: f64,
    /// Global velocity y (m/s).
    pub vy: f64,
}

/// Number of 2 Hz keyframes per agent: t = 0, 0.5, ..., 5.0 s.
pub const AGENT_KEYFRAMES: usize = 11;

/// Another traffic participant with its ground-truth future.
#[derive(Debug, Clone, PartialEq)]
pub struct Agent {
    /// Track token (stable across keyframes).
    pub token: String,
    /// Its type.
    pub agent_type: AgentType,
    /// Box length (m).
    pub length: f64,
    /// Box width (m).
    pub width: f64,
    /// Box height (m).
    pub height: f64,
    /// [`AGENT_KEYFRAMES`] keyframes at 2 Hz from t = 0; `None` where the agent is not observed.
    pub keyframes: Vec<Option<AgentKeyframe>>,
}

/// A reference trajectory (proposal 0, the EP normaliser): 41 rows [t, x, y, heading], t = 0..4 s at 10 Hz,
/// global rear axle.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceTrajectory {
    /// The rows.
    pub states: Vec<[f64; 4]>,
    /// Whether row 0 is replaced by the ego's initial state (NAVSIM's PDMS cases) or kept as given (a
    /// trajectory cached by PDM-Closed, whose row 0 lies on its path).
    pub replace_first_with_ego: bool,
}

/// Everything the scorer needs besides the plan.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoringScene {
    /// Ego state at t = 0.
    pub ego: EgoState,
    /// Map polygons by layer.
    pub polygons: Vec<MapPolygon>,
    /// Lane graph, when the client sends one (PDM-Closed then derives the centerline from it).
    pub lane_graph: Option<LaneGraph>,
    /// The route.
    pub route: Route,
    /// Other agents.
    pub agents: Vec<Agent>,
    /// Reference trajectory; `None` means PDM-Closed supplies it.
    pub reference: Option<ReferenceTrajectory>,
    /// What NAVSIM v2's EPDMS reads beyond the v1 scene (empty for a v1-only scene).
    pub epdms: EpdmsInputs,
}

/// NAVSIM v2's frame types: the human-penalty filter runs only for logged (`Original`) frames, and only
/// those are paired into two-frame extended comfort.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SceneType {
    /// A logged frame.
    #[default]
    Original,
    /// A synthetic frame (navhard's second stage).
    Synthetic,
}

impl SceneType {
    /// Parses NAVSIM's name (`"ORIGINAL"`, `"SYNTHETIC"`).
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "ORIGINAL" => Some(Self::Original),
            "SYNTHETIC" => Some(Self::Synthetic),
            _ => None,
        }
    }

    /// NAVSIM's upper-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Original => "ORIGINAL",
            Self::Synthetic => "SYNTHETIC",
        }
    }
}

/// A logged past ego state (rear axle, global pose; body-frame velocity and acceleration). Steering and
/// yaw rate are 0, as NAVSIM's ego-status conversion sets them.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PastEgoState {
    /// Time relative to the frame (s, negative).
    pub t: f64,
    /// Rear-axle x (m).
    pub x: f64,
    /// Rear-axle y (m).
    pub y: f64,
    /// Heading (rad).
    pub heading: f64,
    /// Longitudinal velocity (m/s).
    pub vx: f64,
    /// Lateral velocity (m/s).
    pub vy: f64,
    /// Longitudinal acceleration (m/s²).
    pub ax: f64,
    /// Lateral acceleration (m/s²).
    pub ay: f64,
}

/// One traffic light's status at one keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficLightStatus {
    /// The lane connector the light governs (matched against [`Route::route_lane_ids`] and the map polygons).
    pub lane_connector_id: String,
    /// Red (only red lights count).
    pub is_red: bool,
}

/// Which frame of which log a scene is: frames of one log at most 0.55 s apart are adjacent, and the later
/// one gets two-frame extended comfort.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameId {
    /// The frame's token.
    pub token: String,
    /// The log it belongs to.
    pub log_name: String,
    /// Its start time in the log (s).
    pub start_time_s: f64,
}

/// The frame before this one in the same log, as a client sends it for two-frame extended comfort: the
/// scorer simulates its plan from its initial state as it did when scoring that frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PreviousFrame {
    /// That frame's initial ego state.
    pub ego: EgoState,
    /// That frame's plan.
    pub trajectory: Trajectory,
    /// That frame's start time in the log (s).
    pub start_time_s: f64,
}

/// Number of traffic-light keyframes EPDMS reads: t = 0, 0.5, ..., 4.0 s.
pub const TRAFFIC_LIGHT_KEYFRAMES: usize = 9;

/// The inputs only NAVSIM v2's EPDMS reads.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct EpdmsInputs {
    /// Logged or synthetic frame.
    pub scene_type: SceneType,
    /// Logged past ego states before t = 0 (NAVSIM: t = −1.5, −1.0, −0.5 s), oldest first; with the initial
    /// state they form the history of history comfort. Empty: history comfort is 1, as NAVSIM scores a
    /// proposal without a past.
    pub past_states: Vec<PastEgoState>,
    /// The logged expert's 8 poses (plan frame), for the human-penalty filter; `None` skips the filter.
    pub human_trajectory: Option<Trajectory>,
    /// Traffic-light statuses per 2 Hz keyframe from t = 0 (up to [`TRAFFIC_LIGHT_KEYFRAMES`]); step k of
    /// the 10 Hz simulation reads keyframe k / 5. Missing keyframes mean no red light.
    pub traffic_lights: Vec<Vec<TrafficLightStatus>>,
    /// The frame's place in its log, for pairing adjacent frames; `None`: an isolated frame.
    pub frame: Option<FrameId>,
}

/// A plan: 8 poses at t = 0.5 .. 4.0 s in the frame of the ego's rear axle at t = 0 (x forward, y left).
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The poses, [x, y, heading].
    pub poses: Vec<Pose>,
}

/// Number of poses in a plan (4 s at 2 Hz).
pub const PLAN_POSES: usize = 8;
/// Time between plan poses (s).
pub const PLAN_INTERVAL_S: f64 = 0.5;
