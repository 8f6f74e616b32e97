//! The frozen-feature cache: features computed once per (image, model, resolution) and reused
//! across epochs and runs.
//!
//! ```text
//! ROOT/<key hash>/key.json               the full key (models, sizes, options) this folder is for
//! ROOT/<key hash>/index.json             image id → shard file, and each shard's size and CRC-32,
//!                                        rewritten atomically after each shard
//! ROOT/<key hash>/.index.lock            held while a process updates index.json
//! ROOT/<key hash>/shard-<writer>-000000.safetensors   f16 tensors named `<image id>/<field>`
//! ```
//! A different key (another checkpoint, resolution or layer) is another folder, so a change of
//! model never reads stale features. Shards are written atomically and only then entered in the
//! index, so a crash loses at most the shard being written and leaves nothing half-read.
//! Opening checks every shard against its size and checksum: a damaged one (a copy cut short, a
//! flipped bit) is reported, deleted and dropped from the index, so its entries are recomputed.
//! Runs share a cache (two visual models trained on the same demos at once): each writes shards
//! under its own names, and the index's read-merge-write is done under a lock, so no process
//! loses another's entries. The cache knows no model: the caller passes a closure that computes
//! missing entries.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};

use serde::{Deserialize, Serialize};

use crate::util::checksum::FileSum;
use crate::util::fs::{atomic_write, safetensors_bytes, DirLock};
use crate::util::hash::{fnv1a, FNV_OFFSET};

/// The dtype the cache stores entries in.
pub const STORAGE_DTYPE: DType = DType::F16;

/// `t` as the cache gives it back once stored: rounded to [`STORAGE_DTYPE`], as f32. A consumer
/// that computes features live (a rollout) applies it, so that it sees exactly what a model
/// trained on cached features saw.
pub fn as_stored(t: &Tensor) -> candle_core::Result<Tensor> {
    t.to_dtype(STORAGE_DTYPE)?.to_dtype(DType::F32)
}

const INDEX: &str = "index.json";
const INDEX_LOCK: &str = ".index.lock";

/// `index.json`. Caches written before checksums hold only the `entries` map (read as such, their
/// shards unverified).
#[derive(Debug, Default, Serialize, Deserialize)]
struct Index {
    /// image id → shard file.
    entries: BTreeMap<String, String>,
    /// shard file → what it must be.
    shards: BTreeMap<String, FileSum>,
}

