//! A table of malformed requests, each sent over gRPC and REST and checked for its code and field path.

mod common;

use common::*;
use drama::api::pb;
use tonic::Code;

type Mutate = fn(&mut pb::PlanRequest);

fn scene(r: &mut pb::PlanRequest) -> &mut pb::SceneBundle {
    r.scene.as_mut().unwrap()
}

fn camera(id: pb::CameraId, encoding: pb::ImageEncoding, data: &[u8]) -> pb::CameraImage {
    pb::CameraImage { camera: id as i32, encoding: encoding as i32, data: data.to_vec().into(), width: 0, height: 0 }
}

fn lidar(points: usize, stride: usize) -> pb::LidarPointCloud {
    pb::LidarPointCloud { points: vec![0u8; points * stride * 4].into(), num_points: points as u32, layout: vec![] }
}

fn keyframe() -> pb::AgentKeyframe {
    pb::AgentKeyframe { observed: true, x: 10.0, y: 0.0, heading: 0.0, vx: 0.0, vy: 0.0 }
}

/// A structurally valid scoring context.
fn scoring() -> pb::ScoringContext {
    let square = |x0: f64| -> Vec<pb::Point2> {
        [(x0, -2.0), (x0 + 50.0, -2.0), (x0 + 50.0, 2.0), (x0, 2.0)]
            .into_iter()
            .map(|(x, y)| pb::Point2 { x, y })
            .collect()
    };
    pb::ScoringContext {
        ego_state: Some(pb::EgoState { vx: 5.0, ..Default::default() }),
        polygons: vec![pb::MapPolygon {
            token: "lane".into(),
            layer: pb::MapLayer::Lane as i32,
            exterior: square(-10.0),
        }],
        route: Some(pb::Route {
            centerline: (0..20).map(|i| pb::Pose2 { x: f64::from(i), y: 0.0, heading: 0.0 }).collect(),
            route_lane_ids: vec!["lane".into()],
            speed_limit_mps: None,
            roadblock_ids: vec![],
        }),
        agents: vec![pb::Agent {
            token: "car".into(),
            r#type: pb::AgentType::Vehicle as i32,
            length: 4.0,
            width: 2.0,
            height: 1.5,
            keyframes: vec![keyframe(); 11],
        }],
        reference: None,
        lane_graph: None,
        epdms: None,
    }
}

fn with_epdms(r: &mut pb::PlanRequest) -> &mut pb::EpdmsContext {
    with_scoring(r).epdms.get_or_insert_with(|| pb::EpdmsContext {
        past_states: vec![pb::PastEgoState { t: -0.5, ..Default::default() }],
        ..Default::default()
    })
}

fn with_scoring(r: &mut pb::PlanRequest) -> &mut pb::ScoringContext {
    scene(r).scoring.get_or_insert_with(scoring)
}

