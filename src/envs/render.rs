//! How frames are made, as a config recorded with every dataset
//! (docs/simulators.md#cameras-and-render-recipes).
//!
//! Two recipes. `fast` (the default) turns off shadows, multi-sample anti-aliasing, reflections
//! and the skybox: about 10 ms per 224² frame on a CPU rasteriser instead of 110–170 ms. `default`
//! is MuJoCo's own look (one shadow-casting light with a 4096² shadow map, 4× MSAA). The two look
//! different, so a policy must be evaluated with the recipe its demonstrations were rendered
//! with; `storm collect` refuses to add episodes of another recipe to a dataset.

use serde::{Deserialize, Serialize};

use super::EnvError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RenderPreset {
    Fast,
    Default,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderConfig {
    /// Model camera names, in the order images are returned; empty = no rendering (state only).
    pub cameras: Vec<String>,
    pub width: usize,
    pub height: usize,
    pub preset: RenderPreset,
    pub shadows: bool,
    /// Offscreen multi-sampling (`model.vis.quality.offsamples`); 0 = no anti-aliasing.
    pub msaa_samples: u32,
    pub reflection: bool,
    pub skybox: bool,
}

impl RenderConfig {
    pub fn new(cameras: Vec<String>, width: usize, height: usize, preset: RenderPreset) -> Self {
        let fancy = preset == RenderPreset::Default;
        Self {
            cameras,
            width,
            height,
            preset,
            shadows: fancy,
            msaa_samples: if fancy { 4 } else { 0 },
            reflection: fancy,
            skybox: fancy,
        }
    }

    pub fn validate(&self) -> Result<(), EnvError> {
        if !(16..=2048).contains(&self.width) || !(16..=2048).contains(&self.height) {
            return Err(EnvError::Invalid {
                what: "image size",
                value: format!("{}x{}", self.width, self.height),
                message: "width and height must be in 16..=2048".into(),
            });
        }
        Ok(())
    }
}

impl Default for RenderConfig {
    fn default() -> Self {
        // corner4: the close view LeRobot's MetaWorld datasets use (corner2 moved to corner4's spot).
        Self::new(vec!["corner4".into()], 224, 224, RenderPreset::Fast)
    }
}

impl std::str::FromStr for RenderPreset {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "fast" => Ok(Self::Fast),
            "default" => Ok(Self::Default),
            _ => Err(EnvError::Invalid {
                what: "render preset",
                value: s.into(),
                message: "expected fast or default".into(),
            }),
        }
    }
}

/// How a raw OpenGL frame (bottom row first) becomes an upright image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Orientation {
    /// Reverse the row order: OpenGL's usual bottom-up read-out.
    FlipRows,
    /// Reverse each row instead: MetaWorld's corner cameras are mounted upside down, so the
    /// bottom-up read-out *plus* their 180° rotation leaves only a left-right mirror to undo.
    FlipCols,
    /// Already upright (robosuite's "opencv" image convention): copied as is.
    Upright,
}

impl std::str::FromStr for Orientation {
    type Err = EnvError;
    fn from_str(s: &str) -> Result<Self, EnvError> {
        match s {
            "flip-rows" => Ok(Self::FlipRows),
            "flip-cols" => Ok(Self::FlipCols),
            "upright" => Ok(Self::Upright),
            _ => Err(EnvError::Invalid {
                what: "orientation",
                value: s.into(),
                message: "expected flip-rows, flip-cols or upright".into(),
            }),
        }
    }
}

/// Copy a raw `(height, width, 3)` frame into `out`, upright. This is the only copy a frame
/// makes between the GL read-out and the episode buffer.
pub fn orient_into(raw: &[u8], height: usize, width: usize, how: Orientation, out: &mut Vec<u8>) {
    let row = width * 3;
    assert_eq!(raw.len(), height * row, "frame size");
    out.reserve(raw.len());
    match how {
        Orientation::FlipRows => {
            for r in (0..height).rev() {
                out.extend_from_slice(&raw[r * row..(r + 1) * row]);
            }
        }
        Orientation::FlipCols => {
            for r in 0..height {
                for px in raw[r * row..(r + 1) * row].chunks_exact(3).rev() {
                    out.extend_from_slice(px);
                }
            }
        }
        Orientation::Upright => out.extend_from_slice(raw),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2×3 frame whose pixels are numbered in raw (bottom-up) order.
    fn raw() -> Vec<u8> {
        (0..6u8).flat_map(|p| [p, p, p]).collect()
    }

    fn pixels(v: &[u8]) -> Vec<u8> {
        v.chunks_exact(3).map(|p| p[0]).collect()
    }

    #[test]
    fn flip_rows_puts_the_top_row_first() {
        let mut out = Vec::new();
        orient_into(&raw(), 2, 3, Orientation::FlipRows, &mut out);
        assert_eq!(pixels(&out), [3, 4, 5, 0, 1, 2]);
    }

    #[test]
    fn flip_cols_is_flip_rows_rotated_180() {
        let mut a = Vec::new();
        orient_into(&raw(), 2, 3, Orientation::FlipCols, &mut a);
        assert_eq!(pixels(&a), [2, 1, 0, 5, 4, 3]);
        let mut b = Vec::new();
        orient_into(&raw(), 2, 3, Orientation::FlipRows, &mut b);
        let rotated: Vec<u8> = pixels(&b).into_iter().rev().collect();
        assert_eq!(pixels(&a), rotated);
    }

    #[test]
    fn upright_frames_are_copied_and_names_round_trip() {
        let mut c = Vec::new();
        orient_into(&raw(), 2, 3, Orientation::Upright, &mut c);
        assert_eq!(pixels(&c), [0, 1, 2, 3, 4, 5]);
        // The name recorded in dataset JSON parses back (Python sends the same names).
        for o in [
            Orientation::FlipRows,
            Orientation::FlipCols,
            Orientation::Upright,
        ] {
            let name = serde_json::to_value(o).unwrap();
            assert_eq!(name.as_str().unwrap().parse::<Orientation>().unwrap(), o);
        }
    }

    #[test]
    fn presets_differ_only_in_the_recipe() {
        let fast = RenderConfig::new(vec!["corner".into()], 64, 64, RenderPreset::Fast);
        let slow = RenderConfig::new(vec!["corner".into()], 64, 64, RenderPreset::Default);
        assert!(!fast.shadows && fast.msaa_samples == 0 && !fast.reflection);
        assert!(slow.shadows && slow.msaa_samples == 4 && slow.reflection);
        assert!(RenderConfig::new(vec![], 8, 64, RenderPreset::Fast)
            .validate()
            .is_err());
    }
}
