//! The life of a run folder, the same for pre-training and fine-tuning: create it, take its lock, refuse it
//! or resume it, write the resolved config once and check it on every resume, write `summary.json` at the
//! end; and the options and progress reports every trainer takes.
//!
//! ```text
//! <run>/run.lock       advisory lock, held while a process trains into the folder
//! <run>/config.toml    the resolved config: written by the first invocation, compared by every resume
//! <run>/summary.json   what the last invocation did (atomic)
//! ```

use std::fs::File;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{Error, Result};
use crate::phase::PhaseSummary;
use crate::run::lock_run_folder;
use crate::steps::StepRecord;

/// The kind of run a folder holds (named in messages).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunKind {
    /// A pre-training run (stages in sub-folders).
    Pretraining,
    /// A fine-tune.
    Finetuning,
}

impl RunKind {
    /// `pre-training` or `fine-tuning`.
    pub fn name(self) -> &'static str {
        match self {
            RunKind::Pretraining => "pre-training",
            RunKind::Finetuning => "fine-tuning",
        }
    }
}

/// What to do with a folder that already holds a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Existing {
    /// Refuse it ([`Error::RunExists`]): a new run needs a new folder.
    #[default]
    Refuse,
    /// Continue it from its checkpoints, with the config stored in it.
    Resume,
}

/// What the caller wants besides the config (every trainer takes these).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunOptions {
    /// What to do with a folder that already holds a run.
    pub existing: Existing,
    /// Stop (with a checkpoint) as soon as a phase has completed this many steps in total; the schedule still
    /// spans the whole phase, so a later resume continues exactly.
    pub stop_at_step: Option<u64>,
    /// Testing aid for the NaN guard: the loss of this 0-based step of every phase is replaced by NaN.
    pub inject_nan_at_step: Option<u64>,
    /// The data-parallel group this process trains in (one process by default): every rank builds its
    /// share of each global batch, gradients and batch statistics are synchronised, and only rank 0 writes
    /// the run folder.
    pub group: calico_dist::Group,
}

impl RunOptions {
    /// Options that continue a run found in the folder.
    pub fn resuming() -> Self {
        RunOptions {
            existing: Existing::Resume,
            ..RunOptions::default()
        }
    }

    /// `loss`, or NaN times it at the step [`RunOptions::inject_nan_at_step`] names (the NaN guard's test).
    pub fn poison(&self, step: u64, loss: candle_core::Tensor) -> Result<candle_core::Tensor> {
        if self.inject_nan_at_step == Some(step) {
            Ok((loss * f64::NAN)?)
        } else {
            Ok(loss)
        }
    }
}

/// Progress reports of a run; `cargo xtask` draws progress bars from them. `F` is the trainer's own part of
/// a `metrics.jsonl` line ([`StepRecord::extra`]).
pub trait Observer<F> {
    /// A phase (a pre-training stage, a fine-tune) starts or resumes at `start_step` of `total_steps`.
    fn phase_started(&mut self, _phase: &str, _start_step: u64, _total_steps: u64) {}
    /// One optimizer step finished.
    fn step(&mut self, _record: &StepRecord<F>) {}
    /// A phase ended.
    fn phase_finished(&mut self, _summary: &PhaseSummary) {}
    /// A line of information (pooling, world generation, ...).
    fn message(&mut self, _text: &str) {}
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl<F> Observer<F> for Silent {}

/// A run folder opened for training: created, locked for the life of this value, its config written or
/// checked (by rank 0 of a data-parallel group; the other ranks only read it).
#[derive(Debug)]
pub struct OpenRun {
    root: PathBuf,
    resumed: bool,
    writer: bool,
    _lock: Option<File>,
}

impl OpenRun {
    /// Opens `root` for a run of `cfg`: creates the folder, takes its `run.lock` ([`Error::RunLocked`] while
    /// another process trains there), then either writes `config.toml` (a new run) or, when the folder
    /// already holds one, refuses it ([`Error::RunExists`], unless `options.existing` is
    /// [`Existing::Resume`]) or checks that the stored config, read with `load`, equals `cfg`
    /// ([`Error::ConfigDiffers`]). In a data-parallel group rank 0 does all that and the other ranks wait for
    /// it, touch nothing and learn from rank 0 whether the run was resumed.
    pub fn open<C, E>(
        root: &Path,
        cfg: &C,
        kind: RunKind,
        options: &RunOptions,
        load: impl FnOnce(&Path) -> std::result::Result<C, E>,
    ) -> std::result::Result<Self, E>
    where
        C: Serialize + PartialEq,
        E: From<Error>,
    {
        let group = &options.group;
        if !group.is_writer() {
            let resumed = group.broadcast_u64(0, 0).map_err(Error::from)? == 1;
            return Ok(OpenRun {
                root: root.to_path_buf(),
                resumed,
                writer: false,
                _lock: None,
            });
        }
        let run = Self::open_writer(root, cfg, kind, options.existing, load)?;
        if !group.is_single() {
            group
                .broadcast_u64(u64::from(run.resumed), 0)
                .map_err(Error::from)?;
        }
        Ok(run)
    }

