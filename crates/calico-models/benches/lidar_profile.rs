//! Per-module timing of the LiDAR encoder and the LiDAR-only detector (forward, forward + backward)
//! on a seeded synthetic sweep, for the tiny and nuScenes presets.
//!
//! `cargo bench -p calico-models --bench lidar_profile -- <preset> <steps>` with preset one of
//! `tiny-encoder`, `nuscenes-encoder`, `tiny-detector`, `nuscenes-detector`, `tiny-train` (with AdamW
//! steps), `tiny-parts` (decoder and head alone), `ops` (single ops), `tiny-train-dump DIR` (the exact
//! inputs for the PyTorch scripts; a relative DIR is taken from the workspace root, default
//! `target/tiny_lidar_inputs`), `all` (default). The sweep is `common::synthetic_sweep`. Run it under `/usr/bin/time -v`
//! for the peak RSS of one preset.

mod common;

use std::time::Instant;

use calico_models::config::BevFusionConfig;
use calico_models::lidar::{LidarEncoderConfig, PillarEncoder};
use calico_models::model::{BevFusion, BevFusionInput, BevFusionTargets, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};

use common::synthetic_sweep;

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn bench_encoder(name: &str, cfg: &LidarEncoderConfig, steps: usize) -> calico_models::Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = PillarEncoder::new(
        cfg,
        seeded_var_builder(&vm, 0, DType::F32, &dev)
            .pp("encoders")
            .pp("lidar"),
    )?;
    let (pts, _) = synthetic_sweep(1);
    let batch = [pts.as_slice()];
    let (mut pil, mut fwd, mut bwd) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..steps + 1 {
        let t = Instant::now();
        let p = enc.pillarize(&batch, &dev)?;
        pil.push(ms(t));
        let t = Instant::now();
        let out = enc.forward_t(&p, true)?;
        let loss = out.sqr()?.mean_all()?;
        let _ = loss.to_scalar::<f32>()?;
        fwd.push(ms(t));
        let t = Instant::now();
        let g = loss.backward()?;
        bwd.push(ms(t));
        drop(g);
    }
    // Split: pseudo-image (PFN + scatter) alone, forward + backward.
    let mut split = Vec::new();
    for _ in 0..steps + 1 {
        let p = enc.pillarize(&batch, &dev)?;
        let t = Instant::now();
        let img = enc.pseudo_image(&p, true)?;
        let _ = img.sqr()?.mean_all()?.backward()?;
        split.push(ms(t));
    }
    println!(
        "{name}: pseudo-image (PFN + scatter) forward+backward {:.1} ms",
        median(split[1..].to_vec())
    );
    // The first iteration is a warm-up.
    let (pil, fwd, bwd) = (
        median(pil[1..].to_vec()),
        median(fwd[1..].to_vec()),
        median(bwd[1..].to_vec()),
    );
    let n = cfg.voxelize.grid_dims();
    println!(
        "{name}: {} points, grid {}x{} -> out {:?}; pillarize {pil:.1} ms, forward {fwd:.1} ms, backward {bwd:.1} ms, forward+backward {:.1} ms (median of {steps})",
        pts.len(),
        n.0,
        n.1,
        cfg.out_grid()?,
        fwd + bwd
    );
    Ok(())
}

