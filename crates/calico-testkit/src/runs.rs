//! Comparing what two training runs left on disk: the weights of their checkpoints and their files.

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The `model.*` tensors of a safetensors checkpoint, flattened to f32, sorted by name.
pub fn checkpoint_weights(path: &Path) -> Result<Vec<(String, Vec<f32>)>> {
    let bad = |e: candle_core::Error| Error::Checkpoint {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let tensors = candle_core::safetensors::load(path, &candle_core::Device::Cpu).map_err(bad)?;
    let mut out = Vec::new();
    for (name, t) in tensors {
        if name.starts_with("model.") {
            let values = t
                .to_dtype(candle_core::DType::F32)
                .and_then(|t| t.flatten_all())
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(bad)?;
            out.push((name, values));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// `|a − b| / |a|` over every `model.*` value of two checkpoints (L2 norms), refusing checkpoints whose tensor
/// names or sizes differ.
pub fn relative_weight_difference(a: &Path, b: &Path) -> Result<f64> {
    relative_weight_difference_except(a, b, |_| false)
}

/// [`relative_weight_difference`] over the tensors whose name `skip` rejects (e.g. the parameters a
/// training-mode batch norm hides from the loss: their gradient is zero in exact arithmetic, so an optimizer
/// step moves them on the sign of rounding noise).
pub fn relative_weight_difference_except(a: &Path, b: &Path, skip: impl Fn(&str) -> bool) -> Result<f64> {
    let (wa, wb) = (checkpoint_weights(a)?, checkpoint_weights(b)?);
    let shape = |w: &[(String, Vec<f32>)]| w.iter().map(|(k, v)| (k.clone(), v.len())).collect::<Vec<_>>();
    if shape(&wa) != shape(&wb) {
        return Err(Error::Checkpoint {
            path: b.to_path_buf(),
            reason: format!("its tensors are not those of {}", a.display()),
        });
    }
    let (mut diff, mut norm) = (0f64, 0f64);
    for ((name, x), (_, y)) in wa.iter().zip(&wb) {
        if skip(name) {
            continue;
        }
        for (p, q) in x.iter().zip(y) {
            diff += (f64::from(*p) - f64::from(*q)).powi(2);
            norm += f64::from(*p).powi(2);
        }
    }
    Ok((diff / norm.max(1e-30)).sqrt())
}

/// Every file under `root`, relative to it, sorted.
pub fn files_under(root: &Path) -> Result<Vec<PathBuf>> {
    fn walk(dir: &Path, root: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
        let entries = std::fs::read_dir(dir).map_err(calico_io::io_err("read the folder", dir))?;
        for e in entries {
            let p = e.map_err(calico_io::io_err("read the folder", dir))?.path();
            if p.is_dir() {
                walk(&p, root, out)?;
            } else if let Ok(rel) = p.strip_prefix(root) {
                out.push(rel.to_path_buf());
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(root, root, &mut out)?;
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn weights_compare_by_name_and_files_list_relative_paths() {
        let dir = tempfile::tempdir().unwrap();
        let save = |name: &str, v: &[f32]| {
            let p = dir.path().join(name);
            let t = Tensor::new(v, &Device::Cpu).unwrap();
            let other = Tensor::new(&[9f32], &Device::Cpu).unwrap();
            candle_core::safetensors::save(
                &[("model.w".to_string(), t), ("optim.m".to_string(), other)]
                    .into_iter()
                    .collect(),
                &p,
            )
            .unwrap();
            p
        };
        let (a, b) = (
            save("a.safetensors", &[3.0, 4.0]),
            save("b.safetensors", &[3.0, 4.5]),
        );
        assert_eq!(
            checkpoint_weights(&a).unwrap(),
            vec![("model.w".to_string(), vec![3.0, 4.0])]
        );
        assert!((relative_weight_difference(&a, &b).unwrap() - 0.1).abs() < 1e-12);
        let c = save("c.safetensors", &[1.0]);
        assert!(relative_weight_difference(&a, &c).is_err());
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("sub/x"), b"").unwrap();
        let files = files_under(dir.path()).unwrap();
        assert_eq!(
            files,
            ["a.safetensors", "b.safetensors", "c.safetensors", "sub/x"].map(PathBuf::from)
        );
    }
}
