//! Level 1: datasets and their on-disk formats. Nothing here knows the models.
//!
//! Every image dataset reader yields [`ImageRecord`]s: the RGB image, one binary mask per object at
//! the image's resolution, the objects' class ids and names, and an ignore mask (COCO crowd regions,
//! VOC void) that evaluation must leave out. [`Dataset`] puts the readers behind one type:
//!
//! ```no_run
//! use storm::data::{Dataset, Format};
//! let ds = Dataset::open(Format::Coco, "data/coco".as_ref(), None)?;
//! for i in 0..ds.len() {
//!     let rec = ds.record(i)?;
//!     println!("{}: {} objects", rec.id, rec.masks.len());
//! }
//! # Ok::<(), storm::data::DataError>(())
//! ```

pub mod coco;
pub mod episodes;
pub mod feature_cache;
pub mod frames;
pub mod image;
pub mod lerobot;
pub mod nouns_select;
pub mod npy;
pub mod rle;
pub mod synth;
pub mod vgcoco;
pub mod voc;
pub mod windows;

use std::path::{Path, PathBuf};

use self::image::{ImageError, RgbImage};

/// The name CTRL-O gives a slot with no object, and that VG-COCO shards give an instance no slot is
/// bound to; [`nouns_select`] never conditions on it.
pub const FREE_NAME: &str = "other";

/// A binary mask, row-major `height × width`, values 0 or 1.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Mask {
    pub height: usize,
    pub width: usize,
    pub data: Vec<u8>,
}

impl Mask {
    pub fn zeros(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            data: vec![0; height * width],
        }
    }

    /// Number of set pixels.
    pub fn area(&self) -> usize {
        self.data.iter().filter(|&&v| v != 0).count()
    }

    pub fn get(&self, y: usize, x: usize) -> u8 {
        self.data[y * self.width + x]
    }
}

/// One image and its objects, at the image's own resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageRecord {
    /// COCO: the image id; VG-COCO: the sample key; VOC: the image name.
    pub id: String,
    pub image: RgbImage,
    /// One mask per object (crowd regions excluded); masks may overlap.
    pub masks: Vec<Mask>,
    /// Per object: COCO category id, VG-COCO `instance_category`, VOC class index (1..=20).
    pub class_ids: Vec<u32>,
    /// Per object: its noun ("red cube", "person"); [`FREE_NAME`] where a VG-COCO instance has none.
    pub names: Vec<String>,
    /// Pixels to leave out of evaluation (1): COCO crowd regions, VOC void (255). All zero if none.
    pub ignore: Mask,
}

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("malformed JSON in {path}: {message}")]
    Json { path: PathBuf, message: String },
    #[error("{path}: annotation {id}: {message}")]
    Annotation {
        path: PathBuf,
        id: u64,
        message: String,
    },
    #[error("{path}: member {member}: {message}")]
    Member {
        path: PathBuf,
        member: String,
        message: String,
    },
    #[error("{path}: truncated or corrupt tar at byte {offset}: {message}")]
    Tar {
        path: PathBuf,
        offset: u64,
        message: String,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("record index {index} out of range: the dataset has {len} images")]
    Index { index: usize, len: usize },
    #[error(transparent)]
    Image(#[from] ImageError),
}

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// The on-disk formats that hold images with instance masks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// COCO instances JSON + image folder.
    Coco,
    /// Webdataset tar shards in CTRL-O's VG-COCO layout.
    VgCoco,
    /// PASCAL VOC 2012 segmentation layout.
    Voc,
}

/// An opened image dataset of any [`Format`].
pub enum Dataset {
    Coco(coco::CocoDataset),
    VgCoco(vgcoco::VgCocoDataset),
    Voc(voc::VocDataset),
}

impl Dataset {
    /// Open `root` in `format`. `ann` is the COCO annotation file or the VOC image-set list (each
    /// has a default under `root`, see [`coco::CocoDataset::open_root`], [`voc::VocDataset::open`]);
    /// VG-COCO takes none.
    pub fn open(format: Format, root: &Path, ann: Option<&Path>) -> Result<Self, DataError> {
        // Said first: otherwise a mistyped folder reads as "no annotation file" inside it.
        if !root.exists() {
            return Err(DataError::invalid(root, "no such file or folder"));
        }
        Ok(match format {
            Format::Coco => Self::Coco(coco::CocoDataset::open_root(root, ann)?),
            Format::VgCoco => {
                if let Some(a) = ann {
                    return Err(DataError::invalid(
                        a,
                        "VG-COCO shards carry their own annotations; drop --ann",
                    ));
                }
                Self::VgCoco(vgcoco::VgCocoDataset::open(root)?)
            }
            Format::Voc => Self::Voc(voc::VocDataset::open(root, ann)?),
        })
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        match self {
            Self::Coco(d) => d.len(),
            Self::VgCoco(d) => d.len(),
            Self::Voc(d) => d.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Decode image `index` (0-based, in the dataset's own order) with its objects.
    pub fn record(&self, index: usize) -> Result<ImageRecord, DataError> {
        match self {
            Self::Coco(d) => d.record(index),
            Self::VgCoco(d) => d.record(index),
            Self::Voc(d) => d.record(index),
        }
    }

    /// All records in order.
    pub fn iter(&self) -> impl Iterator<Item = Result<ImageRecord, DataError>> + '_ {
        (0..self.len()).map(|i| self.record(i))
    }
}

pub(crate) fn check_index(index: usize, len: usize) -> Result<(), DataError> {
    if index >= len {
        return Err(DataError::Index { index, len });
    }
    Ok(())
}
