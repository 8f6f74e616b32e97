//! SAM's image encoder (transformers `SamVisionEncoder`): a `p × p` patch embedding plus an
//! absolute position grid, ViT blocks whose attention runs inside non-overlapping
//! `window_size²` windows (zero-padded at the bottom/right edge) except at `global_attn_indexes`,
//! each adding decomposed relative positions (MViTv2, Li et al. 2022) to the logits, then the
//! neck: 1×1 conv, LayerNorm, 3×3 conv, LayerNorm, to `output_channels`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::SamVisionConfig;
use crate::nn::norm::LayerNorm;
use crate::nn::{matmul, patch_embed, softmax_last_dim, Activation, Linear};

/// The rows `rel_pos[q − k + size − 1]` for every query/key pair of one axis: `(size, size, C)`.
/// transformers resamples `rel_pos` linearly when its length is not `2·size − 1`; the input size
/// is fixed to the pre-training one (as transformers requires), so the table always fits and is
/// used as stored.
fn rel_table(rel_pos: &Tensor, size: usize) -> Result<Tensor> {
    let len = rel_pos.dim(0)?;
    if len != 2 * size - 1 {
        candle_core::bail!(
            "sam: relative-position table of {len} rows for an axis of {size} tokens (expected {})",
            2 * size - 1
        );
    }
    let idx: Vec<u32> = (0..size)
        .flat_map(|q| (0..size).map(move |k| (q + size - 1 - k) as u32))
        .collect();
    let idx = Tensor::from_vec(idx, size * size, rel_pos.device())?;
    let c = rel_pos.dim(1)?;
    rel_pos.index_select(&idx, 0)?.reshape((size, size, c))
}

#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    rel_pos: Option<(Tensor, Tensor)>,
    heads: usize,
}

impl Attention {
    fn new(cfg: &SamVisionConfig, window: usize, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let hd = d / cfg.num_attention_heads;
        let size = if window == 0 { cfg.grid() } else { window };
        let rel_pos = if cfg.use_rel_pos {
            Some((
                vb.get((2 * size - 1, hd), "rel_pos_h")?,
                vb.get((2 * size - 1, hd), "rel_pos_w")?,
            ))
        } else {
            None
        };
        Ok(Self {
            qkv: Linear::new(d, 3 * d, cfg.qkv_bias, vb.pp("qkv"))?,
            proj: Linear::new(d, d, true, vb.pp("proj"))?,
            rel_pos,
            heads: cfg.num_attention_heads,
        })
    }

