//! Writing genuine Waymo frames: zlib-compressed matrices and TFRecord files of `Frame` protos.
//!
//! Used by the tests and by the synthetic world (`cargo xtask synth --format waymo`).

use std::io::Write;
use std::path::Path;

use flate2::Compression;
use flate2::write::ZlibEncoder;
use prost::Message;

use super::proto;
use super::tfrecord::write_tfrecord_file;
use crate::Result;

/// zlib of a serialized `MatrixFloat` (what `RangeImage.range_image_compressed` holds).
pub fn compress_matrix_float(data: &[f32], dims: &[i32]) -> Vec<u8> {
    let m = proto::MatrixFloat {
        data: data.to_vec(),
        shape: Some(proto::MatrixShape { dims: dims.to_vec() }),
    };
    zlib(&m.encode_to_vec())
}

/// zlib of a serialized `MatrixInt32`.
pub fn compress_matrix_int32(data: &[i32], dims: &[i32]) -> Vec<u8> {
    let m = proto::MatrixInt32 {
        data: data.to_vec(),
        shape: Some(proto::MatrixShape { dims: dims.to_vec() }),
    };
    zlib(&m.encode_to_vec())
}

fn zlib(bytes: &[u8]) -> Vec<u8> {
    let mut e = ZlibEncoder::new(Vec::with_capacity(bytes.len() / 2 + 64), Compression::default());
    // Writing into a Vec cannot fail.
    let _ = e.write_all(bytes);
    e.finish().unwrap_or_default()
}

/// A row-major 4x4 `Transform` from a homogeneous matrix.
pub fn transform_from_matrix(m: &nalgebra::Matrix4<f64>) -> proto::Transform {
    proto::Transform {
        transform: m.transpose().as_slice().to_vec(),
    }
}

/// Writes frames to a TFRecord file atomically (temporary file in the same folder, then rename).
pub fn write_frames(path: impl AsRef<Path>, frames: &[proto::Frame]) -> Result<()> {
    let encoded: Vec<Vec<u8>> = frames.iter().map(Message::encode_to_vec).collect();
    write_tfrecord_file(path.as_ref(), encoded.iter().map(Vec::as_slice))
}
