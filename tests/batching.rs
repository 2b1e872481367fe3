//! Dynamic batching, overload, deadlines and cancellation against the real server running a real network (a
//! small-width configuration of the DRAMA code at NAVSIM's full input resolution, so a batch takes
//! milliseconds).

mod common;

use std::{sync::Arc, time::Duration};

use common::*;
use drama::{
    api::pb,
    cli::synth::{SynthOptions, plan_request as synth_request},
    config::{FeaturePlacement, ServeConfig},
    planner::{Planners, drama::ModelPlanner, drama::small_serving_config},
    serve::{self, Running},
};
use tonic::Code;

async fn start_model(cfg: ServeConfig) -> Running {
    let model = ModelPlanner::load(small_serving_config("drama").unwrap(), None, 7, Default::default()).unwrap();
    let mut planners = Planners::builtin();
    planners.push(Arc::new(model));
    let planners = Planners::new(planners, "drama").unwrap();
    serve::start(cfg, planners).await.expect("server starts")
}

/// The same synthetic sensors with a different ego speed per request, so every plan differs.
fn requests(n: usize) -> Vec<pb::PlanRequest> {
    let base = synth_request(&SynthOptions::compact(), None, "drama").unwrap();
    (0..n)
        .map(|i| {
            let mut r = base.clone();
            r.request_id = format!("req-{i}");
            let ego = r.scene.as_mut().unwrap().ego.as_mut().unwrap();
            ego.velocity = Some(pb::Vector2 { x: 2.0 + (i % 24) as f64, y: 0.0 });
            r
        })
        .collect()
}

/// A server whose single worker runs one request at a time.
async fn start_single_worker() -> Running {
    let mut cfg = test_config();
    cfg.max_batch_size = 1;
    cfg.workers = 1;
    start_model(cfg).await
}

/// The median wall time of one warm request on an idle server, measured with three plans: the tests below
/// size their busy work from it instead of assuming how fast this machine (or the network's kernels) are.
async fn one_request_time(
    client: &pb::planner_service_client::PlannerServiceClient<tonic::transport::Channel>,
    req: &pb::PlanRequest,
) -> Duration {
    one_request_times(client, req).await.wall
}

/// A warm request's median times (of three plans on an idle server).
struct RequestTimes {
    /// Wall time, as the client sees it.
    wall: Duration,
    /// The network's share, as the server reports it: the rate at which the queue drains.
    inference: Duration,
    /// Building the request's features (before the queue), as the server reports it.
    features: Duration,
}

impl RequestTimes {
    /// How long `n` requests sent at once take to get through their features on this machine's cores,
    /// which they share with the network.
    fn features_backlog(&self, n: usize) -> Duration {
        let cores = std::thread::available_parallelism().map_or(1, |c| c.get()) as u32;
        self.features * n as u32 / cores
    }
}

/// [`one_request_time`] with the server's own split of it.
async fn one_request_times(
    client: &pb::planner_service_client::PlannerServiceClient<tonic::transport::Channel>,
    req: &pb::PlanRequest,
) -> RequestTimes {
    let (mut wall, mut inference, mut features) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..3 {
        let t0 = std::time::Instant::now();
        let resp = client.clone().plan(req.clone()).await.expect("a warm request succeeds").into_inner();
        wall.push(t0.elapsed());
        let t = resp.timings.expect("timings are reported");
        inference.push(Duration::from_secs_f64(t.inference_ms / 1e3));
        features.push(Duration::from_secs_f64(t.features_ms / 1e3));
    }
    for v in [&mut wall, &mut inference, &mut features] {
        v.sort();
    }
    RequestTimes { wall: wall[1], inference: inference[1], features: features[1] }
}

/// Requests that keep a single worker busy for at least `busy` (never fewer than 3, never more than the default
/// queue can hold), given the time of one.
fn busy_count(one: Duration, busy: Duration) -> usize {
    ((busy.as_secs_f64() / one.as_secs_f64().max(1e-4)).ceil() as usize).clamp(3, 48)
}

