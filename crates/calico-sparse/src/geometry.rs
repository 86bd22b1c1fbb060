//! The geometry of a sparse convolution: kernel, stride, padding and dilation per spatial axis, and which
//! output sites it has (spconv 2.x's definitions).

use crate::{Error, Result};

/// The widest kernel along one axis.
pub const MAX_KERNEL: usize = 64;

/// Which output sites a convolution has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConvKind {
    /// Submanifold: the output sites are the input sites (stride 1, the kernel centred on each site).
    Submanifold,
    /// Regular (strided): every site that some active input reaches through some kernel offset.
    Strided,
}

/// Kernel size, stride, padding and dilation per spatial axis `[d0, d1, d2]`.
///
/// Output site `o` of kernel offset `r` (per axis) reads input site `o·stride − padding + r·dilation`, as a
/// dense correlation (PyTorch's `conv3d`) does. The offsets are numbered row-major,
/// `k = (r0·k1 + r1)·k2 + r2`: the order of spconv's kernel axes and of this crate's weight layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ConvGeometry {
    kind: ConvKind,
    kernel: [usize; 3],
    stride: [usize; 3],
    padding: [usize; 3],
    dilation: [usize; 3],
}

impl ConvGeometry {
    /// A submanifold convolution (odd kernel sizes, as spconv requires; padding `(k / 2)·dilation`).
    pub fn submanifold(kernel: [usize; 3], dilation: [usize; 3]) -> Result<Self> {
        if kernel.iter().any(|&k| k % 2 == 0) {
            return Err(Error::Geometry(format!(
                "a submanifold kernel must be odd on every axis, got {kernel:?}"
            )));
        }
        Self::checked(ConvGeometry {
            kind: ConvKind::Submanifold,
            kernel,
            stride: [1; 3],
            padding: [0, 1, 2].map(|a| kernel[a] / 2 * dilation[a]),
            dilation,
        })
    }

    /// A regular convolution with the output sites of spconv's `SparseConv3d`.
    pub fn strided(
        kernel: [usize; 3],
        stride: [usize; 3],
        padding: [usize; 3],
        dilation: [usize; 3],
    ) -> Result<Self> {
        Self::checked(ConvGeometry {
            kind: ConvKind::Strided,
            kernel,
            stride,
            padding,
            dilation,
        })
    }

    fn checked(g: ConvGeometry) -> Result<Self> {
        let zero = |v: [usize; 3]| v.contains(&0);
        if zero(g.kernel) || zero(g.stride) || zero(g.dilation) {
            return Err(Error::Geometry(format!(
                "kernel {:?}, stride {:?} and dilation {:?} must be positive",
                g.kernel, g.stride, g.dilation
            )));
        }
        let big = [g.stride, g.padding, g.dilation]
            .iter()
            .flatten()
            .any(|&v| v > 1 << 16);
        if big || g.kernel.iter().any(|&k| k > MAX_KERNEL) {
            return Err(Error::Geometry(format!(
                "kernel sizes above {MAX_KERNEL} or other sizes above 65536 in {g:?}"
            )));
        }
        Ok(g)
    }

    /// Submanifold or strided.
    pub fn kind(&self) -> ConvKind {
        self.kind
    }

    /// Kernel size per axis.
    pub fn kernel(&self) -> [usize; 3] {
        self.kernel
    }

    /// Stride per axis (1 for a submanifold convolution).
    pub fn stride(&self) -> [usize; 3] {
        self.stride
    }

    /// Padding per axis (`(k / 2)·dilation` for a submanifold convolution).
    pub fn padding(&self) -> [usize; 3] {
        self.padding
    }

    /// Dilation per axis.
    pub fn dilation(&self) -> [usize; 3] {
        self.dilation
    }

    /// The number of kernel offsets `k0·k1·k2`.
    pub fn kernel_volume(&self) -> usize {
        self.kernel.iter().product()
    }

    /// The per-axis offset `(r0, r1, r2)` of kernel offset `k` (row-major).
    pub fn offset(&self, k: usize) -> [usize; 3] {
        let [_, k1, k2] = self.kernel;
        [k / (k1 * k2), (k / k2) % k1, k % k2]
    }

    /// The output grid of an input grid: the input's for a submanifold convolution, else spconv's
    /// `(n + 2p − d(k − 1) − 1) / s + 1` per axis; an error when the kernel does not fit.
    pub fn output_shape(&self, input: [usize; 3]) -> Result<[usize; 3]> {
        if self.kind == ConvKind::Submanifold {
            return Ok(input);
        }
        let mut out = [0; 3];
        for a in 0..3 {
            let span = self.dilation[a] * (self.kernel[a] - 1) + 1;
            let room = input[a] + 2 * self.padding[a];
            if room < span {
                return Err(Error::Geometry(format!(
                    "kernel {:?} (dilation {:?}, padding {:?}) does not fit grid {input:?}",
                    self.kernel, self.dilation, self.padding
                )));
            }
            out[a] = (room - span) / self.stride[a] + 1;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_follow_spconv() {
        // BEVFusion's voxelnet_0p075 along z: 41 -> 21 -> 11 -> 5 (padding 1, 1, 0) -> 2 (conv_out, k 3 s 2).
        // Axes (z, y, x) here.
        let down = |p| ConvGeometry::strided([3; 3], [2; 3], p, [1; 3]).unwrap();
        assert_eq!(
            down([1; 3]).output_shape([41, 1440, 1440]).unwrap(),
            [21, 720, 720]
        );
        assert_eq!(down([1; 3]).output_shape([21, 720, 720]).unwrap(), [11, 360, 360]);
        assert_eq!(
            down([0, 1, 1]).output_shape([11, 360, 360]).unwrap(),
            [5, 180, 180]
        );
        assert_eq!(down([0; 3]).output_shape([11, 360, 360]).unwrap(), [5, 179, 179]);
        let out = ConvGeometry::strided([3, 1, 1], [2, 1, 1], [0; 3], [1; 3]).unwrap();
        assert_eq!(out.output_shape([5, 180, 180]).unwrap(), [2, 180, 180]);
        let subm = ConvGeometry::submanifold([3; 3], [2, 1, 1]).unwrap();
        assert_eq!(subm.padding(), [2, 1, 1]);
        assert_eq!(subm.output_shape([4, 5, 6]).unwrap(), [4, 5, 6]);
        assert!(ConvGeometry::submanifold([2, 3, 3], [1; 3]).is_err());
        assert!(ConvGeometry::strided([0, 3, 3], [1; 3], [0; 3], [1; 3]).is_err());
        assert!(down([0; 3]).output_shape([2, 9, 9]).is_err());
        let g = ConvGeometry::strided([2, 3, 4], [1; 3], [0; 3], [1; 3]).unwrap();
        assert_eq!(g.kernel_volume(), 24);
        assert_eq!(g.offset(0), [0, 0, 0]);
        assert_eq!(g.offset(23), [1, 2, 3]);
        assert_eq!(g.offset(13), [1, 0, 1]);
    }
}
