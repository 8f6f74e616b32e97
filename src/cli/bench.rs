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
use crate::nn::precision::current;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to time: `backbone` (images/s of the frozen encoders), `pretrain-step` (one stage-1
    /// training step on cached features, the same sizes as `benches/torch_storm_step.py`),
    /// `policy-step` (one stage-2 step per visual model on real demos and cached features) or
    /// `closed-loop` (one 224² frame → one action at batch 1: backbone, slots, policy).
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
    /// policy-step: the stage-2 config (its batch, policy and refinement).
    #[arg(long, default_value = "configs/policy-cpu.toml")]
    pub config: std::path::PathBuf,
    /// policy-step: demonstrations to train on.
    #[arg(long)]
    pub demos: Option<std::path::PathBuf>,
    /// policy-step: stage-1 run for the slot-based visual models.
    #[arg(long)]
    pub module: Option<std::path::PathBuf>,
    /// policy-step: visual models, comma-separated.
    #[arg(long, default_value = "storm,storm-frozen,dinov2,state,none")]
    pub visual: String,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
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
        "policy-step" => policy_step(args, device),
        "closed-loop" => closed_loop(args, device),
        other => bail!("unknown benchmark `{other}`: expected backbone, pretrain-step, policy-step or closed-loop"),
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
            "precision": current().as_str(),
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
    println!("| model | precision | input | batch | images/s | ms/batch |");
    println!("|---|---|---|---|---|---|");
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
                "| {name} | {p} | {s}x{s} | {b} | {ips:.2} | {ms:.1} |",
                p = current(),
                s = args.size,
                ms = per * 1e3
            );
            eprintln!(
                "{}",
                serde_json::json!({"bench": "backbone", "model": name, "size": args.size, "batch": b,
                    "images_per_s": ips, "ms_per_batch": per * 1e3, "threads": threads,
                    "precision": current().as_str()})
            );
        }
    }
    Ok(())
}

/// One stage-2 training step per visual model, on real demonstrations (features cached first,
/// as training does; the cache fill is not timed).
fn policy_step(args: Args, device: &Device) -> Result<()> {
    use crate::policy::visual::VisualKind;
    use crate::train::policy::{self, PolicyTrainConfig, PolicyTrainOptions, Trainer};
    use crate::util::rng::Rng;
    let Some(demos_dir) = &args.demos else {
        bail!("bench policy-step needs --demos DIR (and --module RUN for the slot-based models)")
    };
    let base: PolicyTrainConfig = crate::util::config::load_toml(&args.config)?;
    println!("| visual model | batch | ms/step | steps/s |");
    println!("|---|---|---|---|");
    for v in args.visual.split(',').map(str::trim) {
        let vk: VisualKind = v.parse().map_err(|e: String| anyhow::anyhow!(e))?;
        let mut cfg = base.clone();
        cfg.policy.visual = vk;
        // The step runs at the flag's precision, not the config's run.precision (the frame
        // cache below is always filled in f32).
        cfg.run.precision = current();
        cfg.module = if vk.needs_pretrained() {
            args.module.clone()
        } else {
            None
        };
        let opts = PolicyTrainOptions::default();
        let (models, mc, module) = policy::resolve_models(&cfg, &opts, device)?;
        let cache = cfg
            .run
            .cache_dir
            .clone()
            .unwrap_or_else(super::pretrain::default_cache_dir);
        let demos = policy::load_demos(demos_dir, &cfg, &models, &mc, &cache, device, true)?;
        // Fixed nouns (the benchmark needs no Python): the instruction's own words would be parsed
        // by spaCy in a real run; the count is what costs.
        let nouns = demos
            .episodes
            .iter()
            .map(|e| {
                (
                    e.1.clone(),
                    vec!["object".to_string(), "robot arm".to_string()],
                )
            })
            .collect();
        let mut t = Trainer::new(&cfg, &demos, &models, &mc, module, &nouns, device)?;
        let (mut noise, mut drop) = (Rng::new(1), Rng::new(2));
        // The schedule's peak rate: a step's cost does not depend on it.
        let lr = cfg.optim.schedule.lr;
        let b = cfg.optim.batch_size.min(demos.index.len());
        let idx: Vec<usize> = (0..b).map(|i| i * demos.index.len() / b).collect();
        t.step(&demos, &idx, 0, lr, &mut noise, &mut drop)?; // warm-up
        let t0 = Instant::now();
        for i in 0..args.iters {
            t.step(&demos, &idx, 1 + i as u64, lr, &mut noise, &mut drop)?;
        }
        let per = t0.elapsed().as_secs_f64() / args.iters as f64;
        println!("| {v} | {b} | {:.0} | {:.2} |", per * 1e3, 1.0 / per);
        eprintln!(
            "{}",
            serde_json::json!({"bench": "policy-step", "visual": v, "batch": b, "ms_per_step": per * 1e3,
                "precision": current().as_str(),
                "threads": candle_core::utils::get_num_threads()})
        );
    }
    Ok(())
}

