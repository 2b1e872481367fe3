#!/usr/bin/env python3
"""PDMS, DAC and NC by layout for one or more `drama eval --per-scene` files of the same scene set.

    python3 tools/by_layout.py DIR run4.json run5.json [...]

DIR is the `drama synth` directory the evaluations ran on; its index.json gives each scene's layout (curve,
straight, intersection-left/-right/-straight). Standard library only.
"""

import json
import os
import sys

REQUEST_SUFFIX = ".request.json"


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    data, files = sys.argv[1], sys.argv[2:]
    layout = {s["name"]: s["layout"] for s in json.load(open(os.path.join(data, "index.json")))["scenes"]}
    runs = []
    for f in files:
        rows = {}
        for r in json.load(open(f)):
            name = r["scene"][: -len(REQUEST_SUFFIX)] if r["scene"].endswith(REQUEST_SUFFIX) else r["scene"]
            if name not in layout:
                sys.exit(f"{f}: scene {name} is not in {data}/index.json")
            rows[name] = r["result"]
        runs.append(rows)
    keys = ("score", "drivable_area_compliance", "no_at_fault_collisions")
    print("PDMS / DAC / NC by layout; columns:", ", ".join(files))
    for lay in sorted(set(layout.values())) + ["all"]:
        cells = []
        for rows in runs:
            sel = [r for n, r in rows.items() if lay == "all" or layout[n] == lay]
            cells.append(" / ".join(f"{sum(r[k] for r in sel) / max(len(sel), 1):.2f}" for k in keys))
        n = sum(1 for n in runs[0] if lay == "all" or layout[n] == lay)
        print(f"{lay:22} ({n:3}) " + " | ".join(cells))


if __name__ == "__main__":
    main()
