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
//! `storm tasks --env metaworld|libero [--suite S]` lists the tasks with their instructions.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde_json::json;

use crate::data::episodes::{DatasetInfo, EpisodeBuffer, EpisodeMeta, EpisodeWriter};
use crate::envs::render::RenderPreset;
use crate::envs::{
    libero, metaworld, python, Env, EpisodeSpec, Libero, LiberoConfig, MetaWorld, MetaWorldConfig,
    RenderConfig, Shift,
};
use crate::policy::rollout::load_policy;
use crate::util::log::MetricsLog;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Simulator: metaworld or libero (LIBERO needs its venv: --python-venv .venv-libero).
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
    /// `storm train-policy`.
    #[arg(long)]
    pub policy: String,
    /// Episode k uses seed seed_base + k.
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    /// Visual shift: none, lighting:dark|bright|coloured|side, texture, distractors:easy|medium|hard.
    #[arg(long, default_value = "none")]
    pub shift: Shift,
    /// Cameras (default: corner4 for MetaWorld; agentview,robot0_eye_in_hand for LIBERO).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Option<Vec<String>>,
    /// Image size (default: 224 MetaWorld, 128 LIBERO).
    #[arg(long)]
    pub size: Option<usize>,
    /// Render recipe: fast or default (MetaWorld's default: fast; LIBERO renders with
    /// robosuite's own renderer, `default` only).
    #[arg(long)]
    pub render: Option<String>,
    /// Steps per episode (default: 500 MetaWorld, 600 LIBERO).
    #[arg(long)]
    pub horizon: Option<usize>,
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
}

#[derive(Debug, clap::Args)]
pub struct TasksArgs {
    /// metaworld or libero.
    #[arg(long, default_value = "metaworld")]
    pub env: String,
    /// LIBERO suite (required for libero).
    #[arg(long)]
    pub suite: Option<String>,
}

enum Sim {
    MetaWorld(MetaWorld),
    Libero(Libero),
}

impl Sim {
    fn env(&mut self) -> &mut dyn Env {
        match self {
            Sim::MetaWorld(e) => e,
            Sim::Libero(e) => e,
        }
    }
    fn name(&self) -> &'static str {
        match self {
            Sim::MetaWorld(_) => "metaworld",
            Sim::Libero(_) => "libero",
        }
    }
    fn task(&self) -> String {
        match self {
            Sim::MetaWorld(e) => e.config().task.clone(),
            Sim::Libero(e) => e.task_name().to_string(),
        }
    }
    fn params(&self) -> serde_json::Value {
        match self {
            Sim::MetaWorld(e) => e.shift_params().clone(),
            Sim::Libero(e) => e.episode_params().clone(),
        }
    }
}

fn build(args: &Args) -> Result<(Sim, RenderConfig, f32, usize)> {
    let preset: Option<RenderPreset> = args.render.as_deref().map(str::parse).transpose()?;
    match args.env.as_str() {
        "metaworld" => {
            if args.suite.is_some() {
                bail!("--suite is for LIBERO; MetaWorld tasks are named directly");
            }
            metaworld::instruction(&args.task)?;
            let cameras = args
                .cameras
                .clone()
                .unwrap_or_else(|| vec!["corner4".into()]);
            let size = args.size.unwrap_or(224);
            let render =
                RenderConfig::new(cameras, size, size, preset.unwrap_or(RenderPreset::Fast));
            let mut cfg = MetaWorldConfig::new(&args.task, render.clone());
            if let Some(h) = args.horizon {
                cfg.horizon = h;
            }
            let env = MetaWorld::new(&cfg)?;
            Ok((
                Sim::MetaWorld(env),
                render,
                metaworld::FPS,
                metaworld::PROPRIO_DIM,
            ))
        }
        "libero" => {
            let Some(suite) = &args.suite else {
                bail!("--env libero needs --suite ({})", libero::SUITES.join(", "));
            };
            if preset.is_some_and(|p| p != RenderPreset::Default) {
                bail!("LIBERO renders with robosuite's own renderer: --render default only");
            }
            let mut cfg = LiberoConfig::new(suite, &args.task, args.size.unwrap_or(128));
            if let Some(c) = &args.cameras {
                cfg.render.cameras = c.clone();
            }
            if let Some(h) = args.horizon {
                cfg.horizon = h;
            }
            let env = Libero::new(&cfg)?;
            Ok((
                Sim::Libero(env),
                cfg.render,
                libero::FPS,
                libero::PROPRIO_DIM,
            ))
        }
        other => bail!("unknown --env `{other}`: expected metaworld or libero"),
    }
}

