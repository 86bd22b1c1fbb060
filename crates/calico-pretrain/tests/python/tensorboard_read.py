#!/usr/bin/env python3
"""TensorBoard's own EventAccumulator as the oracle for calico's event files.

Usage: tensorboard_read.py RUN_FOLDER...
Loads each folder as TensorBoard does (every `*tfevents*` file in it) and prints one JSON object on stdout:
{folder: {"scalars": {tag: [[step, value, wall_time], ...]}, "images": {tag: [[step, width, height], ...]}}}.
"""
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main():
    out = {}
    for folder in sys.argv[1:]:
        acc = EventAccumulator(folder, size_guidance={"scalars": 0, "images": 0})
        acc.Reload()
        tags = acc.Tags()
        out[folder] = {
            "scalars": {t: [[e.step, e.value, e.wall_time] for e in acc.Scalars(t)] for t in tags["scalars"]},
            "images": {t: [[e.step, e.width, e.height] for e in acc.Images(t)] for t in tags["images"]},
        }
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
