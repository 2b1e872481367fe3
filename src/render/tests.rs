use bytes::Bytes;

use super::*;
use crate::scene::context::{Agent, AgentKeyframe, AgentType, EgoState, MapLayer, MapPolygon, Route};

fn pixel(pm: &Pixmap, x: f32, y: f32) -> [u8; 3] {
    let c = pm.pixel(x.round() as u32, y.round() as u32).expect("inside");
    [c.red(), c.green(), c.blue()]
}

fn near(a: [u8; 3], b: [u8; 3], tol: i32) -> bool {
    a.iter().zip(b).all(|(&x, y)| (x as i32 - y as i32).abs() <= tol)
}

/// A scene whose ego is not at the origin of the map, so every global → ego step is exercised.
fn scene() -> ScoringScene {
    let ego = EgoState { x: 100.0, y: -50.0, heading: 0.5, vx: 5.0, ..Default::default() };
    let (c, s) = (ego.heading.cos(), ego.heading.sin());
    // ego-frame point → global
    let g = |x: f64, y: f64| [ego.x + c * x - s * y, ego.y + s * x + c * y];
    let road = MapPolygon {
        token: "road".into(),
        layer: MapLayer::Roadblock,
        exterior: vec![g(-20.0, -5.0), g(70.0, -5.0), g(70.0, 5.0), g(-20.0, 5.0)],
    };
    let car = Agent {
        token: "car".into(),
        agent_type: AgentType::Vehicle,
        length: 4.0,
        width: 2.0,
        height: 1.5,
        keyframes: (0..11)
            .map(|k| {
                let p = g(20.0 + k as f64, 0.0);
                Some(AgentKeyframe { x: p[0], y: p[1], heading: ego.heading, vx: 2.0, vy: 0.0 })
            })
            .collect(),
    };
    ScoringScene {
        ego,
        polygons: vec![road],
        lane_graph: None,
        route: Route {
            centerline: (0..60).map(|k| g(k as f64, 0.0)).map(|p| [p[0], p[1], ego.heading]).collect(),
            ..Default::default()
        },
        agents: vec![car],
        reference: None,
        epdms: Default::default(),
    }
}

#[test]
fn without_cameras_the_picture_is_the_view_and_the_panel() {
    let pm = render(&Drawing::default()).unwrap();
    assert_eq!((pm.width(), pm.height()), (WIDTH_PX, BEV_PX));
    // the ego sits at its row, in the middle
    let (x, y) = ego_pixel(pdm_centre(), 0.5);
    assert!(near(pixel(&pm, x, y), bev::colour::EGO, 40), "{:?}", pixel(&pm, x, y));
}

fn pdm_centre() -> f64 {
    crate::pdm::REAR_AXLE_TO_CENTER
}

