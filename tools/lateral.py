#!/usr/bin/env python3
"""How far a planner's plans turn where the ego is already turning.

    drama eval --data DIR [planner options] --per-scene per_scene.json
    python3 tools/lateral.py per_scene.json DIR [--min-ay 0.05]

On the scenes whose lateral acceleration |a_y| exceeds --min-ay (curves: `drama synth` sets a_y from the
route's curvature, and to exactly 0 on straight roads and before a junction), it fits the final `y` (the 8th
pose, 4 s ahead) as slope * a_y by least squares, for the plans of the per-scene file and for the expert (the
`trajectory` target of DIR's `<scene>.sample.safetensors`), and prints the slope, the correlation of the final
`y` with a_y, and the mean |plan y - expert y|. Standard library only.
"""

import argparse
import json
import math
import os
import struct
import sys

REQUEST_SUFFIX = ".request.json"
SAMPLE_SUFFIX = ".sample.safetensors"


def expert_final_y(path):
    """The final pose's y of the `trajectory` tensor ([1, 8, 3], F32) of a safetensors file."""
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        t = header["trajectory"]
        if t["dtype"] != "F32" or t["shape"][-1] != 3:
            raise ValueError(f"{path}: trajectory is {t['dtype']} {t['shape']}, expected F32 [.., 3]")
        start, end = t["data_offsets"]
        f.seek(8 + n + start)
        values = struct.unpack(f"<{(end - start) // 4}f", f.read(end - start))
    return values[-2]


def fit(xs, ys):
    """Least-squares slope through the origin and Pearson correlation of ys on xs."""
    slope = sum(x * y for x, y in zip(xs, ys)) / sum(x * x for x in xs)
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys))
    sxx = sum((x - mx) ** 2 for x in xs)
    syy = sum((y - my) ** 2 for y in ys)
    corr = sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else float("nan")
    return slope, corr


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("per_scene", help="the JSON file of drama eval --per-scene")
    ap.add_argument("data", help="the scene directory the evaluation ran on (with its .sample.safetensors)")
    ap.add_argument("--min-ay", type=float, default=0.05, help="|a_y| above which a scene counts (m/s^2)")
    a = ap.parse_args()
    rows = json.load(open(a.per_scene))
    ay, plan_y, expert_y = [], [], []
    for r in rows:
        acc = r["status"]["acceleration"][1]
        if abs(acc) <= a.min_ay or r["plan"] is None:
            continue
        stem = r["scene"][: -len(REQUEST_SUFFIX)] if r["scene"].endswith(REQUEST_SUFFIX) else r["scene"]
        ay.append(acc)
        plan_y.append(r["plan"][-1][1])
        expert_y.append(expert_final_y(os.path.join(a.data, stem + SAMPLE_SUFFIX)))
    if len(ay) < 2:
        sys.exit(f"only {len(ay)} of {len(rows)} scenes have |a_y| > {a.min_ay}")
    ps, pc = fit(ay, plan_y)
    es, ec = fit(ay, expert_y)
    err = sum(abs(p - e) for p, e in zip(plan_y, expert_y)) / len(ay)
    print(f"{len(ay)} of {len(rows)} scenes with |a_y| > {a.min_ay} m/s^2")
    print(f"{'':8} {'slope':>8} {'corr':>6} {'mean |y|':>9}")
    print(f"{'expert':8} {es:8.3f} {ec:6.2f} {sum(map(abs, expert_y)) / len(ay):9.2f}")
    print(f"{'plan':8} {ps:8.3f} {pc:6.2f} {sum(map(abs, plan_y)) / len(ay):9.2f}")
    print(f"mean |plan y - expert y| {err:.2f} m")


if __name__ == "__main__":
    main()
