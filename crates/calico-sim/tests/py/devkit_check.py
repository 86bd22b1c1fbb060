"""Opens a calico-sim dataset with nuscenes-devkit 1.2.0 and reports what the devkit sees, as JSON on stdout."""
import json
import sys

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import points_in_box
from nuscenes.utils.splits import get_scenes_of_split

root, version = sys.argv[1], sys.argv[2]
nusc = NuScenes(version=version, dataroot=root, verbose=False)
out = {"splits": {k: get_scenes_of_split(k, nusc) for k in ["synth_train", "synth_val"]}, "annotations": {},
       "multisweep": {}, "map_masks": {}}
for s in nusc.sample:
    lidar_sd = s["data"]["LIDAR_TOP"]
    path, boxes, _ = nusc.get_sample_data(lidar_sd)
    raw = LidarPointCloud.from_file(path)
    pc, times = LidarPointCloud.from_file_multisweep(nusc, s, "LIDAR_TOP", "LIDAR_TOP", nsweeps=10)
    out["multisweep"][s["token"]] = [int(pc.points.shape[1]), sorted(set(np.round(times[0], 4).tolist()))]
    for b in boxes:
        v = nusc.box_velocity(b.token)
        out["annotations"][b.token] = {
            "devkit_points_in_box": int(points_in_box(b, raw.points[:3]).sum()),
            "num_lidar_pts": nusc.get("sample_annotation", b.token)["num_lidar_pts"],
            "velocity": [None if np.isnan(x) else float(x) for x in v[:2]],
        }
    log = nusc.get("log", nusc.get("scene", s["scene_token"])["log_token"])
    if log["location"] not in out["map_masks"]:
        m = NuScenesMap(dataroot=root, map_name=log["location"])
        ep = nusc.get("ego_pose", nusc.get("sample_data", lidar_sd)["ego_pose_token"])
        layers = ["drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area"]
        mask = m.get_map_mask((ep["translation"][0], ep["translation"][1], 100, 100), 0, layers, (200, 200))
        out["map_masks"][log["location"]] = dict(zip(layers, mask.reshape(len(layers), -1).sum(1).tolist()))
print(json.dumps(out))
