//! The visual models stage 2 compares (paper Tables II and III), one config switch each, all
//! feeding the same policy: per frame a set of tokens of one width.
//!
//! | `visual` | tokens per frame | what trains |
//! |---|---|---|
//! | `storm` | K slots ⊕ mask code of a stage-1 module | policy; module refined by its own loss at `refine.lr`, detached from the policy |
//! | `storm-frozen` | same | policy only (Table III "Slots frozen") |
//! | `dinosaur` | same, from a module pretrained without nouns, `l_sem`, `l_pen` | as `storm` |
//! | `slots-scratch` | same, from a fresh module | policy and module together: the policy loss reaches the slots (Table III "Slots scratch") |
//! | `dinov2` | frozen patch tokens average-pooled to a `g × g` grid ⊕ the cell centre | policy only |
//! | `dinov2-ft` | the same tokens from a DINOv2 fine-tuned with the policy (Table II "DINOv2 ft.") | policy and DINOv2 together, DINOv2 at `refine.lr` |
//! | `state` | MetaWorld's privileged object state: 2 object poses + the goal, 7 values each | policy only |
//! | `none` | nothing: proprioception and task only (the blind floor) | policy only |

use candle_core::{Result, Tensor, D};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisualKind {
    #[default]
    Storm,
    StormFrozen,
    SlotsScratch,
    Dinosaur,
    Dinov2,
    Dinov2Ft,
    State,
    None,
}

pub const VISUAL_KINDS: &[&str] = &[
    "storm",
    "storm-frozen",
    "slots-scratch",
    "dinosaur",
    "dinov2",
    "dinov2-ft",
    "state",
    "none",
];

impl std::str::FromStr for VisualKind {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        serde_json::from_value(serde_json::Value::String(s.to_string())).map_err(|_| {
            format!(
                "unknown visual model `{s}`: expected one of {}",
                VISUAL_KINDS.join(", ")
            )
        })
    }
}

impl std::fmt::Display for VisualKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = serde_json::to_value(self).expect("unit enum");
        f.write_str(v.as_str().expect("string"))
    }
}

impl VisualKind {
    /// Tokens come from a STORM/DINOSAUR slot module.
    pub fn uses_slots(self) -> bool {
        matches!(
            self,
            Self::Storm | Self::StormFrozen | Self::SlotsScratch | Self::Dinosaur
        )
    }
    /// The module comes from a stage-1 run (`--module`).
    pub fn needs_pretrained(self) -> bool {
        matches!(self, Self::Storm | Self::StormFrozen | Self::Dinosaur)
    }
    /// The module's weights change during stage 2.
    pub fn trains_module(self) -> bool {
        matches!(self, Self::Storm | Self::SlotsScratch | Self::Dinosaur)
    }
    /// The policy loss is stopped at the slots (paper §III-C "feature-level gradient detachment").
    pub fn detached(self) -> bool {
        self != Self::SlotsScratch
    }
    /// Needs DINOv2 features of the frames.
    pub fn needs_features(self) -> bool {
        self.uses_slots() || self.pools_patches()
    }
    /// Tokens are DINOv2's patch tokens pooled to a grid ([`pooled_patches`]).
    pub fn pools_patches(self) -> bool {
        matches!(self, Self::Dinov2 | Self::Dinov2Ft)
    }
    /// DINOv2 itself trains in stage 2: its features are computed from the frames at every
    /// step, never cached.
    pub fn trains_backbone(self) -> bool {
        self == Self::Dinov2Ft
    }
}

/// Width of one MetaWorld state token and the number of them.
pub const STATE_TOKEN: usize = 7;
pub const STATE_TOKENS: usize = 3;

/// MetaWorld's 39-d observation as privileged object tokens: object 1 (position + quaternion,
/// obs[4..11]), object 2 (obs[11..18]), the goal position (obs[36..39], zero-padded to 7).
pub fn state_tokens(state: &[f64]) -> std::result::Result<Vec<f32>, String> {
    if state.len() != 39 {
        return Err(format!(
            "the `state` visual model reads MetaWorld's 39-d observation; this frame has {} values",
            state.len()
        ));
    }
    let mut out = Vec::with_capacity(STATE_TOKEN * STATE_TOKENS);
    out.extend(state[4..18].iter().map(|&v| v as f32));
    out.extend(state[36..39].iter().map(|&v| v as f32));
    out.extend([0.0; 4]);
    Ok(out)
}

/// Frozen patch features `(B, N, F)` on an `h × w` grid average-pooled to `g × g` cells, each
/// with its cell centre in [-1, 1] appended: `(B, g², F + 2)`.
pub fn pooled_patches(features: &Tensor, grid: (usize, usize), g: usize) -> Result<Tensor> {
    let (b, n, f) = features.dims3()?;
    let (h, w) = grid;
    if n != h * w || g == 0 || h % g != 0 || w % g != 0 {
        candle_core::bail!(
            "cannot pool a {h}x{w} patch grid ({n} tokens) into {g}x{g} cells: policy.dinov2_grid must divide the grid"
        );
    }
    let (ch, cw) = (h / g, w / g);
    let x = features
        .reshape((b, g, ch, g, cw, f))?
        .mean(4)?
        .mean(2)? // (b, g, g, f)
        .reshape((b, g * g, f))?;
    let c = |i: usize| ((i as f32 + 0.5) / g as f32) * 2.0 - 1.0;
    let pos: Vec<f32> = (0..g * g).flat_map(|p| [c(p % g), c(p / g)]).collect();
    let pos =
        Tensor::from_vec(pos, (1, g * g, 2), features.device())?.broadcast_as((b, g * g, 2))?;
    Tensor::cat(&[x, pos.to_dtype(features.dtype())?], D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for n in VISUAL_KINDS {
            let k: VisualKind = n.parse().unwrap();
            assert_eq!(k.to_string(), *n);
        }
        assert!("dino"
            .parse::<VisualKind>()
            .unwrap_err()
            .contains("storm-frozen"));
    }

    #[test]
    fn pooling_averages_cells_and_appends_centres() {
        // 1 image, 2×2 grid, F = 1: values 0..4 → one cell with mean 1.5 at the centre (0, 0).
        let f = Tensor::from_vec(
            vec![0f32, 1.0, 2.0, 3.0],
            (1, 4, 1),
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let p = pooled_patches(&f, (2, 2), 1).unwrap();
        assert_eq!(p.dims(), &[1, 1, 3]);
        assert_eq!(
            p.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![1.5, 0.0, 0.0]
        );
        let p = pooled_patches(&f, (2, 2), 2).unwrap();
        assert_eq!(
            p.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![0.0, -0.5, -0.5, 1.0, 0.5, -0.5, 2.0, -0.5, 0.5, 3.0, 0.5, 0.5]
        );
    }
}
