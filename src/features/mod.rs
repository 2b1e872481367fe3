//! The sensor feature builder: a [`SensorScene`] in, the TransFuser/DRAMA network's three input tensors out,
//! built exactly as NAVSIM's TransFuser builds them (`navsim/agents/transfuser/transfuser_features.py`,
//! `TransfuserFeatureBuilder`), so that a model trained with NAVSIM's code sees the same numbers here.
//!
//! * Camera ([`camera`], mirrors `_get_camera_feature`): `cam_l0`, `cam_f0`, `cam_r0` are decoded (JPEG, PNG or
//!   raw RGB8), rows 28..1052 of each 1920×1080 image are kept, `cam_l0`/`cam_r0` also lose 416 columns on each
//!   side, the three are concatenated left-front-right into 4096×1024, resized to 1024×256 with OpenCV's
//!   `cv2.resize` INTER_LINEAR (bit-exact, including its 11-bit fixed-point weights on uint8), and scaled to
//!   [0, 1] like torchvision's `ToTensor` (`u8 as f32 / 255`). Layout [3, 256, 1024], RGB, channels first.
//!   Images of another resolution are cropped in the same proportions (28/1080 of the height at the top and the
//!   bottom, 416/1920 of the width on each side, rounded half up); the three must share one resolution.
//! * LiDAR ([`lidar`], mirrors `_get_lidar_feature`): points with z ≥ 100 m are dropped, points with
//!   z > 0.2 m go into a 256×256 histogram over x and y in [-32, 32] m (numpy `histogramdd` with 257 edges,
//!   the last bin closed), counts clipped at 5 and divided by 5. Layout [C, 256, 256] with axis H = x (row 0 is
//!   x = -32 m, behind) and axis W = y (column 0 is y = -32 m, right), no flip. With
//!   [`FeatureConfig::lidar_ground_plane`] (NAVSIM's `use_ground_plane`) C = 2: channel 0 is the ground
//!   (z ≤ 0.2 m), channel 1 the points above, as NAVSIM stacks `[below, above]`.
//! * Status ([`status`], mirrors `_get_ego_status_feature`): command one-hot (left, straight, right, unknown),
//!   vx, vy, ax, ay.
//!
//! Missing inputs: by default a missing `cam_l0`/`cam_f0`/`cam_r0` or a missing LiDAR sweep is an error
//! (violation on `cameras` resp. `lidar`). With [`FeatureConfig::allow_missing_cameras`] (resp.
//! [`FeatureConfig::allow_missing_lidar`]) the missing part is zero-filled (black image columns of the
//! missing camera's size, an empty raster) and [`Features::degraded`] says so, for the response.
//!
//! Errors: [`FeatureBuilder::build`] reports every violation at once, with paths relative to the request's scene
//! message (`cameras[2].data`, `lidar.stride_floats`, `ego.velocity`); the caller prefixes `scene.`. Nothing a
//! client sends makes it panic: corrupt or truncated images, decompression bombs (the pixel count is checked
//! from the header before anything is allocated), wrong raw sizes, NaN points.
//!
//! The work is synchronous CPU code meant for a blocking pool. One call uses one thread unless
//! [`FeatureBuilder::build_in`] is given a rayon pool, which then decodes the three cameras in parallel.
//! Candle is deliberately not used here: the outputs are plain `Vec<f32>` with the shapes below.

use std::time::{Duration, Instant};

use crate::scene::sensors::SensorScene;
use crate::scene::{FieldViolation, Violations};

pub mod camera;
pub mod export;
pub mod jpeg_simd;
pub mod lidar;
pub mod status;

/// Height of the camera feature (TransfuserConfig `camera_height`).
pub const CAMERA_HEIGHT: usize = 256;
/// Width of the camera feature (TransfuserConfig `camera_width`).
pub const CAMERA_WIDTH: usize = 1024;
/// Channels of the camera feature (RGB).
pub const CAMERA_CHANNELS: usize = 3;
/// Shape of [`Features::camera`]: [3, 256, 1024] (CHW).
pub const CAMERA_SHAPE: [usize; 3] = [CAMERA_CHANNELS, CAMERA_HEIGHT, CAMERA_WIDTH];
/// Side of the LiDAR raster: (max_x − min_x) · pixels_per_meter = 64 · 4.
pub const LIDAR_SIZE: usize = 256;
/// Length of the status feature.
pub const STATUS_LEN: usize = 8;
/// Where the status feature keeps the ego's acceleration (after the 4 command and 2 velocity values).
pub const STATUS_ACCELERATION: std::ops::Range<usize> = 6..8;

