//! DINOSAUR's MLP patch decoder (OCLF `ocl/decoding.py::PatchDecoder`): each slot is broadcast to
//! all N patch positions, a learned position embedding `(1, 1, N, D)` (init `0.02 · N(0, 1)`) is
//! added, and a shared MLP (default 3 × 2048 hidden, ReLU, zero biases) predicts per slot and patch
//! the feature vector and one alpha logit. `alpha = softmax over slots` gives the decoder masks
//! and `reconstruction[n] = Σ_k alpha[k, n] · feat[k, n]`.

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::nn::mlp::Mlp;

#[derive(Debug, Clone)]
pub struct MlpDecoder {
    pos_embed: Tensor,
    mlp: Mlp,
    feature_dim: usize,
}

impl MlpDecoder {
    pub fn new(
        slot_dim: usize,
        hidden: &[usize],
        feature_dim: usize,
        num_patches: usize,
        ln_eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut dims = vec![slot_dim];
        dims.extend_from_slice(hidden);
        dims.push(feature_dim + 1);
        Ok(Self {
            pos_embed: vb.get_with_hints(
                (1, 1, num_patches, slot_dim),
                "pos_embed",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            mlp: Mlp::new(&dims, false, false, ln_eps, vb.pp("mlp"))?,
            feature_dim,
        })
    }

    /// `slots` `(B, K, D)` → (reconstruction `(B, N, F)`, masks `(B, K, N)`).
    ///
    /// The first layer is linear in `slot + pos`, so `W(slot_k + pos_n) + b = W·slot_k +
    /// (W·pos_n + b)`: it is computed as a gemm over the B·K slots plus one over the N
    /// positions, broadcast-added before the ReLU, instead of a gemm over all B·K·N broadcast
    /// rows (saves `B·K·N·D·H₁` multiply-adds forward and twice that backward, and the
    /// `(B, K, N, D)` broadcast tensor). Equal to [`Self::forward_reference`] up to f32 rounding.
    pub fn forward(&self, slots: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, k, _d) = slots.dims3()?;
        let n = self.pos_embed.dim(2)?;
        let layers = self.mlp.layers();
        let first = &layers[0];
        let h1 = layers[0].weight.dim(0)?;
        let ws = crate::nn::Linear {
            weight: first.weight.clone(),
            bias: None,
        }
        .forward(slots)?; // (B, K, H₁)
        let wp = first.forward(&self.pos_embed.squeeze(0)?.squeeze(0)?)?; // (N, H₁), bias here
        let x = if layers.len() > 1 {
            // The sum and its ReLU fused, with the reductions of the backward in one pass.
            crate::nn::fused::broadcast_add_relu(&ws, &wp)?
        } else {
            ws.unsqueeze(2)?
                .broadcast_add(&wp.reshape((1, 1, n, h1))?)?
        }
        .reshape((b * k * n, h1))?;
        let out = self.mlp.forward_from(1, &x)?;
        self.compose(out, b, k, n)
    }

    /// The definition, computing the MLP on the broadcast `(B, K, N, D)` sum `slot + pos`;
    /// kept as the reference that [`Self::forward`] is tested against.
    pub fn forward_reference(&self, slots: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, k, d) = slots.dims3()?;
        let n = self.pos_embed.dim(2)?;
        let x = slots.unsqueeze(2)?.broadcast_add(&self.pos_embed)?; // (B, K, N, D)
        let out = self.mlp.forward(&x.reshape((b * k * n, d))?)?;
        self.compose(out, b, k, n)
    }

    /// `(B·K·N, F + 1)` MLP output → (reconstruction, alpha masks).
    fn compose(&self, out: Tensor, b: usize, k: usize, n: usize) -> Result<(Tensor, Tensor)> {
        let out = out.reshape((b, k, n, self.feature_dim + 1))?;
        let feats = out.narrow(D::Minus1, 0, self.feature_dim)?;
        let logits = out
            .narrow(D::Minus1, self.feature_dim, 1)?
            .squeeze(D::Minus1)?; // (B, K, N)
        let alpha = crate::nn::fused::softmax(&logits, 1)?;
        let recon = feats.broadcast_mul(&alpha.unsqueeze(D::Minus1)?)?.sum(1)?; // (B, N, F)
        Ok((recon, alpha))
    }
}
