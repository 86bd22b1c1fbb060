//! TFRecord framing: a streaming reader, an index of record offsets, and an atomic writer.
//!
//! Each record is `u64 length (LE) | u32 masked_crc32c(length bytes) | data | u32 masked_crc32c(data)` with
//! `masked = rotr(crc, 15) + 0xa282ead8` (TensorFlow "TFRecords format details"). The reader checks the length CRC
//! **before** it trusts the length, caps the length (`max_record_bytes`, 256 MiB by default), and grows its one
//! reusable buffer only as bytes actually arrive, so a corrupt or hostile length never sizes an allocation.
//! The writer side (the masked CRC, the framing of one record, [`TfRecordWriter`]) is calico-io's
//! [`calico_io::tfrecord`], re-exported here.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// Default cap on one record's length (256 MiB; real Waymo frames are a few MiB).
pub const DEFAULT_MAX_RECORD_BYTES: u64 = 256 << 20;

use calico_io::tfrecord::{FOOTER_BYTES, HEADER_BYTES};
pub use calico_io::tfrecord::{TfRecordWriter, masked_crc32c};

/// What is wrong with a record (carried by [`Error::TfRecord`] with the file and byte offset).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RecordFault {
    /// The file ends inside a record.
    Truncated {
        /// Which part was cut (`"header"`, `"data"`, `"data crc"`).
        part: &'static str,
        /// Bytes the part needs.
        needed: u64,
        /// Bytes that were there.
        got: u64,
    },
    /// The CRC of the 8 length bytes does not match.
    LengthCrc {
        /// The stored masked CRC.
        stored: u32,
        /// The masked CRC computed from the bytes.
        computed: u32,
    },
    /// The CRC of the data does not match.
    DataCrc {
        /// The stored masked CRC.
        stored: u32,
        /// The masked CRC computed from the bytes.
        computed: u32,
    },
    /// The (CRC-valid) length exceeds the reader's cap.
    TooLong {
        /// The length field.
        len: u64,
        /// The cap.
        max: u64,
    },
}

impl std::fmt::Display for RecordFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RecordFault::Truncated { part, needed, got } => {
                write!(f, "truncated record: {part} needs {needed} bytes, file has {got}")
            }
            RecordFault::LengthCrc { stored, computed } => {
                write!(
                    f,
                    "length crc mismatch (stored {stored:#010x}, computed {computed:#010x})"
                )
            }
            RecordFault::DataCrc { stored, computed } => {
                write!(
                    f,
                    "data crc mismatch (stored {stored:#010x}, computed {computed:#010x})"
                )
            }
            RecordFault::TooLong { len, max } => {
                write!(f, "record length {len} exceeds the cap of {max} bytes")
            }
        }
    }
}

fn fault(path: &Path, offset: u64, fault: RecordFault) -> Error {
    Error::TfRecord {
        path: path.to_path_buf(),
        offset,
        fault,
    }
}

/// Reads up to `buf.len()` bytes, returning how many were read (short only at end of file).
fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Parses and validates a 12-byte record header; returns the data length.
fn parse_header(path: &Path, offset: u64, header: &[u8; 12], max: u64) -> Result<u64> {
    let mut len_bytes = [0u8; 8];
    len_bytes.copy_from_slice(&header[..8]);
    let mut crc_bytes = [0u8; 4];
    crc_bytes.copy_from_slice(&header[8..]);
    let stored = u32::from_le_bytes(crc_bytes);
    let computed = masked_crc32c(&len_bytes);
    if stored != computed {
        return Err(fault(path, offset, RecordFault::LengthCrc { stored, computed }));
    }
    let len = u64::from_le_bytes(len_bytes);
    if len > max {
        return Err(fault(path, offset, RecordFault::TooLong { len, max }));
    }
    Ok(len)
}

/// A streaming TFRecord reader: one record in memory at a time, in one reused buffer.
#[derive(Debug)]
pub struct TfRecordReader<R> {
    inner: R,
    path: PathBuf,
    offset: u64,
    buf: Vec<u8>,
    max_record_bytes: u64,
    failed: bool,
}

