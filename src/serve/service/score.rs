//! The Score and ScoreBatch calls, and the PDM scorer as the service calls it: validation with request paths,
//! the metric the request chose (v1 PDMS or v2 EPDMS), and the domain results → `drama.v1.PdmScore` /
//! `drama.v1.EpdmsScore`.

use std::{sync::Arc, time::Instant};

use tracing::Instrument;

use super::{Admission, CallContext, Service, ms};
use crate::{
    api::{self, pb},
    pdm::{
        self, Metric, PdmError,
        epdms::{self, EpdmsResult, NavsimVersion},
    },
    scene::{
        FieldViolation,
        context::{PreviousFrame, ScoringScene, Trajectory},
    },
    serve::errors::ServiceError,
};

/// A scored plan in the metric its request chose.
#[derive(Debug, Clone, PartialEq)]
pub enum Scored {
    /// NAVSIM v1's PDMS.
    Pdms(pb::PdmScore),
    /// NAVSIM v2's EPDMS.
    Epdms(pb::EpdmsScore),
}

impl Scored {
    /// The headline number (PDMS or EPDMS), for the score histogram.
    pub fn value(&self) -> f64 {
        match self {
            Scored::Pdms(s) => s.score,
            Scored::Epdms(s) => s.epdms,
        }
    }

    /// Whether every number of the score is finite (no response may carry NaN or infinity).
    pub fn all_finite(&self) -> bool {
        let v = match self {
            Scored::Pdms(s) => vec![
                s.no_at_fault_collisions,
                s.drivable_area_compliance,
                s.ego_progress,
                s.time_to_collision_within_bound,
                s.comfort,
                s.driving_direction_compliance,
                s.score,
            ],
            Scored::Epdms(s) => vec![
                s.no_at_fault_collisions,
                s.drivable_area_compliance,
                s.driving_direction_compliance,
                s.traffic_light_compliance,
                s.ego_progress,
                s.time_to_collision_within_bound,
                s.lane_keeping,
                s.history_comfort,
                s.two_frame_extended_comfort.unwrap_or(0.0),
                s.epdms,
            ],
        };
        v.iter().all(|x| x.is_finite())
    }

    /// The sub-scores with NAVSIM's abbreviations, the total last (for the picture's panel).
    pub fn labelled(&self) -> Vec<(String, f64)> {
        let rows: Vec<(&str, f64)> = match self {
            Scored::Pdms(s) => vec![
                ("NC", s.no_at_fault_collisions),
                ("DAC", s.drivable_area_compliance),
                ("EP", s.ego_progress),
                ("TTC", s.time_to_collision_within_bound),
                ("C", s.comfort),
                ("PDMS", s.score),
            ],
            Scored::Epdms(s) => {
                let mut rows = vec![
                    ("NC", s.no_at_fault_collisions),
                    ("DAC", s.drivable_area_compliance),
                    ("DDC", s.driving_direction_compliance),
                    ("TLC", s.traffic_light_compliance),
                    ("EP", s.ego_progress),
                    ("TTC", s.time_to_collision_within_bound),
                    ("LK", s.lane_keeping),
                    ("HC", s.history_comfort),
                ];
                if let Some(ec) = s.two_frame_extended_comfort {
                    rows.push(("EC", ec));
                }
                rows.push(("EPDMS", s.epdms));
                rows
            }
        };
        rows.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
    }

    /// The metric's label.
    pub fn metric_name(&self) -> &'static str {
        match self {
            Scored::Pdms(_) => "pdms",
            Scored::Epdms(_) => "epdms",
        }
    }
}

fn reference_source(scene: &ScoringScene) -> String {
    if scene.reference.is_some() { "request" } else { "pdm-closed" }.into()
}

/// The wire form of an EPDMS result.
pub fn epdms_to_pb(
    r: &EpdmsResult,
    reference_source: String,
    version: NavsimVersion,
    human_filter: bool,
) -> pb::EpdmsScore {
    pb::EpdmsScore {
        no_at_fault_collisions: r.sub.no_at_fault_collisions,
        drivable_area_compliance: r.sub.drivable_area_compliance,
        driving_direction_compliance: r.sub.driving_direction_compliance,
        traffic_light_compliance: r.sub.traffic_light_compliance,
        ego_progress: r.sub.ego_progress,
        time_to_collision_within_bound: r.sub.time_to_collision_within_bound,
        lane_keeping: r.sub.lane_keeping,
        history_comfort: r.sub.history_comfort,
        two_frame_extended_comfort: r.two_frame_extended_comfort,
        epdms: r.epdms,
        reference_source,
        navsim_version: version.name().into(),
        human_filter_applied: human_filter,
    }
}

