//! The bird's-eye picture of a scene and its plan (`drama render`, `POST /v1/render`, `PlanOptions.render`).
//!
//! One image, to scale, in the ego frame (rear axle at the origin, x forward = up): the map polygons by layer,
//! the route centerline, every agent's box and heading with its future keyframes, the LiDAR points, the ego box,
//! the plan and, when the plan was scored, the reference it was scored against and the sub-scores as text; a
//! legend and a scale bar in the side panel; above it the stitched camera strip the network saw. Anti-aliased
//! with tiny-skia; text from the bundled font ([`text`]).
//!
//! Pure: a [`Drawing`] in, a pixmap or PNG bytes out. What to draw is the caller's choice (the service passes
//! what it planned and scored; the CLI what a request or case file holds).

mod bev;
pub mod chart;
mod panel;
pub mod text;

pub use bev::{ego_pixel, global_pixel};
use tiny_skia::{IntSize, Pixmap, PixmapPaint, Transform};

use crate::{
    features::CAMERA_SHAPE,
    scene::{
        context::{Pose, ScoringScene},
        sensors::LidarPointCloud,
    },
};

/// The bird's-eye view: a square of this many pixels.
pub const BEV_PX: u32 = 768;
/// Its scale, pixels per metre (768 px = 76.8 m).
pub const PX_PER_M: f32 = 10.0;
/// Where the ego's rear axle sits in the view, pixels from the top (so the view shows 60 m ahead, 16.8 m behind).
pub const EGO_ROW_PX: f32 = 600.0;
/// The side panel's width (scores, legend, notes).
pub const PANEL_PX: u32 = 256;
/// The whole image's width: the view plus the panel, equal to the camera strip's width.
pub const WIDTH_PX: u32 = BEV_PX + PANEL_PX;

/// Everything one picture shows; every part is optional.
#[derive(Debug, Clone, Default)]
pub struct Drawing<'a> {
    /// The heading line of the panel (e.g. the planner's name).
    pub title: String,
    /// The scoring part of the scene (map, route, agents, ego pose), global frame.
    pub scene: Option<&'a ScoringScene>,
    /// The LiDAR sweep, ego frame.
    pub lidar: Option<&'a LidarPointCloud>,
    /// The camera feature the network saw: [3, 256, 1024] CHW RGB, values in [0, 1].
    pub camera: Option<&'a [f32]>,
    /// The plan: poses (x, y, heading) in the ego frame, without the origin.
    pub plan: Option<&'a [Pose]>,
    /// The reference the plan was scored against (PDM-Closed's or the request's), global frame.
    pub reference: Option<&'a [Pose]>,
    /// Sub-scores as (label, value), in the order to print them; the last one is printed as the total.
    pub scores: Vec<(String, f64)>,
    /// Further lines for the panel (warnings, counts).
    pub notes: Vec<String>,
}

/// Why a picture could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The camera feature is not [3, 256, 1024].
    #[error("the camera feature has {0} values, not 3 x 256 x 1024")]
    CameraShape(usize),
    /// A pixmap could not be allocated.
    #[error("could not allocate a {0} x {1} pixmap")]
    Allocation(u32, u32),
    /// The PNG encoder failed.
    #[error("PNG encoding failed: {0}")]
    Encode(String),
    /// The deadline of the caller's [`crate::pdm::closed::budget::within`] passed while drawing.
    #[error("the deadline passed while drawing")]
    DeadlinePassed,
}

/// Draws `d`: the camera strip (when given) above the bird's-eye view and its side panel.
pub fn render(d: &Drawing) -> Result<Pixmap, RenderError> {
    let [_, cam_h, cam_w] = CAMERA_SHAPE;
    let strip = match d.camera {
        Some(c) if c.len() != CAMERA_SHAPE.iter().product::<usize>() => return Err(RenderError::CameraShape(c.len())),
        Some(c) => Some(camera_strip(c, cam_w as u32, cam_h as u32)?),
        None => None,
    };
    let top = strip.as_ref().map_or(0, |s| s.height());
    let height = top + BEV_PX;
    let mut canvas = Pixmap::new(WIDTH_PX, height).ok_or(RenderError::Allocation(WIDTH_PX, height))?;
    canvas.fill(tiny_skia::Color::WHITE);
    let paint = PixmapPaint::default();
    if let Some(s) = &strip {
        canvas.draw_pixmap(0, 0, s.as_ref(), &paint, Transform::identity(), None);
    }
    let view = bev::draw(d)?;
    canvas.draw_pixmap(0, top as i32, view.as_ref(), &paint, Transform::identity(), None);
    let side = panel::draw(d)?;
    canvas.draw_pixmap(BEV_PX as i32, top as i32, side.as_ref(), &paint, Transform::identity(), None);
    Ok(canvas)
}

/// [`render`], encoded as PNG.
pub fn png(d: &Drawing) -> Result<Vec<u8>, RenderError> {
    render(d)?.encode_png().map_err(|e| RenderError::Encode(e.to_string()))
}

/// The camera feature as an opaque RGB strip, labelled with the cameras it stitches.
fn camera_strip(chw: &[f32], w: u32, h: u32) -> Result<Pixmap, RenderError> {
    let plane = (w * h) as usize;
    let to_u8 = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    let mut rgba = Vec::with_capacity(plane * 4);
    for i in 0..plane {
        rgba.extend_from_slice(&[to_u8(chw[i]), to_u8(chw[plane + i]), to_u8(chw[2 * plane + i]), 255]);
    }
    let size = IntSize::from_wh(w, h).ok_or(RenderError::Allocation(w, h))?;
    let mut strip = Pixmap::from_vec(rgba, size).ok_or(RenderError::Allocation(w, h))?;
    for (k, name) in ["cam_l0", "cam_f0", "cam_r0"].iter().enumerate() {
        let x = 8.0 + k as f32 * w as f32 / 3.0;
        // a dark outline under white text, readable on any image
        for (dx, dy) in [(-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0)] {
            text::draw(&mut strip, name, x + dx, 20.0 + dy, 15.0, [0, 0, 0]);
        }
        text::draw(&mut strip, name, x, 20.0, 15.0, [255, 255, 255]);
    }
    Ok(strip)
}

#[cfg(test)]
mod tests;
