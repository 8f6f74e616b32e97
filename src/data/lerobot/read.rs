//! Reading a LeRobot v3 dataset, and importing it as storm episodes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::table::Table;
use super::video::{self, Ffmpeg, TOLERANCE_S};
use super::{LerobotError, CODEBASE_VERSION};
use crate::data::episodes::{
    DatasetInfo, EpisodeBuffer, EpisodeMeta, EpisodeStore, EpisodeWriter, Frame, Image,
};
use crate::util::hash::{fnv1a, FNV_OFFSET};

/// One feature of `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: serde_json::Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

/// What storm uses of `meta/info.json` (the whole file is kept in `raw`).
#[derive(Debug, Clone)]
pub struct Info {
    pub raw: serde_json::Value,
    pub codebase_version: String,
    pub robot_type: Option<String>,
    pub fps: f64,
    pub features: BTreeMap<String, Feature>,
    pub data_path: String,
    pub video_path: Option<String>,
}

/// Where one video key of an episode lives.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoRef {
    pub chunk: i64,
    pub file: i64,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// One row of `meta/episodes/…parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRef {
    pub episode_index: i64,
    pub length: usize,
    pub tasks: Vec<String>,
    pub data_chunk: i64,
    pub data_file: i64,
    pub videos: BTreeMap<String, VideoRef>,
}

/// A camera stream of an episode: `length` frames of `height`×`width` RGB, back to back.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrames {
    /// The feature key (`observation.images.<camera>`).
    pub key: String,
    pub height: usize,
    pub width: usize,
    pub rgb: Vec<u8>,
}

/// One episode as `LeRobotDataset.__getitem__` yields its frames, in frame order.
#[derive(Debug, Clone, PartialEq)]
pub struct LerobotEpisode {
    pub episode_index: i64,
    pub frame_index: Vec<i64>,
    pub timestamp: Vec<f32>,
    /// Per frame, the task string (`meta/tasks.parquet` at the frame's `task_index`).
    pub task: Vec<String>,
    pub task_index: Vec<i64>,
    /// `observation.state`, row-major (T, width); empty when the dataset has none.
    pub state: Vec<f32>,
    pub state_dim: usize,
    /// `observation.environment_state` (T, width), f64; empty when absent.
    pub environment_state: Vec<f64>,
    pub environment_state_dim: usize,
    pub action: Vec<f32>,
    pub action_dim: usize,
    pub reward: Option<Vec<f32>>,
    pub success: Option<Vec<bool>>,
    pub cameras: Vec<CameraFrames>,
}

impl LerobotEpisode {
    pub fn len(&self) -> usize {
        self.frame_index.len()
    }
    pub fn is_empty(&self) -> bool {
        self.frame_index.is_empty()
    }
}

/// An opened LeRobot v3 dataset: its metadata, checked; frames are read per episode.
pub struct LerobotDataset {
    pub root: PathBuf,
    pub info: Info,
    pub episodes: Vec<EpisodeRef>,
    /// Task strings by `task_index`.
    pub tasks: Vec<String>,
}

