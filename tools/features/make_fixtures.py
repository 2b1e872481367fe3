#!/usr/bin/env python3
"""Regenerates the reference values in tests/data/features/ for src/features (run from the repo root).

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install opencv-python-headless numpy pillow
    /tmp/venv/bin/python tools/features/make_fixtures.py

The camera cases rebuild NAVSIM's TransFuser camera feature (transfuser_features.py: _get_camera_feature) with
numpy slicing + cv2.resize on synthetic images that the Rust tests regenerate bit for bit from the same integer
hash (`synth_image` below and `synth_image` in src/features/camera.rs), so only the outputs are checked in.
The LiDAR case runs NAVSIM's _get_lidar_feature (np.histogramdd with 257 edges, clip at 5, / 5) on points
that sit on bin edges, outside the range and at the height thresholds, stored as packed little-endian f32.
The JPEG case is a small 4:2:0 JPEG written by PIL with the RGB that PIL decodes from it (NAVSIM loads its
camera images with PIL, i.e. libjpeg-turbo with ISLOW IDCT and fancy upsampling).
Tests never run Python: they read these files.
"""
import json
import os
import sys

import cv2
import numpy as np

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests", "data", "features")
M32 = np.uint64(0xFFFFFFFF)


def synth_image(width, height, seed, kind):
    """uint8 HxWx3 RGB. kind 'noise': an integer hash of (index, seed); 'smooth': gradients plus a little hash."""
    i = np.arange(width * height * 3, dtype=np.uint64)
    h = (i * np.uint64(0x9E3779B1) + np.uint64(seed) * np.uint64(0x85EBCA77)) & M32
    h ^= h >> np.uint64(15)
    h = (h * np.uint64(0x2C1B3C6D)) & M32
    h ^= h >> np.uint64(12)
    h = (h * np.uint64(0x297A2D39)) & M32
    h ^= h >> np.uint64(15)
    if kind == "noise":
        v = (h >> np.uint64(24)).astype(np.uint8)
    else:
        x = (i // np.uint64(3)) % np.uint64(width)
        y = (i // np.uint64(3)) // np.uint64(width)
        c = i % np.uint64(3)
        v = ((x * np.uint64(3) + y * np.uint64(2) + c * np.uint64(85) + np.uint64(seed) * np.uint64(40)
              + (h >> np.uint64(29))) % np.uint64(256)).astype(np.uint8)
    return v.reshape(height, width, 3)


def crops(width, height):
    # The same proportions as NAVSIM's 28 of 1080 rows and 416 of 1920 columns, rounded half up.
    return (height * 28 + 540) // 1080, (width * 416 + 960) // 1920


def navsim_camera(l0, f0, r0):
    h, w = f0.shape[:2]
    top, side = crops(w, h)
    l = l0[top:h - top, side:w - side]
    f = f0[top:h - top]
    r = r0[top:h - top, side:w - side]
    stitched = np.concatenate([l, f, r], axis=1)
    return cv2.resize(stitched, (1024, 256))  # INTER_LINEAR, uint8


def fnv1a64(data):
    h = 0xCBF29CE484222325
    for b in data:
        h ^= b
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def fnv1a64_np(arr):
    # Vectorising FNV is awkward; 786 KB in pure Python takes ~0.5 s, fine.
    return fnv1a64(arr.tobytes())


def camera_cases():
    cases = [
        # name, width, height, kind, seeds (l0, f0, r0)
        ("full_noise", 1920, 1080, "noise", (1, 2, 3)),
        ("full_smooth", 1920, 1080, "smooth", (4, 5, 6)),
        ("hd720_noise", 1280, 720, "noise", (7, 8, 9)),
        ("half_noise", 960, 540, "noise", (10, 11, 12)),
        ("small_upscale_noise", 200, 90, "noise", (13, 14, 15)),
    ]
    rows = [0, 1, 128, 255]  # full rows checked byte by byte; the hash covers the whole output
    meta = []
    blob = bytearray()
    for name, w, h, kind, seeds in cases:
        imgs = [synth_image(w, h, s, kind) for s in seeds]
        out = navsim_camera(*imgs)
        assert out.shape == (256, 1024, 3) and out.dtype == np.uint8
        offset = len(blob)
        for r in rows:
            blob += out[r].tobytes()
        meta.append({"name": name, "width": w, "height": h, "kind": kind, "seeds": list(seeds),
                     "crop_top_side": list(crops(w, h)), "rows": rows, "rows_offset": offset,
                     "fnv1a64": "%016x" % fnv1a64_np(out)})
    with open(os.path.join(OUT, "camera_rows.bin"), "wb") as f:
        f.write(bytes(blob))
    # One tiny case in full, to read by eye and to pin the hash itself: 3 cameras 16x9 upscaled.
    tiny = [synth_image(16, 9, s, "noise") for s in (21, 22, 23)]
    tiny_out = navsim_camera(*tiny)
    with open(os.path.join(OUT, "camera_meta.json"), "w") as f:
        json.dump({"opencv": cv2.__version__, "numpy": np.__version__, "cases": meta,
                   "first_pixels_tiny_16x9": tiny_out[0, :8].tolist(),
                   "tiny_16x9_fnv1a64": "%016x" % fnv1a64_np(tiny_out)}, f, indent=1)


def lidar_case():
    rng = np.random.default_rng(20261214)
    pts = []
    # Random points, in and out of range, all heights.
    n = 2000
    pts.append(np.stack([rng.uniform(-40, 40, n), rng.uniform(-40, 40, n), rng.uniform(-1, 3, n)], 1))
    # Every bin edge along x and along y (incl. -32 and +32, the last bin's closed right edge), z above.
    e = np.linspace(-32, 32, 257)
    pts.append(np.stack([e, np.full_like(e, 0.1), np.full_like(e, 1.0)], 1))
    pts.append(np.stack([np.full_like(e, -7.3), e, np.full_like(e, 1.0)], 1))
    pts.append(np.stack([e, e, np.full_like(e, 0.5)], 1))
    # Just outside the range and just inside (f32 neighbours of +-32).
    f32 = np.float32
    out_in = [np.nextafter(f32(32), f32(100)), np.nextafter(f32(-32), f32(-100)),
              np.nextafter(f32(32), f32(0)), np.nextafter(f32(-32), f32(0)), f32(40), f32(-1000)]
    for v in out_in:
        pts.append(np.array([[v, 3.0, 1.0], [3.0, v, 1.0], [v, v, 1.0]]))
    # Tiny values around the central edge 0 (a naive (x + 32) * 4 would round -1e-30 into bin 128).
    pts.append(np.array([[-1e-30, -1e-30, 1.0], [1e-30, 1e-30, 1.0], [-1e-7, 5.0, 1.0], [0.0, -0.0, 1.0]]))
    # Heights: 100 dropped, just below kept; 0.2 (as f32) ground; next f32 above 0.2 is above; negative ground.
    zs = [100.0, np.nextafter(f32(100), f32(0)), 150.0, f32(0.2), np.nextafter(f32(0.2), f32(1)),
          np.nextafter(f32(0.2), f32(0)), -3.0, 0.0]
    for k, z in enumerate(zs):
        pts.append(np.array([[10.1 + k, -10.1, z]]))
    # Clipping: 7 points in one cell above, 3 in another, 12 in one ground cell.
    pts.append(np.tile([[5.1, 5.1, 1.0]], (7, 1)))
    pts.append(np.tile([[-5.1, 5.1, 1.0]], (3, 1)))
    pts.append(np.tile([[-20.9, 30.9, 0.0]], (12, 1)))
    pc = np.concatenate(pts).astype(np.float32)
    pc.tofile(os.path.join(OUT, "lidar_points_f32le.bin"))

    # NAVSIM transfuser_features.py: _get_lidar_feature, verbatim logic with TransfuserConfig's values.
    def splat_points(point_cloud):
        xbins = np.linspace(-32, 32, (32 - -32) * int(4.0) + 1)
        ybins = np.linspace(-32, 32, (32 - -32) * int(4.0) + 1)
        hist = np.histogramdd(point_cloud[:, :2], bins=(xbins, ybins))[0]
        hist[hist > 5] = 5
        return hist / 5

    lidar_pc = pc[pc[..., 2] < 100.0]
    below = lidar_pc[lidar_pc[..., 2] <= 0.2]
    above = lidar_pc[lidar_pc[..., 2] > 0.2]
    feats = np.stack([splat_points(below), splat_points(above)], axis=-1)
    feats = np.transpose(feats, (2, 0, 1)).astype(np.float32)  # [2 (ground, above), 256 (x), 256 (y)]
    cells = []
    for ch in range(2):
        ix, iy = np.nonzero(feats[ch])
        cells.append([[int(a), int(b), int(round(float(feats[ch, a, b]) * 5))] for a, b in zip(ix, iy)])
    with open(os.path.join(OUT, "lidar_expected.json"), "w") as f:
        json.dump({"numpy": np.__version__, "num_points": int(pc.shape[0]), "stride_floats": 3,
                   "note": "cells [x_bin, y_bin, clipped count] per channel; channel 0 ground (z <= 0.2), 1 above",
                   "ground": cells[0], "above": cells[1],
                   "sum_above": float(feats[1].sum()), "sum_ground": float(feats[0].sum())}, f)


def jpeg_case():
    import io

    from PIL import Image

    w, h = 72, 40  # not a multiple of the 16x16 MCU, to cover the edge blocks
    img = synth_image(w, h, 31, "smooth")
    for kw, name in [(dict(quality=85), "jpeg_420_72x40"), (dict(quality=90, progressive=True), "jpeg_prog_72x40")]:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, "JPEG", **kw)
        with open(os.path.join(OUT, name + ".jpg"), "wb") as f:
            f.write(buf.getvalue())
        rgb = np.array(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
        assert rgb.shape == (h, w, 3)
        rgb.tofile(os.path.join(OUT, name + ".pil.rgb"))


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    camera_cases()
    lidar_case()
    jpeg_case()
    print("wrote", sorted(os.listdir(OUT)), file=sys.stderr)
