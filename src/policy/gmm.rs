//! The GMM action head's distribution, as robomimic's `GMMActorNetwork` builds it
//! (docs/stage2.md#the-gmm-head): per predicted step, `M` modes with means `tanh(raw)` (actions are
//! normalised to [-1, 1]), diagonal scales `softplus(raw) + min_std`, and mode logits;
//! `MixtureSameFamily(Categorical(logits), Independent(Normal(means, scales), 1))`. The loss is the
//! negative log-likelihood of the demonstrated action. Evaluation uses robomimic's low-noise mode
//! deterministically: the mean of the most probable mode.
//!
//! Every op here records gradients (softplus and log-softmax are composed from differentiable
//! ops; the max subtracted for stability is a constant).

use candle_core::{Result, Tensor, D};

const LOG_2PI: f64 = 1.837_877_066_409_345_3;

/// `log(1 + eˣ)`, computed as `max(x, 0) + log(1 + e^{−|x|})` so it never overflows.
pub fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// `log Σ exp(x)` over the last dimension (kept), stable, differentiable.
pub fn logsumexp_last(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    x.broadcast_sub(&m)?.exp()?.sum_keepdim(D::Minus1)?.log()? + m
}

/// A batch of mixtures: `means`, `scales` `(…, M, A)`, `logits` `(…, M)`.
#[derive(Debug, Clone)]
pub struct Mixture {
    pub means: Tensor,
    pub scales: Tensor,
    pub logits: Tensor,
}

impl Mixture {
    /// From the head's raw outputs.
    pub fn new(
        raw_means: &Tensor,
        raw_scales: &Tensor,
        logits: &Tensor,
        min_std: f64,
    ) -> Result<Self> {
        Ok(Self {
            means: raw_means.tanh()?,
            scales: (softplus(raw_scales)? + min_std)?,
            logits: logits.clone(),
        })
    }

    /// `log p(action)` `(…)` for actions `(…, A)`.
    pub fn log_prob(&self, action: &Tensor) -> Result<Tensor> {
        let a = action.unsqueeze(D::Minus2)?; // (…, 1, A)
        let z = a.broadcast_sub(&self.means)?.div(&self.scales)?;
        // Σ_a log N(a; μ, σ) per mode: −½ z² − log σ − ½ log 2π.
        let per_dim = ((z.sqr()? * -0.5)? - self.scales.log()?)? - 0.5 * LOG_2PI;
        let log_n = per_dim?.sum(D::Minus1)?; // (…, M)
        let log_w = self.logits.broadcast_sub(&logsumexp_last(&self.logits)?)?;
        logsumexp_last(&(log_w + log_n)?)?.squeeze(D::Minus1)
    }

    /// The low-noise evaluation action `(…, A)`: the mean of each mixture's most probable mode.
    pub fn mode_mean(&self) -> Result<Tensor> {
        let idx = self.logits.argmax_keepdim(D::Minus1)?; // (…, 1)
        let a = self.means.dim(D::Minus1)?;
        let mut shape = idx.dims().to_vec();
        shape.push(a);
        let idx = idx
            .unsqueeze(D::Minus1)?
            .broadcast_as(shape)?
            .contiguous()?; // (…, 1, A)
        self.means.gather(&idx, D::Minus2)?.squeeze(D::Minus2)
    }
}
