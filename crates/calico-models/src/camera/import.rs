//! Image-backbone weights from ImageNet checkpoints: `camera.backbone_init = { path = "..", unmatched = .. }`.
//!
//! [`import_backbone`] reads a safetensors state dict (`scripts/pth_to_safetensors.py` converts a `.pth`),
//! tells its layout from its key set ([`WeightSource`]), renames every key to calico's variable names under
//! the backbone prefix, reorders what the layouts store differently, checks every shape and sets the
//! variables (BatchNorm `running_mean` / `running_var` included). Nothing is set unless every check passes.
//!
//! # Key maps (source key -> calico name under `encoders.camera.backbone.`)
//!
//! - [`WeightSource::TorchvisionResNet`] (`resnet18`, `resnet50`): the same names (calico's ResNet uses
//!   torchvision's); `fc.*` is the classifier (ignored).
//! - [`WeightSource::TorchvisionSwin`] (`swin_t`): `features.0.0` -> `patch_embed.projection`, `features.0.2`
//!   -> `patch_embed.norm`; `features.{2i+1}.{j}.` -> `stages.{i}.blocks.{j}.` with `attn.qkv` / `attn.proj` /
//!   `attn.relative_position_bias_table` -> `attn.w_msa.*`, `mlp.0` -> `ffn.layers.0.0`, `mlp.3` ->
//!   `ffn.layers.1`, `norm1` / `norm2` kept; `features.{2i+2}.{norm,reduction}` -> `stages.{i}.downsample.*`;
//!   `norm` (after the last stage) -> `norm{last}`; `head.*` ignored.
//! - [`WeightSource::TimmSwin`] (`swin_tiny_patch4_window7_224`, timm >= 0.9): `patch_embed.proj` ->
//!   `patch_embed.projection`; `layers.{i}.blocks.{j}.` -> `stages.{i}.blocks.{j}.` (attention as above,
//!   `mlp.fc1` -> `ffn.layers.0.0`, `mlp.fc2` -> `ffn.layers.1`); `layers.{i}.downsample.*` ->
//!   `stages.{i-1}.downsample.*` (timm >= 0.9 merges at the start of a stage; timm < 0.9, which has a
//!   `layers.0.downsample`, at the end: `stages.{i}.downsample.*`); `norm` -> `norm{last}`; `head.*` ignored.
//! - [`WeightSource::Calico`]: calico's (mmdet's) own names, optionally under `model.encoders.camera.backbone.`,
//!   `encoders.camera.backbone.` or `backbone.` (a calico, BEVFusion or mmdet checkpoint; the keys outside
//!   the prefix are ignored).
//!
//! Layout differences: torchvision and timm patch merging concatenate the 2x2 neighbourhood as
//! `[x(0,0), x(1,0), x(0,1), x(1,1)]` (`(dy, dx)`; input channel `(2 dx + dy) c_in + c`), mmdet (calico)
//! in `nn.Unfold` order (`4 c + 2 dy + dx`): the merge's LayerNorm vectors and the columns of its reduction
//! are permuted (mmdet's `swin_converter` does the same). The qkv rows (`3, heads, head_dim`), the
//! relative-position bias tables (`(2ws-1)^2, heads`, same index) and every other tensor need no change.
//!
//! Unmatched keys: `num_batches_tracked` is skipped silently; classifier heads, the sources' index and mask
//! buffers and the parts of stages this config does not build (a ResNet returning up to `layer3` has no
//! `layer4`) are listed in [`ImportReport::ignored`]. mmdet's Swin normalises each returned stage
//! (`norm{i}`) where the ImageNet models have one final `norm` only: the other `norm{i}` stay at their
//! identity init, listed in [`ImportReport::kept_at_init`] (mmdet loads these checkpoints the same way).
//! Any other source key without a calico variable is *unexpected*, any other calico variable without a
//! source key *missing*: both refuse ([`crate::Error::BackboneUnmatched`]) unless `unmatched = "ignore"`.
//! A shape mismatch always refuses.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::ImageBackbone;
use crate::{Error, Result};

/// What to do with unexpected source keys and missing calico variables.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Unmatched {
    /// Refuse to load ([`crate::Error::BackboneUnmatched`] names them).
    #[default]
    Refuse,
    /// Load what matches; list the rest in the report.
    Ignore,
}

