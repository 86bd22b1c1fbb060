//! Seeded randomness that does not depend on evaluation order or thread count.
//!
//! Every random stream is keyed by `(seed, domain, ids)`: a ChaCha8 generator seeded from a hash of the key,
//! so scenes, sweeps and tokens can be generated in parallel and in any order with identical results.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What a random stream or token is for (keeps streams of different purposes independent).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Domain {
    /// Static world of a location.
    World = 1,
    /// Road users of a scene.
    Traffic = 2,
    /// LiDAR range noise.
    LidarNoise = 3,
    /// Camera texture noise.
    Texture = 4,
    /// Map-expansion tokens.
    MapToken = 10,
    /// Scene, log, sample tokens.
    SceneToken = 11,
    /// sample_data and ego_pose tokens.
    DataToken = 12,
    /// Annotation and instance tokens.
    AnnotationToken = 13,
    /// Sensor, calibration, category, attribute, map tokens.
    MetaToken = 14,
}

/// splitmix64 finaliser: a bijective 64-bit mix.
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Hash of a key (seed, domain, ids).
pub fn key_hash(seed: u64, domain: Domain, ids: &[u64]) -> u64 {
    let mut h = mix64(seed ^ mix64(domain as u64));
    for &id in ids {
        h = mix64(h ^ id.wrapping_mul(0x2545_f491_4f6c_dd1d));
    }
    h
}

/// A ChaCha8 stream for one key.
pub fn rng_for(seed: u64, domain: Domain, ids: &[u64]) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(key_hash(seed, domain, ids))
}

/// A 32-character lowercase hex token drawn from the stream of one key.
pub fn token(seed: u64, domain: Domain, ids: &[u64]) -> String {
    let mut rng = rng_for(seed, domain, ids);
    let bytes: [u8; 16] = rng.random();
    let mut s = String::with_capacity(32);
    for b in bytes {
        s.push(char::from_digit(u32::from(b >> 4), 16).unwrap_or('0'));
        s.push(char::from_digit(u32::from(b & 15), 16).unwrap_or('0'));
    }
    s
}

/// A uniform number in `[0, 1)` from a 64-bit hash (for per-ray and per-texel noise).
pub fn unit_from_hash(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_hex_deterministic_and_distinct() {
        let a = token(7, Domain::SceneToken, &[1, 2]);
        assert_eq!(a.len(), 32);
        assert!(
            a.chars()
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
        );
        assert_eq!(a, token(7, Domain::SceneToken, &[1, 2]));
        assert_ne!(a, token(7, Domain::SceneToken, &[2, 1]));
        assert_ne!(a, token(8, Domain::SceneToken, &[1, 2]));
        assert_ne!(a, token(7, Domain::DataToken, &[1, 2]));
    }

    #[test]
    fn unit_from_hash_is_in_range() {
        for i in 0..1000u64 {
            let u = unit_from_hash(mix64(i));
            assert!((0.0..1.0).contains(&u));
        }
    }
}
