//! Stage 1 (paper §III-A, §IV-A "Pre-training details"): visual–semantic slot pretraining of the
//! STORM module on frozen DINOv2 features, with slots initialised from CLIP-text embeddings of
//! the image's nouns and the loss `l_rec + 0.1 (l_sem + l_pen)`.
//!
//! The run is a sequence of small functions: [`prepare`] resolves the backbones, fills the
//! feature caches and builds the module; [`train`] loops over [`step`], logging every term,
//! validating and checkpointing as configured; everything needed to resume (weights, AdamW
//! moments, step, data cursor, RNG state, resolved config) is in each checkpoint, so a resumed run
//! reproduces the uninterrupted loss curve.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::checkpoint::RunDir;
use crate::data::feature_cache::FeatureCache;
use crate::data::image::RgbImage;
use crate::data::nouns_select::select_nouns;
use crate::data::{ImageRecord, FREE_NAME};
use crate::eval::discovery::{score_batch, DiscoveryConfig};
use crate::eval::{MetricAccumulator, MetricSummary};
use crate::nn::init::trainable;
use crate::pipeline::{export_module, CacheKeyPart, FrozenModels, ModelsConfig, ModuleInfo};
use crate::slots::{noun_rng, LossConfig, SlotInit, SlotsConfig, StormModule};
use crate::train::clip_grad::clip_grad_norm;
use crate::train::learner::{fit, LoopOptions, TrainStep};
use crate::train::optim::AdamW;
use crate::train::run::{new_adamw, Trained};
use crate::util::rng::Rng;
use crate::viz::Recorder;

pub use crate::pipeline::{Error, Result};
pub use crate::train::run::{OptimConfig, RunConfig};

fn err(msg: impl Into<String>) -> Error {
    msg.into().into()
}

/// Which reader turns `--data DIR` into scenes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetFormat {
    #[default]
    Coco,
    Vgcoco,
    /// `storm collect` folders (one or more: tasks and shifts mixed): every
    /// `data.frame_stride`-th frame of each episode, its nouns the instruction's (spaCy) + "robot
    /// arm", as stage 2 conditions the slots on the same frames.
    Episodes,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    #[serde(default)]
    pub format: DatasetFormat,
    /// COCO annotation file, relative to the data folder (default: the reader's own search).
    #[serde(default)]
    pub ann: Option<PathBuf>,
    /// Images held out (the last ones in id order) for validation.
    #[serde(default)]
    pub val_images: usize,
    /// Use at most this many training images.
    #[serde(default)]
    pub max_images: Option<usize>,
    /// Episodes: every N-th frame of each episode (frames 0, N, 2N, …; default 10).
    #[serde(default)]
    pub frame_stride: Option<usize>,
    /// Episodes: the camera (default: each dataset's first).
    #[serde(default)]
    pub camera: Option<String>,
}

/// Frames 0, N, 2N, … of an episode when `data.frame_stride` is not set.
pub const DEFAULT_FRAME_STRIDE: usize = 10;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    pub data: DataConfig,
    pub models: ModelsConfig,
    pub slots: SlotsConfig,
    #[serde(default)]
    pub loss: LossConfig,
    pub optim: OptimConfig,
    pub run: RunConfig,
}

impl PretrainConfig {
    pub fn validate(&self) -> Result<()> {
        self.slots.validate().map_err(err)?;
        self.optim.validate("optim")?;
        if self.data.frame_stride == Some(0) {
            return Err(err("data.frame_stride must be positive"));
        }
        if self.data.format != DatasetFormat::Episodes
            && (self.data.frame_stride.is_some() || self.data.camera.is_some())
        {
            return Err(err(
                "data.frame_stride and data.camera apply to data.format = \"episodes\" only",
            ));
        }
        if self.run.checkpoint_every == 0 {
            return Err(err("run.checkpoint_every must be positive"));
        }
        if self.loss.tau.is_nan() || self.loss.tau <= 0.0 {
            return Err(err(format!(
                "loss.tau must be positive, got {}",
                self.loss.tau
            )));
        }
        Ok(())
    }
}

