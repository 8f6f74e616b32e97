//! LIBERO (robosuite 1.4 `OffScreenRenderEnv`) behind [`Env`], over
//! `python/storm_envs/libero_env.py`, in the venv `scripts/setup-libero.sh` makes.
//!
//! - Suites LIBERO-spatial / -object / -goal / -10 / -90, in LIBERO's own task order; a task is
//!   named or given by index.
//! - Episodes as LIBERO's evaluation plays them: reset, the official init state (seed mod 50
//!   picks it, so 50 seeds visit each once), [`LiberoConfig::settle_steps`] zero actions, then
//!   the policy for at most [`LiberoConfig::horizon`] steps (600, LIBERO's `max_steps`).
//! - Success is `check_success()`, every goal predicate of the task's BDDL file, latched.
//! - Both cameras (`agentview`, `robot0_eye_in_hand`); proprioception = eef position,
//!   eef axis-angle, gripper finger positions (8, as LeRobot's LIBERO datasets and our HDF5
//!   import); the full MuJoCo state for replay.
//! - OOD shifts at reset, from the episode seed: `lighting:*` (the same recipe as MetaWorld's,
//!   on the fresh model), `texture` (floor, walls and table get other LIBERO textures) and
//!   `distractors:easy|medium|hard` (1 / 3 / 10 render-only primitives standing on the table or
//!   floor, clear of the task, in the agentview camera's view); every reset reloads the model,
//!   so the in-distribution scene comes back by itself.
//! - Frames are rendered by robosuite's own renderer with LIBERO's look (its demonstrations
//!   were made that way), so only the `default` render preset is accepted.
//! - Orientation: robosuite's raw read-out is bottom row first; reversing the rows gives the
//!   upright image. Checked on rendered text: the "Milk" carton of LIBERO-10 task 0 reads
//!   correctly after a row flip and mirrored after the 180° rotation some LIBERO datasets
//!   (OpenVLA's, LeRobot's copies) apply.

use std::sync::Arc;

use numpy::PyArray1;
use pyo3::prelude::*;
use pyo3::types::PyTuple;
use serde::{Deserialize, Serialize};

use super::bridge::PyEnv;
use super::python::{import, py_error, with_gil};
use super::render::{RenderConfig, RenderPreset};
use super::{EnvError, Observation};

/// The five suites, in LIBERO's order.
pub const SUITES: [&str; 5] = [
    "libero_spatial",
    "libero_object",
    "libero_goal",
    "libero_10",
    "libero_90",
];
/// robosuite's `control_freq` in LIBERO.
pub const FPS: f32 = 20.0;
pub const ACTION_DIM: usize = 7;
pub const PROPRIO_DIM: usize = 8;
/// LIBERO's evaluation defaults (`libero/lifelong/metric.py`, `configs/eval/default.yaml`).
pub const DEFAULT_HORIZON: usize = 600;
pub const DEFAULT_SETTLE_STEPS: usize = 5;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiberoConfig {
    /// One of [`SUITES`].
    pub suite: String,
    /// Task name, or its index in the suite ("0").
    pub task: String,
    /// Cameras `agentview` and/or `robot0_eye_in_hand`; preset must be `default`.
    pub render: RenderConfig,
    /// Policy steps before `done`.
    pub horizon: usize,
    /// Zero-action steps after the init state is set, before the first observation.
    pub settle_steps: usize,
}

impl LiberoConfig {
    /// Both cameras at `size`² with LIBERO's look, LIBERO's evaluation horizon.
    pub fn new(suite: &str, task: &str, size: usize) -> Self {
        Self {
            suite: suite.to_string(),
            task: task.to_string(),
            render: RenderConfig::new(
                vec!["agentview".into(), "robot0_eye_in_hand".into()],
                size,
                size,
                RenderPreset::Default,
            ),
            horizon: DEFAULT_HORIZON,
            settle_steps: DEFAULT_SETTLE_STEPS,
        }
    }

    pub fn validate(&self) -> Result<(), EnvError> {
        if !SUITES.contains(&self.suite.as_str()) {
            return Err(EnvError::Invalid {
                what: "LIBERO suite",
                value: self.suite.clone(),
                message: format!("known suites: {}", SUITES.join(", ")),
            });
        }
        self.render.validate()?;
        if self.render.preset != RenderPreset::Default {
            return Err(EnvError::Invalid {
                what: "render preset",
                value: format!("{:?}", self.render.preset).to_lowercase(),
                message: "LIBERO renders with robosuite's own renderer; only `default` applies"
                    .into(),
            });
        }
        if self.render.width != self.render.height {
            return Err(EnvError::Invalid {
                what: "image size",
                value: format!("{}x{}", self.render.width, self.render.height),
                message: "LIBERO cameras are square here".into(),
            });
        }
        if self.horizon == 0 {
            return Err(EnvError::Invalid {
                what: "horizon",
                value: "0".into(),
                message: "at least one step".into(),
            });
        }
        Ok(())
    }
}

/// One task of a suite, as listed by [`tasks`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskInfo {
    pub index: usize,
    pub name: String,
    pub instruction: String,
}

