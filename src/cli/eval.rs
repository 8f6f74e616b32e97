//! `storm eval`: success rates of a policy over seeded episodes, in distribution and under
//! visual shifts, in the layout of the paper's tables (library: `crate::eval::{plan, records,
//! workers, results}`). This file only turns flags into a plan and wires the pieces.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use crate::envs::{python, Shift};
use crate::eval::plan::{check_seed_overlap, grid, Shard};
use crate::eval::records::{item_states, Claim, ItemState, Manifest, RecordLog, Status, FORMAT};
use crate::eval::results::Results;
use crate::eval::rollout::{learned_info, policy_for};
use crate::eval::sim::SimSettings;
use crate::eval::suite::Suite;
use crate::eval::workers::{run_pool, serve, Job};

/// Collect's demonstrations use seeds `seed_base + 1000·slot + attempt` (below 50 000 for 50
/// demos from seed base 0); evaluation starts far above them. 10^6 is a multiple of 50, so
/// LIBERO's 50 episodes still visit every official init state once.
pub const DEFAULT_SEED_BASE: u64 = 1_000_000;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// A fixed policy (expert, zero, random) or a `storm train-policy` folder (whose camera and
    /// frame size are then the defaults, and whose demonstration seeds evaluation avoids).
    #[arg(long, required_unless_present = "worker_of")]
    pub policy: Option<String>,
    /// Simulator (default: the suite's; else metaworld).
    #[arg(long)]
    pub env: Option<String>,
    /// A suite of configs/suites (metaworld10, libero90, libero-spatial, libero-object,
    /// libero-goal, libero-10, cpu-smoke, metaworld-robustness) or a suite TOML file.
    #[arg(long, conflicts_with = "tasks")]
    pub suite: Option<String>,
    /// Tasks instead of a suite (MetaWorld names; LIBERO names or indices, with --libero-suite).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Option<Vec<String>>,
    /// LIBERO suite of --tasks (libero_spatial, libero_object, libero_goal, libero_10, libero_90).
    #[arg(long)]
    pub libero_suite: Option<String>,
    /// Episodes per task and shift (default: the suite's; else 50, the paper's).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Settings: none (ID) and shifts, e.g. none,distractors:medium,lighting:dark,texture or
    /// camera:pose=2+noise:gaussian=1 (docs/shifts.md; default: the suite's; else none).
    #[arg(long, value_delimiter = ',')]
    pub shifts: Option<Vec<Shift>>,
    /// Evaluation folder: eval.json, episodes.jsonl, results.json, results.md, videos/. A rerun
    /// into it resumes; one with more tasks, shifts or episodes (an unsharded run, all else the
    /// same) grows it, keeping the episodes already played.
    #[arg(long, required_unless_present = "worker_of")]
    pub out: Option<PathBuf>,
    /// Worker processes.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Play only shard I of N of the (task, shift, episode) grid (merge with `storm report`).
    #[arg(long)]
    pub shard: Option<Shard>,
    /// Keep the first N episodes of each (task, shift) as MP4 (first camera).
    #[arg(long, default_value_t = 0)]
    pub record: usize,
    /// Episode k uses seed seed_base + k.
    #[arg(long, default_value_t = DEFAULT_SEED_BASE)]
    pub seed_base: u64,
    /// Evaluate even on seeds the policy's demonstrations used.
    #[arg(long)]
    pub allow_seed_overlap: bool,
    /// Attempts per episode when a worker crashes or the simulator raises.
    #[arg(long, default_value_t = 3)]
    pub max_attempts: u32,
    /// Row name in tables (default: the policy's name).
    #[arg(long)]
    pub name: Option<String>,
    #[command(flatten)]
    pub sim: super::SimArgs,
    /// End an episode at its first success (the success-rate protocol).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub stop_at_success: bool,
    /// Internal: serve episodes of the evaluation in DIR (spawned by `storm eval`).
    #[arg(long, hide = true)]
    pub worker_of: Option<PathBuf>,
    #[arg(long, hide = true, default_value_t = 0)]
    pub worker_index: usize,
    #[command(flatten)]
    pub compute: super::ComputeArgs,
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

