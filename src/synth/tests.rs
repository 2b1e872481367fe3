use super::sensors::{GroundMap, MOUNTS, camera_rgb, lidar};
use super::world::{Solid, generate};
use super::*;

#[test]
fn scenes_are_deterministic_valid_varied_and_plannable() {
    assert_eq!(format!("{:?}", generate(7).scene), format!("{:?}", generate(7).scene));
    assert_ne!(format!("{:?}", generate(7).scene), format!("{:?}", generate(8).scene));
    let mut layouts = std::collections::BTreeSet::new();
    let mut planned = 0;
    let mut off_map = Vec::new();
    for seed in 0..40 {
        let w = generate(seed);
        layouts.insert(w.layout);
        let v = crate::pdm::validate(&w.scene, None);
        assert!(v.is_empty(), "seed {seed}: {v:?}");
        match w.layout {
            "intersection-left" => assert_eq!(w.command, DrivingCommand::Left),
            "intersection-right" => assert_eq!(w.command, DrivingCommand::Right),
            "intersection-straight" | "straight" => assert_eq!(w.command, DrivingCommand::Straight),
            _ => {}
        }
        if let Ok(p) = crate::pdm::closed::plan(&w.scene) {
            planned += 1;
            assert_eq!(p.poses.len(), 8);
            // The expert's plan stays on the map: its score has drivable-area compliance.
            let r = crate::pdm::score(&w.scene, &crate::scene::context::Trajectory { poses: p.poses.clone() }).unwrap();
            if r.drivable_area_compliance < 1.0 {
                off_map.push((seed, w.layout));
            }
        }
    }
    assert!(off_map.len() <= 2, "the expert leaves the map in {off_map:?}");
    assert_eq!(planned, 40, "PDM-Closed plans every scene");
    assert!(layouts.len() >= 4, "{layouts:?}");
}

fn world_with_car_ahead() -> World {
    let mut w = generate(3);
    w.solids = vec![Solid { x: 12.0, y: 0.0, heading: 0.0, length: 4.6, width: 2.0, height: 1.6, rgb: [200, 30, 30] }];
    w
}

#[test]
fn lidar_sees_the_car_ahead_and_the_ground() {
    let w = world_with_car_ahead();
    let pc = lidar(&w);
    assert_eq!(pc.stride_floats, 4);
    let f: Vec<f32> = pc.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let pts: Vec<&[f32]> = f.chunks_exact(4).collect();
    assert!(pts.len() > 30_000, "{}", pts.len());
    assert!(pts.iter().all(|p| p.iter().all(|v| v.is_finite())));
    let on_car = pts.iter().filter(|p| p[2] > 0.2 && (p[0] - 9.7).abs() < 0.2 && p[1].abs() < 1.0).count();
    assert!(on_car > 20, "points on the car's rear face: {on_car}");
    // Nothing above 0.2 m except the car (the only box).
    assert!(pts.iter().filter(|p| p[2] > 0.2).all(|p| p[0] > 9.0 && p[0] < 14.4 && p[1].abs() < 1.1));
    assert!(pts.iter().filter(|p| p[2] <= 0.2).count() > 20_000, "ground returns");
}

#[test]
fn front_camera_shows_sky_car_and_road_where_they_are() {
    let w = world_with_car_ahead();
    let g = GroundMap::new(&w);
    let (wd, ht) = (480, 270);
    let img = camera_rgb(&w, &g, &MOUNTS[1], wd, ht);
    let px = |u: usize, v: usize| -> [u8; 3] {
        [img[(v * wd + u) * 3], img[(v * wd + u) * 3 + 1], img[(v * wd + u) * 3 + 2]]
    };
    let top = px(240, 5);
    assert!(top[2] > top[0] + 40, "sky is blue: {top:?}");
    // The car's rear face at 10 m: 1.6 m tall from the ground, centred; the image centre row is the horizon
    // at the camera's height (1.6 m), so the car spans from the horizon down.
    let car = px(240, 178);
    assert!(car[0] > car[1] + 40, "the red car: {car:?}");
    let road = px(240, 268);
    assert!((road[0] as i32 - road[2] as i32).abs() < 20 && road[0] < 140, "grey road under the ego: {road:?}");
}

#[test]
fn navsim_cases_render_and_their_command_follows_the_route() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pdms/cases");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten().take(3) {
        let c = crate::pdm::case::load_case(e.path()).unwrap();
        let w = world_from_scene(&c.scene);
        assert!(!w.surfaces.is_empty());
        let s = sensors::sensor_scene(&w, 80);
        assert_eq!(s.cameras.len(), 3);
        assert!(s.cameras.iter().all(|c| c.data.len() > 1000));
        n += 1;
    }
    assert!(n > 0);
    // A route bending left by 90° within 40 m is a left command; a straight one is straight.
    let left: Vec<Pose> = (0..60)
        .map(|i| {
            let a = (i as f64 / 59.0) * std::f64::consts::FRAC_PI_2;
            [20.0 * a.sin(), 20.0 * (1.0 - a.cos()), a]
        })
        .collect();
    assert_eq!(command_from_route(&left), DrivingCommand::Left);
    let straight: Vec<Pose> = (0..60).map(|i| [i as f64, 0.0, 0.0]).collect();
    assert_eq!(command_from_route(&straight), DrivingCommand::Straight);
}

