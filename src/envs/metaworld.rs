//! MetaWorld v3 (Farama-Foundation/Metaworld 3.1.1) behind [`Env`], over
//! `python/storm_envs/metaworld_env.py`.
//!
//! - Any of the 50 v3 tasks; each has a natural-language instruction in
//!   `configs/instructions/metaworld.toml` (compiled in, so the binary runs from anywhere).
//! - Real seeding: an [`EpisodeSpec`]'s seed alone fixes object and goal positions and the
//!   shift's parameters (MetaWorld itself ignores `reset(seed=…)`).
//! - Horizon 500 (MetaWorld's `max_path_length`; [`MetaWorldConfig::horizon`] may shorten it).
//! - Success is latched: once `info["success"]` has been 1 the episode counts as solved.
//! - Frames cross from Python as the raw GL buffer and are oriented during their one copy.
//! - Several envs in one thread are safe: each owns its GL context and makes it current before
//!   each frame (MetaWorld#448).

use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

use numpy::PyReadonlyArray1;
use pyo3::prelude::*;
use serde::{Deserialize, Serialize};

use super::bridge::PyEnv;
use super::python::{import, py_error, with_gil};
use super::render::{Orientation, RenderConfig};
use super::EnvError;

/// MetaWorld's `max_path_length`: a 501st step raises inside MetaWorld.
pub const MAX_HORIZON: usize = 500;
/// MetaWorld's `metadata["render_fps"]` (frame_skip 5 × 2.5 ms = 12.5 ms per step).
pub const FPS: f32 = 80.0;
/// Proprioception: hand position (3) and gripper opening (1), `obs[0:4]`, as LeRobot's `agent_pos`.
pub const PROPRIO_DIM: usize = 4;

const INSTRUCTIONS_TOML: &str = include_str!("../../configs/instructions/metaworld.toml");
const PARAPHRASES_TOML: &str =
    include_str!("../../configs/instructions/metaworld-paraphrases.toml");

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ParaphraseTable {
    paraphrases: BTreeMap<String, Vec<String>>,
}

/// Task name → its fixed paraphrases (the `language:paraphrase=K` shift plays the K-th).
pub fn paraphrases() -> &'static BTreeMap<String, Vec<String>> {
    static TABLE: OnceLock<BTreeMap<String, Vec<String>>> = OnceLock::new();
    TABLE.get_or_init(|| {
        toml::from_str::<ParaphraseTable>(PARAPHRASES_TOML)
            .expect("configs/instructions/metaworld-paraphrases.toml parses (checked by unit test)")
            .paraphrases
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct InstructionTable {
    instructions: BTreeMap<String, String>,
}

/// Task name → instruction, for all 50 MetaWorld v3 tasks.
pub fn instructions() -> &'static BTreeMap<String, String> {
    static TABLE: OnceLock<BTreeMap<String, String>> = OnceLock::new();
    TABLE.get_or_init(|| {
        toml::from_str::<InstructionTable>(INSTRUCTIONS_TOML)
            .expect("configs/instructions/metaworld.toml parses (checked by unit test)")
            .instructions
    })
}

/// The instruction of `task`, or [`EnvError::UnknownTask`] listing the known tasks.
pub fn instruction(task: &str) -> Result<&'static str, EnvError> {
    instructions()
        .get(task)
        .map(String::as_str)
        .ok_or_else(|| EnvError::UnknownTask {
            env: "MetaWorld",
            task: task.to_string(),
            known: instructions().keys().cloned().collect(),
        })
}

