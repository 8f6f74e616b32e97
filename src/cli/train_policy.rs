//! `storm train-policy`: stage 2 (paper §III-C) on a demonstration folder, resumable.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use candle_core::Device;

use super::discover::BackboneArgs;
use super::pretrain::default_cache_dir;
use crate::checkpoint::RunDir;
use crate::envs::{nouns, python};
use crate::policy::visual::VisualKind;
use crate::train::policy::{self, PolicyTrainConfig, PolicyTrainOptions, Trainer};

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
    /// Total training steps (overrides optim.steps).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Training seed (overrides run.seed): initialisation, data order and dropout. Runs of one
    /// visual model with different seeds are merged into one row by `storm report`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this step as an interruption would (the schedule still spans optim.steps).
    #[arg(long)]
    pub stop_at: Option<u64>,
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
    let mut cfg: PolicyTrainConfig = if args.resume {
        if run_dir.latest().is_err() {
            bail!(
                "{}: no run to resume here (no checkpoint)",
                args.out.display()
            );
        }
        run_dir.read_config()?
    } else {
        let Some(path) = &args.config else {
            bail!("--config is required unless --resume is given")
        };
        if run_dir.latest().is_ok() {
            bail!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                args.out.display()
            );
        }
        let mut c: PolicyTrainConfig = crate::util::config::load_toml(path)?;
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
        c
    };
    if args.resume
        && (args.visual.is_some()
            || args.module.is_some()
            || args.demos.is_some()
            || args.val_episodes.is_some()
            || args.seed.is_some())
    {
        bail!(
            "--resume continues the run as configured in {}: drop --visual, --module, --demos, --val-episodes and --seed",
            run_dir.config_path().display()
        );
    }
    if let Some(s) = args.steps {
        cfg.optim.steps = s;
    }
    if let Some(p) = args.precision.precision {
        cfg.run.precision = p;
    }
    cfg.validate()?;
    let Some(demos_dir) = cfg.demos.clone() else {
        bail!("--demos DIR is required (the demonstrations to imitate)");
    };
    let opts = PolicyTrainOptions {
        resume: args.resume,
        stop_at: args.stop_at,
        quiet: args.quiet,
        rerun: args.rerun.clone(),
        backbones: args.backbones.overrides(),
    };
    let (models, models_cfg, module) = policy::resolve_models(&cfg, &opts, device)?;
    let cache_root = cfg.run.cache_dir.clone().unwrap_or_else(default_cache_dir);
    let demos = policy::load_demos(
        &demos_dir,
        &cfg,
        &models,
        &models_cfg,
        &cache_root,
        device,
        args.quiet,
    )?;
    // The nouns that condition the slots: spaCy over each instruction, plus "robot arm".
    python::start(venv)?;
    let mut noun_map = BTreeMap::new();
    for (_, instr, _) in &demos.episodes {
        if !noun_map.contains_key(instr) {
            noun_map.insert(instr.clone(), nouns::nouns(instr)?);
        }
    }
    let mut trainer = Trainer::new(
        &cfg,
        &demos,
        &models,
        &models_cfg,
        module,
        &noun_map,
        device,
    )?;
    let s = policy::train(&mut trainer, &demos, &models, &run_dir, &opts)?;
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
