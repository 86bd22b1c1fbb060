//! The fuzz entry point of calico-train's checkpoint restore path, shared by the `checkpoint` cargo-fuzz target
//! and the replay test (`crates/calico-train/tests/fuzz_regressions.rs`): arbitrary bytes as a safetensors
//! checkpoint, read by `LoadedCheckpoint::from_bytes`, then its metadata checked for a resume and its tensors
//! restored into a small model and its AdamW state. Errors are expected and must name the file; a panic is a
//! bug.

use std::path::Path;

use calico_train::{AdamW, AdamWConfig, CheckpointMeta, LoadedCheckpoint, RngState, save_checkpoint};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

/// The name errors must carry.
const ORIGIN: &str = "fuzz-checkpoint.safetensors";

/// The model the fuzzed checkpoints restore into: two linear layers (`fc1` 4 → 8, `fc2` 8 → 1).
pub fn model() -> VarMap {
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    candle_nn::linear(4, 8, vb.pp("fc1")).expect("fc1");
    candle_nn::linear(8, 1, vb.pp("fc2")).expect("fc2");
    for (i, (_, var)) in calico_train::named_vars(&varmap).into_iter().enumerate() {
        let n = var.as_tensor().elem_count();
        let values: Vec<f32> = (0..n).map(|k| ((i * 31 + k) % 17) as f32 * 0.01 - 0.08).collect();
        var.set(&Tensor::from_vec(values, var.as_tensor().shape(), &Device::Cpu).expect("values"))
            .expect("set");
    }
    varmap
}

/// A genuine checkpoint of [`model`] with its optimizer, as `save_checkpoint` writes it (a seed).
pub fn genuine_checkpoint(dir: &Path) -> Vec<u8> {
    let varmap = model();
    let opt = AdamW::new(&varmap, AdamWConfig::calico_pretrain()).expect("optimizer");
    let meta = CheckpointMeta {
        step: 3,
        epoch: 1,
        rng: RngState {
            seed: [7; 32],
            stream: 2,
            word_pos: 96,
        },
        extra: serde_json::json!({"stage": "prc"}),
    };
    let path = dir.join("seed.safetensors");
    save_checkpoint(&path, &varmap, Some(&opt), &meta).expect("save");
    std::fs::read(&path).expect("read back")
}

/// A checkpoint file through the restore path.
pub fn checkpoint(data: &[u8]) {
    let ckpt = match LoadedCheckpoint::from_bytes(data, Path::new(ORIGIN), &Device::Cpu) {
        Ok(c) => c,
        Err(e) => {
            assert!(
                e.to_string().contains(ORIGIN),
                "error does not name the file: {e}"
            );
            return;
        }
    };
    let stored = ckpt.meta.rng.clone();
    let _ = ckpt.resume_step(1 << 20, |_| stored.clone());
    let varmap = model();
    if ckpt.restore_model(&varmap).is_ok() {
        for (name, var) in calico_train::named_vars(&varmap) {
            let v = var
                .as_tensor()
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .expect("weights");
            assert!(
                v.iter().all(|x| x.is_finite()),
                "restored a non-finite weight into {name}"
            );
        }
    }
    if let Ok(mut opt) = AdamW::new(&varmap, AdamWConfig::calico_pretrain()) {
        let _ = ckpt.restore_optimizer(&mut opt);
    }
}
