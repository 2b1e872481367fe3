//! The camera feature, as NAVSIM's `transfuser_features.py: _get_camera_feature`:
//!
//! ```python
//! l0 = cameras.cam_l0.image[28:-28, 416:-416]
//! f0 = cameras.cam_f0.image[28:-28]
//! r0 = cameras.cam_r0.image[28:-28, 416:-416]
//! stitched_image = np.concatenate([l0, f0, r0], axis=1)      # 4096 x 1024
//! resized_image = cv2.resize(stitched_image, (1024, 256))    # INTER_LINEAR on uint8
//! tensor_image = transforms.ToTensor()(resized_image)        # CHW, / 255
//! ```
//!
//! Decoding: JPEG with libjpeg-turbo's decoder (the `mozjpeg` crate builds MozJPEG, whose decompressor is
//! libjpeg-turbo's, statically, with its NASM SIMD when `nasm` is installed): that is the library PIL uses, with
//! PIL's settings (ISLOW IDCT, fancy upsampling), so the pixels are NAVSIM's bit for bit; pure-Rust decoders
//! (zune-jpeg, jpeg-decoder) use other IDCT, upsampling and colour-conversion rounding: zune-jpeg 0.5 was off
//! by up to 6 on a quarter of the pixels of a 4:2:0 1080p JPEG, where this decoder matched PIL exactly.
//! PNG with `png`, raw RGB8 as is. Stitching and resizing are fused into one pass that reads the three decoded
//! images in place (the 4096×1024 stitched image is never built): each output column knows which
//! camera and column its two horizontal taps come from.
//!
//! The resize reproduces OpenCV's `cv::resize` INTER_LINEAR for `CV_8U` bit for bit (`resize.cpp`,
//! `resizeGeneric_` with `HResizeLinear` / `VResizeLinear<uchar, int, short, FixedPtCast<…, 22>>`): source
//! coordinate `(d + 0.5)·scale − 0.5` in float, weights rounded to 11-bit fixed point (`INTER_RESIZE_COEF_BITS`),
//! columns clamped with the weight moved onto the edge pixel, rows clamped with the weights kept, horizontal
//! sums in i32, and the vertical combine `((b0·(S0 >> 4)) >> 16) + ((b1·(S1 >> 4)) >> 16) + 2) >> 2` of its SIMD
//! and scalar paths. It is hand-written on purpose: bit-exactness with OpenCV is the requirement, and a
//! general-purpose resizer (`fast_image_resize` and the like) uses its own fixed-point scheme for u8, which
//! nothing promises matches OpenCV's (not tried here); this one is checked against `cv2.resize` in the tests and is
//! ~3 M integer multiply-adds per scene.

use std::borrow::Cow;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::kernels::math::{YccRows, ycc_quarter};
use crate::scene::sensors::{CameraId, CameraImage, ImageEncoding};
use crate::scene::{FieldViolation, Violations};

use super::{CAMERA_HEIGHT, CAMERA_WIDTH, FeatureConfig};

/// The cameras NAVSIM's TransFuser stitches, left to right.
pub const STITCHED_CAMERAS: [CameraId; 3] = [CameraId::L0, CameraId::F0, CameraId::R0];
/// NAVSIM's camera size, for which the crops below are stated.
pub const NAVSIM_IMAGE_SIZE: (usize, usize) = (1920, 1080);
/// Rows cut at the top and at the bottom of a 1080-row image (`[28:-28]`).
pub const NAVSIM_CROP_ROWS: usize = 28;
/// Columns cut on each side of `cam_l0` and `cam_r0` in a 1920-column image (`[:, 416:-416]`).
pub const NAVSIM_CROP_SIDE: usize = 416;

/// A decoded image: interleaved RGB8, row-major, `width * height * 3` bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// The pixels (borrowed from the request for raw RGB8, owned after decoding).
    pub data: Cow<'a, [u8]>,
}

/// Rows cut at the top and bottom and columns cut on each side of `cam_l0`/`cam_r0` for a `width`×`height`
/// camera: NAVSIM's 28/1080 and 416/1920, scaled and rounded half up (exactly 28 and 416 at 1920×1080).
pub fn crop_geometry(width: usize, height: usize) -> (usize, usize) {
    let (w0, h0) = NAVSIM_IMAGE_SIZE;
    ((height * NAVSIM_CROP_ROWS + h0 / 2) / h0, (width * NAVSIM_CROP_SIDE + w0 / 2) / w0)
}

/// Decodes one camera image to RGB8. Violations are relative to the camera message (`data`, `width`,
/// `height`) and their descriptions name the camera. The pixel count is checked against `max_pixels` from the
/// header, before any pixel buffer is allocated.
pub fn decode_image(img: &CameraImage, max_pixels: usize) -> Result<RgbImage<'_>, Vec<FieldViolation>> {
    let name = img.camera.name();
    let too_big = |w: usize, h: usize| {
        let n = w.saturating_mul(h);
        (n > max_pixels).then(|| {
            FieldViolation::new("data", format!("{name}: {w}×{h} = {n} pixels is more than the limit of {max_pixels}"))
        })
    };
    let decoded = match img.encoding {
        ImageEncoding::RawRgb8 => {
            let (w, h) = (img.width as usize, img.height as usize);
            let mut v = Vec::new();
            if w == 0 {
                v.push(FieldViolation::new("width", format!("{name}: raw RGB8 needs its width")));
            }
            if h == 0 {
                v.push(FieldViolation::new("height", format!("{name}: raw RGB8 needs its height")));
            }
            if !v.is_empty() {
                return Err(v);
            }
            if let Some(e) = too_big(w, h) {
                return Err(vec![e]);
            }
            let want = w.checked_mul(h).and_then(|n| n.checked_mul(3)).unwrap_or(usize::MAX);
            if img.data.len() != want {
                return Err(vec![FieldViolation::new(
                    "data",
                    format!("{name}: raw RGB8 {w}×{h} needs {want} bytes, got {}", img.data.len()),
                )]);
            }
            return Ok(RgbImage { width: w, height: h, data: Cow::Borrowed(&img.data[..]) });
        }
        // A decoder bug on hostile bytes must not take the process down: treat a panic as a corrupt image.
        ImageEncoding::Jpeg => catch_unwind(AssertUnwindSafe(|| decode_jpeg(&img.data, max_pixels)))
            .unwrap_or_else(|payload| Err(DecodeError::Corrupt(panic_message(payload)))),
        ImageEncoding::Png => catch_unwind(AssertUnwindSafe(|| decode_png(&img.data, max_pixels)))
            .unwrap_or_else(|payload| Err(DecodeError::Corrupt(panic_message(payload)))),
    };
    let kind = if img.encoding == ImageEncoding::Jpeg { "JPEG" } else { "PNG" };
    let image = match decoded {
        Ok(image) => image,
        Err(DecodeError::TooBig(w, h)) => {
            return Err(vec![too_big(w, h).expect("TooBig is only returned over the limit")]);
        }
        Err(DecodeError::Corrupt(why)) => {
            return Err(vec![FieldViolation::new("data", format!("{name}: invalid or truncated {kind}: {why}"))]);
        }
    };
    let v = stated_size_violations(img, image.width, image.height, kind);
    if v.is_empty() { Ok(image) } else { Err(v) }
}

/// A width or height the request states (non-zero) that the decoded image does not have.
fn stated_size_violations(img: &CameraImage, width: usize, height: usize, kind: &str) -> Vec<FieldViolation> {
    let name = img.camera.name();
    let mut v = Vec::new();
    for (field, stated, actual) in [("width", img.width, width), ("height", img.height, height)] {
        if stated != 0 && stated as usize != actual {
            v.push(FieldViolation::new(
                field,
                format!("{name}: stated {field} {stated}, but the {kind} image is {actual}"),
            ));
        }
    }
    v
}