fn bench_detector(name: &str, cfg: &BevFusionConfig, steps: usize, train: bool) -> calico_models::Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = BevFusion::new(cfg, seeded_var_builder(&vm, 0, DType::F32, &dev))?;
    let (pts, gts) = synthetic_sweep(2);
    let batch = [pts.as_slice()];
    let gt = [gts];
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: None,
        camera_geometry: None,
    };
    let targets = BevFusionTargets {
        boxes: Some(&gt),
        map: None,
    };
    let mut opt = AdamW::new(
        vm.all_vars(),
        ParamsAdamW {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let (mut fwd, mut bwd, mut stp) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..steps + 1 {
        let t = Instant::now();
        let out = model.forward_t(&input, &dev, true)?;
        let loss = model.loss(&out, &targets)?.total;
        let v = loss.to_scalar::<f32>()?;
        fwd.push(ms(t));
        let t = Instant::now();
        let grads = loss.backward()?;
        bwd.push(ms(t));
        let t = Instant::now();
        if train {
            opt.step(&grads)?;
        }
        stp.push(ms(t));
        let _ = v;
    }
    let (fwd, bwd, stp) = (
        median(fwd[1..].to_vec()),
        median(bwd[1..].to_vec()),
        median(stp[1..].to_vec()),
    );
    let nvars: usize = vm
        .data()
        .lock()
        .map_err(|_| calico_models::Error::InvalidArgument("lock".into()))?
        .iter()
        .filter(|(k, _)| !calico_models::nn::is_running_stat(k))
        .map(|(_, v)| v.elem_count())
        .sum();
    println!(
        "{name}: {nvars} parameters; forward+loss {fwd:.1} ms, backward {bwd:.1} ms, optimiser {stp:.1} ms, step {:.1} ms (median of {steps})",
        fwd + bwd + stp
    );
    Ok(())
}

/// One op under test.
type OpFn<'a> = Box<dyn Fn(&Tensor) -> candle_core::Result<Tensor> + 'a>;

/// Forward and forward+backward time of single ops at the tiny preset's sizes.
fn bench_ops(steps: usize) -> calico_models::Result<()> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
    let x = Tensor::randn(0f32, 1.0, (1, 32, 128, 128), &dev)?;
    let conv = candle_nn::conv2d_no_bias(
        32,
        32,
        3,
        candle_nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        },
        vb.pp("c"),
    )?;
    let bn_cfg = candle_nn::BatchNormConfig {
        eps: 1e-3,
        remove_mean: true,
        affine: true,
        momentum: 0.01,
    };
    let bn = candle_nn::batch_norm(32, bn_cfg, vb.pp("bn"))?;
    let fused =
        calico_models::nn::BatchNorm2d::new(32, calico_models::nn::BatchNormConfig::bev(), vb.pp("fused"))?;
    let gemm_conv = calico_models::nn::Conv2d::new_no_bias(
        32,
        32,
        3,
        candle_nn::Conv2dConfig {
            padding: 1,
            ..Default::default()
        },
        vb.pp("g"),
    )?;
    let xv = candle_core::Var::from_tensor(&x)?;
    let cases: Vec<(&str, OpFn)> = vec![
        (
            "conv3x3 32->32 @128x128",
            Box::new(|t: &Tensor| candle_nn::Module::forward(&conv, t)),
        ),
        (
            "batchnorm(train) 32 @128x128",
            Box::new(|t: &Tensor| candle_nn::ModuleT::forward_t(&bn, t, true)),
        ),
        ("relu 32 @128x128", Box::new(|t: &Tensor| t.relu())),
        (
            "calico nn::Conv2d 3x3 32->32 @128x128",
            Box::new(|t: &Tensor| {
                gemm_conv
                    .forward(t)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))
            }),
        ),
        (
            "candle batchnorm(train) + relu 32 @128x128",
            Box::new(|t: &Tensor| candle_nn::ModuleT::forward_t(&bn, t, true)?.relu()),
        ),
        (
            "calico nn::BatchNorm2d + relu (train) 32 @128x128",
            Box::new(|t: &Tensor| {
                fused
                    .forward_relu_t(t, true)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))
            }),
        ),
    ];
    for (name, f) in cases {
        let (mut fw, mut fb) = (Vec::new(), Vec::new());
        for _ in 0..steps + 1 {
            let t = Instant::now();
            let _y = f(xv.as_tensor())?;
            fw.push(ms(t));
            let t = Instant::now();
            let y = f(xv.as_tensor())?;
            let _ = y.sum_all()?.backward()?;
            fb.push(ms(t));
        }
        println!(
            "{name}: forward {:.1} ms, forward+backward {:.1} ms",
            median(fw[1..].to_vec()),
            median(fb[1..].to_vec())
        );
    }
    Ok(())
}