/// Closed-loop latency at batch 1: one frame through DINOv2 (random weights at the published
/// size), the STORM module at the paper's size (K 7, slots 256, decoder 3 × 2048) and the
/// policy of configs/policy-cpu.toml (4-frame history, the other 3 frames' tokens reused, as a
/// running controller does), split into the three parts.
fn closed_loop(args: Args, device: &Device) -> Result<()> {
    use crate::nn::init::trainable;
    use crate::policy::mask_encoding::MaskEncoder;
    use crate::policy::net::{PolicyConfig, PolicyInput, PolicyNet, Widths};
    use crate::slots::{SlotInit, SlotsConfig, StormModule};
    use crate::util::rng::Rng;
    println!("| backbone | precision | backbone ms | slots ms | policy ms | total ms |");
    println!("|---|---|---|---|---|---|");
    let pcfg: crate::train::policy::PolicyTrainConfig =
        crate::util::config::load_toml(&args.config)?;
    let pcfg: PolicyConfig = pcfg.policy;
    for name in args
        .models
        .split(',')
        .map(str::trim)
        .filter(|m| m.starts_with("dinov2-"))
    {
        let Some(dcfg) = Dinov2Config::preset(&name["dinov2-".len()..]) else {
            bail!("unknown model `{name}`");
        };
        let dino = random_weights(device, |vb| Dinov2::new(&dcfg, PosInterp::Transformers, vb))?;
        let grid = dino.patch_grid(args.size, args.size)?;
        let scfg = SlotsConfig {
            feature_dim: dcfg.hidden_size,
            num_patches: grid.0 * grid.1,
            text_dim: 512,
            ..SlotsConfig::default()
        };
        let map = VarMap::new();
        let module = StormModule::new(&scfg, trainable(&map, Rng::new(0), device))?;
        let pmap = VarMap::new();
        let vb = trainable(&pmap, Rng::new(1), device);
        let enc = MaskEncoder::new(pcfg.mask_encoding, grid, vb.pp("mask_encoder"))?;
        let w = Widths {
            visual_tokens: scfg.num_slots,
            visual_dim: scfg.slot_dim + pcfg.mask_encoding.dim(),
            proprio_dim: 4,
            text_dim: 512,
            action_dim: 4,
        };
        let net = PolicyNet::new(&pcfg, w, vb.pp("net"))?;
        let init = SlotInit {
            text: Tensor::randn(0f32, 1.0, (1, scfg.num_slots, 512), device)?,
            mask: Tensor::from_vec(vec![1f32, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (1, 7), device)?,
        };
        let x = Tensor::randn(0f32, 1.0, (1, 3, args.size, args.size), device)?;
        let hist = Tensor::randn(
            0f32,
            1.0,
            (1, pcfg.history - 1, w.visual_tokens, w.visual_dim),
            device,
        )?;
        let mut noise = Rng::new(2);
        // The frame's tokens are computed once per step; the history's were computed before.
        let mut one = || -> Result<(f64, f64, f64)> {
            let t0 = Instant::now();
            let f = dino.patch_features(&x)?.detach();
            let t1 = Instant::now();
            let (slots, masks) = module.encode(&f, &init, &mut noise)?;
            let tok = Tensor::cat(&[slots.detach(), enc.forward(&masks.detach())?], 2)?;
            let t2 = Instant::now();
            let visual = Tensor::cat(&[hist.clone(), tok.unsqueeze(1)?], 1)?;
            let chunk = net.predict(&PolicyInput {
                visual: Some(visual),
                proprio: Tensor::zeros((1, pcfg.history, 4), DType::F32, device)?,
                task: Tensor::zeros((1, 512), DType::F32, device)?,
            })?;
            chunk.to_vec3::<f32>()?;
            let t3 = Instant::now();
            Ok((
                (t1 - t0).as_secs_f64(),
                (t2 - t1).as_secs_f64(),
                (t3 - t2).as_secs_f64(),
            ))
        };
        one()?;
        let mut sum = (0.0, 0.0, 0.0);
        for _ in 0..args.iters {
            let (a, b, c) = one()?;
            sum = (sum.0 + a, sum.1 + b, sum.2 + c);
        }
        let n = args.iters as f64;
        let (a, b, c) = (sum.0 / n * 1e3, sum.1 / n * 1e3, sum.2 / n * 1e3);
        println!(
            "| {name} | {} | {a:.1} | {b:.1} | {c:.1} | {:.1} |",
            current(),
            a + b + c
        );
        eprintln!(
            "{}",
            serde_json::json!({"bench": "closed-loop", "model": name, "size": args.size, "backbone_ms": a,
                "slots_ms": b, "policy_ms": c, "total_ms": a + b + c, "threads": candle_core::utils::get_num_threads(),
                "precision": current().as_str()})
        );
    }
    Ok(())
}
