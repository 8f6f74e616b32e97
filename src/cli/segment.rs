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
