//! The floor every training loop stands on (stage 1 and stage 2): the optimiser and run
//! sections of a config, the resumable data cursor, and checkpoints holding several named models
//! with their optimisers, so a loop adds only its own step.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{load_varmap, varmap_tensors, RunDir};
use crate::train::optim::{AdamW, AdamWConfig};
use crate::train::schedule::ScheduleConfig;
use crate::util::rng::Rng;

pub use crate::pipeline::{Error, Result};

/// `[optim]`: how one model is optimised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub batch_size: usize,
    pub steps: u64,
    /// Gradient-norm clip (paper setup: 1.0).
    pub clip_grad: f64,
    pub schedule: ScheduleConfig,
    #[serde(default)]
    pub adamw: AdamWConfig,
}

impl OptimConfig {
    pub fn validate(&self, section: &str) -> Result<()> {
        if self.batch_size == 0 {
            return Err(format!("{section}.batch_size must be positive").into());
        }
        if !(self.schedule.lr.is_finite() && self.schedule.lr >= 0.0) {
            return Err(format!(
                "{section}.schedule.lr must be a non-negative number, got {}",
                self.schedule.lr
            )
            .into());
        }
        Ok(())
    }
}

/// `[run]`: seeds, checkpointing, validation and caching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub seed: u64,
    pub checkpoint_every: u64,
    /// 0 = validate only at the end.
    #[serde(default)]
    pub validate_every: u64,
    /// Feature cache folder (default: `$STORM_CACHE` or `~/.cache/storm`).
    #[serde(default)]
    pub cache_dir: Option<std::path::PathBuf>,
    /// Matmul precision of the training steps, `"f32"` (default) or `"bf16"` (autocast-style
    /// mixed precision; see `nn::precision`). The run's config.toml records the one that ran.
    #[serde(default)]
    pub precision: crate::nn::Precision,
}

/// Where a loop is in its data: the epoch and the position in that epoch's permutation. The
/// permutation is a function of (seed, epoch), so two numbers resume the order exactly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cursor {
    pub epoch: u64,
    pub pos: usize,
}

impl Cursor {
    /// The next batch of indices into `n` items; full batches only (a short tail starts the
    /// next epoch).
    pub fn next_batch(&mut self, n: usize, batch: usize, seed: u64) -> Vec<usize> {
        let b = batch.min(n);
        if self.pos + b > n {
            self.epoch += 1;
            self.pos = 0;
        }
        let order = epoch_order(n, seed, self.epoch);
        let idx = order[self.pos..self.pos + b].to_vec();
        self.pos += b;
        idx
    }
}

/// The permutation of epoch `epoch`.
pub fn epoch_order(n: usize, seed: u64, epoch: u64) -> Vec<usize> {
    use rand::seq::SliceRandom;
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut Rng::stream(
        seed ^ epoch.wrapping_mul(0xD1B5_4A32_D192_ED03),
        "data",
    ));
    order
}

/// One trained model and its optimiser, named in checkpoints.
pub struct Trained<'a> {
    /// Prefix of its tensors in a multi-model checkpoint (`""` for a single model, which keeps
    /// stage-1 checkpoints in their original layout).
    pub name: &'a str,
    pub map: &'a VarMap,
    pub opt: &'a mut AdamW,
}

fn prefixed(prefix: &str, t: HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    if prefix.is_empty() {
        return t;
    }
    t.into_iter()
        .map(|(k, v)| (format!("{prefix}/{k}"), v))
        .collect()
}

fn unprefixed(prefix: &str, t: &HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    if prefix.is_empty() {
        return t.clone();
    }
    let p = format!("{prefix}/");
    t.iter()
        .filter_map(|(k, v)| k.strip_prefix(&p).map(|k| (k.to_string(), v.clone())))
        .collect()
}

/// Save every model's weights and optimiser moments with the loop's `state` (step, cursor,
/// RNGs) as checkpoint `step`.
pub fn save<S: Serialize>(run: &RunDir, step: u64, models: &[Trained], state: &S) -> Result<()> {
    let mut weights = HashMap::new();
    let mut optim = HashMap::new();
    for m in models {
        weights.extend(prefixed(m.name, varmap_tensors(m.map)));
        optim.extend(prefixed(m.name, m.opt.state_tensors()));
    }
    run.save(step, &weights, &optim, state)?;
    Ok(())
}

/// Restore every model and optimiser from the run's last checkpoint; returns the loop's state.
pub fn resume<S: serde::de::DeserializeOwned>(
    run: &RunDir,
    models: &mut [Trained],
    step_of: impl Fn(&S) -> u64,
    device: &Device,
) -> Result<S> {
    let dir = run.latest()?;
    let ck = RunDir::load::<S>(&dir, device)?;
    let step = step_of(&ck.state);
    for m in models.iter_mut() {
        load_varmap(
            m.map,
            &unprefixed(m.name, &ck.model),
            &dir.join("model.safetensors"),
        )?;
        m.opt.load_state(&unprefixed(m.name, &ck.optim), step)?;
    }
    Ok(ck.state)
}

pub fn new_adamw(map: &VarMap, cfg: &OptimConfig) -> Result<AdamW> {
    Ok(AdamW::new(map, cfg.adamw.clone())?)
}
