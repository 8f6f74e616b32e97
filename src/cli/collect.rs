//! `storm collect`: scripted-expert demonstrations into an episode dataset (data::episodes).
//!
//! Demonstration `slot` k of a task is played from seed `seed_base + 1000·k + attempt`, attempt
//! 0, 1, … until the expert succeeds (at most `--max-attempts`); failed runs are discarded and
//! their seeds recorded. Slots are independent, so a rerun skips the slots already on disk
//! (resume), and `--workers N` runs N processes of this binary that take every N-th slot, each
//! with its own interpreter and GL context (a GL context does not survive a fork, and two
//! threads would serialise on the GIL anyway). An episode stops at the first success; each is
//! played by the library's episode loop (`eval::rollout::play_episode`) with the `Expert` policy.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use crate::data::episodes::{DatasetInfo, EpisodeBuffer, EpisodeMeta, EpisodeWriter, MasksInfo};
use crate::envs::metaworld::{self, FPS, PROPRIO_DIM};
use crate::envs::render::RenderPreset;
use crate::envs::{python, Env, EpisodeSpec, MetaWorld, MetaWorldConfig, RenderConfig, Shift};
use crate::eval::rollout::{play_episode, EpisodeOptions};
use crate::policy::fixed::Expert;

/// MetaWorld's observation and action sizes (checked against each env at creation).
const STATE_DIM: usize = 39;
const ACTION_DIM: usize = 4;
/// Seeds of one slot's attempts stay within a block of this size.
const SEED_STRIDE: u64 = 1000;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Simulator: `metaworld` (LIBERO has no scripted experts; see `storm rollout`).
    #[arg(long, default_value = "metaworld")]
    pub env: String,
    /// Comma-separated task names, e.g. `pick-place-v3,drawer-open-v3`.
    #[arg(long, value_delimiter = ',', required = true)]
    pub tasks: Vec<String>,
    /// Successful demonstrations per task.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Dataset folder (created, or extended when it exists with the same settings).
    #[arg(long)]
    pub out: PathBuf,
    /// Shift setting: none, lighting:dark, texture, distractors:medium, ... or components joined
    /// by `+`, e.g. camera:pose=2+noise:gaussian=1 (docs/shifts.md).
    #[arg(long, default_value = "none")]
    pub shift: Shift,
    /// Comma-separated camera names (MetaWorld: topview, corner, corner2, corner3, corner4,
    /// behindGripper, gripperPOV).
    /// The default, corner4, is the close view that LeRobot and lerobot/metaworld_mt50 get by
    /// moving corner2 to (0.75, 0.075, 0.7); plain corner2 shows the puck as a few pixels.
    #[arg(long, value_delimiter = ',', default_value = "corner4")]
    pub cameras: Vec<String>,
    /// Image width and height in pixels.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Render recipe: fast (no shadows, no MSAA) or default (MuJoCo's look, ~10x slower).
    #[arg(long, default_value = "fast")]
    pub render: String,
    /// First seed; slot k uses seeds seed_base + 1000 k + attempt.
    #[arg(long, default_value_t = 0)]
    pub seed_base: u64,
    /// Expert runs per slot before the slot is reported as failed.
    #[arg(long, default_value_t = 20)]
    pub max_attempts: u64,
    /// Worker processes.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Also record per-frame instance masks (`observation.masks.<camera>`, entity ids grouped
    /// at body level: the robot, the table, each task object), for `storm discover --dataset
    /// episodes`.
    #[arg(long)]
    pub masks: bool,
    /// Dataset format of --out: `episodes` (storm's) or `lerobot` (LeRobot v3, AV1 video; the
    /// episodes are collected, and resumed, in the storm folder `OUT.storm-episodes` beside it, then
    /// exported as `storm data export --lerobot OUT` does).
    #[arg(long, value_enum, default_value = "episodes")]
    pub format: OutFormat,
    /// Internal: run as worker I of N (`I/N`), spawned by a parent `storm collect`.
    #[arg(long, hide = true)]
    pub worker: Option<String>,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum OutFormat {
    Episodes,
    Lerobot,
}

/// The storm episode folder that `--format lerobot` collects into, beside OUT.
pub fn lerobot_episodes_dir(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".storm-episodes");
    out.with_file_name(name)
}

struct Plan {
    render: RenderConfig,
    info: DatasetInfo,
    jobs: Vec<(String, usize)>,
}

