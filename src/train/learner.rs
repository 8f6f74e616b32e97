//! The one training loop of both stages (in the spirit of burn's `Learner`): resume, the
//! metrics log, progress, the finite-loss check, validation, checkpoints, in one order for
//! stage 1 (`storm pretrain`) and stage 2 (`storm train-policy`). A stage says only what one
//! step, one validation and one log line are ([`TrainStep`]).
//!
//! Per step: draw the batch from the resumable [`Cursor`], update at the schedule's rate, refuse
//! a non-finite loss (naming the term and the step, before anything is written), log; then
//! validate (every `run.validate_every` steps and at the last step), and then checkpoint (every
//! `run.checkpoint_every` steps), so that a run resumed from a checkpoint never lacks that
//! step's validation. A run stopped early (`--stop-at`) checkpoints where it stopped.

use std::time::Instant;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::checkpoint::RunDir;
use crate::train::run::{resume, save, Cursor, OptimConfig, RunConfig, Trained};
use crate::train::schedule::warmup_cosine;
use crate::util::log::MetricsLog;
use crate::viz::Recorder;

pub use crate::pipeline::{Error, Result};

/// What the loop asks of a stage.
pub trait TrainStep {
    /// The stage's resumable random streams (slot noise, dropout), checkpointed with the step.
    type Rngs: Serialize + DeserializeOwned;
    /// One step's losses and norms.
    type Stats: Copy;
    /// One validation's results.
    type Validation;
    /// The progress label and recording name (`pretrain`, `train-policy`).
    const LABEL: &'static str;

    /// How many training items the data cursor walks.
    fn items(&self) -> usize;
    /// The models and their optimisers, as checkpoints name them.
    fn trained(&mut self) -> Vec<Trained<'_>>;
    /// One update on training items `idx` at learning rate `lr`.
    fn step(
        &mut self,
        idx: &[usize],
        step: u64,
        lr: f64,
        rngs: &mut Self::Rngs,
    ) -> Result<Self::Stats>;
    /// The loss terms of a step, named as the log names them; each must be finite.
    fn losses(stats: &Self::Stats) -> Vec<(&'static str, f64)>;
    /// The step's metrics.jsonl fields (the loop adds `step`, `lr`, `epoch`, `it_per_s`).
    fn log_line(&self, stats: &Self::Stats, lr: f64) -> serde_json::Value;
    /// The progress bar's message after a step.
    fn message(stats: &Self::Stats) -> String;
    /// The step's scalars for the recording.
    fn scalars(stats: &Self::Stats) -> Vec<(&'static str, f64)>;
    /// Validation at `step` (`last`: the run's last step), `None` without held-out data.
    fn validate(
        &mut self,
        step: u64,
        last: bool,
        rec: &Recorder,
    ) -> Result<Option<Self::Validation>>;
    /// The validation's metrics.jsonl line.
    fn validation_line(v: &Self::Validation, step: u64, last: bool) -> serde_json::Value;
    /// At each checkpoint and at the end: what the stage records (a no-op when disabled).
    fn record(&self, _rec: &Recorder, _step: u64) -> Result<()> {
        Ok(())
    }
}

/// The loop's resumable state: the step, the data cursor and the stage's streams (one flat
/// `state.json` object, as both stages wrote it before they shared this loop).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(
    from = "StoredLoopState<R>",
    bound(deserialize = "R: DeserializeOwned")
)]
pub struct LoopState<R> {
    pub step: u64,
    pub cursor: Cursor,
    #[serde(flatten)]
    pub rngs: R,
}

/// `state.json` as either stage wrote it: stage 1's cursor flat (`epoch`, `pos`), stage 2's
/// nested (`cursor`), so runs checkpointed before the stages shared this loop still resume.
#[derive(Deserialize)]
#[serde(bound(deserialize = "R: DeserializeOwned"))]
struct StoredLoopState<R> {
    step: u64,
    #[serde(default)]
    cursor: Option<Cursor>,
    #[serde(default)]
    epoch: u64,
    #[serde(default)]
    pos: usize,
    #[serde(flatten)]
    rngs: R,
}

impl<R> From<StoredLoopState<R>> for LoopState<R> {
    fn from(s: StoredLoopState<R>) -> Self {
        Self {
            step: s.step,
            cursor: s.cursor.unwrap_or(Cursor {
                epoch: s.epoch,
                pos: s.pos,
            }),
            rngs: s.rngs,
        }
    }
}

/// What a command asks of a run beyond its config.
#[derive(Debug, Clone, Default)]
pub struct LoopOptions {
    /// Continue from the run's last checkpoint.
    pub resume: bool,
    /// Stop after this step, as an interruption would, keeping the schedule of `optim.steps`.
    pub stop_at: Option<u64>,
    /// Hide the progress bar.
    pub quiet: bool,
    /// Record losses and the stage's images and masks to this rerun `.rrd` file (needs a build
    /// with `--features rerun`).
    pub rerun: Option<std::path::PathBuf>,
}