    fn open_writer<C, E>(
        root: &Path,
        cfg: &C,
        kind: RunKind,
        existing: Existing,
        load: impl FnOnce(&Path) -> std::result::Result<C, E>,
    ) -> std::result::Result<Self, E>
    where
        C: Serialize + PartialEq,
        E: From<Error>,
    {
        check_output_folder(root, "config.toml")?;
        std::fs::create_dir_all(root)
            .map_err(calico_io::io_err("create folder", root))
            .map_err(Error::from)?;
        let lock = lock_run_folder(root, kind.name())?;
        // What a killed run was writing when it died (its stages and checkpoints are two levels down).
        calico_io::remove_stale_temporaries(root, 2).map_err(Error::from)?;
        let config_path = root.join("config.toml");
        let resumed = config_path.exists();
        if resumed {
            if existing == Existing::Refuse {
                return Err(Error::RunExists {
                    path: root.to_path_buf(),
                }
                .into());
            }
            if &load(&config_path)? != cfg {
                return Err(Error::ConfigDiffers {
                    path: root.to_path_buf(),
                }
                .into());
            }
        } else {
            calico_io::write_atomic(&config_path, crate::config::to_toml(cfg)?.as_bytes())
                .map_err(Error::from)?;
        }
        Ok(OpenRun {
            root: root.to_path_buf(),
            resumed,
            writer: true,
            _lock: Some(lock),
        })
    }

    /// The run folder.
    pub fn path(&self) -> &Path {
        &self.root
    }

    /// Whether the folder held this run already (a resume).
    pub fn resumed(&self) -> bool {
        self.resumed
    }

    /// Writes `<run>/summary.json` (pretty JSON, atomically).
    pub fn write_summary<S: Serialize>(&self, summary: &S) -> Result<()> {
        self.write_json("summary.json", summary)
    }

    /// Whether this process writes the run folder (rank 0).
    pub fn is_writer(&self) -> bool {
        self.writer
    }

