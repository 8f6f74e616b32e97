//! A pre-LayerNorm transformer layer (`x + MHA(LN(x))`, `x + FFN(LN(x))`, GELU), the block of the
//! stage-2 policy's decoder. Dropout draws its masks from the caller's seeded generator, so a
//! resumed training run drops the same units (candle's own dropout uses an unseeded RNG).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::multi_head;
use super::norm::LayerNorm;
use super::Linear;
use crate::util::rng::Rng;

/// Dropout while training: probability and the generator of the masks.
pub struct Dropout<'a> {
    pub p: f64,
    pub rng: &'a mut Rng,
}

impl Dropout<'_> {
    /// Zero each element with probability p and scale the rest by 1/(1−p).
    pub fn apply(&mut self, x: &Tensor) -> Result<Tensor> {
        if self.p <= 0.0 {
            return Ok(x.clone());
        }
        let keep = 1.0 - self.p;
        let mask: Vec<f32> = (0..x.elem_count())
            .map(|_| {
                if self.rng.uniform() < keep {
                    (1.0 / keep) as f32
                } else {
                    0.0
                }
            })
            .collect();
        x.mul(&Tensor::from_vec(mask, x.dims(), x.device())?)
    }
}

#[derive(Debug, Clone)]
pub struct TransformerLayer {
    heads: usize,
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl TransformerLayer {
    pub fn new(dim: usize, heads: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || dim % heads != 0 {
            candle_core::bail!("width {dim} is not divisible into {heads} attention heads");
        }
        Ok(Self {
            heads,
            ln1: LayerNorm::new(dim, 1e-5, vb.pp("ln1"))?,
            q: Linear::new(dim, dim, true, vb.pp("q"))?,
            k: Linear::new(dim, dim, true, vb.pp("k"))?,
            v: Linear::new(dim, dim, true, vb.pp("v"))?,
            out: Linear::new(dim, dim, true, vb.pp("out"))?,
            ln2: LayerNorm::new(dim, 1e-5, vb.pp("ln2"))?,
            fc1: Linear::new(dim, ff, true, vb.pp("fc1"))?,
            fc2: Linear::new(ff, dim, true, vb.pp("fc2"))?,
        })
    }

    /// `x` `(B, T, D)`; `mask` an additive `(T, T)` attention mask (e.g. causal).
    pub fn forward(
        &self,
        x: &Tensor,
        mask: Option<&Tensor>,
        mut dropout: Option<&mut Dropout>,
    ) -> Result<Tensor> {
        let h = self.ln1.forward(x)?;
        let a = multi_head(
            &self.q.forward(&h)?,
            &self.k.forward(&h)?,
            &self.v.forward(&h)?,
            self.heads,
            mask,
        )?;
        let mut a = self.out.forward(&a)?;
        if let Some(d) = dropout.as_deref_mut() {
            a = d.apply(&a)?;
        }
        let x = (x + a)?;
        let h = self.ln2.forward(&x)?;
        let mut f = self
            .fc2
            .forward(&super::Activation::Gelu.forward(&self.fc1.forward(&h)?)?)?;
        if let Some(d) = dropout {
            f = d.apply(&f)?;
        }
        x + f
    }
}
