//! Unit tests of `camera::import`: calico backbones saved under the torchvision / timm / calico key names
//! (the classifier and buffers included) load back equal; unexpected, missing and mis-shaped keys refuse.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use super::*;
use crate::camera::{ResNet, ResNetConfig, Swin, SwinConfig};
use crate::model::seeded_var_builder;

#[test]
fn merge_permutation_matches_mmdet_swin_converter() {
    // mmdet's correct_unfold_reduction_order: x.reshape(out, 4, c)[:, [0, 2, 1, 3], :].transpose(1, 2).
    let c = 3;
    let want: Vec<u32> = (0..c)
        .flat_map(|ch| [0usize, 2, 1, 3].map(|q| (q * c + ch) as u32))
        .collect();
    assert_eq!(merge_permutation(4 * c), want);
}

/// A backbone built with `seed` under `backbone.`, its variables by name (without the prefix).
fn build(backbone: &ImageBackbone, seed: u64) -> (VarMap, HashMap<String, Tensor>) {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu).pp("backbone");
    match backbone {
        ImageBackbone::ResNet(c) => drop(ResNet::new(c, vb).unwrap()),
        ImageBackbone::Swin(c) => drop(Swin::new(c, vb).unwrap()),
    }
    let vars = vm
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(n, v)| (n["backbone.".len()..].to_string(), v.as_tensor().copy().unwrap()))
        .collect();
    (vm, vars)
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_loaded(vm: &VarMap, want: &HashMap<String, Tensor>, skip: &[String]) {
    for (name, var) in vm.data().lock().unwrap().iter() {
        let local = &name["backbone.".len()..];
        if skip.iter().any(|s| s == local) {
            continue;
        }
        assert_eq!(values(var.as_tensor()), values(&want[local]), "{local}");
    }
}

/// The inverse of the patch-merge reorder: unfold order -> torchvision/timm order.
fn to_source_order(t: &Tensor, dim: usize) -> Tensor {
    let n = t.dim(dim).unwrap();
    let mut inv = vec![0u32; n];
    for (t_idx, &s) in merge_permutation(n).iter().enumerate() {
        inv[s as usize] = t_idx as u32;
    }
    t.index_select(&Tensor::new(inv, &Device::Cpu).unwrap(), dim)
        .unwrap()
}

/// Calico's Swin names -> torchvision's (`timm = false`) or timm's; `None` for the out norms ImageNet
/// models lack.
fn swin_source_name(name: &str, last: usize, timm: bool) -> Option<String> {
    if let Some(p) = name.strip_prefix("patch_embed.projection.") {
        return Some(if timm {
            format!("patch_embed.proj.{p}")
        } else {
            format!("features.0.0.{p}")
        });
    }
    if let Some(p) = name.strip_prefix("patch_embed.norm.") {
        return Some(if timm {
            format!("patch_embed.norm.{p}")
        } else {
            format!("features.0.2.{p}")
        });
    }
    if let Some(p) = name.strip_prefix(&format!("norm{last}.")) {
        return Some(format!("norm.{p}"));
    }
    let rest = name.strip_prefix("stages.")?;
    let (i, rest) = rest.split_once('.')?;
    let i: usize = i.parse().ok()?;
    if let Some(p) = rest.strip_prefix("downsample.") {
        return Some(if timm {
            format!("layers.{}.downsample.{p}", i + 1)
        } else {
            format!("features.{}.{p}", 2 * i + 2)
        });
    }
    let (j, p) = rest.strip_prefix("blocks.")?.split_once('.')?;
    let p = p
        .replace("attn.w_msa.", "attn.")
        .replace("ffn.layers.0.0.", if timm { "mlp.fc1." } else { "mlp.0." })
        .replace("ffn.layers.1.", if timm { "mlp.fc2." } else { "mlp.3." });
    Some(if timm {
        format!("layers.{i}.blocks.{j}.{p}")
    } else {
        format!("features.{}.{j}.{p}", 2 * i + 1)
    })
}

fn swin_state_dict(vars: &HashMap<String, Tensor>, last: usize, timm: bool) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let mut out = HashMap::new();
    for (name, t) in vars {
        let Some(key) = swin_source_name(name, last, timm) else {
            continue;
        };
        let t = if name.ends_with("downsample.reduction.weight") {
            to_source_order(t, 1)
        } else if name.contains("downsample.norm.") {
            to_source_order(t, 0)
        } else {
            t.clone()
        };
        out.insert(key, t);
    }
    let head = if timm { "head.fc" } else { "head" };
    out.insert(
        format!("{head}.weight"),
        Tensor::zeros((10, 64), DType::F32, &dev).unwrap(),
    );
    out.insert(
        format!("{head}.bias"),
        Tensor::zeros(10, DType::F32, &dev).unwrap(),
    );
    if !timm {
        out.insert(
            "features.1.0.attn.relative_position_index".into(),
            Tensor::zeros(256, DType::I64, &dev).unwrap(),
        );
    }
    out
}

