//! Level 4: evaluation. For now the object-discovery metrics of the paper's §IV-A (Table I):
//! FG-ARI, mBO^i, mBO^c, plus CorLoc and CTRL-O's binding hits, computed exactly as the
//! object-centric-learning-framework (OCLF, DINOSAUR's code base) computes them
//! (`ocl/metrics/masks.py`, `ocl/metrics/utils.py`; facts in `ocl-spec.md` §E and §D.6).
//!
//! - [`masks`]: soft slot masks `(B, K, h, w)` → bilinear upsampling to the GT size
//!   (`align_corners = false`) fused with the argmax over slots; per-pixel GT targets (overlaps,
//!   void pixels, class masks).
//! - [`metrics`]: pure per-image functions over a contingency table, and the
//!   [`MetricAccumulator`] that scores batches and keeps f64 totals and per-image values.
//! - [`io`]: memory-mapped safetensors reading, a range of images at a time.
//! - [`report`]: the JSON and the Markdown table in the layout of the paper's Table I.
//!
//! A model's discovery run (`storm discover`) is a thin layer over this: reshape the decoder
//! masks `(B, K, N)` to `(B, K, h, w)`, wrap them in [`SoftMasks`], and feed a
//! [`MetricAccumulator`] together with the dataset's [`GtMasks`].

pub mod discovery;
pub mod io;
pub mod masks;
pub mod metrics;
pub mod report;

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

impl From<MetricError> for crate::pipeline::Error {
    fn from(e: MetricError) -> Self {
        crate::pipeline::Error::Other(Box::new(e))
    }
}
