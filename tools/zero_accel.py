#!/usr/bin/env python3
"""Copies a scene set with the network's view of the ego's acceleration set to zero.

    python3 tools/zero_accel.py data/fval8 data/fval8z

Every `*.request.json` of SRC is written to DST with `scene.ego.acceleration` = (0, 0), the status a client
sends when it has no acceleration (as the NAVSIM case files do). The scoring part (`scene.scoring.egoState`,
which the PDM simulation starts from) keeps the true values, so the same plan scores the same; only what the
network reads changes. `drama eval --data DST` then shows how much of a model's PDMS comes from the
acceleration rather than from the sensors. Standard library only.
"""

import glob
import json
import os
import sys


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    src, dst = sys.argv[1:]
    files = sorted(glob.glob(os.path.join(src, "*.request.json")))
    if not files:
        sys.exit(f"no *.request.json in {src}")
    os.makedirs(dst, exist_ok=True)
    for f in files:
        with open(f) as fh:
            req = json.load(fh)
        req["scene"]["ego"]["acceleration"] = {"x": 0.0, "y": 0.0}
        with open(os.path.join(dst, os.path.basename(f)), "w") as fh:
            json.dump(req, fh)
    print(f"{len(files)} requests written to {dst} with a zero acceleration")


if __name__ == "__main__":
    main()
