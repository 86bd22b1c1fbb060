#!/usr/bin/env python3
"""scikit-learn DBSCAN oracle for calico-cluster's opt-in exactness test (tests/sklearn.rs).

usage: sklearn_oracle.py POINTS_F32_XYZ DIMS EPS MIN_SAMPLES LABELS_OUT_I32 CORE_OUT_U8
Points are little-endian float32 triples; the first DIMS coordinates are clustered, as float64 (so distances
are computed on the exact float32 values).
"""
import sys

import numpy as np
from sklearn.cluster import DBSCAN

path, dims, eps, min_samples, labels_out, core_out = sys.argv[1:7]
X = np.fromfile(path, dtype=np.float32).reshape(-1, 3)[:, : int(dims)].astype(np.float64)
est = DBSCAN(eps=float(eps), min_samples=int(min_samples), algorithm="kd_tree").fit(X)
est.labels_.astype(np.int32).tofile(labels_out)
core = np.zeros(len(X), dtype=np.uint8)
core[est.core_sample_indices_] = 1
core.tofile(core_out)
