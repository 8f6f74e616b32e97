//! Segment Anything (Kirillov et al. 2023), from the Hugging Face `SamModel` checkpoint layout of
//! `facebook/sam-vit-{base,large,huge}` (`config.json` + safetensors).
//!
//! Mirrors transformers 5.27 `modeling_sam.py`: a ViT image encoder with windowed and global
//! attention and decomposed relative positions, followed by a convolutional neck
//! ([`image_encoder`]); a prompt encoder of points and boxes through random Fourier features
//! ([`prompt_encoder`]); a two-way-transformer mask decoder with IoU prediction and multimask
//! output ([`mask_decoder`]). On top: the automatic mask generator of segment-anything
//! ([`amg`]) and the SAM + DINOv2 region tokens of the baseline ([`regions`]).
//!
//! Mask-prompt inputs (`input_masks`) are not read: STORM never prompts SAM with masks, so the
//! `prompt_encoder.mask_embed.*` tensors are ignored and the dense embedding is always
//! `no_mask_embed`.

pub mod amg;
pub mod image_encoder;
pub mod mask_decoder;
pub mod prompt_encoder;
pub mod regions;

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{LoadError, Weights};
use crate::nn::Activation;
use image_encoder::ImageEncoder;
use mask_decoder::MaskDecoder;
use prompt_encoder::PromptEncoder;

/// `vision_config` of a `SamConfig` (the fields we read; transformers' defaults are ViT-H's
/// except where the hub files override them).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SamVisionConfig {
    #[serde(default = "d768")]
    pub hidden_size: usize,
    #[serde(default = "d256")]
    pub output_channels: usize,
    #[serde(default = "d12")]
    pub num_hidden_layers: usize,
    #[serde(default = "d12")]
    pub num_attention_heads: usize,
    #[serde(default = "d3")]
    pub num_channels: usize,
    #[serde(default = "d1024")]
    pub image_size: usize,
    #[serde(default = "d16")]
    pub patch_size: usize,
    #[serde(default = "gelu")]
    pub hidden_act: Activation,
    #[serde(default = "eps6")]
    pub layer_norm_eps: f64,
    #[serde(default = "yes")]
    pub qkv_bias: bool,
    #[serde(default = "four")]
    pub mlp_ratio: f64,
    #[serde(default = "yes")]
    pub use_abs_pos: bool,
    #[serde(default = "yes")]
    pub use_rel_pos: bool,
    #[serde(default = "d14")]
    pub window_size: usize,
    #[serde(default = "global_default")]
    pub global_attn_indexes: Vec<usize>,
    #[serde(default = "d128")]
    pub num_pos_feats: usize,
    #[serde(default)]
    pub mlp_dim: Option<usize>,
}

/// `prompt_encoder_config` of a `SamConfig`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SamPromptEncoderConfig {
    #[serde(default = "d256")]
    pub hidden_size: usize,
    #[serde(default = "d1024")]
    pub image_size: usize,
    #[serde(default = "d16")]
    pub patch_size: usize,
    #[serde(default = "d4")]
    pub num_point_embeddings: usize,
}

/// `mask_decoder_config` of a `SamConfig`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SamMaskDecoderConfig {
    #[serde(default = "d256")]
    pub hidden_size: usize,
    #[serde(default = "relu")]
    pub hidden_act: Activation,
    #[serde(default = "d2048")]
    pub mlp_dim: usize,
    #[serde(default = "d2")]
    pub num_hidden_layers: usize,
    #[serde(default = "d8")]
    pub num_attention_heads: usize,
    #[serde(default = "d2")]
    pub attention_downsample_rate: usize,
    #[serde(default = "d3")]
    pub num_multimask_outputs: usize,
    #[serde(default = "d3")]
    pub iou_head_depth: usize,
    #[serde(default = "d256")]
    pub iou_head_hidden_dim: usize,
    #[serde(default = "eps6")]
    pub layer_norm_eps: f64,
}

/// `config.json` of a `SamModel`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SamConfig {
    pub vision_config: SamVisionConfig,
    pub prompt_encoder_config: SamPromptEncoderConfig,
    pub mask_decoder_config: SamMaskDecoderConfig,
    #[serde(default)]
    pub model_type: Option<String>,
}

fn d2() -> usize {
    2
}
fn d3() -> usize {
    3
}
fn d4() -> usize {
    4
}
fn d8() -> usize {
    8
}
fn d12() -> usize {
    12
}
fn d14() -> usize {
    14
}
fn d16() -> usize {
    16
}
fn d128() -> usize {
    128
}
fn d256() -> usize {
    256
}
fn d768() -> usize {
    768
}
fn d1024() -> usize {
    1024
}
fn d2048() -> usize {
    2048
}
fn eps6() -> f64 {
    1e-6
}
fn four() -> f64 {
    4.0
}
fn yes() -> bool {
    true
}
fn gelu() -> Activation {
    Activation::Gelu
}
fn relu() -> Activation {
    Activation::Relu
}
fn global_default() -> Vec<usize> {
    vec![2, 5, 8, 11]
}

