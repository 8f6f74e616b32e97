//! Demonstration episodes on disk: one safetensors file per episode plus JSON metadata, laid out
//! after LeRobot v3 (docs/simulators.md#episode-files) so that import and export are a mapping of
//! names.
//!
//! ```text
//! ROOT/meta/info.json                     dataset schema: env, fps, render config, shift, features
//! ROOT/meta/episodes.json                 index: one entry per episode (rebuilt from the files)
//! ROOT/data/<task>/episode_<slot>.safetensors
//! ```
//!
//! Each episode file holds, for T steps (frame t = the observation *before* action t, as in
//! LeRobot), under LeRobot's feature names:
//!
//! | tensor | dtype | shape |
//! |---|---|---|
//! | `observation.images.<camera>` | u8 | (T, H, W, 3), upright RGB (stored compressed, below) |
//! | `observation.state` | f32 | (T, P) proprioception (MetaWorld: hand xyz + gripper) |
//! | `observation.environment_state` | f64 | (T, S) the simulator's full observation (MetaWorld: 39-d) |
//! | `observation.sim_state` | f64 | (T, Q) physics state for exact replay (qpos, qvel, mocap pos/quat) |
//! | `action` | f32 | (T, A) |
//! | `next.reward` | f32 | (T,) |
//! | `next.success` | u8 | (T,) the simulator's success flag after action t |
//! | `frame_index` | i64 | (T,) |
//! | `timestamp` | f32 | (T,) seconds, `frame_index / fps` |
//! | `observation.masks.<camera>` | u8 | (T, H, W) entity ids, 0 = background (only with `--masks`) |
//!
//! With masks, the header's `__metadata__["storm.masks"]` holds the episode's entity table
//! ([`MaskEntity`]: id, the noun that names it, the simulator bodies grouped into it) and
//! `meta/info.json` says how entities are formed ([`MasksInfo`]). The masks are a tensor of their
//! own, apart from the images, so that how images are stored can change without touching them.
//!
//! and, in the safetensors header's `__metadata__["storm"]`, its [`EpisodeMeta`] as JSON (task,
//! instruction, seed, shift and its drawn parameters), so every file describes itself and the
//! index can always be rebuilt by reading headers only. Files are written atomically: a crash
//! leaves either the whole episode or nothing.
//!
//! Format v2 stores every u8 frame tensor `X` losslessly as one PNG per frame ([`super::frames`]):
//! `X.png` (u8, the streams back to back) and `X.png_offsets` (i64, T + 1), with `X`'s shape in
//! `__metadata__["storm.frames"]` (`{"X": [T, H, W, 3]}`); [`EpisodeStore::load`] decodes them, so
//! readers see `X` as in v1. MetaWorld renders shrink 2.5 × this way
//! (docs/simulators.md#episode-files). v1 files (raw frames) still read, and a v1 dataset that is
//! extended stays v1.
//!
//! Format v3 adds each file's checksums to its header (`storm.crc32`, below), checked whenever an
//! episode is loaded or inspected; v1 and v2 datasets read unchecked.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::util::fs::atomic_write;

pub const FORMAT: &str = "storm-episodes";
/// 3: every file carries its checksums ([`SUMS_KEY`]); 2: frames PNG-compressed (module doc);
/// 1: raw frames.
pub const FORMAT_VERSION: u32 = 3;
/// The header key naming the compressed frame tensors and their shapes.
const FRAMES_KEY: &str = "storm.frames";
/// The header key of an episode's entity table.
pub const MASKS_KEY: &str = "storm.masks";
/// The header key of the tensors' CRC-32s (`{"action": 3735928559, ...}`), checked on load, so a
/// file damaged after it was written is named instead of read as numbers. Every file of a v3
/// dataset must have it (a damaged key name is damage too); older datasets read unchecked.
const SUMS_KEY: &str = "storm.crc32";
/// The entry of [`SUMS_KEY`] that covers the header's other metadata (task, instruction, entity
/// table): a changed letter there is as wrong as a changed number in a tensor.
const METADATA_SUM: &str = "__metadata__";

/// CRC-32 of a header's metadata values but the checksums themselves, in key order.
fn metadata_crc(metadata: &HashMap<String, String>) -> u32 {
    let sorted: BTreeMap<&String, &String> = metadata.iter().collect();
    let mut bytes = Vec::new();
    for (k, v) in sorted {
        if k != SUMS_KEY {
            for part in [k.as_bytes(), v.as_bytes()] {
                bytes.extend_from_slice(part);
                bytes.push(0);
            }
        }
    }
    crate::util::checksum::crc32(&bytes)
}

/// One camera image, upright RGB, row-major `(height, width, 3)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub camera: String,
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

/// Everything recorded about one instant of an episode except the action.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub images: Vec<Image>,
    /// What the policy gets as proprioception.
    pub proprio: Vec<f32>,
    /// The simulator's full observation vector.
    pub state: Vec<f64>,
    /// Physics state (for replay and debugging; never a policy input).
    pub sim_state: Vec<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("dataset {root} was recorded with a different {field}: it has {existing}, this run has {new}; datasets never mix settings")]
    Mismatch {
        root: PathBuf,
        field: String,
        existing: String,
        new: String,
    },
    #[error("episode frame {index}: {message}")]
    Frame { index: usize, message: String },
    #[error("{path}: {source}")]
    Tensor {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error("{path}: {source}")]
    Frames {
        path: PathBuf,
        source: super::frames::FramesError,
    },
    #[error("{path}: damaged episode file: {message}")]
    Damaged { path: PathBuf, message: String },
}

/// `meta/info.json`: what every episode of the dataset shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub format: String,
    pub format_version: u32,
    /// Simulator, e.g. "metaworld".
    pub env: String,
    pub fps: f32,
    /// The render recipe (envs::RenderConfig as JSON): one per dataset, never mixed.
    pub render: serde_json::Value,
    /// The visual shift every episode was recorded under (`none` for in-distribution).
    pub shift: String,
    pub cameras: Vec<String>,
    pub features: BTreeMap<String, Feature>,
    /// Present when every episode records instance masks ([`DatasetInfo::with_masks`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub masks: Option<MasksInfo>,
}

/// How the instance masks of a dataset were made and grouped (`meta/info.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MasksInfo {
    /// Where the ids come from, e.g. "mujoco segmentation rendering, body level".
    pub source: String,
    /// The grouping rule from bodies to entities; each episode lists its own entity table.
    pub grouping: String,
}

