"""Draws shapes with OpenCV exactly as NAVSIM's TransfuserTargetBuilder does, for the raster test.

Reads JSON from stdin: {"width": W, "height": H, "shapes": [{"kind": "fill" | "polyline", "pts": [[x, y], ...]}]}
and prints, for each shape drawn alone on a zeroed uint8 mask, the flat indices (row * W + column) of the set
pixels: cv2.fillPoly(mask, [pts], color=255) or cv2.polylines(mask, [pts], isClosed=False, color=255,
thickness=2), with the points as an int32 array of shape (-1, 1, 2), as NAVSIM passes them.
"""

import json
import sys

import cv2
import numpy as np


def main() -> None:
    job = json.load(sys.stdin)
    w, h = job["width"], job["height"]
    out = []
    for shape in job["shapes"]:
        mask = np.zeros((h, w), dtype=np.uint8)
        pts = np.array(shape["pts"], dtype=np.int32).reshape((-1, 1, 2))
        if shape["kind"] == "fill":
            cv2.fillPoly(mask, [pts], color=255)
        else:
            cv2.polylines(mask, [pts], isClosed=False, color=255, thickness=2)
        out.append(np.flatnonzero(mask).tolist())
    json.dump({"opencv": cv2.__version__, "masks": out}, sys.stdout)


if __name__ == "__main__":
    main()
