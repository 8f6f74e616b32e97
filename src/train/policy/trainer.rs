//! The models of a stage-2 run and one update of them ([`Trainer::step`]): the policy's loss on
//! the visual model's tokens ([`crate::policy::visual_model::VisualModel::tokens`], the path the
//! exported policy acts on), the slot module's refinement, DINOv2's fine-tuning, validation.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::Serialize;

use super::demos::{demo_features, frame_instructions};
use super::{err, Demos, LoadedModule, PolicyTrainConfig, Result, Split};
use crate::backbones::dinov2::Dinov2;
use crate::checkpoint::load_varmap;
use crate::data::image::RgbImage;
use crate::data::nouns_select::select_nouns;
use crate::nn::init::trainable;
use crate::nn::transformer::Dropout;
use crate::pipeline::{FrozenModels, ModelsConfig};
use crate::policy::mask_encoding::MaskEncoder;
use crate::policy::net::{PolicyInput, PolicyNet, Widths};
use crate::policy::normalize::{Normalizer, Stats};
use crate::policy::visual::{VisualKind, STATE_TOKEN, STATE_TOKENS};
use crate::policy::visual_model::{FineTunedDinov2, FrameInputs, TextEmbeddings, VisualModel};
use crate::slots::{noun_rng, LossConfig, SlotInit, SlotsConfig, StormModule};
use crate::train::clip_grad::clip_grad_norm;
use crate::train::optim::AdamW;
use crate::train::run::{new_adamw, Trained};
use crate::util::rng::Rng;
use crate::viz::Recorder;

/// Losses and norms of one step.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct PolicyStepStats {
    pub policy_loss: f64,
    pub refine_loss: Option<f64>,
    pub l_rec: Option<f64>,
    pub l_sem: Option<f64>,
    pub l_pen: Option<f64>,
    pub grad_norm: f64,
    pub refine_grad_norm: Option<f64>,
    /// `dinov2-ft`: the gradient norm of DINOv2's variables (before clipping).
    pub backbone_grad_norm: Option<f64>,
}

/// The models of a run and everything a step needs besides the batch.
pub struct Trainer {
    pub cfg: PolicyTrainConfig,
    /// The visual model, as the exported policy will run it ([`VisualModel::tokens`]).
    pub visual: VisualModel,
    pub policy_map: VarMap,
    pub net: PolicyNet,
    /// The slot module's variables (slot kinds; empty otherwise) and, when it trains, their
    /// optimiser.
    pub module_map: VarMap,
    pub module_opt: Option<AdamW>,
    /// `dinov2-ft`: DINOv2's variables (initialised from the frozen checkpoint) and their
    /// optimiser; the model on them is `visual.finetuned`.
    pub backbone: Option<(VarMap, AdamW)>,
    pub slots_cfg: Option<SlotsConfig>,
    pub loss_cfg: LossConfig,
    pub action_norm: Normalizer,
    pub proprio_norm: Normalizer,
    /// Every instruction's and noun's CLIP-text embedding.
    pub text: TextEmbeddings,
    pub nouns: BTreeMap<String, Vec<String>>,
    /// Per-frame visual tokens computed once (frozen visual models): `(frames, V, C)`.
    pub fixed_tokens: Option<Tensor>,
    pub policy_opt: AdamW,
    pub models_cfg: ModelsConfig,
    pub device: Device,
    pub split: Split,
}

/// Losses on the held-out windows, pooled over them: the policy's loss without dropout (per
/// valid step, as in training) and the mean squared error of its predicted chunk against the
/// demonstrated one (normalised units, valid steps); for models that refine their module, its
/// loss on the held-out frames.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PolicyValidation {
    pub windows: usize,
    pub policy_loss: f64,
    pub action_mse: f64,
    pub refine_loss: Option<f64>,
    pub l_rec: Option<f64>,
}

