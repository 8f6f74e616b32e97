//! `storm cache`: build the frozen-feature cache of a stage-1 config explicitly (what
//! `storm pretrain` otherwise fills on its way), e.g. on a machine with a GPU before training
//! elsewhere.

use std::path::PathBuf;

use anyhow::{anyhow, Result};
use candle_core::Device;

use super::open_and_cache;
use crate::train::pretrain::PretrainConfig;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The stage-1 config whose models, sizes and data options key the cache.
    #[arg(long)]
    pub config: PathBuf,
    /// Dataset folder (several `storm collect` folders with `data.format = "episodes"`).
    #[arg(long, required = true, value_delimiter = ',')]
    pub data: Vec<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    /// The venv whose spaCy parses the instructions (`data.format = "episodes"`).
    #[command(flatten)]
    pub python: super::PythonArgs,
}

pub fn run(args: Args, device: &Device, venv: Option<&std::path::Path>) -> Result<()> {
    let cfg: PretrainConfig = crate::util::config::load_toml(&args.config)?;
    cfg.validate().map_err(|e| anyhow!("{e}"))?;
    let (frozen, before, train, val) = open_and_cache(&cfg, &args.data, device, venv, args.quiet)?;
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
