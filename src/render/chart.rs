//! Line charts for people to look at: the training run's loss and validation curves, one panel per
//! quantity, epochs along x.

use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

use super::text;

/// One line of a panel.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Colour.
    pub rgb: [u8; 3],
    /// (x, y) points; non-finite values are skipped.
    pub points: Vec<(f64, f64)>,
}

/// One panel: a title and its lines, y range from the data (or fixed).
#[derive(Debug, Clone)]
pub struct Panel {
    /// Title drawn at its top left.
    pub title: String,
    /// The lines.
    pub series: Vec<Series>,
    /// Fixed y range, or `None` for the data's range.
    pub y_range: Option<(f64, f64)>,
}

const W: u32 = 900;
const PANEL_H: u32 = 300;
const MARGIN_L: f32 = 70.0;
const MARGIN_R: f32 = 20.0;
const MARGIN_T: f32 = 30.0;
const MARGIN_B: f32 = 36.0;

fn paint(rgb: [u8; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(rgb[0], rgb[1], rgb[2], 255));
    p.anti_alias = true;
    p
}

/// Formats a tick value with as many decimals as the axis' `range` needs (three significant digits of
/// the range).
fn tick_label(v: f64, range: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        return format!("{v:.2e}");
    }
    let decimals = (2 - range.abs().max(1e-12).log10().floor() as i32).clamp(0, 6) as usize;
    format!("{v:.decimals$}")
}

/// Draws the panels stacked and encodes the PNG.
pub fn png(panels: &[Panel]) -> Result<Vec<u8>, String> {
    let h = PANEL_H * panels.len().max(1) as u32;
    let mut pm = Pixmap::new(W, h).ok_or("chart size")?;
    pm.fill(Color::WHITE);
    for (i, panel) in panels.iter().enumerate() {
        draw_panel(&mut pm, panel, i as f32 * PANEL_H as f32);
    }
    pm.encode_png().map_err(|e| e.to_string())
}

fn draw_panel(pm: &mut Pixmap, panel: &Panel, top: f32) {
    let (x0, x1) = (MARGIN_L, W as f32 - MARGIN_R);
    let (y0, y1) = (top + MARGIN_T, top + PANEL_H as f32 - MARGIN_B);
    let pts = || panel.series.iter().flat_map(|s| s.points.iter()).filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut xmin, mut xmax) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (mut ymin, mut ymax) = panel
        .y_range
        .unwrap_or_else(|| pts().fold((f64::INFINITY, f64::NEG_INFINITY), |a, p| (a.0.min(p.1), a.1.max(p.1))));
    if !xmin.is_finite() {
        (xmin, xmax) = (0.0, 1.0);
    }
    if !ymin.is_finite() {
        (ymin, ymax) = (0.0, 1.0);
    }
    if xmax - xmin < 1e-12 {
        xmax = xmin + 1.0;
    }
    if ymax - ymin < 1e-12 {
        let pad = ymin.abs().max(1.0) * 0.05;
        (ymin, ymax) = (ymin - pad, ymax + pad);
    }
    let sx = |x: f64| x0 + ((x - xmin) / (xmax - xmin)) as f32 * (x1 - x0);
    let sy = |y: f64| y1 - ((y - ymin) / (ymax - ymin)) as f32 * (y1 - y0);
    let grid = paint([225, 225, 225]);
    let axis = paint([90, 90, 90]);
    let thin = Stroke { width: 1.0, ..Default::default() };
    for k in 0..=4 {
        let v = ymin + (ymax - ymin) * k as f64 / 4.0;
        let y = sy(v);
        let mut pb = PathBuilder::new();
        pb.move_to(x0, y);
        pb.line_to(x1, y);
        if let Some(p) = pb.finish() {
            pm.stroke_path(&p, &grid, &thin, Transform::identity(), None);
        }
        let label = tick_label(v, ymax - ymin);
        text::draw(pm, &label, x0 - 6.0 - text::width(&label, 12.0), y + 4.0, 12.0, [60, 60, 60]);
    }
    // Epochs are whole numbers: ticks at up to 6 of them.
    let span = (xmax - xmin).ceil().max(1.0) as i64;
    let every = ((span + 5) / 6).max(1);
    let mut xv = xmin.ceil() as i64;
    while xv as f64 <= xmax {
        let xl = xv.to_string();
        text::draw(pm, &xl, sx(xv as f64) - text::width(&xl, 12.0) / 2.0, y1 + 16.0, 12.0, [60, 60, 60]);
        xv += every;
    }
    if let Some(r) = Rect::from_ltrb(x0, y0, x1, y1) {
        pm.stroke_path(&PathBuilder::from_rect(r), &axis, &thin, Transform::identity(), None);
    }
    text::draw(pm, &panel.title, x0, top + 20.0, 15.0, [20, 20, 20]);
    text::draw(pm, "epoch", (x0 + x1) / 2.0 - 20.0, y1 + 31.0, 12.0, [60, 60, 60]);
    let mut legend_x = x1;
    for s in panel.series.iter().rev() {
        legend_x -= text::width(&s.label, 12.0) + 30.0;
        let mut pb = PathBuilder::new();
        pb.move_to(legend_x, top + 16.0);
        pb.line_to(legend_x + 20.0, top + 16.0);
        if let Some(p) = pb.finish() {
            pm.stroke_path(
                &p,
                &paint(s.rgb),
                &Stroke { width: 2.5, ..Default::default() },
                Transform::identity(),
                None,
            );
        }
        text::draw(pm, &s.label, legend_x + 24.0, top + 20.0, 12.0, [40, 40, 40]);
    }
    for s in &panel.series {
        let p = paint(s.rgb);
        let good: Vec<(f64, f64)> = s.points.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        let mut pb = PathBuilder::new();
        for (i, &(x, y)) in good.iter().enumerate() {
            let (px, py) = (sx(x), sy(y.clamp(ymin, ymax)));
            if i == 0 {
                pb.move_to(px, py);
            } else {
                pb.line_to(px, py);
            }
            pb.push_circle(px, py, 3.0);
            pb.move_to(px, py);
        }
        if let Some(path) = pb.finish() {
            pm.stroke_path(&path, &p, &Stroke { width: 2.0, ..Default::default() }, Transform::identity(), None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_lines_where_the_data_is() {
        let panel = Panel {
            title: "loss".into(),
            series: vec![Series {
                label: "train".into(),
                rgb: [200, 0, 0],
                points: vec![(0.0, 2.0), (1.0, 1.0), (2.0, f64::NAN)],
            }],
            y_range: None,
        };
        let bytes = png(&[panel.clone(), Panel { y_range: Some((0.0, 1.0)), ..panel }]).unwrap();
        let pm = Pixmap::decode_png(&bytes).unwrap();
        assert_eq!((pm.width(), pm.height()), (W, 2 * PANEL_H));
        // The first point (epoch 0, loss 2 = the top of the range) sits at the panel's top left corner.
        let red = |x: u32, y: u32| {
            let c = pm.pixel(x, y).unwrap();
            c.red() > 150 && c.green() < 100
        };
        assert!(red(MARGIN_L as u32, MARGIN_T as u32 + 1) || red(MARGIN_L as u32 + 1, MARGIN_T as u32));
        // Empty panels still draw.
        assert!(png(&[Panel { title: "empty".into(), series: vec![], y_range: None }]).is_ok());
    }
}
