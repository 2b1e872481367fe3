//! The training targets, as NAVSIM's `TransfuserTargetBuilder` makes them from a scene: the expert's 8
//! poses, the 30 nearest vehicle boxes inside the LiDAR range, and the 7-class BEV semantic map; and
//! their batched tensors with NAVSIM's names, in torch's safetensors form.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};

use crate::model::ModelConfig;
use crate::pdm::closed::to_ego_frame;
use crate::scene::context::{AgentType, MapLayer, Pose, ScoringScene};
use crate::train::raster::Mask;

/// The BEV semantic classes (TransfuserConfig's `bev_semantic_classes`), drawn in this order so that a
/// later class overwrites an earlier one.
pub mod bev_class {
    /// Nothing drawn.
    pub const BACKGROUND: u8 = 0;
    /// LANE and INTERSECTION polygons.
    pub const ROAD: u8 = 1;
    /// WALKWAY polygons.
    pub const WALKWAY: u8 = 2;
    /// LANE and LANE_CONNECTOR baseline paths, thickness 2.
    pub const CENTERLINE: u8 = 3;
    /// Cones, barriers, construction signs, generic objects.
    pub const STATIC_OBJECT: u8 = 4;
    /// Vehicles.
    pub const VEHICLE: u8 = 5;
    /// Pedestrians.
    pub const PEDESTRIAN: u8 = 6;
    /// Number of classes.
    pub const COUNT: usize = 7;
}

/// Sizes of the targets. [`TargetConfig::for_model`] keeps NAVSIM's 64 m × 32 m forward area for any
/// map size (0.25 m per pixel at 256 × 128).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetConfig {
    /// Map rows: forward, from the rear axle (128).
    pub bev_height: usize,
    /// Map columns: lateral, centred on the ego (256).
    pub bev_width: usize,
    /// Metres per pixel (0.25).
    pub pixel_size: f64,
    /// Box slots (30).
    pub num_boxes: usize,
    /// Half-size of the square vehicles are taken from, metres (the LiDAR range, 32).
    pub box_range: f64,
}

impl TargetConfig {
    /// The targets a network of this configuration is trained on.
    pub fn for_model(cfg: &ModelConfig) -> Self {
        let (h, w) = cfg.bev_semantic_size();
        Self {
            bev_height: h,
            bev_width: w,
            pixel_size: 64.0 / w as f64,
            num_boxes: cfg.num_bounding_boxes,
            box_range: 32.0,
        }
    }
}

/// The targets of one scene, as plain values.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneTargets {
    /// The expert's 8 poses in the ego frame.
    pub trajectory: Vec<[f32; 3]>,
    /// `num_boxes` slots (x, y, heading, length, width) in the ego frame, nearest first, zero-padded.
    pub agent_states: Vec<[f32; 5]>,
    /// Which slots hold a vehicle.
    pub agent_labels: Vec<bool>,
    /// `bev_height · bev_width` classes, row-major (row = forward, column = lateral).
    pub bev_semantic_map: Vec<u8>,
}

/// Builds the targets of a scene whose expert drove `expert` (8 ego-frame poses).
pub fn scene_targets(scene: &ScoringScene, expert: &[Pose], cfg: &TargetConfig) -> SceneTargets {
    let e = &scene.ego;
    let origin = [e.x, e.y, e.heading];
    let trajectory = expert.iter().map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect();

    // Vehicles at t = 0 inside the square, nearest first (np.argsort on the distance).
    let mut boxes: Vec<[f64; 5]> = scene
        .agents
        .iter()
        .filter(|a| a.agent_type == AgentType::Vehicle)
        .filter_map(|a| {
            let k = a.keyframes.first().copied().flatten()?;
            let l = to_ego_frame(origin, [k.x, k.y, k.heading]);
            let r = cfg.box_range;
            ((-r..=r).contains(&l[0]) && (-r..=r).contains(&l[1])).then_some([l[0], l[1], l[2], a.length, a.width])
        })
        .collect();
    boxes.sort_by(|a, b| a[0].hypot(a[1]).total_cmp(&b[0].hypot(b[1])));
    boxes.truncate(cfg.num_boxes);
    let mut agent_states = vec![[0f32; 5]; cfg.num_boxes];
    let mut agent_labels = vec![false; cfg.num_boxes];
    for (i, b) in boxes.iter().enumerate() {
        agent_states[i] = b.map(|v| v as f32);
        agent_labels[i] = true;
    }

    SceneTargets { trajectory, agent_states, agent_labels, bev_semantic_map: bev_semantic_map(scene, origin, cfg) }
}

