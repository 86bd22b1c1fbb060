#!/usr/bin/env python3
"""nuscenes-devkit 1.2.0 as the oracle for calico-data's nuScenes reader.

Usage: devkit_parity.py DATAROOT VERSION OURS_DIR
OURS_DIR holds, per keyframe sample token T, what calico-data computed:
  T.points.f32  multisweep cloud, N x 5 little-endian float32 (x, y, z, intensity, time_lag_s)
  T.boxes.json  [{"instance_token", "center", "wlh", "yaw", "velocity"}] in the LiDAR frame
  T.map.u8      6 x 200 x 200 uint8 BEV map target ([class, x, y], BEVFusion classes)
  T.info.json   what `cargo xtask info` reports for the keyframe (points, points_10_sweeps, annotations)
Prints one JSON report on stdout; exits 1 if any check fails (tolerance 1e-4 for points and boxes,
IoU >= 0.99 per map class).
"""
import json
import math
import os
import sys

import numpy as np
from pyquaternion import Quaternion

from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.map_expansion.map_api import NuScenesMap, NuScenesMapExplorer
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud

TOL = 1e-4
MAP_CLASSES = ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider"]
LAYERS = ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider"]


def mask_for_lines_shapely2(lines, mask):
    """docs/data-formats.md §3.3: the devkit iterates a MultiLineString directly, which Shapely 2 forbids."""
    import cv2

    geoms = [lines] if lines.geom_type == "LineString" else list(lines.geoms)
    for line in geoms:
        coords = np.asarray(list(line.coords), np.int32).reshape((-1, 2))
        cv2.polylines(mask, [coords], False, 1, 2)
    return mask


NuScenesMapExplorer.mask_for_lines = staticmethod(mask_for_lines_shapely2)


def bevfusion_map_masks(nusc, maps, sample):
    """LoadBEVSegmentation of mit-han-lab/bevfusion at test time (identity lidar augmentation)."""
    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3] = Quaternion(cs["rotation"]).rotation_matrix
    lidar2ego[:3, 3] = cs["translation"]
    ego2global = np.eye(4)
    ego2global[:3, :3] = Quaternion(pose["rotation"]).rotation_matrix
    ego2global[:3, 3] = pose["translation"]
    lidar2global = ego2global @ lidar2ego
    map_pose = lidar2global[:2, 3]
    patch_box = (map_pose[0], map_pose[1], 100.0, 100.0)
    v = np.dot(lidar2global[:3, :3], np.array([1, 0, 0]))
    patch_angle = np.arctan2(v[1], v[0]) / np.pi * 180
    scene = nusc.get("scene", sample["scene_token"])
    location = nusc.get("log", scene["log_token"])["location"]
    if location not in maps:
        maps[location] = NuScenesMap(nusc.dataroot, location)
    masks = maps[location].get_map_mask(patch_box, patch_angle, LAYERS, (200, 200))
    masks = masks.transpose(0, 2, 1).astype(bool)
    out = np.zeros((6, 200, 200), dtype=bool)
    for k, name in enumerate(MAP_CLASSES):
        layers = ["road_divider", "lane_divider"] if name == "divider" else [name]
        for layer in layers:
            out[k] |= masks[LAYERS.index(layer)]
    return out


