//! Heatmap targets and heatmap query selection shared by the detection heads.

use candle_core::{Device, Tensor};

use super::box_coder::{BoxCoder, GtBox, draw_gaussian, heatmap_radius};
use crate::{Error, Result};

/// Draws one Gaussian per box into a `(num_classes, nx, ny)` map of the coder's grid.
///
/// Returns the map (row-major) and the number of peaks (cells equal to 1). Boxes whose centre is
/// outside the grid are skipped; a label `>= num_classes` is an error.
pub(crate) fn draw_heatmap(
    coder: &BoxCoder,
    gts: &[GtBox],
    num_classes: usize,
    min_overlap: f32,
    min_radius: usize,
) -> Result<Vec<f32>> {
    let (nx, ny) = (coder.grid.nx, coder.grid.ny);
    let mut hm = vec![0f32; num_classes * nx * ny];
    for gt in gts {
        if gt.label >= num_classes {
            return Err(Error::InvalidArgument(format!(
                "heatmap target: label {} >= {num_classes}",
                gt.label
            )));
        }
        let [gx, gy] = coder.to_grid(gt.bbox.center.x, gt.bbox.center.y);
        if !(gx >= 0.0 && gy >= 0.0 && gx < nx as f32 && gy < ny as f32) {
            continue;
        }
        let [w, l, _] = gt.bbox.size_wlh_m;
        let r = heatmap_radius(
            l / coder.grid.cell_m,
            w / coder.grid.cell_m,
            min_overlap,
            min_radius,
        );
        let plane = &mut hm[gt.label * nx * ny..(gt.label + 1) * nx * ny];
        draw_gaussian(plane, nx, ny, gx as usize, gy as usize, r);
    }
    Ok(hm)
}

/// Dense heatmap targets of a batch, `(b, num_classes, nx, ny)`, and the number of peaks.
pub(crate) fn dense_heatmap_target(
    coder: &BoxCoder,
    gts: &[Vec<GtBox>],
    num_classes: usize,
    min_overlap: f32,
    min_radius: usize,
    dev: &Device,
) -> Result<(Tensor, usize)> {
    let (nx, ny) = (coder.grid.nx, coder.grid.ny);
    let mut all = Vec::with_capacity(gts.len() * num_classes * nx * ny);
    for sample in gts {
        all.extend(draw_heatmap(coder, sample, num_classes, min_overlap, min_radius)?);
    }
    let peaks = all.iter().filter(|&&v| v >= 1.0 - 1e-6).count();
    Ok((
        Tensor::from_vec(all, (gts.len(), num_classes, nx, ny), dev)?,
        peaks,
    ))
}

/// Top-`n` heatmap peaks after a `kernel × kernel` local-max suppression.
///
/// `probs` is one sample's `(num_classes, nx, ny)` map. A cell survives when it equals the max of
/// its window (cells outside the map are ignored, unlike mmdet3d, which zeroes a border of
/// `kernel / 2` cells). Returns `(flat cell, class, prob)` sorted by prob, ties by index; if
/// fewer than `n` cells survive, suppressed cells fill up the rest so that exactly `n` come back.
pub(crate) fn top_k_local_max(
    probs: &[f32],
    num_classes: usize,
    nx: usize,
    ny: usize,
    kernel: usize,
    n: usize,
) -> Vec<(usize, usize, f32)> {
    let r = (kernel / 2) as isize;
    let plane = nx * ny;
    let mut keyed: Vec<(f32, usize)> = Vec::with_capacity(probs.len());
    for c in 0..num_classes {
        let p = &probs[c * plane..(c + 1) * plane];
        for ix in 0..nx {
            for iy in 0..ny {
                let v = p[ix * ny + iy];
                let mut is_max = true;
                'win: for dx in -r..=r {
                    let jx = ix as isize + dx;
                    if jx < 0 || jx >= nx as isize {
                        continue;
                    }
                    for dy in -r..=r {
                        let jy = iy as isize + dy;
                        if jy >= 0 && jy < ny as isize && p[jx as usize * ny + jy as usize] > v {
                            is_max = false;
                            break 'win;
                        }
                    }
                }
                // Suppressed cells sort after every surviving one.
                keyed.push((if is_max { v } else { v - 2.0 }, c * plane + ix * ny + iy));
            }
        }
    }
    let n = n.min(keyed.len());
    let cmp = |a: &(f32, usize), b: &(f32, usize)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
    if n < keyed.len() && n > 0 {
        keyed.select_nth_unstable_by(n - 1, cmp);
        keyed.truncate(n);
    }
    keyed.sort_by(cmp);
    keyed.truncate(n);
    keyed
        .into_iter()
        .map(|(_, idx)| (idx % plane, idx / plane, probs[idx]))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_max_suppresses_neighbours() {
        // One class, 4x4, a peak at (1,1) with a weaker neighbour at (1,2), and a peak at (3,3).
        let mut p = vec![0.0f32; 16];
        p[5] = 0.9;
        p[6] = 0.8;
        p[15] = 0.5;
        let sel = top_k_local_max(&p, 1, 4, 4, 3, 2);
        assert_eq!(sel.iter().map(|s| s.0).collect::<Vec<_>>(), vec![5, 15]);
        // Two classes: class of each query is recovered.
        let mut p2 = vec![0.0f32; 32];
        p2[16 + 3] = 0.7;
        let sel = top_k_local_max(&p2, 2, 4, 4, 3, 1);
        assert_eq!(sel, vec![(3, 1, 0.7)]);
    }
}
