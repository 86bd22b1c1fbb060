#!/usr/bin/env python3
"""Side-by-side reader timing: calico-data vs nuscenes-devkit, same dataset, same run, interleaved.

Usage (from the workspace root, with nuscenes-devkit==1.2.0 in the interpreter's environment):
    python crates/calico-data/tools/bench_reader.py DATAROOT VERSION CALICO_BENCH_BINARY [ROUNDS]
The devkit side does per keyframe what `NuScenes::load(.., LoadOptions::nuscenes())` does: the 10-sweep
`LidarPointCloud.from_file_multisweep(min_distance=1.0)`, the 6 camera JPEGs decoded to RGB arrays with PIL,
and the LiDAR-frame boxes (`get_sample_data`) with `box_velocity`. The calico side runs the bench_reader example
(rayon default threads and RAYON_NUM_THREADS=1). Prints one JSON object with the medians (ms per keyframe).
"""
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
from PIL import Image

from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def devkit_load(nusc, sample):
    pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10,
                                                     min_distance=1.0)
    images = []
    for cam in CAMS:
        sd = nusc.get("sample_data", sample["data"][cam])
        images.append(np.asarray(Image.open(os.path.join(nusc.dataroot, sd["filename"])).convert("RGB")))
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    velocities = [nusc.box_velocity(b.token) for b in boxes]
    return pc.points.shape[1], len(images), len(velocities)


def devkit_components(nusc, sample, rounds):
    """Per-part devkit times (ms) on one keyframe: multisweep, 6 image decodes, boxes + velocities."""
    def timed(fn):
        t = time.perf_counter()
        for _ in range(rounds):
            fn()
        return (time.perf_counter() - t) * 1e3 / rounds

    def images():
        for cam in CAMS:
            sd = nusc.get("sample_data", sample["data"][cam])
            np.asarray(Image.open(os.path.join(nusc.dataroot, sd["filename"])).convert("RGB"))

    def boxes():
        _, bs, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        [nusc.box_velocity(b.token) for b in bs]

    return {
        "multisweep_ms": timed(lambda: LidarPointCloud.from_file_multisweep(
            nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10, min_distance=1.0)),
        "cameras_ms": timed(images),
        "boxes_ms": timed(boxes),
    }


def calico(binary, dataroot, version, rounds, threads=None):
    env = dict(os.environ)
    if threads is not None:
        env["RAYON_NUM_THREADS"] = str(threads)
    out = subprocess.run([binary, dataroot, version, str(rounds)], check=True, capture_output=True, text=True, env=env)
    return json.loads(out.stdout)


def main():
    dataroot, version, binary = sys.argv[1:4]
    rounds = int(sys.argv[4]) if len(sys.argv) > 4 else 3
    t = time.perf_counter()
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    devkit_open_ms = (time.perf_counter() - t) * 1e3
    devkit_ms, calico_runs, calico_1t_runs = [], [], []
    n_points = None
    for _ in range(rounds):
        calico_runs.append(calico(binary, dataroot, version, 2))
        calico_1t_runs.append(calico(binary, dataroot, version, 2, threads=1))
        for sample in nusc.sample:
            t = time.perf_counter()
            n_points, _, _ = devkit_load(nusc, sample)
            devkit_ms.append((time.perf_counter() - t) * 1e3)
    calico_ms = [x for r in calico_runs for x in r["times_ms"]]
    calico_1t_ms = [x for r in calico_1t_runs for x in r["times_ms"]]
    if calico_runs[0]["points_last"] != n_points:
        print(f"warning: point counts differ: calico {calico_runs[0]['points_last']} devkit {n_points}",
              file=sys.stderr)
    last = nusc.sample[-1]
    for s in nusc.sample:
        if s["next"] == "" and s["scene_token"] == nusc.scene[-1]["token"]:
            last = s
    devkit_parts = devkit_components(nusc, last, rounds)
    calico_parts = {k: calico_runs[-1][k] for k in ("multisweep_ms", "cameras_ms", "boxes_ms")}
    calico_1t_parts = {k: calico_1t_runs[-1][k] for k in ("multisweep_ms", "cameras_ms", "boxes_ms")}
    report = {
        "keyframes_per_round": len(nusc.sample),
        "rounds": rounds,
        "points_per_keyframe_last": n_points,
        "devkit_median_ms": statistics.median(devkit_ms),
        "calico_median_ms": statistics.median(calico_ms),
        "calico_threads": calico_runs[0]["threads"],
        "calico_1thread_median_ms": statistics.median(calico_1t_ms),
        "speedup": statistics.median(devkit_ms) / statistics.median(calico_ms),
        "speedup_1thread": statistics.median(devkit_ms) / statistics.median(calico_1t_ms),
        "devkit_parts_ms": devkit_parts,
        "calico_parts_ms": calico_parts,
        "calico_1thread_parts_ms": calico_1t_parts,
        "devkit_open_ms": devkit_open_ms,
        "calico_open_ms": statistics.median(r["open_ms"] for r in calico_runs),
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()
