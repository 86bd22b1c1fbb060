//! The pinned environments the oracle tests share: one definition per set of pins, so tests that need the same
//! packages share one virtualenv.

use crate::python::PythonEnv;

/// The waymo-open-dataset wheel whose pregenerated protos and metrics op the Waymo oracles use.
pub const WAYMO_WHEEL: &str = "waymo-open-dataset-tf-2-12-0==1.6.7";

/// nuscenes-devkit 1.2.0 (the devkit parity and oracle tests of calico-data, calico-sim and calico-eval).
pub const NUSCENES_DEVKIT: PythonEnv = PythonEnv::new("devkit", &["nuscenes-devkit==1.2.0"]);

/// TensorBoard 2.22.0 with the protobuf and numpy it runs on (calico-pretrain's oracle test of the event files
/// of a run, read with TensorBoard's own `EventAccumulator`).
pub const TENSORBOARD: PythonEnv = PythonEnv::new(
    "tensorboard",
    &["tensorboard==2.22.0", "protobuf==7.37.0", "numpy==2.4.6"],
);

/// The official Waymo protos without TensorFlow: protobuf, numpy, crc32c and pillow, and [`WAYMO_WHEEL`]
/// unzipped (its pregenerated `dataset_pb2`) for `PYTHONPATH` (calico-data's and calico-sim's Waymo oracles).
pub const WAYMO_PROTOS: PythonEnv = PythonEnv::new(
    "waymo",
    &[
        "protobuf==7.37.0",
        "numpy==2.4.6",
        "crc32c==2.9.post0",
        "pillow==13.0.0",
    ],
)
.with_unzipped_wheels(&[WAYMO_WHEEL]);

/// tensorflow-cpu 2.13.0 (the TensorFlow the wheel's op library was built against; it installs on Python
/// 3.11) and [`WAYMO_WHEEL`] without its own pinned dependencies (calico-eval's Waymo metrics parity).
pub const WAYMO_METRICS: PythonEnv =
    PythonEnv::new("waymo-metrics", &["tensorflow-cpu==2.13.0"]).with_no_deps(&[WAYMO_WHEEL]);

/// spconv 2.3.8's CPU build (the `spconv` package; `spconv-cu*` are the CUDA builds) with the torch it runs on and
/// its own compiled dependencies, pinned (calico-sparse's spconv parity test and side-by-side bench).
pub const SPCONV: PythonEnv = PythonEnv::new(
    "spconv",
    &[
        "numpy==2.4.6",
        "torch==2.15.0",
        "pccm==0.4.16",
        "ccimport==0.4.4",
        "cumm==0.7.11",
        "spconv==2.3.8",
    ],
);

/// torch 2.16.0 with the torchvision (0.29.2) built for it, timm 1.0.32, safetensors and numpy (calico-models'
/// backbone parity test: torchvision ResNet-18/50 and Swin-T, timm Swin-T).
pub const TORCHVISION: PythonEnv = PythonEnv::new(
    "torchvision",
    &[
        "torch==2.16.0",
        "torchvision==0.29.2",
        "timm==1.0.32",
        "safetensors==0.8.0",
        "numpy==2.4.6",
    ],
);
