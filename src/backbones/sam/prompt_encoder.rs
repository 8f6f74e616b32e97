//! SAM's prompt encoder for points and boxes (transformers `SamPromptEncoder`): each point or box
//! corner, shifted to its pixel centre and scaled to `[0, 1]` by the input size, gets the shared
//! Fourier encoding plus a learnt embedding of its role (background point, foreground point, top-
//! left corner, bottom-right corner); a not-a-point gets `not_a_point_embed` instead and a padding
//! point (label −10) zeros. Without boxes one not-a-point is appended to every point prompt.

use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::{PositionalEmbedding, Prompts, SamPromptEncoderConfig};

#[derive(Debug, Clone)]
pub struct PromptEncoder {
    point_embed: Vec<Tensor>,
    not_a_point_embed: Tensor,
    no_mask_embed: Tensor,
    input_size: usize,
    grid: usize,
}

impl PromptEncoder {
    pub fn new(cfg: &SamPromptEncoderConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.hidden_size;
        if cfg.num_point_embeddings < 4 {
            candle_core::bail!(
                "sam: num_point_embeddings is {}, points and boxes need 4",
                cfg.num_point_embeddings
            );
        }
        Ok(Self {
            point_embed: (0..cfg.num_point_embeddings)
                .map(|i| vb.get((1, c), &format!("point_embed.{i}.weight")))
                .collect::<Result<Vec<_>>>()?,
            not_a_point_embed: vb.get((1, c), "not_a_point_embed.weight")?,
            no_mask_embed: vb.get((1, c), "no_mask_embed.weight")?,
            input_size: cfg.image_size,
            grid: cfg.image_size / cfg.patch_size,
        })
    }

    /// The dense embedding without a mask prompt: `no_mask_embed` over the grid, `(1, C, g, g)`.
    pub fn no_mask_embedding(&self) -> Result<Tensor> {
        let c = self.no_mask_embed.dim(1)?;
        self.no_mask_embed
            .reshape((1, c, 1, 1))?
            .expand((1, c, self.grid, self.grid))
    }

    fn encode(&self, pe: &PositionalEmbedding, coords: &Tensor) -> Result<Tensor> {
        let dt = self.no_mask_embed.dtype();
        let c = ((coords.to_dtype(dt)? + 0.5)? / self.input_size as f64)?;
        pe.forward(&c)
    }

    /// The sparse embeddings `(B, P, T, C)` of `prompts`, or `None` without any.
    pub(crate) fn forward(
        &self,
        pe: &PositionalEmbedding,
        prompts: &Prompts,
        batch: usize,
    ) -> Result<Option<Tensor>> {
        let mut parts = Vec::new();
        if let Some((points, labels)) = &prompts.points {
            let (b, p, n, _) = points.dims4()?;
            if b != batch {
                candle_core::bail!("sam: {b} point prompts for {batch} images");
            }
            let labels = labels.to_dtype(DType::F32)?;
            let (points, labels) = if prompts.boxes.is_none() {
                let pad_pt = Tensor::zeros((b, p, 1, 2), points.dtype(), points.device())?;
                // The padding point sits at (0, 0) before the +0.5 shift, as in transformers.
                let pad_pt = (pad_pt - 0.5)?;
                let pad_lb = Tensor::full(-1f32, (b, p, 1), labels.device())?;
                (
                    Tensor::cat(&[points.to_dtype(pad_pt.dtype())?, pad_pt], 2)?,
                    Tensor::cat(&[labels, pad_lb], 2)?,
                )
            } else {
                (points.clone(), labels)
            };
            let n = n + usize::from(prompts.boxes.is_none());
            let emb = self.encode(pe, &points)?; // (b, p, n, c)
            let c = emb.dim(D::Minus1)?;
            let shape = (b, p, n, c);
            let is = |v: f64| -> Result<Tensor> {
                labels
                    .eq(v)?
                    .unsqueeze(3)?
                    .broadcast_as(shape)?
                    .contiguous()
            };
            let zeros = emb.zeros_like()?;
            let nap = self.not_a_point_embed.broadcast_as(shape)?.contiguous()?;
            let mut e = is(-1.0)?.where_cond(&nap, &emb)?;
            e = is(-10.0)?.where_cond(&zeros, &e)?;
            e = is(0.0)?.where_cond(&e.broadcast_add(&self.point_embed[0])?, &e)?;
            e = is(1.0)?.where_cond(&e.broadcast_add(&self.point_embed[1])?, &e)?;
            parts.push(e);
        }
        if let Some(boxes) = &prompts.boxes {
            let (b, p, _) = boxes.dims3()?;
            if b != batch {
                candle_core::bail!("sam: {b} box prompts for {batch} images");
            }
            let corners = boxes.reshape((b, p, 2, 2))?;
            let emb = self.encode(pe, &corners)?;
            let tl = emb.narrow(2, 0, 1)?.broadcast_add(&self.point_embed[2])?;
            let br = emb.narrow(2, 1, 1)?.broadcast_add(&self.point_embed[3])?;
            parts.push(Tensor::cat(&[tl, br], 2)?);
        }
        if parts.is_empty() {
            return Ok(None);
        }
        if parts.len() == 2 && parts[0].dim(1)? != parts[1].dim(1)? {
            candle_core::bail!(
                "sam: {} point prompts and {} box prompts per image; give as many of each",
                parts[0].dim(1)?,
                parts[1].dim(1)?
            );
        }
        Ok(Some(Tensor::cat(&parts, 2)?))
    }
}
