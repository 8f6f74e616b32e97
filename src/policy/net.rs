//! The stage-2 policy network (paper §III-C, Fig. 1b): per history frame a proprioception token
//! and the visual model's tokens; one global task token (the frozen CLIP-text embedding of the
//! instruction); a learnable `[ACT]` token, last. Each token gets a learned type embedding, and
//! frame tokens a learned time embedding (and visual tokens a per-index embedding, since slot k
//! is bound to noun k). A decoder-only transformer (pre-LN, causal self-attention: `[ACT]`, last,
//! attends to every token) reads the `[ACT]` output into the action head.
//!
//! Where the paper is silent, the defaults are those of the PyTorch study of this architecture on
//! a 2-core CPU (docs/stage2.md#the-pytorch-reference-study: d 128, 4 heads, feed-forward 256, 2
//! layers, dropout 0.1, AdamW 5e-4 with 200 warm-up steps), which reached 93–100% with privileged
//! state tokens.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::head::{ActionHead, HeadKind};
use super::mask_encoding::MaskEncoding;
use super::normalize::NormMode;
use super::visual::VisualKind;
use crate::nn::attention::causal_mask;
use crate::nn::norm::LayerNorm;
use crate::nn::transformer::{Dropout, TransformerLayer};
use crate::nn::Linear;

/// `[policy]`: the architecture, shared by every visual model, and how its chunks are executed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    pub visual: VisualKind,
    pub mask_encoding: MaskEncoding,
    /// Frames of history (paper: 4).
    pub history: usize,
    /// Actions predicted per query (paper: 10).
    pub chunk: usize,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
    pub ff: usize,
    pub dropout: f64,
    /// Causal self-attention (a decoder); false = full self-attention.
    pub causal: bool,
    pub head: HeadKind,
    /// GMM modes (robomimic's default: 5) and std floor (robomimic's BC default: 1e-4).
    pub gmm_modes: usize,
    pub gmm_min_std: f64,
    /// `dinov2` visual model: patch tokens pooled to a `g × g` grid.
    pub dinov2_grid: usize,
    /// Actions executed from each predicted chunk before the next query (1..=chunk).
    pub n_action_steps: usize,
    /// ACT's temporal ensembling coefficient k (weights exp(−k·i), i = 0 the oldest
    /// prediction); when set, the policy is queried every step (n_action_steps is then 1).
    pub temporal_ensemble: Option<f64>,
    pub action_norm: NormMode,
    pub proprio_norm: NormMode,
    /// Camera the policy sees (default: the dataset's first).
    pub camera: Option<String>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            visual: VisualKind::Storm,
            mask_encoding: MaskEncoding::Center,
            history: 4,
            chunk: 10,
            dim: 128,
            heads: 4,
            layers: 2,
            ff: 256,
            dropout: 0.1,
            causal: true,
            head: HeadKind::Mse,
            gmm_modes: 5,
            gmm_min_std: 1e-4,
            dinov2_grid: 4,
            n_action_steps: 10,
            temporal_ensemble: None,
            action_norm: NormMode::MinMax,
            proprio_norm: NormMode::MeanStd,
            camera: None,
        }
    }
}

impl PolicyConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (name, v) in [
            ("history", self.history),
            ("chunk", self.chunk),
            ("dim", self.dim),
            ("heads", self.heads),
            ("layers", self.layers),
            ("ff", self.ff),
            ("gmm_modes", self.gmm_modes),
        ] {
            if v == 0 {
                return Err(format!("policy.{name} must be positive, got 0"));
            }
        }
        if self.dim % self.heads != 0 {
            return Err(format!(
                "policy.dim = {} is not divisible by policy.heads = {}",
                self.dim, self.heads
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!(
                "policy.dropout must be in [0, 1), got {}",
                self.dropout
            ));
        }
        if self.n_action_steps == 0 || self.n_action_steps > self.chunk {
            return Err(format!(
                "policy.n_action_steps must be in 1..={} (the chunk), got {}",
                self.chunk, self.n_action_steps
            ));
        }
        if self.head == HeadKind::Gmm && self.action_norm != NormMode::MinMax {
            return Err(
                "policy.head = \"gmm\" has tanh-bounded means: policy.action_norm must be \"min_max\""
                    .into(),
            );
        }
        Ok(())
    }
}

/// The widths the network is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Widths {
    /// Visual tokens per frame and their width (0 tokens for `none`).
    pub visual_tokens: usize,
    pub visual_dim: usize,
    pub proprio_dim: usize,
    pub text_dim: usize,
    pub action_dim: usize,
}

/// One batch of policy inputs (already normalised).
#[derive(Debug, Clone)]
pub struct PolicyInput {
    /// `(B, T, V, C)`, or None when the visual model has no tokens.
    pub visual: Option<Tensor>,
    /// `(B, T, P)`.
    pub proprio: Tensor,
    /// `(B, E)`.
    pub task: Tensor,
}

#[derive(Debug, Clone)]
pub struct PolicyNet {
    pub cfg: PolicyConfig,
    pub widths: Widths,
    visual_proj: Option<Linear>,
    proprio_proj: Linear,
    task_proj: Linear,
    act_token: Tensor,
    /// (4, d): proprio, visual, task, act.
    type_emb: Tensor,
    /// (T, d).
    time_emb: Tensor,
    /// (V, d) or None.
    index_emb: Option<Tensor>,
    layers: Vec<TransformerLayer>,
    ln_f: LayerNorm,
    pub head: ActionHead,
}