/// Writes the tiny detector's exact inputs and targets as raw little-endian files plus
/// `meta.json`, for `benches/reference/tiny_lidar_step.py`.
fn dump_tiny_inputs(dir: &std::path::Path) -> calico_models::Result<()> {
    use calico_models::heads::{BoxCoder, draw_gaussian, heatmap_radius};
    let dev = Device::Cpu;
    let cfg = BevFusionConfig::tiny_lidar(10);
    let vm = VarMap::new();
    let model = BevFusion::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &dev))?;
    let (pts, gts) = synthetic_sweep(2);
    let Some(calico_models::lidar::LidarNet::PointPillars(enc)) = model.lidar_encoder().map(|e| e.net())
    else {
        return Err(calico_models::Error::InvalidArgument("no pillar encoder".into()));
    };
    let pillars = enc.pillarize(&[pts.as_slice()], &dev)?;
    let grid = model.head_grid();
    let coder = BoxCoder { grid };
    let (k, nx, ny) = (10usize, grid.nx, grid.ny);
    let mut hm = vec![0f32; k * nx * ny];
    for g in &gts {
        let [gx, gy] = coder.to_grid(g.bbox.center.x, g.bbox.center.y);
        let r = heatmap_radius(
            g.bbox.size_wlh_m[1] / grid.cell_m,
            g.bbox.size_wlh_m[0] / grid.cell_m,
            0.1,
            2,
        );
        draw_gaussian(
            &mut hm[g.label * nx * ny..(g.label + 1) * nx * ny],
            nx,
            ny,
            gx as usize,
            gy as usize,
            r,
        );
    }
    let codes: Vec<f32> = gts.iter().flat_map(|g| coder.encode(&g.bbox)).collect();
    let labels: Vec<u32> = gts.iter().map(|g| g.label as u32).collect();
    let write = |name: &str, bytes: Vec<u8>| {
        std::fs::write(dir.join(name), bytes).map_err(|source| calico_models::Error::Io {
            path: dir.join(name),
            source,
        })
    };
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let u32s = |v: &[u32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let (n, _) = pillars.features.dims2()?;
    let p = pillars.num_pillars();
    write(
        "features.f32",
        f32s(&pillars.features.flatten_all()?.to_vec1::<f32>()?),
    )?;
    write("point_pillar.u32", u32s(&pillars.point_pillar.to_vec1::<u32>()?))?;
    write("cells.u32", u32s(&pillars.samples[0].2.to_vec1::<u32>()?))?;
    write("heatmap.f32", f32s(&hm))?;
    write("gt_code.f32", f32s(&codes))?;
    write("gt_labels.u32", u32s(&labels))?;
    let meta = format!(
        "{{\"p\": {p}, \"n\": {n}, \"nx\": {nx}, \"ny\": {ny}, \"k\": {k}, \"g\": {}}}",
        gts.len()
    );
    write("meta.json", meta.into_bytes())?;
    println!(
        "wrote the tiny detector inputs ({p} pillars, {} boxes) to {}",
        gts.len(),
        dir.display()
    );
    Ok(())
}

