//! Writers for what the network sees: a safetensors file with NAVSIM's feature names (what
//! `drama features --output` writes and training reads) and PNG pictures for a person.

use std::collections::HashMap;
use std::io;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};

use super::{CAMERA_HEIGHT, CAMERA_WIDTH, Features, LIDAR_SIZE, STATUS_LEN};

/// Tensor name of the camera feature, as NAVSIM's `TransfuserFeatureBuilder` keys it.
pub const CAMERA_KEY: &str = "camera_feature";
/// Tensor name of the LiDAR feature.
pub const LIDAR_KEY: &str = "lidar_feature";
/// Tensor name of the status feature.
pub const STATUS_KEY: &str = "status_feature";

fn invalid(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg)
}

fn view(data: &[u8], shape: Vec<usize>) -> io::Result<TensorView<'_>> {
    TensorView::new(Dtype::F32, shape, data).map_err(|e| invalid(format!("safetensors: {e}")))
}

fn f32_bytes<'a>(parts: impl Iterator<Item = &'a [f32]>) -> Vec<u8> {
    parts.flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect()
}

/// Writes `features` as one batch: `camera_feature` [B, 3, 256, 1024], `lidar_feature` [B, C, 256, 256] and
/// `status_feature` [B, 8], all f32, little-endian. All items must have the same LiDAR channel count; the
/// `degraded` notes go into the file's metadata (`degraded.<i>`) when there are any.
pub fn write_safetensors(features: &[&Features], path: &Path) -> io::Result<()> {
    let Some(first) = features.first() else { return Err(invalid("no features to write".into())) };
    let c = first.lidar_channels;
    for (i, f) in features.iter().enumerate() {
        if f.lidar_channels != c
            || f.lidar.len() != c * LIDAR_SIZE * LIDAR_SIZE
            || f.camera.len() != 3 * CAMERA_HEIGHT * CAMERA_WIDTH
        {
            return Err(invalid(format!("features[{i}] does not have the shapes of features[0]")));
        }
    }
    let b = features.len();
    let camera = f32_bytes(features.iter().map(|f| &f.camera[..]));
    let lidar = f32_bytes(features.iter().map(|f| &f.lidar[..]));
    let status = f32_bytes(features.iter().map(|f| &f.status[..]));
    let tensors = vec![
        (CAMERA_KEY, view(&camera, vec![b, 3, CAMERA_HEIGHT, CAMERA_WIDTH])?),
        (LIDAR_KEY, view(&lidar, vec![b, c, LIDAR_SIZE, LIDAR_SIZE])?),
        (STATUS_KEY, view(&status, vec![b, STATUS_LEN])?),
    ];
    let notes: HashMap<String, String> = features
        .iter()
        .enumerate()
        .filter(|(_, f)| !f.degraded.is_empty())
        .map(|(i, f)| (format!("degraded.{i}"), f.degraded.join("; ")))
        .collect();
    safetensors::tensor::serialize_to_file(tensors, (!notes.is_empty()).then_some(notes), path)
        .map_err(|e| io::Error::other(format!("writing {}: {e}", path.display())))
}

/// `round(v · 255)`: inverts the camera's `k / 255` exactly and maps the LiDAR's {0, 0.2, …, 1} to
/// {0, 51, …, 255}.
fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

fn write_png(path: &Path, width: usize, height: usize, color: png::ColorType, data: &[u8]) -> io::Result<()> {
    let file = io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, width as u32, height as u32);
    enc.set_color(color);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(io::Error::other)?;
    w.write_image_data(data).map_err(io::Error::other)?;
    w.finish().map_err(io::Error::other)
}