/// One entity of an episode's instance masks: the pixels of `id` show one of `bodies`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskEntity {
    pub id: u8,
    /// The noun an instruction would use: "robot arm", "table", "drawer", or the body's name.
    pub name: String,
    /// The simulator bodies whose geoms (and sites) are drawn as this entity.
    pub bodies: Vec<String>,
    /// How many geoms those bodies have.
    #[serde(default)]
    pub geoms: usize,
}

/// A LeRobot-style feature description.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: String,
    /// Per-frame shape (without the leading T).
    pub shape: Vec<usize>,
    pub names: Vec<String>,
}

impl DatasetInfo {
    /// Features for `cameras` at `height`×`width` and the given vector sizes.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        env: &str,
        fps: f32,
        render: serde_json::Value,
        shift: &str,
        cameras: &[String],
        (height, width): (usize, usize),
        proprio_dim: usize,
        state_dim: usize,
        sim_state_dim: usize,
        action_dim: usize,
    ) -> Self {
        let mut features = BTreeMap::new();
        let f = |dtype: &str, shape: Vec<usize>, names: &[&str]| Feature {
            dtype: dtype.into(),
            shape,
            names: names.iter().map(|s| s.to_string()).collect(),
        };
        for c in cameras {
            features.insert(
                format!("observation.images.{c}"),
                f(
                    "image",
                    vec![height, width, 3],
                    &["height", "width", "channel"],
                ),
            );
        }
        features.insert(
            "observation.state".into(),
            f("float32", vec![proprio_dim], &[]),
        );
        features.insert(
            "observation.environment_state".into(),
            f("float64", vec![state_dim], &[]),
        );
        features.insert(
            "observation.sim_state".into(),
            f("float64", vec![sim_state_dim], &[]),
        );
        features.insert("action".into(), f("float32", vec![action_dim], &[]));
        features.insert("next.reward".into(), f("float32", vec![1], &[]));
        features.insert("next.success".into(), f("bool", vec![1], &[]));
        features.insert("frame_index".into(), f("int64", vec![1], &[]));
        features.insert("timestamp".into(), f("float32", vec![1], &[]));
        Self {
            format: FORMAT.into(),
            format_version: FORMAT_VERSION,
            env: env.into(),
            fps,
            render,
            shift: shift.into(),
            cameras: cameras.to_vec(),
            features,
            masks: None,
        }
    }
}

impl DatasetInfo {
    /// Declare per-frame instance masks for every camera (`observation.masks.<camera>`), made as
    /// `masks` says. A dataset has them in every episode or in none (the features are compared
    /// when a collection resumes).
    pub fn with_masks(mut self, masks: MasksInfo) -> Self {
        let hw = self
            .features
            .get(&format!("observation.images.{}", self.cameras[0]))
            .map(|f| (f.shape[0], f.shape[1]))
            .unwrap_or((0, 0));
        for c in &self.cameras {
            self.features.insert(
                format!("observation.masks.{c}"),
                Feature {
                    dtype: "uint8".into(),
                    shape: vec![hw.0, hw.1],
                    names: vec!["height".into(), "width".into()],
                },
            );
        }
        self.masks = Some(masks);
        self
    }
}

/// Per-episode metadata, stored in the episode file and collected in `meta/episodes.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task: String,
    pub instruction: String,
    /// Position of this demonstration among the task's requested ones (0..episodes).
    pub slot: usize,
    /// The seed that produced it (with the shift, it determines the episode).
    pub seed: u64,
    /// Seeds tried before it whose expert runs failed and were discarded.
    pub failed_seeds: Vec<u64>,
    pub shift: String,
    /// Parameters the shift drew from its seeded RNG (lighting values, textures, objects).
    pub shift_params: serde_json::Value,
    pub length: usize,
    /// First step whose `next.success` is 1, if any.
    pub success_step: Option<usize>,
    /// How the actions were produced, e.g. "metaworld.policies.SawyerPickPlaceV3Policy".
    pub policy: String,
}

/// Frames of one episode, accumulated in memory until it is known to be worth keeping.
#[derive(Debug, Default)]
pub struct EpisodeBuffer {
    cameras: Vec<String>,
    image_hw: Option<(usize, usize)>,
    images: Vec<Vec<u8>>,
    proprio: Vec<f32>,
    state: Vec<f64>,
    sim_state: Vec<f64>,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    success: Vec<u8>,
    dims: Option<[usize; 4]>,
    len: usize,
    /// Per camera, the (H·W) entity ids of every frame pushed with [`EpisodeBuffer::push_masks`].
    masks: Vec<Vec<u8>>,
    mask_frames: usize,
    entities: Option<Vec<MaskEntity>>,
}

impl EpisodeBuffer {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn first_success(&self) -> Option<usize> {
        self.success.iter().position(|&s| s != 0)
    }

    /// Append frame t: the observation, the action taken in it, and what followed.
    pub fn push(
        &mut self,
        frame: &Frame,
        action: &[f32],
        reward: f32,
        success: bool,
    ) -> Result<(), EpisodeError> {
        let index = self.len;
        let err = |message: String| EpisodeError::Frame { index, message };
        let dims = [
            frame.proprio.len(),
            frame.state.len(),
            frame.sim_state.len(),
            action.len(),
        ];
        match self.dims {
            None => {
                self.dims = Some(dims);
                self.cameras = frame.images.iter().map(|i| i.camera.clone()).collect();
                self.images = vec![Vec::new(); frame.images.len()];
                self.image_hw = frame.images.first().map(|i| (i.height, i.width));
            }
            Some(d) if d != dims => {
                return Err(err(format!("vector sizes {dims:?}, earlier frames {d:?}")))
            }
            Some(_) => {}
        }
        let names: Vec<&str> = frame.images.iter().map(|i| i.camera.as_str()).collect();
        if names != self.cameras.iter().map(String::as_str).collect::<Vec<_>>() {
            return Err(err(format!(
                "cameras {names:?}, earlier frames {:?}",
                self.cameras
            )));
        }
        for (buf, img) in self.images.iter_mut().zip(&frame.images) {
            if Some((img.height, img.width)) != self.image_hw
                || img.rgb.len() != img.height * img.width * 3
            {
                return Err(err(format!(
                    "image {}x{} ({} bytes) of camera {}",
                    img.height,
                    img.width,
                    img.rgb.len(),
                    img.camera
                )));
            }
            buf.extend_from_slice(&img.rgb);
        }
        self.proprio.extend_from_slice(&frame.proprio);
        self.state.extend_from_slice(&frame.state);
        self.sim_state.extend_from_slice(&frame.sim_state);
        self.actions.extend_from_slice(action);
        self.rewards.push(reward);
        self.success.push(success as u8);
        self.len += 1;
        Ok(())
    }

