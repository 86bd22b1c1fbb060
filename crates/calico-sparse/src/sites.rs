//! The active sites of a sparse tensor: `(batch, d0, d1, d2)` coordinates on a `[d0, d1, d2]` grid, and the
//! hash map from a site to its row that rulebooks are built with.

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::sync::OnceLock;

use crate::{Error, Result};

/// A 64-bit mixer (the splitmix64 finaliser) for linear site keys: neighbouring sites differ in their low
/// bits only, which std's default SipHash handles too, but five times slower.
#[derive(Debug, Default, Clone, Copy)]
pub(crate) struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = self.0.rotate_left(8) ^ u64::from(b);
        }
    }

    fn write_u64(&mut self, v: u64) {
        self.0 = v;
    }
}

/// Linear site key -> row.
pub(crate) type SiteMap = HashMap<u64, u32, BuildHasherDefault<KeyHasher>>;

/// The active sites of a sparse tensor: one `(batch, d0, d1, d2)` coordinate per feature row, distinct, inside
/// `batch_size` and the spatial shape `[d0, d1, d2]`.
///
/// The three spatial axes are whatever the caller makes them: mmdet3d's `SparseEncoder` orders them
/// `(z, y, x)`, BEVFusion's voxeliser `(x, y, z)`; kernel, stride and padding follow the same order. Sites are
/// shared between tensors by `Arc` (a submanifold convolution's output has its input's sites), and a rulebook
/// cache recognises the sites it was built for by that `Arc`.
#[derive(Debug)]
pub struct Sites {
    coords: Vec<[i32; 4]>,
    shape: [usize; 3],
    batch_size: usize,
    map: OnceLock<SiteMap>,
}

impl Sites {
    /// Sites from coordinates in any order; an error names a site outside the grid or a repeated site.
    pub fn new(coords: Vec<[i32; 4]>, spatial_shape: [usize; 3], batch_size: usize) -> Result<Self> {
        check_grid(spatial_shape, batch_size, coords.len())?;
        for (row, &c) in coords.iter().enumerate() {
            let inside = c[0] >= 0
                && (c[0] as usize) < batch_size
                && (0..3).all(|a| c[a + 1] >= 0 && (c[a + 1] as usize) < spatial_shape[a]);
            if !inside {
                return Err(Error::SiteOutOfRange {
                    row,
                    coord: c,
                    shape: spatial_shape,
                    batch_size,
                });
            }
        }
        let sites = Sites {
            coords,
            shape: spatial_shape,
            batch_size,
            map: OnceLock::new(),
        };
        let mut map = SiteMap::with_capacity_and_hasher(sites.len(), Default::default());
        for (row, &c) in sites.coords.iter().enumerate() {
            if let Some(first) = map.insert(sites.key(c), row as u32) {
                return Err(Error::DuplicateSite {
                    first: first as usize,
                    second: row,
                    coord: c,
                });
            }
        }
        // A fresh `OnceLock` is empty, so the set cannot fail; the map is ready for the first rulebook.
        let _ = sites.map.set(map);
        Ok(sites)
    }

    /// Sites from strictly increasing linear keys (a strided convolution's output), already known to be valid.
    pub(crate) fn from_sorted_keys(
        keys: &[u64],
        spatial_shape: [usize; 3],
        batch_size: usize,
    ) -> Result<Self> {
        check_grid(spatial_shape, batch_size, keys.len())?;
        let [d0, d1, d2] = spatial_shape.map(|d| d as u64);
        let coords = keys
            .iter()
            .map(|&k| {
                let (rest, x2) = (k / d2, k % d2);
                let (rest, x1) = (rest / d1, rest % d1);
                let (b, x0) = (rest / d0, rest % d0);
                [b as i32, x0 as i32, x1 as i32, x2 as i32]
            })
            .collect();
        Ok(Sites {
            coords,
            shape: spatial_shape,
            batch_size,
            map: OnceLock::new(),
        })
    }

    /// The `(batch, d0, d1, d2)` coordinates, one per row.
    pub fn coords(&self) -> &[[i32; 4]] {
        &self.coords
    }

    /// The number of sites (rows).
    pub fn len(&self) -> usize {
        self.coords.len()
    }

    /// Whether there is no site.
    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    /// The spatial shape `[d0, d1, d2]`.
    pub fn spatial_shape(&self) -> [usize; 3] {
        self.shape
    }