/// The BEV semantic map. Each class is drawn into its own mask in OpenCV's image space (column from x,
/// row from y; `coords / pixel_size + [0, width / 2]` truncated to integers), which NAVSIM then turns with
/// `rot90(mask)[::-1]`, i.e. transposes: map row = x pixel, map column = y pixel.
fn bev_semantic_map(scene: &ScoringScene, origin: Pose, cfg: &TargetConfig) -> Vec<u8> {
    let (h, w) = (cfg.bev_height, cfg.bev_width);
    let pixel = |x: f64, y: f64| -> [i64; 2] {
        let l = to_ego_frame(origin, [x, y, 0.0]);
        [(l[0] / cfg.pixel_size).trunc() as i64, (l[1] / cfg.pixel_size + w as f64 / 2.0).trunc() as i64]
    };
    let ring = |pts: &[[f64; 2]]| -> Vec<[i64; 2]> { pts.iter().map(|p| pixel(p[0], p[1])).collect() };
    let mut map = vec![bev_class::BACKGROUND; h * w];
    let mut paint = |mask: &Mask, class: u8| {
        for (i, row) in map.chunks_exact_mut(w).enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                if mask.get(i as i64, j as i64) {
                    *v = class;
                }
            }
        }
    };
    let graph = scene.lane_graph.as_ref();

    let mut road = Mask::new(h, w);
    for p in scene.polygons.iter().filter(|p| matches!(p.layer, MapLayer::Lane | MapLayer::Intersection)) {
        road.fill_poly(&ring(&p.exterior));
    }
    for g in graph.iter() {
        for l in g.lanes.iter().filter(|l| l.layer == MapLayer::Lane) {
            road.fill_poly(&ring(&l.polygon));
        }
        for a in &g.intersections {
            road.fill_poly(&ring(&a.polygon));
        }
    }
    paint(&road, bev_class::ROAD);

    let mut walk = Mask::new(h, w);
    for p in scene.polygons.iter().filter(|p| p.layer == MapLayer::Walkway) {
        walk.fill_poly(&ring(&p.exterior));
    }
    paint(&walk, bev_class::WALKWAY);

    let mut centre = Mask::new(h, w);
    match graph {
        Some(g) if !g.lanes.is_empty() => {
            for l in g.lanes.iter().filter(|l| matches!(l.layer, MapLayer::Lane | MapLayer::LaneConnector)) {
                centre.polyline2(&l.baseline_path.iter().map(|p| pixel(p[0], p[1])).collect::<Vec<_>>());
            }
        }
        // Without a lane graph the route's centerline is the only baseline path the scene carries.
        _ => centre.polyline2(&scene.route.centerline.iter().map(|p| pixel(p[0], p[1])).collect::<Vec<_>>()),
    }
    paint(&centre, bev_class::CENTERLINE);

    for (class, pick) in [
        (bev_class::STATIC_OBJECT, AgentType::is_static as fn(AgentType) -> bool),
        (bev_class::VEHICLE, |t| t == AgentType::Vehicle),
        (bev_class::PEDESTRIAN, |t| t == AgentType::Pedestrian),
    ] {
        let mut mask = Mask::new(h, w);
        for a in scene.agents.iter().filter(|a| pick(a.agent_type)) {
            let Some(k) = a.keyframes.first().copied().flatten() else { continue };
            let (s, c) = k.heading.sin_cos();
            let (hl, hw) = (a.length / 2.0, a.width / 2.0);
            let corners: Vec<[i64; 2]> = [(hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw)]
                .iter()
                .map(|&(u, v)| pixel(k.x + u * c - v * s, k.y + u * s + v * c))
                .collect();
            mask.fill_poly(&corners);
        }
        paint(&mask, class);
    }
    map
}

/// The targets of one batch, with NAVSIM's names.
#[derive(Clone, Debug)]
pub struct Targets {
    /// `[B, 8, 3]` expert poses (x, y, heading), f32.
    pub trajectory: Tensor,
    /// `[B, N, 5]` boxes (x, y, heading, length, width), f32.
    pub agent_states: Tensor,
    /// `[B, N]` 1 where a box slot holds a vehicle, 0 otherwise, f32.
    pub agent_labels: Tensor,
    /// `[B, H, W]` class per BEV pixel, u32.
    pub bev_semantic_map: Tensor,
}