/// Everything the flags and the suite decide, checked before any rollout.
fn manifest(args: &Args, venv: Option<&Path>) -> Result<Manifest> {
    let mut policy = args.policy.clone().expect("clap requires --policy");
    let learned = learned_info(&policy)?;
    if learned.is_some() {
        // Workers run elsewhere: the folder by its absolute path.
        policy = Path::new(&policy)
            .canonicalize()
            .with_context(|| format!("--policy {policy}"))?
            .display()
            .to_string();
    }
    let suite = args.suite.as_deref().map(Suite::load).transpose()?;
    let env = match (&suite, &args.env) {
        (Some(s), Some(e)) if &s.env != e => {
            bail!("--env {e} but suite `{}` is for {}", s.name, s.env)
        }
        (Some(s), _) => s.env.clone(),
        (None, e) => e.clone().unwrap_or_else(|| "metaworld".into()),
    };
    let libero_suite = match (&suite, &args.libero_suite) {
        (Some(s), Some(_)) => bail!("--libero-suite is set by suite `{}`", s.name),
        (Some(s), None) => s.libero_suite.clone(),
        (None, l) => l.clone(),
    };
    let horizon = suite.as_ref().and_then(|s| s.horizon);
    let request = args.sim.request(&env, libero_suite.as_deref(), horizon);
    let sim = SimSettings::for_policy(&policy, learned.as_ref(), &request)?;
    if sim.libero_suite.is_some() {
        // LIBERO's task list comes from its BDDL files, in LIBERO's own venv.
        python::start_in(venv, python::Venv::Libero)?;
    }
    let known = sim.known_tasks()?;
    let requested: Vec<String> = match (&suite, &args.tasks) {
        (Some(s), _) if s.tasks.is_empty() => known.clone(),
        (Some(s), _) => s.tasks.clone(),
        (None, Some(t)) => t.clone(),
        (None, None) => bail!("give --suite or --tasks"),
    };
    let tasks = requested
        .iter()
        .map(|t| sim.canonical_task(t, &known))
        .collect::<Result<Vec<_>, _>>()?;
    if policy == "expert" && env != "metaworld" {
        bail!("--policy expert exists for MetaWorld only (LIBERO ships no scripted experts)");
    }
    let episodes = args
        .episodes
        .or(suite.as_ref().map(|s| s.episodes))
        .unwrap_or(50);
    let shifts = args
        .shifts
        .clone()
        .or(suite.as_ref().map(|s| s.shifts.clone()))
        .unwrap_or_else(|| vec![Shift::None]);
    if episodes == 0 || shifts.is_empty() || tasks.is_empty() || args.max_attempts == 0 {
        bail!("--episodes, --shifts, the tasks and --max-attempts must not be empty or 0");
    }
    let mut seen = std::collections::BTreeSet::new();
    if let Some(dup) = tasks.iter().find(|t| !seen.insert(*t)) {
        bail!("task `{dup}` is listed twice");
    }
    let mut seen = std::collections::HashSet::new();
    if let Some(dup) = shifts.iter().find(|s| !seen.insert(**s)) {
        bail!("shift `{dup}` is listed twice");
    }
    // The fixed policies were trained on nothing; a learned policy brings its demo seeds.
    let demo_seeds = learned
        .as_ref()
        .map(|i| i.demo_seeds.clone())
        .unwrap_or_default();
    if let Some(info) = &learned {
        if !sim.render.cameras.contains(&info.camera) {
            bail!(
                "{policy}: the policy sees camera `{}`, this evaluation renders {}",
                info.camera,
                sim.render.cameras.join(", ")
            );
        }
        let unknown: Vec<&String> = tasks.iter().filter(|t| !info.tasks.contains(t)).collect();
        if !unknown.is_empty() {
            eprintln!(
                "note: {policy} was trained on {}; evaluating it on {} too",
                info.tasks.join(", "),
                unknown
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    if !args.allow_seed_overlap {
        check_seed_overlap(
            &demo_seeds,
            &tasks,
            args.seed_base..args.seed_base + episodes as u64,
        )?;
    }
    let policy_fingerprint = match &learned {
        Some(_) => Some(crate::policy::export::PolicyInfo::fingerprint(Path::new(
            &policy,
        ))?),
        None => None,
    };
    Ok(Manifest {
        format: FORMAT,
        precision: crate::nn::precision::current(),
        policy_fingerprint,
        name: args.name.clone().unwrap_or_else(|| match &learned {
            Some(i) => i.policy.visual.to_string(),
            None => policy.clone(),
        }),
        policy,
        sim,
        suite: suite.map_or_else(|| "tasks".to_string(), |s| s.name),
        tasks,
        shifts,
        episodes,
        seed_base: args.seed_base,
        stop_at_success: args.stop_at_success,
        max_attempts: args.max_attempts,
        shard: args.shard.unwrap_or(Shard::WHOLE),
        record: args.record,
        train_seed: learned.as_ref().and_then(|i| i.seed),
    })
}

pub fn run(args: Args, device: &candle_core::Device, venv: Option<&Path>) -> Result<()> {
    if let Some(dir) = &args.worker_of {
        python::start(venv)?;
        let device = device.clone();
        serve(dir, args.worker_index, &move |m, sim| {
            policy_for(&m.policy, sim, &device)
        })?;
        return Ok(());
    }
    let m = manifest(&args, venv)?;
    let dir = args.out.clone().expect("clap requires --out");
    if let Claim::Grown(added) = m.claim(&dir)? {
        eprintln!(
            "growing the evaluation in {}: adds {}",
            dir.display(),
            added.join("; ")
        );
    }
    let (mut log, mut records) = RecordLog::open(&dir)?;
    let items = m
        .shard
        .take(grid(&m.tasks, &m.shifts, m.episodes, m.seed_base));
    let states = item_states(&items, &records, m.max_attempts);
    let jobs: Vec<Job> = items
        .iter()
        .zip(&states)
        .filter_map(|(it, st)| match st {
            ItemState::Todo { next_attempt } => Some(Job {
                item: it.clone(),
                attempt: *next_attempt,
                video: it.episode < m.record,
            }),
            _ => None,
        })
        .collect();
    if jobs.len() < items.len() {
        eprintln!(
            "resuming: {} of {} episodes already finished in {}",
            items.len() - jobs.len(),
            items.len(),
            dir.display()
        );
    }
    let t0 = Instant::now();
    if !jobs.is_empty() {
        let exe = std::env::current_exe().context("locating the storm binary")?;
        // Workers get the venv resolved here (LIBERO's own for LIBERO), found from any directory.
        let which = if m.sim.env == "libero" {
            python::Venv::Libero
        } else {
            python::Venv::Main
        };
        let venv = python::resolve(venv, which)?;
        let venv = venv.canonicalize().unwrap_or(venv);
        let spawn = |i: usize| {
            let mut c = Command::new(&exe);
            c.arg("--python-venv")
                .arg(&venv)
                .arg("--precision")
                .arg(crate::nn::precision::current().as_str())
                // The threads of this process (the inherited RAYON_NUM_THREADS sizes rayon's
                // pool, but MKL's is set from the flag).
                .arg("--threads")
                .arg(rayon::current_num_threads().to_string())
                .arg("eval")
                .arg("--worker-of")
                .arg(&dir)
                .arg("--worker-index")
                .arg(i.to_string());
            c
        };
        let bar = crate::util::progress::bar(jobs.len() as u64, "eval");
        let (mut done, mut solved) = (0usize, 0usize);
        let result = run_pool(jobs, args.workers, m.max_attempts, &spawn, |r| {
            log.append(r)?;
            records.push(r.clone());
            let finished = r.status == Status::Ok || r.attempt + 1 >= m.max_attempts;
            if finished {
                done += 1;
                solved += r.success as usize;
                bar.inc(1);
            }
            if r.status != Status::Ok {
                bar.println(format!(
                    "{} {} episode {} attempt {}: {}",
                    r.task,
                    r.shift,
                    r.episode,
                    r.attempt,
                    r.failure.as_deref().unwrap_or("failed")
                ));
            }
            bar.set_message(format!("eval: {solved}/{done} succeeded"));
            Ok(())
        });
        bar.finish_and_clear();
        result?;
    }
    let results = Results::from_runs(&[(m, records)])?;
    results.write(&dir)?;
    print!("{}", results.markdown());
    eprintln!(
        "wrote {}/results.json and results.md ({:.1}s)",
        dir.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
