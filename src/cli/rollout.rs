//! `storm rollout`: play episodes of one task with a fixed policy and report the success rate,
//! as the evaluation protocol counts it (paper §IV-B: binary success per rollout, mean over
//! rollouts). Episode k is played from seed `seed_base + k`: for MetaWorld that fixes object and
//! goal positions and the shift; for LIBERO it picks official init state (seed mod 50), so 50
//! rollouts visit every init state once.
//!
//! Policies: `expert` (MetaWorld's scripted policies), `zero` (all-zero actions: the arm holds
//! still; LIBERO's settle action) and `random` (uniform in [-1, 1], from the episode's seed), the
//! references any learned policy is compared with. Every episode, successful or not, is
//! written to `--out` when given (our episode format, `storm data inspect --format episodes`),
//! and one JSON line per episode plus a summary line goes to `--log`.
//!
//! The episode loop is the library's (`eval::rollout::play_episode`), the one `storm collect`
//! and `storm eval` use; this file wires flags, the dataset writer and the log.
//!
//! `storm tasks --env metaworld|libero [--suite S]` lists the tasks with their instructions.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::data::episodes::{DatasetInfo, EpisodeMeta, EpisodeWriter};
use crate::envs::{libero, metaworld, python, EpisodeSpec, Shift};
use crate::eval::rollout::{learned_info, play_episode, policy_for, EpisodeOptions};
use crate::eval::sim::{SimSettings, ENVS};
use crate::util::log::MetricsLog;

