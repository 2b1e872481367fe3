//! Sensors rendered from a [`World`]: a LiDAR sweep by ray casting against the ground and the boxes, and
//! the three front cameras (`cam_l0`, `cam_f0`, `cam_r0`, 1920×1080 JPEG) by casting one ray per pixel
//! against the same boxes and a ground texture of road, walkways and markings, under a sky with a horizon.
//!
//! The cameras are drawn at a quarter of their resolution and scaled up by four: TransFuser's features
//! shrink the stitched 4096-pixel strip four times, so the network sees the same detail either way.

use bytes::Bytes;

use super::world::{Marking, Solid, Surface, World};
use crate::scene::sensors::{CameraId, CameraImage, EgoStatus, ImageEncoding, LidarPointCloud, SensorScene};
use crate::train::raster::Mask;

/// Ground texture extent in the ego frame (m) and resolution (m per cell).
const GROUND_X: (f64, f64) = (-20.0, 140.0);
const GROUND_Y: (f64, f64) = (-80.0, 80.0);
const GROUND_RES: f64 = 0.1;

/// Ground classes of the texture.
#[derive(Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
enum Ground {
    Grass = 0,
    Road = 1,
    Walkway = 2,
    White = 3,
    Yellow = 4,
}

/// The ground under the ego as a class raster (ego frame).
pub struct GroundMap {
    w: usize,
    h: usize,
    cells: Vec<u8>,
}

impl GroundMap {
    /// Rasterises the world's surfaces and markings.
    pub fn new(world: &World) -> Self {
        let w = ((GROUND_X.1 - GROUND_X.0) / GROUND_RES) as usize;
        let h = ((GROUND_Y.1 - GROUND_Y.0) / GROUND_RES) as usize;
        let px = |p: [f64; 2]| -> [i64; 2] {
            [((p[0] - GROUND_X.0) / GROUND_RES).floor() as i64, ((p[1] - GROUND_Y.0) / GROUND_RES).floor() as i64]
        };
        let mut road = Mask::new(w, h);
        let mut walk = Mask::new(w, h);
        for (kind, ring) in &world.surfaces {
            let pts: Vec<[i64; 2]> = ring.iter().map(|&p| px(p)).collect();
            match kind {
                Surface::Road => road.fill_poly(&pts),
                Surface::Walkway => walk.fill_poly(&pts),
            }
        }
        let mut white = Mask::new(w, h);
        let mut yellow = Mask::new(w, h);
        for m in &world.markings {
            let target = if m.yellow { &mut yellow } else { &mut white };
            for piece in dashes(m) {
                target.polyline2(&piece.iter().map(|&p| px(p)).collect::<Vec<_>>());
            }
        }
        let mut cells = vec![Ground::Grass as u8; w * h];
        for (i, c) in cells.iter_mut().enumerate() {
            let (x, y) = ((i % w) as i64, (i / w) as i64);
            *c = if yellow.get(x, y) {
                Ground::Yellow
            } else if white.get(x, y) {
                Ground::White
            } else if road.get(x, y) {
                Ground::Road
            } else if walk.get(x, y) {
                Ground::Walkway
            } else {
                Ground::Grass
            } as u8;
        }
        Self { w, h, cells }
    }

    fn at(&self, x: f64, y: f64) -> Ground {
        let (c, r) = ((x - GROUND_X.0) / GROUND_RES, (y - GROUND_Y.0) / GROUND_RES);
        if c < 0.0 || r < 0.0 || c >= self.w as f64 || r >= self.h as f64 {
            return Ground::Grass;
        }
        match self.cells[r as usize * self.w + c as usize] {
            1 => Ground::Road,
            2 => Ground::Walkway,
            3 => Ground::White,
            4 => Ground::Yellow,
            _ => Ground::Grass,
        }
    }
}

