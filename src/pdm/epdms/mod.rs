//! NAVSIM v2's Extended PDM Score (EPDMS), navtest's one-stage path, beside the v1 PDMS and sharing its
//! simulation (`navsim/evaluate/pdm_score.py` and `planning/script/run_pdm_score_one_stage.py`):
//!
//! 1. per frame ([`score_frame`]): the reference and the plan resampled, tracked and simulated as in v1; the
//!    ground-truth agents up to 4 s with every agent that overlaps the ego at t = 0 removed (the log-replay
//!    policy); both scored by the v2 scorer ([`scoring::epdms`]) with the red lights and the history-padded
//!    states; then, for logged (`ORIGINAL`) frames with an expert trajectory, the human-penalty filter: the
//!    expert simulated and scored alone, and every sub-score that is exactly 0 for it set to 1 for the plan;
//! 2. per batch ([`score_batch`]): logged frames of one log whose start times are at most 0.55 s apart are
//!    adjacent, and the later one gets two-frame extended comfort (EC) against the earlier one's simulated
//!    states;
//! 3. EPDMS = NC·DAC·DDC·TLC · (5·EP + 5·TTC + 2·LK + 2·HC + 2·EC) / 16, EC's weight removed (÷ 14) where a
//!    frame has no predecessor.
//!
//! The NAVSIM release is an explicit choice ([`NavsimVersion`]): v2.2 rebuilds the product and the weighted
//! metrics after the human filter, v2.1.2 relabels the sub-scores but keeps the pre-filter EPDMS.

#[cfg(test)]
mod tests;

use super::observation::Observation;
use super::observation::occupancy::DrivableMap;
use super::observation::traffic_lights::RedLights;
use super::path::PdmPath;
use super::scoring::comfort::{ExtendedComfort, extended_comfort};
pub use super::scoring::epdms::EpdmsSubScores;
use super::scoring::epdms::{EpdmsProposalScore, ScoringInputs, WEIGHTS, score_proposals, weighted_average};
use super::simulation::resample::{history_states, plan_reference};
use super::{PdmError, Prepared, START_TIME_US, StateArray, ego_state_array, simulation, validate};
use crate::scene::context::{FrameId, PreviousFrame, SceneType, ScoringScene, Trajectory};

/// Frames of one log at most this far apart (s) are adjacent (`infer_start_adjacent_mapping`).
pub const ADJACENT_FRAME_GAP_S: f64 = 0.55;
/// The simulation's step (s).
const STEP_S: f64 = 0.1;
/// Largest frame start time accepted (s): Unix times in seconds fit, and so does their microsecond count in
/// an f64 without rounding.
pub const MAX_START_TIME_S: f64 = 9e9;

/// Which NAVSIM v2 release's aggregation to reproduce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NavsimVersion {
    /// navsim v2.2 (and `main`): after the human filter, the product and the weighted metrics are rebuilt,
    /// so EPDMS reflects the rescue.
    #[default]
    V2_2,
    /// navsim v2.1.2: the filter relabels the sub-scores only; EPDMS keeps its pre-filter value.
    V2_1_2,
}

impl NavsimVersion {
    /// Parses `2.2` / `v2.2` / `2.1.2` / `v2.1.2`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name.trim_start_matches('v') {
            "2.2" => Some(Self::V2_2),
            "2.1.2" => Some(Self::V2_1_2),
            _ => None,
        }
    }

    /// The release name (`2.2`, `2.1.2`).
    pub fn name(self) -> &'static str {
        match self {
            Self::V2_2 => "2.2",
            Self::V2_1_2 => "2.1.2",
        }
    }
}

/// The plan's EPDMS sub-scores, named (and serialised) exactly like NAVSIM's result columns.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpdmsResult {
    /// NC, DAC, DDC, TLC, EP, TTC, LK, HC.
    #[serde(flatten)]
    pub sub: EpdmsSubScores,
    /// EC ∈ {0, 1}; `None` when the frame has no predecessor (its weight is then removed).
    pub two_frame_extended_comfort: Option<f64>,
    /// EPDMS.
    pub epdms: f64,
}

