//! Per-stage timing and peak memory of the camera encoder, forward and forward+backward.
//!
//! `CALICO_PRESET=tiny|nuscenes` (default tiny), `CALICO_REPS` (default 3 for tiny, 1 for nuscenes),
//! `CALICO_CAMERAS` (default 6). Run: `cargo bench -p calico-models --bench camera_profile`.
//! Each stage reads a detached copy of the previous stage's output, so its backward is timed alone
//! (the upstream gradient is a fixed seeded tensor). Memory is the peak of live heap bytes
//! (a counting global allocator) over the run, and the heap growth of one whole-encoder step.

mod common;

use std::sync::atomic::Ordering;
use std::time::Instant;

use calico_models::camera::{
    CameraEncoder, CameraEncoderConfig, GeneralizedLssFpn, ImageBackbone, LssTransform, ResNet, Swin,
    frustum_indices,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use common::{LIVE, PEAK, geometry, randn};

#[global_allocator]
static ALLOC: common::Counting = common::Counting;

fn mib(b: usize) -> f64 {
    b as f64 / (1024.0 * 1024.0)
}

/// A backbone forward in train mode.
type BackboneFn = Box<dyn Fn(&Tensor) -> Vec<Tensor>>;

#[derive(Default, Clone, Copy)]
struct Stage {
    fwd_s: f64,
    bwd_s: f64,
}

/// Times `f` forward on a detached input and its backward with a seeded upstream gradient.
fn stage(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> (Tensor, Stage) {
    let xv = Var::from_tensor(&x.detach()).expect("var");
    let t0 = Instant::now();
    let y = f(xv.as_tensor());
    let fwd_s = t0.elapsed().as_secs_f64();
    let g = randn(y.dims(), 7);
    let t1 = Instant::now();
    let grads = (&y * g)
        .expect("mul")
        .sum_all()
        .expect("sum")
        .backward()
        .expect("backward");
    let bwd_s = t1.elapsed().as_secs_f64();
    drop(grads);
    (y.detach(), Stage { fwd_s, bwd_s })
}

fn main() {
    let preset = std::env::var("CALICO_PRESET").unwrap_or_else(|_| "tiny".into());
    let cfg = match preset.as_str() {
        "nuscenes" => CameraEncoderConfig::nuscenes(),
        _ => CameraEncoderConfig::tiny(),
    };
    let reps: usize = std::env::var("CALICO_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(if preset == "nuscenes" { 1 } else { 3 });
    let n: usize = std::env::var("CALICO_CAMERAS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    let [h, w] = cfg.vtransform.image_size_hw_px;
    let b = 1;
    println!(
        "preset {preset}: b {b}, {n} cameras {h}x{w}, threads {}, reps {reps}",
        candle_core::utils::get_num_threads()
    );
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let images = randn(&[b * n, 3, h, w], 1);
    let geo = geometry(b, n, h, w);
    let vb_cam = vb.pp("encoders").pp("camera");
    let neck = GeneralizedLssFpn::new(&cfg.neck, vb_cam.pp("neck")).expect("neck");
    let lss = LssTransform::new(&cfg.vtransform, vb_cam.pp("vtransform")).expect("lss");
    let backbone: BackboneFn = match &cfg.backbone {
        ImageBackbone::ResNet(c) => {
            let m = ResNet::new(c, vb_cam.pp("backbone")).expect("resnet");
            Box::new(move |x| m.forward_t(x, true).expect("backbone"))
        }
        ImageBackbone::Swin(c) => {
            let m = Swin::new(c, vb_cam.pp("backbone")).expect("swin");
            Box::new(move |x| m.forward_t(x, true).expect("backbone"))
        }
    };
    let names = [
        "backbone",
        "neck",
        "depthnet+softmax",
        "frustum indices (cpu)",
        "lift+index_add pool",
        "bev downsample",
    ];
    let mut acc = [Stage::default(); 6];
    for rep in 0..reps.max(1) + usize::from(reps > 0) {
        let mut st = [Stage::default(); 6];
        // Backbone (all levels; the upstream gradient reaches all of them through a concat).
        let (feats, s) = {
            let xv = Var::from_tensor(&images).expect("var");
            let t0 = Instant::now();
            let outs = backbone(xv.as_tensor());
            let fwd_s = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            let mut loss = Tensor::new(0f32, &Device::Cpu).expect("zero");
            for (i, o) in outs.iter().enumerate() {
                loss = (loss
                    + (o * randn(o.dims(), 10 + i as u64))
                        .expect("mul")
                        .sum_all()
                        .expect("sum"))
                .expect("add");
            }
            drop(loss.backward().expect("backward"));
            (
                outs.iter().map(|o| o.detach()).collect::<Vec<_>>(),
                Stage {
                    fwd_s,
                    bwd_s: t1.elapsed().as_secs_f64(),
                },
            )
        };
        st[0] = s;
        let (neck_out, s) = {
            let vars: Vec<Var> = feats.iter().map(|f| Var::from_tensor(f).expect("var")).collect();
            let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
            let t0 = Instant::now();
            let y = neck.forward_t(&ts, true).expect("neck").swap_remove(0);
            let fwd_s = t0.elapsed().as_secs_f64();
            let t1 = Instant::now();
            drop(
                (&y * randn(y.dims(), 20))
                    .expect("mul")
                    .sum_all()
                    .expect("sum")
                    .backward()
                    .expect("bwd"),
            );
            (
                y.detach(),
                Stage {
                    fwd_s,
                    bwd_s: t1.elapsed().as_secs_f64(),
                },
            )
        };
        st[1] = s;
        let d = lss.frustum().depth_bins();
        let (dc, s) = stage(&neck_out, |x| {
            let (dep, ctx) = lss.depth_and_context(x).expect("depthnet");
            Tensor::cat(&[dep, ctx], 1).expect("cat")
        });
        st[2] = s;
        let t0 = Instant::now();
        let idx = frustum_indices(lss.frustum(), &cfg.vtransform.grid, &geo).expect("indices");
        st[3] = Stage {
            fwd_s: t0.elapsed().as_secs_f64(),
            bwd_s: 0.0,
        };
        let c = cfg.vtransform.out_channels;
        let (bev, s) = stage(&dc, |x| {
            let dep = x.narrow(1, 0, d).expect("narrow");
            let ctx = x.narrow(1, d, c).expect("narrow");
            lss.pool_indexed(&dep, &ctx, &idx, b).expect("pool")
        });
        st[4] = s;
        let (_out, s) = stage(&bev, |x| lss.downsample_bev(x, true).expect("downsample"));
        st[5] = s;
        // Rep 0 warms up, unless `CALICO_REPS=0` asks for a single (cold) run.
        if rep > 0 || reps == 0 {
            for (a, s) in acc.iter_mut().zip(&st) {
                a.fwd_s += s.fwd_s / reps.max(1) as f64;
                a.bwd_s += s.bwd_s / reps.max(1) as f64;
            }
        }
        if rep == 0 {
            println!("frustum points {} ({} in grid)", idx.voxel.len(), idx.kept);
        }
    }
    println!(
        "{:<24} {:>10} {:>10} {:>10}",
        "stage", "fwd ms", "bwd ms", "fwd+bwd"
    );
    let (mut tf, mut tb) = (0.0, 0.0);
    for (name, s) in names.iter().zip(&acc) {
        println!(
            "{name:<24} {:>10.1} {:>10.1} {:>10.1}",
            s.fwd_s * 1e3,
            s.bwd_s * 1e3,
            (s.fwd_s + s.bwd_s) * 1e3
        );
        tf += s.fwd_s;
        tb += s.bwd_s;
    }
    println!(
        "{:<24} {:>10.1} {:>10.1} {:>10.1}",
        "sum of stages",
        tf * 1e3,
        tb * 1e3,
        (tf + tb) * 1e3
    );
    println!(
        "peak heap during staged runs: {:.0} MiB",
        mib(PEAK.load(Ordering::Relaxed))
    );
    // Whole encoder, end to end: one forward (eval and train) and one forward+backward.
    let enc = CameraEncoder::new(&cfg, vb_cam).expect("encoder");
    let imgs5 = images.reshape((b, n, 3, h, w)).expect("reshape");
    if reps > 0 {
        drop(enc.forward_t(&imgs5, &geo, true).expect("warm-up"));
    }
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let (mut eval_s, mut fwd_s, mut step_s) = (Vec::new(), Vec::new(), Vec::new());
    let (mut peak_fwd, mut peak_step) = (0, 0);
    let mut out_dims = Vec::new();
    for _ in 0..reps.max(1) {
        PEAK.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
        let t0 = Instant::now();
        let y = enc.forward_t(&imgs5, &geo, false).expect("forward");
        eval_s.push(t0.elapsed().as_secs_f64());
        drop(y);
        peak_fwd = PEAK.load(Ordering::Relaxed).saturating_sub(base);
        PEAK.store(LIVE.load(Ordering::Relaxed), Ordering::Relaxed);
        let t0 = Instant::now();
        let y = enc.forward_t(&imgs5, &geo, true).expect("forward");
        fwd_s.push(t0.elapsed().as_secs_f64());
        let grads = (&y * randn(y.dims(), 30))
            .expect("mul")
            .sum_all()
            .expect("sum")
            .backward()
            .expect("backward");
        step_s.push(t0.elapsed().as_secs_f64());
        peak_step = PEAK.load(Ordering::Relaxed).saturating_sub(base);
        out_dims = y.dims().to_vec();
        drop(grads);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (eval_s, fwd_s, step_s) = (median(&mut eval_s), median(&mut fwd_s), median(&mut step_s));
    println!(
        "whole encoder (1 frame = {n} images, median of {}): forward eval {:.1} ms, forward train {:.1} ms, \
         forward+backward {:.1} ms",
        reps.max(1),
        eval_s * 1e3,
        fwd_s * 1e3,
        step_s * 1e3
    );
    println!(
        "heap above the weights: forward (eval) peak {:.0} MiB, forward+backward peak {:.0} MiB; output {:?}",
        mib(peak_fwd),
        mib(peak_step),
        out_dims
    );
}