fn plan(args: &Args) -> Result<Plan> {
    if args.env == "libero" {
        bail!(
            "collect records scripted experts, and LIBERO has none: import its human demonstrations \
             with `storm data import --hdf5 FILE`, or play episodes with `storm rollout --env libero`"
        );
    }
    if args.env != "metaworld" {
        bail!(
            "unknown --env `{}`: only `metaworld` is available",
            args.env
        );
    }
    for t in &args.tasks {
        metaworld::instruction(t)?;
    }
    if args.episodes == 0 || args.max_attempts == 0 || args.max_attempts > SEED_STRIDE {
        bail!("--episodes must be > 0 and --max-attempts in 1..={SEED_STRIDE}");
    }
    let preset: RenderPreset = args.render.parse()?;
    let render = RenderConfig::new(args.cameras.clone(), args.size, args.size, preset);
    render.validate()?;
    let info = DatasetInfo::new(
        "metaworld",
        FPS,
        serde_json::to_value(&render)?,
        &args.shift.to_string(),
        &render.cameras,
        (render.height, render.width),
        PROPRIO_DIM,
        STATE_DIM,
        0, // physics state size differs per task (nq + nv + 7 nmocap); see each file
        ACTION_DIM,
    );
    let info = if args.masks {
        info.with_masks(masks_info("metaworld"))
    } else {
        info
    };
    let jobs = args
        .tasks
        .iter()
        .flat_map(|t| (0..args.episodes).map(move |k| (t.clone(), k)))
        .collect();
    Ok(Plan { render, info, jobs })
}

/// What `meta/info.json` says about the masks of a dataset of `env`.
pub fn masks_info(env: &str) -> MasksInfo {
    let robot = if env == "libero" {
        "the Panda's (robot0_, mount0_, gripper0_ bodies)"
    } else {
        "the Sawyer's (right_arm_base_link's root, pedestal and gripper included)"
    };
    let named = if env == "libero" {
        "every other one is named by its root body without `_<n>_main` (akita_black_bowl_1_main: \
         \"akita black bowl\")"
    } else {
        "tablelink \"table\", RetainingWall \"wall\", every other one is named by its root body"
    };
    MasksInfo {
        source: "storm's MuJoCo segmentation rendering (geoms and sites), grouped by body".into(),
        grouping: format!(
            "each child subtree of the world body is one entity: {robot} is \"robot arm\", \
             storm's distractors \"distractor\", {named}; world-body geoms (floor), mocap \
             bodies and empty pixels are background, id 0; each episode's header lists its \
             entity table (storm.masks)"
        ),
    }
}

