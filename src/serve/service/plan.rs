//! The Plan call: validation on the CPU pool, the deadline-aware reservation, features, the planner pool,
//! scoring when asked, and the response with its stage timings.

use std::{sync::Arc, time::Instant};

use tokio::sync::oneshot;
use tracing::Instrument;

use super::{Admission, CallContext, Service, ms, score::Scored};
use crate::{
    api::{self, pb},
    config::FeaturePlacement,
    features::{FeatureBuilder, FeatureConfig, Features},
    planner::PlanInput,
    render,
    scene::{
        context::{Pose, ScoringScene},
        sensors::LidarPointCloud,
    },
    serve::{
        batcher::{FeatureWork, Job},
        errors::ServiceError,
    },
};

impl Service {
    /// Plans one scene (and scores it when asked).
    pub async fn plan(&self, req: pb::PlanRequest, ctx: CallContext) -> Result<pb::PlanResponse, ServiceError> {
        self.counting_cancellation(self.plan_inner(req, ctx, None)).await
    }

    /// [`Service::plan`] for a request admitted already ([`Service::admit_request`]); the caller counts a
    /// cancellation over the whole call ([`Service::counting_cancellation`]), body reading included.
    pub async fn plan_admitted(
        &self,
        req: pb::PlanRequest,
        ctx: CallContext,
        admission: Admission,
    ) -> Result<pb::PlanResponse, ServiceError> {
        self.plan_inner(req, ctx, Some(admission)).await
    }

