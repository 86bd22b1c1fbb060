"""Runs the official Waymo detection metrics op on cases written by tests/waymo_metrics.rs.

Usage: python waymo_metrics_oracle.py cases.json

cases.json: a list of cases, each {"gt": [...], "pred": [...]} with boxes
  {"frame": int, "box": [cx, cy, cz, length, width, height, heading], "type": 1..4,
   "score": float (pred), "nlz": bool (pred), "difficulty": 0..2 (gt), "points": int (gt)}.
The only thing done here besides calling `py_metrics_ops.detection_metrics` is the ground-truth preparation of
the official command-line tool (compute_detection_metrics_main.cc): drop boxes with <= 0 points and give an
UNKNOWN level LEVEL_2 at <= 5 points, LEVEL_1 otherwise. The config is that tool's OBJECT_TYPE breakdown.
Prints one JSON list: per case, rows {"shard", "level", "ap", "aph", "precision", "recall", "tps", "fps", "fns",
"precision_ha"} as the op returns them.
"""
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from waymo_open_dataset import label_pb2  # noqa: E402
from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: E402
from waymo_open_dataset.protos import breakdown_pb2, metrics_pb2  # noqa: E402


def config():
    c = metrics_pb2.Config()
    c.breakdown_generator_ids.append(breakdown_pb2.Breakdown.OBJECT_TYPE)
    d = c.difficulties.add()
    d.levels.append(label_pb2.Label.LEVEL_1)
    d.levels.append(label_pb2.Label.LEVEL_2)
    c.matcher_type = metrics_pb2.MatcherProto.TYPE_HUNGARIAN
    c.iou_thresholds.extend([0.0, 0.7, 0.5, 0.5, 0.5])
    c.box_type = label_pb2.Label.Box.TYPE_3D
    for i in range(100):
        c.score_cutoffs.append(i * 0.01)
    c.score_cutoffs.append(1.0)
    return c.SerializeToString()


def prepared_gt(gts):
    out = []
    for g in gts:
        if g["points"] <= 0:
            continue
        level = g["difficulty"]
        if level == 0:
            level = 2 if g["points"] <= 5 else 1
        out.append(dict(g, difficulty=level))
    return out


def run(case, cfg):
    gts = prepared_gt(case["gt"])
    preds = case["pred"]
    f32 = lambda rows: np.array(rows, np.float32).reshape(-1, 7)  # noqa: E731
    out = py_metrics_ops.detection_metrics(
        prediction_bbox=f32([p["box"] for p in preds]),
        prediction_type=np.array([p["type"] for p in preds], np.uint8),
        prediction_score=np.array([p["score"] for p in preds], np.float32),
        prediction_frame_id=np.array([p["frame"] for p in preds], np.int64),
        prediction_overlap_nlz=np.array([p["nlz"] for p in preds], bool),
        ground_truth_bbox=f32([g["box"] for g in gts]),
        ground_truth_type=np.array([g["type"] for g in gts], np.uint8),
        ground_truth_frame_id=np.array([g["frame"] for g in gts], np.int64),
        ground_truth_difficulty=np.array([g["difficulty"] for g in gts], np.uint8),
        config=cfg,
    )
    ap = out.average_precision.numpy()
    aph = out.average_precision_ha_weighted.numpy()
    pr = out.precision_recall.numpy()
    pr_ha = out.precision_recall_ha_weighted.numpy()
    rows = []
    for i, (gen, shard, level) in enumerate(out.breakdown.numpy().tolist()):
        rows.append(
            {
                "generator": gen,
                "shard": shard,
                "level": level,
                "ap": float(ap[i]),
                "aph": float(aph[i]),
                "precision": pr[i, :, 0].astype(float).tolist(),
                "recall": pr[i, :, 1].astype(float).tolist(),
                "tps": pr[i, :, 2].astype(float).tolist(),
                "fps": pr[i, :, 3].astype(float).tolist(),
                "fns": pr[i, :, 4].astype(float).tolist(),
                "precision_ha": pr_ha[i, :, 0].astype(float).tolist(),
            }
        )
    return rows


def main():
    with open(sys.argv[1]) as f:
        cases = json.load(f)
    cfg = config()
    print(json.dumps([run(c, cfg) for c in cases]))


if __name__ == "__main__":
    tf.config.set_visible_devices([], "GPU")
    main()