/// The painted pieces of a marking: all of it, or 3 m on / 6 m off.
fn dashes(m: &Marking) -> Vec<Vec<[f64; 2]>> {
    if !m.dashed {
        return vec![m.points.clone()];
    }
    let mut out = Vec::new();
    let mut cur: Vec<[f64; 2]> = Vec::new();
    let mut dist = 0.0;
    for w in m.points.windows(2) {
        let seg = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
        if dist % 9.0 < 3.0 {
            if cur.is_empty() {
                cur.push(w[0]);
            }
            cur.push(w[1]);
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
        dist += seg;
    }
    if cur.len() > 1 {
        out.push(cur);
    }
    out
}

/// A box prepared for ray tests.
struct Prepared {
    c: [f64; 2],
    cos: f64,
    sin: f64,
    half: [f64; 2],
    height: f64,
    rgb: [u8; 3],
    /// Vehicles get a window band.
    windows: bool,
}

impl Prepared {
    fn new(s: &Solid) -> Self {
        let windows = s.height < 3.5 && s.length > 3.0;
        Self {
            c: [s.x, s.y],
            cos: s.heading.cos(),
            sin: s.heading.sin(),
            half: [s.length / 2.0, s.width / 2.0],
            height: s.height,
            rgb: s.rgb,
            windows,
        }
    }

    /// The ray parameter of the first hit in front of `o` along `d`, and the face normal (world frame).
    fn hit(&self, o: [f64; 3], d: [f64; 3]) -> Option<(f64, [f64; 3])> {
        let (rx, ry) = (o[0] - self.c[0], o[1] - self.c[1]);
        let lo = [rx * self.cos + ry * self.sin, -rx * self.sin + ry * self.cos, o[2]];
        let ld = [d[0] * self.cos + d[1] * self.sin, -d[0] * self.sin + d[1] * self.cos, d[2]];
        let bounds = [(-self.half[0], self.half[0]), (-self.half[1], self.half[1]), (0.0, self.height)];
        let (mut t0, mut t1, mut axis) = (f64::NEG_INFINITY, f64::INFINITY, 0usize);
        for k in 0..3 {
            if ld[k].abs() < 1e-12 {
                if lo[k] < bounds[k].0 || lo[k] > bounds[k].1 {
                    return None;
                }
                continue;
            }
            let (a, b) = ((bounds[k].0 - lo[k]) / ld[k], (bounds[k].1 - lo[k]) / ld[k]);
            let (near, far) = if a < b { (a, b) } else { (b, a) };
            if near > t0 {
                t0 = near;
                axis = k;
            }
            t1 = t1.min(far);
            if t0 > t1 {
                return None;
            }
        }
        if t0 <= 1e-6 {
            return None;
        }
        let sign = -ld[axis].signum();
        let n = match axis {
            0 => [sign * self.cos, sign * self.sin, 0.0],
            1 => [-sign * self.sin, sign * self.cos, 0.0],
            _ => [0.0, 0.0, sign],
        };
        Some((t0, n))
    }
}

/// The nearest box hit along a ray.
fn first_hit(boxes: &[Prepared], o: [f64; 3], d: [f64; 3], t_max: f64) -> Option<(usize, f64, [f64; 3])> {
    let mut best: Option<(usize, f64, [f64; 3])> = None;
    for (i, b) in boxes.iter().enumerate() {
        if let Some((t, n)) = b.hit(o, d)
            && t < t_max
            && best.is_none_or(|x| t < x.1)
        {
            best = Some((i, t, n));
        }
    }
    best
}

/// The LiDAR: 64 beams from +2° to −24.8° of elevation, 1024 steps of azimuth, from 1.9 m above the
/// rear axle's ground point (1 m ahead of it), out to 80 m; points in the ego frame `[x, y, z, intensity]`.
pub fn lidar(world: &World) -> LidarPointCloud {
    let origin = [1.0, 0.0, 1.9];
    let boxes: Vec<Prepared> = world
        .solids
        .iter()
        .filter(|s| ((s.x - origin[0]).powi(2) + (s.y - origin[1]).powi(2)).sqrt() < 90.0 + s.length)
        .map(Prepared::new)
        .collect();
    let (beams, steps, range) = (64usize, 1024usize, 80.0f64);
    let mut data: Vec<u8> = Vec::with_capacity(beams * steps * 16);
    for b in 0..beams {
        let el = (2.0 - 26.8 * b as f64 / (beams - 1) as f64).to_radians();
        for a in 0..steps {
            let az = std::f64::consts::TAU * a as f64 / steps as f64;
            let d = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
            let t_ground = if d[2] < -1e-9 { -origin[2] / d[2] } else { f64::INFINITY };
            let t_max = t_ground.min(range);
            let (t, intensity) = match first_hit(&boxes, origin, d, t_max) {
                Some((_, t, _)) => (t, 60.0f32),
                None if t_ground <= range => (t_ground, 10.0),
                None => continue,
            };
            let p = [origin[0] + t * d[0], origin[1] + t * d[1], (origin[2] + t * d[2]).max(0.0)];
            for v in [p[0] as f32, p[1] as f32, p[2] as f32, intensity] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
    LidarPointCloud { data: Bytes::from(data), stride_floats: 4, xyz_offsets: [0, 1, 2] }
}

/// Where a camera sits in the ego frame and which way it looks.
#[derive(Debug, Clone, Copy)]
pub struct CameraMount {
    /// Which camera.
    pub id: CameraId,
    /// Position (m, ego frame).
    pub position: [f64; 3],
    /// Yaw (rad, left positive).
    pub yaw: f64,
}

/// NAVSIM-like front cameras: the front one straight ahead, the side ones turned 55° out.
pub const MOUNTS: [CameraMount; 3] = [
    CameraMount { id: CameraId::L0, position: [1.4, 0.5, 1.6], yaw: 55.0 * std::f64::consts::PI / 180.0 },
    CameraMount { id: CameraId::F0, position: [1.6, 0.0, 1.6], yaw: 0.0 },
    CameraMount { id: CameraId::R0, position: [1.4, -0.5, 1.6], yaw: -55.0 * std::f64::consts::PI / 180.0 },
];

/// Full-resolution focal length (px): a 63.7° horizontal field of view at 1920 px.
pub const FOCAL_PX: f64 = 1545.0;

const SUN: [f64; 3] = [0.42, 0.3, 0.86];

fn shade(rgb: [u8; 3], k: f64) -> [u8; 3] {
    rgb.map(|c| (f64::from(c) * k).clamp(0.0, 255.0) as u8)
}

fn mix(a: [u8; 3], b: [u8; 3], t: f64) -> [u8; 3] {
    [0, 1, 2].map(|i| (f64::from(a[i]) * (1.0 - t) + f64::from(b[i]) * t).round().clamp(0.0, 255.0) as u8)
}

/// One camera's picture, `w × h` pixels with focal `f`, as RGB8.
pub fn camera_rgb(world: &World, ground: &GroundMap, mount: &CameraMount, w: usize, h: usize) -> Vec<u8> {
    let f = FOCAL_PX * w as f64 / 1920.0;
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let (sy, cyaw) = mount.yaw.sin_cos();
    let o = mount.position;
    // Boxes that can be in view: ahead of the camera's image plane within ±70° of its axis.
    let boxes: Vec<Prepared> = world
        .solids
        .iter()
        .filter(|s| {
            let (dx, dy) = (s.x - o[0], s.y - o[1]);
            let fwd = dx * cyaw + dy * sy;
            let r = (s.length.max(s.width)) / 2.0 + 0.5;
            fwd > -r && (dx * dx + dy * dy).sqrt() < 200.0
        })
        .map(Prepared::new)
        .collect();
    let sky_top = [110u8, 160, 225];
    let sky_low = [200u8, 220, 240];
    let haze = [185u8, 200, 215];
    let mut px = vec![0u8; w * h * 3];
    for v in 0..h {
        for u in 0..w {
            let (a, b) = (f, cx - (u as f64 + 0.5));
            let c = cy - (v as f64 + 0.5);
            let d = [a * cyaw - b * sy, a * sy + b * cyaw, c];
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let t_ground = if d[2] < 0.0 { -o[2] / d[2] } else { f64::INFINITY };
            let colour = match first_hit(&boxes, o, d, t_ground) {
                Some((i, t, n)) => {
                    let bx = &boxes[i];
                    let lambert = 0.45 + 0.55 * (n[0] * SUN[0] + n[1] * SUN[1] + n[2] * SUN[2]).max(0.0);
                    let z = o[2] + t * d[2];
                    let mut rgb = shade(bx.rgb, lambert);
                    if bx.windows && n[2] == 0.0 && z > 0.55 * bx.height && z < 0.9 * bx.height {
                        rgb = shade([60, 75, 90], lambert);
                    }
                    mix(rgb, haze, 1.0 - (-(t * norm) / 300.0).exp())
                }
                None if t_ground.is_finite() => {
                    let (gx, gy) = (o[0] + t_ground * d[0], o[1] + t_ground * d[1]);
                    let rgb = match ground.at(gx, gy) {
                        Ground::Road => [78, 78, 84],
                        Ground::Walkway => [150, 148, 140],
                        Ground::White => [232, 232, 228],
                        Ground::Yellow => [222, 182, 48],
                        Ground::Grass => [78, 112, 56],
                    };
                    mix(rgb, haze, 1.0 - (-(t_ground * norm) / 250.0).exp())
                }
                None => {
                    let el = (c / (a * a + b * b).sqrt()).atan().max(0.0);
                    mix(sky_low, sky_top, (el / 0.5).min(1.0))
                }
            };
            let o3 = (v * w + u) * 3;
            px[o3..o3 + 3].copy_from_slice(&colour);
        }
    }
    px
}

/// Scales an RGB8 picture up by an integer factor (each pixel becomes a `k × k` block).
fn upscale(src: &[u8], w: usize, h: usize, k: usize) -> Vec<u8> {
    let (ow, oh) = (w * k, h * k);
    let mut out = vec![0u8; ow * oh * 3];
    for y in 0..oh {
        let sy = y / k;
        for x in 0..ow {
            let s = (sy * w + x / k) * 3;
            let d = (y * ow + x) * 3;
            out[d..d + 3].copy_from_slice(&src[s..s + 3]);
        }
    }
    out
}

/// The three cameras as 1920×1080 JPEGs of `quality`.
pub fn cameras(world: &World, quality: u8) -> Vec<CameraImage> {
    let ground = GroundMap::new(world);
    MOUNTS
        .iter()
        .map(|m| {
            let small = camera_rgb(world, &ground, m, 480, 270);
            let rgb = upscale(&small, 480, 270, 4);
            let mut out = Vec::new();
            let mut enc = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
            enc.set_sampling_factor(jpeg_encoder::SamplingFactor::F_2_2);
            // The buffer is exactly 1920 × 1080 × 3 bytes, which is all the encoder checks.
            if enc.encode(&rgb, 1920, 1080, jpeg_encoder::ColorType::Rgb).is_err() {
                out.clear();
            }
            CameraImage {
                camera: m.id,
                encoding: ImageEncoding::Jpeg,
                data: Bytes::from(out),
                width: 1920,
                height: 1080,
            }
        })
        .collect()
}

/// The sensor part of a request for the world: cameras, LiDAR and the ego status (command, velocity,
/// acceleration in the ego frame).
pub fn sensor_scene(world: &World, quality: u8) -> SensorScene {
    SensorScene {
        cameras: cameras(world, quality),
        lidar: Some(lidar(world)),
        status: EgoStatus {
            command: world.command,
            velocity: world.ego_velocity.map(|v| v as f32),
            acceleration: world.ego_acceleration.map(|v| v as f32),
        },
    }
}
