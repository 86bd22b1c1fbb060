//! Stochastic depth ("drop path"): zero whole samples of a residual branch during training.

use std::sync::Mutex;

use candle_core::Tensor;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{Error, Result};

/// Drops each sample of a residual branch with probability `prob` in training and rescales the kept
/// ones by `1 / (1 - prob)` (timm's `DropPath`); the identity in evaluation or when `prob == 0`.
///
/// The per-sample masks come from a `ChaCha8Rng` seeded at construction, so a run is reproducible
/// given the seed and the call order.
#[derive(Debug)]
pub struct DropPath {
    prob: f64,
    rng: Mutex<ChaCha8Rng>,
}

impl DropPath {
    /// Creates the layer; `prob` must lie in `[0, 1)`.
    pub fn new(prob: f64, seed: u64) -> Result<Self> {
        if !(0.0..1.0).contains(&prob) {
            return Err(Error::InvalidArgument(format!(
                "drop path probability {prob} not in [0, 1)"
            )));
        }
        Ok(Self {
            prob,
            rng: Mutex::new(ChaCha8Rng::seed_from_u64(seed)),
        })
    }

    /// The drop probability.
    pub fn prob(&self) -> f64 {
        self.prob
    }

    /// Applies the per-sample mask in training.
    ///
    /// # Shapes
    /// `x: (b, ..)` -> same shape
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train || self.prob == 0.0 {
            return Ok(x.clone());
        }
        let b = x.dim(0)?;
        let keep = 1.0 - self.prob;
        let mask: Vec<f32> = {
            let mut rng = self.rng.lock().map_err(|_| Error::Poisoned {
                what: "drop path rng",
            })?;
            (0..b)
                .map(|_| {
                    if rng.random::<f64>() < keep {
                        (1.0 / keep) as f32
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        let mut shape = vec![1usize; x.rank()];
        shape[0] = b;
        let mask = Tensor::from_vec(mask, shape, x.device())?.to_dtype(x.dtype())?;
        Ok(x.broadcast_mul(&mask)?)
    }
}
