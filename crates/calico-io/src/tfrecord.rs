//! TFRecord framing, the writer side: the masked CRC-32C and the framing of one record.
//!
//! Each record is `u64 length (LE) | u32 masked_crc32c(length bytes) | data | u32 masked_crc32c(data)` with
//! `masked = rotr(crc, 15) + 0xa282ead8` (TensorFlow "TFRecords format details"). Waymo segments and
//! TensorBoard event files share it; calico-data holds the reader, calico-tensorboard the event files.

use std::io::Write;

/// The constant TFRecord adds to the rotated CRC.
pub const MASK_DELTA: u32 = 0xa282_ead8;

/// Bytes before a record's data: the length and its masked CRC.
pub const HEADER_BYTES: u64 = 12;

/// Bytes after a record's data: its masked CRC.
pub const FOOTER_BYTES: u64 = 4;

/// The masked CRC-32C that TFRecord stores.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

/// Writes one framed record to `w` (length, its CRC, the data, its CRC).
pub fn write_record(w: &mut impl Write, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    w.write_all(&len)?;
    w.write_all(&masked_crc32c(&len).to_le_bytes())?;
    w.write_all(data)?;
    w.write_all(&masked_crc32c(data).to_le_bytes())
}

/// Writes TFRecord framing to any writer.
#[derive(Debug)]
pub struct TfRecordWriter<W: Write> {
    inner: W,
}

impl<W: Write> TfRecordWriter<W> {
    /// Wraps a writer.
    pub fn new(inner: W) -> Self {
        Self { inner }
    }

    /// Appends one record.
    pub fn write_record(&mut self, data: &[u8]) -> std::io::Result<()> {
        write_record(&mut self.inner, data)
    }

    /// Flushes the writer.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }

    /// The wrapped writer.
    pub fn get_ref(&self) -> &W {
        &self.inner
    }

    /// Flushes and returns the writer.
    pub fn into_inner(mut self) -> std::io::Result<W> {
        self.inner.flush()?;
        Ok(self.inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_crc_matches_tensorflow() {
        // crc32c("") = 0, so the masked value is the mask delta itself.
        assert_eq!(masked_crc32c(b""), MASK_DELTA);
        // crc32c("123456789") = 0xe3069283 (the CRC-32C check value).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc32c(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(MASK_DELTA)
        );
    }

    #[test]
    fn a_record_is_framed_with_both_crcs() {
        let mut w = TfRecordWriter::new(Vec::new());
        w.write_record(b"abc").unwrap();
        let bytes = w.into_inner().unwrap();
        assert_eq!(bytes.len() as u64, HEADER_BYTES + 3 + FOOTER_BYTES);
        assert_eq!(&bytes[..8], &3u64.to_le_bytes());
        assert_eq!(&bytes[8..12], &masked_crc32c(&3u64.to_le_bytes()).to_le_bytes());
        assert_eq!(&bytes[12..15], b"abc");
        assert_eq!(&bytes[15..], &masked_crc32c(b"abc").to_le_bytes());
    }
}