/// Sends `reqs` at once, so they keep the worker busy; then waits until they are queued.
async fn occupy(
    client: &pb::planner_service_client::PlannerServiceClient<tonic::transport::Channel>,
    reqs: &[pb::PlanRequest],
) -> Vec<tokio::task::JoinHandle<Result<tonic::Response<pb::PlanResponse>, tonic::Status>>> {
    let busy = reqs
        .iter()
        .cloned()
        .map(|r| {
            let mut c = client.clone();
            tokio::spawn(async move { c.plan(r).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(30)).await;
    busy
}

fn poses(r: &pb::PlanResponse) -> Vec<(f64, f64, f64)> {
    r.trajectory.as_ref().unwrap().poses.iter().map(|p| (p.x, p.y, p.heading)).collect()
}

fn metric(text: &str, line_prefix: &str) -> f64 {
    text.lines()
        .find(|l| l.starts_with(line_prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no metric line {line_prefix}"))
}

async fn metrics_text(running: &Running) -> String {
    http().get(url(running, "/metrics")).send().await.unwrap().text().await.unwrap()
}

#[tokio::test]
async fn concurrent_requests_are_batched_and_split_back_exactly() {
    let mut cfg = test_config();
    cfg.max_batch_size = 8;
    cfg.max_batch_delay_ms = 200;
    cfg.workers = 1;
    let running = start_model(cfg).await;
    let reqs = requests(12);

    // Alone: one at a time, each in a batch of one.
    let mut client = grpc(&running).await;
    let mut alone = Vec::new();
    for r in &reqs {
        let resp = client.plan(r.clone()).await.unwrap().into_inner();
        assert_eq!(resp.batch_size, 1);
        alone.push(resp);
    }
    // Together: all at once, over gRPC and REST.
    let mut tasks = Vec::new();
    for (i, r) in reqs.iter().cloned().enumerate() {
        let mut client = client.clone();
        let running_http = url(&running, "/v1/plan");
        tasks.push(tokio::spawn(async move {
            if i % 2 == 0 {
                client.plan(r).await.unwrap().into_inner()
            } else {
                let body = to_json(&r);
                let resp = http()
                    .post(running_http)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await
                    .unwrap();
                assert_eq!(resp.status(), 200);
                serde_json::from_value(resp.json().await.unwrap()).unwrap()
            }
        }));
    }
    let mut max_batch = 0;
    for (i, t) in tasks.into_iter().enumerate() {
        let resp = t.await.unwrap();
        assert_eq!(resp.request_id, format!("req-{i}"));
        max_batch = max_batch.max(resp.batch_size);
        assert_same_plans(&resp, &alone[i], &format!("request {i}, batched vs alone"));
        if i > 0 {
            assert_ne!(poses(&resp), poses(&alone[i - 1]), "different scenes get different plans");
        }
    }
    assert!(max_batch > 1, "no batch larger than one formed");
    let text = metrics_text(&running).await;
    assert!(metric(&text, r#"drama_batch_size_count{planner="drama"}"#) < 12.0 + 12.0 + 1.0);
    running.shutdown();
    running.wait().await.unwrap();
}

/// Plans `reqs` one at a time on a fresh single-worker server: the reference answers.
async fn planned_alone(reqs: &[pb::PlanRequest]) -> Vec<pb::PlanResponse> {
    let running = start_single_worker().await;
    let mut client = grpc(&running).await;
    let mut out = Vec::new();
    for r in reqs {
        out.push(client.plan(r.clone()).await.unwrap().into_inner());
    }
    running.shutdown();
    running.wait().await.unwrap();
    out
}

fn assert_same_plans(got: &pb::PlanResponse, want: &pb::PlanResponse, what: &str) {
    assert_eq!(got.request_id, want.request_id, "{what}");
    // equal up to float rounding (the kernels block a batch of n differently from a batch of 1)
    for (a, b) in poses(got).iter().zip(poses(want)) {
        let close = |x: f64, y: f64| (x - y).abs() <= 1e-5 * (1.0 + y.abs());
        assert!(close(a.0, b.0) && close(a.1, b.1) && close(a.2, b.2), "{what}: {a:?} vs {b:?}");
    }
}

#[tokio::test]
async fn two_workers_with_their_own_replicas_answer_like_one() {
    let reqs = requests(8);
    let alone = planned_alone(&reqs).await;
    let mut cfg = test_config();
    cfg.workers = 2;
    cfg.threads_per_worker = 1;
    cfg.max_batch_size = 2;
    cfg.max_batch_delay_ms = 5;
    let running = start_model(cfg).await;
    let client = grpc(&running).await;
    let tasks: Vec<_> = reqs
        .iter()
        .cloned()
        .map(|r| {
            let mut c = client.clone();
            tokio::spawn(async move { c.plan(r).await })
        })
        .collect();
    for (i, t) in tasks.into_iter().enumerate() {
        let resp = t.await.unwrap().expect("planned").into_inner();
        assert_same_plans(&resp, &alone[i], &format!("request {i}"));
    }
    let text = metrics_text(&running).await;
    let ok = metric(&text, r#"drama_batches_total{outcome="ok",planner="drama"}"#);
    // the warm-up batch, then the eight requests in batches of one or two
    assert!((5.0..=9.0).contains(&ok), "{ok} batches: {text}");
    running.shutdown();
    running.wait().await.unwrap();
}

/// Features built by the model worker right before the batch (the default) or on the CPU pool before queueing
/// give the same plans, the same warnings and the same errors: a camera that does not decode fails only its
/// own request, naming the field, while the rest of its batch is answered.
#[tokio::test]
async fn features_on_the_worker_or_the_cpu_pool_give_the_same_answers() {
    let mut reqs = requests(6);
    // one request without its left camera (allowed: zero-filled, with a warning)
    reqs[1].scene.as_mut().unwrap().cameras.retain(|c| c.camera != pb::CameraId::CamL0 as i32);
    reqs[1].options.as_mut().unwrap().allow_missing_cameras = true;
    // one whose front camera starts like a JPEG and does not decode: only the feature builder can tell
    let mut corrupt = reqs[4].clone();
    corrupt.request_id = "corrupt".into();
    let cams = &mut corrupt.scene.as_mut().unwrap().cameras;
    let front = cams.iter().position(|c| c.camera == pb::CameraId::CamF0 as i32).unwrap();
    cams[front].data = [&[0xFF, 0xD8, 0xFF, 0xE0][..], &[0u8; 200]].concat().into();
    let alone = planned_alone(&reqs).await;
    assert_eq!(ServeConfig::defaults().features_on, FeaturePlacement::Worker);
    for placement in [FeaturePlacement::Worker, FeaturePlacement::Pool] {
        let mut cfg = test_config();
        cfg.features_on = placement;
        cfg.max_batch_size = 8;
        cfg.max_batch_delay_ms = 200;
        cfg.workers = 1;
        let running = start_model(cfg).await;
        let client = grpc(&running).await;
        let mut all = reqs.clone();
        all.push(corrupt.clone());
        let tasks: Vec<_> = all
            .into_iter()
            .map(|r| {
                let mut c = client.clone();
                tokio::spawn(async move { c.plan(r).await })
            })
            .collect();
        let mut answers = Vec::new();
        for t in tasks {
            answers.push(t.await.unwrap());
        }
        let err = answers.pop().unwrap().expect_err("the corrupt camera fails its request");
        assert_eq!(err.code(), Code::InvalidArgument, "{placement:?}: {err:?}");
        let fields = grpc_fields(&err);
        assert_eq!(fields, [format!("scene.cameras[{front}].data")], "{placement:?}");
        let mut max_batch = 0;
        for (i, answer) in answers.into_iter().enumerate() {
            let resp = answer.unwrap_or_else(|e| panic!("{placement:?}: request {i}: {e:?}")).into_inner();
            assert_same_plans(&resp, &alone[i], &format!("{placement:?}: request {i}"));
            assert_eq!(resp.warnings, alone[i].warnings, "{placement:?}: request {i}");
            assert!(resp.timings.unwrap().features_ms > 0.0, "{placement:?}: request {i} reports its features");
            max_batch = max_batch.max(resp.batch_size);
        }
        assert!(alone[1].warnings.iter().any(|w| w.contains("cam_l0")), "{:?}", alone[1].warnings);
        assert!(max_batch > 1, "{placement:?}: no batch larger than one formed");
        let text = metrics_text(&running).await;
        assert!(metric(&text, r#"drama_rejections_total{reason="invalid"}"#) >= 1.0, "{placement:?}");
        running.shutdown();
        running.wait().await.unwrap();
    }
}

#[tokio::test]
async fn plan_stream_on_the_network_batches_and_answers_in_order() {
    let reqs = requests(6);
    let alone = planned_alone(&reqs).await;
    let mut cfg = test_config();
    cfg.max_batch_size = 8;
    cfg.max_batch_delay_ms = 200;
    cfg.workers = 1;
    let running = start_model(cfg).await;
    // one bad frame in the middle gets its error in place
    let mut frames = reqs.clone();
    frames.insert(3, pb::PlanRequest { request_id: "bad".into(), ..plan_request(1e39, 0.0) });
    let mut stream = grpc(&running).await.plan_stream(tokio_stream::iter(frames)).await.unwrap().into_inner();
    let mut answers = Vec::new();
    while let Some(a) = stream.message().await.unwrap() {
        answers.push(a);
    }
    assert_eq!(answers.len(), 7);
    let Some(pb::plan_stream_response::Result::Error(e)) = &answers[3].result else { panic!("{:?}", answers[3]) };
    assert_eq!((answers[3].request_id.as_str(), e.code.as_str()), ("bad", "INVALID_ARGUMENT"));
    answers.remove(3);
    let mut max_batch = 0;
    for (i, a) in answers.iter().enumerate() {
        let Some(pb::plan_stream_response::Result::Plan(p)) = &a.result else { panic!("{i}: {a:?}") };
        assert_eq!(a.request_id, format!("req-{i}"));
        assert_same_plans(p, &alone[i], &format!("frame {i}"));
        max_batch = max_batch.max(p.batch_size);
    }
    // the stream works on several frames at once, so they share batches
    assert!(max_batch > 1, "no batch larger than one formed");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn a_full_queue_is_refused_with_429_and_nothing_else_fails() {
    let mut cfg = test_config();
    cfg.max_batch_size = 1;
    cfg.max_batch_delay_ms = 0;
    cfg.max_queue_size = 1;
    cfg.workers = 1;
    let running = start_model(cfg).await;
    let reqs = requests(1);
    let client = grpc(&running).await;
    let mut tasks = Vec::new();
    for i in 0..24 {
        let mut client = client.clone();
        let r = reqs[0].clone();
        let url = url(&running, "/v1/plan");
        tasks.push(tokio::spawn(async move {
            if i % 2 == 0 {
                client
                    .plan(r)
                    .await
                    .map(|_| ())
                    .map_err(|s| (s.code(), s.metadata().contains_key("grpc-retry-pushback-ms")))
            } else {
                let resp =
                    http().post(url).header("content-type", "application/json").body(to_json(&r)).send().await.unwrap();
                match resp.status().as_u16() {
                    200 => Ok(()),
                    429 => Err((Code::ResourceExhausted, resp.headers().contains_key("retry-after"))),
                    other => panic!("unexpected HTTP {other}"),
                }
            }
        }));
    }
    let (mut ok, mut refused) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            Ok(()) => ok += 1,
            Err((Code::ResourceExhausted, hint)) => {
                assert!(hint, "a 429 / RESOURCE_EXHAUSTED carries a retry hint");
                refused += 1
            }
            Err((code, _)) => panic!("unexpected {code:?}"),
        }
    }
    assert!(ok >= 1 && refused >= 1, "ok {ok}, refused {refused}");
    let text = metrics_text(&running).await;
    assert_eq!(metric(&text, r#"drama_rejections_total{reason="queue_full"}"#), f64::from(refused));
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn deadlines_are_honoured_without_running_late_work() {
    let running = start_single_worker().await;
    let client = grpc(&running).await;
    let times = one_request_times(&client, &requests(1)[0]).await;
    let (one, infer) = (times.wall, times.inference);
    // A deadline that one request meets on an idle server with room to spare (its features included), and
    // queued work for at least three of them in front of it. The worker drains the queue while later requests
    // still build their features (as long as the network takes, on a fast kernel), so send work for eight
    // and wait until every busy request is past its features (queued, running or done, as the metrics say),
    // so that the requests below do not wait behind their features.
    let deadline = (2 * one).max(Duration::from_millis(150));
    let n = ((8 * deadline).as_secs_f64() / infer.as_secs_f64().max(1e-4)).ceil().clamp(6.0, 60.0) as usize;
    let reqs = requests(n + 3);
    let busy = occupy(&client, &reqs[..n]).await;
    let mut queued = 0.0;
    for _ in 0..400 {
        let text = metrics_text(&running).await;
        queued = metric(&text, r#"drama_queue_depth{planner="drama"}"#);
        // the warm-up batch and the 3 measured requests ran before
        let ran = metric(&text, r#"drama_batch_size_sum{planner="drama"}"#) - 4.0;
        if queued + ran >= n as f64 - 1.0 {
            break;
        }
        tokio::time::sleep(infer / 4).await;
    }
    assert!(
        queued * infer.as_secs_f64() >= 3.0 * deadline.as_secs_f64(),
        "the queue holds {queued} requests of {infer:?}, not three deadlines of {deadline:?}"
    );
    let timeout_ms = deadline.as_millis() as u32;
    // Three requests, each with that deadline set a different way, behind >= three deadlines of work: refused
    // at once, not queued to expire: RESOURCE_EXHAUSTED with a retry hint when the queue ahead is the reason,
    // or DEADLINE_EXCEEDED when the measured batch time alone (with its spread) already exceeds the deadline.
    let refused_at_once = |code: Code| matches!(code, Code::ResourceExhausted | Code::DeadlineExceeded);
    let mut short = tonic::Request::new(reqs[n].clone());
    short.set_timeout(deadline);
    let err = client.clone().plan(short).await.unwrap_err();
    assert!(refused_at_once(err.code()), "{err:?}");
    if err.code() == Code::ResourceExhausted {
        assert!(err.metadata().contains_key("grpc-retry-pushback-ms"));
    }
    let resp = http()
        .post(url(&running, "/v1/plan"))
        .header("content-type", "application/json")
        .header("x-request-timeout-ms", timeout_ms.to_string())
        .body(to_json(&reqs[n + 1]))
        .send()
        .await
        .unwrap();
    assert!([429, 504].contains(&resp.status().as_u16()), "{}", resp.status());
    if resp.status() == 429 {
        assert!(resp.headers().contains_key("retry-after"));
    }
    let mut field = reqs[n + 1].clone();
    field.options.as_mut().unwrap().timeout_ms = timeout_ms;
    let err = client.clone().plan(field).await.unwrap_err();
    assert!(refused_at_once(err.code()), "{err:?}");
    // A deadline shorter than one batch alone can never be met: DEADLINE_EXCEEDED at once.
    let mut hopeless = reqs[n + 2].clone();
    hopeless.options.as_mut().unwrap().timeout_ms = 1;
    let err = client.clone().plan(hopeless).await.unwrap_err();
    assert_eq!(err.code(), Code::DeadlineExceeded);
    for b in busy {
        b.await.unwrap().expect("the busy requests succeed");
    }
    // Only the busy requests (and the warm-up and the 3 measured ones) ran: the refused ones never reached the
    // network.
    tokio::time::sleep(one).await;
    let text = metrics_text(&running).await;
    assert_eq!(metric(&text, r#"drama_batch_size_sum{planner="drama"}"#), (n + 4) as f64);
    let refused = metric(&text, r#"drama_rejections_total{reason="deadline_unmeetable"}"#)
        + metric(&text, r#"drama_rejections_total{reason="deadline"}"#);
    assert!(refused >= 4.0, "{refused}");
    running.shutdown();
    running.wait().await.unwrap();
}

/// Sends `n` requests at once, each with `budget` as its deadline; returns each one's code and wall time.
async fn burst(
    client: &pb::planner_service_client::PlannerServiceClient<tonic::transport::Channel>,
    n: usize,
    budget: Duration,
) -> Vec<(Result<(), Code>, Duration)> {
    let tasks: Vec<_> = requests(n)
        .into_iter()
        .map(|mut r| {
            r.options.as_mut().unwrap().timeout_ms = budget.as_millis() as u32;
            let mut c = client.clone();
            tokio::spawn(async move {
                let t0 = std::time::Instant::now();
                let r = c.plan(r).await;
                (r.map(|_| ()).map_err(|s| s.code()), t0.elapsed())
            })
        })
        .collect();
    let mut out = Vec::with_capacity(n);
    for t in tasks {
        out.push(t.await.unwrap());
    }
    out
}

/// Sixteen requests at once on a fresh server (only its warm-up batch measured) with a budget that fits a few:
/// what cannot be served in time is told so early instead of waiting out its deadline.
#[tokio::test]
async fn a_burst_on_a_fresh_server_is_answered_in_time_or_refused_early() {
    // the request time, measured on another server of the same configuration
    let probe = start_single_worker().await;
    let times = one_request_times(&grpc(&probe).await, &requests(1)[0]).await;
    probe.shutdown();
    probe.wait().await.unwrap();
    let running = start_single_worker().await;
    let client = grpc(&running).await;
    // Four requests' worth, after all sixteen have built their features (which they do before queueing, on
    // the cores the network runs on).
    let budget = times.wall * 4 + times.features_backlog(16);
    let (mut ok, mut early, mut at_deadline) = (0, 0, 0);
    for answer in burst(&client, 16, budget).await {
        match answer {
            (Ok(()), _) => ok += 1,
            (Err(Code::ResourceExhausted | Code::DeadlineExceeded), took) if took < budget => early += 1,
            (Err(Code::ResourceExhausted | Code::DeadlineExceeded), _) => at_deadline += 1,
            (Err(code), took) => panic!("{code:?} after {took:?} of a {budget:?} budget"),
        }
    }
    eprintln!("fresh burst: {ok} planned, {early} refused early, {at_deadline} at the deadline");
    assert_eq!(ok + early + at_deadline, 16, "every request answered");
    assert!(ok >= 2, "the budget fits about four: {ok} planned");
    // Before deadline-aware admission most of a burst waited out its deadline. Now a request is refused as
    // soon as the forecast says it will be late, and no batch (here of one) is started that cannot finish in
    // time, so only the one running when the machine stalls past the forecast can still run out its deadline.
    assert!(at_deadline <= 1, "{at_deadline} waited out the deadline, {ok} planned, {early} refused early");
    running.shutdown();
    running.wait().await.unwrap();
}

/// Four times what a single worker can answer in time, at once: the excess is refused within milliseconds
/// (relative to the measured request time), what is admitted is answered in time, nothing is lost.
#[tokio::test]
async fn a_burst_beyond_capacity_is_refused_at_once_and_the_rest_answered_in_time() {
    let running = start_single_worker().await;
    let client = grpc(&running).await;
    let times = one_request_times(&client, &requests(1)[0]).await;
    // a deadline that fits about 8 requests in a row after the features of all 32, sent at once
    let budget = times.wall * 8 + times.features_backlog(32);
    let (mut ok, mut refused, mut late, mut refusal_times) = (0, 0, 0, Vec::new());
    for answer in burst(&client, 32, budget).await {
        match answer {
            (Ok(()), _) => ok += 1,
            (Err(Code::ResourceExhausted), took) => {
                refused += 1;
                refusal_times.push(took);
            }
            (Err(Code::DeadlineExceeded), _) => late += 1,
            (Err(code), _) => panic!("unexpected {code:?}"),
        }
    }
    assert_eq!(ok + refused + late, 32, "every request answered");
    assert!(ok >= 2, "goodput: {ok} planned");
    assert!(refused >= 8, "the excess is refused: {refused}");
    assert!(late <= ok, "few admitted requests expire: {late} late, {ok} planned");
    refusal_times.sort();
    let median = refusal_times[refusal_times.len() / 2];
    assert!(median < budget / 2, "refusals come early ({median:?} of a {budget:?} budget)");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn cancelled_requests_are_not_run() {
    let running = start_single_worker().await;
    let client = grpc(&running).await;
    let one = one_request_time(&client, &requests(1)[0]).await;
    let n = busy_count(one, Duration::from_millis(800));
    let reqs = requests(n + 5);
    let busy = occupy(&client, &reqs[..n]).await;
    // Five clients give up while their requests wait in the queue behind >= 800 ms of work.
    let waiting: Vec<_> = reqs
        .iter()
        .skip(n)
        .cloned()
        .map(|r| {
            let mut c = client.clone();
            tokio::spawn(async move { c.plan(r).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(80)).await;
    for t in &waiting {
        t.abort();
    }
    for b in busy {
        b.await.unwrap().expect("the busy requests succeed");
    }
    tokio::time::sleep(2 * one).await;
    let text = metrics_text(&running).await;
    // The warm-up batch and the 3 measured requests ran too.
    let ran = metric(&text, r#"drama_batch_size_sum{planner="drama"}"#) - 4.0;
    let cancelled = metric(&text, r#"drama_rejections_total{reason="cancelled"}"#);
    let total = (n + 5) as f64;
    assert_eq!(ran + cancelled, total, "every request either ran or was dropped: ran {ran}, cancelled {cancelled}");
    assert_eq!(ran, n as f64, "a cancelled request ran");
    assert_eq!(cancelled, 5.0);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn closed_http_connections_are_not_run() {
    use tokio::io::AsyncWriteExt;
    let running = start_single_worker().await;
    let client = grpc(&running).await;
    let one = one_request_time(&client, &requests(1)[0]).await;
    let n = busy_count(one, Duration::from_millis(800));
    let reqs = requests(n + 2);
    let busy = occupy(&client, &reqs[..n]).await;
    // Two HTTP clients send a whole request, then hang up while it waits behind >= 800 ms of work.
    let mut sockets = Vec::new();
    for r in &reqs[n..] {
        let body = to_json(r);
        let mut s = tokio::net::TcpStream::connect(running.http_addr).await.unwrap();
        let head = format!(
            "POST /v1/plan HTTP/1.1\r\nhost: localhost\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n",
            body.len()
        );
        s.write_all(head.as_bytes()).await.unwrap();
        s.write_all(&body).await.unwrap();
        sockets.push(s);
    }
    tokio::time::sleep(Duration::from_millis(80)).await;
    drop(sockets);
    for b in busy {
        b.await.unwrap().expect("the busy requests succeed");
    }
    tokio::time::sleep(2 * one + Duration::from_millis(50)).await;
    let text = metrics_text(&running).await;
    let ran = metric(&text, r#"drama_batch_size_sum{planner="drama"}"#) - 4.0;
    assert_eq!(ran, n as f64, "a request whose connection closed still ran");
    assert_eq!(metric(&text, r#"drama_rejections_total{reason="cancelled"}"#), 2.0);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn model_info_and_build_info_report_how_the_trunks_run() {
    let running = start_model(test_config()).await;
    let mut client = grpc(&running).await;
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    let model = info.planners.iter().find(|p| p.name == "drama").expect("the model planner is listed");
    assert_eq!(model.precision, "fp32");
    assert_eq!(model.conv_backend, "nhwc");
    // The kernel this CPU picks for fp32: the split AMX kernel, AVX-512 or AVX2 FMAs, or plain Rust.
    assert_eq!(model.kernel, drama::kernels::f32_isa().name());
    assert!(["amx-bf16x3", "avx512", "avx2", "portable"].contains(&model.kernel.as_str()), "kernel {:?}", model.kernel);
    // `--conv3x3 auto`: Winograd on the FMA kernels, the direct form on the split AMX kernel.
    let form = if model.kernel == "amx-bf16x3" { "direct" } else { "winograd" };
    assert_eq!(model.conv3x3, form);
    // The same over REST, in proto3 JSON.
    let body: serde_json::Value = http().get(url(&running, "/v1/models")).send().await.unwrap().json().await.unwrap();
    let planners = body["planners"].as_array().unwrap();
    let m = planners.iter().find(|p| p["name"] == "drama").unwrap();
    assert_eq!(m["precision"], "fp32");
    assert_eq!(m["convBackend"], "nhwc");
    assert_eq!(m["conv3x3"], form);
    let text = metrics_text(&running).await;
    let line = text.lines().find(|l| l.starts_with("drama_build_info{")).expect("drama_build_info");
    assert!(line.contains(r#"precision="fp32""#) && line.contains(r#"conv_backend="nhwc""#), "{line}");
    assert!(line.contains(&format!(r#"kernel="{}""#, model.kernel)), "{line}");
    assert!(line.contains(&format!(r#"conv3x3="{form}""#)), "{line}");
    let simd = if drama::features::jpeg_simd::available() { "true" } else { "false" };
    assert!(line.contains(&format!(r#"jpeg_simd="{simd}""#)), "{line}");
    running.shutdown();
    running.wait().await.unwrap();
}
