//! DINOv2 (Oquab et al. 2024) and DINOv2 with registers (Darcet et al. 2024), from the Hugging Face
//! checkpoint layout of `facebook/dinov2-{small,base,large,giant}` and
//! `facebook/dinov2-with-registers-*`.
//!
//! Mirrors transformers 5.27 `modeling_dinov2.py` / `modeling_dinov2_with_registers.py`:
//! `h = h + ls1 · attn(norm1(h))`, `h = h + ls2 · mlp(norm2(h))`, final `layernorm`. Registers are
//! inserted after the position embedding is added, so they carry none. Our own implementation
//! rather than candle-transformers' (timm names, CLS not expanded past batch 1, nearest-neighbour
//! position interpolation, hard-coded eps 1e-5 and tanh GELU).
//!
//! STORM's reconstruction target is the output of the last block **without** the final LayerNorm,
//! prefix tokens dropped (DINOSAUR's `vit_block_12` features) — what [`Backbone::forward`] returns.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::{grid_for, Backbone, Features, LoadError, Weights};
use crate::nn::interp::{self, Filter, Scale};
use crate::nn::norm::LayerNorm;
use crate::nn::{attention, patch_embed, Activation, Linear};

/// `config.json` of a `Dinov2Model` / `Dinov2WithRegistersModel` (the fields we read).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "default_act")]
    pub hidden_act: Activation,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    /// The pre-training resolution; the position grid is `image_size / patch_size` squared.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_channels")]
    pub num_channels: usize,
    #[serde(default = "default_true")]
    pub qkv_bias: bool,
    #[serde(default)]
    pub use_swiglu_ffn: bool,
    #[serde(default)]
    pub num_register_tokens: usize,
    #[serde(default)]
    pub model_type: Option<String>,
}

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_act() -> Activation {
    Activation::Gelu
}
fn default_eps() -> f64 {
    1e-6
}
fn default_image_size() -> usize {
    518
}
fn default_patch() -> usize {
    14
}
fn default_channels() -> usize {
    3
}
fn default_true() -> bool {
    true
}

impl Dinov2Config {
    /// Hub configs of the four sizes (`facebook/dinov2-{small,base,large,giant}`), for benchmarks.
    pub fn preset(name: &str) -> Option<Self> {
        let (d, l, h, swiglu) = match name {
            "small" | "vits14" => (384, 12, 6, false),
            "base" | "vitb14" => (768, 12, 12, false),
            "large" | "vitl14" => (1024, 24, 16, false),
            "giant" | "vitg14" => (1536, 40, 24, true),
            _ => return None,
        };
        Some(Self {
            hidden_size: d,
            num_hidden_layers: l,
            num_attention_heads: h,
            mlp_ratio: 4.0,
            hidden_act: Activation::Gelu,
            layer_norm_eps: 1e-6,
            image_size: 518,
            patch_size: 14,
            num_channels: 3,
            qkv_bias: true,
            use_swiglu_ffn: swiglu,
            num_register_tokens: 0,
            model_type: Some("dinov2".into()),
        })
    }
}

/// How the pre-training position grid is resampled to another input size.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PosInterp {
    /// transformers ≥ 4.4x: bicubic to `(H/p, W/p)`, no offset (the registers variant adds
    /// antialiasing, as transformers does).
    #[default]
    Transformers,
    /// facebookresearch/dinov2: bicubic with `scale_factor = (H/p + 0.1) / M`, which maps
    /// coordinates slightly differently (the historical `interpolate_offset`).
    Original,
}

/// Map transformers-5 in-memory names onto the names stored in hub files, so both load.
pub fn canonical_name(name: &str) -> String {
    name.replace("attention.q_proj", "attention.attention.query")
        .replace("attention.k_proj", "attention.attention.key")
        .replace("attention.v_proj", "attention.attention.value")
        .replace("attention.o_proj", "attention.output.dense")
}

#[derive(Debug, Clone)]
enum Ffn {
    Mlp {
        fc1: Linear,
        fc2: Linear,
        act: Activation,
    },
    SwiGlu {
        weights_in: Linear,
        weights_out: Linear,
    },
}

impl Ffn {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Ffn::Mlp { fc1, fc2, act } => fc2.forward(&act.forward(&fc1.forward(x)?)?),
            Ffn::SwiGlu {
                weights_in,
                weights_out,
            } => {
                let h = weights_in.forward(x)?;
                let half = h.dim(candle_core::D::Minus1)? / 2;
                let x1 = h.narrow(candle_core::D::Minus1, 0, half)?;
                let x2 = h.narrow(candle_core::D::Minus1, half, half)?;
                weights_out.forward(&(x1.silu()? * x2)?)
            }
        }
    }
}

#[derive(Debug, Clone)]
struct Layer {
    norm1: LayerNorm,
    query: Linear,
    key: Linear,
    value: Linear,
    dense: Linear,
    lambda1: Tensor,
    norm2: LayerNorm,
    mlp: Ffn,
    lambda2: Tensor,
    heads: usize,
}