/// A training or validation image: the readers' [`ImageRecord`] (stage 1 uses the image and the
/// instance names; validation also scores the masks).
pub type Scene = ImageRecord;

/// What `storm pretrain` was asked to do beyond the config: the loop's options.
pub type PretrainOptions = LoopOptions;

/// The frozen side of a run: the models and the caches of their outputs.
pub struct Frozen {
    pub models: FrozenModels,
    pub feature_cache: FeatureCache,
    pub text_cache: FeatureCache,
}

impl Frozen {
    /// Load the frozen models and open their caches under `cache_root`.
    pub fn open(cfg: &PretrainConfig, cache_root: &Path, device: &Device) -> Result<Self> {
        let models = FrozenModels::load(&cfg.models, device)?;
        let m = &cfg.models;
        let key = models.cache_key(
            m,
            "stage1-features",
            &[
                CacheKeyPart::Dinov2,
                CacheKeyPart::DenseClip,
                CacheKeyPart::Field("image_size", m.image_size.into()),
                CacheKeyPart::Field("dinov2_layer", "last-block-no-final-norm".into()),
            ],
        )?;
        let feature_cache = FeatureCache::open(cache_root, &key)?;
        let text_key = models.cache_key(m, "clip-text", &[CacheKeyPart::ClipText])?;
        let text_cache = FeatureCache::open(cache_root, &text_key)?;
        Ok(Self {
            models,
            feature_cache,
            text_cache,
        })
    }

    /// Compute and store what `scenes` still miss: image features `feature_batch` images at a
    /// time, and the text embedding of every noun. Returns the number of images computed.
    pub fn fill(
        &mut self,
        scenes: &[&Scene],
        feature_batch: usize,
        device: &Device,
        mut progress: impl FnMut(usize),
    ) -> Result<usize> {
        // Cached features are always f32, whatever precision the caller runs at: the cache key
        // does not name a precision, and one cache serves f32 and bf16 runs alike.
        let _f32 = crate::nn::precision::Autocast::new(crate::nn::Precision::F32);
        let by_id: HashMap<&str, &Scene> = scenes.iter().map(|s| (s.id.as_str(), *s)).collect();
        let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
        let models = &self.models;
        let n = self.feature_cache.fill(
            &ids,
            feature_batch,
            |chunk| -> Result<Vec<HashMap<String, Tensor>>> {
                let images: Vec<&RgbImage> =
                    chunk.iter().map(|id| &by_id[id.as_str()].image).collect();
                let dino = models.dinov2_features(&images, device)?;
                let clip = models.clip_features(&images, device)?;
                (0..chunk.len())
                    .map(|i| {
                        Ok(HashMap::from([
                            ("dinov2".to_string(), dino.get(i)?),
                            ("clip".to_string(), clip.get(i)?),
                        ]))
                    })
                    .collect()
            },
            &mut progress,
        )?;
        let mut nouns: Vec<String> = scenes
            .iter()
            .flat_map(|s| s.names.iter().filter(|n| *n != FREE_NAME).cloned())
            .collect();
        nouns.sort();
        nouns.dedup();
        self.text_cache.fill(
            &nouns,
            64,
            |chunk| -> Result<Vec<HashMap<String, Tensor>>> {
                let texts: Vec<&str> = chunk.iter().map(String::as_str).collect();
                let embeds = models.text_embeddings(&texts)?;
                (0..chunk.len())
                    .map(|i| Ok(HashMap::from([("embeds".to_string(), embeds.get(i)?)])))
                    .collect()
            },
            |_| {},
        )?;
        Ok(n)
    }
}

