//! Import of LIBERO / robomimic HDF5 demonstrations (docs/simulators.md#hdf5-demonstrations) into
//! the episode format of `data::episodes`, one file per demo. h5py reads the arrays
//! (`python/storm_envs/hdf5_io.py`); the frames cross once, as the episode buffer is filled.
//!
//! Mapping: `obs/agentview_rgb` → `observation.images.agentview`, `obs/eye_in_hand_rgb` →
//! `observation.images.robot0_eye_in_hand` (turned upright by default: rows reversed for files
//! in robosuite's "opengl" image convention, LIBERO's, as the live env does; copied for
//! "opencv" files); `observation.state` = `ee_pos ‖ ee_ori ‖ gripper_states` (8-d, LeRobot's
//! LIBERO state); `observation.environment_state` = every other low-dim `obs/*` key, sorted by name;
//! `observation.sim_state` = the `states` row of the frame (LIBERO's create_dataset.py records
//! frame k after action k, in `states[k+1]`, so rows are shifted and the last is NaN: the file
//! lacks it; robomimic's own files render frame k from `states[k]`); `action` = `actions`;
//! `next.reward` = `rewards`; `next.success` = latched `rewards > 0` ([`SUCCESS_FROM`]; `dones`
//! also ends unsolved demos); the instruction is `problem_info["language_instruction"]`; the task
//! is the BDDL file's stem (`bddl_file_name`), else the instruction, else the env name.
//!
//! robomimic's own layout (`obs/agentview_image`, `obs/robot0_eye_in_hand_image`,
//! `obs/robot0_eef_{pos,quat}`, `obs/robot0_gripper_qpos`) maps to the same names, the quaternion
//! turned into LIBERO's axis-angle.

use std::path::Path;

use numpy::{PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray4, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use super::python::{import, py_error, with_gil};
use super::render::{orient_into, Orientation};
use super::EnvError;
use crate::data::episodes::{DatasetInfo, EpisodeBuffer, EpisodeMeta, EpisodeWriter, Frame, Image};

/// LIBERO's control frequency (robosuite `control_freq=20`).
pub const LIBERO_FPS: f32 = 20.0;

#[derive(Debug, Clone)]
pub struct ImportOptions {
    /// Task name for the episodes (default: what the file says, see the module doc; the file
    /// name without `_demo.hdf5` when it says nothing).
    pub task: Option<String>,
    /// Turn frames upright according to the file's `macros_image_convention` (robosuite's
    /// "opengl" frames are stored bottom row first); false copies them as stored.
    pub upright: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        Self {
            task: None,
            upright: true,
        }
    }
}

/// What an import wrote.
#[derive(Debug, Clone)]
pub struct ImportReport {
    pub task: String,
    pub instruction: String,
    pub episodes: usize,
    pub frames: usize,
}

/// Import every `data/demo_<i>` of `file` into the dataset at `out` (created or extended; its
/// settings must match). Needs [`super::python::start`] first. Every demo is checked before the
/// first episode is written, and a failure part-way removes what this import wrote, so `out` is
/// left as it was.
pub fn import_robomimic(
    file: &Path,
    out: &Path,
    opts: &ImportOptions,
) -> Result<ImportReport, EnvError> {
    if !file.is_file() {
        return Err(EnvError::Config {
            path: file.to_path_buf(),
            message: "no such file (expected a LIBERO / robomimic .hdf5 demonstration file)".into(),
        });
    }
    let out_existed = out.exists();
    let info_existed = out.join("meta/info.json").exists();
    let mut written = Vec::new();
    let result = import_into(file, out, opts, &mut written);
    if result.is_err() {
        // Nothing half-written: the episodes of this import go, and so does a dataset folder it
        // created.
        if !out_existed {
            let _ = std::fs::remove_dir_all(out);
        } else {
            for p in &written {
                let _ = std::fs::remove_file(p);
            }
            if !info_existed {
                let _ = std::fs::remove_file(out.join("meta/info.json"));
            }
        }
    }
    result
}

