//! Level 2: the STORM object-centric module (paper §III-A), trained in stage 1 and refined in
//! stage 2. It knows no backbone: it takes frozen feature tensors whose widths come from
//! [`SlotsConfig`].
//!
//! `features (B, N, F)` → input MLP (LN → Linear F→H → ReLU → Linear H→D) → slot attention from
//! the [`conditioning`] initial slots → slots `(B, K, D)` and masks `m_k` `(B, K, N)` → MLP decoder
//! → reconstruction `(B, N, F)` and decoder masks `(B, K, N)`.

pub mod conditioning;
pub mod decoder;
pub mod losses;
pub mod slot_attention;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

pub use conditioning::{noun_rng, Conditioning, ConditioningKind, SlotInit};
pub use decoder::MlpDecoder;
pub use losses::{LossConfig, StormLosses};
pub use slot_attention::SlotAttention;

use crate::nn::mlp::Mlp;
use crate::util::rng::Rng;

/// Sizes and choices of the STORM module. Defaults are the paper's (K = 7, slot dim 256,
/// 3 iterations, decoder 3 × 2048). The three widths set by the backbones (`feature_dim`,
/// `num_patches`, `text_dim`; 768, 256 and 512 for DINOv2-B/14 at 224 and CLIP ViT-B/16) default
/// to 0, meaning "take them from the backbones" when a run resolves its config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlotsConfig {
    /// K.
    pub num_slots: usize,
    /// D: slot and attention width.
    pub slot_dim: usize,
    /// F: width of the frozen patch features (the reconstruction target).
    pub feature_dim: usize,
    /// N: patches per image (the decoder's position embedding has one row per patch).
    pub num_patches: usize,
    /// E: width of the CLIP text embeddings (and of the dense CLIP features).
    pub text_dim: usize,
    /// Hidden width of the input MLP (DINOSAUR: F; CTRL-O: 2F). `None` = F.
    pub input_hidden: Option<usize>,
    /// Slot-attention iterations.
    pub iterations: usize,
    /// ε of the slot-attention renormalisation.
    pub eps: f64,
    /// Hidden widths of the MLP decoder.
    pub decoder_hidden: Vec<usize>,
    /// Residual-MLP width factor inside slot attention.
    pub mlp_factor: usize,
    /// LayerNorm ε (torch's default, which DINOSAUR uses).
    pub ln_eps: f64,
    pub conditioning: ConditioningKind,
}

impl Default for SlotsConfig {
    fn default() -> Self {
        Self {
            num_slots: 7,
            slot_dim: 256,
            feature_dim: 0,
            num_patches: 0,
            text_dim: 0,
            input_hidden: None,
            iterations: 3,
            eps: 1e-8,
            decoder_hidden: vec![2048, 2048, 2048],
            mlp_factor: 4,
            ln_eps: 1e-5,
            conditioning: ConditioningKind::Nouns,
        }
    }
}

impl SlotsConfig {
    /// Check the choices a config file makes (the backbone widths may still be 0 = unresolved).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("slot_dim", self.slot_dim),
            ("iterations", self.iterations),
            ("mlp_factor", self.mlp_factor),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(format!("slots.{name} must be positive, got 0"));
            }
        }
        if self.num_slots < 2 {
            return Err(format!(
                "slots.num_slots must be at least 2 (l_pen divides by log K), got {}",
                self.num_slots
            ));
        }
        if self.decoder_hidden.contains(&0) {
            return Err(format!(
                "slots.decoder_hidden must be positive widths, got {:?}",
                self.decoder_hidden
            ));
        }
        Ok(())
    }

    /// [`Self::validate`] plus the backbone widths, which a module needs.
    pub fn validate_resolved(&self) -> std::result::Result<(), String> {
        self.validate()?;
        for (name, v) in [
            ("feature_dim", self.feature_dim),
            ("num_patches", self.num_patches),
            ("text_dim", self.text_dim),
        ] {
            if v == 0 {
                return Err(format!("slots.{name} is 0: it must be set, or filled from the backbones before building the module"));
            }
        }
        Ok(())
    }
}