impl Index {
    fn read(path: &Path) -> Result<Self, CacheError> {
        let text = match std::fs::read(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            Err(e) => {
                return Err(CacheError::Io {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })
            }
        };
        if let Ok(index) = serde_json::from_slice::<Index>(&text) {
            return Ok(index);
        }
        let entries = serde_json::from_slice::<BTreeMap<String, String>>(&text).map_err(|e| {
            CacheError::Io {
                path: path.to_path_buf(),
                message: format!("not a cache index: {e}"),
            }
        })?;
        static NOTED: std::sync::Once = std::sync::Once::new();
        NOTED.call_once(|| {
            eprintln!(
                "note: {} was written by an older storm (no shard checksums): its shards are read unchecked",
                path.display()
            )
        });
        Ok(Self {
            entries,
            shards: BTreeMap::new(),
        })
    }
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
    index: Index,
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
        let index = Index::read(&dir.join(INDEX))?;
        let mut cache = Self {
            dir,
            index,
            shards: HashMap::new(),
        };
        let files: std::collections::BTreeSet<String> =
            cache.index.entries.values().cloned().collect();
        let mut damaged = Vec::new();
        for f in files {
            let path = cache.dir.join(&f);
            let check = match cache.index.shards.get(&f) {
                Some(sum) => sum.check_file(&path).map_err(|d| d.to_string()),
                None if path.is_file() => Ok(()),
                None => Err("is missing".to_string()),
            };
            match check.and_then(|()| cache.open_shard(&f).map_err(|e| e.to_string())) {
                Ok(()) => {}
                Err(why) => damaged.push((f, why)),
            }
        }
        if !damaged.is_empty() {
            cache.drop_shards(&damaged)?;
        }
        Ok(cache)
    }

    /// Report and forget damaged shards: delete them and their index entries (in the file too,
    /// so that no process reads them again), so that [`FeatureCache::missing`] lists their ids.
    fn drop_shards(&mut self, damaged: &[(String, String)]) -> Result<(), CacheError> {
        let _lock = self.lock_index()?;
        let mut on_disk = Index::read(&self.dir.join(INDEX))?;
        for (f, why) in damaged {
            let path = self.dir.join(f);
            let n = self.index.entries.values().filter(|v| *v == f).count();
            eprintln!(
                "warning: feature cache shard {} {why}: its {n} entries will be recomputed",
                path.display()
            );
            for index in [&mut self.index, &mut on_disk] {
                index.entries.retain(|_, v| v != f);
                index.shards.remove(f);
            }
            self.shards.remove(f);
            let _ = std::fs::remove_file(&path);
        }
        self.write_index(&on_disk)
    }

    fn lock_index(&self) -> Result<DirLock, CacheError> {
        DirLock::exclusive(&self.dir, INDEX_LOCK).map_err(|e| CacheError::Io {
            path: self.dir.join(INDEX_LOCK),
            message: e.to_string(),
        })
    }

    fn write_index(&self, index: &Index) -> Result<(), CacheError> {
        let path = self.dir.join(INDEX);
        let text = serde_json::to_vec(index).expect("index serialises");
        atomic_write(&path, &text).map_err(|e| CacheError::Io {
            path,
            message: e.to_string(),
        })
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
        self.index.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.entries.is_empty()
    }

    pub fn contains(&self, id: &str) -> bool {
        self.index.entries.contains_key(id)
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
        let io = |e: &dyn std::fmt::Display| CacheError::Io {
            path: path.clone(),
            message: e.to_string(),
        };
        let bytes = safetensors_bytes(&path, &tensors).map_err(|e| io(&e))?;
        atomic_write(&path, &bytes).map_err(|e| io(&e))?;
        self.open_shard(&file)?;
        for (id, _) in entries {
            self.index.entries.insert(id, file.clone());
        }
        self.index
            .shards
            .insert(file.clone(), FileSum::of_bytes(&bytes));
        // Keep what other processes indexed meanwhile (their shards are immutable too); the lock
        // makes this read-merge-write one step, so no process's update is lost.
        let _lock = self.lock_index()?;
        let theirs = Index::read(&self.dir.join(INDEX))?;
        for (id, f) in theirs.entries {
            if !self.index.entries.contains_key(&id) && self.dir.join(&f).is_file() {
                if !self.shards.contains_key(&f) {
                    self.open_shard(&f)?;
                }
                if let Some(sum) = theirs.shards.get(&f) {
                    self.index.shards.insert(f.clone(), *sum);
                }
                self.index.entries.insert(id, f);
            }
        }
        self.write_index(&self.index)
    }

    /// A cached tensor as f32 on `device`.
    pub fn get(&self, id: &str, field: &str, device: &Device) -> Result<Tensor, CacheError> {
        let missing = || CacheError::Missing {
            path: self.dir.clone(),
            id: id.to_string(),
            field: field.to_string(),
        };
        let file = self.index.entries.get(id).ok_or_else(missing)?;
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

    #[test]
    fn a_damaged_shard_is_dropped_and_recomputed() {
        let root = std::env::temp_dir().join(format!("storm-cache3-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let key = serde_json::json!({"model": "a"});
        let ids: Vec<String> = (0..4).map(|i| format!("img{i}")).collect();
        let compute =
            |chunk: &[String]| -> Result<Vec<HashMap<String, Tensor>>, candle_core::Error> {
                chunk
                    .iter()
                    .map(|id| {
                        let v: f32 = id[3..].parse().unwrap();
                        Ok(HashMap::from([(
                            "x".to_string(),
                            Tensor::full(v, 8, &Device::Cpu)?,
                        )]))
                    })
                    .collect()
            };
        let dir = {
            let mut c = FeatureCache::open(&root, &key).unwrap();
            c.fill(&ids, 2, compute, |_| {}).unwrap();
            c.dir().to_path_buf()
        };
        let index: Index =
            serde_json::from_slice(&std::fs::read(dir.join(INDEX)).unwrap()).unwrap();
        assert_eq!(index.shards.len(), 2, "each shard has its sum");
        let damaged = index.entries["img3"].clone();
        // A flipped bit inside the tensor data of the second shard.
        let p = dir.join(&damaged);
        let mut b = std::fs::read(&p).unwrap();
        let n = b.len();
        b[n - 2] ^= 0x01;
        std::fs::write(&p, b).unwrap();
        let mut c = FeatureCache::open(&root, &key).unwrap();
        assert_eq!(
            c.missing(&ids),
            vec!["img2".to_string(), "img3".to_string()]
        );
        assert!(!p.exists(), "the damaged shard is deleted");
        assert_eq!(c.fill(&ids, 2, compute, |_| {}).unwrap(), 2);
        let x = c
            .get("img3", "x", &Device::Cpu)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(x, vec![3.0; 8]);
        // A truncated shard (a copy cut short): its size no longer matches.
        let again = FeatureCache::open(&root, &key).unwrap();
        let f = again.index.entries["img0"].clone();
        drop(again);
        let p = dir.join(&f);
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        let c = FeatureCache::open(&root, &key).unwrap();
        assert_eq!(
            c.missing(&ids),
            vec!["img0".to_string(), "img1".to_string()]
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
