//! Stage 2 (paper §III-C, §IV-B): joint slot–policy training. The policy learns by imitation
//! on slots the module produces from frozen DINOv2 features of the demonstration frames; the
//! imitation loss is stopped at the slots, and the module is refined in parallel by its own
//! stage-1 loss on the robot frames at a small learning rate (1e-5), with its own optimiser.
//! DINOv2 stays frozen, so its features (and dense CLIP's, for `l_sem`) are computed once into
//! the feature cache and reused across epochs and runs.
//!
//! [`prepare`] reads and checks the demonstrations, fills the cache and fits the normalisers;
//! [`Trainer::new`] builds the models (from a stage-1 run for `storm`, `storm-frozen` and
//! `dinosaur`); [`Trainer::step`] is one update of both; [`train`] loops, logs, checkpoints
//! (both models, both optimisers, data cursor, RNGs) and exports the policy folder.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::backbones::dinov2::Dinov2;
use crate::backbones::preprocess::Preprocess;
use crate::backbones::{Backbone, Weights};
use crate::checkpoint::{load_varmap, varmap_tensors, RunDir};
use crate::data::episodes::EpisodeStore;
use crate::data::feature_cache::FeatureCache;
use crate::data::image::RgbImage;
use crate::data::nouns_select::select_nouns;
use crate::data::windows::{WindowIndex, WindowSpec};
use crate::nn::init::trainable;
use crate::nn::transformer::Dropout;
use crate::pipeline::{
    export_module, load_module, BackboneOverrides, FrozenModels, ModelsConfig, ModuleInfo,
};
use crate::policy::export::{PolicyInfo, POLICY_FORMAT};
use crate::policy::mask_encoding::MaskEncoder;
use crate::policy::net::{PolicyConfig, PolicyInput, PolicyNet, Widths};
use crate::policy::normalize::{Normalizer, Stats};
use crate::policy::visual::{pooled_patches, state_tokens, VisualKind, STATE_TOKEN, STATE_TOKENS};
use crate::slots::{noun_rng, LossConfig, SlotInit, SlotsConfig, StormModule};
use crate::train::clip_grad::clip_grad_norm;
use crate::train::optim::AdamW;
use crate::train::run::{new_adamw, resume, save, Cursor, OptimConfig, RunConfig, Trained};
use crate::train::schedule::warmup_cosine;
use crate::util::log::MetricsLog;
use crate::util::rng::Rng;
use crate::viz::Recorder;

pub use crate::pipeline::{Error, Result};

fn err(msg: impl Into<String>) -> Error {
    Error::Invalid(msg.into())
}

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

/// The demonstrations in memory: per frame proprio, privileged state, frozen features; per step
/// actions; all episodes laid end to end.
pub struct Demos {
    pub root: PathBuf,
    pub env: String,
    pub camera: String,
    pub cameras: Vec<String>,
    pub frame_hw: (usize, usize),
    pub index: WindowIndex,
    /// Per episode: task, instruction, seed.
    pub episodes: Vec<(String, String, u64)>,
    /// `(frames, P)` raw.
    pub proprio: Vec<Vec<f32>>,
    pub actions: Vec<Vec<f32>>,
    pub state: Vec<Vec<f64>>,
    /// `(frames, N, F)` DINOv2 and `(frames, N, E)` dense CLIP, when the visual model needs them.
    pub features: Option<Tensor>,
    pub dense_clip: Option<Tensor>,
    /// One frame's image per episode (the first), for recordings.
    pub first_images: Vec<RgbImage>,
    /// Every frame's image, in frame order, for a visual model that trains DINOv2 (its
    /// features change at every step, so they are computed from the frames); else empty.
    pub frames: Vec<RgbImage>,
}

fn tensor_rows<T: candle_core::WithDType>(
    t: &Tensor,
    path: &Path,
    name: &str,
) -> Result<Vec<Vec<T>>> {
    t.to_dtype(T::DTYPE)
        .and_then(|t| t.to_vec2::<T>())
        .map_err(|e| Error::File {
            path: path.to_path_buf(),
            message: format!("`{name}`: {e}"),
        })
}

/// The demo frames of one [`load_demos`] call and where their per-frame features are cached.
struct FrameCache<'a> {
    cache_root: &'a Path,
    frame_ids: &'a [String],
    images: &'a HashMap<String, RgbImage>,
    batch: usize,
    quiet: bool,
    device: &'a Device,
}

