#!/usr/bin/env python3
"""Writes tests/data/cv2_raster_cases.json: OpenCV (opencv-python-headless, as installed with
nuscenes-devkit==1.2.0) drawing results that the Rust canvas must reproduce.

Usage: python crates/calico-data/tools/gen_cv2_cases.py > crates/calico-data/tests/data/cv2_raster_cases.json
Cases: 60 `cv2.polylines(.., False, 1, 2)` (the devkit's divider call) and 60 `cv2.fillPoly(.., 1)` with
vertices inside the 50x50 canvas, 60 with vertices outside it. Masks are packed bits, row major, as hex.
"""
import json

import cv2
import numpy as np

rng = np.random.default_rng(2024)
W = H = 50


def pack(mask):
    return np.packbits(mask.flatten()).tobytes().hex()


cases = {"opencv": cv2.__version__, "width": W, "height": H, "lines": [], "polys_inside": [], "polys_outside": []}
for _ in range(60):
    pts = rng.integers(-10, 60, size=(rng.integers(2, 6), 2)).astype(np.int32)
    m = np.zeros((H, W), np.uint8)
    cv2.polylines(m, [pts], False, 1, 2)
    cases["lines"].append({"points": pts.tolist(), "mask": pack(m)})
for key, (lo, hi) in [("polys_inside", (0, 49)), ("polys_outside", (-15, 65))]:
    for _ in range(60):
        contours = [rng.integers(lo, hi, size=(rng.integers(3, 8), 2)).astype(np.int32)
                    for _ in range(rng.integers(1, 3))]
        m = np.zeros((H, W), np.uint8)
        cv2.fillPoly(m, contours, 1)
        cases[key].append({"contours": [c.tolist() for c in contours], "mask": pack(m)})
print(json.dumps(cases))