/// The `camera.backbone_init` config key: the state dict the backbone starts from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneInit {
    /// A safetensors file (`scripts/pth_to_safetensors.py` converts a `.pth`).
    pub path: PathBuf,
    /// Unexpected and missing keys: refuse (default) or ignore.
    #[serde(default)]
    pub unmatched: Unmatched,
}

/// The layout of a state dict, told from its keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightSource {
    /// torchvision `resnet18` / `resnet50` (`conv1`, `layer1.0.conv1`, `fc`).
    #[serde(rename = "torchvision_resnet")]
    TorchvisionResNet,
    /// torchvision `swin_t` (`features.*`, `head`).
    TorchvisionSwin,
    /// timm `swin_tiny_patch4_window7_224` (`patch_embed.proj`, `layers.*`, `head.fc`).
    TimmSwin,
    /// calico's own names (mmdet's for Swin), as a calico or BEVFusion checkpoint holds them.
    Calico,
}

/// What [`import_backbone`] loaded (serialisable into a run's records).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportReport {
    /// The safetensors file.
    pub path: PathBuf,
    /// Its layout.
    pub source: WeightSource,
    /// Variables set.
    pub loaded: usize,
    /// Scalars set.
    pub elements: usize,
    /// Source keys with no counterpart by design (classifier, buffers, stages not built), sorted.
    pub ignored: Vec<String>,
    /// Calico variables the source layout has no counterpart for by design (Swin's per-stage output norms).
    pub kept_at_init: Vec<String>,
    /// Unexpected source keys let through by `unmatched = "ignore"`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub unexpected: Vec<String>,
    /// Missing calico variables (left at their init) let through by `unmatched = "ignore"`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing: Vec<String>,
}

/// One shape mismatch between a source tensor and the calico variable it maps to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShapeMismatch {
    /// The source key.
    pub key: String,
    /// The calico name (under the backbone prefix).
    pub name: String,
    /// The shape in the file.
    pub file: Vec<usize>,
    /// The variable's shape.
    pub model: Vec<usize>,
}

/// `names` as `a, b, c (+N more)`.
pub(crate) fn name_list(names: &[String]) -> String {
    const SHOWN: usize = 8;
    let mut s = names.iter().take(SHOWN).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" (+{} more)", names.len() - SHOWN));
    }
    s
}

/// `mismatches` as `key [file] vs name [model], ..`.
pub(crate) fn mismatch_list(mismatches: &[ShapeMismatch]) -> String {
    let items: Vec<String> = mismatches
        .iter()
        .map(|m| format!("{} {:?} vs {} {:?}", m.key, m.file, m.name, m.model))
        .collect();
    name_list(&items)
}

/// How a source tensor becomes a calico one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reorder {
    /// As it is.
    None,
    /// A patch merge's LayerNorm vector (`4c`): torchvision/timm order -> unfold order.
    MergeVector,
    /// A patch merge's reduction weight (`2c, 4c`): its columns, as [`Reorder::MergeVector`].
    MergeColumns,
}

/// What one source key is.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Mapped {
    /// Not reported at all (`num_batches_tracked`).
    Skip,
    /// No counterpart by design (classifier, buffers).
    Ignore,
    /// The calico name under the backbone prefix.
    To(String, Reorder),
    /// Not part of the source's layout.
    Unknown,
}

const PREFIXES: [&str; 3] = [
    "model.encoders.camera.backbone.",
    "encoders.camera.backbone.",
    "backbone.",
];

/// Tells the layout of `keys`; for [`WeightSource::Calico`], also the prefix its backbone keys carry.
pub fn detect_source<'a>(
    keys: impl IntoIterator<Item = &'a str> + Clone,
) -> Option<(WeightSource, &'static str)> {
    let has = |k: &str| keys.clone().into_iter().any(|x| x == k);
    for p in PREFIXES {
        if has(&format!("{p}conv1.weight")) || has(&format!("{p}patch_embed.projection.weight")) {
            return Some((WeightSource::Calico, p));
        }
    }
    if has("patch_embed.projection.weight") {
        Some((WeightSource::Calico, ""))
    } else if has("features.0.0.weight") && has("features.1.0.attn.qkv.weight") {
        Some((WeightSource::TorchvisionSwin, ""))
    } else if has("patch_embed.proj.weight") && has("layers.0.blocks.0.attn.qkv.weight") {
        Some((WeightSource::TimmSwin, ""))
    } else if has("conv1.weight") && has("layer1.0.conv1.weight") {
        Some((WeightSource::TorchvisionResNet, ""))
    } else {
        None
    }
}

