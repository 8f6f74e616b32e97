//! `storm features`: frozen backbone features of images, a folder of images, or a safetensors
//! pixel tensor, written as full token sequences with the tensor names of transformers' outputs.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};

use crate::backbones::clip::{ClipDense, ClipVision, DenseMode};
use crate::backbones::dinov2::{Dinov2, PosInterp};
use crate::backbones::preprocess::{Preprocess, Resize};
use crate::backbones::sam::Sam;
use crate::backbones::Weights;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kind {
    Dinov2,
    ClipVision,
    ClipDense,
    /// SAM image embeddings (`get_image_embeddings`, `(N, C, g, g)`).
    Sam,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Checkpoint: a directory with config.json + safetensors, a .safetensors file, or a hub id
    /// (org/name) in the local Hugging Face cache.
    #[arg(long)]
    pub model: String,
    /// Which features: DINOv2 patch tokens, the CLIP vision tower, dense CLIP patch features, or
    /// SAM image embeddings.
    #[arg(long, value_enum)]
    pub kind: Kind,
    /// An image (PNG/JPEG), a folder of images, or a .safetensors file holding normalised pixels.
    #[arg(long)]
    pub input: PathBuf,
    /// Tensor name of the pixels (N×3×H×W) inside a .safetensors input.
    #[arg(long, default_value = "pixel_values")]
    pub key: String,
    /// Output .safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the output of these blocks (1-based) as `hidden_state_N` (DINOv2).
    #[arg(long = "layer")]
    pub layers: Vec<usize>,
    /// Apply the final LayerNorm to the `hidden_state_N` outputs.
    #[arg(long)]
    pub final_norm: bool,
    /// Resize images straight to this size (`S` or `HxW`, no crop; what robot frames use)
    /// instead of the checkpoint's short-side resize + centre crop.
    #[arg(long)]
    pub size: Option<String>,
    /// DINOv2 position-embedding interpolation.
    #[arg(long, value_enum, default_value = "transformers")]
    pub pos_interp: PosInterpArg,
    /// Images per forward pass.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PosInterpArg {
    Transformers,
    Original,
}

pub fn parse_size(s: &str) -> Result<(usize, usize)> {
    let parse = |x: &str| {
        x.trim()
            .parse::<usize>()
            .with_context(|| format!("bad size `{s}`: expected S or HxW"))
    };
    match s.split_once(['x', 'X']) {
        Some((h, w)) => Ok((parse(h)?, parse(w)?)),
        None => {
            let v = parse(s)?;
            Ok((v, v))
        }
    }
}

/// Pixels `(N, 3, H, W)` from the input path: a safetensors tensor, or images preprocessed.
pub fn load_pixels(input: &Path, key: &str, pre: &Preprocess, device: &Device) -> Result<Tensor> {
    if input.extension().and_then(|e| e.to_str()) == Some("safetensors") {
        let bytes = std::fs::read(input).with_context(|| format!("reading {}", input.display()))?;
        let map = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
            anyhow::anyhow!("{} is not a valid safetensors file: {e}", input.display())
        })?;
        let Some(t) = map.get(key) else {
            let mut names: Vec<&String> = map.keys().collect();
            names.sort();
            bail!(
                "{}: no tensor `{key}` (it holds {names:?}); pass --key",
                input.display()
            );
        };
        if t.rank() != 4 || t.dim(1)? != 3 {
            bail!(
                "{}: tensor `{key}` has shape {:?}, expected N×3×H×W",
                input.display(),
                t.dims()
            );
        }
        return Ok(t.to_dtype(DType::F32)?);
    }
    let files = crate::data::image::list_images(input)?;
    let images = files
        .iter()
        .map(|f| crate::data::image::load(f))
        .collect::<Result<Vec<_>, _>>()?;
    let views: Vec<(&[u8], usize, usize)> = images
        .iter()
        .map(|im| (im.data.as_slice(), im.height, im.width))
        .collect();
    Ok(pre.apply_batch(&views, device)?)
}

/// SAM's input of every image under `input`: longest side resized to `size`, zero-padded square.
pub fn sam_pixels(input: &Path, size: usize, device: &Device) -> Result<Tensor> {
    let files = crate::data::image::list_images(input)?;
    let mut out = Vec::with_capacity(files.len());
    for f in &files {
        let im = crate::data::image::load(f)?;
        out.push(crate::backbones::sam::preprocess(
            &im.data, im.height, im.width, size, device,
        )?);
    }
    Ok(Tensor::stack(&out, 0)?)
}

