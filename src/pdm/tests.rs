//! Tests over every shared case.

use super::*;
use serde_json::Value;

fn case_files(dir: &str) -> Vec<std::path::PathBuf> {
    let d = format!("{}/tests/data/pdms/{dir}", env!("CARGO_MANIFEST_DIR"));
    let mut v: Vec<_> = std::fs::read_dir(&d)
        .map(|r| r.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "json")).collect())
        .unwrap_or_default();
    v.sort();
    v
}

fn raw(path: &std::path::Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn max_state_diff(ours: &[StateArray], theirs: &Value) -> (f64, usize, usize) {
    let mut worst = (0.0, 0, 0);
    for (k, (o, t)) in ours.iter().zip(theirs.as_array().unwrap()).enumerate() {
        for (i, (a, b)) in o.iter().zip(t.as_array().unwrap()).enumerate() {
            let d = (a - b.as_f64().unwrap()).abs();
            if d > worst.0 {
                worst = (d, k, i);
            }
        }
    }
    worst
}

const KEYS: [&str; 7] = [
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
    "score",
];

fn check_expected(name: &str, r: &PdmResult, expected: &Value) -> Vec<String> {
    let j = r.to_json();
    let mut fails = Vec::new();
    for k in KEYS {
        let a = j[k].as_f64().unwrap();
        let b = expected[k].as_f64().unwrap();
        let tol = if k == "ego_progress" || k == "score" { 1e-6 } else { 0.0 };
        if (a - b).abs() > tol {
            fails.push(format!("{name}: {k} ours {a} expected {b}"));
        }
    }
    fails
}

#[test]
fn pdms_cases() {
    let files = case_files("cases");
    assert!(!files.is_empty());
    let mut fails = Vec::new();
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let v = raw(f);
        let (scene, plan) = case::load(f).unwrap();
        let r = score(&scene, &plan).unwrap();
        fails.extend(check_expected(&name, &r, &v["expected"]));
        let dbg = r.debug.as_ref().unwrap();
        for (which, p) in [("reference", &dbg.reference), ("prediction", &dbg.prediction)] {
            let d = max_state_diff(&p.simulated_states_10hz, &v["debug"][which]["simulated_states_10hz"]);
            if d.0 > 1e-6 {
                fails.push(format!("{name}: {which} states differ by {} at step {} idx {}", d.0, d.1, d.2));
            }
            let s = &p.scores;
            let dv = &v["debug"][which];
            let rp = dv["raw_progress_m"].as_f64().unwrap();
            if (s.raw_progress_m - rp).abs() > 1e-6 {
                fails.push(format!("{name}: {which} raw progress {} vs {rp}", s.raw_progress_m));
            }
            for (k, ours) in [
                ("no_at_fault_collisions", s.no_at_fault_collisions),
                ("drivable_area_compliance", s.drivable_area_compliance),
                ("multiplicative_product", s.multiplicative_product),
            ] {
                if dv[k].as_f64() != Some(ours) {
                    fails.push(format!("{name}: {which} {k} {ours} vs {}", dv[k]));
                }
            }
            for (k, ours) in [
                ("first_at_fault_collision_step", s.first_at_fault_collision_step),
                ("first_ttc_violation_step", s.first_ttc_violation_step),
            ] {
                if dv[k].as_u64().map(|x| x as usize) != ours {
                    fails.push(format!("{name}: {which} {k} {ours:?} vs {}", dv[k]));
                }
            }
            let cc = serde_json::to_value(s.comfort_checks).unwrap();
            if cc != dv["comfort_checks"] {
                fails.push(format!("{name}: {which} comfort {cc} vs {}", dv["comfort_checks"]));
            }
            let fl = serde_json::to_value(&s.ego_area_flags_per_step).unwrap();
            for key in ["multiple_lanes", "non_drivable_area", "oncoming_traffic"] {
                let theirs: Vec<bool> = dv["ego_area_flags_per_step"][key]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_bool().unwrap_or_else(|| x.as_i64() == Some(1)))
                    .collect();
                let ours: Vec<bool> = fl[key].as_array().unwrap().iter().map(|x| x.as_bool().unwrap()).collect();
                if ours != theirs {
                    fails.push(format!("{name}: {which} flags {key} differ"));
                }
            }
        }
    }
    for f in &fails {
        eprintln!("FAIL {f}");
    }
    assert!(fails.is_empty(), "{} failures", fails.len());
}

fn f64s(v: &Value) -> Vec<f64> {
    v.as_array().map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect()).unwrap_or_default()
}

