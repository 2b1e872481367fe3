//! The LiDAR feature, as NAVSIM's `transfuser_features.py: _get_lidar_feature` (itself from carla_garage's
//! `splat_points`) with TransfuserConfig's values.
//!
//! NAVSIM: drop z ≥ `max_height_lidar` (100 m); `above` = z > `lidar_split_height` (0.2 m), `below` = z ≤ 0.2 m;
//! `np.histogramdd(points[:, :2], bins=(xbins, ybins))` with `xbins = ybins = np.linspace(-32, 32, 257)`;
//! counts above `hist_max_per_pixel` (5) set to 5; divided by 5; stacked `[below, above]` (ground plane) or `[above]`.
//! The comparisons run in f32 as numpy does for a float32 array against a Python float, so z = 0.2f32 is ground.
//!
//! Bins: the edges −32 + k/4 are exact, and `4·x` is exact in f32, so `bin = floor(4·x) + 128` is exactly
//! numpy's `searchsorted(edges, x, side="right") − 1` (a naive `floor((x + 32)·4)` would round −1e−30 into bin
//! 128). x = 32 (the last edge) goes into bin 255 as in `histogramdd`; anything outside [−32, 32] is dropped.

use crate::scene::Violations;
use crate::scene::sensors::LidarPointCloud;

use super::{FeatureConfig, LIDAR_SIZE};

/// NAVSIM `lidar_min_x` / `lidar_min_y` (m).
pub const LIDAR_MIN: f32 = -32.0;
/// NAVSIM `lidar_max_x` / `lidar_max_y` (m).
pub const LIDAR_MAX: f32 = 32.0;
// The range tests use |v| ≤ max, which needs the symmetric range TransfuserConfig has.
const _: () = assert!(LIDAR_MIN == -LIDAR_MAX);
/// NAVSIM `pixels_per_meter`.
pub const PIXELS_PER_METER: f32 = 4.0;
/// NAVSIM `max_height_lidar` (m): points at or above are dropped.
pub const MAX_HEIGHT: f32 = 100.0;
/// NAVSIM `lidar_split_height` (m): points above go into the main channel, the others into the ground channel.
pub const SPLIT_HEIGHT: f32 = 0.2;
/// NAVSIM `hist_max_per_pixel`: counts are clipped here and divided by it.
pub const HIST_MAX_PER_PIXEL: u8 = 5;

/// Validates `pc` (violations on `lidar.stride_floats`, `lidar.xyz_offsets`, `lidar.data`) and returns the
/// raster [C, 256, 256] (C from `cfg`), or `None` after recording why not.
pub fn lidar_feature(pc: &LidarPointCloud, cfg: &FeatureConfig, violations: &mut Violations) -> Option<Vec<f32>> {
    let before = violations.0.len();
    let stride = pc.stride_floats;
    if stride < 3 {
        violations.push("lidar.layout", format!("must be at least 3 (x, y, z), got {stride}"));
    }
    if let Some(&o) = pc.xyz_offsets.iter().find(|&&o| o >= stride).filter(|_| stride >= 3) {
        violations.push(
            "lidar.layout",
            format!("offset {o} is outside a record of {stride} floats (offsets {:?})", pc.xyz_offsets),
        );
    }
    if violations.0.len() > before {
        return None;
    }
    let record = 4 * stride;
    let len = pc.data.len();
    if !len.is_multiple_of(record) {
        violations.push(
            "lidar.points",
            format!(
                "length {len} bytes is not a multiple of the record size {record} (stride_floats {stride} × 4 bytes)"
            ),
        );
        return None;
    }
    let n = len / record;
    if n > cfg.max_lidar_points {
        violations.push("lidar.points", format!("{n} points is more than the limit of {}", cfg.max_lidar_points));
        return None;
    }
    match rasterize(&pc.data, stride, pc.xyz_offsets, cfg.lidar_ground_plane) {
        Ok(raster) => Some(raster),
        Err(bad) => {
            violations.push(
                "lidar.points",
                format!(
                    "{} point(s) have a non-finite coordinate, the first is point {} (x, y, z) = ({}, {}, {})",
                    bad.count, bad.first, bad.xyz[0], bad.xyz[1], bad.xyz[2]
                ),
            );
            None
        }
    }
}