impl EpdmsResult {
    /// The sub-scores as the JSON object of NAVSIM's results (exactly the cases' `expected` keys).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
}

/// One frame scored on its own: everything EPDMS needs but extended comfort.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameScore {
    /// The plan's sub-scores after the human filter (the columns NAVSIM reports).
    pub plan: EpdmsProposalScore,
    /// The product the final EPDMS multiplies by (rebuilt after the filter in v2.2, pre-filter in v2.1.2).
    pub multiplicative_metrics_prod: f64,
    /// EP, TTC, LK, HC as the final EPDMS weighs them (same rule).
    pub weighted_metrics: [f64; 4],
    /// The plan's 41 simulated states (EC compares them across frames).
    pub simulated_states: Vec<StateArray>,
    /// Where the frame sits in its log.
    pub frame: Option<FrameId>,
    /// Logged or synthetic.
    pub scene_type: SceneType,
    /// Intermediate values, for `--debug`.
    pub debug: Box<FrameDebug>,
}

/// Intermediate values of one frame.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FrameDebug {
    /// The reference proposal's scores.
    pub reference: EpdmsProposalScore,
    /// The plan's scores before the human filter.
    pub prediction_before_human_filter: EpdmsProposalScore,
    /// The expert's scores (when the filter ran).
    pub human: Option<EpdmsProposalScore>,
    /// The reference's simulated states.
    pub reference_states_10hz: Vec<StateArray>,
    /// The expert's simulated states (when the filter ran).
    pub human_states_10hz: Option<Vec<StateArray>>,
    /// The interpolated past states history comfort put before the plan.
    pub history_states_10hz: Vec<StateArray>,
    /// Whether PDM-Closed supplied the reference.
    pub reference_from_pdm_closed: bool,
}

impl FrameScore {
    /// The frame's EPDMS with extended comfort `ec` (`None`: weight removed), as `compute_final_scores`.
    pub fn finish(&self, ec: Option<f64>) -> EpdmsResult {
        let [ep, ttc, lk, hc] = self.weighted_metrics;
        let (metrics, weights) = match ec {
            Some(e) => ([ep, ttc, lk, hc, e], WEIGHTS),
            None => ([ep, ttc, lk, hc, 0.0], [WEIGHTS[0], WEIGHTS[1], WEIGHTS[2], WEIGHTS[3], 0.0]),
        };
        EpdmsResult {
            sub: self.plan.sub,
            two_frame_extended_comfort: ec,
            epdms: self.multiplicative_metrics_prod * weighted_average(&metrics, &weights),
        }
    }
}

/// The agents, route and map of one frame as the v2 scorer reads them.
struct FrameContext {
    initial: StateArray,
    observation: Observation,
    centerline: PdmPath,
    map: DrivableMap,
    red_lights: RedLights,
    history: Vec<StateArray>,
}

impl FrameContext {
    fn new(scene: &ScoringScene) -> Self {
        Self {
            initial: ego_state_array(&scene.ego),
            observation: Observation::from_ground_truth_v2(&scene.agents).without_overlapping_ego(&scene.ego),
            centerline: PdmPath::new(scene.route.centerline.clone()),
            map: DrivableMap::new(&scene.polygons),
            red_lights: RedLights::new(&scene.epdms.traffic_lights, &scene.polygons, &scene.route.route_lane_ids),
            history: history_states(&scene.ego, &scene.epdms.past_states),
        }
    }

    fn inputs<'a>(&'a self, scene: &'a ScoringScene, with_history: bool) -> ScoringInputs<'a> {
        ScoringInputs {
            observation: &self.observation,
            centerline: &self.centerline,
            route_lane_ids: &scene.route.route_lane_ids,
            map: &self.map,
            red_lights: &self.red_lights,
            history: (with_history && !self.history.is_empty()).then_some(self.history.as_slice()),
        }
    }
}

