//! Swin Transformer image backbone (Liu et al., ICCV 2021) in mmdet's layout, as BEVFusion uses it.
//!
//! Parameter names follow mmdet's `SwinTransformer` (`patch_embed.projection`, `stages.0.blocks.0.
//! attn.w_msa.qkv`, `ffn.layers.0.0`, `stages.0.downsample.reduction`, `norm1` .. `norm3`), so a
//! BEVFusion checkpoint loads under `encoders.camera.backbone`. Patch merging concatenates the 2x2
//! neighbourhood in `nn.Unfold` order (channel-major: `c * 4 + dy * 2 + dx`), as mmdet's converted
//! weights expect. Every op has a backward: [`crate::nn::LayerNorm`] and [`crate::nn::softmax`]
//! replace candle-nn's gradient-less fused versions.

use candle_core::{D, Tensor};
use candle_nn::{Conv2dConfig, Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{DropPath, LayerNorm, softmax};
use crate::{Error, Result};

/// Swin hyper-parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SwinConfig {
    /// Channels after the patch embedding (doubled by each patch merging).
    pub embed_dim: usize,
    /// Blocks per stage.
    pub depths: Vec<usize>,
    /// Attention heads per stage.
    pub num_heads: Vec<usize>,
    /// Side of the square attention window, in tokens.
    pub window_size: usize,
    /// Hidden width of the MLP relative to the embedding width.
    pub mlp_ratio: f64,
    /// Side of the square patches of the patch embedding, in pixels.
    pub patch_size: usize,
    /// Largest stochastic-depth probability (linearly increasing over the blocks from 0).
    pub drop_path_rate: f64,
    /// Which stages are returned (0-based).
    pub out_indices: Vec<usize>,
    /// Seed of the drop-path masks.
    pub seed: u64,
}

impl SwinConfig {
    /// Swin-T as in BEVFusion: embed 96, depths `[2, 2, 6, 2]`, heads `[3, 6, 12, 24]`, window 7, mlp ratio 4,
    /// drop path 0.2, out indices `[1, 2, 3]` (192/384/768 channels, strides 8/16/32).
    pub fn swin_t() -> Self {
        Self {
            embed_dim: 96,
            depths: vec![2, 2, 6, 2],
            num_heads: vec![3, 6, 12, 24],
            window_size: 7,
            mlp_ratio: 4.0,
            patch_size: 4,
            drop_path_rate: 0.2,
            out_indices: vec![1, 2, 3],
            seed: 0,
        }
    }

    /// A two-blocks-per-stage-at-most Swin for CPU tests: embed 16, depths `[1, 2, 1, 1]`, window 4.
    pub fn tiny() -> Self {
        Self {
            embed_dim: 16,
            depths: vec![1, 2, 1, 1],
            num_heads: vec![1, 2, 2, 4],
            window_size: 4,
            mlp_ratio: 2.0,
            drop_path_rate: 0.1,
            ..Self::swin_t()
        }
    }

    /// Channels of stage `i`.
    pub fn stage_channels(&self, i: usize) -> usize {
        self.embed_dim << i
    }

    /// Channels of the returned stages.
    pub fn out_channels(&self) -> Vec<usize> {
        self.out_indices.iter().map(|&i| self.stage_channels(i)).collect()
    }

    /// Output strides of the returned stages.
    pub fn out_strides(&self) -> Vec<usize> {
        self.out_indices.iter().map(|&i| self.patch_size << i).collect()
    }

    fn validate(&self) -> Result<()> {
        let n = self.depths.len();
        let heads_ok = self.num_heads.len() == n
            && self
                .num_heads
                .iter()
                .enumerate()
                .all(|(i, &h)| h > 0 && self.stage_channels(i).is_multiple_of(h));
        let ok = n > 0
            && heads_ok
            && self.embed_dim > 0
            && self.window_size > 0
            && self.patch_size > 0
            && self.mlp_ratio > 0.0
            && (0.0..1.0).contains(&self.drop_path_rate)
            && !self.out_indices.is_empty()
            && self.out_indices.iter().all(|&i| i < n)
            && self.out_indices.windows(2).all(|w| w[0] < w[1]);
        if !ok {
            return Err(Error::InvalidArgument(format!("swin config invalid: {self:?}")));
        }
        Ok(())
    }
}