/// The tasks of `suite` with their instructions (from the BDDL files; builds no env).
pub fn tasks(suite: &str) -> Result<Vec<TaskInfo>, EnvError> {
    with_gil(|py| {
        let rows: Vec<(usize, String, String)> = import(py, "storm_envs.libero_env")?
            .call_method1("list_tasks", (suite,))
            .and_then(|r| r.extract::<Vec<(usize, String, String)>>())
            .map_err(|e| py_error(py, e, &format!("listing LIBERO suite {suite}"), None))?;
        Ok(rows
            .into_iter()
            .map(|(index, name, instruction)| TaskInfo {
                index,
                name,
                instruction,
            })
            .collect())
    })
}

/// The official init states of a task, `(count, state size)`-shaped rows, read from its
/// `.pruned_init` file without torch.
pub fn init_states(suite: &str, task: &str) -> Result<Vec<Vec<f64>>, EnvError> {
    with_gil(|py| {
        let err = |e: PyErr| py_error(py, e, "reading the init states", Some(task));
        import(py, "storm_envs.libero_env")?
            .call_method1("task_init_states", (suite, task))
            .and_then(|a| a.call_method0("tolist"))
            .and_then(|l| l.extract::<Vec<Vec<f64>>>())
            .map_err(err)
    })
}

pub struct Libero {
    env: PyEnv,
    cfg: LiberoConfig,
    task_name: String,
    task_index: usize,
}

impl Libero {
    /// Build the env (needs [`super::python::start`] on a LIBERO venv). Costs seconds: robosuite's
    /// import, the scene's XML compilation and the GL context.
    pub fn new(cfg: &LiberoConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let label = format!("{}/{}", cfg.suite, cfg.task);
        with_gil(|py| {
            let err = |e: PyErr, what: &str| py_error(py, e, what, Some(&label));
            let module = import(py, "storm_envs.libero_env")?;
            let r = &cfg.render;
            let obj = module
                .getattr("LiberoEnv")
                .and_then(|c| {
                    c.call1((
                        cfg.suite.as_str(),
                        cfg.task.as_str(),
                        r.cameras.clone(),
                        r.width,
                        r.height,
                        cfg.settle_steps,
                        cfg.horizon,
                    ))
                })
                .map_err(|e| err(e, "creating the LIBERO env"))?;
            let name: String = obj
                .getattr("task")
                .and_then(|t| t.extract::<String>())
                .map_err(|e| err(e, "reading the task name"))?;
            let index: usize = obj
                .getattr("index")
                .and_then(|t| t.extract::<usize>())
                .map_err(|e| err(e, "reading the task index"))?;
            let instruction: Arc<str> = obj
                .getattr("instruction")
                .and_then(|t| t.extract::<String>())
                .map_err(|e| err(e, "reading the instruction"))?
                .into();
            let env = PyEnv::new(py, obj, &name, &r.cameras, instruction, cfg.horizon)?;
            Ok(Self {
                env,
                cfg: cfg.clone(),
                task_name: name,
                task_index: index,
            })
        })
    }

    pub fn config(&self) -> &LiberoConfig {
        &self.cfg
    }

    /// The task's full name, e.g. `KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet`.
    pub fn task_name(&self) -> &str {
        &self.task_name
    }

    pub fn task_index(&self) -> usize {
        self.task_index
    }

    /// How many official init states the task has (50 for every suite).
    pub fn init_state_count(&self) -> usize {
        self.env.info()["init_states"].as_u64().unwrap_or(0) as usize
    }

    /// The init state the last reset used.
    pub fn init_index(&self) -> Option<usize> {
        self.env.shift_params()["init_state"]
            .as_u64()
            .map(|i| i as usize)
    }

    /// What the last reset drew (`{"init_state": k}`).
    pub fn episode_params(&self) -> &serde_json::Value {
        self.env.shift_params()
    }

    pub fn steps(&self) -> usize {
        self.env.steps()
    }

    /// Put the simulator into a flattened MuJoCo state (`Frame::sim_state`, or a row of a demo's
    /// `states`) and observe it, as LIBERO's dataset regeneration does; returns the observation
    /// and whether the goal holds in that state. Takes no step.
    pub fn set_sim_state(&mut self, state: &[f64]) -> Result<(Observation, bool), EnvError> {
        self.env.require_episode()?;
        with_gil(|py| {
            let task = Some(self.task_name.as_str());
            let what = "setting the simulator state";
            let r = self
                .env
                .obj()
                .bind(py)
                .call_method1("set_state", (PyArray1::from_slice(py, state),))
                .map_err(|e| py_error(py, e, what, task))?;
            let t = r
                .cast::<PyTuple>()
                .map_err(|e| py_error(py, e.into(), what, task))?;
            let obs = self.env.read_observation(py, t, what)?;
            let success = t
                .get_item(4)
                .and_then(|s| s.extract::<bool>())
                .map_err(|e| py_error(py, e, what, task))?;
            Ok((obs, success))
        })
    }
}

super::bridge::env_over_py_env!(Libero);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_refuses_what_libero_cannot_do() {
        assert!(LiberoConfig::new("libero_90", "0", 128).validate().is_ok());
        assert!(LiberoConfig::new("libero_100", "0", 128)
            .validate()
            .is_err());
        let mut c = LiberoConfig::new("libero_10", "0", 128);
        c.render = RenderConfig::new(c.render.cameras.clone(), 128, 128, RenderPreset::Fast);
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("only `default`"));
        let mut c = LiberoConfig::new("libero_10", "0", 128);
        c.horizon = 0;
        assert!(c.validate().is_err());
    }
}
