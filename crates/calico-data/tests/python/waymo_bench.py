"""Times the official-style Python conversion (numpy port of frame_utils) on the frames of a TFRecord file.

Per frame: TFRecord framing (CRCs checked), `Frame.ParseFromString`, zlib + `MatrixFloat` parsing of every range
image and the TOP pose, and `convert_range_image_to_point_cloud` for both returns of all five lasers.

Usage: waymo_bench.py FILE.tfrecord [--repeats N]   (prints one JSON line)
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


def convert_file(path):
    n_frames, n_points = 0, 0
    for data in read_records(path):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data)
        n_points += w.reference_points(frame).shape[0]
        n_frames += 1
    return n_frames, n_points


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    convert_file(args.file)  # warm-up
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        n_frames, n_points = convert_file(args.file)
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(json.dumps({"impl": "python-numpy-port", "frames": n_frames, "points_per_frame": n_points / n_frames,
                      "best_s": best, "median_s": sorted(times)[len(times) // 2],
                      "frames_per_s_best": n_frames / best}))


if __name__ == "__main__":
    main()