/// The default of `--max-lidar-points` (a nuPlan merged sweep has ~100k-200k points).
pub const DEFAULT_MAX_LIDAR_POINTS: usize = 1_000_000;

/// The default of `--max-image-pixels` (a 4096 × 4096 image).
pub const DEFAULT_MAX_IMAGE_PIXELS: usize = 4096 * 4096;

/// What the feature builder accepts and how it builds; `Default` is NAVSIM's TransFuser configuration with the
/// strict input policy.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeatureConfig {
    /// NAVSIM's `use_ground_plane`: add the ground channel (z ≤ 0.2 m) in front of the one above, giving a
    /// [2, 256, 256] LiDAR feature. Default false (1 channel), as TransfuserConfig.
    pub lidar_ground_plane: bool,
    /// Zero-fill a missing `cam_l0` / `cam_f0` / `cam_r0` instead of rejecting the scene; the result then lists
    /// it in [`Features::degraded`]. Default false.
    pub allow_missing_cameras: bool,
    /// Use an empty raster when the scene has no LiDAR sweep instead of rejecting it; listed in
    /// [`Features::degraded`]. Default false.
    pub allow_missing_lidar: bool,
    /// Most points a sweep may have. Default [`DEFAULT_MAX_LIDAR_POINTS`].
    pub max_lidar_points: usize,
    /// Most pixels one camera image may have, checked from the image header before decoding (guards against
    /// decompression bombs). Default [`DEFAULT_MAX_IMAGE_PIXELS`].
    pub max_image_pixels: usize,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            lidar_ground_plane: false,
            allow_missing_cameras: false,
            allow_missing_lidar: false,
            max_lidar_points: DEFAULT_MAX_LIDAR_POINTS,
            max_image_pixels: DEFAULT_MAX_IMAGE_PIXELS,
        }
    }
}

impl FeatureConfig {
    /// Channels of the LiDAR feature under this configuration (1, or 2 with the ground plane).
    pub fn lidar_channels(&self) -> usize {
        if self.lidar_ground_plane { 2 } else { 1 }
    }
}

/// Wall-clock time spent in each stage of one [`FeatureBuilder::build`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FeatureTimings {
    /// Decoding the three camera images (wall time; parallel when a pool is used).
    pub decode: Duration,
    /// Cropping, stitching and resizing into the camera feature (fused into one pass).
    pub stitch_resize: Duration,
    /// Validating and rasterising the LiDAR sweep.
    pub lidar: Duration,
    /// The whole call, validation included.
    pub total: Duration,
}

/// The network's inputs for one scene, as plain row-major `f32` buffers.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Camera feature, shape [`CAMERA_SHAPE`] = [3, 256, 1024], RGB, values k/255.
    pub camera: Vec<f32>,
    /// LiDAR feature, shape [`Features::lidar_shape`] = [C, 256, 256], values in {0, 0.2, …, 1}.
    pub lidar: Vec<f32>,
    /// C of the LiDAR feature: 1, or 2 with the ground plane (channel 0 ground, channel 1 above).
    pub lidar_channels: usize,
    /// Status feature: command one-hot (left, straight, right, unknown), vx, vy, ax, ay.
    pub status: [f32; STATUS_LEN],
    /// What was filled in instead of sent, one line each (`"cam_l0 missing: zero-filled"`); empty when the
    /// scene was complete.
    pub degraded: Vec<String>,
    /// Time per stage.
    pub timings: FeatureTimings,
}

impl Features {
    /// Shape of [`Features::lidar`]: [C, 256, 256].
    pub fn lidar_shape(&self) -> [usize; 3] {
        [self.lidar_channels, LIDAR_SIZE, LIDAR_SIZE]
    }

    /// Shape of [`Features::camera`]: [3, 256, 1024].
    pub fn camera_shape(&self) -> [usize; 3] {
        CAMERA_SHAPE
    }
}

/// Builds [`Features`] from scenes; one definition of the features for the server, `drama plan`,
/// `drama features` and training. Cheap to clone and `Sync`: share one.
#[derive(Debug, Clone, Default)]
pub struct FeatureBuilder {
    cfg: FeatureConfig,
}

impl FeatureBuilder {
    /// A builder with `cfg`.
    pub fn new(cfg: FeatureConfig) -> Self {
        Self { cfg }
    }