/// Points with a NaN or infinite coordinate: how many, and the first.
#[derive(Debug)]
pub(crate) struct NonFinitePoints {
    /// How many points.
    pub count: usize,
    /// Index of the first.
    pub first: usize,
    /// Its coordinates.
    pub xyz: [f32; 3],
}

/// Bin of a coordinate in [−32, 32]: `floor(4·v) + 128`, with 32 itself in the last bin (numpy's closed last
/// edge). Total: any other value (NaN included) gives some index in range, and the caller drops such points.
#[inline(always)]
fn bin(v: f32) -> usize {
    // 4·v is exact (a power-of-two scale), so flooring it is exactly numpy's edge search (a naive
    // floor((v + 32)·4) rounds −1e−30 into bin 128). The floor avoids float→int conversions, which were the
    // slowest part of this loop here (and `f32::floor` is a libm call on baseline x86-64): adding 1.5·2²³
    // rounds |q| < 2²² to the nearest integer in the low mantissa bits, exactly; one compare turns that into
    // the floor. Wrapping arithmetic keeps out-of-range inputs harmless.
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23, bits 0x4B40_0000
    let q = v * PIXELS_PER_METER;
    let m = q + MAGIC;
    let rounded = m.to_bits().wrapping_sub(0x4B40_0000) as i32;
    let floor = rounded.wrapping_sub(((m - MAGIC) > q) as i32);
    (floor.wrapping_add(128) as u32 as usize).min(LIDAR_SIZE - 1)
}

