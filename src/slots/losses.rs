//! STORM's stage-1 objective (paper §III-A, Eqs. 1–4): `L = l_rec + 0.1 (l_sem + l_pen)`.
//!
//! - `l_rec` (Eq. 1): MSE between the decoder's reconstruction and the frozen DINOv2 features,
//!   the mean over all B·N·F elements (OCLF `ReconstructionLoss("mse")`).
//! - `l_sem` (Eq. 2): contrastive loss between the CLIP-text embedding `z_i` of each conditioned
//!   noun and the dense CLIP features pooled under the slot masks, `F^masked_t = Σ_n m_{t,n} f_n`;
//!   both L2-normalised, temperature τ = 0.1. The softmax runs over the slots of the same image by
//!   default (the paper's `t = 1…T`), or over every slot of the batch (CTRL-O's batch negatives).
//!   We average over the M conditioned nouns instead of summing, so the 0.1 weight does not scale
//!   with how many nouns an image has (the PyTorch reference step does the same).
//! - `l_pen` (Eq. 3): one minus the normalised entropy of slot usage, averaged over images:
//!   0 when every slot takes the same share of patches, → 1 when one slot takes them all.

use candle_core::{DType, Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// ε of Eq. 3.
pub const PEN_EPS: f64 = 1e-8;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SemNegatives {
    /// Negatives are the other slots of the same image (paper Eq. 2).
    #[default]
    Image,
    /// Negatives are every slot in the batch.
    Batch,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    /// Weight of `l_sem` (paper: 0.1).
    #[serde(default = "w01")]
    pub w_sem: f64,
    /// Weight of `l_pen` (paper: 0.1).
    #[serde(default = "w01")]
    pub w_pen: f64,
    /// Temperature τ of Eq. 2.
    #[serde(default = "tau")]
    pub tau: f64,
    #[serde(default)]
    pub negatives: SemNegatives,
}

fn w01() -> f64 {
    0.1
}
fn tau() -> f64 {
    0.1
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            w_sem: 0.1,
            w_pen: 0.1,
            tau: 0.1,
            negatives: SemNegatives::Image,
        }
    }
}

/// Each term as a scalar tensor (differentiable) plus the total.
#[derive(Debug, Clone)]
pub struct StormLosses {
    pub l_rec: Tensor,
    pub l_sem: Tensor,
    pub l_pen: Tensor,
    pub total: Tensor,
}

/// Eq. 1.
pub fn l_rec(reconstruction: &Tensor, target: &Tensor) -> Result<Tensor> {
    (reconstruction - target)?.sqr()?.mean_all()
}

fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    // The 1e-12 floor only matters for an all-zero vector (a slot with no mask at all).
    x.broadcast_div(&(x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?)
}

/// Eq. 2. `masks` `(B, K, N)`, `dense_clip` `(B, N, E)`, `text` `(B, K, E)` with conditioned
/// nouns first, `cond_mask` `(B, K)` (1 = conditioned). Returns 0 when nothing is conditioned.
pub fn l_sem(
    masks: &Tensor,
    dense_clip: &Tensor,
    text: &Tensor,
    cond_mask: &Tensor,
    tau: f64,
    negatives: SemNegatives,
) -> Result<Tensor> {
    let (b, k, _) = masks.dims3()?;
    let pooled = l2_normalize(&masks.matmul(dense_clip)?)?; // (B, K, E)
    let z = l2_normalize(text)?;
    let (logits, mask) = match negatives {
        SemNegatives::Image => (z.matmul(&pooled.transpose(1, 2)?)?, cond_mask.clone()), // (B, K, K)
        SemNegatives::Batch => {
            let e = z.dim(2)?;
            let zf = z.reshape((1, b * k, e))?;
            let pf = pooled.reshape((1, b * k, e))?;
            (
                zf.matmul(&pf.transpose(1, 2)?)?,
                cond_mask.reshape((1, b * k))?,
            )
        }
    };
    let logits = (logits / tau)?;
    let n = logits.dim(2)?;
    let log_p = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    let eye = Tensor::eye(n, log_p.dtype(), log_p.device())?;
    let diag = log_p.broadcast_mul(&eye)?.sum(D::Minus1)?; // (·, n): log p(own slot)
    let count = mask.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()? as f64;
    if count == 0.0 {
        return Tensor::zeros((), masks.dtype(), masks.device());
    }
    ((diag * mask)?.sum_all()? * (-1.0 / count))?.to_dtype(masks.dtype())
}