/// The task names MetaWorld itself knows (`ALL_V3_ENVIRONMENTS`), from Python.
pub fn task_names() -> Result<Vec<String>, EnvError> {
    with_gil(|py| {
        import(py, "storm_envs.metaworld_env")?
            .call_method0("task_names")
            .and_then(|r| r.extract::<Vec<String>>())
            .map_err(|e| py_error(py, e, "listing MetaWorld tasks", None))
    })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetaWorldConfig {
    /// A v3 task name, e.g. `pick-place-v3`.
    pub task: String,
    pub render: RenderConfig,
    /// Steps before `done`; at most [`MAX_HORIZON`].
    pub horizon: usize,
}

impl MetaWorldConfig {
    pub fn new(task: &str, render: RenderConfig) -> Self {
        Self {
            task: task.to_string(),
            render,
            horizon: MAX_HORIZON,
        }
    }
}

pub struct MetaWorld {
    env: PyEnv,
    cfg: MetaWorldConfig,
    policy: String,
}

impl MetaWorld {
    /// Build the env (needs [`super::python::start`] first). Costs a few seconds: MetaWorld's
    /// import, the model compilation and the GL context.
    pub fn new(cfg: &MetaWorldConfig) -> Result<Self, EnvError> {
        let instruction: Arc<str> = instruction(&cfg.task)?.into();
        cfg.render.validate()?;
        if cfg.horizon == 0 || cfg.horizon > MAX_HORIZON {
            return Err(EnvError::Invalid {
                what: "horizon",
                value: cfg.horizon.to_string(),
                message: format!("MetaWorld allows 1..={MAX_HORIZON} steps"),
            });
        }
        let task = cfg.task.as_str();
        with_gil(|py| {
            let err = |e: PyErr, what: &str| py_error(py, e, what, Some(task));
            let module = import(py, "storm_envs.metaworld_env")?;
            let r = &cfg.render;
            let settings =
                render_settings(py, r).map_err(|e| err(e, "building render settings"))?;
            let obj = module
                .getattr("MetaWorldEnv")
                .and_then(|c| c.call1((task, r.cameras.clone(), r.width, r.height, settings)))
                .map_err(|e| err(e, "creating the MetaWorld env"))?;
            let policy: String = obj
                .getattr("policy")
                .and_then(|p| p.get_type().qualname())
                .map(|n| format!("metaworld.policies.{n}"))
                .map_err(|e| err(e, "reading the expert's name"))?;
            let mut env = PyEnv::new(py, obj, task, &r.cameras, instruction, cfg.horizon)?;
            env.set_paraphrases(paraphrases().get(task).cloned().unwrap_or_default());
            Ok(Self {
                env,
                cfg: cfg.clone(),
                policy,
            })
        })
    }

    pub fn config(&self) -> &MetaWorldConfig {
        &self.cfg
    }

    /// Orientation applied to each camera's frames (recorded with datasets).
    pub fn orientations(&self) -> &[Orientation] {
        self.env.orientations()
    }

    /// The scripted expert (`metaworld.policies`) for this task.
    pub fn policy_name(&self) -> &str {
        &self.policy
    }

    /// The parameters the last reset's shift drew (JSON; `{}` for `none`).
    pub fn shift_params(&self) -> &serde_json::Value {
        self.env.shift_params()
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.env.steps()
    }

    /// The scripted expert's action for the current state.
    pub fn expert_action(&self) -> Result<Vec<f32>, EnvError> {
        self.env.require_episode()?;
        with_gil(|py| {
            let task = Some(self.cfg.task.as_str());
            let a = self
                .env
                .obj()
                .bind(py)
                .call_method0("expert_action")
                .map_err(|e| py_error(py, e, "running the scripted expert", task))?;
            let a: PyReadonlyArray1<f32> = a
                .extract::<PyReadonlyArray1<f32>>()
                .map_err(|e| py_error(py, e, "reading the expert's action", task))?;
            Ok(a.as_array().to_vec())
        })
    }
}

/// The render recipe as the Python renderer takes it (render.py `prepare_model`).
pub(crate) fn render_settings<'py>(
    py: Python<'py>,
    r: &RenderConfig,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let settings = pyo3::types::PyDict::new(py);
    settings.set_item("shadows", r.shadows)?;
    settings.set_item("msaa_samples", r.msaa_samples)?;
    settings.set_item("reflection", r.reflection)?;
    settings.set_item("skybox", r.skybox)?;
    Ok(settings)
}

super::bridge::env_over_py_env!(MetaWorld);

/// MetaWorld's scripted expert for `task` as a function of the observation vector alone (a
/// frame's `state`, the 39-d observation): the same action [`MetaWorld::expert_action`] gives
/// for that state, without holding the env. Needs [`super::python::start`] first.
pub fn expert_action_for(task: &str, state: &[f64]) -> Result<Vec<f32>, EnvError> {
    instruction(task)?;
    with_gil(|py| {
        let t = Some(task);
        let m = import(py, "storm_envs.metaworld_env")?;
        let a = m
            .call_method1("expert_action", (task, state.to_vec()))
            .map_err(|e| py_error(py, e, "running the scripted expert", t))?;
        let a: PyReadonlyArray1<f32> = a
            .extract::<PyReadonlyArray1<f32>>()
            .map_err(|e| py_error(py, e, "reading the expert's action", t))?;
        Ok(a.as_array().to_vec())
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_instruction_table_covers_the_fifty_tasks() {
        let t = super::instructions();
        assert_eq!(t.len(), 50);
        assert!(t.keys().all(|k| k.ends_with("-v3")));
        assert!(super::instruction("pick-place-v9").is_err());
        let p = super::paraphrases();
        assert!(
            t.keys().eq(p.keys()),
            "every task has paraphrases, no others"
        );
        assert!(p
            .values()
            .all(|v| v.len() == 3 && v.iter().all(|s| !s.is_empty())));
    }
}
