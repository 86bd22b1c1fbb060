//! Shared test support: seeded random sites and variables, and a dense 3-D convolution computed naively.
#![allow(dead_code)]

use std::collections::BTreeSet;

use calico_sparse::ConvGeometry;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// `n` distinct random sites of a `shape` grid and `batch` samples, in random order.
pub fn random_sites(seed: u64, shape: [usize; 3], batch: usize, density: f64) -> Vec<[i32; 4]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sites = Vec::new();
    for b in 0..batch {
        for x0 in 0..shape[0] {
            for x1 in 0..shape[1] {
                for x2 in 0..shape[2] {
                    if rng.random_bool(density) {
                        sites.push([b as i32, x0 as i32, x1 as i32, x2 as i32]);
                    }
                }
            }
        }
    }
    // Shuffle (Fisher-Yates) so that no code may rely on sorted input.
    for i in (1..sites.len()).rev() {
        let j = rng.random_range(0..=i);
        sites.swap(i, j);
    }
    sites
}

/// Uniform values in `[-1, 1)`.
pub fn random_vec(seed: u64, n: usize) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-1.0..1.0)).collect()
}

/// A variable `(rows, cols)` of seeded values.
pub fn random_var(seed: u64, rows: usize, cols: usize, dtype: DType) -> Var {
    let t = Tensor::from_vec(random_vec(seed, rows * cols), (rows, cols), &Device::Cpu).unwrap();
    Var::from_tensor(&t.to_dtype(dtype).unwrap()).unwrap()
}

/// Sets every variable of `vm` to seeded values (the layers' own init draws from an unseeded generator).
pub fn seed_varmap(vm: &VarMap, seed: u64) {
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (i, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let t = Tensor::from_vec(
            random_vec(seed + i as u64, var.elem_count()),
            var.shape(),
            &Device::Cpu,
        )
        .unwrap()
        .to_dtype(var.dtype())
        .unwrap();
        var.set(&t).unwrap();
    }
}

/// A tensor's values as f64.
pub fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// `max |a − b| / max |b|`.
pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-30);
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((x - y).abs())) / scale
}

/// A dense grid of `c` channels per cell, zero off the active sites.
pub struct Dense {
    pub shape: [usize; 3],
    pub batch: usize,
    pub c: usize,
    pub data: Vec<f64>,
    pub active: Vec<bool>,
}

impl Dense {
    pub fn zeros(shape: [usize; 3], batch: usize, c: usize) -> Self {
        let cells = batch * shape.iter().product::<usize>();
        Dense {
            shape,
            batch,
            c,
            data: vec![0.0; cells * c],
            active: vec![false; cells],
        }
    }

    pub fn from_sparse(sites: &[[i32; 4]], x: &[f64], c: usize, shape: [usize; 3], batch: usize) -> Self {
        let mut d = Dense::zeros(shape, batch, c);
        for (row, s) in sites.iter().enumerate() {
            let cell = d.cell(*s).unwrap();
            d.active[cell] = true;
            d.data[cell * c..(cell + 1) * c].copy_from_slice(&x[row * c..(row + 1) * c]);
        }
        d
    }

    /// The cell index of an in-range site.
    pub fn cell(&self, s: [i32; 4]) -> Option<usize> {
        let inside = (s[0] as usize) < self.batch
            && (0..3).all(|a| s[a + 1] >= 0 && (s[a + 1] as usize) < self.shape[a]);
        (s[0] >= 0 && inside).then(|| {
            ((s[0] as usize * self.shape[0] + s[1] as usize) * self.shape[1] + s[2] as usize) * self.shape[2]
                + s[3] as usize
        })
    }

    pub fn row(&self, s: [i32; 4]) -> &[f64] {
        let cell = self.cell(s).unwrap();
        &self.data[cell * self.c..(cell + 1) * self.c]
    }
}

/// The input site that output `o` reads through offset `r`, if it lies in the grid.
pub fn tap(g: &ConvGeometry, o: [i32; 4], r: [usize; 3], shape: [usize; 3]) -> Option<[i32; 4]> {
    let mut at = [o[0]; 4];
    for a in 0..3 {
        let i =
            o[a + 1] as i64 * g.stride()[a] as i64 - g.padding()[a] as i64 + (r[a] * g.dilation()[a]) as i64;
        if i < 0 || i >= shape[a] as i64 {
            return None;
        }
        at[a + 1] = i as i32;
    }
    Some(at)
}