    /// Writes `<run>/<name>` as pretty JSON, atomically (rank 0 only; the other ranks write nothing).
    pub fn write_json<S: Serialize>(&self, name: &str, value: &S) -> Result<()> {
        if !self.writer {
            return Ok(());
        }
        let path = self.root.join(name);
        let json = serde_json::to_string_pretty(value).map_err(|e| Error::BadConfig {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        Ok(calico_io::write_atomic(&path, json.as_bytes())?)
    }
}

/// Refuses, before anything is created in it, a folder that cannot hold a run: one that holds entries but not
/// `marker` ([`Error::NotARun`]; only the `run.lock` a run takes before it writes its config is allowed beside
/// nothing else), or one with a symbolic link among its entries ([`Error::SymlinkInRun`]), so that a mistyped
/// `--run` or `--out` never writes among a dataset's files or through a link out of its folder. A folder that
/// does not exist yet is fine. Training runs check for `config.toml` ([`OpenRun::open`]); the table for its
/// `table.toml`.
pub fn check_output_folder(root: &Path, marker: &'static str) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(root) else {
        return Ok(());
    };
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.map_err(calico_io::io_err("list", root))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let kind = entry
            .file_type()
            .map_err(calico_io::io_err("inspect", &entry.path()))?;
        if kind.is_symlink() {
            return Err(Error::SymlinkInRun {
                path: root.to_path_buf(),
                entry: name,
            });
        }
        names.push(name);
    }
    names.sort();
    let holds_marker = names.iter().any(|n| n == marker);
    match names.into_iter().find(|n| n != "run.lock") {
        Some(entry) if !holds_marker => Err(Error::NotARun {
            path: root.to_path_buf(),
            entry,
            marker,
        }),
        _ => Ok(()),
    }
}

/// Continues the run in `root` with the config stored there: `load` reads `<root>/config.toml`, `run` runs it
/// with `options` switched to [`Existing::Resume`].
pub fn resume<C, R, E>(
    root: &Path,
    options: &RunOptions,
    load: impl FnOnce(&Path) -> std::result::Result<C, E>,
    run: impl FnOnce(&C, &Path, &RunOptions) -> std::result::Result<R, E>,
) -> std::result::Result<R, E> {
    let cfg = load(&root.join("config.toml"))?;
    let options = RunOptions {
        existing: Existing::Resume,
        ..options.clone()
    };
    run(&cfg, root, &options)
}

/// Reads `<run>/summary.json` of a finished run folder, if there is one.
pub fn read_summary(root: &Path) -> Result<Option<serde_json::Value>> {
    let path = root.join("summary.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(calico_io::io_err("read", &path))?;
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| Error::BadConfig {
            path,
            reason: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, Serialize, serde::Deserialize)]
    struct Cfg {
        seed: u64,
    }

    fn load(path: &Path) -> Result<Cfg> {
        crate::config::load(path, |_: &Cfg| Ok(()))
    }

    #[test]
    fn a_folder_that_is_not_a_run_is_refused_before_anything_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let dataset = dir.path().join("dataset");
        std::fs::create_dir_all(dataset.join("v1.0-mini")).unwrap();
        std::fs::write(dataset.join("v1.0-mini/sample.json"), "[]").unwrap();
        let cfg = Cfg { seed: 3 };
        let err =
            OpenRun::open(&dataset, &cfg, RunKind::Pretraining, &RunOptions::default(), load).unwrap_err();
        assert!(
            matches!(err, Error::NotARun { ref entry, .. } if entry == "v1.0-mini"),
            "{err}"
        );
        assert!(err.to_string().contains("not a calico run"), "{err}");
        let mut left: Vec<_> = std::fs::read_dir(&dataset)
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        left.sort();
        assert_eq!(left, ["v1.0-mini"], "nothing was written into the dataset");
        // An empty folder, and a folder where a run stopped after taking its lock, are fine.
        let empty = dir.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(OpenRun::open(&empty, &cfg, RunKind::Pretraining, &RunOptions::default(), load).is_ok());
        let locked = dir.path().join("locked");
        std::fs::create_dir_all(&locked).unwrap();
        std::fs::write(locked.join("run.lock"), "").unwrap();
        assert!(OpenRun::open(&locked, &cfg, RunKind::Pretraining, &RunOptions::default(), load).is_ok());
        // A link among a run folder's entries is refused, even in a run that exists.
        let linked = dir.path().join("linked");
        drop(OpenRun::open(&linked, &cfg, RunKind::Pretraining, &RunOptions::default(), load).unwrap());
        std::os::unix::fs::symlink(dir.path(), linked.join("checkpoints")).unwrap();
        let err =
            OpenRun::open(&linked, &cfg, RunKind::Pretraining, &RunOptions::resuming(), load).unwrap_err();
        assert!(
            matches!(err, Error::SymlinkInRun { ref entry, .. } if entry == "checkpoints"),
            "{err}"
        );
    }

    #[test]
    fn a_folder_is_refused_resumed_or_checked_as_asked() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        let cfg = Cfg { seed: 3 };
        let run = OpenRun::open(&root, &cfg, RunKind::Finetuning, &RunOptions::default(), load).unwrap();
        assert!(!run.resumed());
        run.write_summary(&serde_json::json!({"steps": 2})).unwrap();
        drop(run);
        assert_eq!(read_summary(&root).unwrap().unwrap()["steps"], 2);
        let err = OpenRun::open(&root, &cfg, RunKind::Finetuning, &RunOptions::default(), load).unwrap_err();
        assert!(matches!(err, Error::RunExists { .. }), "{err}");
        assert!(err.to_string().contains("already holds a run"), "{err}");
        let again = OpenRun::open(&root, &cfg, RunKind::Finetuning, &RunOptions::resuming(), load).unwrap();
        assert!(again.resumed());
        let other = OpenRun::open(
            &root,
            &Cfg { seed: 4 },
            RunKind::Finetuning,
            &RunOptions::resuming(),
            load,
        );
        assert!(
            matches!(other, Err(Error::RunLocked { .. })),
            "the first is still open"
        );
        drop(again);
        let other = OpenRun::open(
            &root,
            &Cfg { seed: 4 },
            RunKind::Finetuning,
            &RunOptions::resuming(),
            load,
        );
        assert!(matches!(other, Err(Error::ConfigDiffers { .. })));
        let resumed = resume(&root, &RunOptions::default(), load, |c, r, o| {
            assert_eq!(o.existing, Existing::Resume);
            OpenRun::open(r, c, RunKind::Finetuning, o, load).map(|run| run.resumed())
        });
        assert!(resumed.unwrap());
    }
}