    /// `x` `(B, h, w, D)` → `(B, h, w, D)`, attention over all `h·w` tokens of each item.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, w, d) = x.dims4()?;
        let (nh, hd, t) = (self.heads, d / self.heads, h * w);
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((b, t, 3, nh, hd))?
            .permute((2, 0, 3, 1, 4))?
            .contiguous()?
            .reshape((3, b * nh, t, hd))?;
        let (q, k, v) = (qkv.get(0)?, qkv.get(1)?, qkv.get(2)?);
        let n = b * nh;
        // Global attention at ViT-B's 64 × 64 grid has 4096² logits per head: go through the
        // heads in chunks of at most ~64 MiB of logits so the peak memory stays bounded.
        let chunk = ((16usize << 20) / (t * t)).clamp(1, n);
        let tables = match &self.rel_pos {
            Some((rph, rpw)) => Some((rel_table(rph, h)?, rel_table(rpw, w)?)),
            None => None,
        };
        let mut outs = Vec::with_capacity(n.div_ceil(chunk));
        for s in (0..n).step_by(chunk) {
            let c = chunk.min(n - s);
            let (q, k, v) = (q.narrow(0, s, c)?, k.narrow(0, s, c)?, v.narrow(0, s, c)?);
            outs.push(self.attend(&q, &k, &v, tables.as_ref(), (h, w))?);
        }
        let out = Tensor::cat(&outs, 0)?
            .reshape((b, nh, h, w, hd))?
            .permute((0, 2, 3, 1, 4))?
            .contiguous()?
            .reshape((b, h, w, d))?;
        self.proj.forward(&out)
    }

    /// Attention of `(n, t, hd)` heads with the decomposed relative positions of `tables`.
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        tables: Option<&(Tensor, Tensor)>,
        (h, w): (usize, usize),
    ) -> Result<Tensor> {
        let (n, t, hd) = q.dims3()?;
        let scale = 1.0 / (hd as f64).sqrt();
        let mut logits = matmul(&(q * scale)?, &k.t()?)?;
        if let Some((rh, rw)) = tables {
            // The unscaled query meets each axis's table: rel_h[n, y, x, ky] = q[n, y, x]·Rh[y, ky],
            // rel_w[n, y, x, kx] = q[n, y, x]·Rw[x, kx], as one batched matmul per axis.
            let q4 = q.reshape((n, h, w, hd))?;
            let qh = q4
                .permute((1, 0, 2, 3))?
                .contiguous()?
                .reshape((h, n * w, hd))?;
            let rel_h = matmul(&qh, &rh.t()?)? // (h, n·w, kh)
                .reshape((h, n, w, h))?
                .permute((1, 0, 2, 3))?; // (n, h, w, kh)
            let qw = q4
                .permute((2, 0, 1, 3))?
                .contiguous()?
                .reshape((w, n * h, hd))?;
            let rel_w = matmul(&qw, &rw.t()?)? // (w, n·h, kw)
                .reshape((w, n, h, w))?
                .permute((1, 2, 0, 3))?; // (n, h, w, kw)
            let bias = rel_h
                .unsqueeze(4)?
                .broadcast_add(&rel_w.unsqueeze(3)?)?
                .reshape((n, t, t))?;
            logits = (logits + bias)?;
        }
        let p = softmax_last_dim(&logits)?;
        matmul(&p, v)
    }
}

#[derive(Debug, Clone)]
struct Layer {
    layer_norm1: LayerNorm,
    attn: Attention,
    layer_norm2: LayerNorm,
    lin1: Linear,
    lin2: Linear,
    act: Activation,
    window: usize,
}