/// Scores one frame (steps 1 of the module doc): validation, reference, simulation, v2 scoring, human filter.
pub fn score_frame(scene: &ScoringScene, plan: &Trajectory, version: NavsimVersion) -> Result<FrameScore, PdmError> {
    let violations = validate(scene, Some(plan));
    if !violations.is_empty() {
        return Err(PdmError::Invalid(violations));
    }
    let start_us = frame_start_us(scene);
    let prepared = Prepared::at(scene, start_us)?;
    let s = prepared.scene();
    let ctx = FrameContext::new(s);
    let plan_poses = plan_reference(&s.ego, &plan.poses, start_us);
    let sims = vec![
        simulation::simulate(&prepared.reference_poses, &ctx.initial),
        simulation::simulate(&plan_poses, &ctx.initial),
    ];
    let mut scores = score_proposals(&sims, &ctx.inputs(s, true)).into_iter();
    let (Some(reference), Some(before)) = (scores.next(), scores.next()) else {
        return Err(PdmError::NoRoute("no proposals".into()));
    };
    let mut after = before.clone();
    let mut multiplicative = before.multiplicative_metrics_prod;
    let mut weighted = before.weighted_metrics();
    let mut human_debug = None;
    if let (SceneType::Original, Some(human)) = (s.epdms.scene_type, &s.epdms.human_trajectory) {
        let human_poses = plan_reference(&s.ego, &human.poses, start_us);
        let human_states = simulation::simulate(&human_poses, &ctx.initial);
        let h = score_proposals(std::slice::from_ref(&human_states), &ctx.inputs(s, false))
            .pop()
            .ok_or_else(|| PdmError::NoRoute("no human proposal".into()))?;
        if apply_human_filter(&mut after, &h) && version == NavsimVersion::V2_2 {
            let a = &after.sub;
            multiplicative = a.no_at_fault_collisions
                * a.drivable_area_compliance
                * a.driving_direction_compliance
                * a.traffic_light_compliance;
            weighted = after.weighted_metrics();
        }
        human_debug = Some((h, human_states));
    }
    let mut sims = sims.into_iter();
    let reference_states = sims.next().unwrap_or_default();
    let simulated_states = sims.next().unwrap_or_default();
    let (human, human_states_10hz) = human_debug.map_or((None, None), |(h, st)| (Some(h), Some(st)));
    Ok(FrameScore {
        plan: after,
        multiplicative_metrics_prod: multiplicative,
        weighted_metrics: weighted,
        simulated_states,
        frame: s.epdms.frame.clone(),
        scene_type: s.epdms.scene_type,
        debug: Box::new(FrameDebug {
            reference,
            prediction_before_human_filter: before,
            human,
            reference_states_10hz: reference_states,
            human_states_10hz,
            history_states_10hz: ctx.history,
            reference_from_pdm_closed: prepared.from_closed,
        }),
    })
}

/// The reference EPDMS scores a plan in `scene` against: the 41 poses at 10 Hz (global frame) of the scene's own
/// reference or PDM-Closed's, sampled from the frame's start time as [`score_single`] samples them.
pub fn reference_poses(scene: &ScoringScene) -> Result<Vec<[f64; 3]>, PdmError> {
    Ok(Prepared::at(scene, frame_start_us(scene))?.reference_poses)
}

/// The ego's timestamp (µs): the frame's start time in its log, else the v1 cases' 1 s. NAVSIM samples at
/// `int((t + t0) * 1e6)`, so the timestamp decides which samples lose a microsecond.
fn frame_start_us(scene: &ScoringScene) -> i64 {
    scene.epdms.frame.as_ref().map_or(START_TIME_US, |f| start_us_of(f.start_time_s))
}

fn start_us_of(start_time_s: f64) -> i64 {
    if start_time_s.is_finite() && start_time_s.abs() < MAX_START_TIME_S {
        (start_time_s * 1e6).round() as i64
    } else {
        START_TIME_US
    }
}