impl PolicyValidation {
    /// Its metrics.jsonl line.
    pub fn json(&self, step: u64) -> serde_json::Value {
        let mut j = serde_json::json!({"step": step, "val_windows": self.windows,
            "val_policy_loss": self.policy_loss, "val_action_mse": self.action_mse});
        if let (Some(r), Some(l)) = (self.refine_loss, self.l_rec) {
            j["val_refine_loss"] = r.into();
            j["val_l_rec"] = l.into();
        }
        j
    }
}

/// A batch of windows.
pub struct PolicyBatch {
    pub frames: Vec<usize>,
    /// Instruction per frame (B·T).
    pub frame_instructions: Vec<String>,
    pub input_proprio: Tensor,
    pub task: Tensor,
    pub actions: Tensor,
    pub pad: Tensor,
}

impl Trainer {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        cfg: &PolicyTrainConfig,
        demos: &Demos,
        models: &FrozenModels,
        models_cfg: &ModelsConfig,
        module: Option<LoadedModule>,
        nouns: &BTreeMap<String, Vec<String>>,
        device: &Device,
    ) -> Result<Self> {
        let vk = cfg.policy.visual;
        let seed = cfg.run.seed;
        let e = models.widths().2;
        let grid = models.grid;
        // The slot module: the stage-1 one, or a fresh one for slots-scratch.
        let (module_map, module, slots_cfg, loss_cfg) = if vk.needs_pretrained() {
            let (m, map, info) = module.ok_or_else(|| {
                err(format!("visual = \"{vk}\" starts from a stage-1 module: pass --module RUN (a `storm pretrain` run folder)"))
            })?;
            let want = match vk {
                VisualKind::Dinosaur => crate::slots::ConditioningKind::SharedGaussian,
                _ => crate::slots::ConditioningKind::Nouns,
            };
            if info.slots.conditioning != want {
                let name = |c: crate::slots::ConditioningKind| {
                    serde_json::to_string(&c).unwrap_or_default()
                };
                return Err(err(format!(
                    "visual = \"{vk}\" needs a module with slots.conditioning = {}, --module has {} (a DINOSAUR module comes from `storm pretrain --config configs/pretrain-dinosaur-cpu.toml`)",
                    name(want), name(info.slots.conditioning)
                )));
            }
            (
                map,
                Some(m),
                Some(info.slots.clone()),
                info.loss.clone().unwrap_or_default(),
            )
        } else if vk == VisualKind::SlotsScratch {
            let mut s = cfg.slots.clone().ok_or_else(|| {
                err("visual = \"slots-scratch\" builds a fresh module: the config needs a [slots] section")
            })?;
            models.resolve_slots(&mut s)?;
            let map = VarMap::new();
            let m = StormModule::new(
                &s,
                trainable(&map, Rng::stream(seed, "module-init"), device),
            )?;
            (map, Some(m), Some(s), cfg.loss.clone().unwrap_or_default())
        } else {
            (VarMap::new(), None, None, LossConfig::default())
        };
        let policy_map = VarMap::new();
        let pvb = trainable(&policy_map, Rng::stream(seed, "policy-init"), device);
        let mask_encoder =
            MaskEncoder::new(cfg.policy.mask_encoding, grid, pvb.pp("mask_encoder"))?;
        let action_dim = demos.actions[0].len();
        let proprio_dim = demos.proprio[0].len();
        let (visual_tokens, visual_dim) = match vk {
            _ if vk.uses_slots() => {
                let s = slots_cfg.as_ref().expect("slot module");
                (s.num_slots, s.slot_dim + cfg.policy.mask_encoding.dim())
            }
            _ if vk.pools_patches() => (cfg.policy.dinov2_grid.pow(2), models.widths().0 + 2),
            VisualKind::State => (STATE_TOKENS, STATE_TOKEN),
            _ => (0, 0),
        };
        let widths = Widths {
            visual_tokens,
            visual_dim,
            proprio_dim,
            text_dim: e,
            action_dim,
        };
        let net = PolicyNet::new(&cfg.policy, widths, pvb.pp("net"))?;
        // Normalisers fitted on the training episodes only: held-out ones stay unseen.
        let split = Split::new(demos, cfg.val_episodes)?;
        let action_norm = Normalizer::new(
            cfg.policy.action_norm,
            Stats::of(split.train_rows(&demos.actions, &demos.index))
                .expect("episodes are not empty"),
        );
        let proprio_norm = Normalizer::new(
            cfg.policy.proprio_norm,
            Stats::of(split.train_rows(&demos.proprio, &demos.index))
                .expect("episodes are not empty"),
        );
        // Text: every instruction's embedding and every noun's.
        let mut text = TextEmbeddings::default();
        for (_, instr, _) in &demos.episodes {
            text.get(models, instr)?;
            let ns = nouns
                .get(instr)
                .ok_or_else(|| err(format!("no nouns given for instruction {instr:?}")))?;
            for n in ns {
                text.get(models, n)?;
            }
        }
        let policy_opt = new_adamw(&policy_map, &cfg.optim)?;
        let module_opt = if vk.trains_module() {
            Some(new_adamw(&module_map, &cfg.optim)?)
        } else {
            None
        };
        // dinov2-ft: the frozen checkpoint's weights copied into variables, so the policy's
        // gradient reaches them; their own AdamW at the visual model's rate (`refine.lr`).
        let (backbone, finetuned) = if vk.trains_backbone() {
            let w = &models.dinov2_weights;
            let map = VarMap::new();
            let net = Dinov2::new(
                &w.config()?,
                models_cfg.pos_interp,
                candle_nn::VarBuilder::from_varmap(&map, DType::F32, device),
            )?;
            let stored = w.tensors(device, crate::backbones::dinov2::canonical_name)?;
            load_varmap(&map, &stored, &w.display_path())?;
            let opt = new_adamw(&map, &cfg.optim)?;
            let ft = FineTunedDinov2 {
                net,
                pre: models.dinov2_pre.clone(),
            };
            (Some((map, opt)), Some(ft))
        } else {
            (None, None)
        };
        let visual = VisualModel {
            kind: vk,
            grid,
            pool_grid: cfg.policy.dinov2_grid,
            module,
            mask_encoder,
            finetuned,
            device: device.clone(),
        };
        let mut t = Self {
            cfg: cfg.clone(),
            visual,
            policy_map,
            net,
            module_map,
            module_opt,
            backbone,
            slots_cfg,
            loss_cfg,
            action_norm,
            proprio_norm,
            text,
            nouns: nouns.clone(),
            fixed_tokens: None,
            policy_opt,
            models_cfg: models_cfg.clone(),
            device: device.clone(),
            split,
        };
        t.fixed_tokens = t.precompute_tokens(demos)?;
        Ok(t)
    }

    /// Visual tokens that never change during training, computed once for every frame.
    fn precompute_tokens(&self, demos: &Demos) -> Result<Option<Tensor>> {
        let t = self.precompute_tokens_raw(demos)?;
        // index_select (the batch gather) wants contiguous storage.
        Ok(t.map(|t| t.contiguous()).transpose()?)
    }

    fn precompute_tokens_raw(&self, demos: &Demos) -> Result<Option<Tensor>> {
        let vk = self.visual.kind;
        if !matches!(
            vk,
            VisualKind::Dinov2 | VisualKind::State | VisualKind::StormFrozen
        ) {
            return Ok(None);
        }
        let n = demos.proprio.len();
        let instr = frame_instructions(demos);
        let mut noise = Rng::stream(self.cfg.run.seed, "frozen-slot-noise");
        let mut out = Vec::new();
        for start in (0..n).step_by(256) {
            let len = (n - start).min(256);
            let input = self.frame_inputs(demos, start, len)?;
            let init = match vk.uses_slots() {
                true => Some(self.slot_init(&instr[start..start + len], 0)?),
                false => None,
            };
            let v = self.visual.tokens(&input, init.as_ref(), &mut noise)?;
            out.extend(v.tokens.map(|t| t.detach()));
        }
        Ok(Some(Tensor::cat(&out, 0)?))
    }

    /// What the visual model reads of the demo frames `start..start + len` (cached features;
    /// states).
    fn frame_inputs<'d>(
        &self,
        demos: &'d Demos,
        start: usize,
        len: usize,
    ) -> Result<FrameInputs<'d>> {
        Ok(match self.visual.kind {
            VisualKind::None => FrameInputs::None,
            VisualKind::State => FrameInputs::State(
                demos.state[start..start + len]
                    .iter()
                    .map(Vec::as_slice)
                    .collect(),
            ),
            _ => FrameInputs::Features(demo_features(demos)?.narrow(0, start, len)?),
        })
    }

    /// Slot initialisation for frames of these instructions: their nouns (at most K, CTRL-O's
    /// selection) embedded with CLIP text.
    pub fn slot_init(&self, instructions: &[String], step: u64) -> Result<SlotInit> {
        let s = self
            .slots_cfg
            .as_ref()
            .ok_or_else(|| err("slot initialisation without a slot module"))?;
        let mut rng = noun_rng(self.cfg.run.seed, step);
        let chosen: Vec<Vec<String>> = instructions
            .iter()
            .map(|i| select_nouns(&self.nouns[i], s.num_slots, &mut rng).names)
            .collect();
        Ok(self
            .text
            .slot_init(&chosen, s.num_slots, s.text_dim, &self.device)?)
    }

    /// Assemble the batch of windows `idx`.
    pub fn batch(&self, demos: &Demos, idx: &[usize]) -> Result<PolicyBatch> {
        let (h, c) = (self.cfg.policy.history, self.cfg.policy.chunk);
        let instr_of = |ep: usize| demos.episodes[ep].1.clone();
        let (mut frames, mut frame_instructions) = (Vec::new(), Vec::new());
        let (mut prop, mut acts, mut pad, mut task) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &i in idx {
            let w = demos.index.get(i);
            let start = demos.index.start(w.episode);
            for &f in &w.frames {
                frames.push(start + f);
                frame_instructions.push(instr_of(w.episode));
                prop.extend(self.proprio_norm.normalize(&demos.proprio[start + f]));
            }
            for (&a, &p) in w.actions.iter().zip(&w.action_is_pad) {
                acts.extend(self.action_norm.normalize(&demos.actions[start + a]));
                pad.push(p as u8 as f32);
            }
            task.push(self.text.known(&instr_of(w.episode))?.clone());
        }
        let b = idx.len();
        let p = demos.proprio[0].len();
        let a = demos.actions[0].len();
        Ok(PolicyBatch {
            frames,
            frame_instructions,
            input_proprio: Tensor::from_vec(prop, (b, h, p), &self.device)?,
            task: Tensor::stack(&task, 0)?,
            actions: Tensor::from_vec(acts, (b, c, a), &self.device)?,
            pad: Tensor::from_vec(pad, (b, c), &self.device)?,
        })
    }

    /// The losses of one batch and their gradients, before any update: the policy's (whose
    /// graph stops at the slots for detached models) and the refinement's.
    pub fn losses(
        &self,
        demos: &Demos,
        batch: &PolicyBatch,
        step: u64,
        noise: &mut Rng,
        dropout_rng: &mut Rng,
    ) -> Result<(Tensor, Option<crate::slots::StormLosses>)> {
        let (input, refine) = self.inputs(demos, batch, step, noise)?;
        let mut dropout = Dropout {
            p: self.cfg.policy.dropout,
            rng: dropout_rng,
        };
        let loss = self
            .net
            .loss(&input, &batch.actions, &batch.pad, Some(&mut dropout))?;
        Ok((loss, refine))
    }

    /// The policy's inputs for a batch (the visual tokens computed as the visual model does)
    /// and, for models that refine their module, the refinement loss.
    pub fn inputs(
        &self,
        demos: &Demos,
        batch: &PolicyBatch,
        step: u64,
        noise: &mut Rng,
    ) -> Result<(PolicyInput, Option<crate::slots::StormLosses>)> {
        let b = batch.task.dim(0)?;
        let t = self.cfg.policy.history;
        let ids = Tensor::from_vec(
            batch.frames.iter().map(|&f| f as u32).collect::<Vec<_>>(),
            batch.frames.len(),
            &self.device,
        )?;
        let mut refine = None;
        let vk = self.visual.kind;
        let visual = if let Some(fixed) = &self.fixed_tokens {
            let v = fixed.index_select(&ids, 0)?;
            let (_, vt, vc) = v.dims3()?;
            Some(v.reshape((b, t, vt, vc))?)
        } else if vk == VisualKind::None {
            None
        } else {
            let feats = match &self.visual.finetuned {
                // dinov2-ft: this step's DINOv2 on the batch's frames.
                Some(ft) => {
                    let images: Vec<&RgbImage> =
                        batch.frames.iter().map(|&f| &demos.frames[f]).collect();
                    ft.features(&images, &self.device)?
                }
                None => demo_features(demos)?.index_select(&ids, 0)?,
            };
            let init = match vk.uses_slots() {
                true => Some(self.slot_init(&batch.frame_instructions, step)?),
                false => None,
            };
            let input = FrameInputs::Features(feats);
            let out = self.visual.tokens(&input, init.as_ref(), noise)?;
            if let (FrameInputs::Features(feats), Some(slots), Some(init)) =
                (&input, &out.slots, &init)
            {
                refine = self.refinement(demos, batch, step, noise, feats, slots, init, &ids)?;
            }
            let v = out
                .tokens
                .ok_or_else(|| err("a visual model without tokens"))?;
            let (_, k, c) = v.dims3()?;
            Some(v.reshape((b, t, k, c))?)
        };
        let input = PolicyInput {
            visual,
            proprio: batch.input_proprio.clone(),
            task: batch.task.clone(),
        };
        Ok((input, refine))
    }

    /// The refinement's loss, for models whose module trains: a detached model's on each
    /// window's current frame, `slots-scratch`'s on the very slots the policy reads (`slots`:
    /// slots and slot-attention masks of every frame of the batch, before the detachment).
    #[allow(clippy::too_many_arguments)]
    fn refinement(
        &self,
        demos: &Demos,
        batch: &PolicyBatch,
        step: u64,
        noise: &mut Rng,
        feats: &Tensor,
        slots: &(Tensor, Tensor),
        init: &SlotInit,
        ids: &Tensor,
    ) -> Result<Option<crate::slots::StormLosses>> {
        let vk = self.visual.kind;
        let Some(module) = self.visual.module.as_ref().filter(|_| vk.trains_module()) else {
            return Ok(None);
        };
        let dense_clip = demos.dense_clip.as_ref().ok_or_else(|| {
            err("a slot model's refinement needs the frames' dense CLIP features")
        })?;
        let (b, t) = (batch.task.dim(0)?, self.cfg.policy.history);
        if vk.detached() {
            // Refinement on each window's current frame: the history frames are the same
            // robot frames one to three steps earlier, and a separate forward of B frames
            // costs less than back-propagating through all B·T (a backward is ~2 forwards).
            let cur: Vec<u32> = (0..b).map(|i| batch.frames[i * t + t - 1] as u32).collect();
            let cur = Tensor::from_vec(cur, b, &self.device)?;
            let f = demo_features(demos)?.index_select(&cur, 0)?;
            let clip = dense_clip.index_select(&cur, 0)?;
            let instr: Vec<String> = (0..b)
                .map(|i| batch.frame_instructions[i * t + t - 1].clone())
                .collect();
            let init = self.slot_init(&instr, step)?;
            let o = module.forward(&f, &init, noise)?;
            return Ok(Some(module.losses(&o, &f, &clip, &init, &self.loss_cfg)?));
        }
        // slots-scratch: the policy's gradient reaches the module through every frame, and so
        // does its own loss; the decoder runs on the same slots the policy reads.
        let clip = dense_clip.index_select(ids, 0)?;
        let (slots_all, masks_all) = slots;
        let (reconstruction, decoder_masks) = module.decode(slots_all)?;
        let out = crate::slots::SlotOutput {
            slots: slots_all.clone(),
            attn_masks: masks_all.clone(),
            decoder_masks,
            reconstruction,
        };
        Ok(Some(module.losses(
            &out,
            feats,
            &clip,
            init,
            &self.loss_cfg,
        )?))
    }

    /// Gradients of the policy loss and of the refinement loss, kept apart (for detached
    /// models); for `slots-scratch` one store of their sum.
    pub fn gradients(
        &self,
        loss: &Tensor,
        refine: Option<&crate::slots::StormLosses>,
    ) -> Result<(GradStore, Option<GradStore>)> {
        if self.visual.kind.detached() {
            let g = loss.backward()?;
            let r = refine.map(|r| r.total.backward()).transpose()?;
            Ok((g, r))
        } else {
            let total = match refine {
                Some(r) => (loss + &r.total)?,
                None => loss.clone(),
            };
            Ok((total.backward()?, None))
        }
    }

    /// One update of both models at the policy's learning rate `lr` (the schedule's, from the
    /// loop); the visual model's follows it ([`PolicyTrainConfig::visual_lr`]).
    pub fn step(
        &mut self,
        demos: &Demos,
        idx: &[usize],
        step: u64,
        lr: f64,
        state_noise: &mut Rng,
        dropout_rng: &mut Rng,
    ) -> Result<PolicyStepStats> {
        let batch = self.batch(demos, idx)?;
        let (loss, refine) = self.losses(demos, &batch, step, state_noise, dropout_rng)?;
        let (mut g, r) = self.gradients(&loss, refine.as_ref())?;
        let clip = self.cfg.optim.clip_grad;
        let grad_norm = clip_grad_norm(&mut g, self.policy_opt.vars(), clip)?;
        let mut stats = PolicyStepStats {
            policy_loss: scalar(&loss)?,
            grad_norm,
            ..Default::default()
        };
        if let Some(l) = &refine {
            stats.refine_loss = Some(scalar(&l.total)?);
            stats.l_rec = Some(scalar(&l.l_rec)?);
            stats.l_sem = Some(scalar(&l.l_sem)?);
            stats.l_pen = Some(scalar(&l.l_pen)?);
        }
        match (&mut self.module_opt, r) {
            // Detached: the module learns from its own loss only, at the refinement rate.
            (Some(mopt), Some(mut rg)) => {
                let rlr = self.cfg.visual_lr(lr);
                stats.refine_grad_norm = Some(clip_grad_norm(&mut rg, mopt.vars(), clip)?);
                mopt.apply(&rg, rlr)?;
            }
            // slots-scratch: one store; the module trains at the policy's rate.
            (Some(mopt), None) => {
                stats.refine_grad_norm = Some(clip_grad_norm(&mut g, mopt.vars(), clip)?);
                mopt.apply(&g, lr)?;
            }
            _ => {}
        }
        // dinov2-ft: DINOv2 learns from the policy's gradient, clipped on its own, at the
        // visual model's rate.
        if let Some((_, opt)) = &mut self.backbone {
            stats.backbone_grad_norm = Some(clip_grad_norm(&mut g, opt.vars(), clip)?);
            opt.apply(&g, self.cfg.visual_lr(lr))?;
        }
        self.policy_opt.apply(&g, lr)?;
        Ok(stats)
    }

    /// Losses on the held-out windows ([`Split::val`]) at `step`, or `None` without any. The
    /// slot noise comes from a stream of its own, so a validation is a function of the weights
    /// and the step alone (a resumed run validates as the uninterrupted one).
    pub fn validate(&self, demos: &Demos, step: u64) -> Result<Option<PolicyValidation>> {
        if self.split.val.is_empty() {
            return Ok(None);
        }
        let mut noise = Rng::stream(self.cfg.run.seed, "validation-noise");
        let (mut loss_sum, mut se_sum, mut steps, mut values) = (0.0, 0.0, 0.0, 0.0);
        let (mut refine_sum, mut rec_sum, mut refined) = (0.0, 0.0, false);
        for idx in self.split.val.chunks(self.cfg.optim.batch_size) {
            let batch = self.batch(demos, idx)?;
            let (input, refine) = self.inputs(demos, &batch, step, &mut noise)?;
            let (loss, pred) = self.net.evaluate(&input, &batch.actions, &batch.pad)?;
            let valid = (1.0 - &batch.pad)?;
            let n = scalar(&valid.sum_all()?)?;
            let a = batch.actions.dim(2)? as f64;
            let se = (pred.to_dtype(DType::F32)? - &batch.actions)?
                .sqr()?
                .sum(2)?;
            se_sum += scalar(&(se * &valid)?.sum_all()?)?;
            loss_sum += scalar(&loss)? * n;
            steps += n;
            values += n * a;
            if let Some(r) = refine {
                // The refinement's loss is a mean over its batch's frames: weight by them.
                let b = idx.len() as f64;
                refine_sum += scalar(&r.total)? * b;
                rec_sum += scalar(&r.l_rec)? * b;
                refined = true;
            }
        }
        let w = self.split.val.len();
        Ok(Some(PolicyValidation {
            windows: w,
            policy_loss: loss_sum / steps.max(1.0),
            action_mse: se_sum / values.max(1.0),
            refine_loss: refined.then(|| refine_sum / w as f64),
            l_rec: refined.then(|| rec_sum / w as f64),
        }))
    }

    /// The trained models with their optimisers, as checkpoints name them: the policy, and the
    /// module when it trains.
    pub fn trained(&mut self) -> Vec<Trained<'_>> {
        let mut list = vec![Trained {
            name: "policy",
            map: &self.policy_map,
            opt: &mut self.policy_opt,
        }];
        if let Some(mo) = self.module_opt.as_mut() {
            list.push(Trained {
                name: "module",
                map: &self.module_map,
                opt: mo,
            });
        }
        if let Some((map, opt)) = self.backbone.as_mut() {
            list.push(Trained {
                name: "backbone",
                map,
                opt,
            });
        }
        list
    }
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// At a checkpoint, to the recording (a no-op when disabled): the predicted and the
/// demonstrated chunk of a fixed window (per action dimension, demo units), and the first
/// episode's first frame with its slot masks.
pub(super) fn record_masks(rec: &Recorder, t: &Trainer, demos: &Demos, step: u64) -> Result<()> {
    if !rec.is_enabled() {
        return Ok(());
    }
    let window = demos.index.len() / 2;
    let batch = t.batch(demos, &[window])?;
    let (input, _) = t.inputs(demos, &batch, step, &mut Rng::stream(0, "record"))?;
    let pred: Vec<Vec<f32>> = t.net.predict(&input)?.squeeze(0)?.to_vec2()?;
    let demo: Vec<Vec<f32>> = batch.actions.squeeze(0)?.to_vec2()?;
    for (h, (p, d)) in pred.iter().zip(&demo).enumerate() {
        let (p, d) = (t.action_norm.unnormalize(p), t.action_norm.unnormalize(d));
        for (j, (a, b)) in p.iter().zip(&d).enumerate() {
            rec.scalar(
                &format!("actions/step-{step}/predicted/{j}"),
                h as u64,
                *a as f64,
            )?;
            rec.scalar(
                &format!("actions/step-{step}/demonstrated/{j}"),
                h as u64,
                *b as f64,
            )?;
        }
    }
    let (Some(module), Some(feats), Some(img)) = (
        &t.visual.module,
        &demos.features,
        demos.first_images.first(),
    ) else {
        return Ok(());
    };
    let init = t.slot_init(&[demos.episodes[0].1.clone()], 0)?;
    let out = module.forward(
        &feats.narrow(0, 0, 1)?,
        &init,
        &mut Rng::stream(0, "record"),
    )?;
    let (gh, gw) = t.visual.grid;
    let k = out.attn_masks.dim(1)?;
    let m: Vec<f32> = out.attn_masks.flatten_all()?.to_vec1()?;
    rec.image("frame/image", step, &img.data, img.height, img.width)?;
    rec.masks("frame/slot_masks", step, &m, k, gh, gw)?;
    Ok(())
}
