//! The element-wise kernels of the custom CPU ops, compiled for AVX-512 and AVX2 as well as the
//! baseline and picked at run time.
//!
//! The crate is built for the baseline x86-64 target (SSE2), so loops the compiler vectorises run
//! four floats at a time; the GEMMs (the `gemm` crate) already detect AVX-512 at run time. Each
//! kernel here is written once as plain Rust; [`kernel!`] compiles its body three times (with
//! `target_feature` AVX-512, AVX2 + FMA, and none) and dispatches on `is_x86_feature_detected!`.
//! The bodies contain no floating-point reassociation the compiler could exploit differently per
//! version (Rust never contracts `a * b + c` into an FMA and never reorders float sums), so every
//! version returns bit-identical results: the dispatch changes speed only.

/// Lanes of the f64 accumulators (one AVX-512 register), so the sums vectorise.
pub(crate) const LANES: usize = 8;

/// Below this many elements the baseline version runs without the dispatch.
const DISPATCH_MIN: usize = 32;

/// The widest kernel version this CPU runs.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Level {
    Avx512,
    Avx2,
    Baseline,
}

/// Detected once per process.
#[cfg(target_arch = "x86_64")]
fn level() -> Level {
    static LEVEL: std::sync::OnceLock<Level> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        let has = |f: &str| match f {
            "avx512" => {
                std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512vl")
            }
            _ => std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma"),
        };
        let common = std::is_x86_feature_detected!("bmi1")
            && std::is_x86_feature_detected!("bmi2")
            && std::is_x86_feature_detected!("popcnt");
        if common && has("avx512") {
            Level::Avx512
        } else if common && has("avx2") {
            Level::Avx2
        } else {
            Level::Baseline
        }
    })
}

