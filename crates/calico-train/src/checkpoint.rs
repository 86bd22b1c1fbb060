//! Checkpoints: weights, optimizer moments and RNG state in one safetensors file, written atomically.
//!
//! Layout: tensors `model.<var>` (the weights, named as in the `VarMap`, i.e. BEVFusion's checkpoint keys),
//! `optim.m.<var>` and `optim.v.<var>` (AdamW moments); the safetensors metadata holds `calico.step`,
//! `calico.epoch`, `calico.rng` (the ChaCha8 seed, stream and word position), `calico.extra` (JSON) and
//! `calico.crc32c` (over the other metadata and every tensor's bytes, checked on restore: a damaged file is a
//! named error), written in sorted key order, so the same state gives the same bytes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;

use crate::error::{Error, Result};
use crate::optim::{AdamW, named_vars};
use calico_io::{io_err, write_atomic};

/// The exact position of a `ChaCha8Rng`, so a resumed run draws the same numbers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RngState {
    /// The 32-byte seed.
    pub seed: [u8; 32],
    /// The stream id.
    pub stream: u64,
    /// The word position within the stream.
    pub word_pos: u128,
}

impl RngState {
    /// Captures the position of `rng`.
    pub fn of(rng: &ChaCha8Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos(),
        }
    }

    /// A generator at exactly this position.
    pub fn restore(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }

    fn encode(&self) -> String {
        let seed: String = self.seed.iter().map(|b| format!("{b:02x}")).collect();
        format!("{seed}:{}:{}", self.stream, self.word_pos)
    }

    fn decode(text: &str) -> Option<Self> {
        let mut parts = text.split(':');
        let seed_hex = parts.next()?;
        let stream = parts.next()?.parse().ok()?;
        let word_pos = parts.next()?.parse().ok()?;
        if seed_hex.len() != 64 || parts.next().is_some() {
            return None;
        }
        let mut seed = [0u8; 32];
        for (i, byte) in seed.iter_mut().enumerate() {
            *byte = u8::from_str_radix(seed_hex.get(2 * i..2 * i + 2)?, 16).ok()?;
        }
        Some(Self {
            seed,
            stream,
            word_pos,
        })
    }
}

/// Where a run stands when it is checkpointed.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointMeta {
    /// Optimizer steps done.
    pub step: u64,
    /// Epochs completed.
    pub epoch: u64,
    /// The training RNG's position.
    pub rng: RngState,
    /// Free-form JSON the caller wants back on resume (stage name, best metric, ...).
    pub extra: serde_json::Value,
}

/// Writes `model` (and `optimizer`'s state, when given) with `meta` to `path`, atomically.
pub fn save_checkpoint(
    path: &Path,
    model: &VarMap,
    optimizer: Option<&AdamW>,
    meta: &CheckpointMeta,
) -> Result<()> {
    let mut tensors: Vec<(String, Tensor)> = named_vars(model)
        .into_iter()
        .map(|(name, var)| (format!("model.{name}"), var.as_tensor().clone()))
        .collect();
    if let Some(opt) = optimizer {
        tensors.extend(opt.state_tensors());
    }
    let metadata = BTreeMap::from([
        ("calico.step", meta.step.to_string()),
        ("calico.epoch", meta.epoch.to_string()),
        ("calico.rng", meta.rng.encode()),
        ("calico.extra", meta.extra.to_string()),
    ]);
    let bad = |reason: String| Error::BadCheckpoint {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), None)
        .map_err(|e| bad(e.to_string()))?;
    let bytes = with_sorted_metadata(bytes, &metadata).map_err(bad)?;
    Ok(write_atomic(path, &bytes)?)
}

/// The metadata key of a checkpoint's CRC-32C (hex) over its other metadata (as sorted JSON) and its data
/// section (every tensor's bytes), so that a flipped bit or a partial copy of the weights, the step or the RNG
/// state is a named error on restore, not a silently different run.
const CRC_KEY: &str = "calico.crc32c";

/// The CRC-32C of `metadata` (without [`CRC_KEY`], as sorted JSON) followed by `data`, in hex.
fn checksum(metadata: &BTreeMap<String, String>, data: &[u8]) -> serde_json::Result<String> {
    let md = serde_json::to_string(metadata)?;
    Ok(format!(
        "{:08x}",
        crc32c::crc32c_append(crc32c::crc32c(md.as_bytes()), data)
    ))
}

