//! Read-only views of point clouds: slices of `[f32; 3]`, of `nalgebra::Point3<f32>`, or a strided view over
//! a flat float buffer such as the 5-float `.pcd.bin` layout (x, y, z, intensity, ring).

use nalgebra::Point3;

use crate::{Error, Result};

/// A read-only, indexable set of 3-D points (x, y, z in metres).
///
/// Implemented for `[[f32; 3]]`, `[Point3<f32>]`, `Vec`s of both and [`StridedPoints`].
pub trait Points: Sync {
    /// Number of points.
    fn len(&self) -> usize;
    /// Whether there are no points.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The coordinates of point `i` (`i < len()`).
    fn xyz(&self, i: usize) -> [f32; 3];
}

impl Points for [[f32; 3]] {
    fn len(&self) -> usize {
        <[[f32; 3]]>::len(self)
    }
    #[inline]
    fn xyz(&self, i: usize) -> [f32; 3] {
        self[i]
    }
}

impl Points for Vec<[f32; 3]> {
    fn len(&self) -> usize {
        self.as_slice().len()
    }
    #[inline]
    fn xyz(&self, i: usize) -> [f32; 3] {
        self[i]
    }
}

impl Points for [Point3<f32>] {
    fn len(&self) -> usize {
        <[Point3<f32>]>::len(self)
    }
    #[inline]
    fn xyz(&self, i: usize) -> [f32; 3] {
        let p = &self[i];
        [p.x, p.y, p.z]
    }
}

impl Points for Vec<Point3<f32>> {
    fn len(&self) -> usize {
        self.as_slice().len()
    }
    #[inline]
    fn xyz(&self, i: usize) -> [f32; 3] {
        self.as_slice().xyz(i)
    }
}

/// Points stored as consecutive groups of `stride` floats, the first three being x, y, z.
///
/// `StridedPoints::new(&buf, 5)` views a nuScenes `.pcd.bin` buffer without copying it.
#[derive(Debug, Clone, Copy)]
pub struct StridedPoints<'a> {
    data: &'a [f32],
    stride: usize,
}

impl<'a> StridedPoints<'a> {
    /// Views `data` as points of `stride` floats each (`stride >= 3`, `data.len()` a multiple of it).
    pub fn new(data: &'a [f32], stride: usize) -> Result<Self> {
        if stride < 3 {
            return Err(Error::invalid(
                "stride",
                format!("{stride} is below 3 floats per point"),
            ));
        }
        if !data.len().is_multiple_of(stride) {
            return Err(Error::RaggedBuffer {
                len: data.len(),
                stride,
            });
        }
        Ok(Self { data, stride })
    }

    /// Floats per point.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The underlying buffer.
    pub fn data(&self) -> &'a [f32] {
        self.data
    }
}

impl Points for StridedPoints<'_> {
    fn len(&self) -> usize {
        self.data.len() / self.stride
    }
    #[inline]
    fn xyz(&self, i: usize) -> [f32; 3] {
        let o = i * self.stride;
        [self.data[o], self.data[o + 1], self.data[o + 2]]
    }
}

/// Returns the index of the first point with a NaN or infinite coordinate as an error.
pub(crate) fn check_finite<P: Points + ?Sized>(points: &P) -> Result<()> {
    for i in 0..points.len() {
        let p = points.xyz(i);
        for v in p {
            if !v.is_finite() {
                return Err(Error::NonFinitePoint { index: i, value: v });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_view_reads_xyz() {
        let buf = [1.0, 2.0, 3.0, 9.0, 0.0, 4.0, 5.0, 6.0, 9.0, 1.0];
        let v = StridedPoints::new(&buf, 5).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v.xyz(1), [4.0, 5.0, 6.0]);
        assert!(matches!(
            StridedPoints::new(&buf[..9], 5),
            Err(Error::RaggedBuffer { len: 9, stride: 5 })
        ));
        assert!(StridedPoints::new(&buf, 2).is_err());
    }

    #[test]
    fn point3_slice_matches_arrays() {
        let pts = vec![Point3::new(1.0f32, 2.0, 3.0)];
        assert_eq!(pts.xyz(0), [1.0, 2.0, 3.0]);
        assert!(check_finite(&vec![[0.0f32, f32::NAN, 0.0]]).is_err());
    }
}