/// Outputs of one forward pass.
#[derive(Debug, Clone)]
pub struct SlotOutput {
    /// `(B, K, D)`.
    pub slots: Tensor,
    /// Slot-attention masks `m_k` `(B, K, N)`, last iteration, before renormalisation.
    pub attn_masks: Tensor,
    /// Decoder alpha masks `(B, K, N)` (what object discovery is scored on).
    pub decoder_masks: Tensor,
    /// `(B, N, F)`.
    pub reconstruction: Tensor,
}

#[derive(Debug, Clone)]
pub struct StormModule {
    pub cfg: SlotsConfig,
    input_mlp: Mlp,
    conditioning: Conditioning,
    slot_attention: SlotAttention,
    decoder: MlpDecoder,
}

impl StormModule {
    pub fn new(cfg: &SlotsConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate_resolved().map_err(candle_core::Error::Msg)?;
        let hidden = cfg.input_hidden.unwrap_or(cfg.feature_dim);
        Ok(Self {
            cfg: cfg.clone(),
            input_mlp: Mlp::new(
                &[cfg.feature_dim, hidden, cfg.slot_dim],
                true,
                false,
                cfg.ln_eps,
                vb.pp("input_mlp"),
            )?,
            conditioning: Conditioning::new(
                cfg.conditioning,
                cfg.num_slots,
                cfg.slot_dim,
                cfg.text_dim,
                vb.pp("conditioning"),
            )?,
            slot_attention: SlotAttention::new(
                cfg.slot_dim,
                cfg.iterations,
                cfg.eps,
                cfg.ln_eps,
                cfg.mlp_factor,
                vb.pp("slot_attention"),
            )?,
            decoder: MlpDecoder::new(
                cfg.slot_dim,
                &cfg.decoder_hidden,
                cfg.feature_dim,
                cfg.num_patches,
                cfg.ln_eps,
                vb.pp("decoder"),
            )?,
        })
    }

    /// `features` `(B, N, F)` frozen patch features; `init` the noun embeddings and mask; `rng`
    /// feeds the shared-Gaussian initialisation (unused by noun conditioning).
    pub fn forward(&self, features: &Tensor, init: &SlotInit, rng: &mut Rng) -> Result<SlotOutput> {
        let (_, n, f) = features.dims3()?;
        if f != self.cfg.feature_dim || n != self.cfg.num_patches {
            candle_core::bail!(
                "features of shape {:?} given; this module was built for {} patches of {} (slots.num_patches, slots.feature_dim)",
                features.dims(),
                self.cfg.num_patches,
                self.cfg.feature_dim
            );
        }
        let x = self.input_mlp.forward(features)?;
        let init_slots = self.conditioning.forward(init, self.cfg.num_slots, rng)?;
        let (slots, attn_masks) = self.slot_attention.forward(&x, &init_slots)?;
        let (reconstruction, decoder_masks) = self.decoder.forward(&slots)?;
        Ok(SlotOutput {
            slots,
            attn_masks,
            decoder_masks,
            reconstruction,
        })
    }

    /// The stage-1 objective for this output (paper Eq. 4). `l_sem` and `l_pen` use the
    /// slot-attention masks, as the paper specifies (§III-A).
    pub fn losses(
        &self,
        out: &SlotOutput,
        target: &Tensor,
        dense_clip: &Tensor,
        init: &SlotInit,
        cfg: &LossConfig,
    ) -> Result<StormLosses> {
        let l_rec = losses::l_rec(&out.reconstruction, target)?;
        let l_sem = losses::l_sem(
            &out.attn_masks,
            dense_clip,
            &init.text,
            &init.mask,
            cfg.tau,
            cfg.negatives,
        )?;
        let l_pen = losses::l_pen(&out.attn_masks)?;
        let total = ((&l_rec + (&l_sem * cfg.w_sem)?)? + (&l_pen * cfg.w_pen)?)?;
        Ok(StormLosses {
            l_rec,
            l_sem,
            l_pen,
            total,
        })
    }
}
