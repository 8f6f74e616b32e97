//! The `storm train-policy` config and options.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{err, Result};
use crate::pipeline::{BackboneOverrides, ModelsConfig};
use crate::policy::net::PolicyConfig;
use crate::slots::{LossConfig, SlotsConfig};
use crate::train::run::{OptimConfig, RunConfig};

/// `[refine]`: the visual model's own optimiser in stage 2: the slot module's refinement
/// (paper: lr 1e-5, "all other hyperparameters of the visual module unchanged"), or DINOv2's
/// fine-tuning for `dinov2-ft` (the paper gives no rate for it): the policy's schedule shape
/// and clipping, at this peak learning rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    pub lr: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self { lr: 1e-5 }
    }
}

/// A `storm train-policy` config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTrainConfig {
    /// The demonstration folder (`--demos`; recorded so `--resume` needs no arguments).
    #[serde(default)]
    pub demos: Option<PathBuf>,
    /// Demonstrations held out for validation, per task: the last this many of each task in
    /// the folder (`--val-episodes`). Validated every `run.validate_every` steps and at the
    /// end; 0 (default) trains on every episode.
    #[serde(default)]
    pub val_episodes: usize,
    /// The stage-1 run the slot module comes from (`--module`).
    #[serde(default)]
    pub module: Option<PathBuf>,
    /// Backbones. With `--module`, the module's own; a config that names others is refused.
    #[serde(default)]
    pub models: Option<ModelsConfig>,
    /// The fresh module of `slots-scratch` (backbone widths filled in).
    #[serde(default)]
    pub slots: Option<SlotsConfig>,
    /// The objective of `slots-scratch`'s module (default: the paper's).
    #[serde(default)]
    pub loss: Option<LossConfig>,
    #[serde(default)]
    pub policy: PolicyConfig,
    pub optim: OptimConfig,
    #[serde(default)]
    pub refine: RefineConfig,
    pub run: RunConfig,
}

impl PolicyTrainConfig {
    /// The visual model's learning rate when the policy's is `lr`: the policy's schedule,
    /// scaled to peak at `refine.lr`.
    pub fn visual_lr(&self, lr: f64) -> f64 {
        lr * self.refine.lr / self.optim.schedule.lr.max(f64::MIN_POSITIVE)
    }

    pub fn validate(&self) -> Result<()> {
        self.policy.validate().map_err(err)?;
        self.optim.validate("optim")?;
        if self.run.checkpoint_every == 0 {
            return Err(err("run.checkpoint_every must be positive"));
        }
        if !(self.refine.lr.is_finite() && self.refine.lr >= 0.0) {
            return Err(err(format!(
                "refine.lr must be >= 0, got {}",
                self.refine.lr
            )));
        }
        Ok(())
    }
}

/// What `storm train-policy` was asked beyond the config.
#[derive(Debug, Clone, Default)]
pub struct PolicyTrainOptions {
    pub resume: bool,
    pub stop_at: Option<u64>,
    pub quiet: bool,
    pub rerun: Option<PathBuf>,
    pub backbones: BackboneOverrides,
}