#[test]
fn torchvision_resnet_loads_with_running_stats_and_ignores_the_classifier() {
    let cfg = ImageBackbone::ResNet(ResNetConfig::tiny());
    let (_, src) = build(&cfg, 1);
    let mut dict = src.clone();
    dict.insert(
        "fc.weight".into(),
        Tensor::zeros((10, 128), DType::F32, &Device::Cpu).unwrap(),
    );
    dict.insert(
        "fc.bias".into(),
        Tensor::zeros(10, DType::F32, &Device::Cpu).unwrap(),
    );
    dict.insert(
        "bn1.num_batches_tracked".into(),
        Tensor::new(7i64, &Device::Cpu).unwrap(),
    );
    // Saved and read back through a file, as `import_backbone` does.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet.safetensors");
    candle_core::safetensors::save(&dict, &path).unwrap();
    let (vm, before) = build(&cfg, 2);
    assert_ne!(values(&before["conv1.weight"]), values(&src["conv1.weight"]));
    let init = BackboneInit {
        path: path.clone(),
        unmatched: Unmatched::Refuse,
    };
    let report = import_backbone(&vm, "backbone", &cfg, &init).unwrap();
    assert_eq!(report.source, WeightSource::TorchvisionResNet);
    assert_eq!(report.loaded, src.len());
    assert_eq!(report.ignored, ["fc.bias", "fc.weight"]);
    assert!(report.kept_at_init.is_empty() && report.missing.is_empty() && report.unexpected.is_empty());
    assert!(src.keys().any(|k| k.ends_with("running_mean")));
    assert_loaded(&vm, &src, &[]);
    // The report serialises (a run records it).
    let json = serde_json::to_string(&report).unwrap();
    assert!(json.contains("\"torchvision_resnet\""), "{json}");
    assert_eq!(serde_json::from_str::<ImportReport>(&json).unwrap(), report);
}

#[test]
fn torchvision_and_timm_swin_load_with_the_merges_reordered() {
    let c = SwinConfig::tiny();
    let last = c.depths.len() - 1;
    let cfg = ImageBackbone::Swin(c);
    let (_, src) = build(&cfg, 3);
    for (timm, source) in [
        (false, WeightSource::TorchvisionSwin),
        (true, WeightSource::TimmSwin),
    ] {
        let dict = swin_state_dict(&src, last, timm);
        let (vm, _) = build(&cfg, 4);
        let report =
            import_tensors(&vm, "backbone", &cfg, Path::new("swin"), dict, Unmatched::Refuse).unwrap();
        assert_eq!(report.source, source);
        let norms = ["norm1.bias", "norm1.weight", "norm2.bias", "norm2.weight"].map(String::from);
        assert_eq!(report.kept_at_init, norms, "{source:?}");
        assert_eq!(report.loaded + norms.len(), src.len());
        assert!(report.ignored.iter().any(|k| k.starts_with("head")));
        assert_loaded(&vm, &src, &norms);
    }
}

#[test]
fn calico_and_bevfusion_checkpoints_load_under_their_prefix() {
    let cfg = ImageBackbone::Swin(SwinConfig::tiny());
    let (_, src) = build(&cfg, 5);
    let mut dict: HashMap<String, Tensor> = src
        .iter()
        .map(|(k, t)| (format!("encoders.camera.backbone.{k}"), t.clone()))
        .collect();
    dict.insert(
        "encoders.camera.neck.w".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    );
    let (vm, _) = build(&cfg, 6);
    let report = import_tensors(&vm, "backbone", &cfg, Path::new("ckpt"), dict, Unmatched::Refuse).unwrap();
    assert_eq!((report.source, report.loaded), (WeightSource::Calico, src.len()));
    assert_eq!(report.ignored, ["encoders.camera.neck.w"]);
    assert_loaded(&vm, &src, &[]);
}

