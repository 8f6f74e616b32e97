//! The simulator settings of a rollout or an evaluation (which simulator, cameras, image size,
//! render recipe, horizon), with each simulator's defaults, and building the env of one task
//! from them. `storm rollout` and `storm eval` resolve their flags here, so the two commands
//! cannot disagree on a default.

use serde::{Deserialize, Serialize};

use super::EvalError;
use crate::envs::render::RenderPreset;
use crate::envs::{
    libero, metaworld, Env, EnvError, Libero, LiberoConfig, MetaWorld, MetaWorldConfig,
    RenderConfig,
};

/// The simulators `--env` names.
pub const ENVS: [&str; 2] = ["metaworld", "libero"];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimSettings {
    /// `metaworld` or `libero`.
    pub env: String,
    /// LIBERO's suite (`libero_90`, …); `None` for MetaWorld.
    pub libero_suite: Option<String>,
    pub render: RenderConfig,
    /// Steps per episode.
    pub horizon: usize,
}

/// The settings a run asks for (`None`: the policy's, else the simulator's default).
#[derive(Debug, Clone, Copy, Default)]
pub struct SimRequest<'a> {
    pub env: &'a str,
    pub libero_suite: Option<&'a str>,
    pub cameras: Option<&'a [String]>,
    pub size: Option<usize>,
    pub render: Option<&'a str>,
    pub horizon: Option<usize>,
}

impl SimSettings {
    /// The settings to run `policy` with: a `storm train-policy` folder (`learned`) must have
    /// learned in the requested simulator, and its camera and frame size are the defaults
    /// (`storm rollout` and `storm eval` both resolve a policy's settings here).
    pub fn for_policy(
        policy: &str,
        learned: Option<&crate::policy::export::PolicyInfo>,
        req: &SimRequest,
    ) -> Result<Self, EvalError> {
        if let Some(info) = learned {
            if info.env != req.env {
                return Err(EvalError::Usage(format!(
                    "{policy}: trained on {} demonstrations, this run is in {}",
                    info.env, req.env
                )));
            }
        }
        let cameras = req
            .cameras
            .map(<[String]>::to_vec)
            .or_else(|| learned.map(|i| vec![i.camera.clone()]));
        Self::resolve(
            req.env,
            req.libero_suite,
            cameras.as_deref(),
            req.size.or(learned.map(|i| i.image_size)),
            req.render,
            req.horizon,
        )
    }

    /// Fill in what is not given with the simulator's defaults: MetaWorld corner4 at 224², the
    /// fast recipe, horizon 500; LIBERO both cameras at 128², robosuite's renderer, horizon 600.
    pub fn resolve(
        env: &str,
        libero_suite: Option<&str>,
        cameras: Option<&[String]>,
        size: Option<usize>,
        render: Option<&str>,
        horizon: Option<usize>,
    ) -> Result<Self, EvalError> {
        let preset: Option<RenderPreset> = render.map(str::parse).transpose()?;
        let s = match env {
            "metaworld" => {
                if libero_suite.is_some() {
                    return Err(EvalError::Usage(
                        "a LIBERO suite was given for MetaWorld; MetaWorld tasks are named directly"
                            .into(),
                    ));
                }
                let cameras = cameras.map_or_else(|| vec!["corner4".into()], <[_]>::to_vec);
                let size = size.unwrap_or(224);
                Self {
                    env: env.into(),
                    libero_suite: None,
                    render: RenderConfig::new(
                        cameras,
                        size,
                        size,
                        preset.unwrap_or(RenderPreset::Fast),
                    ),
                    horizon: horizon.unwrap_or(metaworld::MAX_HORIZON),
                }
            }
            "libero" => {
                let Some(suite) = libero_suite else {
                    return Err(EvalError::Usage(format!(
                        "--env libero needs a LIBERO suite ({})",
                        libero::SUITES.join(", ")
                    )));
                };
                if preset.is_some_and(|p| p != RenderPreset::Default) {
                    return Err(EvalError::Usage(
                        "LIBERO renders with robosuite's own renderer: --render default only"
                            .into(),
                    ));
                }
                let mut cfg = LiberoConfig::new(suite, "0", size.unwrap_or(128));
                if let Some(c) = cameras {
                    cfg.render.cameras = c.to_vec();
                }
                cfg.horizon = horizon.unwrap_or(libero::DEFAULT_HORIZON);
                cfg.validate()?;
                Self {
                    env: env.into(),
                    libero_suite: Some(suite.into()),
                    render: cfg.render,
                    horizon: cfg.horizon,
                }
            }
            other => {
                return Err(EvalError::Usage(format!(
                    "unknown --env `{other}`: expected {}",
                    ENVS.join(" or ")
                )))
            }
        };
        s.render.validate()?;
        if s.env == "metaworld" && !(1..=metaworld::MAX_HORIZON).contains(&s.horizon) {
            return Err(EvalError::Usage(format!(
                "--horizon {}: MetaWorld allows 1..={}",
                s.horizon,
                metaworld::MAX_HORIZON
            )));
        }
        Ok(s)
    }