    async fn plan_inner(
        &self,
        req: pb::PlanRequest,
        ctx: CallContext,
        admitted: Option<Admission>,
    ) -> Result<pb::PlanResponse, ServiceError> {
        let start = Instant::now();
        let _admission = match admitted {
            Some(a) => a,
            None => self.admit()?,
        };
        // Validation walks every field (a scene can hold 10^5 polygon vertices): on the CPU pool.
        let this = self.clone();
        let checked = self
            .offload(move || {
                let planners = &this.inner.planners;
                let valid = api::convert::plan_request(req, &this.inner.limits, |name| {
                    planners.resolve(name).map(|r| (r.info.name.clone(), r.info.needs))
                })?;
                match valid.scoring.as_ref().map(|scene| super::score::validate(scene, None)) {
                    Some(v) if !v.is_empty() => Err(v),
                    _ => Ok(valid),
                }
            })
            .instrument(tracing::info_span!("decode"))
            .await?;
        let valid = checked.map_err(|v| self.invalid(v))?;
        let planners = &self.inner.planners;
        let decode = start.elapsed();
        self.inner.metrics.observe_stage("decode", decode.as_secs_f64());
        let deadline = self.deadline(&ctx, valid.timeout, start);
        let info = &planners.resolve(&valid.planner).map_err(ServiceError::Internal)?.info;

        // Refuse now, before the features are paid for, a request the queue ahead makes late; while they are
        // built it counts as queued, so a burst is judged as a whole.
        let reservation = self.pool(&valid.planner)?.reserve(deadline, start)?;
        let status = valid.sensors.status;
        // the picture shows the raw sweep (cheap to keep: the bytes are shared)
        let lidar = if valid.render { valid.sensors.lidar.clone() } else { None };
        // a picture shows the cameras even when the planner does not read them
        let picture_sensors = (valid.render && !info.needs.sensors && !valid.sensors.cameras.is_empty())
            .then(|| crate::scene::sensors::SensorScene { lidar: None, ..valid.sensors.clone() });
        let mut features_ms = 0.0;
        let mut warnings = Vec::new();
        let builder = info.needs.sensors.then(|| {
            FeatureBuilder::new(FeatureConfig {
                allow_missing_cameras: valid.allow_missing_cameras,
                lidar_ground_plane: info.needs.lidar_ground_plane,
                ..self.inner.features.clone()
            })
        });
        // `--features-on worker`: the model worker decodes, stitches and rasterises right before the batch.
        let mut work = None;
        // `--features-on pool`: here, before queueing, so the queue holds fixed-size tensors.
        let features = if let Some(builder) = builder {
            let sensors = valid.sensors;
            if self.inner.cfg.features_on == FeaturePlacement::Worker {
                work = Some(FeatureWork { builder, sensors });
                None
            } else {
                let started = Instant::now();
                // The deadline holds during feature building too (the CPU pool can be backed up under load).
                let built =
                    match tokio::time::timeout_at(deadline.into(), self.offload(move || builder.build(&sensors)))
                        .instrument(tracing::info_span!("features"))
                        .await
                    {
                        Ok(built) => built?,
                        Err(_) => {
                            self.inner.metrics.reject("deadline");
                            return Err(ServiceError::DeadlineExceeded(start.elapsed()));
                        }
                    };
                let f = built.map_err(|v| self.invalid(v.into_iter().map(|f| f.prefixed("scene")).collect()))?;
                features_ms = ms(started.elapsed());
                self.inner.metrics.observe_stage("features", started.elapsed().as_secs_f64());
                warnings.extend(f.degraded.iter().cloned());
                Some(Arc::new(f))
            }
        } else {
            None
        };
        // Best effort: images that do not decode only leave the picture's strip out, with a note.
        let mut picture_features = features.clone();
        // the picture's own camera decode counts as drawing time
        let mut picture_decode = std::time::Duration::ZERO;
        if let Some(sensors) = picture_sensors {
            let started = Instant::now();
            let builder = FeatureBuilder::new(FeatureConfig {
                allow_missing_cameras: true,
                allow_missing_lidar: true,
                ..self.inner.features.clone()
            });
            match tokio::time::timeout_at(deadline.into(), self.offload(move || builder.build(&sensors))).await {
                Ok(Ok(Ok(f))) => picture_features = Some(Arc::new(f)),
                Ok(Ok(Err(v))) => warnings.push(format!(
                    "render: cameras left out ({})",
                    v.first().map_or_else(String::new, |f| f.clone().prefixed("scene").to_string())
                )),
                _ => warnings.push("render: cameras left out (no time left to decode them)".into()),
            }
            picture_decode = started.elapsed();
        }
        let scoring = valid.scoring.map(Arc::new);
        let input = PlanInput { status, features: features.clone(), scoring: scoring.clone() };
        let (tx, rx) = oneshot::channel();
        drop(reservation);
        let job = Job::new(input, deadline, tx);
        let job = match work {
            Some(w) => job.with_features(w),
            None => job,
        };
        self.pool(&valid.planner)?.submit(job)?;
        let out = match tokio::time::timeout_at(deadline.into(), rx).await {
            Ok(Ok(answer)) => answer?,
            Ok(Err(_)) => return Err(ServiceError::Internal("the worker dropped the request".into())),
            Err(_) => {
                self.inner.metrics.reject("deadline");
                return Err(ServiceError::DeadlineExceeded(start.elapsed()));
            }
        };
        self.inner.metrics.observe_stage("queue", out.queue_wait.as_secs_f64());
        if let Some(f) = &out.features {
            // built by the worker: its warnings go first, as they would have from the CPU pool
            features_ms = ms(out.features_time);
            warnings.splice(0..0, f.degraded.iter().cloned());
            picture_features = Some(f.clone());
        }

        let mut scoring_ms = 0.0;
        let (mut score, mut epdms, mut scored) = (None, None, None);
        if let (true, Some(scene)) = (valid.score, scoring.clone()) {
            let started = Instant::now();
            let s = self
                .score_scene(scene, out.trajectory.clone(), valid.metric, valid.previous_frame, deadline)
                .await
                .map_err(|e| match e {
                    // the previous frame sits in the options of a plan request
                    ServiceError::InvalidArgument(v) => ServiceError::InvalidArgument(
                        v.into_iter()
                            .map(|f| if f.field.starts_with("previous_frame") { f.prefixed("options") } else { f })
                            .collect(),
                    ),
                    other => other,
                })?;
            scoring_ms = ms(started.elapsed());
            match &s {
                Scored::Pdms(p) => score = Some(p.clone()),
                Scored::Epdms(e) => epdms = Some(e.clone()),
            }
            scored = Some(s);
        }
        let (mut render_png, mut render_ms) = (Vec::new(), 0.0);
        if valid.render {
            let started = Instant::now();
            let picture = Picture {
                title: info.name.clone(),
                scene: scoring,
                lidar,
                features: picture_features,
                plan: out.trajectory.poses.clone(),
                scored,
                notes: warnings.clone(),
            };
            render_png = self.render(picture, deadline).await?;
            let took = started.elapsed() + picture_decode;
            render_ms = ms(took);
            self.inner.metrics.observe_stage("render", took.as_secs_f64());
        }
        let model = info.model.as_ref();
        Ok(pb::PlanResponse {
            request_id: valid.request_id,
            trajectory: Some(api::convert::trajectory_to_pb(&out.trajectory)),
            planner: info.name.clone(),
            model_variant: model.map(|m| m.variant.clone()).unwrap_or_default(),
            weights_sha256: model.map(|m| m.weights_sha256.clone()).unwrap_or_default(),
            score,
            timings: Some(pb::StageTimings {
                decode_ms: ms(decode),
                features_ms,
                queue_ms: ms(out.queue_wait),
                inference_ms: ms(out.inference),
                scoring_ms,
                total_ms: ms(start.elapsed()),
                render_ms,
            }),
            warnings,
            batch_size: out.batch_size as u32,
            epdms,
            render_png: render_png.into(),
        })
    }

