//! Test support (cargo feature `testing`, for dev-dependencies only): runs one computation under each
//! [`OpsMode`] and compares its scalar loss and the gradient of every variable, so that a test of a fused op,
//! a loss or a whole training step states in one line that the generic path (what a GPU runs) trains the
//! same network as the fused CPU kernels.
//!
//! A whole training step is another matter: its discrete choices (a max over near-equal values, a ReLU at
//! zero, top-k queries, a matching) flip under rounding, so even the fused path alone moves some gradients
//! by far more than 1e-4 when every weight changes by one f32 rounding. [`rounding_floor`] measures that
//! sensitivity (the fused gradients after a seeded relative perturbation of every variable), and
//! [`ModeComparison::check_with_floor`] lets each gradient differ by at most `tol` or a multiple of its own
//! floor, so a real fault (an O(1) error in any gradient that rounding does not already scramble) still
//! fails.
//!
//! # Example
//! ```
//! use calico_ops::testing::compare_modes;
//! use candle_core::{Device, Tensor, Var};
//!
//! let w = Var::from_tensor(&Tensor::new(&[1f32, -2.0, 3.0], &Device::Cpu)?)?;
//! let vars = vec![("w".to_string(), w.clone())];
//! let cmp = compare_modes(&vars, || w.as_tensor().sqr()?.sum_all())?;
//! assert!(cmp.check(1e-6).is_ok());
//! assert!(cmp.without_gradient().is_empty());
//! # Ok::<(), candle_core::Error>(())
//! ```

use candle_core::{DType, Tensor, Var};

use crate::{OpsMode, with_ops_mode};

/// The loss and the gradient of each variable from one run.
#[derive(Debug, Clone)]
pub struct ModeRun {
    /// The scalar loss, as f64.
    pub loss: f64,
    /// The gradient of each variable (in the order given), flattened to f64; `None` when it got none.
    pub grads: Vec<Option<Vec<f64>>>,
}