impl FrameCache<'_> {
    /// Every frame's `field` (computed batch by batch for frames the cache under `key` lacks),
    /// stacked in `frame_ids` order.
    fn field(
        &self,
        key: &serde_json::Value,
        field: &str,
        label: &'static str,
        compute: impl Fn(&[&RgbImage]) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut cache = FeatureCache::open(self.cache_root, key)?;
        let bar = crate::util::progress::bar(cache.missing(self.frame_ids).len() as u64, label);
        if self.quiet {
            bar.finish_and_clear();
        }
        cache.fill(
            self.frame_ids,
            self.batch,
            |chunk| -> Result<Vec<HashMap<String, Tensor>>> {
                let imgs: Vec<&RgbImage> = chunk.iter().map(|id| &self.images[id]).collect();
                let out = compute(&imgs)?;
                (0..chunk.len())
                    .map(|i| Ok(HashMap::from([(field.to_string(), out.get(i)?)])))
                    .collect()
            },
            |n| bar.inc(n as u64),
        )?;
        bar.finish_and_clear();
        let rows = self
            .frame_ids
            .iter()
            .map(|id| cache.get(id, field, self.device))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Tensor::stack(&rows, 0)?.to_dtype(DType::F32)?)
    }
}

/// Read every episode of `root`, check they agree with each other and with the policy, and fill
/// the frame feature cache for the visual model.
pub fn load_demos(
    root: &Path,
    cfg: &PolicyTrainConfig,
    models: &FrozenModels,
    models_cfg: &ModelsConfig,
    cache_root: &Path,
    device: &Device,
    quiet: bool,
) -> Result<Demos> {
    // The frame cache is always f32 (its key names no precision), as stage 1's is.
    let _f32 = crate::nn::precision::Autocast::new(crate::nn::Precision::F32);
    let store = EpisodeStore::open(root)?;
    if store.is_empty() {
        return Err(err(format!(
            "{}: no episodes (collect some with `storm collect`)",
            root.display()
        )));
    }
    let cameras = store.info.cameras.clone();
    let camera = match &cfg.policy.camera {
        Some(c) => c.clone(),
        None => cameras
            .first()
            .cloned()
            .ok_or_else(|| err(format!("{}: the dataset records no camera", root.display())))?,
    };
    let vk = cfg.policy.visual;
    let h = cfg.policy.history;
    let mut lengths = Vec::new();
    let mut episodes = Vec::new();
    let (mut proprio, mut actions, mut state) = (Vec::new(), Vec::new(), Vec::new());
    let mut first_images = Vec::new();
    let mut frame_ids = Vec::new();
    let mut images_by_id: HashMap<String, RgbImage> = HashMap::new();
    let mut frame_hw = None;
    // Frozen DINOv2 features are cached; a fine-tuned DINOv2 needs the frames themselves.
    let needs_images = vk.needs_features() && !vk.trains_backbone();
    let keep_frames = vk.trains_backbone();
    let mut frames = Vec::new();
    let mut action_dim = None;
    for (i, entry) in store.entries.iter().enumerate() {
        let path = root.join(&entry.file);
        let ep = store.load(i)?;
        let acts: Vec<Vec<f32>> = tensor_rows(ep.actions()?, &path, "action")?;
        let props: Vec<Vec<f32>> = tensor_rows(ep.proprio()?, &path, "observation.state")?;
        let len = acts.len();
        if len < h {
            return Err(Error::File {
                path,
                message: format!("episode of {len} steps is shorter than policy.history = {h}"),
            });
        }
        let a = acts[0].len();
        match action_dim {
            None => action_dim = Some(a),
            Some(d) if d != a => {
                return Err(Error::File {
                    path,
                    message: format!("field `action` has {a} values per step, earlier episodes have {d}: one dataset, one action size"),
                })
            }
            _ => {}
        }
        if props.len() != len {
            return Err(Error::File {
                path,
                message: format!(
                    "`observation.state` has {} steps, `action` {len}",
                    props.len()
                ),
            });
        }
        let st: Vec<Vec<f64>> = tensor_rows(
            ep.tensor("observation.environment_state")?,
            &path,
            "observation.environment_state",
        )?;
        if vk == VisualKind::State {
            if let Some(s) = st.first() {
                state_tokens(s).map_err(|m| Error::File {
                    path: path.clone(),
                    message: m,
                })?;
            }
        }
        let imgs = ep.images(&camera).map_err(|_| Error::File {
            path: path.clone(),
            message: format!(
                "no camera `{camera}` (field `observation.images.{camera}`); this dataset has {}",
                cameras.join(", ")
            ),
        })?;
        let (t, ih, iw, _) = imgs.dims4()?;
        frame_hw.get_or_insert((ih, iw));
        let data: Vec<u8> = imgs.flatten_all()?.to_vec1()?;
        let per = ih * iw * 3;
        for k in 0..t.min(len) {
            let id = format!("{}/{}/{}/{k}", ep.meta.task, ep.meta.slot, ep.meta.seed);
            if needs_images || keep_frames || k == 0 {
                let img = RgbImage {
                    width: iw,
                    height: ih,
                    data: data[k * per..(k + 1) * per].to_vec(),
                };
                if k == 0 {
                    first_images.push(img.clone());
                }
                if keep_frames {
                    frames.push(img.clone());
                }
                if needs_images {
                    images_by_id.insert(id.clone(), img);
                }
            }
            frame_ids.push(id);
        }
        lengths.push(len);
        episodes.push((
            ep.meta.task.clone(),
            ep.meta.instruction.clone(),
            ep.meta.seed,
        ));
        proprio.extend(props);
        actions.extend(acts);
        state.extend(st);
    }
    let (features, dense_clip) = if needs_images {
        let demos_dir = root
            .canonicalize()
            .unwrap_or_else(|_| root.to_path_buf())
            .display()
            .to_string();
        // One cache per backbone output, each keyed by what changes that output only, so that
        // a model that needs only DINOv2 (`dinov2`) and one that also needs dense CLIP (the slot
        // models' refinement) share the DINOv2 entries and neither finds the other's entries
        // lacking a field.
        let dino_key = serde_json::json!({
            "kind": "stage2-dinov2", "camera": camera,
            "dinov2": models.dinov2_weights.fingerprint()?, "image_size": models.grid,
            "pos_interp": models_cfg.pos_interp, "demos": demos_dir,
        });
        let ctx = FrameCache {
            cache_root,
            frame_ids: &frame_ids,
            images: &images_by_id,
            batch: models_cfg.feature_batch,
            quiet,
            device,
        };
        let features = ctx.field(&dino_key, "dinov2", "caching frame features", |imgs| {
            models.dinov2_features(imgs, device)
        })?;
        let dense_clip = if vk.uses_slots() {
            let clip_key = serde_json::json!({
                "kind": "stage2-dense-clip", "camera": camera,
                "clip": models.clip_weights.fingerprint()?, "clip_size": models.clip_size,
                "dense": models_cfg.dense, "demos": demos_dir,
            });
            Some(
                ctx.field(&clip_key, "clip", "caching dense CLIP features", |imgs| {
                    models.clip_features(imgs, device)
                })?,
            )
        } else {
            None
        };
        (Some(features), dense_clip)
    } else {
        (None, None)
    };
    Ok(Demos {
        root: root.to_path_buf(),
        env: store.info.env.clone(),
        camera,
        cameras,
        frame_hw: frame_hw.unwrap_or((0, 0)),
        index: WindowIndex::new(
            &lengths,
            WindowSpec {
                history: h,
                chunk: cfg.policy.chunk,
            },
        ),
        episodes,
        proprio,
        actions,
        state,
        features,
        dense_clip,
        first_images,
        frames,
    })
}

