//! Allocation-reusing decoding of the zlib-compressed `MatrixFloat` payloads of range images.
//!
//! `RangeImage.*_compressed` holds zlib (deflate with a zlib header) of a serialized `MatrixFloat`. Rather than
//! decoding it through prost into fresh `Vec`s for every frame, [`MatrixDecoder`] inflates into a reused byte
//! buffer and walks the two-field message by hand into a reused `Vec<f32>`. It accepts packed and unpacked `data`,
//! skips unknown fields, and checks that the data length equals the product of the dimensions.

use flate2::{Decompress, FlushDecompress, Status};

/// Cap on one decompressed matrix: the largest real one, the TOP laser's 64 × 2650 × 6 float pixel pose, is about
/// 4 MiB. The shape a `MatrixFloat` declares is serialized after its data, so it cannot bound the inflation up
/// front: this absolute cap does, a payload that inflates past it is refused as soon as it does (a zlib bomb of
/// 100 KiB stops at 32 MiB), and the output grows only with the bytes inflated. After inflation the declared shape
/// must account for exactly the values there.
pub const MAX_INFLATED_BYTES: usize = 32 << 20;
const _: () = assert!(MAX_INFLATED_BYTES.is_power_of_two());

/// A decoded float tensor: row-major `data` with shape `dims`.
#[derive(Debug, Default, Clone)]
pub struct FloatMatrix {
    /// Row-major values.
    pub data: Vec<f32>,
    /// Dimensions, outermost first.
    pub dims: Vec<usize>,
}

impl FloatMatrix {
    /// Checks the shape is `[H, W, channels]` and returns `(H, W)`.
    pub fn hwc(&self, channels: usize) -> Result<(usize, usize), String> {
        match self.dims[..] {
            [h, w, c] if c == channels => Ok((h, w)),
            _ => Err(format!("matrix shape {:?} is not [H, W, {channels}]", self.dims)),
        }
    }
}

/// Reusable zlib inflater and protobuf walker for `MatrixFloat`.
pub struct MatrixDecoder {
    inflater: Decompress,
    raw: Vec<u8>,
}

impl std::fmt::Debug for MatrixDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MatrixDecoder")
            .field("raw_capacity", &self.raw.capacity())
            .finish()
    }
}

impl Default for MatrixDecoder {
    fn default() -> Self {
        Self {
            inflater: Decompress::new(true),
            raw: Vec::new(),
        }
    }
}

impl MatrixDecoder {
    /// Inflates `compressed` and decodes the `MatrixFloat` into `out` (whose buffers are reused).
    pub fn decode_compressed(&mut self, compressed: &[u8], out: &mut FloatMatrix) -> Result<(), String> {
        inflate(&mut self.inflater, compressed, &mut self.raw)?;
        decode_matrix_float(&self.raw, out)
    }
}

/// Inflates a complete zlib stream into `out` (cleared first), refusing more than [`MAX_INFLATED_BYTES`].
pub fn inflate(inflater: &mut Decompress, input: &[u8], out: &mut Vec<u8>) -> Result<(), String> {
    inflater.reset(true);
    out.clear();
    loop {
        if out.len() == out.capacity() {
            if out.len() >= MAX_INFLATED_BYTES {
                return Err(format!(
                    "zlib payload inflates past the cap of {MAX_INFLATED_BYTES} bytes"
                ));
            }
            // Powers of two up to the cap (itself one), so the buffer never exceeds it and the last growth is a
            // doubling, not a near-full copy; `reserve_exact` because `reserve` may round up past the cap.
            let target = out
                .capacity()
                .saturating_mul(2)
                .max(input.len().saturating_mul(2))
                .max(4096)
                .checked_next_power_of_two()
                .map_or(MAX_INFLATED_BYTES, |t| t.min(MAX_INFLATED_BYTES));
            out.reserve_exact(target - out.len());
        }
        let consumed = inflater.total_in() as usize;
        let before = (consumed, out.len());
        let rest = input.get(consumed..).unwrap_or(&[]);
        let status = inflater
            .decompress_vec(rest, out, FlushDecompress::None)
            .map_err(|e| format!("bad zlib payload: {e}"))?;
        match status {
            Status::StreamEnd => return Ok(()),
            Status::Ok | Status::BufError => {
                let after = (inflater.total_in() as usize, out.len());
                if after == before && out.len() < out.capacity() {
                    return Err("truncated zlib payload".to_string());
                }
            }
        }
    }
}

/// Reads a base-128 varint at `*pos`.
fn varint(bytes: &[u8], pos: &mut usize) -> Result<u64, String> {
    let mut value = 0u64;
    for shift in (0..64).step_by(7) {
        let b = *bytes.get(*pos).ok_or("truncated varint")?;
        *pos += 1;
        value |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return Ok(value);
        }
    }
    Err("varint longer than 10 bytes".to_string())
}

/// Returns the `len`-byte slice at `*pos` and advances.
fn take<'a>(bytes: &'a [u8], pos: &mut usize, len: u64) -> Result<&'a [u8], String> {
    let len = usize::try_from(len).map_err(|_| "field length overflows usize")?;
    let end = pos
        .checked_add(len)
        .filter(|&e| e <= bytes.len())
        .ok_or("field runs past the message end")?;
    let s = &bytes[*pos..end];
    *pos = end;
    Ok(s)
}

