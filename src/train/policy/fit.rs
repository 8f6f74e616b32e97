//! A whole stage-2 run on the shared training loop ([`crate::train::learner::fit`]): the
//! backbones and module it starts from, the models, the loop, the export.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Device;
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::trainer::record_masks;
use super::{
    err, load_demos, Demos, PolicyStepStats, PolicyTrainConfig, PolicyTrainOptions,
    PolicyValidation, Result, Trainer,
};
use crate::checkpoint::RunDir;
use crate::pipeline::{load_module, FrozenModels, ModelsConfig, ModuleInfo};
use crate::slots::StormModule;
use crate::train::learner::{fit, LoopOptions, TrainStep};
use crate::train::run::Trained;
use crate::util::rng::Rng;
use crate::viz::Recorder;

/// A stage-1 module loaded with its weights and description.
pub type LoadedModule = (StormModule, VarMap, ModuleInfo);

/// The models a run uses: the module's own when `--module` is given (a config naming other
/// backbones is refused), the config's otherwise.
pub fn resolve_models(
    cfg: &PolicyTrainConfig,
    opts: &PolicyTrainOptions,
    device: &Device,
) -> Result<(FrozenModels, ModelsConfig, Option<LoadedModule>)> {
    let vk = cfg.policy.visual;
    if let (Some(dir), true) = (&cfg.module, vk.needs_pretrained()) {
        let (m, map, info) = load_module(dir, device)?;
        let models = FrozenModels::load_for(&info, &opts.backbones, device)?;
        if let Some(c) = &cfg.models {
            // Compared by content, without loading the config's models a second time.
            let fp = |spec: &str| -> Result<String> {
                Ok(crate::backbones::Weights::resolve(spec)?.fingerprint()?)
            };
            let want = models.fingerprints()?;
            if fp(&c.dinov2)? != want.dinov2
                || fp(&c.clip)? != want.clip
                || c.image_size != info.models.image_size
            {
                return Err(err(format!(
                    "the config's [models] ({}, {}, {} px) are not the backbones the module in {} was trained on ({}, {}, {} px): remove [models] or pass a module trained on them",
                    c.dinov2, c.clip, c.image_size, dir.display(), info.models.dinov2, info.models.clip, info.models.image_size
                )));
            }
        }
        let mc = info.models.relocated(&opts.backbones);
        return Ok((models, mc, Some((m, map, info))));
    }
    if cfg.module.is_some() && !vk.needs_pretrained() {
        return Err(err(format!(
            "visual = \"{vk}\" does not use a stage-1 module: drop --module"
        )));
    }
    let c = cfg.models.clone().ok_or_else(|| {
        err(format!("visual = \"{vk}\" without --module: the config needs a [models] section naming the backbones"))
    })?;
    let c = c.relocated(&opts.backbones);
    let models = FrozenModels::load(&c, device)?;
    Ok((models, c, None))
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct PolicyRunSummary {
    pub first: Option<PolicyStepStats>,
    pub last: Option<PolicyStepStats>,
    pub steps: u64,
    /// The last validation of this invocation, when there are held-out episodes.
    pub val: Option<PolicyValidation>,
}

/// A whole stage-2 run, as `storm train-policy` does it: the backbones and module, the demos and
/// their frame caches under `cache_root`, the nouns of every instruction (`nouns_of`: spaCy in
/// the binary), the models, the training loop and the export.
#[allow(clippy::too_many_arguments)]
pub fn fit_policy(
    cfg: &PolicyTrainConfig,
    demos_dir: &Path,
    run: &RunDir,
    opts: &PolicyTrainOptions,
    cache_root: &Path,
    nouns_of: impl Fn(&str) -> Result<Vec<String>>,
    device: &Device,
) -> Result<(Trainer, PolicyRunSummary)> {
    let (models, models_cfg, module) = resolve_models(cfg, opts, device)?;
    let demos = load_demos(
        demos_dir,
        cfg,
        &models,
        &models_cfg,
        cache_root,
        device,
        opts.quiet,
    )?;
    let mut nouns = BTreeMap::new();
    for (_, instr, _) in &demos.episodes {
        if !nouns.contains_key(instr) {
            nouns.insert(instr.clone(), nouns_of(instr)?);
        }
    }
    let mut trainer = Trainer::new(cfg, &demos, &models, &models_cfg, module, &nouns, device)?;
    let summary = train(&mut trainer, &demos, &models, run, opts)?;
    Ok((trainer, summary))
}

/// Stage 2 as the shared loop runs it ([`TrainStep`]).
struct Stage2<'a> {
    trainer: &'a mut Trainer,
    demos: &'a Demos,
}

/// Stage 2's resumable streams: slot-initialisation noise (shared-Gaussian modules) and dropout
/// masks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyRngs {
    pub noise_rng: Rng,
    pub dropout_rng: Rng,
}