    /// Draws a planned (and maybe scored) scene on the CPU pool, within the request's deadline.
    async fn render(&self, p: Picture, deadline: Instant) -> Result<Vec<u8>, ServiceError> {
        let started = Instant::now();
        // The whole drawing runs under the deadline: the map derivation and PDM-Closed's route search stop at
        // it, and so does the drawing between map items (a late picture is not finished for nobody).
        let work = self.offload(move || {
            crate::pdm::closed::budget::within(deadline, || {
                // the reference the plan was scored against (PDM-Closed's, when the scene has none)
                let reference = match (&p.scored, &p.scene) {
                    (Some(Scored::Pdms(_)), Some(scene)) => crate::pdm::reference_poses(scene).ok(),
                    (Some(Scored::Epdms(_)), Some(scene)) => crate::pdm::epdms::reference_poses(scene).ok(),
                    _ => None,
                };
                let drawing = render::Drawing {
                    title: p.title,
                    scene: p.scene.as_deref(),
                    lidar: p.lidar.as_ref(),
                    camera: p.features.as_ref().map(|f| f.camera.as_slice()),
                    plan: Some(&p.plan),
                    reference: reference.as_deref(),
                    scores: p.scored.as_ref().map(Scored::labelled).unwrap_or_default(),
                    notes: p.notes,
                };
                render::png(&drawing)
            })
        });
        let late = || {
            self.inner.metrics.reject("deadline");
            ServiceError::DeadlineExceeded(started.elapsed())
        };
        match tokio::time::timeout_at(deadline.into(), work.instrument(tracing::info_span!("render"))).await {
            Ok(Ok(Ok(png))) => Ok(png),
            Ok(Ok(Err(render::RenderError::DeadlinePassed))) | Err(_) => Err(late()),
            Ok(Ok(Err(e))) => Err(ServiceError::Internal(format!("render: {e}"))),
            Ok(Err(e)) => Err(e),
        }
    }
}

/// What the picture of one planned request shows.
struct Picture {
    title: String,
    scene: Option<Arc<ScoringScene>>,
    lidar: Option<LidarPointCloud>,
    features: Option<Arc<Features>>,
    plan: Vec<Pose>,
    scored: Option<Scored>,
    notes: Vec<String>,
}
