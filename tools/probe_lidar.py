"""Ridge probe of the raw LiDAR raster for the expert's final lateral offset.

Usage: python tools/probe_lidar.py TRAIN_DIR HELD_OUT_DIR [POOL]

Reads `lidar_feature` and `trajectory` from each `*.sample.safetensors` that `drama synth` wrote, pools the
256 x 256 raster by POOL (default 8, so 32 x 32), fits ridge regressions on the training samples and prints the
correlation of the prediction with the final `y` on both sets (numpy and safetensors from the package index).
"""
import glob
import sys

import numpy as np
from safetensors import safe_open


def load(files, k):
    xs, ys = [], []
    for f in files:
        with safe_open(f, "np") as g:
            raster = g.get_tensor("lidar_feature")[0, 0]
            traj = g.get_tensor("trajectory")[0]
        xs.append(raster.reshape(256 // k, k, 256 // k, k).mean((1, 3)).ravel())
        ys.append(traj[-1, 1])
    return np.array(xs), np.array(ys)


def main():
    train_dir, held_dir = sys.argv[1], sys.argv[2]
    k = int(sys.argv[3]) if len(sys.argv) > 3 else 8
    xt, yt = load(sorted(glob.glob(f"{train_dir}/*.sample.safetensors")), k)
    xv, yv = load(sorted(glob.glob(f"{held_dir}/*.sample.safetensors")), k)
    mu, sd = xt.mean(0), xt.std(0) + 1e-6
    zt, zv = (xt - mu) / sd, (xv - mu) / sd
    for alpha in [10, 100, 1000, 10000]:
        w = np.linalg.solve(zt.T @ zt + alpha * np.eye(zt.shape[1]), zt.T @ (yt - yt.mean()))
        pv, pt = zv @ w + yt.mean(), zt @ w + yt.mean()
        print(
            "lidar %dx%d ridge %6d: final-y corr held out %.2f, training %.2f"
            % (256 // k, 256 // k, alpha, np.corrcoef(pv, yv)[0, 1], np.corrcoef(pt, yt)[0, 1])
        )


if __name__ == "__main__":
    main()
