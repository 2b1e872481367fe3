//! Black-box tests of the service: the real server on loopback, called with a real tonic client and a real
//! HTTP client.

mod common;

use std::time::Duration;

use common::*;
use drama::api::pb;
use tonic::Code;

#[tokio::test]
async fn plan_over_grpc_and_http_agree() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let g = client.plan(plan_request(3.0, 4.0)).await.expect("gRPC plan").into_inner();
    let poses = g.trajectory.as_ref().unwrap().poses.clone();
    assert_eq!(poses.len(), 8);
    assert!((poses[7].x - 20.0).abs() < 1e-6);
    assert_eq!(g.planner, "constant-velocity");
    assert!(!g.request_id.is_empty());
    assert!(g.timings.unwrap().total_ms > 0.0);

    let (status, body) = post_json(&running, "/v1/plan", &plan_request(3.0, 4.0)).await;
    assert_eq!(status, 200, "{body}");
    let h: pb::PlanResponse = serde_json::from_value(body.clone()).expect("response is proto3 JSON");
    assert_eq!(h.trajectory, g.trajectory);
    // proto3 JSON: camelCase names.
    assert!(body.get("requestId").is_some() && body.get("batchSize").is_some(), "{body}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn gzip_compressed_grpc_works() {
    use tonic::codec::CompressionEncoding;
    let running = start(test_config()).await;
    let mut client =
        grpc(&running).await.send_compressed(CompressionEncoding::Gzip).accept_compressed(CompressionEncoding::Gzip);
    let resp = client.plan(plan_request(2.0, 0.0)).await.unwrap().into_inner();
    assert!((resp.trajectory.unwrap().poses[7].x - 8.0).abs() < 1e-6);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn request_id_is_echoed() {
    let running = start(test_config()).await;
    let mut req = plan_request(1.0, 0.0);
    req.request_id = "abc-123".into();
    let mut client = grpc(&running).await;
    assert_eq!(client.plan(req.clone()).await.unwrap().into_inner().request_id, "abc-123");
    let (_, body) = post_json(&running, "/v1/plan", &req).await;
    assert_eq!(body["requestId"], "abc-123");

    // x-request-id wins over the body's, and comes back in the header, the body and every error body
    let post = |path: &str, id: Option<&str>, body: Vec<u8>| {
        let mut r = http().post(url(&running, path)).header("content-type", "application/json").body(body);
        if let Some(id) = id {
            r = r.header("x-request-id", id);
        }
        r.send()
    };
    let resp = post("/v1/plan", Some("hdr-1"), to_json(&req)).await.unwrap();
    assert_eq!(resp.headers()["x-request-id"], "hdr-1");
    assert_eq!(resp.json::<serde_json::Value>().await.unwrap()["requestId"], "hdr-1");
    let mut bad = req.clone();
    bad.scene.as_mut().unwrap().ego = None;
    for (path, body, status) in
        [("/v1/plan", to_json(&bad), 400), ("/v1/plan", b"{not json".to_vec(), 400), ("/v1/nowhere", Vec::new(), 404)]
    {
        let resp = post(path, Some("hdr-2"), body.clone()).await.unwrap();
        assert_eq!(resp.status(), status, "{path}");
        assert_eq!(resp.headers()["x-request-id"], "hdr-2", "{path}");
        assert_eq!(resp.json::<serde_json::Value>().await.unwrap()["requestId"], "hdr-2", "{path}");
        // without a header: the body's id if it could be read, else a fresh one, the same in both places
        let resp = post(path, None, body).await.unwrap();
        let header = resp.headers()["x-request-id"].to_str().unwrap().to_string();
        let body: serde_json::Value = resp.json().await.unwrap();
        assert_eq!(body["requestId"], header.as_str(), "{path}");
        assert!(header == "abc-123" || header.len() == 36, "{path}: {header}");
    }
    // an invalid body with its own id and no header answers with that id
    let resp = post("/v1/plan", None, to_json(&bad)).await.unwrap();
    assert_eq!(resp.headers()["x-request-id"], "abc-123");

    // gRPC: metadata in, metadata out, on success and on error
    let mut r = tonic::Request::new(req.clone());
    r.metadata_mut().insert("x-request-id", "md-1".parse().unwrap());
    let resp = client.plan(r).await.unwrap();
    assert_eq!(resp.metadata().get("x-request-id").unwrap(), "md-1");
    assert_eq!(resp.into_inner().request_id, "md-1");
    let mut r = tonic::Request::new(bad.clone());
    r.metadata_mut().insert("x-request-id", "md-2".parse().unwrap());
    let status = client.plan(r).await.unwrap_err();
    assert_eq!(status.metadata().get("x-request-id").unwrap(), "md-2");
    let resp = client.plan(req.clone()).await.unwrap();
    assert_eq!(resp.metadata().get("x-request-id").unwrap(), "abc-123");
    let resp = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap();
    assert_eq!(resp.metadata().get("x-request-id").unwrap().len(), 36, "every answer carries an id");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn model_info_and_planners() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.default_planner, "constant-velocity");
    assert!(info.planners.iter().any(|p| p.name == "constant-velocity" && p.is_default));
    assert_eq!(info.limits.as_ref().unwrap().max_request_bytes, 64 * 1024 * 1024);
    let list = client.list_planners(pb::ListPlannersRequest {}).await.unwrap().into_inner();
    assert_eq!(list.planners.len(), info.planners.len());

    for path in ["/v1/models", "/v1/info"] {
        let resp = http().get(url(&running, path)).send().await.unwrap();
        assert_eq!(resp.status(), 200);
        let body: pb::ModelInfo = serde_json::from_value(resp.json().await.unwrap()).unwrap();
        assert_eq!(body, info);
    }
    let resp = http().get(url(&running, "/v1/planners")).send().await.unwrap();
    let body: pb::ListPlannersResponse = serde_json::from_value(resp.json().await.unwrap()).unwrap();
    assert_eq!(body, list);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn health_and_readiness() {
    let running = start(test_config()).await;
    assert_eq!(http().get(url(&running, "/healthz")).send().await.unwrap().status(), 200);
    assert_eq!(http().get(url(&running, "/readyz")).send().await.unwrap().status(), 200);

    let channel = tonic::transport::Channel::from_shared(format!("http://{}", running.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    for service in ["", "drama.v1.PlannerService"] {
        let resp =
            health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(resp.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    }
    running.service.begin_drain();
    assert_eq!(http().get(url(&running, "/readyz")).send().await.unwrap().status(), 503);
    // Health updates are pushed by a task; give it a moment.
    let mut status = 0;
    for _ in 0..50 {
        status = health
            .check(tonic_health::pb::HealthCheckRequest { service: "drama.v1.PlannerService".into() })
            .await
            .unwrap()
            .into_inner()
            .status;
        if status == tonic_health::pb::health_check_response::ServingStatus::NotServing as i32 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(status, tonic_health::pb::health_check_response::ServingStatus::NotServing as i32);
    // During the drain grace period work is still served; once closed it is refused with UNAVAILABLE / 503.
    grpc(&running).await.plan(plan_request(1.0, 0.0)).await.expect("still serving while draining");
    running.service.close();
    let err = grpc(&running).await.plan(plan_request(1.0, 0.0)).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable);
    let (status, body) = post_json(&running, "/v1/plan", &plan_request(1.0, 0.0)).await;
    assert_eq!(status, 503);
    assert_eq!(body["error"]["code"], "UNAVAILABLE");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn reflection_lists_the_services() {
    use tonic_reflection::pb::v1::{
        ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
    };
    let running = start(test_config()).await;
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", running.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut stream = client.server_reflection_info(tokio_stream::iter([req])).await.unwrap().into_inner();
    let resp = stream.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = resp.message_response else {
        panic!("unexpected reflection answer: {resp:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"drama.v1.PlannerService".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");

    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::FileContainingSymbol("drama.v1.PlannerService".into())),
    };
    let mut stream = client.server_reflection_info(tokio_stream::iter([req])).await.unwrap().into_inner();
    let resp = stream.message().await.unwrap().unwrap();
    assert!(matches!(resp.message_response, Some(MessageResponse::FileDescriptorResponse(_))), "{resp:?}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn metrics_are_exposed_from_the_start_and_count_requests() {
    let running = start(test_config()).await;
    let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    for name in [
        "drama_requests_total",
        "drama_request_duration_seconds",
        "drama_stage_duration_seconds",
        "drama_batch_size",
        "drama_queue_depth",
        "drama_inflight_requests",
        "drama_rejections_total",
        "drama_worker_restarts_total",
        "drama_model_loaded",
        "drama_ready",
        "drama_pdm_score",
        "drama_build_info",
    ] {
        assert!(text.contains(&format!("# TYPE {name} ")), "{name} missing before the first request");
    }
    let mut client = grpc(&running).await;
    client.plan(plan_request(1.0, 0.0)).await.unwrap();
    let _ = client.plan(pb::PlanRequest::default()).await.unwrap_err();
    let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(text.contains(r#"drama_requests_total{code="OK",method="plan",protocol="grpc"} 1"#), "{text}");
    assert!(text.contains(r#"drama_requests_total{code="INVALID_ARGUMENT",method="plan",protocol="grpc"} 1"#));
    assert!(text.contains(r#"drama_rejections_total{reason="invalid"} 1"#));
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn plan_stream_answers_in_order_and_survives_a_bad_request() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let mut reqs = Vec::new();
    for i in 0..20 {
        let mut r = if i == 7 { pb::PlanRequest::default() } else { plan_request(f64::from(i), 0.0) };
        r.request_id = format!("r{i}");
        reqs.push(r);
    }
    let mut stream = client.plan_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
    let mut i = 0;
    while let Some(msg) = stream.message().await.unwrap() {
        assert_eq!(msg.request_id, format!("r{i}"));
        match msg.result.unwrap() {
            pb::plan_stream_response::Result::Plan(p) => {
                assert_ne!(i, 7);
                let last = p.trajectory.unwrap().poses[7].x;
                assert!((last - 4.0 * f64::from(i)).abs() < 1e-4, "{i}: {last}");
            }
            pb::plan_stream_response::Result::Error(e) => {
                assert_eq!(i, 7);
                assert_eq!(e.code, "INVALID_ARGUMENT");
                assert_eq!(e.details[0].field, "scene");
            }
        }
        i += 1;
    }
    assert_eq!(i, 20);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn oversized_requests_are_refused_on_both_surfaces() {
    let mut cfg = test_config();
    cfg.max_request_bytes = 64 * 1024;
    let running = start(cfg).await;
    let mut req = plan_request(1.0, 0.0);
    req.scene.as_mut().unwrap().cameras.push(pb::CameraImage {
        camera: pb::CameraId::CamF0 as i32,
        encoding: pb::ImageEncoding::Jpeg as i32,
        data: vec![0xFFu8; 100 * 1024].into(),
        width: 0,
        height: 0,
    });
    let err = grpc(&running).await.plan(req.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    // gzip makes it a few hundred bytes on the wire; the limit holds for what it inflates to
    let mut gz = grpc(&running).await.send_compressed(tonic::codec::CompressionEncoding::Gzip);
    let err = gz.plan(req.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    let (status, body) = post_json(&running, "/v1/plan", &req).await;
    assert_eq!(status, 413);
    assert_eq!(body["error"]["code"], "OUT_OF_RANGE");
    assert!(body["error"]["message"].as_str().unwrap().contains("65536"), "{body}");
    // all three are counted as too large, the gRPC ones as OUT_OF_RANGE answers
    let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    let value = |name: &str| -> f64 {
        text.lines().find(|l| l.starts_with(name)).and_then(|l| l.rsplit(' ').next()?.parse().ok()).unwrap_or(0.0)
    };
    assert_eq!(value(r#"drama_rejections_total{reason="too_large"}"#), 3.0, "{text}");
    assert_eq!(value(r#"drama_requests_total{code="OUT_OF_RANGE",method="plan",protocol="grpc"}"#), 2.0, "{text}");
    // The server is fine afterwards.
    grpc(&running).await.plan(plan_request(1.0, 0.0)).await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn unknown_routes_and_methods_get_json_errors() {
    let running = start(test_config()).await;
    let resp = http().get(url(&running, "/v2/nothing")).send().await.unwrap();
    assert_eq!(resp.status(), 404);
    let body: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "NOT_FOUND");
    let resp = http().get(url(&running, "/v1/plan")).send().await.unwrap();
    assert_eq!(resp.status(), 405);
    let body: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "UNIMPLEMENTED");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn shutdown_is_clean_and_closes_the_ports() {
    let running = start(test_config()).await;
    let (http_addr, grpc_addr) = (running.http_addr, running.grpc_addr);
    grpc(&running).await.plan(plan_request(1.0, 0.0)).await.unwrap();
    running.shutdown();
    tokio::time::timeout(Duration::from_secs(10), running.wait()).await.expect("shuts down in time").unwrap();
    assert!(tokio::net::TcpStream::connect(http_addr).await.is_err());
    assert!(tokio::net::TcpStream::connect(grpc_addr).await.is_err());
}

/// Writes a REST request's head and the first bytes of a body it never finishes; returns the connection.
async fn unfinished_post(running: &drama::serve::Running) -> tokio::net::TcpStream {
    use tokio::io::AsyncWriteExt;
    let mut s = tokio::net::TcpStream::connect(running.http_addr).await.unwrap();
    let head =
        "POST /v1/plan HTTP/1.1\r\nhost: 127.0.0.1\r\ncontent-type: application/json\r\ncontent-length: 1000\r\n\r\n{";
    s.write_all(head.as_bytes()).await.unwrap();
    s
}

/// Reads an HTTP/1.1 response's status code.
async fn status_of(s: &mut tokio::net::TcpStream) -> u16 {
    use tokio::io::AsyncReadExt;
    let mut buf = vec![0u8; 4096];
    let n = tokio::time::timeout(Duration::from_secs(30), s.read(&mut buf)).await.expect("an answer").unwrap();
    let text = String::from_utf8_lossy(&buf[..n]);
    text.split(' ').nth(1).and_then(|c| c.parse().ok()).unwrap_or(0)
}

#[tokio::test]
async fn rest_admits_before_reading_the_body() {
    let mut cfg = test_config();
    cfg.max_inflight = 1;
    let running = start(cfg).await;
    // a request whose body never ends holds the only in-flight slot while its body is read
    let mut held = unfinished_post(&running).await;
    let inflight = |text: &str| {
        text.lines()
            .find(|l| l.starts_with("drama_inflight_requests "))
            .and_then(|l| l.rsplit(' ').next()?.parse().ok())
    };
    let mut admitted = false;
    for _ in 0..1000 {
        let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
        if inflight(&text) == Some(1.0) {
            admitted = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(admitted, "the unfinished request was admitted before its body arrived");
    // a second one is refused at once, its body unread; gRPC too
    let mut refused = unfinished_post(&running).await;
    assert_eq!(status_of(&mut refused).await, 429);
    let status = grpc(&running).await.plan(plan_request(5.0, 0.0)).await.unwrap_err();
    assert_eq!(status.code(), Code::ResourceExhausted);
    // the held one ends (its body cut short) and frees the slot
    {
        use tokio::io::AsyncWriteExt;
        held.shutdown().await.unwrap();
    }
    drop(held);
    let mut planned = false;
    for _ in 0..1000 {
        if grpc(&running).await.plan(plan_request(5.0, 0.0)).await.is_ok() {
            planned = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(planned, "the slot is free again");
    running.shutdown();
    running.wait().await.unwrap();
}
