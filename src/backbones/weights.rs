//! Reading a Hugging Face checkpoint directory: `config.json` and the safetensors weights.
//!
//! Tensors are read once into memory, renamed where a newer transformers writes other names, and
//! handed to the models through a `VarBuilder` that casts them to the compute dtype on access.
//! Errors name the file, and the tensor where there is one.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::de::DeserializeOwned;

#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    #[error(transparent)]
    Resolve(#[from] crate::util::hub::ResolveError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path} is not a valid safetensors file: {message}")]
    Safetensors { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Model {
        path: PathBuf,
        #[source]
        source: candle_core::Error,
    },
    #[error("{0}")]
    Other(String),
}

/// The files of one checkpoint.
#[derive(Debug, Clone)]
pub struct Weights {
    /// The checkpoint directory (where `config.json` lives).
    pub dir: PathBuf,
    /// The safetensors files, in shard order.
    pub files: Vec<PathBuf>,
}

impl Weights {
    /// Find the weights for a `--model` argument: a directory, a `.safetensors` file (its
    /// directory then holds `config.json`) or a hub id in the local cache.
    pub fn resolve(spec: &str) -> Result<Self, LoadError> {
        let path = crate::util::hub::resolve_model(spec)?;
        Self::from_path(&path)
    }

    pub fn from_path(path: &Path) -> Result<Self, LoadError> {
        if path.is_file() {
            let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
            return Ok(Self {
                dir,
                files: vec![path.to_path_buf()],
            });
        }
        let index = path.join("model.safetensors.index.json");
        if index.is_file() {
            #[derive(serde::Deserialize)]
            struct Index {
                weight_map: HashMap<String, String>,
            }
            let idx: Index = crate::util::config::load_json(&index)
                .map_err(|e| LoadError::Other(e.to_string()))?;
            let mut files: Vec<String> = idx.weight_map.into_values().collect();
            files.sort();
            files.dedup();
            let files = files.into_iter().map(|f| path.join(f)).collect();
            return Ok(Self {
                dir: path.to_path_buf(),
                files,
            });
        }
        let single = path.join("model.safetensors");
        if single.is_file() {
            return Ok(Self {
                dir: path.to_path_buf(),
                files: vec![single],
            });
        }
        Err(LoadError::File {
            path: path.to_path_buf(),
            message: "no model.safetensors or model.safetensors.index.json in this directory \
                      (PyTorch .bin checkpoints are not read: convert them to safetensors)"
                .into(),
        })
    }

    /// Parse `config.json` of this checkpoint into `T`.
    pub fn config<T: DeserializeOwned>(&self) -> Result<T, LoadError> {
        let path = self.dir.join("config.json");
        if !path.is_file() {
            return Err(LoadError::File {
                path,
                message: "missing config.json".into(),
            });
        }
        crate::util::config::load_json(&path).map_err(|e| LoadError::Other(e.to_string()))
    }

    /// A fingerprint of the checkpoint's content (config.json and every weight file, hashed in
    /// full), so that caches keyed by it are rebuilt when the weights change, wherever they live.
    pub fn fingerprint(&self) -> Result<String, LoadError> {
        let mut h = crate::util::hash::FNV_OFFSET;
        let config = self.dir.join("config.json");
        for f in std::iter::once(&config).chain(self.files.iter()) {
            let bytes = std::fs::read(f).map_err(|e| LoadError::File {
                path: f.clone(),
                message: e.to_string(),
            })?;
            h = crate::util::hash::fnv1a(&bytes, h);
        }
        Ok(format!("{h:016x}"))
    }

    /// A path to name in errors: the single file, or the directory of a sharded checkpoint.
    pub fn display_path(&self) -> PathBuf {
        match self.files.as_slice() {
            [one] => one.clone(),
            _ => self.dir.clone(),
        }
    }

    /// Read every tensor, applying `rename` to each name, into a `VarBuilder` of `dtype`.
    pub fn var_builder(
        &self,
        dtype: DType,
        device: &Device,
        rename: impl Fn(&str) -> String,
    ) -> Result<VarBuilder<'static>, LoadError> {
        Ok(VarBuilder::from_tensors(
            self.tensors(device, rename)?,
            dtype,
            device,
        ))
    }

    /// Every tensor of every shard, as stored, keyed by `rename` of its name.
    pub fn tensors(
        &self,
        device: &Device,
        rename: impl Fn(&str) -> String,
    ) -> Result<HashMap<String, Tensor>, LoadError> {
        let mut all: HashMap<String, Tensor> = HashMap::new();
        for file in &self.files {
            let bytes = std::fs::read(file).map_err(|e| LoadError::File {
                path: file.clone(),
                message: e.to_string(),
            })?;
            // Validate with the safetensors crate first: its messages say what is wrong with the
            // header, where candle's would only say "deserialize".
            if let Err(e) = safetensors::SafeTensors::deserialize(&bytes) {
                return Err(LoadError::Safetensors {
                    path: file.clone(),
                    message: e.to_string(),
                });
            }
            let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
                LoadError::Safetensors {
                    path: file.clone(),
                    message: e.to_string(),
                }
            })?;
            for (name, t) in tensors {
                all.insert(rename(&name), t);
            }
        }
        Ok(all)
    }
}