/// `{name}` and `{name:03d}` of lerobot's path templates.
pub fn format_template(template: &str, values: &[(&str, String)]) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        match values.iter().find(|(n, _)| *n == name) {
            Some((_, v)) => {
                let width: usize = spec
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{v:0>width$}"));
            }
            None => out.push_str(&rest[open..=open + close]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> LerobotError + '_ {
    move |source| LerobotError::Io {
        path: path.into(),
        source,
    }
}

/// Read and check `meta/info.json`.
pub fn read_info(root: &Path) -> Result<Info, LerobotError> {
    let path = root.join("meta/info.json");
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| LerobotError::Format {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let missing = |key: &str| LerobotError::MissingKey {
        path: path.clone(),
        key: format!("key `{key}`"),
    };
    let version = raw
        .get("codebase_version")
        .and_then(|v| v.as_str())
        .ok_or_else(|| missing("codebase_version"))?
        .to_string();
    if version != CODEBASE_VERSION {
        return Err(LerobotError::Version {
            path,
            found: version,
        });
    }
    let fps = raw
        .get("fps")
        .and_then(|v| v.as_f64())
        .ok_or_else(|| missing("fps"))?;
    let features: BTreeMap<String, Feature> = serde_json::from_value(
        raw.get("features")
            .cloned()
            .ok_or_else(|| missing("features"))?,
    )
    .map_err(|e| LerobotError::Format {
        path: path.clone(),
        message: format!("features: {e}"),
    })?;
    let data_path = raw
        .get("data_path")
        .and_then(|v| v.as_str())
        .ok_or_else(|| missing("data_path"))?
        .to_string();
    let video_path = raw
        .get("video_path")
        .and_then(|v| v.as_str())
        .map(str::to_string);
    if video_path.is_none() && features.values().any(|f| f.dtype == "video") {
        return Err(missing("video_path"));
    }
    for key in [
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        if !features.contains_key(key) {
            return Err(missing(&format!("features.{key}")));
        }
    }
    Ok(Info {
        robot_type: raw
            .get("robot_type")
            .and_then(|v| v.as_str())
            .map(str::to_string),
        raw,
        codebase_version: version,
        fps,
        features,
        data_path,
        video_path,
    })
}

/// Parquet files of `dir/chunk-*/file-*.parquet`, sorted as lerobot globs them.
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, LerobotError> {
    let mut out = Vec::new();
    for chunk in std::fs::read_dir(dir).map_err(io(dir))?.flatten() {
        if !chunk.path().is_dir() {
            continue;
        }
        for f in std::fs::read_dir(chunk.path())
            .map_err(io(&chunk.path()))?
            .flatten()
        {
            if f.path().extension().is_some_and(|e| e == "parquet") {
                out.push(f.path());
            }
        }
    }
    out.sort();
    Ok(out)
}

impl LerobotDataset {
    /// Open `root`: `meta/info.json`, the episodes and tasks tables, all checked.
    pub fn open(root: &Path) -> Result<Self, LerobotError> {
        let info = read_info(root)?;
        let tasks_path = root.join("meta/tasks.parquet");
        let t = Table::read(&tasks_path)?;
        let index = t.ints("task_index")?;
        // pandas keeps the task string as the index column; a plain `task` column also reads.
        let name = ["__index_level_0__", "task"]
            .into_iter()
            .find(|n| t.has(n))
            .ok_or_else(|| LerobotError::MissingKey {
                path: tasks_path.clone(),
                key: "column `__index_level_0__` (the task strings)".into(),
            })?;
        let strings = t.strings(name)?;
        let mut tasks = vec![String::new(); index.len()];
        for (i, s) in index.iter().zip(strings) {
            let slot = tasks
                .get_mut(*i as usize)
                .ok_or_else(|| LerobotError::Format {
                    path: tasks_path.clone(),
                    message: format!("task_index {i} of {} tasks", index.len()),
                })?;
            *slot = s;
        }
        let video_keys: Vec<String> = info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.clone())
            .collect();
        let dir = root.join("meta/episodes");
        let files = parquet_files(&dir)?;
        if files.is_empty() {
            return Err(LerobotError::MissingKey {
                path: dir,
                key: "episode tables (chunk-*/file-*.parquet)".into(),
            });
        }
        let mut episodes = Vec::new();
        for f in files {
            let t = Table::read(&f)?;
            let idx = t.ints("episode_index")?;
            let length = t.ints("length")?;
            let tasks_col = if t.has("tasks") {
                t.string_lists("tasks")?
            } else {
                vec![Vec::new(); t.rows]
            };
            let chunk = t.ints("data/chunk_index")?;
            let file = t.ints("data/file_index")?;
            // Per video key: its chunk, file, from and to columns.
            type VideoColumns = (String, Vec<i64>, Vec<i64>, Vec<f64>, Vec<f64>);
            let mut videos: Vec<VideoColumns> = Vec::new();
            for k in &video_keys {
                videos.push((
                    k.clone(),
                    t.ints(&format!("videos/{k}/chunk_index"))?,
                    t.ints(&format!("videos/{k}/file_index"))?,
                    t.floats(&format!("videos/{k}/from_timestamp"))?,
                    t.floats(&format!("videos/{k}/to_timestamp"))?,
                ));
            }
            for r in 0..t.rows {
                episodes.push(EpisodeRef {
                    episode_index: idx[r],
                    length: length[r].max(0) as usize,
                    tasks: tasks_col[r].clone(),
                    data_chunk: chunk[r],
                    data_file: file[r],
                    videos: videos
                        .iter()
                        .map(|(k, c, f, a, b)| {
                            (
                                k.clone(),
                                VideoRef {
                                    chunk: c[r],
                                    file: f[r],
                                    from_timestamp: a[r],
                                    to_timestamp: b[r],
                                },
                            )
                        })
                        .collect(),
                });
            }
        }
        episodes.sort_by_key(|e| e.episode_index);
        Ok(Self {
            root: root.to_path_buf(),
            info,
            episodes,
            tasks,
        })
    }

    /// Image and video feature keys, in `meta/info.json` order of names (sorted).
    pub fn camera_keys(&self) -> Vec<String> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video" || f.dtype == "image")
            .map(|(k, _)| k.clone())
            .collect()
    }

    pub fn data_file(&self, ep: &EpisodeRef) -> PathBuf {
        self.root.join(format_template(
            &self.info.data_path,
            &[
                ("chunk_index", ep.data_chunk.to_string()),
                ("file_index", ep.data_file.to_string()),
            ],
        ))
    }

    pub fn video_file(&self, key: &str, v: &VideoRef) -> PathBuf {
        self.root.join(format_template(
            self.info.video_path.as_deref().unwrap_or(""),
            &[
                ("video_key", key.to_string()),
                ("chunk_index", v.chunk.to_string()),
                ("file_index", v.file.to_string()),
            ],
        ))
    }

    /// Read episode `i` (position in [`LerobotDataset::episodes`]). `data` keeps the last data
    /// file read, since many episodes share one.
    pub fn episode(
        &self,
        i: usize,
        ffmpeg: Option<&Ffmpeg>,
        data: &mut Option<Table>,
    ) -> Result<LerobotEpisode, LerobotError> {
        let ep = &self.episodes[i];
        let path = self.data_file(ep);
        if data.as_ref().map(|t| &t.path) != Some(&path) {
            *data = Some(Table::read(&path)?);
        }
        let t = data.as_ref().expect("just read");
        let episode_col = t.ints("episode_index")?;
        let rows: Vec<usize> = (0..t.rows)
            .filter(|&r| episode_col[r] == ep.episode_index)
            .collect();
        if rows.len() != ep.length {
            return Err(LerobotError::Format {
                path,
                message: format!(
                    "episode {} has {} rows, meta/episodes says length {}",
                    ep.episode_index,
                    rows.len(),
                    ep.length
                ),
            });
        }
        let pick_i = |v: Vec<i64>| rows.iter().map(|&r| v[r]).collect::<Vec<_>>();
        let frame_index = pick_i(t.ints("frame_index")?);
        let timestamp: Vec<f32> = {
            let v = t.floats("timestamp")?;
            rows.iter().map(|&r| v[r] as f32).collect()
        };
        let task_index = pick_i(t.ints("task_index")?);
        let task = task_index
            .iter()
            .map(|&k| {
                self.tasks
                    .get(k as usize)
                    .cloned()
                    .ok_or_else(|| LerobotError::Format {
                        path: path.clone(),
                        message: format!(
                            "task_index {k}, meta/tasks.parquet has {}",
                            self.tasks.len()
                        ),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let vector = |name: &str| -> Result<Option<(Vec<f64>, usize)>, LerobotError> {
            let Some(f) = self.info.features.get(name) else {
                return Ok(None);
            };
            let (values, widths) = t.vectors(name)?;
            let want = f.shape.iter().product::<usize>();
            let mut out = Vec::with_capacity(rows.len() * want);
            let mut offsets = Vec::with_capacity(widths.len() + 1);
            offsets.push(0usize);
            for w in &widths {
                offsets.push(offsets.last().unwrap() + w);
            }
            for &r in &rows {
                if widths[r] != want {
                    return Err(LerobotError::Shape {
                        path: path.clone(),
                        feature: name.into(),
                        declared: f.shape.clone(),
                        found: format!("{} values in row {r}", widths[r]),
                    });
                }
                out.extend_from_slice(&values[offsets[r]..offsets[r + 1]]);
            }
            Ok(Some((out, want)))
        };
        let (state, state_dim) = vector("observation.state")?.unwrap_or_default();
        let (environment_state, environment_state_dim) =
            vector("observation.environment_state")?.unwrap_or_default();
        let (action, action_dim) = vector("action")?.ok_or_else(|| LerobotError::MissingKey {
            path: self.root.join("meta/info.json"),
            key: "feature `action`".into(),
        })?;
        let reward = vector("next.reward")?.map(|(v, _)| v.into_iter().map(|x| x as f32).collect());
        let success = if self.info.features.contains_key("next.success") {
            let f = t.flags("next.success")?;
            Some(rows.iter().map(|&r| f[r]).collect())
        } else {
            None
        };
        let mut cameras = Vec::new();
        for key in self.camera_keys() {
            let f = &self.info.features[&key];
            let (h, w) = image_hw(&self.root, &key, f)?;
            if f.dtype == "image" {
                let bytes = t.image_bytes(&key)?;
                let mut rgb = Vec::with_capacity(rows.len() * h * w * 3);
                for &r in &rows {
                    let img = image::load_from_memory(&bytes[r])
                        .map_err(|e| LerobotError::Format {
                            path: path.clone(),
                            message: format!("`{key}` row {r}: {e}"),
                        })?
                        .to_rgb8();
                    if (img.height() as usize, img.width() as usize) != (h, w) {
                        return Err(LerobotError::Shape {
                            path: path.clone(),
                            feature: key.clone(),
                            declared: f.shape.clone(),
                            found: format!("a {}x{} image in row {r}", img.height(), img.width()),
                        });
                    }
                    rgb.extend_from_slice(img.as_raw());
                }
                cameras.push(CameraFrames {
                    key,
                    height: h,
                    width: w,
                    rgb,
                });
                continue;
            }
            let v = ep.videos.get(&key).expect("every video key was read");
            let file = self.video_file(&key, v);
            let ffmpeg = ffmpeg.ok_or_else(|| LerobotError::NoFfmpeg { tried: vec![] })?;
            let queries: Vec<f64> = timestamp
                .iter()
                .map(|&ts| v.from_timestamp + ts as f64)
                .collect();
            let (lo, hi) = queries
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &q| {
                    (a.min(q), b.max(q))
                });
            if !file.is_file() {
                return Err(LerobotError::MissingKey {
                    path: file,
                    key: format!("video of `{key}` (the file does not exist)"),
                });
            }
            let dec = video::decode(ffmpeg, &file, (h, w), lo, hi)?;
            let mut rgb = Vec::with_capacity(rows.len() * h * w * 3);
            for &q in &queries {
                let k = video::nearest(&dec.times, q, TOLERANCE_S).map_err(|distance| {
                    LerobotError::ShortVideo {
                        path: file.clone(),
                        episode: ep.episode_index,
                        query: q,
                        distance,
                        tolerance: TOLERANCE_S,
                    }
                })?;
                rgb.extend_from_slice(&dec.frames[k]);
            }
            cameras.push(CameraFrames {
                key,
                height: h,
                width: w,
                rgb,
            });
        }
        Ok(LerobotEpisode {
            episode_index: ep.episode_index,
            frame_index,
            timestamp,
            task,
            task_index,
            state: state.into_iter().map(|x| x as f32).collect(),
            state_dim,
            environment_state,
            environment_state_dim,
            action: action.into_iter().map(|x| x as f32).collect(),
            action_dim,
            reward,
            success,
            cameras,
        })
    }
}

/// (H, W) of an image/video feature: its shape, channel-last as lerobot writes it (`names` says
/// which when it is channel-first).
fn image_hw(root: &Path, key: &str, f: &Feature) -> Result<(usize, usize), LerobotError> {
    let names: Vec<&str> = f
        .names
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str()).collect())
        .unwrap_or_default();
    match f.shape.as_slice() {
        [c, h, w] if names.first().is_some_and(|n| n.starts_with("channel")) && *c == 3 => {
            Ok((*h, *w))
        }
        [h, w, 3] => Ok((*h, *w)),
        _ => Err(LerobotError::Format {
            path: root.join("meta/info.json"),
            message: format!(
                "feature `{key}` has shape {:?}; storm reads RGB images (H, W, 3)",
                f.shape
            ),
        }),
    }
}

/// A camera's name in storm: the key without `observation.images.` (or `observation.`).
pub fn camera_name(key: &str) -> String {
    key.strip_prefix("observation.images.")
        .or_else(|| key.strip_prefix("observation."))
        .unwrap_or(key)
        .to_string()
}

/// A task string as a folder name: lower-case words joined by `-`, at most 60 characters.
fn task_slug(task: &str) -> String {
    let mut s = String::new();
    for c in task.chars() {
        if c.is_ascii_alphanumeric() {
            s.push(c.to_ascii_lowercase());
        } else if !s.ends_with('-') && !s.is_empty() {
            s.push('-');
        }
        if s.len() >= 60 {
            break;
        }
    }
    let s = s.trim_end_matches('-').to_string();
    if s.is_empty() {
        "task".into()
    } else {
        s
    }
}

/// A LeRobot dataset given as a folder, or as a hub id `org/name` found in the local caches:
/// lerobot's own (`$HF_LEROBOT_HOME/org/name`, default `$HF_HOME/lerobot`) or the Hugging Face hub
/// cache (`datasets--org--name/snapshots/<refs/main>`), as `huggingface_hub` lays it out. Nothing is
/// downloaded.
pub fn resolve(spec: &Path) -> Result<PathBuf, LerobotError> {
    if spec.join("meta/info.json").is_file() {
        return Ok(spec.to_path_buf());
    }
    let text = spec.to_string_lossy().into_owned();
    let mut tried = vec![spec.to_path_buf()];
    let parts: Vec<&str> = text.split('/').collect();
    if parts.len() == 2
        && parts
            .iter()
            .all(|p| !p.is_empty() && *p != "." && *p != "..")
    {
        let mut lerobot_homes = Vec::new();
        if let Some(p) = std::env::var_os("HF_LEROBOT_HOME") {
            lerobot_homes.push(PathBuf::from(p));
        }
        if let Some(p) = std::env::var_os("HF_HOME") {
            lerobot_homes.push(PathBuf::from(p).join("lerobot"));
        }
        if let Some(home) = std::env::var_os("HOME") {
            lerobot_homes.push(PathBuf::from(home).join(".cache/huggingface/lerobot"));
        }
        for h in lerobot_homes {
            let p = h.join(&text);
            if p.join("meta/info.json").is_file() {
                return Ok(p);
            }
            tried.push(p);
        }
        match crate::util::hub::snapshot_in(&text, "datasets", &crate::util::hub::cache_roots()) {
            Ok(p) => return Ok(p),
            Err(t) => tried.extend(t),
        }
    }
    Err(LerobotError::NotFound { spec: text, tried })
}

/// What [`import`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportReport {
    pub episodes: usize,
    pub frames: usize,
    pub cameras: Vec<String>,
}

