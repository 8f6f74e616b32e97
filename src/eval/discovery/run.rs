//! A whole discovery run (`storm discover`): a module over a dataset of images or over the
//! policy's own frames, scored by [`super::score_masks`], with overlays of the first images, and
//! the typed report the command writes as JSON and Markdown.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::{
    bind_nouns, input_preprocess, overlay, predict_masks, save_overlay, score_batch, score_masks,
    slot_legend, DiscoveryConfig, SlotLegend,
};
use crate::data::episodes::{episode_records, read_mask_entities, EpisodeStore};
use crate::data::{Dataset, Format, ImageRecord};
use crate::eval::kmeans::{kmeans_masks, MAX_ITERS};
use crate::eval::{MetricAccumulator, MetricsReport};
use crate::pipeline::FrozenModels;
use crate::slots::StormModule;

/// Everything that can stop a discovery run; each variant names the file or folder at fault.
#[derive(Debug, thiserror::Error)]
pub enum DiscoveryError {
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    /// Boxed: the model's errors are large, and every call returns this type.
    #[error(transparent)]
    Pipeline(Box<crate::pipeline::Error>),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error(transparent)]
    Episode(#[from] crate::data::episodes::EpisodeError),
    #[error(transparent)]
    Env(#[from] crate::envs::EnvError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
}

impl From<crate::pipeline::Error> for DiscoveryError {
    fn from(e: crate::pipeline::Error) -> Self {
        Self::Pipeline(Box::new(e))
    }
}

fn input(path: &Path, message: impl Into<String>) -> DiscoveryError {
    DiscoveryError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// What is scored.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// A COCO, VOC or VG-COCO dataset under `root` (`ann`: its annotation file or image list).
    Dataset {
        format: Format,
        root: PathBuf,
        ann: Option<PathBuf>,
    },
    /// A `storm collect --masks` dataset: every `frame_stride`-th frame of each episode from
    /// `camera` (default: the dataset's first), conditioned on its instruction's nouns.
    Episodes {
        root: PathBuf,
        camera: Option<String>,
        frame_stride: usize,
    },
}

/// What makes the masks. A new method is one variant here, its masks in [`run`]'s one match.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The module's slots.
    Slots,
    /// Per-image k-means of the module's frozen DINOv2 tokens, K = its slot count, seeded by the
    /// config's seed; no conditioning, so no binding hits.
    Kmeans,
}

impl Method {
    /// The row name of the Markdown table, for a module loaded from `checkpoint` with `k` slots.
    pub fn row_name(self, checkpoint: &Path, k: usize) -> String {
        match self {
            Self::Slots => format!("STORM ({})", checkpoint.display()),
            Self::Kmeans => format!("k-means, K = {k} ({} features)", checkpoint.display()),
        }
    }

    /// The method as the report records it.
    pub fn entry(self) -> MethodEntry {
        match self {
            Self::Slots => MethodEntry::Slots,
            Self::Kmeans => MethodEntry::Kmeans {
                init: "k-means++".to_string(),
                max_iters: MAX_ITERS,
            },
        }
    }

    /// Whether the method's masks come from slots that can be conditioned on nouns.
    fn conditions(self) -> bool {
        match self {
            Self::Slots => true,
            Self::Kmeans => false,
        }
    }
}

/// The method in the report: `"slots"`, or `{"kmeans": {"init": ..., "max_iters": ...}}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MethodEntry {
    Slots,
    Kmeans { init: String, max_iters: usize },
}

/// A trained module, the frozen models it runs on, and their input size.
pub struct Discoverer<'a> {
    pub module: &'a StormModule,
    pub models: &'a FrozenModels,
    pub image_size: usize,
    pub device: &'a Device,
}

/// How much of a run is done and drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct RunOptions {
    /// Images per forward pass.
    pub batch: usize,
    /// Score only the first N images (frames).
    pub limit: Option<usize>,
    /// Overlays for the first N images, as PNGs in `overlay_dir`.
    pub overlays: usize,
    pub overlay_dir: PathBuf,
    /// The venv whose spaCy parses the instructions (episodes only).
    pub venv: Option<PathBuf>,
}