def devkit_boxes(nusc, sample):
    sd_token = sample["data"]["LIDAR_TOP"]
    sd = nusc.get("sample_data", sd_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    _, boxes, _ = nusc.get_sample_data(sd_token)
    out = {}
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        if category_to_detection_name(box.name) is None:
            continue
        vel = nusc.box_velocity(box.token)
        vel = Quaternion(pose["rotation"]).inverse.rotate(vel)
        vel = Quaternion(cs["rotation"]).inverse.rotate(vel)
        out[ann["instance_token"]] = {
            "center": list(box.center), "wlh": list(box.wlh), "yaw": quaternion_yaw(box.orientation),
            "velocity": [float(vel[0]), float(vel[1])],
        }
    return out


def compare_boxes(ours, theirs):
    worst = 0.0
    if sorted(b["instance_token"] for b in ours) != sorted(theirs):
        return math.inf, "box sets differ"
    for b in ours:
        t = theirs[b["instance_token"]]
        d_yaw = abs((b["yaw"] - t["yaw"] + math.pi) % (2 * math.pi) - math.pi)
        diffs = [abs(a - c) for a, c in zip(b["center"] + b["wlh"], t["center"] + t["wlh"])] + [d_yaw]
        for a, c in zip(b["velocity"], t["velocity"]):
            a = math.nan if a is None else a
            if math.isnan(a) != math.isnan(c):
                return math.inf, f"velocity nan mismatch {b['velocity']} vs {t['velocity']}"
            if not math.isnan(a):
                diffs.append(abs(a - c) / max(1.0, abs(c)))
        worst = max(worst, max(diffs))
    return worst, None


def main():
    dataroot, version, ours_dir = sys.argv[1:4]
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    maps = {}
    report = {"samples": 0, "boxes": 0, "points": 0, "max_point_diff": 0.0, "max_time_diff": 0.0,
              "max_box_diff": 0.0, "min_iou": {c: 1.0 for c in MAP_CLASSES}, "map_pixels": {c: 0 for c in MAP_CLASSES}, "info_checked": 0,
              "map_only_ours": {c: 0 for c in MAP_CLASSES}, "map_only_devkit": {c: 0 for c in MAP_CLASSES},
              "failures": []}
    for sample in nusc.sample:
        token = sample["token"]
        pc, times = LidarPointCloud.from_file_multisweep(nusc, sample, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10,
                                                         min_distance=1.0)
        ours = np.fromfile(os.path.join(ours_dir, token + ".points.f32"), dtype="<f4").reshape(-1, 5)
        report["samples"] += 1
        with open(os.path.join(ours_dir, token + ".info.json")) as f:
            info = json.load(f)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        raw = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"])).points.shape[1]
        counts = {name: 0 for name in info["annotations"]}
        for ann_token in sample["anns"]:
            name = category_to_detection_name(nusc.get("sample_annotation", ann_token)["category_name"])
            if name is not None:
                counts[name] += 1
        expected = {"points": raw, "points_10_sweeps": pc.points.shape[1], "annotations": counts}
        if info != expected:
            report["failures"].append(f"{token}: info {info} != devkit {expected}")
        else:
            report["info_checked"] += 1
        if ours.shape[0] != pc.points.shape[1]:
            report["failures"].append(f"{token}: {ours.shape[0]} points, devkit {pc.points.shape[1]}")
            continue
        report["points"] += ours.shape[0]
        d = float(np.abs(ours[:, :4].T - pc.points).max()) if ours.size else 0.0
        dt = float(np.abs(ours[:, 4] - times[0]).max()) if ours.size else 0.0
        report["max_point_diff"] = max(report["max_point_diff"], d)
        report["max_time_diff"] = max(report["max_time_diff"], dt)
        with open(os.path.join(ours_dir, token + ".boxes.json")) as f:
            our_boxes = json.load(f)
        worst, why = compare_boxes(our_boxes, devkit_boxes(nusc, sample))
        report["boxes"] += len(our_boxes)
        if why:
            report["failures"].append(f"{token}: {why}")
        report["max_box_diff"] = max(report["max_box_diff"], worst)
        their_map = bevfusion_map_masks(nusc, maps, sample)
        our_map = np.fromfile(os.path.join(ours_dir, token + ".map.u8"), dtype=np.uint8).reshape(6, 200, 200) > 0
        for k, name in enumerate(MAP_CLASSES):
            union = np.logical_or(our_map[k], their_map[k]).sum()
            inter = np.logical_and(our_map[k], their_map[k]).sum()
            iou = 1.0 if union == 0 else inter / union
            report["min_iou"][name] = min(report["min_iou"][name], float(iou))
            report["map_pixels"][name] += int(their_map[k].sum())
            report["map_only_ours"][name] += int((our_map[k] & ~their_map[k]).sum())
            report["map_only_devkit"][name] += int((their_map[k] & ~our_map[k]).sum())
            if os.environ.get("PARITY_DUMP_DIR"):
                np.save(os.path.join(os.environ["PARITY_DUMP_DIR"], f"{token}.{name}.devkit.npy"), their_map[k])
                np.save(os.path.join(os.environ["PARITY_DUMP_DIR"], f"{token}.{name}.ours.npy"), our_map[k])
    if report["max_point_diff"] > TOL or report["max_time_diff"] > TOL:
        report["failures"].append("multisweep differs by more than 1e-4")
    if report["max_box_diff"] > TOL:
        report["failures"].append("boxes differ by more than 1e-4")
    for name, iou in report["min_iou"].items():
        if iou < 0.99:
            report["failures"].append(f"map class {name} IoU {iou:.4f} < 0.99")
    print(json.dumps(report))
    sys.exit(1 if report["failures"] else 0)


if __name__ == "__main__":
    main()
