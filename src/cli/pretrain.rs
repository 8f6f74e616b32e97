//! `storm pretrain`: stage 1 on a COCO or VG-COCO folder, or on robot frames from `storm collect`
//! folders (paper §III-A), resumable.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::Device;

use crate::checkpoint::RunDir;
use crate::data::{Dataset, Format};
use crate::train::pretrain::{self, DatasetFormat, Frozen, PretrainConfig, PretrainOptions, Scene};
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
    /// Total training steps (overrides optim.steps; 0 writes the untrained module).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this step as an interruption would (the schedule still spans optim.steps).
    #[arg(long)]
    pub stop_at: Option<u64>,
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

pub fn open_dataset(
    format: DatasetFormat,
    root: &std::path::Path,
    ann: Option<&std::path::Path>,
) -> Result<Dataset> {
    let f = match format {
        DatasetFormat::Coco => Format::Coco,
        DatasetFormat::Vgcoco => Format::VgCoco,
        DatasetFormat::Episodes => {
            bail!("episodes are read by pretrain::load_episodes, not as an image dataset")
        }
    };
    Ok(Dataset::open(f, root, ann)?)
}

pub fn run(args: Args, device: &Device, venv: Option<&std::path::Path>) -> Result<()> {
    let run_dir = RunDir::new(&args.out);
    let adjust = |c: &mut PretrainConfig| {
        if let Some(s) = args.steps {
            c.optim.steps = s;
        }
        if let Some(p) = args.precision.precision {
            c.run.precision = p;
        }
    };
    let start = start_run(
        &run_dir,
        args.resume,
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
    let (frozen, _, train, val) = open_and_cache(&cfg, &args.data, device, venv, args.quiet)?;
    let train: Vec<&Scene> = train.iter().collect();
    let val: Vec<&Scene> = val.iter().collect();
    frozen
        .models
        .resolve_slots(&mut cfg.slots)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let opts = PretrainOptions {
        resume: start.resume,
        stop_at: args.stop_at,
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

/// Open the dataset in `data` (one folder, or several `storm collect` folders) and the frozen
/// models with their caches, read every record once and cache what is missing (shared by `storm
/// pretrain` and `storm cache`). Also returns how many images were cached before.
pub fn open_and_cache(
    cfg: &PretrainConfig,
    data: &[PathBuf],
    device: &Device,
    venv: Option<&std::path::Path>,
    quiet: bool,
) -> Result<(Frozen, usize, Vec<Scene>, Vec<Scene>)> {
    let cache_root = cfg.run.cache_dir.clone().unwrap_or_else(default_cache_dir);
    if cfg.data.format == DatasetFormat::Episodes {
        if cfg.data.ann.is_some() {
            bail!("data.ann: episodes carry their own metadata; drop it");
        }
        crate::envs::python::start(venv)?;
        let mut frozen =
            Frozen::open(cfg, &cache_root, device).map_err(|e| anyhow::anyhow!("{e}"))?;
        let before = frozen.feature_cache.len();
        // The nouns that condition the slots: spaCy over each instruction, plus "robot arm",
        // as for stage 2 (`storm train-policy`).
        let nouns_of = |instruction: &str| {
            crate::envs::nouns::nouns(instruction)
                .map_err(|e| crate::pipeline::Error::Other(Box::new(e)))
        };
        let (train, val) = pretrain::load_episodes(&mut frozen, cfg, data, nouns_of, device, quiet)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        return Ok((frozen, before, train, val));
    }
    let [data] = data else {
        bail!(
            "--data: {} folders given; data.format = \"{}\" reads one (several are for \"episodes\")",
            data.len(),
            format!("{:?}", cfg.data.format).to_lowercase()
        );
    };
    let ann = cfg.data.ann.as_ref().map(|a| data.join(a));
    let ds = open_dataset(cfg.data.format, data, ann.as_deref())
        .with_context(|| format!("opening the dataset in {}", data.display()))?;
    let mut frozen = Frozen::open(cfg, &cache_root, device).map_err(|e| anyhow::anyhow!("{e}"))?;
    let before = frozen.feature_cache.len();
    let (train, val) =
        pretrain::load_cached(&mut frozen, cfg, ds.len(), |i| ds.record(i), device, quiet)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((frozen, before, train, val))
}

/// The `--data` folders as one line.
pub fn data_list(data: &[PathBuf]) -> String {
    data.iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// `$STORM_CACHE`, else `$XDG_CACHE_HOME/storm`, else `~/.cache/storm`.
pub fn default_cache_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("STORM_CACHE") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(p).join("storm");
    }
    std::env::var_os("HOME")
        .map(|h| PathBuf::from(h).join(".cache/storm"))
        .unwrap_or_else(|| PathBuf::from(".storm-cache"))
}
