//! EPDMS against every shared case scored by NAVSIM's own v2 code (both releases), and the traps of
//! `tests/data/pdms/EPDMS.md` one by one.

use super::*;
use crate::pdm::case;
use crate::pdm::geometry::P2;
use crate::pdm::observation::occupancy::DrivableMap;
use crate::pdm::scoring::metrics::{EgoBoxes, lane_keeping};
use crate::pdm::{REAR_AXLE_TO_CENTER, si};
use crate::scene::context::{MapLayer, MapPolygon, TrafficLightStatus};
use serde_json::Value;

fn case_files() -> Vec<std::path::PathBuf> {
    let d = format!("{}/tests/data/pdms/epdms-cases", env!("CARGO_MANIFEST_DIR"));
    let mut v: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    v.sort();
    assert!(v.len() >= 8);
    v
}

fn raw(path: &std::path::Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn loaded() -> Vec<(std::path::PathBuf, ScoringScene, Trajectory)> {
    case_files()
        .into_iter()
        .map(|p| {
            let (s, t) = case::load(&p).unwrap();
            (p, s, t)
        })
        .collect()
}

/// {0, 0.5, 1} sub-scores and EC exactly, EP to 1e-6, EPDMS to 1e-9.
fn check(name: &str, got: &EpdmsResult, expected: &Value) -> Vec<String> {
    let j = got.to_json();
    let mut fails = Vec::new();
    let keys: Vec<&String> = expected.as_object().unwrap().keys().collect();
    assert_eq!(j.as_object().unwrap().len(), keys.len(), "{name}: exactly the keys of expected");
    for k in keys {
        let (a, b) = (&j[k.as_str()], &expected[k.as_str()]);
        let ok = match (a.as_f64(), b.as_f64()) {
            (Some(a), Some(b)) => {
                let tol = match k.as_str() {
                    "ego_progress" => 1e-6,
                    "epdms" => 1e-9,
                    _ => 0.0,
                };
                (a - b).abs() <= tol
            }
            _ => a.is_null() && b.is_null(),
        };
        if !ok {
            fails.push(format!("{name}: {k} ours {a} NAVSIM {b}"));
        }
    }
    fails
}

fn run_all(version: NavsimVersion, expected_key: &str) {
    let cases = loaded();
    let items: Vec<(&ScoringScene, &Trajectory)> = cases.iter().map(|(_, s, t)| (s, t)).collect();
    let results = score_batch(&items, version);
    let mut fails = Vec::new();
    for ((path, _, _), r) in cases.iter().zip(&results) {
        let name = path.file_name().unwrap().to_string_lossy();
        match r {
            Ok(r) => fails.extend(check(&name, r, &raw(path)[expected_key])),
            Err(e) => fails.push(format!("{name}: {e}")),
        }
    }
    assert!(fails.is_empty(), "{}", fails.join("\n"));
}

#[test]
fn every_case_matches_navsim_v2_2() {
    run_all(NavsimVersion::V2_2, "expected");
}

#[test]
fn every_case_matches_navsim_v2_1_2() {
    run_all(NavsimVersion::V2_1_2, "expected_navsim_v2_1_2");
}

#[test]
fn the_batch_order_does_not_matter() {
    let mut cases = loaded();
    let forward: Vec<_> = {
        let items: Vec<_> = cases.iter().map(|(_, s, t)| (s, t)).collect();
        score_batch(&items, NavsimVersion::V2_2)
    };
    cases.reverse();
    let items: Vec<_> = cases.iter().map(|(_, s, t)| (s, t)).collect();
    let mut backward = score_batch(&items, NavsimVersion::V2_2);
    backward.reverse();
    assert_eq!(forward, backward);
}

fn max_diff(ours: &[StateArray], theirs: &Value) -> f64 {
    let rows = theirs.as_array().unwrap();
    assert_eq!(ours.len(), rows.len());
    ours.iter()
        .zip(rows)
        .flat_map(|(o, t)| o.iter().zip(t.as_array().unwrap()).map(|(a, b)| (a - b.as_f64().unwrap()).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn intermediate_values_match_navsim() {
    for (path, scene, plan) in loaded() {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let c = raw(&path);
        let d = &c["debug"];
        let f = score_frame(&scene, &plan, NavsimVersion::V2_2).unwrap();
        assert!(max_diff(&f.simulated_states, &d["prediction"]["simulated_states_10hz"]) < 1e-6, "{name}");
        assert!(max_diff(&f.debug.reference_states_10hz, &d["reference"]["simulated_states_10hz"]) < 1e-6, "{name}");
        let hist = &d["history_comfort_checks_padded"]["history_states_10hz"];
        assert!(max_diff(&f.debug.history_states_10hz, hist) < 1e-9, "{name}: history states");
        let human = f.debug.human.as_ref().expect("ORIGINAL frames run the human filter");
        assert!(max_diff(f.debug.human_states_10hz.as_ref().unwrap(), &d["human"]["simulated_states_10hz"]) < 1e-6);
        for (ours, theirs, row) in [
            (&f.debug.reference, "reference_metrics", "reference"),
            (&f.debug.prediction_before_human_filter, "prediction_before_human_filter", "prediction"),
            (human, "human_metrics", "human"),
        ] {
            let t = &d[theirs];
            let o = serde_json::to_value(ours).unwrap();
            for k in [
                "no_at_fault_collisions",
                "drivable_area_compliance",
                "driving_direction_compliance",
                "traffic_light_compliance",
                "time_to_collision_within_bound",
                "lane_keeping",
                "history_comfort",
                "multiplicative_metrics_prod",
            ] {
                assert_eq!(o[k].as_f64(), t[k].as_f64(), "{name}: {theirs}.{k}");
            }
            for k in ["ego_progress", "pdm_score"] {
                assert!((o[k].as_f64().unwrap() - t[k].as_f64().unwrap()).abs() < 1e-6, "{name}: {theirs}.{k}");
            }
            let r = &d[row];
            assert!((ours.raw_progress_m - r["raw_progress_m"].as_f64().unwrap()).abs() < 1e-6, "{name}");
            assert_eq!(o["first_at_fault_collision_step"], r["first_at_fault_collision_step"], "{name}: {row}");
            assert_eq!(o["first_ttc_violation_step"], r["first_ttc_violation_step"], "{name}: {row}");
            for (k, flags) in r["ego_area_flags_per_step"].as_object().unwrap() {
                let theirs: Vec<bool> = flags
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|b| b.as_f64() == Some(1.0) || b == &Value::Bool(true))
                    .collect();
                let mine: Vec<bool> = serde_json::from_value(o["ego_area_flags_per_step"][k].clone()).unwrap();
                assert_eq!(mine, theirs, "{name}: {row}.{k}");
            }
        }
        let checks = serde_json::to_value(f.debug.prediction_before_human_filter.history_comfort_checks).unwrap();
        for k in ["lon_accel", "lat_accel", "jerk_magnitude", "lon_jerk", "yaw_accel", "yaw_rate"] {
            assert_eq!(checks[k], d["history_comfort_checks_padded"][k], "{name}: HC {k}");
        }
    }
}

#[test]
fn a_v1_case_is_a_lone_frame_without_history() {
    let p = format!("{}/tests/data/pdms/cases", env!("CARGO_MANIFEST_DIR"));
    let path =
        std::fs::read_dir(p).unwrap().flatten().map(|e| e.path()).find(|p| p.extension().is_some_and(|x| x == "json"));
    let (scene, plan) = case::load(path.unwrap()).unwrap();
    assert_eq!(scene.epdms, Default::default());
    let r = score_batch(&[(&scene, &plan)], NavsimVersion::V2_2).remove(0).unwrap();
    assert_eq!(r.two_frame_extended_comfort, None);
    assert_eq!(r.sub.history_comfort, 1.0);
    let f = score_frame(&scene, &plan, NavsimVersion::V2_2).unwrap();
    assert!(f.debug.human.is_none(), "no expert trajectory, no human filter");
}

#[test]
fn ec_weight_is_removed_without_a_predecessor() {
    let cases = loaded();
    let (_, scene, plan) = cases.iter().find(|(p, _, _)| p.ends_with("hc_past_jerk.json")).unwrap();
    let f = score_frame(scene, plan, NavsimVersion::V2_2).unwrap();
    assert_eq!(f.finish(None).epdms, 12.0 / 14.0);
    assert_eq!(f.finish(Some(1.0)).epdms, 14.0 / 16.0);
    assert_eq!(f.finish(Some(0.0)).epdms, 12.0 / 16.0);
}

fn id(log: &str, t: f64) -> FrameId {
    FrameId { token: format!("{log}@{t}"), log_name: log.into(), start_time_s: t }
}

#[test]
fn adjacent_frames_are_logged_frames_of_one_log_at_most_055_s_apart() {
    let (a0, a1, a2, a3) = (id("a", 100.0), id("a", 100.5), id("a", 101.5), id("a", 102.05));
    let (b0, s0, n0, n1) = (id("b", 100.0), id("a", 100.55), id("", 100.0), id("", 100.5));
    let frames = vec![
        Some((&a2, SceneType::Original)),
        Some((&a0, SceneType::Original)),
        Some((&b0, SceneType::Original)),
        Some((&a1, SceneType::Original)),
        None,
        Some((&a3, SceneType::Original)),
        Some((&s0, SceneType::Synthetic)),
        Some((&n0, SceneType::Original)),
        Some((&n1, SceneType::Original)),
    ];
    // a1 follows a0; a2 is 1 s after a1; a3 is 0.55 s after a2 (inclusive); other logs, synthetic frames and
    // frames without a log name take no part
    assert_eq!(predecessors(&frames), vec![None, None, None, Some(1), None, Some(0), None, None, None]);
}

fn straight_states(n: usize, speed: f64) -> Vec<StateArray> {
    (0..n)
        .map(|k| {
            let mut s = [0.0; 11];
            s[si::X] = speed * 0.1 * k as f64;
            s[si::VX] = speed;
            s
        })
        .collect()
}

#[test]
fn extended_comfort_pairs_overlapping_states_and_needs_a_valid_gap() {
    let a = straight_states(41, 10.0);
    let e = extended_comfort_between(&a, &a, 0.5).unwrap();
    assert!(e.passes() && e.acceleration_rms == 0.0);
    assert!(extended_comfort_between(&a, &a, 0.0).is_none(), "NAVSIM asserts 0 < gap");
    assert!(extended_comfort_between(&a, &a, 0.55).is_none(), "NAVSIM asserts gap < 0.55");
    assert!(extended_comfort_between(&a, &a, 0.04).is_none(), "no overlap offset");
    // the previous frame braked hard where the current one cruises: the acceleration differs
    let mut b = a.clone();
    for s in &mut b[20..] {
        s[si::AX] = -3.0;
    }
    assert!(!extended_comfort_between(&a, &b, 0.5).unwrap().passes());
}

#[test]
fn traffic_lights_hold_each_keyframe_for_five_steps() {
    let poly = MapPolygon {
        token: "lc".into(),
        layer: MapLayer::LaneConnector,
        exterior: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
    };
    let red = |r: bool| vec![TrafficLightStatus { lane_connector_id: "lc".into(), is_red: r }];
    let statuses = vec![red(false), red(false), red(false), red(true), red(false)];
    let lights = RedLights::new(&statuses, std::slice::from_ref(&poly), &["lc".to_string()]);
    let red_steps: Vec<usize> = (0..41).filter(|&k| !lights.at_step(k).is_empty()).collect();
    assert_eq!(red_steps, (15..20).collect::<Vec<_>>(), "keyframe 3 holds for steps 15..19, keyframe 4 is green");
    let off_route = RedLights::new(&statuses, &[poly], &[]);
    assert!((0..41).all(|k| off_route.at_step(k).is_empty()), "only on-route connectors count");
}

/// States whose box centre is at (x_k, y_k).
fn centred(points: &[P2]) -> Vec<StateArray> {
    points
        .iter()
        .map(|c| {
            let mut s = [0.0; 11];
            s[si::X] = c[0] - REAR_AXLE_TO_CENTER;
            s[si::Y] = c[1];
            s
        })
        .collect()
}

#[test]
fn lane_keeping_counts_across_an_intersection_without_resetting() {
    let centerline = PdmPath::new((0..200).map(|i| [i as f64, 0.0, 0.0]).collect());
    let isec = MapPolygon {
        token: "isec".into(),
        layer: MapLayer::Intersection,
        exterior: vec![[20.0, -10.0], [30.0, -10.0], [30.0, 10.0], [20.0, 10.0]],
    };
    let map = DrivableMap::new(&[isec]);
    // 16 steps 1 m off before the intersection, 5 inside it, 11 off after: 27 counted in a row
    let mut pts: Vec<P2> = (0..16).map(|k| [4.0 + k as f64, 1.0]).collect();
    pts.extend((0..5).map(|k| [22.0 + k as f64, 1.0]));
    pts.extend((0..11).map(|k| [31.0 + k as f64, 1.0]));
    assert_eq!(lane_keeping(&EgoBoxes::new(&centred(&pts)), &centerline, &map), 0.0);
    // one step back on the line resets the run: 16 and 10
    pts[21] = [31.0, 0.0];
    assert_eq!(lane_keeping(&EgoBoxes::new(&centred(&pts)), &centerline, &map), 1.0);
    // 19 steps are not enough, 20 are
    let off: Vec<P2> = (0..19).map(|k| [40.0 + k as f64, 0.6]).collect();
    assert_eq!(lane_keeping(&EgoBoxes::new(&centred(&off)), &centerline, &map), 1.0);
    let off: Vec<P2> = (0..20).map(|k| [40.0 + k as f64, 0.6]).collect();
    assert_eq!(lane_keeping(&EgoBoxes::new(&centred(&off)), &centerline, &map), 0.0);
}

#[test]
fn the_human_filter_rescues_only_exact_zeros() {
    let cases = loaded();
    let (_, scene, plan) = cases.iter().find(|(p, _, _)| p.ends_with("clean_straight_frame0.json")).unwrap();
    let f = score_frame(scene, plan, NavsimVersion::V2_2).unwrap();
    let mut p = f.plan.clone();
    p.sub.no_at_fault_collisions = 0.0;
    p.sub.driving_direction_compliance = 0.5;
    let mut h = f.plan.clone();
    h.sub.no_at_fault_collisions = 0.0;
    h.sub.driving_direction_compliance = 0.5;
    assert!(apply_human_filter(&mut p, &h));
    assert_eq!(p.sub.no_at_fault_collisions, 1.0, "a zero is rescued");
    assert_eq!(p.sub.driving_direction_compliance, 0.5, "a 0.5 is never rescued");
    let mut q = f.plan.clone();
    assert!(!apply_human_filter(&mut q, &f.plan), "nothing to rescue");
}

#[test]
fn synthetic_frames_skip_the_human_filter() {
    let cases = loaded();
    let (_, scene, plan) = cases.iter().find(|(p, _, _)| p.ends_with("human_filter_collision.json")).unwrap();
    let mut s = scene.clone();
    s.epdms.scene_type = SceneType::Synthetic;
    let f = score_frame(&s, plan, NavsimVersion::V2_2).unwrap();
    assert!(f.debug.human.is_none());
    assert_eq!(f.plan.sub.no_at_fault_collisions, 0.0, "the collision stands without the filter");
    assert_eq!(f.finish(None).epdms, 0.0);
}

#[test]
fn bad_epdms_inputs_are_named() {
    let cases = loaded();
    let (_, scene, plan) = &cases[0];
    let mut s = scene.clone();
    s.epdms.past_states[1].t = 0.5;
    s.epdms.human_trajectory.as_mut().unwrap().poses.pop();
    s.epdms.traffic_lights[0]
        .push(TrafficLightStatus { lane_connector_id: s.route.route_lane_ids[0].clone(), is_red: true });
    s.polygons.retain(|p| p.token != s.route.route_lane_ids[0]);
    let Err(PdmError::Invalid(v)) = score_frame(&s, plan, NavsimVersion::V2_2) else { panic!("must be refused") };
    let fields: Vec<&str> = v.iter().map(|x| x.field.as_str()).collect();
    assert!(fields.contains(&"epdms.past_states[1].t"), "{fields:?}");
    assert!(fields.contains(&"epdms.human_trajectory.poses"), "{fields:?}");
    assert!(fields.iter().any(|f| f.starts_with("epdms.traffic_lights[0].lights[")), "{fields:?}");
}
