//! Image preprocessing as the checkpoint expects it, from `preprocessor_config.json` when present:
//! short-side resize (bicubic, antialiased as Pillow does), centre crop, rescale by 1/255,
//! mean/std normalisation — and the plain square resize used on robot frames.
//!
//! Defaults when the file is absent are the hub ones: DINOv2 resizes the short side to 256 and
//! crops 224 with ImageNet statistics; CLIP resizes to 224 and crops 224 with OpenAI's.
//! Resizing is done in f32 (Pillow rounds to 8 bits between its two passes), so values can differ
//! from transformers' by about one grey level.

use std::path::Path;

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::nn::interp::{self, Filter};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
// The decimal digits transformers writes (OPENAI_CLIP_STD), kept verbatim for traceability.
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// How an image becomes the model's input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Resize {
    /// Resize the short side to `short_side`, then centre-crop `crop_h × crop_w` (checkpoints).
    ShortSideCrop {
        short_side: usize,
        crop_h: usize,
        crop_w: usize,
    },
    /// Resize straight to `h × w`, no crop (robot frames, already framed by the camera).
    Exact { h: usize, w: usize },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    pub resize: Resize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// The subset of `preprocessor_config.json` (`BitImageProcessor`, `CLIPImageProcessor`) we read.
#[derive(Debug, Deserialize)]
struct HfPreprocessor {
    #[serde(default = "yes")]
    do_resize: bool,
    size: Option<HfSize>,
    #[serde(default = "yes")]
    do_center_crop: bool,
    crop_size: Option<HfSize>,
    #[serde(default = "yes")]
    do_normalize: bool,
    image_mean: Option<[f32; 3]>,
    image_std: Option<[f32; 3]>,
}

