//! Level 1: run directories and checkpoints, written atomically so that a crash never leaves a
//! checkpoint that looks complete but is not.
//!
//! ```text
//! RUN/config.toml            the resolved config (what --resume reloads)
//! RUN/metrics.jsonl          one JSON object per logged step
//! RUN/ckpt/step-000500/      model.safetensors, optim.safetensors, state.json,
//!                            manifest.json (size and CRC-32 of each of the three, written last)
//! RUN/ckpt/latest            name of the last complete checkpoint, written last
//! RUN/.lock                  held by the process writing this run (see below)
//! ```
//! A checkpoint directory is assembled under a temporary name and renamed into place; `latest`
//! is replaced atomically afterwards. Models write and read their own named tensors, so this
//! module knows no model.
//!
//! Damage after the fact (a copy cut short, a flipped bit) is caught by the manifest: a latest
//! checkpoint that does not match it is passed over, with a warning, for the newest earlier one
//! that does. Checkpoints written before manifests existed are read unverified, with a note.
//! Two processes writing one run folder would interleave checkpoints and logs: the first write
//! (config or checkpoint) takes an advisory lock on the folder, and a second process is refused
//! with the first one's pid.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{Device, Tensor};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::util::checksum::FileSum;
use crate::util::fs::{atomic_write, safetensors_bytes, DirLock};

/// The files of a checkpoint, in the order they are written; the manifest comes after them.
const FILES: [&str; 3] = ["model.safetensors", "optim.safetensors", "state.json"];
const MANIFEST: &str = "manifest.json";

/// `manifest.json`: what each file of a checkpoint must be.
#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    files: BTreeMap<String, FileSum>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: no checkpoint yet (ckpt/latest is missing): nothing to resume")]
    NoCheckpoint { path: PathBuf },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path} {damage}")]
    Damaged {
        path: PathBuf,
        damage: crate::util::checksum::Damage,
    },
    #[error(transparent)]
    Locked(#[from] crate::util::fs::LockError),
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
    /// The run-folder lock, taken at the first write and shared by clones.
    lock: Arc<Mutex<Option<DirLock>>>,
    /// The checkpoint [`RunDir::latest`] verified (so its warning is given once).
    verified: Arc<Mutex<Option<PathBuf>>>,
}

impl RunDir {
    pub fn new(root: &Path) -> Self {
        Self {
            root: root.to_path_buf(),
            lock: Arc::default(),
            verified: Arc::default(),
        }
    }

