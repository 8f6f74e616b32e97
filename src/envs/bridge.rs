//! The one Rust reader of the protocol every `storm_envs` simulator class speaks
//! (`metaworld_env.MetaWorldEnv`, `libero_env.LiberoEnv`):
//!
//! - `info()` → dict with at least `orientations` (one per camera) and `action_dim`;
//! - `reset(seed, shifts)` → `(images, proprio, state, sim_state)`, `shifts` a list of
//!   `(kind, variant, severity or None)` components ([`super::shifts::Component::python_args`]);
//! - `step(action)` → `(images, proprio, state, sim_state, reward, success_now, truncated)`;
//! - attribute `shift_params` (JSON-able: what the reset drew), `close()`.
//!
//! Images are the raw GL read-out, `(H, W, 3)` u8, oriented here during their one copy.
//! Episode bookkeeping (horizon, latched success, step-before-reset) lives here too, so every
//! simulator behaves the same behind [`Env`].

use std::sync::Arc;

use numpy::{PyArray1, PyReadonlyArray1, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyTuple};

use super::python::{py_error, with_gil};
use super::render::{orient_into, Orientation};
use super::{EnvError, EpisodeSpec, Frame, Image, Observation, Step};
use crate::data::episodes::MaskEntity;

/// `impl Env` (and close-on-drop) for a simulator struct whose field `env` is a [`PyEnv`]: every
/// simulator is the same episode machine, only construction and extras differ.
macro_rules! env_over_py_env {
    ($t:ty) => {
        impl $crate::envs::Env for $t {
            fn reset(
                &mut self,
                spec: &$crate::envs::EpisodeSpec,
            ) -> Result<$crate::envs::Observation, $crate::envs::EnvError> {
                self.env.reset(spec)
            }
            fn step(
                &mut self,
                action: &[f32],
            ) -> Result<$crate::envs::Step, $crate::envs::EnvError> {
                self.env.step(action)
            }
            fn instruction(&self) -> &str {
                self.env.instruction()
            }
            fn action_dim(&self) -> usize {
                self.env.action_dim()
            }
            fn episode_params(&self) -> &serde_json::Value {
                self.env.shift_params()
            }
            fn mask_entities(
                &self,
            ) -> Result<Vec<$crate::data::episodes::MaskEntity>, $crate::envs::EnvError> {
                self.env.mask_entities()
            }
            fn masks(&self) -> Result<Vec<Vec<u8>>, $crate::envs::EnvError> {
                self.env.masks()
            }
            fn close(&mut self) {
                self.env.close();
            }
        }

        impl Drop for $t {
            fn drop(&mut self) {
                self.env.close();
            }
        }
    };
}
pub(crate) use env_over_py_env;

pub(crate) struct PyEnv {
    obj: Py<PyAny>,
    task: String,
    cameras: Vec<String>,
    orientations: Vec<Orientation>,
    /// The instruction of the current episode: `task_instruction`, or a paraphrase of it.
    instruction: Arc<str>,
    /// The task's own instruction.
    task_instruction: Arc<str>,
    /// The task's fixed paraphrases (`language:paraphrase=K` plays the K-th).
    paraphrases: Vec<Arc<str>>,
    action_dim: usize,
    horizon: usize,
    info: serde_json::Value,
    steps: usize,
    success: bool,
    in_episode: bool,
    shift_params: serde_json::Value,
}

/// `json.dumps(x)` parsed: the simplest faithful way to bring a Python dict across.
fn to_json(
    py: Python<'_>,
    x: &Bound<'_, PyAny>,
    what: &str,
    task: &str,
) -> Result<serde_json::Value, EnvError> {
    let text = py
        .import("json")
        .and_then(|j| j.call_method1("dumps", (x,)))
        .and_then(|s| s.extract::<String>())
        .map_err(|e| py_error(py, e, what, Some(task)))?;
    serde_json::from_str(&text).map_err(|e| EnvError::Invalid {
        what: "env info",
        value: text.clone(),
        message: e.to_string(),
    })
}

