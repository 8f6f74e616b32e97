//! MP4 files of episode frames (`storm eval --record N`), through
//! `python/storm_envs/video.py` and the ffmpeg binary the pinned `imageio-ffmpeg` wheel ships
//! (`scripts/setup-python.sh`): no system ffmpeg, and no video encoder among our crates.

use std::path::Path;

use pyo3::prelude::*;
use pyo3::types::PyBytes;

use super::python::{import, py_error, with_gil};
use super::{EnvError, Image};

/// Write `frames` (one camera, all the same size) as an H.264 MP4 at `fps`, atomically.
pub fn write_mp4(path: &Path, frames: &[Image], fps: f32) -> Result<(), EnvError> {
    let Some(first) = frames.first() else {
        return Err(EnvError::Invalid {
            what: "video",
            value: path.display().to_string(),
            message: "no frames to write".into(),
        });
    };
    let (h, w) = (first.height, first.width);
    let mut bytes = Vec::with_capacity(frames.len() * h * w * 3);
    for f in frames {
        if (f.height, f.width) != (h, w) || f.rgb.len() != h * w * 3 {
            return Err(EnvError::Invalid {
                what: "video frame",
                value: format!("{}x{} ({})", f.height, f.width, f.camera),
                message: format!("{}: every frame must be {h}x{w} RGB", path.display()),
            });
        }
        bytes.extend_from_slice(&f.rgb);
    }
    with_gil(|py| {
        let what = format!("writing {}", path.display());
        import(py, "storm_envs.video")?
            .call_method1(
                "write_mp4",
                (
                    path.to_string_lossy().into_owned(),
                    PyBytes::new(py, &bytes),
                    frames.len(),
                    h,
                    w,
                    fps,
                ),
            )
            .map_err(|e| py_error(py, e, &what, None))?;
        Ok(())
    })
}
