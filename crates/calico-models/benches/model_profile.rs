//! Forward, forward+backward and training-step time per frame, and peak heap, of the LiDAR
//! encoder, the camera encoder and the full BEVFusion model, for the tiny and nuScenes presets.
//!
//! `cargo bench -p calico-models --bench model_profile -- <tiny|nuscenes> <lidar|camera|full> [steps]`
//! (default 5 steps for tiny, 1 for nuscenes; one extra warm-up step is not counted). One frame is
//! one sample: one LiDAR sweep (`common::synthetic_sweep(2)`, 34 800 points) and/or six images.
//! Losses: `mean(y²)` for the LiDAR encoder, `Σ y·r` (seeded `r`) for the camera encoder, the
//! detection (+ map) losses for the full model, whose step also includes AdamW. Memory is the peak
//! of live heap bytes (a counting allocator) above what was live before the step (weights, inputs).
//! The last line, `RESULT ...`, is what `reference/compare_tiny.py` parses.
//!
//! Threads: `RAYON_NUM_THREADS` (our kernels and the GEMMs). Unless `CANDLE_NUM_THREADS` is set, the
//! bench sets it to 1 before any tensor op: candle 0.11 runs its element-wise ops on a second,
//! spin-waiting worker pool of `CANDLE_NUM_THREADS` threads, which on a loaded two-core machine
//! competes with the rayon threads (measured: `docs/results/speed-models-vs-pytorch.md`, "Where the time went",
//! item 4).

mod common;

use std::time::Instant;

use calico_models::camera::{CameraEncoder, CameraEncoderConfig};
use calico_models::config::BevFusionConfig;
use calico_models::heads::GtBox;
use calico_models::lidar::{LidarEncoder, LidarEncoderConfig};
use calico_models::model::{BevFusion, BevFusionInput, BevFusionTargets, seeded_var_builder};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};

#[global_allocator]
static ALLOC: common::Counting = common::Counting;

#[derive(Default)]
struct Times {
    /// Process CPU time (all threads) per counted step, ms.
    cpu_step: f64,
    fwd: Vec<f64>,
    fwd_bwd: Vec<f64>,
    step: Vec<f64>,
    peak_fwd: f64,
    peak_step: f64,
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// User + system CPU time of this process (all threads), ms, from `/proc/self/stat` (10 ms ticks).
fn cpu_ms() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the command name (which ends with ')'): state is field 3, utime 14, stime 15.
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<f64> = rest
        .split_whitespace()
        .map(|v| v.parse().unwrap_or(0.0))
        .collect();
    (f.get(11).copied().unwrap_or(0.0) + f.get(12).copied().unwrap_or(0.0)) * 10.0
}

/// Runs `steps + 1` iterations of `fwd` (returns the loss) then backward (+ `opt`), skipping the first.
fn run(
    steps: usize,
    fwd: impl Fn() -> calico_models::Result<Tensor>,
    mut opt: Option<&mut AdamW>,
) -> calico_models::Result<Times> {
    let mut t = Times::default();
    let mut cpu0 = cpu_ms();
    for i in 0..=steps {
        if i == 1 {
            cpu0 = cpu_ms();
        }
        let base = common::reset_peak();
        let t0 = Instant::now();
        let loss = fwd()?;
        let _ = loss.to_scalar::<f32>()?;
        let f = ms(t0);
        let peak_fwd = common::peak_mib_above(base);
        let grads = loss.backward()?;
        let fb = ms(t0);
        if let Some(o) = opt.as_deref_mut() {
            o.step(&grads)?;
        }
        let st = ms(t0);
        drop(grads);
        let peak_step = common::peak_mib_above(base);
        if i > 0 || steps == 0 {
            t.fwd.push(f);
            t.fwd_bwd.push(fb);
            t.step.push(st);
            t.peak_fwd = t.peak_fwd.max(peak_fwd);
            t.peak_step = t.peak_step.max(peak_step);
        }
    }
    t.cpu_step = (cpu_ms() - cpu0) / t.step.len().max(1) as f64;
    Ok(t)
}

/// Trainable parameters (batch-norm running statistics left out, as PyTorch's `parameters()`).
fn params(vm: &VarMap) -> usize {
    vm.data()
        .lock()
        .map(|d| {
            d.iter()
                .filter(|(k, _)| !calico_models::nn::is_running_stat(k))
                .map(|(_, v)| v.elem_count())
                .sum()
        })
        .unwrap_or(0)
}