/// Scores `trajectory` on `scene` with `metric` (`previous` feeds EPDMS's extended comfort).
pub fn score_with(
    scene: &ScoringScene,
    trajectory: &Trajectory,
    metric: Metric,
    previous: Option<&PreviousFrame>,
) -> Result<Scored, ServiceError> {
    match metric {
        Metric::Pdms => score(scene, trajectory).map(Scored::Pdms),
        Metric::Epdms(version) => {
            let (r, f) = epdms::score_single(scene, trajectory, version, previous).map_err(error)?;
            Ok(Scored::Epdms(epdms_to_pb(&r, reference_source(scene), version, f.debug.human.is_some())))
        }
    }
}

/// Scores a batch as navtest does (EPDMS pairs adjacent frames); each item its own result, in order.
pub fn score_batch(items: &[(&ScoringScene, &Trajectory)], metric: Metric) -> Vec<Result<Scored, ServiceError>> {
    match metric {
        Metric::Pdms => items.iter().map(|(s, t)| score(s, t).map(Scored::Pdms)).collect(),
        Metric::Epdms(version) => {
            let frames: Vec<_> = items.iter().map(|(s, t)| epdms::score_frame(s, t, version)).collect();
            let results = epdms::finish_batch(&frames);
            results
                .into_iter()
                .zip(&frames)
                .zip(items)
                .map(|((r, f), (scene, _))| {
                    let human = f.as_ref().is_ok_and(|f| f.debug.human.is_some());
                    r.map(|r| Scored::Epdms(epdms_to_pb(&r, reference_source(scene), version, human))).map_err(error)
                })
                .collect()
        }
    }
}

/// The column means of a batch's results, as NAVSIM's benchmark averages them.
pub fn batch_average(
    results: &[Result<Scored, ServiceError>],
    metric: Metric,
) -> (Option<pb::PdmScore>, Option<pb::EpdmsScore>) {
    let ok = results.iter().filter_map(|r| r.as_ref().ok());
    match metric {
        Metric::Pdms => {
            let rows: Vec<Result<pdm::PdmResult, PdmError>> = ok
                .filter_map(|s| match s {
                    Scored::Pdms(p) => Some(Ok(pdm::PdmResult {
                        no_at_fault_collisions: p.no_at_fault_collisions,
                        drivable_area_compliance: p.drivable_area_compliance,
                        ego_progress: p.ego_progress,
                        time_to_collision_within_bound: p.time_to_collision_within_bound,
                        comfort: p.comfort,
                        driving_direction_compliance: p.driving_direction_compliance,
                        score: p.score,
                        debug: None,
                    })),
                    Scored::Epdms(_) => None,
                })
                .collect();
            let avg = pdm::average(&rows).map(|a| pb::PdmScore {
                no_at_fault_collisions: a.no_at_fault_collisions,
                drivable_area_compliance: a.drivable_area_compliance,
                ego_progress: a.ego_progress,
                time_to_collision_within_bound: a.time_to_collision_within_bound,
                comfort: a.comfort,
                driving_direction_compliance: a.driving_direction_compliance,
                score: a.score,
                reference_source: String::new(),
            });
            (avg, None)
        }
        Metric::Epdms(version) => {
            let rows: Vec<Result<EpdmsResult, PdmError>> = ok
                .filter_map(|s| match s {
                    Scored::Epdms(e) => Some(Ok(EpdmsResult {
                        sub: epdms::EpdmsSubScores {
                            no_at_fault_collisions: e.no_at_fault_collisions,
                            drivable_area_compliance: e.drivable_area_compliance,
                            driving_direction_compliance: e.driving_direction_compliance,
                            traffic_light_compliance: e.traffic_light_compliance,
                            ego_progress: e.ego_progress,
                            time_to_collision_within_bound: e.time_to_collision_within_bound,
                            lane_keeping: e.lane_keeping,
                            history_comfort: e.history_comfort,
                        },
                        two_frame_extended_comfort: e.two_frame_extended_comfort,
                        epdms: e.epdms,
                    })),
                    Scored::Pdms(_) => None,
                })
                .collect();
            (None, epdms::average(&rows).map(|a| epdms_to_pb(&a, String::new(), version, false)))
        }
    }
}