/// The protocol a report was made under.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProtocolEntry {
    #[serde(flatten)]
    pub config: DiscoveryConfig,
    /// [`DiscoveryConfig::describe`].
    pub description: String,
    pub method: MethodEntry,
}

/// What an episodes run adds: the robot arm's binding on its own and where the frames came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodesReport {
    /// Does the slot conditioned on "robot arm" cover the arm (`null`: no slot was).
    pub robot_arm_binding_hits: Option<f64>,
    pub robot_arm_conditioned: Option<u64>,
    pub episodes: EpisodesEntry,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodesEntry {
    pub root: String,
    pub camera: String,
    pub frame_stride: usize,
    pub frames: usize,
    /// Each task's conditioning words, in slot order.
    pub nouns: std::collections::BTreeMap<String, Vec<String>>,
}

/// The metrics JSON of `storm discover`: the metric report with the protocol that produced it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DiscoveryReport {
    #[serde(flatten)]
    pub metrics: MetricsReport,
    /// The precision the module ran at.
    pub precision: String,
    pub discovery: ProtocolEntry,
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub episodes: Option<EpisodesReport>,
}

impl DiscoveryReport {
    /// Images (dataset) or frames (episodes) scored.
    pub fn scored(&self) -> usize {
        self.episodes
            .as_ref()
            .map_or(self.metrics.counts.images, |e| e.episodes.frames)
    }

    /// The Markdown table with `name` as its row: the protocol's sentence under a dataset's, the
    /// robot arm's binding hits under an episodes run's.
    pub fn markdown(&self, name: &str) -> String {
        let mut md = self.metrics.markdown(name);
        match &self.episodes {
            None => md = format!("{md}\n{}\n", self.discovery.description),
            Some(e) => {
                if let Some(h) = e.robot_arm_binding_hits {
                    md.push_str(&format!(
                        "\n\"robot arm\" binding hits: {:.1}% of {} frames\n",
                        100.0 * h,
                        e.robot_arm_conditioned.unwrap_or(0)
                    ));
                }
            }
        }
        md
    }
}

/// Score `method`'s masks on `source` under `cfg`, drawing the first `opts.overlays` overlays.
pub fn run(
    source: &Source,
    method: Method,
    cfg: &DiscoveryConfig,
    model: &Discoverer,
    opts: &RunOptions,
) -> Result<DiscoveryReport, DiscoveryError> {
    let mut cfg = cfg.clone();
    let (metrics, episodes) = match source {
        Source::Dataset { format, root, ann } => {
            let ds = Dataset::open(*format, root, ann.as_deref())?;
            (run_dataset(&ds, method, &cfg, model, opts)?, None)
        }
        Source::Episodes {
            root,
            camera,
            frame_stride,
        } => {
            // A method without conditioning binds nothing.
            cfg.condition &= method.conditions();
            let (m, e) = run_episodes(
                root,
                camera.as_deref(),
                *frame_stride,
                method,
                &cfg,
                model,
                opts,
            )?;
            (m, Some(e))
        }
    };
    Ok(DiscoveryReport {
        metrics,
        precision: crate::nn::precision::current().as_str().to_string(),
        discovery: ProtocolEntry {
            description: cfg.describe(),
            config: cfg,
            method: method.entry(),
        },
        episodes,
    })
}

/// The method's soft masks `(B, K, g_h, g_w)` of one batch of `features`: slots initialised by
/// `init` (given, or the dataset's own conditioning, scored into `acc` on the way), or k-means.
enum Init<'a> {
    /// The slots of a labelled dataset, conditioned (and scored) by [`score_batch`].
    Dataset(&'a [&'a ImageRecord], &'a mut MetricAccumulator),
    /// The same words for every image of the batch.
    Words(&'a [String], usize),
}

fn masks_of(
    method: Method,
    model: &Discoverer,
    cfg: &DiscoveryConfig,
    features: &Tensor,
    first_index: usize,
    init: Init,
) -> Result<(Vec<f32>, Vec<usize>), DiscoveryError> {
    let k = model.module.cfg.num_slots;
    Ok(match (method, init) {
        (Method::Slots, Init::Dataset(refs, acc)) => score_batch(
            model.module,
            model.models,
            features,
            refs,
            first_index,
            cfg,
            acc,
            model.device,
        )?,
        (Method::Slots, Init::Words(words, n)) => {
            let init = model
                .models
                .noun_init(&vec![words.to_vec(); n], k, model.device)?;
            predict_masks(model.module, model.models, features, &init, cfg)?
        }
        (Method::Kmeans, init) => {
            let (m, shape) = kmeans_masks(features, model.models.grid, k, cfg.seed, first_index)?;
            if let Init::Dataset(refs, acc) = init {
                score_masks(&m, &shape, refs, None, cfg, acc)?;
            }
            (m, shape)
        }
    })
}

