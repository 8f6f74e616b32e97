//! `storm discover`: object discovery with a trained module on COCO, VOC or VG-COCO, scored as
//! the published tables are (FG-ARI, mBO^i, mBO^c, CorLoc, and binding hits where slots are
//! conditioned), with a Markdown table and PNG overlays; or on the policy's own frames
//! (`--dataset episodes`, collected with `storm collect --masks`), conditioned on the
//! instruction's nouns + "robot arm" as the policy is, with the robot arm's binding on its own.
//! `--method kmeans` scores the k-means baseline on the same features instead of the slots.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use candle_core::Device;

use crate::data::Format;
use crate::eval::discovery::{
    self, Discoverer, DiscoveryConfig, MaskSource, Method, Protocol, RunOptions, Source,
};
use crate::eval::MetricConfig;
use crate::pipeline::{load_module, BackboneOverrides, FrozenModels};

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
    let dataset = |format| Source::Dataset {
        format,
        root: args.root.clone(),
        ann: args.ann.clone(),
    };
    let source = match args.dataset {
        DatasetArg::Coco => dataset(Format::Coco),
        DatasetArg::Voc => dataset(Format::Voc),
        DatasetArg::Vgcoco => dataset(Format::VgCoco),
        DatasetArg::Episodes => Source::Episodes {
            root: args.root.clone(),
            camera: args.camera.clone(),
            frame_stride: args.frame_stride,
        },
    };
    let method = match args.method {
        MethodArg::Slots => Method::Slots,
        MethodArg::Kmeans => Method::Kmeans,
        MethodArg::Sam => unreachable!("--method sam returned above"),
    };
    let stem = args.out.with_extension("");
    let opts = RunOptions {
        batch: args.batch,
        limit: args.limit,
        overlays: args.overlays,
        overlay_dir: PathBuf::from(format!("{}-overlays", stem.display())),
        venv: venv.map(Path::to_path_buf),
    };
    let model = Discoverer {
        module: &module,
        models: &models,
        image_size: info.models.image_size,
        device,
    };
    let report = discovery::run(&source, method, &discovery_config(&args), &model, &opts)?;
    crate::util::fs::atomic_write(&args.out, serde_json::to_string_pretty(&report)?.as_bytes())?;
    let md = report.markdown(&method.row_name(&checkpoint, module.cfg.num_slots));
    crate::util::fs::atomic_write(&stem.with_extension("md"), md.as_bytes())?;
    print!("{md}");
    let unit = if report.episodes.is_some() {
        "frames"
    } else {
        "images"
    };
    println!(
        "wrote {} ({} {unit}), overlays in {}",
        args.out.display(),
        report.scored(),
        opts.overlay_dir.display()
    );
    Ok(())
}
