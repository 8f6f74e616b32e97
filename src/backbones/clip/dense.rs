//! Dense CLIP patch features by the training-free MaskCLIP recipe (Zhou et al. 2022), the
//! `F_CLIP` that STORM's semantic loss pools under each slot mask (paper Eq. 2).
//!
//! The vision tower runs up to its last block. In the last block, query–key attention is skipped,
//! since CLIP's final attention mixes global context into every token and blurs locality:
//! - [`DenseMode::Value`] (default): `out_proj(v_proj(layer_norm1(x)))` alone;
//! - [`DenseMode::MaskClip`]: that plus the block's residual and MLP.
//!
//! Then `post_layernorm`, CLS dropped, `visual_projection`: patch features in the joint
//! image–text space, `(B, N, P)`, comparable with the text embeddings without a learned head.

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use super::ClipVision;
use crate::backbones::{Backbone, LoadError, Weights};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DenseMode {
    #[default]
    Value,
    MaskClip,
}

#[derive(Debug, Clone)]
pub struct ClipDense {
    pub vision: ClipVision,
    pub mode: DenseMode,
}

impl ClipDense {
    pub fn new(vision: ClipVision, mode: DenseMode) -> Self {
        Self { vision, mode }
    }

    pub fn load(
        weights: &Weights,
        mode: DenseMode,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        Ok(Self::new(ClipVision::load(weights, dtype, device)?, mode))
    }

    /// Dense patch features `(B, N, P)` in this model's mode, and the patch grid.
    pub fn dense(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let (mut out, grid) = self.dense_modes(pixels, &[self.mode])?;
        Ok((out.remove(0), grid))
    }

    /// Dense features for several modes at the cost of one pass through the shared trunk.
    pub fn dense_modes(
        &self,
        pixels: &Tensor,
        modes: &[DenseMode],
    ) -> Result<(Vec<Tensor>, (usize, usize))> {
        let v = &self.vision;
        let (mut x, grid) = v.embed(pixels)?;
        let Some((last, rest)) = v.layers.split_last() else {
            candle_core::bail!("clip dense: the vision tower has no layers");
        };
        for layer in rest {
            x = layer.forward(&x, None)?;
        }
        let out = modes
            .iter()
            .map(|mode| {
                let y = match mode {
                    DenseMode::Value => last.value_path(&x)?,
                    DenseMode::MaskClip => last.forward_value_only(&x)?,
                };
                let n = y.dim(1)? - 1;
                let patches = v.post_layernorm.forward(&y.narrow(1, 1, n)?)?;
                v.visual_projection.forward(&patches)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((out, grid))
    }
}

impl Backbone for ClipDense {
    fn patch_grid(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        self.vision.patch_grid(h, w)
    }

    fn feature_dim(&self) -> usize {
        self.vision.projection_dim
    }

    fn patch_features(&self, pixels: &Tensor) -> Result<Tensor> {
        Ok(self.dense(pixels)?.0)
    }
}
