//! COCO instances (`instances_*.json` + an image folder), read as pycocotools' `COCO` class does.
//!
//! Names come from the categories; each annotation's segmentation (polygons, compressed or
//! uncompressed RLE) is decoded by [`super::rle`] exactly as `annToMask`. Crowd annotations
//! (`iscrowd = 1`) are not objects: their union becomes the record's ignore mask, the regions
//! OCLF's evaluation leaves out (docs/stage1.md#datasets). Images without annotations are kept,
//! with no objects.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::image::{self, RgbImage};
use super::rle::{self, Rle};
use super::{check_index, DataError, ImageRecord, Mask};

#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct CocoImage {
    pub id: u64,
    pub file_name: String,
    pub height: usize,
    pub width: usize,
}

#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
pub struct CocoCategory {
    pub id: u64,
    pub name: String,
}

/// A segmentation as the JSON holds it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum Segmentation {
    Polygons(Vec<Vec<f64>>),
    Rle { size: [usize; 2], counts: RleCounts },
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum RleCounts {
    /// pycocotools' compressed string.
    Compressed(String),
    /// Plain run lengths (COCO uses these for crowd regions).
    Uncompressed(Vec<u64>),
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct CocoAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    #[serde(default)]
    pub iscrowd: u8,
    pub segmentation: Segmentation,
}

#[derive(Deserialize)]
struct CocoFile {
    images: Vec<CocoImage>,
    #[serde(default)]
    annotations: Vec<CocoAnnotation>,
    categories: Vec<CocoCategory>,
}

/// The objects of one image, as in [`ImageRecord`] but without the image.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    pub masks: Vec<Mask>,
    pub class_ids: Vec<u32>,
    pub names: Vec<String>,
    pub ignore: Mask,
}

/// A COCO instances file with its image folder, indexed by image.
#[derive(Debug, Clone)]
pub struct CocoDataset {
    ann_path: PathBuf,
    image_dir: PathBuf,
    images: Vec<CocoImage>,
    annotations: Vec<CocoAnnotation>,
    categories: BTreeMap<u64, String>,
    /// Image id -> position in `images`.
    image_index: BTreeMap<u64, usize>,
    /// For each image (in file order), the indices of its annotations (in file order).
    by_image: Vec<Vec<usize>>,
}

impl CocoDataset {
    /// Open `ann` (an instances JSON) with images under `image_dir/<file_name>`. Every annotation
    /// must name an existing image and category; otherwise the error names it.
    pub fn open(ann: &Path, image_dir: &Path) -> Result<Self, DataError> {
        let text = std::fs::read_to_string(ann).map_err(|e| DataError::io(ann, e))?;
        let file: CocoFile = serde_json::from_str(&text).map_err(|e| DataError::Json {
            path: ann.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut categories = BTreeMap::new();
        for c in file.categories {
            if categories.insert(c.id, c.name).is_some() {
                return Err(DataError::invalid(
                    ann,
                    format!("category id {} appears twice", c.id),
                ));
            }
        }
        let mut image_index = BTreeMap::new();
        for (i, im) in file.images.iter().enumerate() {
            if image_index.insert(im.id, i).is_some() {
                return Err(DataError::invalid(
                    ann,
                    format!("image id {} appears twice", im.id),
                ));
            }
        }
        let mut by_image = vec![Vec::new(); file.images.len()];
        for (k, a) in file.annotations.iter().enumerate() {
            let bad = |message: String| DataError::Annotation {
                path: ann.to_path_buf(),
                id: a.id,
                message,
            };
            let &i = image_index
                .get(&a.image_id)
                .ok_or_else(|| bad(format!("image_id {} is not in \"images\"", a.image_id)))?;
            if !categories.contains_key(&a.category_id) {
                return Err(bad(format!(
                    "category_id {} is not in \"categories\"",
                    a.category_id
                )));
            }
            by_image[i].push(k);
        }
        Ok(Self {
            ann_path: ann.to_path_buf(),
            image_dir: image_dir.to_path_buf(),
            images: file.images,
            annotations: file.annotations,
            categories,
            image_index,
            by_image,
        })
    }

    /// Open a COCO root. The annotation file is `ann` if given, else `root/instances.json` (the
    /// layout `storm synth` writes), else the single `root/annotations/instances_*.json`. Images are
    /// looked for in `root/<split>/` for an `instances_<split>.json` (the official layout,
    /// e.g. `val2017/`), else `root/images/`, else `root/`.
    pub fn open_root(root: &Path, ann: Option<&Path>) -> Result<Self, DataError> {
        let ann = match ann {
            Some(a) => a.to_path_buf(),
            None => default_annotation_file(root)?,
        };
        let split_dir = ann
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.strip_prefix("instances_"))
            .map(|split| root.join(split));
        let image_dir = match split_dir {
            Some(d) if d.is_dir() => d,
            _ if root.join("images").is_dir() => root.join("images"),
            _ => root.to_path_buf(),
        };
        Self::open(&ann, &image_dir)
    }

    pub fn len(&self) -> usize {
        self.images.len()
    }

    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }

    pub fn image_dir(&self) -> &Path {
        &self.image_dir
    }

    pub fn images(&self) -> &[CocoImage] {
        &self.images
    }

    pub fn annotations(&self) -> &[CocoAnnotation] {
        &self.annotations
    }

