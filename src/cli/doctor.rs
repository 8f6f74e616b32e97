//! `storm doctor`: is the simulator stack usable here? Prints which venv the embedded Python
//! uses, the versions of Python, numpy, mujoco, gymnasium, metaworld, spaCy and its English
//! pipeline, and renders one real MetaWorld frame headless. Exits non-zero if anything fails.
//!
//! `--bench N` then times N steps of expert action + step + render through the bridge, for the
//! fast and the default render recipe; `scripts/bench-bridge.py` runs the same loop in plain
//! Python, so the difference is the bridge's overhead.

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Result};

use crate::envs::render::RenderPreset;
use crate::envs::{python, Env, EpisodeSpec, MetaWorld, MetaWorldConfig, RenderConfig, Shift};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Also time this many bridge steps (step + render) per render recipe.
    #[arg(long)]
    pub bench: Option<usize>,
    /// Task for --bench.
    #[arg(long, default_value = "pick-place-v3")]
    pub bench_task: String,
    /// Image size for --bench.
    #[arg(long, default_value_t = 224)]
    pub bench_size: usize,
    #[command(flatten)]
    pub python: super::PythonArgs,
}

pub fn run(args: Args, venv: Option<&Path>) -> Result<()> {
    println!(
        "storm       {} (embeds Python {})",
        env!("CARGO_PKG_VERSION"),
        python::PYTHON_VERSION
    );
    let rt = python::start(venv)?;
    println!(
        "venv        {} ({})",
        rt.venv.display(),
        rt.site_packages.display()
    );
    let (ok, report) = python::doctor_report()?;
    println!("{report}");
    if !ok {
        bail!("the simulator stack is incomplete (see above); run scripts/setup-python.sh (MetaWorld) or scripts/setup-libero.sh (LIBERO)");
    }
    if let Some(steps) = args.bench {
        bench(&args, steps.max(1))?;
    }
    Ok(())
}

fn bench(args: &Args, steps: usize) -> Result<()> {
    println!("| loop | recipe | task | size | steps | frames/s | ms/frame |");
    println!("|---|---|---|---|---|---|---|");
    // "none" renders no camera, so its row is the bridge's per-step cost without rendering.
    for (name, cameras, preset) in [
        ("none", vec![], RenderPreset::Fast),
        ("fast", vec!["corner2".to_string()], RenderPreset::Fast),
        (
            "default",
            vec!["corner2".to_string()],
            RenderPreset::Default,
        ),
    ] {
        let render = RenderConfig::new(cameras, args.bench_size, args.bench_size, preset);
        let mut env = MetaWorld::new(&MetaWorldConfig::new(&args.bench_task, render))?;
        let spec = |seed| EpisodeSpec {
            seed,
            shift: Shift::None,
        };
        env.reset(&spec(0))?;
        let a = env.expert_action()?;
        env.step(&a)?; // warm-up, as in the Python twin
        let mut seed = 1;
        env.reset(&spec(seed))?;
        let t = Instant::now();
        for _ in 0..steps {
            let a = env.expert_action()?;
            let s = env.step(&a)?;
            std::hint::black_box(&s.observation.frame);
            if s.done {
                seed += 1;
                env.reset(&spec(seed))?;
            }
        }
        let dt = t.elapsed().as_secs_f64();
        env.close();
        println!(
            "| rust (bridge) | {} | {} | {} | {steps} | {:.1} | {:.1} |",
            name,
            args.bench_task,
            args.bench_size,
            steps as f64 / dt,
            1000.0 * dt / steps as f64
        );
    }
    Ok(())
}
