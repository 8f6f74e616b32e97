//! Level 1: building blocks shared by the frozen backbones and the trained STORM module.
//!
//! candle 0.11 records **no gradient** through `candle_nn::LayerNorm`, `ops::softmax_last_dim` and
//! `rms_norm` (huggingface/candle#2977, #3011, #3752), and runs the differentiable composites as
//! chains of small kernels. Softmax, LayerNorm and the GELUs here are our own fused CPU kernels
//! with backward passes ([`fused`]), so the frozen backbones and the trained STORM module take the
//! same fast path; other dtypes and devices take the composite.

pub mod attention;
pub mod fused;
pub mod gru;
pub mod init;
pub mod interp;
pub mod matmul;
pub mod mlp;
pub mod norm;
pub mod precision;
pub mod transformer;

pub use matmul::matmul;
pub use precision::Precision;

use candle_core::{Result, Tensor, D};

/// Softmax over the last dimension (fused, differentiable).
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    fused::softmax(x, D::Minus1)
}

/// OpenAI CLIP's activation: `x · σ(1.702 x)` (fused, differentiable).
pub fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    fused::Gelu::Quick.forward(x)
}

/// A linear layer `y = x Wᵀ + b` that accepts any leading dimensions.
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    /// Load `weight` `(out, in)` and, when `bias`, `bias` `(out)` from `vb`. When `vb` creates
    /// variables, the weight starts as torch's default and the bias at zero (DINOSAUR's
    /// `build_mlp` zero-initialises every bias).
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        vb: candle_nn::VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init::linear_weight(in_dim))?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", candle_nn::Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // One 2-D gemm over all leading dimensions: (…, in) → (n, in) · (in, out).
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let lead: Vec<usize> = dims[..dims.len() - 1].to_vec();
        let n: usize = lead.iter().product();
        let y = matmul(&x.reshape((n, in_dim))?, &self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => fused::add_bias(&y, b)?,
            None => y,
        };
        let mut out = lead;
        out.push(self.weight.dim(0)?);
        y.reshape(out)
    }
}

/// The activations that Hugging Face configs name in `hidden_act`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Activation {
    /// Exact (erf) GELU, torch's `nn.GELU()`.
    #[serde(rename = "gelu")]
    Gelu,
    /// tanh-approximated GELU.
    #[serde(alias = "gelu_new", alias = "gelu_fast", rename = "gelu_pytorch_tanh")]
    GeluTanh,
    #[serde(rename = "quick_gelu")]
    QuickGelu,
    #[serde(alias = "swish", rename = "silu")]
    Silu,
    #[serde(rename = "relu")]
    Relu,
}

impl Activation {
    pub fn forward(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Gelu => fused::Gelu::Erf.forward(x),
            Activation::GeluTanh => fused::Gelu::Tanh.forward(x),
            Activation::QuickGelu => quick_gelu(x),
            Activation::Silu => x.silu(),
            Activation::Relu => x.relu(),
        }
    }
}

/// ViT patch embedding: a `p × p` convolution with stride `p`, written as a reshape and one matmul
/// (exact, and faster than a generic convolution). `pixels` `(B, C, H, W)` with H, W multiples of
/// `p`; `weight` `(D, C, p, p)`; returns `(B, N, D)` in row-major grid order.
pub fn patch_embed(pixels: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, c, h, w) = pixels.dims4()?;
    let (d, _, p, _) = weight.dims4()?;
    let (gh, gw) = (h / p, w / p);
    let patches = pixels
        .reshape((b, c, gh, p, gw, p))?
        .permute((0, 2, 4, 1, 3, 5))?
        .contiguous()?
        .reshape((b, gh * gw, c * p * p))?;
    let w2 = weight.reshape((d, c * p * p))?;
    let y = matmul(&patches, &w2.t()?)?;
    match bias {
        Some(bias) => y.broadcast_add(bias),
        None => Ok(y),
    }
}
