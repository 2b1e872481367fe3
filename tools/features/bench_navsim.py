#!/usr/bin/env python3
"""The Python side of `drama bench features`: NAVSIM's TransFuser feature code path (PIL decode as NAVSIM's
dataloader does, transfuser_features.py: _get_camera_feature / _get_lidar_feature) on one core, on the same
scene the Rust benchmark generates, and a bit-for-bit comparison of the two outputs.

    # write the scene with features::bench::dump(dir) (e.g. via the `drama bench features` command), then
    OMP_NUM_THREADS=1 python tools/features/bench_navsim.py /tmp/featbench [iterations]

Needs numpy, opencv-python-headless and pillow; no torch (ToTensor is `/ 255` on a CHW float32 array).
"""
import os
import sys
import time

import cv2
import numpy as np
from PIL import Image

cv2.setNumThreads(1)


def camera_feature(paths):
    t0 = time.perf_counter()
    l0, f0, r0 = (np.array(Image.open(p)) for p in paths)
    t1 = time.perf_counter()
    l0 = l0[28:-28, 416:-416]
    f0 = f0[28:-28]
    r0 = r0[28:-28, 416:-416]
    stitched = np.concatenate([l0, f0, r0], axis=1)
    resized = cv2.resize(stitched, (1024, 256))
    tensor = np.ascontiguousarray(resized.transpose(2, 0, 1)).astype(np.float32) / np.float32(255)
    t2 = time.perf_counter()
    return tensor, t1 - t0, t2 - t1


def lidar_feature(pc):
    t0 = time.perf_counter()
    lidar_pc = pc[pc[..., 2] < 100]
    above = lidar_pc[lidar_pc[..., 2] > 0.2]
    xbins = np.linspace(-32, 32, 257)
    hist = np.histogramdd(above[:, :2], bins=(xbins, xbins))[0]
    hist[hist > 5] = 5
    feat = (hist / 5)[None].astype(np.float32)
    return feat, time.perf_counter() - t0


def main():
    d = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    paths = [os.path.join(d, f"cam_{c}.jpg") for c in ("l0", "f0", "r0")]
    raw = np.fromfile(os.path.join(d, "lidar_f32le_stride6.bin"), dtype="<f4").reshape(-1, 6)
    pc = np.ascontiguousarray(raw[:, :3])  # NAVSIM: lidar_pc[LidarIndex.POSITION].T
    times = []
    for _ in range(n + 1):
        cam, td, tr = camera_feature(paths)
        lid, tl = lidar_feature(pc)
        times.append((td, tr, tl))
    times = np.array(times[1:]) * 1e3
    med = np.median(times, axis=0)
    print(f"python ms/scene (median of {n}): decode {med[0]:.2f}  stitch+resize {med[1]:.2f}  lidar {med[2]:.2f}"
          f"  total {med.sum():.2f}")
    rust_cam = os.path.join(d, "camera_feature_f32.bin")
    if os.path.exists(rust_cam):
        rc = np.fromfile(rust_cam, dtype="<f4").reshape(3, 256, 1024)
        rl = np.fromfile(os.path.join(d, "lidar_feature_f32.bin"), dtype="<f4").reshape(1, 256, 256)
        print("camera feature identical:", bool(np.array_equal(rc, cam)), "max abs diff", float(np.abs(rc - cam).max()))
        print("lidar feature identical:", bool(np.array_equal(rl, lid)))


if __name__ == "__main__":
    main()
