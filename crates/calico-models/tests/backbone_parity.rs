//! Forward parity of calico's image backbones loaded through `camera::import` with the reference models
//! (opt-in: `CALICO_PYTHON_TESTS=1`; creates `target/py/torchvision`, calico-testkit's pinned
//! [`calico_testkit::envs::TORCHVISION`]).
//!
//! `tests/python/backbone_parity.py` builds torchvision ResNet-18 and ResNet-50, torchvision Swin-T and timm
//! Swin-T with seeded random weights (BatchNorm running statistics set and perturbed, so eval mode is not
//! train mode), saves each state dict as safetensors and the features of seeded images. Here each state dict is
//! loaded with `unmatched = "refuse"` (so every key maps) and calico's backbone must return the same feature
//! maps to 1e-4 relative (max |calico - reference| / max |reference|, per map): the ResNets in eval mode
//! (running statistics) and train mode (batch statistics), the Swins in eval mode (no BatchNorm).
//!
//! Sizes: ResNets 2 x 224 x 224. torchvision Swin-T at 256 x 704 (BEVFusion's size: every stage map is padded
//! to a multiple of the window, as in mmdet). timm Swin-T at 448 x 448: timm rolls the shifted windows
//! *before* padding (mmdet pads, then rolls), so a size that needs padding differs from mmdet's by design;
//! and timm and torchvision skip the shift (timm also shrinks the window) where a stage map is no larger than
//! the window, which mmdet does not: at 224 x 224 the 7 x 7 last stage differs. 448 x 448 needs neither.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use calico_models::camera::{
    BackboneInit, ImageBackbone, ResNet, ResNetConfig, Swin, SwinConfig, Unmatched, WeightSource,
    import_backbone,
};
use calico_testkit::{envs::TORCHVISION, python_tests_enabled, run};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

fn max_abs(t: &Tensor) -> f64 {
    t.abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

fn check_case(dir: &Path, name: &str, backbone: ImageBackbone, source: WeightSource, modes: &[&str]) {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("backbone");
    enum Net {
        ResNet(ResNet),
        Swin(Swin),
    }
    let net = match &backbone {
        ImageBackbone::ResNet(c) => Net::ResNet(ResNet::new(c, vb).unwrap()),
        ImageBackbone::Swin(c) => Net::Swin(Swin::new(c, vb).unwrap()),
    };
    let init = BackboneInit {
        path: dir.join(format!("{name}.safetensors")),
        unmatched: Unmatched::Refuse,
    };
    let report = import_backbone(&vm, "backbone", &backbone, &init).unwrap();
    assert_eq!(report.source, source, "{name}");
    assert_eq!(
        report.loaded + report.kept_at_init.len(),
        vm.all_vars().len(),
        "{name}"
    );
    eprintln!(
        "{name}: {:?}, {} tensors loaded, ignored {:?}, kept at init {:?}",
        report.source,
        report.loaded,
        report
            .ignored
            .iter()
            .filter(|k| !k.contains("relative_position_index"))
            .collect::<Vec<_>>(),
        report.kept_at_init
    );
    let io: HashMap<String, Tensor> =
        candle_core::safetensors::load(dir.join(format!("{name}.io.safetensors")), &dev).unwrap();
    let images = &io["images"];
    for &mode in modes {
        let train = mode == "train";
        let feats = match &net {
            Net::ResNet(m) => m.forward_t(images, train).unwrap(),
            Net::Swin(m) => m.forward_t(images, train).unwrap(),
        };
        for (i, got) in feats.iter().enumerate() {
            let want = &io[&format!("{mode}.{i}")];
            assert_eq!(got.dims(), want.dims(), "{name} {mode} map {i}");
            let rel = max_abs(&(got - want).unwrap()) / max_abs(want);
            eprintln!(
                "{name} {mode} map {i} {:?}: max error {rel:.2e} of max |ref| {:.3}",
                want.dims(),
                max_abs(want)
            );
            assert!(rel < 1e-4, "{name} {mode} map {i}: relative error {rel:e}");
        }
    }
}

#[test]
fn imported_backbones_match_torchvision_and_timm() {
    if !python_tests_enabled(
        "compare the imported backbones with torchvision and timm (creates target/py/torchvision)",
    ) {
        return;
    }
    let python = TORCHVISION.python().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/backbone_parity.py");
    run(Command::new(&python).arg(script).arg(dir.path())).unwrap();
    let d = dir.path();
    let swin = ImageBackbone::Swin(SwinConfig {
        drop_path_rate: 0.0,
        ..SwinConfig::swin_t()
    });
    let both = ["eval", "train"];
    check_case(
        d,
        "resnet18",
        ImageBackbone::ResNet(ResNetConfig::resnet18()),
        WeightSource::TorchvisionResNet,
        &both,
    );
    check_case(
        d,
        "resnet50",
        ImageBackbone::ResNet(ResNetConfig::resnet50()),
        WeightSource::TorchvisionResNet,
        &both,
    );
    check_case(
        d,
        "tv_swin_t",
        swin.clone(),
        WeightSource::TorchvisionSwin,
        &["eval"],
    );
    check_case(d, "timm_swin_t", swin, WeightSource::TimmSwin, &["eval"]);
}