/// A camera image decoded for the feature: RGB8, or, for the common case, libjpeg's planes before upsampling.
#[derive(Debug)]
pub(crate) enum Decoded<'a> {
    /// Interleaved RGB8: PNG, raw RGB8, and JPEGs of another size, sampling or colour space.
    Rgb(RgbImage<'a>),
    /// A 1920×1080 YCbCr 4:2:0 JPEG (the cameras' own format) as its IDCT output, not upsampled nor converted.
    Ycc(YccPlanes),
}

impl Decoded<'_> {
    /// Width and height in pixels.
    pub(crate) fn size(&self) -> (usize, usize) {
        match self {
            Decoded::Rgb(img) => (img.width, img.height),
            Decoded::Ycc(p) => (p.width, p.height),
        }
    }
}

/// libjpeg's raw output (`raw_data_out`) of a 3-component YCbCr JPEG with 2×2 luma and 1×1 chroma sampling,
/// cut to the image's rows: the samples its upsampler and colour converter read for every pixel away from the
/// image's border (at the border they repeat the edge row or column, which the feature never reaches), so the
/// pixels the feature uses can be finished here ([`ycc_quarter`]) without upsampling and converting the 5/6 of
/// the image it never reads.
pub(crate) struct YccPlanes {
    width: usize,
    height: usize,
    /// Luma, `y_stride` bytes per row (padded to whole blocks), rows padded to whole MCUs.
    y: Vec<u8>,
    y_stride: usize,
    /// Chroma at half resolution in both directions, `c_stride` bytes per row.
    cb: Vec<u8>,
    cr: Vec<u8>,
    c_stride: usize,
}

impl std::fmt::Debug for YccPlanes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "YccPlanes {{ {}×{}, strides {}/{} }}", self.width, self.height, self.y_stride, self.c_stride)
    }
}

/// Decodes a camera for the feature: a NAVSIM-size 4:2:0 JPEG into planes ([`Decoded::Ycc`]), anything else
/// with [`decode_image`]. A JPEG the planes path does not take (another geometry or colour space) or cannot
/// decode goes through [`decode_image`], which then reports any error in its own words: a corrupt full-size
/// JPEG is decoded twice, the price of one set of error messages for both paths.
pub(crate) fn decode_for_feature(img: &CameraImage, max_pixels: usize) -> Result<Decoded<'_>, Vec<FieldViolation>> {
    if img.encoding == ImageEncoding::Jpeg
        && let Ok(Ok(Some(planes))) = catch_unwind(AssertUnwindSafe(|| decode_jpeg_planes(&img.data, max_pixels)))
    {
        let v = stated_size_violations(img, planes.width, planes.height, "JPEG");
        return if v.is_empty() { Ok(Decoded::Ycc(planes)) } else { Err(v) };
    }
    decode_image(img, max_pixels).map(Decoded::Rgb)
}

/// The planes of a 1920×1080 YCbCr JPEG with 2×2/1×1/1×1 sampling; `None` for any other JPEG.
fn decode_jpeg_planes(data: &[u8], max_pixels: usize) -> Result<Option<YccPlanes>, DecodeError> {
    use mozjpeg::CompInfoExt;
    if !ends_with_eoi(data) {
        return Err(DecodeError::Corrupt("truncated".into()));
    }
    let dec = mozjpeg::Decompress::new_mem(data).map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let (w, h) = dec.size();
    let comps = dec.components();
    let sampled_420 = comps.len() == 3
        && comps[0].sampling() == (2, 2)
        && comps[1].sampling() == (1, 1)
        && comps[2].sampling() == (1, 1);
    if (w, h) != NAVSIM_IMAGE_SIZE
        || w * h > max_pixels
        || dec.color_space() != mozjpeg::ColorSpace::JCS_YCbCr
        || !sampled_420
    {
        return Ok(None);
    }
    // The decoder's defaults are the RGB path's (ISLOW IDCT, block smoothing for progressive scans), and raw
    // output stops right before the upsampler, which is fancy (triangular) in the RGB path.
    let mut started = dec.raw().map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let strides: Vec<usize> = started.components().iter().map(|c| c.row_stride()).collect();
    // `read_raw_data` appends whole iMCU rows (16 luma, 8 chroma rows) and marks them all as filled, but libjpeg
    // writes only the block rows the image has: luma rows 1080..1088 stay unwritten. So each buffer is sized for
    // all 68 iMCU rows up front (no reallocation while it is read) and its last iMCU row starts zeroed, which
    // makes every byte it exposes initialised.
    let imcu_rows = h.div_ceil(16);
    let mut planes: Vec<Vec<u8>> = strides
        .iter()
        .zip([16, 8, 8])
        .map(|(&stride, rows_per)| {
            let rows = rows_per * imcu_rows;
            let mut v = Vec::with_capacity(stride * rows);
            v.spare_capacity_mut()[stride * (rows - rows_per)..stride * rows].fill(std::mem::MaybeUninit::new(0));
            v
        })
        .collect();
    {
        let [y, cb, cr] = &mut planes[..] else { return Ok(None) };
        started.read_raw_data(&mut [y, cb, cr]);
    }
    started.finish().map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let [mut y, mut cb, mut cr]: [Vec<u8>; 3] = planes.try_into().map_err(|_| DecodeError::Corrupt("planes".into()))?;
    let (y_stride, c_stride) = (strides[0], strides[1]);
    if strides[2] != c_stride
        || y_stride < w
        || c_stride < w / 2
        || y.len() != y_stride * 16 * imcu_rows
        || cb.len() != c_stride * 8 * imcu_rows
        || cr.len() != c_stride * 8 * imcu_rows
    {
        return Ok(None);
    }
    // Only the image's own rows: below them lie the zeroed rows and the IDCT of padding blocks.
    y.truncate(y_stride * h);
    cb.truncate(c_stride * (h / 2));
    cr.truncate(c_stride * (h / 2));
    Ok(Some(YccPlanes { width: w, height: h, y, y_stride, cb, cr, c_stride }))
}

/// The text of a decoder's unwind payload (libjpeg's formatted message, or a panic's).
fn panic_message(payload: Box<dyn std::any::Any + Send>) -> String {
    let text = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("the decoder failed on this data");
    text.strip_prefix("libjpeg fatal error: ").unwrap_or(text).to_string()
}

/// Why an encoded image could not be decoded.
enum DecodeError {
    /// The header states more pixels than allowed (width, height).
    TooBig(usize, usize),
    /// Corrupt, truncated or unsupported data.
    Corrupt(String),
}

fn decode_jpeg(data: &[u8], max_pixels: usize) -> Result<RgbImage<'static>, DecodeError> {
    // libjpeg does not fail on a truncated stream (it warns, inserts an EOI and fills grey); PIL, which NAVSIM
    // loads its images with, reports it as truncated, and so do we, before decoding anything.
    if !ends_with_eoi(data) {
        return Err(DecodeError::Corrupt("truncated: no end-of-image marker after the last scan".into()));
    }
    // libjpeg reports fatal errors by unwinding out of its `error_exit` (the mozjpeg crate's error manager);
    // the caller's catch_unwind turns that into a violation. Its warnings are ignored, as PIL ignores them.
    let dec = mozjpeg::Decompress::new_mem(data).map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    let (w, h) = dec.size();
    if w.saturating_mul(h) > max_pixels {
        return Err(DecodeError::TooBig(w, h));
    }
    if w == 0 || h == 0 {
        return Err(DecodeError::Corrupt(format!("empty image {w}×{h}")));
    }
    // libjpeg's defaults are PIL's: JDCT_ISLOW and fancy (triangular) chroma upsampling.
    let mut started = dec.rgb().map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    if (started.width(), started.height()) != (w, h) {
        return Err(DecodeError::Corrupt("output size differs from the header".into()));
    }
    // Into a fresh, not zero-filled buffer (zeroing 6 MB per camera showed in the profile).
    let out: Vec<u8> = started.read_scanlines().map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    if out.len() != w * h * 3 {
        return Err(DecodeError::Corrupt(format!("decoded {} bytes for {w}×{h} RGB", out.len())));
    }
    started.finish().map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    Ok(RgbImage { width: w, height: h, data: Cow::Owned(out) })
}