impl PyEnv {
    /// Wrap a freshly built Python env; reads its `info()`.
    pub fn new(
        py: Python<'_>,
        obj: Bound<'_, PyAny>,
        task: &str,
        cameras: &[String],
        instruction: Arc<str>,
        horizon: usize,
    ) -> Result<Self, EnvError> {
        let info = obj
            .call_method0("info")
            .map_err(|e| py_error(py, e, "reading env info", Some(task)))?;
        let info = to_json(py, &info, "reading env info", task)?;
        let bad = |m: &str| EnvError::Invalid {
            what: "env info",
            value: info.to_string(),
            message: m.to_string(),
        };
        let orientations = info["orientations"]
            .as_array()
            .ok_or_else(|| bad("no `orientations` list"))?
            .iter()
            .map(|o| o.as_str().unwrap_or("").parse())
            .collect::<Result<Vec<Orientation>, _>>()?;
        if orientations.len() != cameras.len() {
            return Err(bad("one orientation per camera expected"));
        }
        let action_dim = info["action_dim"]
            .as_u64()
            .ok_or_else(|| bad("no `action_dim`"))? as usize;
        Ok(Self {
            obj: obj.unbind(),
            task: task.to_string(),
            cameras: cameras.to_vec(),
            orientations,
            task_instruction: instruction.clone(),
            instruction,
            paraphrases: Vec::new(),
            action_dim,
            horizon,
            info,
            steps: 0,
            success: false,
            in_episode: false,
            shift_params: serde_json::Value::Null,
        })
    }

    pub fn obj(&self) -> &Py<PyAny> {
        &self.obj
    }
    pub fn info(&self) -> &serde_json::Value {
        &self.info
    }
    pub fn orientations(&self) -> &[Orientation] {
        &self.orientations
    }
    /// The current episode's instruction (a paraphrase under a `language` shift).
    pub fn instruction(&self) -> &str {
        &self.instruction
    }
    /// The task's paraphrases, in the order `language:paraphrase=K` numbers them from 1.
    pub fn set_paraphrases(&mut self, paraphrases: Vec<String>) {
        self.paraphrases = paraphrases.into_iter().map(Arc::from).collect();
    }
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    pub fn shift_params(&self) -> &serde_json::Value {
        &self.shift_params
    }
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The entity table of the env's instance masks (its Python `mask_entities()`).
    pub fn mask_entities(&self) -> Result<Vec<MaskEntity>, EnvError> {
        with_gil(|py| {
            let task = &self.task;
            let e = self
                .obj
                .bind(py)
                .call_method0("mask_entities")
                .map_err(|e| py_error(py, e, "grouping bodies into entities", Some(task)))?;
            let v = to_json(py, &e, "reading the entity table", task)?;
            serde_json::from_value(v).map_err(|e| EnvError::Invalid {
                what: "entity table",
                value: task.clone(),
                message: e.to_string(),
            })
        })
    }

    /// Instance masks of the current state: per camera, upright `(H·W)` entity ids (its Python
    /// `masks()`, storm's segmentation renderer).
    pub fn masks(&self) -> Result<Vec<Vec<u8>>, EnvError> {
        self.require_episode()?;
        with_gil(|py| {
            let task = Some(self.task.as_str());
            let list = self
                .obj
                .bind(py)
                .call_method0("masks")
                .map_err(|e| py_error(py, e, "rendering instance masks", task))?;
            let list: Vec<numpy::PyReadonlyArray2<u8>> = list
                .extract()
                .map_err(|e| py_error(py, e, "reading instance masks", task))?;
            Ok(list
                .iter()
                .map(|a| a.as_array().iter().copied().collect())
                .collect())
        })
    }

    pub fn require_episode(&self) -> Result<(), EnvError> {
        if self.in_episode {
            Ok(())
        } else {
            Err(EnvError::Usage {
                task: self.task.clone(),
                message: "step before reset, or after the episode was done".into(),
            })
        }
    }

    /// The first four items of a reset/step tuple as a [`Frame`]: one copy per array.
    fn frame(&self, py: Python<'_>, t: &Bound<'_, PyTuple>, what: &str) -> Result<Frame, EnvError> {
        let task = Some(self.task.as_str());
        let bad = |e: PyErr| py_error(py, e, what, task);
        let item = |i| t.get_item(i).map_err(bad);
        let images = item(0)?;
        let images = images.cast::<PyList>().map_err(|e| bad(e.into()))?;
        if images.len() != self.cameras.len() {
            return Err(EnvError::Usage {
                task: self.task.clone(),
                message: format!(
                    "{what}: {} images for {} cameras",
                    images.len(),
                    self.cameras.len()
                ),
            });
        }
        let mut out = Vec::with_capacity(images.len());
        for (i, img) in images.iter().enumerate() {
            let arr: PyReadonlyArray3<u8> = img.extract::<PyReadonlyArray3<u8>>().map_err(bad)?;
            let [h, w, c] = [arr.shape()[0], arr.shape()[1], arr.shape()[2]];
            if c != 3 {
                return Err(EnvError::Usage {
                    task: self.task.clone(),
                    message: format!("{what}: camera {} gave {c} channels", self.cameras[i]),
                });
            }
            // Non-contiguous arrays (a numpy view) are refused rather than copied twice.
            let raw = arr.as_slice().map_err(|e| EnvError::Python {
                context: format!("{what}: reading frame of {}", self.cameras[i]),
                task: task.map(str::to_string),
                message: e.to_string(),
                traceback: String::new(),
            })?;
            let mut rgb = Vec::new();
            orient_into(raw, h, w, self.orientations[i], &mut rgb);
            out.push(Image {
                camera: self.cameras[i].clone(),
                height: h,
                width: w,
                rgb,
            });
        }
        let vec = |i: usize| -> Result<Vec<f64>, EnvError> {
            let a = item(i)?;
            let a: PyReadonlyArray1<f64> = a.extract::<PyReadonlyArray1<f64>>().map_err(bad)?;
            Ok(a.as_array().to_vec())
        };
        Ok(Frame {
            images: out,
            proprio: vec(1)?.into_iter().map(|x| x as f32).collect(),
            state: vec(2)?,
            sim_state: vec(3)?,
        })
    }