    /// Take the run folder for this process, if not yet taken; refused while another process
    /// holds it. A second `RunDir` on the same folder in this process (a test that trains and
    /// then resumes) finds its own pid there and goes on: storm coordinates itself.
    fn claim(&self) -> Result<(), CheckpointError> {
        let mut lock = self.lock.lock().expect("run lock");
        if lock.is_none() {
            match DirLock::try_exclusive(&self.root, ".lock") {
                Ok(l) => *lock = Some(l),
                Err(crate::util::fs::LockError::Held { pid, .. })
                    if pid == std::process::id().to_string() => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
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
        self.claim()?;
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
        self.claim()?;
        let name = format!("step-{step:09}");
        let root = self.ckpt_root();
        let final_dir = root.join(&name);
        let tmp = root.join(format!(".{name}.tmp-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let result = (|| {
            std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
            let contents = [
                safetensors_bytes(&tmp.join(FILES[0]), model).map_err(|e| io(&tmp, e))?,
                safetensors_bytes(&tmp.join(FILES[1]), optim).map_err(|e| io(&tmp, e))?,
                serde_json::to_vec_pretty(state).map_err(|e| io(&tmp, e))?,
            ];
            let mut files = BTreeMap::new();
            for (file, bytes) in FILES.iter().zip(&contents) {
                let path = final_dir.join(file);
                atomic_write(&tmp.join(file), bytes).map_err(|e| io(&path, e))?;
                files.insert(file.to_string(), FileSum::of_bytes(bytes));
            }
            let manifest = serde_json::to_vec_pretty(&Manifest { files }).expect("serialises");
            atomic_write(&tmp.join(MANIFEST), &manifest)
                .map_err(|e| io(&final_dir.join(MANIFEST), e))?;
            if final_dir.exists() {
                std::fs::remove_dir_all(&final_dir).map_err(|e| io(&final_dir, e))?;
            }
            std::fs::rename(&tmp, &final_dir).map_err(|e| io(&final_dir, e))
        })();
        if result.is_err() {
            // A full disk or a failed write: the half-made directory goes, the previous
            // checkpoints and `latest` stay as they were.
            let _ = std::fs::remove_dir_all(&tmp);
        }
        result?;
        let latest = root.join("latest");
        atomic_write(&latest, name.as_bytes()).map_err(|e| io(&latest, e))?;
        *self.verified.lock().expect("verified") = Some(final_dir.clone());
        Ok(final_dir)
    }

    /// The directory of the last complete, undamaged checkpoint. When the one `latest` names
    /// does not match its manifest, the newest earlier checkpoint that does is returned, with a
    /// warning naming the damaged file; with none left, the damage is the error.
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
        let mut verified = self.verified.lock().expect("verified");
        if let Some(v) = verified.as_ref() {
            if v.starts_with(self.ckpt_root()) && v.is_dir() {
                return Ok(v.clone());
            }
        }
        let damage = match verify(&dir) {
            Ok(()) => {
                *verified = Some(dir.clone());
                return Ok(dir);
            }
            Err(e) => e,
        };
        // Earlier checkpoints, newest first (names sort by step: `step-{:09}`).
        let mut earlier: Vec<PathBuf> = std::fs::read_dir(self.ckpt_root())
            .map_err(|e| io(&self.ckpt_root(), e))?
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.is_dir()
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("step-") && *n < *name.trim())
            })
            .collect();
        earlier.sort();
        for prev in earlier.into_iter().rev() {
            if verify(&prev).is_ok() {
                eprintln!(
                    "warning: {damage}; resuming from the previous checkpoint, {}",
                    prev.display()
                );
                *verified = Some(prev.clone());
                return Ok(prev);
            }
        }
        Err(damage)
    }

    /// Load the checkpoint in `dir` (e.g. [`RunDir::latest`]), checking each file against the
    /// manifest first.
    pub fn load<S: DeserializeOwned>(
        dir: &Path,
        device: &Device,
    ) -> Result<Checkpoint<S>, CheckpointError> {
        let manifest = read_manifest(dir)?;
        let read = |f: &str| -> Result<Vec<u8>, CheckpointError> {
            let p = dir.join(f);
            let bytes = std::fs::read(&p).map_err(|e| io(&p, e))?;
            if let Some(sum) = manifest.as_ref().and_then(|m| m.files.get(f)) {
                sum.check_bytes(&bytes)
                    .map_err(|damage| CheckpointError::Damaged { path: p, damage })?;
            }
            Ok(bytes)
        };
        let tensors = |f: &str| -> Result<HashMap<String, Tensor>, CheckpointError> {
            candle_core::safetensors::load_buffer(&read(f)?, device).map_err(|e| {
                CheckpointError::Invalid {
                    path: dir.join(f),
                    message: e.to_string(),
                }
            })
        };
        let state_path = dir.join("state.json");
        let state =
            serde_json::from_slice(&read("state.json")?).map_err(|e| CheckpointError::Invalid {
                path: state_path.clone(),
                message: e.to_string(),
            })?;
        Ok(Checkpoint {
            model: tensors("model.safetensors")?,
            optim: tensors("optim.safetensors")?,
            state,
            dir: dir.to_path_buf(),
        })
    }
}

/// The manifest of the checkpoint in `dir`; None for one written before manifests (noted once).
fn read_manifest(dir: &Path) -> Result<Option<Manifest>, CheckpointError> {
    let path = dir.join(MANIFEST);
    let text = match std::fs::read(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            static NOTED: std::sync::Once = std::sync::Once::new();
            NOTED.call_once(|| {
                eprintln!(
                    "note: {} has no manifest.json (written by an older storm): its files are read unchecked",
                    dir.display()
                )
            });
            return Ok(None);
        }
        Err(e) => return Err(io(&path, e)),
    };
    serde_json::from_slice(&text)
        .map(Some)
        .map_err(|e| CheckpointError::Invalid {
            path,
            message: format!("not a checkpoint manifest: {e}"),
        })
}

