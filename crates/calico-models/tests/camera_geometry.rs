//! LSS geometry: lifted frustum points land where projecting a known LiDAR point says, under image
//! augmentation (resize, crop, flip, rotate) and BEV augmentation (rotation, flip, scale, translation);
//! BEV pooling equals a brute-force sum.
//!
//! The expected values come from calico-geometry's independent implementations
//! (`PinholeCamera::image_from_lidar` / `lidar_from_image`, `ImageAugmentation::apply_to_pixel` /
//! `unapply_to_pixel`, `BevAugmentation::apply_to_point`, `BevGrid::cell_of`), never from the code
//! under test.

use calico_geometry::camera::{ImageAugmentation, PinholeCamera};
use calico_geometry::{BevAugmentation, BevGrid};
use calico_models::camera::{
    CameraGeometry, CameraView, LssConfig, LssTransform, SampleGeometry, bev_pool, frustum_indices,
};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion};

/// A camera at `(0.5, 1, 1.6)` in the LiDAR frame looking along yaw `yaw_rad` (0 = LiDAR +y), with a
/// 1600x900 image and f = 1260 px; slightly pitched and rolled so no axis is trivial.
fn camera(yaw_rad: f64) -> PinholeCamera {
    let (s, c) = yaw_rad.sin_cos();
    let forward = nalgebra::Vector3::new(-s, c, 0.0);
    let right = nalgebra::Vector3::new(c, s, 0.0);
    let down = nalgebra::Vector3::new(0.0, 0.0, -1.0);
    let r = Matrix3::from_columns(&[right, down, forward]);
    let tilt = Rotation3::from_euler_angles(0.03, -0.02, 0.01).into_inner();
    let lidar_from_camera_rot = UnitQuaternion::from_matrix(&(r * tilt));
    let lidar_from_camera = Isometry3::from_parts(Translation3::new(0.5, 1.0, 1.6), lidar_from_camera_rot);
    let k = [[1260.0, 0.0, 800.0], [0.0, 1255.0, 450.0], [0.0, 0.0, 1.0]];
    PinholeCamera::from_rows(k, 1600, 900, lidar_from_camera.inverse()).unwrap()
}

/// BEVFusion-like image augmentations onto a 704x256 network input.
fn image_augs() -> Vec<(&'static str, ImageAugmentation)> {
    let base = ImageAugmentation {
        resize: 0.48,
        resize_dims_wh_px: [768, 432],
        crop_px: [32, 176, 736, 432],
        flip: false,
        rotate_deg: 0.0,
    };
    vec![
        ("resize+crop", base),
        ("flip", ImageAugmentation { flip: true, ..base }),
        (
            "rotate",
            ImageAugmentation {
                rotate_deg: 5.4,
                ..base
            },
        ),
        (
            "all",
            ImageAugmentation {
                resize: 0.52,
                resize_dims_wh_px: [832, 468],
                crop_px: [60, 200, 764, 456],
                flip: true,
                rotate_deg: -4.0,
            },
        ),
    ]
}

fn bev_augs() -> Vec<(&'static str, BevAugmentation)> {
    let id = BevAugmentation::identity();
    vec![
        ("identity", id),
        (
            "rotation",
            BevAugmentation {
                rotation_rad: 0.6,
                ..id
            },
        ),
        (
            "flip",
            BevAugmentation {
                flip_x: true,
                flip_y: true,
                ..id
            },
        ),
        ("scale", BevAugmentation { scale: 1.08, ..id }),
        (
            "all",
            BevAugmentation {
                rotation_rad: -0.7,
                scale: 0.93,
                flip_x: true,
                flip_y: false,
                translation_m: [0.4, -0.3, 0.1],
            },
        ),
    ]
}

#[test]
fn known_lidar_point_lifts_back_to_itself_under_augmentation() {
    let cam = camera(0.3);
    let points = [
        Point3::new(-2.0f32, 18.0, 0.5),
        Point3::new(5.0, 30.0, -1.0),
        Point3::new(1.0, 7.5, 1.2),
    ];
    for (iname, iaug) in image_augs() {
        for (bname, baug) in bev_augs() {
            let sample = SampleGeometry::new(vec![CameraView::new(&cam, &iaug)], &baug);
            for p in &points {
                let proj = cam.image_from_lidar(p).expect("point in front of the camera");
                let [u, v] = iaug.apply_to_pixel([proj.u_px, proj.v_px]);
                let lifted = sample.lift(0, u as f64, v as f64, proj.depth_m as f64).unwrap();
                let want = baug.apply_to_point(p);
                let err = (lifted.cast::<f32>() - want).norm();
                assert!(
                    err < 2e-3,
                    "{iname}/{bname}: {p:?} lifted to {lifted:?}, want {want:?}"
                );
            }
        }
    }
}