/// The raster of packed little-endian f32 records (`stride` floats each, x/y/z at `xyz`), layout
/// [C, 256, 256] with C = 2 (ground, above) when `ground_plane`, else 1 (above). Record geometry must already
/// be valid (`stride ≥ 3`, offsets inside a record: [`lidar_feature`] checks that first); non-finite
/// coordinates are an error.
pub(crate) fn rasterize(
    data: &[u8],
    stride: usize,
    xyz: [usize; 3],
    ground_plane: bool,
) -> Result<Vec<f32>, NonFinitePoints> {
    const CELLS: usize = LIDAR_SIZE * LIDAR_SIZE;
    let channels = if ground_plane { 2 } else { 1 };
    // Two passes per chunk of points: first the cell of each kept point, appended branch-free (write always,
    // advance by `keep`; the keep tests are data-dependent and would mispredict about every other point), then
    // the increments. Fusing the two was 2× slower: the increments of nearby points hit the same few cells and
    // stalled the address computations behind them. u8 counts saturate at 255 and are clipped at 5 below.
    const CHUNK: usize = 4096;
    let mut counts = vec![0u8; channels * CELLS];
    let mut cells = vec![0u32; CHUNK];
    let mut non_finite = 0usize;
    let read = |rec: &[u8], o: usize| f32::from_le_bytes([rec[4 * o], rec[4 * o + 1], rec[4 * o + 2], rec[4 * o + 3]]);
    let get_xyz = |rec: &[u8]| -> (f32, f32, f32) {
        if xyz == [0, 1, 2] {
            // The usual layout: fixed offsets, no per-byte index checks.
            let p: &[u8; 12] = rec[..12].try_into().expect("stride ≥ 3");
            let f = |k: usize| f32::from_le_bytes([p[4 * k], p[4 * k + 1], p[4 * k + 2], p[4 * k + 3]]);
            (f(0), f(1), f(2))
        } else {
            (read(rec, xyz[0]), read(rec, xyz[1]), read(rec, xyz[2]))
        }
    };
    for chunk in data.chunks(4 * stride * CHUNK) {
        let mut n = 0;
        for rec in chunk.chunks_exact(4 * stride) {
            let (x, y, z) = get_xyz(rec);
            // x·0 is NaN exactly for NaN and ±inf, so one compare covers the three coordinates.
            let t = x * 0.0 + y * 0.0 + z * 0.0;
            non_finite += t.is_nan() as usize;
            // `lidar_pc[lidar_pc[..., 2] < max_height_lidar]`, the split at 0.2 m, and histogramdd's range
            // (|v| ≤ 32 is [−32, 32] with both edges, false for NaN).
            let above = z > SPLIT_HEIGHT;
            let (in_x, in_y) = (x.abs() <= LIDAR_MAX, y.abs() <= LIDAR_MAX);
            let keep = (z < MAX_HEIGHT) & (above | ground_plane) & in_x & in_y;
            let channel = if ground_plane { above as usize } else { 0 };
            // Dropped points still compute a cell (branch-free); 0 stands in for coordinates out of range.
            let (bx, by) = (bin(if in_x { x } else { 0.0 }), bin(if in_y { y } else { 0.0 }));
            cells[n] = (channel * CELLS + bx * LIDAR_SIZE + by) as u32;
            n += keep as usize;
        }
        for &c in &cells[..n] {
            let c = &mut counts[c as usize];
            *c = c.saturating_add(1);
        }
    }
    if non_finite > 0 {
        let (first, xyz) = data
            .chunks_exact(4 * stride)
            .map(|rec| [read(rec, xyz[0]), read(rec, xyz[1]), read(rec, xyz[2])])
            .enumerate()
            .find(|(_, p)| !p.iter().all(|v| v.is_finite()))
            .expect("a non-finite point was counted");
        return Err(NonFinitePoints { count: non_finite, first, xyz });
    }
    // `hist[hist > 5] = 5; hist / 5` in float64, then `.astype(np.float32)`.
    let table: [f32; HIST_MAX_PER_PIXEL as usize + 1] =
        std::array::from_fn(|k| (k as f64 / HIST_MAX_PER_PIXEL as f64) as f32);
    Ok(counts.iter().map(|&c| table[c.min(HIST_MAX_PER_PIXEL) as usize]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytes::Bytes;

    const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/features");

    fn pack(points: &[[f32; 3]]) -> Vec<u8> {
        points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect()
    }

    fn at(r: &[f32], c: usize, x: usize, y: usize) -> f32 {
        r[c * 65536 + x * 256 + y]
    }

    #[test]
    fn matches_numpy_histogramdd_on_edges_outside_points_heights_and_clipping() {
        let data = std::fs::read(format!("{DIR}/lidar_points_f32le.bin")).unwrap();
        let want: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/lidar_expected.json")).unwrap()).unwrap();
        assert_eq!(data.len() / 12, want["num_points"].as_u64().unwrap() as usize);
        let got = rasterize(&data, 3, [0, 1, 2], true).unwrap();
        let mut expected = vec![0.0f32; 2 * 65536];
        for (ch, key) in [(0, "ground"), (1, "above")] {
            for cell in want[key].as_array().unwrap() {
                let c: Vec<usize> = cell.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
                expected[ch * 65536 + c[0] * 256 + c[1]] = (c[2] as f64 / 5.0) as f32;
            }
        }
        let diffs: Vec<(usize, f32, f32)> =
            (0..expected.len()).filter(|&i| got[i] != expected[i]).map(|i| (i, got[i], expected[i])).take(10).collect();
        assert!(diffs.is_empty(), "cells differ from numpy (index, got, want): {diffs:?}");
        // The one-channel feature is the ground-plane feature's channel 1.
        let above = rasterize(&data, 3, [0, 1, 2], false).unwrap();
        assert_eq!(above[..], got[65536..]);
    }

    #[test]
    fn bin_edges_orientation_heights_and_clip() {
        let mut pts = vec![
            [-32.0, -32.0, 1.0], // first bin of both axes: row 0, column 0
            [32.0, 32.0, 1.0],   // the last edge is inside the last bin
            [31.99, -31.99, 1.0],
            [10.0, -5.0, 1.0],   // H is x: row floor(40) + 128 = 168, W is y: column -20 + 128 = 108
            [32.001, 0.0, 1.0],  // outside
            [0.0, -32.001, 1.0], // outside
            [-0.0, 0.0, 100.0],  // z = 100 dropped
            [-0.0, 0.0, 0.2],    // ground
            [-0.0, 0.0, 0.20000002], // above, row 128 column 128
        ];
        pts.extend(std::iter::repeat_n([-1.0, 1.0, 5.0], 9)); // clipped at 5 → 1.0
        pts.extend(std::iter::repeat_n([-1.0, 1.0, -0.5], 3)); // ground: 3/5
        let r = rasterize(&pack(&pts), 3, [0, 1, 2], true).unwrap();
        assert_eq!(at(&r, 1, 0, 0), 0.2);
        assert_eq!(at(&r, 1, 255, 255), 0.2);
        assert_eq!(at(&r, 1, 255, 0), 0.2);
        assert_eq!(at(&r, 1, 168, 108), 0.2);
        assert_eq!(at(&r, 1, 128, 128), 0.2);
        assert_eq!(at(&r, 0, 128, 128), 0.2);
        assert_eq!(at(&r, 1, 124, 132), 1.0);
        assert_eq!(at(&r, 0, 124, 132), 0.6);
        assert_eq!(r.iter().filter(|&&v| v != 0.0).count(), 8);
    }

    #[test]
    fn bin_is_the_exact_floor_at_every_edge() {
        let mut vals = vec![-1e-30f32, 1e-30, -1e-45, 1e-45, -0.0, 0.0, f32::MIN_POSITIVE, -f32::MIN_POSITIVE];
        for k in -128..=128 {
            let e = k as f32 / 4.0;
            vals.extend([e, e.next_up(), e.next_down()]);
        }
        for v in vals.into_iter().filter(|v| (-32.0..=32.0).contains(v)) {
            let want = ((v as f64 * 4.0).floor() as i64 + 128).clamp(0, 255) as usize;
            assert_eq!(bin(v), want, "{v:e}");
        }
        // Anything else still lands in range (the caller drops it).
        for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 32.5, -40.0] {
            assert!(bin(v) < 256);
        }
    }

    #[test]
    fn more_points_than_a_chunk() {
        // 10,000 points (over the 4096-point chunk) in one cell: clipped at 5.
        let pts = vec![[1.0f32, 1.0, 1.0]; 10_000];
        let r = rasterize(&pack(&pts), 3, [0, 1, 2], false).unwrap();
        assert_eq!(r[132 * 256 + 132], 1.0);
        assert_eq!(r.iter().filter(|&&v| v != 0.0).count(), 1);
    }

    #[test]
    fn stride_and_offsets() {
        // Records of 5 floats (intensity, ring, z, x, y): offsets pick x, y, z anywhere in the record.
        let recs: Vec<f32> = vec![0.5, 7.0, 1.0, 2.0, -3.0, 0.1, 3.0, 1.0, -8.0, 4.0];
        let data: Vec<u8> = recs.iter().flat_map(|v| v.to_le_bytes()).collect();
        let r = rasterize(&data, 5, [3, 4, 2], false).unwrap();
        assert_eq!(r[(8 + 128) * 256 + 116], 0.2);
        assert_eq!(r[(128 - 32) * 256 + 144], 0.2);
    }

    #[test]
    fn invalid_sweeps_are_violations() {
        let cfg = FeatureConfig { max_lidar_points: 2, ..Default::default() };
        let check = |pc: LidarPointCloud, field: &str, needle: &str| {
            let mut v = Violations::new();
            assert!(lidar_feature(&pc, &cfg, &mut v).is_none());
            assert_eq!(v.0.len(), 1, "{:?}", v.0);
            assert_eq!(v.0[0].field, field);
            assert!(v.0[0].description.contains(needle), "{}", v.0[0].description);
        };
        let pc = |data: Vec<u8>, stride, xyz| LidarPointCloud {
            data: Bytes::from(data),
            stride_floats: stride,
            xyz_offsets: xyz,
        };
        check(pc(vec![0; 24], 2, [0, 1, 1]), "lidar.layout", "at least 3");
        check(pc(vec![0; 24], 0, [0, 1, 2]), "lidar.layout", "at least 3");
        check(pc(vec![0; 24], 3, [0, 1, 3]), "lidar.layout", "offset 3");
        check(pc(vec![0; 13], 3, [0, 1, 2]), "lidar.points", "not a multiple");
        check(pc(vec![0; 36], 3, [0, 1, 2]), "lidar.points", "3 points is more than the limit of 2");
        check(pc(pack(&[[1.0, 1.0, 1.0], [0.0, f32::NAN, 1.0]]), 3, [0, 1, 2]), "lidar.points", "point 1");
        check(pc(pack(&[[f32::INFINITY, 1.0, 1.0]]), 3, [0, 1, 2]), "lidar.points", "non-finite");
        // An empty sweep is valid: an empty raster.
        let mut v = Violations::new();
        let r = lidar_feature(&pc(vec![], 3, [0, 1, 2]), &cfg, &mut v).unwrap();
        assert!(v.is_empty() && r.iter().all(|&x| x == 0.0));
    }
}