    /// The instance masks of the frame just pushed: one `(H·W)` entity-id image per camera, in
    /// camera order, ids from `entities` (0 = background). Call once after every [`push`].
    ///
    /// [`push`]: EpisodeBuffer::push
    pub fn push_masks(
        &mut self,
        entities: &[MaskEntity],
        masks: &[Vec<u8>],
    ) -> Result<(), EpisodeError> {
        let index = self.len.saturating_sub(1);
        let err = |message: String| EpisodeError::Frame { index, message };
        if self.mask_frames + 1 != self.len {
            return Err(err(format!(
                "masks for {} frames after {} frames: push_masks follows each push",
                self.mask_frames + 1,
                self.len
            )));
        }
        if self
            .entities
            .as_ref()
            .is_some_and(|e| e.as_slice() != entities)
        {
            return Err(err("the entity table changed within an episode".into()));
        }
        let (h, w) = self.image_hw.unwrap_or((0, 0));
        if masks.len() != self.cameras.len() {
            return Err(err(format!(
                "{} mask images for {} cameras",
                masks.len(),
                self.cameras.len()
            )));
        }
        let max = entities.iter().map(|e| e.id).max().unwrap_or(0);
        // Everything is checked before anything is recorded, so a refused frame leaves no trace.
        for m in masks {
            if m.len() != h * w {
                return Err(err(format!(
                    "mask of {} pixels, images are {h}x{w}",
                    m.len()
                )));
            }
            if let Some(bad) = m.iter().find(|&&v| v > max) {
                return Err(err(format!("entity id {bad} not in the entity table")));
            }
        }
        if self.masks.is_empty() {
            self.masks = vec![Vec::new(); masks.len()];
        }
        for (buf, m) in self.masks.iter_mut().zip(masks) {
            buf.extend_from_slice(m);
        }
        self.entities.get_or_insert_with(|| entities.to_vec());
        self.mask_frames += 1;
        Ok(())
    }
}

/// A borrowed byte view in safetensors' terms (avoids building candle tensors to write).
struct Raw<'a> {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: std::borrow::Cow<'a, [u8]>,
}

impl safetensors::View for Raw<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn le_bytes<T: Copy, const N: usize>(v: &[T], to: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|&x| to(x)).collect()
}

/// Add u8 frames `name` of `shape`: with `compress` (format 2) as `name.png` + `name.png_offsets`
/// (module doc), their name and shape noted in `compressed` (the header's `storm.frames` map,
/// which is all [`EpisodeStore::load`] needs to restore them); otherwise raw (format 1).
fn push_u8_frames<'a>(
    tensors: &mut Vec<(String, Raw<'a>)>,
    compressed: &mut BTreeMap<String, Vec<usize>>,
    compress: bool,
    name: String,
    data: &'a [u8],
    shape: &[usize],
) -> Result<(), super::frames::FramesError> {
    if !compress {
        tensors.push((
            name,
            Raw {
                dtype: safetensors::Dtype::U8,
                shape: shape.to_vec(),
                data: data.into(),
            },
        ));
        return Ok(());
    }
    let enc = super::frames::encode(data, shape)?;
    tensors.push((
        format!("{name}.png"),
        Raw {
            dtype: safetensors::Dtype::U8,
            shape: vec![enc.bytes.len()],
            data: enc.bytes.into(),
        },
    ));
    tensors.push((
        format!("{name}.png_offsets"),
        Raw {
            dtype: safetensors::Dtype::I64,
            shape: vec![enc.offsets.len()],
            data: le_bytes(&enc.offsets, i64::to_le_bytes).into(),
        },
    ));
    compressed.insert(name, shape.to_vec());
    Ok(())
}

/// Check an episode file's bytes: its safetensors header must account for exactly its length
/// (a truncated copy does not), and each tensor must match its CRC-32 in the header.
fn verify(path: &Path, bytes: &[u8], format_version: u32) -> Result<(), EpisodeError> {
    let damaged = |message: String| EpisodeError::Damaged {
        path: path.into(),
        message,
    };
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| {
        damaged(match e {
            safetensors::SafeTensorError::MetadataIncompleteBuffer
            | safetensors::SafeTensorError::InvalidHeaderLength
            | safetensors::SafeTensorError::HeaderTooSmall => format!(
                "its {} bytes do not hold what its header lists (truncated?)",
                bytes.len()
            ),
            e => format!("not a safetensors file ({e})"),
        })
    })?;
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| damaged(format!("safetensors header: {e}")))?;
    let Some(sums) = header.metadata().as_ref().and_then(|m| m.get(SUMS_KEY)) else {
        if format_version >= 3 {
            return Err(damaged(format!("no {SUMS_KEY} in its header")));
        }
        static NOTED: std::sync::Once = std::sync::Once::new();
        NOTED.call_once(|| {
            eprintln!(
                "note: {} has no checksums (written by an older storm): episodes of its dataset are read unchecked",
                path.display()
            )
        });
        return Ok(());
    };
    let sums: BTreeMap<String, u32> =
        serde_json::from_str(sums).map_err(|e| damaged(format!("{SUMS_KEY}: {e}")))?;
    for (name, want) in sums {
        if name == METADATA_SUM {
            let got = header.metadata().as_ref().map_or(0, metadata_crc);
            if got != want {
                return Err(damaged(format!(
                    "its header metadata has checksum {got:08x}, expected {want:08x} (corrupted)"
                )));
            }
            continue;
        }
        let view = st.tensor(&name).map_err(|_| {
            damaged(format!(
                "tensor `{name}` is listed in {SUMS_KEY} but missing"
            ))
        })?;
        let got = crate::util::checksum::crc32(view.data());
        if got != want {
            return Err(damaged(format!(
                "tensor `{name}` has checksum {got:08x}, expected {want:08x} (corrupted)"
            )));
        }
    }
    Ok(())
}

