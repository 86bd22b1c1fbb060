#!/usr/bin/env python3
"""Seed corpora for the calico fuzz targets, from genuine files.

    python3 fuzz/make_seeds.py --nuscenes ROOT[:VERSION] ... --waymo ROOT ... [--out fuzz/seeds]

ROOT is a nuScenes folder (e.g. written by `cargo xtask synth`, or the tiny fixture the table targets read blobs
from, /dev/shm/calico-fuzz-fixture) or a Waymo folder (`xtask synth --format waymo`). Seeds are the files as
they are, except where a target takes a composite input: `nuscenes_table` (a selector byte, then one table
file), `nuscenes_tables` (the 13 tables of a version folder as one JSON object), `pcd` (a 56-byte pose, then a
`.pcd.bin` cut to its first 2000 points), `image` (a mode byte, then the file), `frame` (the TFRecord payloads),
`range_image` (the zlib payloads found inside the frames). The results, checkpoint and config targets write
their own genuine seeds (`CALICO_FUZZ_SEEDS=fuzz/seeds <target binary> -runs=0`, see fuzz/README.md).
"""
import argparse
import json
import os
import struct
import zlib
from pathlib import Path

TABLES = ["attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility"]
MAX_SEED = 1 << 20


def put(out, target, name, data):
    if len(data) > MAX_SEED:
        return
    d = out / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def nuscenes(out, root, version, tag):
    vdir = root / version
    obj = {}
    for i, t in enumerate(TABLES):
        data = (vdir / f"{t}.json").read_bytes()
        put(out, "nuscenes_table", f"{tag}-{t}", bytes([i]) + data)
        obj[t] = json.loads(data)
    put(out, "nuscenes_tables", f"{tag}-tables", json.dumps(obj).encode())
    cs = {c["token"]: c for c in obj["calibrated_sensor"]}
    for k, sd in enumerate(s for s in obj["sample_data"] if s["fileformat"] == "pcd"):
        if k >= 4:
            break
        c = cs[sd["calibrated_sensor_token"]]
        pose = struct.pack("<7d", *c["translation"], *c["rotation"])
        put(out, "pcd", f"{tag}-pcd{k}", pose + (root / sd["filename"]).read_bytes()[: 2000 * 20])
    images = sorted((root / "samples").rglob("*.jpg"))[:3] + sorted(root.rglob("*.png"))[:2]
    for k, p in enumerate(images):
        put(out, "image", f"{tag}-img{k}", bytes([k % 2 if p.suffix == ".jpg" else 0]) + p.read_bytes())
    for p in sorted((root / "maps" / "expansion").glob("*.json")):
        put(out, "map_expansion", f"{tag}-{p.stem}", p.read_bytes())


def records(data):
    pos = 0
    while pos + 12 <= len(data):
        (n,) = struct.unpack_from("<Q", data, pos)
        yield data[pos + 12: pos + 12 + n]
        pos += 16 + n


def varint(b, pos):
    v, shift = 0, 0
    while True:
        c = b[pos]
        pos += 1
        v |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return v, pos


def zlib_payloads(msg, depth=0):
    """Every length-delimited field, at any depth, that inflates as zlib."""
    pos = 0
    try:
        while pos < len(msg):
            key, pos = varint(msg, pos)
            wire = key & 7
            if wire == 0:
                _, pos = varint(msg, pos)
            elif wire == 1:
                pos += 8
            elif wire == 5:
                pos += 4
            elif wire == 2:
                n, pos = varint(msg, pos)
                field = msg[pos: pos + n]
                pos += n
                if field[:1] == b"\x78":
                    try:
                        zlib.decompress(field)
                        yield field
                        continue
                    except zlib.error:
                        pass
                if depth < 4:
                    yield from zlib_payloads(field, depth + 1)
            else:
                return
    except IndexError:
        return


def waymo(out, root, tag):
    for k, p in enumerate(sorted(root.rglob("*.tfrecord"))[:2]):
        data = p.read_bytes()
        recs = list(records(data))
        first = 16 + len(recs[0]) if recs else len(data)
        put(out, "tfrecord", f"{tag}-file{k}", data[:first] if len(data) > MAX_SEED else data)
        for j, r in enumerate(recs[:3]):
            put(out, "frame", f"{tag}-f{k}r{j}", r)
            for m, z in enumerate(list(zlib_payloads(r))[:12]):
                put(out, "range_image", f"{tag}-f{k}r{j}z{m}", z)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nuscenes", action="append", default=[])
    ap.add_argument("--waymo", action="append", default=[])
    ap.add_argument("--out", default=str(Path(__file__).parent / "seeds"))
    a = ap.parse_args()
    out = Path(a.out)
    for i, spec in enumerate(a.nuscenes):
        root, _, version = spec.partition(":")
        root = Path(root)
        version = version or next(d.name for d in root.iterdir() if (d / "sample.json").is_file())
        nuscenes(out, root, version, f"nusc{i}-{root.name}")
    for i, root in enumerate(a.waymo):
        waymo(out, Path(root), f"waymo{i}-{Path(root).name}")
    for d in sorted(out.iterdir()):
        print(f"{d.name}: {len(os.listdir(d))} seeds")


if __name__ == "__main__":
    main()