/// Whether an EOI marker (FF D9) comes after the last SOS (FF DA). Searched backwards, so a complete file
/// answers at its last two bytes; a marker inside an earlier segment (an EXIF thumbnail's EOI) does not count,
/// and entropy-coded data cannot contain either (0xFF is stuffed there).
fn ends_with_eoi(data: &[u8]) -> bool {
    for i in (1..data.len()).rev() {
        if data[i - 1] == 0xFF {
            match data[i] {
                0xD9 => return true,
                0xDA => return false,
                _ => {}
            }
        }
    }
    false
}

fn decode_png(data: &[u8], max_pixels: usize) -> Result<RgbImage<'static>, DecodeError> {
    use png::{BitDepth, ColorType, Transformations};
    let corrupt = |e: png::DecodingError| DecodeError::Corrupt(e.to_string());
    let mut dec = png::Decoder::new(std::io::Cursor::new(data));
    // Palette and low bit depths to 8-bit, tRNS to alpha, 16-bit to its high byte.
    dec.set_transformations(Transformations::EXPAND | Transformations::STRIP_16);
    dec.set_ignore_text_chunk(true);
    // The pixel check below runs first; this also bounds what the decoder itself may allocate.
    dec.set_limits(png::Limits { bytes: max_pixels.saturating_mul(4).saturating_add(1 << 20) });
    let mut reader = dec.read_info().map_err(corrupt)?;
    let (w, h) = (reader.info().width as usize, reader.info().height as usize);
    if w.saturating_mul(h) > max_pixels {
        return Err(DecodeError::TooBig(w, h));
    }
    if w == 0 || h == 0 {
        return Err(DecodeError::Corrupt(format!("empty image {w}×{h}")));
    }
    let (color, depth) = reader.output_color_type();
    if depth != BitDepth::Eight {
        return Err(DecodeError::Corrupt(format!("unsupported bit depth {depth:?}")));
    }
    let n = reader.output_buffer_size().ok_or_else(|| DecodeError::Corrupt("image size overflows".into()))?;
    let mut buf = vec![0u8; n];
    let info = reader.next_frame(&mut buf).map_err(corrupt)?;
    if (info.width as usize, info.height as usize) != (w, h) {
        return Err(DecodeError::Corrupt("the first frame is not the whole image (APNG)".into()));
    }
    let line = info.line_size;
    // PIL's convert("RGB"): grey replicated, alpha dropped (not composited).
    let channels = match color {
        ColorType::Rgb => 3,
        ColorType::Rgba => 4,
        ColorType::Grayscale => 1,
        ColorType::GrayscaleAlpha => 2,
        ColorType::Indexed => return Err(DecodeError::Corrupt("palette not expanded".into())),
    };
    if color == ColorType::Rgb && line == w * 3 {
        buf.truncate(w * h * 3);
        return Ok(RgbImage { width: w, height: h, data: Cow::Owned(buf) });
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for row in buf.chunks_exact(line).take(h) {
        for px in row[..w * channels].chunks_exact(channels) {
            if channels >= 3 {
                out.extend_from_slice(&px[..3]);
            } else {
                out.extend_from_slice(&[px[0]; 3]);
            }
        }
    }
    Ok(RgbImage { width: w, height: h, data: Cow::Owned(out) })
}

/// The camera feature and how long its parts took.
#[derive(Debug)]
pub struct CameraFeature {
    /// [3, 256, 1024] CHW RGB, k/255.
    pub data: Vec<f32>,
    /// Decoding time (wall).
    pub decode: Duration,
    /// Stitch + resize time.
    pub stitch_resize: Duration,
}

/// Picks `cam_l0`, `cam_f0`, `cam_r0` out of `cameras` (other cameras are ignored, not decoded), decodes them
/// (in parallel on `pool` if given), checks that they share one resolution and builds the feature. Violations:
/// `cameras[i].camera` for a camera sent twice, `cameras` for a required camera missing (unless
/// `cfg.allow_missing_cameras`, which zero-fills it and adds a line to `degraded`), `cameras[i].data` /
/// `.width` / `.height` for undecodable or inconsistent images.
pub fn camera_feature(
    cameras: &[CameraImage],
    cfg: &FeatureConfig,
    pool: Option<&rayon::ThreadPool>,
    violations: &mut Violations,
    degraded: &mut Vec<String>,
) -> Option<CameraFeature> {
    let before = violations.0.len();
    // Index of each camera's first occurrence; every later one is a duplicate.
    let mut first: Vec<(CameraId, usize)> = Vec::new();
    for (i, img) in cameras.iter().enumerate() {
        match first.iter().find(|(id, _)| *id == img.camera) {
            Some(&(_, j)) => violations.push(
                format!("cameras[{i}].camera"),
                format!("{} is sent twice (also cameras[{j}])", img.camera.name()),
            ),
            None => first.push((img.camera, i)),
        }
    }
    let slots: [Option<usize>; 3] = STITCHED_CAMERAS.map(|id| first.iter().find(|(c, _)| *c == id).map(|&(_, i)| i));
    for (id, slot) in STITCHED_CAMERAS.iter().zip(&slots) {
        if slot.is_none() {
            if cfg.allow_missing_cameras {
                degraded.push(format!("{} missing: zero-filled", id.name()));
            } else {
                violations.push(
                    "cameras",
                    format!(
                        "{} is missing: NAVSIM's TransFuser stitches cam_l0, cam_f0 and cam_r0 (zero-filling needs the \
                         allow-missing-cameras option)",
                        id.name()
                    ),
                );
            }
        }
    }

    let t = Instant::now();
    let decode_one = |slot: &Option<usize>| slot.map(|i| decode_for_feature(&cameras[i], cfg.max_image_pixels));
    let decoded: Vec<Option<Result<Decoded<'_>, Vec<FieldViolation>>>> = match pool {
        Some(pool) => pool.install(|| slots.par_iter().map(decode_one).collect()),
        None => slots.iter().map(decode_one).collect(),
    };
    let decode = t.elapsed();

    let mut images: [Option<Decoded<'_>>; 3] = [None, None, None];
    for (k, d) in decoded.into_iter().enumerate() {
        match d {
            Some(Ok(img)) => images[k] = Some(img),
            Some(Err(v)) => violations.extend_prefixed(&format!("cameras[{}]", slots[k].unwrap_or(0)), v),
            None => {}
        }
    }
    // One resolution for the three, compared with cam_f0 (else the first one present).
    let reference = [1, 0, 2].into_iter().find(|&k| images[k].is_some());
    let (width, height) = match reference {
        Some(k) => {
            let r = images[k].as_ref().map(Decoded::size).unwrap_or(NAVSIM_IMAGE_SIZE);
            for j in 0..3 {
                let (Some(img), Some(i)) = (&images[j], slots[j]) else { continue };
                let (w, h) = img.size();
                let field = if w != r.0 {
                    "width"
                } else if h != r.1 {
                    "height"
                } else {
                    continue;
                };
                violations.push(
                    format!("cameras[{i}].{field}"),
                    format!(
                        "{} is {}×{} but {} is {}×{}: the stitched cameras must share one resolution",
                        STITCHED_CAMERAS[j].name(),
                        w,
                        h,
                        STITCHED_CAMERAS[k].name(),
                        r.0,
                        r.1
                    ),
                );
            }
            r
        }
        None => NAVSIM_IMAGE_SIZE,
    };
    if violations.0.len() > before {
        return None;
    }
    let t = Instant::now();
    let data = stitch_resize([images[0].as_ref(), images[1].as_ref(), images[2].as_ref()], width, height);
    Some(CameraFeature { data, decode, stitch_resize: t.elapsed() })
}