/// The human-penalty filter: every sub-score that is exactly 0 for the expert becomes 1 for the plan (a 0.5
/// is never rescued). Returns whether any changed.
fn apply_human_filter(plan: &mut EpdmsProposalScore, human: &EpdmsProposalScore) -> bool {
    let mut scores = plan.sub.to_array();
    let mut changed = false;
    for (p, h) in scores.iter_mut().zip(human.sub.to_array()) {
        if h == 0.0 {
            *p = 1.0;
            changed = true;
        }
    }
    plan.sub = EpdmsSubScores::from_array(scores);
    changed
}

/// The simulated states of a previous frame's plan, exactly as [`score_frame`] simulated them.
pub fn previous_states(prev: &PreviousFrame) -> Vec<StateArray> {
    let start_us = start_us_of(prev.start_time_s);
    let poses = plan_reference(&prev.ego, &prev.trajectory.poses, start_us);
    simulation::simulate(&poses, &ego_state_array(&prev.ego))
}

/// Scores one frame on its own, with extended comfort against `previous` when given (the frame then needs its
/// start time: `epdms.start_time_s`).
pub fn score_single(
    scene: &ScoringScene,
    plan: &Trajectory,
    version: NavsimVersion,
    previous: Option<&PreviousFrame>,
) -> Result<(EpdmsResult, FrameScore), PdmError> {
    let mut violations = Vec::new();
    if let Some(p) = previous {
        if scene.epdms.frame.is_none() {
            violations.push(crate::scene::FieldViolation::new(
                "epdms.start_time_s",
                "required with previous_frame (the gap between the frames decides the overlap)",
            ));
        }
        for (name, x) in p.ego.named_fields() {
            if !x.is_finite() {
                violations.push(crate::scene::FieldViolation::new(
                    format!("previous_frame.ego_state.{name}"),
                    format!("must be a finite number, got {x}"),
                ));
            }
        }
        if p.trajectory.poses.len() != crate::scene::context::PLAN_POSES
            || p.trajectory.poses.iter().flatten().any(|x| !x.is_finite())
        {
            violations.push(crate::scene::FieldViolation::new(
                "previous_frame.trajectory.poses",
                format!("must be {} finite poses", crate::scene::context::PLAN_POSES),
            ));
        }
    }
    if !violations.is_empty() {
        return Err(PdmError::Invalid(violations));
    }
    let f = score_frame(scene, plan, version)?;
    let ec = match (previous, &f.frame) {
        (Some(p), Some(id)) => {
            let e = extended_comfort_between(&f.simulated_states, &previous_states(p), id.start_time_s - p.start_time_s)
                .ok_or_else(|| {
                    PdmError::Invalid(vec![crate::scene::FieldViolation::new(
                        "previous_frame.start_time_s",
                        format!(
                            "must be 0 to {ADJACENT_FRAME_GAP_S} s (exclusive) before epdms.start_time_s {}, and at least                              0.05 s, got {}",
                            id.start_time_s, p.start_time_s
                        ),
                    )])
                })?;
            Some(if e.passes() { 1.0 } else { 0.0 })
        }
        _ => None,
    };
    Ok((f.finish(ec), f))
}

/// Two-frame extended comfort of `current` against `previous` (`SceneAggregator._compute_two_frame_comfort`):
/// the current frame's states 0…40−o against the previous frame's o…40, o = round(Δt / 0.1). `None` unless
/// 0 < Δt < 0.55 s and the frames overlap.
pub fn extended_comfort_between(
    current: &[StateArray],
    previous: &[StateArray],
    interval_s: f64,
) -> Option<ExtendedComfort> {
    if !(interval_s > 0.0 && interval_s < ADJACENT_FRAME_GAP_S) || current.len() != previous.len() {
        return None;
    }
    let offset = (interval_s / STEP_S).round_ties_even() as usize;
    if offset == 0 || offset >= current.len() {
        return None;
    }
    Some(extended_comfort(&current[..current.len() - offset], &previous[offset..]))
}

