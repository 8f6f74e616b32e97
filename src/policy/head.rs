//! The action head on the `[ACT]` token (paper §III-C): a chunk of `H` future actions, either a
//! GMM per step (the method's head; robomimic's recipe, [`super::gmm`]) or a deterministic linear
//! map trained with MSE on normalised actions (the experiments' loss). Steps past the end of a
//! demonstration (`action_is_pad`) are left out of both losses.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::gmm::Mixture;
use crate::nn::Linear;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadKind {
    #[default]
    Mse,
    Gmm,
}

#[derive(Debug, Clone)]
pub enum ActionHead {
    Mse {
        out: Linear,
    },
    Gmm {
        means: Linear,
        scales: Linear,
        logits: Linear,
        modes: usize,
        min_std: f64,
    },
}

impl ActionHead {
    pub fn new(
        kind: HeadKind,
        dim: usize,
        chunk: usize,
        action_dim: usize,
        modes: usize,
        min_std: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(match kind {
            HeadKind::Mse => ActionHead::Mse {
                out: Linear::new(dim, chunk * action_dim, true, vb.pp("out"))?,
            },
            HeadKind::Gmm => ActionHead::Gmm {
                means: Linear::new(dim, chunk * modes * action_dim, true, vb.pp("means"))?,
                scales: Linear::new(dim, chunk * modes * action_dim, true, vb.pp("scales"))?,
                logits: Linear::new(dim, chunk * modes, true, vb.pp("logits"))?,
                modes,
                min_std,
            },
        })
    }

    fn mixture(&self, act: &Tensor, chunk: usize, a: usize) -> Result<Option<Mixture>> {
        let ActionHead::Gmm {
            means,
            scales,
            logits,
            modes,
            min_std,
        } = self
        else {
            return Ok(None);
        };
        let b = act.dim(0)?;
        let m = *modes;
        Ok(Some(Mixture::new(
            &means.forward(act)?.reshape((b, chunk, m, a))?,
            &scales.forward(act)?.reshape((b, chunk, m, a))?,
            &logits.forward(act)?.reshape((b, chunk, m))?,
            *min_std,
        )?))
    }

    /// Loss of the `[ACT]` outputs `act` `(B, D)` against normalised `actions` `(B, H, A)`;
    /// `pad` `(B, H)` is 1 where a step is padding. MSE: mean squared error per valid value;
    /// GMM: mean negative log-likelihood per valid step.
    pub fn loss(&self, act: &Tensor, actions: &Tensor, pad: &Tensor) -> Result<Tensor> {
        let (b, h, a) = actions.dims3()?;
        let valid = (1.0 - pad)?;
        let n_valid = (valid.sum_all()? + 1e-8)?;
        match self {
            ActionHead::Mse { out } => {
                let pred = out.forward(act)?.reshape((b, h, a))?;
                let se = (pred - actions)?.sqr()?.sum(2)?;
                (se * &valid)?.sum_all()?.div(&(n_valid * a as f64)?)
            }
            ActionHead::Gmm { .. } => {
                let mix = self.mixture(act, h, a)?.expect("gmm head");
                let lp = mix.log_prob(actions)?;
                (lp * &valid)?.sum_all()?.neg()?.div(&n_valid)
            }
        }
    }

    /// The predicted chunk `(B, H, A)` in normalised units (GMM: the low-noise mode mean).
    pub fn predict(&self, act: &Tensor, chunk: usize, action_dim: usize) -> Result<Tensor> {
        let b = act.dim(0)?;
        match self {
            ActionHead::Mse { out } => out.forward(act)?.reshape((b, chunk, action_dim)),
            ActionHead::Gmm { .. } => self
                .mixture(act, chunk, action_dim)?
                .expect("gmm head")
                .mode_mean(),
        }
    }
}
