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

use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyTuple};
use serde::{Deserialize, Serialize};

use super::python::{import, py_error, with_gil};
use super::render::{orient_into, Orientation, RenderConfig};
use super::{Env, EnvError, EpisodeSpec, Frame, Image, Observation, Step};

/// MetaWorld's `max_path_length`: a 501st step raises inside MetaWorld.
pub const MAX_HORIZON: usize = 500;
/// MetaWorld's `metadata["render_fps"]` (frame_skip 5 × 2.5 ms = 12.5 ms per step).
pub const FPS: f32 = 80.0;
/// Proprioception: hand position (3) and gripper opening (1), `obs[0:4]`, as LeRobot's `agent_pos`.
pub const PROPRIO_DIM: usize = 4;

const INSTRUCTIONS_TOML: &str = include_str!("../../configs/instructions/metaworld.toml");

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
    obj: Py<PyAny>,
    cfg: MetaWorldConfig,
    instruction: Arc<str>,
    orientations: Vec<Orientation>,
    action_dim: usize,
    policy: String,
    steps: usize,
    success: bool,
    in_episode: bool,
    shift_params: serde_json::Value,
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
            let settings = pyo3::types::PyDict::new(py);
            let r = &cfg.render;
            (|| -> PyResult<()> {
                settings.set_item("shadows", r.shadows)?;
                settings.set_item("msaa_samples", r.msaa_samples)?;
                settings.set_item("reflection", r.reflection)?;
                settings.set_item("skybox", r.skybox)?;
                Ok(())
            })()
            .map_err(|e| err(e, "building render settings"))?;
            let obj = module
                .getattr("MetaWorldEnv")
                .and_then(|c| c.call1((task, r.cameras.clone(), r.width, r.height, settings)))
                .map_err(|e| err(e, "creating the MetaWorld env"))?;
            let info = obj
                .call_method0("info")
                .map_err(|e| err(e, "reading env info"))?;
            let get = |k: &str| info.get_item(k).map_err(|e| err(e, "reading env info"));
            let orientations = get("orientations")?
                .extract::<Vec<String>>()
                .map_err(|e| err(e, "reading env info"))?
                .iter()
                .map(|s| s.parse())
                .collect::<Result<Vec<Orientation>, _>>()?;
            let action_dim: usize = get("action_dim")?
                .extract::<usize>()
                .map_err(|e| err(e, "reading env info"))?;
            let policy: String = obj
                .getattr("policy")
                .and_then(|p| p.get_type().qualname())
                .map(|n| format!("metaworld.policies.{n}"))
                .map_err(|e| err(e, "reading the expert's name"))?;
            Ok(Self {
                obj: obj.unbind(),
                cfg: cfg.clone(),
                instruction,
                orientations,
                action_dim,
                policy,
                steps: 0,
                success: false,
                in_episode: false,
                shift_params: serde_json::Value::Null,
            })
        })
    }

    pub fn config(&self) -> &MetaWorldConfig {
        &self.cfg
    }

    /// Orientation applied to each camera's frames (recorded with datasets).
    pub fn orientations(&self) -> &[Orientation] {
        &self.orientations
    }

    /// The scripted expert (`metaworld.policies`) for this task.
    pub fn policy_name(&self) -> &str {
        &self.policy
    }

    /// The parameters the last reset's shift drew (JSON; `{}` for `none`).
    pub fn shift_params(&self) -> &serde_json::Value {
        &self.shift_params
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The scripted expert's action for the current state.
    pub fn expert_action(&self) -> Result<Vec<f32>, EnvError> {
        self.require_episode()?;
        with_gil(|py| {
            let a = self
                .obj
                .bind(py)
                .call_method0("expert_action")
                .map_err(|e| {
                    py_error(py, e, "running the scripted expert", Some(&self.cfg.task))
                })?;
            let a: PyReadonlyArray1<f32> = a.extract::<PyReadonlyArray1<f32>>().map_err(|e| {
                py_error(py, e, "reading the expert's action", Some(&self.cfg.task))
            })?;
            Ok(a.as_array().to_vec())
        })
    }

    fn require_episode(&self) -> Result<(), EnvError> {
        if self.in_episode {
            Ok(())
        } else {
            Err(EnvError::Usage {
                task: self.cfg.task.clone(),
                message: "step before reset, or after the episode was done".into(),
            })
        }
    }

    /// (images, state, sim_state) from Python into a [`Frame`]: one copy per array.
    fn frame(
        &self,
        py: Python<'_>,
        images: &Bound<'_, PyAny>,
        state: &Bound<'_, PyAny>,
        sim: &Bound<'_, PyAny>,
    ) -> Result<Frame, EnvError> {
        let task = Some(self.cfg.task.as_str());
        let bad = |e: PyErr| py_error(py, e, "reading the observation", task);
        let images = images.cast::<PyList>().map_err(|e| bad(e.into()))?;
        let mut out = Vec::with_capacity(images.len());
        for (i, img) in images.iter().enumerate() {
            let arr: PyReadonlyArray3<u8> = img.extract::<PyReadonlyArray3<u8>>().map_err(&bad)?;
            let [h, w, c] = [arr.shape()[0], arr.shape()[1], arr.shape()[2]];
            let raw = arr.as_slice().map_err(|e| EnvError::Python {
                context: "reading a frame".into(),
                task: task.map(str::to_string),
                message: e.to_string(),
                traceback: String::new(),
            })?;
            debug_assert_eq!(c, 3);
            let mut rgb = Vec::new();
            orient_into(raw, h, w, self.orientations[i], &mut rgb);
            out.push(Image {
                camera: self.cfg.render.cameras[i].clone(),
                height: h,
                width: w,
                rgb,
            });
        }
        let state: PyReadonlyArray1<f64> =
            state.extract::<PyReadonlyArray1<f64>>().map_err(&bad)?;
        let state = state.as_array().to_vec();
        let sim: PyReadonlyArray1<f64> = sim.extract::<PyReadonlyArray1<f64>>().map_err(bad)?;
        let proprio = state.iter().take(PROPRIO_DIM).map(|&x| x as f32).collect();
        Ok(Frame {
            images: out,
            proprio,
            state,
            sim_state: sim.as_array().to_vec(),
        })
    }

    fn observation(&self, frame: Frame) -> Observation {
        Observation {
            frame,
            instruction: self.instruction.clone(),
        }
    }
}