/// Expected voxel of frustum point (d, h, w) computed with calico-geometry only.
fn expected_cell(
    cam: &PinholeCamera,
    iaug: &ImageAugmentation,
    baug: &BevAugmentation,
    grid: &BevGrid,
    u_aug: f64,
    v_aug: f64,
    depth: f64,
) -> (Option<usize>, [f32; 2]) {
    let [u, v] = iaug.unapply_to_pixel([u_aug as f32, v_aug as f32]).unwrap();
    let p = cam.lidar_from_image(u, v, depth as f32).unwrap();
    let q = baug.apply_to_point(&p);
    let rel = grid.continuous_coords(q.x, q.y);
    let inside_z = (-10.0..10.0).contains(&q.z);
    (
        grid.cell_of(q.x, q.y)
            .filter(|_| inside_z)
            .and_then(|c| grid.flat_index(c)),
        rel,
    )
}

fn near_boundary(rel: [f32; 2]) -> bool {
    rel.iter().any(|r| (r - r.round()).abs() < 1e-3)
}

#[test]
fn every_frustum_point_lands_in_the_cell_the_geometry_crate_names() {
    let mut cfg = LssConfig::nuscenes();
    cfg.feature_size_hw = [8, 22];
    cfg.dbound_m = [1.0, 60.0, 4.0];
    let vm = VarMap::new();
    let lss = LssTransform::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let grid = BevGrid::new([-51.2, 51.2], [-51.2, 51.2], 0.4).unwrap();
    let fr = lss.frustum();
    let (nd, nh, nw) = (fr.depths_m.len(), fr.v_px.len(), fr.u_px.len());
    let cams = [camera(0.3), camera(2.0)];
    for (iname, iaug) in image_augs() {
        for (bname, baug) in bev_augs() {
            let views = cams.iter().map(|c| CameraView::new(c, &iaug)).collect();
            let geo = CameraGeometry {
                samples: vec![SampleGeometry::new(views, &baug)],
            };
            let idx = frustum_indices(fr, &cfg.grid, &geo).unwrap();
            assert_eq!(idx.n_voxels, grid.num_cells());
            let (mut checked, mut inside) = (0, 0);
            for (n, cam) in cams.iter().enumerate() {
                for d in 0..nd {
                    for h in 0..nh {
                        for w in 0..nw {
                            let got = idx.voxel[((n * nd + d) * nh + h) * nw + w] as usize;
                            let (want, rel) = expected_cell(
                                cam,
                                &iaug,
                                &baug,
                                &grid,
                                fr.u_px[w],
                                fr.v_px[h],
                                fr.depths_m[d],
                            );
                            if near_boundary(rel) {
                                continue;
                            }
                            checked += 1;
                            inside += usize::from(want.is_some());
                            assert_eq!(
                                got,
                                want.unwrap_or(idx.n_voxels),
                                "{iname}/{bname} cam {n} d {d} h {h} w {w}"
                            );
                        }
                    }
                }
            }
            assert!(
                checked * 100 > 95 * 2 * nd * nh * nw && inside > checked / 4,
                "{iname}/{bname}: {checked} checked, {inside} inside"
            );
            assert_eq!(
                idx.kept,
                idx.voxel.iter().filter(|&&v| (v as usize) < idx.n_voxels).count()
            );
        }
    }
}

#[test]
fn a_one_hot_pixel_at_a_known_depth_fills_exactly_the_expected_bev_cell() {
    let mut cfg = LssConfig::tiny();
    cfg.image_size_hw_px = [256, 704];
    cfg.feature_size_hw = [8, 22];
    let vm = VarMap::new();
    let lss = LssTransform::new(&cfg, VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu)).unwrap();
    let grid = BevGrid::new([-51.2, 51.2], [-51.2, 51.2], 0.8).unwrap();
    let fr = lss.frustum().clone();
    let cam = camera(-0.8);
    let (_, iaug) = image_augs().pop().unwrap();
    let (_, baug) = bev_augs().pop().unwrap();
    let geo = CameraGeometry {
        samples: vec![SampleGeometry::new(vec![CameraView::new(&cam, &iaug)], &baug)],
    };
    let (d_bins, c) = (fr.depths_m.len(), cfg.out_channels);
    let mut hits = 0;
    for (d, h, w) in [(3usize, 5usize, 7usize), (10, 6, 15), (0, 4, 0), (20, 7, 21)] {
        let (want, rel) = expected_cell(&cam, &iaug, &baug, &grid, fr.u_px[w], fr.v_px[h], fr.depths_m[d]);
        let mut depth = vec![0f64; d_bins * 8 * 22];
        depth[(d * 8 + h) * 22 + w] = 1.0;
        let mut ctx = vec![0f64; c * 8 * 22];
        ctx[(2 * 8 + h) * 22 + w] = 3.5; // channel 2
        let depth = Tensor::from_vec(depth, (1, d_bins, 8, 22), &Device::Cpu).unwrap();
        let ctx = Tensor::from_vec(ctx, (1, c, 8, 22), &Device::Cpu).unwrap();
        let bev = lss.pool(&depth, &ctx, &geo).unwrap(); // (1, c, 128, 128)
        assert_eq!(bev.dims(), &[1, c, 128, 128]);
        let total = bev.sum_all().unwrap().to_scalar::<f64>().unwrap();
        match want {
            Some(flat) if !near_boundary(rel) => {
                let cell = grid.cell_from_flat(flat).unwrap();
                let v = bev
                    .get(0)
                    .unwrap()
                    .get(2)
                    .unwrap()
                    .get(cell.ix)
                    .unwrap()
                    .get(cell.iy)
                    .unwrap();
                assert_eq!(v.to_scalar::<f64>().unwrap(), 3.5, "d {d} h {h} w {w}");
                assert_eq!(total, 3.5);
                hits += 1;
            }
            None => assert_eq!(total, 0.0, "out-of-grid point must be dropped"),
            Some(_) => {}
        }
    }
    assert!(hits >= 2, "only {hits} in-grid probes");
}

