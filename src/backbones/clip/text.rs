//! CLIP text tower + text projection: noun and instruction embeddings `z_emb` (paper §III-A/B).
//!
//! Causal self-attention over the 77 token positions, final LayerNorm, pooling at the first
//! end-of-text token, then `text_projection` (no bias). No padding mask is applied, as in
//! transformers when called with `input_ids` alone: the mask is causal, so the padding after EOT
//! never reaches the pooled token.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::{load_tower, ClipConfig, ClipTextConfig, EncoderLayer};
use crate::backbones::{LoadError, Weights};
use crate::nn::attention::causal_mask;
use crate::nn::norm::LayerNorm;
use crate::nn::Linear;

/// Outputs for `n` texts.
#[derive(Debug, Clone)]
pub struct TextOutput {
    /// `(n, T, D_text)` after the final LayerNorm.
    pub last_hidden_state: Tensor,
    /// `(n, D_text)` at the EOT position.
    pub pooled: Tensor,
    /// `(n, P)` projected embeddings (not normalised).
    pub embeds: Tensor,
}

#[derive(Debug, Clone)]
pub struct ClipText {
    pub cfg: ClipTextConfig,
    token_embedding: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    final_layer_norm: LayerNorm,
    text_projection: Linear,
}

impl ClipText {
    /// `vb` is the checkpoint root (holding `text_model.*` and `text_projection`).
    pub fn new(cfg: &ClipConfig, vb: VarBuilder) -> Result<Self> {
        let t = &cfg.text_config;
        let tm = vb.pp("text_model");
        let layers = (0..t.num_hidden_layers)
            .map(|i| {
                EncoderLayer::new(
                    t.hidden_size,
                    t.intermediate_size,
                    t.num_attention_heads,
                    t.hidden_act,
                    t.layer_norm_eps,
                    tm.pp(format!("encoder.layers.{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: t.clone(),
            token_embedding: tm.get(
                (t.vocab_size, t.hidden_size),
                "embeddings.token_embedding.weight",
            )?,
            position_embedding: tm.get(
                (t.max_position_embeddings, t.hidden_size),
                "embeddings.position_embedding.weight",
            )?,
            layers,
            final_layer_norm: LayerNorm::new(
                t.hidden_size,
                t.layer_norm_eps,
                tm.pp("final_layer_norm"),
            )?,
            text_projection: Linear::new(
                t.hidden_size,
                cfg.projection_dim,
                false,
                vb.pp("text_projection"),
            )?,
        })
    }

    pub fn load(
        weights: &Weights,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        load_tower(weights, dtype, device, Self::new)
    }

    /// The pooling position of each row: the first EOT token (the argmax id for legacy configs
    /// whose `eos_token_id` is 2, where EOT 49407 is the largest id).
    pub fn eot_positions(&self, ids: &[Vec<u32>]) -> Vec<usize> {
        ids.iter()
            .map(|row| {
                if self.cfg.eos_token_id == 2 {
                    // torch.argmax returns the first maximum.
                    let mut best = 0;
                    for (i, &v) in row.iter().enumerate() {
                        if v > row[best] {
                            best = i;
                        }
                    }
                    best
                } else {
                    row.iter()
                        .position(|&v| v == self.cfg.eos_token_id)
                        .unwrap_or(row.len() - 1)
                }
            })
            .collect()
    }

    /// Run the tower on token ids (every row of the same length ≤ `max_position_embeddings`).
    pub fn forward(&self, ids: &[Vec<u32>]) -> Result<TextOutput> {
        let n = ids.len();
        if n == 0 {
            candle_core::bail!("clip text: no texts given");
        }
        let t = ids[0].len();
        if ids.iter().any(|r| r.len() != t) || t > self.cfg.max_position_embeddings {
            candle_core::bail!(
                "clip text: token rows must share one length ≤ {}",
                self.cfg.max_position_embeddings
            );
        }
        if let Some(bad) = ids
            .iter()
            .flatten()
            .find(|&&v| v as usize >= self.cfg.vocab_size)
        {
            candle_core::bail!(
                "clip text: token id {bad} outside the vocabulary of {}",
                self.cfg.vocab_size
            );
        }
        let dev = self.token_embedding.device();
        let flat: Vec<u32> = ids.iter().flatten().copied().collect();
        let idx = Tensor::from_vec(flat, n * t, dev)?;
        let tok =
            self.token_embedding
                .index_select(&idx, 0)?
                .reshape((n, t, self.cfg.hidden_size))?;
        let mut x = tok.broadcast_add(&self.position_embedding.narrow(0, 0, t)?)?;
        let mask = causal_mask(t, dev)?.to_dtype(x.dtype())?;
        for layer in &self.layers {
            x = layer.forward(&x, Some(&mask))?;
        }
        let last_hidden_state = self.final_layer_norm.forward(&x)?;
        let pos: Vec<u32> = self
            .eot_positions(ids)
            .into_iter()
            .enumerate()
            .map(|(i, p)| (i * t + p) as u32)
            .collect();
        let pos = Tensor::from_vec(pos, n, dev)?;
        let pooled = last_hidden_state
            .reshape((n * t, self.cfg.hidden_size))?
            .index_select(&pos, 0)?;
        let embeds = self.text_projection.forward(&pooled)?;
        Ok(TextOutput {
            last_hidden_state,
            pooled,
            embeds,
        })
    }
}
