//! The sensor part of a scene: cameras, LiDAR and the ego status the network reads.
//!
//! Plain data. Structural checks (enums set, sizes consistent, finite numbers) are done by the API layer when it
//! builds these; decoding and content checks are the feature builder's.

use bytes::Bytes;

/// A camera of the nuPlan / NAVSIM rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CameraId {
    /// Front (`cam_f0`).
    F0,
    /// Front left (`cam_l0`).
    L0,
    /// Front right (`cam_r0`).
    R0,
    /// Side left (`cam_l1`).
    L1,
    /// Side right (`cam_r1`).
    R1,
    /// Rear left (`cam_l2`).
    L2,
    /// Rear right (`cam_r2`).
    R2,
    /// Back (`cam_b0`).
    B0,
}

impl CameraId {
    /// NAVSIM's name (`"cam_f0"`).
    pub fn name(self) -> &'static str {
        match self {
            Self::F0 => "cam_f0",
            Self::L0 => "cam_l0",
            Self::R0 => "cam_r0",
            Self::L1 => "cam_l1",
            Self::R1 => "cam_r1",
            Self::L2 => "cam_l2",
            Self::R2 => "cam_r2",
            Self::B0 => "cam_b0",
        }
    }
}

/// How a camera image is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageEncoding {
    /// JPEG bytes.
    Jpeg,
    /// PNG bytes (RGB8, RGBA8 or grey; converted to RGB).
    Png,
    /// Raw interleaved RGB8, `width * height * 3` bytes, row-major.
    RawRgb8,
}

/// One camera image as the client sent it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    /// Which camera.
    pub camera: CameraId,
    /// The encoding of `data`.
    pub encoding: ImageEncoding,
    /// The bytes.
    pub data: Bytes,
    /// Width in pixels: required for raw RGB8; for JPEG/PNG 0 means "not stated", otherwise it must match.
    pub width: u32,
    /// Height in pixels, as `width`.
    pub height: u32,
}

/// A LiDAR sweep in the ego (rear-axle) frame: packed little-endian f32 records.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarPointCloud {
    /// Packed records, `num_points * stride_floats * 4` bytes.
    pub data: Bytes,
    /// Floats per point (at least 3).
    pub stride_floats: usize,
    /// Index of x, y and z inside a record.
    pub xyz_offsets: [usize; 3],
}

impl LidarPointCloud {
    /// Number of points in the sweep.
    pub fn num_points(&self) -> usize {
        if self.stride_floats == 0 { 0 } else { self.data.len() / (4 * self.stride_floats) }
    }
}

/// NAVSIM's driving command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DrivingCommand {
    /// Turn left at the next junction.
    Left,
    /// Go straight.
    Straight,
    /// Turn right.
    Right,
    /// No command.
    Unknown,
}

/// The ego status the network reads (the status feature).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoStatus {
    /// Driving command.
    pub command: DrivingCommand,
    /// Velocity in the ego frame (vx, vy), m/s.
    pub velocity: [f32; 2],
    /// Acceleration in the ego frame (ax, ay), m/s².
    pub acceleration: [f32; 2],
}

/// The sensor inputs of one planning request.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorScene {
    /// Camera images, any order; the feature builder picks the ones it needs.
    pub cameras: Vec<CameraImage>,
    /// The LiDAR sweep, if any.
    pub lidar: Option<LidarPointCloud>,
    /// Ego status.
    pub status: EgoStatus,
}
