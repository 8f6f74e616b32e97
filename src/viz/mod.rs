//! Level 1: visual recordings for rerun (images, slot masks, scalars). The only user of the
//! rerun crate. [`Recorder`] is an explicit handle passed to whoever logs; a disabled recorder
//! does nothing, and asking for a recording from a build without the `rerun` feature is an error
//! that says how to rebuild.

use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("{path}: rerun recordings need a build with `--features rerun` (cargo build --release --features rerun)")]
    NotBuilt { path: std::path::PathBuf },
    #[error("rerun: {0}")]
    Rerun(String),
}

/// A label image from soft masks `(K, h, w)`: each pixel takes its argmax slot (ties → lowest).
pub fn argmax_labels(masks: &[f32], k: usize, h: usize, w: usize) -> Vec<u8> {
    (0..h * w)
        .map(|p| {
            let mut best = 0;
            for s in 1..k {
                if masks[s * h * w + p] > masks[best * h * w + p] {
                    best = s;
                }
            }
            best as u8
        })
        .collect()
}

#[cfg(feature = "rerun")]
mod enabled;
#[cfg(feature = "rerun")]
use enabled::Inner;

#[cfg(not(feature = "rerun"))]
struct Inner;

/// `Ok` in a `rerun` build; otherwise the error a recording at `path` would give, so that a
/// command can refuse `--rerun` before it does any work.
pub fn ensure_built(path: &Path) -> Result<(), VizError> {
    if cfg!(feature = "rerun") {
        Ok(())
    } else {
        Err(VizError::NotBuilt {
            path: path.to_path_buf(),
        })
    }
}

/// A recording handle; `Recorder::disabled()` logs nothing.
pub struct Recorder {
    inner: Option<Inner>,
}

impl Recorder {
    pub fn disabled() -> Self {
        Self { inner: None }
    }

    /// Record to `path` (an `.rrd` file), or return a disabled recorder when `path` is `None`.
    pub fn to_file(path: Option<&Path>, app: &str) -> Result<Self, VizError> {
        match path {
            None => Ok(Self::disabled()),
            #[cfg(feature = "rerun")]
            Some(p) => Ok(Self {
                inner: Some(Inner::new(p, app)?),
            }),
            #[cfg(not(feature = "rerun"))]
            Some(p) => {
                let _ = app;
                Err(VizError::NotBuilt {
                    path: p.to_path_buf(),
                })
            }
        }
    }

    pub fn is_enabled(&self) -> bool {
        self.inner.is_some()
    }

    pub fn scalar(&self, entity: &str, step: u64, value: f64) -> Result<(), VizError> {
        match &self.inner {
            #[cfg(feature = "rerun")]
            Some(i) => i.scalar(entity, step, value),
            _ => {
                let _ = (entity, step, value);
                Ok(())
            }
        }
    }

    /// An RGB image, row-major `(h, w, 3)` bytes.
    pub fn image(
        &self,
        entity: &str,
        step: u64,
        rgb: &[u8],
        h: usize,
        w: usize,
    ) -> Result<(), VizError> {
        match &self.inner {
            #[cfg(feature = "rerun")]
            Some(i) => i.image(entity, step, rgb, h, w),
            _ => {
                let _ = (entity, step, rgb, h, w);
                Ok(())
            }
        }
    }

    /// Slot masks `(K, h, w)` as a segmentation image (argmax slot per pixel).
    pub fn masks(
        &self,
        entity: &str,
        step: u64,
        masks: &[f32],
        k: usize,
        h: usize,
        w: usize,
    ) -> Result<(), VizError> {
        match &self.inner {
            #[cfg(feature = "rerun")]
            Some(i) => i.labels(entity, step, &argmax_labels(masks, k, h, w), h, w),
            _ => {
                let _ = (entity, step, masks, k, h, w);
                Ok(())
            }
        }
    }

    /// Names for the classes of a segmentation entity (slot `k` → `labels[k]`), logged once as
    /// static data so that every frame's masks show the slots' nouns.
    pub fn legend(&self, entity: &str, labels: &[String]) -> Result<(), VizError> {
        match &self.inner {
            #[cfg(feature = "rerun")]
            Some(i) => i.legend(entity, labels),
            _ => {
                let _ = (entity, labels);
                Ok(())
            }
        }
    }

    pub fn flush(&self) -> Result<(), VizError> {
        match &self.inner {
            #[cfg(feature = "rerun")]
            Some(i) => i.flush(),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn argmax_labels_ties_go_to_the_lowest_slot() {
        // K = 2, 1×3: slot 1 wins pixel 0, a tie on pixel 1, slot 0 wins pixel 2.
        let m = [0.1f32, 0.5, 0.9, 0.9, 0.5, 0.1];
        assert_eq!(argmax_labels(&m, 2, 1, 3), vec![1, 0, 0]);
    }

    #[cfg(not(feature = "rerun"))]
    #[test]
    fn asking_for_a_recording_without_the_feature_says_how_to_rebuild() {
        let err = Recorder::to_file(Some(Path::new("x.rrd")), "storm")
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("--features rerun"), "{err}");
        assert!(!Recorder::to_file(None, "storm").unwrap().is_enabled());
    }
}