/// Load the frozen models, open the caches under `cache_root`, and fill them for `scenes`.
pub fn prepare_frozen(
    cfg: &PretrainConfig,
    scenes: &[&Scene],
    cache_root: &Path,
    device: &Device,
    quiet: bool,
) -> Result<Frozen> {
    let mut frozen = Frozen::open(cfg, cache_root, device)?;
    let ids: Vec<String> = scenes.iter().map(|s| s.id.clone()).collect();
    let bar = crate::util::progress::bar(
        frozen.feature_cache.missing(&ids).len() as u64,
        "caching frozen features",
    );
    if quiet {
        bar.finish_and_clear();
    }
    frozen.fill(scenes, cfg.models.feature_batch, device, |n| {
        bar.inc(n as u64)
    })?;
    bar.finish_and_clear();
    Ok(frozen)
}

/// Read a dataset for stage 1 without holding every image: records are read in chunks, their
/// features cached as they go, and only the held-out ones (`val_images`, the last in the dataset's
/// order) keep their pixels and masks; training records keep their id and nouns, which is all a
/// training step reads once the features are cached.
pub fn load_cached<E: Into<Error>>(
    frozen: &mut Frozen,
    cfg: &PretrainConfig,
    len: usize,
    mut record: impl FnMut(usize) -> std::result::Result<Scene, E>,
    device: &Device,
    quiet: bool,
) -> Result<(Vec<Scene>, Vec<Scene>)> {
    let n_val = cfg.data.val_images.min(len);
    let n_train = cfg
        .data
        .max_images
        .map_or(len - n_val, |m| m.min(len - n_val));
    let bar = crate::util::progress::bar((n_train + n_val) as u64, "reading and caching");
    if quiet {
        bar.finish_and_clear();
    }
    let wanted: Vec<usize> = (0..n_train).chain(len - n_val..len).collect();
    let (mut train, mut val) = (Vec::with_capacity(n_train), Vec::with_capacity(n_val));
    for chunk in wanted.chunks(cfg.models.feature_batch.max(1) * 8) {
        let recs = chunk
            .iter()
            .map(|&i| record(i).map_err(Into::into))
            .collect::<Result<Vec<_>>>()?;
        let refs: Vec<&Scene> = recs.iter().collect();
        frozen.fill(&refs, cfg.models.feature_batch, device, |_| {})?;
        bar.inc(recs.len() as u64);
        for (&i, mut rec) in chunk.iter().zip(recs) {
            if i >= len - n_val {
                val.push(rec);
            } else {
                rec.image = RgbImage {
                    width: rec.image.width,
                    height: rec.image.height,
                    data: Vec::new(),
                };
                rec.masks.clear();
                train.push(rec);
            }
        }
    }
    bar.finish_and_clear();
    Ok((train, val))
}

/// Open the dataset in `data` (one folder, or several `storm collect` folders) and the frozen
/// models with their caches under `cache_root`, read every record once and cache what is missing
/// (`storm pretrain` and `storm cache`). `nouns_of` gives an episode instruction's nouns, as for
/// [`load_episodes`]. Also returns how many images were cached before.
pub fn open_and_cache(
    cfg: &PretrainConfig,
    data: &[PathBuf],
    cache_root: &Path,
    nouns_of: impl FnMut(&str) -> Result<Vec<String>>,
    device: &Device,
    quiet: bool,
) -> Result<(Frozen, usize, Vec<Scene>, Vec<Scene>)> {
    if cfg.data.format == DatasetFormat::Episodes {
        if cfg.data.ann.is_some() {
            return Err(err("data.ann: episodes carry their own metadata; drop it"));
        }
        let mut frozen = Frozen::open(cfg, cache_root, device)?;
        let before = frozen.feature_cache.len();
        let (train, val) = load_episodes(&mut frozen, cfg, data, nouns_of, device, quiet)?;
        return Ok((frozen, before, train, val));
    }
    let [data] = data else {
        return Err(err(format!(
            "--data: {} folders given; data.format = \"{}\" reads one (several are for \"episodes\")",
            data.len(),
            format!("{:?}", cfg.data.format).to_lowercase()
        )));
    };
    let format = match cfg.data.format {
        DatasetFormat::Coco => crate::data::Format::Coco,
        DatasetFormat::Vgcoco => crate::data::Format::VgCoco,
        DatasetFormat::Episodes => unreachable!("read by load_episodes above"),
    };
    let ann = cfg.data.ann.as_ref().map(|a| data.join(a));
    let ds = crate::data::Dataset::open(format, data, ann.as_deref())
        .map_err(|e| err(format!("opening the dataset in {}: {e}", data.display())))?;
    let mut frozen = Frozen::open(cfg, cache_root, device)?;
    let before = frozen.feature_cache.len();
    let (train, val) = load_cached(&mut frozen, cfg, ds.len(), |i| ds.record(i), device, quiet)?;
    Ok((frozen, before, train, val))
}