/// An overlay legend with every mask unconditioned (k-means clusters).
fn unconditioned_legend(k: usize) -> SlotLegend {
    SlotLegend {
        nouns: vec![None; k],
        bound: vec![None; k],
    }
}

fn run_dataset(
    ds: &Dataset,
    method: Method,
    cfg: &DiscoveryConfig,
    model: &Discoverer,
    opts: &RunOptions,
) -> Result<MetricsReport, DiscoveryError> {
    let n = opts.limit.map_or(ds.len(), |l| l.min(ds.len()));
    let k = model.module.cfg.num_slots;
    let pre = input_preprocess(model.models, cfg.protocol, model.image_size);
    let mut acc = MetricAccumulator::new(cfg.metric);
    let bar = crate::util::progress::bar(n as u64, "discover");
    let mut ids = Vec::with_capacity(n);
    let mut start = 0;
    while start < n {
        let end = (start + opts.batch.max(1)).min(n);
        let recs: Vec<ImageRecord> = (start..end)
            .map(|i| ds.record(i))
            .collect::<Result<_, _>>()?;
        let refs: Vec<&ImageRecord> = recs.iter().collect();
        let images: Vec<_> = recs.iter().map(|r| &r.image).collect();
        let feats = model
            .models
            .dinov2_features_with(&pre, &images, model.device)?;
        let init = Init::Dataset(&refs, &mut acc);
        let (masks, shape) = masks_of(method, model, cfg, &feats, start, init)?;
        let per = shape[1] * shape[2] * shape[3];
        for (i, rec) in recs.iter().enumerate() {
            let idx = start + i;
            ids.push(rec.id.clone());
            if idx < opts.overlays {
                let legend = match method {
                    Method::Slots => slot_legend(rec, shape[1], cfg, idx),
                    Method::Kmeans => unconditioned_legend(k),
                };
                let img = overlay(
                    &rec.image,
                    &rec.masks,
                    &legend,
                    &masks[i * per..(i + 1) * per],
                    shape[1],
                    (shape[2], shape[3]),
                    224,
                    model.device,
                )?;
                save_overlay(&opts.overlay_dir, idx, &rec.id, &img)?;
            }
        }
        bar.inc((end - start) as u64);
        start = end;
    }
    bar.finish_and_clear();
    let mut report = MetricsReport::new(&acc);
    report.per_image.image_id = Some(ids);
    Ok(report)
}