/// What a run did in this invocation.
#[derive(Debug, Clone)]
pub struct LoopSummary<S, V> {
    pub first: Option<S>,
    pub last: Option<S>,
    pub steps: u64,
    /// The last validation of this invocation.
    pub val: Option<V>,
}

/// Train `stage` under `run` from `rngs` (or from the run's last checkpoint with
/// `opts.resume`), writing `config` as the run's config.toml, metrics.jsonl and checkpoints.
#[allow(clippy::too_many_arguments)]
pub fn fit<S: TrainStep>(
    stage: &mut S,
    run: &RunDir,
    config: &impl Serialize,
    optim: &OptimConfig,
    run_cfg: &RunConfig,
    rngs: S::Rngs,
    opts: &LoopOptions,
    device: &candle_core::Device,
) -> Result<LoopSummary<S::Stats, S::Validation>> {
    // First, so that a build without rerun fails before anything is written.
    let rec = Recorder::to_file(opts.rerun.as_deref(), &format!("storm-{}", S::LABEL))?;
    let mut state = LoopState {
        step: 0,
        cursor: Cursor::default(),
        rngs,
    };
    if opts.resume {
        state = resume(
            run,
            &mut stage.trained(),
            |s: &LoopState<S::Rngs>| s.step,
            device,
        )?;
    }
    run.write_config(config)?;
    let mut log = MetricsLog::open(&run.metrics_path(), opts.resume.then_some(state.step))?;
    let total = optim.steps;
    let end = opts.stop_at.map_or(total, |s| s.min(total));
    let bar = crate::util::progress::bar(end.saturating_sub(state.step), S::LABEL);
    if opts.quiet {
        bar.finish_and_clear();
    }
    let checkpoint = |state: &LoopState<S::Rngs>, stage: &mut S| -> Result<()> {
        save(run, state.step, &stage.trained(), state)
    };
    let (mut first, mut last, mut val) = (None, None, None);
    // A run of no steps (`--steps 0`: the untrained module) ends at step 0: validate it there.
    if total == 0 && state.step == 0 {
        if let Some(v) = stage.validate(0, true, &rec)? {
            log.write(&S::validation_line(&v, 0, true))?;
            val = Some(v);
        }
    }
    let t0 = Instant::now();
    let start = state.step;
    while state.step < end {
        let idx = state
            .cursor
            .next_batch(stage.items(), optim.batch_size, run_cfg.seed);
        let lr = warmup_cosine(&optim.schedule, state.step, total);
        let stats = stage.step(&idx, state.step, lr, &mut state.rngs)?;
        for (term, v) in S::losses(&stats) {
            if !v.is_finite() {
                return Err(Error::Invalid(format!(
                    "{term} became {v} at step {}: lower optim.schedule.lr (the last checkpoint is untouched)",
                    state.step + 1
                )));
            }
        }
        state.step += 1;
        first.get_or_insert(stats);
        last = Some(stats);
        let mut line = stage.log_line(&stats, lr);
        line["step"] = state.step.into();
        line["lr"] = lr.into();
        line["epoch"] = state.cursor.epoch.into();
        line["it_per_s"] = ((state.step - start) as f64 / t0.elapsed().as_secs_f64()).into();
        log.write(&line)?;
        if rec.is_enabled() {
            for (name, v) in S::scalars(&stats) {
                rec.scalar(name, state.step, v)?;
            }
        }
        bar.set_message(S::message(&stats));
        bar.inc(1);
        let every = run_cfg.validate_every;
        let last_step = state.step == total;
        if (every > 0 && state.step % every == 0) || last_step {
            if let Some(v) = stage.validate(state.step, last_step, &rec)? {
                log.write(&S::validation_line(&v, state.step, last_step))?;
                val = Some(v);
            }
        }
        if state.step % run_cfg.checkpoint_every == 0 {
            checkpoint(&state, stage)?;
            stage.record(&rec, state.step)?;
        }
    }
    bar.finish_and_clear();
    if state.step % run_cfg.checkpoint_every != 0 || state.step == 0 {
        checkpoint(&state, stage)?;
    }
    stage.record(&rec, state.step)?;
    rec.flush()?;
    Ok(LoopSummary {
        first,
        last,
        steps: state.step,
        val,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::rng::Rng;

    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    struct Streams {
        noise_rng: Rng,
    }

    #[test]
    fn both_stages_earlier_state_files_resume() {
        let noise = serde_json::to_value(Rng::stream(3, "slot-noise")).unwrap();
        let want = LoopState {
            step: 7,
            cursor: Cursor { epoch: 2, pos: 16 },
            rngs: Streams {
                noise_rng: Rng::stream(3, "slot-noise"),
            },
        };
        let flat = serde_json::json!({"step": 7, "epoch": 2, "pos": 16, "noise_rng": noise});
        let nested =
            serde_json::json!({"step": 7, "cursor": {"epoch": 2, "pos": 16}, "noise_rng": noise});
        for v in [flat, nested, serde_json::to_value(&want).unwrap()] {
            let got: LoopState<Streams> = serde_json::from_value(v).unwrap();
            assert_eq!(got, want);
        }
    }
}
