//! Every NAVSIM reference case through the CLI (`drama score`, `drama plan --planner pdm-closed`) and through
//! the real server (Score and Plan over gRPC and REST), compared with the numbers NAVSIM's own code produced.
//! The library path is checked in `src/pdm/tests.rs`.

mod common;

use std::{path::PathBuf, process::Command};

use common::*;
use drama::api::{convert, pb};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_drama");
const KEYS: [&str; 7] = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
    "score",
];

fn cases(dir: &str) -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/pdms").join(dir);
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .collect();
    v.sort();
    assert!(!v.is_empty());
    v
}

fn all_cases() -> Vec<PathBuf> {
    let mut v = cases("cases");
    v.extend(cases("pdm-closed-cases"));
    v
}

fn read(path: &PathBuf) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Discrete sub-scores exactly, continuous ones to 1e-6.
fn assert_matches(name: &str, got: &Value, expected: &Value) {
    for key in KEYS {
        let (g, e) = (got[key].as_f64().unwrap(), expected[key].as_f64().unwrap());
        if key == "ego_progress" || key == "score" {
            assert!((g - e).abs() <= 1e-6, "{name}: {key} = {g}, NAVSIM {e}");
        } else {
            assert_eq!(g, e, "{name}: {key}");
        }
    }
}

#[test]
fn score_command_reproduces_every_case() {
    for path in all_cases() {
        let case = read(&path);
        let out = Command::new(BIN).args(["score", "--navsim-case"]).arg(&path).output().unwrap();
        assert!(out.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        let keys: Vec<&str> = got.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(keys.len(), KEYS.len(), "exactly the keys of expected: {keys:?}");
        assert_matches(&path.display().to_string(), &got, &case["expected"]);
    }
}

#[test]
fn score_command_averages_several_cases_as_navsim() {
    let paths = cases("cases");
    let out = Command::new(BIN).arg("score").arg("--navsim-case").args(&paths).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["scenes"].as_u64(), Some(paths.len() as u64));
    assert_eq!(got["scored"].as_u64(), Some(paths.len() as u64));
    for key in KEYS {
        let mean = paths.iter().map(|p| read(p)["expected"][key].as_f64().unwrap()).sum::<f64>() / paths.len() as f64;
        let avg = got["average"][key].as_f64().unwrap();
        assert!((avg - mean).abs() < 1e-6, "{key}: {avg} vs NAVSIM's mean {mean}");
    }
}