/// Writes what the network sees into `dir` (created if needed) and returns the paths: `camera.png` (the
/// stitched, resized 1024×256 RGB input), `lidar.png` (the raster of points above 0.2 m, 256×256 grey, 51 per
/// point up to 5 points) and, with the ground plane, `lidar_ground.png`. The rasters are the tensors as laid
/// out: row = x bin (top row x = −32 m, behind the car; forward is down), column = y bin (left column
/// y = −32 m, the car's right).
pub fn write_pngs(features: &Features, dir: &Path) -> io::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let plane = CAMERA_HEIGHT * CAMERA_WIDTH;
    if features.camera.len() != 3 * plane {
        return Err(invalid("camera feature has the wrong size".into()));
    }
    let rgb: Vec<u8> = (0..plane)
        .flat_map(|p| (0..3).map(move |c| (c, p)))
        .map(|(c, p)| to_u8(features.camera[c * plane + p]))
        .collect();
    let mut written = vec![dir.join("camera.png")];
    write_png(&written[0], CAMERA_WIDTH, CAMERA_HEIGHT, png::ColorType::Rgb, &rgb)?;
    let cells = LIDAR_SIZE * LIDAR_SIZE;
    let names: &[&str] = match features.lidar_channels {
        1 => &["lidar.png"],
        2 => &["lidar_ground.png", "lidar.png"],
        n => return Err(invalid(format!("unexpected LiDAR channel count {n}"))),
    };
    if features.lidar.len() != names.len() * cells {
        return Err(invalid("LiDAR feature has the wrong size".into()));
    }
    for (ch, name) in names.iter().enumerate() {
        let grey: Vec<u8> = features.lidar[ch * cells..(ch + 1) * cells].iter().map(|&v| to_u8(v)).collect();
        let path = dir.join(name);
        write_png(&path, LIDAR_SIZE, LIDAR_SIZE, png::ColorType::Grayscale, &grey)?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FeatureTimings;

    fn features(channels: usize, seed: f32) -> Features {
        Features {
            camera: (0..3 * 256 * 1024).map(|i| ((i % 256) as f32) / 255.0).collect(),
            lidar: (0..channels * 65536).map(|i| ((i % 6) as f32 * 0.2 * seed).min(1.0)).collect(),
            lidar_channels: channels,
            status: [0.0, 1.0, 0.0, 0.0, 2.0, 0.0, seed, 0.0],
            degraded: vec![],
            timings: FeatureTimings::default(),
        }
    }

    #[test]
    fn safetensors_has_navsims_names_shapes_and_values() {
        let (a, mut b) = (features(2, 1.0), features(2, 0.5));
        b.degraded.push("cam_l0 missing: zero-filled".into());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.safetensors");
        write_safetensors(&[&a, &b], &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let cam = st.tensor(CAMERA_KEY).unwrap();
        assert_eq!(cam.shape(), [2, 3, 256, 1024]);
        assert_eq!(cam.dtype(), Dtype::F32);
        assert_eq!(st.tensor(LIDAR_KEY).unwrap().shape(), [2, 2, 256, 256]);
        let status = st.tensor(STATUS_KEY).unwrap();
        assert_eq!(status.shape(), [2, 8]);
        let vals: Vec<f32> = status.data().chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        assert_eq!(vals[6], 1.0);
        assert_eq!(vals[14], 0.5);
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(meta.metadata().as_ref().unwrap()["degraded.1"], "cam_l0 missing: zero-filled");
        // Mixed channel counts are refused.
        assert!(write_safetensors(&[&a, &features(1, 1.0)], &path).is_err());
        assert!(write_safetensors(&[], &path).is_err());
    }

    #[test]
    fn pngs_round_trip() {
        let f = features(2, 1.0);
        let dir = tempfile::tempdir().unwrap();
        let paths = write_pngs(&f, dir.path()).unwrap();
        assert_eq!(paths.len(), 3);
        let dec = png::Decoder::new(io::BufReader::new(std::fs::File::open(&paths[0]).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height, info.color_type), (1024, 256, png::ColorType::Rgb));
        assert_eq!(buf[..6], [0, 0, 0, 1, 1, 1]);
        // paths[1] is the ground channel (0), whose first cells are 0, 0.2, ..., 1.
        let dec = png::Decoder::new(io::BufReader::new(std::fs::File::open(&paths[1]).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        r.next_frame(&mut buf).unwrap();
        assert_eq!(buf[..6], [0, 51, 102, 153, 204, 255]);
    }
}
