//! Level 2: simulators behind one [`Env`] trait (paper §IV-B: 50 demonstrations per task, 50
//! rollouts per task, in distribution and under visual shifts).
//!
//! The simulators are Python (MuJoCo); [`python`] embeds CPython through pyo3 and is the only
//! file in the crate that touches it. The Python side lives in `python/storm_envs/` and is
//! compiled into the binary, so the two always match.
//!
//! | file | owns |
//! |---|---|
//! | [`python`] | interpreter start-up (venv, `MUJOCO_GL` first), embedded modules, PyErr → [`EnvError`] |
//! | [`render`] | [`RenderConfig`] (camera, size, shadow/MSAA recipe), the orientation copy |
//! | [`shifts`] | [`Shift`]: the shift grammar (kinds, severities, `+`), parsed and recorded |
//! | [`bridge`] | the reset/step protocol of every Python env, read into [`Frame`]s; horizon, latched success |
//! | [`metaworld`] | the MetaWorld v3 [`Env`] with real seeding, latched success, scripted expert |
//! | [`libero`] | the LIBERO [`Env`] (5 suites, official init states, both cameras, `check_success`) |
//! | [`nouns`] | spaCy nouns of an instruction + "robot arm" |
//! | [`hdf5`] | LIBERO / robomimic HDF5 demonstrations → our episode format |
//! | [`video`] | MP4 files of episode frames, through the venv's `imageio-ffmpeg` |

pub mod bridge;
pub mod hdf5;
pub mod libero;
pub mod metaworld;
pub mod nouns;
pub mod python;
pub mod render;
pub mod shifts;
pub mod video;

use std::path::PathBuf;
use std::sync::Arc;

pub use crate::data::episodes::{Frame, Image};
pub use libero::{Libero, LiberoConfig};
pub use metaworld::{MetaWorld, MetaWorldConfig};
pub use render::{Orientation, RenderConfig};
pub use shifts::Shift;

/// What the policy sees at one step: camera images, proprioception (and the full state, for
/// the record), plus the task instruction.
#[derive(Debug, Clone)]
pub struct Observation {
    pub frame: Frame,
    pub instruction: Arc<str>,
}

/// The result of one [`Env::step`].
#[derive(Debug, Clone)]
pub struct Step {
    /// The observation after the action.
    pub observation: Observation,
    pub reward: f32,
    /// Latched: true from the first step at which the task was solved to the end of the episode.
    pub success: bool,
    /// The simulator's success flag at this step alone (MetaWorld's `info["success"]`).
    pub success_now: bool,
    /// The horizon is reached; the next call must be [`Env::reset`].
    pub done: bool,
}

/// Which episode to play: everything that determines its initial state and its scene.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeSpec {
    pub seed: u64,
    pub shift: Shift,
}

pub trait Env {
    /// Start an episode; the same spec always gives the same initial state and scene.
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, EnvError>;
    /// Apply one action (length [`Env::action_dim`]).
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError>;
    fn instruction(&self) -> &str;
    fn action_dim(&self) -> usize;
    /// What the last reset drew (the shift's parameters, LIBERO's init state; JSON, `{}` when
    /// nothing was drawn), for the episode's record.
    fn episode_params(&self) -> &serde_json::Value;
    /// The entity table of the instance masks of the current scene (ask after a reset: LIBERO
    /// reloads its model at every reset).
    fn mask_entities(&self) -> Result<Vec<crate::data::episodes::MaskEntity>, EnvError>;
    /// Instance masks of the current state: per camera, upright `(H·W)` entity ids, 0 =
    /// background (storm's segmentation renderer, `storm_envs.render`).
    fn masks(&self) -> Result<Vec<Vec<u8>>, EnvError>;
    /// Free the simulator and its GL context now, rather than at interpreter shutdown.
    fn close(&mut self);
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(
        "no Python venv found (looked at {}); run {setup}, or pass --python-venv DIR / set {env_var}",
        .tried.join(", ")
    )]
    NoVenv {
        /// Each place looked at, with what put it on the list.
        tried: Vec<String>,
        setup: &'static str,
        env_var: &'static str,
    },
    #[error("Python environment {path}: {reason}")]
    BadVenv { path: PathBuf, reason: String },
    /// One line for the user; the traceback is kept for `--verbose` ([`EnvError::traceback`]).
    #[error("{context}{}: {message}", task_suffix(.task))]
    Python {
        context: String,
        task: Option<String>,
        message: String,
        traceback: String,
    },
    #[error("unknown {env} task `{task}`; known tasks: {}", .known.join(", "))]
    UnknownTask {
        env: &'static str,
        task: String,
        known: Vec<String>,
    },
    #[error("task {task}: action has {got} values, expected {expected}")]
    ActionSize {
        task: String,
        expected: usize,
        got: usize,
    },
    #[error("task {task}: {message}")]
    Usage { task: String, message: String },
    #[error("invalid {what} `{value}`: {message}")]
    Invalid {
        what: &'static str,
        value: String,
        message: String,
    },
    #[error("{path}: {message}")]
    Config { path: PathBuf, message: String },
    #[error(transparent)]
    Episodes(#[from] crate::data::episodes::EpisodeError),
}

impl EnvError {
    /// The Python traceback behind this error, if it came from Python and had one.
    pub fn traceback(&self) -> Option<&str> {
        match self {
            EnvError::Python { traceback, .. } if !traceback.is_empty() => Some(traceback),
            _ => None,
        }
    }
}

fn task_suffix(task: &Option<String>) -> String {
    task.as_ref()
        .map(|t| format!(" (task {t})"))
        .unwrap_or_default()
}
