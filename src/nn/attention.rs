//! Multi-head scaled dot-product attention, `softmax(q kᵀ / √d + mask) v`, over `(B, T, D)` inputs.

use candle_core::{Result, Tensor};

use super::precision::{current, Precision};
use super::{fused_attention, matmul, softmax_last_dim};

/// Attention of already-projected `q` `(B, Tq, D)`, `k`, `v` `(B, Tk, D)` with `heads` heads.
/// `mask`, if given, is added to the logits and broadcast from `(Tq, Tk)` (e.g. a causal mask with
/// −∞ above the diagonal). Returns `(B, Tq, D)` with the heads concatenated in order.
///
/// f32 CPU tensors at f32 precision take the fused kernel ([`fused_attention`]: no `(B, H, Tq,
/// Tk)` tensor, no head copies); other dtypes, devices and the bf16 precision (whose products
/// are the bf16 gemm) take [`multi_head_composite`].
pub fn multi_head(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    heads: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let fusable = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
    let (_, tq, d) = q.dims3()?;
    let tk = k.dim(1)?;
    let mask_fits = mask.is_none_or(|m| m.dims() == [tq, tk]);
    if current() == Precision::F32 && fusable(q) && fusable(k) && fusable(v) && mask_fits {
        let scale = 1.0 / ((d / heads) as f32).sqrt();
        return fused_attention::attention(q, k, v, heads, scale, mask);
    }
    multi_head_composite(q, k, v, heads, mask)
}

/// The definition with candle ops: heads split into `(B, H, T, d)`, the `(B, H, Tq, Tk)` logits,
/// their softmax, the product with v and the heads concatenated back.
pub fn multi_head_composite(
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
