//! `storm bench`: throughput of the library's own code paths on random-weight models of the
//! published sizes (no checkpoint needed), printed as a table and as JSON lines.

use std::collections::HashMap;
use std::time::Instant;

use anyhow::{bail, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::backbones::clip::{ClipConfig, ClipDense, ClipVision, DenseMode};
use crate::backbones::dinov2::{Dinov2, Dinov2Config, PosInterp};
use crate::backbones::Backbone;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to time: `backbone` (images/s of the frozen encoders) or `pretrain-step` (one stage-1
    /// training step on cached features, the same sizes as `benches/torch_storm_step.py`).
    pub what: String,
    /// pretrain-step: patches N.
    #[arg(long, default_value_t = 256)]
    pub patches: usize,
    /// pretrain-step: frozen feature width F.
    #[arg(long, default_value_t = 768)]
    pub feat: usize,
    /// pretrain-step: dense CLIP / text width E.
    #[arg(long, default_value_t = 512)]
    pub clip_dim: usize,
    /// pretrain-step: slots K.
    #[arg(long, default_value_t = 7)]
    pub slots: usize,
    /// pretrain-step: decoder hidden width (3 layers).
    #[arg(long, default_value_t = 2048)]
    pub dec_hidden: usize,
    /// Batch sizes, comma-separated.
    #[arg(long, default_value = "1,8")]
    pub batch: String,
    /// Timed repetitions per configuration (after one warm-up pass).
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    /// Input size (square).
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Models: dinov2-small, dinov2-base, dinov2-large, clip-b16, clip-b16-dense.
    #[arg(long, default_value = "dinov2-small,dinov2-base,clip-b16")]
    pub models: String,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
}

/// Build a model with random N(0, 0.02) weights: a first pass over a `VarMap` discovers the
/// tensor names and shapes, then the model is rebuilt over plain tensors, so that it runs the
/// frozen (no-autograd) code path exactly as a loaded checkpoint does.
fn random_weights<T>(
    device: &Device,
    build: impl Fn(VarBuilder) -> candle_core::Result<T>,
) -> Result<T> {
    let vm = VarMap::new();
    build(VarBuilder::from_varmap(&vm, DType::F32, device))?;
    let mut map = HashMap::new();
    for (name, var) in vm.data().lock().expect("varmap lock").iter() {
        map.insert(
            name.clone(),
            Tensor::randn(0f32, 0.02, var.shape(), device)?,
        );
    }
    Ok(build(VarBuilder::from_tensors(map, DType::F32, device))?)
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    match args.what.as_str() {
        "backbone" => backbone(args, device),
        "pretrain-step" => pretrain_step(args, device),
        other => bail!("unknown benchmark `{other}`: expected `backbone` or `pretrain-step`"),
    }
}

/// One stage-1 step (forward, backward, clipping, AdamW) on random cached features, with 4 of
/// the K slots conditioned, as the PyTorch reference step does.
fn pretrain_step(args: Args, device: &Device) -> Result<()> {
    use crate::slots::{LossConfig, SlotInit, SlotsConfig, StormModule};
    use crate::train::optim::{AdamW, AdamWConfig};
    use crate::util::rng::Rng;
    let batch: usize = args
        .batch
        .split(',')
        .next()
        .unwrap_or("16")
        .trim()
        .parse()?;
    let cfg = SlotsConfig {
        num_slots: args.slots,
        feature_dim: args.feat,
        num_patches: args.patches,
        text_dim: args.clip_dim,
        decoder_hidden: vec![args.dec_hidden; 3],
        ..SlotsConfig::default()
    };
    let map = VarMap::new();
    let module = StormModule::new(&cfg, crate::nn::init::trainable(&map, Rng::new(0), device))?;
    let mut opt = AdamW::new(&map, AdamWConfig::default())?;
    let mut r = Rng::new(1);
    let mut randn = |shape: (usize, usize, usize)| {
        Tensor::from_vec(
            r.normal_vec(shape.0 * shape.1 * shape.2, 0.0, 1.0),
            shape,
            device,
        )
    };
    let feats = randn((batch, args.patches, args.feat))?;
    let clip = randn((batch, args.patches, args.clip_dim))?;
    let text = randn((batch, args.slots, args.clip_dim))?;
    let mask: Vec<f32> = (0..batch * args.slots)
        .map(|i| if i % args.slots < 4 { 1.0 } else { 0.0 })
        .collect();
    let init = SlotInit {
        text,
        mask: Tensor::from_vec(mask, (batch, args.slots), device)?,
    };
    let loss_cfg = LossConfig::default();
    let mut noise = Rng::new(2);
    let mut one = || -> Result<f64> {
        let out = module.forward(&feats, &init, &mut noise)?;
        let l = module.losses(&out, &feats, &clip, &init, &loss_cfg)?;
        let mut grads = l.total.backward()?;
        crate::train::clip_grad::clip_grad_norm(&mut grads, opt.vars(), 1.0)?;
        opt.apply(&grads, 4e-4)?;
        Ok(l.total.to_scalar::<f32>()? as f64)
    };
    one()?; // warm-up, as the reference runs two untimed steps
    one()?;
    let t0 = Instant::now();
    for _ in 0..args.iters {
        one()?;
    }
    let per = t0.elapsed().as_secs_f64() / args.iters as f64;
    let params: usize = map.all_vars().iter().map(|v| v.elem_count()).sum();
    println!(
        "{}",
        serde_json::json!({"impl": "storm (candle 0.11)", "threads": candle_core::utils::get_num_threads(),
            "batch": batch, "patches": args.patches, "feat": args.feat, "dec_hidden": args.dec_hidden,
            "ms_per_step": per * 1e3, "steps_per_s": 1.0 / per, "params": params})
    );
    Ok(())
}

fn backbone(args: Args, device: &Device) -> Result<()> {
    let batches: Vec<usize> = args
        .batch
        .split(',')
        .map(|s| s.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("bad --batch `{}`: {e}", args.batch))?;
    let threads = candle_core::utils::get_num_threads();
    println!("| model | input | batch | images/s | ms/batch |");
    println!("|---|---|---|---|---|");
    for name in args.models.split(',').map(str::trim) {
        let model: Box<dyn Backbone> = match name {
            n if n.starts_with("dinov2-") => {
                let Some(cfg) = Dinov2Config::preset(&n["dinov2-".len()..]) else {
                    bail!("unknown model `{n}`");
                };
                Box::new(random_weights(device, |vb| Dinov2::new(&cfg, PosInterp::Transformers, vb))?)
            }
            "clip-b16" => {
                let cfg = ClipConfig::vit_base_patch16();
                Box::new(random_weights(device, |vb| ClipVision::new(&cfg, vb))?)
            }
            "clip-b16-dense" => {
                let cfg = ClipConfig::vit_base_patch16();
                let v = random_weights(device, |vb| ClipVision::new(&cfg, vb))?;
                Box::new(ClipDense::new(v, DenseMode::Value))
            }
            other => bail!("unknown model `{other}`: expected dinov2-small|base|large|giant, clip-b16, clip-b16-dense"),
        };
        for &b in &batches {
            let x = Tensor::randn(0f32, 1.0, (b, 3, args.size, args.size), device)?;
            model.patch_features(&x)?; // warm-up: allocator, rayon pool, interpolation matrices
            let t0 = Instant::now();
            for _ in 0..args.iters {
                let y = model.patch_features(&x)?;
                device.synchronize()?;
                drop(y);
            }
            let per = t0.elapsed().as_secs_f64() / args.iters as f64;
            let ips = b as f64 / per;
            println!(
                "| {name} | {s}x{s} | {b} | {ips:.2} | {ms:.0} |",
                s = args.size,
                ms = per * 1e3
            );
            eprintln!(
                "{}",
                serde_json::json!({"bench": "backbone", "model": name, "size": args.size, "batch": b,
                    "images_per_s": ips, "ms_per_batch": per * 1e3, "threads": threads})
            );
        }
    }
    Ok(())
}
