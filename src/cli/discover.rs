//! `storm discover`: object discovery with a trained module on COCO, VOC or VG-COCO, scored as
//! the published tables are (FG-ARI, mBO^i, mBO^c, CorLoc, and binding hits where slots are
//! conditioned), with a Markdown table and PNG overlays.

use std::path::PathBuf;

use anyhow::{anyhow, Result};
use candle_core::Device;

use crate::data::{Dataset, Format, ImageRecord};
use crate::eval::discovery::{
    input_preprocess, overlay, save_overlay, score_batch, DiscoveryConfig, MaskSource, Protocol,
};
use crate::eval::{MetricAccumulator, MetricConfig, MetricsReport};
use crate::pipeline::{load_module, BackboneOverrides, FrozenModels};

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum DatasetArg {
    Coco,
    Voc,
    Vgcoco,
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

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A `storm pretrain` run folder (module.safetensors + module.json).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long, value_enum)]
    pub dataset: DatasetArg,
    #[arg(long)]
    pub root: PathBuf,
    /// COCO annotation file or VOC image-set list (defaults under --root).
    #[arg(long)]
    pub ann: Option<PathBuf>,
    /// Metrics JSON; the Markdown table goes next to it (`.md`), overlays into `<stem>-overlays/`.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "decoder")]
    pub masks: MasksArg,
    #[arg(long, value_enum, default_value = "center-crop")]
    pub protocol: ProtocolArg,
    /// GT resolution of the centre-crop protocol.
    #[arg(long, default_value_t = 320)]
    pub gt_size: usize,
    /// Leave every slot free even where the dataset names its objects.
    #[arg(long)]
    pub unconditioned: bool,
    /// FG-ARI only over images with at least this many objects (CTRL-O: 2; default: all, as OCLF).
    #[arg(long, default_value_t = 0)]
    pub ari_min_objects: usize,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Overlays for the first N images.
    #[arg(long, default_value_t = 8)]
    pub overlays: usize,
    /// Score only the first N images.
    #[arg(long)]
    pub limit: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub backbones: BackboneArgs,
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

pub fn run(args: Args, device: &Device) -> Result<()> {
    let (module, _map, info) = load_module(&args.checkpoint, device).map_err(|e| anyhow!("{e}"))?;
    let models = FrozenModels::load_for(&info, &args.backbones.overrides(), device)
        .map_err(|e| anyhow!("{e}"))?;
    let format = match args.dataset {
        DatasetArg::Coco => Format::Coco,
        DatasetArg::Voc => Format::Voc,
        DatasetArg::Vgcoco => Format::VgCoco,
    };
    let ds = Dataset::open(format, &args.root, args.ann.as_deref())?;
    let n = args.limit.map_or(ds.len(), |l| l.min(ds.len()));
    let cfg = DiscoveryConfig {
        masks: match args.masks {
            MasksArg::Decoder => MaskSource::Decoder,
            MasksArg::SlotAttention => MaskSource::SlotAttention,
        },
        protocol: match args.protocol {
            ProtocolArg::CenterCrop => Protocol::CenterCrop,
            ProtocolArg::Full => Protocol::Full,
        },
        gt_size: args.gt_size,
        condition: !args.unconditioned,
        seed: args.seed,
        metric: MetricConfig {
            ari_min_objects: args.ari_min_objects,
            ..MetricConfig::default()
        },
    };
    let pre = input_preprocess(&models, cfg.protocol, info.models.image_size);
    let mut acc = MetricAccumulator::new(cfg.metric);
    let stem = args.out.with_extension("");
    let overlay_dir = PathBuf::from(format!("{}-overlays", stem.display()));
    let bar = crate::util::progress::bar(n as u64, "discover");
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
        let (masks, shape) = score_batch(
            &module, &models, &feats, &refs, start, &cfg, &mut acc, device,
        )
        .map_err(|e| anyhow!("{e}"))?;
        let per = shape[1] * shape[2] * shape[3];
        for (i, rec) in recs.iter().enumerate() {
            let idx = start + i;
            if idx < args.overlays {
                let img = overlay(
                    &rec.image,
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
    let report = MetricsReport::new(&acc);
    report.write_json(&args.out)?;
    let name = format!("STORM ({})", args.checkpoint.display());
    let md = report.markdown(&name);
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
