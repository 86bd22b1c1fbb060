"""Writes genuine Waymo Open Dataset v1 frames with the official protos, plus reference points.

The `Frame` messages are built with the pregenerated `dataset_pb2` / `label_pb2` modules of the
`waymo-open-dataset-tf-2-12-0==1.6.7` wheel (no TensorFlow) and framed as TFRecords with the `crc32c` package.
The reference points come from a numpy port of the official conversion
(`waymo_open_dataset/utils/frame_utils.py: convert_range_image_to_point_cloud` and `range_image_utils.py`),
computed from the frames as parsed back from the serialized bytes. It follows the official functions step by step
(in float64; the official TF code runs in float32).

Usage: waymo_write_frames.py OUT_DIR [--frames N] [--size test|real] [--seed S] [--camera-projections]
Writes OUT_DIR/segment-synthetic_<seed>.tfrecord, OUT_DIR/expected.json and OUT_DIR/points_<i>.f64 (N x 9 float64
rows: x, y, z, range, intensity, elongation, nlz, laser, return_index; first returns of all lasers sorted by laser
name, then second returns). With --no-reference only the tfrecord is written. --camera-projections also writes
random `camera_projection_compressed` matrices for both returns (real files have them, and the official TF
conversion `frame_utils.convert_range_image_to_point_cloud` needs them), drawn from a separate generator so the
rest of the frames does not change.
"""

import argparse
import io
import json
import struct
import sys
import zlib

import crc32c
import numpy as np
from PIL import Image
from waymo_open_dataset import dataset_pb2, label_pb2

LASERS = [1, 2, 3, 4, 5]  # TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR
CAMERAS = [1, 2, 3, 4, 5]


# ---------------------------------------------------------------- TFRecord framing
def masked_crc(data: bytes) -> int:
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def write_tfrecord(path, records):
    with open(path, "wb") as f:
        for data in records:
            length = struct.pack("<Q", len(data))
            f.write(length)
            f.write(struct.pack("<I", masked_crc(length)))
            f.write(data)
            f.write(struct.pack("<I", masked_crc(data)))


# ---------------------------------------------------------------- geometry helpers
def rot_rpy(roll, pitch, yaw):
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def transform(rpy, t):
    m = np.eye(4)
    m[:3, :3] = rot_rpy(*rpy)
    m[:3, 3] = t
    return m


def matrix_int32(arr):
    m = dataset_pb2.MatrixInt32()
    m.data.extend(arr.astype(np.int32).ravel().tolist())
    m.shape.dims.extend(arr.shape)
    return zlib.compress(m.SerializeToString())


def camera_projection(rng, h, w):
    cp = np.zeros((h, w, 6), np.int32)
    cp[..., 0] = rng.integers(0, 6, (h, w))
    cp[..., 1] = rng.integers(0, 1920, (h, w))
    cp[..., 2] = rng.integers(0, 1280, (h, w))
    return cp


def matrix_float(arr):
    m = dataset_pb2.MatrixFloat()
    m.data.extend(arr.astype(np.float32).ravel().tolist())
    m.shape.dims.extend(arr.shape)
    return zlib.compress(m.SerializeToString())


# ---------------------------------------------------------------- frame construction
def laser_calibration(rng, name, height):
    c = dataset_pb2.LaserCalibration()
    c.name = name
    if name == 1:
        # Explicit, non-uniform inclinations (bottom beam first), like the real TOP laser.
        inc = np.sort(np.linspace(-0.3118, 0.0453, height) + rng.uniform(-2e-3, 2e-3, height))
        c.beam_inclinations.extend(inc.tolist())
        ext = transform((0.002, -0.004, 0.021), (1.43, 0.0, 2.184))
    else:
        c.beam_inclination_min = -np.pi / 2 + rng.uniform(0, 0.1)
        c.beam_inclination_max = np.pi / 6 - rng.uniform(0, 0.1)
        yaw = {2: 0.0, 3: np.pi / 2, 4: -np.pi / 2, 5: np.pi}[name] + rng.uniform(-0.05, 0.05)
        pos = {2: (4.07, 0.0, 0.69), 3: (3.24, 1.03, 0.98), 4: (3.24, -1.03, 0.98), 5: (-1.15, 0.0, 0.47)}[name]
        ext = transform((rng.uniform(-0.03, 0.03), rng.uniform(-0.05, 0.05), yaw), pos)
    c.extrinsic.transform.extend(ext.ravel().tolist())
    return c