#[test]
fn unexpected_missing_and_misshapen_keys_refuse_and_set_nothing() {
    let cfg = ImageBackbone::ResNet(ResNetConfig::tiny());
    let (_, src) = build(&cfg, 7);
    let (vm, before) = build(&cfg, 8);
    let path = Path::new("/weights/r.safetensors");
    let load = |dict: HashMap<String, Tensor>, unmatched| {
        import_tensors(&vm, "backbone", &cfg, path, dict, unmatched)
    };
    let mut dict = src.clone();
    dict.insert(
        "layer1.0.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    dict.remove("layer1.0.bn1.running_var");
    match load(dict.clone(), Unmatched::Refuse) {
        Err(Error::BackboneUnmatched {
            path: p,
            layout,
            unexpected,
            missing,
        }) => {
            assert_eq!(p, path);
            assert_eq!(layout, WeightSource::TorchvisionResNet);
            assert_eq!(unexpected, ["layer1.0.extra.weight"]);
            assert_eq!(missing, ["layer1.0.bn1.running_var"]);
        }
        other => panic!("{other:?}"),
    }
    assert_loaded(&vm, &before, &[]);
    let mut wrong = src.clone();
    wrong.insert(
        "conv1.weight".into(),
        Tensor::zeros((16, 3, 3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    match load(wrong, Unmatched::Ignore) {
        Err(e @ Error::BackboneShapes { .. }) => {
            let text = e.to_string();
            assert!(
                text.contains("/weights/r.safetensors") && text.contains("conv1.weight [16, 3, 3, 3]"),
                "{text}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_loaded(&vm, &before, &[]);
    // Ignored: the rest loads, and the report lists what did not match.
    let report = load(dict, Unmatched::Ignore).unwrap();
    assert_eq!(report.unexpected, ["layer1.0.extra.weight"]);
    assert_eq!(report.missing, ["layer1.0.bn1.running_var"]);
    assert_loaded(&vm, &src, &["layer1.0.bn1.running_var".into()]);
    // A Swin state dict does not fit a ResNet, nor does a file with no known layout.
    let (_, swin) = build(&ImageBackbone::Swin(SwinConfig::tiny()), 9);
    let err = load(swin_state_dict(&swin, 3, true), Unmatched::Ignore).unwrap_err();
    assert!(matches!(err, Error::BackboneSource { .. }), "{err}");
    let err = load(
        HashMap::from([(
            "w".to_string(),
            Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap(),
        )]),
        Unmatched::Ignore,
    )
    .unwrap_err();
    assert!(matches!(err, Error::BackboneSource { .. }), "{err}");
    let missing_file = BackboneInit {
        path: "/no/such.safetensors".into(),
        unmatched: Unmatched::Refuse,
    };
    assert!(matches!(
        import_backbone(&vm, "backbone", &cfg, &missing_file),
        Err(Error::Io { .. })
    ));
}

#[test]
fn stages_a_config_does_not_build_are_ignored() {
    let short = ResNetConfig {
        out_indices: vec![0, 1],
        ..ResNetConfig::tiny()
    };
    let (_, full) = build(&ImageBackbone::ResNet(ResNetConfig::tiny()), 10);
    let cfg = ImageBackbone::ResNet(short);
    let (vm, _) = build(&cfg, 11);
    let report = import_tensors(
        &vm,
        "backbone",
        &cfg,
        Path::new("r"),
        full.clone(),
        Unmatched::Refuse,
    )
    .unwrap();
    assert!(!report.ignored.is_empty());
    assert!(
        report
            .ignored
            .iter()
            .all(|k| k.starts_with("layer3.") || k.starts_with("layer4.")),
        "{:?}",
        report.ignored
    );
    assert_loaded(&vm, &full, &[]);
}

#[test]
fn the_config_key_reads_strictly_and_is_no_part_of_the_architecture() {
    use crate::camera::CameraEncoderConfig;
    let mut cfg = CameraEncoderConfig::tiny();
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(!json.contains("backbone_init"), "{json}");
    cfg.backbone_init = Some(BackboneInit {
        path: "r18.safetensors".into(),
        unmatched: Unmatched::Ignore,
    });
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(
        json.contains(r#""backbone_init":{"path":"r18.safetensors","unmatched":"ignore"}"#),
        "{json}"
    );
    assert_eq!(serde_json::from_str::<CameraEncoderConfig>(&json).unwrap(), cfg);
    let bare: BackboneInit = serde_json::from_str(r#"{"path": "x"}"#).unwrap();
    assert_eq!(bare.unmatched, Unmatched::Refuse);
    assert!(serde_json::from_str::<BackboneInit>(r#"{"path": "x", "strict": true}"#).is_err());
    assert!(serde_json::from_str::<BackboneInit>(r#"{"path": "x", "unmatched": "warn"}"#).is_err());
    assert_ne!(cfg, CameraEncoderConfig::tiny());
    assert_eq!(cfg.architecture(), CameraEncoderConfig::tiny().architecture());
}
