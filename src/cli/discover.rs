//! `storm discover`: object discovery with a trained module on COCO, VOC or VG-COCO, scored as
//! the published tables are (FG-ARI, mBO^i, mBO^c, CorLoc, and binding hits where slots are
//! conditioned), with a Markdown table and PNG overlays; or on the policy's own frames
//! (`--dataset episodes`, collected with `storm collect --masks`), conditioned on the
//! instruction's nouns + "robot arm" as the policy is, with the robot arm's binding on its own.
//! `--method kmeans` scores the k-means baseline on the same features instead of the slots.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use candle_core::Device;

use crate::data::episodes::{episode_records, read_mask_entities, EpisodeStore};
use crate::data::{Dataset, Format, ImageRecord};
use crate::eval::discovery::{
    bind_nouns, input_preprocess, overlay, predict_masks, save_overlay, score_batch, score_masks,
    slot_legend, DiscoveryConfig, MaskSource, Protocol, SlotLegend,
};
use crate::eval::kmeans::{kmeans_masks, MAX_ITERS};
use crate::eval::{MetricAccumulator, MetricConfig, MetricsReport};
use crate::pipeline::{load_module, BackboneOverrides, FrozenModels};
use crate::slots::StormModule;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum DatasetArg {
    Coco,
    Voc,
    Vgcoco,
    /// A `storm collect --masks` dataset: its frames and their simulator instance masks.
    Episodes,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MethodArg {
    /// The module's slots.
    Slots,
    /// Per-image k-means of the module's frozen DINOv2 tokens, K = its slot count, seeded
    /// (`--seed`); no conditioning, so no binding hits.
    Kmeans,
    /// SAM's automatic masks (`--sam-model`, segment-anything's default generator); no
    /// conditioning, so no binding hits; `--checkpoint` is not needed.
    Sam,
}

impl MethodArg {
    fn name(self, checkpoint: &Path, k: usize) -> String {
        match self {
            Self::Slots => format!("STORM ({})", checkpoint.display()),
            Self::Kmeans => format!("k-means, K = {k} ({} features)", checkpoint.display()),
            Self::Sam => "SAM".into(),
        }
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum MasksArg {
    Decoder,
    SlotAttention,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ProtocolArg {
    CenterCrop,
    Full,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PresetArg {
    Paper,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A `storm pretrain` run folder (module.safetensors + module.json).
    #[arg(long, required_unless_present = "sam_model")]
    pub checkpoint: Option<PathBuf>,
    /// The SAM checkpoint of `--method sam` (SamModel layout or a hub id such as
    /// facebook/sam-vit-base).
    #[arg(long)]
    pub sam_model: Option<String>,
    /// The dataset's layout under --root.
    #[arg(long, value_enum)]
    pub dataset: DatasetArg,
    /// Dataset folder (COCO: images + instances JSON; VOC: VOC2012 layout; VG-COCO: shards).
    #[arg(long)]
    pub root: PathBuf,
    /// COCO annotation file or VOC image-set list (defaults under --root).
    #[arg(long)]
    pub ann: Option<PathBuf>,
    /// Metrics JSON; the Markdown table goes next to it (`.md`), overlays into `<stem>-overlays/`.
    #[arg(long)]
    pub out: PathBuf,
    /// `paper`: the paper's Table I protocol (slot-attention masks resized to the original
    /// image size), i.e. `--masks slot-attention --protocol full`.
    #[arg(long, value_enum, conflicts_with_all = ["masks", "protocol"])]
    pub preset: Option<PresetArg>,
    /// What makes the masks: the module's slots, or k-means of its backbone's features.
    #[arg(long, value_enum, default_value = "slots")]
    pub method: MethodArg,
    /// Which masks are scored (default: decoder, what DINOSAUR and CTRL-O report).
    #[arg(long, value_enum)]
    pub masks: Option<MasksArg>,
    /// Evaluation grid (default: center-crop, OCLF's).
    #[arg(long, value_enum)]
    pub protocol: Option<ProtocolArg>,
    /// GT resolution of the centre-crop protocol.
    #[arg(long, default_value_t = 320)]
    pub gt_size: usize,
    /// Leave every slot free even where the dataset names its objects.
    #[arg(long)]
    pub unconditioned: bool,
    /// FG-ARI only over images with at least this many objects (CTRL-O: 2; default: all, as OCLF).
    #[arg(long, default_value_t = 0)]
    pub ari_min_objects: usize,
    /// Images per forward pass.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Overlays for the first N images.
    #[arg(long, default_value_t = 8)]
    pub overlays: usize,
    /// Score only the first N images.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Seed of the slot noise and of the noun choice when an image names more objects than slots.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episodes: every N-th frame of each episode is scored.
    #[arg(long, default_value_t = 10)]
    pub frame_stride: usize,
    /// Episodes: the camera (default: the dataset's first).
    #[arg(long)]
    pub camera: Option<String>,
    #[command(flatten)]
    pub backbones: BackboneArgs,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
    /// The venv whose spaCy parses the instructions (`--dataset episodes`).
    #[command(flatten)]
    pub python: super::PythonArgs,
}

/// Where the backbones of a trained module or policy are now, when they moved since training
/// (checked against the fingerprints recorded at training time).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct BackboneArgs {
    /// DINOv2 checkpoint to use instead of the one recorded with the run.
    #[arg(long)]
    pub dinov2: Option<String>,
    /// CLIP checkpoint to use instead of the one recorded with the run.
    #[arg(long)]
    pub clip: Option<String>,
    /// tokenizer.json (or its folder) to use instead of the recorded one.
    #[arg(long)]
    pub tokenizer: Option<String>,
}

impl BackboneArgs {
    pub fn overrides(&self) -> BackboneOverrides {
        BackboneOverrides {
            dinov2: self.dinov2.clone(),
            clip: self.clip.clone(),
            tokenizer: self.tokenizer.clone(),
        }
    }
}

pub(super) fn discovery_config(args: &Args) -> DiscoveryConfig {
    let base = match args.preset {
        Some(PresetArg::Paper) => DiscoveryConfig::paper(),
        None => DiscoveryConfig::default(),
    };
    DiscoveryConfig {
        masks: match args.masks {
            Some(MasksArg::Decoder) => MaskSource::Decoder,
            Some(MasksArg::SlotAttention) => MaskSource::SlotAttention,
            None => base.masks,
        },
        protocol: match args.protocol {
            Some(ProtocolArg::CenterCrop) => Protocol::CenterCrop,
            Some(ProtocolArg::Full) => Protocol::Full,
            None => base.protocol,
        },
        gt_size: args.gt_size,
        condition: !args.unconditioned,
        seed: args.seed,
        metric: MetricConfig {
            ari_min_objects: args.ari_min_objects,
            ..MetricConfig::default()
        },
    }
}

pub fn run(args: Args, device: &Device, venv: Option<&Path>) -> Result<()> {
    let checkpoint = match (args.method, &args.sam_model, &args.checkpoint) {
        (MethodArg::Sam, Some(sam), _) => return super::segment::discover(&args, sam, device),
        (MethodArg::Sam, None, _) => bail!("--method sam needs --sam-model"),
        (_, _, Some(c)) => c.clone(),
        (_, _, None) => bail!("--checkpoint is needed for --method slots and kmeans"),
    };
    let (module, _map, info) = load_module(&checkpoint, device).map_err(|e| anyhow!("{e}"))?;
    let models = FrozenModels::load_for(&info, &args.backbones.overrides(), device)
        .map_err(|e| anyhow!("{e}"))?;
    let format = match args.dataset {
        DatasetArg::Coco => Format::Coco,
        DatasetArg::Voc => Format::Voc,
        DatasetArg::Vgcoco => Format::VgCoco,
        DatasetArg::Episodes => {
            return run_episodes(
                &args,
                &checkpoint,
                &module,
                &models,
                info.models.image_size,
                device,
                venv,
            )
        }
    };
    let ds = Dataset::open(format, &args.root, args.ann.as_deref())?;
    let n = args.limit.map_or(ds.len(), |l| l.min(ds.len()));
    let cfg = discovery_config(&args);
    let k = module.cfg.num_slots;
    let pre = input_preprocess(&models, cfg.protocol, info.models.image_size);
    let mut acc = MetricAccumulator::new(cfg.metric);
    let stem = args.out.with_extension("");
    let overlay_dir = PathBuf::from(format!("{}-overlays", stem.display()));
    let bar = crate::util::progress::bar(n as u64, "discover");
    let mut ids = Vec::with_capacity(n);
    let mut start = 0;
    while start < n {
        let end = (start + args.batch.max(1)).min(n);
        let recs: Vec<ImageRecord> = (start..end)
            .map(|i| ds.record(i))
            .collect::<Result<_, _>>()?;
        let refs: Vec<&ImageRecord> = recs.iter().collect();
        let images: Vec<_> = recs.iter().map(|r| &r.image).collect();
        let feats = models
            .dinov2_features_with(&pre, &images, device)
            .map_err(|e| anyhow!("{e}"))?;
        let (masks, shape) = match args.method {
            MethodArg::Slots => score_batch(
                &module, &models, &feats, &refs, start, &cfg, &mut acc, device,
            )
            .map_err(|e| anyhow!("{e}"))?,
            MethodArg::Kmeans => {
                let (m, shape) = kmeans_masks(&feats, models.grid, k, cfg.seed, start)?;
                score_masks(&m, &shape, &refs, None, &cfg, &mut acc).map_err(|e| anyhow!("{e}"))?;
                (m, shape)
            }
            MethodArg::Sam => unreachable!("--method sam returns at the top of run"),
        };
        let per = shape[1] * shape[2] * shape[3];
        for (i, rec) in recs.iter().enumerate() {
            let idx = start + i;
            ids.push(rec.id.clone());
            if idx < args.overlays {
                let legend = match args.method {
                    MethodArg::Slots => slot_legend(rec, shape[1], &cfg, idx),
                    MethodArg::Kmeans => unconditioned_legend(k),
                    MethodArg::Sam => unreachable!("--method sam returns at the top of run"),
                };
                let img = overlay(
                    &rec.image,
                    &rec.masks,
                    &legend,
                    &masks[i * per..(i + 1) * per],
                    shape[1],
                    (shape[2], shape[3]),
                    224,
                    device,
                )
                .map_err(|e| anyhow!("{e}"))?;
                save_overlay(&overlay_dir, idx, &rec.id, &img).map_err(|e| anyhow!("{e}"))?;
            }
        }
        bar.inc((end - start) as u64);
        start = end;
    }
    bar.finish_and_clear();
    let mut report = MetricsReport::new(&acc);
    report.per_image.image_id = Some(ids);
    // The metrics JSON with the discovery protocol that produced it.
    let mut json = serde_json::to_value(&report)?;
    json["discovery"] = serde_json::to_value(&cfg)?;
    json["precision"] = serde_json::json!(crate::nn::precision::current().as_str());
    json["discovery"]["description"] = cfg.describe().into();
    json["discovery"]["method"] = method_json(args.method);
    crate::util::fs::atomic_write(&args.out, serde_json::to_string_pretty(&json)?.as_bytes())?;
    let name = args.method.name(&checkpoint, k);
    let md = format!("{}\n{}\n", report.markdown(&name), cfg.describe());
    crate::util::fs::atomic_write(&stem.with_extension("md"), md.as_bytes())?;
    print!("{md}");
    println!(
        "wrote {} ({} images), overlays in {}",
        args.out.display(),
        n,
        overlay_dir.display()
    );
    Ok(())
}

/// The method's entry in the metrics JSON.
fn method_json(m: MethodArg) -> serde_json::Value {
    match m {
        MethodArg::Slots => serde_json::json!("slots"),
        MethodArg::Kmeans => {
            serde_json::json!({"kmeans": {"init": "k-means++", "max_iters": MAX_ITERS}})
        }
        MethodArg::Sam => serde_json::json!("sam"),
    }
}

/// An overlay legend with every mask unconditioned (k-means clusters).
fn unconditioned_legend(k: usize) -> SlotLegend {
    SlotLegend {
        nouns: vec![None; k],
        bound: vec![None; k],
    }
}

/// `--dataset episodes`: every `--frame-stride`-th frame of each episode, its slots conditioned on
/// the episode instruction's nouns + "robot arm" (at most K; "robot arm" always kept), each noun
/// bound to the entity it names for binding hits. The robot arm's binding is also scored alone
/// (`robot_arm_binding_hits`): does the slot conditioned on "robot arm" cover the arm?
fn run_episodes(
    args: &Args,
    checkpoint: &Path,
    module: &StormModule,
    models: &FrozenModels,
    image_size: usize,
    device: &Device,
    venv: Option<&Path>,
) -> Result<()> {
    use crate::envs::nouns::{nouns, ROBOT};
    let store = EpisodeStore::open(&args.root)?;
    if store.info.masks.is_none() {
        bail!(
            "{}: the episodes were recorded without instance masks; collect them with `storm collect --masks`",
            args.root.display()
        );
    }
    let camera = args
        .camera
        .clone()
        .unwrap_or_else(|| store.info.cameras[0].clone());
    if !store.info.cameras.contains(&camera) {
        bail!(
            "{}: no camera `{camera}`; it has {}",
            args.root.display(),
            store.info.cameras.join(", ")
        );
    }
    crate::envs::python::start(venv)?;
    let mut cfg = discovery_config(args);
    // k-means has no conditioning: nothing binds.
    cfg.condition &= args.method == MethodArg::Slots;
    let k = module.cfg.num_slots;
    let pre = input_preprocess(models, cfg.protocol, image_size);
    let mut acc = MetricAccumulator::new(cfg.metric);
    let mut acc_robot = MetricAccumulator::new(cfg.metric);
    let stem = args.out.with_extension("");
    let overlay_dir = PathBuf::from(format!("{}-overlays", stem.display()));
    let limit = args.limit.unwrap_or(usize::MAX);
    let mut scored = 0usize;
    let mut ids = Vec::new();
    let mut conditioning = serde_json::Map::new();
    for i in 0..store.len() {
        if scored >= limit {
            break;
        }
        let path = store.path(i).expect("index in range");
        let entities = read_mask_entities(&path)?.ok_or_else(|| {
            anyhow!(
                "{}: no entity table (storm.masks) in the header",
                path.display()
            )
        })?;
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
        conditioning.insert(ep.meta.task.clone(), serde_json::json!(words));
        let mut recs = episode_records(&ep, &entities, &camera, args.frame_stride)?;
        recs.truncate(limit - scored);
        for chunk in recs.chunks(args.batch.max(1)) {
            let refs: Vec<&ImageRecord> = chunk.iter().collect();
            let images: Vec<_> = chunk.iter().map(|r| &r.image).collect();
            let feats = models
                .dinov2_features_with(&pre, &images, device)
                .map_err(|e| anyhow!("{e}"))?;
            let (masks, shape) = match args.method {
                MethodArg::Slots => {
                    let init = models
                        .noun_init(&vec![words.clone(); chunk.len()], k, device)
                        .map_err(|e| anyhow!("{e}"))?;
                    predict_masks(module, models, &feats, &init, &cfg)
                        .map_err(|e| anyhow!("{e}"))?
                }
                MethodArg::Kmeans => kmeans_masks(&feats, models.grid, k, cfg.seed, scored)?,
                MethodArg::Sam => unreachable!("--method sam returns at the top of run"),
            };
            let selected: Vec<Vec<i64>> = chunk
                .iter()
                .map(|r| {
                    let mut s = bind_nouns(&words, &r.names);
                    s.resize(k, -1);
                    s
                })
                .collect();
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
            score_masks(&masks, &shape, &refs, sel, &cfg, &mut acc).map_err(|e| anyhow!("{e}"))?;
            let sel = cfg.condition.then_some(robot.as_slice());
            score_masks(&masks, &shape, &refs, sel, &cfg, &mut acc_robot)
                .map_err(|e| anyhow!("{e}"))?;
            let per = shape[1] * shape[2] * shape[3];
            for (j, rec) in chunk.iter().enumerate() {
                let idx = scored + j;
                if idx < args.overlays {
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
                        device,
                    )
                    .map_err(|e| anyhow!("{e}"))?;
                    save_overlay(&overlay_dir, idx, &rec.id, &img).map_err(|e| anyhow!("{e}"))?;
                }
            }
            ids.extend(chunk.iter().map(|r| r.id.clone()));
            scored += chunk.len();
        }
    }
    if scored == 0 {
        bail!("{}: no frames to score", args.root.display());
    }
    let mut report = MetricsReport::new(&acc);
    // Frame ids (`task/ep<slot>/t<frame>`), so that spreads can be taken per episode.
    report.per_image.image_id = Some(ids);
    let robot = MetricsReport::new(&acc_robot);
    let mut json = serde_json::to_value(&report)?;
    json["robot_arm_binding_hits"] = serde_json::json!(robot.binding_hits);
    json["precision"] = serde_json::json!(crate::nn::precision::current().as_str());
    json["robot_arm_conditioned"] = serde_json::json!(robot.counts.conditioned_slots);
    json["episodes"] = serde_json::json!({
        "root": args.root.display().to_string(),
        "camera": camera,
        "frame_stride": args.frame_stride,
        "frames": scored,
        "nouns": conditioning,
    });
    json["discovery"] = serde_json::json!({
        "description": cfg.describe(),
        "method": method_json(args.method),
    });
    crate::util::fs::atomic_write(&args.out, serde_json::to_string_pretty(&json)?.as_bytes())?;
    let name = args.method.name(checkpoint, k);
    let mut md = report.markdown(&name);
    if let Some(h) = robot.binding_hits {
        md.push_str(&format!(
            "\n\"robot arm\" binding hits: {:.1}% of {} frames\n",
            100.0 * h,
            robot.counts.conditioned_slots.unwrap_or(0)
        ));
    }
    crate::util::fs::atomic_write(&stem.with_extension("md"), md.as_bytes())?;
    print!("{md}");
    println!(
        "wrote {} ({scored} frames), overlays in {}",
        args.out.display(),
        overlay_dir.display()
    );
    Ok(())
}
