//! Writes seeded loss inputs, runs every loss of calico-contrast forward and forward+backward, and writes
//! values, gradients and timings for `benches/reference/losses_torch.py`, which compares them with PyTorch.
//!
//! `cargo run --release -p calico-contrast --example reference_compare -- OUT_DIR [REPS]`
//! (set `RAYON_NUM_THREADS=2` to match the PyTorch side). Files: `OUT_DIR/<P>/<input>.f32` (raw little-endian
//! f32), `OUT_DIR/<P>/inputs.json`, `OUT_DIR/<P>/<loss>.<grad>.f32` and `OUT_DIR/rust_results.json`.

#[path = "shared/inputs.rs"]
mod inputs;

use std::path::Path;
use std::time::Instant;

use calico_contrast::{
    LossConfig, bevdistill_dense, plrc, plrc_grid, point_contrast, prc, rad, rapc, simipu,
};
use candle_core::{Device, Tensor, Var};
use inputs::{D, Inputs};
use serde_json::json;

type AnyResult<T> = Result<T, Box<dyn std::error::Error>>;

fn write_f32(path: &Path, v: &[f32]) -> AnyResult<()> {
    let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(tmp, path)?;
    Ok(())
}

fn var(v: &[f32], shape: &[usize]) -> AnyResult<Var> {
    Ok(Var::from_tensor(&Tensor::from_vec(
        v.to_vec(),
        shape,
        &Device::Cpu,
    )?)?)
}

struct Case {
    value: f64,
    grads: Vec<(&'static str, Vec<f32>)>,
    fwd_ms: Vec<f64>,
    fwd_bwd_ms: Vec<f64>,
}

/// Times `f` (which returns the loss) forward only and forward+backward; returns the last value and grads.
fn run(reps: usize, vars: &[(&'static str, &Var)], f: &dyn Fn() -> AnyResult<Tensor>) -> AnyResult<Case> {
    let (mut fwd_ms, mut fwd_bwd_ms) = (Vec::new(), Vec::new());
    let _ = f()?.backward()?; // warm-up
    for _ in 0..reps {
        let t0 = Instant::now();
        let loss = f()?;
        let _ = loss.to_scalar::<f32>()?;
        fwd_ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let mut last = None;
    for _ in 0..reps {
        let t0 = Instant::now();
        let loss = f()?;
        let grads = loss.backward()?;
        fwd_bwd_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        last = Some((loss, grads));
    }
    let (loss, grads) = last.ok_or("reps must be at least 1")?;
    let mut out = Vec::new();
    for (name, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            out.push((*name, g.flatten_all()?.to_vec1::<f32>()?));
        }
    }
    Ok(Case {
        value: loss.to_scalar::<f32>()? as f64,
        grads: out,
        fwd_ms,
        fwd_bwd_ms,
    })
}

fn write_inputs(dir: &Path, x: &Inputs) -> AnyResult<()> {
    write_f32(&dir.join("z1.f32"), &x.z1)?;
    write_f32(&dir.join("z2.f32"), &x.z2)?;
    write_f32(&dir.join("zc.f32"), &x.zc)?;
    write_f32(&dir.join("student_map.f32"), &x.student_map)?;
    write_f32(&dir.join("teacher_map.f32"), &x.teacher_map)?;
    write_f32(&dir.join("fg_weights.f32"), &x.fg_weights)?;
    let boxes: Vec<_> = x
        .boxes
        .iter()
        .map(|b| {
            [
                b.center_xy_m[0],
                b.center_xy_m[1],
                b.length_m,
                b.width_m,
                b.yaw_rad,
            ]
        })
        .collect();
    let cfg = LossConfig::calico();
    let meta = json!({
        "p": x.p, "d": D, "regions": x.regions, "grid_regions": x.grid_regions, "map_dims": x.map_dims,
        "boxes_xy_l_w_yaw": boxes, "frame": [x.frame.x_min_m, x.frame.y_min_m, x.frame.cell_m], "config": cfg,
    });
    std::fs::write(dir.join("inputs.json"), serde_json::to_string_pretty(&meta)?)?;
    Ok(())
}

fn cases(x: &Inputs, reps: usize) -> AnyResult<Vec<(&'static str, Case)>> {
    let cfg = LossConfig::calico();
    let p = x.p;
    let (z1, z2, zc) = (var(&x.z1, &[p, D])?, var(&x.z2, &[p, D])?, var(&x.zc, &[p, D])?);
    let [mx, my] = x.map_dims;
    let sm = var(&x.student_map, &[1, D, mx, my])?;
    let tm = Tensor::from_vec(x.teacher_map.clone(), (1, D, mx, my), &Device::Cpu)?;
    let two = [("z1", &z1), ("z2", &z2)];
    let (a, b, c) = (z1.as_tensor(), z2.as_tensor(), zc.as_tensor());
    let r = &x.regions;
    let three = [("z1", &z1), ("z2", &z2), ("zc", &zc)];
    let st = [("student_map", &sm)];
    let out = vec![
        ("prc", run(reps, &two, &|| Ok(prc(a, b, r, &cfg)?))?),
        ("plrc", run(reps, &two, &|| Ok(plrc(a, b, r, &cfg)?))?),
        ("rapc", run(reps, &two, &|| Ok(rapc(a, b, r, &cfg)?))?),
        ("rad", run(reps, &two, &|| Ok(rad(a, b, r, &cfg)?))?),
        (
            "pointcontrast",
            run(reps, &two, &|| Ok(point_contrast(a, b, &cfg)?))?,
        ),
        (
            "plrc_grid",
            run(reps, &two, &|| Ok(plrc_grid(a, b, &x.grid_regions, &cfg)?))?,
        ),
        ("simipu", run(reps, &three, &|| Ok(simipu(a, b, c, &cfg)?))?),
        (
            "bevdistill",
            run(reps, &st, &|| {
                Ok(bevdistill_dense(sm.as_tensor(), &tm, &x.fg_weights)?)
            })?,
        ),
    ];
    Ok(out)
}

fn main() -> AnyResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let out_dir = Path::new(args.get(1).ok_or("usage: reference_compare OUT_DIR [REPS]")?);
    let reps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let mut results = Vec::new();
    for p in [2048usize, 4096] {
        let dir = out_dir.join(p.to_string());
        std::fs::create_dir_all(&dir)?;
        let x = inputs::make(p, 2026 + p as u64);
        write_inputs(&dir, &x)?;
        for (name, case) in cases(&x, reps)? {
            let mut grads = serde_json::Map::new();
            for (g, v) in &case.grads {
                let file = format!("{name}.{g}.f32");
                write_f32(&dir.join(&file), v)?;
                grads.insert((*g).to_string(), json!(file));
            }
            println!(
                "{name:>14} P={p}: value {:.7}  fwd {:?} ms  fwd+bwd {:?} ms",
                case.value, case.fwd_ms, case.fwd_bwd_ms
            );
            results.push(
                json!({"loss": name, "p": p, "value": case.value, "fwd_ms": case.fwd_ms,
                "fwd_bwd_ms": case.fwd_bwd_ms, "grads": grads}),
            );
        }
    }
    let threads = candle_core::utils::get_num_threads();
    let doc = json!({"threads": threads, "cases": results});
    std::fs::write(
        out_dir.join("rust_results.json"),
        serde_json::to_string_pretty(&doc)?,
    )?;
    Ok(())
}
