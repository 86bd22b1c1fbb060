//! TensorBoard event files for calico runs, so that `tensorboard --logdir runs/` shows pre-training,
//! fine-tuning and the table's cells side by side.
//!
//! # Overview
//! - [`Event`], [`Summary`], [`Value`], [`Image`]: the protos of an event file (TensorFlow's field numbers),
//!   with [`Event::scalars`], [`Event::image`] and [`Image::from_png`] (size and colour space from the PNG
//!   header).
//! - [`EventLog`]: an event file opened for appending; its first event is `file_version: "brain.Event:2"`,
//!   and every event is flushed as it is written. [`EventLog::create_in`] names a new file as TensorBoard
//!   does ([`event_file_name`]).
//! - [`write_events_file`]: a whole event file written atomically (calico rebuilds derived event files, such
//!   as a run's steps, from `metrics.jsonl` on every resume).
//! - [`read_events`], [`scalars_of`], [`images_of`]: the file read back, both CRCs of every record checked.
//!
//! A key design decision: the framing is calico-io's [`calico_io::tfrecord`], the one TFRecord writer of the
//! workspace (calico-data writes Waymo segments with it), and the protos are a handful of prost structs
//! rather than TensorFlow's generated code, so the crate stays light.
//!
//! # Example
//! ```
//! use calico_tensorboard::{EventLog, scalars_of};
//! let dir = tempfile::tempdir()?;
//! let path = dir.path().join("events.out.tfevents.calico.steps");
//! let mut log = EventLog::create(&path)?;
//! log.scalars(1, 1.7e9, [("loss/total", 0.75), ("train/lr", 1e-3)])?;
//! log.scalars(2, 1.7e9 + 1.0, [("loss/total", 0.5)])?;
//! let losses: Vec<(i64, f32)> = scalars_of(&path)?
//!     .into_iter()
//!     .filter(|s| s.tag == "loss/total")
//!     .map(|s| (s.step, s.value))
//!     .collect();
//! assert_eq!(losses, [(1, 0.75), (2, 0.5)]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used, clippy::panic))]

mod error;
mod log;
mod proto;
mod read;

pub use error::{Error, Result};
pub use log::{EventLog, FILE_PREFIX, event_file_name, unix_time_s, write_events_file};
pub use proto::{Event, FILE_VERSION, Image, Summary, Value};
pub use read::{Scalar, images_of, read_events, records, scalars_of};
