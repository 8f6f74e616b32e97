//! `storm pretrain`: stage 1 on a COCO or VG-COCO folder, or on robot frames from `storm collect`
//! folders (paper §III-A), resumable.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;

use crate::checkpoint::RunDir;
use crate::train::pretrain::{self, PretrainConfig, PretrainOptions, Scene};
use crate::train::run::start_run;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run config (TOML); not needed with --resume, which reloads RUN/config.toml.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Dataset folder (COCO layout unless the config says `data.format = "vgcoco"`); with
    /// `data.format = "episodes"`, one or more `storm collect` folders (repeat, or comma-separate).
    #[arg(long, required = true, value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Run folder: config, metrics.jsonl, checkpoints, and the exported module.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub run: super::RunArgs,
    /// Hide the header line and the progress (bar on a terminal, lines in a log).
    #[arg(long)]
    pub quiet: bool,
    /// Record losses, a held-out image and its slot masks to this rerun .rrd file (needs a build
    /// with `--features rerun`).
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    /// The venv whose spaCy parses the instructions (`data.format = "episodes"`).
    #[command(flatten)]
    pub python: super::PythonArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

pub fn run(args: Args, device: &Device, venv: Option<&std::path::Path>) -> Result<()> {
    let run_dir = RunDir::new(&args.out);
    let adjust = |c: &mut PretrainConfig| {
        args.run
            .adjust(args.precision.precision, &mut c.optim, &mut c.run)
    };
    let start = start_run(
        &run_dir,
        args.run.resume,
        args.config.as_deref(),
        |_| {},
        adjust,
    )
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    if let Some(n) = &start.notice {
        eprintln!("pretrain: {n}");
    }
    let mut cfg = start.config;
    cfg.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
    // Printed before the minutes of model loading and feature caching, so a log shows at once
    // what is running (stderr: stdout carries only the result).
    if !args.quiet {
        eprintln!(
            "pretrain: {} steps of batch {} on {} ({}), run in {}{}",
            cfg.optim.steps,
            cfg.optim.batch_size,
            data_list(&args.data),
            format!("{:?}", cfg.data.format).to_lowercase(),
            args.out.display(),
            if start.resume { ", resuming" } else { "" }
        );
    }
    let (frozen, _, train, val) =
        super::open_and_cache(&cfg, &args.data, device, venv, args.quiet)?;
    let train: Vec<&Scene> = train.iter().collect();
    let val: Vec<&Scene> = val.iter().collect();
    frozen
        .models
        .resolve_slots(&mut cfg.slots)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let opts = PretrainOptions {
        resume: start.resume,
        stop_at: args.run.stop_at,
        quiet: args.quiet,
        rerun: args.rerun.clone(),
    };
    let s = pretrain::train(&cfg, &frozen, &train, &val, &run_dir, &opts, device)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    println!(
        "pretrain: {} steps, {} train / {} held-out images, run in {}",
        s.steps,
        train.len(),
        val.len(),
        args.out.display()
    );
    if let (Some(a), Some(b)) = (s.first, s.last) {
        println!(
            "  loss {:.4} → {:.4} (l_rec {:.4} → {:.4})",
            a.total, b.total, a.l_rec, b.l_rec
        );
    }
    if let Some(v) = s.val {
        println!(
            "  held-out: loss {:.4}, l_rec {:.4}, slot-usage entropy {:.3}",
            v.total, v.l_rec, v.usage_entropy
        );
    }
    if let Some(d) = s.discovery {
        let pct = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{:.1}", 100.0 * x));
        println!(
            "  held-out discovery (percent; metrics.jsonl has fractions): FG-ARI {} mBO^i {} mBO^c {}",
            pct(d.fg_ari),
            pct(d.mbo_instance),
            pct(d.mbo_class)
        );
    }
    println!(
        "  module: {}",
        args.out.join("module.safetensors").display()
    );
    Ok(())
}

/// The `--data` folders as one line.
pub fn data_list(data: &[PathBuf]) -> String {
    data.iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

// `storm bench` finds the cache folder here.
pub use crate::util::dirs::default_cache_dir;
