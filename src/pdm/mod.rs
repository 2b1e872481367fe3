//! NAVSIM's PDM Score (v1 PDMS, navsim v1.1 with nuplan-devkit v1.2) and the PDM-Closed planner, as a pure
//! library: no I/O besides [`case`], no global state, never panics on client data (run [`validate()`] first;
//! the scorer also copes with anything that passes it).
//!
//! Pipeline ([`score`], mirrors `navsim/evaluate/pdm_score.py: pdm_score`):
//! 1. two proposals: 0 = the reference (the cached PDM-Closed trajectory, or PDM-Closed run now when the
//!    scene has none), 1 = the plan; both resampled to 41 poses at 10 Hz ([`simulation::resample`]);
//! 2. each tracked by the LQR controller driving the kinematic bicycle ([`simulation`]);
//! 3. both scored on the simulated states ([`scoring`]) against the ground-truth observation (2 Hz → 10 Hz,
//!    [`observation`]), the centerline ([`path`]) and the drivable map; the plan's sub-scores are returned.
//!
//! The reference cases, scored by NAVSIM's own Python, and their format: `tests/data/pdms/`.
//!
//! NAVSIM behaviours reproduced on purpose (each verified against the shared cases):
//! - the LQR's velocity fit uses NAVSIM's `_make_banded_difference_matrix`, whose second slice assignment
//!   overwrites the +1 band: the "jerk" penalty is really λ·Σ a_j² (plus one difference term at the end);
//! - sampling times are `int((t + t0) * 1e6)` µs; with the cases' ego timestamp t0 = 1 s the 3.1 s sample is
//!   3 099 999 µs, which moves that reference pose by v·1 µs ([`START_TIME_US`]);
//! - all metrics run on the LQR/bicycle-simulated states, not on the planned poses;
//! - PDM-Closed: first-step IDM braking (the odd step copies the all-zero lead row 0), the path end as a
//!   stopped obstacle with rear length L/2, lead values leaking between the proposals of one path, state 0
//!   of its trajectory on the path (not at the ego pose) and kept as row 0 of the reference, only the
//!   starting lane's speed limit (15 m/s when none), ties to the lowest proposal index.

pub mod case;
pub mod closed;
pub mod epdms;
pub mod geometry;
pub mod observation;
pub mod path;
pub mod scoring;
pub mod simulation;
pub mod synthetic;
mod util;
pub mod validate;

#[cfg(test)]
mod tests;

use crate::scene::context::{EgoState, ScoringScene, Trajectory};
use geometry::P2;
use observation::Observation;
use observation::occupancy::DrivableMap;
use path::PdmPath;
use scoring::ProposalScore;

pub use util::principal_value;
pub use validate::validate;

/// The ego timestamp assumed for sampling (µs); see [`simulation::resample::CASE_START_TIME_US`].
pub const START_TIME_US: i64 = simulation::resample::CASE_START_TIME_US;

/// NAVSIM's 11-number state array `[x, y, heading, vx, vy, ax, ay, steering_angle, steering_rate,
/// yaw_rate, yaw_accel]` (rear axle, global frame; velocities and accelerations in the body frame).
pub type StateArray = [f64; 11];

/// Indices into a [`StateArray`] (`pdm_enums.py: StateIndex`).
pub mod si {
    /// x (m).
    pub const X: usize = 0;
    /// y (m).
    pub const Y: usize = 1;
    /// heading (rad).
    pub const HEADING: usize = 2;
    /// longitudinal velocity (m/s).
    pub const VX: usize = 3;
    /// lateral velocity (m/s).
    pub const VY: usize = 4;
    /// longitudinal acceleration (m/s²).
    pub const AX: usize = 5;
    /// lateral acceleration (m/s²).
    pub const AY: usize = 6;
    /// steering angle (rad).
    pub const STEERING: usize = 7;
    /// steering rate (rad/s).
    pub const STEERING_RATE: usize = 8;
    /// yaw rate (rad/s).
    pub const YAW_RATE: usize = 9;
    /// yaw acceleration (rad/s²).
    pub const YAW_ACCEL: usize = 10;
}