/// Runs `f` (which returns a scalar loss) with `mode` in force on this thread, then its backward pass.
pub fn run_in_mode<E, F>(mode: OpsMode, vars: &[(String, Var)], f: F) -> Result<ModeRun, E>
where
    E: From<candle_core::Error>,
    F: FnOnce() -> Result<Tensor, E>,
{
    with_ops_mode(mode, || {
        let loss = f()?;
        let value = loss.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
        let grads = loss.backward()?;
        let grads = vars
            .iter()
            .map(|(_, v)| {
                grads
                    .get(v.as_tensor())
                    .map(|g| g.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>())
                    .transpose()
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(ModeRun {
            loss: value.iter().sum(),
            grads,
        })
    })
}

/// The same computation run fused and generic.
#[derive(Debug, Clone)]
pub struct ModeComparison {
    /// Variable names, in the order of the gradients.
    pub names: Vec<String>,
    /// The run with [`OpsMode::Fused`].
    pub fused: ModeRun,
    /// The run with [`OpsMode::Generic`].
    pub generic: ModeRun,
}

/// `max |a − b| / max |a|` (0 when both are all zero; infinite when only `b` is non-zero, or the lengths differ).
pub fn max_rel_err(a: &[f64], b: &[f64]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    let scale = a.iter().fold(0f64, |m, v| m.max(v.abs()));
    let diff = a.iter().zip(b).fold(0f64, |m, (x, y)| m.max((x - y).abs()));
    if diff == 0.0 {
        0.0
    } else if diff.is_nan() || scale == 0.0 {
        f64::INFINITY
    } else {
        diff / scale
    }
}

/// Whether `e` is above `bound` or not a number.
fn exceeds(e: f64, bound: f64) -> bool {
    e.is_nan() || e > bound
}

/// [`max_rel_err`] of two optional gradients: infinite when only one exists, 0 when neither does.
fn grad_rel_err(a: &Option<Vec<f64>>, b: &Option<Vec<f64>>) -> f64 {
    match (a, b) {
        (Some(a), Some(b)) => max_rel_err(a, b),
        (None, None) => 0.0,
        _ => f64::INFINITY,
    }
}

impl ModeComparison {
    /// Relative error of the generic loss against the fused one.
    pub fn loss_rel_err(&self) -> f64 {
        max_rel_err(&[self.fused.loss], &[self.generic.loss])
    }

    /// Per variable, the relative error of its generic gradient against the fused one (infinite when only one
    /// run gave it a gradient; 0 when neither did).
    pub fn grad_rel_errs(&self) -> Vec<(String, f64)> {
        self.names
            .iter()
            .zip(self.fused.grads.iter().zip(&self.generic.grads))
            .map(|(n, (a, b))| (n.clone(), grad_rel_err(a, b)))
            .collect()
    }

    /// The variables whose gradient is missing or identically zero in either run.
    pub fn without_gradient(&self) -> Vec<String> {
        let zero = |g: &Option<Vec<f64>>| g.as_ref().is_none_or(|g| g.iter().all(|v| *v == 0.0));
        self.names
            .iter()
            .zip(self.fused.grads.iter().zip(&self.generic.grads))
            .filter(|(_, (a, b))| zero(a) || zero(b))
            .map(|(n, _)| n.clone())
            .collect()
    }

    /// `Ok` when the loss and every gradient agree to `tol` (relative); else a message naming the worst one.
    pub fn check(&self, tol: f64) -> Result<(), String> {
        let le = self.loss_rel_err();
        if exceeds(le, tol) {
            return Err(format!(
                "loss: fused {} vs generic {} (relative error {le:e} > {tol:e})",
                self.fused.loss, self.generic.loss
            ));
        }
        let worst = self
            .grad_rel_errs()
            .into_iter()
            .fold(None::<(String, f64)>, |w, (n, e)| match w {
                Some((_, we)) if !exceeds(e, we) => w,
                _ => Some((n, e)),
            });
        match worst {
            Some((n, e)) if exceeds(e, tol) => Err(format!(
                "gradient of {n}: relative error {e:e} > {tol:e} ({} variables compared)",
                self.names.len()
            )),
            _ => Ok(()),
        }
    }
}

impl ModeComparison {
    /// `Ok` when the loss agrees to `tol` and each gradient to `max(tol, factor · floor[i])` (relative), with
    /// `floor` from [`rounding_floor`] in the order of the variables; else a message naming the worst excess.
    pub fn check_with_floor(&self, tol: f64, floor: &[f64], factor: f64) -> Result<(), String> {
        let le = self.loss_rel_err();
        if exceeds(le, tol) {
            return Err(format!(
                "loss: fused {} vs generic {} (relative error {le:e} > {tol:e})",
                self.fused.loss, self.generic.loss
            ));
        }
        if floor.len() != self.names.len() {
            return Err(format!(
                "{} floors for {} variables",
                floor.len(),
                self.names.len()
            ));
        }
        let mut worst: Option<(String, f64, f64)> = None;
        for ((n, e), f) in self.grad_rel_errs().into_iter().zip(floor) {
            let bound = tol.max(factor * f);
            let excess = e / bound;
            if exceeds(excess, 1.0) && worst.as_ref().is_none_or(|w| exceeds(excess, w.1 / w.2)) {
                worst = Some((n, e, bound));
            }
        }
        match worst {
            Some((n, e, bound)) => Err(format!(
                "gradient of {n}: relative error {e:e} > {bound:e} (tol {tol:e}, {factor} x its rounding floor)"
            )),
            None => Ok(()),
        }
    }
}

/// Per variable, the largest relative change of its fused-mode gradient (against `base`, a fused run of `f`
/// on the unperturbed variables) when every variable is multiplied by `1 + rel · u`, `u` uniform in [-1, 1)
/// from each of `seeds`; the variables are restored afterwards. With `rel` at f32 rounding (1e-7) this is the
/// spread any two correct f32 implementations may show.
pub fn rounding_floor<E, F>(
    vars: &[(String, Var)],
    base: &ModeRun,
    rel: f64,
    seeds: &[u64],
    f: F,
) -> Result<Vec<f64>, E>
where
    E: From<candle_core::Error>,
    F: Fn() -> Result<Tensor, E>,
{
    let saved: Vec<Tensor> = vars
        .iter()
        .map(|(_, v)| v.as_tensor().copy())
        .collect::<candle_core::Result<_>>()?;
    let mut floor = vec![0f64; vars.len()];
    for &seed in seeds {
        let run = perturb(vars, rel, seed)
            .map_err(E::from)
            .and_then(|()| run_in_mode(OpsMode::Fused, vars, &f));
        for ((_, v), t) in vars.iter().zip(&saved) {
            v.set(t)?;
        }
        for (fl, (a, b)) in floor.iter_mut().zip(base.grads.iter().zip(&run?.grads)) {
            *fl = fl.max(grad_rel_err(a, b));
        }
    }
    Ok(floor)
}

/// Multiplies every variable by `1 + rel · u`, `u` uniform in [-1, 1) from a splitmix64 stream of `seed`.
fn perturb(vars: &[(String, Var)], rel: f64, seed: u64) -> candle_core::Result<()> {
    let mut state = seed;
    let mut next = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    for (_, v) in vars {
        let t = v.as_tensor();
        let factor: Vec<f64> = (0..t.elem_count()).map(|_| 1.0 + rel * next()).collect();
        let factor = Tensor::from_vec(factor, t.shape(), t.device())?.to_dtype(t.dtype())?;
        v.set(&(t * factor)?)?;
    }
    Ok(())
}

/// Runs `f` once with [`OpsMode::Fused`] and once with [`OpsMode::Generic`] (each run builds its graph afresh
/// and calls `backward`) and returns both results.
pub fn compare_modes<E, F>(vars: &[(String, Var)], f: F) -> Result<ModeComparison, E>
where
    E: From<candle_core::Error>,
    F: Fn() -> Result<Tensor, E>,
{
    let fused = run_in_mode(OpsMode::Fused, vars, &f)?;
    let generic = run_in_mode(OpsMode::Generic, vars, &f)?;
    Ok(ModeComparison {
        names: vars.iter().map(|(n, _)| n.clone()).collect(),
        fused,
        generic,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_mode_dependent_computation_is_caught() {
        let w = Var::from_tensor(&Tensor::new(&[1f64, 2.0], &Device::Cpu).unwrap()).unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        // Squares in fused mode, cubes in generic mode: both the loss and the gradient differ.
        let cmp = compare_modes(&vars, || {
            let p = if crate::ops_mode() == OpsMode::Fused {
                2.0
            } else {
                3.0
            };
            w.as_tensor().powf(p)?.sum_all()
        })
        .unwrap();
        assert_eq!(cmp.fused.loss, 5.0);
        assert_eq!(cmp.generic.loss, 9.0);
        assert!(cmp.check(1e-3).unwrap_err().starts_with("loss"));
        // Same loss, different gradient.
        let cmp = compare_modes(&vars, || {
            let t = w.as_tensor();
            if crate::ops_mode() == OpsMode::Fused {
                t.sum_all()
            } else {
                (t.detach() + (t - t.detach())?.affine(2.0, 0.0)?)?.sum_all()
            }
        })
        .unwrap();
        assert_eq!(cmp.loss_rel_err(), 0.0);
        assert!(cmp.check(1e-3).unwrap_err().starts_with("gradient of w"));
    }

    #[test]
    fn missing_gradients_are_reported() {
        let w = Var::from_tensor(&Tensor::new(&[1f32], &Device::Cpu).unwrap()).unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        let cmp = compare_modes(&vars, || {
            if crate::ops_mode() == OpsMode::Fused {
                w.as_tensor().sum_all()
            } else {
                w.as_tensor().detach().sum_all()
            }
        })
        .unwrap();
        assert_eq!(cmp.without_gradient(), vec!["w".to_string()]);
        assert!(cmp.check(1.0).is_err());
    }

    #[test]
    fn the_rounding_floor_scales_with_the_perturbation_and_bounds_the_check() {
        let w = Var::from_tensor(&Tensor::new(&[1f64, -2.0, 0.5], &Device::Cpu).unwrap()).unwrap();
        let vars = vec![("w".to_string(), w.clone())];
        let cube = || w.as_tensor().powf(3.0)?.sum_all();
        let base = run_in_mode(OpsMode::Fused, &vars, cube).unwrap();
        let floor = rounding_floor(&vars, &base, 1e-3, &[1, 2], cube).unwrap();
        // d/dw w³ = 3w²: a relative change of at most 1e-3 in w moves it by at most about 2e-3.
        assert!(floor[0] > 1e-5 && floor[0] < 2.1e-3, "{floor:?}");
        assert_eq!(
            w.as_tensor().to_vec1::<f64>().unwrap(),
            vec![1.0, -2.0, 0.5],
            "restored"
        );
        // A generic path whose gradient is 1 % off: beyond twice this floor (at most ~4e-3), within ten times
        // a floor of 2e-3, and refused when the floors do not match the variables.
        let cmp = compare_modes(&vars, || {
            let p = w.as_tensor().powf(3.0)?.sum_all()?;
            if crate::ops_mode() == OpsMode::Fused {
                Ok(p)
            } else {
                p.detach() + (w.as_tensor().powf(3.0)?.sum_all()? - &p.detach())?.affine(1.01, 0.0)
            }
        })
        .unwrap();
        assert!(
            cmp.check_with_floor(1e-6, &floor, 2.0)
                .unwrap_err()
                .starts_with("gradient of w")
        );
        assert!(cmp.check_with_floor(1e-6, &[2e-3], 10.0).is_ok());
        assert!(cmp.check_with_floor(1e-6, &[], 10.0).is_err());
    }

    #[test]
    fn relative_error_edge_cases() {
        assert_eq!(max_rel_err(&[0.0], &[0.0]), 0.0);
        assert_eq!(max_rel_err(&[0.0], &[1.0]), f64::INFINITY);
        assert_eq!(max_rel_err(&[1.0, 2.0], &[1.0]), f64::INFINITY);
        assert!((max_rel_err(&[2.0, -4.0], &[2.0, -4.004]) - 1e-3).abs() < 1e-12);
    }
}
