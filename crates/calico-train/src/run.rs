//! Run folders: the resolved config, a JSON-lines metrics log, checkpoints and plots of one training run.
//!
//! ```text
//! <run>/config.toml          the fully resolved config (written once, checked on resume)
//! <run>/metrics.jsonl        one JSON object per logged step, appended and flushed line by line
//! <run>/events.out.tfevents.calico.steps   the same steps for TensorBoard (rebuilt from metrics.jsonl)
//! <run>/checkpoints/last.safetensors   the newest good checkpoint (atomic)
//! <run>/<name>.png           plots
//! ```

use std::fs::{self, File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{Error, Result};
use calico_io::{io_err, write_atomic};

/// Takes an advisory lock on `<run_dir>/run.lock` for the life of the returned file, so two processes never
/// train into one folder; the operating system releases it when the process ends, however it ends, so the file
/// a crashed run leaves behind never blocks a resume. `what` names the kind of run in the error
/// (`pre-training`, `fine-tuning`).
pub fn lock_run_folder(run_dir: &Path, what: &'static str) -> Result<File> {
    let path = run_dir.join("run.lock");
    let file = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(io_err("open", &path))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(fs::TryLockError::WouldBlock) => Err(Error::RunLocked {
            path: run_dir.to_path_buf(),
            what,
        }),
        Err(fs::TryLockError::Error(e)) => Err(io_err("lock", &path)(e).into()),
    }
}

/// One training run's folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    /// Creates (or reopens) the folder `root`.
    pub fn create(root: &Path) -> Result<Self> {
        fs::create_dir_all(root.join("checkpoints")).map_err(io_err("create folder", root))?;
        Ok(Self {
            root: root.to_path_buf(),
        })
    }

    /// The folder `root` as it is, created or not (a data-parallel rank that only reads what rank 0 writes).
    pub fn at(root: &Path) -> Self {
        Self {
            root: root.to_path_buf(),
        }
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// `<run>/config.toml`.
    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    /// `<run>/metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// `<run>/checkpoints/<name>.safetensors`.
    pub fn checkpoint_path(&self, name: &str) -> PathBuf {
        self.root.join("checkpoints").join(format!("{name}.safetensors"))
    }

    /// Writes the resolved config as TOML (atomically).
    pub fn write_config<C: Serialize>(&self, config: &C) -> Result<()> {
        let path = self.config_path();
        let text = toml::to_string_pretty(config).map_err(|e| Error::BadConfig {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        Ok(write_atomic(&path, text.as_bytes())?)
    }

    /// Reads the config written by [`RunDir::write_config`].
    pub fn read_config<C: DeserializeOwned>(&self) -> Result<C> {
        let path = self.config_path();
        let text = fs::read_to_string(&path).map_err(io_err("read", &path))?;
        toml::from_str(&text).map_err(|e| Error::BadConfig {
            path,
            reason: e.to_string(),
        })
    }

    /// `<run>/events.out.tfevents.calico.steps`: the logged steps as TensorBoard events.
    pub fn step_events_path(&self) -> PathBuf {
        self.root.join(crate::events::STEP_EVENTS)
    }

    /// Opens the metrics log for appending. On resume, lines for steps after `keep_up_to_step` (written after
    /// the last checkpoint) are dropped first, so the log never holds a step twice. The step events
    /// ([`RunDir::step_events_path`]) are then rebuilt from the log, and every appended line is appended to
    /// them too.
    pub fn metrics_log(&self, keep_up_to_step: Option<u64>) -> Result<MetricsLog> {
        let path = self.metrics_path();
        if let Some(last) = keep_up_to_step {
            truncate_after_step(&path, last)?;
        }
        let events = crate::events::rebuild_step_events(&self.root, &path)?;
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io_err("open", &path))?;
        Ok(MetricsLog { path, file, events })
    }
}

fn truncate_after_step(path: &Path, last: u64) -> Result<()> {
    let Ok(file) = File::open(path) else { return Ok(()) };
    let mut kept = String::new();
    for line in BufReader::new(file).lines() {
        let line = line.map_err(io_err("read", path))?;
        let step = serde_json::from_str::<serde_json::Value>(&line)
            .ok()
            .and_then(|v| v.get("step")?.as_u64());
        if step.is_none_or(|s| s <= last) {
            kept.push_str(&line);
            kept.push('\n');
        }
    }
    Ok(write_atomic(path, kept.as_bytes())?)
}

/// An append-only JSON-lines log, and its step events for TensorBoard; each record is flushed as it is
/// written.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    file: File,
    events: calico_tensorboard::EventLog,
}

impl MetricsLog {
    /// Appends one record (serialised as one JSON line), then its event ([`crate::step_event`] of the line as
    /// it is read back, so an appended event equals a rebuilt one).
    pub fn append<R: Serialize>(&mut self, record: &R) -> Result<()> {
        let bad = |e: serde_json::Error| Error::BadConfig {
            path: self.path.clone(),
            reason: e.to_string(),
        };
        let mut line = serde_json::to_string(record).map_err(bad)?;
        let event = crate::events::step_event(&serde_json::from_str(&line).map_err(bad)?);
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .map_err(io_err("append", &self.path))?;
        self.file.flush().map_err(io_err("flush", &self.path))?;
        if let Some(event) = event {
            self.events.write(&event)?;
        }
        Ok(())
    }

    /// Reads every record of the log at `path`.
    pub fn read_all(path: &Path) -> Result<Vec<serde_json::Value>> {
        let file = File::open(path).map_err(io_err("open", path))?;
        BufReader::new(file)
            .lines()
            .map(|line| {
                let line = line.map_err(io_err("read", path))?;
                serde_json::from_str(&line).map_err(|e| Error::BadConfig {
                    path: path.to_path_buf(),
                    reason: e.to_string(),
                })
            })
            .collect()
    }
}
