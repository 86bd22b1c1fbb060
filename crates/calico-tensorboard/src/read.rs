//! Reading event files back (tests, tools): the TFRecord framing with both CRCs checked, then the protos.

use std::path::Path;

use calico_io::io_err;
use calico_io::tfrecord::{FOOTER_BYTES, HEADER_BYTES, masked_crc32c};
use prost::Message as _;

use crate::error::{Error, Result};
use crate::proto::{Event, Image};

/// One scalar of an event file.
#[derive(Debug, Clone, PartialEq)]
pub struct Scalar {
    /// The series (`loss/total`).
    pub tag: String,
    /// The global step.
    pub step: i64,
    /// Seconds since the Unix epoch.
    pub wall_time: f64,
    /// The value.
    pub value: f32,
}

/// The data of every record of the TFRecord bytes `bytes` of the file `path`, both CRCs of each checked.
pub fn records<'a>(path: &Path, bytes: &'a [u8]) -> Result<Vec<(u64, &'a [u8])>> {
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < bytes.len() {
        let offset = at as u64;
        let bad = |reason: String| Error::BadRecord {
            path: path.to_path_buf(),
            offset,
            reason,
        };
        let rest = &bytes[at..];
        if (rest.len() as u64) < HEADER_BYTES {
            return Err(bad(format!(
                "{} bytes left, a header needs {HEADER_BYTES}",
                rest.len()
            )));
        }
        let word =
            |from: usize| u32::from_le_bytes([rest[from], rest[from + 1], rest[from + 2], rest[from + 3]]);
        let len_bytes = &rest[..8];
        if word(8) != masked_crc32c(len_bytes) {
            return Err(bad("length crc mismatch".to_string()));
        }
        let mut len = [0u8; 8];
        len.copy_from_slice(len_bytes);
        let len = u64::from_le_bytes(len);
        let body = (rest.len() as u64) - HEADER_BYTES;
        if body < len.saturating_add(FOOTER_BYTES) {
            return Err(bad(format!("truncated: {len} data bytes and a crc, {body} left")));
        }
        let (start, end) = (HEADER_BYTES as usize, (HEADER_BYTES + len) as usize);
        let data = &rest[start..end];
        if word(end) != masked_crc32c(data) {
            return Err(bad("data crc mismatch".to_string()));
        }
        out.push((offset, data));
        at += end + FOOTER_BYTES as usize;
    }
    Ok(out)
}

/// Every event of the event file `path`, in file order.
pub fn read_events(path: &Path) -> Result<Vec<Event>> {
    let bytes = std::fs::read(path).map_err(io_err("read", path))?;
    records(path, &bytes)?
        .into_iter()
        .map(|(offset, data)| {
            Event::decode(data).map_err(|source| Error::BadEvent {
                path: path.to_path_buf(),
                offset,
                source,
            })
        })
        .collect()
}

/// Every scalar of the event file `path`, in file order.
pub fn scalars_of(path: &Path) -> Result<Vec<Scalar>> {
    let mut out = Vec::new();
    for event in read_events(path)? {
        for value in event.summary.iter().flat_map(|s| &s.value) {
            if let Some(v) = value.simple_value {
                out.push(Scalar {
                    tag: value.tag.clone(),
                    step: event.step,
                    wall_time: event.wall_time,
                    value: v,
                });
            }
        }
    }
    Ok(out)
}

/// Every picture of the event file `path`: `(tag, step, image)`, in file order.
pub fn images_of(path: &Path) -> Result<Vec<(String, i64, Image)>> {
    let mut out = Vec::new();
    for event in read_events(path)? {
        for value in event.summary.into_iter().flat_map(|s| s.value) {
            if let Some(image) = value.image {
                out.push((value.tag, event.step, image));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EventLog;

    #[test]
    fn events_round_trip_and_damage_is_found() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("events.out.tfevents.t");
        let mut log = EventLog::create(&path).unwrap();
        log.scalars(1, 10.0, [("loss/total", 0.5), ("train/lr", 1e-3)])
            .unwrap();
        log.scalars(2, 11.0, [("loss/total", 0.25)]).unwrap();
        drop(log);
        let s = scalars_of(&path).unwrap();
        assert_eq!(s.len(), 3);
        assert_eq!(
            (s[2].tag.as_str(), s[2].step, s[2].value, s[2].wall_time),
            ("loss/total", 2, 0.25, 11.0)
        );
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        let err = read_events(&path).unwrap_err();
        assert!(
            err.to_string().contains("data crc mismatch") && err.to_string().contains("events.out"),
            "{err}"
        );
        std::fs::write(&path, &bytes[..n - 2]).unwrap();
        assert!(read_events(&path).unwrap_err().to_string().contains("truncated"));
    }
}
