//! `WaymoDataset`: every `*.tfrecord` under a root, indexed for random access, plus a streaming file reader.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use prost::Message;
use serde::{Deserialize, Serialize};

use super::frame::WaymoFrame;
use super::points::{PointConverter, PointOptions};
use super::proto;
use super::tfrecord::{TfRecordIndex, TfRecordReader};
use crate::root::DatasetRoot;
use crate::sample::LoadOptions;
use crate::{Error, Result};

/// How a [`WaymoDataset`] reads its frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WaymoConfig {
    /// Range image conversion options.
    pub points: PointOptions,
    /// What [`crate::SceneDataset::get`] loads (sweeps = frames of the segment, images, close-point removal).
    pub load: LoadOptions,
    /// Keep every `segment_stride`-th segment (file) only, starting with the first: 1 keeps all, 5 keeps 20 %.
    pub segment_stride: usize,
}

impl WaymoConfig {
    /// All segments, both returns, no-label-zone points kept, the keyframe only, no close-point removal, images.
    pub fn full() -> Self {
        Self {
            points: PointOptions::official(),
            load: LoadOptions {
                sweeps: 1,
                min_distance_m: 0.0,
                load_images: true,
            },
            segment_stride: 1,
        }
    }

    /// The label-fraction subset: every `k`-th segment where `k = round(1 / fraction)` (0.2 keeps every 5th).
    pub fn label_fraction(fraction: f64) -> Result<Self> {
        if !(fraction > 0.0 && fraction <= 1.0) {
            return Err(Error::InvalidArgument(format!(
                "label fraction {fraction} is not in (0, 1]"
            )));
        }
        Ok(Self {
            segment_stride: (1.0 / fraction).round().max(1.0) as usize,
            ..Self::full()
        })
    }
}

impl Default for WaymoConfig {
    fn default() -> Self {
        Self::full()
    }
}

/// Lists every `*.tfrecord` file under `root` (recursively, sorted by path; symlinked folders are not followed,
/// and a symlinked file that resolves outside the root is [`Error::LinkEscapesRoot`]).
pub fn tfrecord_files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    let root = DatasetRoot::new(root);
    while let Some(dir) = stack.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(&dir, e))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(|e| Error::io(&path, e))?;
            if kind.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "tfrecord") && path.is_file() {
                if kind.is_symlink() {
                    root.contain(path.clone(), || "tfrecord file".to_string())?;
                }
                files.push(path);
            }
        }
    }
    files.sort();
    Ok(files)
}

/// Decodes one record into a `Frame` proto, naming the file and offset on failure.
pub fn decode_frame(bytes: &[u8], path: &Path, offset: u64) -> Result<proto::Frame> {
    proto::Frame::decode(bytes).map_err(|e| Error::BadFrame {
        path: path.to_path_buf(),
        offset,
        reason: format!("frame proto does not decode: {e}"),
    })
}

fn typed_frame(
    frame: &proto::Frame,
    options: &PointOptions,
    converter: &mut PointConverter,
    path: &Path,
    offset: u64,
) -> Result<WaymoFrame> {
    WaymoFrame::from_proto(frame, options, converter).map_err(|reason| Error::BadFrame {
        path: path.to_path_buf(),
        offset,
        reason,
    })
}

/// Streams the frames of one file in order (one record and one frame in memory at a time).
#[derive(Debug)]
pub struct WaymoFileReader {
    records: TfRecordReader<std::io::BufReader<std::fs::File>>,
    converter: PointConverter,
    options: PointOptions,
}

impl WaymoFileReader {
    /// Opens a file.
    pub fn open(path: impl AsRef<Path>, options: PointOptions) -> Result<Self> {
        Ok(Self {
            records: TfRecordReader::open(path)?,
            converter: PointConverter::new(),
            options,
        })
    }

    /// The next frame, `Ok(None)` at the end of the file.
    pub fn next_frame(&mut self) -> Result<Option<WaymoFrame>> {
        let offset = self.records.offset();
        let path = self.records.path().to_path_buf();
        let Some(bytes) = self.records.next_record()? else {
            return Ok(None);
        };
        let proto = decode_frame(bytes, &path, offset)?;
        typed_frame(&proto, &self.options, &mut self.converter, &path, offset).map(Some)
    }
}

