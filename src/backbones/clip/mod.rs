//! CLIP (Radford et al. 2021) from the Hugging Face `CLIPModel` layout (`openai/clip-vit-*`):
//! the text tower and tokenizer (noun and instruction embeddings), the vision tower, and dense
//! MaskCLIP patch features (what STORM's semantic loss pools under each slot mask).
//!
//! Mirrors transformers 5.27 `modeling_clip.py`. Unlike candle-transformers' CLIP, a missing
//! `class_embedding` is an error rather than a random tensor, and the vision position embedding is
//! interpolated for other input sizes.

pub mod dense;
pub mod text;
pub mod vision;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{LoadError, Weights};
use crate::nn::norm::LayerNorm;
use crate::nn::{attention, Activation, Linear};

pub use dense::{ClipDense, DenseMode};
pub use text::ClipText;
pub use vision::ClipVision;

/// `text_config` of a CLIP `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClipTextConfig {
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    #[serde(default = "d_text_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_text_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_text_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default = "d_act")]
    pub hidden_act: Activation,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// 2 in old hub configs (then pooling takes the argmax id, which is the EOT token), 49407 now.
    #[serde(default = "d_eos")]
    pub eos_token_id: u32,
}

/// `vision_config` of a CLIP `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClipVisionConfig {
    #[serde(default = "d_vis_hidden")]
    pub hidden_size: usize,
    #[serde(default = "d_vis_inter")]
    pub intermediate_size: usize,
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "d_vis_heads")]
    pub num_attention_heads: usize,
    #[serde(default = "d_image")]
    pub image_size: usize,
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    #[serde(default = "d_act")]
    pub hidden_act: Activation,
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
}

/// A CLIP `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClipConfig {
    pub text_config: ClipTextConfig,
    pub vision_config: ClipVisionConfig,
    #[serde(default = "d_proj")]
    pub projection_dim: usize,
}

fn d_vocab() -> usize {
    49408
}
fn d_text_hidden() -> usize {
    512
}
fn d_text_inter() -> usize {
    2048
}
fn d_layers() -> usize {
    12
}
fn d_text_heads() -> usize {
    8
}
fn d_max_pos() -> usize {
    77
}
fn d_act() -> Activation {
    Activation::QuickGelu
}
fn d_eps() -> f64 {
    1e-5
}
fn d_eos() -> u32 {
    2
}
fn d_vis_hidden() -> usize {
    768
}
fn d_vis_inter() -> usize {
    3072
}
fn d_vis_heads() -> usize {
    12
}
fn d_image() -> usize {
    224
}
fn d_patch() -> usize {
    32
}
fn d_channels() -> usize {
    3
}
fn d_proj() -> usize {
    512
}

impl ClipConfig {
    /// `openai/clip-vit-base-patch16` (text 512 × 12, vision 768 × 12, patch 16, projection 512).
    pub fn vit_base_patch16() -> Self {
        Self {
            text_config: serde_json::from_str("{}").expect("defaults"),
            vision_config: ClipVisionConfig {
                patch_size: 16,
                ..serde_json::from_str("{}").expect("defaults")
            },
            projection_dim: 512,
        }
    }

    pub fn load(weights: &Weights) -> std::result::Result<Self, LoadError> {
        weights.config()
    }
}

/// One pre-norm transformer layer shared by both towers.
#[derive(Debug, Clone)]
pub(crate) struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    act: Activation,
    heads: usize,
}

impl EncoderLayer {
    pub(crate) fn new(
        d: usize,
        inter: usize,
        heads: usize,
        act: Activation,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let att = vb.pp("self_attn");
        Ok(Self {
            layer_norm1: LayerNorm::new(d, eps, vb.pp("layer_norm1"))?,
            q_proj: Linear::new(d, d, true, att.pp("q_proj"))?,
            k_proj: Linear::new(d, d, true, att.pp("k_proj"))?,
            v_proj: Linear::new(d, d, true, att.pp("v_proj"))?,
            out_proj: Linear::new(d, d, true, att.pp("out_proj"))?,
            layer_norm2: LayerNorm::new(d, eps, vb.pp("layer_norm2"))?,
            fc1: Linear::new(d, inter, true, vb.pp("mlp.fc1"))?,
            fc2: Linear::new(inter, d, true, vb.pp("mlp.fc2"))?,
            act,
            heads,
        })
    }

    fn mlp(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.forward(&self.fc1.forward(x)?)?)
    }

    pub(crate) fn forward(&self, x: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        let h = self.layer_norm1.forward(x)?;
        let a = attention::multi_head(
            &self.q_proj.forward(&h)?,
            &self.k_proj.forward(&h)?,
            &self.v_proj.forward(&h)?,
            self.heads,
            mask,
        )?;
        let x = (x + self.out_proj.forward(&a)?)?;
        &x + self.mlp(&self.layer_norm2.forward(&x)?)?
    }

    /// MaskCLIP's value path: `out_proj(v_proj(layer_norm1(x)))`, the attention output if every
    /// token attended only to itself.
    pub(crate) fn value_path(&self, x: &Tensor) -> Result<Tensor> {
        self.out_proj
            .forward(&self.v_proj.forward(&self.layer_norm1.forward(x)?)?)
    }

    /// The block with its attention replaced by the value path (residual and MLP kept).
    pub(crate) fn forward_value_only(&self, x: &Tensor) -> Result<Tensor> {
        let x = (x + self.value_path(x)?)?;
        &x + self.mlp(&self.layer_norm2.forward(&x)?)?
    }
}

/// Build one tower from a CLIP checkpoint (names are the hub's; no renames), naming the file
/// in any error.
pub(crate) fn load_tower<T>(
    weights: &Weights,
    dtype: DType,
    device: &Device,
    build: impl FnOnce(&ClipConfig, VarBuilder) -> Result<T>,
) -> std::result::Result<T, LoadError> {
    let cfg = ClipConfig::load(weights)?;
    let vb = weights.var_builder(dtype, device, str::to_string)?;
    build(&cfg, vb).map_err(|source| LoadError::Model {
        path: weights.display_path(),
        source,
    })
}
