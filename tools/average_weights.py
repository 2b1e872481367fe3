#!/usr/bin/env python3
"""The element-wise mean of several weight files of the same network (a "model soup").

    python3 tools/average_weights.py OUT.safetensors A.safetensors B.safetensors [...]

Floating-point tensors are averaged in float64 and stored in their own dtype; integer tensors (BatchNorm's
`num_batches_tracked`) are taken from the first file. Every file must hold the same names and shapes. Needs
numpy and safetensors (PyPI); not used by the build or the tests.
"""

import sys

import numpy as np
from safetensors.numpy import load_file, save_file


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    out, *inputs = sys.argv[1:]
    files = [load_file(f) for f in inputs]
    names = set(files[0])
    for f, w in zip(inputs[1:], files[1:]):
        if set(w) != names:
            sys.exit(f"{f} does not hold the same tensors as {inputs[0]}")
    mean = {}
    for k in sorted(names):
        parts = [w[k] for w in files]
        if any(p.shape != parts[0].shape for p in parts):
            sys.exit(f"{k}: shapes differ")
        if parts[0].dtype.kind == "f":
            mean[k] = (sum(p.astype(np.float64) for p in parts) / len(parts)).astype(parts[0].dtype)
        else:
            mean[k] = parts[0]
    save_file(mean, out)
    same = sum(all(np.array_equal(files[0][k], w[k]) for w in files[1:]) for k in names)
    print(f"{len(names)} tensors averaged into {out} ({same} identical in every file)")


if __name__ == "__main__":
    main()