impl Targets {
    /// Stacks the targets of several scenes into one batch on `dev`.
    pub fn stack(items: &[SceneTargets], cfg: &TargetConfig, dev: &Device) -> Result<Self> {
        let b = items.len();
        let n = cfg.num_boxes;
        let mut traj: Vec<f32> = Vec::with_capacity(b * 24);
        let mut states: Vec<f32> = Vec::with_capacity(b * n * 5);
        let mut labels = Vec::with_capacity(b * n);
        let mut map = Vec::with_capacity(b * cfg.bev_height * cfg.bev_width);
        for (i, t) in items.iter().enumerate() {
            if t.trajectory.len() != 8
                || t.agent_states.len() != n
                || t.bev_semantic_map.len() != cfg.bev_height * cfg.bev_width
            {
                bail!("scene {i}: targets do not have the configured sizes");
            }
            traj.extend(t.trajectory.iter().flatten());
            states.extend(t.agent_states.iter().flatten());
            labels.extend(t.agent_labels.iter().map(|&v| f32::from(u8::from(v))));
            map.extend(t.bev_semantic_map.iter().map(|&c| u32::from(c)));
        }
        Ok(Self {
            trajectory: Tensor::from_vec(traj, (b, 8, 3), dev)?,
            agent_states: Tensor::from_vec(states, (b, n, 5), dev)?,
            agent_labels: Tensor::from_vec(labels, (b, n), dev)?,
            bev_semantic_map: Tensor::from_vec(map, (b, cfg.bev_height, cfg.bev_width), dev)?,
        })
    }

    /// Reads `trajectory`, `agent_states`, `agent_labels` and `bev_semantic_map` from a safetensors
    /// file as torch writes them (labels as bool, u8 or float; the map as int64 or any integer type).
    pub fn load(path: &Path, dev: &Device) -> Result<Self> {
        let mut all = read_safetensors(path)?;
        let mut take = |name: &str| -> Result<Tensor> {
            all.remove(name).with_context(|| format!("targets file {} lacks tensor {name:?}", path.display()))
        };
        let trajectory = take("trajectory")?.to_dtype(DType::F32)?.to_device(dev)?;
        let agent_states = take("agent_states")?.to_dtype(DType::F32)?.to_device(dev)?;
        let agent_labels = take("agent_labels")?.to_dtype(DType::F32)?.to_device(dev)?;
        let map = take("bev_semantic_map")?;
        if map.dtype().is_float() {
            bail!("targets tensor \"bev_semantic_map\" must hold integer classes, not {:?}", map.dtype());
        }
        // Negative classes would wrap in the u32 cast: refuse them first.
        if map.to_dtype(DType::I64)?.min_all()?.to_scalar::<i64>()? < 0 {
            bail!("targets tensor \"bev_semantic_map\" holds a negative class");
        }
        let bev_semantic_map = map.to_dtype(DType::U32)?.to_device(dev)?;
        Ok(Self { trajectory, agent_states, agent_labels, bev_semantic_map })
    }

    /// Writes the targets (labels as u8, the map as int64, as NAVSIM stores them).
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut m: HashMap<String, Tensor> = HashMap::new();
        m.insert("trajectory".into(), self.trajectory.clone());
        m.insert("agent_states".into(), self.agent_states.clone());
        m.insert("agent_labels".into(), self.agent_labels.to_dtype(DType::U8)?);
        m.insert("bev_semantic_map".into(), self.bev_semantic_map.to_dtype(DType::I64)?);
        candle_core::safetensors::save(&m, path).with_context(|| format!("writing {}", path.display()))
    }
}

