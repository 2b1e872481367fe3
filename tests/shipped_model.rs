//! The model `drama serve` runs by default: the shipped, trained `drama-mini` (models/). It is served and
//! described over both APIs, and it plans held-out synthetic scenes (a split seed no training run used)
//! without collisions, better than constant velocity on the same scenes.

mod common;

use drama::api::pb;

use common::drama_json as drama;

/// The defaults serve the shipped model, and GetModelInfo / `GET /v1/models` say what it is and how it was
/// trained, with the checksum of the committed file.
#[tokio::test]
async fn the_default_server_runs_the_shipped_model_and_describes_it() {
    let mut cfg = common::test_config();
    cfg.model_variant = drama::config::ServeConfig::defaults().model_variant;
    assert_eq!(cfg.model_variant, "drama-mini");
    let running = common::start(cfg).await;
    let mut client = common::grpc(&running).await;
    let info = client.get_model_info(pb::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.default_planner, "drama-mini");
    let card: serde_json::Value =
        serde_json::from_str(include_str!("../models/drama-mini.card.json")).expect("the card is JSON");
    let m = info.planners.iter().find(|p| p.name == "drama-mini").expect("the shipped model is listed");
    assert!(m.is_default);
    assert_eq!(m.model_variant, "drama-mini");
    assert_eq!(m.parameters, 539_217);
    assert_eq!(m.weights_source, "shipped:models/drama-mini.safetensors");
    assert_eq!(m.weights_sha256, card["sha256"].as_str().unwrap());
    assert_eq!(m.training, card["training"].as_str().unwrap());
    assert!(m.training.contains("synthetic"), "{}", m.training);

    let rest = common::http().get(common::url(&running, "/v1/models")).send().await.unwrap();
    assert_eq!(rest.status(), 200);
    let rest: pb::ModelInfo = serde_json::from_value(rest.json().await.unwrap()).unwrap();
    assert_eq!(rest, info);
    running.shutdown();
    running.wait().await.unwrap();
}

/// Held-out scenes (split seed 5; training used 1, 4, 6, 9, 10 and 11, validation 2, 8 and 12, the README's test
/// split 3): the shipped model plans the first eight of them without an at-fault collision and inside the
/// drivable area, its plans turn where the road bends, and over 40 its mean PDMS beats constant velocity's on the
/// same scenes (0.684 against 0.540 for run 6, shipped on 2026-12-17; run 5 0.620). A retrained model must pass the
/// same check.
#[test]
fn the_shipped_model_plans_held_out_scenes_without_collision() {
    let dir = std::env::temp_dir().join(format!("drama-shipped-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let p = |name: &str| dir.join(name).display().to_string();
    let s = drama(&["synth", "--count", "40", "--seed", "5", "--out", &p("data")]);
    assert_eq!(s["scenes"], 40);
    let model = drama(&["eval", "--data", &p("data"), "--json", "--per-scene", &p("model.json")]);
    let cv =
        drama(&["eval", "--planner", "constant-velocity", "--model-variant", "none", "--data", &p("data"), "--json"]);
    let mut scenes: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(dir.join("model.json")).unwrap()).unwrap();
    assert_eq!(scenes.len(), 40);
    scenes.sort_by_key(|s| s["scene"].as_str().unwrap_or_default().to_string());
    for s in &scenes {
        // Each row carries the plan that was scored and the status it was planned from.
        assert_eq!(s["plan"].as_array().map(Vec::len), Some(8), "{s}");
        assert_eq!(s["status"]["acceleration"].as_array().map(Vec::len), Some(2), "{s}");
    }
    for s in &scenes[..8] {
        let r = &s["result"];
        assert_eq!(r["no_at_fault_collisions"], 1.0, "{s}");
        assert_eq!(r["drivable_area_compliance"], 1.0, "{s}");
    }
    // Its plans follow the road: where the status's lateral acceleration says the road bends (drama synth sets
    // a_y from the route's curvature, 0 elsewhere), the final y turns the same way, scaled as the expert's
    // (6-8 m per m/s²) more than as run 4's, which stayed straight (0.01; README, "Plans that follow the road").
    let curves: Vec<(f64, f64)> = scenes
        .iter()
        .map(|s| (s["status"]["acceleration"][1].as_f64().unwrap(), s["plan"][7][1].as_f64().unwrap()))
        .filter(|(ay, _)| ay.abs() > 0.05)
        .collect();
    assert!(!curves.is_empty(), "the 40 scenes hold no curve");
    for (ay, y) in &curves {
        assert!(ay * y > 0.0, "a_y {ay} but final y {y}: {curves:?}");
    }
    let slope = curves.iter().map(|(a, y)| a * y).sum::<f64>() / curves.iter().map(|(a, _)| a * a).sum::<f64>();
    assert!(slope > 2.0, "final y / a_y on the curves is {slope}: {curves:?}");
    let (m, c) = (model["pdms"].as_f64().unwrap(), cv["pdms"].as_f64().unwrap());
    assert!(m > c, "shipped model {m} vs constant velocity {c}");
    std::fs::remove_dir_all(&dir).ok();
}
