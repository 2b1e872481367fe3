//! The bird's-eye picture: golden images of shared NAVSIM cases (compared with a small tolerance, not byte for
//! byte), `POST /v1/render` and `PlanOptions.render` on a real server over HTTP and gRPC, and the web page's
//! routes. `DRAMA_BLESS=1 cargo test --test render` rewrites the golden images after a deliberate change (look
//! at them before committing).

mod common;

use std::path::{Path, PathBuf};

use common::*;
use drama::api::pb;
use tiny_skia::Pixmap;

fn data(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(p)
}

/// How far two pictures are apart: the share of pixels whose channels differ by more than 48, and the mean
/// absolute channel difference.
fn distance(a: &Pixmap, b: &Pixmap) -> (f64, f64) {
    assert_eq!((a.width(), a.height()), (b.width(), b.height()), "picture size");
    let (mut far, mut sum) = (0usize, 0u64);
    for (p, q) in a.pixels().iter().zip(b.pixels()) {
        let d = [p.red().abs_diff(q.red()), p.green().abs_diff(q.green()), p.blue().abs_diff(q.blue())];
        if d.iter().any(|&x| x > 48) {
            far += 1;
        }
        sum += d.iter().map(|&x| x as u64).sum::<u64>();
    }
    let n = a.pixels().len() as f64;
    (far as f64 / n, sum as f64 / (3.0 * n))
}

fn golden(case: &str, planner: Option<&str>) {
    let out_dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("render");
    std::fs::create_dir_all(&out_dir).unwrap();
    let actual_path = out_dir.join(format!("{case}.png"));
    let case_file = ["pdms/cases", "pdms/pdm-closed-cases"]
        .iter()
        .map(|d| data(&format!("{d}/{case}.json")))
        .find(|p| p.exists())
        .expect("a shared case");
    let started = std::time::Instant::now();
    drama::cli::render::navsim_case(&case_file, planner, &actual_path).unwrap();
    eprintln!("{case}: planned, scored and drawn in {:?}", started.elapsed());
    let golden_path = data(&format!("render/{case}.png"));
    if std::env::var_os("DRAMA_BLESS").is_some() {
        std::fs::create_dir_all(golden_path.parent().unwrap()).unwrap();
        std::fs::copy(&actual_path, &golden_path).unwrap();
        return;
    }
    let actual = Pixmap::load_png(&actual_path).unwrap();
    let want = Pixmap::load_png(&golden_path).unwrap_or_else(|e| panic!("{}: {e}", golden_path.display()));
    let (far, mean) = distance(&actual, &want);
    assert!(
        far < 0.002 && mean < 0.5,
        "{case}: {:.3} % of pixels differ, mean difference {mean:.3}; the picture is at {} (DRAMA_BLESS=1 \
         rewrites the golden image)",
        far * 100.0,
        actual_path.display()
    );
}

#[test]
fn golden_rear_ended_not_at_fault() {
    // two agents with futures, the case's own trajectory, the request's reference
    golden("col_rear_ended_not_at_fault", None);
}

#[test]
fn golden_intersection_planned_by_pdm_closed() {
    // a lane graph (polygons derived as PDM-Closed derives them), PDM-Closed's plan and reference
    golden("intersection_straight_through", Some("pdm-closed"));
}

#[test]
fn golden_curve() {
    golden("easy_curve_left_r50", None);
}

#[test]
fn the_tolerance_sees_a_changed_picture() {
    // the comparison itself: a picture is at distance 0 from itself and far from another case's
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("render-tolerance");
    std::fs::create_dir_all(&dir).unwrap();
    let (a, b) = (dir.join("a.png"), dir.join("b.png"));
    drama::cli::render::navsim_case(&data("pdms/cases/easy_curve_left_r50.json"), None, &a).unwrap();
    drama::cli::render::navsim_case(&data("pdms/cases/easy_straight_10mps.json"), None, &b).unwrap();
    let (pa, pb) = (Pixmap::load_png(&a).unwrap(), Pixmap::load_png(&b).unwrap());
    assert_eq!(distance(&pa, &pa), (0.0, 0.0));
    let (far, _) = distance(&pa, &pb);
    assert!(far > 0.002, "two cases differ: {far}");
}

#[test]
fn a_case_without_a_trajectory_needs_pdm_closed() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"));
    let text = std::fs::read_to_string(data("pdms/pdm-closed-cases/intersection_straight_through.json")).unwrap();
    let mut case: serde_json::Value = serde_json::from_str(&text).unwrap();
    case.as_object_mut().unwrap().remove("trajectory").expect("the case has a trajectory to remove");
    let planning_only = dir.join("planning_only.json");
    std::fs::write(&planning_only, case.to_string()).unwrap();
    let e = drama::cli::render::navsim_case(&planning_only, None, &dir.join("x.png")).unwrap_err();
    assert!(e.to_string().contains("--planner pdm-closed"), "{e}");
    // and with it, the case is planned, scored and drawn
    drama::cli::render::navsim_case(&planning_only, Some("pdm-closed"), &dir.join("x.png")).unwrap();
    let e = drama::cli::render::navsim_case(
        &data("pdms/cases/easy_curve_left_r50.json"),
        Some("drama"),
        &dir.join("x.png"),
    )
    .unwrap_err();
    assert!(e.to_string().contains("pdm-closed only"), "{e}");
}