    /// The annotations of image `index`, in file order.
    pub fn annotations_of(&self, index: usize) -> impl Iterator<Item = &CocoAnnotation> + '_ {
        self.by_image[index]
            .iter()
            .map(move |&k| &self.annotations[k])
    }

    pub fn category_name(&self, id: u64) -> Option<&str> {
        self.categories.get(&id).map(String::as_str)
    }

    /// Categories by id.
    pub fn categories(&self) -> &BTreeMap<u64, String> {
        &self.categories
    }

    /// pycocotools `annToMask` of one annotation, at its image's size. An RLE whose `size` differs
    /// from the image's is an error (pycocotools would return a mask of the wrong shape).
    pub fn annotation_mask(&self, ann: &CocoAnnotation) -> Result<Mask, DataError> {
        let bad = |message: String| DataError::Annotation {
            path: self.ann_path.clone(),
            id: ann.id,
            message,
        };
        let im = self
            .image_index
            .get(&ann.image_id)
            .map(|&i| &self.images[i])
            .ok_or_else(|| bad(format!("image_id {} is not in \"images\"", ann.image_id)))?;
        let (h, w) = (im.height, im.width);
        let data = match &ann.segmentation {
            Segmentation::Polygons(polys) => {
                rle::polygons_to_mask(polys, h, w).map_err(|e| bad(e.to_string()))?
            }
            Segmentation::Rle { size, counts } => {
                if *size != [h, w] {
                    return Err(bad(format!(
                        "RLE size {size:?} differs from the image's [{h}, {w}]"
                    )));
                }
                let counts = match counts {
                    RleCounts::Compressed(s) => {
                        rle::counts_from_string(s).map_err(|e| bad(e.to_string()))?
                    }
                    RleCounts::Uncompressed(c) => c
                        .iter()
                        .map(|&v| {
                            u32::try_from(v).map_err(|_| bad(format!("RLE count {v} exceeds u32")))
                        })
                        .collect::<Result<Vec<_>, _>>()?,
                };
                rle::decode(&Rle {
                    height: h,
                    width: w,
                    counts,
                })
                .map_err(|e| bad(e.to_string()))?
            }
        };
        Ok(Mask {
            height: h,
            width: w,
            data,
        })
    }

    /// The objects of image `index` without decoding the image.
    pub fn targets(&self, index: usize) -> Result<Targets, DataError> {
        check_index(index, self.len())?;
        let im = &self.images[index];
        let mut masks = Vec::new();
        let mut class_ids = Vec::new();
        let mut names = Vec::new();
        let mut ignore = Mask::zeros(im.height, im.width);
        for ann in self.annotations_of(index) {
            let m = self.annotation_mask(ann)?;
            if ann.iscrowd != 0 {
                for (i, v) in ignore.data.iter_mut().zip(&m.data) {
                    *i |= v;
                }
                continue;
            }
            let class = u32::try_from(ann.category_id).map_err(|_| DataError::Annotation {
                path: self.ann_path.clone(),
                id: ann.id,
                message: format!("category_id {} exceeds u32", ann.category_id),
            })?;
            masks.push(m);
            class_ids.push(class);
            names.push(self.categories[&ann.category_id].clone());
        }
        Ok(Targets {
            masks,
            class_ids,
            names,
            ignore,
        })
    }

    /// The decoded image of entry `index`, which must have the size the JSON states (the masks are
    /// decoded at that size).
    pub fn image(&self, index: usize) -> Result<RgbImage, DataError> {
        check_index(index, self.len())?;
        let im = &self.images[index];
        let path = self.image_dir.join(&im.file_name);
        let image = image::load(&path)?;
        if (image.height, image.width) != (im.height, im.width) {
            return Err(DataError::invalid(
                &path,
                format!(
                    "image is {}x{} but {} says {}x{}",
                    image.height,
                    image.width,
                    self.ann_path.display(),
                    im.height,
                    im.width
                ),
            ));
        }
        Ok(image)
    }

    /// The object names of image `index` (crowd regions excluded, file order) without decoding
    /// any mask: what slot conditioning needs during training.
    pub fn names(&self, index: usize) -> Result<Vec<String>, DataError> {
        check_index(index, self.len())?;
        Ok(self
            .annotations_of(index)
            .filter(|a| a.iscrowd == 0)
            .map(|a| self.categories[&a.category_id].clone())
            .collect())
    }

    /// Image `index` with its objects. The decoded image must have the size the JSON states.
    pub fn record(&self, index: usize) -> Result<ImageRecord, DataError> {
        let Targets {
            masks,
            class_ids,
            names,
            ignore,
        } = self.targets(index)?;
        let image = self.image(index)?;
        let im = &self.images[index];
        Ok(ImageRecord {
            id: im.id.to_string(),
            image,
            masks,
            class_ids,
            names,
            ignore,
        })
    }
}

fn default_annotation_file(root: &Path) -> Result<PathBuf, DataError> {
    let direct = root.join("instances.json");
    if direct.is_file() {
        return Ok(direct);
    }
    let ann_dir = root.join("annotations");
    let mut found: Vec<PathBuf> = std::fs::read_dir(&ann_dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("instances_") && n.ends_with(".json"))
                })
                .collect()
        })
        .unwrap_or_default();
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(DataError::invalid(
            root,
            "no COCO annotation file: expected instances.json or annotations/instances_*.json \
             (or name one: `data inspect --ann`, `discover --ann`, `data.ann` in a pretrain config)",
        )),
        _ => Err(DataError::invalid(
            &ann_dir,
            format!(
                "several annotation files ({}); name one (`--ann`, or `data.ann` in a pretrain config)",
                found.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        )),
    }
}
