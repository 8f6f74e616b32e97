//! `storm segment`: SAM's automatic masks of one image (segment-anything's
//! `SamAutomaticMaskGenerator`), written as a safetensors file with an overlay PNG next to it.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::{DType, Device, Tensor};

use crate::backbones::sam::amg::{self, AmgConfig};
use crate::backbones::sam::Sam;
use crate::backbones::Weights;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// SAM checkpoint (`SamModel` layout): a directory, a .safetensors file, or a hub id such as
    /// facebook/sam-vit-base in the local Hugging Face cache.
    #[arg(long)]
    pub model: String,
    /// The image (PNG/JPEG).
    #[arg(long)]
    pub input: PathBuf,
    /// Output .safetensors: `masks` (K×H×W u8), `predicted_iou`, `stability_score` (K),
    /// `boxes` (K×4, x0 y0 x1 y1 inclusive), `points` (K×2, the prompt of each mask).
    #[arg(long)]
    pub out: PathBuf,
    /// Overlay PNG [default: the output path with .png].
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Grid points per side (points_per_side²  prompts).
    #[arg(long, default_value_t = AmgConfig::default().points_per_side)]
    pub points_per_side: usize,
    /// Prompts per decoder call.
    #[arg(long, default_value_t = AmgConfig::default().points_per_batch)]
    pub points_per_batch: usize,
    /// Keep masks whose predicted IoU is above this.
    #[arg(long, default_value_t = AmgConfig::default().pred_iou_thresh)]
    pub pred_iou_thresh: f32,
    /// Keep masks whose stability score is at least this.
    #[arg(long, default_value_t = AmgConfig::default().stability_score_thresh)]
    pub stability_score_thresh: f32,
    /// Logit offset of the stability score.
    #[arg(long, default_value_t = AmgConfig::default().stability_score_offset)]
    pub stability_score_offset: f32,
    /// Box IoU above which NMS drops the lower-scored mask.
    #[arg(long, default_value_t = AmgConfig::default().box_nms_thresh)]
    pub box_nms_thresh: f32,
    /// Remove islands and fill holes smaller than this many pixels (0: off).
    #[arg(long, default_value_t = AmgConfig::default().min_mask_region_area)]
    pub min_mask_region_area: usize,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

impl Args {
    fn amg(&self) -> AmgConfig {
        AmgConfig {
            points_per_side: self.points_per_side,
            points_per_batch: self.points_per_batch,
            pred_iou_thresh: self.pred_iou_thresh,
            stability_score_thresh: self.stability_score_thresh,
            stability_score_offset: self.stability_score_offset,
            box_nms_thresh: self.box_nms_thresh,
            mask_threshold: 0.0,
            min_mask_region_area: self.min_mask_region_area,
        }
    }
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let cfg = args.amg();
    let weights = Weights::resolve(&args.model)?;
    let sam = Sam::load(&weights, DType::F32, device)?;
    let image = crate::data::image::load(&args.input)?;
    let (h, w) = (image.height, image.width);
    let pixels = crate::backbones::sam::preprocess(&image.data, h, w, sam.image_size(), device)?
        .unsqueeze(0)?;
    let emb = sam.image_embeddings(&pixels)?;
    let masks = amg::generate(&sam, &emb, (h, w), &cfg)?;
    let k = masks.len();
    let cpu = Device::Cpu;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    let px: Vec<u8> = masks
        .iter()
        .flat_map(|m| m.mask.iter().map(|&v| u8::from(v)))
        .collect();
    out.insert("masks".into(), Tensor::from_vec(px, (k, h, w), &cpu)?);
    let col = |f: &dyn Fn(&amg::GeneratedMask) -> Vec<f32>, n: usize| -> Result<Tensor> {
        let v: Vec<f32> = masks.iter().flat_map(f).collect();
        Ok(Tensor::from_vec(v, (k, n), &cpu)?)
    };
    out.insert(
        "predicted_iou".into(),
        col(&|m| vec![m.predicted_iou], 1)?.reshape(k)?,
    );
    out.insert(
        "stability_score".into(),
        col(&|m| vec![m.stability_score], 1)?.reshape(k)?,
    );
    out.insert("boxes".into(), col(&|m| m.bbox.to_vec(), 4)?);
    out.insert("points".into(), col(&|m| m.point.to_vec(), 2)?);
    crate::util::fs::save_safetensors(&args.out, &out)?;
    let overlay_path = args
        .overlay
        .clone()
        .unwrap_or_else(|| args.out.with_extension("png"));
    crate::data::image::save_png(
        &overlay_path,
        &crate::eval::segment::overlay(&image, &masks),
    )
    .with_context(|| format!("writing {}", overlay_path.display()))?;
    println!(
        "wrote {}: {k} masks of {h}x{w} ({} prompts, thresholds iou {} stability {}), overlay {}",
        args.out.display(),
        cfg.points_per_side * cfg.points_per_side,
        cfg.pred_iou_thresh,
        cfg.stability_score_thresh,
        overlay_path.display()
    );
    Ok(())
}