impl SamVisionConfig {
    pub fn mlp_dim(&self) -> usize {
        self.mlp_dim
            .unwrap_or((self.hidden_size as f64 * self.mlp_ratio) as usize)
    }

    /// The side of the image-embedding grid, `image_size / patch_size`.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
}

impl SamConfig {
    /// The hub configs of `facebook/sam-vit-{base,large,huge}` (for cost measurements with random
    /// weights; a real checkpoint brings its own `config.json`).
    pub fn preset(name: &str) -> Option<Self> {
        let (d, l, h, global) = match name {
            "base" | "vit-b" => (768, 12, 12, vec![2, 5, 8, 11]),
            "large" | "vit-l" => (1024, 24, 16, vec![5, 11, 17, 23]),
            "huge" | "vit-h" => (1280, 32, 16, vec![7, 15, 23, 31]),
            _ => return None,
        };
        let mut cfg: SamConfig = serde_json::from_str(
            r#"{"vision_config": {}, "prompt_encoder_config": {}, "mask_decoder_config": {}}"#,
        )
        .expect("defaults parse");
        cfg.vision_config.hidden_size = d;
        cfg.vision_config.num_hidden_layers = l;
        cfg.vision_config.num_attention_heads = h;
        cfg.vision_config.global_attn_indexes = global;
        cfg.model_type = Some("sam".into());
        Some(cfg)
    }
}

/// Map the names of tied or older copies onto the ones [`Sam::new`] reads.
pub fn canonical_name(name: &str) -> String {
    // `prompt_encoder.shared_embedding` is tied to `shared_image_embedding`; a checkpoint may
    // store either copy.
    name.replace(
        "prompt_encoder.shared_embedding.",
        "shared_image_embedding.",
    )
}

/// SAM's random Fourier position encoding (Tancik et al. 2020) of coordinates in `[0, 1]²`:
/// `[sin(2π (2c − 1) G), cos(2π (2c − 1) G)]`, `G` the stored `(2, F)` Gaussian matrix.
#[derive(Debug, Clone)]
pub(crate) struct PositionalEmbedding {
    gaussian: Tensor,
}

impl PositionalEmbedding {
    fn new(num_pos_feats: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gaussian: vb.get((2, num_pos_feats), "positional_embedding")?,
        })
    }

    /// `coords` `(…, 2)` (x, y) in `[0, 1]` → `(…, 2F)`.
    pub(crate) fn forward(&self, coords: &Tensor) -> Result<Tensor> {
        let c = ((coords * 2.0)? - 1.0)?;
        let dims = c.dims().to_vec();
        let n: usize = dims[..dims.len() - 1].iter().product();
        let p = crate::nn::matmul(&c.reshape((n, 2))?, &self.gaussian)?;
        let p = (p * (2.0 * std::f64::consts::PI))?;
        let out = Tensor::cat(&[p.sin()?, p.cos()?], D::Minus1)?;
        let mut shape = dims[..dims.len() - 1].to_vec();
        shape.push(out.dim(1)?);
        out.reshape(shape)
    }
}

/// `SamImageProcessor`'s input: the longest side resized to `image_size` (bilinear, as torch
/// computes it; Pillow's bilinear agrees on upsampling up to its 8-bit rounding and is smoother
/// on downsampling), rescaled by 1/255, normalised with the ImageNet statistics, and zero-padded
/// at the bottom and right to `image_size²`. RGB `(h, w, 3)` u8 → `(3, S, S)` f32.
pub fn preprocess(
    rgb: &[u8],
    h: usize,
    w: usize,
    image_size: usize,
    device: &Device,
) -> Result<Tensor> {
    use super::preprocess::{IMAGENET_MEAN, IMAGENET_STD};
    if rgb.len() != h * w * 3 {
        candle_core::bail!("image buffer of {} bytes is not {h}x{w}x3", rgb.len());
    }
    let (rh, rw) = amg::resized_size(h, w, image_size);
    let x = Tensor::from_slice(rgb, (h, w, 3), device)?
        .to_dtype(DType::F32)?
        .permute((2, 0, 1))?
        .contiguous()?;
    let x = crate::nn::interp::resize(&x, rh, rw, crate::nn::interp::Filter::Bilinear)?;
    let x = (x.clamp(0f32, 255f32)? / 255.0)?;
    let mean = Tensor::from_slice(&IMAGENET_MEAN, (3, 1, 1), device)?;
    let std = Tensor::from_slice(&IMAGENET_STD, (3, 1, 1), device)?;
    let x = x.broadcast_sub(&mean)?.broadcast_div(&std)?;
    x.pad_with_zeros(1, 0, image_size - rh)?
        .pad_with_zeros(2, 0, image_size - rw)
}

/// Point and box prompts for a batch of `B` images, `P` prompts per image, in the pixel frame of
/// the model's input (`image_size` square, after the longest-side resize).
#[derive(Debug, Clone, Default)]
pub struct Prompts {
    /// `(B, P, N, 2)` point coordinates (x, y) and `(B, P, N)` labels as f32: 1 foreground,
    /// 0 background, −1 not-a-point, −10 padding (transformers' convention).
    pub points: Option<(Tensor, Tensor)>,
    /// `(B, P, 4)` boxes `(x1, y1, x2, y2)`.
    pub boxes: Option<Tensor>,
}

