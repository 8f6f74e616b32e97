//! The frozen-feature cache: features computed once per (image, model, resolution) and reused
//! across epochs and runs.
//!
//! ```text
//! ROOT/<key hash>/key.json               the full key (models, sizes, options) this folder is for
//! ROOT/<key hash>/index.json             image id → shard file, rewritten atomically after each shard
//! ROOT/<key hash>/shard-<writer>-000000.safetensors   f16 tensors named `<image id>/<field>`
//! ```
//! A different key (another checkpoint, resolution or layer) is another folder, so a change of
//! model never reads stale features. Shards are written atomically and only then entered in the
//! index, so a crash loses at most the shard being written and leaves nothing half-read.
//! The cache knows no model: the caller passes a closure that computes missing entries.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};

use crate::util::fs::{atomic_write, save_safetensors};
use crate::util::hash::{fnv1a, FNV_OFFSET};

/// The dtype the cache stores entries in.
pub const STORAGE_DTYPE: DType = DType::F16;

/// `t` as the cache gives it back once stored: rounded to [`STORAGE_DTYPE`], as f32. A consumer
/// that computes features live (a rollout) applies it, so that it sees exactly what a model
/// trained on cached features saw.
pub fn as_stored(t: &Tensor) -> candle_core::Result<Tensor> {
    t.to_dtype(STORAGE_DTYPE)?.to_dtype(DType::F32)
}

#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("feature cache {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("feature cache {path}: no entry `{id}` (field `{field}`)")]
    Missing {
        path: PathBuf,
        id: String,
        field: String,
    },
    #[error("computing features for the cache: {0}")]
    Compute(String),
}

pub struct FeatureCache {
    dir: PathBuf,
    index: BTreeMap<String, String>,
    shards: HashMap<String, MmapedSafetensors>,
}