/// Stage-1 scenes from `storm collect` folders: every `data.frame_stride`-th frame of each
/// episode of each folder in `roots` (in that order; tasks and shifts mix freely), its nouns those
/// of its instruction (spaCy) + "robot arm", the conditioning stage 2 gives the same frames
/// (both go through [`select_nouns`] and [`SlotInit::from_nouns`]). Features are cached as the
/// frames are read, as [`load_cached`] does; the last `data.val_images` frames are held out. Their
/// losses are validated during the run; object discovery on episodes, which binds each noun to its
/// instance mask, is `storm discover --dataset episodes`. `nouns_of` gives an instruction's nouns
/// (the CLI passes spaCy's, `envs::nouns`, as it does for stage 2); it is asked once per instruction.
pub fn load_episodes(
    frozen: &mut Frozen,
    cfg: &PretrainConfig,
    roots: &[PathBuf],
    mut nouns_of: impl FnMut(&str) -> Result<Vec<String>>,
    device: &Device,
    quiet: bool,
) -> Result<(Vec<Scene>, Vec<Scene>)> {
    use crate::data::episodes::EpisodeStore;
    let file = |path: &Path, message: String| Error::File {
        path: path.to_path_buf(),
        message,
    };
    let stride = cfg.data.frame_stride.unwrap_or(DEFAULT_FRAME_STRIDE);
    let mut stores = Vec::with_capacity(roots.len());
    // (folder, episode, frame) of every scene, in reading order.
    let mut frames: Vec<(usize, usize, usize)> = Vec::new();
    for (si, root) in roots.iter().enumerate() {
        if !root.join("meta/info.json").is_file() {
            return Err(file(
                root,
                "not a `storm collect` folder (no meta/info.json)".into(),
            ));
        }
        let store = EpisodeStore::open(root)?;
        if store.is_empty() {
            return Err(file(
                root,
                "no episodes (collect some with `storm collect`)".into(),
            ));
        }
        let camera = match &cfg.data.camera {
            Some(c) => c.clone(),
            None => store
                .info
                .cameras
                .first()
                .cloned()
                .ok_or_else(|| file(root, "the dataset records no camera".into()))?,
        };
        if !store.info.cameras.contains(&camera) {
            return Err(file(
                root,
                format!(
                    "no camera `{camera}` (data.camera); this dataset has {}",
                    store.info.cameras.join(", ")
                ),
            ));
        }
        for (ei, e) in store.entries.iter().enumerate() {
            if e.meta.length == 0 {
                return Err(file(&root.join(&e.file), "episode has no frames".into()));
            }
            frames.extend((0..e.meta.length).step_by(stride).map(|f| (si, ei, f)));
        }
        let canonical = root.canonicalize().unwrap_or_else(|_| root.clone());
        stores.push((store, camera, canonical));
    }
    let mut nouns: HashMap<String, Vec<String>> = HashMap::new();
    for (store, ..) in &stores {
        for e in &store.entries {
            if !nouns.contains_key(&e.meta.instruction) {
                let n = nouns_of(&e.meta.instruction)?;
                nouns.insert(e.meta.instruction.clone(), n);
            }
        }
    }
    // The episode last decoded ((folder, episode), its frames, (T, H, W)): frames are read in
    // order, so each file is decoded once.
    type Decoded = ((usize, usize), Vec<u8>, (usize, usize, usize));
    let mut loaded: Option<Decoded> = None;
    load_cached(
        frozen,
        cfg,
        frames.len(),
        |i| -> Result<Scene> {
            let (si, ei, f) = frames[i];
            let (store, camera, canonical) = &stores[si];
            let path = store.path(ei).expect("episode index from the store");
            if loaded.as_ref().map(|l| l.0) != Some((si, ei)) {
                let ep = store.load(ei)?;
                let imgs = ep.images(camera)?;
                let (t, h, w, _) = imgs.dims4()?;
                if t == 0 {
                    return Err(file(&path, "episode has no frames".into()));
                }
                loaded = Some(((si, ei), imgs.flatten_all()?.to_vec1()?, (t, h, w)));
            }
            let (_, data, (t, h, w)) = loaded.as_ref().expect("just loaded");
            let meta = &store.entries[ei].meta;
            if f >= *t {
                return Err(file(
                    &path,
                    format!(
                        "{t} frames of camera `{camera}`, the header says {}",
                        meta.length
                    ),
                ));
            }
            let n = h * w * 3;
            Ok(Scene {
                id: format!(
                    "{}/{}/{}/{}/t{f}",
                    canonical.display(),
                    meta.task,
                    meta.slot,
                    meta.seed
                ),
                image: RgbImage {
                    width: *w,
                    height: *h,
                    data: data[f * n..(f + 1) * n].to_vec(),
                },
                masks: Vec::new(),
                class_ids: Vec::new(),
                names: nouns[&meta.instruction].clone(),
                ignore: crate::data::Mask::zeros(*h, *w),
            })
        },
        device,
        quiet,
    )
}