/// The calico name of a Swin block's parameter, given the torchvision (`mlp.0`/`mlp.3`) or timm
/// (`mlp.fc1`/`mlp.fc2`) MLP names.
fn swin_block(stage: usize, block: &str, rest: &str, fc1: &str, fc2: &str) -> Mapped {
    let pre = format!("stages.{stage}.blocks.{block}.");
    let to = |s: String| Mapped::To(format!("{pre}{s}"), Reorder::None);
    if let Some(p) = rest.strip_prefix(fc1) {
        return to(format!("ffn.layers.0.0{p}"));
    }
    if let Some(p) = rest.strip_prefix(fc2) {
        return to(format!("ffn.layers.1{p}"));
    }
    match rest {
        "attn.relative_position_index" | "attn_mask" | "attn.attn_mask" => Mapped::Ignore,
        "attn.relative_position_bias_table" => to("attn.w_msa.relative_position_bias_table".into()),
        _ => {
            for part in ["attn.qkv.", "attn.proj."] {
                if let Some(p) = rest.strip_prefix(part) {
                    return to(format!("attn.w_msa.{}{p}", &part["attn.".len()..]));
                }
            }
            if rest.starts_with("norm1.") || rest.starts_with("norm2.") {
                return to(rest.to_string());
            }
            Mapped::Unknown
        }
    }
}

/// A patch merge's parameter `rest` (`norm.*`, `reduction.weight`) of stage `stage`.
fn swin_merge(stage: usize, rest: &str) -> Mapped {
    let reorder = match rest {
        "norm.weight" | "norm.bias" => Reorder::MergeVector,
        "reduction.weight" => Reorder::MergeColumns,
        _ => return Mapped::Unknown,
    };
    Mapped::To(format!("stages.{stage}.downsample.{rest}"), reorder)
}

/// `norm.*` (the final norm) -> `norm{last}.*`; the classifier head ignored.
fn swin_tail(key: &str, last_stage: usize) -> Mapped {
    if let Some(p) = key.strip_prefix("norm.") {
        return Mapped::To(format!("norm{last_stage}.{p}"), Reorder::None);
    }
    if key.starts_with("head.") {
        return Mapped::Ignore;
    }
    Mapped::Unknown
}

/// `"3.rest"` -> `(3, "rest")`.
fn indexed(s: &str) -> Option<(usize, &str)> {
    let (idx, rest) = s.split_once('.')?;
    Some((idx.parse().ok()?, rest))
}

fn torchvision_swin(key: &str, last_stage: usize) -> Mapped {
    let Some(rest) = key.strip_prefix("features.") else {
        return swin_tail(key, last_stage);
    };
    let Some((k, rest)) = indexed(rest) else {
        return Mapped::Unknown;
    };
    match k {
        0 => match rest.split_once('.') {
            Some(("0", p)) => Mapped::To(format!("patch_embed.projection.{p}"), Reorder::None),
            Some(("2", p)) => Mapped::To(format!("patch_embed.norm.{p}"), Reorder::None),
            _ => Mapped::Unknown,
        },
        k if k % 2 == 1 => match rest.split_once('.') {
            Some((block, rest)) => swin_block(k / 2, block, rest, "mlp.0", "mlp.3"),
            None => Mapped::Unknown,
        },
        k => swin_merge(k / 2 - 1, rest),
    }
}

fn timm_swin(key: &str, last_stage: usize, merge_at_start: bool) -> Mapped {
    if let Some(p) = key.strip_prefix("patch_embed.proj.") {
        return Mapped::To(format!("patch_embed.projection.{p}"), Reorder::None);
    }
    if let Some(p) = key.strip_prefix("patch_embed.norm.") {
        return Mapped::To(format!("patch_embed.norm.{p}"), Reorder::None);
    }
    let Some(rest) = key.strip_prefix("layers.") else {
        return swin_tail(key, last_stage);
    };
    let Some((i, rest)) = indexed(rest) else {
        return Mapped::Unknown;
    };
    if let Some(rest) = rest.strip_prefix("blocks.") {
        return match rest.split_once('.') {
            Some((block, rest)) => swin_block(i, block, rest, "mlp.fc1", "mlp.fc2"),
            None => Mapped::Unknown,
        };
    }
    match rest.strip_prefix("downsample.") {
        Some(rest) if merge_at_start && i > 0 => swin_merge(i - 1, rest),
        Some(rest) if !merge_at_start => swin_merge(i, rest),
        _ => Mapped::Unknown,
    }
}

