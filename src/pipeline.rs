//! Level 3: the STORM module together with the frozen models it runs on (paper Fig. 1a): DINOv2
//! for the features the slots decompose, dense CLIP for the semantic loss, the CLIP text tower
//! for noun embeddings — plus the preprocessing that puts both patch grids on the same crop.
//! Stage 1, stage 2 and `storm discover` all build the module through here, so an exported
//! module is always run on the backbones and input size it was trained with.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::backbones::clip::{ClipDense, ClipText, DenseMode};
use crate::backbones::dinov2::{Dinov2, PosInterp};
use crate::backbones::preprocess::{
    Preprocess, Resize, CLIP_MEAN, CLIP_STD, IMAGENET_MEAN, IMAGENET_STD,
};
use crate::backbones::tokenizer::ClipTokenizer;
use crate::backbones::{Backbone, Weights};
use crate::checkpoint::{load_varmap, varmap_tensors};
use crate::data::image::RgbImage;
use crate::nn::init::trainable;
use crate::slots::{SlotsConfig, StormModule};
use crate::util::rng::Rng;

/// What can go wrong running a STORM module on its backbones, and in the training and
/// evaluation loops built on it: each variant keeps the source's own error, which names the file
/// or tensor.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Load(#[from] crate::backbones::LoadError),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
    #[error(transparent)]
    Episodes(#[from] crate::data::episodes::EpisodeError),
    #[error(transparent)]
    Cache(#[from] crate::data::feature_cache::CacheError),
    #[error(transparent)]
    Lerobot(#[from] crate::data::lerobot::LerobotError),
    #[error(transparent)]
    Image(#[from] crate::data::image::ImageError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Config(#[from] crate::util::config::ConfigError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    /// A setting or an input that cannot work, said in a sentence naming the field.
    #[error("{0}")]
    Invalid(String),
    /// An error of a higher layer (metrics, simulators, recording) passed through a loop.
    #[error(transparent)]
    Other(Box<dyn std::error::Error + Send + Sync>),
}

impl From<String> for Error {
    fn from(s: String) -> Self {
        Error::Invalid(s)
    }
}

impl From<&str> for Error {
    fn from(s: &str) -> Self {
        Error::Invalid(s.to_string())
    }
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Other(Box::new(e))
    }
}

impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::Other(Box::new(e))
    }
}

pub type Result<T> = std::result::Result<T, Error>;

fn err(msg: impl Into<String>) -> Error {
    Error::Invalid(msg.into())
}

/// Which frozen models a STORM module runs on, and at what input size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelsConfig {
    /// DINOv2 checkpoint (directory, file or hub id).
    pub dinov2: String,
    /// CLIP checkpoint (text tower and dense patch features).
    pub clip: String,
    /// tokenizer.json or its folder (default: the CLIP checkpoint folder).
    #[serde(default)]
    pub tokenizer: Option<String>,
    /// DINOv2 input size in pixels (square; paper: 224).
    pub image_size: usize,
    #[serde(default)]
    pub dense: DenseMode,
    #[serde(default)]
    pub pos_interp: PosInterp,
    /// Images per backbone forward pass.
    #[serde(default = "default_feature_batch")]
    pub feature_batch: usize,
}

fn default_feature_batch() -> usize {
    16
}

impl ModelsConfig {
    /// The same models named so that they are found from any directory: local folders and files
    /// as absolute paths, hub ids left as ids (they resolve through the hub cache anywhere).
    pub fn portable(&self) -> Self {
        let abs = |spec: &str| -> String {
            let p = Path::new(spec);
            if p.exists() {
                p.canonicalize()
                    .map(|c| c.display().to_string())
                    .unwrap_or_else(|_| spec.to_string())
            } else {
                spec.to_string()
            }
        };
        Self {
            dinov2: abs(&self.dinov2),
            clip: abs(&self.clip),
            tokenizer: self.tokenizer.as_deref().map(abs),
            ..self.clone()
        }
    }