/// A batch of cached inputs.
pub struct Batch {
    pub ids: Vec<String>,
    pub features: Tensor,
    pub dense_clip: Tensor,
    pub init: SlotInit,
}

/// Assemble the batch of `scenes[idx]`; noun sampling is seeded by (`seed`, `step`), so a
/// resumed run draws the same nouns.
pub fn make_batch(
    frozen: &Frozen,
    scenes: &[&Scene],
    idx: &[usize],
    k: usize,
    seed: u64,
    step: u64,
    device: &Device,
) -> Result<Batch> {
    let e = frozen.models.widths().2;
    let mut feats = Vec::with_capacity(idx.len());
    let mut clips = Vec::with_capacity(idx.len());
    let mut nouns = Vec::with_capacity(idx.len());
    // One generator per step (not per image), as runs before this refactor drew them.
    let mut rng = noun_rng(seed, step);
    for &i in idx {
        let s = scenes[i];
        feats.push(frozen.feature_cache.get(&s.id, "dinov2", device)?);
        clips.push(frozen.feature_cache.get(&s.id, "clip", device)?);
        nouns.push(select_nouns(&s.names, k, &mut rng).names);
    }
    let init = SlotInit::from_nouns(
        &nouns,
        k,
        e,
        |names| {
            let rows = names
                .iter()
                .map(|n| frozen.text_cache.get(n, "embeds", device))
                .collect::<std::result::Result<Vec<_>, _>>()
                .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
            Tensor::stack(&rows, 0)
        },
        device,
    )?;
    Ok(Batch {
        ids: idx.iter().map(|&i| scenes[i].id.clone()).collect(),
        features: Tensor::stack(&feats, 0)?,
        dense_clip: Tensor::stack(&clips, 0)?,
        init,
    })
}

/// Loss values of one step, for logs.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StepStats {
    pub total: f64,
    pub l_rec: f64,
    pub l_sem: f64,
    pub l_pen: f64,
    pub usage_entropy: f64,
    pub grad_norm: f64,
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?)
}

