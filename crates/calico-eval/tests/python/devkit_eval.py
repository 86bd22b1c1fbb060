#!/usr/bin/env python3
"""nuscenes-devkit 1.2.0 DetectionEval as the oracle for calico-eval.

Usage: devkit_eval.py DATAROOT VERSION SPLIT RESULTS OUTDIR
Runs DetectionEval(...).main(plot_examples=0, render_curves=False) and prints one JSON object on stdout:
mean_ap, nd_score, tp_errors, label_aps, mean_dist_aps, label_tp_errors (NaN written as null), and the wall
times of the constructor (loading + filtering) and of main() (the metrics), in seconds.
"""
import contextlib
import io
import json
import math
import sys
import time

from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval


def clean(x):
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, float) and math.isnan(x):
        return None
    return x


def main():
    dataroot, version, split, results, outdir = sys.argv[1:6]
    quiet = io.StringIO()
    with contextlib.redirect_stdout(quiet):
        t0 = time.perf_counter()
        nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
        t1 = time.perf_counter()
        ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), results, split, outdir, verbose=True)
        t2 = time.perf_counter()
        summary = ev.main(plot_examples=0, render_curves=False)
        t3 = time.perf_counter()
    counts = [line for line in quiet.getvalue().splitlines() if line.startswith("=>")]
    out = {
        "mean_ap": summary["mean_ap"],
        "nd_score": summary["nd_score"],
        "tp_errors": summary["tp_errors"],
        "label_aps": summary["label_aps"],
        "mean_dist_aps": summary["mean_dist_aps"],
        "label_tp_errors": summary["label_tp_errors"],
        "filter_counts": counts,
        "time_open_s": t1 - t0,
        "time_load_filter_s": t2 - t1,
        "time_main_s": t3 - t2,
    }
    print(json.dumps(clean(out)))


if __name__ == "__main__":
    main()