fn import_into(
    file: &Path,
    out: &Path,
    opts: &ImportOptions,
    written: &mut Vec<std::path::PathBuf>,
) -> Result<ImportReport, EnvError> {
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ctx = format!("reading {}", file.display());
    with_gil(|py| {
        let err = |e: PyErr| py_error(py, e, &ctx, None);
        let module = import(py, "storm_envs.hdf5_io")?;
        let f = module
            .getattr("RobomimicFile")
            .and_then(|c| c.call1((file.to_string_lossy().as_ref(),)))
            .map_err(|e| file_error(py, e, file, &ctx))?;
        let info = f.call_method0("info").map_err(err)?;
        let info = info.cast::<PyDict>().map_err(|e| err(e.into()))?;
        let item = |k: &str| {
            info.get_item(k)
                .map_err(err)?
                .ok_or_else(|| err(pyo3::exceptions::PyKeyError::new_err(k.to_string())))
        };
        let demos: Vec<String> = item("demos")?.extract::<Vec<String>>().map_err(&err)?;
        let cameras: Vec<String> = item("cameras")?.extract::<Vec<String>>().map_err(&err)?;
        let instruction: String = item("instruction")?.extract::<String>().map_err(&err)?;
        let layout: String = item("layout")?.extract::<String>().map_err(&err)?;
        let file_task: String = item("task")?.extract::<String>().map_err(&err)?;
        // --task, else what the file says (BDDL name, instruction, env), else the file name.
        let task = opts.task.clone().unwrap_or_else(|| {
            if file_task.is_empty() {
                stem.trim_end_matches("_demo").to_string()
            } else {
                file_task.clone()
            }
        });
        let err = |e: PyErr| py_error(py, e, &ctx, Some(&task));
        let convention: String = item("image_convention")?
            .extract::<String>()
            .map_err(&err)?;
        let orientation = match (opts.upright, convention.as_str()) {
            (true, "opengl") => Orientation::FlipRows,
            _ => Orientation::Upright,
        };
        let mut writer: Option<EpisodeWriter> = None;
        let mut frames = 0;
        for (slot, name) in demos.iter().enumerate() {
            let d = f.call_method1("demo", (name.as_str(),)).map_err(err)?;
            let d = d.cast::<PyDict>().map_err(|e| err(e.into()))?;
            let get = |k: &str| {
                d.get_item(k)
                    .map_err(err)?
                    .ok_or_else(|| err(pyo3::exceptions::PyKeyError::new_err(k.to_string())))
            };
            let images = get("images")?;
            let images = images.cast::<PyList>().map_err(|e| err(e.into()))?;
            let images: Vec<PyReadonlyArray4<u8>> = images
                .iter()
                .map(|a| a.extract::<PyReadonlyArray4<u8>>().map_err(&err))
                .collect::<Result<_, _>>()?;
            let proprio: PyReadonlyArray2<f64> = get("proprio")?
                .extract::<PyReadonlyArray2<f64>>()
                .map_err(&err)?;
            let state: PyReadonlyArray2<f64> = get("state")?
                .extract::<PyReadonlyArray2<f64>>()
                .map_err(&err)?;
            let sim: PyReadonlyArray2<f64> = get("sim_state")?
                .extract::<PyReadonlyArray2<f64>>()
                .map_err(&err)?;
            let actions: PyReadonlyArray2<f32> = get("actions")?
                .extract::<PyReadonlyArray2<f32>>()
                .map_err(&err)?;
            let rewards: PyReadonlyArray1<f64> = get("rewards")?
                .extract::<PyReadonlyArray1<f64>>()
                .map_err(&err)?;
            let success: PyReadonlyArray1<f64> = get("success")?
                .extract::<PyReadonlyArray1<f64>>()
                .map_err(&err)?;
            let (proprio, state, sim, actions) = (
                proprio.as_array(),
                state.as_array(),
                sim.as_array(),
                actions.as_array(),
            );
            let (rewards, success) = (rewards.as_array(), success.as_array());
            let t = actions.nrows();
            let bad_len = [
                proprio.nrows(),
                state.nrows(),
                sim.nrows(),
                rewards.len(),
                success.len(),
            ]
            .into_iter()
            .chain(images.iter().map(|i| i.shape()[0]))
            .any(|n| n != t);
            if bad_len {
                return Err(EnvError::Invalid {
                    what: "robomimic demo",
                    value: format!("{}:{name}", file.display()),
                    message: format!("arrays of different lengths (actions have {t} rows)"),
                });
            }
            let (h, w) = images
                .first()
                .map(|i| (i.shape()[1], i.shape()[2]))
                .unwrap_or((0, 0));
            if writer.is_none() {
                let render = serde_json::json!({
                    "source": "robomimic-hdf5",
                    "layout": layout,
                    "orientation": orientation,
                    "env_name": item("env_name")?.extract::<String>().map_err(&err)?,
                });
                let info = DatasetInfo::new(
                    "libero",
                    LIBERO_FPS,
                    render,
                    "none",
                    &cameras,
                    (h, w),
                    proprio.ncols(),
                    state.ncols(),
                    0,
                    actions.ncols(),
                );
                writer = Some(EpisodeWriter::create_or_open(out, info)?);
            }
            let mut buffer = EpisodeBuffer::new();
            let slices: Vec<&[u8]> = images
                .iter()
                .map(|i| i.as_slice())
                .collect::<Result<_, _>>()
                .map_err(|e| EnvError::Invalid {
                    what: "image array",
                    value: name.clone(),
                    message: e.to_string(),
                })?;
            for step in 0..t {
                let frame = Frame {
                    images: slices
                        .iter()
                        .zip(&cameras)
                        .map(|(raw, cam)| {
                            let mut rgb = Vec::with_capacity(h * w * 3);
                            orient_into(
                                &raw[step * h * w * 3..(step + 1) * h * w * 3],
                                h,
                                w,
                                orientation,
                                &mut rgb,
                            );
                            Image {
                                camera: cam.clone(),
                                height: h,
                                width: w,
                                rgb,
                            }
                        })
                        .collect(),
                    proprio: proprio.row(step).iter().map(|&x| x as f32).collect(),
                    state: state.row(step).to_vec(),
                    sim_state: sim.row(step).to_vec(),
                };
                let action: Vec<f32> = actions.row(step).to_vec();
                buffer.push(&frame, &action, rewards[step] as f32, success[step] != 0.0)?;
            }
            let meta = EpisodeMeta {
                task: task.clone(),
                instruction: instruction.clone(),
                slot,
                seed: 0,
                failed_seeds: vec![],
                shift: "none".into(),
                shift_params: serde_json::json!({
                    "source_file": file.display().to_string(),
                    "demo": name,
                    "layout": layout,
                    "success_from": SUCCESS_FROM,
                }),
                length: 0,
                success_step: None,
                policy: "human teleoperation (robomimic HDF5)".into(),
            };
            let w = writer.as_ref().expect("writer made above");
            let path = w.episode_path(&task, slot);
            if !path.exists() {
                written.push(path);
            }
            w.write(&buffer, meta)?;
            frames += t;
        }
        let _ = f.call_method0("close");
        if let Some(w) = &writer {
            w.write_index()?;
        }
        Ok(ImportReport {
            task: task.clone(),
            instruction,
            episodes: demos.len(),
            frames,
        })
    })
}

/// How `next.success` is derived, recorded in every imported episode: the files carry no
/// success flag of their own, and `dones` is 1 at the end of every demo, solved or not.
pub const SUCCESS_FROM: &str =
    "rewards: solved from the first step with a positive reward on (LIBERO's create_dataset.py \
     sets the last reward of every kept demo to 1: its demos are assumed successful)";

/// A file the reader refuses (`hdf5_io.ImportError_`, h5py's OSError) is one line naming it;
/// anything else is a Python error with its traceback.
fn file_error(py: Python<'_>, e: PyErr, file: &Path, ctx: &str) -> EnvError {
    let is_refusal = e
        .get_type(py)
        .name()
        .map(|n| n == "ImportError_")
        .unwrap_or(false);
    if is_refusal {
        let message = e.value(py).to_string();
        let prefix = format!("{}: ", file.display());
        return EnvError::Config {
            path: file.to_path_buf(),
            message: message
                .strip_prefix(&prefix)
                .unwrap_or(&message)
                .to_string(),
        };
    }
    py_error(py, e, ctx, None)
}