/// Resumable position of a stage-2 run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyTrainState {
    pub step: u64,
    pub cursor: Cursor,
    /// Slot-initialisation noise (shared-Gaussian modules) and dropout masks.
    pub noise_rng: Rng,
    pub dropout_rng: Rng,
}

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

/// `dinov2-ft`'s DINOv2: its variables (initialised from the frozen checkpoint), the model on
/// them, its optimiser and its preprocessing.
pub struct FineTunedDinov2 {
    pub map: VarMap,
    pub net: Dinov2,
    pub opt: AdamW,
    pub pre: Preprocess,
}

/// The models of a run and everything a step needs besides the batch.
pub struct Trainer {
    pub cfg: PolicyTrainConfig,
    pub vk: VisualKind,
    pub policy_map: VarMap,
    pub net: PolicyNet,
    pub mask_encoder: MaskEncoder,
    pub module_map: VarMap,
    pub module: Option<StormModule>,
    pub slots_cfg: Option<SlotsConfig>,
    pub loss_cfg: LossConfig,
    pub grid: (usize, usize),
    pub action_norm: Normalizer,
    pub proprio_norm: Normalizer,
    /// Instruction → its task embedding `(E)` and its noun embeddings.
    pub task_emb: HashMap<String, Tensor>,
    pub noun_emb: HashMap<String, Tensor>,
    pub nouns: BTreeMap<String, Vec<String>>,
    /// Per-frame visual tokens computed once (frozen visual models): `(frames, V, C)`.
    pub fixed_tokens: Option<Tensor>,
    pub policy_opt: AdamW,
    pub module_opt: Option<AdamW>,
    pub backbone: Option<FineTunedDinov2>,
    pub models_cfg: ModelsConfig,
    pub device: Device,
    pub split: Split,
}