    /// The configuration.
    pub fn config(&self) -> &FeatureConfig {
        &self.cfg
    }

    /// Builds the features of `scene` on the calling thread, or returns every violation found (paths relative
    /// to the scene message: `cameras[2].data`, `lidar.data`, `ego.velocity`, ...).
    pub fn build(&self, scene: &SensorScene) -> Result<Features, Vec<FieldViolation>> {
        self.build_impl(scene, None)
    }

    /// As [`FeatureBuilder::build`], but decodes the three cameras in parallel on `pool` (the resize and the
    /// LiDAR raster stay on the calling thread). Use it when latency matters more than throughput.
    pub fn build_in(&self, scene: &SensorScene, pool: &rayon::ThreadPool) -> Result<Features, Vec<FieldViolation>> {
        self.build_impl(scene, Some(pool))
    }

    fn build_impl(
        &self,
        scene: &SensorScene,
        pool: Option<&rayon::ThreadPool>,
    ) -> Result<Features, Vec<FieldViolation>> {
        let start = Instant::now();
        let mut violations = Violations::new();
        let mut degraded = Vec::new();

        // Status first: it is cheap and its violations belong in the same answer.
        let status = status::status_feature(&scene.status, &mut violations);

        // LiDAR before the cameras: validation is cheap and an invalid sweep means we can skip decoding.
        let t = Instant::now();
        let lidar = match &scene.lidar {
            Some(pc) => lidar::lidar_feature(pc, &self.cfg, &mut violations),
            None if self.cfg.allow_missing_lidar => {
                degraded.push("lidar missing: zero-filled".to_string());
                Some(vec![0.0; self.cfg.lidar_channels() * LIDAR_SIZE * LIDAR_SIZE])
            }
            None => {
                violations.push("lidar", "a LiDAR sweep is required (NAVSIM's TransFuser rasterises it)");
                None
            }
        };
        let lidar_time = t.elapsed();

        let cam = camera::camera_feature(&scene.cameras, &self.cfg, pool, &mut violations, &mut degraded);

        if !violations.is_empty() {
            return Err(violations.0);
        }
        let (Some(lidar), Some(cam)) = (lidar, cam) else {
            // Unreachable: each stage returns None only after recording a violation.
            return Err(vec![FieldViolation::new("", "internal error: a feature stage failed without a reason")]);
        };
        Ok(Features {
            camera: cam.data,
            lidar,
            lidar_channels: self.cfg.lidar_channels(),
            status,
            degraded,
            timings: FeatureTimings {
                decode: cam.decode,
                stitch_resize: cam.stitch_resize,
                lidar: lidar_time,
                total: start.elapsed(),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::sensors::{CameraId, CameraImage, DrivingCommand, EgoStatus, ImageEncoding, LidarPointCloud};
    use bytes::Bytes;

    pub(crate) fn raw_camera(camera: CameraId, width: u32, height: u32, fill: u8) -> CameraImage {
        CameraImage {
            camera,
            encoding: ImageEncoding::RawRgb8,
            data: Bytes::from(vec![fill; (width * height * 3) as usize]),
            width,
            height,
        }
    }

    pub(crate) fn scene(cameras: Vec<CameraImage>, points: &[[f32; 3]]) -> SensorScene {
        let data: Vec<u8> = points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        SensorScene {
            cameras,
            lidar: Some(LidarPointCloud { data: Bytes::from(data), stride_floats: 3, xyz_offsets: [0, 1, 2] }),
            status: EgoStatus { command: DrivingCommand::Straight, velocity: [3.0, 0.5], acceleration: [0.25, -0.125] },
        }
    }

    fn three(width: u32, height: u32) -> Vec<CameraImage> {
        vec![
            raw_camera(CameraId::L0, width, height, 10),
            raw_camera(CameraId::F0, width, height, 20),
            raw_camera(CameraId::R0, width, height, 30),
        ]
    }

    #[test]
    fn builds_a_complete_scene() {
        let s = scene(three(192, 108), &[[1.0, 2.0, 1.0], [1.0, 2.0, 0.1]]);
        let f = FeatureBuilder::default().build(&s).unwrap();
        assert_eq!(f.camera.len(), 3 * 256 * 1024);
        assert_eq!(f.lidar.len(), 256 * 256);
        assert_eq!(f.lidar_shape(), [1, 256, 256]);
        assert_eq!(f.status, [0.0, 1.0, 0.0, 0.0, 3.0, 0.5, 0.25, -0.125]);
        assert!(f.degraded.is_empty());
        // Constant cameras: left third 10/255, middle 20/255, right 30/255.
        assert_eq!(f.camera[0], 10.0 / 255.0);
        assert_eq!(f.camera[512], 20.0 / 255.0);
        assert_eq!(f.camera[1023], 30.0 / 255.0);
        // The point above 0.2 m at x = 1, y = 2 lands in row floor(4x) + 128, column floor(4y) + 128.
        assert_eq!(f.lidar[132 * 256 + 136], 0.2);
        assert_eq!(f.lidar.iter().filter(|&&v| v != 0.0).count(), 1);

        let g =
            FeatureBuilder::new(FeatureConfig { lidar_ground_plane: true, ..Default::default() }).build(&s).unwrap();
        assert_eq!(g.lidar_shape(), [2, 256, 256]);
        assert_eq!(g.lidar[132 * 256 + 136], 0.2, "ground channel 0 holds the z = 0.1 point");
        assert_eq!(g.lidar[65536 + 132 * 256 + 136], 0.2, "channel 1 holds the z = 1 point");
    }

    #[test]
    fn missing_camera_is_an_error_by_default_and_zero_filled_on_request() {
        let mut cams = three(192, 108);
        cams.remove(0);
        let s = scene(cams, &[]);
        let err = FeatureBuilder::default().build(&s).unwrap_err();
        assert_eq!(err.len(), 1, "{err:?}");
        assert_eq!(err[0].field, "cameras");
        assert!(err[0].description.contains("cam_l0"), "{}", err[0].description);

        let cfg = FeatureConfig { allow_missing_cameras: true, ..Default::default() };
        let f = FeatureBuilder::new(cfg).build(&s).unwrap();
        assert_eq!(f.degraded, vec!["cam_l0 missing: zero-filled".to_string()]);
        assert_eq!(f.camera[0], 0.0);
        assert_eq!(f.camera[512], 20.0 / 255.0);
    }

    #[test]
    fn all_cameras_missing_with_zero_fill_gives_a_black_image() {
        let s = scene(vec![], &[]);
        let cfg = FeatureConfig { allow_missing_cameras: true, ..Default::default() };
        let f = FeatureBuilder::new(cfg).build(&s).unwrap();
        assert_eq!(f.degraded.len(), 3);
        assert!(f.camera.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn missing_lidar() {
        let mut s = scene(three(192, 108), &[]);
        s.lidar = None;
        let err = FeatureBuilder::default().build(&s).unwrap_err();
        assert_eq!(err.iter().map(|v| v.field.as_str()).collect::<Vec<_>>(), ["lidar"]);
        let cfg = FeatureConfig { allow_missing_lidar: true, ..Default::default() };
        let f = FeatureBuilder::new(cfg).build(&s).unwrap();
        assert_eq!(f.degraded, vec!["lidar missing: zero-filled".to_string()]);
        assert!(f.lidar.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn reports_all_violations_at_once() {
        let mut cams = three(192, 108);
        cams[1].data = Bytes::from_static(b"\xff\xd8\xff garbage");
        cams[1].encoding = ImageEncoding::Jpeg;
        cams[2].data = Bytes::from(vec![0u8; 17]);
        cams.push(raw_camera(CameraId::L0, 192, 108, 0));
        let mut s = scene(cams, &[[f32::NAN, 0.0, 1.0]]);
        s.status.velocity[1] = f32::INFINITY;
        s.status.acceleration[0] = f32::NAN;
        let err = FeatureBuilder::default().build(&s).unwrap_err();
        let fields: Vec<&str> = err.iter().map(|v| v.field.as_str()).collect();
        for want in [
            "cameras[1].data",
            "cameras[2].data",
            "cameras[3].camera",
            "lidar.points",
            "ego.velocity",
            "ego.acceleration",
        ] {
            assert!(fields.contains(&want), "{want} not in {err:#?}");
        }
        assert!(err.iter().find(|v| v.field == "cameras[1].data").unwrap().description.contains("cam_f0"));
    }

    #[test]
    fn parallel_decode_gives_the_same_features() {
        let s = scene(three(192, 108), &[[1.0, 2.0, 1.0]]);
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let a = FeatureBuilder::default().build(&s).unwrap();
        let b = FeatureBuilder::default().build_in(&s, &pool).unwrap();
        assert_eq!(a.camera, b.camera);
        assert_eq!(a.lidar, b.lidar);
    }
}