/// Every tensor of a safetensors file on the CPU; `bool` tensors (which candle does not read) come back
/// as u8.
pub fn read_safetensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).with_context(|| format!("parsing {}", path.display()))?;
    let mut out = HashMap::new();
    for (name, view) in st.tensors() {
        let t = if view.dtype() == safetensors::Dtype::BOOL {
            let v: Vec<u8> = view.data().iter().map(|&b| u8::from(b != 0)).collect();
            Tensor::from_vec(v, view.shape(), &Device::Cpu)?
        } else {
            candle_core::safetensors::Load::load(&view, &Device::Cpu)
                .with_context(|| format!("tensor {name:?} of {}", path.display()))?
        };
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_torch_style_bool_and_int64_and_round_trips() {
        let dir = std::env::temp_dir().join(format!("drama-targets-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.safetensors");
        // A file as torch's safetensors writer makes it: bool labels, int64 map.
        let traj = vec![0.5f32; 8 * 3];
        let states = vec![1.0f32; 2 * 5];
        let labels = [1u8, 0u8];
        let map: Vec<i64> = vec![0, 1, 6, 3];
        let f32b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let i64b = map.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (tb, sb) = (f32b(&traj), f32b(&states));
        let views = vec![
            ("trajectory", safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1, 8, 3], &tb).unwrap()),
            (
                "agent_states",
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![1, 2, 5], &sb).unwrap(),
            ),
            (
                "agent_labels",
                safetensors::tensor::TensorView::new(safetensors::Dtype::BOOL, vec![1, 2], &labels).unwrap(),
            ),
            (
                "bev_semantic_map",
                safetensors::tensor::TensorView::new(safetensors::Dtype::I64, vec![1, 2, 2], &i64b).unwrap(),
            ),
        ];
        safetensors::serialize_to_file(views, None, &p).unwrap();
        let t = Targets::load(&p, &Device::Cpu).unwrap();
        assert_eq!(t.agent_labels.to_vec2::<f32>().unwrap(), vec![vec![1.0, 0.0]]);
        assert_eq!(t.bev_semantic_map.flatten_all().unwrap().to_vec1::<u32>().unwrap(), vec![0, 1, 6, 3]);
        let q = dir.join("q.safetensors");
        t.save(&q).unwrap();
        let u = Targets::load(&q, &Device::Cpu).unwrap();
        assert_eq!(u.agent_labels.to_vec2::<f32>().unwrap(), vec![vec![1.0, 0.0]]);
        assert_eq!(u.trajectory.to_vec3::<f32>().unwrap(), t.trajectory.to_vec3::<f32>().unwrap());
        // Missing and float-typed maps are named.
        let mut m = read_safetensors(&q).unwrap();
        m.insert("bev_semantic_map".into(), Tensor::zeros((1, 2, 2), DType::F32, &Device::Cpu).unwrap());
        candle_core::safetensors::save(&m, &q).unwrap();
        let e = Targets::load(&q, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("bev_semantic_map"), "{e}");
        m.remove("trajectory");
        candle_core::safetensors::save(&m, &q).unwrap();
        let e = Targets::load(&q, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("trajectory"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}

#[cfg(test)]
mod builder_tests {
    use super::*;
    use crate::scene::context::{AGENT_KEYFRAMES, Agent, AgentKeyframe, EgoState, MapPolygon, Route};

    fn agent(t: AgentType, x: f64, y: f64, heading: f64, len: f64, wid: f64) -> Agent {
        let k = AgentKeyframe { x, y, heading, vx: 0.0, vy: 0.0 };
        Agent {
            token: format!("{x},{y}"),
            agent_type: t,
            length: len,
            width: wid,
            height: 1.5,
            keyframes: vec![Some(k); AGENT_KEYFRAMES],
        }
    }

    /// The ego at (100, 50) heading +90° (north): local x = global y − 50, local y = 100 − global x.
    fn scene() -> ScoringScene {
        let rect = |x0: f64, x1: f64, y0: f64, y1: f64| vec![[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
        ScoringScene {
            ego: EgoState { x: 100.0, y: 50.0, heading: std::f64::consts::FRAC_PI_2, ..Default::default() },
            polygons: vec![
                // A lane under the ego running north, 3.5 m wide.
                MapPolygon { token: "lane".into(), layer: MapLayer::Lane, exterior: rect(98.25, 101.75, 0.0, 200.0) },
                // A walkway to the ego's right (east), 4 m wide.
                MapPolygon { token: "walk".into(), layer: MapLayer::Walkway, exterior: rect(104.0, 108.0, 0.0, 200.0) },
            ],
            lane_graph: None,
            route: Route {
                centerline: (0..100).map(|k| [100.0, 40.0 + k as f64, std::f64::consts::FRAC_PI_2]).collect(),
                route_lane_ids: vec![],
                speed_limit_mps: None,
                roadblock_ids: vec![],
            },
            agents: vec![
                // 20 m ahead, same heading: local (20, 0), heading 0.
                agent(AgentType::Vehicle, 100.0, 70.0, std::f64::consts::FRAC_PI_2, 4.0, 2.0),
                // 10 m ahead, 5 m to the left (west): local (10, 5).
                agent(AgentType::Vehicle, 95.0, 60.0, std::f64::consts::PI, 4.0, 2.0),
                // Outside the 32 m square: local (40, 0).
                agent(AgentType::Vehicle, 100.0, 90.0, 0.0, 4.0, 2.0),
                // A pedestrian 6 m ahead on the walkway side: local (6, −6).
                agent(AgentType::Pedestrian, 106.0, 56.0, 0.0, 0.6, 0.6),
                // A cone 15 m ahead, 1 m right: local (15, −1).
                agent(AgentType::TrafficCone, 101.0, 65.0, 0.0, 0.5, 0.5),
            ],
            reference: None,
            epdms: Default::default(),
        }
    }

    fn at(t: &SceneTargets, cfg: &TargetConfig, x: f64, y: f64) -> u8 {
        let (r, c) = ((x / cfg.pixel_size) as usize, (y / cfg.pixel_size + cfg.bev_width as f64 / 2.0) as usize);
        t.bev_semantic_map[r * cfg.bev_width + c]
    }

    #[test]
    fn boxes_are_local_nearest_first_and_bounded() {
        let cfg = TargetConfig { bev_height: 128, bev_width: 256, pixel_size: 0.25, num_boxes: 30, box_range: 32.0 };
        let expert: Vec<Pose> = (1..=8).map(|i| [i as f64, 0.0, 0.0]).collect();
        let t = scene_targets(&scene(), &expert, &cfg);
        assert_eq!(t.agent_labels.iter().filter(|&&v| v).count(), 2);
        let near = t.agent_states[0];
        assert!((near[0] - 10.0).abs() < 1e-4 && (near[1] - 5.0).abs() < 1e-4, "{near:?}");
        assert!((near[2] - std::f32::consts::FRAC_PI_2).abs() < 1e-5, "heading west is +90° locally");
        let far = t.agent_states[1];
        assert!((far[0] - 20.0).abs() < 1e-4 && far[1].abs() < 1e-4 && far[2].abs() < 1e-5 && far[3] == 4.0);
        assert_eq!(t.agent_states[2], [0.0; 5]);
        assert_eq!(t.trajectory[7], [8.0, 0.0, 0.0]);
        // Only `num_boxes` slots, the nearest kept.
        let small = TargetConfig { num_boxes: 1, ..cfg };
        let t1 = scene_targets(&scene(), &expert, &small);
        assert_eq!(t1.agent_states.len(), 1);
        assert!((t1.agent_states[0][0] - 10.0).abs() < 1e-4);
    }

    #[test]
    fn bev_map_has_each_class_where_the_scene_puts_it() {
        let cfg = TargetConfig { bev_height: 128, bev_width: 256, pixel_size: 0.25, num_boxes: 30, box_range: 32.0 };
        let expert = vec![[0.0; 3]; 8];
        let t = scene_targets(&scene(), &expert, &cfg);
        assert_eq!(t.bev_semantic_map.len(), 128 * 256);
        use bev_class::*;
        assert_eq!(at(&t, &cfg, 5.0, 1.2), ROAD, "on the lane, off its centreline");
        assert_eq!(at(&t, &cfg, 30.0, 0.0), CENTERLINE, "the route's centreline");
        assert_eq!(at(&t, &cfg, 25.0, -6.0), WALKWAY, "the walkway to the right");
        assert_eq!(at(&t, &cfg, 20.0, 0.5), VEHICLE, "the car ahead");
        assert_eq!(at(&t, &cfg, 10.0, 5.0), VEHICLE, "the car to the left");
        assert_eq!(at(&t, &cfg, 6.0, -6.0), PEDESTRIAN, "over the walkway");
        assert_eq!(at(&t, &cfg, 15.0, -1.0), STATIC_OBJECT, "the cone");
        assert_eq!(at(&t, &cfg, 20.0, 20.0), BACKGROUND);
        // Nothing behind the ego: the map covers x in [0, 32) only, and the car at 40 m is not drawn.
        assert!(t.bev_semantic_map.iter().all(|&c| (c as usize) < COUNT));
        // The small-model map covers the same area at 1 m per pixel.
        let mut small = TargetConfig::for_model(&ModelConfig::small("drama").unwrap());
        assert_eq!((small.bev_height, small.bev_width, small.pixel_size), (32, 64, 1.0));
        small.num_boxes = 30;
        let s = scene_targets(&scene(), &expert, &small);
        assert_eq!(at(&s, &small, 20.0, 0.5), VEHICLE);
        assert_eq!(at(&s, &small, 25.0, -6.0), WALKWAY);
        // Stacked into tensors with NAVSIM's shapes.
        let b = Targets::stack(&[t.clone(), t], &cfg, &Device::Cpu).unwrap();
        assert_eq!(b.bev_semantic_map.dims(), &[2, 128, 256]);
        assert_eq!(b.agent_labels.sum_all().unwrap().to_scalar::<f32>().unwrap(), 4.0);
    }
}