/// Forward + backward of the tiny decoder and the tiny TransFusion head alone, on a fixed BEV input.
fn bench_tiny_parts(steps: usize) -> calico_models::Result<()> {
    use calico_models::decoder::BevDecoder;
    use calico_models::heads::TransFusionHead;
    let dev = Device::Cpu;
    let cfg = BevFusionConfig::tiny_lidar(10);
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 0, DType::F32, &dev);
    let dcfg = cfg
        .decoder
        .clone()
        .ok_or_else(|| calico_models::Error::InvalidArgument("no decoder".into()))?;
    let dec = BevDecoder::new(&dcfg, vb.pp("decoder"))?;
    let Some(calico_models::config::DetectionHead::TransFusion(hcfg)) = cfg.heads.object.clone() else {
        return Err(calico_models::Error::InvalidArgument(
            "no transfusion head".into(),
        ));
    };
    let grid = cfg
        .lidar
        .as_ref()
        .map(|l| l.out_grid())
        .transpose()?
        .ok_or_else(|| calico_models::Error::InvalidArgument("no grid".into()))?;
    let head = TransFusionHead::new(&hcfg, grid, vb.pp("heads").pp("object"))?;
    let (_, gts) = synthetic_sweep(2);
    let gt = [gts];
    let x_dec = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (1, 96, 128, 128), &dev)?)?;
    let x_head = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (1, 64, 128, 128), &dev)?)?;
    let (mut d, mut h, mut hf) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..steps + 1 {
        let t = Instant::now();
        let y = dec.forward_t(x_dec.as_tensor(), true)?;
        let _ = y.sqr()?.mean_all()?.backward()?;
        d.push(ms(t));
        let t = Instant::now();
        let out = head.forward_t(x_head.as_tensor(), true)?;
        let l = head.loss(&out, &gt)?.total;
        let _ = l.to_scalar::<f32>()?;
        hf.push(ms(t));
        let _ = l.backward()?;
        h.push(ms(t));
    }
    println!(
        "tiny decoder forward+backward {:.1} ms; tiny TransFusion head forward+loss {:.1} ms, forward+loss+backward {:.1} ms (median of {steps})",
        median(d[1..].to_vec()),
        median(hf[1..].to_vec()),
        median(h[1..].to_vec())
    );
    Ok(())
}

fn main() -> calico_models::Result<()> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let which = args.first().map(String::as_str).unwrap_or("all");
    let steps: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3);
    println!("threads: {}", candle_core::utils::get_num_threads());
    if which == "tiny-train-dump" {
        // cargo runs a bench in its package folder, while the commands that read the dump run from the
        // workspace root: a relative DIR is taken from the workspace root, so both name the same folder.
        let workspace = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let dir = workspace.join(
            args.get(1)
                .map(String::as_str)
                .unwrap_or("target/tiny_lidar_inputs"),
        );
        println!("dumping the tiny LiDAR inputs into {}", dir.display());
        std::fs::create_dir_all(&dir).map_err(|source| calico_models::Error::Io {
            path: dir.clone(),
            source,
        })?;
        return dump_tiny_inputs(&dir);
    }
    if matches!(which, "tiny-parts") {
        bench_tiny_parts(steps)?;
    }
    if matches!(which, "ops") {
        bench_ops(steps)?;
    }
    if matches!(which, "tiny-encoder" | "all") {
        bench_encoder("tiny encoder", &LidarEncoderConfig::tiny(), steps)?;
    }
    if matches!(which, "nuscenes-encoder" | "all") {
        bench_encoder("nuscenes encoder", &LidarEncoderConfig::nuscenes(), steps)?;
    }
    if matches!(which, "tiny-detector" | "all") {
        bench_detector(
            "tiny detector (lidar, transfusion)",
            &BevFusionConfig::tiny_lidar(10),
            steps,
            false,
        )?;
    }
    if matches!(which, "tiny-train") {
        bench_detector(
            "tiny detector train step (AdamW)",
            &BevFusionConfig::tiny_lidar(10),
            steps,
            true,
        )?;
    }
    if matches!(which, "nuscenes-detector" | "all") {
        bench_detector(
            "nuscenes detector (lidar, transfusion)",
            &BevFusionConfig::nuscenes_lidar(),
            steps,
            false,
        )?;
    }
    let _ = Tensor::zeros(1, DType::F32, &Device::Cpu)?;
    Ok(())
}
