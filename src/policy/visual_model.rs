//! The visual model of a policy (paper Table II's rows, [`super::visual`]): the one path from
//! frames to the policy's visual tokens. Training, validation, the rollout and the policy server
//! all call [`VisualModel::tokens`], so the tokens a policy trains on and the tokens it acts on
//! are computed by the same code (`tests/policy.rs` checks them bit for bit).
//!
//! Frames reach it as [`FrameInputs`]: nothing (blind), MetaWorld's privileged state, or DINOv2
//! patch features from [`VisualModel::features`]. Frozen DINOv2 features are what the stage-2
//! frame cache stores (f16, [`crate::data::feature_cache::as_stored`]): a rollout computes them
//! live and rounds them the same way, so it sees what training saw.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::mask_encoding::MaskEncoder;
use super::visual::{pooled_patches, state_tokens, VisualKind, STATE_TOKEN, STATE_TOKENS};
use super::PolicyError;
use crate::backbones::dinov2::Dinov2;
use crate::backbones::preprocess::Preprocess;
use crate::data::image::RgbImage;
use crate::pipeline::{dinov2_patch_features, FrozenModels};
use crate::slots::{SlotInit, StormModule};
use crate::util::rng::Rng;

/// `dinov2-ft` while it trains: DINOv2 on trainable variables, with the frozen model's
/// preprocessing. (Exported, the fine-tuned weights are the policy's frozen DINOv2.)
pub struct FineTunedDinov2 {
    pub net: Dinov2,
    pub pre: Preprocess,
}

impl FineTunedDinov2 {
    /// Patch features `(n, N, F)` of `images` (gradients reach the variables).
    pub fn features(&self, images: &[&RgbImage], device: &Device) -> Result<Tensor, PolicyError> {
        dinov2_patch_features(&self.net, &self.pre, images, device)
            .map_err(|e| PolicyError::Usage(e.to_string()))
    }
}

/// What the visual model reads of `n` frames.
pub enum FrameInputs<'a> {
    /// The blind model reads nothing.
    None,
    /// `state`: MetaWorld's 39-d observation per frame.
    State(Vec<&'a [f64]>),
    /// DINOv2 patch features `(n, N, F)`, as [`VisualModel::features`] gives them.
    Features(Tensor),
}

/// The tokens of `n` frames.
pub struct VisualTokens {
    /// `(n, V, C)`; `None` for the blind model.
    pub tokens: Option<Tensor>,
    /// Slot models: the slots `(n, K, D)` and their slot-attention masks `(n, K, N)`, before
    /// the detachment, for the refinement's loss and for recordings.
    pub slots: Option<(Tensor, Tensor)>,
}

/// One visual model: its kind, its slot module (slot kinds), its mask encoder (whose variables
/// are the policy's) and, for `dinov2-ft` in training, its DINOv2.
pub struct VisualModel {
    pub kind: VisualKind,
    /// DINOv2's patch grid at the policy's image size.
    pub grid: (usize, usize),
    /// `policy.dinov2_grid`: the pooling cells of the dense rows.
    pub pool_grid: usize,
    pub module: Option<StormModule>,
    pub mask_encoder: MaskEncoder,
    pub finetuned: Option<FineTunedDinov2>,
    pub device: Device,
}

impl VisualModel {
    /// DINOv2 patch features `(n, N, F)` of `images`: the fine-tuned DINOv2's while it trains;
    /// the frozen one's, rounded as the frame cache stores them, for the cached kinds; the
    /// frozen one's as computed for an exported `dinov2-ft` (never cached).
    pub fn features(
        &self,
        models: &FrozenModels,
        images: &[&RgbImage],
        device: &Device,
    ) -> Result<Tensor, PolicyError> {
        let usage = |e: crate::pipeline::Error| PolicyError::Usage(e.to_string());
        Ok(match &self.finetuned {
            Some(ft) => ft.features(images, device)?,
            None if self.kind.trains_backbone() => {
                models.dinov2_features(images, device).map_err(usage)?
            }
            None => crate::data::feature_cache::as_stored(
                &models.dinov2_features(images, device).map_err(usage)?,
            )?,
        })
    }

