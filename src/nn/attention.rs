//! Multi-head scaled dot-product attention, `softmax(q kᵀ / √d + mask) v`, over `(B, T, D)` inputs.

use candle_core::{Result, Tensor};

use super::{matmul, softmax_last_dim};

/// Attention of already-projected `q` `(B, Tq, D)`, `k`, `v` `(B, Tk, D)` with `heads` heads.
/// `mask`, if given, is added to the logits and broadcast from `(Tq, Tk)` (e.g. a causal mask with
/// −∞ above the diagonal). Returns `(B, Tq, D)` with the heads concatenated in order.
pub fn multi_head(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let tk = k.dim(1)?;
    let hd = d / heads;
    let split = |x: &Tensor, t: usize| -> Result<Tensor> {
        x.reshape((b, t, heads, hd))?.transpose(1, 2)?.contiguous()
    };
    let q = (split(q, tq)? * (1.0 / (hd as f64).sqrt()))?;
    let k = split(k, tk)?;
    let v = split(v, tk)?;
    let mut logits = matmul(&q, &k.t()?)?;
    if let Some(m) = mask {
        logits = logits.broadcast_add(m)?;
    }
    let p = softmax_last_dim(&logits)?;
    matmul(&p, &v)?.transpose(1, 2)?.reshape((b, tq, d))
}

/// The additive causal mask `(T, T)`: 0 on and below the diagonal, −∞ above.
pub fn causal_mask(t: usize, device: &candle_core::Device) -> Result<Tensor> {
    let data: Vec<f32> = (0..t)
        .flat_map(|i| (0..t).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 }))
        .collect();
    Tensor::from_vec(data, (t, t), device)
}