pub fn run(args: Args, venv: Option<&Path>) -> Result<()> {
    if args.format == OutFormat::Lerobot {
        let episodes = lerobot_episodes_dir(&args.out);
        let inner = Args {
            out: episodes.clone(),
            format: OutFormat::Episodes,
            ..args.clone()
        };
        run(inner, venv)?;
        let ffmpeg = super::data::ffmpeg_if(true, venv)?;
        let r = crate::data::lerobot::export(
            &episodes,
            &args.out,
            &crate::data::lerobot::ExportOptions::default(),
            ffmpeg.as_ref(),
        )?;
        eprintln!(
            "LeRobot dataset {}: {} episodes, {} frames (from {})",
            args.out.display(),
            r.episodes,
            r.frames,
            episodes.display()
        );
        return Ok(());
    }
    let plan = plan(&args)?;
    let writer = EpisodeWriter::create_or_open(&args.out, plan.info.clone())?;
    if let Some(w) = &args.worker {
        let (i, n) = w
            .split_once('/')
            .and_then(|(i, n)| Some((i.parse::<usize>().ok()?, n.parse::<usize>().ok()?)))
            .filter(|(i, n)| i < n)
            .ok_or_else(|| anyhow!("bad --worker `{w}`: expected I/N with I < N"))?;
        let jobs: Vec<_> = plan
            .jobs
            .iter()
            .enumerate()
            .filter(|(j, _)| j % n == i)
            .map(|(_, x)| x.clone())
            .collect();
        return collect_jobs(&args, &plan.render, &writer, &jobs, venv, false);
    }
    let stale = writer.remove_stale_temporaries()?;
    if stale > 0 {
        eprintln!("removed {stale} temporary file(s) of an interrupted run");
    }
    let todo: Vec<_> = plan
        .jobs
        .iter()
        .filter(|(t, k)| !writer.exists(t, *k))
        .cloned()
        .collect();
    if todo.len() < plan.jobs.len() {
        eprintln!(
            "resuming: {} of {} episodes already in {}",
            plan.jobs.len() - todo.len(),
            plan.jobs.len(),
            args.out.display()
        );
    }
    let t0 = Instant::now();
    let result = if args.workers <= 1 || todo.len() <= 1 {
        collect_jobs(&args, &plan.render, &writer, &todo, venv, true)
    } else {
        spawn_workers(&args, &writer, &plan.jobs, venv)
    };
    let n = writer.write_index()?;
    result?;
    eprintln!(
        "{} episodes in {} ({} new in {:.1}s)",
        n,
        args.out.display(),
        todo.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn collect_jobs(
    args: &Args,
    render: &RenderConfig,
    writer: &EpisodeWriter,
    jobs: &[(String, usize)],
    venv: Option<&Path>,
    show_progress: bool,
) -> Result<()> {
    let jobs: Vec<_> = jobs.iter().filter(|(t, k)| !writer.exists(t, *k)).collect();
    if jobs.is_empty() {
        return Ok(());
    }
    python::start(venv)?;
    let bar = show_progress.then(|| crate::util::progress::bar(jobs.len() as u64, "collect"));
    let mut env: Option<MetaWorld> = None;
    let mut failed = Vec::new();
    for (task, slot) in jobs {
        if env.as_ref().map(|e| &e.config().task) != Some(task) {
            if let Some(mut old) = env.take() {
                old.close();
            }
            let e = MetaWorld::new(&MetaWorldConfig::new(task, render.clone()))?;
            env = Some(e);
        }
        let env = env.as_mut().expect("env just built");
        if let Some(b) = &bar {
            b.set_message(format!("{task} #{slot}"));
        }
        match demo(args, env, *slot)? {
            Some((buffer, meta)) => {
                writer.write(&buffer, meta)?;
            }
            None => failed.push(format!("{task} slot {slot}")),
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish();
    }
    if let Some(mut e) = env {
        e.close();
    }
    if !failed.is_empty() {
        bail!(
            "the expert failed {} times in a row on {} slot(s): {}",
            args.max_attempts,
            failed.len(),
            failed.join(", ")
        );
    }
    Ok(())
}

/// One slot: expert runs from successive seeds until one succeeds (None if none does).
fn demo(
    args: &Args,
    env: &mut MetaWorld,
    slot: usize,
) -> Result<Option<(EpisodeBuffer, EpisodeMeta)>> {
    let task = env.config().task.clone();
    let mut expert = Expert::new("metaworld", &task)?;
    // A demonstration ends at the expert's first success, as MetaWorld's own scripts stop.
    let opts = EpisodeOptions {
        stop_at_success: true,
        keep_frames: true,
        video_camera: None,
        masks: args.masks,
        recording: None,
    };
    let mut failed_seeds = Vec::new();
    for attempt in 0..args.max_attempts {
        let seed = args.seed_base + SEED_STRIDE * slot as u64 + attempt;
        let spec = EpisodeSpec {
            seed,
            shift: args.shift,
        };
        let out = play_episode(env, &mut expert, &spec, &opts, |_| {})?;
        if out.last.state.len() != STATE_DIM {
            bail!(
                "{task}: observation has {} values, expected {STATE_DIM}",
                out.last.state.len()
            );
        }
        if out.success {
            let meta = EpisodeMeta {
                task: task.clone(),
                instruction: env.instruction().to_string(),
                slot,
                seed,
                failed_seeds,
                shift: args.shift.to_string(),
                shift_params: out.params,
                length: 0,
                success_step: None,
                policy: env.policy_name().to_string(),
            };
            let buffer = out.buffer.expect("keep_frames was set");
            return Ok(Some((buffer, meta)));
        }
        failed_seeds.push(seed);
    }
    Ok(None)
}

/// Run `args.workers` child processes of this binary over disjoint slots; the parent shows
/// progress by counting finished episode files.
fn spawn_workers(
    args: &Args,
    writer: &EpisodeWriter,
    jobs: &[(String, usize)],
    venv: Option<&Path>,
) -> Result<()> {
    let exe = std::env::current_exe().context("locating the storm binary")?;
    let venv = python::resolve_venv(venv)?;
    let venv = venv.canonicalize().unwrap_or(venv);
    let n = args.workers;
    let mut children = Vec::new();
    for i in 0..n {
        let mut cmd = Command::new(&exe);
        cmd.arg("--python-venv")
            .arg(&venv)
            .arg("collect")
            .arg("--env")
            .arg(&args.env)
            .arg("--tasks")
            .arg(args.tasks.join(","))
            .arg("--episodes")
            .arg(args.episodes.to_string())
            .arg("--out")
            .arg(&args.out)
            .arg("--shift")
            .arg(args.shift.to_string())
            .arg("--cameras")
            .arg(args.cameras.join(","))
            .arg("--size")
            .arg(args.size.to_string())
            .arg("--render")
            .arg(&args.render)
            .arg("--seed-base")
            .arg(args.seed_base.to_string())
            .arg("--max-attempts")
            .arg(args.max_attempts.to_string())
            .arg("--worker")
            .arg(format!("{i}/{n}"));
        if args.masks {
            cmd.arg("--masks");
        }
        children.push(
            cmd.spawn()
                .with_context(|| format!("starting worker {i}"))?,
        );
    }
    let done = || jobs.iter().filter(|(t, k)| writer.exists(t, *k)).count() as u64;
    let bar = crate::util::progress::bar(jobs.len() as u64, "collect");
    let mut failures = Vec::new();
    let mut running: Vec<_> = children.into_iter().enumerate().collect();
    while !running.is_empty() {
        std::thread::sleep(Duration::from_millis(500));
        bar.set_position(done());
        let mut still = Vec::new();
        for (i, mut c) in running {
            match c.try_wait()? {
                Some(status) if !status.success() => {
                    failures.push(format!("worker {i} exited with {status}"))
                }
                Some(_) => {}
                None => still.push((i, c)),
            }
        }
        running = still;
    }
    bar.set_position(done());
    bar.finish();
    if !failures.is_empty() {
        bail!(
            "{} (finished episodes are kept; rerun to resume)",
            failures.join("; ")
        );
    }
    Ok(())
}