def range_image(rng, h, w):
    ri = np.zeros((h, w, 4), np.float32)
    ri[..., 0] = rng.uniform(0.5, 75.0, (h, w))
    drop = rng.uniform(size=(h, w))
    ri[..., 0][drop < 0.08] = 0.0
    ri[..., 0][(drop >= 0.08) & (drop < 0.15)] = -1.0
    ri[..., 1] = rng.uniform(0.0, 1.5, (h, w))
    ri[..., 2] = rng.uniform(0.0, 1.0, (h, w))
    ri[..., 3] = np.where(rng.uniform(size=(h, w)) < 0.05, 1.0, -1.0)
    return ri


def top_pixel_pose(frame_rpy, frame_t, h, w):
    """A rolling-shutter pose: the vehicle turns and moves while the TOP laser sweeps its columns."""
    pose = np.zeros((h, w, 6), np.float32)
    dt = (np.arange(w) - w / 2) / w * 0.1  # seconds relative to the frame time
    pose[..., 0] = frame_rpy[0] + 0.002 * dt
    pose[..., 1] = frame_rpy[1] - 0.003 * dt
    pose[..., 2] = frame_rpy[2] + 0.35 * dt  # 0.35 rad/s yaw rate
    pose[..., 3] = frame_t[0] + 12.0 * dt
    pose[..., 4] = frame_t[1] + 3.0 * dt
    pose[..., 5] = frame_t[2] + 0.05 * dt
    return pose