    /// The policy's visual tokens of `n` frames. Slot models draw their initial slots from
    /// `init` (and `noise` where the conditioning samples); a detached model's tokens carry no
    /// gradient back to its module (paper §III-C).
    pub fn tokens(
        &self,
        input: &FrameInputs,
        init: Option<&SlotInit>,
        noise: &mut Rng,
    ) -> Result<VisualTokens, PolicyError> {
        let none = || PolicyError::Usage(format!("visual model `{}`: wrong inputs", self.kind));
        Ok(match (self.kind, input) {
            (VisualKind::None, _) => VisualTokens {
                tokens: None,
                slots: None,
            },
            (VisualKind::State, FrameInputs::State(states)) => {
                let mut rows = Vec::with_capacity(states.len() * STATE_TOKENS * STATE_TOKEN);
                for s in states {
                    rows.extend(state_tokens(s).map_err(PolicyError::Usage)?);
                }
                let shape = (states.len(), STATE_TOKENS, STATE_TOKEN);
                let t = Tensor::from_vec(rows, shape, &self.device)?;
                VisualTokens {
                    tokens: Some(t),
                    slots: None,
                }
            }
            (k, FrameInputs::Features(f)) if k.pools_patches() => VisualTokens {
                tokens: Some(pooled_patches(f, self.grid, self.pool_grid)?),
                slots: None,
            },
            (k, FrameInputs::Features(f)) if k.uses_slots() => {
                let module = self.module.as_ref().ok_or_else(none)?;
                let init = init.ok_or_else(|| {
                    PolicyError::Usage("a slot model needs its initial slots: reset first".into())
                })?;
                let (slots, masks) = module.encode(f, init, noise)?;
                let (s, m) = if k.detached() {
                    (slots.detach(), masks.detach())
                } else {
                    (slots.clone(), masks.clone())
                };
                let code = self.mask_encoder.forward(&m)?;
                let tokens = Tensor::cat(&[s, code.to_dtype(slots.dtype())?], 2)?;
                VisualTokens {
                    tokens: Some(tokens),
                    slots: Some((slots, masks)),
                }
            }
            _ => return Err(none()),
        })
    }
}

/// CLIP-text embeddings `(E)` of instructions (the task token) and nouns (the slots'
/// initialisation), one text at a time and memoised, as training and the rollout both take them.
#[derive(Default)]
pub struct TextEmbeddings {
    cache: HashMap<String, Tensor>,
}

impl TextEmbeddings {
    pub fn get(&mut self, models: &FrozenModels, text: &str) -> Result<Tensor, PolicyError> {
        if let Some(t) = self.cache.get(text) {
            return Ok(t.clone());
        }
        let t = models
            .text_embeddings(&[text])
            .map_err(|e| PolicyError::Usage(e.to_string()))?
            .get(0)?;
        self.cache.insert(text.to_string(), t.clone());
        Ok(t)
    }

    /// An embedding computed before (every text of a run is embedded when it starts).
    pub fn known(&self, text: &str) -> Result<&Tensor, PolicyError> {
        self.cache
            .get(text)
            .ok_or_else(|| PolicyError::Usage(format!("no text embedding for {text:?}")))
    }

    /// Initial slots for frames whose chosen nouns are `chosen` (at most `k` each, in slot
    /// order; [`SlotInit::from_nouns`]), from embeddings computed before.
    pub fn slot_init(
        &self,
        chosen: &[Vec<String>],
        k: usize,
        text_dim: usize,
        device: &Device,
    ) -> Result<SlotInit, PolicyError> {
        Ok(SlotInit::from_nouns(
            chosen,
            k,
            text_dim,
            |names| {
                let rows = names
                    .iter()
                    .map(|n| {
                        self.known(n)
                            .cloned()
                            .map_err(|e| candle_core::Error::Msg(e.to_string()))
                    })
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::stack(&rows, 0)
            },
            device,
        )?)
    }
}