fn example() -> Vec<u8> {
    std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/plan_request.json")).unwrap()
}

/// The example request, planned by constant velocity and scored.
fn example_request() -> pb::PlanRequest {
    let mut req: pb::PlanRequest = serde_json::from_slice(&example()).unwrap();
    let o = req.options.get_or_insert_with(Default::default);
    o.planner = "constant-velocity".into();
    o.score = true;
    req
}

#[tokio::test]
async fn rest_render_answers_a_png_with_the_cameras_and_scores_in_headers() {
    let running = start(test_config()).await;
    let resp = http()
        .post(url(&running, "/v1/render"))
        .header("content-type", "application/json")
        .body(to_json(&example_request()))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), 200);
    let h = resp.headers().clone();
    assert_eq!(h["content-type"], "image/png");
    assert_eq!(h["x-drama-planner"], "constant-velocity");
    let score: f64 = h["x-drama-score"].to_str().unwrap().parse().unwrap();
    assert!((0.0..=1.0).contains(&score));
    assert!(h.contains_key("x-request-id"));
    let png = resp.bytes().await.unwrap();
    let pm = Pixmap::decode_png(&png).unwrap();
    // the camera strip (256 rows) above the 768-row view
    assert_eq!((pm.width(), pm.height()), (1024, 1024));
    // the server counts the call under its own method
    let metrics = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(metrics.contains(r#"drama_requests_total{code="OK",method="render",protocol="http"} 1"#), "{metrics}");
    assert!(metrics.contains(r#"drama_stage_duration_seconds_count{stage="render"} 1"#));

    // a bad request gets the usual JSON error naming the field, not a picture
    let mut bad = example_request();
    bad.scene.as_mut().unwrap().ego.as_mut().unwrap().velocity = Some(pb::Vector2 { x: f64::NAN, y: 0.0 });
    let (status, body) = post_json(&running, "/v1/render", &bad).await;
    assert_eq!(status, 400);
    assert_eq!(body["error"]["code"], "INVALID_ARGUMENT");
    assert!(http_fields(&body).iter().any(|f| f.starts_with("scene.ego.velocity")), "{body}");
    let (status, _) = post_raw(&running, "/v1/render", b"{not json".to_vec()).await;
    assert_eq!(status, 400);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn grpc_plan_carries_the_picture_only_when_asked() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let plain = client.plan(example_request()).await.unwrap().into_inner();
    assert!(plain.render_png.is_empty());
    assert_eq!(plain.timings.unwrap().render_ms, 0.0);
    let mut req = example_request();
    req.options.as_mut().unwrap().render = true;
    let drawn = client.plan(req).await.unwrap().into_inner();
    assert_eq!(drawn.trajectory, plain.trajectory, "drawing does not change the plan");
    assert_eq!(drawn.score, plain.score);
    assert!(drawn.timings.unwrap().render_ms > 0.0);
    let pm = Pixmap::decode_png(&drawn.render_png).unwrap();
    assert_eq!((pm.width(), pm.height()), (1024, 1024));
    // a scene without cameras: the view and the panel only
    let mut req = plan_request(5.0, 0.0);
    req.options = Some(pb::PlanOptions { render: true, ..Default::default() });
    let drawn = client.plan(req).await.unwrap().into_inner();
    let pm = Pixmap::decode_png(&drawn.render_png).unwrap();
    assert_eq!((pm.width(), pm.height()), (1024, 768));
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn the_page_and_its_example_are_served_and_exempt_from_tokens() {
    let mut cfg = test_config();
    cfg.auth_tokens = drama::config::Secret("sesame".into());
    let running = start(cfg).await;
    let page = http().get(url(&running, "/")).send().await.unwrap();
    assert_eq!(page.status(), 200);
    assert!(page.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    assert!(page.headers()["content-security-policy"].to_str().unwrap().contains("default-src 'none'"));
    let html = page.text().await.unwrap();
    assert!(html.contains("<title>DRAMA planner</title>") && !html.contains("http://") && !html.contains("https://"));
    let ex = http().get(url(&running, "/v1/example")).send().await.unwrap();
    assert_eq!(ex.status(), 200);
    assert_eq!(ex.bytes().await.unwrap().as_ref(), example().as_slice());
    // planning still needs the token
    let resp = http().post(url(&running, "/v1/render")).body(to_json(&example_request())).send().await.unwrap();
    assert_eq!(resp.status(), 401);
    running.shutdown();
    running.wait().await.unwrap();
}
