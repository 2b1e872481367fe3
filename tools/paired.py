#!/usr/bin/env python3
"""Paired PDMS difference between two `drama eval --per-scene` files of the same scene set.

    python3 tools/paired.py base.json new.json [more_base.json more_new.json ...]

Prints, per pair and pooled over all pairs, the number of scenes, the mean of (new - base) and its standard
error (sample standard deviation of the per-scene differences over sqrt(n)). Two models scored on the same
scenes share part of their per-scene variance, so the paired error is what a ship rule should be read
against: runs 5 and 6 on the 300 scenes of seed 8 differ by 0.008 with a paired error of 0.016, while either
mean alone has an error of 0.022. Standard library only.
"""

import json
import math
import sys


def scores(path):
    return {r["scene"]: r["result"]["score"] for r in json.load(open(path))}


def summary(diffs):
    n = len(diffs)
    mean = sum(diffs) / n
    var = sum((d - mean) ** 2 for d in diffs) / (n - 1) if n > 1 else 0.0
    return n, mean, math.sqrt(var / n)


def main():
    args = sys.argv[1:]
    if len(args) < 2 or len(args) % 2:
        sys.exit(__doc__)
    pooled = []
    for base_path, new_path in zip(args[::2], args[1::2]):
        base, new = scores(base_path), scores(new_path)
        if set(base) != set(new):
            sys.exit(f"{base_path} and {new_path} do not hold the same scenes")
        diffs = [new[k] - base[k] for k in sorted(base)]
        pooled += diffs
        n, mean, se = summary(diffs)
        print(f"{new_path} - {base_path}: {n} scenes, mean {mean:+.4f}, SE {se:.4f}")
    if len(args) > 2:
        n, mean, se = summary(pooled)
        print(f"pooled: {n} scenes, mean {mean:+.4f}, SE {se:.4f}")


if __name__ == "__main__":
    main()