/// A Waymo Open Dataset v1 folder: every `*.tfrecord` under the root, one segment per file.
#[derive(Debug)]
pub struct WaymoDataset {
    root: PathBuf,
    files: Vec<TfRecordIndex>,
    /// `(file, record)` of each frame.
    frames: Vec<(usize, usize)>,
    config: WaymoConfig,
    converters: Mutex<Vec<PointConverter>>,
}

impl WaymoDataset {
    /// Opens every segment under `root` with [`WaymoConfig::full`].
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(root, WaymoConfig::full())
    }

    /// Opens with a config (e.g. a label-fraction subset of segments).
    pub fn open_with(root: impl AsRef<Path>, config: WaymoConfig) -> Result<Self> {
        let root = root.as_ref();
        if config.segment_stride == 0 {
            return Err(Error::InvalidArgument(
                "segment_stride must be at least 1".to_string(),
            ));
        }
        let all = tfrecord_files(root)?;
        if all.is_empty() {
            return Err(Error::BadFile {
                path: root.to_path_buf(),
                reason: "no *.tfrecord file found".to_string(),
            });
        }
        let mut files = Vec::new();
        let mut frames = Vec::new();
        for path in all.iter().step_by(config.segment_stride) {
            let index = TfRecordIndex::build(path)?;
            frames.extend((0..index.len()).map(|r| (files.len(), r)));
            files.push(index);
        }
        Ok(Self {
            root: root.to_path_buf(),
            files,
            frames,
            config,
            converters: Mutex::new(Vec::new()),
        })
    }

    /// The label-fraction subset of this dataset: every `k`-th of its segments (`k = round(1 / fraction)`,
    /// starting with the first), without re-reading any file.
    pub fn label_fraction(&self, fraction: f64) -> Result<WaymoDataset> {
        let k = WaymoConfig::label_fraction(fraction)?.segment_stride;
        let mut files = Vec::new();
        let mut frames = Vec::new();
        for index in self.files.iter().step_by(k) {
            frames.extend((0..index.len()).map(|r| (files.len(), r)));
            files.push(index.clone());
        }
        Ok(Self {
            root: self.root.clone(),
            files,
            frames,
            config: WaymoConfig {
                segment_stride: self.config.segment_stride * k,
                ..self.config.clone()
            },
            converters: Mutex::new(Vec::new()),
        })
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The config it was opened with.
    pub fn config(&self) -> &WaymoConfig {
        &self.config
    }

    /// The segment files kept (sorted).
    pub fn segment_files(&self) -> impl Iterator<Item = &Path> {
        self.files.iter().map(|f| f.path())
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The segment (file index among [`WaymoDataset::segment_files`]) of frame `i`.
    pub fn segment_of(&self, i: usize) -> Result<usize> {
        self.frames.get(i).map(|f| f.0).ok_or(Error::IndexOutOfRange {
            index: i,
            len: self.len(),
        })
    }

    /// The file and record byte offset of frame `i`.
    pub fn record_location(&self, i: usize) -> Result<(PathBuf, u64)> {
        let &(file, record) = self.frames.get(i).ok_or(Error::IndexOutOfRange {
            index: i,
            len: self.len(),
        })?;
        Ok((
            self.files[file].path().to_path_buf(),
            self.files[file].spans()[record].offset,
        ))
    }

    /// The raw proto of frame `i`.
    pub fn frame_proto(&self, i: usize) -> Result<proto::Frame> {
        let &(file, record) = self.frames.get(i).ok_or(Error::IndexOutOfRange {
            index: i,
            len: self.len(),
        })?;
        let index = &self.files[file];
        let mut buf = Vec::new();
        index.read_into(record, &mut buf)?;
        decode_frame(&buf, index.path(), index.spans()[record].offset)
    }

    /// The typed frame `i` with points (conversion buffers are pooled across calls and threads).
    pub fn frame(&self, i: usize) -> Result<WaymoFrame> {
        let proto = self.frame_proto(i)?;
        let (file, record) = self.frames[i];
        let index = &self.files[file];
        let mut converter = self
            .converters
            .lock()
            .ok()
            .and_then(|mut pool| pool.pop())
            .unwrap_or_default();
        let frame = typed_frame(
            &proto,
            &self.config.points,
            &mut converter,
            index.path(),
            index.spans()[record].offset,
        );
        if let Ok(mut pool) = self.converters.lock() {
            pool.push(converter);
        }
        frame
    }
}
