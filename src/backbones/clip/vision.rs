//! CLIP vision tower + visual projection, with the position embedding interpolated (bicubic, as
//! transformers' `interpolate_pos_encoding=True`) for inputs other than the pre-training size.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::{load_tower, ClipConfig, ClipVisionConfig, EncoderLayer};
use crate::backbones::{grid_for, Backbone, Features, LoadError, Weights};
use crate::nn::interp::{self, Filter, Scale};
use crate::nn::norm::LayerNorm;
use crate::nn::{patch_embed, Linear};

/// Outputs for a batch of images.
#[derive(Debug, Clone)]
pub struct VisionOutput {
    /// `(B, 1 + N, D)` encoder output, before `post_layernorm` (transformers' `last_hidden_state`).
    pub last_hidden_state: Tensor,
    /// `(B, P)` = `visual_projection(post_layernorm(CLS))`.
    pub image_embeds: Tensor,
    pub grid: (usize, usize),
}

#[derive(Debug, Clone)]
pub struct ClipVision {
    pub cfg: ClipVisionConfig,
    pub projection_dim: usize,
    class_embedding: Tensor,
    patch_weight: Tensor,
    position_embedding: Tensor,
    pre_layrnorm: LayerNorm,
    pub(crate) layers: Vec<EncoderLayer>,
    pub(crate) post_layernorm: LayerNorm,
    pub(crate) visual_projection: Linear,
}

impl ClipVision {
    /// `vb` is the checkpoint root (holding `vision_model.*` and `visual_projection`).
    pub fn new(cfg: &ClipConfig, vb: VarBuilder) -> Result<Self> {
        let v = &cfg.vision_config;
        let vm = vb.pp("vision_model");
        let g = v.image_size / v.patch_size;
        let layers = (0..v.num_hidden_layers)
            .map(|i| {
                EncoderLayer::new(
                    v.hidden_size,
                    v.intermediate_size,
                    v.num_attention_heads,
                    v.hidden_act,
                    v.layer_norm_eps,
                    vm.pp(format!("encoder.layers.{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: v.clone(),
            projection_dim: cfg.projection_dim,
            class_embedding: vm.get(v.hidden_size, "embeddings.class_embedding")?,
            patch_weight: vm.get(
                (v.hidden_size, v.num_channels, v.patch_size, v.patch_size),
                "embeddings.patch_embedding.weight",
            )?,
            position_embedding: vm.get(
                (1 + g * g, v.hidden_size),
                "embeddings.position_embedding.weight",
            )?,
            // Sic: the hub files spell it `pre_layrnorm`.
            pre_layrnorm: LayerNorm::new(v.hidden_size, v.layer_norm_eps, vm.pp("pre_layrnorm"))?,
            layers,
            post_layernorm: LayerNorm::new(
                v.hidden_size,
                v.layer_norm_eps,
                vm.pp("post_layernorm"),
            )?,
            visual_projection: Linear::new(
                v.hidden_size,
                cfg.projection_dim,
                false,
                vb.pp("visual_projection"),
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

    fn position_embeddings_for(&self, h: usize, w: usize, grid: (usize, usize)) -> Result<Tensor> {
        let g = self.cfg.image_size / self.cfg.patch_size;
        let (gh, gw) = grid;
        if gh * gw == g * g && h == w {
            return Ok(self.position_embedding.clone());
        }
        let d = self.cfg.hidden_size;
        let cls = self.position_embedding.narrow(0, 0, 1)?;
        let pe = self
            .position_embedding
            .narrow(0, 1, g * g)?
            .to_dtype(DType::F32)?
            .reshape((g, g, d))?
            .permute((2, 0, 1))?
            .contiguous()?;
        let pe = interp::resize(&pe, gh, gw, Filter::Bicubic(Scale::FromSizes))?
            .permute((1, 2, 0))?
            .reshape((gh * gw, d))?
            .to_dtype(cls.dtype())?;
        Tensor::cat(&[cls, pe], 0)
    }

    /// Embeddings + `pre_layrnorm`: the encoder input `(B, 1 + N, D)`.
    pub(crate) fn embed(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (b, _, h, w) = pixels.dims4()?;
        let grid = self.patch_grid(h, w)?;
        let pixels = pixels.to_dtype(self.patch_weight.dtype())?;
        let patches = patch_embed(&pixels, &self.patch_weight, None)?;
        let d = self.cfg.hidden_size;
        let cls = self.class_embedding.reshape((1, 1, d))?.expand((b, 1, d))?;
        let x = Tensor::cat(&[cls, patches], 1)?
            .broadcast_add(&self.position_embeddings_for(h, w, grid)?)?;
        Ok((self.pre_layrnorm.forward(&x)?, grid))
    }

    pub fn forward_full(&self, pixels: &Tensor) -> Result<VisionOutput> {
        let (mut x, grid) = self.embed(pixels)?;
        for layer in &self.layers {
            x = layer.forward(&x, None)?;
        }
        let cls = self
            .post_layernorm
            .forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?;
        let image_embeds = self.visual_projection.forward(&cls)?;
        Ok(VisionOutput {
            last_hidden_state: x,
            image_embeds,
            grid,
        })
    }
}

impl Backbone for ClipVision {
    fn patch_grid(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        grid_for(h, w, self.cfg.patch_size, "clip vision")
    }

    fn feature_dim(&self) -> usize {
        self.cfg.hidden_size
    }

    /// Encoder patch tokens before `post_layernorm` (not in the text space: see `ClipDense`).
    fn patch_features(&self, pixels: &Tensor) -> Result<Tensor> {
        let out = self.forward_full(pixels)?;
        Ok(Features::split(&out.last_hidden_state, 0, out.grid)?.patches)
    }
}
