//! `<run>/encoders.json`: the pre-trained parts a run exports, so that another run (a fine-tune, an export
//! to BEVFusion) can load them through the checkpoint format alone, without knowing how they were trained.
//!
//! ```text
//! {"method": "calico", "parts": [
//!   {"prefix": "encoders.lidar.",  "phase": "prc", "checkpoint": "prc/checkpoints/final.safetensors", "config": {...}},
//!   {"prefix": "encoders.camera.", "phase": "rad", "checkpoint": "rad/checkpoints/final.safetensors", "config": {...}}]}
//! ```

use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The file name of the manifest in a run folder.
pub const EXPORTS_FILE: &str = "encoders.json";

/// One exported part: the variables under `prefix` of one checkpoint, and the config they were built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportedPart {
    /// Variable-name prefix of the part (BEVFusion's checkpoint keys: `encoders.lidar.`, `encoders.camera.`).
    pub prefix: String,
    /// The phase that trained it (a pre-training stage).
    pub phase: String,
    /// The checkpoint that holds it, relative to the run folder.
    pub checkpoint: PathBuf,
    /// The part's config, as JSON of the config type the model builds it from.
    pub config: serde_json::Value,
}

/// What a run exports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Exports {
    /// How the parts were made (the pre-training method: `calico`, `prc`, ...).
    pub method: String,
    /// The parts, each prefix at most once.
    pub parts: Vec<ExportedPart>,
}

impl Exports {
    /// Writes `<run>/encoders.json` atomically.
    pub fn write(&self, run: &Path) -> Result<()> {
        let path = run.join(EXPORTS_FILE);
        let json = serde_json::to_string_pretty(self).map_err(|e| Error::BadConfig {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        Ok(calico_io::write_atomic(&path, json.as_bytes())?)
    }

    /// Reads `<run>/encoders.json`, refusing a part listed twice or a checkpoint path that leaves the run
    /// folder (absolute, or with `..`).
    pub fn read(run: &Path) -> Result<Self> {
        let path = run.join(EXPORTS_FILE);
        let text = std::fs::read_to_string(&path).map_err(calico_io::io_err("read", &path))?;
        let bad = |reason: String| Error::BadConfig {
            path: path.clone(),
            reason,
        };
        let exports: Exports = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        for (i, part) in exports.parts.iter().enumerate() {
            if exports.parts[..i].iter().any(|p| p.prefix == part.prefix) {
                return Err(bad(format!("part `{}` is listed twice", part.prefix)));
            }
            let inside = part
                .checkpoint
                .components()
                .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
            if !inside {
                return Err(bad(format!(
                    "part `{}`: checkpoint {} is not a path inside the run folder",
                    part.prefix,
                    part.checkpoint.display()
                )));
            }
        }
        Ok(exports)
    }

    /// The part under `prefix`, if the run exports one.
    pub fn part(&self, prefix: &str) -> Option<&ExportedPart> {
        self.parts.iter().find(|p| p.prefix == prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn part(prefix: &str, checkpoint: &str) -> ExportedPart {
        ExportedPart {
            prefix: prefix.into(),
            phase: "prc".into(),
            checkpoint: checkpoint.into(),
            config: serde_json::json!({"channels": 64}),
        }
    }

    #[test]
    fn a_manifest_round_trips_and_refuses_paths_outside_the_run() {
        let dir = tempfile::tempdir().unwrap();
        let good = Exports {
            method: "prc".into(),
            parts: vec![part("encoders.lidar.", "prc/checkpoints/final.safetensors")],
        };
        good.write(dir.path()).unwrap();
        let back = Exports::read(dir.path()).unwrap();
        assert_eq!(back, good);
        assert_eq!(back.part("encoders.lidar.").unwrap().phase, "prc");
        assert!(back.part("encoders.camera.").is_none());
        for bad in ["../other/final.safetensors", "/etc/passwd"] {
            let e = Exports {
                parts: vec![part("encoders.lidar.", bad)],
                ..good.clone()
            };
            e.write(dir.path()).unwrap();
            let err = Exports::read(dir.path()).unwrap_err().to_string();
            assert!(err.contains("not a path inside the run folder"), "{err}");
        }
        let twice = Exports {
            parts: vec![part("encoders.lidar.", "a"), part("encoders.lidar.", "b")],
            ..good
        };
        twice.write(dir.path()).unwrap();
        assert!(
            Exports::read(dir.path())
                .unwrap_err()
                .to_string()
                .contains("twice")
        );
    }
}