#[test]
fn bev_pool_equals_brute_force_sum() {
    let (c, p, cells) = (3usize, 500usize, 37usize);
    let feats: Vec<f32> = (0..c * p)
        .map(|i| ((i * 7919) % 1000) as f32 / 100.0 - 5.0)
        .collect();
    let voxel: Vec<u32> = (0..p).map(|i| ((i * 31 + i / 7) % (cells + 1)) as u32).collect(); // cells = dropped
    // `feats` is row-major (points, c).
    let mut want = vec![0f32; cells * c];
    for (i, &v) in voxel.iter().enumerate() {
        if (v as usize) < cells {
            for ch in 0..c {
                want[v as usize * c + ch] += feats[i * c + ch];
            }
        }
    }
    let f = Tensor::from_vec(feats, (p, c), &Device::Cpu).unwrap();
    let vt = Tensor::from_vec(voxel, p, &Device::Cpu).unwrap();
    let got = bev_pool(&f, &vt, cells)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(got.len(), cells * c);
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-4, "{g} vs {w}");
    }
}

#[test]
fn fused_lift_pool_equals_the_composed_ops_forward_and_backward() {
    let cfg = LssConfig::tiny();
    let vm = VarMap::new();
    let lss = LssTransform::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    let (_, iaug) = image_augs().pop().unwrap();
    let mut iaug = iaug;
    // The tiny preset's 64x176 network input.
    iaug.resize = 0.11;
    iaug.resize_dims_wh_px = [176, 99];
    iaug.crop_px = [0, 35, 176, 99];
    let sample = |yaws: &[f64], aug: &BevAugmentation| {
        let views = yaws.iter().map(|&y| CameraView::new(&camera(y), &iaug)).collect();
        SampleGeometry::new(views, aug)
    };
    let augs = bev_augs();
    let geo = CameraGeometry {
        samples: vec![sample(&[0.0, 2.0], &augs[0].1), sample(&[-1.0, 3.0], &augs[1].1)],
    };
    let idx = frustum_indices(lss.frustum(), &cfg.grid, &geo).unwrap();
    assert!(
        idx.kept > 100 && idx.kept < idx.voxel.len(),
        "{} of {} kept",
        idx.kept,
        idx.voxel.len()
    );
    let (d, c) = (lss.frustum().depth_bins(), cfg.out_channels);
    let seeded = |shape: &[usize], seed: u64| {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f32) / 500.0 - 1.0)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    };
    let depth = candle_core::Var::from_tensor(&seeded(&[4, d, 8, 22], 1)).unwrap();
    let ctx = candle_core::Var::from_tensor(&seeded(&[4, c, 8, 22], 2)).unwrap();
    let fused = lss
        .pool_indexed(depth.as_tensor(), ctx.as_tensor(), &idx, 2)
        .unwrap();
    let composed = lss
        .pool_indexed_composed(depth.as_tensor(), ctx.as_tensor(), &idx, 2)
        .unwrap();
    assert_eq!(fused.dims(), &[2, c, 128, 128]);
    let diff = |a: &Tensor, b: &Tensor| {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    assert!(diff(&fused, &composed) < 1e-5);
    let r = seeded(fused.dims(), 3);
    let ga = (&fused * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gb = (&composed * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for v in [&depth, &ctx] {
        let (a, b) = (ga.get(v.as_tensor()).unwrap(), gb.get(v.as_tensor()).unwrap());
        assert!(b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.1);
        assert!(diff(a, b) < 1e-4, "gradient of {:?}", v.dims());
    }
}
