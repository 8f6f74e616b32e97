//! Level 5: evaluation. Two halves:
//!
//! **Manipulation (paper §IV-B, Tables II–IV):** success rates of a [`crate::policy::Policy`]
//! over seeded episodes, in distribution and under visual shifts (`storm eval`, `storm report`).
//!
//! - [`rollout`]: the episode loop (latched success), used by collect, rollout and eval.
//! - [`sim`]: simulator settings with each simulator's defaults; building one task's env.
//! - [`suite`]: named task/shift sets (`configs/suites/*.toml`, compiled in).
//! - [`plan`]: the (task, shift, episode) grid, its seeds, shards, demo-seed overlap.
//! - [`records`]: the evaluation's identity (`eval.json`) and its per-episode JSON lines.
//! - [`workers`]: episodes in child processes; crashes recorded and retried.
//! - [`stats`]: Wilson 95% intervals.
//! - [`paired`]: McNemar's exact test and the bootstrap over episode seeds.
//! - [`results`]: per-(task, shift) rates, ID / OOD means, `results.json` / `.md`.
//! - [`severity`]: the robustness table's grouping of settings into per-kind severity curves.
//! - [`comparison`]: the merged tables of `storm report` (rows of visual models and their
//!   training seeds, paired tests against a baseline); [`plot`]: its PNG.
//!
//! **Object discovery (paper §IV-A, Table I):** FG-ARI, mBO^i, mBO^c, plus CorLoc and CTRL-O's
//! binding hits, computed exactly as the object-centric-learning-framework (OCLF, DINOSAUR's code
//! base) computes them (`ocl/metrics/masks.py`, `ocl/metrics/utils.py`; the rules in
//! docs/stage1.md#how-discovery-is-scored).
//!
//! - [`masks`]: soft slot masks `(B, K, h, w)` → bilinear upsampling to the GT size
//!   (`align_corners = false`) fused with the argmax over slots; per-pixel GT targets (overlaps,
//!   void pixels, class masks).
//! - [`metrics`]: pure per-image functions over a contingency table, and the
//!   [`MetricAccumulator`] that scores batches and keeps f64 totals and per-image values.
//! - [`io`]: memory-mapped safetensors reading, a range of images at a time.
//! - [`report`]: the JSON and the Markdown table in the layout of the paper's Table I.
//! - [`kmeans`]: the k-means baseline (per-image clusters of the frozen features as masks).
//!
//! A model's discovery run (`storm discover`) is a thin layer over this: reshape the decoder
//! masks `(B, K, N)` to `(B, K, h, w)`, wrap them in [`SoftMasks`], and feed a
//! [`MetricAccumulator`] together with the dataset's [`GtMasks`].

pub mod comparison;
pub mod discovery;
pub mod io;
pub mod kmeans;
pub mod masks;
pub mod metrics;
pub mod paired;
pub mod plan;
pub mod plot;
pub mod records;
pub mod report;
pub mod results;
pub mod rollout;
pub mod segment;
pub mod severity;
pub mod sim;
pub mod stats;
pub mod suite;
pub mod workers;

use std::path::PathBuf;

pub use masks::{GtMasks, SoftMasks};
pub use metrics::{ImageScores, MetricAccumulator, MetricConfig, MetricSummary};
pub use report::MetricsReport;

/// Everything that can go wrong while scoring masks; each variant names the tensor (and the
/// file, when there is one) and the offending shape or value.
#[derive(Debug, thiserror::Error)]
pub enum MetricError {
    #[error("{tensor}: expected shape {expected}, got {actual:?}")]
    Shape {
        tensor: String,
        expected: String,
        actual: Vec<usize>,
    },
    #[error("{tensor}: {a} ({a_len}) does not match {b} ({b_len})")]
    Mismatch {
        tensor: String,
        a: String,
        a_len: usize,
        b: String,
        b_len: usize,
    },
    #[error("{tensor}: K = 0 slots; there is nothing to take an argmax over")]
    NoSlots { tensor: String },
    #[error("{tensor}: K = {k} slots is more than the {max} this engine can label")]
    TooManySlots {
        tensor: String,
        k: usize,
        max: usize,
    },
    #[error("{tensor}: empty spatial size {height}x{width}")]
    EmptyGrid {
        tensor: String,
        height: usize,
        width: usize,
    },
    #[error("{tensor}: non-finite value {value} at image {image}, slot {slot}, pixel {pixel}")]
    NonFinite {
        tensor: String,
        image: usize,
        slot: usize,
        pixel: usize,
        value: f32,
    },
    #[error("{tensor}: negative class id {value} at image {image}, channel {channel}")]
    NegativeClass {
        tensor: String,
        image: usize,
        channel: usize,
        value: i64,
    },
    #[error("{tensor}: dtype {dtype} is not supported (expected {expected})")]
    Dtype {
        tensor: String,
        dtype: String,
        expected: String,
    },
    #[error("{path}: no tensor `{tensor}` (found: {found})")]
    MissingTensor {
        path: PathBuf,
        tensor: String,
        found: String,
    },
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a safetensors file: {message}")]
    Format { path: PathBuf, message: String },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// Everything that can go wrong in an evaluation before or between episodes; each variant names
/// the file or flag at fault.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Env(#[from] crate::envs::EnvError),
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    #[error(transparent)]
    Episode(#[from] crate::data::episodes::EpisodeError),
    #[error("{0}")]
    Usage(String),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}")]
    Worker(String),
    #[error(transparent)]
    Viz(#[from] crate::viz::VizError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
}

impl EvalError {
    pub(crate) fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        move |source| EvalError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

impl From<MetricError> for crate::pipeline::Error {
    fn from(e: MetricError) -> Self {
        crate::pipeline::Error::Other(Box::new(e))
    }
}