/// Every site of a grid, batch-major, lexicographic.
pub fn all_sites(shape: [usize; 3], batch: usize) -> Vec<[i32; 4]> {
    let mut v = Vec::new();
    for b in 0..batch {
        for x0 in 0..shape[0] {
            for x1 in 0..shape[1] {
                for x2 in 0..shape[2] {
                    v.push([b as i32, x0 as i32, x1 as i32, x2 as i32]);
                }
            }
        }
    }
    v
}

/// The output sites of a strided convolution by brute force: every output cell some kernel tap of which
/// lands on an active input.
pub fn dense_output_sites(g: &ConvGeometry, input: &Dense) -> Vec<[i32; 4]> {
    let out_shape = g.output_shape(input.shape).unwrap();
    let set: BTreeSet<[i32; 4]> = all_sites(out_shape, input.batch)
        .into_iter()
        .filter(|&o| {
            (0..g.kernel_volume()).any(|k| {
                tap(g, o, g.offset(k), input.shape).is_some_and(|i| input.active[input.cell(i).unwrap()])
            })
        })
        .collect();
    set.into_iter().collect()
}

/// `y[o] = Σ_r x[tap(o, r)] · W_r (+ bias)` for the outputs `outs`, weight `[kv, c_in, c_out]` flat.
pub fn dense_conv(
    g: &ConvGeometry,
    input: &Dense,
    outs: &[[i32; 4]],
    w: &[f64],
    bias: Option<&[f64]>,
    c_out: usize,
) -> Vec<f64> {
    let c_in = input.c;
    let mut y = vec![0.0; outs.len() * c_out];
    for (row, &o) in outs.iter().enumerate() {
        let yo = &mut y[row * c_out..(row + 1) * c_out];
        if let Some(b) = bias {
            yo.copy_from_slice(b);
        }
        for k in 0..g.kernel_volume() {
            let Some(i) = tap(g, o, g.offset(k), input.shape) else {
                continue;
            };
            let xi = input.row(i);
            for a in 0..c_in {
                for b in 0..c_out {
                    yo[b] += xi[a] * w[(k * c_in + a) * c_out + b];
                }
            }
        }
    }
    y
}

/// The gradients of `L = Σ y ⊙ r` for [`dense_conv`]: `(dL/dx at the rows of `in_sites`, dL/dW)`.
pub fn dense_conv_grads(
    g: &ConvGeometry,
    input: &Dense,
    in_sites: &[[i32; 4]],
    outs: &[[i32; 4]],
    w: &[f64],
    r: &[f64],
    c_out: usize,
) -> (Vec<f64>, Vec<f64>) {
    let c_in = input.c;
    let mut dx = Dense::zeros(input.shape, input.batch, c_in);
    let mut dw = vec![0.0; w.len()];
    for (row, &o) in outs.iter().enumerate() {
        let ro = &r[row * c_out..(row + 1) * c_out];
        for k in 0..g.kernel_volume() {
            let Some(i) = tap(g, o, g.offset(k), input.shape) else {
                continue;
            };
            let cell = input.cell(i).unwrap();
            for a in 0..c_in {
                for b in 0..c_out {
                    dx.data[cell * c_in + a] += w[(k * c_in + a) * c_out + b] * ro[b];
                    dw[(k * c_in + a) * c_out + b] += input.data[cell * c_in + a] * ro[b];
                }
            }
        }
    }
    let dx_rows = in_sites.iter().flat_map(|&s| dx.row(s).to_vec()).collect();
    (dx_rows, dw)
}

/// The gradients of `Σ y ⊙ r` (`r` row-major, the shape of `y`) in `mode`.
pub fn grads_of_dot(y: &Tensor, r: &[f64], mode: calico_ops::OpsMode) -> candle_core::backprop::GradStore {
    let rt = Tensor::from_vec(r.to_vec(), y.shape(), &Device::Cpu)
        .unwrap()
        .to_dtype(y.dtype())
        .unwrap();
    calico_ops::with_ops_mode(mode, || (y * rt).unwrap().sum_all().unwrap().backward().unwrap())
}
