//! Bearer-token authentication on both surfaces, against the real server on loopback: a call without a
//! token, or with a wrong one, is refused (401 + `WWW-Authenticate` / `UNAUTHENTICATED`) and counted; every
//! configured token works (rotation); health and metrics stay open unless `--auth-exempt none`.

mod common;

use common::*;
use drama::{api::pb, config::Secret, serve::auth::Exempt};
use tonic::{Code, Request, transport::Channel};

fn with_tokens(tokens: &str, exempt: &[Exempt]) -> drama::config::ServeConfig {
    let mut cfg = test_config();
    cfg.auth_tokens = Secret(tokens.into());
    cfg.auth_exempt = exempt.to_vec();
    cfg
}

async fn channel(running: &drama::serve::Running) -> Channel {
    Channel::from_shared(format!("http://{}", running.grpc_addr)).unwrap().connect().await.unwrap()
}

fn bearer<T>(msg: T, token: Option<&str>) -> Request<T> {
    let mut r = Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
    }
    r
}

fn counter(text: &str, line_start: &str) -> f64 {
    text.lines().find(|l| l.starts_with(line_start)).and_then(|l| l.rsplit(' ').next()?.parse().ok()).unwrap_or(0.0)
}

#[tokio::test]
async fn calls_need_one_of_the_tokens_on_both_surfaces() {
    let running = start(with_tokens("tok-a, tok-b", &[Exempt::Health, Exempt::Metrics])).await;
    let body = to_json(&plan_request(2.0, 0.0));
    let post = |token: Option<&str>| {
        let mut r =
            http().post(url(&running, "/v1/plan")).header("content-type", "application/json").body(body.clone());
        if let Some(t) = token {
            r = r.header("authorization", format!("Bearer {t}"));
        }
        r.send()
    };
    // REST: missing, wrong, then each configured token
    let resp = post(None).await.unwrap();
    assert_eq!(resp.status(), 401);
    assert_eq!(resp.headers()["www-authenticate"], r#"Bearer realm="drama""#);
    let id = resp.headers()["x-request-id"].to_str().unwrap().to_string();
    let err: serde_json::Value = resp.json().await.unwrap();
    assert_eq!(err["error"]["code"], "UNAUTHENTICATED");
    assert_eq!(err["requestId"], id.as_str());
    let resp = post(Some("tok-c")).await.unwrap();
    assert_eq!(resp.status(), 401);
    assert_eq!(resp.headers()["www-authenticate"], r#"Bearer realm="drama", error="invalid_token""#);
    for t in ["tok-a", "tok-b"] {
        assert_eq!(post(Some(t)).await.unwrap().status(), 200, "{t}");
    }
    // unknown routes and the model's description are closed too; probes and metrics are open
    assert_eq!(http().get(url(&running, "/v1/models")).send().await.unwrap().status(), 401);
    assert_eq!(http().get(url(&running, "/v1/nothing")).send().await.unwrap().status(), 401);
    for open in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(http().get(url(&running, open)).send().await.unwrap().status(), 200, "{open}");
    }

    // gRPC: the same rules, reflection included; the health service stays open
    let ch = channel(&running).await;
    let mut client = pb::planner_service_client::PlannerServiceClient::new(ch.clone());
    let status = client.plan(bearer(plan_request(2.0, 0.0), None)).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    let status = client.plan(bearer(plan_request(2.0, 0.0), Some("nope"))).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    assert!(status.message().contains("invalid bearer token"), "{}", status.message());
    client.plan(bearer(plan_request(2.0, 0.0), Some("tok-b"))).await.unwrap();
    let status = client.get_model_info(bearer(pb::GetModelInfoRequest {}, None)).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut health = tonic_health::pb::health_client::HealthClient::new(ch.clone());
    let check = tonic_health::pb::HealthCheckRequest { service: String::new() };
    health.check(bearer(check, None)).await.unwrap();
    {
        use tonic_reflection::pb::v1::{
            ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest,
        };
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut reflection = ServerReflectionClient::new(ch);
        let status = reflection.server_reflection_info(bearer(tokio_stream::iter([req]), None)).await.unwrap_err();
        assert_eq!(status.code(), Code::Unauthenticated);
    }

    // counted like every other refusal
    let text = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(counter(&text, r#"drama_rejections_total{reason="unauthenticated"}"#) >= 8.0, "{text}");
    let rest = r#"drama_requests_total{code="UNAUTHENTICATED",method="plan",protocol="http"}"#;
    let grpc = r#"drama_requests_total{code="UNAUTHENTICATED",method="plan",protocol="grpc"}"#;
    assert_eq!((counter(&text, rest), counter(&text, grpc)), (2.0, 2.0), "{text}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn nothing_is_exempt_with_none() {
    let running = start(with_tokens("only", &[Exempt::None])).await;
    for path in ["/healthz", "/readyz", "/metrics"] {
        assert_eq!(http().get(url(&running, path)).send().await.unwrap().status(), 401, "{path}");
        let ok = http().get(url(&running, path)).header("authorization", "Bearer only").send().await.unwrap();
        assert_eq!(ok.status(), 200, "{path}");
    }
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel(&running).await);
    let check = || tonic_health::pb::HealthCheckRequest { service: String::new() };
    assert_eq!(health.check(bearer(check(), None)).await.unwrap_err().code(), Code::Unauthenticated);
    health.check(bearer(check(), Some("only"))).await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn without_tokens_authentication_is_off() {
    let running = start(test_config()).await;
    let (status, _) = post_json(&running, "/v1/plan", &plan_request(1.0, 0.0)).await;
    assert_eq!(status, 200);
    running.shutdown();
    running.wait().await.unwrap();
}
