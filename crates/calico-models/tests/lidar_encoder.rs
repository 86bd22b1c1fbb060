//! LiDAR encoder: pillar scatter lands in `BevGrid::cell_of`, shapes, gradients, determinism; the VoxelNet
//! encoder behind the same `LidarEncoder` takes the batch's point order.

mod lidar_common;

use calico_models::lidar::{
    BevBackboneConfig, LidarBackbone, LidarEncoder, LidarEncoderConfig, LidarPoints, PillarBatch,
    PillarConfig, PillarFeatureNet, PillarFeatureNetConfig, PointOrder, SecondConfig, SecondFpnConfig,
    VoxelNetConfig, pillarize, scatter_to_bev,
};
use calico_models::model::seeded_var_builder;
use candle_core::{DType, IndexOp, Tensor};
use candle_nn::VarMap;
use lidar_common::{assert_all_vars_get_grad, cpu, randn_seeded, synthetic_frame};
use proptest::prelude::*;

fn small_pillars() -> PillarConfig {
    PillarConfig {
        x_range_m: [-6.4, 6.4],
        y_range_m: [-3.2, 6.4],
        z_range_m: [-3.0, 2.0],
        pillar_m: 0.4,
        max_points_per_pillar: 8,
        max_pillars: 4000,
    }
}

fn small_encoder_cfg() -> LidarEncoderConfig {
    LidarEncoderConfig {
        backbone: Default::default(),
        voxelnet: None,
        voxelize: small_pillars(),
        pillar_net: PillarFeatureNetConfig {
            feat_channels: vec![8, 8],
        },
        bev_backbone: Some(BevBackboneConfig {
            backbone: SecondConfig {
                in_channels: 8,
                out_channels: vec![8, 16, 16],
                layer_nums: vec![1, 1, 1],
                layer_strides: vec![2, 2, 2],
            },
            neck: SecondFpnConfig {
                in_channels: vec![8, 16, 16],
                out_channels: vec![8, 8, 8],
                upsample_strides: vec![0.5, 1.0, 2.0],
            },
        }),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// Scattering a one-hot pillar id puts each pillar exactly in the cell `BevGrid::cell_of` names.
    #[test]
    fn scatter_lands_in_cell_of(seed in 0u64..1000, n in 1usize..300) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let cfg = small_pillars();
        let grid = cfg.bev_grid().unwrap();
        // Points partly outside the range, on cell edges too.
        let pts: Vec<[f32; 5]> = (0..n)
            .map(|k| {
                let x = rng.random_range(-7.0f32..7.0);
                let y = if k % 7 == 0 { -3.2 + 0.4 * rng.random_range(0..24) as f32 } else { rng.random_range(-4.0f32..7.0) };
                [x, y, rng.random_range(-3.5f32..2.5), 1.0, 0.0]
            })
            .collect();
        let p = pillarize(&cfg, &pts).unwrap();
        // Every pillar holds only points whose cell_of is that pillar's cell.
        for &(ix, iy) in &p.cells {
            let c = calico_geometry::CellIdx { ix, iy };
            prop_assert!(pts.iter().any(|q| grid.cell_of(q[0], q[1]) == Some(c)));
        }
        // Scatter "pillar index + 1" and read it back at cell_of of each kept point.
        let batch = PillarBatch::new(&cfg, &[&pts], &cpu()).unwrap();
        let ids = Tensor::arange(1f32, p.len() as f32 + 1.0, &cpu()).unwrap().reshape((p.len(), 1)).unwrap();
        let bev = scatter_to_bev(&ids, &batch).unwrap().i((0, 0)).unwrap().to_vec2::<f32>().unwrap();
        for q in &pts {
            if !(q[2] >= cfg.z_range_m[0] && q[2] < cfg.z_range_m[1]) { continue; }
            if let Some(c) = grid.cell_of(q[0], q[1]) {
                let v = bev[c.ix][c.iy];
                prop_assert!(v >= 1.0, "point {q:?} in cell {c:?} has no pillar");
                prop_assert_eq!(p.cells[v as usize - 1], (c.ix, c.iy));
            }
        }
        // Nothing else is non-zero.
        let nonzero = bev.iter().flatten().filter(|&&v| v != 0.0).count();
        prop_assert_eq!(nonzero, p.len());
    }
}

#[test]
fn pillarize_is_deterministic_and_bounded() {
    let (pts, _) = synthetic_frame(3, 6.0);
    let cfg = PillarConfig {
        max_pillars: 50,
        max_points_per_pillar: 3,
        ..small_pillars()
    };
    let a = pillarize(&cfg, &pts).unwrap();
    let b = pillarize(&cfg, &pts).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.len(), 50);
    assert!(a.counts.iter().all(|&c| (1..=3).contains(&c)));
}