/// `(B, H, W, C)` → windows `(B·nh·nw, ws, ws, C)` after zero-padding H and W up to multiples of
/// `ws`; returns the padded size too.
fn window_partition(x: &Tensor, ws: usize) -> Result<(Tensor, (usize, usize))> {
    let (b, h, w, c) = x.dims4()?;
    let (ph, pw) = (h.div_ceil(ws) * ws, w.div_ceil(ws) * ws);
    let x = x
        .pad_with_zeros(1, 0, ph - h)?
        .pad_with_zeros(2, 0, pw - w)?;
    let win = x
        .reshape((b, ph / ws, ws, pw / ws, ws, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((b * (ph / ws) * (pw / ws), ws, ws, c))?;
    Ok((win, (ph, pw)))
}

/// The inverse of [`window_partition`], dropping the padding.
fn window_unpartition(
    win: &Tensor,
    ws: usize,
    (ph, pw): (usize, usize),
    (h, w): (usize, usize),
) -> Result<Tensor> {
    let c = win.dim(3)?;
    let b = win.dim(0)? / ((ph / ws) * (pw / ws));
    win.reshape((b, ph / ws, pw / ws, ws, ws, c))?
        .permute((0, 1, 3, 2, 4, 5))?
        .contiguous()?
        .reshape((b, ph, pw, c))?
        .narrow(1, 0, h)?
        .narrow(2, 0, w)?
        .contiguous()
}

impl Layer {
    fn new(cfg: &SamVisionConfig, window: usize, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        Ok(Self {
            layer_norm1: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layer_norm1"))?,
            attn: Attention::new(cfg, window, vb.pp("attn"))?,
            layer_norm2: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layer_norm2"))?,
            lin1: Linear::new(d, cfg.mlp_dim(), true, vb.pp("mlp.lin1"))?,
            lin2: Linear::new(cfg.mlp_dim(), d, true, vb.pp("mlp.lin2"))?,
            act: cfg.hidden_act,
            window,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, h, w, _) = x.dims4()?;
        let y = self.layer_norm1.forward(x)?;
        let y = if self.window > 0 {
            let (win, padded) = window_partition(&y, self.window)?;
            window_unpartition(&self.attn.forward(&win)?, self.window, padded, (h, w))?
        } else {
            self.attn.forward(&y)?
        };
        let x = (x + y)?;
        let m = self.lin2.forward(
            &self
                .act
                .forward(&self.lin1.forward(&self.layer_norm2.forward(&x)?)?)?,
        )?;
        x + m
    }
}

/// SAM's ViT + neck.
#[derive(Debug, Clone)]
pub struct ImageEncoder {
    cfg: SamVisionConfig,
    patch_weight: Tensor,
    patch_bias: Tensor,
    pos_embed: Option<Tensor>,
    layers: Vec<Layer>,
    neck_conv1: Tensor,
    neck_norm1: LayerNorm,
    neck_conv2: Tensor,
    neck_norm2: LayerNorm,
}

impl ImageEncoder {
    pub fn new(cfg: &SamVisionConfig, vb: VarBuilder) -> Result<Self> {
        let (d, p, g, c) = (
            cfg.hidden_size,
            cfg.patch_size,
            cfg.grid(),
            cfg.output_channels,
        );
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| {
                let window = if cfg.global_attn_indexes.contains(&i) {
                    0
                } else {
                    cfg.window_size
                };
                Layer::new(cfg, window, vb.pp(format!("layers.{i}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let neck = vb.pp("neck");
        // The neck's LayerNorms are `SamLayerNorm` with its own default eps 1e-6, not the config's.
        Ok(Self {
            cfg: cfg.clone(),
            patch_weight: vb.get((d, cfg.num_channels, p, p), "patch_embed.projection.weight")?,
            patch_bias: vb.get(d, "patch_embed.projection.bias")?,
            pos_embed: if cfg.use_abs_pos {
                Some(vb.get((1, g, g, d), "pos_embed")?)
            } else {
                None
            },
            layers,
            neck_conv1: neck.get((c, d, 1, 1), "conv1.weight")?,
            neck_norm1: LayerNorm::new(c, 1e-6, neck.pp("layer_norm1"))?,
            neck_conv2: neck.get((c, c, 3, 3), "conv2.weight")?,
            neck_norm2: LayerNorm::new(c, 1e-6, neck.pp("layer_norm2"))?,
        })
    }

    /// Normalised pixels `(B, 3, S, S)`, `S = image_size` → image embeddings `(B, C, g, g)`.
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = pixels.dims4()?;
        let s = self.cfg.image_size;
        if (h, w) != (s, s) {
            candle_core::bail!(
                "sam: input is {h}x{w}, the model takes {s}x{s} (resize the longest side to {s} and \
                 pad the rest with zeros, as SamImageProcessor does)"
            );
        }
        let g = self.cfg.grid();
        let d = self.cfg.hidden_size;
        let pixels = pixels.to_dtype(self.patch_weight.dtype())?;
        let mut x = patch_embed(&pixels, &self.patch_weight, Some(&self.patch_bias))?
            .reshape((b, g, g, d))?;
        if let Some(pe) = &self.pos_embed {
            x = x.broadcast_add(pe)?;
        }
        for layer in &self.layers {
            x = layer.forward(&x)?;
        }
        // Neck, channels last: the 1×1 conv is a matmul over channels; the 3×3 one goes through
        // candle's convolution on the channels-first layout.
        let c = self.cfg.output_channels;
        let w1 = self.neck_conv1.reshape((c, d))?;
        let x = matmul(&x.reshape((b * g * g, d))?, &w1.t()?)?.reshape((b, g, g, c))?;
        let x = self.neck_norm1.forward(&x)?;
        let x = x
            .permute((0, 3, 1, 2))?
            .contiguous()?
            .conv2d(&self.neck_conv2, 1, 1, 1, 1)?;
        let x = self
            .neck_norm2
            .forward(&x.permute((0, 2, 3, 1))?.contiguous()?)?;
        x.permute((0, 3, 1, 2))?.contiguous()
    }
}