impl Layer {
    fn new(cfg: &Dinov2Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let att = vb.pp("attention");
        let mlp = if cfg.use_swiglu_ffn {
            let hidden = (d as f64 * cfg.mlp_ratio) as usize;
            let hidden = (hidden * 2 / 3).div_ceil(8) * 8;
            Ffn::SwiGlu {
                weights_in: Linear::new(d, 2 * hidden, true, vb.pp("mlp.weights_in"))?,
                weights_out: Linear::new(hidden, d, true, vb.pp("mlp.weights_out"))?,
            }
        } else {
            let hidden = (d as f64 * cfg.mlp_ratio) as usize;
            Ffn::Mlp {
                fc1: Linear::new(d, hidden, true, vb.pp("mlp.fc1"))?,
                fc2: Linear::new(hidden, d, true, vb.pp("mlp.fc2"))?,
                act: cfg.hidden_act,
            }
        };
        Ok(Self {
            norm1: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm1"))?,
            query: Linear::new(d, d, cfg.qkv_bias, att.pp("attention.query"))?,
            key: Linear::new(d, d, cfg.qkv_bias, att.pp("attention.key"))?,
            value: Linear::new(d, d, cfg.qkv_bias, att.pp("attention.value"))?,
            dense: Linear::new(d, d, true, att.pp("output.dense"))?,
            lambda1: vb.get(d, "layer_scale1.lambda1")?,
            norm2: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm2"))?,
            mlp,
            lambda2: vb.get(d, "layer_scale2.lambda1")?,
            heads: cfg.num_attention_heads,
        })
    }

    fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(h)?;
        let a = attention::multi_head(
            &self.query.forward(&x)?,
            &self.key.forward(&x)?,
            &self.value.forward(&x)?,
            self.heads,
            None,
        )?;
        let h = (h + self.dense.forward(&a)?.broadcast_mul(&self.lambda1)?)?;
        let m = self.mlp.forward(&self.norm2.forward(&h)?)?;
        h + m.broadcast_mul(&self.lambda2)?
    }
}

/// Resampled position embeddings by input `(H, W)` and resampling rule.
type PositionCache = Arc<Mutex<HashMap<(usize, usize, PosInterp), Tensor>>>;

/// A frozen DINOv2 encoder.
#[derive(Debug, Clone)]
pub struct Dinov2 {
    pub cfg: Dinov2Config,
    pub interp: PosInterp,
    cls_token: Tensor,
    register_tokens: Option<Tensor>,
    position_embeddings: Tensor,
    patch_weight: Tensor,
    patch_bias: Tensor,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    /// Resampled position embeddings per `(H, W)` input size: a running controller sends every
    /// frame at the same size, and resampling the grid costs as much as a block's LayerNorms.
    /// Only filled for frozen weights (no autograd graph), whose embeddings never change.
    pe_cache: PositionCache,
}