/// What `key` of a `source` state dict is (`key` without the Calico prefix).
fn map_key(source: WeightSource, key: &str, last_stage: usize, merge_at_start: bool) -> Mapped {
    if key.ends_with("num_batches_tracked") {
        return Mapped::Skip;
    }
    match source {
        WeightSource::TorchvisionResNet if key.starts_with("fc.") => Mapped::Ignore,
        WeightSource::TorchvisionResNet | WeightSource::Calico => Mapped::To(key.to_string(), Reorder::None),
        WeightSource::TorchvisionSwin => torchvision_swin(key, last_stage),
        WeightSource::TimmSwin => timm_swin(key, last_stage, merge_at_start),
    }
}

/// The integer after `prefix` at the start of `name` (`layer3.` -> 3).
fn index_after(name: &str, prefix: &str) -> Option<usize> {
    let rest = name.strip_prefix(prefix)?;
    rest.split(['.']).next()?.parse().ok()
}

/// Whether `name` (a calico name) belongs to a part of the source model this config does not build.
fn not_built(backbone: &ImageBackbone, name: &str) -> bool {
    match backbone {
        ImageBackbone::ResNet(c) => {
            let last = c.out_indices.iter().copied().max().unwrap_or(3);
            index_after(name, "layer").is_some_and(|k| k > last + 1)
        }
        ImageBackbone::Swin(c) => {
            let last = c.out_indices.iter().copied().max().unwrap_or(0);
            let stage = index_after(name, "stages.");
            stage.is_some_and(|i| i > last)
                || (stage == Some(last) && name.starts_with(&format!("stages.{last}.downsample.")))
                || index_after(name, "norm").is_some_and(|i| !c.out_indices.contains(&i))
        }
    }
}

/// Whether the calico variable `name` has no counterpart in a `source` state dict by design.
fn absent_by_design(backbone: &ImageBackbone, source: WeightSource, name: &str) -> bool {
    let ImageBackbone::Swin(c) = backbone else {
        return false;
    };
    let imagenet = matches!(source, WeightSource::TorchvisionSwin | WeightSource::TimmSwin);
    imagenet && index_after(name, "norm").is_some_and(|i| i + 1 != c.depths.len())
}

/// For `4c` merged channels: `perm[t] = s`, the torchvision/timm channel `s = (2 dx + dy) c_in + c` of the
/// unfold-order channel `t = 4 c + 2 dy + dx`.
fn merge_permutation(channels: usize) -> Vec<u32> {
    let c_in = channels / 4;
    (0..channels)
        .map(|t| {
            let (c, dy, dx) = (t / 4, (t / 2) % 2, t % 2);
            ((2 * dx + dy) * c_in + c) as u32
        })
        .collect()
}

fn reorder(t: &Tensor, how: Reorder) -> Result<Tensor> {
    let dim = match how {
        Reorder::None => return Ok(t.clone()),
        Reorder::MergeVector => 0,
        Reorder::MergeColumns => 1,
    };
    let n = t.dim(dim)?;
    let perm = Tensor::from_vec(merge_permutation(n), n, t.device())?;
    Ok(t.index_select(&perm, dim)?.contiguous()?)
}