fn preprocess_for(args: &Args, weights: &Weights, fallback: Preprocess) -> Result<Preprocess> {
    let mut pre = Preprocess::from_checkpoint(&weights.dir, fallback)?;
    if let Some(s) = &args.size {
        let (h, w) = parse_size(s)?;
        pre.resize = Resize::Exact { h, w };
    }
    Ok(pre)
}

/// Run `f` over batches of `pixels` and concatenate each output along the batch.
fn batched(
    pixels: &Tensor,
    batch: usize,
    mut f: impl FnMut(&Tensor) -> Result<Vec<Tensor>>,
) -> Result<Vec<Tensor>> {
    let n = pixels.dim(0)?;
    let mut parts: Vec<Vec<Tensor>> = Vec::new();
    let mut start = 0;
    let bar = crate::util::progress::bar(n as u64, "features");
    while start < n {
        let len = batch.max(1).min(n - start);
        let outs = f(&pixels.narrow(0, start, len)?)?;
        if parts.is_empty() {
            parts = vec![Vec::new(); outs.len()];
        }
        for (p, o) in parts.iter_mut().zip(outs) {
            p.push(o);
        }
        start += len;
        bar.inc(len as u64);
    }
    bar.finish_and_clear();
    parts.into_iter().map(|p| Ok(Tensor::cat(&p, 0)?)).collect()
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let weights = Weights::resolve(&args.model)?;
    let mut out: HashMap<String, Tensor> = HashMap::new();
    match args.kind {
        Kind::Dinov2 => {
            let interp = match args.pos_interp {
                PosInterpArg::Transformers => PosInterp::Transformers,
                PosInterpArg::Original => PosInterp::Original,
            };
            let model = Dinov2::load(&weights, interp, DType::F32, device)?;
            let pre = preprocess_for(&args, &weights, Preprocess::dinov2_default())?;
            let pixels = load_pixels(&args.input, &args.key, &pre, device)?;
            let last = model.num_layers();
            let mut keep = vec![last];
            keep.extend(args.layers.iter().copied());
            let outs = batched(&pixels, args.batch, |px| {
                let states = model.hidden_states(px, &keep)?;
                let mut v = vec![model.final_norm(&states[0])?, states[0].clone()];
                for s in &states[1..] {
                    v.push(if args.final_norm {
                        model.final_norm(s)?
                    } else {
                        s.clone()
                    });
                }
                Ok(v)
            })?;
            let mut it = outs.into_iter();
            out.insert("last_hidden_state".into(), it.next().expect("two outputs"));
            out.insert("last_block".into(), it.next().expect("two outputs"));
            for (layer, t) in args.layers.iter().zip(it) {
                out.insert(format!("hidden_state_{layer}"), t);
            }
        }
        Kind::ClipVision => {
            let model = ClipVision::load(&weights, DType::F32, device)?;
            let pre = preprocess_for(&args, &weights, Preprocess::clip_default())?;
            let pixels = load_pixels(&args.input, &args.key, &pre, device)?;
            let outs = batched(&pixels, args.batch, |px| {
                let o = model.forward_full(px)?;
                Ok(vec![o.last_hidden_state, o.image_embeds])
            })?;
            out.insert("vision_last_hidden_state".into(), outs[0].clone());
            out.insert("image_embeds".into(), outs[1].clone());
        }
        Kind::ClipDense => {
            let model = ClipDense::load(&weights, DenseMode::Value, DType::F32, device)?;
            let pre = preprocess_for(&args, &weights, Preprocess::clip_default())?;
            let pixels = load_pixels(&args.input, &args.key, &pre, device)?;
            let outs = batched(&pixels, args.batch, |px| {
                Ok(model
                    .dense_modes(px, &[DenseMode::Value, DenseMode::MaskClip])?
                    .0)
            })?;
            out.insert("dense_value".into(), outs[0].clone());
            out.insert("dense_maskclip".into(), outs[1].clone());
        }
        Kind::Sam => {
            let model = Sam::load(&weights, DType::F32, device)?;
            let pixels = if args.input.extension().and_then(|e| e.to_str()) == Some("safetensors") {
                load_pixels(
                    &args.input,
                    &args.key,
                    &Preprocess::dinov2_default(),
                    device,
                )?
            } else {
                sam_pixels(&args.input, model.image_size(), device)?
            };
            let outs = batched(&pixels, args.batch, |px| {
                Ok(vec![model.image_embeddings(px)?])
            })?;
            out.insert("image_embeddings".into(), outs[0].clone());
        }
    }
    crate::util::fs::save_safetensors(&args.out, &out)?;
    let mut names: Vec<_> = out
        .iter()
        .map(|(k, v)| format!("{k} {:?}", v.dims()))
        .collect();
    names.sort();
    println!("wrote {}: {}", args.out.display(), names.join(", "));
    Ok(())
}