fn max_rows_diff<const N: usize>(ours: &[[f64; N]], theirs: &Value) -> f64 {
    let t = theirs.as_array().unwrap();
    if t.len() != ours.len() {
        return f64::INFINITY;
    }
    let mut m: f64 = 0.0;
    for (o, r) in ours.iter().zip(t) {
        let r = f64s(r);
        for i in 0..N.min(r.len()) {
            m = m.max((o[i] - r[i]).abs());
        }
    }
    m
}

#[test]
fn pdm_closed_cases() {
    let files = case_files("pdm-closed-cases");
    assert!(!files.is_empty());
    let mut fails = Vec::new();
    for f in &files {
        let name = f.file_name().unwrap().to_string_lossy().to_string();
        let v = raw(f);
        let (scene, plan) = case::load(f).unwrap();
        // derive everything from the lane graph: blank the derived fields first
        let mut bare = scene.clone();
        bare.route.centerline.clear();
        bare.route.route_lane_ids.clear();
        bare.route.speed_limit_mps = None;
        bare.polygons.clear();
        bare.reference = None;
        let p = match closed::plan(&bare) {
            Ok(p) => p,
            Err(e) => {
                fails.push(format!("{name}: plan failed {e}"));
                continue;
            }
        };
        let d = p.debug.as_ref().unwrap();
        let pc = &v["pdm_closed"];
        let chosen = pc["chosen"]["proposal_index"].as_u64().unwrap() as usize;
        if p.proposal.index != chosen {
            fails.push(format!("{name}: chosen {} vs {chosen}", p.proposal.index));
        }
        let route = &v["route"];
        let ids = |x: &Value| -> Vec<String> {
            x.as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_string()).collect()
        };
        if d.roadblock_ids_corrected != ids(&route["roadblock_ids_corrected"]) {
            fails.push(format!("{name}: corrected route {:?}", d.roadblock_ids_corrected));
        }
        if d.route_lane_ids != ids(&route["route_lane_ids"]) {
            fails.push(format!("{name}: route lanes {:?}", d.route_lane_ids));
        }
        if d.starting_lane_id.as_deref() != route["starting_lane_id"].as_str() {
            fails.push(format!("{name}: starting lane {:?}", d.starting_lane_id));
        }
        if d.speed_limit_mps != route["speed_limit_mps"].as_f64() {
            fails.push(format!("{name}: speed limit {:?}", d.speed_limit_mps));
        }
        if max_rows_diff(&d.centerline, &route["centerline"]) != 0.0 {
            fails.push(format!(
                "{name}: centerline differs ({} vs {} pts)",
                d.centerline.len(),
                route["centerline"].as_array().unwrap().len()
            ));
        }
        let polys: Vec<(String, String)> =
            d.polygons.iter().map(|p| (p.token.clone(), p.layer.name().to_string())).collect();
        let theirs: Vec<(String, String)> = v["map"]["polygons"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p["token"].as_str().unwrap().to_string(), p["layer"].as_str().unwrap().to_string()))
            .collect();
        if polys != theirs {
            fails.push(format!("{name}: polygons {polys:?}"));
        }
        let poses_d = max_rows_diff(&p.poses, &pc["poses_ego_frame"]);
        if poses_d > 1e-6 {
            fails.push(format!("{name}: poses differ by {poses_d}"));
        }
        let traj_d = max_rows_diff(&p.trajectory, &pc["trajectory_states_10hz"]);
        if traj_d > 1e-6 {
            fails.push(format!("{name}: trajectory differs by {traj_d}"));
        }
        for (i, dp) in v["debug"]["proposals"].as_array().unwrap().iter().enumerate() {
            let ours = &d.metrics[i];
            for (k, o) in [
                ("no_at_fault_collisions", ours.no_at_fault_collisions),
                ("drivable_area_compliance", ours.drivable_area_compliance),
                ("time_to_collision_within_bound", ours.time_to_collision_within_bound),
                ("comfort", ours.comfort),
                ("driving_direction_compliance", ours.driving_direction_compliance),
            ] {
                if dp[k].as_f64() != Some(o) {
                    fails.push(format!("{name}: proposal {i} {k} {o} vs {}", dp[k]));
                }
            }
            if (dp["score"].as_f64().unwrap() - ours.score).abs() > 1e-6
                || (dp["ego_progress"].as_f64().unwrap() - ours.ego_progress).abs() > 1e-6
            {
                fails.push(format!(
                    "{name}: proposal {i} score {} vs {} ep {} vs {}",
                    ours.score, dp["score"], ours.ego_progress, dp["ego_progress"]
                ));
            }
            let idm_d = max_rows_diff(&d.idm_states[i], &dp["idm_progress_velocity_10hz"]);
            let lead_d = max_rows_diff(&d.leading_agent[i], &dp["leading_agent_10hz"]);
            let st_d = max_rows_diff(&d.proposal_states[i], &dp["proposal_states_10hz"]);
            let sim_d = max_rows_diff(&d.simulated_states[i], &dp["simulated_states_10hz"]);
            if idm_d > 1e-6 || lead_d > 1e-6 || st_d > 1e-6 || sim_d > 1e-6 {
                fails.push(format!("{name}: proposal {i} idm {idm_d:e} lead {lead_d:e} states {st_d:e} sim {sim_d:e}"));
            }
        }
        eprintln!(
            "{name}: chosen {} poses_d {poses_d:e} traj_d {traj_d:e} proposals {}",
            p.proposal.index,
            v["debug"]["proposals"].as_array().unwrap().len()
        );
        // score the plan with the file reference and with the derived one
        match score(&scene, &plan) {
            Ok(r) => fails.extend(check_expected(&format!("{name} (file reference)"), &r, &v["expected"])),
            Err(e) => fails.push(format!("{name}: score failed {e}")),
        }
        let mut no_ref = scene.clone();
        no_ref.reference = None;
        let ours_plan = crate::scene::context::Trajectory { poses: p.poses.clone() };
        match score(&no_ref, &ours_plan) {
            Ok(r) => {
                fails.extend(check_expected(&format!("{name} (PDM-Closed reference)"), &r, &v["expected"]));
                assert!(r.debug.as_ref().unwrap().reference_from_pdm_closed);
            }
            Err(e) => fails.push(format!("{name}: score failed {e}")),
        }
    }
    for f in &fails {
        eprintln!("FAIL {f}");
    }
    assert!(fails.is_empty(), "{} failures", fails.len());
}