/// Skips a field of `wire` type.
fn skip(bytes: &[u8], pos: &mut usize, wire: u64) -> Result<(), String> {
    match wire {
        0 => varint(bytes, pos).map(|_| ()),
        1 => take(bytes, pos, 8).map(|_| ()),
        2 => {
            let len = varint(bytes, pos)?;
            take(bytes, pos, len).map(|_| ())
        }
        5 => take(bytes, pos, 4).map(|_| ()),
        w => Err(format!("unsupported wire type {w}")),
    }
}

fn push_floats(out: &mut Vec<f32>, packed: &[u8]) -> Result<(), String> {
    if !packed.len().is_multiple_of(4) {
        return Err(format!(
            "packed float field of {} bytes is not a multiple of 4",
            packed.len()
        ));
    }
    out.extend(
        packed
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
    Ok(())
}

fn decode_shape(bytes: &[u8], dims: &mut Vec<usize>) -> Result<(), String> {
    let mut pos = 0;
    while pos < bytes.len() {
        let key = varint(bytes, &mut pos)?;
        match (key >> 3, key & 7) {
            (1, 0) => dims.push(dim(varint(bytes, &mut pos)?)?),
            (1, 2) => {
                let len = varint(bytes, &mut pos)?;
                let packed = take(bytes, &mut pos, len)?;
                let mut p = 0;
                while p < packed.len() {
                    dims.push(dim(varint(packed, &mut p)?)?);
                }
            }
            (_, wire) => skip(bytes, &mut pos, wire)?,
        }
    }
    Ok(())
}

fn dim(v: u64) -> Result<usize, String> {
    // int32 fields are sign-extended varints: a negative dimension shows up as a huge u64.
    i32::try_from(v as i64)
        .ok()
        .and_then(|d| usize::try_from(d).ok())
        .ok_or_else(|| format!("matrix dimension {} is negative or not an int32", v as i64))
}

/// Decodes a serialized `MatrixFloat` into `out` (buffers cleared and reused).
pub fn decode_matrix_float(bytes: &[u8], out: &mut FloatMatrix) -> Result<(), String> {
    out.data.clear();
    out.dims.clear();
    let mut pos = 0;
    while pos < bytes.len() {
        let key = varint(bytes, &mut pos)?;
        match (key >> 3, key & 7) {
            (1, 2) => {
                let len = varint(bytes, &mut pos)?;
                push_floats(&mut out.data, take(bytes, &mut pos, len)?)?;
            }
            (1, 5) => push_floats(&mut out.data, take(bytes, &mut pos, 4)?)?,
            (2, 2) => {
                let len = varint(bytes, &mut pos)?;
                // A repeated occurrence of a message field merges: dims accumulate, as prost would do.
                decode_shape(take(bytes, &mut pos, len)?, &mut out.dims)?;
            }
            (_, wire) => skip(bytes, &mut pos, wire)?,
        }
    }
    let expected = out
        .dims
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| format!("matrix shape {:?} overflows", out.dims))?;
    if expected != out.data.len() {
        return Err(format!(
            "matrix shape {:?} needs {expected} values, payload has {}",
            out.dims,
            out.data.len()
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::waymo::proto;
    use prost::Message;
    use std::io::Write;

    fn zlib(bytes: &[u8]) -> Vec<u8> {
        let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
        e.write_all(bytes).unwrap();
        e.finish().unwrap()
    }

    #[test]
    fn decodes_what_prost_encodes() {
        let m = proto::MatrixFloat {
            data: (0..24).map(|i| i as f32 * 0.5).collect(),
            shape: Some(proto::MatrixShape { dims: vec![2, 3, 4] }),
        };
        let mut out = FloatMatrix::default();
        let mut dec = MatrixDecoder::default();
        dec.decode_compressed(&zlib(&m.encode_to_vec()), &mut out)
            .unwrap();
        assert_eq!(out.data, m.data);
        assert_eq!(out.dims, vec![2, 3, 4]);
        assert_eq!(out.hwc(4).unwrap(), (2, 3));
        assert!(out.hwc(6).is_err());
    }

    #[test]
    fn rejects_shape_mismatch_and_truncation() {
        let m = proto::MatrixFloat {
            data: vec![1.0; 5],
            shape: Some(proto::MatrixShape { dims: vec![2, 3] }),
        };
        let mut out = FloatMatrix::default();
        let mut dec = MatrixDecoder::default();
        let err = dec
            .decode_compressed(&zlib(&m.encode_to_vec()), &mut out)
            .unwrap_err();
        assert!(err.contains("needs 6 values"), "{err}");
        let z = zlib(&m.encode_to_vec());
        assert!(dec.decode_compressed(&z[..z.len() / 2], &mut out).is_err());
        let neg = proto::MatrixFloat {
            data: vec![],
            shape: Some(proto::MatrixShape { dims: vec![-1, 0] }),
        };
        assert!(
            dec.decode_compressed(&zlib(&neg.encode_to_vec()), &mut out)
                .unwrap_err()
                .contains("negative")
        );
    }
}
