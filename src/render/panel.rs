//! The side panel: title, sub-scores, legend and notes.

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, StrokeDash, Transform};

use super::{BEV_PX, Drawing, PANEL_PX, RenderError, bev::colour, text};

const INK: [u8; 3] = [28, 28, 34];
const MUTED: [u8; 3] = [96, 96, 104];
const MARGIN: f32 = 14.0;

/// The colour a sub-score is printed in: green at 1, amber in between, red at 0.
pub(super) fn score_colour(v: f64) -> [u8; 3] {
    if v >= 0.999_999 {
        [16, 140, 60]
    } else if v > 0.0 {
        [196, 120, 0]
    } else {
        [200, 30, 30]
    }
}

pub(super) fn draw(d: &Drawing) -> Result<Pixmap, RenderError> {
    let mut pm = Pixmap::new(PANEL_PX, BEV_PX).ok_or(RenderError::Allocation(PANEL_PX, BEV_PX))?;
    pm.fill(Color::WHITE);
    // the rule between view and panel
    let mut rule = Paint::default();
    rule.set_color_rgba8(200, 200, 206, 255);
    if let Some(r) = Rect::from_xywh(0.0, 0.0, 1.0, BEV_PX as f32) {
        pm.fill_rect(r, &rule, Transform::identity(), None);
    }
    let mut y = 30.0;
    let title = if d.title.is_empty() { "plan" } else { d.title.as_str() };
    text::draw(&mut pm, &ellipsis(title, 20), MARGIN, y, 18.0, INK);
    y += 30.0;

    if !d.scores.is_empty() {
        text::draw(&mut pm, "score", MARGIN, y, 13.0, MUTED);
        y += 22.0;
        let last = d.scores.len() - 1;
        for (i, (label, value)) in d.scores.iter().enumerate() {
            let size = if i == last { 17.0 } else { 15.0 };
            if i == last {
                y += 4.0;
            }
            text::draw(&mut pm, &ellipsis(label, 14), MARGIN, y, size, INK);
            let v = format!("{value:.4}");
            let w = text::width(&v, size);
            text::draw(&mut pm, &v, PANEL_PX as f32 - MARGIN - w, y, size, score_colour(*value));
            y += size + 7.0;
        }
        y += 12.0;
    }

    text::draw(&mut pm, "legend", MARGIN, y, 13.0, MUTED);
    y += 20.0;
    for (label, rgb, kind) in legend() {
        swatch(&mut pm, MARGIN, y - 10.0, rgb, kind);
        text::draw(&mut pm, label, MARGIN + 34.0, y, 13.0, INK);
        y += 19.0;
    }
    y += 10.0;

    if !d.notes.is_empty() {
        text::draw(&mut pm, "notes", MARGIN, y, 13.0, MUTED);
        y += 19.0;
        for n in &d.notes {
            if y > BEV_PX as f32 - 12.0 {
                break;
            }
            text::draw(&mut pm, &ellipsis(n, 30), MARGIN, y, 12.0, INK);
            y += 17.0;
        }
    }
    Ok(pm)
}

/// How a legend entry's swatch is drawn.
#[derive(Clone, Copy)]
enum Swatch {
    Area,
    Line,
    Dashed,
    Dots,
}

fn legend() -> [(&'static str, [u8; 3], Swatch); 15] {
    [
        ("drivable area", colour::DRIVABLE, Swatch::Area),
        ("intersection", colour::INTERSECTION, Swatch::Area),
        ("lane / connector", colour::LANE, Swatch::Line),
        ("crosswalk", colour::CROSSWALK, Swatch::Area),
        ("walkway", colour::WALKWAY, Swatch::Area),
        ("stop line", colour::STOP_LINE, Swatch::Area),
        ("route centerline", colour::ROUTE, Swatch::Line),
        ("LiDAR points", colour::LIDAR, Swatch::Dots),
        ("vehicle (+ future)", colour::VEHICLE, Swatch::Area),
        ("pedestrian", colour::PEDESTRIAN, Swatch::Area),
        ("bicycle", colour::BICYCLE, Swatch::Area),
        ("static object", colour::STATIC, Swatch::Area),
        ("ego", colour::EGO, Swatch::Area),
        ("plan", colour::PLAN, Swatch::Line),
        ("reference (scored)", colour::REFERENCE, Swatch::Dashed),
    ]
}

fn swatch(pm: &mut Pixmap, x: f32, y: f32, rgb: [u8; 3], kind: Swatch) {
    let mut p = Paint { anti_alias: true, ..Paint::default() };
    p.set_color_rgba8(rgb[0], rgb[1], rgb[2], 255);
    let id = Transform::identity();
    match kind {
        Swatch::Area => {
            if let Some(r) = Rect::from_xywh(x, y, 24.0, 12.0) {
                pm.fill_rect(r, &p, id, None);
            }
        }
        Swatch::Line | Swatch::Dashed => {
            let mut pb = PathBuilder::new();
            pb.move_to(x, y + 6.0);
            pb.line_to(x + 24.0, y + 6.0);
            let dash = if matches!(kind, Swatch::Dashed) { StrokeDash::new(vec![6.0, 4.0], 0.0) } else { None };
            if let Some(path) = pb.finish() {
                pm.stroke_path(&path, &p, &Stroke { width: 3.0, dash, ..Stroke::default() }, id, None);
            }
        }
        Swatch::Dots => {
            for k in 0..5 {
                if let Some(c) = PathBuilder::from_circle(x + 2.0 + k as f32 * 5.0, y + 6.0 + (k % 2) as f32 * 3.0, 1.2)
                {
                    pm.fill_path(&c, &p, FillRule::Winding, id, None);
                }
            }
        }
    }
}

/// `s` cut to `n` characters with an ellipsis.
fn ellipsis(s: &str, n: usize) -> String {
    if s.chars().count() <= n { s.to_string() } else { s.chars().take(n - 1).chain(['…']).collect() }
}