/// nuPlan Pacifica: front length (rear axle → front bumper, m).
pub const FRONT_LENGTH: f64 = 4.049;
/// nuPlan Pacifica: rear length (rear axle → rear bumper, m).
pub const REAR_LENGTH: f64 = 1.127;
/// nuPlan Pacifica: width (m).
pub const WIDTH: f64 = 1.1485 * 2.0;
/// nuPlan Pacifica: wheel base (m).
pub const WHEEL_BASE: f64 = 3.089;
/// Half the vehicle length (m).
pub const HALF_LENGTH: f64 = (FRONT_LENGTH + REAR_LENGTH) / 2.0;
/// Half the vehicle width (m).
pub const HALF_WIDTH: f64 = WIDTH / 2.0;
/// Rear axle → box centre (m).
pub const REAR_AXLE_TO_CENTER: f64 = HALF_LENGTH - REAR_LENGTH;

/// `translate_lon_and_lat`-built box corners FL, RL, RR, FR around `center`.
pub fn box_corners(center: P2, heading: f64, half_length: f64, half_width: f64) -> [P2; 4] {
    let half_pi = std::f64::consts::PI / 2.0;
    let (c, s) = (heading.cos(), heading.sin());
    let (cl, sl) = ((heading + half_pi).cos(), (heading + half_pi).sin());
    let t = |lon: f64, lat: f64| [center[0] + (lat * cl + lon * c), center[1] + (lat * sl + lon * s)];
    [t(half_length, half_width), t(-half_length, half_width), t(-half_length, -half_width), t(half_length, -half_width)]
}

/// `state_array_to_coords_array`: ego corners FL, RL, RR, FR and the box centre.
pub fn ego_coords(s: &StateArray) -> [P2; 5] {
    let h = s[si::HEADING];
    let center = [s[si::X] + REAR_AXLE_TO_CENTER * h.cos(), s[si::Y] + REAR_AXLE_TO_CENTER * h.sin()];
    let c = box_corners(center, h, HALF_LENGTH, HALF_WIDTH);
    [c[0], c[1], c[2], c[3], center]
}

/// `ego_state_to_state_array` of the initial ego state.
pub fn ego_state_array(e: &EgoState) -> StateArray {
    [
        e.x,
        e.y,
        e.heading,
        e.vx,
        e.vy,
        e.ax,
        e.ay,
        e.steering_angle,
        e.steering_rate,
        e.angular_velocity,
        e.angular_acceleration,
    ]
}

/// The metric a request scores with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Metric {
    /// NAVSIM v1's PDM Score.
    #[default]
    Pdms,
    /// NAVSIM v2's Extended PDM Score, with the release whose aggregation to reproduce.
    Epdms(epdms::NavsimVersion),
}

impl Metric {
    /// The metric's name as metrics and logs label it: `pdms` or `epdms`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pdms => "pdms",
            Self::Epdms(_) => "epdms",
        }
    }
}

/// Why a scene could not be scored.
#[derive(Debug, Clone, PartialEq)]
pub enum PdmError {
    /// Semantic validation failed (see [`validate()`]).
    Invalid(Vec<crate::scene::FieldViolation>),
    /// PDM-Closed could not build a centerline or route from the scene.
    NoRoute(String),
}

impl std::fmt::Display for PdmError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PdmError::Invalid(v) => {
                write!(f, "invalid scoring input: ")?;
                for (i, x) in v.iter().enumerate() {
                    if i > 0 {
                        write!(f, "; ")?;
                    }
                    write!(f, "{x}")?;
                }
                Ok(())
            }
            PdmError::NoRoute(s) => write!(f, "no route: {s}"),
        }
    }
}

impl std::error::Error for PdmError {}

/// The plan's PDM sub-scores, named (and serialised) exactly like NAVSIM's result columns.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PdmResult {
    /// NC ∈ {0, 0.5, 1}.
    pub no_at_fault_collisions: f64,
    /// DAC ∈ {0, 1}.
    pub drivable_area_compliance: f64,
    /// EP ∈ [0, 1].
    pub ego_progress: f64,
    /// TTC ∈ {0, 1}.
    pub time_to_collision_within_bound: f64,
    /// Comfort ∈ {0, 1}.
    pub comfort: f64,
    /// DDC ∈ {0, 0.5, 1} (reported, weight 0 in v1).
    pub driving_direction_compliance: f64,
    /// PDMS = NC·DAC·(5·EP + 5·TTC + 2·C)/12.
    pub score: f64,
    /// Intermediate values (simulated states, flags), for `--debug`; not part of the JSON object.
    #[serde(skip)]
    pub debug: Option<Box<PdmDebug>>,
}