    /// The simulator's control rate (frames per second of a recorded episode).
    pub fn fps(&self) -> f32 {
        match self.env.as_str() {
            "libero" => libero::FPS,
            _ => metaworld::FPS,
        }
    }

    pub fn proprio_dim(&self) -> usize {
        match self.env.as_str() {
            "libero" => libero::PROPRIO_DIM,
            _ => metaworld::PROPRIO_DIM,
        }
    }

    /// The tasks this simulator knows, in its own order (LIBERO's needs the interpreter).
    pub fn known_tasks(&self) -> Result<Vec<String>, EvalError> {
        Ok(match &self.libero_suite {
            Some(suite) => libero::tasks(suite)?.into_iter().map(|t| t.name).collect(),
            None => metaworld::instructions().keys().cloned().collect(),
        })
    }

    /// `task` as the simulator names it: MetaWorld names as given; a LIBERO task by name or
    /// by index in its suite. An unknown task is an error listing the known ones.
    pub fn canonical_task(&self, task: &str, known: &[String]) -> Result<String, EvalError> {
        if known.iter().any(|k| k == task) {
            return Ok(task.to_string());
        }
        if self.libero_suite.is_some() {
            if let Some(t) = task.parse::<usize>().ok().and_then(|i| known.get(i)) {
                return Ok(t.clone());
            }
        }
        Err(EnvError::UnknownTask {
            env: if self.libero_suite.is_some() {
                "LIBERO"
            } else {
                "MetaWorld"
            },
            task: task.to_string(),
            known: known.to_vec(),
        }
        .into())
    }

    /// Build the env of `task` (needs [`crate::envs::python::start`] on the right venv).
    pub fn build(&self, task: &str) -> Result<Sim, EvalError> {
        Ok(match &self.libero_suite {
            None => {
                let mut cfg = MetaWorldConfig::new(task, self.render.clone());
                cfg.horizon = self.horizon;
                Sim::MetaWorld(MetaWorld::new(&cfg)?)
            }
            Some(suite) => {
                let mut cfg = LiberoConfig::new(suite, task, self.render.width);
                cfg.render = self.render.clone();
                cfg.horizon = self.horizon;
                Sim::Libero(Libero::new(&cfg)?)
            }
        })
    }
}

/// A built simulator: the [`Env`] plus what only one of them has.
pub enum Sim {
    MetaWorld(MetaWorld),
    Libero(Libero),
}

impl Sim {
    pub fn env(&mut self) -> &mut dyn Env {
        match self {
            Sim::MetaWorld(e) => e,
            Sim::Libero(e) => e,
        }
    }

    /// The task's full name (LIBERO resolves an index to it).
    pub fn task(&self) -> &str {
        match self {
            Sim::MetaWorld(e) => &e.config().task,
            Sim::Libero(e) => e.task_name(),
        }
    }
}
