"""Reads a Waymo TFRecord written by calico-sim with the official protos and the numpy port of the official
conversion, and writes what it found for the Rust test to compare.

The `Frame`s are parsed by the pregenerated `dataset_pb2` of the `waymo-open-dataset-tf-2-12-0==1.6.7` wheel
(no TensorFlow) after checking the TFRecord CRCs; points come from `reference_points` of
`crates/calico-data/tests/python/waymo_write_frames.py` (a step-by-step port of `frame_utils`).

Usage: waymo_check.py FILE.tfrecord OUT_DIR
Writes OUT_DIR/frames.json (per frame: context, timestamp, number of points, labels with their boxes as IEEE-754
bit patterns, camera calibrations) and OUT_DIR/points_<i>.f64 (N x 9 float64 rows, as waymo_write_frames.py).
"""

import json
import os
import struct
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "..", "calico-data", "tests", "python"))

import waymo_write_frames as w  # noqa: E402
from waymo_open_dataset import dataset_pb2  # noqa: E402


def records(path):
    with open(path, "rb") as f:
        while True:
            header = f.read(12)
            if not header:
                return
            (length,) = struct.unpack("<Q", header[:8])
            assert struct.unpack("<I", header[8:])[0] == w.masked_crc(header[:8]), "length crc"
            data = f.read(length)
            assert struct.unpack("<I", f.read(4))[0] == w.masked_crc(data), "data crc"
            yield data


def main():
    path, out = sys.argv[1], sys.argv[2]
    frames = []
    for i, data in enumerate(records(path)):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data)
        points = w.reference_points(frame)
        points.astype("<f8").tofile(os.path.join(out, f"points_{i}.f64"))
        frames.append({
            "context": frame.context.name,
            "timestamp_micros": frame.timestamp_micros,
            "num_points": int(points.shape[0]),
            "labels": [{"id": l.id, "type": l.type,
                        "center": w.bits([l.box.center_x, l.box.center_y, l.box.center_z]),
                        "wlh": w.bits([l.box.width, l.box.length, l.box.height]),
                        "heading": w.bits([l.box.heading])[0],
                        "num_lidar_points_in_box": l.num_lidar_points_in_box,
                        "detection_difficulty_level": l.detection_difficulty_level} for l in frame.laser_labels],
            "cameras": [{"name": c.name, "intrinsic": w.bits(c.intrinsic), "extrinsic": w.bits(c.extrinsic.transform),
                         "width": c.width, "height": c.height} for c in frame.context.camera_calibrations],
            "images": [{"name": im.name, "jpeg_len": len(im.image)} for im in frame.images],
        })
    with open(os.path.join(out, "frames.json"), "w") as f:
        json.dump({"frames": frames}, f)


if __name__ == "__main__":
    main()
