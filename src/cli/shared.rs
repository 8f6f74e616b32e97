//! Flag groups and wiring more than one command shares: a training run's extent, a simulator
//! run's settings, spaCy's nouns for slot conditioning, and stage 1's cached data.

/// How far a training run goes and where it starts (`storm pretrain`, `storm train-policy`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// Total training steps (overrides optim.steps; `storm pretrain --steps 0` writes the
    /// untrained module).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Stop after this step as an interruption would (the schedule still spans optim.steps).
    #[arg(long)]
    pub stop_at: Option<u64>,
}

impl RunArgs {
    /// What a run may change when it starts or resumes: the total steps (`--steps`) and the
    /// precision (`--precision`), onto its `[optim]` and `[run]` sections.
    pub fn adjust(
        &self,
        precision: Option<crate::nn::Precision>,
        optim: &mut crate::train::run::OptimConfig,
        run: &mut crate::train::run::RunConfig,
    ) {
        if let Some(s) = self.steps {
            optim.steps = s;
        }
        if let Some(p) = precision {
            run.precision = p;
        }
    }
}

/// Cameras, frame size, render recipe and horizon of the episodes a command plays (`storm
/// rollout`, `storm eval`); unset, a trained policy's camera and size, else the simulator's.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SimArgs {
    /// Cameras (default: a trained policy's; else corner4 for MetaWorld;
    /// agentview,robot0_eye_in_hand for LIBERO).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Option<Vec<String>>,
    /// Image size (default: a trained policy's; else 224 MetaWorld, 128 LIBERO).
    #[arg(long)]
    pub size: Option<usize>,
    /// Render recipe: fast or default (MetaWorld's default: fast; LIBERO renders with
    /// robosuite's own renderer, `default` only).
    #[arg(long)]
    pub render: Option<String>,
    /// Steps per episode (default: the suite's, else 500 MetaWorld, 600 LIBERO).
    #[arg(long)]
    pub horizon: Option<usize>,
}

impl SimArgs {
    /// The request in `env` (`horizon`: this flag, else the suite's).
    pub(super) fn request<'a>(
        &'a self,
        env: &'a str,
        libero_suite: Option<&'a str>,
        horizon: Option<usize>,
    ) -> crate::eval::sim::SimRequest<'a> {
        crate::eval::sim::SimRequest {
            env,
            libero_suite,
            cameras: self.cameras.as_deref(),
            size: self.size,
            render: self.render.as_deref(),
            horizon: self.horizon.or(horizon),
        }
    }
}

/// The nouns that condition the slots on an instruction: spaCy's (in the venv, started here),
/// plus "robot arm", as stage 1 on episodes and stage 2 both use them.
pub(super) fn instruction_nouns(
    venv: Option<&std::path::Path>,
) -> anyhow::Result<impl Fn(&str) -> crate::pipeline::Result<Vec<String>>> {
    crate::envs::python::start(venv)?;
    Ok(|instruction: &str| {
        crate::envs::nouns::nouns(instruction)
            .map_err(|e| crate::pipeline::Error::Other(Box::new(e)))
    })
}

/// [`crate::train::pretrain::open_and_cache`] with the config's cache folder and, for episodes,
/// spaCy's nouns (`storm pretrain` and `storm cache`).
pub(super) fn open_and_cache(
    cfg: &crate::train::pretrain::PretrainConfig,
    data: &[std::path::PathBuf],
    device: &candle_core::Device,
    venv: Option<&std::path::Path>,
    quiet: bool,
) -> anyhow::Result<(
    crate::train::pretrain::Frozen,
    usize,
    Vec<crate::train::pretrain::Scene>,
    Vec<crate::train::pretrain::Scene>,
)> {
    use crate::train::pretrain::DatasetFormat;
    let no_nouns = |_: &str| -> crate::pipeline::Result<Vec<String>> { Ok(Vec::new()) };
    let cache_root = cfg.run.cache_root();
    Ok(if cfg.data.format == DatasetFormat::Episodes {
        let nouns_of = instruction_nouns(venv)?;
        crate::train::pretrain::open_and_cache(cfg, data, &cache_root, nouns_of, device, quiet)?
    } else {
        crate::train::pretrain::open_and_cache(cfg, data, &cache_root, no_nouns, device, quiet)?
    })
}