/// Decode every tensor the header's `storm.frames` map names back into `tensors` (module doc).
fn restore_frames(
    path: &Path,
    bytes: &[u8],
    tensors: &mut HashMap<String, Tensor>,
) -> Result<(), EpisodeError> {
    let fmt = |message: String| EpisodeError::Format {
        path: path.into(),
        message,
    };
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| fmt(format!("safetensors header: {e}")))?;
    let Some(map) = header.metadata().as_ref().and_then(|m| m.get(FRAMES_KEY)) else {
        return Ok(());
    };
    let shapes: BTreeMap<String, Vec<usize>> =
        serde_json::from_str(map).map_err(|e| fmt(format!("{FRAMES_KEY}: {e}")))?;
    let tensor_err = |source| EpisodeError::Tensor {
        path: path.into(),
        source,
    };
    for (name, shape) in shapes {
        let (Some(png), Some(offsets)) = (
            tensors.remove(&format!("{name}.png")),
            tensors.remove(&format!("{name}.png_offsets")),
        ) else {
            return Err(fmt(format!(
                "{FRAMES_KEY} lists `{name}` but its PNG tensors are missing"
            )));
        };
        let png: Vec<u8> = png.to_vec1().map_err(tensor_err)?;
        let offsets: Vec<i64> = offsets.to_vec1().map_err(tensor_err)?;
        let data = super::frames::decode(&png, &offsets, &shape).map_err(|source| {
            EpisodeError::Frames {
                path: path.into(),
                source,
            }
        })?;
        let t = Tensor::from_vec(data, shape, &Device::Cpu).map_err(tensor_err)?;
        tensors.insert(name, t);
    }
    Ok(())
}

/// Writes episodes into a dataset folder; see the module doc for the layout.
pub struct EpisodeWriter {
    root: PathBuf,
    info: DatasetInfo,
}

