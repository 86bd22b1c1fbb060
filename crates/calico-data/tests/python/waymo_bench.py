"""Times Python conversions of the frames of a TFRecord file to points (both returns, all five lasers).

Per frame: TFRecord framing (CRCs checked), `Frame.ParseFromString`, then
- `--impl numpy` (default): the numpy port of frame_utils (zlib + `MatrixFloat` parsing of every range image and
  the TOP pose, `convert_range_image_to_point_cloud` for both returns);
- `--impl official`: the official TensorFlow code of the `waymo-open-dataset-tf-2-12-0==1.6.7` wheel,
  `frame_utils.parse_range_image_and_camera_projection` and `frame_utils.convert_range_image_to_point_cloud`
  with `ri_index=0` and `1` (needs `tensorflow-cpu` and frames with camera projections, as real files have).

Usage: waymo_bench.py FILE.tfrecord [--repeats N] [--impl numpy|official]   (prints one JSON line)
"""

import argparse
import json
import struct
import time

from waymo_open_dataset import dataset_pb2

import waymo_write_frames as w


def read_records(path):
    with open(path, "rb") as f:
        while True:
            header = f.read(12)
            if not header:
                return
            (length,) = struct.unpack("<Q", header[:8])
            assert struct.unpack("<I", header[8:])[0] == w.masked_crc(header[:8])
            data = f.read(length)
            assert struct.unpack("<I", f.read(4))[0] == w.masked_crc(data)
            yield data


def official_points(frame):
    from waymo_open_dataset.utils import frame_utils

    range_images, camera_projections, _, top_pose = frame_utils.parse_range_image_and_camera_projection(frame)
    n = 0
    for ri_index in (0, 1):
        points, _ = frame_utils.convert_range_image_to_point_cloud(
            frame, range_images, camera_projections, top_pose, ri_index=ri_index)
        n += sum(p.shape[0] for p in points)
    return n


def convert_file(path, impl):
    n_frames, n_points = 0, 0
    for data in read_records(path):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data)
        if impl == "official":
            n_points += official_points(frame)
        else:
            n_points += w.reference_points(frame).shape[0]
        n_frames += 1
    return n_frames, n_points


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--impl", choices=["numpy", "official"], default="numpy")
    args = ap.parse_args()
    convert_file(args.file, args.impl)  # warm-up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        n_frames, n_points = convert_file(args.file, args.impl)
        times.append(time.perf_counter() - t0)
    best = min(times)
    name = "python-official-tf" if args.impl == "official" else "python-numpy-port"
    print(json.dumps({"impl": name, "frames": n_frames, "points_per_frame": n_points / n_frames,
                      "best_s": best, "median_s": sorted(times)[len(times) // 2],
                      "frames_per_s_best": n_frames / best}))


if __name__ == "__main__":
    main()