const CASES: &[(&str, Mutate, &str)] = &[
    ("no scene", |r| r.scene = None, "scene"),
    ("no ego", |r| scene(r).ego = None, "scene.ego"),
    (
        "NaN velocity",
        |r| scene(r).ego.as_mut().unwrap().velocity.as_mut().unwrap().x = f64::NAN,
        "scene.ego.velocity.x",
    ),
    (
        "infinite acceleration",
        |r| scene(r).ego.as_mut().unwrap().acceleration.as_mut().unwrap().y = f64::INFINITY,
        "scene.ego.acceleration.y",
    ),
    ("no velocity", |r| scene(r).ego.as_mut().unwrap().velocity = None, "scene.ego.velocity"),
    ("unspecified command", |r| scene(r).ego.as_mut().unwrap().driving_command = 0, "scene.ego.driving_command"),
    ("unknown command value", |r| scene(r).ego.as_mut().unwrap().driving_command = 99, "scene.ego.driving_command"),
    (
        "unknown planner",
        |r| r.options = Some(pb::PlanOptions { planner: "nope".into(), ..Default::default() }),
        "options.planner",
    ),
    ("request id too long", |r| r.request_id = "x".repeat(300), "request_id"),
    (
        "camera unspecified",
        |r| scene(r).cameras.push(camera(pb::CameraId::Unspecified, pb::ImageEncoding::Jpeg, &[0xFF, 0xD8, 0xFF])),
        "scene.cameras[0].camera",
    ),
    (
        "duplicate camera",
        |r| {
            let c = camera(pb::CameraId::CamF0, pb::ImageEncoding::Jpeg, &[0xFF, 0xD8, 0xFF, 0]);
            scene(r).cameras.extend([c.clone(), c]);
        },
        "scene.cameras[1].camera",
    ),
    (
        "not a JPEG",
        |r| scene(r).cameras.push(camera(pb::CameraId::CamF0, pb::ImageEncoding::Jpeg, b"GIF89a")),
        "scene.cameras[0].data",
    ),
    (
        "not a PNG",
        |r| scene(r).cameras.push(camera(pb::CameraId::CamL0, pb::ImageEncoding::Png, &[0xFF, 0xD8, 0xFF])),
        "scene.cameras[0].data",
    ),
    (
        "empty image",
        |r| scene(r).cameras.push(camera(pb::CameraId::CamF0, pb::ImageEncoding::Jpeg, b"")),
        "scene.cameras[0].data",
    ),
    (
        "unspecified encoding",
        |r| scene(r).cameras.push(camera(pb::CameraId::CamF0, pb::ImageEncoding::Unspecified, b"abc")),
        "scene.cameras[0].encoding",
    ),
    (
        "raw RGB without size",
        |r| scene(r).cameras.push(camera(pb::CameraId::CamF0, pb::ImageEncoding::RawRgb8, &[0; 12])),
        "scene.cameras[0].width",
    ),
    (
        "raw RGB wrong length",
        |r| {
            let mut c = camera(pb::CameraId::CamF0, pb::ImageEncoding::RawRgb8, &[0; 11]);
            c.width = 2;
            c.height = 2;
            scene(r).cameras.push(c);
        },
        "scene.cameras[0].data",
    ),
    (
        "image too large",
        |r| {
            let mut c = camera(pb::CameraId::CamF0, pb::ImageEncoding::Jpeg, &[0xFF, 0xD8, 0xFF]);
            c.width = 100_000;
            c.height = 100_000;
            scene(r).cameras.push(c);
        },
        "scene.cameras[0].width",
    ),
    (
        "LiDAR length mismatch",
        |r| {
            let mut l = lidar(10, 4);
            l.num_points = 11;
            scene(r).lidar = Some(l);
        },
        "scene.lidar.points",
    ),
    (
        "LiDAR layout without Z",
        |r| {
            let mut l = lidar(10, 2);
            l.layout = vec![pb::LidarChannel::X as i32, pb::LidarChannel::Y as i32];
            scene(r).lidar = Some(l);
        },
        "scene.lidar.layout",
    ),
    (
        "LiDAR duplicate channel",
        |r| {
            let mut l = lidar(10, 4);
            l.layout = vec![1, 2, 3, 1];
            scene(r).lidar = Some(l);
        },
        "scene.lidar.layout[3]",
    ),
    ("LiDAR too many points", |r| scene(r).lidar = Some(lidar(2_000, 4)), "scene.lidar.num_points"),
    (
        "score without scoring context",
        |r| r.options = Some(pb::PlanOptions { score: true, ..Default::default() }),
        "scene.scoring",
    ),
    ("scoring without ego state", |r| with_scoring(r).ego_state = None, "scene.scoring.ego_state"),
    (
        "scoring NaN ego state",
        |r| with_scoring(r).ego_state.as_mut().unwrap().heading = f64::NAN,
        "scene.scoring.ego_state.heading",
    ),
    (
        "polygon with two points",
        |r| with_scoring(r).polygons[0].exterior.truncate(2),
        "scene.scoring.polygons[0].exterior",
    ),
    ("polygon without layer", |r| with_scoring(r).polygons[0].layer = 0, "scene.scoring.polygons[0].layer"),
    ("unknown layer", |r| with_scoring(r).polygons[0].layer = 42, "scene.scoring.polygons[0].layer"),
    (
        "route with one point",
        |r| with_scoring(r).route.as_mut().unwrap().centerline.truncate(1),
        "scene.scoring.route.centerline",
    ),
    ("no route", |r| with_scoring(r).route = None, "scene.scoring.route"),
    (
        "negative speed limit",
        |r| with_scoring(r).route.as_mut().unwrap().speed_limit_mps = Some(-1.0),
        "scene.scoring.route.speed_limit_mps",
    ),
    (
        "agent with 10 keyframes",
        |r| with_scoring(r).agents[0].keyframes.truncate(10),
        "scene.scoring.agents[0].keyframes",
    ),
    ("agent without type", |r| with_scoring(r).agents[0].r#type = 0, "scene.scoring.agents[0].type"),
    ("agent with zero width", |r| with_scoring(r).agents[0].width = 0.0, "scene.scoring.agents[0].width"),
    (
        "agent NaN keyframe",
        |r| with_scoring(r).agents[0].keyframes[3].x = f64::NAN,
        "scene.scoring.agents[0].keyframes[3].x",
    ),
    (
        "reference with 40 states",
        |r| {
            with_scoring(r).reference =
                Some(pb::ReferenceTrajectory { states: vec![pb::TimedPose::default(); 40], keep_first_state: false })
        },
        "scene.scoring.reference.states",
    ),
    ("NaN past state", |r| with_epdms(r).past_states[0].vx = f64::NAN, "scene.scoring.epdms.past_states[0].vx"),
    ("past state after t = 0", |r| with_epdms(r).past_states[0].t = 0.5, "scene.scoring.epdms.past_states[0].t"),
    (
        "expert with 3 poses",
        |r| {
            with_epdms(r).human_trajectory = Some(pb::Trajectory { poses: vec![pb::Pose2::default(); 3] });
        },
        "scene.scoring.epdms.human_trajectory.poses",
    ),
    (
        "ten traffic-light keyframes",
        |r| with_epdms(r).traffic_lights = vec![pb::TrafficLightKeyframe::default(); 10],
        "scene.scoring.epdms.traffic_lights",
    ),
    (
        "red on-route light without a polygon",
        |r| {
            let lights = vec![pb::TrafficLightStatus { lane_connector_id: "lane".into(), is_red: true }];
            with_scoring(r).polygons[0].token = "other".into();
            with_epdms(r).traffic_lights = vec![pb::TrafficLightKeyframe { lights }];
        },
        "scene.scoring.epdms.traffic_lights[0].lights[0].lane_connector_id",
    ),
    (
        "previous frame with PDMS",
        |r| {
            with_scoring(r);
            let o = r.options.get_or_insert_with(Default::default);
            o.previous_frame = Some(pb::PreviousFrame::default());
        },
        "options.previous_frame",
    ),
    (
        "previous frame without its plan",
        |r| {
            with_scoring(r);
            let o = r.options.get_or_insert_with(Default::default);
            o.score = true;
            o.metric = pb::ScoreMetric::Epdms as i32;
            o.previous_frame = Some(pb::PreviousFrame { ego_state: Some(Default::default()), ..Default::default() });
        },
        "options.previous_frame.trajectory",
    ),
];

/// The JSON of `req`, whose enum at `field` holds a number without a name: printed with a valid value, then
/// the number put back at that path.
fn unknown_enum_json(req: &pb::PlanRequest, field: &str) -> Vec<u8> {
    let mut fixed = req.clone();
    let number: i64 = match field {
        "scene.ego.driving_command" => {
            let e = scene(&mut fixed).ego.as_mut().unwrap();
            std::mem::replace(&mut e.driving_command, 1).into()
        }
        "scene.scoring.polygons[0].layer" => {
            let p = &mut with_scoring(&mut fixed).polygons[0];
            std::mem::replace(&mut p.layer, 1).into()
        }
        other => panic!("no JSON form for {other}"),
    };
    let mut value: serde_json::Value = serde_json::from_slice(&to_json(&fixed)).unwrap();
    let mut slot = &mut value;
    for part in field.split('.') {
        let (name, index) = match part.split_once('[') {
            Some((n, i)) => (n, Some(i.trim_end_matches(']').parse::<usize>().unwrap())),
            None => (part, None),
        };
        let mut camel = String::new();
        let mut up = false;
        for c in name.chars() {
            if c == '_' {
                up = true;
            } else if up {
                camel.push(c.to_ascii_uppercase());
                up = false;
            } else {
                camel.push(c);
            }
        }
        slot = &mut slot[camel.as_str()];
        if let Some(i) = index {
            slot = &mut slot[i];
        }
    }
    *slot = number.into();
    serde_json::to_vec(&value).unwrap()
}

fn base() -> pb::PlanRequest {
    plan_request(5.0, 0.0)
}

#[tokio::test]
async fn every_bad_request_names_its_field_on_both_surfaces() {
    let mut cfg = test_config();
    cfg.max_lidar_points = 1_000;
    let running = start(cfg).await;
    let mut client = grpc(&running).await;
    assert!(CASES.len() >= 15);
    for (name, mutate, field) in CASES {
        let mut req = base();
        mutate(&mut req);
        let status = client.plan(req.clone()).await.expect_err(name);
        assert_eq!(status.code(), Code::InvalidArgument, "{name}: {status:?}");
        let fields = grpc_fields(&status);
        assert!(fields.iter().any(|f| f == field), "{name}: gRPC fields {fields:?}, want {field}");

        // An unknown enum number has no JSON name; proto3 JSON then carries the number itself.
        let json = try_to_json(&req).unwrap_or_else(|| unknown_enum_json(&req, field));
        let (code, body) = post_raw(&running, "/v1/plan", json).await;
        assert_eq!(code, 400, "{name}: {body}");
        assert_eq!(body["error"]["code"], "INVALID_ARGUMENT", "{name}");
        let fields = http_fields(&body);
        assert!(fields.iter().any(|f| f == field), "{name}: HTTP fields {fields:?}, want {field}");
    }
    // The server survived all of it.
    client.plan(base()).await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn all_violations_are_reported_at_once() {
    let running = start(test_config()).await;
    let mut req = base();
    for (_, mutate, _) in CASES.iter().filter(|(n, _, _)| {
        ["NaN velocity", "not a JPEG", "LiDAR length mismatch", "agent with 10 keyframes"].contains(n)
    }) {
        mutate(&mut req);
    }
    let status = grpc(&running).await.plan(req.clone()).await.unwrap_err();
    let fields = grpc_fields(&status);
    for f in
        ["scene.ego.velocity.x", "scene.cameras[0].data", "scene.lidar.points", "scene.scoring.agents[0].keyframes"]
    {
        assert!(fields.iter().any(|x| x == f), "missing {f} in {fields:?}");
    }
    let (_, body) = post_json(&running, "/v1/plan", &req).await;
    assert_eq!(http_fields(&body), fields);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn malformed_json_gets_the_same_error_shape() {
    let running = start(test_config()).await;
    let cases: &[(&str, &str)] = &[
        ("{not json", ""),
        (r#"{"scene": {"ego": {"drivingCommand": "SIDEWAYS"}}}"#, "scene.ego.driving_command"),
        (r#"{"scene": {"cameras": [{"data": "%%%"}]}}"#, "scene.cameras[0].data"),
        (r#"{"scene": {"ego": {"velocity": {"x": "fast"}}}}"#, "scene.ego.velocity.x"),
        (r#"{"scene": {"lidar": {"numPoints": -3}}}"#, "scene.lidar.num_points"),
        (r#"{"scene": [1, 2]}"#, "scene"),
        // a valid object followed by trailing garbage is not planned
        (r#"{"requestId": "a"} garbage"#, ""),
        (r#"{"requestId": "a"}{"requestId": "b"}"#, ""),
    ];
    for (body, field) in cases {
        let resp = http()
            .post(url(&running, "/v1/plan"))
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 400, "{body}");
        let json: serde_json::Value = resp.json().await.unwrap();
        assert_eq!(json["error"]["code"], "INVALID_ARGUMENT", "{body}");
        assert_eq!(http_fields(&json), vec![field.to_string()], "{body}: {json}");
    }
    let resp = http()
        .post(url(&running, "/v1/plan"))
        .header("x-request-timeout-ms", "soon")
        .json(&base())
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 400);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn a_body_declared_as_not_json_is_refused_415() {
    let running = start(test_config()).await;
    for ct in ["text/plain", "application/x-www-form-urlencoded", "application/xml"] {
        let resp = http()
            .post(url(&running, "/v1/plan"))
            .header("content-type", ct)
            .body(to_json(&base()))
            .send()
            .await
            .unwrap();
        assert_eq!(resp.status(), 415, "{ct}");
        let json: serde_json::Value = resp.json().await.unwrap();
        assert_eq!(json["error"]["code"], "INVALID_ARGUMENT", "{ct}: {json}");
    }
    // JSON with parameters, a +json type, and no content type at all are read as JSON
    for ct in [Some("application/json; charset=utf-8"), Some("application/vnd.drama+json"), None] {
        let mut req = http().post(url(&running, "/v1/plan")).body(to_json(&base()));
        if let Some(ct) = ct {
            req = req.header("content-type", ct);
        }
        assert_eq!(req.send().await.unwrap().status(), 200, "{ct:?}");
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn a_million_bad_values_make_a_bounded_error() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let mut req = base();
    let ctx = with_scoring(&mut req);
    // 10,000 polygons with 100 non-finite vertices each: one violation per polygon, at most 100 reported
    let bad: Vec<pb::Point2> = (0..100).map(|_| pb::Point2 { x: f64::NAN, y: f64::INFINITY }).collect();
    ctx.polygons = (0..10_000)
        .map(|i| pb::MapPolygon { token: format!("p{i}"), layer: pb::MapLayer::Lane as i32, exterior: bad.clone() })
        .collect();
    let status = client.plan(req.clone()).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    let fields = grpc_fields(&status);
    assert_eq!(fields.len(), 101, "first 100 and the count: {:?}", &fields[..5]);
    assert!(status.details().len() < 64 * 1024, "the trailer stays small: {} bytes", status.details().len());
    // polygon 0's x and y, then the next polygons: the count names what is left
    let (code, body) = post_json(&running, "/v1/plan", &req).await;
    assert_eq!(code, 400);
    let details = body["error"]["details"].as_array().unwrap();
    assert_eq!(details.len(), 101);
    let last = details[100]["description"].as_str().unwrap();
    assert!(last.starts_with("19900 more"), "{last}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn bad_score_requests_name_their_fields() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let cases: Vec<(pb::ScoreRequest, &str)> = vec![
        (pb::ScoreRequest::default(), "scene"),
        (pb::ScoreRequest { scene: Some(pb::SceneBundle::default()), ..Default::default() }, "scene.scoring"),
        (
            pb::ScoreRequest {
                scene: Some(pb::SceneBundle { scoring: Some(scoring()), ..Default::default() }),
                trajectory: Some(pb::Trajectory { poses: vec![pb::Pose2::default(); 7] }),
                ..Default::default()
            },
            "trajectory.poses",
        ),
        (
            pb::ScoreRequest {
                scene: Some(pb::SceneBundle { scoring: Some(scoring()), ..Default::default() }),
                trajectory: Some(pb::Trajectory {
                    poses: (0..8)
                        .map(|i| pb::Pose2 { x: if i == 2 { f64::NAN } else { 1.0 }, y: 0.0, heading: 0.0 })
                        .collect(),
                }),
                ..Default::default()
            },
            "trajectory.poses[2].x",
        ),
        (
            // finite, but 1e300 m squared overflows in the tracker
            pb::ScoreRequest {
                scene: Some(pb::SceneBundle { scoring: Some(scoring()), ..Default::default() }),
                trajectory: Some(pb::Trajectory {
                    poses: (0..8)
                        .map(|i| pb::Pose2 { x: if i == 5 { 1e300 } else { 1.0 }, y: 0.0, heading: 0.0 })
                        .collect(),
                }),
                ..Default::default()
            },
            "trajectory.poses[5].x",
        ),
    ];
    for (req, field) in cases {
        let status = client.score(req.clone()).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(grpc_fields(&status).iter().any(|f| f == field), "{field}: {:?}", grpc_fields(&status));
        let (code, body) = post_json(&running, "/v1/score", &req).await;
        assert_eq!(code, 400);
        assert!(http_fields(&body).iter().any(|f| f == field), "{field}: {body}");
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn the_api_and_the_scorer_apply_the_same_rules() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    // a height of 0 (unknown) passes both validators; a negative one fails at the API with the scorer's words
    let mut req = base();
    with_scoring(&mut req).agents[0].height = 0.0;
    req.options.get_or_insert_with(Default::default).planner = "pdm-closed".into();
    client.plan(req.clone()).await.expect("height 0 is accepted");
    with_scoring(&mut req).agents[0].height = -1.0;
    let status = client.plan(req).await.unwrap_err();
    assert_eq!(grpc_fields(&status), vec!["scene.scoring.agents[0].height".to_string()]);
    assert!(status.message().contains(">= 0"), "{}", status.message());
    running.shutdown();
    running.wait().await.unwrap();
}