    /// These models with the locations a user gives instead (`--dinov2`, `--clip`,
    /// `--tokenizer`): the same checkpoints moved elsewhere, checked by their fingerprints.
    pub fn relocated(&self, o: &BackboneOverrides) -> Self {
        Self {
            dinov2: o.dinov2.clone().unwrap_or_else(|| self.dinov2.clone()),
            clip: o.clip.clone().unwrap_or_else(|| self.clip.clone()),
            tokenizer: o.tokenizer.clone().or_else(|| self.tokenizer.clone()),
            ..self.clone()
        }
    }
}

/// Where the backbones of an exported module or policy are now, when not where it was trained.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BackboneOverrides {
    pub dinov2: Option<String>,
    pub clip: Option<String>,
    pub tokenizer: Option<String>,
}

/// Content fingerprints of the backbones a module was trained on ([`Weights::fingerprint`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fingerprints {
    pub dinov2: String,
    pub clip: String,
}

/// Written next to an exported module (`module.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModuleInfo {
    pub slots: SlotsConfig,
    /// Absolute paths or hub ids ([`ModelsConfig::portable`]).
    pub models: ModelsConfig,
    /// Training steps the weights have seen.
    pub step: u64,
    /// The stage-1 objective the module was trained with; stage 2 refines it with the same one.
    /// (Absent in modules exported before 2026-12-15: the default weights apply.)
    #[serde(default)]
    pub loss: Option<crate::slots::LossConfig>,
    /// Absent in modules exported before 2026-12-15 (then nothing is checked).
    #[serde(default)]
    pub fingerprints: Option<Fingerprints>,
}

impl FrozenModels {
    /// The backbones of `info`, at their recorded location or at `overrides`; refuses weights
    /// whose content differs from what the module was trained on.
    pub fn load_for(
        info: &ModuleInfo,
        overrides: &BackboneOverrides,
        device: &Device,
    ) -> Result<Self> {
        let models = Self::load(&info.models.relocated(overrides), device)?;
        if let Some(f) = &info.fingerprints {
            for (what, want, weights) in [
                ("DINOv2", &f.dinov2, &models.dinov2_weights),
                ("CLIP", &f.clip, &models.clip_weights),
            ] {
                let got = weights.fingerprint()?;
                if &got != want {
                    return Err(err(format!(
                        "{}: this {what} checkpoint (fingerprint {got}) is not the one the module was trained on ({want}); pass the right one with --{}",
                        weights.display_path().display(),
                        what.to_lowercase()
                    )));
                }
            }
        }
        Ok(models)
    }

    /// The key of a feature cache of these models' outputs (`kind` names the cache): for each
    /// part, what changes that output and nothing else, so that caches of different outputs
    /// share nothing by accident and a cache is reused wherever its output is the same.
    pub fn cache_key(
        &self,
        cfg: &ModelsConfig,
        kind: &str,
        parts: &[CacheKeyPart],
    ) -> Result<serde_json::Value> {
        let mut key = serde_json::json!({ "kind": kind });
        for part in parts {
            match part {
                CacheKeyPart::Dinov2 => {
                    key["dinov2"] = self.dinov2_weights.fingerprint()?.into();
                    key["pos_interp"] = serde_json::to_value(cfg.pos_interp)?;
                }
                CacheKeyPart::DenseClip => {
                    key["clip"] = self.clip_weights.fingerprint()?.into();
                    key["clip_size"] = self.clip_size.into();
                    key["dense"] = serde_json::to_value(cfg.dense)?;
                }
                CacheKeyPart::ClipText => {
                    key["clip"] = self.clip_weights.fingerprint()?.into();
                    key["tokenizer"] = self.tokenizer_path.display().to_string().into();
                }
                CacheKeyPart::Field(name, value) => key[*name] = value.clone(),
            }
        }
        Ok(key)
    }

    /// The fingerprints to record with a module trained on these models.
    pub fn fingerprints(&self) -> Result<Fingerprints> {
        Ok(Fingerprints {
            dinov2: self.dinov2_weights.fingerprint()?,
            clip: self.clip_weights.fingerprint()?,
        })
    }
}