/// One optimisation step.
pub fn step(
    module: &StormModule,
    opt: &mut AdamW,
    batch: &Batch,
    cfg: &PretrainConfig,
    lr: f64,
    noise: &mut Rng,
) -> Result<StepStats> {
    let out = module.forward(&batch.features, &batch.init, noise)?;
    let l = module.losses(
        &out,
        &batch.features,
        &batch.dense_clip,
        &batch.init,
        &cfg.loss,
    )?;
    let mut grads = l.total.backward()?;
    let grad_norm = clip_grad_norm(&mut grads, opt.vars(), cfg.optim.clip_grad)?;
    opt.apply(&grads, lr)?;
    Ok(StepStats {
        total: scalar(&l.total)?,
        l_rec: scalar(&l.l_rec)?,
        l_sem: scalar(&l.l_sem)?,
        l_pen: scalar(&l.l_pen)?,
        usage_entropy: scalar(&crate::slots::losses::usage_entropy(&out.attn_masks)?.mean_all()?)?,
        grad_norm,
    })
}

/// Losses of the module on held-out scenes (no update), averaged over full batches.
pub fn validate_losses(
    module: &StormModule,
    frozen: &Frozen,
    val: &[&Scene],
    cfg: &PretrainConfig,
    device: &Device,
) -> Result<Option<StepStats>> {
    if val.is_empty() {
        return Ok(None);
    }
    let k = cfg.slots.num_slots;
    let mut sums = [0f64; 5];
    let mut n = 0usize;
    let mut noise = Rng::stream(cfg.run.seed, "validation-noise");
    for chunk in (0..val.len())
        .collect::<Vec<_>>()
        .chunks(cfg.optim.batch_size)
    {
        let b = make_batch(frozen, val, chunk, k, cfg.run.seed, u64::MAX, device)?;
        let out = module.forward(&b.features, &b.init, &mut noise)?;
        let l = module.losses(&out, &b.features, &b.dense_clip, &b.init, &cfg.loss)?;
        let h = crate::slots::losses::usage_entropy(&out.attn_masks)?.mean_all()?;
        let w = chunk.len() as f64;
        for (s, v) in sums
            .iter_mut()
            .zip([&l.total, &l.l_rec, &l.l_sem, &l.l_pen, &h])
        {
            *s += scalar(v)? * w;
        }
        n += chunk.len();
    }
    let a = |i: usize| sums[i] / n as f64;
    Ok(Some(StepStats {
        total: a(0),
        l_rec: a(1),
        l_sem: a(2),
        l_pen: a(3),
        usage_entropy: a(4),
        grad_norm: 0.0,
    }))
}

/// Held-out discovery metrics and the first image's soft masks `(K, h, w)` with their shape.
type Discovery = Option<(MetricSummary, (Vec<f32>, Vec<usize>))>;

/// Object-discovery metrics of the module on held-out images (decoder masks, centre-crop
/// protocol, nouns from the annotations), from the cached features.
pub fn validate_discovery(
    module: &StormModule,
    frozen: &Frozen,
    val: &[&Scene],
    cfg: &PretrainConfig,
    device: &Device,
) -> Result<Discovery> {
    // Scenes without instance masks (robot frames, whose entities `storm discover --dataset
    // episodes` binds to the nouns) have nothing to score here.
    if val.is_empty() || val.iter().all(|s| s.masks.is_empty()) {
        return Ok(None);
    }
    let mut first = None;
    let dcfg = DiscoveryConfig {
        seed: cfg.run.seed,
        ..DiscoveryConfig::default()
    };
    let mut acc = MetricAccumulator::new(dcfg.metric);
    let mut start = 0;
    for chunk in val.chunks(cfg.optim.batch_size) {
        let feats = chunk
            .iter()
            .map(|s| frozen.feature_cache.get(&s.id, "dinov2", device))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let feats = Tensor::stack(&feats, 0)?;
        let (masks, shape) = score_batch(
            module,
            &frozen.models,
            &feats,
            chunk,
            start,
            &dcfg,
            &mut acc,
            device,
        )?;
        if first.is_none() {
            let per = shape[1] * shape[2] * shape[3];
            first = Some((masks[..per].to_vec(), vec![shape[1], shape[2], shape[3]]));
        }
        start += chunk.len();
    }
    Ok(Some((acc.summary(), first.expect("val is not empty"))))
}