/// Normalised slot-usage entropy per image `H_b` `(B)` of Eq. 3 (1 = balanced, 0 = collapsed).
pub fn usage_entropy(masks: &Tensor) -> Result<Tensor> {
    let k = masks.dim(1)?;
    let s = masks.sum(D::Minus1)?; // (B, K)
    let p = s.broadcast_div(&(s.sum_keepdim(D::Minus1)? + PEN_EPS)?)?;
    let plogp = (&p * (&p + PEN_EPS)?.log()?)?;
    plogp.sum(D::Minus1)? * (-1.0 / (k as f64).ln())
}

/// Eq. 3.
pub fn l_pen(masks: &Tensor) -> Result<Tensor> {
    1.0 - usage_entropy(masks)?.mean_all()?
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn scalar(t: &Tensor) -> f64 {
        t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
    }

    #[test]
    fn l_pen_zero_for_uniform_one_for_collapse_and_hand_case() {
        let dev = Device::Cpu;
        let uniform = Tensor::full(1.0f32 / 7.0, (2, 7, 16), &dev).unwrap();
        assert!(scalar(&l_pen(&uniform).unwrap()).abs() < 1e-6);
        let mut v = vec![0f32; 7 * 16];
        v[..16].iter_mut().for_each(|x| *x = 1.0);
        let collapsed = Tensor::from_vec(v, (1, 7, 16), &dev).unwrap();
        assert!((scalar(&l_pen(&collapsed).unwrap()) - 1.0).abs() < 1e-6);
        // K = 2 with usage (3, 1): P = (0.75, 0.25), H = 0.811278…, l_pen = 0.188722….
        let m = Tensor::new(&[[[1f32, 1., 1., 0.], [0., 0., 0., 1.]]], &dev).unwrap();
        let want = 1.0 - (-(0.75f64 * 0.75f64.ln() + 0.25 * 0.25f64.ln()) / 2f64.ln());
        assert!((scalar(&l_pen(&m).unwrap()) - want).abs() < 1e-6);
    }

    #[test]
    fn l_sem_hand_cases() {
        let dev = Device::Cpu;
        // Slot 0 owns patch 0, slot 1 patch 1; CLIP features e0 and e1; one conditioned noun.
        let masks = Tensor::new(&[[[1f32, 0.], [0., 1.]]], &dev).unwrap();
        let clip = Tensor::new(&[[[1f32, 0.], [0., 1.]]], &dev).unwrap();
        let mask = Tensor::new(&[[1f32, 0.]], &dev).unwrap();
        let text = Tensor::new(&[[[0.6f32, 0.8], [5., 5.]]], &dev).unwrap();
        // logits (6, 8): CE = log(1 + e²).
        let got = scalar(&l_sem(&masks, &clip, &text, &mask, 0.1, SemNegatives::Image).unwrap());
        assert!((got - (1.0 + 2f64.exp()).ln()).abs() < 1e-5, "{got}");
        // Aligned text (1, 0): CE = log(1 + e^-10).
        let text = Tensor::new(&[[[1f32, 0.], [0., 0.]]], &dev).unwrap();
        let got = scalar(&l_sem(&masks, &clip, &text, &mask, 0.1, SemNegatives::Image).unwrap());
        assert!((got - (1.0 + (-10f64).exp()).ln()).abs() < 1e-6, "{got}");
        // Batch negatives: a second image whose slot 0 also points at e0 adds a negative logit 10.
        let masks2 = Tensor::cat(&[&masks, &masks], 0).unwrap();
        let clip2 = Tensor::cat(&[&clip, &clip], 0).unwrap();
        let text2 = Tensor::cat(&[&text, &text], 0).unwrap();
        let mask2 = Tensor::new(&[[1f32, 0.], [0., 0.]], &dev).unwrap();
        let got =
            scalar(&l_sem(&masks2, &clip2, &text2, &mask2, 0.1, SemNegatives::Batch).unwrap());
        // logits over 4 slots: (10, 0, 10, 0) → CE = log(2 + 2e^-10).
        assert!(
            (got - (2.0 + 2.0 * (-10f64).exp()).ln()).abs() < 1e-5,
            "{got}"
        );
        // Nothing conditioned → 0.
        let none = Tensor::zeros((1, 2), DType::F32, &dev).unwrap();
        assert_eq!(
            scalar(&l_sem(&masks, &clip, &text, &none, 0.1, SemNegatives::Image).unwrap()),
            0.0
        );
    }

    #[test]
    fn l_rec_is_mean_squared_error() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[[1f32, 2.], [3., 4.]]], &dev).unwrap();
        let b = Tensor::new(&[[[1f32, 0.], [0., 4.]]], &dev).unwrap();
        assert!((scalar(&l_rec(&a, &b).unwrap()) - 13.0 / 4.0).abs() < 1e-6);
    }
}
