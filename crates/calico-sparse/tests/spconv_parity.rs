//! Parity with spconv 2.3.8 itself (opt-in: `CALICO_PYTHON_TESTS=1`).
//!
//! On first run it creates its own virtualenv in `target/py/spconv` (calico-testkit's pinned
//! [`calico_testkit::envs::SPCONV`]: spconv's CPU build with torch), then runs the same SubMConv3d →
//! SparseConv3d (stride 2) → SparseInverseConv3d stack with the same weights on the same sparse input in
//! spconv (`benches/reference/spconv_oracle.py`) and here, and requires the strided output sites to be the
//! same set and every output and gradient (input, weights, biases) to agree to 1e-4 (relative to the
//! largest value).

mod common;

use std::path::Path;
use std::process::Command;

use calico_sparse::{
    IndexKey, RulebookCache, SparseConv3d, SparseConvConfig, SparseInverseConv3d, SparseTensor, SubMConv3d,
};
use calico_testkit::{envs::SPCONV, python_tests_enabled, run};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::*;

fn write_f32(path: &Path, t: &Tensor) {
    let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
    std::fs::write(path, v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
}

fn write_i32(path: &Path, coords: &[[i32; 4]]) {
    std::fs::write(
        path,
        coords
            .iter()
            .flatten()
            .flat_map(|x| x.to_le_bytes())
            .collect::<Vec<u8>>(),
    )
    .unwrap();
}

fn read_f32(path: &Path) -> Vec<f64> {
    let bytes = std::fs::read(path).unwrap();
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
        .collect()
}

#[test]
fn equal_to_spconv_forward_and_backward() {
    if !python_tests_enabled("compare with spconv 2.3.8 (creates target/py/spconv)") {
        return;
    }
    let python = SPCONV.python().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let dev = Device::Cpu;
    let (shape, batch, (cin, c1, c2, c3)) = ([11, 32, 28], 2, (4, 8, 16, 6));
    let coords = random_sites(5, shape, batch, 0.08);
    let xv = random_var(6, coords.len(), cin, DType::F32);
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let cube = SparseConvConfig::cube(3).with_bias();
    let down_cfg = cube.with_stride([2; 3]).with_padding([1; 3]);
    let subm = SubMConv3d::new(cin, c1, cube, Some("subm1".into()), vb.pp("subm")).unwrap();
    let down = SparseConv3d::new(c1, c2, down_cfg, Some("down".into()), vb.pp("down")).unwrap();
    let up = SparseInverseConv3d::new(c2, c3, cube, IndexKey::from("down"), vb.pp("up")).unwrap();
    seed_varmap(&vm, 7);

    let x = SparseTensor::from_coords(xv.as_tensor().clone(), coords.clone(), shape, batch).unwrap();
    let mut cache = RulebookCache::new();
    let y1 = subm.forward(&x, &mut cache).unwrap();
    let y2 = down.forward(&y1, &mut cache).unwrap();
    let y3 = up.forward(&y2, &mut cache).unwrap();
    let r = |seed, rows, cols| {
        Tensor::from_vec(random_vec(seed, rows * cols), (rows, cols), &dev)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    };
    let (r1, r2, r3) = (
        r(8, coords.len(), c1),
        r(9, y2.sites().len(), c2),
        r(10, coords.len(), c3),
    );
    let loss = ((y1.features() * &r1).unwrap().sum_all().unwrap()
        + (y2.features() * &r2).unwrap().sum_all().unwrap()
        + (y3.features() * &r3).unwrap().sum_all().unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();

    write_i32(&d.join("coords.i32"), &coords);
    write_f32(&d.join("x.f32"), xv.as_tensor());
    for (name, w, b) in [
        ("subm", subm.weight(), subm.bias()),
        ("down", down.weight(), down.bias()),
        ("up", up.weight(), up.bias()),
    ] {
        write_f32(&d.join(format!("{name}.weight.f32")), w);
        write_f32(&d.join(format!("{name}.bias.f32")), b.unwrap());
    }
    write_i32(&d.join("r2_coords.i32"), y2.sites().coords());
    for (name, t) in [("r1", &r1), ("r2", &r2), ("r3", &r3)] {
        write_f32(&d.join(format!("{name}.f32")), t);
    }
    let meta = format!(
        "{{\"channels\": [{cin}, {c1}, {c2}, {c3}], \"spatial_shape\": {shape:?}, \"batch_size\": {batch}}}"
    );
    std::fs::write(d.join("meta.json"), meta).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/reference/spconv_oracle.py");
    run(Command::new(&python).arg(script).arg(d)).unwrap();

    let info = std::fs::read_to_string(d.join("out.json")).unwrap();
    assert!(
        info.contains("[8, 3, 3, 3, 4]"),
        "spconv 2.x stores [out, k0, k1, k2, in]: {info}"
    );
    // Strided output sites: the same set (spconv orders them by first reach, calico sorts them).
    let theirs_bytes = std::fs::read(d.join("out.y2_coords.i32")).unwrap();
    let theirs: Vec<[i32; 4]> = theirs_bytes
        .chunks_exact(16)
        .map(|c| {
            std::array::from_fn(|i| i32::from_le_bytes([c[4 * i], c[4 * i + 1], c[4 * i + 2], c[4 * i + 3]]))
        })
        .collect();
    let mut sorted = theirs.clone();
    sorted.sort_unstable();
    assert_eq!(&sorted[..], y2.sites().coords(), "strided output sites");
    // spconv's y2 rows in calico's order.
    let y2_theirs = read_f32(&d.join("out.y2.f32"));
    let mut y2_aligned = vec![0.0; y2_theirs.len()];
    for (row, site) in theirs.iter().enumerate() {
        let ours = y2.sites().row_of(*site).unwrap();
        y2_aligned[ours * c2..(ours + 1) * c2].copy_from_slice(&y2_theirs[row * c2..(row + 1) * c2]);
    }
    let mut checks = vec![
        ("y1", values(y1.features()), read_f32(&d.join("out.y1.f32"))),
        ("y2", values(y2.features()), y2_aligned),
        ("y3", values(y3.features()), read_f32(&d.join("out.y3.f32"))),
        (
            "dx",
            values(grads.get(xv.as_tensor()).unwrap()),
            read_f32(&d.join("out.dx.f32")),
        ),
    ];
    for (name, w, b) in [
        ("subm", subm.weight(), subm.bias()),
        ("down", down.weight(), down.bias()),
        ("up", up.weight(), up.bias()),
    ] {
        checks.push((
            "weight",
            values(grads.get(w).unwrap()),
            read_f32(&d.join(format!("out.{name}.weight.f32"))),
        ));
        checks.push((
            "bias",
            values(grads.get(b.unwrap()).unwrap()),
            read_f32(&d.join(format!("out.{name}.bias.f32"))),
        ));
    }
    let layers = ["", "", "", "", "subm", "subm", "down", "down", "up", "up"];
    for ((name, ours, theirs), layer) in checks.iter().zip(layers) {
        let e = rel_err(ours, theirs);
        eprintln!(
            "{layer} {name}: {} values, max relative difference {e:.2e}",
            ours.len()
        );
        assert!(e <= 1e-4, "{name}: {e}");
    }
}
