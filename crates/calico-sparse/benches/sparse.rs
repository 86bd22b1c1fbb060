//! Sparse convolution on one nuScenes-like sweep: criterion benches `sparse/{subm,strided}/{fwd,fwd_bwd}`, and
//! the two modes the side-by-side script against spconv (`reference/compare_spconv.py`) calls.
//!
//! The sweep is calico-cluster's seeded synthetic 32-beam scan (about 34k points), voxelised as BEVFusion's
//! voxelnet_0p075 (0.075 x 0.075 x 0.2 m over [-54, 54]^2 x [-5, 3] m: a 41 x 1440 x 1440 grid, axes z, y, x),
//! with seeded 16-channel features. `subm` is SubMConv3d 16 -> 16 (k 3), `strided` SparseConv3d 16 -> 32
//! (k 3, stride 2, padding 1), both without bias as in mmdet3d's SparseEncoder. `fwd` includes building the
//! rulebook (a fresh cache each call, as spconv builds its indices for a fresh tensor); `fwd_bwd` adds the
//! backward of the features' sum (input and weight gradients).
//!
//! - `cargo bench -p calico-sparse --bench sparse`: the criterion benches.
//! - `... --bench sparse -- --dump DIR`: writes the sweep's sites (`coords.i32`, `meta.json`) for spconv.
//! - `... --bench sparse -- --time REPEATS`: times each case `REPEATS` times (after one warm-up) and prints
//!   one JSON line of per-call milliseconds (threads from `RAYON_NUM_THREADS`).

use std::hint::black_box;
use std::time::Instant;

use calico_cluster::synthetic::{SceneConfig, driving_scene};
use calico_sparse::{
    ConvGeometry, Rulebook, RulebookCache, SparseConv3d, SparseConvConfig, SparseTensor, SubMConv3d,
};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::Criterion;
use rand::{Rng, SeedableRng};

const SHAPE: [usize; 3] = [41, 1440, 1440];
const CHANNELS: usize = 16;

/// The sweep's voxels `(0, z, y, x)` in first-point order, as a hard voxeliser lists them.
fn sweep_sites() -> Vec<[i32; 4]> {
    let cloud = driving_scene(&SceneConfig::sweep(0));
    let mut seen = std::collections::HashSet::new();
    let mut sites = Vec::new();
    for p in &cloud.points {
        let ix = ((p[0] + 54.0) / 0.075).floor() as i32;
        let iy = ((p[1] + 54.0) / 0.075).floor() as i32;
        let iz = ((p[2] + 5.0) / 0.2).floor() as i32;
        let inside = (0..SHAPE[2] as i32).contains(&ix)
            && (0..SHAPE[1] as i32).contains(&iy)
            && (0..SHAPE[0] as i32).contains(&iz);
        if inside && seen.insert((iz, iy, ix)) {
            sites.push([0, iz, iy, ix]);
        }
    }
    sites
}

/// The two layers and the seeded input.
struct Setup {
    _vm: VarMap,
    subm: SubMConv3d,
    strided: SparseConv3d,
    x: Var,
    sites: std::sync::Arc<calico_sparse::Sites>,
}

fn setup() -> Setup {
    let dev = Device::Cpu;
    let coords = sweep_sites();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let feats: Vec<f32> = (0..coords.len() * CHANNELS)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let x = Var::from_tensor(&Tensor::from_vec(feats, (coords.len(), CHANNELS), &dev).unwrap()).unwrap();
    let sites = std::sync::Arc::new(calico_sparse::Sites::new(coords, SHAPE, 1).unwrap());
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let subm = SubMConv3d::new(CHANNELS, CHANNELS, SparseConvConfig::cube(3), None, vb.pp("subm")).unwrap();
    let cfg = SparseConvConfig::cube(3).with_stride([2; 3]).with_padding([1; 3]);
    let strided = SparseConv3d::new(CHANNELS, 2 * CHANNELS, cfg, None, vb.pp("strided")).unwrap();
    Setup {
        _vm: vm,
        subm,
        strided,
        x,
        sites,
    }
}

/// One call of a case: `(layer, with backward)`.
fn call(s: &Setup, layer: &str, backward: bool) {
    let x = SparseTensor::new(s.x.as_tensor().clone(), s.sites.clone()).unwrap();
    let mut cache = RulebookCache::new();
    let y = match layer {
        "subm" => s.subm.forward(&x, &mut cache).unwrap(),
        _ => s.strided.forward(&x, &mut cache).unwrap(),
    };
    if backward {
        black_box(y.features().backward().unwrap());
    } else {
        black_box(y);
    }
}

const CASES: [(&str, &str, bool); 4] = [
    ("subm", "fwd", false),
    ("subm", "fwd_bwd", true),
    ("strided", "fwd", false),
    ("strided", "fwd_bwd", true),
];

fn time(repeats: usize) {
    let s = setup();
    let mut fields = vec![format!("\"sites\": {}", s.sites.len())];
    let geometries = [
        ("subm", ConvGeometry::submanifold([3; 3], [1; 3]).unwrap()),
        (
            "strided",
            ConvGeometry::strided([3; 3], [2; 3], [1; 3], [1; 3]).unwrap(),
        ),
    ];
    for (layer, g) in geometries {
        let mut ms: Vec<f64> = (0..repeats)
            .map(|_| {
                let t = Instant::now();
                black_box(Rulebook::new(&s.sites, g).unwrap());
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        fields.push(format!("\"{layer}/rulebook\": {:?}", ms));
    }
    for (layer, what, backward) in CASES {
        call(&s, layer, backward);
        let mut ms: Vec<f64> = (0..repeats)
            .map(|_| {
                let t = Instant::now();
                call(&s, layer, backward);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        fields.push(format!("\"{layer}/{what}\": {:?}", ms));
    }
    println!("{{{}}}", fields.join(", "));
}

fn dump(dir: &str) {
    let sites = sweep_sites();
    std::fs::create_dir_all(dir).unwrap();
    let bytes: Vec<u8> = sites.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(format!("{dir}/coords.i32"), bytes).unwrap();
    let meta = format!(
        "{{\"spatial_shape\": {SHAPE:?}, \"channels\": {CHANNELS}, \"sites\": {}}}",
        sites.len()
    );
    std::fs::write(format!("{dir}/meta.json"), meta).unwrap();
    println!("{} sites -> {dir}", sites.len());
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--dump") {
        return dump(args.get(i + 1).map_or("target/sparse_sweep", String::as_str));
    }
    if let Some(i) = args.iter().position(|a| a == "--time") {
        return time(args.get(i + 1).and_then(|r| r.parse().ok()).unwrap_or(10));
    }
    let s = setup();
    eprintln!("sweep: {} sites on {SHAPE:?}", s.sites.len());
    let mut c = Criterion::default().sample_size(20).configure_from_args();
    let mut group = c.benchmark_group("sparse");
    for (layer, what, backward) in CASES {
        group.bench_function(format!("{layer}/{what}"), |b| {
            b.iter(|| call(&s, layer, backward))
        });
    }
    group.finish();
    c.final_summary();
}