/// The ego's state at t = 0 is a driver's already following IDM: cruising at the speed it may drive holds
/// it, a free road from standstill accelerates, a stopped car close ahead brakes at the limit, a far one
/// hardly matters; and across generated scenes some egos brake while the typical one cruises.
#[test]
fn the_egos_acceleration_follows_idm_toward_its_lead() {
    use super::world::idm_acceleration;
    assert!(idm_acceleration(10.0, 10.0, None).abs() < 1e-12);
    assert!((idm_acceleration(0.0, 10.0, None) - 1.5).abs() < 1e-12);
    assert_eq!(idm_acceleration(12.0, 13.4, Some((15.0, 0.0))), -3.0);
    let far = idm_acceleration(10.0, 13.4, Some((200.0, 10.0))) - idm_acceleration(10.0, 13.4, None);
    assert!(far.abs() < 0.05, "{far}");
    assert!(idm_acceleration(8.0, 13.4, Some((30.0, 4.0))) < idm_acceleration(8.0, 13.4, Some((30.0, 8.0))));
    let a: Vec<f64> = (0..60).map(|s| generate(s).ego_acceleration[0]).collect();
    assert!(a.iter().filter(|&&x| x < -1.0).count() >= 3, "{a:?}");
    assert!(a.iter().all(|x| (-3.2..=1.7).contains(x)), "{a:?}");
}

/// Lamp posts stand 0.6 m outside the drivable edge, along curves and junction arms too, never on the road;
/// hedges and barriers stay off it as well; the LiDAR's above-ground points show the posts; and a NAVSIM
/// case gets posts along its drivable area's outer edge.
#[test]
fn street_furniture_lines_the_road_off_the_drivable_area() {
    use crate::pdm::geometry::{covers_point, point_polygon_distance};
    let (mut with_posts, mut curves, mut hedged, mut near_posts, mut seen_posts) = (0, 0, 0, 0, 0);
    for seed in 0..30 {
        let w = generate(seed);
        let road: Vec<&Vec<[f64; 2]>> =
            w.surfaces.iter().filter(|(s, _)| *s == Surface::Road).map(|(_, r)| r).collect();
        let off_road = |p: [f64; 2]| !road.iter().any(|r| covers_point(r, p));
        let posts: Vec<&Solid> = w.solids.iter().filter(|s| s.length == 0.35 && s.width == 0.35).collect();
        for p in &posts {
            assert!(off_road([p.x, p.y]), "seed {seed}: a post on the road at ({}, {})", p.x, p.y);
            let d = road.iter().map(|r| point_polygon_distance([p.x, p.y], r)).fold(f64::INFINITY, f64::min);
            assert!((d - 0.6).abs() < 0.05, "seed {seed}: a post {d} m from the road at ({}, {})", p.x, p.y);
        }
        let rows: Vec<&Solid> = w.solids.iter().filter(|s| s.length == 3.0 && s.height < 2.0).collect();
        for h in &rows {
            assert!(off_road([h.x, h.y]), "seed {seed}: a hedge on the road at ({}, {})", h.x, h.y);
        }
        hedged += usize::from(!rows.is_empty());
        if posts.len() >= 3 {
            with_posts += 1;
            curves += usize::from(w.layout == "curve");
            let pc = lidar(&w);
            let f: Vec<f32> = pc.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            // Within the raster's ±32 m; some stand behind parked cars or traffic.
            let near: Vec<&&Solid> = posts.iter().filter(|p| p.x.abs() < 30.0 && p.y.abs() < 30.0).collect();
            near_posts += near.len();
            seen_posts += near
                .iter()
                .filter(|p| f.chunks_exact(4).any(|q| q[2] > 0.2 && (q[0] as f64 - p.x).hypot(q[1] as f64 - p.y) < 0.3))
                .count();
        }
    }
    assert!(seen_posts * 4 >= near_posts * 3, "the LiDAR sees {seen_posts} of {near_posts} posts within 30 m");
    assert!(with_posts >= 15 && curves >= 3 && hedged >= 5, "{with_posts} {curves} {hedged}");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/pdms/cases");
    let mut cases_with_posts = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let w = world_from_scene(&crate::pdm::case::load_case(e.path()).unwrap().scene);
        let road: Vec<&Vec<[f64; 2]>> =
            w.surfaces.iter().filter(|(s, _)| *s == Surface::Road).map(|(_, r)| r).collect();
        let posts: Vec<&Solid> = w.solids.iter().filter(|s| s.length == 0.35 && s.width == 0.35).collect();
        for p in &posts {
            assert!(!road.iter().any(|r| covers_point(r, [p.x, p.y])), "{}: a post on the road", e.path().display());
            assert!(p.x.hypot(p.y) <= 61.0);
        }
        cases_with_posts += usize::from(posts.len() >= 3);
    }
    assert!(cases_with_posts >= 3, "{cases_with_posts}");
}
