//! SAM's mask decoder (transformers `SamMaskDecoder`): output tokens (one IoU token, `1 + M`
//! mask tokens) joined to the sparse prompt embeddings pass through a two-way transformer with
//! the image embedding; the image side is upscaled ×4 by two transposed convolutions and each
//! mask token, through its own hypernetwork MLP, becomes a linear classifier of the upscaled
//! pixels. The IoU token predicts every mask's IoU. Multimask output keeps masks `1..=M`, single
//! output mask 0.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::SamMaskDecoderConfig;
use crate::nn::fused::Gelu;
use crate::nn::norm::LayerNorm;
use crate::nn::{attention, matmul, Activation, Linear};

/// Attention whose projections may shrink the width by `downsample` (`SamAttention`).
#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
}

impl Attention {
    fn new(c: usize, heads: usize, downsample: usize, vb: VarBuilder) -> Result<Self> {
        let inner = c / downsample;
        if inner % heads != 0 {
            candle_core::bail!("sam: {heads} heads do not divide the attention width {inner}");
        }
        Ok(Self {
            q_proj: Linear::new(c, inner, true, vb.pp("q_proj"))?,
            k_proj: Linear::new(c, inner, true, vb.pp("k_proj"))?,
            v_proj: Linear::new(c, inner, true, vb.pp("v_proj"))?,
            out_proj: Linear::new(inner, c, true, vb.pp("out_proj"))?,
            heads,
        })
    }

    fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
        let a = attention::multi_head(
            &self.q_proj.forward(q)?,
            &self.k_proj.forward(k)?,
            &self.v_proj.forward(v)?,
            self.heads,
            None,
        )?;
        self.out_proj.forward(&a)
    }
}

/// Linear → activation → Linear (`SamMLPBlock`).
#[derive(Debug, Clone)]
struct MlpBlock {
    lin1: Linear,
    lin2: Linear,
    act: Activation,
}

impl MlpBlock {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.lin2
            .forward(&self.act.forward(&self.lin1.forward(x)?)?)
    }
}

/// `proj_in`, `layers.*`, `proj_out` with ReLU between (`SamFeedForward`, no sigmoid output).
#[derive(Debug, Clone)]
struct FeedForward {
    layers: Vec<Linear>,
}