/// Puts `metadata` and the checkpoint's CRC-32C ([`CRC_KEY`]) into the header of a safetensors buffer written
/// without them, keys in sorted order.
///
/// `safetensors::serialize` takes the metadata as a `HashMap` and writes it in that map's (per-process random)
/// order, so the same weights gave different bytes from run to run. The tensor entries keep the crate's order
/// (dtype, then name) and their offsets, which count from the end of the header.
fn with_sorted_metadata(
    bytes: Vec<u8>,
    metadata: &BTreeMap<&str, String>,
) -> std::result::Result<Vec<u8>, String> {
    const N_LEN: usize = 8;
    let n = bytes
        .get(..N_LEN)
        .and_then(|b| <[u8; N_LEN]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .ok_or("serialized buffer is shorter than its header length")?;
    let end = usize::try_from(n)
        .ok()
        .and_then(|n| n.checked_add(N_LEN))
        .filter(|&end| end <= bytes.len())
        .ok_or("serialized header length exceeds the buffer")?;
    let header = std::str::from_utf8(&bytes[N_LEN..end])
        .map_err(|e| format!("serialized header is not UTF-8: {e}"))?
        .trim_end_matches(' ');
    let rest = header
        .strip_prefix('{')
        .ok_or("serialized header is not a JSON object")?;
    let mut metadata: BTreeMap<String, String> = metadata
        .iter()
        .map(|(k, v)| ((*k).to_owned(), v.clone()))
        .collect();
    let crc = checksum(&metadata, &bytes[end..]).map_err(|e| e.to_string())?;
    metadata.insert(CRC_KEY.to_owned(), crc);
    let md = serde_json::to_string(&metadata).map_err(|e| e.to_string())?;
    let sep = if rest.trim_start().starts_with('}') {
        ""
    } else {
        ","
    };
    let mut out_header = format!("{{\"__metadata__\":{md}{sep}{rest}").into_bytes();
    out_header.resize(out_header.len().next_multiple_of(N_LEN), b' ');
    let mut out = Vec::with_capacity(N_LEN + out_header.len() + bytes.len() - end);
    out.extend((out_header.len() as u64).to_le_bytes());
    out.extend(out_header);
    out.extend(&bytes[end..]);
    Ok(out)
}

/// A checkpoint read back from disk.
#[derive(Debug)]
pub struct LoadedCheckpoint {
    /// The file it came from.
    pub path: PathBuf,
    /// Its metadata.
    pub meta: CheckpointMeta,
    tensors: HashMap<String, Tensor>,
}

impl LoadedCheckpoint {
    /// Reads and validates a checkpoint written by [`save_checkpoint`].
    pub fn read(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(io_err("read", path))?;
        Self::from_bytes(&bytes, path, device)
    }

    /// Validates and loads the bytes of a checkpoint file (`path` names it in errors), as [`LoadedCheckpoint::read`]
    /// does.
    ///
    /// Nothing is sized from the file before it is checked: the safetensors header length must fit in the bytes
    /// there (and under the crate's 100 MB header limit), every tensor's shape times its dtype size must equal
    /// its byte range, and the ranges must tile the data exactly (`safetensors::SafeTensors::read_metadata`);
    /// only then are tensors copied, each from bytes that are really there. Non-finite weights or moments are
    /// refused ([`Error::BadCheckpoint`] naming the tensor), so a checkpoint never restores a NaN.
    pub fn from_bytes(bytes: &[u8], path: &Path, device: &Device) -> Result<Self> {
        let bad = |reason: String| Error::BadCheckpoint {
            path: path.to_path_buf(),
            reason,
        };
        let (header_len, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let md = header.metadata().clone().unwrap_or_default();
        // Checkpoints written before the checksum existed have none; every one written since is checked.
        if let Some(stored) = md.get(CRC_KEY) {
            let data = bytes.get(header_len.saturating_add(8)..).unwrap_or_default();
            let others: BTreeMap<String, String> = md
                .iter()
                .filter(|(k, _)| k.as_str() != CRC_KEY)
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect();
            let computed = checksum(&others, data).map_err(|e| bad(e.to_string()))?;
            if &computed != stored {
                return Err(bad(format!(
                    "its metadata and weights do not match its CRC-32C ({computed}, stored {stored}): the file \
                     is damaged (a flipped bit or a partial copy)"
                )));
            }
        }
        let field = |key: &str| md.get(key).ok_or_else(|| bad(format!("metadata lacks `{key}`")));
        let meta = CheckpointMeta {
            step: field("calico.step")?
                .parse()
                .map_err(|_| bad("calico.step is not a number".into()))?,
            epoch: field("calico.epoch")?
                .parse()
                .map_err(|_| bad("calico.epoch is not a number".into()))?,
            rng: RngState::decode(field("calico.rng")?)
                .ok_or_else(|| bad("calico.rng is malformed".into()))?,
            extra: serde_json::from_str(field("calico.extra")?)
                .map_err(|e| bad(format!("calico.extra: {e}")))?,
        };
        let tensors = candle_core::safetensors::load_buffer(bytes, device).map_err(|e| bad(e.to_string()))?;
        for (name, t) in &tensors {
            let finite = t
                .to_dtype(candle_core::DType::F64)
                .and_then(|t| t.flatten_all()?.to_vec1::<f64>())
                .map_err(|e| bad(format!("`{name}`: {e}")))?
                .iter()
                .all(|v| v.is_finite());
            if !finite {
                return Err(bad(format!("`{name}` holds a NaN or infinite value")));
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            meta,
            tensors,
        })
    }

    /// The step to resume from, after checking that it lies within a run of `total_steps` and that the stored
    /// RNG position equals `expected(step)`, the data position of the resuming config at that step (a changed
    /// seed or batch size is refused instead of silently continuing another data order).
    pub fn resume_step(&self, total_steps: u64, expected: impl Fn(u64) -> RngState) -> Result<u64> {
        let bad = |reason: String| Error::BadCheckpoint {
            path: self.path.clone(),
            reason,
        };
        let step = self.meta.step;
        if step > total_steps {
            return Err(bad(format!(
                "checkpoint is at step {step} of a run of {total_steps} steps"
            )));
        }
        if self.meta.rng != expected(step) {
            return Err(bad(
                "checkpoint data position does not match this config (seed or batch size changed)".into(),
            ));
        }
        Ok(step)
    }

    /// Copies the weights into `model`: every variable must be present with the same shape.
    pub fn restore_model(&self, model: &VarMap) -> Result<()> {
        self.restore_model_prefixed(model, "")
    }

    /// Copies the weights whose names start with `prefix` into `model`, e.g. the LiDAR encoder of a
    /// pre-training run into the LiDAR branch of a detector (`prefix` is matched against the variable names of
    /// `model`). Variables of `model` outside `prefix` are left as they are.
    pub fn restore_model_prefixed(&self, model: &VarMap, prefix: &str) -> Result<()> {
        for (name, var) in named_vars(model)
            .into_iter()
            .filter(|(n, _)| n.starts_with(prefix))
        {
            let key = format!("model.{name}");
            let t = self.tensors.get(&key).ok_or_else(|| Error::BadCheckpoint {
                path: self.path.clone(),
                reason: format!("has no tensor `{key}`"),
            })?;
            if t.shape() != var.as_tensor().shape() {
                return Err(Error::BadCheckpoint {
                    path: self.path.clone(),
                    reason: format!(
                        "`{key}` has shape {:?}, the model {:?}",
                        t.shape(),
                        var.as_tensor().shape()
                    ),
                });
            }
            var.set(&t.to_dtype(var.as_tensor().dtype())?)?;
        }
        Ok(())
    }

    /// Restores `optimizer`'s moments and step count.
    pub fn restore_optimizer(&self, optimizer: &mut AdamW) -> Result<()> {
        optimizer
            .load_state(&self.tensors, self.meta.step)
            .map_err(|e| Error::BadCheckpoint {
                path: self.path.clone(),
                reason: e.to_string(),
            })
    }

    /// The tensor stored under `name` (e.g. `model.encoders.lidar...`), if any.
    pub fn tensor(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }
}