/// The first held-out image and its decoder masks, to the recording (a no-op when disabled).
fn record_validation(rec: &Recorder, step: u64, val: &[&Scene], d: &Discovery) -> Result<()> {
    if let (Some(s), Some((_, (m, shape)))) = (val.first(), d) {
        rec.image(
            "val/image",
            step,
            &s.image.data,
            s.image.height,
            s.image.width,
        )?;
        rec.masks("val/decoder_masks", step, m, shape[0], shape[1], shape[2])?;
    }
    Ok(())
}

/// Stage 1 as the shared loop runs it ([`TrainStep`]).
struct Stage1<'a> {
    cfg: &'a PretrainConfig,
    frozen: &'a Frozen,
    train_scenes: &'a [&'a Scene],
    val_scenes: &'a [&'a Scene],
    module: StormModule,
    map: VarMap,
    opt: AdamW,
    device: &'a Device,
}

/// Stage 1's resumable stream: the slot-initialisation noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainRngs {
    pub noise_rng: Rng,
}

/// A validation: held-out losses and, where the images have masks, discovery metrics.
type Stage1Validation = (StepStats, Option<MetricSummary>);

impl TrainStep for Stage1<'_> {
    type Rngs = PretrainRngs;
    type Stats = StepStats;
    type Validation = Stage1Validation;
    const LABEL: &'static str = "pretrain";

    fn items(&self) -> usize {
        self.train_scenes.len()
    }

    fn trained(&mut self) -> Vec<Trained<'_>> {
        vec![Trained {
            name: "",
            map: &self.map,
            opt: &mut self.opt,
        }]
    }

    fn step(
        &mut self,
        idx: &[usize],
        step_no: u64,
        lr: f64,
        rngs: &mut PretrainRngs,
    ) -> Result<StepStats> {
        let cfg = self.cfg;
        let batch = make_batch(
            self.frozen,
            self.train_scenes,
            idx,
            cfg.slots.num_slots,
            cfg.run.seed,
            step_no,
            self.device,
        )?;
        step(
            &self.module,
            &mut self.opt,
            &batch,
            cfg,
            lr,
            &mut rngs.noise_rng,
        )
    }

    fn losses(s: &StepStats) -> Vec<(&'static str, f64)> {
        vec![
            ("loss", s.total),
            ("l_rec", s.l_rec),
            ("l_sem", s.l_sem),
            ("l_pen", s.l_pen),
        ]
    }

    fn log_line(&self, s: &StepStats, _lr: f64) -> serde_json::Value {
        serde_json::json!({
            "loss": s.total, "l_rec": s.l_rec, "l_sem": s.l_sem, "l_pen": s.l_pen,
            "usage_entropy": s.usage_entropy, "grad_norm": s.grad_norm,
        })
    }

    fn message(s: &StepStats) -> String {
        format!(
            "pretrain loss {:.4} rec {:.4} sem {:.3} pen {:.3}",
            s.total, s.l_rec, s.l_sem, s.l_pen
        )
    }

    fn scalars(s: &StepStats) -> Vec<(&'static str, f64)> {
        vec![
            ("loss/total", s.total),
            ("loss/l_rec", s.l_rec),
            ("loss/l_sem", s.l_sem),
            ("loss/l_pen", s.l_pen),
        ]
    }

    fn validate(
        &mut self,
        step_no: u64,
        _last: bool,
        rec: &Recorder,
    ) -> Result<Option<Stage1Validation>> {
        let (cfg, frozen, val) = (self.cfg, self.frozen, self.val_scenes);
        let Some(v) = validate_losses(&self.module, frozen, val, cfg, self.device)? else {
            return Ok(None);
        };
        let d = validate_discovery(&self.module, frozen, val, cfg, self.device)?;
        record_validation(rec, step_no, val, &d)?;
        Ok(Some((v, d.map(|x| x.0))))
    }

    fn validation_line(v: &Stage1Validation, step_no: u64, last: bool) -> serde_json::Value {
        let (v, d) = v;
        let mut j = serde_json::json!({"step": step_no, "val_loss": v.total, "val_l_rec": v.l_rec,
            "val_l_sem": v.l_sem, "val_l_pen": v.l_pen, "val_usage_entropy": v.usage_entropy});
        if let Some(d) = d {
            j["val_fg_ari"] = serde_json::json!(d.fg_ari);
            j["val_mbo_instance"] = serde_json::json!(d.mbo_instance);
            j["val_mbo_class"] = serde_json::json!(d.mbo_class);
        }
        if last {
            j["final"] = serde_json::json!(true);
        }
        j
    }
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    pub first: Option<StepStats>,
    pub last: Option<StepStats>,
    pub steps: u64,
    pub val: Option<StepStats>,
    /// Held-out object discovery at the last validation.
    pub discovery: Option<MetricSummary>,
}

