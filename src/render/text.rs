//! Text on a pixmap: glyphs of the bundled DejaVu Sans Mono (assets/fonts, its licence beside it) rasterised
//! with coverage anti-aliasing and blended over what is drawn.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};
use tiny_skia::{Pixmap, PremultipliedColorU8};

static FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSansMono.ttf");

/// The bundled font, parsed once. `None` only if the bundled file were corrupt (then text is left out).
fn font() -> Option<&'static FontRef<'static>> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).ok()).as_ref()
}

/// Draws `text` with its baseline at `(x, y)` in pixels, `size` pixels high, in `rgb`; returns the x where the
/// text ends.
pub fn draw(pixmap: &mut Pixmap, text: &str, x: f32, y: f32, size: f32, rgb: [u8; 3]) -> f32 {
    let Some(font) = font() else { return x };
    let scaled = font.as_scaled(PxScale::from(size));
    let (width, height) = (pixmap.width() as i32, pixmap.height() as i32);
    let stride = pixmap.width() as usize;
    let pixels = pixmap.pixels_mut();
    let mut caret = x;
    let mut previous = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            caret += scaled.kern(p, id);
        }
        let glyph = id.with_scale_and_position(scaled.scale(), point(caret, y));
        caret += scaled.h_advance(id);
        previous = Some(id);
        let Some(outline) = font.outline_glyph(glyph) else { continue };
        let bounds = outline.px_bounds();
        let (x0, y0) = (bounds.min.x as i32, bounds.min.y as i32);
        outline.draw(|gx, gy, coverage| {
            let (px, py) = (x0 + gx as i32, y0 + gy as i32);
            if px < 0 || py < 0 || px >= width || py >= height {
                return;
            }
            let dst = &mut pixels[py as usize * stride + px as usize];
            *dst = blend(*dst, rgb, coverage.clamp(0.0, 1.0));
        });
    }
    caret
}

/// The width `text` takes at `size` pixels.
pub fn width(text: &str, size: f32) -> f32 {
    let Some(font) = font() else { return 0.0 };
    let scaled = font.as_scaled(PxScale::from(size));
    let mut w = 0.0;
    let mut previous = None;
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            w += scaled.kern(p, id);
        }
        w += scaled.h_advance(id);
        previous = Some(id);
    }
    w
}

/// `rgb` at opacity `a` over the premultiplied pixel `dst`.
pub(super) fn blend(dst: PremultipliedColorU8, rgb: [u8; 3], a: f32) -> PremultipliedColorU8 {
    let mix = |d: u8, s: u8| (s as f32 * a + d as f32 * (1.0 - a)).round().clamp(0.0, 255.0) as u8;
    let alpha = mix(dst.alpha(), 255);
    let (r, g, b) = (mix(dst.red(), rgb[0]), mix(dst.green(), rgb[1]), mix(dst.blue(), rgb[2]));
    // premultiplied: no channel above alpha
    PremultipliedColorU8::from_rgba(r.min(alpha), g.min(alpha), b.min(alpha), alpha).unwrap_or(dst)
}