/// Intermediate values of one scoring run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PdmDebug {
    /// Proposal 0 (the reference).
    pub reference: ProposalDebug,
    /// Proposal 1 (the plan).
    pub prediction: ProposalDebug,
    /// Whether PDM-Closed supplied the reference.
    pub reference_from_pdm_closed: bool,
}

/// One proposal's intermediate values.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ProposalDebug {
    /// The 41 resampled reference poses the tracker followed.
    pub reference_poses_10hz: Vec<[f64; 3]>,
    /// The 41 simulated state arrays.
    pub simulated_states_10hz: Vec<StateArray>,
    /// All metrics of the proposal.
    pub scores: ProposalScore,
}

impl PdmResult {
    /// The sub-scores as the JSON object NAVSIM's results use (exactly the `expected` keys).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }

    /// The sub-scores plus a `debug` object (both proposals' reference poses, simulated states, per-step
    /// ego-area flags, raw progress, comfort checks, first infraction steps), for `--debug`.
    pub fn to_debug_json(&self) -> serde_json::Value {
        let mut v = self.to_json();
        if let (Some(obj), Some(d)) = (v.as_object_mut(), &self.debug) {
            obj.insert("debug".into(), serde_json::to_value(d).unwrap_or(serde_json::Value::Null));
        }
        v
    }
}

/// Everything derived once per scene for scoring (the metric cache without the reference).
pub struct ScoringContext {
    /// Initial ego state array.
    pub initial: StateArray,
    /// Ground-truth observation.
    pub observation: Observation,
    /// Route centerline.
    pub centerline: PdmPath,
    /// Drivable map.
    pub map: DrivableMap,
    /// On-route lane ids.
    pub route_lane_ids: Vec<String>,
}

impl ScoringContext {
    /// Builds the context from a scene whose centerline and polygons are set (see [`closed::derive_map`]).
    pub fn new(scene: &ScoringScene) -> Self {
        Self {
            initial: ego_state_array(&scene.ego),
            observation: Observation::from_ground_truth(&scene.agents),
            centerline: PdmPath::new(scene.route.centerline.clone()),
            map: DrivableMap::new(&scene.polygons),
            route_lane_ids: scene.route.route_lane_ids.clone(),
        }
    }

    /// Simulates and scores the reference poses (proposal 0) and the plan's poses (proposal 1).
    pub fn score_references(
        &self,
        reference: &[[f64; 3]],
        plan: &[[f64; 3]],
    ) -> (Vec<Vec<StateArray>>, Vec<ProposalScore>) {
        let sims = vec![simulation::simulate(reference, &self.initial), simulation::simulate(plan, &self.initial)];
        let scores =
            scoring::score_proposals(&sims, &self.observation, &self.centerline, &self.route_lane_ids, &self.map);
        (sims, scores)
    }
}

/// Scores `plan` in `scene` as NAVSIM's `pdm_score` does. When `scene.reference` is `None`, PDM-Closed is
/// run on the scene and its 5 s trajectory (first 41 rows, row 0 kept on its path) is the reference; when
/// the scene has a lane graph and no centerline, the centerline / route lanes / drivable map are derived
/// as PDM-Closed derives them.
pub fn score(scene: &ScoringScene, plan: &Trajectory) -> Result<PdmResult, PdmError> {
    let violations = validate(scene, Some(plan));
    if !violations.is_empty() {
        return Err(PdmError::Invalid(violations));
    }
    let prepared = Prepared::new(scene)?;
    let (scene_ref, reference_poses, from_closed) =
        (prepared.scene(), prepared.reference_poses.clone(), prepared.from_closed);
    let ctx = ScoringContext::new(scene_ref);
    let plan_poses = simulation::resample::plan_reference(&scene_ref.ego, &plan.poses, START_TIME_US);
    let (sims, mut scores) = ctx.score_references(&reference_poses, &plan_poses);
    let pred = scores.pop().ok_or_else(|| PdmError::NoRoute("no proposals".into()))?;
    let refs = scores.pop().ok_or_else(|| PdmError::NoRoute("no proposals".into()))?;
    let mut sims = sims.into_iter();
    let (s0, s1) = (sims.next().unwrap_or_default(), sims.next().unwrap_or_default());
    Ok(PdmResult {
        no_at_fault_collisions: pred.no_at_fault_collisions,
        drivable_area_compliance: pred.drivable_area_compliance,
        ego_progress: pred.ego_progress,
        time_to_collision_within_bound: pred.time_to_collision_within_bound,
        comfort: pred.comfort,
        driving_direction_compliance: pred.driving_direction_compliance,
        score: pred.score,
        debug: Some(Box::new(PdmDebug {
            reference: ProposalDebug { reference_poses_10hz: reference_poses, simulated_states_10hz: s0, scores: refs },
            prediction: ProposalDebug { reference_poses_10hz: plan_poses, simulated_states_10hz: s1, scores: pred },
            reference_from_pdm_closed: from_closed,
        })),
    })
}