#[test]
fn map_agents_plan_and_reference_land_where_the_ego_frame_puts_them() {
    let s = scene();
    let plan: Vec<Pose> = (1..=8).map(|k| [k as f64 * 2.5, -0.2 * k as f64, 0.0]).collect();
    // a reference 3 m to the left of the ego's path, in the global frame
    let (c, sn) = (s.ego.heading.cos(), s.ego.heading.sin());
    let reference: Vec<Pose> =
        (0..41).map(|k| k as f64).map(|x| [s.ego.x + c * x - sn * 3.0, s.ego.y + sn * x + c * 3.0, 0.5]).collect();
    let d = Drawing {
        title: "test".into(),
        scene: Some(&s),
        plan: Some(&plan),
        reference: Some(&reference),
        scores: vec![("NC".into(), 1.0), ("PDMS".into(), 0.5)],
        ..Default::default()
    };
    let pm = render(&d).unwrap();
    // the plan's poses: its dots
    for p in &plan {
        let (x, y) = ego_pixel(p[0], p[1]);
        assert!(near(pixel(&pm, x, y), bev::colour::PLAN, 30), "plan pose {p:?}: {:?}", pixel(&pm, x, y));
    }
    // the car 20 m ahead (its box over the road, drawn in its colour at 200/255)
    let (x, y) = global_pixel(&s, [s.agents[0].keyframes[0].unwrap().x, s.agents[0].keyframes[0].unwrap().y, 0.0]);
    assert!((x - BEV_PX as f32 / 2.0).abs() < 1.0 && (y - (EGO_ROW_PX - 200.0)).abs() < 1.0, "{x} {y}");
    let box_px = pixel(&pm, x + 5.0, y + 10.0);
    assert!(near(box_px, bev::colour::VEHICLE, 45), "{box_px:?}");
    // the road beside the ego, 4 m to its right
    let (x, y) = ego_pixel(30.0, -4.0);
    assert!(near(pixel(&pm, x, y), bev::colour::DRIVABLE, 6), "{:?}", pixel(&pm, x, y));
    // off the road: background
    let (x, y) = ego_pixel(30.0, -20.0);
    assert!(near(pixel(&pm, x, y), bev::colour::BACKGROUND, 6));
    // the reference, dashed: some pixels along it carry its colour
    let hits = (10..35)
        .filter(|&k| {
            let (x, y) = global_pixel(&s, reference[k]);
            near(pixel(&pm, x, y), bev::colour::REFERENCE, 60)
        })
        .count();
    assert!(hits >= 8, "{hits} reference poses drawn");
    // the scores: text in their colours in the panel
    let panel_has =
        |rgb: [u8; 3]| (0..BEV_PX).any(|y| (BEV_PX..WIDTH_PX).any(|x| near(pixel(&pm, x as f32, y as f32), rgb, 4)));
    assert!(panel_has(panel::score_colour(1.0)));
    assert!(panel_has(panel::score_colour(0.5)));
    assert!(!panel_has(panel::score_colour(0.0)), "no score is 0");
}

#[test]
fn the_camera_strip_is_the_feature_above_the_view() {
    let [c, h, w] = CAMERA_SHAPE;
    let plane = h * w;
    let mut chw = vec![0.0f32; c * plane];
    for y in 0..h {
        for x in 0..w {
            chw[y * w + x] = x as f32 / (w - 1) as f32;
            chw[plane + y * w + x] = y as f32 / (h - 1) as f32;
            chw[2 * plane + y * w + x] = 0.25;
        }
    }
    let pm = render(&Drawing { camera: Some(&chw), ..Default::default() }).unwrap();
    assert_eq!((pm.width(), pm.height()), (WIDTH_PX, h as u32 + BEV_PX));
    for (x, y) in [(500usize, 100usize), (1000, 250), (10, 200)] {
        let want = [(x * 255) as f32 / (w - 1) as f32, (y * 255) as f32 / (h - 1) as f32, 63.75];
        let got = pixel(&pm, x as f32, y as f32);
        for k in 0..3 {
            assert!((got[k] as f32 - want[k]).abs() <= 1.0, "({x}, {y}): {got:?} vs {want:?}");
        }
    }
    // the view starts below the strip: the ego is there
    let (x, y) = ego_pixel(pdm_centre(), 0.5);
    assert!(near(pixel(&pm, x, y + h as f32), bev::colour::EGO, 40));
    assert!(matches!(
        render(&Drawing { camera: Some(&chw[1..]), ..Default::default() }),
        Err(RenderError::CameraShape(_))
    ));
}