/// Every `frame_stride`-th frame of each episode, its slots conditioned on the episode
/// instruction's nouns + "robot arm" (at most K; "robot arm" always kept), each noun bound to the
/// entity it names for binding hits. The robot arm's binding is also scored alone: does the slot
/// conditioned on "robot arm" cover the arm?
fn run_episodes(
    root: &Path,
    camera: Option<&str>,
    frame_stride: usize,
    method: Method,
    cfg: &DiscoveryConfig,
    model: &Discoverer,
    opts: &RunOptions,
) -> Result<(MetricsReport, EpisodesReport), DiscoveryError> {
    use crate::envs::nouns::{nouns, ROBOT};
    let store = EpisodeStore::open(root)?;
    if store.info.masks.is_none() {
        return Err(input(
            root,
            "the episodes were recorded without instance masks; collect them with `storm collect --masks`",
        ));
    }
    let camera = camera.map_or_else(|| store.info.cameras[0].clone(), str::to_string);
    if !store.info.cameras.contains(&camera) {
        return Err(input(
            root,
            format!(
                "no camera `{camera}`; it has {}",
                store.info.cameras.join(", ")
            ),
        ));
    }
    crate::envs::python::start(opts.venv.as_deref())?;
    let k = model.module.cfg.num_slots;
    let pre = input_preprocess(model.models, cfg.protocol, model.image_size);
    let mut acc = MetricAccumulator::new(cfg.metric);
    let mut acc_robot = MetricAccumulator::new(cfg.metric);
    let limit = opts.limit.unwrap_or(usize::MAX);
    let mut scored = 0usize;
    let mut ids = Vec::new();
    let mut conditioning = std::collections::BTreeMap::new();
    for i in 0..store.len() {
        if scored >= limit {
            break;
        }
        let path = store.path(i).expect("index in range");
        let entities = read_mask_entities(&path)?
            .ok_or_else(|| input(&path, "no entity table (storm.masks) in the header"))?;
        let ep = store.load(i)?;
        let mut words = if cfg.condition {
            nouns(&ep.meta.instruction)?
        } else {
            Vec::new()
        };
        if words.len() > k {
            // Keep the first K-1 nouns of the instruction and the robot arm, always last.
            words.truncate(k - 1);
            words.push(ROBOT.to_string());
        }
        conditioning.insert(ep.meta.task.clone(), words.clone());
        let mut recs = episode_records(&ep, &entities, &camera, frame_stride)?;
        recs.truncate(limit - scored);
        for chunk in recs.chunks(opts.batch.max(1)) {
            let refs: Vec<&ImageRecord> = chunk.iter().collect();
            let images: Vec<_> = chunk.iter().map(|r| &r.image).collect();
            let feats = model
                .models
                .dinov2_features_with(&pre, &images, model.device)?;
            let init = Init::Words(&words, chunk.len());
            let (masks, shape) = masks_of(method, model, cfg, &feats, scored, init)?;
            let selected: Vec<Vec<i64>> = chunk
                .iter()
                .map(|r| {
                    let mut s = bind_nouns(&words, &r.names);
                    s.resize(k, -1);
                    s
                })
                .collect();
            // Only the robot arm's slot keeps its binding.
            let robot: Vec<Vec<i64>> = selected
                .iter()
                .map(|s| {
                    s.iter()
                        .enumerate()
                        .map(|(j, &v)| {
                            if words.get(j).map(String::as_str) == Some(ROBOT) {
                                v
                            } else {
                                -1
                            }
                        })
                        .collect()
                })
                .collect();
            let sel = cfg.condition.then_some(selected.as_slice());
            score_masks(&masks, &shape, &refs, sel, cfg, &mut acc)?;
            let sel = cfg.condition.then_some(robot.as_slice());
            score_masks(&masks, &shape, &refs, sel, cfg, &mut acc_robot)?;
            let per = shape[1] * shape[2] * shape[3];
            for (j, rec) in chunk.iter().enumerate() {
                let idx = scored + j;
                if idx < opts.overlays {
                    // The legend as the slots were conditioned: noun j on slot j, bound to the
                    // entity it names.
                    let legend = SlotLegend {
                        nouns: (0..k).map(|i| words.get(i).cloned()).collect(),
                        bound: (0..k)
                            .map(|i| usize::try_from(selected[j][i]).ok())
                            .collect(),
                    };
                    let img = overlay(
                        &rec.image,
                        &rec.masks,
                        &legend,
                        &masks[j * per..(j + 1) * per],
                        shape[1],
                        (shape[2], shape[3]),
                        rec.image.height.min(224),
                        model.device,
                    )?;
                    save_overlay(&opts.overlay_dir, idx, &rec.id, &img)?;
                }
            }
            ids.extend(chunk.iter().map(|r| r.id.clone()));
            scored += chunk.len();
        }
    }
    if scored == 0 {
        return Err(input(root, "no frames to score"));
    }
    let mut report = MetricsReport::new(&acc);
    // Frame ids (`task/ep<slot>/t<frame>`), so that spreads can be taken per episode.
    report.per_image.image_id = Some(ids);
    let robot = MetricsReport::new(&acc_robot);
    let episodes = EpisodesReport {
        robot_arm_binding_hits: robot.binding_hits,
        robot_arm_conditioned: robot.counts.conditioned_slots,
        episodes: EpisodesEntry {
            root: root.display().to_string(),
            camera,
            frame_stride,
            frames: scored,
            nouns: conditioning,
        },
    };
    Ok((report, episodes))
}