impl FeatureCache {
    /// Open (or create) the cache folder for `key` under `root`.
    pub fn open(root: &Path, key: &serde_json::Value) -> Result<Self, CacheError> {
        let key_text = serde_json::to_string_pretty(key).expect("json value serialises");
        let dir = root.join(format!("{:016x}", fnv1a(key_text.as_bytes(), FNV_OFFSET)));
        let io = |p: &Path, e: &dyn std::fmt::Display| CacheError::Io {
            path: p.to_path_buf(),
            message: e.to_string(),
        };
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, &e))?;
        let key_path = dir.join("key.json");
        match std::fs::read_to_string(&key_path) {
            Ok(existing) if existing != key_text => {
                return Err(io(
                    &key_path,
                    &"holds another key (hash collision): remove this folder",
                ));
            }
            Ok(_) => {}
            Err(_) => {
                atomic_write(&key_path, key_text.as_bytes()).map_err(|e| io(&key_path, &e))?
            }
        }
        let index_path = dir.join("index.json");
        let index: BTreeMap<String, String> = match std::fs::read_to_string(&index_path) {
            Ok(t) => serde_json::from_str(&t).map_err(|e| io(&index_path, &e))?,
            Err(_) => BTreeMap::new(),
        };
        let mut cache = Self {
            dir,
            index,
            shards: HashMap::new(),
        };
        let files: std::collections::BTreeSet<String> = cache.index.values().cloned().collect();
        for f in files {
            cache.open_shard(&f)?;
        }
        Ok(cache)
    }

    fn open_shard(&mut self, file: &str) -> Result<(), CacheError> {
        let path = self.dir.join(file);
        // SAFETY: shards are written once (atomically, under a fresh name) and never modified.
        let st = unsafe { MmapedSafetensors::new(&path) }.map_err(|e| CacheError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        self.shards.insert(file.to_string(), st);
        Ok(())
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    pub fn contains(&self, id: &str) -> bool {
        self.index.contains_key(id)
    }

    /// The ids of `ids` not yet cached, in order, without duplicates.
    pub fn missing(&self, ids: &[String]) -> Vec<String> {
        let mut seen = std::collections::HashSet::new();
        ids.iter()
            .filter(|id| !self.contains(id) && seen.insert(id.as_str()))
            .cloned()
            .collect()
    }

    /// Store one shard of entries (`id` → field → tensor, saved as f16) and index it.
    pub fn insert(
        &mut self,
        entries: Vec<(String, HashMap<String, Tensor>)>,
    ) -> Result<(), CacheError> {
        if entries.is_empty() {
            return Ok(());
        }
        // A name no other process can pick: runs sharing a cache (two visual models trained on
        // the same demos at once) must never overwrite each other's shards.
        let tag = fnv1a(
            format!(
                "{}-{:?}",
                std::process::id(),
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .unwrap_or_default()
            )
            .as_bytes(),
            FNV_OFFSET,
        ) as u32;
        let mut k = self.shards.len();
        let mut file = format!("shard-{tag:08x}-{k:06}.safetensors");
        while self.dir.join(&file).exists() {
            k += 1;
            file = format!("shard-{tag:08x}-{k:06}.safetensors");
        }
        let mut tensors = HashMap::new();
        for (id, fields) in &entries {
            for (field, t) in fields {
                let t = t
                    .to_dtype(STORAGE_DTYPE)
                    .and_then(|t| t.to_device(&Device::Cpu));
                let t = t.map_err(|e| CacheError::Compute(e.to_string()))?;
                tensors.insert(format!("{id}/{field}"), t);
            }
        }
        let path = self.dir.join(&file);
        save_safetensors(&path, &tensors).map_err(|e| CacheError::Io {
            path: path.clone(),
            message: e.to_string(),
        })?;
        self.open_shard(&file)?;
        for (id, _) in entries {
            self.index.insert(id, file.clone());
        }
        let index_path = self.dir.join("index.json");
        // Keep what other processes indexed meanwhile (their shards are immutable too); at worst
        // a concurrent update is lost from the file and recomputed later, never misread.
        if let Ok(t) = std::fs::read_to_string(&index_path) {
            if let Ok(theirs) = serde_json::from_str::<BTreeMap<String, String>>(&t) {
                for (id, f) in theirs {
                    if !self.index.contains_key(&id) && self.dir.join(&f).is_file() {
                        if !self.shards.contains_key(&f) {
                            self.open_shard(&f)?;
                        }
                        self.index.insert(id, f);
                    }
                }
            }
        }
        let text = serde_json::to_vec(&self.index).expect("index serialises");
        atomic_write(&index_path, &text).map_err(|e| CacheError::Io {
            path: index_path,
            message: e.to_string(),
        })
    }

    /// A cached tensor as f32 on `device`.
    pub fn get(&self, id: &str, field: &str, device: &Device) -> Result<Tensor, CacheError> {
        let missing = || CacheError::Missing {
            path: self.dir.clone(),
            id: id.to_string(),
            field: field.to_string(),
        };
        let file = self.index.get(id).ok_or_else(missing)?;
        let st = self.shards.get(file).ok_or_else(missing)?;
        let t = st
            .load(&format!("{id}/{field}"), device)
            .map_err(|_| missing())?;
        t.to_dtype(DType::F32)
            .map_err(|e| CacheError::Compute(e.to_string()))
    }

    /// Compute and store every missing id, `batch` at a time, one shard per batch.
    /// `compute` receives the ids of a batch and returns their fields in the same order.
    pub fn fill<E: std::fmt::Display>(
        &mut self,
        ids: &[String],
        batch: usize,
        mut compute: impl FnMut(&[String]) -> Result<Vec<HashMap<String, Tensor>>, E>,
        mut progress: impl FnMut(usize),
    ) -> Result<usize, CacheError> {
        let todo = self.missing(ids);
        for chunk in todo.chunks(batch.max(1)) {
            let fields = compute(chunk).map_err(|e| CacheError::Compute(e.to_string()))?;
            if fields.len() != chunk.len() {
                return Err(CacheError::Compute(format!(
                    "{} results for {} ids",
                    fields.len(),
                    chunk.len()
                )));
            }
            self.insert(chunk.iter().cloned().zip(fields).collect())?;
            progress(chunk.len());
        }
        Ok(todo.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fill_is_incremental_persistent_and_keyed() {
        let root = std::env::temp_dir().join(format!("storm-cache-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let key = serde_json::json!({"model": "a", "size": 16});
        let ids: Vec<String> = (0..5).map(|i| format!("img{i}")).collect();
        let mut calls = 0;
        let compute =
            |chunk: &[String]| -> Result<Vec<HashMap<String, Tensor>>, candle_core::Error> {
                chunk
                    .iter()
                    .map(|id| {
                        let v: f32 = id[3..].parse().unwrap();
                        Ok(HashMap::from([(
                            "x".to_string(),
                            Tensor::full(v, (2, 3), &Device::Cpu)?,
                        )]))
                    })
                    .collect()
            };
        {
            let mut c = FeatureCache::open(&root, &key).unwrap();
            let n = c
                .fill(
                    &ids[..3],
                    2,
                    |ch| {
                        calls += 1;
                        compute(ch)
                    },
                    |_| {},
                )
                .unwrap();
            assert_eq!(n, 3);
        }
        let mut c = FeatureCache::open(&root, &key).unwrap();
        assert_eq!(c.len(), 3);
        let n = c
            .fill(
                &ids,
                2,
                |ch| {
                    calls += 1;
                    compute(ch)
                },
                |_| {},
            )
            .unwrap();
        assert_eq!(n, 2, "only the two missing ids are computed");
        assert_eq!(calls, 3);
        let t = c.get("img4", "x", &Device::Cpu).unwrap();
        assert_eq!(t.to_vec2::<f32>().unwrap(), vec![vec![4.0; 3]; 2]);
        let err = c.get("img9", "x", &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("img9"), "{err}");
        // Another key is another folder: nothing cached there.
        let other =
            FeatureCache::open(&root, &serde_json::json!({"model": "b", "size": 16})).unwrap();
        assert!(other.is_empty());
        assert_ne!(other.dir(), c.dir());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn two_writers_on_one_cache_never_clobber_each_other() {
        let root = std::env::temp_dir().join(format!("storm-cache2-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let key = serde_json::json!({"model": "a"});
        let entry =
            |v: f32| HashMap::from([("x".to_string(), Tensor::full(v, 2, &Device::Cpu).unwrap())]);
        // Two caches opened before either writes, as two runs starting together would.
        let mut a = FeatureCache::open(&root, &key).unwrap();
        let mut b = FeatureCache::open(&root, &key).unwrap();
        for i in 0..3 {
            a.insert(vec![(format!("a{i}"), entry(i as f32))]).unwrap();
            b.insert(vec![(format!("b{i}"), entry(10.0 + i as f32))])
                .unwrap();
        }
        let c = FeatureCache::open(&root, &key).unwrap();
        for i in 0..3 {
            let x = c
                .get(&format!("a{i}"), "x", &Device::Cpu)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(x, vec![i as f32; 2]);
            let y = c
                .get(&format!("b{i}"), "x", &Device::Cpu)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(y, vec![10.0 + i as f32; 2]);
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