/// Convert the LeRobot dataset at `root` into a storm episode folder `out` (created, or extended
/// when its settings match). Actions and states are copied exactly; frames are the decoded video
/// frames lerobot returns; every camera must have one size (storm's episodes have one).
pub fn import(
    root: &Path,
    out: &Path,
    ffmpeg: Option<&Ffmpeg>,
) -> Result<ImportReport, LerobotError> {
    let ds = LerobotDataset::open(root)?;
    let keys = ds.camera_keys();
    let info_path = root.join("meta/info.json");
    let mut hw = None;
    for k in &keys {
        let s = image_hw(root, k, &ds.info.features[k])?;
        if hw.is_some_and(|h| h != s) {
            return Err(LerobotError::Format {
                path: info_path,
                message: format!(
                    "cameras of different sizes ({k} is {}x{}); storm's episodes hold one size",
                    s.0, s.1
                ),
            });
        }
        hw = Some(s);
    }
    let dim = |name: &str| {
        ds.info
            .features
            .get(name)
            .map_or(0, |f| f.shape.iter().product::<usize>())
    };
    let cameras: Vec<String> = keys.iter().map(|k| camera_name(k)).collect();
    let info = DatasetInfo::new(
        ds.info.robot_type.as_deref().unwrap_or("lerobot"),
        ds.info.fps as f32,
        serde_json::json!({"lerobot": {
            "codebase_version": ds.info.codebase_version,
            "features": ds.info.raw.get("features"),
        }}),
        "none",
        &cameras,
        hw.unwrap_or((0, 0)),
        dim("observation.state"),
        dim("observation.environment_state"),
        0,
        dim("action"),
    );
    let writer = EpisodeWriter::create_or_open(out, info)?;
    let mut slots: HashMap<String, usize> = HashMap::new();
    let mut data = None;
    let mut frames = 0;
    for i in 0..ds.episodes.len() {
        let ep = ds.episode(i, ffmpeg, &mut data)?;
        let mut buffer = EpisodeBuffer::new();
        let (p, s, a) = (ep.state_dim, ep.environment_state_dim, ep.action_dim);
        for t in 0..ep.len() {
            let frame = Frame {
                images: ep
                    .cameras
                    .iter()
                    .map(|c| {
                        let n = c.height * c.width * 3;
                        Image {
                            camera: camera_name(&c.key),
                            height: c.height,
                            width: c.width,
                            rgb: c.rgb[t * n..(t + 1) * n].to_vec(),
                        }
                    })
                    .collect(),
                proprio: ep.state[t * p..(t + 1) * p].to_vec(),
                state: ep.environment_state[t * s..(t + 1) * s].to_vec(),
                sim_state: Vec::new(),
            };
            let reward = ep.reward.as_ref().map_or(0.0, |r| r[t]);
            let success = ep.success.as_ref().is_some_and(|r| r[t]);
            buffer.push(&frame, &ep.action[t * a..(t + 1) * a], reward, success)?;
        }
        let instruction = ep.task.first().cloned().unwrap_or_default();
        let task = task_slug(&instruction);
        let slot = slots.entry(task.clone()).or_default();
        let meta = EpisodeMeta {
            task,
            instruction,
            slot: *slot,
            seed: ep.episode_index as u64,
            failed_seeds: Vec::new(),
            shift: "none".into(),
            shift_params: serde_json::json!({}),
            length: 0,
            success_step: None,
            policy: format!("lerobot episode {}", ep.episode_index),
        };
        *slot += 1;
        frames += ep.len();
        writer.write(&buffer, meta)?;
    }
    writer.write_index()?;
    Ok(ImportReport {
        episodes: ds.episodes.len(),
        frames,
        cameras,
    })
}