/// One part of a feature cache's key ([`FrozenModels::cache_key`]).
#[derive(Debug, Clone)]
pub enum CacheKeyPart<'a> {
    /// DINOv2's weights and position interpolation.
    Dinov2,
    /// CLIP's weights, input size and dense mode.
    DenseClip,
    /// CLIP's weights and tokenizer.
    ClipText,
    /// Anything else the cached output depends on (input size, camera, source folder, layer).
    Field(&'a str, serde_json::Value),
}

/// The frozen models of a run, loaded.
pub struct FrozenModels {
    pub dinov2: Dinov2,
    pub clip_dense: ClipDense,
    pub clip_text: ClipText,
    pub tokenizer: ClipTokenizer,
    pub dinov2_weights: Weights,
    pub clip_weights: Weights,
    pub tokenizer_path: PathBuf,
    /// DINOv2 patch grid at `image_size` (the CLIP grid is made equal).
    pub grid: (usize, usize),
    /// CLIP input size: `grid × CLIP patch`.
    pub clip_size: usize,
    pub dinov2_pre: Preprocess,
    pub clip_pre: Preprocess,
}

impl FrozenModels {
    pub fn load(m: &ModelsConfig, device: &Device) -> Result<Self> {
        let dinov2_weights = Weights::resolve(&m.dinov2)?;
        let clip_weights = Weights::resolve(&m.clip)?;
        let dinov2 = Dinov2::load(&dinov2_weights, m.pos_interp, DType::F32, device)?;
        let clip_dense = ClipDense::load(&clip_weights, m.dense, DType::F32, device)?;
        let clip_text = ClipText::load(&clip_weights, DType::F32, device)?;
        let tokenizer_path = m
            .tokenizer
            .as_ref()
            .map(PathBuf::from)
            .unwrap_or_else(|| clip_weights.dir.clone());
        let tokenizer = ClipTokenizer::load(&tokenizer_path)?;
        let grid = dinov2.patch_grid(m.image_size, m.image_size)?;
        let clip_size = grid.0 * clip_dense.vision.cfg.patch_size;
        let (dinov2_pre, clip_pre) = preprocessors(m.image_size, clip_size);
        Ok(Self {
            dinov2,
            clip_dense,
            clip_text,
            tokenizer,
            dinov2_weights,
            clip_weights,
            tokenizer_path,
            grid,
            clip_size,
            dinov2_pre,
            clip_pre,
        })
    }

    /// The widths a module on these backbones has: (F, N, E).
    pub fn widths(&self) -> (usize, usize, usize) {
        (
            self.dinov2.cfg.hidden_size,
            self.grid.0 * self.grid.1,
            self.clip_dense.vision.projection_dim,
        )
    }

    /// Fill `slots`' backbone-given widths (0 = unset); a set width that disagrees is an error.
    pub fn resolve_slots(&self, slots: &mut SlotsConfig) -> Result<()> {
        let (f, n, e) = self.widths();
        for (name, slot, want) in [
            ("feature_dim", &mut slots.feature_dim, f),
            ("num_patches", &mut slots.num_patches, n),
            ("text_dim", &mut slots.text_dim, e),
        ] {
            if *slot == 0 {
                *slot = want;
            } else if *slot != want {
                return Err(err(format!("slots.{name} = {slot} but the backbones give {want}: remove it from the config")));
            }
        }
        Ok(())
    }

    /// DINOv2 patch features `(B, N, F)` (last block, no final norm) of RGB images.
    pub fn dinov2_features(&self, images: &[&RgbImage], device: &Device) -> Result<Tensor> {
        self.dinov2_features_with(&self.dinov2_pre, images, device)
    }

    /// [`Self::dinov2_features`] under another preprocessing (e.g. a squash instead of a crop).
    pub fn dinov2_features_with(
        &self,
        pre: &Preprocess,
        images: &[&RgbImage],
        device: &Device,
    ) -> Result<Tensor> {
        dinov2_patch_features(&self.dinov2, pre, images, device)
    }

    /// Dense CLIP features `(B, N, E)` on the same crop and grid.
    pub fn clip_features(&self, images: &[&RgbImage], device: &Device) -> Result<Tensor> {
        let views: Vec<(&[u8], usize, usize)> = images
            .iter()
            .map(|im| (im.data.as_slice(), im.height, im.width))
            .collect();
        Ok(self
            .clip_dense
            .patch_features(&self.clip_pre.apply_batch(&views, device)?)?)
    }