/// The `(N, N)` flattened relative-position index of a `ws x ws` window into the
/// `((2ws-1)^2, heads)` bias table: `(dy + ws - 1) * (2ws - 1) + (dx + ws - 1)`.
pub fn relative_position_index(ws: usize) -> Vec<u32> {
    let n = ws * ws;
    let mut idx = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            let (yi, xi, yj, xj) = (i / ws, i % ws, j / ws, j % ws);
            let dy = yi + ws - 1 - yj;
            let dx = xi + ws - 1 - xj;
            idx.push((dy * (2 * ws - 1) + dx) as u32);
        }
    }
    idx
}

/// The shifted-window attention mask `(n_windows, N, N)` of a padded `hp x wp` map: 0 where two
/// tokens of a window came from the same region before the cyclic shift, -100 elsewhere
/// (mmdet's `ShiftWindowMSA`; windows in row-major order).
pub fn shifted_window_mask(hp: usize, wp: usize, ws: usize, shift: usize) -> Vec<f32> {
    let region = |v: usize, len: usize| -> usize {
        if v < len - ws {
            0
        } else if v < len - shift {
            1
        } else {
            2
        }
    };
    let (nh, nw, n) = (hp / ws, wp / ws, ws * ws);
    let mut mask = Vec::with_capacity(nh * nw * n * n);
    for wy in 0..nh {
        for wx in 0..nw {
            let label = |t: usize| {
                let (y, x) = (wy * ws + t / ws, wx * ws + t % ws);
                region(y, hp) * 3 + region(x, wp)
            };
            for i in 0..n {
                for j in 0..n {
                    mask.push(if label(i) == label(j) { 0.0 } else { -100.0 });
                }
            }
        }
    }
    mask
}

/// A linear layer over the last dimension as one 2-D GEMM.
///
/// candle-nn's `Linear` broadcasts its weight over the leading dimensions of a 3-D/4-D input, which
/// turns one large GEMM into thousands of window-sized ones and, in backward, materialises one weight
/// gradient per batch entry before summing them. Flattening first avoids both.
fn linear(layer: &Linear, x: &Tensor) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let Some((&k, lead)) = dims.split_last() else {
        return Err(Error::InvalidArgument("swin linear: scalar input".into()));
    };
    let rows: usize = lead.iter().product();
    let y = layer.forward(&x.reshape((rows, k))?)?;
    let mut out = lead.to_vec();
    out.push(y.dim(1)?);
    Ok(y.reshape(out)?)
}