/// Puts the scorer's paths (relative to the scoring message, or `trajectory.*` / `previous_frame.*` at the
/// request's top level) where they are in a request: `scene.scoring.route.centerline`, `trajectory.poses[2]`.
fn request_paths(v: Vec<FieldViolation>) -> Vec<FieldViolation> {
    v.into_iter()
        .map(|f| {
            if f.field.starts_with("trajectory") || f.field.starts_with("previous_frame") {
                f
            } else {
                f.prefixed("scene.scoring")
            }
        })
        .collect()
}

/// The scorer's semantic checks of a scene (and a plan), with request paths; empty when all is well.
pub fn validate(scene: &ScoringScene, plan: Option<&Trajectory>) -> Vec<FieldViolation> {
    request_paths(pdm::validate(scene, plan))
}

/// Maps a scorer or PDM-Closed failure to the service error.
pub fn error(e: PdmError) -> ServiceError {
    match e {
        PdmError::Invalid(v) => ServiceError::InvalidArgument(request_paths(v)),
        PdmError::NoRoute(why) => ServiceError::FailedPrecondition(why),
    }
}

/// Scores `trajectory` on `scene` (PDM-Closed supplies the reference when the scene has none).
pub fn score(scene: &ScoringScene, trajectory: &Trajectory) -> Result<pb::PdmScore, ServiceError> {
    let r = pdm::score(scene, trajectory).map_err(error)?;
    Ok(pb::PdmScore {
        no_at_fault_collisions: r.no_at_fault_collisions,
        drivable_area_compliance: r.drivable_area_compliance,
        ego_progress: r.ego_progress,
        time_to_collision_within_bound: r.time_to_collision_within_bound,
        comfort: r.comfort,
        driving_direction_compliance: r.driving_direction_compliance,
        score: r.score,
        reference_source: reference_source(scene),
    })
}

impl Service {
    /// Scores a given trajectory on a scene.
    pub async fn score(&self, req: pb::ScoreRequest, ctx: CallContext) -> Result<pb::ScoreResponse, ServiceError> {
        self.counting_cancellation(self.score_inner(req, ctx, None)).await
    }