/// Open `spec` as a storm episode store: a storm episode folder as it is; a LeRobot v3 dataset
/// (folder or hub id, [`resolve`]) converted once by [`import`] into `cache_root/lerobot/<key>`,
/// where the key names the dataset's path and every file's size and time, so a changed dataset is
/// converted again and an unchanged one never is.
pub fn open_store(spec: &Path, cache_root: &Path) -> Result<EpisodeStore, LerobotError> {
    if is_storm_folder(spec) {
        return Ok(EpisodeStore::open(spec)?);
    }
    let root = resolve(spec)?;
    // Checked before anything is converted: a wrong version is refused naming the file.
    read_info(&root)?;
    let canonical = root.canonicalize().map_err(io(&root))?;
    let mut files = Vec::new();
    list_files(&canonical, &canonical, &mut files)?;
    let key = serde_json::json!({"lerobot": canonical, "files": files});
    let key_text = serde_json::to_string_pretty(&key).expect("json");
    let dir = cache_root
        .join("lerobot")
        .join(format!("{:016x}", fnv1a(key_text.as_bytes(), FNV_OFFSET)));
    let key_path = dir.join("key.json");
    if std::fs::read_to_string(&key_path).ok().as_deref() == Some(key_text.as_str()) {
        return Ok(EpisodeStore::open(&dir.join("episodes"))?);
    }
    // Converted under a temporary name and renamed whole: an interrupted run leaves no half store.
    let tmp = cache_root.join("lerobot").join(format!(
        ".tmp-{:016x}-{}",
        fnv1a(key_text.as_bytes(), FNV_OFFSET),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let result = (|| {
        let ffmpeg = needs_ffmpeg(&root)
            .then(|| Ffmpeg::locate(None))
            .transpose()?;
        import(&root, &tmp.join("episodes"), ffmpeg.as_ref())?;
        crate::util::fs::atomic_write(&tmp.join("key.json"), key_text.as_bytes())
            .map_err(io(&tmp))?;
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).map_err(io(&dir))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result?;
    Ok(EpisodeStore::open(&dir.join("episodes"))?)
}

/// Whether `root` has video features (and so needs FFmpeg).
pub fn needs_ffmpeg(root: &Path) -> bool {
    read_info(root).is_ok_and(|i| i.features.values().any(|f| f.dtype == "video"))
}

/// Whether `path` holds a storm episode dataset (`meta/info.json` with storm's `format`).
pub fn is_storm_folder(path: &Path) -> bool {
    std::fs::read_to_string(path.join("meta/info.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| {
            v.get("format").and_then(|f| f.as_str()) == Some(crate::data::episodes::FORMAT)
        })
}

fn list_files(
    base: &Path,
    dir: &Path,
    out: &mut Vec<(String, u64, u64)>,
) -> Result<(), LerobotError> {
    let mut entries: Vec<_> = std::fs::read_dir(dir).map_err(io(dir))?.flatten().collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        if p.is_dir() {
            list_files(base, &p, out)?;
        } else {
            let m = std::fs::metadata(&p).map_err(io(&p))?;
            let mtime = m
                .modified()
                .ok()
                .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                .map_or(0, |d| d.as_secs());
            out.push((
                p.strip_prefix(base)
                    .unwrap_or(&p)
                    .to_string_lossy()
                    .into_owned(),
                m.len(),
                mtime,
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_format_as_python_does() {
        assert_eq!(
            format_template(
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                &[
                    ("video_key", "observation.images.front".into()),
                    ("chunk_index", "0".into()),
                    ("file_index", "12".into())
                ]
            ),
            "videos/observation.images.front/chunk-000/file-012.mp4"
        );
        assert_eq!(
            task_slug("Push the block, to the LEFT!"),
            "push-the-block-to-the-left"
        );
        assert_eq!(camera_name("observation.images.front"), "front");
        assert_eq!(camera_name("observation.image"), "image");
    }
}