/// Cuts `(b, hp, wp, c)` into `(b * n_windows, ws * ws, c)` (row-major windows).
fn window_partition(x: &Tensor, ws: usize) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let x = x
        .reshape((b, h / ws, ws, w / ws, ws, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?;
    Ok(x.reshape((b * (h / ws) * (w / ws), ws * ws, c))?)
}

/// Inverse of [`window_partition`].
fn window_reverse(x: &Tensor, ws: usize, b: usize, h: usize, w: usize) -> Result<Tensor> {
    let c = x.dim(D::Minus1)?;
    let x = x
        .reshape((b, h / ws, w / ws, ws, ws, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?;
    Ok(x.reshape((b, h, w, c))?)
}

/// mmdet's `WindowMSA`: multi-head self-attention inside each window with a relative position bias.
#[derive(Debug, Clone)]
struct WindowMsa {
    qkv: Linear,
    proj: Linear,
    bias_table: Tensor,
    rel_index: Tensor,
    heads: usize,
    ws: usize,
}

impl WindowMsa {
    fn new(dim: usize, heads: usize, ws: usize, vb: VarBuilder) -> Result<Self> {
        let table_len = (2 * ws - 1) * (2 * ws - 1);
        let init = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let bias_table = vb.get_with_hints((table_len, heads), "relative_position_bias_table", init)?;
        let rel_index = Tensor::from_vec(relative_position_index(ws), ws * ws * ws * ws, vb.device())?;
        Ok(Self {
            qkv: candle_nn::linear(dim, 3 * dim, vb.pp("qkv"))?,
            proj: candle_nn::linear(dim, dim, vb.pp("proj"))?,
            bias_table,
            rel_index,
            heads,
            ws,
        })
    }

    /// `x: (b * nw, n, c)`, `mask: (nw, n, n)` -> `(b * nw, n, c)`.
    fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let (bw, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = linear(&self.qkv, x)?
            .reshape((bw, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.get(0)?.contiguous()? * (hd as f64).powf(-0.5))?; // (bw, heads, n, hd)
        let k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        let attn = q.matmul(&k.t()?)?; // (bw, heads, n, n)
        let bias = self.bias_table.index_select(&self.rel_index, 0)?; // (n*n, heads)
        let bias = bias
            .reshape((n, n, self.heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?;
        let mut attn = attn.broadcast_add(&bias)?;
        if let Some(mask) = mask {
            let nw = mask.dim(0)?;
            let a = attn.reshape((bw / nw, nw, self.heads, n, n))?;
            attn = a
                .broadcast_add(&mask.unsqueeze(1)?.unsqueeze(0)?)?
                .reshape((bw, self.heads, n, n))?;
        }
        let attn = softmax(&attn, D::Minus1)?;
        let out = attn.matmul(&v)?.transpose(1, 2)?.reshape((bw, n, c))?; // (bw, n, c)
        linear(&self.proj, &out)
    }
}

/// One Swin block: (shifted) window attention and an MLP, each pre-normed and residual.
#[derive(Debug)]
struct SwinBlock {
    norm1: LayerNorm,
    attn: WindowMsa,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    drop_path: DropPath,
    shift: usize,
}

impl SwinBlock {
    fn new(
        cfg: &SwinConfig,
        dim: usize,
        heads: usize,
        shift: bool,
        dp: f64,
        seed: u64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let hidden = (dim as f64 * cfg.mlp_ratio).round() as usize;
        let ffn = vb.pp("ffn").pp("layers");
        Ok(Self {
            norm1: LayerNorm::new(dim, 1e-5, vb.pp("norm1"))?,
            attn: WindowMsa::new(dim, heads, cfg.window_size, vb.pp("attn").pp("w_msa"))?,
            norm2: LayerNorm::new(dim, 1e-5, vb.pp("norm2"))?,
            fc1: candle_nn::linear(dim, hidden, ffn.pp("0").pp("0"))?,
            fc2: candle_nn::linear(hidden, dim, ffn.pp("1"))?,
            drop_path: DropPath::new(dp, seed)?,
            shift: if shift { cfg.window_size / 2 } else { 0 },
        })
    }

    /// `x: (b, h, w, c)` -> same shape.
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let ws = self.attn.ws;
        let (hp, wp) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
        let y = self.norm1.forward(x)?;
        let y = y.pad_with_zeros(1, 0, hp - h)?.pad_with_zeros(2, 0, wp - w)?; // (b, hp, wp, c)
        let mask = if self.shift > 0 {
            let m = shifted_window_mask(hp, wp, ws, self.shift);
            Some(
                Tensor::from_vec(m, ((hp / ws) * (wp / ws), ws * ws, ws * ws), x.device())?
                    .to_dtype(x.dtype())?,
            )
        } else {
            None
        };
        let s = self.shift as i32;
        let y = if s > 0 { y.roll(-s, 1)?.roll(-s, 2)? } else { y };
        let win = self.attn.forward(&window_partition(&y, ws)?, mask.as_ref())?;
        let y = window_reverse(&win, ws, b, hp, wp)?;
        let y = if s > 0 { y.roll(s, 1)?.roll(s, 2)? } else { y };
        let y = y.narrow(1, 0, h)?.narrow(2, 0, w)?;
        let x = (x + self.drop_path.forward_t(&y, train)?)?;
        let y = linear(&self.fc1, &self.norm2.forward(&x)?)?.gelu_erf()?;
        let y = linear(&self.fc2, &y)?;
        debug_assert_eq!(y.dims4()?, (b, h, w, c));
        Ok((&x + self.drop_path.forward_t(&y, train)?)?)
    }
}

/// mmdet's `PatchMerging`: 2x2 neighbourhood (unfold order) -> LayerNorm -> linear 4c -> 2c.
#[derive(Debug, Clone)]
struct PatchMerging {
    norm: LayerNorm,
    reduction: Linear,
}

impl PatchMerging {
    fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::new(4 * dim, 1e-5, vb.pp("norm"))?,
            reduction: candle_nn::linear_no_bias(4 * dim, 2 * dim, vb.pp("reduction"))?,
        })
    }

    /// `x: (b, h, w, c)` -> `(b, ceil(h/2), ceil(w/2), 2c)`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, c) = x.dims4()?;
        let x = x.pad_with_zeros(1, 0, h % 2)?.pad_with_zeros(2, 0, w % 2)?;
        let (h2, w2) = (h.div_ceil(2), w.div_ceil(2));
        // (b, h2, dy, w2, dx, c) -> (b, h2, w2, c, dy, dx): channel-major like nn.Unfold.
        let x = x
            .reshape((b, h2, 2, w2, 2, c))?
            .permute((0, 1, 3, 5, 2, 4))?
            .contiguous()?;
        let x = x.reshape((b, h2, w2, 4 * c))?;
        linear(&self.reduction, &self.norm.forward(&x)?)
    }
}

/// The Swin backbone returning `(b, c_i, h_i, w_i)` maps of the configured stages.
#[derive(Debug)]
pub struct Swin {
    patch_proj: crate::nn::Conv2d,
    patch_norm: LayerNorm,
    stages: Vec<(Vec<SwinBlock>, Option<PatchMerging>)>,
    out_norms: Vec<(usize, LayerNorm)>,
}

impl Swin {
    /// Builds the backbone under `vb` (mmdet names).
    pub fn new(cfg: &SwinConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate()?;
        let pe = vb.pp("patch_embed");
        let conv_cfg = Conv2dConfig {
            stride: cfg.patch_size,
            ..Default::default()
        };
        let patch_proj =
            crate::nn::Conv2d::new(3, cfg.embed_dim, cfg.patch_size, conv_cfg, pe.pp("projection"))?;
        let patch_norm = LayerNorm::new(cfg.embed_dim, 1e-5, pe.pp("norm"))?;
        let total: usize = cfg.depths.iter().sum();
        let dpr = |k: usize| {
            if total > 1 {
                cfg.drop_path_rate * k as f64 / (total - 1) as f64
            } else {
                0.0
            }
        };
        let last = cfg.out_indices.iter().copied().max().unwrap_or(0);
        let mut stages = Vec::new();
        let mut k = 0;
        for i in 0..=last {
            let vbs = vb.pp("stages").pp(i.to_string());
            let dim = cfg.stage_channels(i);
            let mut blocks = Vec::new();
            for j in 0..cfg.depths[i] {
                let seed = cfg.seed.wrapping_mul(1_000_003).wrapping_add(k as u64);
                let vbb = vbs.pp("blocks").pp(j.to_string());
                blocks.push(SwinBlock::new(
                    cfg,
                    dim,
                    cfg.num_heads[i],
                    j % 2 == 1,
                    dpr(k),
                    seed,
                    vbb,
                )?);
                k += 1;
            }
            let merge = if i < last {
                Some(PatchMerging::new(dim, vbs.pp("downsample"))?)
            } else {
                None
            };
            stages.push((blocks, merge));
        }
        let out_norms = cfg
            .out_indices
            .iter()
            .map(|&i| {
                Ok((
                    i,
                    LayerNorm::new(cfg.stage_channels(i), 1e-5, vb.pp(format!("norm{i}")))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_proj,
            patch_norm,
            stages,
            out_norms,
        })
    }

    /// # Shapes
    /// `x: (b, 3, h, w)` (h, w multiples of the patch size) -> one `(b, c_i, h / s_i, w / s_i)` per out index.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let x = self.patch_proj.forward(x)?; // (b, c, h/4, w/4)
        let x = x.permute((0, 2, 3, 1))?; // (b, h/4, w/4, c)
        let mut x = self.patch_norm.forward(&x.contiguous()?)?;
        let mut outs = Vec::new();
        for (i, (blocks, merge)) in self.stages.iter().enumerate() {
            for block in blocks {
                x = block.forward_t(&x, train)?;
            }
            if let Some((_, norm)) = self.out_norms.iter().find(|(j, _)| *j == i) {
                outs.push(norm.forward(&x)?.permute((0, 3, 1, 2))?.contiguous()?); // (b, c, h_i, w_i)
            }
            if let Some(m) = merge {
                x = m.forward(&x)?;
            }
        }
        Ok(outs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn relative_position_index_matches_mmdet_double_step_seq_flip() {
        for ws in [2usize, 3, 7] {
            let n = ws * ws;
            // mmdet: seq = (arange(0, (2ws-1)*ws, 2ws-1)[:, None] + arange(ws)[None]).reshape(1, -1);
            // index = (seq + seq.T).flip(1).
            let seq: Vec<usize> = (0..ws)
                .flat_map(|h| (0..ws).map(move |w| (2 * ws - 1) * h + w))
                .collect();
            let want: Vec<u32> = (0..n)
                .flat_map(|i| {
                    (0..n)
                        .map(|j| (seq[i] + seq[n - 1 - j]) as u32)
                        .collect::<Vec<_>>()
                })
                .collect();
            assert_eq!(relative_position_index(ws), want, "ws {ws}");
        }
    }

    /// Straightforward shifted-window attention: full attention over the padded map where token i
    /// may attend j only if both lie in the same window of the grid offset by `shift` (no cyclic
    /// roll, no -100 mask), with the relative-position bias of their original offsets.
    fn reference_block(block: &SwinBlock, x: &Tensor) -> Tensor {
        let (b, h, w, c) = x.dims4().unwrap();
        let (ws, s) = (block.attn.ws, block.shift);
        let (hp, wp) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
        let heads = block.attn.heads;
        let hd = c / heads;
        let y = block
            .norm1
            .forward(x)
            .unwrap()
            .pad_with_zeros(1, 0, hp - h)
            .unwrap()
            .pad_with_zeros(2, 0, wp - w)
            .unwrap();
        let t = hp * wp;
        let qkv = block.attn.qkv.forward(&y.reshape((b, t, c)).unwrap()).unwrap(); // (b, t, 3c)
        let qkv: Vec<Vec<Vec<f64>>> = qkv.to_vec3().unwrap();
        let table: Vec<Vec<f64>> = block.attn.bias_table.to_vec2().unwrap();
        let win = |r: usize, col: usize| ((r + ws - s) / ws, (col + ws - s) / ws);
        let mut out = vec![0f64; b * t * c];
        for bi in 0..b {
            for i in 0..t {
                let (ri, ci) = (i / wp, i % wp);
                for hh in 0..heads {
                    let mut logits = Vec::new();
                    for j in 0..t {
                        let (rj, cj) = (j / wp, j % wp);
                        if win(ri, ci) != win(rj, cj) {
                            continue;
                        }
                        let dot: f64 = (0..hd)
                            .map(|k| qkv[bi][i][hh * hd + k] * qkv[bi][j][c + hh * hd + k])
                            .sum();
                        let idx = (ri + ws - 1 - rj) * (2 * ws - 1) + (ci + ws - 1 - cj);
                        logits.push((j, dot / (hd as f64).sqrt() + table[idx][hh]));
                    }
                    let m = logits.iter().map(|l| l.1).fold(f64::MIN, f64::max);
                    let z: f64 = logits.iter().map(|l| (l.1 - m).exp()).sum();
                    for &(j, l) in &logits {
                        let p = (l - m).exp() / z;
                        for k in 0..hd {
                            out[(bi * t + i) * c + hh * hd + k] += p * qkv[bi][j][2 * c + hh * hd + k];
                        }
                    }
                }
            }
        }
        let attn = Tensor::from_vec(out, (b, t, c), x.device()).unwrap();
        let attn = block
            .attn
            .proj
            .forward(&attn)
            .unwrap()
            .reshape((b, hp, wp, c))
            .unwrap();
        let x = (x + attn.narrow(1, 0, h).unwrap().narrow(2, 0, w).unwrap()).unwrap();
        let mlp = block
            .fc2
            .forward(
                &block
                    .fc1
                    .forward(&block.norm2.forward(&x).unwrap())
                    .unwrap()
                    .gelu_erf()
                    .unwrap(),
            )
            .unwrap();
        (x + mlp).unwrap()
    }

    #[test]
    fn shifted_window_block_matches_straightforward_reference() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let cfg = SwinConfig {
            window_size: 3,
            mlp_ratio: 2.0,
            ..SwinConfig::tiny()
        };
        for (shift, name) in [(false, "plain"), (true, "shifted")] {
            let block = SwinBlock::new(&cfg, 8, 2, shift, 0.0, 0, vb.pp(name)).unwrap();
            // Give the bias table a visible effect.
            let table = Tensor::randn(0f64, 1.0, block.attn.bias_table.dims(), &Device::Cpu).unwrap();
            let block = SwinBlock {
                attn: WindowMsa {
                    bias_table: table,
                    ..block.attn.clone()
                },
                ..block
            };
            let x = Tensor::randn(0f64, 1.0, (2, 5, 7, 8), &Device::Cpu).unwrap(); // padded to 6x9
            let got = block.forward_t(&x, false).unwrap();
            let want = reference_block(&block, &x);
            let err = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f64>()
                .unwrap();
            assert!(err < 1e-9, "{name}: max error {err}");
        }
    }

    #[test]
    fn mask_separates_the_regions_of_the_last_window() {
        // 6x6 map, window 3, shift 1: window (1, 1) mixes 4 regions.
        let m = shifted_window_mask(6, 6, 3, 1);
        let n = 9;
        let w11 = &m[3 * n * n..4 * n * n];
        // tokens 0 (row 0, col 0) and 1 (row 0, col 1): both region (1, 1) -> 0.
        assert_eq!(w11[1], 0.0);
        // token 0 and token 2 (col 2 is region 2 along x) -> masked.
        assert_eq!(w11[2], -100.0);
        // window (0, 0) is all one region.
        assert!(m[..n * n].iter().all(|&v| v == 0.0));
    }
}