impl PolicyNet {
    pub fn new(cfg: &PolicyConfig, w: Widths, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let d = cfg.dim;
        let emb = |shape: (usize, usize), name: &str| {
            vb.get_with_hints(
                shape,
                name,
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )
        };
        let has_visual = w.visual_tokens > 0;
        Ok(Self {
            cfg: cfg.clone(),
            widths: w,
            visual_proj: if has_visual {
                Some(Linear::new(w.visual_dim, d, true, vb.pp("visual_proj"))?)
            } else {
                None
            },
            proprio_proj: Linear::new(w.proprio_dim, d, true, vb.pp("proprio_proj"))?,
            task_proj: Linear::new(w.text_dim, d, true, vb.pp("task_proj"))?,
            act_token: emb((1, d), "act_token")?,
            type_emb: emb((4, d), "type_emb")?,
            time_emb: emb((cfg.history, d), "time_emb")?,
            index_emb: if has_visual {
                Some(emb((w.visual_tokens, d), "index_emb")?)
            } else {
                None
            },
            layers: (0..cfg.layers)
                .map(|i| TransformerLayer::new(d, cfg.heads, cfg.ff, vb.pp(format!("layers.{i}"))))
                .collect::<Result<_>>()?,
            ln_f: LayerNorm::new(d, 1e-5, vb.pp("ln_f"))?,
            head: ActionHead::new(
                cfg.head,
                d,
                cfg.chunk,
                w.action_dim,
                cfg.gmm_modes,
                cfg.gmm_min_std,
                vb.pp("head"),
            )?,
        })
    }

    /// The `[ACT]` output `(B, d)`.
    pub fn forward(&self, x: &PolicyInput, mut dropout: Option<&mut Dropout>) -> Result<Tensor> {
        let (b, t, _) = x.proprio.dims3()?;
        let d = self.cfg.dim;
        if t != self.cfg.history {
            candle_core::bail!(
                "{t} frames given, the policy has a history of {}",
                self.cfg.history
            );
        }
        let ty = |i: usize| self.type_emb.get(i);
        let time = self.time_emb.unsqueeze(0)?; // (1, T, d)
                                                // Per frame: proprio token, then the visual tokens.
        let prop = self
            .proprio_proj
            .forward(&x.proprio)?
            .broadcast_add(&time)?
            .broadcast_add(&ty(0)?)?
            .unsqueeze(2)?; // (B, T, 1, d)
        let frames = match (&x.visual, &self.visual_proj, &self.index_emb) {
            (Some(v), Some(proj), Some(idx)) => {
                let vt = proj
                    .forward(v)?
                    .broadcast_add(&time.unsqueeze(2)?)?
                    .broadcast_add(&idx.unsqueeze(0)?.unsqueeze(0)?)?
                    .broadcast_add(&ty(1)?)?; // (B, T, V, d)
                Tensor::cat(&[prop, vt], 2)?
            }
            (None, None, None) => prop,
            _ => candle_core::bail!(
                "visual tokens given to a policy built without them, or the reverse"
            ),
        };
        let per_frame = frames.dim(2)?;
        let frames = frames.reshape((b, t * per_frame, d))?;
        let task = self
            .task_proj
            .forward(&x.task)?
            .broadcast_add(&ty(2)?)?
            .unsqueeze(1)?;
        let act = self
            .act_token
            .broadcast_add(&ty(3)?.unsqueeze(0)?)?
            .unsqueeze(0)?
            .broadcast_as((b, 1, d))?;
        let mut h = Tensor::cat(&[frames, task, act.contiguous()?], 1)?;
        let n = h.dim(1)?;
        let mask = if self.cfg.causal {
            Some(causal_mask(n, h.device())?)
        } else {
            None
        };
        for layer in &self.layers {
            h = layer.forward(&h, mask.as_ref(), dropout.as_deref_mut())?;
        }
        let last = h.narrow(1, n - 1, 1)?.squeeze(1)?;
        self.ln_f.forward(&last.contiguous()?)
    }

    pub fn loss(
        &self,
        x: &PolicyInput,
        actions: &Tensor,
        pad: &Tensor,
        dropout: Option<&mut Dropout>,
    ) -> Result<Tensor> {
        let act = self.forward(x, dropout)?;
        self.head.loss(&act, actions, pad)
    }

    /// Without dropout, the loss and the predicted chunk of one forward (validation).
    pub fn evaluate(
        &self,
        x: &PolicyInput,
        actions: &Tensor,
        pad: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let act = self.forward(x, None)?;
        let loss = self.head.loss(&act, actions, pad)?;
        let pred = self
            .head
            .predict(&act, self.cfg.chunk, self.widths.action_dim)?;
        Ok((loss, pred))
    }

    /// Normalised chunk `(B, H, A)`, without dropout.
    pub fn predict(&self, x: &PolicyInput) -> Result<Tensor> {
        let act = self.forward(x, None)?;
        self.head
            .predict(&act, self.cfg.chunk, self.widths.action_dim)
    }
}