/// Reads `init.path` and sets the backbone variables of `varmap` under `prefix` (`encoders.camera.backbone`);
/// see the module docs for the key maps and the checks.
pub fn import_backbone(
    varmap: &VarMap,
    prefix: &str,
    backbone: &ImageBackbone,
    init: &BackboneInit,
) -> Result<ImportReport> {
    let path = &init.path;
    if !path.is_file() {
        return Err(Error::Io {
            path: path.clone(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such backbone weights file"),
        });
    }
    let tensors = candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| Error::BackboneFile {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    import_tensors(varmap, prefix, backbone, path, tensors, init.unmatched)
}

/// [`import_backbone`] from tensors already read (`path` names them in errors and in the report).
pub fn import_tensors(
    varmap: &VarMap,
    prefix: &str,
    backbone: &ImageBackbone,
    path: &Path,
    tensors: HashMap<String, Tensor>,
    unmatched: Unmatched,
) -> Result<ImportReport> {
    let (source, key_prefix) = detect_source(tensors.keys().map(String::as_str)).ok_or_else(|| {
        let mut keys: Vec<String> = tensors.keys().cloned().collect();
        keys.sort();
        Error::BackboneSource {
            path: path.to_path_buf(),
            reason: format!("no known layout has the keys {}", name_list(&keys)),
        }
    })?;
    let swin_keys = tensors
        .keys()
        .any(|k| k.starts_with(&format!("{key_prefix}patch_embed.")));
    let swin_layout = match source {
        WeightSource::TorchvisionResNet => false,
        WeightSource::TorchvisionSwin | WeightSource::TimmSwin => true,
        WeightSource::Calico => swin_keys,
    };
    let fits = swin_layout == matches!(backbone, ImageBackbone::Swin(_));
    if !fits {
        return Err(Error::BackboneSource {
            path: path.to_path_buf(),
            reason: format!(
                "a {source:?} state dict does not fit the {} backbone",
                match backbone {
                    ImageBackbone::ResNet(_) => "ResNet",
                    ImageBackbone::Swin(_) => "Swin",
                }
            ),
        });
    }
    let last_stage = match backbone {
        ImageBackbone::Swin(c) => c.depths.len().saturating_sub(1),
        ImageBackbone::ResNet(_) => 3,
    };
    let merge_at_start = !tensors.keys().any(|k| k.starts_with("layers.0.downsample."));
    let var_prefix = format!("{}.", prefix.trim_end_matches('.'));
    let vars: BTreeMap<String, Var> = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| Error::Poisoned { what: "var map" })?;
        data.iter()
            .filter_map(|(n, v)| n.strip_prefix(&var_prefix).map(|s| (s.to_string(), v.clone())))
            .collect()
    };
    let mut keys: Vec<&String> = tensors.keys().collect();
    keys.sort();
    let (mut ignored, mut unexpected, mut shapes) = (Vec::new(), Vec::new(), Vec::new());
    let mut assign: BTreeMap<String, (Tensor, &Var)> = BTreeMap::new();
    for key in keys {
        let Some(local) = key.strip_prefix(key_prefix) else {
            ignored.push(key.clone());
            continue;
        };
        let (name, how) = match map_key(source, local, last_stage, merge_at_start) {
            Mapped::Skip => continue,
            Mapped::Ignore => {
                ignored.push(key.clone());
                continue;
            }
            Mapped::Unknown => {
                unexpected.push(key.clone());
                continue;
            }
            Mapped::To(name, how) => (name, how),
        };
        let Some(var) = vars.get(&name) else {
            if not_built(backbone, &name) {
                ignored.push(key.clone());
            } else {
                unexpected.push(key.clone());
            }
            continue;
        };
        let t = &tensors[key];
        if t.dims() != var.as_tensor().dims() {
            shapes.push(ShapeMismatch {
                key: key.clone(),
                name,
                file: t.dims().to_vec(),
                model: var.as_tensor().dims().to_vec(),
            });
            continue;
        }
        assign.insert(name, (reorder(t, how)?, var));
    }
    if !shapes.is_empty() {
        return Err(Error::BackboneShapes {
            path: path.to_path_buf(),
            mismatches: shapes,
        });
    }
    let (mut kept_at_init, mut missing) = (Vec::new(), Vec::new());
    for name in vars.keys().filter(|n| !assign.contains_key(*n)) {
        match absent_by_design(backbone, source, name) {
            true => kept_at_init.push(name.clone()),
            false => missing.push(name.clone()),
        }
    }
    if unmatched == Unmatched::Refuse && !(unexpected.is_empty() && missing.is_empty()) {
        return Err(Error::BackboneUnmatched {
            path: path.to_path_buf(),
            layout: source,
            unexpected,
            missing,
        });
    }
    let mut elements = 0;
    for (t, var) in assign.values() {
        let v = var.as_tensor();
        var.set(&t.to_dtype(v.dtype())?.to_device(v.device())?)?;
        elements += t.elem_count();
    }
    Ok(ImportReport {
        path: path.to_path_buf(),
        source,
        loaded: assign.len(),
        elements,
        ignored,
        kept_at_init,
        unexpected,
        missing,
    })
}

#[cfg(test)]
#[path = "import_tests.rs"]
mod tests;