#[test]
fn pillar_net_and_scatter_get_gradients() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 1, DType::F32, &cpu());
    let cfg = small_pillars();
    let pfn = PillarFeatureNet::new(
        &PillarFeatureNetConfig {
            feat_channels: vec![8, 6],
        },
        vb.pp("pfn"),
    )
    .unwrap();
    let (pts, _) = synthetic_frame(1, 6.0);
    let batch = PillarBatch::new(&cfg, &[&pts, &pts[..500]], &cpu()).unwrap();
    let feats = pfn.forward_t(&batch, true).unwrap();
    assert_eq!(feats.dims(), &[batch.num_pillars(), 6]);
    let bev = scatter_to_bev(&feats, &batch).unwrap();
    assert_eq!(bev.dims(), &[2, 6, 32, 24]);
    let w = randn_seeded(bev.dims(), 99);
    assert_all_vars_get_grad(&vm, &(bev * w).unwrap().sum_all().unwrap());
}

#[test]
fn encoder_forward_backward_every_var() {
    let vm = VarMap::new();
    let vb = seeded_var_builder(&vm, 2, DType::F32, &cpu());
    let cfg = small_encoder_cfg();
    let enc = LidarEncoder::new(&cfg, vb.pp("encoders").pp("lidar")).unwrap();
    let (pts, _) = synthetic_frame(2, 6.0);
    let empty: Vec<[f32; 5]> = Vec::new();
    let out = enc.encode_points(&[&pts, &empty], &cpu(), true).unwrap();
    let g = cfg.out_grid().unwrap();
    assert_eq!(out.dims(), &[2, cfg.out_channels(), g.nx, g.ny]);
    assert_eq!((g.nx, g.ny, g.cell_m), (8, 6, 1.6));
    let w = randn_seeded(out.dims(), 99);
    assert_all_vars_get_grad(&vm, &(out * w).unwrap().sum_all().unwrap());
    let keys = vm.data().lock().unwrap().keys().cloned().collect::<Vec<_>>();
    for k in [
        "encoders.lidar.backbone.pts_voxel_encoder.pfn_layers.0.linear.weight",
        "encoders.lidar.backbone.pts_voxel_encoder.pfn_layers.1.norm.running_var",
        "encoders.lidar.neck.backbone.blocks.0.0.weight",
        "encoders.lidar.neck.backbone.blocks.2.4.bias",
        "encoders.lidar.neck.neck.deblocks.0.0.weight",
        "encoders.lidar.neck.neck.deblocks.2.1.weight",
    ] {
        assert!(keys.iter().any(|x| x == k), "missing {k} in {keys:?}");
    }
}

#[test]
fn presets_have_documented_grids() {
    let n = LidarEncoderConfig::nuscenes();
    assert_eq!(n.voxelize.grid_dims(), (512, 512));
    let g = n.out_grid().unwrap();
    assert_eq!((n.out_channels(), g.nx, g.ny), (384, 128, 128));
    assert!((g.cell_m - 0.8).abs() < 1e-6);
    let t = LidarEncoderConfig::tiny();
    let g = t.out_grid().unwrap();
    assert_eq!((t.out_channels(), g.nx, g.ny), (96, 128, 128));
    // Strict serde: unknown fields are rejected.
    let json = serde_json::to_string(&t).unwrap();
    assert_eq!(serde_json::from_str::<LidarEncoderConfig>(&json).unwrap(), t);
    let bad = json.replacen("\"pillar_m\"", "\"pillar_size\"", 1);
    assert!(serde_json::from_str::<LidarEncoderConfig>(&bad).is_err());
}

#[test]
fn the_voxelnet_encoder_visits_the_points_in_the_order_of_the_batch() {
    let mut cfg = LidarEncoderConfig::tiny();
    let mut voxelnet = VoxelNetConfig::tiny();
    voxelnet.voxelize.max_voxels = [300, 300];
    cfg.set_backbone(LidarBackbone::VoxelNet, voxelnet);
    let vm = VarMap::new();
    let enc = LidarEncoder::new(&cfg, seeded_var_builder(&vm, 3, DType::F32, &cpu())).unwrap();
    let (pts, _) = synthetic_frame(3, 12.0);
    let clouds = [pts.as_slice()];
    let encode = |order| {
        let bev = enc
            .encode(
                LidarPoints {
                    clouds: &clouds,
                    order,
                },
                &cpu(),
                true,
            )
            .unwrap();
        bev.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    };
    let given = encode(PointOrder::AsGiven);
    assert_eq!(given.len(), 32 * 16 * 16, "32 channels on 16 x 16");
    assert_eq!(given, encode(PointOrder::AsGiven));
    let shuffled = encode(PointOrder::shuffled(1));
    assert_eq!(shuffled, encode(PointOrder::shuffled(1)), "seeded");
    assert_ne!(given, shuffled, "300 of the voxels: the order picks which");
    assert_ne!(shuffled, encode(PointOrder::shuffled(2)));
}