/// LIBERO runs in its own venv (`.venv-libero`), found without `--python-venv`.
fn venv_for(env: &str) -> python::Venv {
    if env == "libero" {
        python::Venv::Libero
    } else {
        python::Venv::Main
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Simulator: metaworld or libero (LIBERO runs in .venv-libero, made by
    /// scripts/setup-libero.sh).
    #[arg(long, default_value = "metaworld")]
    pub env: String,
    /// LIBERO suite: libero_spatial, libero_object, libero_goal, libero_10, libero_90.
    #[arg(long)]
    pub suite: Option<String>,
    /// Task: a MetaWorld v3 name, or a LIBERO task name or index in its suite.
    #[arg(long)]
    pub task: String,
    /// Rollouts (the paper evaluates 50 per task).
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// expert (MetaWorld's scripted policies), zero, random, or a policy folder written by
    /// `storm train-policy` (its camera and frame size are the defaults then).
    #[arg(long)]
    pub policy: String,
    /// Episode k uses seed seed_base + k.
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    /// Visual shift: none, lighting:dark|bright|coloured|side, texture, distractors:easy|medium|hard.
    #[arg(long, default_value = "none")]
    pub shift: Shift,
    #[command(flatten)]
    pub sim: super::SimArgs,
    /// Stop an episode at its first success (the success-rate protocol) instead of playing on.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub stop_at_success: bool,
    /// Write every episode (images, proprio, actions, states) into this dataset folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// With --out: also record per-frame instance masks, as `storm collect --masks`.
    #[arg(long, requires = "out")]
    pub masks: bool,
    /// JSON-lines results: one line per episode, then a summary line.
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// A rerun recording per episode in this folder (`episode-<k>.rrd`: the first camera's
    /// frames with the policy's slot masks over them); needs a `--features rerun` build.
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    #[command(flatten)]
    pub python: super::PythonArgs,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
}

#[derive(Debug, clap::Args)]
pub struct TasksArgs {
    /// metaworld or libero.
    #[arg(long, default_value = "metaworld")]
    pub env: String,
    /// LIBERO suite (required for libero).
    #[arg(long)]
    pub suite: Option<String>,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

pub fn run(args: Args, device: &candle_core::Device, venv: Option<&Path>) -> Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    if !ENVS.contains(&args.env.as_str()) {
        // Before the policy check: "the expert exists for MetaWorld only" would hide the typo.
        bail!(
            "unknown --env `{}`: expected {}",
            args.env,
            ENVS.join(" or ")
        );
    }
    if let Some(dir) = &args.rerun {
        // Before any episode runs: a build without rerun cannot honour the flag.
        crate::viz::ensure_built(dir)?;
    }
    let learned = learned_info(&args.policy)?;
    let request = args.sim.request(&args.env, args.suite.as_deref(), None);
    let settings = SimSettings::for_policy(&args.policy, learned.as_ref(), &request)?;
    if args.env == "metaworld" {
        metaworld::instruction(&args.task)?;
    }
    if args.policy == "expert" && args.env != "metaworld" {
        // LIBERO's demonstrations are human teleoperation; it ships no scripted policies.
        bail!("--policy expert exists for MetaWorld only (use zero or random)");
    }
    python::start_in(venv, venv_for(&args.env))?;
    let mut sim = settings.build(&args.task)?;
    let mut policy = policy_for(&args.policy, &mut sim, device)?;
    let task = sim.task().to_string();
    let instruction = sim.env().instruction().to_string();
    let action_dim = sim.env().action_dim();
    let render = &settings.render;
    let mut log = match &args.log {
        Some(p) => {
            Some(MetricsLog::open(p, None).with_context(|| format!("opening {}", p.display()))?)
        }
        None => None,
    };
    let mut writer: Option<EpisodeWriter> = None;
    let bar = crate::util::progress::bar(args.episodes as u64, "rollout");
    bar.set_message(task.clone());
    let t0 = Instant::now();
    let mut successes = 0usize;
    for k in 0..args.episodes {
        let seed = args.seed_base + k as u64;
        let spec = EpisodeSpec {
            seed,
            shift: args.shift,
        };
        let opts = EpisodeOptions {
            stop_at_success: args.stop_at_success,
            keep_frames: args.out.is_some(),
            video_camera: args.rerun.as_ref().map(|_| render.cameras[0].clone()),
            masks: args.masks,
            recording: args
                .rerun
                .as_ref()
                .map(|d| d.join(format!("episode-{k:03}.rrd"))),
        };
        let out = play_episode(sim.env(), policy.as_mut(), &spec, &opts, |_| {})?;
        successes += out.success as usize;
        if let (Some(dest), Some(buffer)) = (&args.out, &out.buffer) {
            let w = match &mut writer {
                Some(w) => w,
                None => writer.insert(EpisodeWriter::create_or_open(
                    dest,
                    with_masks(
                        args.masks,
                        &settings.env,
                        DatasetInfo::new(
                            &settings.env,
                            settings.fps(),
                            serde_json::to_value(render)?,
                            &args.shift.to_string(),
                            &render.cameras,
                            (render.height, render.width),
                            settings.proprio_dim(),
                            out.last.state.len(),
                            0, // physics state size differs per task; see each file
                            action_dim,
                        ),
                    ),
                )?),
            };
            w.write(
                buffer,
                EpisodeMeta {
                    task: task.clone(),
                    instruction: instruction.clone(),
                    slot: k,
                    seed,
                    failed_seeds: vec![],
                    shift: args.shift.to_string(),
                    shift_params: out.params.clone(),
                    length: 0,
                    success_step: None,
                    policy: policy.name(),
                },
            )?;
        }
        if let Some(l) = log.as_mut() {
            l.write(&json!({
                "episode": k, "seed": seed, "task": task, "env": settings.env,
                "policy": policy.name(), "shift": args.shift.to_string(),
                "params": out.params, "success": out.success, "success_step": out.success_step,
                "steps": out.steps,
            }))?;
        }
        bar.inc(1);
        bar.set_message(format!("{task}: {successes}/{} succeeded", k + 1));
    }
    bar.finish();
    sim.env().close();
    if let Some(w) = &writer {
        w.write_index()?;
    }
    let rate = successes as f64 / args.episodes as f64;
    let summary = json!({
        "summary": true, "env": settings.env, "task": task, "instruction": instruction,
        "policy": policy.name(), "shift": args.shift.to_string(),
        "episodes": args.episodes, "successes": successes, "success_rate": rate,
        "seconds": t0.elapsed().as_secs_f64(),
    });
    if let Some(l) = log.as_mut() {
        l.write(&summary)?;
    }
    println!(
        "{task} ({}): {successes}/{} episodes succeeded ({:.1}%) with the {} policy",
        args.shift,
        args.episodes,
        100.0 * rate,
        policy.name()
    );
    Ok(())
}

pub fn run_tasks(args: TasksArgs, venv: Option<&Path>) -> Result<()> {
    match args.env.as_str() {
        "metaworld" => {
            if args.suite.is_some() {
                bail!("--suite is for LIBERO");
            }
            for (name, instruction) in metaworld::instructions() {
                println!("{name}\t{instruction}");
            }
        }
        "libero" => {
            let Some(suite) = &args.suite else {
                bail!("--env libero needs --suite ({})", libero::SUITES.join(", "));
            };
            if !libero::SUITES.contains(&suite.as_str()) {
                bail!(
                    "unknown LIBERO suite `{suite}`; known: {}",
                    libero::SUITES.join(", ")
                );
            }
            python::start_in(venv, python::Venv::Libero)?;
            for t in libero::tasks(suite)? {
                println!("{}\t{}\t{}", t.index, t.name, t.instruction);
            }
        }
        other => bail!("unknown --env `{other}`: expected metaworld or libero"),
    }
    Ok(())
}

fn with_masks(masks: bool, env: &str, info: DatasetInfo) -> DatasetInfo {
    if masks {
        info.with_masks(super::collect::masks_info(env))
    } else {
        info
    }
}
