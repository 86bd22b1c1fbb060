//! The data order of a run: seeded keyframe permutations per epoch and a generator per batch, both pure
//! functions of `(seed, tags, epoch, batch index)`, so a batch never depends on the batches before it.

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::error::{Error, Result};

/// SplitMix64 mixing of a seed with tags: independent streams per `(stage, epoch, batch, ...)`.
pub fn derive_seed(seed: u64, tags: &[u64]) -> u64 {
    let mut h = seed ^ 0x5851_f42d_4c95_7f2d;
    for &t in tags {
        h = splitmix(h ^ splitmix(t.wrapping_add(0x9e37_79b9_7f4a_7c15)));
    }
    h
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The keyframe order of `epoch`: the permutation of `0..n` drawn from `derive_seed(seed, tags ++ [epoch])`.
pub fn epoch_order(seed: u64, tags: &[u64], epoch: u64, n: usize) -> Vec<usize> {
    let mut path = tags.to_vec();
    path.push(epoch);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(derive_seed(seed, &path)));
    order
}

/// The generator of batch `index` of `epoch`: ChaCha8 keyed by `derive_seed(seed, tags)`, stream = epoch,
/// positioned at `index << 40` words (room for 2^40 words per batch). Checkpoints store its position, so a
/// resumed run can check that it continues the same data order.
pub fn batch_rng(seed: u64, tags: &[u64], epoch: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, tags));
    rng.set_stream(epoch);
    rng.set_word_pos(u128::from(index) << 40);
    rng
}

/// Batches per epoch of `n` keyframes (the last incomplete batch is dropped); an error when not one batch fits.
pub fn steps_per_epoch(n: usize, batch_size: usize) -> Result<u64> {
    let steps = n / batch_size.max(1);
    if steps == 0 {
        return Err(Error::InvalidArgument(format!(
            "batch size {batch_size} is larger than the {n} keyframes of the dataset"
        )));
    }
    Ok(steps as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn orders_are_permutations_that_change_with_every_input() {
        let a = epoch_order(7, &[1], 0, 50);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(7, &[1], 0, 50));
        assert_ne!(a, epoch_order(8, &[1], 0, 50));
        assert_ne!(a, epoch_order(7, &[2], 0, 50));
        assert_ne!(a, epoch_order(7, &[1], 1, 50));
    }

    #[test]
    fn batch_generators_are_independent_of_each_other() {
        let draw = |epoch, index| batch_rng(3, &[9], epoch, index).random::<u64>();
        assert_eq!(draw(0, 5), draw(0, 5));
        assert_ne!(draw(0, 5), draw(0, 6));
        assert_ne!(draw(0, 5), draw(1, 5));
        assert_ne!(
            batch_rng(3, &[9], 0, 0).random::<u64>(),
            batch_rng(3, &[10], 0, 0).random::<u64>()
        );
    }

    #[test]
    fn steps_per_epoch_drops_the_last_partial_batch_and_refuses_none() {
        assert_eq!(steps_per_epoch(9, 2).ok(), Some(4));
        assert!(steps_per_epoch(1, 2).is_err());
    }
}