fn lidar(cfg: &LidarEncoderConfig, steps: usize) -> calico_models::Result<(Times, usize)> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = LidarEncoder::new(
        cfg,
        seeded_var_builder(&vm, 0, DType::F32, &dev)
            .pp("encoders")
            .pp("lidar"),
    )?;
    let (pts, _) = common::synthetic_sweep(2);
    let batch = [pts.as_slice()];
    let t = run(
        steps,
        || Ok(enc.encode_points(&batch, &dev, true)?.sqr()?.mean_all()?),
        None,
    )?;
    Ok((t, params(&vm)))
}

fn camera(cfg: &CameraEncoderConfig, steps: usize) -> calico_models::Result<(Times, usize)> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let enc = CameraEncoder::new(
        cfg,
        seeded_var_builder(&vm, 0, DType::F32, &dev)
            .pp("encoders")
            .pp("camera"),
    )?;
    let [h, w] = cfg.vtransform.image_size_hw_px;
    let images = common::randn(&[1, 6, 3, h, w], 1);
    let geo = common::geometry(1, 6, h, w);
    let (c, [nx, ny]) = cfg.output_dims()?;
    let r = common::randn(&[1, c, nx, ny], 30);
    let t = run(
        steps,
        || Ok((enc.forward_t(&images, &geo, true)? * &r)?.sum_all()?),
        None,
    )?;
    Ok((t, params(&vm)))
}

fn full(cfg: &BevFusionConfig, steps: usize) -> calico_models::Result<(Times, usize)> {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = BevFusion::new(cfg, seeded_var_builder(&vm, 0, DType::F32, &dev))?;
    let (pts, gts) = common::synthetic_sweep(2);
    let batch = [pts.as_slice()];
    let gt: [Vec<GtBox>; 1] = [gts];
    let cam = cfg.camera.as_ref().map(|c| {
        let [h, w] = c.vtransform.image_size_hw_px;
        (common::randn(&[1, 6, 3, h, w], 1), common::geometry(1, 6, h, w))
    });
    let map = cfg.heads.map.as_ref().map(|m| {
        let g = m.output_grid;
        common::randn(&[1, m.num_classes, g.nx, g.ny], 40)
            .gt(0.6)
            .and_then(|t| t.to_dtype(DType::F32))
    });
    let map = map.transpose()?;
    let input = BevFusionInput {
        points: Some(calico_models::lidar::LidarPoints::as_given(&batch)),
        images: cam.as_ref().map(|c| &c.0),
        camera_geometry: cam.as_ref().map(|c| &c.1),
    };
    let targets = BevFusionTargets {
        boxes: Some(&gt),
        map: map.as_ref(),
    };
    let mut opt = AdamW::new(
        vm.all_vars(),
        ParamsAdamW {
            lr: 1e-4,
            ..Default::default()
        },
    )?;
    let fwd = || -> calico_models::Result<Tensor> {
        let out = model.forward_t(&input, &dev, true)?;
        Ok(model.loss(&out, &targets)?.total)
    };
    let t = run(steps, fwd, Some(&mut opt))?;
    Ok((t, params(&vm)))
}

fn main() -> calico_models::Result<()> {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: first statement of `main`, before any thread of this process is started.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let preset = args.first().map(String::as_str).unwrap_or("tiny");
    let part = args.get(1).map(String::as_str).unwrap_or("full");
    let default_steps = if preset == "nuscenes" { 1 } else { 5 };
    let steps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(default_steps);
    let nus = preset == "nuscenes";
    let (t, n_params) = match part {
        "lidar" => lidar(
            &if nus {
                LidarEncoderConfig::nuscenes()
            } else {
                LidarEncoderConfig::tiny()
            },
            steps,
        )?,
        "camera" => camera(
            &if nus {
                CameraEncoderConfig::nuscenes()
            } else {
                CameraEncoderConfig::tiny()
            },
            steps,
        )?,
        _ => full(
            &if nus {
                BevFusionConfig::nuscenes()
            } else {
                BevFusionConfig::tiny(10)
            },
            steps,
        )?,
    };
    println!(
        "RESULT preset={preset} part={part} threads={} steps={} params={n_params} fwd_ms={:.1} fwd_bwd_ms={:.1} \
         step_ms={:.1} cpu_step_ms={:.0} peak_fwd_mib={:.0} peak_step_mib={:.0} live_mib={:.0}",
        candle_core::utils::get_num_threads(),
        t.fwd.len(),
        median(&t.fwd),
        median(&t.fwd_bwd),
        median(&t.step),
        t.cpu_step,
        t.peak_fwd,
        t.peak_step,
        common::live_mib()
    );
    Ok(())
}