    /// [`Service::score`] for a request admitted already.
    pub async fn score_admitted(
        &self,
        req: pb::ScoreRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::ScoreResponse, ServiceError> {
        self.score_inner(req, ctx, Some(admission)).await
    }

    async fn score_inner(
        &self,
        req: pb::ScoreRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::ScoreResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        let limits = self.inner.limits.clone();
        let checked = self
            .offload(move || {
                let valid = api::convert::score_request(req, &limits)?;
                let v = validate(&valid.scoring, Some(&valid.trajectory));
                if v.is_empty() { Ok(valid) } else { Err(v) }
            })
            .await?;
        let valid = checked.map_err(|v| self.invalid(v))?;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let started = Instant::now();
        let scored = self
            .score_scene(Arc::new(valid.scoring), valid.trajectory, valid.metric, valid.previous_frame, deadline)
            .await?;
        let (score, epdms) = match scored {
            Scored::Pdms(p) => (Some(p), None),
            Scored::Epdms(e) => (None, Some(e)),
        };
        Ok(pb::ScoreResponse {
            request_id: valid.request_id,
            score,
            epdms,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                scoring_ms: ms(started.elapsed()),
                total_ms: ms(start.elapsed()),
                ..Default::default()
            }),
        })
    }

    /// Scores many frames as one batch (EPDMS pairs adjacent frames of a log).
    pub async fn score_batch(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        self.counting_cancellation(self.score_batch_inner(req, ctx, None)).await
    }

    /// [`Service::score_batch`] for a request admitted already.
    pub async fn score_batch_admitted(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        self.score_batch_inner(req, ctx, Some(admission)).await
    }

    async fn score_batch_inner(
        &self,
        req: pb::ScoreBatchRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::ScoreBatchResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        let limits = self.inner.limits.clone();
        let valid = self
            .offload(move || api::convert::score_batch_request(req, &limits))
            .await?
            .map_err(|v| self.invalid(v))?;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let started = Instant::now();
        let metric = valid.metric;
        let items = valid.items;
        let work = self.offload(move || {
            let ok: Vec<(usize, &(ScoringScene, Trajectory))> =
                items.iter().enumerate().filter_map(|(i, r)| r.as_ref().ok().map(|x| (i, x))).collect();
            let pairs: Vec<(&ScoringScene, &Trajectory)> = ok.iter().map(|(_, (s, t))| (s, t)).collect();
            let scored = crate::pdm::closed::budget::within(deadline, || score_batch(&pairs, metric));
            let mut out: Vec<Result<Scored, ServiceError>> = items
                .iter()
                .map(|r| match r {
                    Ok(_) => Err(ServiceError::Internal("not scored".into())),
                    Err(v) => Err(ServiceError::InvalidArgument(v.clone())),
                })
                .collect();
            for ((i, _), r) in ok.iter().zip(scored) {
                // the scorer's paths are relative to the item
                out[*i] = r.map_err(|e| match e {
                    ServiceError::InvalidArgument(v) => ServiceError::InvalidArgument(
                        v.into_iter().map(|f| f.prefixed(&format!("items[{i}]"))).collect(),
                    ),
                    other => other,
                });
            }
            out
        });
        let results = match tokio::time::timeout_at(deadline.into(), work).await {
            Ok(r) => r?,
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(start.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("scoring", started.elapsed().as_secs_f64());
        let results: Vec<Result<Scored, ServiceError>> = results
            .into_iter()
            .map(|r| match r {
                Ok(s) if !s.all_finite() => {
                    self.inner.metrics.reject("non_finite");
                    Err(ServiceError::Internal("the scorer produced a non-finite score".into()))
                }
                other => other,
            })
            .collect();
        for r in results.iter().flatten() {
            self.inner.metrics.pdm_score.with_label_values(&[r.metric_name()]).observe(r.value());
        }
        let (average_score, average_epdms) = batch_average(&results, metric);
        let scored = results.iter().filter(|r| r.is_ok()).count() as u32;
        Ok(pb::ScoreBatchResponse {
            request_id: valid.request_id,
            results: results
                .into_iter()
                .map(|r| pb::ScoreBatchResult {
                    result: Some(match r {
                        Ok(Scored::Pdms(p)) => pb::score_batch_result::Result::Score(p),
                        Ok(Scored::Epdms(e)) => pb::score_batch_result::Result::Epdms(e),
                        Err(e) => pb::score_batch_result::Result::Error(e.to_pb()),
                    }),
                })
                .collect(),
            average_score,
            average_epdms,
            scored,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                scoring_ms: ms(started.elapsed()),
                total_ms: ms(start.elapsed()),
                ..Default::default()
            }),
        })
    }

    pub(super) async fn score_scene(
        &self,
        scene: Arc<ScoringScene>,
        trajectory: Trajectory,
        metric: Metric,
        previous: Option<PreviousFrame>,
        deadline: Instant,
    ) -> Result<Scored, ServiceError> {
        let started = Instant::now();
        let work = self.offload(move || {
            // PDM-Closed's route search (a reference from the lane graph) stops at the deadline too
            crate::pdm::closed::budget::within(deadline, || score_with(&scene, &trajectory, metric, previous.as_ref()))
        });
        let work = work.instrument(tracing::info_span!("scoring"));
        let result = match tokio::time::timeout_at(deadline.into(), work).await {
            Ok(r) => r??,
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(started.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("scoring", started.elapsed().as_secs_f64());
        if !result.all_finite() {
            self.inner.metrics.reject("non_finite");
            return Err(ServiceError::Internal("the scorer produced a non-finite score".into()));
        }
        self.inner.metrics.pdm_score.with_label_values(&[result.metric_name()]).observe(result.value());
        Ok(result)
    }
}