pub fn run(args: Args, device: &candle_core::Device, venv: Option<&Path>) -> Result<()> {
    if args.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    if args.policy == "expert" && args.env != "metaworld" {
        // LIBERO's demonstrations are human teleoperation; it ships no scripted policies.
        bail!("--policy expert exists for MetaWorld only (use zero or random)");
    }
    python::start(venv)?;
    let (mut sim, render, fps, proprio_dim) = build(&args)?;
    let task = sim.task();
    let instruction = sim.env().instruction().to_string();
    let action_dim = sim.env().action_dim();
    let mut policy = load_policy(&args.policy, sim.name(), &task, action_dim, device)?;
    let policy_name = policy.name();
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
        let mut obs = sim.env().reset(&spec)?;
        let params = sim.params();
        policy.reset(&instruction, seed)?;
        let mut buffer = args.out.as_ref().map(|_| EpisodeBuffer::new());
        // After the reset: LIBERO reloads its model at every reset.
        let entities = match (&sim, args.masks) {
            (Sim::MetaWorld(e), true) => Some(e.mask_entities()?),
            (Sim::Libero(e), true) => Some(e.mask_entities()?),
            (_, false) => None,
        };
        let mut success_step = None;
        let mut steps = 0;
        loop {
            // The masks of the frame the action is taken in, rendered before the step.
            let masks = match (&sim, &entities) {
                (Sim::MetaWorld(e), Some(_)) => Some(e.masks()?),
                (Sim::Libero(e), Some(_)) => Some(e.masks()?),
                (_, None) => None,
            };
            let action = policy.act(&obs)?;
            let step = sim.env().step(&action)?;
            if let Some(b) = buffer.as_mut() {
                b.push(&obs.frame, &action, step.reward, step.success_now)?;
                if let (Some(e), Some(m)) = (&entities, &masks) {
                    b.push_masks(e, m)?;
                }
            }
            steps += 1;
            if step.success && success_step.is_none() {
                success_step = Some(steps - 1);
            }
            obs = step.observation;
            if step.done || (args.stop_at_success && step.success) {
                break;
            }
        }
        let success = success_step.is_some();
        successes += success as usize;
        if let (Some(out), Some(buffer)) = (&args.out, buffer) {
            let w = match &mut writer {
                Some(w) => w,
                None => writer.insert(EpisodeWriter::create_or_open(
                    out,
                    with_masks(
                        args.masks,
                        &args.env,
                        DatasetInfo::new(
                            sim.name(),
                            fps,
                            serde_json::to_value(&render)?,
                            &args.shift.to_string(),
                            &render.cameras,
                            (render.height, render.width),
                            proprio_dim,
                            obs.frame.state.len(),
                            0, // physics state size differs per task; see each file
                            action_dim,
                        ),
                    ),
                )?),
            };
            w.write(
                &buffer,
                EpisodeMeta {
                    task: task.clone(),
                    instruction: instruction.clone(),
                    slot: k,
                    seed,
                    failed_seeds: vec![],
                    shift: args.shift.to_string(),
                    shift_params: params.clone(),
                    length: 0,
                    success_step: None,
                    policy: policy_name.clone(),
                },
            )?;
        }
        if let Some(l) = log.as_mut() {
            l.write(&json!({
                "episode": k, "seed": seed, "task": task, "env": sim.name(),
                "policy": policy_name, "shift": args.shift.to_string(),
                "params": params, "success": success, "success_step": success_step, "steps": steps,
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
        "summary": true, "env": sim.name(), "task": task, "instruction": instruction,
        "policy": policy_name, "shift": args.shift.to_string(),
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
        policy_name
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
            python::start(venv)?;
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
