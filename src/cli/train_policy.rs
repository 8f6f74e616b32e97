//! `storm train-policy`: stage 2 (paper §III-C) on a demonstration folder, resumable.

use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::Device;

use super::discover::BackboneArgs;
use crate::checkpoint::RunDir;
use crate::policy::visual::VisualKind;
use crate::train::policy::{self, PolicyTrainConfig, PolicyTrainOptions};
use crate::train::run::start_run;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Run config (TOML, e.g. configs/policy-cpu.toml); not needed with --resume.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Demonstrations (`storm collect` or `storm data import` output).
    #[arg(long)]
    pub demos: Option<PathBuf>,
    /// Stage-1 run folder (`storm pretrain --out`) for storm, storm-frozen and dinosaur.
    #[arg(long)]
    pub module: Option<PathBuf>,
    /// Visual model, overriding policy.visual: storm, storm-frozen, slots-scratch, dinosaur,
    /// dinov2, dinov2-ft, state, none. Everything else of the policy stays as the config says.
    #[arg(long)]
    pub visual: Option<VisualKind>,
    /// Run folder: config, metrics.jsonl, checkpoints, and the exported policy.
    #[arg(long)]
    pub out: PathBuf,
    /// Hold out the last N demonstrations of each task for validation (overrides
    /// val_episodes); their losses go to metrics.jsonl every run.validate_every steps and at
    /// the end.
    #[arg(long, value_name = "N")]
    pub val_episodes: Option<usize>,
    #[command(flatten)]
    pub run: super::RunArgs,
    /// Training seed (overrides run.seed): initialisation, data order and dropout. Runs of one
    /// visual model with different seeds are merged into one row by `storm report`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Record losses and slot masks to this rerun .rrd file (a build with `--features rerun`).
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    #[command(flatten)]
    pub backbones: BackboneArgs,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

fn absolute(p: &std::path::Path) -> PathBuf {
    p.canonicalize().unwrap_or_else(|_| p.to_path_buf())
}

pub fn run(args: Args, device: &Device, venv: Option<&std::path::Path>) -> Result<()> {
    let run_dir = RunDir::new(&args.out);
    // A requeued job repeats its command line: with --resume these flags must agree with the
    // run's config (start_run names the one that does not).
    let identity = |c: &mut PolicyTrainConfig| {
        if let Some(v) = args.visual {
            c.policy.visual = v;
        }
        if let Some(d) = &args.demos {
            c.demos = Some(absolute(d));
        }
        if let Some(m) = &args.module {
            c.module = Some(absolute(m));
        }
        if let Some(n) = args.val_episodes {
            c.val_episodes = n;
        }
        if let Some(s) = args.seed {
            c.run.seed = s;
        }
    };
    let adjust = |c: &mut PolicyTrainConfig| {
        args.run
            .adjust(args.precision.precision, &mut c.optim, &mut c.run)
    };
    let start = start_run(
        &run_dir,
        args.run.resume,
        args.config.as_deref(),
        identity,
        adjust,
    )?;
    if let Some(n) = &start.notice {
        eprintln!("train-policy: {n}");
    }
    let cfg = start.config;
    cfg.validate()?;
    let Some(demos_dir) = cfg.demos.clone() else {
        bail!("--demos DIR is required (the demonstrations to imitate)");
    };
    let opts = PolicyTrainOptions {
        resume: start.resume,
        stop_at: args.run.stop_at,
        quiet: args.quiet,
        rerun: args.rerun.clone(),
        backbones: args.backbones.overrides(),
    };
    let cache_root = cfg.run.cache_root();
    let nouns_of = super::instruction_nouns(venv)?;
    let (trainer, s) = policy::fit_policy(
        &cfg,
        &demos_dir,
        &run_dir,
        &opts,
        &cache_root,
        nouns_of,
        device,
    )?;
    println!(
        "train-policy ({}): {} steps on {} episodes ({} windows), run in {}",
        cfg.policy.visual,
        s.steps,
        trainer.split.train_episodes().count(),
        trainer.split.train.len(),
        args.out.display()
    );
    if let (Some(a), Some(b)) = (s.first, s.last) {
        println!("  policy loss {:.4} → {:.4}", a.policy_loss, b.policy_loss);
        if let (Some(x), Some(y)) = (a.refine_loss, b.refine_loss) {
            println!("  slot refinement loss {x:.4} → {y:.4}");
        }
    }
    if let Some(v) = s.val {
        let held = trainer.split.held_out.iter().filter(|&&h| h).count();
        print!(
            "  held out {held} episodes ({} windows): policy loss {:.4}, action MSE {:.4}",
            v.windows, v.policy_loss, v.action_mse
        );
        match v.refine_loss {
            Some(r) => println!(", slot refinement loss {r:.4}"),
            None => println!(),
        }
    }
    println!("  policy: {}", args.out.join("policy.json").display());
    Ok(())
}