/// The windows a run trains on and the ones it holds out
/// ([`PolicyTrainConfig::val_episodes`]), as flat indices into the demos' [`WindowIndex`].
#[derive(Debug, Clone)]
pub struct Split {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    /// Per episode: held out.
    pub held_out: Vec<bool>,
}

impl Split {
    pub fn new(demos: &Demos, per_task: usize) -> Result<Self> {
        let tasks: Vec<&str> = demos.episodes.iter().map(|e| e.0.as_str()).collect();
        let held_out =
            crate::data::windows::held_out_episodes(&tasks, per_task).map_err(|m| Error::File {
                path: demos.root.clone(),
                message: format!("val_episodes = {per_task}: {m}"),
            })?;
        let (mut train, mut val) = (Vec::new(), Vec::new());
        for (e, &h) in held_out.iter().enumerate() {
            let w = demos.index.episode_windows(e);
            if h {
                val.extend(w)
            } else {
                train.extend(w)
            }
        }
        Ok(Self {
            train,
            val,
            held_out,
        })
    }

    /// Episodes trained on.
    pub fn train_episodes(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.held_out.len()).filter(|&e| !self.held_out[e])
    }

    /// The per-step rows (actions, proprioception) of the episodes trained on.
    pub fn train_rows<'r>(
        &'r self,
        rows: &'r [Vec<f32>],
        index: &'r WindowIndex,
    ) -> impl Iterator<Item = &'r [f32]> + 'r {
        self.train_episodes()
            .flat_map(move |e| rows[index.episode_windows(e)].iter().map(Vec::as_slice))
    }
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
        let mut task_emb = HashMap::new();
        let mut noun_emb = HashMap::new();
        for (_, instr, _) in &demos.episodes {
            if !task_emb.contains_key(instr) {
                task_emb.insert(instr.clone(), models.text_embeddings(&[instr])?.get(0)?);
            }
            let ns = nouns
                .get(instr)
                .ok_or_else(|| err(format!("no nouns given for instruction {instr:?}")))?;
            for n in ns {
                if !noun_emb.contains_key(n) {
                    noun_emb.insert(n.clone(), models.text_embeddings(&[n])?.get(0)?);
                }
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
        let backbone = if vk.trains_backbone() {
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
            Some(FineTunedDinov2 {
                map,
                net,
                opt,
                pre: models.dinov2_pre.clone(),
            })
        } else {
            None
        };
        let mut t = Self {
            cfg: cfg.clone(),
            vk,
            policy_map,
            net,
            mask_encoder,
            module_map,
            module,
            slots_cfg,
            loss_cfg,
            grid,
            action_norm,
            proprio_norm,
            task_emb,
            noun_emb,
            nouns: nouns.clone(),
            fixed_tokens: None,
            policy_opt,
            module_opt,
            backbone,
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
        Ok(match self.vk {
            VisualKind::Dinov2 => Some(pooled_patches(
                demos.features.as_ref().expect("features"),
                self.grid,
                self.cfg.policy.dinov2_grid,
            )?),
            VisualKind::State => {
                let rows: Vec<f32> = demos
                    .state
                    .iter()
                    .map(|s| state_tokens(s).map_err(err))
                    .collect::<Result<Vec<_>>>()?
                    .concat();
                Some(Tensor::from_vec(
                    rows,
                    (demos.state.len(), STATE_TOKENS, STATE_TOKEN),
                    &self.device,
                )?)
            }
            VisualKind::StormFrozen => {
                let feats = demos.features.as_ref().expect("features");
                let n = feats.dim(0)?;
                let instr = frame_instructions(demos);
                let mut out = Vec::new();
                let mut noise = Rng::stream(self.cfg.run.seed, "frozen-slot-noise");
                for start in (0..n).step_by(256) {
                    let len = (n - start).min(256);
                    let ids: Vec<usize> = (start..start + len).collect();
                    let init = self.slot_init(
                        &ids.iter().map(|&i| instr[i].clone()).collect::<Vec<_>>(),
                        0,
                    )?;
                    let (sl, ma) = self.module.as_ref().expect("module").encode(
                        &feats.narrow(0, start, len)?,
                        &init,
                        &mut noise,
                    )?;
                    out.push(self.slot_tokens(&sl.detach(), &ma.detach())?.detach());
                }
                Some(Tensor::cat(&out, 0)?)
            }
            _ => None,
        })
    }

    /// Slot initialisation for frames of these instructions: their nouns (at most K, CTRL-O's
    /// selection) embedded with CLIP text.
    pub fn slot_init(&self, instructions: &[String], step: u64) -> Result<SlotInit> {
        let k = self.slots_cfg.as_ref().expect("slot module").num_slots;
        let mut rng = noun_rng(self.cfg.run.seed, step);
        let chosen: Vec<Vec<String>> = instructions
            .iter()
            .map(|i| select_nouns(&self.nouns[i], k, &mut rng).names)
            .collect();
        let e = self.slots_cfg.as_ref().expect("slot module").text_dim;
        Ok(SlotInit::from_nouns(
            &chosen,
            k,
            e,
            |names| {
                let rows: Vec<Tensor> = names.iter().map(|n| self.noun_emb[*n].clone()).collect();
                Tensor::stack(&rows, 0)
            },
            &self.device,
        )?)
    }

    /// Slots ⊕ their mask codes, `(n, K, D + c)`.
    pub fn slot_tokens(&self, slots: &Tensor, masks: &Tensor) -> Result<Tensor> {
        let code = self.mask_encoder.forward(masks)?;
        Ok(Tensor::cat(
            &[slots.clone(), code.to_dtype(slots.dtype())?],
            2,
        )?)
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
            task.push(self.task_emb[&instr_of(w.episode)].clone());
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
        let visual = if let Some(fixed) = &self.fixed_tokens {
            let v = fixed.index_select(&ids, 0)?;
            let (_, vt, vc) = v.dims3()?;
            Some(v.reshape((b, t, vt, vc))?)
        } else if let Some(ft) = &self.backbone {
            // dinov2-ft: this step's DINOv2 on the batch's frames, pooled as `dinov2` pools.
            let views: Vec<(&[u8], usize, usize)> = batch
                .frames
                .iter()
                .map(|&f| {
                    let im = &demos.frames[f];
                    (im.data.as_slice(), im.height, im.width)
                })
                .collect();
            let pixels = ft.pre.apply_batch(&views, &self.device)?;
            let feats = ft.net.patch_features(&pixels)?;
            let v = pooled_patches(&feats, self.grid, self.cfg.policy.dinov2_grid)?;
            let (_, vt, vc) = v.dims3()?;
            Some(v.reshape((b, t, vt, vc))?)
        } else if let Some(module) = &self.module {
            let feats = demos
                .features
                .as_ref()
                .expect("features")
                .index_select(&ids, 0)?;
            let init = self.slot_init(&batch.frame_instructions, step)?;
            let (slots_all, masks_all) = module.encode(&feats, &init, noise)?;
            if self.vk.trains_module() && self.vk.detached() {
                // Refinement on each window's current frame: the history frames are the same
                // robot frames one to three steps earlier, and a separate forward of B frames
                // costs less than back-propagating through all B·T (a backward is ~2 forwards).
                let cur: Vec<u32> = (0..b).map(|i| batch.frames[i * t + t - 1] as u32).collect();
                let cur = Tensor::from_vec(cur, b, &self.device)?;
                let f = demos
                    .features
                    .as_ref()
                    .expect("features")
                    .index_select(&cur, 0)?;
                let clip = demos
                    .dense_clip
                    .as_ref()
                    .expect("dense clip")
                    .index_select(&cur, 0)?;
                let instr: Vec<String> = (0..b)
                    .map(|i| batch.frame_instructions[i * t + t - 1].clone())
                    .collect();
                let init = self.slot_init(&instr, step)?;
                let o = module.forward(&f, &init, noise)?;
                refine = Some(module.losses(&o, &f, &clip, &init, &self.loss_cfg)?);
            } else if self.vk.trains_module() {
                // slots-scratch: the policy's gradient reaches the module through every frame,
                // and so does its own loss.
                let clip = demos
                    .dense_clip
                    .as_ref()
                    .expect("dense clip")
                    .index_select(&ids, 0)?;
                // The decoder on the same slots the policy reads, so both losses share them.
                let (reconstruction, decoder_masks) = module.decode(&slots_all)?;
                let out = crate::slots::SlotOutput {
                    slots: slots_all.clone(),
                    attn_masks: masks_all.clone(),
                    decoder_masks,
                    reconstruction,
                };
                refine = Some(module.losses(&out, &feats, &clip, &init, &self.loss_cfg)?);
            }
            let (slots, masks) = if self.vk.detached() {
                (slots_all.detach(), masks_all.detach())
            } else {
                (slots_all, masks_all)
            };
            let v = self.slot_tokens(&slots, &masks)?;
            let (_, k, c) = v.dims3()?;
            Some(v.reshape((b, t, k, c))?)
        } else {
            None
        };
        let input = PolicyInput {
            visual,
            proprio: batch.input_proprio.clone(),
            task: batch.task.clone(),
        };
        Ok((input, refine))
    }

    /// Gradients of the policy loss and of the refinement loss, kept apart (for detached
    /// models); for `slots-scratch` one store of their sum.
    pub fn gradients(
        &self,
        loss: &Tensor,
        refine: Option<&crate::slots::StormLosses>,
    ) -> Result<(GradStore, Option<GradStore>)> {
        if self.vk.detached() {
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

    /// One update of both models.
    pub fn step(
        &mut self,
        demos: &Demos,
        idx: &[usize],
        step: u64,
        state_noise: &mut Rng,
        dropout_rng: &mut Rng,
    ) -> Result<PolicyStepStats> {
        let total = self.cfg.optim.steps;
        let lr = warmup_cosine(&self.cfg.optim.schedule, step, total);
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
        if let Some(ft) = &mut self.backbone {
            stats.backbone_grad_norm = Some(clip_grad_norm(&mut g, ft.opt.vars(), clip)?);
            ft.opt.apply(&g, self.cfg.visual_lr(lr))?;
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
        if let Some(ft) = self.backbone.as_mut() {
            list.push(Trained {
                name: "backbone",
                map: &ft.map,
                opt: &mut ft.opt,
            });
        }
        list
    }

    pub fn info(&self, demos: &Demos, models: &FrozenModels, step: u64) -> Result<PolicyInfo> {
        let mut tasks: Vec<String> = demos.episodes.iter().map(|e| e.0.clone()).collect();
        tasks.sort();
        tasks.dedup();
        let mut demo_seeds: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        let mut instructions = BTreeMap::new();
        for (task, instr, seed) in &demos.episodes {
            demo_seeds.entry(task.clone()).or_default().push(*seed);
            instructions.insert(task.clone(), instr.clone());
        }
        Ok(PolicyInfo {
            format: POLICY_FORMAT,
            policy: self.cfg.policy.clone(),
            widths: self.net.widths,
            models: self.models_cfg.portable(),
            fingerprints: models.fingerprints()?,
            precision: self.cfg.run.precision,
            slots: self.slots_cfg.clone(),
            loss: self.slots_cfg.as_ref().map(|_| self.loss_cfg.clone()),
            env: demos.env.clone(),
            tasks,
            instructions,
            nouns: self.nouns.clone(),
            camera: demos.camera.clone(),
            frame_hw: demos.frame_hw,
            image_size: demos.frame_hw.0,
            action_dim: self.net.widths.action_dim,
            cameras: vec![demos.camera.clone()],
            action_norm: self.action_norm.clone(),
            proprio_norm: self.proprio_norm.clone(),
            demo_seeds,
            demos: demos.root.clone(),
            step,
            seed: Some(self.cfg.run.seed),
        })
    }

    /// Write the policy folder into `dir` (see [`crate::policy::export`]).
    pub fn export(
        &self,
        dir: &Path,
        demos: &Demos,
        models: &FrozenModels,
        step: u64,
    ) -> Result<()> {
        crate::util::fs::save_safetensors(
            &dir.join("policy.safetensors"),
            &varmap_tensors(&self.policy_map),
        )?;
        if let Some(s) = &self.slots_cfg {
            export_module(
                dir,
                &self.module_map,
                &ModuleInfo {
                    slots: s.clone(),
                    models: self.models_cfg.clone(),
                    step,
                    loss: Some(self.loss_cfg.clone()),
                    fingerprints: Some(models.fingerprints()?),
                },
            )?;
        }
        let mut info = self.info(demos, models, step)?;
        if let Some(ft) = &self.backbone {
            let src = &models.dinov2_weights;
            // dinov2-ft: the fine-tuned DINOv2 as a checkpoint of its own (the source's
            // config files, these weights), which the policy then names as its DINOv2.
            let out = dir.join(FINETUNED_DINOV2);
            let io = |path: &Path| {
                let path = path.to_path_buf();
                move |e: std::io::Error| Error::File {
                    path,
                    message: e.to_string(),
                }
            };
            std::fs::create_dir_all(&out).map_err(io(&out))?;
            for name in ["config.json", "preprocessor_config.json"] {
                let (from, to) = (src.dir.join(name), out.join(name));
                if from.is_file() {
                    let bytes = std::fs::read(&from).map_err(io(&from))?;
                    crate::util::fs::atomic_write(&to, &bytes).map_err(io(&to))?;
                }
            }
            crate::util::fs::save_safetensors(
                &out.join("model.safetensors"),
                &varmap_tensors(&ft.map),
            )?;
            let w = Weights::from_path(&out)?;
            info.fingerprints.dinov2 = w.fingerprint()?;
            info.models.dinov2 = out
                .canonicalize()
                .unwrap_or_else(|_| out.clone())
                .display()
                .to_string();
        }
        info.write(dir)?;
        Ok(())
    }
}

fn frame_instructions(demos: &Demos) -> Vec<String> {
    let mut out = Vec::with_capacity(demos.proprio.len());
    for (e, (_, instr, _)) in demos.episodes.iter().enumerate() {
        let start = demos.index.start(e);
        let end = if e + 1 < demos.episodes.len() {
            demos.index.start(e + 1)
        } else {
            demos.index.len()
        };
        out.extend(std::iter::repeat_n(instr.clone(), end - start));
    }
    out
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// The folder of a `dinov2-ft` policy's fine-tuned DINOv2 (Hugging Face layout).
pub const FINETUNED_DINOV2: &str = "dinov2-ft";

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

/// Train on `demos`, writing everything under `run`, and export the policy there.
pub fn train(
    trainer: &mut Trainer,
    demos: &Demos,
    models: &FrozenModels,
    run: &RunDir,
    opts: &PolicyTrainOptions,
) -> Result<PolicyRunSummary> {
    let rec = Recorder::to_file(opts.rerun.as_deref(), "storm-train-policy")?;
    // Mixed precision for the steps (the frame cache was filled in f32 before); the config and
    // policy.json record the precision that actually ran.
    trainer.cfg.run.precision = crate::nn::precision::resolve_warn(trainer.cfg.run.precision);
    let _autocast = crate::nn::precision::Autocast::new(trainer.cfg.run.precision);
    let cfg = trainer.cfg.clone();
    let device = trainer.device.clone();
    let mut state = PolicyTrainState {
        step: 0,
        cursor: Cursor::default(),
        noise_rng: Rng::stream(cfg.run.seed, "slot-noise"),
        dropout_rng: Rng::stream(cfg.run.seed, "dropout"),
    };
    if opts.resume {
        state = resume(
            run,
            &mut trainer.trained(),
            |s: &PolicyTrainState| s.step,
            &device,
        )?;
    }
    run.write_config(&cfg)?;
    let mut log = MetricsLog::open(&run.metrics_path(), opts.resume.then_some(state.step))?;
    let total = cfg.optim.steps;
    let end = opts.stop_at.map_or(total, |s| s.min(total));
    let bar = crate::util::progress::bar(end.saturating_sub(state.step), "train-policy");
    if opts.quiet {
        bar.finish_and_clear();
    }
    let checkpoint = |state: &PolicyTrainState, t: &mut Trainer| -> Result<()> {
        save(run, state.step, &t.trained(), state)
    };
    let (mut first, mut last, mut val) = (None, None, None);
    let t0 = Instant::now();
    let start = state.step;
    while state.step < end {
        // The cursor walks the training windows (all of them without held-out episodes, so
        // such runs draw the batches they always did).
        let idx: Vec<usize> = state
            .cursor
            .next_batch(
                trainer.split.train.len(),
                cfg.optim.batch_size,
                cfg.run.seed,
            )
            .into_iter()
            .map(|i| trainer.split.train[i])
            .collect();
        let lr = warmup_cosine(&cfg.optim.schedule, state.step, total);
        let stats = trainer.step(
            demos,
            &idx,
            state.step,
            &mut state.noise_rng,
            &mut state.dropout_rng,
        )?;
        if !stats.policy_loss.is_finite() {
            return Err(err(format!(
                "policy loss became {} at step {}: lower optim.schedule.lr",
                stats.policy_loss,
                state.step + 1
            )));
        }
        state.step += 1;
        first.get_or_insert(stats);
        last = Some(stats);
        let rate = (state.step - start) as f64 / t0.elapsed().as_secs_f64();
        let mut line = serde_json::json!({
            "step": state.step, "lr": lr, "policy_loss": stats.policy_loss, "grad_norm": stats.grad_norm,
            "epoch": state.cursor.epoch, "it_per_s": rate,
        });
        if let Some(n) = stats.backbone_grad_norm {
            line["backbone_grad_norm"] = n.into();
            line["backbone_lr"] = cfg.visual_lr(lr).into();
        }
        if let Some(r) = stats.refine_loss {
            line["refine_loss"] = r.into();
            line["l_rec"] = stats.l_rec.into();
            line["l_sem"] = stats.l_sem.into();
            line["l_pen"] = stats.l_pen.into();
            line["refine_grad_norm"] = stats.refine_grad_norm.into();
            line["refine_lr"] = cfg.visual_lr(lr).into();
        }
        log.write(&line)?;
        if rec.is_enabled() {
            rec.scalar("loss/policy", state.step, stats.policy_loss)?;
            if let Some(r) = stats.refine_loss {
                rec.scalar("loss/refine", state.step, r)?;
            }
        }
        bar.set_message(match stats.refine_loss {
            Some(r) => format!("train-policy loss {:.4} refine {:.4}", stats.policy_loss, r),
            None => format!("train-policy loss {:.4}", stats.policy_loss),
        });
        bar.inc(1);
        // Before the checkpoint: a run resumed from it never lacks this step's validation.
        let every = cfg.run.validate_every;
        if (every > 0 && state.step % every == 0) || state.step == total {
            if let Some(v) = trainer.validate(demos, state.step)? {
                log.write(&v.json(state.step))?;
                if rec.is_enabled() {
                    rec.scalar("val/policy", state.step, v.policy_loss)?;
                    rec.scalar("val/action_mse", state.step, v.action_mse)?;
                }
                val = Some(v);
            }
        }
        if state.step % cfg.run.checkpoint_every == 0 {
            checkpoint(&state, trainer)?;
            record_masks(&rec, trainer, demos, state.step)?;
        }
    }
    bar.finish_and_clear();
    if state.step % cfg.run.checkpoint_every != 0 || state.step == 0 {
        checkpoint(&state, trainer)?;
    }
    record_masks(&rec, trainer, demos, state.step)?;
    rec.flush()?;
    trainer.export(&run.root, demos, models, state.step)?;
    Ok(PolicyRunSummary {
        first,
        last,
        steps: state.step,
        val,
    })
}

/// At a checkpoint, to the recording (a no-op when disabled): the predicted and the
/// demonstrated chunk of a fixed window (per action dimension, demo units), and the first
/// episode's first frame with its slot masks.
fn record_masks(rec: &Recorder, t: &Trainer, demos: &Demos, step: u64) -> Result<()> {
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
    let (Some(module), Some(feats), Some(img)) =
        (&t.module, &demos.features, demos.first_images.first())
    else {
        return Ok(());
    };
    let init = t.slot_init(&[demos.episodes[0].1.clone()], 0)?;
    let out = module.forward(
        &feats.narrow(0, 0, 1)?,
        &init,
        &mut Rng::stream(0, "record"),
    )?;
    let (gh, gw) = t.grid;
    let k = out.attn_masks.dim(1)?;
    let m: Vec<f32> = out.attn_masks.flatten_all()?.to_vec1()?;
    rec.image("frame/image", step, &img.data, img.height, img.width)?;
    rec.masks("frame/slot_masks", step, &m, k, gh, gw)?;
    Ok(())
}
