//! LeRobot v3 datasets (`codebase_version` `v3.0`, lerobot 0.4), read and written.
//!
//! ```text
//! ROOT/meta/info.json                       codebase_version, fps, features, data_path, video_path
//! ROOT/meta/stats.json                      per feature min, max, mean, std, count, q01..q99
//! ROOT/meta/tasks.parquet                   task_index; the task string is the pandas index
//! ROOT/meta/episodes/chunk-*/file-*.parquet one row per episode: length, tasks, data file and rows,
//!                                           per video key its file and from/to timestamps
//! ROOT/data/chunk-*/file-*.parquet          one row per frame: observation.state, action, timestamp,
//!                                           frame_index, episode_index, index, task_index, image
//!                                           features (PNG bytes)
//! ROOT/videos/<key>/chunk-*/file-*.mp4      episodes back to back, AV1 (lerobot's default) or H.264
//! ```
//!
//! [`LerobotDataset`] reads one ([`read`]); [`import`] converts it into storm's episode format
//! (`data::episodes`), and [`open_store`] does that once into a cache folder, so that everything
//! that reads episode folders (training, pretraining, discovery) takes a LeRobot root or hub id
//! unchanged. [`export`] writes storm's episodes as a dataset that lerobot's `LeRobotDataset`
//! loads ([`write`]).

pub mod read;
pub mod table;
pub mod video;
pub mod write;

use std::path::PathBuf;

pub use read::{import, open_store, resolve, ImportReport, LerobotDataset, LerobotEpisode};
pub use video::{Codec, Ffmpeg};
pub use write::{export, ExportOptions, ExportReport};

/// The codebase versions this module reads and writes.
pub const CODEBASE_VERSION: &str = "v3.0";

#[derive(Debug, thiserror::Error)]
pub enum LerobotError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("{path}: codebase_version `{found}`; storm reads LeRobot datasets of codebase_version {CODEBASE_VERSION} only (lerobot 0.4's; convert older ones with lerobot's convert_dataset_v21_to_v30)")]
    Version { path: PathBuf, found: String },
    #[error("{path}: missing {key}")]
    MissingKey { path: PathBuf, key: String },
    #[error("{path}: feature `{feature}` is declared with shape {declared:?} in meta/info.json, but the data has {found}")]
    Shape {
        path: PathBuf,
        feature: String,
        declared: Vec<usize>,
        found: String,
    },
    #[error("{path}: the video is shorter than episode {episode}: no frame within {tolerance} s of {query:.4} s (nearest {distance:.4} s away)")]
    ShortVideo {
        path: PathBuf,
        episode: i64,
        query: f64,
        distance: f32,
        tolerance: f64,
    },
    #[error("{path}: parquet: {message}")]
    Parquet { path: PathBuf, message: String },
    #[error("{path}: ffmpeg: {message}")]
    Ffmpeg { path: PathBuf, message: String },
    #[error("no ffmpeg binary found (set STORM_FFMPEG, install Debian's `ffmpeg`, or run scripts/setup-python.sh for the imageio-ffmpeg one); tried: {}", .tried.join(", "))]
    NoFfmpeg { tried: Vec<String> },
    #[error("could not find LeRobot dataset `{spec}`: not a folder, and no `datasets--{}` snapshot in the Hugging Face cache; tried: {}", .spec.replace('/', "--"), .tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    NotFound { spec: String, tried: Vec<PathBuf> },
    #[error(transparent)]
    Episodes(#[from] super::episodes::EpisodeError),
}