#[test]
fn score_debug_adds_the_simulated_states() {
    let path = &cases("cases")[0];
    let case = read(path);
    let out = Command::new(BIN).args(["score", "--debug", "--navsim-case"]).arg(path).output().unwrap();
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let dbg = got["debug"]["prediction"]["simulated_states_10hz"].as_array().expect("simulated states");
    let want = case["debug"]["prediction"]["simulated_states_10hz"].as_array().unwrap();
    assert_eq!(dbg.len(), 41);
    for (g, w) in dbg.iter().zip(want) {
        for (a, b) in g.as_array().unwrap().iter().zip(w.as_array().unwrap()) {
            assert!((a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-6);
        }
    }
}

/// EPDMS values: {0, 0.5, 1} sub-scores and EC exactly (null where NAVSIM has none), EP to 1e-6, EPDMS to 1e-9,
/// and exactly the keys of `expected`.
fn assert_epdms_matches(name: &str, got: &Value, expected: &Value) {
    let want = expected.as_object().unwrap();
    assert_eq!(got.as_object().unwrap().len(), want.len(), "{name}: exactly the keys of expected: {got}");
    for (key, e) in want {
        match (got[key].as_f64(), e.as_f64()) {
            (Some(g), Some(e)) => {
                let tol = match key.as_str() {
                    "ego_progress" => 1e-6,
                    "epdms" => 1e-9,
                    _ => 0.0,
                };
                assert!((g - e).abs() <= tol, "{name}: {key} = {g}, NAVSIM {e}");
            }
            _ => assert!(got[key].is_null() && e.is_null(), "{name}: {key} = {}, NAVSIM {e}", got[key]),
        }
    }
}

#[test]
fn epdms_score_command_scores_the_cases_as_one_batch() {
    let paths = cases("epdms-cases");
    for (version, key) in [(None, "expected"), (Some("2.2"), "expected"), (Some("2.1.2"), "expected_navsim_v2_1_2")] {
        let mut cmd = Command::new(BIN);
        cmd.args(["score", "--metric", "epdms"]);
        if let Some(v) = version {
            cmd.args(["--navsim-version", v]);
        }
        let out = cmd.arg("--navsim-case").args(&paths).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(got["scenes"].as_u64(), Some(paths.len() as u64));
        assert_eq!(got["scored"].as_u64(), Some(paths.len() as u64));
        assert_eq!(got["navsim_version"], version.unwrap_or("2.2"));
        for path in &paths {
            let name = path.display().to_string();
            assert_epdms_matches(&name, &got["per_scene"][&name], &read(path)[key]);
        }
        let mean = paths.iter().map(|p| read(p)[key]["epdms"].as_f64().unwrap()).sum::<f64>() / paths.len() as f64;
        assert!((got["average"]["epdms"].as_f64().unwrap() - mean).abs() < 1e-9);
        // EC averages over the frames that have it (one here)
        assert_eq!(got["average"]["two_frame_extended_comfort"].as_f64(), Some(1.0));
    }
    // one frame alone has no predecessor: EC null, its weight removed
    let later = paths.iter().find(|p| p.ends_with("clean_straight_frame1.json")).unwrap();
    let out = Command::new(BIN).args(["score", "--metric", "epdms", "--navsim-case"]).arg(later).output().unwrap();
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let scene = &got["per_scene"][later.display().to_string()];
    assert!(scene["two_frame_extended_comfort"].is_null(), "{got}");
    assert_eq!(scene["epdms"].as_f64(), Some(1.0));
}

#[test]
fn epdms_scores_a_v1_case_and_pdms_ignores_the_v2_fields() {
    let v1 = &cases("cases")[0];
    let out = Command::new(BIN).args(["score", "--metric", "epdms", "--navsim-case"]).arg(v1).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got["per_scene"][v1.display().to_string()]["history_comfort"].as_f64(), Some(1.0));
    // an EPDMS case is a valid v1 case: `--metric pdms` (the default) prints the v1 keys
    let v2 = &cases("epdms-cases")[0];
    let out = Command::new(BIN).args(["score", "--navsim-case"]).arg(v2).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got.as_object().unwrap().len(), KEYS.len());
    let bad = Command::new(BIN)
        .args(["score", "--metric", "epdms", "--navsim-version", "3.0", "--navsim-case"])
        .arg(v2)
        .output()
        .unwrap();
    assert!(!bad.status.success());
}