impl Dinov2 {
    pub fn new(cfg: &Dinov2Config, interp: PosInterp, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let emb = vb.pp("embeddings");
        let m = cfg.image_size / cfg.patch_size;
        let register_tokens = if cfg.num_register_tokens > 0 {
            Some(emb.get((1, cfg.num_register_tokens, d), "register_tokens")?)
        } else {
            None
        };
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| Layer::new(cfg, vb.pp(format!("encoder.layer.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            interp,
            cls_token: emb.get((1, 1, d), "cls_token")?,
            register_tokens,
            position_embeddings: emb.get((1, 1 + m * m, d), "position_embeddings")?,
            patch_weight: emb.get(
                (d, cfg.num_channels, cfg.patch_size, cfg.patch_size),
                "patch_embeddings.projection.weight",
            )?,
            patch_bias: emb.get(d, "patch_embeddings.projection.bias")?,
            layers,
            layernorm: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layernorm"))?,
            pe_cache: Arc::default(),
        })
    }

    /// Load from a checkpoint directory, computing in `dtype` on `device`.
    pub fn load(
        weights: &Weights,
        interp: PosInterp,
        dtype: DType,
        device: &Device,
    ) -> std::result::Result<Self, LoadError> {
        let cfg: Dinov2Config = weights.config()?;
        let vb = weights.var_builder(dtype, device, canonical_name)?;
        Self::new(&cfg, interp, vb).map_err(|source| LoadError::Model {
            path: weights.display_path(),
            source,
        })
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// The position embeddings `(1, 1 + gh·gw, D)` for a `gh × gw` patch grid, cached per input
    /// size when the weights are frozen.
    fn position_embeddings_for(&self, h: usize, w: usize, grid: (usize, usize)) -> Result<Tensor> {
        if self.position_embeddings.track_op() {
            return self.resample_position_embeddings(h, w, grid);
        }
        let mut cache = self.pe_cache.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(pe) = cache.get(&(h, w, self.interp)) {
            return Ok(pe.clone());
        }
        let pe = self.resample_position_embeddings(h, w, grid)?;
        cache.insert((h, w, self.interp), pe.clone());
        Ok(pe)
    }

    fn resample_position_embeddings(
        &self,
        h: usize,
        w: usize,
        grid: (usize, usize),
    ) -> Result<Tensor> {
        let m = self.cfg.image_size / self.cfg.patch_size;
        let (gh, gw) = grid;
        if gh * gw == m * m && h == w {
            return Ok(self.position_embeddings.clone());
        }
        let d = self.cfg.hidden_size;
        let cls = self.position_embeddings.narrow(1, 0, 1)?;
        // Interpolate in f32 whatever the compute dtype, as transformers does.
        let grid_pe = self
            .position_embeddings
            .narrow(1, 1, m * m)?
            .to_dtype(DType::F32)?
            .reshape((m, m, d))?
            .permute((2, 0, 1))?
            .contiguous()?;
        let resized = if self.cfg.num_register_tokens > 0 {
            interp::resize(&grid_pe, gh, gw, Filter::BicubicAntialias)?
        } else {
            match self.interp {
                PosInterp::Transformers => {
                    interp::resize(&grid_pe, gh, gw, Filter::Bicubic(Scale::FromSizes))?
                }
                PosInterp::Original => {
                    let mh = interp::matrix(
                        Filter::Bicubic(Scale::Factor((gh as f64 + 0.1) / m as f64)),
                        m,
                        gh,
                        grid_pe.device(),
                    )?;
                    let mw = interp::matrix(
                        Filter::Bicubic(Scale::Factor((gw as f64 + 0.1) / m as f64)),
                        m,
                        gw,
                        grid_pe.device(),
                    )?;
                    mh.broadcast_matmul(&grid_pe.broadcast_matmul(&mw.t()?)?)?
                }
            }
        };
        let patch_pe = resized
            .permute((1, 2, 0))?
            .reshape((1, gh * gw, d))?
            .to_dtype(cls.dtype())?;
        Tensor::cat(&[cls, patch_pe], 1)
    }

    /// Token sequences `[CLS, registers…, patches…]` `(B, T, D)` after each block in `keep`
    /// (1-based block numbers; 0 = the embeddings), in the order asked, without the final norm.
    pub fn hidden_states(&self, pixels: &Tensor, keep: &[usize]) -> Result<Vec<Tensor>> {
        let (b, _, h, w) = pixels.dims4()?;
        let grid = self.patch_grid(h, w)?;
        if let Some(&bad) = keep.iter().find(|&&k| k > self.layers.len()) {
            candle_core::bail!(
                "dinov2: block {bad} asked for, the model has {}",
                self.layers.len()
            );
        }
        let pixels = pixels.to_dtype(self.patch_weight.dtype())?;
        let patches = patch_embed(&pixels, &self.patch_weight, Some(&self.patch_bias))?;
        let d = self.cfg.hidden_size;
        let cls = self.cls_token.expand((b, 1, d))?;
        let mut x = Tensor::cat(&[cls, patches], 1)?
            .broadcast_add(&self.position_embeddings_for(h, w, grid)?)?;
        if let Some(reg) = &self.register_tokens {
            let r = reg.dim(1)?;
            let cls = x.narrow(1, 0, 1)?;
            let rest = x.narrow(1, 1, grid.0 * grid.1)?;
            x = Tensor::cat(&[cls, reg.expand((b, r, d))?, rest], 1)?;
        }
        let last = keep.iter().copied().max().unwrap_or(0);
        let mut states = vec![None; last + 1];
        states[0] = Some(x.clone());
        for (i, layer) in self.layers.iter().take(last).enumerate() {
            x = layer.forward(&x)?;
            states[i + 1] = Some(x.clone());
        }
        Ok(keep
            .iter()
            .map(|&k| states[k].clone().expect("computed above"))
            .collect())
    }

    /// The output of block `layer` (1-based), optionally through the final LayerNorm, split by role.
    pub fn features(&self, pixels: &Tensor, layer: usize, final_norm: bool) -> Result<Features> {
        let (_, _, h, w) = pixels.dims4()?;
        let grid = self.patch_grid(h, w)?;
        let mut tokens = self.hidden_states(pixels, &[layer])?.remove(0);
        if final_norm {
            tokens = self.final_norm(&tokens)?;
        }
        Features::split(&tokens, self.cfg.num_register_tokens, grid)
    }

    /// The final LayerNorm (`last_hidden_state = final_norm(last block output)`).
    pub fn final_norm(&self, tokens: &Tensor) -> Result<Tensor> {
        self.layernorm.forward(tokens)
    }
}

impl Backbone for Dinov2 {
    fn patch_grid(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        grid_for(h, w, self.cfg.patch_size, "dinov2")
    }

    fn feature_dim(&self) -> usize {
        self.cfg.hidden_size
    }

    /// The last block's patch tokens without the final LayerNorm: STORM's target.
    fn patch_features(&self, pixels: &Tensor) -> Result<Tensor> {
        Ok(self.features(pixels, self.layers.len(), false)?.patches)
    }
}
