//! Camera image decoding (JPEG / PNG) under documented size limits, from a file or from bytes.
//!
//! Both readers (nuScenes blobs, Waymo `CameraImage.image` bytes) decode through [`decode_image_bytes`], which
//! gives the `image` crate [`image::Limits`]: at most [`MAX_IMAGE_SIDE_PX`] pixels a side and at most
//! [`MAX_IMAGE_DECODE_BYTES`] allocated by the decoder. The dimensions come from the image header, so the check
//! happens **before** the pixel buffer is allocated: a 50-byte PNG claiming 100 000 × 100 000 pixels is an
//! [`Error::ImageDecode`] naming the file, not a 30 GB allocation. Real cameras are far inside the limits
//! (nuScenes 1600 × 900, Waymo 1920 × 1280).

use std::path::Path;

use crate::error::{Error, Result};
use crate::limits::read_capped;

/// Largest width or height accepted (pixels).
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;

/// Most bytes the decoder may allocate for one image (an 8192 × 8192 RGB8 image is 192 MiB).
pub const MAX_IMAGE_DECODE_BYTES: u64 = 256 << 20;

/// The limits every camera image is decoded under.
pub fn image_limits() -> image::Limits {
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE_PX);
    limits.max_image_height = Some(MAX_IMAGE_SIDE_PX);
    limits.max_alloc = Some(MAX_IMAGE_DECODE_BYTES);
    limits
}

/// Decodes a camera image file (JPEG or PNG, by content) into RGB8.
pub fn decode_image(path: &Path) -> Result<image::RgbImage> {
    let bytes = read_capped(path, "image", MAX_IMAGE_DECODE_BYTES)?;
    decode_image_bytes(&bytes, None, path)
}

/// Decodes image bytes into RGB8 under [`image_limits`]: `format` `None` guesses it from the content (JPEG or
/// PNG); `origin` names the image in errors ([`Error::ImageDecode`]).
pub fn decode_image_bytes(
    bytes: &[u8],
    format: Option<image::ImageFormat>,
    origin: &Path,
) -> Result<image::RgbImage> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes));
    match format {
        Some(f) => reader.set_format(f),
        None => {
            reader = reader.with_guessed_format().map_err(|e| Error::io(origin, e))?;
        }
    }
    reader.limits(image_limits());
    let img = reader.decode().map_err(|source| Error::ImageDecode {
        path: origin.to_path_buf(),
        source,
    })?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut out = Vec::new();
        image::RgbImage::new(width, height)
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn decodes_within_limits_and_names_the_origin_otherwise() {
        let img = decode_image_bytes(&png(3, 2), None, Path::new("cam.png")).unwrap();
        assert_eq!(img.dimensions(), (3, 2));
        let err = decode_image_bytes(b"not an image", None, Path::new("cam.jpg")).unwrap_err();
        assert!(err.to_string().contains("cam.jpg"), "{err}");
    }
}