#[test]
fn lidar_points_darken_the_view_and_odd_records_are_skipped() {
    let mut data = Vec::new();
    for k in 0..50 {
        for v in [10.0f32 + k as f32 * 0.01, -10.0, 1.0, 0.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    for v in [f32::NAN, 0.0, 0.0, 0.0, 1e30, 1e30, 1.0, 0.0] {
        data.extend_from_slice(&v.to_le_bytes());
    }
    let l = LidarPointCloud { data: Bytes::from(data), stride_floats: 4, xyz_offsets: [0, 1, 2] };
    let pm = render(&Drawing { lidar: Some(&l), ..Default::default() }).unwrap();
    let (x, y) = ego_pixel(10.2, -10.0);
    let p = pixel(&pm, x, y);
    assert!(p[0] < 150, "50 points above the ground at one pixel are dark: {p:?}");
    // a stride whose offsets do not fit draws no points (and does not panic)
    let bad = LidarPointCloud { stride_floats: 2, ..l };
    let pm = render(&Drawing { lidar: Some(&bad), ..Default::default() }).unwrap();
    assert!(near(pixel(&pm, x, y), bev::colour::BACKGROUND, 2));
}

#[test]
fn png_round_trips() {
    let s = scene();
    let bytes = png(&Drawing { scene: Some(&s), ..Default::default() }).unwrap();
    let back = Pixmap::decode_png(&bytes).unwrap();
    assert_eq!((back.width(), back.height()), (WIDTH_PX, BEV_PX));
}

#[test]
fn text_advances_and_stays_inside() {
    let mut pm = Pixmap::new(64, 32).unwrap();
    pm.fill(tiny_skia::Color::WHITE);
    let end = text::draw(&mut pm, "PDMS 0.87", 2.0, 20.0, 14.0, [0, 0, 0]);
    assert!((end - 2.0 - text::width("PDMS 0.87", 14.0)).abs() < 0.01);
    assert!(pm.pixels().iter().any(|p| p.red() < 100), "some ink");
    // past the edge: clipped, not a panic
    text::draw(&mut pm, "clipped", 50.0, 40.0, 30.0, [0, 0, 0]);
    text::draw(&mut pm, "clipped", -30.0, -5.0, 30.0, [0, 0, 0]);
}

#[test]
fn lines_are_clipped_to_the_view_before_they_are_stroked() {
    let (lo, hi) = bev::CLIP;
    // inside: unchanged; crossing: cut at the border; outside or not finite: nothing
    assert_eq!(bev::clip_segment((10.0, 10.0), (20.0, 30.0)), Some(((10.0, 10.0), (20.0, 30.0))));
    let ((ax, ay), (bx, by)) = bev::clip_segment((100.0, 100.0), (1e7, 100.0)).unwrap();
    assert_eq!((ax, ay, by), (100.0, 100.0, 100.0));
    assert!((bx - hi).abs() < 0.5, "{bx}");
    assert_eq!(bev::clip_segment((-1e6, -5e5), (-1e6, 5e5)), None);
    assert_eq!(bev::clip_segment((f32::NAN, 0.0), (10.0, 10.0)), None);
    assert_eq!(bev::clip_segment((f32::INFINITY, 0.0), (10.0, 10.0)), None);
    // a dashed outline 100 km long stays within the view, so its dashes are bounded by what is seen
    let p = bev::line([(-1e6, 300.0), (1e6, 300.0), (1e6, 1e6), (-1e6, 1e6)], true).unwrap();
    let b = p.bounds();
    // (f32 arithmetic on a 2e6-pixel segment: a fraction of a pixel)
    let tol = 0.5;
    assert!(b.left() >= lo - tol && b.right() <= hi + tol && b.top() >= lo - tol && b.bottom() <= hi + tol, "{b:?}");
}

#[test]
fn a_huge_dashed_map_draws_and_a_passed_deadline_stops_the_drawing() {
    // 2,000 lane connectors 200 km across, each crossing the view: drawn within the view only
    let mut s = scene();
    let (e, h) = (s.ego, s.ego.heading);
    s.polygons = (0..2000)
        .map(|k| {
            let off = k as f64 * 0.01;
            let g = |x: f64, y: f64| [e.x + h.cos() * x - h.sin() * y, e.y + h.sin() * x + h.cos() * y];
            MapPolygon {
                token: format!("c{k}"),
                layer: MapLayer::LaneConnector,
                exterior: vec![g(-1e5, off), g(1e5, off), g(1e5, off + 1e5)],
            }
        })
        .collect();
    let pm = render(&Drawing { scene: Some(&s), ..Default::default() }).unwrap();
    assert_eq!(pm.width(), WIDTH_PX);
    let now = std::time::Instant::now();
    let late = crate::pdm::closed::budget::within(now, || render(&Drawing { scene: Some(&s), ..Default::default() }));
    assert!(matches!(late, Err(RenderError::DeadlinePassed)), "{:?}", late.map(|p| p.width()));
}