/// `storm discover --method sam --sam-model M`: SAM's automatic masks of every image (or every
/// `--frame-stride`-th episode frame) scored with the discovery metrics against the dataset's
/// ground truth, as the slot modules are; the metrics JSON, its Markdown table and overlays are
/// written as `discover` writes them. SAM's masks are not conditioned on nouns: no binding hits.
pub fn discover(args: &super::discover::Args, sam_model: &str, device: &Device) -> Result<()> {
    use super::discover::DatasetArg;
    use crate::data::episodes::{episode_records, read_mask_entities, EpisodeStore};
    use crate::data::{Dataset, Format, ImageRecord};
    use crate::eval::{MetricAccumulator, MetricsReport};

    let weights = Weights::resolve(sam_model)?;
    let sam = Sam::load(&weights, DType::F32, device)?;
    let mut cfg = super::discover::discovery_config(args);
    cfg.condition = false;
    let amg_cfg = AmgConfig::default();
    let limit = args.limit.unwrap_or(usize::MAX);
    let records: Box<dyn Iterator<Item = Result<ImageRecord>>> = match args.dataset {
        DatasetArg::Episodes => {
            let store = EpisodeStore::open(&args.root)?;
            let camera = args
                .camera
                .clone()
                .unwrap_or_else(|| store.info.cameras[0].clone());
            let stride = args.frame_stride;
            Box::new((0..store.len()).flat_map(move |i| {
                let one = || -> Result<Vec<ImageRecord>> {
                    let path = store.path(i).expect("index in range");
                    let entities = read_mask_entities(&path)?.with_context(|| {
                        format!(
                            "{}: no entity table (storm.masks) in the header",
                            path.display()
                        )
                    })?;
                    Ok(episode_records(
                        &store.load(i)?,
                        &entities,
                        &camera,
                        stride,
                    )?)
                };
                match one() {
                    Ok(v) => v.into_iter().map(Ok).collect::<Vec<_>>(),
                    Err(e) => vec![Err(e)],
                }
            }))
        }
        d => {
            let format = match d {
                DatasetArg::Coco => Format::Coco,
                DatasetArg::Voc => Format::Voc,
                _ => Format::VgCoco,
            };
            let ds = Dataset::open(format, &args.root, args.ann.as_deref())?;
            Box::new((0..ds.len()).map(move |i| Ok(ds.record(i)?)))
        }
    };
    let mut acc = MetricAccumulator::new(cfg.metric);
    let stem = args.out.with_extension("");
    let overlay_dir = PathBuf::from(format!("{}-overlays", stem.display()));
    let mut ids = Vec::new();
    for (idx, rec) in records.take(limit).enumerate() {
        let rec = rec?;
        let (h, w) = (rec.image.height, rec.image.width);
        let px =
            crate::backbones::sam::preprocess(&rec.image.data, h, w, sam.image_size(), device)?
                .unsqueeze(0)?;
        let masks = amg::generate(&sam, &sam.image_embeddings(&px)?, (h, w), &amg_cfg)?;
        crate::eval::segment::score_generated(&masks, (h, w), &rec, &cfg, &mut acc)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if idx < args.overlays {
            let img = crate::eval::segment::overlay(&rec.image, &masks);
            crate::eval::discovery::save_overlay(&overlay_dir, idx, &rec.id, &img)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        ids.push(rec.id);
    }
    let mut report = MetricsReport::new(&acc);
    report.per_image.image_id = Some(ids.clone());
    let mut json = serde_json::to_value(&report)?;
    json["discovery"] = serde_json::to_value(&cfg)?;
    json["discovery"]["description"] = cfg.describe().into();
    json["discovery"]["method"] =
        serde_json::json!({"sam": {"model": sam_model, "generator": amg_cfg}});
    crate::util::fs::atomic_write(&args.out, serde_json::to_string_pretty(&json)?.as_bytes())?;
    let md = format!(
        "{}\n{}\n",
        report.markdown(&format!("SAM ({sam_model})")),
        cfg.describe()
    );
    crate::util::fs::atomic_write(&stem.with_extension("md"), md.as_bytes())?;
    print!("{md}");
    println!(
        "wrote {} ({} images), overlays in {}",
        args.out.display(),
        ids.len(),
        overlay_dir.display()
    );
    Ok(())
}