    /// Noun-conditioned initial slots for a batch: per item its nouns (at most `k`, in slot
    /// order), embedded with this CLIP text tower ([`SlotInit::from_nouns`]).
    pub fn noun_init(
        &self,
        nouns: &[Vec<String>],
        k: usize,
        device: &Device,
    ) -> Result<crate::slots::SlotInit> {
        Ok(crate::slots::SlotInit::from_nouns(
            nouns,
            k,
            self.widths().2,
            |names| {
                self.text_embeddings(names)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))
            },
            device,
        )?)
    }

    /// Projected CLIP-text embeddings `(n, E)` of `texts`.
    pub fn text_embeddings(&self, texts: &[&str]) -> Result<Tensor> {
        Ok(self
            .clip_text
            .forward(&self.tokenizer.encode_batch(texts)?)?
            .embeds)
    }
}

/// Patch features `(B, N, F)` (last block, no final norm) of `net` on RGB images under `pre`:
/// the frozen DINOv2's and a fine-tuned one's alike.
pub fn dinov2_patch_features(
    net: &Dinov2,
    pre: &Preprocess,
    images: &[&RgbImage],
    device: &Device,
) -> Result<Tensor> {
    let views: Vec<(&[u8], usize, usize)> = images
        .iter()
        .map(|im| (im.data.as_slice(), im.height, im.width))
        .collect();
    Ok(net.patch_features(&pre.apply_batch(&views, device)?)?)
}

/// Preprocessing of the DINOv2 input (DINOSAUR's: short side to the size, centre crop, ImageNet
/// statistics) and of the CLIP input on the same crop at `clip_size` pixels (OpenAI statistics).
pub fn preprocessors(image_size: usize, clip_size: usize) -> (Preprocess, Preprocess) {
    let dino = Preprocess {
        resize: Resize::ShortSideCrop {
            short_side: image_size,
            crop_h: image_size,
            crop_w: image_size,
        },
        mean: IMAGENET_MEAN,
        std: IMAGENET_STD,
    };
    let clip = Preprocess {
        resize: Resize::ShortSideCrop {
            short_side: clip_size,
            crop_h: clip_size,
            crop_w: clip_size,
        },
        mean: CLIP_MEAN,
        std: CLIP_STD,
    };
    (dino, clip)
}

/// Save a module for stage 2 and `storm discover`: `dir/module.safetensors` + `dir/module.json`
/// (with the backbones named portably).
pub fn export_module(dir: &Path, map: &VarMap, info: &ModuleInfo) -> Result<()> {
    crate::util::fs::save_safetensors(&dir.join("module.safetensors"), &varmap_tensors(map))?;
    let info = ModuleInfo {
        models: info.models.portable(),
        ..info.clone()
    };
    let json = serde_json::to_vec_pretty(&info)?;
    crate::util::fs::atomic_write(&dir.join("module.json"), &json)?;
    Ok(())
}

/// Load a module written by [`export_module`] (a `storm pretrain` run folder).
pub fn load_module(dir: &Path, device: &Device) -> Result<(StormModule, VarMap, ModuleInfo)> {
    let info_path = dir.join("module.json");
    let text = std::fs::read_to_string(&info_path).map_err(|e| Error::File {
        path: info_path.clone(),
        message: format!("{e} (is this a `storm pretrain` run folder?)"),
    })?;
    let info: ModuleInfo = serde_json::from_str(&text).map_err(|e| Error::File {
        path: info_path.clone(),
        message: e.to_string(),
    })?;
    let map = VarMap::new();
    let module = StormModule::new(&info.slots, trainable(&map, Rng::new(0), device))?;
    let w = dir.join("module.safetensors");
    let tensors = candle_core::safetensors::load(&w, device).map_err(|e| Error::File {
        path: w.clone(),
        message: e.to_string(),
    })?;
    load_varmap(&map, &tensors, &w)?;
    Ok((module, map, info))
}