/// Train on `train_scenes`, validate on `val_scenes`, write everything under `run`.
#[allow(clippy::too_many_arguments)]
pub fn train(
    cfg: &PretrainConfig,
    frozen: &Frozen,
    train_scenes: &[&Scene],
    val_scenes: &[&Scene],
    run: &RunDir,
    opts: &PretrainOptions,
    device: &Device,
) -> Result<RunSummary> {
    if train_scenes.is_empty() {
        return Err(err(
            "no training images (check the data folder and data.val_images)",
        ));
    }
    // Mixed precision for the steps and validation (the frozen features are already cached in
    // f32); the config written records the precision that actually ran.
    let mut cfg = cfg.clone();
    cfg.run.precision = crate::nn::precision::resolve_warn(cfg.run.precision);
    let _autocast = crate::nn::precision::Autocast::new(cfg.run.precision);
    let cfg = &cfg;
    let map = VarMap::new();
    let module = StormModule::new(
        &cfg.slots,
        trainable(&map, Rng::stream(cfg.run.seed, "init"), device),
    )?;
    let opt = new_adamw(&map, &cfg.optim)?;
    let mut stage = Stage1 {
        cfg,
        frozen,
        train_scenes,
        val_scenes,
        module,
        map,
        opt,
        device,
    };
    let rngs = PretrainRngs {
        noise_rng: Rng::stream(cfg.run.seed, "slot-noise"),
    };
    let s = fit(
        &mut stage, run, cfg, &cfg.optim, &cfg.run, rngs, opts, device,
    )?;
    export_module(
        &run.root,
        &stage.map,
        &ModuleInfo {
            slots: cfg.slots.clone(),
            models: cfg.models.clone(),
            step: s.steps,
            loss: Some(cfg.loss.clone()),
            fingerprints: Some(frozen.models.fingerprints()?),
        },
    )?;
    let (val, discovery) = s.val.map_or((None, None), |(v, d)| (Some(v), d));
    Ok(RunSummary {
        first: s.first,
        last: s.last,
        steps: s.steps,
        val,
        discovery,
    })
}

/// Split scenes (in the dataset's own order) into training and the last `val_images` held out.
pub fn split_scenes(mut scenes: Vec<Scene>, cfg: &DataConfig) -> (Vec<Scene>, Vec<Scene>) {
    let n_val = cfg.val_images.min(scenes.len());
    let val = scenes.split_off(scenes.len() - n_val);
    if let Some(m) = cfg.max_images {
        scenes.truncate(m);
    }
    (scenes, val)
}