/// Whether every file of the checkpoint in `dir` is present and matches its manifest.
fn verify(dir: &Path) -> Result<(), CheckpointError> {
    let Some(manifest) = read_manifest(dir)? else {
        return Ok(());
    };
    for f in FILES {
        let path = dir.join(f);
        let sum = manifest
            .files
            .get(f)
            .ok_or_else(|| CheckpointError::Invalid {
                path: dir.join(MANIFEST),
                message: format!("lists no `{f}`"),
            })?;
        sum.check_file(&path)
            .map_err(|damage| CheckpointError::Damaged { path, damage })?;
    }
    Ok(())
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

    fn tensors(v: f32) -> HashMap<String, Tensor> {
        HashMap::from([("w".to_string(), Tensor::full(v, 64, &Device::Cpu).unwrap())])
    }

    fn flip_byte(path: &Path, at_from_end: usize) {
        let mut b = std::fs::read(path).unwrap();
        let i = b.len() - at_from_end;
        b[i] ^= 0x40;
        std::fs::write(path, b).unwrap();
    }

    #[test]
    fn a_damaged_latest_checkpoint_falls_back_to_the_previous_one() {
        let root = std::env::temp_dir().join(format!("storm-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let run = RunDir::new(&root);
        for step in [1u64, 2, 3] {
            run.save(step, &tensors(step as f32), &tensors(0.0), &step)
                .unwrap();
        }
        drop(run);
        let ckpt = root.join("ckpt");
        // A flipped bit in the newest weights: its manifest no longer matches.
        flip_byte(&ckpt.join("step-000000003/model.safetensors"), 3);
        let run = RunDir::new(&root);
        let dir = run.latest().unwrap();
        assert_eq!(dir, ckpt.join("step-000000002"));
        let ck = RunDir::load::<u64>(&dir, &Device::Cpu).unwrap();
        assert_eq!(ck.state, 2);
        assert_eq!(ck.model["w"].to_vec1::<f32>().unwrap(), vec![2.0; 64]);
        // Loading the damaged one directly names the file and the damage.
        let err = RunDir::load::<u64>(&ckpt.join("step-000000003"), &Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("model.safetensors") && err.contains("corrupted"),
            "{err}"
        );
        // Truncated state of step 2, bit flip in 1's optimiser: nothing left to resume from.
        let state = ckpt.join("step-000000002/state.json");
        let text = std::fs::read(&state).unwrap();
        std::fs::write(&state, &text[..text.len() - 1]).unwrap();
        flip_byte(&ckpt.join("step-000000001/optim.safetensors"), 1);
        let err = RunDir::new(&root).latest().unwrap_err().to_string();
        assert!(
            err.contains("step-000000003") && err.contains("corrupted"),
            "{err}"
        );
        // A checkpoint from before manifests reads unchecked.
        std::fs::remove_file(ckpt.join("step-000000003/manifest.json")).unwrap();
        let dir = RunDir::new(&root).latest().unwrap();
        assert_eq!(dir, ckpt.join("step-000000003"));
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_run_folder_held_by_another_process_is_refused_with_its_pid() {
        let root = std::env::temp_dir().join(format!("storm-ckpt-lock-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        // Another process holding the run's lock: a shell under util-linux flock(1), which
        // writes its pid into the lock file as storm does, then says it is ready.
        let lock = root.join(".lock");
        // It exits when its stdin closes.
        let script = format!("echo $$ > '{}'; echo ready; read x", lock.display());
        let mut holder = match std::process::Command::new("flock")
            .arg(&lock)
            .args(["sh", "-c", &script])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
        {
            Ok(c) => c,
            Err(e) => {
                eprintln!("skipped: flock(1) not available ({e})");
                return;
            }
        };
        let mut ready = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(holder.stdout.take().unwrap()),
            &mut ready,
        )
        .unwrap();
        let pid = std::fs::read_to_string(&lock).unwrap().trim().to_string();
        let run = RunDir::new(&root);
        let err = run
            .write_config(&BTreeMap::from([("a", 1)]))
            .unwrap_err()
            .to_string();
        drop(holder.stdin.take());
        holder.wait().unwrap();
        assert!(
            err.contains(&format!("pid {pid}")) && err.contains("in use"),
            "{err}"
        );
        assert!(!run.config_path().exists(), "nothing written while refused");
        // Once the holder is gone the folder is free again.
        run.write_config(&BTreeMap::from([("a", 1)])).unwrap();
        std::fs::remove_dir_all(&root).unwrap();
    }
}