impl FeedForward {
    fn new(
        input: usize,
        hidden: usize,
        output: usize,
        depth: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut layers = vec![Linear::new(input, hidden, true, vb.pp("proj_in"))?];
        for i in 0..depth.saturating_sub(2) {
            layers.push(Linear::new(
                hidden,
                hidden,
                true,
                vb.pp(format!("layers.{i}")),
            )?);
        }
        layers.push(Linear::new(hidden, output, true, vb.pp("proj_out"))?);
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

#[derive(Debug, Clone)]
struct TwoWayBlock {
    self_attn: Attention,
    layer_norm1: LayerNorm,
    cross_attn_token_to_image: Attention,
    layer_norm2: LayerNorm,
    mlp: MlpBlock,
    layer_norm3: LayerNorm,
    layer_norm4: LayerNorm,
    cross_attn_image_to_token: Attention,
    skip_first_layer_pe: bool,
}

impl TwoWayBlock {
    fn new(cfg: &SamMaskDecoderConfig, skip_first_layer_pe: bool, vb: VarBuilder) -> Result<Self> {
        let (c, h, r, eps) = (
            cfg.hidden_size,
            cfg.num_attention_heads,
            cfg.attention_downsample_rate,
            cfg.layer_norm_eps,
        );
        Ok(Self {
            self_attn: Attention::new(c, h, 1, vb.pp("self_attn"))?,
            layer_norm1: LayerNorm::new(c, eps, vb.pp("layer_norm1"))?,
            cross_attn_token_to_image: Attention::new(c, h, r, vb.pp("cross_attn_token_to_image"))?,
            layer_norm2: LayerNorm::new(c, eps, vb.pp("layer_norm2"))?,
            mlp: MlpBlock {
                lin1: Linear::new(c, cfg.mlp_dim, true, vb.pp("mlp.lin1"))?,
                lin2: Linear::new(cfg.mlp_dim, c, true, vb.pp("mlp.lin2"))?,
                act: cfg.hidden_act,
            },
            layer_norm3: LayerNorm::new(c, eps, vb.pp("layer_norm3"))?,
            layer_norm4: LayerNorm::new(c, eps, vb.pp("layer_norm4"))?,
            cross_attn_image_to_token: Attention::new(c, h, r, vb.pp("cross_attn_image_to_token"))?,
            skip_first_layer_pe,
        })
    }

    /// `queries` `(N, T, C)` with their prompt encoding `qpe`, `keys` `(N, HW, C)` with `kpe`.
    fn forward(
        &self,
        queries: &Tensor,
        keys: &Tensor,
        qpe: &Tensor,
        kpe: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let queries = if self.skip_first_layer_pe {
            self.self_attn.forward(queries, queries, queries)?
        } else {
            let q = (queries + qpe)?;
            (queries + self.self_attn.forward(&q, &q, queries)?)?
        };
        let queries = self.layer_norm1.forward(&queries)?;
        let q = (&queries + qpe)?;
        let k = keys.broadcast_add(kpe)?;
        let queries = (&queries + self.cross_attn_token_to_image.forward(&q, &k, keys)?)?;
        let queries = self.layer_norm2.forward(&queries)?;
        let queries = (&queries + self.mlp.forward(&queries)?)?;
        let queries = self.layer_norm3.forward(&queries)?;
        let q = (&queries + qpe)?;
        let k = keys.broadcast_add(kpe)?;
        let keys = (keys + self.cross_attn_image_to_token.forward(&k, &q, &queries)?)?;
        let keys = self.layer_norm4.forward(&keys)?;
        Ok((queries, keys))
    }
}

/// A 2×2, stride-2 transposed convolution on channels-last `(N, h, w, Cin)` → `(N, 2h, 2w, Cout)`:
/// every input pixel writes its own 2×2 block, so it is one matmul and a reshuffle.
#[derive(Debug, Clone)]
struct Upscale {
    weight: Tensor,
    bias: Tensor,
    cout: usize,
}

impl Upscale {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        // torch stores ConvTranspose2d weights as (in, out, kh, kw); lay them out as
        // (in, kh·kw·out) so the output comes channels-last.
        let w = vb.get((cin, cout, 2, 2), "weight")?;
        let weight = w
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((cin, 4 * cout))?;
        Ok(Self {
            weight,
            bias: vb.get(cout, "bias")?,
            cout,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, h, w, cin) = x.dims4()?;
        let co = self.cout;
        matmul(&x.reshape((n * h * w, cin))?, &self.weight)?
            .reshape((n, h, w, 2, 2, co))?
            .permute((0, 1, 3, 2, 4, 5))?
            .contiguous()?
            .reshape((n, 2 * h, 2 * w, co))?
            .broadcast_add(&self.bias)
    }
}

#[derive(Debug, Clone)]
pub struct MaskDecoder {
    iou_token: Tensor,
    mask_tokens: Tensor,
    layers: Vec<TwoWayBlock>,
    final_attn_token_to_image: Attention,
    layer_norm_final_attn: LayerNorm,
    upscale_conv1: Upscale,
    upscale_layer_norm: LayerNorm,
    upscale_conv2: Upscale,
    hypernetworks: Vec<FeedForward>,
    iou_prediction_head: FeedForward,
    num_mask_tokens: usize,
}

impl MaskDecoder {
    pub fn new(cfg: &SamMaskDecoderConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.hidden_size;
        let m = cfg.num_multimask_outputs + 1;
        let t = vb.pp("transformer");
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| TwoWayBlock::new(cfg, i == 0, t.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            iou_token: vb.get((1, c), "iou_token.weight")?,
            mask_tokens: vb.get((m, c), "mask_tokens.weight")?,
            layers,
            final_attn_token_to_image: Attention::new(
                c,
                cfg.num_attention_heads,
                cfg.attention_downsample_rate,
                t.pp("final_attn_token_to_image"),
            )?,
            // A plain nn.LayerNorm: torch's default eps 1e-5, not the config's.
            layer_norm_final_attn: LayerNorm::new(c, 1e-5, t.pp("layer_norm_final_attn"))?,
            upscale_conv1: Upscale::new(c, c / 4, vb.pp("upscale_conv1"))?,
            // SamLayerNorm's default eps (1e-6).
            upscale_layer_norm: LayerNorm::new(c / 4, 1e-6, vb.pp("upscale_layer_norm"))?,
            upscale_conv2: Upscale::new(c / 4, c / 8, vb.pp("upscale_conv2"))?,
            hypernetworks: (0..m)
                .map(|i| {
                    FeedForward::new(
                        c,
                        c,
                        c / 8,
                        3,
                        vb.pp(format!("output_hypernetworks_mlps.{i}")),
                    )
                })
                .collect::<Result<Vec<_>>>()?,
            iou_prediction_head: FeedForward::new(
                c,
                cfg.iou_head_hidden_dim,
                m,
                cfg.iou_head_depth,
                vb.pp("iou_prediction_head"),
            )?,
            num_mask_tokens: m,
        })
    }

    /// `image_embeddings` `(B, C, g, g)`, `image_pe` `(1, C, g, g)`, `sparse` `(B, P, T, C)`,
    /// `dense` `(1 or B, C, g, g)` → masks `(B, P, M', 4g, 4g)` and IoU `(B, P, M')`.
    pub fn forward(
        &self,
        image_embeddings: &Tensor,
        image_pe: &Tensor,
        sparse: Option<&Tensor>,
        dense: &Tensor,
        multimask_output: bool,
    ) -> Result<(Tensor, Tensor)> {
        let (b, c, gh, gw) = image_embeddings.dims4()?;
        let p = match sparse {
            Some(s) => s.dim(1)?,
            None => 1,
        };
        let n = b * p;
        let m = self.num_mask_tokens;
        let out_tokens = Tensor::cat(&[&self.iou_token, &self.mask_tokens], 0)?; // (1+m, C)
        let out_tokens = out_tokens.unsqueeze(0)?.expand((n, 1 + m, c))?;
        let tokens = match sparse {
            Some(s) => {
                let t = s.dim(2)?;
                Tensor::cat(
                    &[
                        out_tokens,
                        s.reshape((n, t, c))?.to_dtype(self.iou_token.dtype())?,
                    ],
                    1,
                )?
            }
            None => out_tokens.contiguous()?,
        };
        // Image side per prompt: (B, C, g, g) + dense → (B, HW, C) → repeated P times per image.
        let hw = gh * gw;
        let src = image_embeddings
            .broadcast_add(dense)?
            .reshape((b, c, hw))?
            .transpose(1, 2)?
            .contiguous()?;
        let keys0 = src
            .unsqueeze(1)?
            .expand((b, p, hw, c))?
            .reshape((n, hw, c))?
            .contiguous()?;
        let kpe = image_pe
            .reshape((1, c, hw))?
            .transpose(1, 2)?
            .contiguous()?;

        let mut queries = tokens.clone();
        let mut keys = keys0;
        for layer in &self.layers {
            (queries, keys) = layer.forward(&queries, &keys, &tokens, &kpe)?;
        }
        let q = (&queries + &tokens)?;
        let k = keys.broadcast_add(&kpe)?;
        let queries = (&queries + self.final_attn_token_to_image.forward(&q, &k, &keys)?)?;
        let queries = self.layer_norm_final_attn.forward(&queries)?;

        let iou_out = queries.narrow(1, 0, 1)?.squeeze(1)?; // (N, C)
        let mask_out = queries.narrow(1, 1, m)?; // (N, m, C)

        let up = self.upscale_conv1.forward(&keys.reshape((n, gh, gw, c))?)?;
        let up = Gelu::Erf.forward(&self.upscale_layer_norm.forward(&up)?)?;
        let up = Gelu::Erf.forward(&self.upscale_conv2.forward(&up)?)?; // (N, 4g, 4g, C/8)
        let (uh, uw, c8) = (up.dim(1)?, up.dim(2)?, up.dim(3)?);
        let hyper = (0..m)
            .map(|i| self.hypernetworks[i].forward(&mask_out.narrow(1, i, 1)?))
            .collect::<Result<Vec<_>>>()?;
        let hyper = Tensor::cat(&hyper, 1)?; // (N, m, C/8)
        let masks = matmul(&hyper, &up.reshape((n, uh * uw, c8))?.t()?)? // (N, m, HW')
            .reshape((b, p, m, uh, uw))?;
        let iou = self
            .iou_prediction_head
            .forward(&iou_out)?
            .reshape((b, p, m))?;
        let (start, len) = if multimask_output { (1, m - 1) } else { (0, 1) };
        Ok((
            masks.narrow(2, start, len)?.contiguous()?,
            iou.narrow(2, start, len)?.contiguous()?,
        ))
    }
}