impl Env for MetaWorld {
    fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, EnvError> {
        let (kind, level) = spec.shift.parts();
        let (frame, params) = with_gil(|py| {
            let task = Some(self.cfg.task.as_str());
            let env = self.obj.bind(py);
            let r = env
                .call_method1("reset", (spec.seed, kind, level))
                .map_err(|e| {
                    py_error(
                        py,
                        e,
                        &format!("reset(seed={}, shift={})", spec.seed, spec.shift),
                        task,
                    )
                })?;
            let t = r
                .cast::<PyTuple>()
                .map_err(|e| py_error(py, e.into(), "reading reset()", task))?;
            let item = |i| {
                t.get_item(i)
                    .map_err(|e| py_error(py, e, "reading reset()", task))
            };
            let frame = self.frame(py, &item(0)?, &item(1)?, &item(2)?)?;
            let params = py
                .import("json")
                .and_then(|j| j.call_method1("dumps", (env.getattr("shift_params")?,)))
                .and_then(|s| s.extract::<String>())
                .map_err(|e| py_error(py, e, "reading the shift parameters", task))?;
            Ok::<_, EnvError>((frame, params))
        })?;
        self.shift_params = serde_json::from_str(&params).map_err(|e| EnvError::Invalid {
            what: "shift parameters",
            value: params.clone(),
            message: e.to_string(),
        })?;
        self.steps = 0;
        self.success = false;
        self.in_episode = true;
        Ok(self.observation(frame))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if action.len() != self.action_dim {
            return Err(EnvError::ActionSize {
                task: self.cfg.task.clone(),
                expected: self.action_dim,
                got: action.len(),
            });
        }
        self.require_episode()?;
        let (frame, reward, success_now) = with_gil(|py| {
            let task = Some(self.cfg.task.as_str());
            let a = PyArray1::from_slice(py, action);
            let r = self
                .obj
                .bind(py)
                .call_method1("step", (a,))
                .map_err(|e| py_error(py, e, &format!("step {}", self.steps), task))?;
            let t = r
                .cast::<PyTuple>()
                .map_err(|e| py_error(py, e.into(), "reading step()", task))?;
            let item = |i| {
                t.get_item(i)
                    .map_err(|e| py_error(py, e, "reading step()", task))
            };
            let frame = self.frame(py, &item(0)?, &item(1)?, &item(2)?)?;
            let reward: f64 = item(3)?
                .extract::<f64>()
                .map_err(|e| py_error(py, e, "reading step()", task))?;
            let success: bool = item(4)?
                .extract::<bool>()
                .map_err(|e| py_error(py, e, "reading step()", task))?;
            Ok::<_, EnvError>((frame, reward as f32, success))
        })?;
        self.steps += 1;
        self.success |= success_now;
        let done = self.steps >= self.cfg.horizon;
        if done {
            self.in_episode = false;
        }
        Ok(Step {
            observation: self.observation(frame),
            reward,
            success: self.success,
            success_now,
            done,
        })
    }

    fn instruction(&self) -> &str {
        &self.instruction
    }

    fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn close(&mut self) {
        self.in_episode = false;
        with_gil(|py| {
            // Closing twice is harmless on the Python side; a failure here has nothing to save.
            let _ = self.obj.bind(py).call_method0("close");
        });
    }
}

impl Drop for MetaWorld {
    fn drop(&mut self) {
        self.close();
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_instruction_table_covers_the_fifty_tasks() {
        let t = super::instructions();
        assert_eq!(t.len(), 50);
        assert!(t.keys().all(|k| k.ends_with("-v3")));
        assert!(super::instruction("pick-place-v9").is_err());
    }
}