def jpeg(rng, width, height, camera):
    img = np.zeros((height, width, 3), np.uint8)
    img[..., 0] = (np.arange(width)[None, :] * 255 // max(width - 1, 1)).astype(np.uint8)
    img[..., 1] = (np.arange(height)[:, None] * 255 // max(height - 1, 1)).astype(np.uint8)
    img[..., 2] = 40 * camera
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def add_cameras(rng, frame, frame_pose, img_size):
    for name in CAMERAS:
        cal = frame.context.camera_calibrations.add()
        cal.name = name
        width, height = img_size if name <= 3 else (img_size[0], int(img_size[1] * 0.69))
        cal.intrinsic.extend([2055.5 + name, 2055.9 - name, width / 2 + 3.5, height / 2 - 2.25,
                              0.04, -0.33, 0.001, -0.0005, 0.0])
        yaw = {1: 0.0, 2: 0.79, 3: -0.79, 4: 1.57, 5: -1.57}[name]
        ext = transform((rng.uniform(-0.01, 0.01), rng.uniform(-0.02, 0.02), yaw), (1.5, 0.1 * name, 2.1))
        cal.extrinsic.transform.extend(ext.ravel().tolist())
        cal.width, cal.height = width, height
        cal.rolling_shutter_direction = 2
        im = frame.images.add()
        im.name = name
        im.image = jpeg(rng, width, height, name)
        cam_pose = frame_pose.copy()
        cam_pose[:3, 3] += np.array([0.12, 0.03, 0.0]) * name
        im.pose.transform.extend(cam_pose.ravel().tolist())
        im.pose_timestamp = frame.timestamp_micros * 1e-6 + 0.01 * name
        im.shutter = 0.004


def add_labels(rng, frame):
    specs = [(1, 1, 120), (1, 2, 30), (2, 0, 3), (2, 0, 40), (3, 1, 9), (4, 2, 7), (0, 0, 2), (1, 0, 6)]
    for k, (ltype, level, npts) in enumerate(specs):
        lab = frame.laser_labels.add()
        b = lab.box
        b.center_x, b.center_y, b.center_z = rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(-0.5, 2)
        b.length, b.width, b.height = rng.uniform(0.5, 6), rng.uniform(0.4, 2.5), rng.uniform(0.8, 3.5)
        b.heading = rng.uniform(-np.pi, np.pi)
        lab.metadata.speed_x, lab.metadata.speed_y = rng.uniform(-10, 10), rng.uniform(-10, 10)
        lab.metadata.speed_z = rng.uniform(-0.2, 0.2)
        lab.metadata.accel_x, lab.metadata.accel_y = rng.uniform(-2, 2), rng.uniform(-2, 2)
        lab.type = ltype
        lab.id = f"obj-{k:03d}"
        lab.detection_difficulty_level = level
        lab.tracking_difficulty_level = (level + 1) % 3
        lab.num_lidar_points_in_box = npts
        lab.num_top_lidar_points_in_box = npts // 2


def build_frame(rng, index, sizes, img_size, context, cp_rng=None):
    frame = dataset_pb2.Frame()
    frame.context.name = context
    frame.timestamp_micros = 1_550_000_000_000_000 + index * 100_000
    frame_rpy = (0.01 + 0.001 * index, -0.02, 0.3 + 0.01 * index)
    frame_t = (1200.5 + 1.2 * index, -340.25 + 0.3 * index, 12.0)
    frame_pose = transform(frame_rpy, frame_t)
    frame.pose.transform.extend(frame_pose.ravel().tolist())
    for name in LASERS:
        h, w = sizes[name]
        frame.context.laser_calibrations.append(laser_calibration(rng, name, h))
        laser = frame.lasers.add()
        laser.name = name
        laser.ri_return1.range_image_compressed = matrix_float(range_image(rng, h, w))
        laser.ri_return2.range_image_compressed = matrix_float(range_image(rng, h, w))
        if name == 1:
            laser.ri_return1.range_image_pose_compressed = matrix_float(top_pixel_pose(frame_rpy, frame_t, h, w))
        if cp_rng is not None:
            laser.ri_return1.camera_projection_compressed = matrix_int32(camera_projection(cp_rng, h, w))
            laser.ri_return2.camera_projection_compressed = matrix_int32(camera_projection(cp_rng, h, w))
    add_cameras(rng, frame, frame_pose, img_size)
    add_labels(rng, frame)
    return frame


# ---------------------------------------------------------------- numpy port of the official conversion
def parse_matrix(compressed):
    m = dataset_pb2.MatrixFloat()
    m.ParseFromString(zlib.decompress(compressed))
    return np.array(m.data, dtype=np.float32).reshape(list(m.shape.dims))


def parse_range_image_and_camera_projection(frame):
    """frame_utils.parse_range_image_and_camera_projection (range images and the TOP pose only)."""
    range_images, top_pose = {}, None
    for laser in frame.lasers:
        if len(laser.ri_return1.range_image_compressed) > 0:
            range_images[laser.name] = [parse_matrix(laser.ri_return1.range_image_compressed)]
            if laser.name == dataset_pb2.LaserName.TOP:
                top_pose = parse_matrix(laser.ri_return1.range_image_pose_compressed)
        if len(laser.ri_return2.range_image_compressed) > 0:
            range_images[laser.name].append(parse_matrix(laser.ri_return2.range_image_compressed))
    return range_images, top_pose


def compute_inclination(inclination_range, height):
    diff = inclination_range[1] - inclination_range[0]
    return (0.5 + np.arange(0, height, dtype=np.float64)) / height * diff + inclination_range[0]


def get_rotation_matrix(roll, pitch, yaw):
    """transform_utils.get_rotation_matrix: Rz(yaw) Ry(pitch) Rx(roll), elementwise."""
    cos_roll, sin_roll = np.cos(roll), np.sin(roll)
    cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    cos_pitch, sin_pitch = np.cos(pitch), np.sin(pitch)
    ones, zeros = np.ones_like(yaw), np.zeros_like(yaw)
    r_roll = np.stack([np.stack([ones, zeros, zeros], -1), np.stack([zeros, cos_roll, -sin_roll], -1),
                       np.stack([zeros, sin_roll, cos_roll], -1)], -2)
    r_pitch = np.stack([np.stack([cos_pitch, zeros, sin_pitch], -1), np.stack([zeros, ones, zeros], -1),
                        np.stack([-sin_pitch, zeros, cos_pitch], -1)], -2)
    r_yaw = np.stack([np.stack([cos_yaw, -sin_yaw, zeros], -1), np.stack([sin_yaw, cos_yaw, zeros], -1),
                      np.stack([zeros, zeros, ones], -1)], -2)
    return np.matmul(r_yaw, np.matmul(r_pitch, r_roll))


def compute_range_image_polar(range_image, extrinsic, inclination):
    height, width = range_image.shape
    az_correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(width, 0, -1, dtype=np.float64) - 0.5) / width
    azimuth = (ratios * 2.0 - 1.0) * np.pi - az_correction
    azimuth_tile = np.tile(azimuth[np.newaxis, :], [height, 1])
    inclination_tile = np.tile(inclination[:, np.newaxis], [1, width])
    return np.stack([azimuth_tile, inclination_tile, range_image.astype(np.float64)], axis=-1)


def compute_range_image_cartesian(polar, extrinsic, pixel_pose=None, frame_pose=None):
    azimuth, inclination, range_image_range = polar[..., 0], polar[..., 1], polar[..., 2]
    cos_azimuth, sin_azimuth = np.cos(azimuth), np.sin(azimuth)
    cos_incl, sin_incl = np.cos(inclination), np.sin(inclination)
    x = cos_azimuth * cos_incl * range_image_range
    y = sin_azimuth * cos_incl * range_image_range
    z = sin_incl * range_image_range
    points = np.stack([x, y, z], -1)
    rotation, translation = extrinsic[0:3, 0:3], extrinsic[0:3, 3]
    points = np.einsum("ij,hwj->hwi", rotation, points) + translation[np.newaxis, np.newaxis, :]
    if pixel_pose is not None:
        pose = pixel_pose.astype(np.float64)
        pixel_rot = get_rotation_matrix(pose[..., 0], pose[..., 1], pose[..., 2])
        pixel_t = pose[..., 3:]
        points = np.einsum("hwij,hwj->hwi", pixel_rot, points) + pixel_t
        world_to_vehicle = np.linalg.inv(frame_pose)
        points = np.einsum("ij,hwj->hwi", world_to_vehicle[0:3, 0:3], points) + world_to_vehicle[0:3, 3]
    return points


def convert_range_image_to_point_cloud(frame, range_images, top_pose, ri_index):
    """frame_utils.convert_range_image_to_point_cloud with keep_polar_features=True, plus nlz."""
    calibrations = sorted(frame.context.laser_calibrations, key=lambda c: c.name)
    frame_pose = np.reshape(np.array(frame.pose.transform), [4, 4])
    out = []
    for c in calibrations:
        ri = range_images[c.name][ri_index]
        if len(c.beam_inclinations) == 0:
            inclination = compute_inclination([c.beam_inclination_min, c.beam_inclination_max], ri.shape[0])
        else:
            inclination = np.array(c.beam_inclinations, dtype=np.float64)
        inclination = inclination[::-1]
        extrinsic = np.reshape(np.array(c.extrinsic.transform), [4, 4])
        polar = compute_range_image_polar(ri[..., 0], extrinsic, inclination)
        pixel_pose = top_pose if c.name == dataset_pb2.LaserName.TOP else None
        cart = compute_range_image_cartesian(polar, extrinsic, pixel_pose, frame_pose if pixel_pose is not None else None)
        mask = ri[..., 0] > 0
        rows, cols = np.nonzero(mask)  # row-major, as tf.where
        pts = np.concatenate([cart[rows, cols], ri[rows, cols][:, 0:4].astype(np.float64),
                              np.full((len(rows), 1), c.name, np.float64),
                              np.full((len(rows), 1), ri_index, np.float64)], axis=1)
        pts[:, 6] = (ri[rows, cols, 3] > 0).astype(np.float64)
        out.append(pts)
    return np.concatenate(out, axis=0)


def reference_points(frame):
    range_images, top_pose = parse_range_image_and_camera_projection(frame)
    return np.concatenate([convert_range_image_to_point_cloud(frame, range_images, top_pose, 0),
                           convert_range_image_to_point_cloud(frame, range_images, top_pose, 1)], axis=0)


# ---------------------------------------------------------------- expected values for the Rust test
def bits(values):
    """Doubles as their IEEE-754 bit patterns (JSON integers), so that the Rust side reads them exactly."""
    return [struct.unpack("<Q", struct.pack("<d", float(v)))[0] for v in values]


def describe(frame, points):
    return {
        "context": frame.context.name,
        "timestamp_micros": frame.timestamp_micros,
        "pose": bits(frame.pose.transform),
        "num_points": int(points.shape[0]),
        "points_first_return": int((points[:, 8] == 0).sum()),
        "laser_calibrations": [{"name": c.name, "beam_inclinations": bits(c.beam_inclinations),
                                "min": bits([c.beam_inclination_min])[0], "max": bits([c.beam_inclination_max])[0],
                                "extrinsic": bits(c.extrinsic.transform)} for c in frame.context.laser_calibrations],
        "camera_calibrations": [{"name": c.name, "intrinsic": bits(c.intrinsic),
                                 "extrinsic": bits(c.extrinsic.transform), "width": c.width, "height": c.height}
                                for c in frame.context.camera_calibrations],
        "images": [{"name": im.name, "pose": bits(im.pose.transform), "jpeg_len": len(im.image)}
                   for im in frame.images],
        "labels": [{"id": l.id, "type": l.type,
                    "center": bits([l.box.center_x, l.box.center_y, l.box.center_z]),
                    "wlh": bits([l.box.width, l.box.length, l.box.height]), "heading": bits([l.box.heading])[0],
                    "speed": bits([l.metadata.speed_x, l.metadata.speed_y, l.metadata.speed_z]),
                    "detection_difficulty_level": l.detection_difficulty_level,
                    "num_lidar_points_in_box": l.num_lidar_points_in_box} for l in frame.laser_labels],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--size", choices=["test", "real"], default="test")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--camera-projections", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.size == "real":
        sizes = {1: (64, 2650), 2: (200, 600), 3: (200, 600), 4: (200, 600), 5: (200, 600)}
        img_size = (1920, 1280)
    else:
        sizes = {1: (16, 180), 2: (10, 40), 3: (10, 40), 4: (10, 40), 5: (10, 40)}
        img_size = (64, 48)
    context = f"synthetic_{args.seed}"
    cp_rng = np.random.default_rng(args.seed + 1_000_003) if args.camera_projections else None
    records = [build_frame(rng, i, sizes, img_size, context, cp_rng).SerializeToString()
               for i in range(args.frames)]
    write_tfrecord(f"{args.out}/segment-{context}.tfrecord", records)
    if args.no_reference:
        return
    expected = []
    for i, data in enumerate(records):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(data)  # the reference is computed from the serialized bytes
        points = reference_points(frame)
        points.astype("<f8").tofile(f"{args.out}/points_{i}.f64")
        expected.append(describe(frame, points))
    with open(f"{args.out}/expected.json", "w") as f:
        json.dump({"tfrecord": f"segment-{context}.tfrecord", "frames": expected}, f)
    print(f"wrote {len(records)} frames to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