#[test]
fn missing_reference_uses_pdm_closed() {
    for f in case_files("cases") {
        let (mut scene, plan) = case::load(&f).unwrap();
        scene.reference = None;
        let r = score(&scene, &plan).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let d = r.debug.as_ref().unwrap();
        assert!(d.reference_from_pdm_closed);
        // the reference proposal is PDM-Closed's own trajectory: its first pose is on the path, not the ego
        let p = closed::plan(&scene).unwrap();
        assert_eq!(d.reference.reference_poses_10hz.len(), 41);
        assert!((d.reference.reference_poses_10hz[40][0] - p.trajectory[40][1]).abs() < 1e-6);
        assert!(r.score.is_finite());
    }
}

fn sample_scene() -> (crate::scene::context::ScoringScene, crate::scene::context::Trajectory) {
    case::load(format!("{}/tests/data/pdms/cases/col_static_cone.json", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn fields(v: &[crate::scene::FieldViolation]) -> Vec<String> {
    v.iter().map(|x| x.field.clone()).collect()
}

#[test]
fn validation_names_fields() {
    let (scene, plan) = sample_scene();
    assert!(validate(&scene, Some(&plan)).is_empty());

    let mut s = scene.clone();
    s.ego.vx = f64::NAN;
    assert_eq!(fields(&validate(&s, Some(&plan))), vec!["ego_state.vx"]);

    let mut s = scene.clone();
    s.polygons[3].exterior.truncate(2);
    assert_eq!(fields(&validate(&s, None)), vec!["polygons[3].exterior"]);
    let mut s = scene.clone();
    s.polygons[1].exterior = vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]];
    assert_eq!(fields(&validate(&s, None)), vec!["polygons[1].exterior"]);

    let mut s = scene.clone();
    s.route.centerline.truncate(1);
    assert_eq!(fields(&validate(&s, None)), vec!["route.centerline"]);
    let mut s = scene.clone();
    s.route.speed_limit_mps = Some(-1.0);
    assert_eq!(fields(&validate(&s, None)), vec!["route.speed_limit_mps"]);

    let mut s = scene.clone();
    s.agents[0].keyframes.pop();
    assert_eq!(fields(&validate(&s, None)), vec!["agents[0].keyframes"]);
    let mut s = scene.clone();
    s.agents[0].length = 0.0;
    assert_eq!(fields(&validate(&s, None)), vec!["agents[0].length"]);

    let mut s = scene.clone();
    s.reference.as_mut().unwrap().states.pop();
    assert_eq!(fields(&validate(&s, None)), vec!["reference.states"]);

    let mut p = plan.clone();
    p.poses.pop();
    assert_eq!(fields(&validate(&scene, Some(&p))), vec!["trajectory.poses"]);
    let mut p = plan.clone();
    p.poses[2][1] = f64::INFINITY;
    assert_eq!(fields(&validate(&scene, Some(&p))), vec!["trajectory.poses[2]"]);
    assert!(matches!(score(&scene, &p), Err(PdmError::Invalid(_))));

    // lane graph paths
    let f = format!("{}/tests/data/pdms/pdm-closed-cases/lead_vehicle_slower_idm.json", env!("CARGO_MANIFEST_DIR"));
    let (mut g, _) = case::load(f).unwrap();
    g.route.centerline.clear();
    assert!(validate(&g, None).is_empty(), "a lane graph replaces the centerline");
    g.lane_graph.as_mut().unwrap().lanes[1].baseline_path.truncate(1);
    assert_eq!(fields(&validate(&g, None)), vec!["lane_graph.lanes[1].baseline_path"]);
}

#[test]
fn hostile_inputs_never_panic() {
    let (scene, plan) = sample_scene();
    let mut variants: Vec<(crate::scene::context::ScoringScene, crate::scene::context::Trajectory)> = Vec::new();
    let mut s = scene.clone();
    s.polygons.clear();
    variants.push((s, plan.clone()));
    let mut s = scene.clone();
    s.agents.iter_mut().for_each(|a| a.keyframes.iter_mut().for_each(|k| *k = None));
    variants.push((s, plan.clone()));
    let mut s = scene.clone();
    s.reference = None;
    s.route.route_lane_ids.clear();
    variants.push((s, plan.clone()));
    let mut s = scene.clone();
    s.route.centerline = vec![[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
    s.reference = None;
    variants.push((s, plan.clone()));
    let mut s = scene.clone();
    s.ego.vx = 0.0;
    s.ego.x = 1e7;
    variants.push((s, Trajectory { poses: vec![[0.0; 3]; 8] }));
    let mut s = scene.clone();
    s.lane_graph = Some(crate::scene::context::LaneGraph::default());
    s.route.roadblock_ids = vec!["nope".into()];
    s.reference = None;
    variants.push((s, plan.clone()));
    for (s, p) in &variants {
        let _ = validate(s, Some(p));
        let _ = score(s, p);
        let _ = closed::plan(s);
    }
    for bad in [
        "",
        "{}",
        "[]",
        r#"{"ego_initial_state": {"x": 0}}"#,
        r#"{"ego_initial_state": {"x":0,"y":0,"heading":0}, "trajectory": {"poses": [[1]]}}"#,
    ] {
        assert!(case::from_str(bad).is_err());
    }
}

#[test]
fn averaging_skips_failures() {
    let (scene, plan) = sample_scene();
    let ok = score(&scene, &plan);
    let bad: Result<PdmResult, PdmError> = Err(PdmError::NoRoute("x".into()));
    let avg = average([&ok, &bad, &ok]).unwrap();
    assert!((avg.score - ok.as_ref().unwrap().score).abs() < 1e-15);
    assert!(average([&bad]).is_none());
    let j = ok.unwrap().to_json();
    let keys: Vec<&String> = j.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 7);
    let (scene, plan) = sample_scene();
    let dj = score(&scene, &plan).unwrap().to_debug_json();
    assert_eq!(dj["debug"]["prediction"]["simulated_states_10hz"].as_array().unwrap().len(), 41);
    assert_eq!(
        dj["debug"]["reference"]["scores"]["ego_area_flags_per_step"]["oncoming_traffic"].as_array().unwrap().len(),
        41
    );
}

#[test]
fn intersection_area_of_non_convex_polygons() {
    // an L-shape (area 3) and a unit square inside its corner
    let l = [[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.0], [1.0, 2.0], [0.0, 2.0]];
    let sq = [[0.5, 0.5], [1.5, 0.5], [1.5, 1.5], [0.5, 1.5]];
    assert!((geometry::intersection_area(&sq, &l) - 0.75).abs() < 1e-12);
    assert!((geometry::intersection_area(&l, &l) - 3.0).abs() < 1e-12);
    let tris = geometry::triangulate(&l);
    assert_eq!(tris.len(), 4);
}

fn bare_closed_scene(file: &str) -> crate::scene::context::ScoringScene {
    let f = format!("{}/tests/data/pdms/pdm-closed-cases/{file}", env!("CARGO_MANIFEST_DIR"));
    let (mut s, _) = case::load(f).unwrap();
    s.route.centerline.clear();
    s.route.route_lane_ids.clear();
    s.route.speed_limit_mps = None;
    s.polygons.clear();
    s.reference = None;
    s
}

#[test]
fn route_correction_and_graph_search() {
    // route given from the roadblock ahead: the backward search prepends the ego's roadblock
    let mut s = bare_closed_scene("lead_vehicle_slower_idm.json");
    s.route.roadblock_ids = vec!["rb_r1".into(), "rb_r2".into()];
    let p = closed::plan(&s).unwrap();
    let d = p.debug.unwrap();
    assert_eq!(d.roadblock_ids_corrected, vec!["rb_r0", "rb_r1", "rb_r2"]);
    assert_eq!(d.starting_lane_id.as_deref(), Some("lane_r0_r"));
    // a gap in the route is filled by the forward search
    let mut s = bare_closed_scene("lead_vehicle_slower_idm.json");
    s.route.roadblock_ids = vec!["rb_r0".into(), "rb_r2".into()];
    let d = closed::plan(&s).unwrap().debug.unwrap();
    assert_eq!(d.roadblock_ids_corrected, vec!["rb_r0", "rb_r1", "rb_r2"]);
    // the left turn: Dijkstra follows the on-route connector
    let mut s = bare_closed_scene("intersection_straight_through.json");
    s.route.roadblock_ids = vec!["rb_in".into(), "rbc_left".into(), "rb_north".into()];
    let d = closed::plan(&s).unwrap().debug.unwrap();
    assert_eq!(
        d.route_lane_ids,
        vec!["lane_in_r", "lane_in_l", "lc_left_r", "lc_left_l", "lane_north_r", "lane_north_l"]
    );
    let last = d.centerline.last().unwrap();
    assert!(last[1] > 20.0, "centerline ends on the northbound road: {last:?}");
    // the derived scene scores like the case file's cache
    let s = bare_closed_scene("curve_left_r50.json");
    let derived = closed::derive_map(&s).unwrap();
    assert!(!derived.route.centerline.is_empty() && !derived.polygons.is_empty());
}

#[test]
fn grid_index_matches_brute_force() {
    let (scene, _) = synthetic::dense_scene();
    let map = observation::occupancy::DrivableMap::new(&scene.polygons);
    let mut cand = Vec::new();
    let mut seed = 12345u64;
    let mut rnd = || {
        seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..5000 {
        let p = [-120.0 + 460.0 * rnd(), -5.0 + 20.0 * rnd()];
        map.candidates(p, &mut cand);
        let brute: Vec<u32> = (0..map.polygons.len() as u32)
            .filter(|&i| geometry::aabb_contains(&map.polygons[i as usize].aabb, p))
            .collect();
        assert_eq!(cand, brute, "at {p:?}");
        for &i in &cand {
            assert_eq!(map.contains(i as usize, p), geometry::contains_strict(&map.polygons[i as usize].ring, p));
        }
    }
    // banded containment on a many-vertex ring equals the plain test
    let ring: Vec<[f64; 2]> = (0..300)
        .map(|k| {
            let a = k as f64 / 300.0 * std::f64::consts::TAU;
            [10.0 * a.cos() + 0.3 * (5.0 * a).sin(), 7.0 * a.sin()]
        })
        .collect();
    let m = observation::occupancy::DrivableMap::new(&[crate::scene::context::MapPolygon {
        token: "r".into(),
        layer: crate::scene::context::MapLayer::Roadblock,
        exterior: ring.clone(),
    }]);
    for _ in 0..5000 {
        let p = [-12.0 + 24.0 * rnd(), -9.0 + 18.0 * rnd()];
        assert_eq!(m.contains(0, p), geometry::contains_strict(&ring, p), "at {p:?}");
    }
    for v in &ring {
        assert!(!m.contains(0, *v), "a vertex is on the boundary");
    }
}

#[test]
fn the_route_search_stops_at_the_callers_deadline() {
    let mut s = bare_closed_scene("lead_vehicle_slower_idm.json");
    s.route.roadblock_ids = vec!["rb_r1".into(), "rb_r2".into()];
    assert!(closed::plan(&s).is_ok(), "plans without a limit");
    let late = closed::budget::within(std::time::Instant::now(), || closed::plan(&s));
    match late {
        Err(PdmError::NoRoute(why)) => assert!(why.contains("deadline"), "{why}"),
        other => panic!("expected the search to stop, got {:?}", other.map(|p| p.trajectory.len())),
    }
}