/// The reference `plan` is scored against in `scene` (proposal 0): the scene's own, or PDM-Closed's when it
/// has none, as the 41 poses at 10 Hz the tracker follows, global frame. For pictures of a scored plan.
pub fn reference_poses(scene: &ScoringScene) -> Result<Vec<[f64; 3]>, PdmError> {
    Ok(Prepared::new(scene)?.reference_poses)
}

/// A validated scene made ready for scoring: the map derived from the lane graph where needed and the
/// reference (proposal 0) resampled to the 41 poses the tracker follows.
pub(crate) struct Prepared<'a> {
    given: &'a ScoringScene,
    derived: Option<ScoringScene>,
    /// The reference's 41 poses.
    pub reference_poses: Vec<[f64; 3]>,
    /// Whether PDM-Closed supplied the reference.
    pub from_closed: bool,
}

impl<'a> Prepared<'a> {
    /// Derives what the scene lacks (see [`score`]).
    pub fn new(scene: &'a ScoringScene) -> Result<Self, PdmError> {
        Self::at(scene, START_TIME_US)
    }

    /// [`Prepared::new`] with the ego's timestamp `start_us` (µs), which decides the sample times' rounding.
    pub fn at(scene: &'a ScoringScene, start_us: i64) -> Result<Self, PdmError> {
        let derived = if closed::needs_derivation(scene) { Some(closed::derive_map(scene)?) } else { None };
        let s = derived.as_ref().unwrap_or(scene);
        let (reference_poses, from_closed) = match &s.reference {
            Some(r) => {
                (simulation::resample::rows_reference(&s.ego, &r.states, r.replace_first_with_ego, start_us), false)
            }
            None => {
                let p = closed::plan(s)?;
                let rows: Vec<[f64; 4]> = p.trajectory.iter().take(41).copied().collect();
                (simulation::resample::rows_reference(&s.ego, &rows, false, start_us), true)
            }
        };
        Ok(Self { given: scene, derived, reference_poses, from_closed })
    }

    /// The scene with its derived map.
    pub fn scene(&self) -> &ScoringScene {
        self.derived.as_ref().unwrap_or(self.given)
    }
}

/// NAVSIM's benchmark aggregation (`run_pdm_score.py`): the arithmetic mean of each column over the scenes
/// that scored (errors and non-finite scores are skipped, as NAVSIM's NaN rows are). `None` when none did.
pub fn average<'a, I>(results: I) -> Option<PdmResult>
where
    I: IntoIterator<Item = &'a Result<PdmResult, PdmError>>,
{
    let mut sum = [0.0f64; 7];
    let mut n = 0usize;
    for r in results.into_iter().flatten() {
        let v = [
            r.no_at_fault_collisions,
            r.drivable_area_compliance,
            r.ego_progress,
            r.time_to_collision_within_bound,
            r.comfort,
            r.driving_direction_compliance,
            r.score,
        ];
        if v.iter().all(|x| x.is_finite()) {
            for (s, x) in sum.iter_mut().zip(v) {
                *s += x;
            }
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let m = |i: usize| sum[i] / n as f64;
    Some(PdmResult {
        no_at_fault_collisions: m(0),
        drivable_area_compliance: m(1),
        ego_progress: m(2),
        time_to_collision_within_bound: m(3),
        comfort: m(4),
        driving_direction_compliance: m(5),
        score: m(6),
        debug: None,
    })
}
