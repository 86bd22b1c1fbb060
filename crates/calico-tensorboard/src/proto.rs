//! The protos of a TensorBoard event file that calico writes: `Event` (tensorflow/core/util/event.proto) and
//! `Summary`, `Summary.Value`, `Summary.Image` (tensorflow/core/framework/summary.proto). Only the fields calico
//! writes are declared (prost skips the others on decoding); the field numbers are TensorFlow's.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The `file_version` of the first event of every event file.
pub const FILE_VERSION: &str = "brain.Event:2";

/// One record of an event file.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the Unix epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// The global step of the summary.
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// `brain.Event:2` in the first event of a file, empty otherwise.
    #[prost(string, tag = "3")]
    pub file_version: String,
    /// The values logged at this step.
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
}

/// The values of one event.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// One value per tag.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<Value>,
}

/// One tagged value: a scalar or a picture.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Value {
    /// The series the value belongs to (`loss/total`, `eval/NDS`).
    #[prost(string, tag = "1")]
    pub tag: String,
    /// A scalar (TensorBoard's scalars dashboard).
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
    /// A picture (TensorBoard's images dashboard).
    #[prost(message, optional, tag = "4")]
    pub image: Option<Image>,
}

/// An encoded picture.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Image {
    /// Height in pixels.
    #[prost(int32, tag = "1")]
    pub height: i32,
    /// Width in pixels.
    #[prost(int32, tag = "2")]
    pub width: i32,
    /// 1 grey, 2 grey and alpha, 3 RGB, 4 RGBA.
    #[prost(int32, tag = "3")]
    pub colorspace: i32,
    /// The PNG (or JPEG) file's bytes.
    #[prost(bytes = "vec", tag = "4")]
    pub encoded_image_string: Vec<u8>,
}

const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

impl Image {
    /// The picture of a PNG file's bytes: width, height and colour space read from its `IHDR` header.
    pub fn from_png(bytes: Vec<u8>) -> Result<Self> {
        Self::from_png_named(bytes, Path::new("<memory>"))
    }

    /// The picture of the PNG file at `path` ([`Image::from_png`]; errors name the file).
    pub fn from_png_file(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(calico_io::io_err("read", path))?;
        Self::from_png_named(bytes, path)
    }

    fn from_png_named(bytes: Vec<u8>, path: &Path) -> Result<Self> {
        let not_png = |reason| Error::NotPng {
            path: PathBuf::from(path),
            reason,
        };
        if bytes.get(..8) != Some(&PNG_SIGNATURE[..]) {
            return Err(not_png("no PNG signature"));
        }
        let header = bytes.get(8..26).ok_or_else(|| not_png("no IHDR header"))?;
        if &header[4..8] != b"IHDR" {
            return Err(not_png("the first chunk is not IHDR"));
        }
        let be = |at: usize| u32::from_be_bytes([header[at], header[at + 1], header[at + 2], header[at + 3]]);
        let (width, height) = (be(8), be(12));
        let colorspace = match header[17] {
            0 => 1,
            4 => 2,
            6 => 4,
            _ => 3,
        };
        let dim = |v: u32| i32::try_from(v).map_err(|_| not_png("a dimension exceeds 2^31"));
        Ok(Image {
            height: dim(height)?,
            width: dim(width)?,
            colorspace,
            encoded_image_string: bytes,
        })
    }
}

impl Event {
    /// The first event of a file: `file_version` only.
    pub fn file_version(wall_time: f64) -> Self {
        Event {
            wall_time,
            step: 0,
            file_version: FILE_VERSION.to_string(),
            summary: None,
        }
    }

    /// Scalars `(tag, value)` at `step` (one event, one value each).
    pub fn scalars<'a>(step: u64, wall_time: f64, values: impl IntoIterator<Item = (&'a str, f32)>) -> Self {
        let value = values
            .into_iter()
            .map(|(tag, v)| Value {
                tag: tag.to_string(),
                simple_value: Some(v),
                image: None,
            })
            .collect();
        Self::with_values(step, wall_time, value)
    }

    /// A picture tagged `tag` at `step`.
    pub fn image(step: u64, wall_time: f64, tag: &str, image: Image) -> Self {
        let value = Value {
            tag: tag.to_string(),
            simple_value: None,
            image: Some(image),
        };
        Self::with_values(step, wall_time, vec![value])
    }

    fn with_values(step: u64, wall_time: f64, value: Vec<Value>) -> Self {
        Event {
            wall_time,
            step: i64::try_from(step).unwrap_or(i64::MAX),
            file_version: String::new(),
            summary: Some(Summary { value }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;

    #[test]
    fn the_png_header_gives_the_size_and_colour_space() {
        let mut png = PNG_SIGNATURE.to_vec();
        png.extend(13u32.to_be_bytes());
        png.extend(b"IHDR");
        png.extend(640u32.to_be_bytes());
        png.extend(480u32.to_be_bytes());
        png.extend([8, 6, 0, 0, 0]);
        let image = Image::from_png(png.clone()).unwrap();
        assert_eq!((image.width, image.height, image.colorspace), (640, 480, 4));
        assert_eq!(image.encoded_image_string, png);
        let err = Image::from_png(b"GIF89a".to_vec()).unwrap_err();
        assert!(err.to_string().contains("no PNG signature"), "{err}");
        assert!(Image::from_png(png[..20].to_vec()).is_err());
    }

    #[test]
    fn field_numbers_are_tensorflows() {
        // wall_time = 1 (fixed64: key 0x09), step = 2 (varint: key 0x10), summary = 5 (bytes: key 0x2a);
        // Value: tag = 1 (0x0a), simple_value = 2 (fixed32: 0x15).
        let bytes = Event::scalars(3, 0.5, [("a", 1.0)]).encode_to_vec();
        let mut want = vec![0x09];
        want.extend(0.5f64.to_le_bytes());
        want.extend([0x10, 3, 0x2a, 10, 0x0a, 8, 0x0a, 1, b'a', 0x15]);
        want.extend(1.0f32.to_le_bytes());
        assert_eq!(bytes, want);
        let first = Event::file_version(0.0).encode_to_vec();
        assert_eq!(&first[..2], &[0x1a, 13]);
    }
}
