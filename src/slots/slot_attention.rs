//! Slot Attention (Locatello et al. 2020) exactly as DINOSAUR runs it (OCLF
//! `ocl/perceptual_grouping.py::SlotAttention`): one head, no q/k/v bias, 3 iterations.
//!
//! Per iteration: `q = LN(slots) Wq`; logits `q kᵀ / √D`; **softmax over the slot axis** (slots
//! compete for each patch); the pre-renormalisation attention is kept as the masks `m_k`; the
//! weights are renormalised over patches as `(a + ε) / Σ_n (a + ε)` (ε added before the sum, as
//! OCLF and the original do); updates `= a · v`; `slots = GRU(updates, slots)`; then the residual
//! MLP `slots + MLP(LN(slots))` with hidden width 4D.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::nn::gru::GruCell;
use crate::nn::mlp::Mlp;
use crate::nn::norm::LayerNorm;
use crate::nn::{matmul, Linear};

#[derive(Debug, Clone)]
pub struct SlotAttention {
    norm_input: LayerNorm,
    norm_slots: LayerNorm,
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    gru: GruCell,
    ff_mlp: Mlp,
    iterations: usize,
    eps: f64,
    scale: f64,
}

impl SlotAttention {
    pub fn new(
        dim: usize,
        iterations: usize,
        eps: f64,
        ln_eps: f64,
        mlp_factor: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            norm_input: LayerNorm::new(dim, ln_eps, vb.pp("norm_input"))?,
            norm_slots: LayerNorm::new(dim, ln_eps, vb.pp("norm_slots"))?,
            to_q: Linear::new(dim, dim, false, vb.pp("to_q"))?,
            to_k: Linear::new(dim, dim, false, vb.pp("to_k"))?,
            to_v: Linear::new(dim, dim, false, vb.pp("to_v"))?,
            gru: GruCell::new(dim, dim, vb.pp("gru"))?,
            ff_mlp: Mlp::new(
                &[dim, mlp_factor * dim, dim],
                true,
                true,
                ln_eps,
                vb.pp("ff_mlp"),
            )?,
            iterations,
            eps,
            scale: (dim as f64).powf(-0.5),
        })
    }

    /// `inputs` `(B, N, D)` (after the input MLP), `init` `(B, K, D)`.
    /// Returns the slots `(B, K, D)` and the last iteration's masks `(B, K, N)` (sum to 1 over K).
    pub fn forward(&self, inputs: &Tensor, init: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = self.norm_input.forward(inputs)?;
        let k = self.to_k.forward(&x)?;
        let v = self.to_v.forward(&x)?;
        let kt = k.transpose(1, 2)?.contiguous()?;
        let mut slots = init.clone();
        let mut masks = None;
        for _ in 0..self.iterations {
            let prev = slots.clone();
            let q = self.to_q.forward(&self.norm_slots.forward(&slots)?)?;
            let logits = (matmul(&q, &kt)? * self.scale)?; // (B, K, N)
                                                           // Softmax over slots (dim 1), which candle's fused kernel does not cover.
            let attn = crate::nn::fused::softmax(&logits, 1)?;
            let w = (&attn + self.eps)?;
            let w = w.broadcast_div(&w.sum_keepdim(D::Minus1)?)?;
            let updates = matmul(&w, &v)?; // (B, K, D)
            slots = self.gru.forward(&updates, &prev)?;
            slots = self.ff_mlp.forward(&slots)?;
            masks = Some(attn);
        }
        let masks = match masks {
            Some(m) => m,
            None => candle_core::bail!("slot attention needs at least one iteration"),
        };
        Ok((slots, masks))
    }
}
