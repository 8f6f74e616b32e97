//! Level 1: run directories and checkpoints, written atomically so that a crash never leaves a
//! checkpoint that looks complete but is not.
//!
//! ```text
//! RUN/config.toml            the resolved config (what --resume reloads)
//! RUN/metrics.jsonl          one JSON object per logged step
//! RUN/ckpt/step-000500/      model.safetensors, optim.safetensors, state.json
//! RUN/ckpt/latest            name of the last complete checkpoint, written last
//! ```
//! A checkpoint directory is assembled under a temporary name and renamed into place; `latest`
//! is replaced atomically afterwards. Models write and read their own named tensors, so this
//! module knows no model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{de::DeserializeOwned, Serialize};

use crate::util::fs::{atomic_write, save_safetensors};

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: no checkpoint yet (ckpt/latest is missing): nothing to resume")]
    NoCheckpoint { path: PathBuf },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// What one checkpoint holds.
pub struct Checkpoint<S> {
    pub model: HashMap<String, Tensor>,
    pub optim: HashMap<String, Tensor>,
    pub state: S,
    pub dir: PathBuf,
}

#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> Self {
        Self {
            root: root.to_path_buf(),
        }
    }

    pub fn config_path(&self) -> PathBuf {
        self.root.join("config.toml")
    }

    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    fn ckpt_root(&self) -> PathBuf {
        self.root.join("ckpt")
    }

    pub fn write_config<C: Serialize>(&self, cfg: &C) -> Result<(), CheckpointError> {
        let text = toml::to_string_pretty(cfg).map_err(|e| io(&self.config_path(), e))?;
        atomic_write(&self.config_path(), text.as_bytes()).map_err(|e| io(&self.config_path(), e))
    }

    pub fn read_config<C: DeserializeOwned>(&self) -> Result<C, CheckpointError> {
        crate::util::config::load_toml(&self.config_path()).map_err(|e| CheckpointError::Invalid {
            path: self.config_path(),
            message: e.to_string(),
        })
    }

    /// Save a checkpoint for `step`; returns its directory.
    pub fn save<S: Serialize>(
        &self,
        step: u64,
        model: &HashMap<String, Tensor>,
        optim: &HashMap<String, Tensor>,
        state: &S,
    ) -> Result<PathBuf, CheckpointError> {
        let name = format!("step-{step:09}");
        let root = self.ckpt_root();
        let final_dir = root.join(&name);
        let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
        save_safetensors(&tmp.join("model.safetensors"), model).map_err(|e| io(&tmp, e))?;
        save_safetensors(&tmp.join("optim.safetensors"), optim).map_err(|e| io(&tmp, e))?;
        let json = serde_json::to_vec_pretty(state).map_err(|e| io(&tmp, e))?;
        atomic_write(&tmp.join("state.json"), &json).map_err(|e| io(&tmp, e))?;
        if final_dir.exists() {
            std::fs::remove_dir_all(&final_dir).map_err(|e| io(&final_dir, e))?;
        }
        std::fs::rename(&tmp, &final_dir).map_err(|e| io(&final_dir, e))?;
        atomic_write(&root.join("latest"), name.as_bytes()).map_err(|e| io(&root, e))?;
        Ok(final_dir)
    }

    /// The directory of the last complete checkpoint.
    pub fn latest(&self) -> Result<PathBuf, CheckpointError> {
        let latest = self.ckpt_root().join("latest");
        let name = std::fs::read_to_string(&latest).map_err(|_| CheckpointError::NoCheckpoint {
            path: self.root.clone(),
        })?;
        let dir = self.ckpt_root().join(name.trim());
        if !dir.is_dir() {
            return Err(CheckpointError::Invalid {
                path: latest,
                message: format!("points to missing {}", dir.display()),
            });
        }
        Ok(dir)
    }

    /// Load the checkpoint in `dir` (e.g. [`RunDir::latest`]).
    pub fn load<S: DeserializeOwned>(
        dir: &Path,
        device: &Device,
    ) -> Result<Checkpoint<S>, CheckpointError> {
        let read = |f: &str| -> Result<HashMap<String, Tensor>, CheckpointError> {
            let p = dir.join(f);
            candle_core::safetensors::load(&p, device).map_err(|e| io(&p, e))
        };
        let state_path = dir.join("state.json");
        let text = std::fs::read_to_string(&state_path).map_err(|e| io(&state_path, e))?;
        let state = serde_json::from_str(&text).map_err(|e| CheckpointError::Invalid {
            path: state_path.clone(),
            message: e.to_string(),
        })?;
        Ok(Checkpoint {
            model: read("model.safetensors")?,
            optim: read("optim.safetensors")?,
            state,
            dir: dir.to_path_buf(),
        })
    }
}

/// Every variable of a `VarMap` as named tensors: copies of the current values, which later
/// optimiser steps do not change. (candle's `detach()` alone shares the variable's storage, so a
/// snapshot taken before a step would change with the step.)
pub fn varmap_tensors(map: &candle_nn::VarMap) -> HashMap<String, Tensor> {
    map.data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| {
            let t = v.as_tensor().detach();
            // A copy of a tensor in storage that only this snapshot owns.
            let copy = t.copy().expect("copying a variable");
            (k.clone(), copy)
        })
        .collect()
}

/// Overwrite every variable of `map` from `tensors`; a missing or misshapen tensor is an error.
pub fn load_varmap(
    map: &candle_nn::VarMap,
    tensors: &HashMap<String, Tensor>,
    source: &Path,
) -> Result<(), CheckpointError> {
    let data = map.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let Some(t) = tensors.get(name) else {
            return Err(CheckpointError::Invalid {
                path: source.to_path_buf(),
                message: format!("missing tensor `{name}`"),
            });
        };
        if t.dims() != var.dims() {
            return Err(CheckpointError::Invalid {
                path: source.to_path_buf(),
                message: format!(
                    "tensor `{name}` has shape {:?}, the model expects {:?}",
                    t.dims(),
                    var.dims()
                ),
            });
        }
        var.set(
            &t.to_dtype(var.dtype())
                .and_then(|t| t.to_device(var.device()))
                .map_err(|e| io(source, e))?,
        )
        .map_err(|e| io(source, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn a_snapshot_does_not_change_when_the_variable_does() {
        let map = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu);
        let w = vb
            .get_with_hints(3, "w", candle_nn::Init::Const(1.0))
            .unwrap();
        let snap = varmap_tensors(&map);
        // An optimiser step writes into the variable's storage in place.
        map.data().lock().unwrap()["w"]
            .set(&Tensor::new(&[5f32, 6., 7.], &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!(w.to_vec1::<f32>().unwrap(), vec![5., 6., 7.]);
        assert_eq!(snap["w"].to_vec1::<f32>().unwrap(), vec![1., 1., 1.]);
    }
}
