//! Writing event files: an [`EventLog`] that appends and flushes event by event, and
//! [`write_events_file`], a whole file written atomically.

use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use calico_io::io_err;
use calico_io::tfrecord::{TfRecordWriter, write_record};
use prost::Message as _;

use crate::error::Result;
use crate::proto::{Event, Image};

/// What every event file's name starts with (TensorBoard loads the files whose name holds `tfevents`).
pub const FILE_PREFIX: &str = "events.out.tfevents";

/// Seconds since the Unix epoch, now (0 on a clock before 1970).
pub fn unix_time_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// TensorBoard's file name, `events.out.tfevents.<unix seconds>.<host>.<suffix>` (the host from
/// `/proc/sys/kernel/hostname`, `calico` where there is none).
pub fn event_file_name(suffix: &str) -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty() && !h.contains(['/', '\0']))
        .unwrap_or_else(|| "calico".to_string());
    format!("{FILE_PREFIX}.{}.{host}.{suffix}", unix_time_s() as u64)
}

/// An event file open for appending: every event is framed, written and flushed at once, so that
/// TensorBoard (and a killed process) sees whole events only, up to the last one written.
#[derive(Debug)]
pub struct EventLog {
    path: PathBuf,
    writer: TfRecordWriter<BufWriter<File>>,
}

impl EventLog {
    /// Creates (or truncates) the event file `path` and writes its first event, `file_version`.
    pub fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).map_err(io_err("create", path))?;
        let mut log = Self::wrap(path, file);
        log.write(&Event::file_version(unix_time_s()))?;
        Ok(log)
    }

    /// Creates a new event file in `dir` under TensorBoard's name ([`event_file_name`]).
    pub fn create_in(dir: &Path, suffix: &str) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(io_err("create folder", dir))?;
        Self::create(&dir.join(event_file_name(suffix)))
    }

    /// Opens the event file `path` for appending (creating it, with its `file_version` event, when it does
    /// not exist or is empty).
    pub fn append_to(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io_err("open", path))?;
        let empty = file.metadata().map_err(io_err("inspect", path))?.len() == 0;
        let mut log = Self::wrap(path, file);
        if empty {
            log.write(&Event::file_version(unix_time_s()))?;
        }
        Ok(log)
    }

    fn wrap(path: &Path, file: File) -> Self {
        EventLog {
            path: path.to_path_buf(),
            writer: TfRecordWriter::new(BufWriter::new(file)),
        }
    }

    /// The event file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one event and flushes it.
    pub fn write(&mut self, event: &Event) -> Result<()> {
        let bytes = event.encode_to_vec();
        self.writer
            .write_record(&bytes)
            .and_then(|()| self.writer.flush())
            .map_err(io_err("append", &self.path))?;
        Ok(())
    }

    /// Appends the scalars `(tag, value)` of `step`, logged at `wall_time` (seconds since the Unix epoch).
    pub fn scalars<'a>(
        &mut self,
        step: u64,
        wall_time: f64,
        values: impl IntoIterator<Item = (&'a str, f32)>,
    ) -> Result<()> {
        self.write(&Event::scalars(step, wall_time, values))
    }

    /// Appends a picture tagged `tag` at `step`.
    pub fn image(&mut self, step: u64, wall_time: f64, tag: &str, image: Image) -> Result<()> {
        self.write(&Event::image(step, wall_time, tag, image))
    }
}

/// Writes the event file `path` atomically (a temporary sibling renamed over it): a `file_version` event at
/// `wall_time`, then `events` in order. A reader sees the old file or the new one, never half of either.
pub fn write_events_file<'a>(
    path: &Path,
    wall_time: f64,
    events: impl IntoIterator<Item = &'a Event>,
) -> Result<()> {
    calico_io::write_atomic_with(path, |w| {
        write_record(w, &Event::file_version(wall_time).encode_to_vec())?;
        for event in events {
            write_record(w, &event.encode_to_vec())?;
        }
        Ok(())
    })?;
    Ok(())
}

impl Drop for EventLog {
    fn drop(&mut self) {
        let _ = self.writer.flush();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_file_name_is_tensorboards() {
        let name = event_file_name("steps");
        assert!(
            name.starts_with("events.out.tfevents.") && name.ends_with(".steps"),
            "{name}"
        );
        assert!(name.split('.').count() >= 6, "{name}");
    }

    #[test]
    fn a_log_reopened_for_appending_keeps_one_file_version() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("events.out.tfevents.test");
        EventLog::append_to(&path)
            .unwrap()
            .scalars(1, 1.0, [("a", 1.0)])
            .unwrap();
        EventLog::append_to(&path)
            .unwrap()
            .scalars(2, 2.0, [("a", 2.0)])
            .unwrap();
        let events = crate::read_events(&path).unwrap();
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].file_version, crate::FILE_VERSION);
        assert!(events[1..].iter().all(|e| e.file_version.is_empty()));
        let log = EventLog::create_in(dir.path(), "x").unwrap();
        assert_eq!(crate::read_events(log.path()).unwrap().len(), 1);
    }
}