    fn observation(&self, frame: Frame) -> Observation {
        Observation {
            frame,
            instruction: self.instruction.clone(),
        }
    }

    pub fn reset(&mut self, spec: &EpisodeSpec) -> Result<Observation, EnvError> {
        let components: Vec<_> = spec
            .shift
            .components()
            .iter()
            .map(|c| c.python_args())
            .collect();
        let what = format!("reset(seed={}, shift={})", spec.seed, spec.shift);
        // A reset that fails leaves no episode to step in.
        self.in_episode = false;
        let current = match spec.shift.paraphrase() {
            None => self.task_instruction.clone(),
            Some(k) => self
                .paraphrases
                .get(k - 1)
                .cloned()
                .ok_or_else(|| EnvError::Usage {
                    task: self.task.clone(),
                    message: format!(
                        "{what}: the task has {} paraphrases (configs/instructions), not {k}",
                        self.paraphrases.len()
                    ),
                })?,
        };
        let (frame, params) = with_gil(|py| {
            let task = Some(self.task.as_str());
            let env = self.obj.bind(py);
            let r = env
                .call_method1("reset", (spec.seed, components))
                .map_err(|e| py_error(py, e, &what, task))?;
            let t = r
                .cast::<PyTuple>()
                .map_err(|e| py_error(py, e.into(), &what, task))?;
            let frame = self.frame(py, t, &what)?;
            let params = env
                .getattr("shift_params")
                .map_err(|e| py_error(py, e, "reading the shift parameters", task))?;
            let params = to_json(py, &params, "reading the shift parameters", &self.task)?;
            Ok::<_, EnvError>((frame, params))
        })?;
        self.shift_params = params;
        self.instruction = current;
        self.steps = 0;
        self.success = false;
        self.in_episode = true;
        Ok(self.observation(frame))
    }

    pub fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        if action.len() != self.action_dim {
            return Err(EnvError::ActionSize {
                task: self.task.clone(),
                expected: self.action_dim,
                got: action.len(),
            });
        }
        self.require_episode()?;
        let what = format!("step {}", self.steps);
        let (frame, reward, success_now) = with_gil(|py| {
            let task = Some(self.task.as_str());
            let a = PyArray1::from_slice(py, action);
            let r = self
                .obj
                .bind(py)
                .call_method1("step", (a,))
                .map_err(|e| py_error(py, e, &what, task))?;
            let t = r
                .cast::<PyTuple>()
                .map_err(|e| py_error(py, e.into(), &what, task))?;
            let frame = self.frame(py, t, &what)?;
            let scalar = |i| t.get_item(i).map_err(|e| py_error(py, e, &what, task));
            let reward: f64 = scalar(4)?
                .extract::<f64>()
                .map_err(|e| py_error(py, e, &what, task))?;
            let success: bool = scalar(5)?
                .extract::<bool>()
                .map_err(|e| py_error(py, e, &what, task))?;
            Ok::<_, EnvError>((frame, reward as f32, success))
        })?;
        Ok(self.advance(frame, reward, success_now))
    }

    /// Count a step taken (by [`Self::step`] or an env-specific call) and latch success.
    pub fn advance(&mut self, frame: Frame, reward: f32, success_now: bool) -> Step {
        self.steps += 1;
        self.success |= success_now;
        let done = self.steps >= self.horizon;
        if done {
            self.in_episode = false;
        }
        Step {
            observation: self.observation(frame),
            reward,
            success: self.success,
            success_now,
            done,
        }
    }

    /// Read an observation tuple returned by an env-specific Python call.
    pub fn read_observation(
        &self,
        py: Python<'_>,
        t: &Bound<'_, PyTuple>,
        what: &str,
    ) -> Result<Observation, EnvError> {
        Ok(self.observation(self.frame(py, t, what)?))
    }

    pub fn close(&mut self) {
        self.in_episode = false;
        with_gil(|py| {
            // Closing twice is harmless on the Python side; a failure here has nothing to save.
            let _ = self.obj.bind(py).call_method0("close");
        });
    }
}
