//! Initial slots (paper §III-A, "Lightweight language conditioning").
//!
//! STORM initialises the first slots from CLIP-text embeddings of the nouns in the image,
//! `init_k = Linear(z_k)`, and the remaining (free) slots from learned per-slot vectors, mixed by
//! the conditioning mask exactly as CTRL-O's `LangConditioning`:
//! `init_k = m_k · Linear(z_k) + (1 − m_k) · free_k`, free slots initialised `0.01 · N(0, 1)`.
//! DINOSAUR's shared-Gaussian initialisation (`μ + exp(log σ) · ε`, both `(1, 1, D)` and
//! xavier-uniform) is selectable for unconditioned baselines; its noise comes from the caller's
//! seeded generator, so evaluation is reproducible.

use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::init::xavier_uniform;
use crate::nn::Linear;
use crate::util::rng::Rng;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConditioningKind {
    /// Conditioned slots from noun embeddings, free slots learned per slot (STORM).
    #[default]
    Nouns,
    /// All slots sampled from one learned Gaussian (DINOSAUR); nouns are ignored.
    SharedGaussian,
}

/// What the conditioning consumes for a batch.
#[derive(Debug, Clone)]
pub struct SlotInit {
    /// `(B, K, E)` noun embeddings, conditioned slots first; rows past a mask of 0 are ignored.
    pub text: Tensor,
    /// `(B, K)` 1 for conditioned slots, 0 for free ones (f32).
    pub mask: Tensor,
}

impl SlotInit {
    /// The one noun → initial-slot path of stage 1, object discovery and stage 2: per batch
    /// item the nouns its first slots are conditioned on (at most `k`, in slot order; from
    /// `data::nouns_select` or an instruction's nouns), each embedded by `embed` (CLIP text,
    /// `(n, E)` for n nouns; computed or read from a cache), zero rows and mask 0 for the free
    /// slots.
    pub fn from_nouns(
        nouns: &[Vec<String>],
        k: usize,
        text_dim: usize,
        mut embed: impl FnMut(&[&str]) -> Result<Tensor>,
        device: &candle_core::Device,
    ) -> Result<Self> {
        let mut texts = Vec::with_capacity(nouns.len());
        let mut mask = Vec::with_capacity(nouns.len() * k);
        for item in nouns {
            if item.len() > k {
                candle_core::bail!(
                    "{} nouns ({}) for {k} slots: select at most K first",
                    item.len(),
                    item.join(", ")
                );
            }
            let mut rows = Vec::with_capacity(k);
            if !item.is_empty() {
                let names: Vec<&str> = item.iter().map(String::as_str).collect();
                let emb = embed(&names)?;
                for j in 0..names.len() {
                    rows.push(emb.get(j)?);
                }
            }
            for _ in rows.len()..k {
                rows.push(Tensor::zeros(text_dim, candle_core::DType::F32, device)?);
            }
            texts.push(Tensor::stack(&rows, 0)?);
            mask.extend((0..k).map(|j| (j < item.len()) as u8 as f32));
        }
        Ok(Self {
            text: Tensor::stack(&texts, 0)?,
            mask: Tensor::from_vec(mask, (nouns.len(), k), device)?,
        })
    }
}

/// The generator that draws which nouns condition item `key` (a step, an image index) of a run
/// seeded `seed`: one mixing for every caller, so a run and its resumption draw the same nouns.
pub fn noun_rng(seed: u64, key: u64) -> Rng {
    Rng::stream(seed ^ key.wrapping_mul(0x9E37_79B9), "nouns")
}

#[derive(Debug, Clone)]
pub enum Conditioning {
    Nouns {
        language: Linear,
        slots_free: Tensor,
    },
    SharedGaussian {
        slots_mu: Tensor,
        slots_logsigma: Tensor,
    },
}

impl Conditioning {
    pub fn new(
        kind: ConditioningKind,
        num_slots: usize,
        slot_dim: usize,
        text_dim: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(match kind {
            ConditioningKind::Nouns => Conditioning::Nouns {
                language: Linear::new(text_dim, slot_dim, true, vb.pp("language"))?,
                slots_free: vb.get_with_hints(
                    (1, num_slots, slot_dim),
                    "slots_free",
                    Init::Randn {
                        mean: 0.0,
                        stdev: 0.01,
                    },
                )?,
            },
            ConditioningKind::SharedGaussian => Conditioning::SharedGaussian {
                slots_mu: vb.get_with_hints(
                    (1, 1, slot_dim),
                    "slots_mu",
                    xavier_uniform(slot_dim, slot_dim),
                )?,
                slots_logsigma: vb.get_with_hints(
                    (1, 1, slot_dim),
                    "slots_logsigma",
                    xavier_uniform(slot_dim, slot_dim),
                )?,
            },
        })
    }

    /// Initial slots `(B, K, D)`.
    pub fn forward(&self, init: &SlotInit, num_slots: usize, rng: &mut Rng) -> Result<Tensor> {
        let b = init.mask.dim(0)?;
        match self {
            Conditioning::Nouns {
                language,
                slots_free,
            } => {
                let d = slots_free.dim(2)?;
                let cond = language.forward(&init.text)?;
                let m = init.mask.unsqueeze(2)?;
                let free = slots_free.expand((b, num_slots, d))?;
                cond.broadcast_mul(&m)? + free.broadcast_mul(&(1.0 - &m)?)?
            }
            Conditioning::SharedGaussian {
                slots_mu,
                slots_logsigma,
            } => {
                let d = slots_mu.dim(2)?;
                let noise = Tensor::from_vec(
                    rng.normal_vec(b * num_slots * d, 0.0, 1.0),
                    (b, num_slots, d),
                    slots_mu.device(),
                )?;
                slots_mu.broadcast_add(&slots_logsigma.exp()?.broadcast_mul(&noise)?)
            }
        }
    }
}