fn yes() -> bool {
    true
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum HfSize {
    Int(usize),
    Map {
        shortest_edge: Option<usize>,
        height: Option<usize>,
        width: Option<usize>,
    },
}

impl Preprocess {
    pub fn dinov2_default() -> Self {
        Self {
            resize: Resize::ShortSideCrop {
                short_side: 256,
                crop_h: 224,
                crop_w: 224,
            },
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
        }
    }

    pub fn clip_default() -> Self {
        Self {
            resize: Resize::ShortSideCrop {
                short_side: 224,
                crop_h: 224,
                crop_w: 224,
            },
            mean: CLIP_MEAN,
            std: CLIP_STD,
        }
    }

    /// Read `dir/preprocessor_config.json` if it exists, else return `fallback`.
    pub fn from_checkpoint(
        dir: &Path,
        fallback: Self,
    ) -> std::result::Result<Self, crate::util::config::ConfigError> {
        let path = dir.join("preprocessor_config.json");
        if !path.is_file() {
            return Ok(fallback);
        }
        let hf: HfPreprocessor = crate::util::config::load_json(&path)?;
        let bad = |m: &str| crate::util::config::ConfigError::Parse {
            path: path.clone(),
            message: m.into(),
        };
        let (crop_h, crop_w) = match (&hf.crop_size, hf.do_center_crop) {
            (Some(HfSize::Int(s)), true) => (*s, *s),
            (
                Some(HfSize::Map {
                    height: Some(h),
                    width: Some(w),
                    ..
                }),
                true,
            ) => (*h, *w),
            (None, true) => match &fallback.resize {
                Resize::ShortSideCrop { crop_h, crop_w, .. } => (*crop_h, *crop_w),
                Resize::Exact { h, w } => (*h, *w),
            },
            (Some(_), true) => return Err(bad("crop_size needs height and width")),
            (_, false) => (0, 0),
        };
        let resize = match (&hf.size, hf.do_resize) {
            (
                Some(HfSize::Map {
                    shortest_edge: Some(s),
                    ..
                }),
                true,
            )
            | (Some(HfSize::Int(s)), true) => {
                if hf.do_center_crop {
                    Resize::ShortSideCrop {
                        short_side: *s,
                        crop_h,
                        crop_w,
                    }
                } else {
                    Resize::ShortSideCrop {
                        short_side: *s,
                        crop_h: 0,
                        crop_w: 0,
                    }
                }
            }
            (
                Some(HfSize::Map {
                    height: Some(h),
                    width: Some(w),
                    ..
                }),
                true,
            ) => Resize::Exact { h: *h, w: *w },
            (None, true) => fallback.resize.clone(),
            (Some(_), true) => return Err(bad("size needs shortest_edge or height and width")),
            (_, false) => {
                return Err(bad(
                    "do_resize = false is not supported: inputs must have one size per batch",
                ))
            }
        };
        let (mean, std) = if hf.do_normalize {
            (
                hf.image_mean.unwrap_or(fallback.mean),
                hf.image_std.unwrap_or(fallback.std),
            )
        } else {
            ([0.0; 3], [1.0; 3])
        };
        Ok(Self { resize, mean, std })
    }

    /// The output size for an `h × w` image.
    pub fn output_size(&self, h: usize, w: usize) -> (usize, usize) {
        match self.resize {
            Resize::Exact { h, w } => (h, w),
            Resize::ShortSideCrop {
                short_side,
                crop_h,
                crop_w,
            } => {
                let (rh, rw) = short_side_size(h, w, short_side);
                if crop_h == 0 {
                    (rh, rw)
                } else {
                    (crop_h, crop_w)
                }
            }
        }
    }

    /// One RGB image `(H, W, 3)` u8, row-major, to a normalised `(3, H', W')` f32 tensor.
    pub fn apply(&self, rgb: &[u8], h: usize, w: usize, device: &Device) -> Result<Tensor> {
        if rgb.len() != h * w * 3 {
            candle_core::bail!("image buffer of {} bytes is not {h}x{w}x3", rgb.len());
        }
        let x = Tensor::from_slice(rgb, (h, w, 3), device)?
            .to_dtype(candle_core::DType::F32)?
            .permute((2, 0, 1))?
            .contiguous()?;
        let x = match self.resize {
            Resize::Exact { h: oh, w: ow } => interp::resize(&x, oh, ow, Filter::BicubicAntialias)?,
            Resize::ShortSideCrop {
                short_side,
                crop_h,
                crop_w,
            } => {
                let (rh, rw) = short_side_size(h, w, short_side);
                let x = interp::resize(&x, rh, rw, Filter::BicubicAntialias)?;
                if crop_h == 0 {
                    x
                } else {
                    center_crop(&x, crop_h, crop_w)?
                }
            }
        };
        // Pillow hands back 8-bit pixels: clamp the bicubic overshoot to [0, 255] first.
        let x = (x.clamp(0f32, 255f32)? / 255.0)?;
        let mean = Tensor::from_slice(&self.mean, (3, 1, 1), device)?;
        let std = Tensor::from_slice(&self.std, (3, 1, 1), device)?;
        x.broadcast_sub(&mean)?.broadcast_div(&std)
    }

    /// A batch `(B, 3, H', W')` from RGB images `(pixels, height, width)` of any sizes; each must
    /// come out at the same size.
    pub fn apply_batch(&self, images: &[(&[u8], usize, usize)], device: &Device) -> Result<Tensor> {
        let mut out = Vec::with_capacity(images.len());
        let mut size = None;
        for &(data, h, w) in images {
            let t = self.apply(data, h, w, device)?;
            let s = (t.dim(1)?, t.dim(2)?);
            if *size.get_or_insert(s) != s {
                candle_core::bail!(
                    "images give different input sizes ({:?} and {s:?}) under this preprocessing: \
                     use a fixed --size",
                    size.unwrap()
                );
            }
            out.push(t);
        }
        Tensor::stack(&out, 0)
    }
}

/// transformers' `get_resize_output_image_size(shortest_edge)`: the short side becomes `s`, the
/// long side `int(s · long / short)`.
fn short_side_size(h: usize, w: usize, s: usize) -> (usize, usize) {
    if h <= w {
        (s, (s as f64 * w as f64 / h as f64) as usize)
    } else {
        ((s as f64 * h as f64 / w as f64) as usize, s)
    }
}

/// Centre crop of `(C, H, W)` as transformers computes the offsets: `(H - h) / 2` rounded down.
fn center_crop(x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (_, ih, iw) = x.dims3()?;
    if h > ih || w > iw {
        candle_core::bail!("crop {h}x{w} larger than the resized image {ih}x{iw}");
    }
    let top = (ih - h) / 2;
    let left = (iw - w) / 2;
    x.narrow(1, top, h)?.narrow(2, left, w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_side_and_crop_sizes() {
        let p = Preprocess::dinov2_default();
        assert_eq!(short_side_size(480, 640, 256), (256, 341));
        assert_eq!(p.output_size(480, 640), (224, 224));
        let exact = Preprocess {
            resize: Resize::Exact { h: 64, w: 96 },
            ..Preprocess::clip_default()
        };
        assert_eq!(exact.output_size(10, 10), (64, 96));
    }

    #[test]
    fn reads_the_hub_preprocessor_configs() {
        let dir = std::env::temp_dir().join(format!("storm-pre-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // facebook/dinov2-base's file: BitImageProcessor, shortest_edge 256, crop 224, ImageNet.
        std::fs::write(
            dir.join("preprocessor_config.json"),
            r#"{"crop_size": {"height": 224, "width": 224}, "do_center_crop": true, "do_normalize": true,
               "do_rescale": true, "do_resize": true, "image_mean": [0.485, 0.456, 0.406],
               "image_processor_type": "BitImageProcessor", "image_std": [0.229, 0.224, 0.225],
               "resample": 3, "rescale_factor": 0.00392156862745098, "size": {"shortest_edge": 256}}"#,
        )
        .unwrap();
        let p = Preprocess::from_checkpoint(&dir, Preprocess::clip_default()).unwrap();
        assert_eq!(p, Preprocess::dinov2_default());
        // openai/clip-vit-base-patch16's: crop_size and size as plain integers.
        std::fs::write(
            dir.join("preprocessor_config.json"),
            r#"{"crop_size": 224, "do_center_crop": true, "do_normalize": true, "do_resize": true,
               "image_mean": [0.48145466, 0.4578275, 0.40821073], "image_std": [0.26862954, 0.26130258, 0.27577711],
               "resample": 3, "size": 224}"#,
        )
        .unwrap();
        let p = Preprocess::from_checkpoint(&dir, Preprocess::dinov2_default()).unwrap();
        assert_eq!(p, Preprocess::clip_default());
        // Absent: the fallback.
        std::fs::remove_file(dir.join("preprocessor_config.json")).unwrap();
        assert_eq!(
            Preprocess::from_checkpoint(&dir, Preprocess::clip_default()).unwrap(),
            Preprocess::clip_default()
        );
        std::fs::write(dir.join("preprocessor_config.json"), "{not json").unwrap();
        let err = Preprocess::from_checkpoint(&dir, Preprocess::clip_default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("preprocessor_config.json"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn constant_image_normalises_to_constant() {
        let p = Preprocess::dinov2_default();
        let img = vec![128u8; 300 * 400 * 3];
        let t = p.apply(&img, 300, 400, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 224, 224]);
        let v: Vec<Vec<Vec<f32>>> = t.to_vec3().unwrap();
        for (c, plane) in v.iter().enumerate() {
            let want = (128.0 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            for row in plane {
                for &x in row {
                    assert!((x - want).abs() < 1e-4, "{x} vs {want}");
                }
            }
        }
    }
}
