//! An exported policy folder, everything `storm rollout --policy DIR` and `storm eval` need:
//!
//! ```text
//! DIR/policy.json          PolicyInfo: visual model, architecture, backbones (portable) and their
//!                          fingerprints, normalisation, tasks, instructions and nouns, camera,
//!                          image size, demo seeds, execution settings
//! DIR/policy.safetensors   the policy network (and the mask CNN)
//! DIR/module.safetensors   the (refined) slot module, for slot-based visual models
//! DIR/module.json          its ModuleInfo, so `storm discover` scores the refined module too
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::net::{PolicyConfig, Widths};
use super::normalize::Normalizer;
use super::PolicyError;
use crate::pipeline::{Fingerprints, ModelsConfig};
use crate::slots::{LossConfig, SlotsConfig};

/// Bumped when the folder's layout changes.
pub const POLICY_FORMAT: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyInfo {
    pub format: u32,
    pub policy: PolicyConfig,
    pub widths: Widths,
    /// Backbones (absolute paths or hub ids) and the content they must have.
    pub models: ModelsConfig,
    pub fingerprints: Fingerprints,
    /// The matmul precision it was trained at (`f32` for policies written before it was recorded).
    #[serde(default)]
    pub precision: crate::nn::Precision,
    /// The slot module's configuration and objective, for slot-based visual models.
    pub slots: Option<SlotsConfig>,
    pub loss: Option<LossConfig>,
    /// Simulator of the demonstrations (`metaworld`, `libero`, …).
    pub env: String,
    pub tasks: Vec<String>,
    /// Task → instruction.
    pub instructions: BTreeMap<String, String>,
    /// Instruction → the nouns that condition the slots (spaCy + "robot arm").
    pub nouns: BTreeMap<String, Vec<String>>,
    pub camera: String,
    /// Frame height and width of the demonstrations (square frames: `image_size`).
    pub frame_hw: (usize, usize),
    pub image_size: usize,
    pub action_dim: usize,
    pub cameras: Vec<String>,
    pub action_norm: Normalizer,
    pub proprio_norm: Normalizer,
    /// Task → seeds of its demonstrations (evaluation must use others).
    pub demo_seeds: BTreeMap<String, Vec<u64>>,
    /// The demonstration folder, as given.
    pub demos: PathBuf,
    /// Training steps the weights have seen.
    pub step: u64,
    /// The training seed (`run.seed`, `train-policy --seed`); `None` in policies written before
    /// it was recorded.
    #[serde(default)]
    pub seed: Option<u64>,
}

impl PolicyInfo {
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("policy.json")
    }

    pub fn read(dir: &Path) -> Result<Self, PolicyError> {
        let path = Self::path(dir);
        let text = std::fs::read_to_string(&path).map_err(|e| PolicyError::File {
            path: path.clone(),
            message: format!("{e} (is this a `storm train-policy` run folder?)"),
        })?;
        let info: Self = serde_json::from_str(&text).map_err(|e| PolicyError::File {
            path: path.clone(),
            message: e.to_string(),
        })?;
        if info.format != POLICY_FORMAT {
            return Err(PolicyError::File {
                path,
                message: format!(
                    "policy format {}, this storm reads {POLICY_FORMAT}",
                    info.format
                ),
            });
        }
        Ok(info)
    }

    /// A hash of the folder's content (policy.json and every weight file): what identifies a
    /// trained policy in evaluation records.
    pub fn fingerprint(dir: &Path) -> Result<String, PolicyError> {
        let mut h = crate::util::hash::FNV_OFFSET;
        for f in ["policy.json", "policy.safetensors", "module.safetensors"] {
            let p = dir.join(f);
            if !p.is_file() && f == "module.safetensors" {
                continue;
            }
            let bytes = std::fs::read(&p).map_err(|e| PolicyError::File {
                path: p.clone(),
                message: e.to_string(),
            })?;
            h = crate::util::hash::fnv1a(&bytes, h);
        }
        Ok(format!("{h:016x}"))
    }

    pub fn write(&self, dir: &Path) -> Result<(), PolicyError> {
        let path = Self::path(dir);
        let json = serde_json::to_vec_pretty(self).map_err(|e| PolicyError::File {
            path: path.clone(),
            message: e.to_string(),
        })?;
        crate::util::fs::atomic_write(&path, &json).map_err(|e| PolicyError::File {
            path,
            message: e.to_string(),
        })
    }
}