/// `infer_start_adjacent_mapping`: for each frame, the index of its predecessor (logged frames of the same
/// log, ordered by start time, consecutive ones at most 0.55 s apart). `None` entries and frames without a
/// log name take no part.
pub fn predecessors(frames: &[Option<(&FrameId, SceneType)>]) -> Vec<Option<usize>> {
    let mut out = vec![None; frames.len()];
    let mut by_log: std::collections::BTreeMap<&str, Vec<usize>> = std::collections::BTreeMap::new();
    for (i, f) in frames.iter().enumerate() {
        if let Some((id, SceneType::Original)) = f
            && !id.log_name.is_empty()
        {
            by_log.entry(id.log_name.as_str()).or_default().push(i);
        }
    }
    let start = |i: usize| frames[i].map_or(0.0, |(id, _)| id.start_time_s);
    for (_, mut idx) in by_log {
        idx.sort_by(|&a, &b| start(a).total_cmp(&start(b)));
        for w in idx.windows(2) {
            if (start(w[1]) - start(w[0])).abs() <= ADJACENT_FRAME_GAP_S {
                out[w[1]] = Some(w[0]);
            }
        }
    }
    out
}

/// Scores frames as one batch, as navtest does: each frame alone, then extended comfort between adjacent
/// frames, then EPDMS. Results keep the input order; a frame that fails takes no part in the pairing.
pub fn score_batch(
    items: &[(&ScoringScene, &Trajectory)],
    version: NavsimVersion,
) -> Vec<Result<EpdmsResult, PdmError>> {
    let frames: Vec<Result<FrameScore, PdmError>> =
        items.iter().map(|(scene, plan)| score_frame(scene, plan, version)).collect();
    finish_batch(&frames)
}

/// Steps 2 and 3 of the module doc over frames already scored.
pub fn finish_batch(frames: &[Result<FrameScore, PdmError>]) -> Vec<Result<EpdmsResult, PdmError>> {
    let ids: Vec<Option<(&FrameId, SceneType)>> =
        frames.iter().map(|f| f.as_ref().ok().and_then(|f| f.frame.as_ref().map(|id| (id, f.scene_type)))).collect();
    let prev = predecessors(&ids);
    frames
        .iter()
        .zip(&prev)
        .map(|(f, p)| {
            let f = f.as_ref().map_err(Clone::clone)?;
            let ec = p.and_then(|j| {
                let g = frames[j].as_ref().ok()?;
                let dt = f.frame.as_ref()?.start_time_s - g.frame.as_ref()?.start_time_s;
                extended_comfort_between(&f.simulated_states, &g.simulated_states, dt)
            });
            Ok(f.finish(ec.map(|e| if e.passes() { 1.0 } else { 0.0 })))
        })
        .collect()
}

/// The column means over the frames that scored (EC over the frames that have it, `None` when none does),
/// as NAVSIM's `mean(skipna=True)`. `None` when no frame scored.
pub fn average<'a, I>(results: I) -> Option<EpdmsResult>
where
    I: IntoIterator<Item = &'a Result<EpdmsResult, PdmError>>,
{
    let mut sum = [0.0f64; 9];
    let (mut n, mut ec_sum, mut ec_n) = (0usize, 0.0, 0usize);
    for r in results.into_iter().flatten() {
        let sub = r.sub.to_array();
        let v: [f64; 9] = std::array::from_fn(|i| if i < 8 { sub[i] } else { r.epdms });
        if !v.iter().all(|x| x.is_finite()) {
            continue;
        }
        for (s, x) in sum.iter_mut().zip(v) {
            *s += x;
        }
        n += 1;
        if let Some(e) = r.two_frame_extended_comfort {
            ec_sum += e;
            ec_n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let m = |i: usize| sum[i] / n as f64;
    Some(EpdmsResult {
        sub: EpdmsSubScores::from_array(std::array::from_fn(m)),
        two_frame_extended_comfort: (ec_n > 0).then(|| ec_sum / ec_n as f64),
        epdms: m(8),
    })
}
