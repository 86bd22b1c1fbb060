//! TransFusion's transformer decoder layer (post-norm: self-attention, cross-attention to the BEV
//! map, FFN) and its learned position embedding (BEVFusion `models/utils/transformer.py`).

use candle_core::Tensor;
use candle_nn::{Module, VarBuilder};

use super::blocks::{Conv1x1, LayerNorm, MultiHeadAttention, SeededDropout, bn_relu_tokens, default_bn};
use crate::Result;
use crate::nn::BatchNorm2d;

/// `PositionEmbeddingLearned(2, d)`: `Conv1d(2→d) → BN1d → ReLU → Conv1d(d→d)`
/// (`position_embedding_head.{0,1,3}`).
#[derive(Debug, Clone)]
pub(crate) struct PositionEmbedding {
    conv0: Conv1x1,
    bn: BatchNorm2d,
    conv3: Conv1x1,
}

impl PositionEmbedding {
    pub(crate) fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let vb = vb.pp("position_embedding_head");
        Ok(Self {
            conv0: Conv1x1::new(2, dim, true, vb.pp(0))?,
            bn: BatchNorm2d::new(dim, default_bn(), vb.pp(1))?,
            conv3: Conv1x1::new(dim, dim, true, vb.pp(3))?,
        })
    }

    /// # Shapes
    /// - `pos`: `(b, n, 2)`; output `(b, n, d)`
    pub(crate) fn forward_t(&self, pos: &Tensor, train: bool) -> Result<Tensor> {
        let h = bn_relu_tokens(&self.bn, &self.conv0.forward(pos)?, train)?;
        self.conv3.forward(&h)
    }
}

/// One TransFusion decoder layer (`decoder.{i}` in the head).
#[derive(Debug, Clone)]
pub(crate) struct TransformerDecoderLayer {
    self_attn: MultiHeadAttention,
    cross_attn: MultiHeadAttention,
    linear1: candle_nn::Linear,
    linear2: candle_nn::Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    self_posembed: PositionEmbedding,
    cross_posembed: PositionEmbedding,
    dropout: SeededDropout,
}

impl TransformerDecoderLayer {
    pub(crate) fn new(
        dim: usize,
        heads: usize,
        ffn: usize,
        dropout: SeededDropout,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            self_attn: MultiHeadAttention::new(dim, heads, vb.pp("self_attn"))?,
            cross_attn: MultiHeadAttention::new(dim, heads, vb.pp("multihead_attn"))?,
            linear1: candle_nn::linear(dim, ffn, vb.pp("linear1"))?,
            linear2: candle_nn::linear(ffn, dim, vb.pp("linear2"))?,
            norm1: LayerNorm::new(dim, vb.pp("norm1"))?,
            norm2: LayerNorm::new(dim, vb.pp("norm2"))?,
            norm3: LayerNorm::new(dim, vb.pp("norm3"))?,
            self_posembed: PositionEmbedding::new(dim, vb.pp("self_posembed"))?,
            cross_posembed: PositionEmbedding::new(dim, vb.pp("cross_posembed"))?,
            dropout,
        })
    }

    /// # Shapes
    /// - `query`: `(b, n, d)`, `key`: `(b, m, d)`, `query_pos`: `(b, n, 2)`, `key_pos`: `(1 | b, m, 2)`
    /// - output: `(b, n, d)`
    pub(crate) fn forward_t(
        &self,
        query: &Tensor,
        key: &Tensor,
        query_pos: &Tensor,
        key_pos: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let q_embed = self.self_posembed.forward_t(query_pos, train)?; // (b, n, d)
        let k_embed = self.cross_posembed.forward_t(key_pos, train)?; // (1|b, m, d)
        // Self-attention with the position embedding added to q, k and v (as TransFusion).
        let qp = (query + &q_embed)?;
        let q2 = self.self_attn.forward(&qp, &qp, &qp)?;
        let query = self
            .norm1
            .forward(&(query + self.dropout.forward_t(&q2, train)?)?)?;
        // Cross-attention to the BEV map.
        let kp = key.broadcast_add(&k_embed)?;
        let q2 = self.cross_attn.forward(&(&query + &q_embed)?, &kp, &kp)?;
        let query = self
            .norm2
            .forward(&(&query + self.dropout.forward_t(&q2, train)?)?)?;
        // FFN.
        let f = self
            .dropout
            .forward_t(&self.linear1.forward(&query)?.relu()?, train)?;
        let q2 = self.linear2.forward(&f)?;
        self.norm3
            .forward(&(&query + self.dropout.forward_t(&q2, train)?)?)
    }
}
