//! Import of LIBERO / robomimic HDF5 demonstrations (robot-ecosystem.md §3.4) into the episode
//! format of `data::episodes`, one file per demo. h5py reads the arrays
//! (`python/storm_envs/hdf5_io.py`); the frames cross once, as the episode buffer is filled.
//!
//! Mapping: `obs/agentview_rgb` → `observation.images.agentview`, `obs/eye_in_hand_rgb` →
//! `observation.images.robot0_eye_in_hand` (turned upright by default: rows reversed for files
//! in robosuite's "opengl" image convention, LIBERO's, as the live env does; copied for
//! "opencv" files); `observation.state` = `ee_pos ‖ ee_ori ‖ gripper_states` (8-d, LeRobot's
//! LIBERO state); `observation.environment_state` = every other low-dim `obs/*` key, sorted by name;
//! `observation.sim_state` = `states`; `action` = `actions`; `next.reward` = `rewards`;
//! `next.success` = `dones`; the instruction is `problem_info["language_instruction"]`.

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
    /// Task name for the episodes (default: the file name without `_demo.hdf5`).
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
/// settings must match). Needs [`super::python::start`] first.
pub fn import_robomimic(
    file: &Path,
    out: &Path,
    opts: &ImportOptions,
) -> Result<ImportReport, EnvError> {
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let task = opts
        .task
        .clone()
        .unwrap_or_else(|| stem.trim_end_matches("_demo").to_string());
    let ctx = format!("reading {}", file.display());
    with_gil(|py| {
        let err = |e: PyErr| py_error(py, e, &ctx, Some(&task));
        let module = import(py, "storm_envs.hdf5_io")?;
        let f = module
            .getattr("RobomimicFile")
            .and_then(|c| c.call1((file.to_string_lossy().as_ref(),)))
            .map_err(err)?;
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
            let dones: PyReadonlyArray1<f64> = get("dones")?
                .extract::<PyReadonlyArray1<f64>>()
                .map_err(&err)?;
            let (proprio, state, sim, actions) = (
                proprio.as_array(),
                state.as_array(),
                sim.as_array(),
                actions.as_array(),
            );
            let (rewards, dones) = (rewards.as_array(), dones.as_array());
            let t = actions.nrows();
            let bad_len = [
                proprio.nrows(),
                state.nrows(),
                sim.nrows(),
                rewards.len(),
                dones.len(),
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
                buffer.push(&frame, &action, rewards[step] as f32, dones[step] != 0.0)?;
            }
            let meta = EpisodeMeta {
                task: task.clone(),
                instruction: instruction.clone(),
                slot,
                seed: 0,
                failed_seeds: vec![],
                shift: "none".into(),
                shift_params: serde_json::json!({ "source_file": file.display().to_string(), "demo": name }),
                length: 0,
                success_step: None,
                policy: "human teleoperation (robomimic HDF5)".into(),
            };
            writer
                .as_ref()
                .expect("writer made above")
                .write(&buffer, meta)?;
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