    /// The batch size.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// The row of the site at `coord`, if it is active.
    pub fn row_of(&self, coord: [i32; 4]) -> Option<usize> {
        let inside = coord[0] >= 0
            && (coord[0] as usize) < self.batch_size
            && (0..3).all(|a| coord[a + 1] >= 0 && (coord[a + 1] as usize) < self.shape[a]);
        if !inside {
            return None;
        }
        self.map().get(&self.key(coord)).map(|&r| r as usize)
    }

    /// The linear key `((b·d0 + x0)·d1 + x1)·d2 + x2` of an in-range site: sorting by key sorts
    /// lexicographically by `(batch, d0, d1, d2)`.
    #[inline]
    pub(crate) fn key(&self, c: [i32; 4]) -> u64 {
        linear_key(self.shape, c)
    }

    /// The site -> row map (built on first use for sites that came out of a convolution).
    pub(crate) fn map(&self) -> &SiteMap {
        self.map.get_or_init(|| {
            let mut map = SiteMap::with_capacity_and_hasher(self.len(), Default::default());
            for (row, &c) in self.coords.iter().enumerate() {
                map.insert(self.key(c), row as u32);
            }
            map
        })
    }
}

/// The linear key of an in-range site on a grid of `shape`.
#[inline]
pub(crate) fn linear_key(shape: [usize; 3], c: [i32; 4]) -> u64 {
    let [d0, d1, d2] = shape.map(|d| d as u64);
    ((c[0] as u64 * d0 + c[1] as u64) * d1 + c[2] as u64) * d2 + c[3] as u64
}

/// Refuses grids whose keys would overflow 63 bits or whose rows would overflow `u32`.
fn check_grid(shape: [usize; 3], batch_size: usize, rows: usize) -> Result<()> {
    let cells = shape
        .iter()
        .try_fold(batch_size as u64, |acc, &d| acc.checked_mul(d as u64));
    let coords_fit = shape.iter().all(|&d| d <= i32::MAX as usize) && batch_size <= i32::MAX as usize;
    match cells {
        Some(n) if n < (1 << 63) && rows < u32::MAX as usize && coords_fit => Ok(()),
        _ => Err(Error::GridTooLarge {
            shape,
            batch_size,
            rows,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sites_are_checked_and_found() {
        let s = Sites::new(vec![[0, 1, 2, 3], [1, 0, 0, 0]], [2, 3, 4], 2).unwrap();
        assert_eq!(s.row_of([1, 0, 0, 0]), Some(1));
        assert_eq!(s.row_of([0, 1, 2, 3]), Some(0));
        assert_eq!(s.row_of([0, 0, 0, 0]), None);
        assert_eq!(s.row_of([0, 2, 0, 0]), None);
        let out = Sites::new(vec![[0, 2, 0, 0]], [2, 3, 4], 1).unwrap_err();
        assert!(matches!(out, Error::SiteOutOfRange { row: 0, .. }), "{out}");
        let batch = Sites::new(vec![[1, 0, 0, 0]], [2, 3, 4], 1).unwrap_err();
        assert!(matches!(batch, Error::SiteOutOfRange { .. }));
        let dup = Sites::new(vec![[0, 1, 1, 1], [0, 0, 0, 0], [0, 1, 1, 1]], [2, 3, 4], 1).unwrap_err();
        assert!(
            matches!(
                dup,
                Error::DuplicateSite {
                    first: 0,
                    second: 2,
                    ..
                }
            ),
            "{dup}"
        );
        assert!(matches!(
            Sites::new(vec![], [1 << 30, 1 << 30, 1 << 30], 8),
            Err(Error::GridTooLarge { .. })
        ));
    }

    #[test]
    fn keys_sort_lexicographically_and_decode() {
        let shape = [3, 4, 5];
        let coords = [[0, 2, 3, 4], [1, 0, 0, 0], [0, 0, 1, 0], [1, 2, 0, 3]];
        let mut keys: Vec<u64> = coords.iter().map(|&c| linear_key(shape, c)).collect();
        keys.sort_unstable();
        let s = Sites::from_sorted_keys(&keys, shape, 2).unwrap();
        let mut want = coords.to_vec();
        want.sort_unstable();
        assert_eq!(s.coords(), &want[..]);
        assert_eq!(s.row_of([1, 2, 0, 3]), Some(3));
    }
}