impl EpisodeWriter {
    /// Create the dataset, or reopen it to add episodes (resume). Reopening checks that `info`
    /// equals the stored one: one render recipe, one shift, one camera set per dataset.
    pub fn create_or_open(root: &Path, mut info: DatasetInfo) -> Result<Self, EpisodeError> {
        let path = root.join("meta/info.json");
        if path.exists() {
            let existing: DatasetInfo = read_json(&path)?;
            if existing.format_version > FORMAT_VERSION {
                return Err(EpisodeError::Format {
                    path,
                    message: format!(
                        "format v{}, written by a newer storm (this one writes v{FORMAT_VERSION})",
                        existing.format_version
                    ),
                });
            }
            // An older dataset is extended in its own format: one dataset, one layout.
            info.format_version = existing.format_version;
            for (field, a, b) in [
                ("env", json(&existing.env), json(&info.env)),
                ("render config", json(&existing.render), json(&info.render)),
                ("shift", json(&existing.shift), json(&info.shift)),
                ("cameras", json(&existing.cameras), json(&info.cameras)),
                ("features", json(&existing.features), json(&info.features)),
                (
                    "format",
                    json(&existing.format_version),
                    json(&info.format_version),
                ),
            ] {
                if a != b {
                    return Err(EpisodeError::Mismatch {
                        root: root.to_path_buf(),
                        field: field.into(),
                        existing: a,
                        new: b,
                    });
                }
            }
        } else {
            write_json(&path, &info)?;
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The file of `task`'s demonstration `slot` (whether or not it exists yet).
    pub fn episode_path(&self, task: &str, slot: usize) -> PathBuf {
        episode_path(&self.root, task, slot)
    }

    pub fn exists(&self, task: &str, slot: usize) -> bool {
        self.episode_path(task, slot).is_file()
    }

    /// Write one episode atomically. `meta.length` and `meta.success_step` are filled in here.
    pub fn write(
        &self,
        buffer: &EpisodeBuffer,
        mut meta: EpisodeMeta,
    ) -> Result<PathBuf, EpisodeError> {
        let path = self.episode_path(&meta.task, meta.slot);
        let t = buffer.len;
        if t == 0 {
            return Err(EpisodeError::Format {
                path,
                message: "refusing to write an empty episode".into(),
            });
        }
        let [p, s, q, a] = buffer.dims.expect("non-empty buffer has dims");
        if buffer.cameras != self.info.cameras {
            return Err(EpisodeError::Format {
                path,
                message: format!(
                    "cameras {:?}, dataset has {:?}",
                    buffer.cameras, self.info.cameras
                ),
            });
        }
        let want_masks = self.info.masks.is_some();
        if want_masks != buffer.entities.is_some() || (want_masks && buffer.mask_frames != t) {
            return Err(EpisodeError::Format {
                path,
                message: format!(
                    "the dataset {} instance masks; this episode has masks for {} of {t} frames",
                    if want_masks { "records" } else { "records no" },
                    buffer.mask_frames
                ),
            });
        }
        meta.length = t;
        meta.success_step = buffer.first_success();
        let fps = self.info.fps;
        let frame_index: Vec<i64> = (0..t as i64).collect();
        let timestamp: Vec<f32> = (0..t).map(|i| i as f32 / fps).collect();
        use safetensors::Dtype;
        let mut tensors: Vec<(String, Raw)> = Vec::new();
        let mut compressed: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        let (h, w) = buffer.image_hw.unwrap_or((0, 0));
        // u8 frames (images, instance masks): PNG per frame from format 2 on, raw before.
        let compress = self.info.format_version >= 2;
        let frames_err = |source| EpisodeError::Frames {
            path: path.clone(),
            source,
        };
        for (cam, data) in buffer.cameras.iter().zip(&buffer.images) {
            let name = format!("observation.images.{cam}");
            push_u8_frames(
                &mut tensors,
                &mut compressed,
                compress,
                name,
                data,
                &[t, h, w, 3],
            )
            .map_err(frames_err)?;
        }
        let mut add = |name: &str, dtype, shape: Vec<usize>, data: Vec<u8>| {
            tensors.push((
                name.to_string(),
                Raw {
                    dtype,
                    shape,
                    data: data.into(),
                },
            ));
        };
        add(
            "observation.state",
            Dtype::F32,
            vec![t, p],
            le_bytes(&buffer.proprio, f32::to_le_bytes),
        );
        add(
            "observation.environment_state",
            Dtype::F64,
            vec![t, s],
            le_bytes(&buffer.state, f64::to_le_bytes),
        );
        add(
            "observation.sim_state",
            Dtype::F64,
            vec![t, q],
            le_bytes(&buffer.sim_state, f64::to_le_bytes),
        );
        add(
            "action",
            Dtype::F32,
            vec![t, a],
            le_bytes(&buffer.actions, f32::to_le_bytes),
        );
        add(
            "next.reward",
            Dtype::F32,
            vec![t],
            le_bytes(&buffer.rewards, f32::to_le_bytes),
        );
        add("next.success", Dtype::U8, vec![t], buffer.success.clone());
        add(
            "frame_index",
            Dtype::I64,
            vec![t],
            le_bytes(&frame_index, i64::to_le_bytes),
        );
        add(
            "timestamp",
            Dtype::F32,
            vec![t],
            le_bytes(&timestamp, f32::to_le_bytes),
        );
        // Entity ids compress far better than the frames (large uniform regions).
        for (cam, data) in buffer.cameras.iter().zip(&buffer.masks) {
            let name = format!("observation.masks.{cam}");
            push_u8_frames(
                &mut tensors,
                &mut compressed,
                compress,
                name,
                data,
                &[t, h, w],
            )
            .map_err(frames_err)?;
        }
        let mut header = HashMap::from([(
            "storm".to_string(),
            serde_json::to_string(&meta).expect("meta serialises"),
        )]);
        if !compressed.is_empty() {
            header.insert(FRAMES_KEY.to_string(), json(&compressed));
        }
        if let Some(e) = &buffer.entities {
            header.insert(
                MASKS_KEY.to_string(),
                serde_json::to_string(e).expect("entities serialise"),
            );
        }
        let mut sums: BTreeMap<&str, u32> = tensors
            .iter()
            .map(|(name, raw)| (name.as_str(), crate::util::checksum::crc32(&raw.data)))
            .collect();
        let meta_sum = metadata_crc(&header);
        sums.insert(METADATA_SUM, meta_sum);
        let sums = json(&sums);
        header.insert(SUMS_KEY.to_string(), sums);
        let bytes = safetensors::tensor::serialize(tensors, Some(header)).map_err(|e| {
            EpisodeError::Format {
                path: path.clone(),
                message: e.to_string(),
            }
        })?;
        atomic_write(&path, &bytes).map_err(|source| EpisodeError::Io {
            path: path.clone(),
            source,
        })?;
        Ok(path)
    }

    /// Delete temporaries (`.episode_*.tmp-PID`) left by writers that were killed mid-write:
    /// those whose process no longer exists. Returns how many were removed.
    pub fn remove_stale_temporaries(&self) -> Result<usize, EpisodeError> {
        let data = self.root.join("data");
        let mut removed = 0;
        let Ok(tasks) = std::fs::read_dir(&data) else {
            return Ok(0);
        };
        for task in tasks.flatten() {
            let Ok(files) = std::fs::read_dir(task.path()) else {
                continue;
            };
            for f in files.flatten() {
                let name = f.file_name().to_string_lossy().into_owned();
                let Some(pid) = name
                    .strip_prefix(".episode_")
                    .and_then(|r| r.rsplit_once(".tmp-"))
                    .map(|(_, p)| p.to_string())
                else {
                    continue;
                };
                // A live writer (another worker) still owns its temporary.
                if pid.parse::<u32>().is_ok() && !Path::new("/proc").join(&pid).exists() {
                    std::fs::remove_file(f.path()).map_err(|source| EpisodeError::Io {
                        path: f.path(),
                        source,
                    })?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }

    /// Rebuild `meta/episodes.json` from the episode files' headers; returns the entry count.
    pub fn write_index(&self) -> Result<usize, EpisodeError> {
        let entries = scan(&self.root)?;
        write_json(&self.root.join("meta/episodes.json"), &entries)?;
        Ok(entries.len())
    }
}

/// One row of `meta/episodes.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexEntry {
    pub episode_index: usize,
    /// Relative to the dataset root.
    pub file: String,
    pub bytes: u64,
    #[serde(flatten)]
    pub meta: EpisodeMeta,
}

fn episode_path(root: &Path, task: &str, slot: usize) -> PathBuf {
    root.join("data")
        .join(task)
        .join(format!("episode_{slot:06}.safetensors"))
}

fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("serialisable")
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, EpisodeError> {
    let text = std::fs::read_to_string(path).map_err(|source| EpisodeError::Io {
        path: path.into(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|e| EpisodeError::Format {
        path: path.into(),
        message: e.to_string(),
    })
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), EpisodeError> {
    let text = serde_json::to_string_pretty(v).expect("serialisable");
    atomic_write(path, text.as_bytes()).map_err(|source| EpisodeError::Io {
        path: path.into(),
        source,
    })
}

/// The `__metadata__` map of an episode file's safetensors header, read from the header alone.
fn read_header_metadata(path: &Path) -> Result<serde_json::Value, EpisodeError> {
    let fmt = |message: String| EpisodeError::Format {
        path: path.into(),
        message,
    };
    let io = |source| EpisodeError::Io {
        path: path.into(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut n = [0u8; 8];
    f.read_exact(&mut n).map_err(io)?;
    let n = u64::from_le_bytes(n);
    if n > 100_000_000 {
        return Err(fmt(format!("header of {n} bytes: not a safetensors file")));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(io)?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| fmt(e.to_string()))?;
    Ok(header
        .get("__metadata__")
        .cloned()
        .unwrap_or(serde_json::Value::Null))
}

/// The `storm` metadata of an episode file, read from its header alone.
pub fn read_episode_meta(path: &Path) -> Result<EpisodeMeta, EpisodeError> {
    let fmt = |message: String| EpisodeError::Format {
        path: path.into(),
        message,
    };
    let m = read_header_metadata(path)?;
    let meta = m
        .get("storm")
        .and_then(|m| m.as_str())
        .ok_or_else(|| fmt("no storm metadata in the safetensors header".into()))?;
    serde_json::from_str(meta).map_err(|e| fmt(format!("storm metadata: {e}")))
}

/// The entity table of an episode file's instance masks (None: it has no masks).
pub fn read_mask_entities(path: &Path) -> Result<Option<Vec<MaskEntity>>, EpisodeError> {
    let m = read_header_metadata(path)?;
    m.get(MASKS_KEY)
        .and_then(|m| m.as_str())
        .map(|s| {
            serde_json::from_str(s).map_err(|e| EpisodeError::Format {
                path: path.into(),
                message: format!("{MASKS_KEY} metadata: {e}"),
            })
        })
        .transpose()
}

/// Every complete episode file under `root/data`, ordered by task then slot. Temporary files of
/// interrupted writes (`.name.tmp-PID`) are not episodes and are skipped.
fn scan(root: &Path) -> Result<Vec<IndexEntry>, EpisodeError> {
    let data = root.join("data");
    let mut files = Vec::new();
    if data.is_dir() {
        for task in std::fs::read_dir(&data).map_err(|source| EpisodeError::Io {
            path: data.clone(),
            source,
        })? {
            let task = task
                .map_err(|source| EpisodeError::Io {
                    path: data.clone(),
                    source,
                })?
                .path();
            if !task.is_dir() {
                continue;
            }
            for f in std::fs::read_dir(&task).map_err(|source| EpisodeError::Io {
                path: task.clone(),
                source,
            })? {
                let f = f
                    .map_err(|source| EpisodeError::Io {
                        path: task.clone(),
                        source,
                    })?
                    .path();
                let name = f
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                if name.starts_with("episode_") && name.ends_with(".safetensors") {
                    files.push(f);
                }
            }
        }
    }
    let mut entries = Vec::new();
    for f in files {
        let meta = read_episode_meta(&f)?;
        let bytes = f.metadata().map(|m| m.len()).unwrap_or(0);
        let file = f
            .strip_prefix(root)
            .unwrap_or(&f)
            .to_string_lossy()
            .into_owned();
        entries.push(IndexEntry {
            episode_index: 0,
            file,
            bytes,
            meta,
        });
    }
    entries.sort_by(|a, b| (&a.meta.task, a.meta.slot).cmp(&(&b.meta.task, b.meta.slot)));
    for (i, e) in entries.iter_mut().enumerate() {
        e.episode_index = i;
    }
    Ok(entries)
}

/// One loaded episode: its metadata and its tensors (names as in the module doc).
#[derive(Debug)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub tensors: HashMap<String, Tensor>,
}

impl Episode {
    pub fn tensor(&self, name: &str) -> Result<&Tensor, EpisodeError> {
        self.tensors.get(name).ok_or_else(|| EpisodeError::Format {
            path: PathBuf::from(&self.meta.task),
            message: format!("episode has no tensor `{name}`"),
        })
    }
    /// `(T, H, W)` u8 entity ids of `camera` (datasets collected with masks).
    pub fn masks(&self, camera: &str) -> Result<&Tensor, EpisodeError> {
        self.tensor(&format!("observation.masks.{camera}"))
    }
    /// `(T, H, W, 3)` u8 frames of `camera`.
    pub fn images(&self, camera: &str) -> Result<&Tensor, EpisodeError> {
        self.tensor(&format!("observation.images.{camera}"))
    }
    pub fn actions(&self) -> Result<&Tensor, EpisodeError> {
        self.tensor("action")
    }
    pub fn proprio(&self) -> Result<&Tensor, EpisodeError> {
        self.tensor("observation.state")
    }
}

/// Object-discovery records of an episode's frames `0, stride, 2·stride, …` of `camera`: the
/// frame, one binary mask per entity visible in it (class id = entity id, name = the entity's
/// noun), nothing ignored. Needs an episode recorded with masks and its entity table.
pub fn episode_records(
    ep: &Episode,
    entities: &[MaskEntity],
    camera: &str,
    stride: usize,
) -> Result<Vec<super::ImageRecord>, EpisodeError> {
    let fmt = |message: String| EpisodeError::Format {
        path: PathBuf::from(format!("{} episode {}", ep.meta.task, ep.meta.slot)),
        message,
    };
    let images = ep.images(camera)?;
    let masks = ep.masks(camera)?;
    let (t, h, w, _) = images.dims4().map_err(|e| fmt(format!("images: {e}")))?;
    if masks.dims() != [t, h, w] {
        return Err(fmt(format!(
            "masks {:?} do not match images {:?}",
            masks.dims(),
            images.dims()
        )));
    }
    let rgb: Vec<u8> = images
        .flatten_all()
        .and_then(|x| x.to_vec1())
        .map_err(|e| fmt(e.to_string()))?;
    let ids: Vec<u8> = masks
        .flatten_all()
        .and_then(|x| x.to_vec1())
        .map_err(|e| fmt(e.to_string()))?;
    let n = h * w;
    let mut out = Vec::new();
    for f in (0..t).step_by(stride.max(1)) {
        let frame_ids = &ids[f * n..(f + 1) * n];
        let mut rec_masks = Vec::new();
        let (mut class_ids, mut names) = (Vec::new(), Vec::new());
        for e in entities {
            let data: Vec<u8> = frame_ids.iter().map(|&v| (v == e.id) as u8).collect();
            // An entity out of view is no ground-truth object of this frame (it would count as
            // an object every slot misses).
            if data.iter().any(|&v| v != 0) {
                rec_masks.push(super::Mask {
                    height: h,
                    width: w,
                    data,
                });
                class_ids.push(e.id as u32);
                names.push(e.name.clone());
            }
        }
        out.push(super::ImageRecord {
            id: format!("{}/ep{}/t{f}", ep.meta.task, ep.meta.slot),
            image: super::image::RgbImage {
                width: w,
                height: h,
                data: rgb[f * n * 3..(f + 1) * n * 3].to_vec(),
            },
            masks: rec_masks,
            class_ids,
            names,
            ignore: super::Mask::zeros(h, w),
        });
    }
    Ok(out)
}

/// Read access to a dataset folder.
pub struct EpisodeStore {
    root: PathBuf,
    pub info: DatasetInfo,
    pub entries: Vec<IndexEntry>,
}

impl EpisodeStore {
    /// Open `root`; the index is read from `meta/episodes.json` when it lists every episode file,
    /// and rebuilt from the files' headers otherwise (an interrupted collection).
    pub fn open(root: &Path) -> Result<Self, EpisodeError> {
        let info: DatasetInfo = read_json(&root.join("meta/info.json"))?;
        if info.format != FORMAT {
            return Err(EpisodeError::Format {
                path: root.join("meta/info.json"),
                message: format!("format `{}`, expected `{FORMAT}`", info.format),
            });
        }
        let index = root.join("meta/episodes.json");
        let on_disk = scan(root)?;
        let entries = match index
            .is_file()
            .then(|| read_json::<Vec<IndexEntry>>(&index))
            .transpose()?
        {
            Some(listed) if listed == on_disk => listed,
            _ => on_disk,
        };
        Ok(Self {
            root: root.to_path_buf(),
            info,
            entries,
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The file of episode `i` (index order).
    pub fn path(&self, i: usize) -> Option<PathBuf> {
        self.entries.get(i).map(|e| self.root.join(&e.file))
    }

    /// Check episode `i`'s file against its checksums without decoding it.
    pub fn verify(&self, i: usize) -> Result<(), EpisodeError> {
        let path = self.path(i).ok_or_else(|| EpisodeError::Format {
            path: self.root.clone(),
            message: format!("episode {i} of {}", self.entries.len()),
        })?;
        let bytes = std::fs::read(&path).map_err(|source| EpisodeError::Io {
            path: path.clone(),
            source,
        })?;
        verify(&path, &bytes, self.info.format_version)
    }

    /// Load episode `i` (index order) onto the CPU.
    pub fn load(&self, i: usize) -> Result<Episode, EpisodeError> {
        let e = self.entries.get(i).ok_or_else(|| EpisodeError::Format {
            path: self.root.clone(),
            message: format!("episode {i} of {}", self.entries.len()),
        })?;
        let path = self.root.join(&e.file);
        let bytes = std::fs::read(&path).map_err(|source| EpisodeError::Io {
            path: path.clone(),
            source,
        })?;
        verify(&path, &bytes, self.info.format_version)?;
        let mut tensors =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|source| {
                EpisodeError::Tensor {
                    path: path.clone(),
                    source,
                }
            })?;
        restore_frames(&path, &bytes, &mut tensors)?;
        Ok(Episode {
            meta: e.meta.clone(),
            tensors,
        })
    }
}

/// A human-readable summary of a dataset folder (`storm data inspect --format episodes`).
/// Every episode's bytes are checked against its checksums first (a damaged file is the error),
/// so that inspecting a dataset is also how to check a copy of it.
pub fn summarize(root: &Path) -> Result<String, EpisodeError> {
    use std::fmt::Write;
    let store = EpisodeStore::open(root)?;
    for i in 0..store.len() {
        store.verify(i)?;
    }
    let info = &store.info;
    let mut out = String::new();
    let total_frames: usize = store.entries.iter().map(|e| e.meta.length).sum();
    let bytes: u64 = store.entries.iter().map(|e| e.bytes).sum();
    let _ = writeln!(out, "dataset   {}", root.display());
    let _ = writeln!(
        out,
        "format    {} v{}, env {}, {} fps",
        info.format, info.format_version, info.env, info.fps
    );
    let _ = writeln!(out, "shift     {}", info.shift);
    let _ = writeln!(out, "render    {}", info.render);
    let _ = writeln!(out, "features");
    for (name, f) in &info.features {
        let _ = writeln!(out, "  {name:<32} {:<8} {:?}", f.dtype, f.shape);
    }
    let _ = writeln!(
        out,
        "episodes  {} ({} frames, {:.1} MB)",
        store.len(),
        total_frames,
        bytes as f64 / 1e6
    );
    let mut by_task: BTreeMap<&str, Vec<&IndexEntry>> = BTreeMap::new();
    for e in &store.entries {
        by_task.entry(&e.meta.task).or_default().push(e);
    }
    let _ = writeln!(out, "| task | episodes | length mean (min-max) | success step mean | failed seeds | instruction |");
    let _ = writeln!(out, "|---|---|---|---|---|---|");
    for (task, es) in by_task {
        let lens: Vec<usize> = es.iter().map(|e| e.meta.length).collect();
        let mean = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
        let succ: Vec<usize> = es.iter().filter_map(|e| e.meta.success_step).collect();
        let succ_mean = if succ.is_empty() {
            f64::NAN
        } else {
            succ.iter().sum::<usize>() as f64 / succ.len() as f64
        };
        let failed: usize = es.iter().map(|e| e.meta.failed_seeds.len()).sum();
        let _ = writeln!(
            out,
            "| {task} | {} | {mean:.1} ({}-{}) | {succ_mean:.1} | {failed} | {} |",
            es.len(),
            lens.iter().min().unwrap_or(&0),
            lens.iter().max().unwrap_or(&0),
            es[0].meta.instruction
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: usize) -> Frame {
        Frame {
            images: vec![Image {
                camera: "cam".into(),
                height: 2,
                width: 3,
                rgb: vec![t as u8; 18],
            }],
            proprio: vec![t as f32; 4],
            state: vec![t as f64; 5],
            sim_state: vec![0.5; 2],
        }
    }

    fn info() -> DatasetInfo {
        DatasetInfo::new(
            "test",
            80.0,
            serde_json::json!({"r": 1}),
            "none",
            &["cam".into()],
            (2, 3),
            4,
            5,
            2,
            4,
        )
    }

    fn meta(slot: usize) -> EpisodeMeta {
        EpisodeMeta {
            task: "t".into(),
            instruction: "do it".into(),
            slot,
            seed: 7,
            failed_seeds: vec![],
            shift: "none".into(),
            shift_params: serde_json::json!({}),
            length: 0,
            success_step: None,
            policy: "test".into(),
        }
    }

    #[test]
    fn masks_round_trip_with_their_entity_table_and_are_all_or_nothing() {
        let root = std::env::temp_dir().join(format!("storm-episode-masks-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let minfo = MasksInfo {
            source: "test".into(),
            grouping: "test".into(),
        };
        let w = EpisodeWriter::create_or_open(&root, info().with_masks(minfo)).unwrap();
        let ents = vec![MaskEntity {
            id: 1,
            name: "robot arm".into(),
            bodies: vec!["link".into()],
            geoms: 2,
        }];
        let mut b = EpisodeBuffer::new();
        for t in 0..2 {
            b.push(&frame(t), &[0.0; 4], 0.0, t == 1).unwrap();
            // Too many pixels, then an id outside the table: refused, nothing recorded.
            assert!(b.push_masks(&ents, &[vec![0; 7]]).is_err());
            assert!(b.push_masks(&ents, &[vec![2; 6]]).is_err());
            b.push_masks(&ents, &[vec![0, 1, 1, 0, 0, t as u8]])
                .unwrap();
        }
        let path = w.write(&b, meta(0)).unwrap();
        assert_eq!(read_mask_entities(&path).unwrap().unwrap(), ents);
        w.write_index().unwrap();
        let store = EpisodeStore::open(&root).unwrap();
        assert!(store.info.masks.is_some());
        let ep = store.load(0).unwrap();
        let m = ep.masks("cam").unwrap();
        assert_eq!(m.dims(), &[2, 2, 3]);
        let v: Vec<u8> = m.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v, vec![0, 1, 1, 0, 0, 0, 0, 1, 1, 0, 0, 1]);
        let recs = episode_records(&ep, &ents, "cam", 1).unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(recs[1].names, vec!["robot arm".to_string()]);
        assert_eq!(recs[1].masks[0].data, vec![0, 1, 1, 0, 0, 1]);
        assert_eq!(recs[1].image.data, vec![1u8; 18]);
        // An episode without masks does not go into a dataset that records them.
        let mut plain = EpisodeBuffer::new();
        plain.push(&frame(0), &[0.0; 4], 0.0, true).unwrap();
        let e = w.write(&plain, meta(1)).unwrap_err().to_string();
        assert!(e.contains("records instance masks"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn a_damaged_or_truncated_episode_is_named_not_read() {
        let root = std::env::temp_dir().join(format!("storm-episodes-dmg-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let w = EpisodeWriter::create_or_open(&root, info()).unwrap();
        let mut b = EpisodeBuffer::new();
        for t in 0..3 {
            b.push(&frame(t), &[t as f32, 0.0, 0.0, 1.0], 0.5, t == 2)
                .unwrap();
        }
        let path = w.write(&b, meta(0)).unwrap();
        let good = std::fs::read(&path).unwrap();
        // One bit of the last tensor's data (`timestamp` sorts last among equal alignments, but
        // whichever it is, its checksum names it).
        let mut bad = good.clone();
        let n = bad.len();
        bad[n - 1] ^= 0x01;
        std::fs::write(&path, &bad).unwrap();
        let store = EpisodeStore::open(&root).unwrap();
        let e = store.load(0).unwrap_err().to_string();
        assert!(
            e.contains("episode_000000.safetensors")
                && e.contains("tensor `")
                && e.contains("corrupted"),
            "{e}"
        );
        std::fs::write(&path, &good[..good.len() - 10]).unwrap();
        let e = EpisodeStore::open(&root)
            .unwrap()
            .load(0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("damaged episode file") && e.contains("truncated"),
            "{e}"
        );
        std::fs::write(&path, &good).unwrap();
        assert_eq!(
            EpisodeStore::open(&root)
                .unwrap()
                .load(0)
                .unwrap()
                .meta
                .length,
            3
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn episodes_round_trip_and_reject_mixed_settings() {
        let root = std::env::temp_dir().join(format!("storm-episodes-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let w = EpisodeWriter::create_or_open(&root, info()).unwrap();
        let mut b = EpisodeBuffer::new();
        for t in 0..3 {
            b.push(&frame(t), &[t as f32, 0.0, 0.0, 1.0], 0.5, t == 2)
                .unwrap();
        }
        assert!(b
            .push(
                &Frame {
                    proprio: vec![0.0; 3],
                    ..frame(3)
                },
                &[0.0; 4],
                0.0,
                false
            )
            .is_err());
        w.write(&b, meta(1)).unwrap();
        assert_eq!(w.write_index().unwrap(), 1);
        let s = EpisodeStore::open(&root).unwrap();
        let ep = s.load(0).unwrap();
        assert_eq!(ep.meta.length, 3);
        assert_eq!(ep.meta.success_step, Some(2));
        assert_eq!(ep.images("cam").unwrap().dims(), &[3, 2, 3, 3]);
        let imgs: Vec<u8> = ep
            .images("cam")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(&imgs[18..36], &[1u8; 18]);
        let a: Vec<Vec<f32>> = ep.actions().unwrap().to_vec2().unwrap();
        assert_eq!(a[2], [2.0, 0.0, 0.0, 1.0]);
        let mut other = info();
        other.shift = "texture".into();
        let e = EpisodeWriter::create_or_open(&root, other)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("shift"), "{e}");
        assert!(summarize(&root).unwrap().contains("| t | 1 | 3.0 (3-3)"));
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A smooth 32×48 frame per step, as a render is: what PNG compresses.
    fn rendered(t: usize) -> Frame {
        let (h, w) = (32, 48);
        let rgb = (0..h * w * 3)
            .map(|i| ((i / 3 % w) * 2 + (i / 3 / w) + t + (i % 3) * 40) as u8)
            .collect();
        Frame {
            images: vec![Image {
                camera: "cam".into(),
                height: h,
                width: w,
                rgb,
            }],
            ..frame(t)
        }
    }

    #[test]
    fn frames_are_stored_compressed_and_v1_datasets_still_read_and_grow_as_v1() {
        let root = std::env::temp_dir().join(format!("storm-episodes-v2-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mut info = info();
        info.features.insert(
            "observation.images.cam".into(),
            Feature {
                dtype: "image".into(),
                shape: vec![32, 48, 3],
                names: vec!["height".into(), "width".into(), "channel".into()],
            },
        );
        let mut b = EpisodeBuffer::new();
        let frames: Vec<Frame> = (0..20).map(rendered).collect();
        for f in &frames {
            b.push(f, &[0.0; 4], 0.0, false).unwrap();
        }
        let raw_bytes: usize = frames.iter().map(|f| f.images[0].rgb.len()).sum();
        for version in [2, 1] {
            let dir = root.join(format!("v{version}"));
            let mut i = info.clone();
            i.format_version = version;
            let w = EpisodeWriter::create_or_open(&dir, i).unwrap();
            let path = w.write(&b, meta(0)).unwrap();
            let size = std::fs::metadata(&path).unwrap().len() as usize;
            if version == 2 {
                assert!(
                    size < raw_bytes / 2,
                    "{size} bytes for {raw_bytes} of frames"
                );
            } else {
                assert!(size > raw_bytes, "{size}");
            }
            // Reopened with today's info, an old dataset keeps its format.
            let again = EpisodeWriter::create_or_open(&dir, info.clone()).unwrap();
            again.write(&b, meta(1)).unwrap();
            again.write_index().unwrap();
            let stored: DatasetInfo = read_json(&dir.join("meta/info.json")).unwrap();
            assert_eq!(stored.format_version, version);
            let s = EpisodeStore::open(&dir).unwrap();
            for e in 0..2 {
                let ep = s.load(e).unwrap();
                let imgs = ep.images("cam").unwrap();
                assert_eq!(imgs.dims(), &[20, 32, 48, 3]);
                let got: Vec<u8> = imgs.flatten_all().unwrap().to_vec1().unwrap();
                let want: Vec<u8> = frames
                    .iter()
                    .flat_map(|f| f.images[0].rgb.clone())
                    .collect();
                assert_eq!(got, want, "v{version} episode {e}");
                assert!(!ep.tensors.contains_key("observation.images.cam.png"));
            }
        }
        // A dataset from a newer storm is refused, not misread.
        let mut newer = info.clone();
        newer.format_version = FORMAT_VERSION + 1;
        let dir = root.join("newer");
        write_json(&dir.join("meta/info.json"), &newer).unwrap();
        let e = EpisodeWriter::create_or_open(&dir, info.clone())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("newer storm"), "{e}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