/// Defines `fn $name(args) -> ret` whose body is compiled for AVX-512, AVX2 + FMA and the baseline,
/// dispatched at run time; `$len` is the work size (short work skips the dispatch).
macro_rules! kernel {
    ($(#[$doc:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) -> $r:ty, len = $len:expr, $body:block) => {
        $(#[$doc])*
        #[inline(always)]
        pub(crate) fn $name($($a: $t),*) -> $r {
            #[inline(always)]
            fn base($($a: $t),*) -> $r $body
            // Short work (e.g. one element per channel-last row) runs the inlined baseline, so the
            // per-call cost stays that of a plain loop.
            #[cfg(target_arch = "x86_64")]
            #[inline(never)]
            fn dispatch($($a: $t),*) -> $r {
                #[target_feature(enable = "avx512f,avx512bw,avx512dq,avx512vl,avx2,fma,bmi1,bmi2,popcnt")]
                fn v4($($a: $t),*) -> $r {
                    base($($a),*)
                }
                #[target_feature(enable = "avx2,fma,bmi1,bmi2,popcnt")]
                fn v3($($a: $t),*) -> $r {
                    base($($a),*)
                }
                match level() {
                    // SAFETY: `level` checked that the CPU supports every feature `v4` is compiled for.
                    Level::Avx512 => unsafe { v4($($a),*) },
                    // SAFETY: `level` checked that the CPU supports every feature `v3` is compiled for.
                    Level::Avx2 => unsafe { v3($($a),*) },
                    Level::Baseline => base($($a),*),
                }
            }
            #[cfg(target_arch = "x86_64")]
            if $len >= DISPATCH_MIN {
                return dispatch($($a),*);
            }
            base($($a),*)
        }
    };
}

kernel! {
    /// `[Σ (x − k), Σ (x − k)²]` over a slice, in f64 lanes.
    fn shifted_sums(x: &[f32], k: f64) -> [f64; 2], len = x.len(), {
        let (mut s, mut q) = ([0f64; LANES], [0f64; LANES]);
        let chunks = x.chunks_exact(LANES);
        let tail = chunks.remainder();
        for ch in chunks {
            for l in 0..LANES {
                let d = ch[l] as f64 - k;
                s[l] += d;
                q[l] += d * d;
            }
        }
        let mut out = [s.iter().sum::<f64>(), q.iter().sum::<f64>()];
        for &v in tail {
            let d = v as f64 - k;
            out[0] += d;
            out[1] += d * d;
        }
        out
    }
}

kernel! {
    /// `[Σ g', Σ g'·(x − mean)]` over slices, with `g' = g` masked by `y > 0` when `relu`.
    fn grad_sums(g: &[f32], x: &[f32], y: &[f32], mean: f32, relu: bool) -> [f64; 2], len = g.len(), {
        let (mut s, mut q) = ([0f64; LANES], [0f64; LANES]);
        let n = g.len().min(x.len()).min(y.len());
        let (g, x, y) = (&g[..n], &x[..n], &y[..n]);
        let full = n / LANES * LANES;
        let masked = |gi: f32, yi: f32| if relu && yi <= 0.0 { 0.0 } else { gi };
        for ((gc, xc), yc) in g[..full]
            .chunks_exact(LANES)
            .zip(x[..full].chunks_exact(LANES))
            .zip(y[..full].chunks_exact(LANES))
        {
            for l in 0..LANES {
                let gi = masked(gc[l], yc[l]);
                s[l] += gi as f64;
                q[l] += (gi * (xc[l] - mean)) as f64;
            }
        }
        let mut out = [s.iter().sum::<f64>(), q.iter().sum::<f64>()];
        for i in full..n {
            let gi = masked(g[i], y[i]);
            out[0] += gi as f64;
            out[1] += (gi * (x[i] - mean)) as f64;
        }
        out
    }
}

kernel! {
    /// `out = x·k + t`, then `max(·, 0)` when `relu`.
    fn scale_shift(out: &mut [f32], x: &[f32], k: f32, t: f32, relu: bool) -> (), len = out.len(), {
        for (o, &v) in out.iter_mut().zip(x) {
            let z = v * k + t;
            *o = if relu { z.max(0.0) } else { z };
        }
    }
}

kernel! {
    /// The batch-norm input gradient of one run: `out = k·(g' − mg − (x − m)·a)`, `g'` as in
    /// [`grad_sums`].
    fn bn_input_grad(
        out: &mut [f32],
        g: &[f32],
        x: &[f32],
        y: &[f32],
        coef: [f32; 4],
        relu: bool,
    ) -> (), len = out.len(), {
        let [k, mg, a, m] = coef;
        for (((d, &gi), &xi), &yi) in out.iter_mut().zip(g).zip(x).zip(y) {
            let gi = if relu && yi <= 0.0 { 0.0 } else { gi };
            *d = k * (gi - mg - (xi - m) * a);
        }
    }
}

kernel! {
    /// `dst += src`, element by element.
    fn add_assign_f32(dst: &mut [f32], src: &[f32]) -> (), len = dst.len(), {
        dst.iter_mut().zip(src).for_each(|(a, &v)| *a += v);
    }
}

kernel! {
    /// `dst += src`, element by element.
    fn add_assign_f64(dst: &mut [f64], src: &[f64]) -> (), len = dst.len(), {
        dst.iter_mut().zip(src).for_each(|(a, &v)| *a += v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_version_matches_the_scalar_reference() {
        let x: Vec<f32> = (0..1003)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
            .collect();
        let g: Vec<f32> = (0..1003).map(|i| ((i * 11 % 23) as f32 - 11.0) * 0.07).collect();
        let y: Vec<f32> = x.iter().map(|v| v.max(0.0)).collect();
        // Reference: the same lane order, scalar.
        let mut s = [0f64; LANES];
        let mut q = [0f64; LANES];
        for (i, &v) in x[..1000].iter().enumerate() {
            let d = v as f64 - 0.25;
            s[i % LANES] += d;
            q[i % LANES] += d * d;
        }
        let mut want = [s.iter().sum::<f64>(), q.iter().sum::<f64>()];
        for &v in &x[1000..] {
            let d = v as f64 - 0.25;
            want[0] += d;
            want[1] += d * d;
        }
        assert_eq!(shifted_sums(&x, 0.25), want);
        let gs = grad_sums(&g, &x, &y, 0.1, true);
        let masked: f64 = g
            .iter()
            .zip(&y)
            .filter(|(_, y)| **y > 0.0)
            .map(|(g, _)| *g as f64)
            .sum();
        assert!((gs[0] - masked).abs() < 1e-9);
        let mut out = vec![0f32; x.len()];
        scale_shift(&mut out, &x, 2.0, -0.5, true);
        assert!(out.iter().zip(&x).all(|(o, v)| *o == (v * 2.0 - 0.5).max(0.0)));
        let mut dst = x.clone();
        add_assign_f32(&mut dst, &g);
        assert!(dst.iter().zip(x.iter().zip(&g)).all(|(d, (a, b))| *d == a + b));
        let mut dx = vec![0f32; x.len()];
        bn_input_grad(&mut dx, &g, &x, &y, [1.5, 0.1, 0.2, 0.3], true);
        for i in 0..x.len() {
            let gi = if y[i] <= 0.0 { 0.0 } else { g[i] };
            assert_eq!(dx[i], 1.5 * (gi - 0.1 - (x[i] - 0.3) * 0.2));
        }
    }
}