impl TfRecordReader<BufReader<File>> {
    /// Opens a file for streaming.
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        Ok(Self::new(BufReader::with_capacity(1 << 16, file), path))
    }
}

impl<R: Read> TfRecordReader<R> {
    /// Wraps any reader; `path` only names the source in errors.
    pub fn new(inner: R, path: impl Into<PathBuf>) -> Self {
        Self {
            inner,
            path: path.into(),
            offset: 0,
            buf: Vec::new(),
            max_record_bytes: DEFAULT_MAX_RECORD_BYTES,
            failed: false,
        }
    }

    /// Sets the cap on one record's length.
    pub fn with_max_record_bytes(mut self, max: u64) -> Self {
        self.max_record_bytes = max;
        self
    }

    /// The byte offset of the next record.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    /// The source path (as given).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Reads the next record; `Ok(None)` at a clean end of file. After an error every call returns `Ok(None)`
    /// (the framing is lost; nothing after a bad record can be trusted).
    pub fn next_record(&mut self) -> Result<Option<&[u8]>> {
        if self.failed {
            return Ok(None);
        }
        match self.read_one() {
            Ok(true) => Ok(Some(&self.buf)),
            Ok(false) => Ok(None),
            Err(e) => {
                self.failed = true;
                Err(e)
            }
        }
    }

    fn read_one(&mut self) -> Result<bool> {
        let start = self.offset;
        let mut header = [0u8; 12];
        let got = read_full(&mut self.inner, &mut header).map_err(|e| Error::io(&self.path, e))?;
        if got == 0 {
            return Ok(false);
        }
        if got < header.len() {
            let f = RecordFault::Truncated {
                part: "header",
                needed: HEADER_BYTES,
                got: got as u64,
            };
            return Err(fault(&self.path, start, f));
        }
        let len = parse_header(&self.path, start, &header, self.max_record_bytes)?;
        self.buf.clear();
        // `take` + `read_to_end` grows the buffer with the bytes that actually arrive.
        let got = (&mut self.inner)
            .take(len)
            .read_to_end(&mut self.buf)
            .map_err(|e| Error::io(&self.path, e))? as u64;
        if got < len {
            return Err(fault(
                &self.path,
                start,
                RecordFault::Truncated {
                    part: "data",
                    needed: len,
                    got,
                },
            ));
        }
        let mut crc = [0u8; 4];
        let got = read_full(&mut self.inner, &mut crc).map_err(|e| Error::io(&self.path, e))?;
        if got < crc.len() {
            let f = RecordFault::Truncated {
                part: "data crc",
                needed: FOOTER_BYTES,
                got: got as u64,
            };
            return Err(fault(&self.path, start, f));
        }
        let stored = u32::from_le_bytes(crc);
        let computed = masked_crc32c(&self.buf);
        if stored != computed {
            return Err(fault(
                &self.path,
                start,
                RecordFault::DataCrc { stored, computed },
            ));
        }
        self.offset = start + HEADER_BYTES + len + FOOTER_BYTES;
        Ok(true)
    }
}

/// Where one record lies in its file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordSpan {
    /// Byte offset of the record header.
    pub offset: u64,
    /// Length of the data.
    pub len: u64,
}

/// The offsets of every record of a file, for random access (built from the headers alone).
#[derive(Debug, Clone)]
pub struct TfRecordIndex {
    path: PathBuf,
    spans: Vec<RecordSpan>,
    max_record_bytes: u64,
}

impl TfRecordIndex {
    /// Scans a file's record headers (length CRCs checked, data skipped; data CRCs are checked on read).
    pub fn build(path: impl AsRef<Path>) -> Result<Self> {
        Self::build_with_cap(path, DEFAULT_MAX_RECORD_BYTES)
    }