impl TrainStep for Stage2<'_> {
    type Rngs = PolicyRngs;
    type Stats = PolicyStepStats;
    type Validation = PolicyValidation;
    const LABEL: &'static str = "train-policy";

    fn items(&self) -> usize {
        self.trainer.split.train.len()
    }

    fn trained(&mut self) -> Vec<Trained<'_>> {
        self.trainer.trained()
    }

    fn step(
        &mut self,
        idx: &[usize],
        step: u64,
        lr: f64,
        rngs: &mut PolicyRngs,
    ) -> Result<PolicyStepStats> {
        // The cursor walks the training windows (all of them without held-out episodes, so
        // such runs draw the batches they always did).
        let idx: Vec<usize> = idx.iter().map(|&i| self.trainer.split.train[i]).collect();
        self.trainer.step(
            self.demos,
            &idx,
            step,
            lr,
            &mut rngs.noise_rng,
            &mut rngs.dropout_rng,
        )
    }

    fn losses(s: &PolicyStepStats) -> Vec<(&'static str, f64)> {
        let mut l = vec![("policy_loss", s.policy_loss)];
        for (name, v) in [
            ("refine_loss", s.refine_loss),
            ("l_rec", s.l_rec),
            ("l_sem", s.l_sem),
            ("l_pen", s.l_pen),
        ] {
            l.extend(v.map(|v| (name, v)));
        }
        l
    }

    fn log_line(&self, s: &PolicyStepStats, lr: f64) -> serde_json::Value {
        let cfg = &self.trainer.cfg;
        let mut line = serde_json::json!({"policy_loss": s.policy_loss, "grad_norm": s.grad_norm});
        if let Some(n) = s.backbone_grad_norm {
            line["backbone_grad_norm"] = n.into();
            line["backbone_lr"] = cfg.visual_lr(lr).into();
        }
        if let Some(r) = s.refine_loss {
            line["refine_loss"] = r.into();
            line["l_rec"] = s.l_rec.into();
            line["l_sem"] = s.l_sem.into();
            line["l_pen"] = s.l_pen.into();
            line["refine_grad_norm"] = s.refine_grad_norm.into();
            line["refine_lr"] = cfg.visual_lr(lr).into();
        }
        line
    }

    fn message(s: &PolicyStepStats) -> String {
        match s.refine_loss {
            Some(r) => format!("train-policy loss {:.4} refine {:.4}", s.policy_loss, r),
            None => format!("train-policy loss {:.4}", s.policy_loss),
        }
    }

    fn scalars(s: &PolicyStepStats) -> Vec<(&'static str, f64)> {
        let mut v = vec![("loss/policy", s.policy_loss)];
        v.extend(s.refine_loss.map(|r| ("loss/refine", r)));
        v
    }

    fn validate(
        &mut self,
        step: u64,
        _last: bool,
        rec: &Recorder,
    ) -> Result<Option<PolicyValidation>> {
        let v = self.trainer.validate(self.demos, step)?;
        if let (Some(v), true) = (&v, rec.is_enabled()) {
            rec.scalar("val/policy", step, v.policy_loss)?;
            rec.scalar("val/action_mse", step, v.action_mse)?;
        }
        Ok(v)
    }

    fn validation_line(v: &PolicyValidation, step: u64, _last: bool) -> serde_json::Value {
        v.json(step)
    }

    fn record(&self, rec: &Recorder, step: u64) -> Result<()> {
        record_masks(rec, self.trainer, self.demos, step)
    }
}

/// Train on `demos`, writing everything under `run`, and export the policy there.
pub fn train(
    trainer: &mut Trainer,
    demos: &Demos,
    models: &FrozenModels,
    run: &RunDir,
    opts: &PolicyTrainOptions,
) -> Result<PolicyRunSummary> {
    // Mixed precision for the steps (the frame cache was filled in f32 before); the config and
    // policy.json record the precision that actually ran.
    trainer.cfg.run.precision = crate::nn::precision::resolve_warn(trainer.cfg.run.precision);
    let _autocast = crate::nn::precision::Autocast::new(trainer.cfg.run.precision);
    let cfg = trainer.cfg.clone();
    let device = trainer.device.clone();
    let rngs = PolicyRngs {
        noise_rng: Rng::stream(cfg.run.seed, "slot-noise"),
        dropout_rng: Rng::stream(cfg.run.seed, "dropout"),
    };
    let loop_opts = LoopOptions {
        resume: opts.resume,
        stop_at: opts.stop_at,
        quiet: opts.quiet,
        rerun: opts.rerun.clone(),
    };
    let mut stage = Stage2 { trainer, demos };
    let s = fit(
        &mut stage, run, &cfg, &cfg.optim, &cfg.run, rngs, &loop_opts, &device,
    )?;
    trainer.export(&run.root, demos, models, s.steps)?;
    Ok(PolicyRunSummary {
        first: s.first,
        last: s.last,
        steps: s.steps,
        val: s.val,
    })
}
