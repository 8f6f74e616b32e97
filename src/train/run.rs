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

impl RunConfig {
    /// The feature cache folder: `cache_dir`, else [`crate::util::dirs::default_cache_dir`].
    pub fn cache_root(&self) -> std::path::PathBuf {
        self.cache_dir
            .clone()
            .unwrap_or_else(crate::util::dirs::default_cache_dir)
    }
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

/// How a command starts or continues the run in a folder.
#[derive(Debug, Clone)]
pub struct RunStart<C> {
    pub config: C,
    /// Continue from the folder's last checkpoint (else start at step 0).
    pub resume: bool,
    /// What to tell the user about the choice, if anything surprising.
    pub notice: Option<String>,
}

/// The config and starting point of a run in `run`, such that a scheduler can requeue a job
/// with the same command line. Without `--resume`: `config_file` with `identity` applied (a
/// folder that already holds a checkpoint is refused). With `--resume`: the run's stored
/// config; `identity` (the flags that say which run this is: visual model, demos, module...)
/// must agree with it, and a disagreeing one is refused naming the field and both values;
/// `config_file` is accepted and not re-read (the stored config came from it). A run killed
/// before its first checkpoint starts again at step 0 and says so. `adjust` (flags a resumed
/// run may change, such as the total steps) applies in every case.
pub fn start_run<C: Serialize + serde::de::DeserializeOwned>(
    run: &RunDir,
    resume: bool,
    config_file: Option<&std::path::Path>,
    identity: impl Fn(&mut C),
    adjust: impl Fn(&mut C),
) -> Result<RunStart<C>> {
    let from_file = |path: &std::path::Path| -> Result<C> {
        let mut c: C = crate::util::config::load_toml(path)?;
        identity(&mut c);
        Ok(c)
    };
    let has_checkpoint = run.latest().is_ok();
    let root = run.root.display();
    let mut start = match (resume, has_checkpoint, config_file) {
        (false, true, _) => {
            return Err(Error::Invalid(format!(
                "{root} already holds a run; pass --resume to continue it or choose another --out"
            )))
        }
        (false, false, None) => {
            return Err(Error::Invalid(
                "--config is required unless --resume is given".into(),
            ))
        }
        (false, false, Some(path)) => RunStart {
            config: from_file(path)?,
            resume: false,
            notice: None,
        },
        (true, true, _) => {
            let stored: C = run.read_config()?;
            let mut flagged: C = run.read_config()?;
            identity(&mut flagged);
            let (a, b) = (
                serde_json::to_value(&stored)?,
                serde_json::to_value(&flagged)?,
            );
            if let Some((field, was, now)) = first_difference(&a, &b, "") {
                return Err(Error::Invalid(format!(
                    "--resume: {} has {field} = {was}, the command line says {now}: resume with the run's own value or start another --out",
                    run.config_path().display()
                )));
            }
            RunStart {
                config: stored,
                resume: true,
                notice: None,
            }
        }
        (true, false, file) => {
            let config = match file {
                Some(path) => from_file(path)?,
                None if run.config_path().is_file() => {
                    let mut c: C = run.read_config()?;
                    identity(&mut c);
                    c
                }
                None => {
                    return Err(Error::Invalid(format!(
                        "--resume: no run to resume in {root} (no checkpoint, no config.toml); start one with --config FILE"
                    )))
                }
            };
            RunStart {
                config,
                resume: false,
                notice: Some(format!(
                    "--resume: {root} has no checkpoint yet; starting from step 0"
                )),
            }
        }
    };
    adjust(&mut start.config);
    Ok(start)
}

/// The first field (dotted path) where `b` differs from `a`, with both values.
fn first_difference(
    a: &serde_json::Value,
    b: &serde_json::Value,
    path: &str,
) -> Option<(String, String, String)> {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            keys.into_iter().find_map(|k| {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                let null = Value::Null;
                first_difference(x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), &p)
            })
        }
        _ if a == b => None,
        _ => Some((path.to_string(), a.to_string(), b.to_string())),
    }
}