/// OpenCV's INTER_LINEAR fixed-point scale (`INTER_RESIZE_COEF_SCALE` = 2^11).
const COEF_SCALE: f32 = 2048.0;

/// One output coordinate's taps: source index of the first tap (the second is the next one, clamped) and the
/// two 11-bit weights, computed as `cv::resize` does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Tap {
    src: i64,
    w0: i32,
    w1: i32,
}

/// `resize.cpp`: `fx = (float)((dx + 0.5) * scale - 0.5); sx = cvFloor(fx); fx -= sx;`, weights
/// `saturate_cast<short>((1 - fx) * 2048)` and `(fx * 2048)` (round half to even). `clamp_x` applies the column
/// rule (outside taps collapse onto the edge pixel with weights 2048/0); rows keep the weights and only the row
/// indices are clamped later.
fn taps(src: usize, dst: usize, clamp_x: bool) -> Vec<Tap> {
    let scale = 1.0 / (dst as f64 / src as f64);
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            let mut f = f - s as f32;
            if clamp_x {
                if s < 0 {
                    s = 0;
                    f = 0.0;
                }
                if s >= src as i64 - 1 {
                    s = src as i64 - 1;
                    f = 0.0;
                }
            }
            Tap {
                src: s,
                w0: ((1.0 - f) * COEF_SCALE).round_ties_even() as i32,
                w1: (f * COEF_SCALE).round_ties_even() as i32,
            }
        })
        .collect()
}