#[test]
fn pdm_closed_command_reproduces_every_case() {
    let dir = tempfile::tempdir().unwrap();
    let originals = cases("pdm-closed-cases");
    // a case that is only planned needs no plan under test: each again without its `trajectory`
    let mut runs = Vec::new();
    for path in &originals {
        let mut case = read(path);
        runs.push((path.clone(), path.clone()));
        if case.as_object_mut().unwrap().remove("trajectory").is_some() {
            let stripped = dir.path().join(path.file_name().unwrap());
            std::fs::write(&stripped, serde_json::to_vec(&case).unwrap()).unwrap();
            runs.push((stripped, path.clone()));
        }
    }
    assert!(runs.len() > originals.len(), "some cases carry a trajectory to strip");
    for (input, path) in runs {
        let case = read(&path);
        let out =
            Command::new(BIN).args(["plan", "--planner", "pdm-closed", "--navsim-case"]).arg(&input).output().unwrap();
        assert!(out.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
        let got: Value = serde_json::from_slice(&out.stdout).unwrap();
        let chosen = &case["pdm_closed"]["chosen"];
        assert_eq!(got["proposal"]["index"], chosen["proposal_index"], "{}", path.display());
        assert_eq!(got["proposal"]["lateral_offset_m"].as_f64(), chosen["lateral_offset_m"].as_f64());
        let want = case["pdm_closed"]["poses_ego_frame"].as_array().unwrap();
        let poses = got["poses"].as_array().unwrap();
        assert_eq!(poses.len(), 8);
        for (g, w) in poses.iter().zip(want) {
            for (a, b) in g.as_array().unwrap().iter().zip(w.as_array().unwrap()) {
                assert!((a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-6, "{}", path.display());
            }
        }
    }
}

fn score_json(s: &pb::PdmScore) -> Value {
    serde_json::json!({
        "no_at_fault_collisions": s.no_at_fault_collisions,
        "drivable_area_compliance": s.drivable_area_compliance,
        "ego_progress": s.ego_progress,
        "time_to_collision_within_bound": s.time_to_collision_within_bound,
        "comfort": s.comfort,
        "driving_direction_compliance": s.driving_direction_compliance,
        "score": s.score,
    })
}

fn score_request(path: &PathBuf) -> pb::ScoreRequest {
    let (scene, trajectory) = drama::pdm::case::load(path).unwrap();
    pb::ScoreRequest {
        request_id: path.file_stem().unwrap().to_string_lossy().into_owned(),
        scene: Some(pb::SceneBundle { scoring: Some(convert::scoring_to_pb(&scene)), ..Default::default() }),
        trajectory: Some(convert::trajectory_to_pb(&trajectory)),
        ..Default::default()
    }
}

fn epdms_json(s: &pb::EpdmsScore) -> Value {
    serde_json::json!({
        "no_at_fault_collisions": s.no_at_fault_collisions,
        "drivable_area_compliance": s.drivable_area_compliance,
        "driving_direction_compliance": s.driving_direction_compliance,
        "traffic_light_compliance": s.traffic_light_compliance,
        "ego_progress": s.ego_progress,
        "time_to_collision_within_bound": s.time_to_collision_within_bound,
        "lane_keeping": s.lane_keeping,
        "history_comfort": s.history_comfort,
        "two_frame_extended_comfort": s.two_frame_extended_comfort,
        "epdms": s.epdms,
    })
}

fn batch_request(paths: &[PathBuf], version: pb::NavsimVersion) -> pb::ScoreBatchRequest {
    pb::ScoreBatchRequest {
        request_id: "navtest".into(),
        items: paths
            .iter()
            .map(|p| {
                let r = score_request(p);
                pb::ScoreBatchItem { scene: r.scene, trajectory: r.trajectory }
            })
            .collect(),
        metric: pb::ScoreMetric::Epdms as i32,
        navsim_version: version as i32,
        timeout_ms: 0,
    }
}

#[tokio::test]
async fn score_batch_rpc_and_rest_reproduce_every_epdms_case() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let paths = cases("epdms-cases");
    for (version, key, name) in [
        (pb::NavsimVersion::Unspecified, "expected", "2.2"),
        (pb::NavsimVersion::V212, "expected_navsim_v2_1_2", "2.1.2"),
    ] {
        let req = batch_request(&paths, version);
        let resp = client.score_batch(req.clone()).await.unwrap().into_inner();
        assert_eq!(resp.scored as usize, paths.len());
        assert_eq!(resp.results.len(), paths.len());
        for (path, r) in paths.iter().zip(&resp.results) {
            let Some(pb::score_batch_result::Result::Epdms(e)) = &r.result else { panic!("{r:?}") };
            assert_eq!(e.navsim_version, name);
            assert!(e.human_filter_applied, "every shared case is an ORIGINAL frame with an expert");
            assert_epdms_matches(&path.display().to_string(), &epdms_json(e), &read(path)[key]);
        }
        let avg = resp.average_epdms.clone().unwrap();
        let mean = paths.iter().map(|p| read(p)[key]["epdms"].as_f64().unwrap()).sum::<f64>() / paths.len() as f64;
        assert!((avg.epdms - mean).abs() < 1e-9);
        let (status, body) = post_json(&running, "/v1/score/batch", &req).await;
        assert_eq!(status, 200, "{body}");
        let rest: pb::ScoreBatchResponse = serde_json::from_value(body).unwrap();
        assert_eq!(rest.results, resp.results, "REST and gRPC disagree");
    }
    let metrics = http().get(url(&running, "/metrics")).send().await.unwrap().text().await.unwrap();
    // 8 frames, two releases, both surfaces
    let count = metrics.lines().find(|l| l.starts_with("drama_pdm_score_count{metric=\"epdms\"}"));
    assert_eq!(count.and_then(|l| l.rsplit(' ').next()), Some("32"), "{metrics}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn score_rpc_gives_epdms_and_extended_comfort_from_the_previous_frame() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    for path in cases("epdms-cases") {
        let case = read(&path);
        let name = path.display().to_string();
        let req = pb::ScoreRequest { metric: pb::ScoreMetric::Epdms as i32, ..score_request(&path) };
        let resp = client.score(req.clone()).await.unwrap_or_else(|e| panic!("{name}: {e:?}")).into_inner();
        assert!(resp.score.is_none());
        let e = resp.epdms.unwrap();
        // a lone frame has no predecessor: EC is absent (the one frame with EC scores 1 everywhere, so its
        // EPDMS is 1 either way)
        let mut want = case["expected"].clone();
        want["two_frame_extended_comfort"] = Value::Null;
        assert_epdms_matches(&name, &epdms_json(&e), &want);
        let (status, body) = post_json(&running, "/v1/score", &req).await;
        assert_eq!(status, 200, "{name}: {body}");
        let rest: pb::ScoreResponse = serde_json::from_value(body).unwrap();
        assert_eq!(rest.epdms.unwrap(), e, "{name}: REST and gRPC disagree");
    }
    // frame 1 with frame 0 as its previous frame: EC = 1 as in the batch
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/pdms/epdms-cases");
    let (f0, t0) = drama::pdm::case::load(dir.join("clean_straight_frame0.json")).unwrap();
    let previous = pb::PreviousFrame {
        ego_state: convert::scoring_to_pb(&f0).ego_state,
        trajectory: Some(convert::trajectory_to_pb(&t0)),
        start_time_s: 100.0,
    };
    let frame1 = dir.join("clean_straight_frame1.json");
    let req = pb::ScoreRequest {
        metric: pb::ScoreMetric::Epdms as i32,
        previous_frame: Some(previous.clone()),
        ..score_request(&frame1)
    };
    let e = client.score(req.clone()).await.unwrap().into_inner().epdms.unwrap();
    assert_epdms_matches("frame1 with previous", &epdms_json(&e), &read(&frame1)["expected"]);
    // a previous frame too far back is the client's error, named
    let far = pb::ScoreRequest {
        previous_frame: Some(pb::PreviousFrame { start_time_s: 99.0, ..previous.clone() }),
        ..req.clone()
    };
    let status = client.score(far.clone()).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert_eq!(grpc_fields(&status), vec!["previous_frame.start_time_s".to_string()]);
    let (code, body) = post_json(&running, "/v1/score", &far).await;
    assert_eq!(code, 400);
    assert_eq!(http_fields(&body), vec!["previous_frame.start_time_s".to_string()]);
    // previous_frame is only read with EPDMS
    let pdms = pb::ScoreRequest { metric: pb::ScoreMetric::Pdms as i32, ..req };
    let status = client.score(pdms).await.unwrap_err();
    assert_eq!(grpc_fields(&status), vec!["previous_frame".to_string()]);
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn score_batch_answers_a_bad_item_in_place() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let paths = cases("epdms-cases");
    let mut req = batch_request(&paths[..3], pb::NavsimVersion::V22);
    // item 1: a past state after t = 0 (the scorer's check); item 2: no trajectory (the API's check)
    let ctx = req.items[1].scene.as_mut().unwrap().scoring.as_mut().unwrap();
    ctx.epdms.as_mut().unwrap().past_states[0].t = 0.5;
    req.items[2].trajectory = None;
    let resp = client.score_batch(req.clone()).await.unwrap().into_inner();
    assert_eq!(resp.scored, 1);
    let fields = |r: &pb::ScoreBatchResult| match &r.result {
        Some(pb::score_batch_result::Result::Error(e)) => {
            assert_eq!(e.code, "INVALID_ARGUMENT");
            e.details.iter().map(|d| d.field.clone()).collect::<Vec<_>>()
        }
        other => panic!("{other:?}"),
    };
    assert!(matches!(resp.results[0].result, Some(pb::score_batch_result::Result::Epdms(_))));
    assert!(fields(&resp.results[1]).contains(&"items[1].scene.scoring.epdms.past_states[0].t".to_string()));
    assert_eq!(fields(&resp.results[2]), vec!["items[2].trajectory".to_string()]);
    // the envelope is checked as a whole
    let empty = pb::ScoreBatchRequest { items: Vec::new(), ..req.clone() };
    let status = client.score_batch(empty.clone()).await.unwrap_err();
    assert_eq!(grpc_fields(&status), vec!["items".to_string()]);
    let (code, body) = post_json(&running, "/v1/score/batch", &empty).await;
    assert_eq!(code, 400);
    assert_eq!(http_fields(&body), vec!["items".to_string()]);
    let mut cfg = test_config();
    cfg.max_batch_items = 2;
    let small = start(cfg).await;
    let status = grpc(&small).await.score_batch(req).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    small.shutdown();
    small.wait().await.unwrap();
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn plan_with_pdm_closed_scored_with_epdms() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    let path = &cases("epdms-cases")[0];
    let (mut scene, _) = drama::pdm::case::load(path).unwrap();
    scene.reference = None;
    let req = pb::PlanRequest {
        request_id: "epdms-plan".into(),
        scene: Some(pb::SceneBundle {
            ego: Some(ego(scene.ego.vx, scene.ego.vy)),
            scoring: Some(convert::scoring_to_pb(&scene)),
            ..Default::default()
        }),
        options: Some(pb::PlanOptions {
            planner: "pdm-closed".into(),
            score: true,
            metric: pb::ScoreMetric::Epdms as i32,
            ..Default::default()
        }),
    };
    let resp = client.plan(req.clone()).await.unwrap().into_inner();
    assert!(resp.score.is_none());
    let e = resp.epdms.unwrap();
    assert_eq!(e.reference_source, "pdm-closed");
    assert_eq!(e.two_frame_extended_comfort, None);
    // PDM-Closed planning the clean straight road, scored against its own 10 Hz trajectory: every discrete
    // sub-score 1, EP a hair below (its 8 poses are resampled)
    let discrete = [e.no_at_fault_collisions, e.drivable_area_compliance, e.driving_direction_compliance];
    assert!(
        discrete.iter().chain([&e.traffic_light_compliance, &e.lane_keeping, &e.history_comfort]).all(|&x| x == 1.0)
    );
    assert!(e.epdms > 0.99 && e.human_filter_applied, "{e:?}");
    let (code, body) = post_json(&running, "/v1/plan", &req).await;
    assert_eq!(code, 200, "{body}");
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn score_rpc_and_rest_reproduce_every_case() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    for path in all_cases() {
        let case = read(&path);
        let name = path.display().to_string();
        let req = score_request(&path);
        let resp = client.score(req.clone()).await.unwrap_or_else(|e| panic!("{name}: {e:?}")).into_inner();
        let score = resp.score.unwrap();
        assert_eq!(score.reference_source, "request");
        assert_matches(&name, &score_json(&score), &case["expected"]);

        let (status, body) = post_json(&running, "/v1/score", &req).await;
        assert_eq!(status, 200, "{name}: {body}");
        let rest: pb::ScoreResponse = serde_json::from_value(body).unwrap();
        assert_eq!(rest.score.unwrap(), score, "{name}: REST and gRPC disagree");
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn plan_with_pdm_closed_and_scoring_matches_navsim() {
    let running = start(test_config()).await;
    let mut client = grpc(&running).await;
    for path in cases("pdm-closed-cases") {
        let case = read(&path);
        let name = path.display().to_string();
        let (mut scene, _) = drama::pdm::case::load(&path).unwrap();
        // Live requests have no metric cache: PDM-Closed supplies the reference itself.
        scene.reference = None;
        let e = &case["ego_initial_state"];
        let req = pb::PlanRequest {
            request_id: name.clone(),
            scene: Some(pb::SceneBundle {
                ego: Some(pb::EgoStatus {
                    velocity: Some(pb::Vector2 { x: e["vx"].as_f64().unwrap(), y: e["vy"].as_f64().unwrap() }),
                    acceleration: Some(pb::Vector2 { x: e["ax"].as_f64().unwrap(), y: e["ay"].as_f64().unwrap() }),
                    driving_command: pb::DrivingCommand::Unknown as i32,
                }),
                scoring: Some(convert::scoring_to_pb(&scene)),
                ..Default::default()
            }),
            options: Some(pb::PlanOptions { planner: "pdm-closed".into(), score: true, ..Default::default() }),
        };
        let resp = client.plan(req).await.unwrap_or_else(|e| panic!("{name}: {e:?}")).into_inner();
        assert_eq!(resp.planner, "pdm-closed");
        let want = case["pdm_closed"]["poses_ego_frame"].as_array().unwrap();
        for (g, w) in resp.trajectory.unwrap().poses.iter().zip(want) {
            let w: Vec<f64> = w.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!((g.x - w[0]).abs() < 1e-6 && (g.y - w[1]).abs() < 1e-6 && (g.heading - w[2]).abs() < 1e-6);
        }
        let score = resp.score.unwrap();
        assert_eq!(score.reference_source, "pdm-closed");
        assert_matches(&name, &score_json(&score), &case["expected"]);
    }
    running.shutdown();
    running.wait().await.unwrap();
}

#[tokio::test]
async fn semantic_scoring_errors_name_the_field() {
    let running = start(test_config()).await;
    let mut req = score_request(&cases("cases")[0]);
    // A zero-area polygon passes the structural checks but not the scorer's.
    let poly = &mut req.scene.as_mut().unwrap().scoring.as_mut().unwrap().polygons[0];
    for p in &mut poly.exterior {
        p.y = 0.0;
    }
    let status = grpc(&running).await.score(req.clone()).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    let fields = grpc_fields(&status);
    assert!(fields.iter().any(|f| f == "scene.scoring.polygons[0].exterior"), "{fields:?}");
    let (code, body) = post_json(&running, "/v1/score", &req).await;
    assert_eq!(code, 400);
    assert_eq!(http_fields(&body), fields);
    running.shutdown();
    running.wait().await.unwrap();
}
