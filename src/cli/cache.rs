//! `storm cache`: build the frozen-feature cache of a stage-1 config explicitly (what
//! `storm pretrain` otherwise fills on its way), e.g. on a machine with a GPU before training
//! elsewhere.

use std::path::PathBuf;

use anyhow::{anyhow, Context, Result};
use candle_core::Device;

use super::pretrain::{default_cache_dir, open_dataset};
use crate::train::pretrain::{self, Frozen, PretrainConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The stage-1 config whose models, sizes and data options key the cache.
    #[arg(long)]
    pub config: PathBuf,
    /// Dataset folder.
    #[arg(long)]
    pub data: PathBuf,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let cfg: PretrainConfig = crate::util::config::load_toml(&args.config)?;
    cfg.validate().map_err(|e| anyhow!("{e}"))?;
    let ann = cfg.data.ann.as_ref().map(|a| args.data.join(a));
    let ds = open_dataset(cfg.data.format, &args.data, ann.as_deref())
        .with_context(|| format!("opening the dataset in {}", args.data.display()))?;
    let cache_root = cfg.run.cache_dir.clone().unwrap_or_else(default_cache_dir);
    let mut frozen = Frozen::open(&cfg, &cache_root, device).map_err(|e| anyhow!("{e}"))?;
    let before = frozen.feature_cache.len();
    let (train, val) = pretrain::load_cached(
        &mut frozen,
        &cfg,
        ds.len(),
        |i| ds.record(i),
        device,
        args.quiet,
    )
    .map_err(|e| anyhow!("{e}"))?;
    println!(
        "cache {}: {} images ({} computed now, {} train + {} held out), {} nouns",
        frozen.feature_cache.dir().display(),
        frozen.feature_cache.len(),
        frozen.feature_cache.len() - before,
        train.len(),
        val.len(),
        frozen.text_cache.len()
    );
    Ok(())
}