/// Crops, stitches and resizes three `width`×`height` RGB8 images (`None` = zero-filled) into the
/// [3, 256, 1024] feature, k/255. Each image must be `width`×`height` with `width * height * 3` bytes, as
/// [`camera_feature`] ensures.
pub(crate) fn stitch_resize(images: [Option<&Decoded<'_>>; 3], width: usize, height: usize) -> Vec<f32> {
    let (top, side) = crop_geometry(width, height);
    // Segments of the stitched image, left to right: (first source column, width) in cameras l0, f0, r0.
    let segs = [(side, width - 2 * side), (0, width), (side, width - 2 * side)];
    let stitched_h = height - 2 * top;
    if stitched_h == 4 * CAMERA_HEIGHT
        && segs.iter().map(|s| s.1).sum::<usize>() == 4 * CAMERA_WIDTH
        && segs.iter().all(|s| s.1 % 4 == 0)
        && top % 2 == 0
    {
        quarter(images, width, top, segs)
    } else {
        // Planes are only made at 1920×1080, which is the quarter geometry above, so every image here is RGB.
        debug_assert!(images.iter().flatten().all(|d| matches!(d, Decoded::Rgb(_))));
        let rgb = images.map(|d| match d {
            Some(Decoded::Rgb(img)) => Some(img),
            _ => None,
        });
        stitch_resize_general(rgb, width, height)
    }
}

/// `v / 255` in f32 for every u8 `v`, as ToTensor computes it.
fn unit_table() -> [f32; 256] {
    std::array::from_fn(|v| v as f32 / 255.0)
}

/// The exact 4:1 case, NAVSIM's own (1920×1080 cameras, 4096×1024 stitched, 1024×256 out). There every source
/// coordinate `(d + 0.5)·4 − 0.5` is `4d + 1.5`, so both taps weigh 1024/2048 in each direction, no tap is
/// clamped and no tap pair straddles two cameras (each segment is a multiple of 4 wide); the horizontal sum is
/// `1024·(p0 + p1)` and the vertical combine above reduces, with no rounding lost, to
/// `(p00 + p01 + p10 + p11 + 2) >> 2` over stitched rows `4r+1, 4r+2` and columns `4c+1, 4c+2`: a rounded 2×2
/// mean, which the compiler vectorises. Equal to [`stitch_resize_general`] (tested on random images).
fn quarter(images: [Option<&Decoded<'_>>; 3], width: usize, top: usize, segs: [(usize, usize); 3]) -> Vec<f32> {
    let unit = unit_table();
    let plane = CAMERA_HEIGHT * CAMERA_WIDTH;
    let mut out = vec![0.0f32; 3 * plane];
    let zeros = vec![0u8; width * 3];
    let (r_plane, gb) = out.split_at_mut(plane);
    let (g_plane, b_plane) = gb.split_at_mut(plane);
    let rows = r_plane
        .chunks_exact_mut(CAMERA_WIDTH)
        .zip(g_plane.chunks_exact_mut(CAMERA_WIDTH))
        .zip(b_plane.chunks_exact_mut(CAMERA_WIDTH));
    for (dy, ((r_row, g_row), b_row)) in rows.enumerate() {
        let y = top + 4 * dy + 1;
        let mut dx = 0;
        for (k, &(x0, w)) in segs.iter().enumerate() {
            let n = w / 4;
            let outs = (&mut r_row[dx..dx + n], &mut g_row[dx..dx + n], &mut b_row[dx..dx + n]);
            match images[k] {
                Some(Decoded::Ycc(p)) => quarter_ycc(p, y, x0, outs),
                Some(Decoded::Rgb(img)) => {
                    let row = |y: usize| &img.data[y * width * 3..(y + 1) * width * 3];
                    quarter_rgb(row(y), row(y + 1), x0, outs, &unit)
                }
                None => quarter_rgb(&zeros, &zeros, x0, outs, &unit),
            }
            dx += n;
        }
    }
    out
}

/// One camera segment's output columns from two RGB8 rows: 12 bytes (4 pixels) of each row per column, from
/// column `x0 + 4j`, of which pixels 1 and 2 are averaged.
fn quarter_rgb(row0: &[u8], row1: &[u8], x0: usize, outs: (&mut [f32], &mut [f32], &mut [f32]), unit: &[f32; 256]) {
    let (r, g, b) = outs;
    let span = x0 * 3..(x0 + 4 * r.len()) * 3;
    let cells = row0[span.clone()].chunks_exact(12).zip(row1[span].chunks_exact(12));
    for (((r, g), b), (a, c)) in r.iter_mut().zip(g.iter_mut()).zip(b.iter_mut()).zip(cells) {
        let mean = |ch: usize| {
            let sum = a[3 + ch] as u16 + a[6 + ch] as u16 + c[3 + ch] as u16 + c[6 + ch] as u16;
            unit[((sum + 2) >> 2) as usize]
        };
        *r = mean(0);
        *g = mean(1);
        *b = mean(2);
    }
}

/// One camera segment's output columns straight from the JPEG's planes: the four pixels of each 2×2 mean
/// (rows `y`, `y + 1`, columns `x0 + 4j + 1`, `+ 2`) finished as libjpeg would have finished them, then
/// averaged as [`quarter_rgb`] averages. `y` is odd (the crop's top is even), so the two rows' nearest chroma
/// rows are `y / 2` and `y / 2 + 1`, each the other's vertical neighbour; the first column is odd and the
/// second even. That is h2v2_fancy_upsample's interior arithmetic (jdsample.c: column sums
/// `3·nearest + other` down, then `(3·this + next + 7) >> 4` for an odd output column and
/// `(3·this + last + 8) >> 4` for an even one); its edge cases (the outer outputs of the first and last
/// chroma columns, the image's first and last rows) are never among these pixels at 1920×1080.
fn quarter_ycc(p: &YccPlanes, y: usize, x0: usize, outs: (&mut [f32], &mut [f32], &mut [f32])) {
    let (r, g, b) = outs;
    let (ys, cs) = (p.y_stride, p.c_stride);
    let c = y / 2;
    let rows = YccRows {
        y: [&p.y[y * ys..(y + 1) * ys], &p.y[(y + 1) * ys..(y + 2) * ys]],
        cb: [&p.cb[c * cs..(c + 1) * cs], &p.cb[(c + 1) * cs..(c + 2) * cs]],
        cr: [&p.cr[c * cs..(c + 1) * cs], &p.cr[(c + 1) * cs..(c + 2) * cs]],
    };
    ycc_quarter(rows, x0 + 1, r, g, b)
}

/// Any other geometry: OpenCV's INTER_LINEAR in general, one output column's taps at a time.
fn stitch_resize_general(images: [Option<&RgbImage<'_>>; 3], width: usize, height: usize) -> Vec<f32> {
    let (top, side) = crop_geometry(width, height);
    let segs = [(side, width - 2 * side), (0, width), (side, width - 2 * side)];
    let stitched_w: usize = segs.iter().map(|s| s.1).sum();
    let stitched_h = height - 2 * top;
    let zeros = vec![0u8; width * 3];

    // Camera and byte offset within its row of stitched column `s`.
    let locate = |mut s: usize| {
        for (cam, &(x0, w)) in segs.iter().enumerate() {
            if s < w {
                return (cam, (x0 + s) * 3);
            }
            s -= w;
        }
        unreachable!("column inside the stitched width")
    };
    // Output columns whose two taps are adjacent pixels of one camera take the fast path (all but a few);
    // the others (a tap pair straddling two cameras, or collapsed onto the last column) the general one.
    #[derive(Clone, Copy)]
    struct FastTap {
        dx: usize,
        off: usize,
        w0: i32,
        w1: i32,
    }
    struct SlowTap {
        dx: usize,
        at0: (usize, usize),
        at1: (usize, usize),
        w0: i32,
        w1: i32,
    }
    let mut fast: [Vec<FastTap>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let mut slow: Vec<SlowTap> = Vec::new();
    for (dx, t) in taps(stitched_w, CAMERA_WIDTH, true).into_iter().enumerate() {
        let s0 = t.src as usize;
        let at0 = locate(s0);
        let at1 = locate((s0 + 1).min(stitched_w - 1));
        if at0.0 == at1.0 && at1.1 == at0.1 + 3 {
            fast[at0.0].push(FastTap { dx, off: at0.1, w0: t.w0, w1: t.w1 });
        } else {
            slow.push(SlowTap { dx, at0, at1, w0: t.w0, w1: t.w1 });
        }
    }
    let ytaps = taps(stitched_h, CAMERA_HEIGHT, false);

    // HResizeLinear for one stitched row into planar R, G, B rows of i32 sums (weights total 2048).
    let hresize = |row: usize, out: &mut [i32]| {
        let y = top + row;
        let rows: [&[u8]; 3] = std::array::from_fn(|k| match images[k] {
            Some(img) => &img.data[y * width * 3..(y + 1) * width * 3],
            None => &zeros[..],
        });
        let (r, gb) = out.split_at_mut(CAMERA_WIDTH);
        let (g, b) = gb.split_at_mut(CAMERA_WIDTH);
        for (cam, taps) in fast.iter().enumerate() {
            let src = rows[cam];
            for t in taps {
                let p: &[u8; 6] = src[t.off..t.off + 6].try_into().expect("6 bytes");
                r[t.dx] = p[0] as i32 * t.w0 + p[3] as i32 * t.w1;
                g[t.dx] = p[1] as i32 * t.w0 + p[4] as i32 * t.w1;
                b[t.dx] = p[2] as i32 * t.w0 + p[5] as i32 * t.w1;
            }
        }
        for t in &slow {
            let (p0, p1) = (&rows[t.at0.0][t.at0.1..t.at0.1 + 3], &rows[t.at1.0][t.at1.1..t.at1.1 + 3]);
            r[t.dx] = p0[0] as i32 * t.w0 + p1[0] as i32 * t.w1;
            g[t.dx] = p0[1] as i32 * t.w0 + p1[1] as i32 * t.w1;
            b[t.dx] = p0[2] as i32 * t.w0 + p1[2] as i32 * t.w1;
        }
    };

    let plane = CAMERA_HEIGHT * CAMERA_WIDTH;
    let mut out = vec![0.0f32; 3 * plane];
    // Two cached horizontal rows (OpenCV keeps a ring of them too), so upscaling computes each source row once.
    let mut cache: [(usize, Vec<i32>); 2] =
        [(usize::MAX, vec![0; CAMERA_WIDTH * 3]), (usize::MAX, vec![0; CAMERA_WIDTH * 3])];
    for (dy, t) in ytaps.iter().enumerate() {
        let clamp = |r: i64| r.clamp(0, stitched_h as i64 - 1) as usize;
        let (r0, r1) = (clamp(t.src), clamp(t.src + 1));
        if cache[0].0 != r0 {
            if cache[1].0 == r0 {
                cache.swap(0, 1);
            } else {
                hresize(r0, &mut cache[0].1);
                cache[0].0 = r0;
            }
        }
        if cache[1].0 != r1 {
            hresize(r1, &mut cache[1].1);
            cache[1].0 = r1;
        }
        let (b0, b1) = (t.w0, t.w1);
        for c in 0..3 {
            let s0 = &cache[0].1[c * CAMERA_WIDTH..(c + 1) * CAMERA_WIDTH];
            let s1 = &cache[1].1[c * CAMERA_WIDTH..(c + 1) * CAMERA_WIDTH];
            let o = &mut out[c * plane + dy * CAMERA_WIDTH..c * plane + (dy + 1) * CAMERA_WIDTH];
            for ((o, &a), &b) in o.iter_mut().zip(s0).zip(s1) {
                // VResizeLinear<uchar, int, short, FixedPtCast<int, uchar, 22>> (its SIMD and scalar paths
                // agree), then ToTensor's `/ 255` in f32.
                let v = (((b0 * (a >> 4)) >> 16) + ((b1 * (b >> 4)) >> 16) + 2) >> 2;
                *o = v.clamp(0, 255) as f32 / 255.0;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytes::Bytes;

    const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/features");

    /// The synthetic image of `tools/features/make_fixtures.py: synth_image`, bit for bit.
    pub(crate) fn synth_image(width: usize, height: usize, seed: u32, noise: bool) -> Vec<u8> {
        (0..width * height * 3)
            .map(|i| {
                let mut h = (i as u32).wrapping_mul(0x9E37_79B1).wrapping_add(seed.wrapping_mul(0x85EB_CA77));
                h ^= h >> 15;
                h = h.wrapping_mul(0x2C1B_3C6D);
                h ^= h >> 12;
                h = h.wrapping_mul(0x297A_2D39);
                h ^= h >> 15;
                if noise {
                    (h >> 24) as u8
                } else {
                    let (p, c) = (i / 3, i % 3);
                    let (x, y) = (p % width, p / width);
                    ((x * 3 + y * 2 + c * 85 + seed as usize * 40 + (h >> 29) as usize) % 256) as u8
                }
            })
            .collect()
    }

    fn fnv1a64(bytes: impl Iterator<Item = u8>) -> u64 {
        bytes.fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
    }

    /// The feature back as HWC uint8 (`round(v · 255)` inverts `k / 255` exactly).
    fn to_hwc_u8(f: &[f32]) -> Vec<u8> {
        let plane = CAMERA_HEIGHT * CAMERA_WIDTH;
        (0..plane * 3).map(|i| (f[(i % 3) * plane + i / 3] * 255.0).round() as u8).collect()
    }

    fn raw(camera: CameraId, width: usize, height: usize, data: Vec<u8>) -> CameraImage {
        CameraImage {
            camera,
            encoding: ImageEncoding::RawRgb8,
            data: Bytes::from(data),
            width: width as u32,
            height: height as u32,
        }
    }

    #[test]
    fn crop_geometry_is_navsims_at_1920x1080_and_proportional_otherwise() {
        assert_eq!(crop_geometry(1920, 1080), (28, 416));
        assert_eq!(crop_geometry(960, 540), (14, 208));
        assert_eq!(crop_geometry(1280, 720), (19, 277));
        assert_eq!(crop_geometry(1, 1), (0, 0));
    }

    #[test]
    fn weights_are_opencvs() {
        // 4096 → 1024: source x = 4d + 1.5, weights 1024/1024.
        let t = taps(4096, 1024, true);
        assert_eq!(t[0], Tap { src: 1, w0: 1024, w1: 1024 });
        assert_eq!(t[1023], Tap { src: 4093, w0: 1024, w1: 1024 });
        // Upscaling clamps at the borders.
        let t = taps(4, 8, true);
        assert_eq!(t[0], Tap { src: 0, w0: 2048, w1: 0 });
        assert_eq!(t[7], Tap { src: 3, w0: 2048, w1: 0 });
        assert_eq!(t[1], Tap { src: 0, w0: 1536, w1: 512 });
        let t = taps(4, 8, false);
        assert_eq!(t[0], Tap { src: -1, w0: 512, w1: 1536 });
    }

    /// Each case of `camera_meta.json`: three synthetic cameras through the whole path, compared with
    /// `cv2.resize` row by row on the stored rows and by an FNV-1a hash over the whole 256×1024×3 output.
    #[test]
    fn stitch_and_resize_match_opencv() {
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/camera_meta.json")).unwrap()).unwrap();
        let rows_blob = std::fs::read(format!("{DIR}/camera_rows.bin")).unwrap();
        let cases = meta["cases"].as_array().unwrap();
        assert!(cases.len() >= 4);
        for case in cases {
            let name = case["name"].as_str().unwrap();
            let (w, h) = (case["width"].as_u64().unwrap() as usize, case["height"].as_u64().unwrap() as usize);
            let noise = case["kind"] == "noise";
            let seeds: Vec<u32> =
                case["seeds"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap() as u32).collect();
            let crop: Vec<usize> =
                case["crop_top_side"].as_array().unwrap().iter().map(|s| s.as_u64().unwrap() as usize).collect();
            assert_eq!(crop_geometry(w, h), (crop[0], crop[1]), "{name}");
            let cams: Vec<CameraImage> = STITCHED_CAMERAS
                .iter()
                .zip(&seeds)
                .map(|(&id, &s)| raw(id, w, h, synth_image(w, h, s, noise)))
                .collect();
            let mut v = Violations::new();
            let f = camera_feature(&cams, &FeatureConfig::default(), None, &mut v, &mut vec![]).unwrap();
            let got = to_hwc_u8(&f.data);
            let mut offset = case["rows_offset"].as_u64().unwrap() as usize;
            for r in case["rows"].as_array().unwrap() {
                let r = r.as_u64().unwrap() as usize;
                let want = &rows_blob[offset..offset + CAMERA_WIDTH * 3];
                let have = &got[r * CAMERA_WIDTH * 3..(r + 1) * CAMERA_WIDTH * 3];
                let bad: Vec<(usize, u8, u8)> =
                    (0..want.len()).filter(|&i| want[i] != have[i]).map(|i| (i, have[i], want[i])).take(8).collect();
                assert!(bad.is_empty(), "{name}: row {r} differs from cv2.resize at (byte, got, want) {bad:?}");
                offset += CAMERA_WIDTH * 3;
            }
            assert_eq!(format!("{:016x}", fnv1a64(got.iter().copied())), case["fnv1a64"].as_str().unwrap(), "{name}");
        }
        // The tiny 16×9 case (upscaled 4.4× horizontally), in full by hash.
        let cams: Vec<CameraImage> = STITCHED_CAMERAS
            .iter()
            .zip([21, 22, 23])
            .map(|(&id, s)| raw(id, 16, 9, synth_image(16, 9, s, true)))
            .collect();
        let f = camera_feature(&cams, &FeatureConfig::default(), None, &mut Violations::new(), &mut vec![]).unwrap();
        let got = to_hwc_u8(&f.data);
        let first: Vec<Vec<u8>> = serde_json::from_value(meta["first_pixels_tiny_16x9"].clone()).unwrap();
        assert_eq!(got[..24], first.concat()[..]);
        assert_eq!(format!("{:016x}", fnv1a64(got.into_iter())), meta["tiny_16x9_fnv1a64"].as_str().unwrap());
    }

    /// A stitch known pixel by pixel without OpenCV: 4096 → 1024 averages source columns 4d+1 and 4d+2 and
    /// rows 4d+1 and 4d+2 of the cropped image (weights 1/2), rounded half up.
    #[test]
    fn full_size_resize_is_the_2x2_average_at_offset_1() {
        let (w, h) = (1920, 1080);
        // Value = (column of the stitched image + 3 · row) mod 256, per camera segment, same for R, G, B + c.
        let cam = |k: usize| {
            let mut d = vec![0u8; w * h * 3];
            for y in 0..h {
                for x in 0..w {
                    let sx = match k {
                        0 => x as i64 - 416,
                        1 => x as i64 + 1088,
                        _ => x as i64 - 416 + 1088 + 1920,
                    };
                    for c in 0..3 {
                        d[(y * w + x) * 3 + c] = ((sx + 3 * (y as i64 - 28) + 50 * c as i64).rem_euclid(256)) as u8;
                    }
                }
            }
            d
        };
        let cams: Vec<CameraImage> = (0..3).map(|k| raw(STITCHED_CAMERAS[k], w, h, cam(k))).collect();
        let f = camera_feature(&cams, &FeatureConfig::default(), None, &mut Violations::new(), &mut vec![]).unwrap();
        let px = |sx: i64, sy: i64, c: i64| (sx + 3 * sy + 50 * c).rem_euclid(256) as u32;
        for dy in [0usize, 1, 100, 255] {
            for dx in [0usize, 1, 271, 272, 273, 500, 751, 752, 1023] {
                for c in 0..3 {
                    let (x, y) = (4 * dx as i64 + 1, 4 * dy as i64 + 1);
                    let sum = px(x, y, c) + px(x + 1, y, c) + px(x, y + 1, c) + px(x + 1, y + 1, c);
                    let want = (sum + 2) / 4;
                    let got = (f.data[c as usize * 262144 + dy * 1024 + dx] * 255.0).round() as u32;
                    assert_eq!(got, want, "dy {dy} dx {dx} c {c}");
                }
            }
        }
    }

    /// NAVSIM's geometry takes the 2×2-mean path; it must equal OpenCV's general arithmetic on any pixels,
    /// including a zero-filled (missing) camera. Random noise reaches every sum the mean can see.
    #[test]
    fn the_quarter_path_equals_the_general_one() {
        let (w, h) = (1920, 1080);
        let mut rng = crate::prng::Prng::new(7);
        let mut noise = || (0..w * h * 3).map(|_| (rng.next_u64() >> 56) as u8).collect::<Vec<u8>>();
        let plain: Vec<RgbImage<'_>> =
            (0..3).map(|_| RgbImage { width: w, height: h, data: Cow::Owned(noise()) }).collect();
        let imgs: Vec<Decoded<'_>> = plain.iter().cloned().map(Decoded::Rgb).collect();
        for missing in [None, Some(0), Some(1), Some(2)] {
            let keep = |k: usize| Some(k) != missing;
            let fast = stitch_resize(std::array::from_fn(|k| keep(k).then_some(&imgs[k])), w, h);
            let general = stitch_resize_general(std::array::from_fn(|k| keep(k).then_some(&plain[k])), w, h);
            assert_eq!(fast.len(), general.len());
            let bad = fast.iter().zip(&general).position(|(a, b)| a.to_bits() != b.to_bits());
            assert_eq!(bad, None, "missing {missing:?}: first difference at {bad:?}");
        }
        // Another resolution goes the general way (and still gives the feature's shape).
        let small: Vec<Decoded<'_>> = (0..3)
            .map(|_| Decoded::Rgb(RgbImage { width: 640, height: 360, data: Cow::Owned(vec![9; 640 * 360 * 3]) }))
            .collect();
        let out = stitch_resize([Some(&small[0]), Some(&small[1]), Some(&small[2])], 640, 360);
        assert_eq!(out.len(), 3 * CAMERA_HEIGHT * CAMERA_WIDTH);
    }

    /// A 1920×1080 JPEG with the given sampling and scan mode.
    fn encode_jpeg_with(rgb: &[u8], quality: u8, sampling: jpeg_encoder::SamplingFactor, progressive: bool) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = jpeg_encoder::Encoder::new(&mut out, quality);
        enc.set_sampling_factor(sampling);
        enc.set_progressive(progressive);
        enc.encode(rgb, 1920, 1080, jpeg_encoder::ColorType::Rgb).unwrap();
        out
    }

    /// The planes path (a 1920×1080 4:2:0 JPEG finished from libjpeg's raw output at the pixels the feature
    /// reads) gives the feature of the RGB path (libjpeg's own upsampling and colour conversion, checked
    /// against PIL above) bit for bit: noise (every chroma and clamp case) and smooth images, baseline and
    /// progressive, low and high quality. Other samplings decode to RGB.
    #[test]
    fn jpeg_planes_give_the_rgb_paths_feature() {
        use jpeg_encoder::SamplingFactor;
        let (w, h) = NAVSIM_IMAGE_SIZE;
        let cases = [
            (true, 90, SamplingFactor::R_4_2_0, false),
            (true, 30, SamplingFactor::R_4_2_0, true),
            (false, 75, SamplingFactor::R_4_2_0, false),
            (false, 100, SamplingFactor::R_4_2_0, true),
            (true, 80, SamplingFactor::R_4_4_4, false),
            (false, 80, SamplingFactor::R_4_2_2, false),
        ];
        let max = FeatureConfig::default().max_image_pixels;
        for (i, &(noise, quality, sampling, progressive)) in cases.iter().enumerate() {
            let cams: Vec<CameraImage> = STITCHED_CAMERAS
                .iter()
                .enumerate()
                .map(|(k, &id)| {
                    let rgb = synth_image(w, h, 40 + (3 * i + k) as u32, noise);
                    let jpg = encode_jpeg_with(&rgb, quality, sampling, progressive);
                    CameraImage {
                        camera: id,
                        encoding: ImageEncoding::Jpeg,
                        data: Bytes::from(jpg),
                        width: 0,
                        height: 0,
                    }
                })
                .collect();
            let planes: Vec<Decoded<'_>> = cams.iter().map(|c| decode_for_feature(c, max).unwrap()).collect();
            let is_420 = matches!(sampling, SamplingFactor::R_4_2_0);
            assert!(planes.iter().all(|d| matches!(d, Decoded::Ycc(_)) == is_420), "case {i}: path");
            let rgb: Vec<Decoded<'_>> = cams.iter().map(|c| Decoded::Rgb(decode_image(c, max).unwrap())).collect();
            let a = stitch_resize([Some(&planes[0]), Some(&planes[1]), Some(&planes[2])], w, h);
            let b = stitch_resize([Some(&rgb[0]), Some(&rgb[1]), Some(&rgb[2])], w, h);
            let bad = a.iter().zip(&b).position(|(x, y)| x.to_bits() != y.to_bits());
            assert_eq!(bad, None, "case {i}: first difference at {bad:?}");
        }
    }

    /// Hostile bytes on the planes path: never a panic, errors worded as the RGB path words them.
    #[test]
    fn mutated_full_size_jpegs_never_panic() {
        let rgb = synth_image(1920, 1080, 5, false);
        let good = encode_jpeg_with(&rgb, 60, jpeg_encoder::SamplingFactor::R_4_2_0, false);
        let mut state = 0x9e37_79b9u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as usize
        };
        for round in 0..40 {
            let mut data = good.clone();
            // Half the rounds hit the header (the first 700 bytes: tables, frame and scan headers).
            let span = if round % 2 == 0 { 700 } else { data.len() };
            for _ in 0..1 + next() % 4 {
                let i = next() % span;
                data[i] = next() as u8;
            }
            let cam = camera(ImageEncoding::Jpeg, data);
            match decode_for_feature(&cam, 1 << 22) {
                Ok(d) => assert!(d.size().0 > 0 && d.size().1 > 0),
                Err(v) => assert!(v.iter().all(|v| v.description.starts_with("cam_f0")), "{v:?}"),
            }
        }
    }

    fn encode_jpeg(w: usize, h: usize, rgb: &[u8], quality: u8) -> Vec<u8> {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, quality)
            .encode(rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        out
    }

    pub(crate) fn encode_png(w: usize, h: usize, data: &[u8], color: png::ColorType) -> Vec<u8> {
        let mut out = Vec::new();
        let mut e = png::Encoder::new(&mut out, w as u32, h as u32);
        e.set_color(color);
        e.set_depth(png::BitDepth::Eight);
        e.write_header().unwrap().write_image_data(data).unwrap();
        out
    }

    fn camera(encoding: ImageEncoding, data: Vec<u8>) -> CameraImage {
        CameraImage { camera: CameraId::F0, encoding, data: Bytes::from(data), width: 0, height: 0 }
    }

    #[test]
    fn decodes_jpeg_close_to_the_source() {
        let (w, h) = (64, 48);
        let rgb = synth_image(w, h, 3, false);
        let jpg = encode_jpeg(w, h, &rgb, 100);
        let cam = camera(ImageEncoding::Jpeg, jpg.clone());
        let img = decode_image(&cam, 1 << 20).unwrap();
        assert_eq!((img.width, img.height), (w, h));
        let mean_err: f64 =
            img.data.iter().zip(&rgb).map(|(&a, &b)| (a as f64 - b as f64).abs()).sum::<f64>() / rgb.len() as f64;
        assert!(mean_err < 8.0, "mean abs error {mean_err}");
        // A stated size must match.
        let mut c = camera(ImageEncoding::Jpeg, jpg);
        c.width = 65;
        let err = decode_image(&c, 1 << 20).unwrap_err();
        assert_eq!(err[0].field, "width");
    }

    /// JPEGs written by PIL, and the pixels PIL decodes from them (`make_fixtures.py: jpeg_case`): libjpeg-turbo
    /// here must give the same bytes, baseline 4:2:0 and progressive.
    #[test]
    fn jpeg_decoding_is_pils_bit_for_bit() {
        for name in ["jpeg_420_72x40", "jpeg_prog_72x40"] {
            let jpg = std::fs::read(format!("{DIR}/{name}.jpg")).unwrap();
            let want = std::fs::read(format!("{DIR}/{name}.pil.rgb")).unwrap();
            let cam = camera(ImageEncoding::Jpeg, jpg);
            let img = decode_image(&cam, 1 << 20).unwrap();
            assert_eq!((img.width, img.height), (72, 40));
            let diff = img.data.iter().zip(&want).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "{name}: {diff} bytes differ from PIL");
            assert_eq!(img.data.len(), want.len());
        }
    }

    #[test]
    fn decodes_png_rgb_rgba_grey() {
        let (w, h) = (5, 3);
        let rgb = synth_image(w, h, 1, true);
        let cam = camera(ImageEncoding::Png, encode_png(w, h, &rgb, png::ColorType::Rgb));
        let img = decode_image(&cam, 100).unwrap();
        assert_eq!(img.data[..], rgb[..]);
        let rgba: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[0], p[1], p[2], 7]).collect();
        let cam = camera(ImageEncoding::Png, encode_png(w, h, &rgba, png::ColorType::Rgba));
        let img = decode_image(&cam, 100).unwrap();
        assert_eq!(img.data[..], rgb[..]);
        let grey: Vec<u8> = (0..15).collect();
        let cam = camera(ImageEncoding::Png, encode_png(w, h, &grey, png::ColorType::Grayscale));
        let img = decode_image(&cam, 100).unwrap();
        assert_eq!(img.data[..6], [0, 0, 0, 1, 1, 1]);
    }

    #[test]
    fn corrupt_truncated_and_oversized_images_are_violations() {
        let (w, h) = (64, 48);
        let rgb = synth_image(w, h, 3, true);
        let jpg = encode_jpeg(w, h, &rgb, 90);
        let png_bytes = encode_png(w, h, &rgb, png::ColorType::Rgb);
        let cases: Vec<(ImageEncoding, Vec<u8>, &str)> = vec![
            (ImageEncoding::Jpeg, jpg[..jpg.len() / 2].to_vec(), "truncated"),
            (ImageEncoding::Jpeg, jpg[..jpg.len() - 2].to_vec(), "truncated"),
            (ImageEncoding::Jpeg, b"not a jpeg at all".to_vec(), "JPEG"),
            (ImageEncoding::Jpeg, vec![], "JPEG"),
            (ImageEncoding::Png, png_bytes[..png_bytes.len() / 2].to_vec(), "PNG"),
            (ImageEncoding::Png, jpg.clone(), "PNG"),
            (ImageEncoding::Jpeg, png_bytes.clone(), "JPEG"),
        ];
        for (k, (enc, data, needle)) in cases.into_iter().enumerate() {
            let Err(err) = decode_image(&camera(enc, data), 1 << 20) else { panic!("case {k} decoded") };
            assert_eq!(err.len(), 1);
            assert_eq!(err[0].field, "data");
            assert!(err[0].description.starts_with("cam_f0: "), "{}", err[0].description);
            assert!(err[0].description.contains(needle), "{}", err[0].description);
        }
        // Pixel limit, from the header: 64 × 48 = 3072 > 3000.
        for enc in [ImageEncoding::Jpeg, ImageEncoding::Png] {
            let data = if enc == ImageEncoding::Jpeg { jpg.clone() } else { png_bytes.clone() };
            let Err(err) = decode_image(&camera(enc, data), 3000) else { panic!("{enc:?} over the limit decoded") };
            assert!(err[0].description.contains("more than the limit of 3000"), "{}", err[0].description);
        }
        // A PNG "bomb": a header claiming 100000 × 100000 is rejected before any allocation.
        let mut bomb = png_bytes.clone();
        bomb[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        let crc = png_crc(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let Err(err) = decode_image(&camera(ImageEncoding::Png, bomb), 1 << 24) else { panic!("bomb decoded") };
        assert!(err[0].description.contains("100000×100000"), "{}", err[0].description);
    }

    /// Mutated and cut-off images (a poor man's fuzzer): whatever the decoders make of them, `decode_image`
    /// returns instead of panicking or aborting, and a violation always names the camera.
    #[test]
    fn mutated_images_never_panic() {
        let (w, h) = (40, 24);
        let rgb = synth_image(w, h, 9, false);
        let mut progressive = Vec::new();
        let mut enc = jpeg_encoder::Encoder::new(&mut progressive, 80);
        enc.set_progressive(true);
        enc.encode(&rgb, w as u16, h as u16, jpeg_encoder::ColorType::Rgb).unwrap();
        let seeds = [
            (ImageEncoding::Jpeg, encode_jpeg(w, h, &rgb, 85)),
            (ImageEncoding::Jpeg, progressive),
            (ImageEncoding::Png, encode_png(w, h, &rgb, png::ColorType::Rgb)),
        ];
        let mut state = 0x1234_5678u32;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state as usize
        };
        for (enc, good) in &seeds {
            for _ in 0..300 {
                let mut data = good.clone();
                for _ in 0..1 + next() % 4 {
                    let i = next() % data.len();
                    data[i] = next() as u8;
                }
                if next() % 4 == 0 {
                    data.truncate(next() % data.len());
                }
                if let Err(v) = decode_image(&camera(*enc, data), 1 << 20) {
                    assert!(v.iter().all(|v| v.description.starts_with("cam_f0")), "{v:?}");
                }
            }
        }
    }

    fn png_crc(data: &[u8]) -> u32 {
        let mut crc = 0xffff_ffffu32;
        for &b in data {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 { 0xedb8_8320 ^ (crc >> 1) } else { crc >> 1 };
            }
        }
        !crc
    }

    #[test]
    fn raw_rgb8_sizes() {
        let mut c = raw(CameraId::R0, 4, 2, vec![1; 24]);
        assert_eq!(decode_image(&c, 100).unwrap().data.len(), 24);
        c.data = Bytes::from(vec![1; 23]);
        let err = decode_image(&c, 100).unwrap_err();
        assert_eq!(err[0].field, "data");
        assert!(err[0].description.contains("cam_r0: raw RGB8 4×2 needs 24 bytes, got 23"), "{}", err[0].description);
        c.width = 0;
        c.height = 0;
        let err = decode_image(&c, 100).unwrap_err();
        assert_eq!(err.iter().map(|v| v.field.as_str()).collect::<Vec<_>>(), ["width", "height"]);
    }

    #[test]
    fn resolutions_must_agree_and_duplicates_are_named() {
        let cams = vec![
            raw(CameraId::L0, 8, 4, vec![0; 96]),
            raw(CameraId::F0, 8, 6, vec![0; 144]),
            raw(CameraId::R0, 8, 6, vec![0; 144]),
            raw(CameraId::B0, 2, 2, vec![0; 3]), // not stitched: ignored, not even decoded
            raw(CameraId::R0, 8, 6, vec![0; 144]),
        ];
        let mut v = Violations::new();
        assert!(camera_feature(&cams, &FeatureConfig::default(), None, &mut v, &mut vec![]).is_none());
        let fields: Vec<&str> = v.0.iter().map(|v| v.field.as_str()).collect();
        assert_eq!(fields, ["cameras[4].camera", "cameras[0].height"], "{:?}", v.0);
        assert!(v.0[1].description.contains("cam_l0 is 8×4 but cam_f0 is 8×6"), "{}", v.0[1].description);
    }
}
