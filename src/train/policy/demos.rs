//! The demonstrations of a stage-2 run in memory ([`Demos`]), their frame-feature caches, and
//! the split into trained and held-out windows ([`Split`]).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::{err, Error, PolicyTrainConfig, Result};
use crate::data::feature_cache::FeatureCache;
use crate::data::image::RgbImage;
use crate::data::windows::{WindowIndex, WindowSpec};
use crate::pipeline::{CacheKeyPart, FrozenModels, ModelsConfig};
use crate::policy::visual::{state_tokens, VisualKind};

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
        batch: usize,
        compute: impl Fn(&[&RgbImage]) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut cache = FeatureCache::open(self.cache_root, key)?;
        let bar = crate::util::progress::bar(cache.missing(self.frame_ids).len() as u64, label);
        if self.quiet {
            bar.finish_and_clear();
        }
        cache.fill(
            self.frame_ids,
            batch,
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
    // A storm episode folder as it is; a LeRobot v3 dataset (folder or hub id) converted once
    // into the cache.
    let store = crate::data::lerobot::open_store(root, cache_root)?;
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
    for i in 0..store.entries.len() {
        let path = store.path(i).unwrap_or_else(|| root.to_path_buf());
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
        let source = [
            CacheKeyPart::Field("camera", camera.clone().into()),
            CacheKeyPart::Field("demos", demos_dir.into()),
        ];
        let dino_key = models.cache_key(
            models_cfg,
            "stage2-dinov2",
            &[
                &source[..],
                &[
                    CacheKeyPart::Dinov2,
                    CacheKeyPart::Field("image_size", serde_json::to_value(models.grid)?),
                    CacheKeyPart::Field("frames_per_forward", 1.into()),
                ],
            ]
            .concat(),
        )?;
        let ctx = FrameCache {
            cache_root,
            frame_ids: &frame_ids,
            images: &images_by_id,
            quiet,
            device,
        };
        // One frame per forward, as the policy encodes frames when it acts: candle's gemm
        // blocks some shapes differently in a batch (a 64-patch frame's patch embedding, k =
        // 588, rounds differently among 8 frames than alone), and the tokens a policy trains on
        // must be the ones it acts on, bit for bit. On this CPU a batch-1 forward is also the
        // cheapest per frame.
        let features = ctx.field(&dino_key, "dinov2", "caching frame features", 1, |imgs| {
            models.dinov2_features(imgs, device)
        })?;
        let dense_clip = if vk.uses_slots() {
            let clip_key = models.cache_key(
                models_cfg,
                "stage2-dense-clip",
                &[&source[..], &[CacheKeyPart::DenseClip]].concat(),
            )?;
            let b = models_cfg.feature_batch;
            Some(ctx.field(
                &clip_key,
                "clip",
                "caching dense CLIP features",
                b,
                |imgs| models.clip_features(imgs, device),
            )?)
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

pub(super) fn frame_instructions(demos: &Demos) -> Vec<String> {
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

/// The demo frames' DINOv2 features (cached), for the visual models that read them.
pub(super) fn demo_features(demos: &Demos) -> Result<&Tensor> {
    demos.features.as_ref().ok_or_else(|| {
        err(format!(
            "{}: the demo frames' DINOv2 features were not loaded for this visual model",
            demos.root.display()
        ))
    })
}