/// The mask decoder's outputs.
#[derive(Debug, Clone)]
pub struct SamOutput {
    /// `(B, P, M, 4g, 4g)` low-resolution mask logits (`pred_masks`), M = 3 with multimask
    /// output, 1 without.
    pub pred_masks: Tensor,
    /// `(B, P, M)` predicted IoU (`iou_scores`).
    pub iou_scores: Tensor,
}

/// A frozen SAM.
#[derive(Debug, Clone)]
pub struct Sam {
    pub cfg: SamConfig,
    shared_embedding: PositionalEmbedding,
    image_encoder: ImageEncoder,
    prompt_encoder: PromptEncoder,
    mask_decoder: MaskDecoder,
}

impl Sam {
    pub fn new(cfg: &SamConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.prompt_encoder_config.hidden_size != cfg.vision_config.output_channels
            || cfg.mask_decoder_config.hidden_size != cfg.vision_config.output_channels
            || 2 * cfg.vision_config.num_pos_feats != cfg.vision_config.output_channels
        {
            candle_core::bail!(
                "sam: inconsistent widths: vision output_channels {}, num_pos_feats {} (must be half), \
                 prompt encoder {}, mask decoder {}",
                cfg.vision_config.output_channels,
                cfg.vision_config.num_pos_feats,
                cfg.prompt_encoder_config.hidden_size,
                cfg.mask_decoder_config.hidden_size
            );
        }
        Ok(Self {
            cfg: cfg.clone(),
            shared_embedding: PositionalEmbedding::new(
                cfg.vision_config.num_pos_feats,
                vb.pp("shared_image_embedding"),
            )?,
            image_encoder: ImageEncoder::new(&cfg.vision_config, vb.pp("vision_encoder"))?,
            prompt_encoder: PromptEncoder::new(
                &cfg.prompt_encoder_config,
                vb.pp("prompt_encoder"),
            )?,
            mask_decoder: MaskDecoder::new(&cfg.mask_decoder_config, vb.pp("mask_decoder"))?,
        })
    }

    /// Load from a checkpoint directory, computing in `dtype` on `device`.
    pub fn load(
        weights: &Weights,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        let cfg: SamConfig = weights.config()?;
        if cfg.model_type.as_deref().is_some_and(|t| t != "sam") {
            return Err(LoadError::File {
                path: weights.dir.join("config.json"),
                message: format!(
                    "model_type is `{}`, expected `sam` (a SamModel checkpoint)",
                    cfg.model_type.as_deref().unwrap_or_default()
                ),
            });
        }
        let vb = weights.var_builder(dtype, device, canonical_name)?;
        Self::new(&cfg, vb).map_err(|source| LoadError::Model {
            path: weights.display_path(),
            source,
        })
    }

    /// The model's square input side (`vision_config.image_size`).
    pub fn image_size(&self) -> usize {
        self.cfg.vision_config.image_size
    }

    /// Image embeddings `(B, C, g, g)` of normalised, padded pixels `(B, 3, S, S)`
    /// (`get_image_embeddings`).
    pub fn image_embeddings(&self, pixels: &Tensor) -> Result<Tensor> {
        self.image_encoder.forward(pixels)
    }

    /// The dense positional encoding of the embedding grid, `(1, C, g, g)`
    /// (`get_image_wide_positional_embeddings`).
    pub fn image_positional_embeddings(&self, device: &Device) -> Result<Tensor> {
        let g =
            self.cfg.prompt_encoder_config.image_size / self.cfg.prompt_encoder_config.patch_size;
        let mut coords = Vec::with_capacity(g * g * 2);
        for i in 0..g {
            for j in 0..g {
                coords.push((j as f32 + 0.5) / g as f32);
                coords.push((i as f32 + 0.5) / g as f32);
            }
        }
        let c = Tensor::from_vec(coords, (g, g, 2), device)?
            .to_dtype(self.shared_embedding.gaussian.dtype())?;
        self.shared_embedding
            .forward(&c)?
            .permute((2, 0, 1))?
            .unsqueeze(0)?
            .contiguous()
    }

    /// Masks and IoU predictions for `prompts` on precomputed `image_embeddings` `(B, C, g, g)`.
    pub fn predict(
        &self,
        image_embeddings: &Tensor,
        prompts: &Prompts,
        multimask_output: bool,
    ) -> Result<SamOutput> {
        let b = image_embeddings.dim(0)?;
        let pe = self.image_positional_embeddings(image_embeddings.device())?;
        let sparse = self
            .prompt_encoder
            .forward(&self.shared_embedding, prompts, b)?;
        let dense = self.prompt_encoder.no_mask_embedding()?;
        let (pred_masks, iou_scores) = self.mask_decoder.forward(
            image_embeddings,
            &pe,
            sparse.as_ref(),
            &dense,
            multimask_output,
        )?;
        Ok(SamOutput {
            pred_masks,
            iou_scores,
        })
    }
}