    /// As [`TfRecordIndex::build`] with a custom record length cap.
    pub fn build_with_cap(path: impl AsRef<Path>, max_record_bytes: u64) -> Result<Self> {
        let path = path.as_ref();
        let file = File::open(path).map_err(|e| Error::io(path, e))?;
        let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
        let mut reader = BufReader::with_capacity(1 << 12, file);
        let mut spans = Vec::new();
        let mut offset = 0u64;
        while offset < file_len {
            let remaining = file_len - offset;
            if remaining < HEADER_BYTES {
                let f = RecordFault::Truncated {
                    part: "header",
                    needed: HEADER_BYTES,
                    got: remaining,
                };
                return Err(fault(path, offset, f));
            }
            let mut header = [0u8; 12];
            reader.read_exact(&mut header).map_err(|e| Error::io(path, e))?;
            let len = parse_header(path, offset, &header, max_record_bytes)?;
            let body = remaining - HEADER_BYTES;
            if body < len + FOOTER_BYTES {
                let (part, needed, got) = if body < len {
                    ("data", len, body)
                } else {
                    ("data crc", FOOTER_BYTES, body - len)
                };
                return Err(fault(path, offset, RecordFault::Truncated { part, needed, got }));
            }
            spans.push(RecordSpan { offset, len });
            offset += HEADER_BYTES + len + FOOTER_BYTES;
            reader
                .seek(SeekFrom::Start(offset))
                .map_err(|e| Error::io(path, e))?;
        }
        Ok(Self {
            path: path.to_path_buf(),
            spans,
            max_record_bytes,
        })
    }

    /// The indexed file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The record spans in file order.
    pub fn spans(&self) -> &[RecordSpan] {
        &self.spans
    }

    /// Number of records.
    pub fn len(&self) -> usize {
        self.spans.len()
    }

    /// Whether the file has no records.
    pub fn is_empty(&self) -> bool {
        self.spans.is_empty()
    }

    /// Reads record `i` into `buf` (cleared first), checking both CRCs.
    pub fn read_into(&self, i: usize, buf: &mut Vec<u8>) -> Result<()> {
        let span = self.spans.get(i).copied().ok_or(Error::IndexOutOfRange {
            index: i,
            len: self.len(),
        })?;
        let mut file = File::open(&self.path).map_err(|e| Error::io(&self.path, e))?;
        file.seek(SeekFrom::Start(span.offset))
            .map_err(|e| Error::io(&self.path, e))?;
        let mut reader = TfRecordReader::new(file, &self.path).with_max_record_bytes(self.max_record_bytes);
        reader.offset = span.offset;
        match reader.next_record()? {
            Some(data) => {
                buf.clear();
                buf.extend_from_slice(data);
                Ok(())
            }
            None => {
                let f = RecordFault::Truncated {
                    part: "header",
                    needed: HEADER_BYTES,
                    got: 0,
                };
                Err(fault(&self.path, span.offset, f))
            }
        }
    }
}

/// Writes a whole TFRecord file atomically: a temporary file in the same folder, renamed on success.
pub fn write_tfrecord_file<'a>(
    path: impl AsRef<Path>,
    records: impl IntoIterator<Item = &'a [u8]>,
) -> Result<()> {
    crate::nuscenes::tables::write_atomic(path.as_ref(), |w| {
        let mut writer = TfRecordWriter::new(w);
        for record in records {
            writer.write_record(record)?;
        }
        writer.into_inner().map(drop)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_reuses_its_buffer() {
        let mut bytes = Vec::new();
        let mut w = TfRecordWriter::new(&mut bytes);
        w.write_record(&[7u8; 1000]).unwrap();
        w.write_record(&[8u8; 10]).unwrap();
        let mut r = TfRecordReader::new(&bytes[..], "mem");
        assert_eq!(r.next_record().unwrap().unwrap().len(), 1000);
        let cap = r.buf.capacity();
        assert_eq!(r.next_record().unwrap().unwrap(), &[8u8; 10]);
        assert_eq!(r.buf.capacity(), cap);
        assert!(r.next_record().unwrap().is_none());
    }
}
