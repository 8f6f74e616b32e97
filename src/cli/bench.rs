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
    /// What to time: `backbone`.
    pub what: String,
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
    if args.what != "backbone" {
        bail!("unknown benchmark `{}`: expected `backbone`", args.what);
    }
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
