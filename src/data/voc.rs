//! PASCAL VOC 2012 segmentation: `JPEGImages/<id>.jpg`, `SegmentationObject/<id>.png` and
//! `SegmentationClass/<id>.png`, palette PNGs whose **indices** are the labels (instance number or
//! class index, 0 = background, 255 = void border), listed by `ImageSets/Segmentation/<split>.txt`.
//!
//! As OCLF's `VOCInstanceMasksToDenseMasks` (docs/stage1.md#datasets): one object per instance
//! index, its class read from the class PNG, and void pixels (255 in either PNG) as the ignore mask
//! that every metric leaves out.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use super::image;
use super::{check_index, DataError, ImageRecord, Mask};

/// VOC's class names by index (0 = background).
pub const VOC_CLASSES: [&str; 21] = [
    "background",
    "aeroplane",
    "bicycle",
    "bird",
    "boat",
    "bottle",
    "bus",
    "car",
    "cat",
    "chair",
    "cow",
    "diningtable",
    "dog",
    "horse",
    "motorbike",
    "person",
    "pottedplant",
    "sheep",
    "sofa",
    "train",
    "tvmonitor",
];

const VOID: u8 = 255;

#[derive(Debug, Clone)]
pub struct VocDataset {
    root: PathBuf,
    ids: Vec<String>,
}

impl VocDataset {
    /// Open a VOC root with the image ids of `list` (default `ImageSets/Segmentation/val.txt`, the
    /// 1,449-image split of the paper's evaluation; one id per line).
    pub fn open(root: &Path, list: Option<&Path>) -> Result<Self, DataError> {
        let list = list
            .map(Path::to_path_buf)
            .unwrap_or_else(|| root.join("ImageSets/Segmentation/val.txt"));
        let text = std::fs::read_to_string(&list).map_err(|e| DataError::io(&list, e))?;
        let ids: Vec<String> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(str::to_string)
            .collect();
        if ids.is_empty() {
            return Err(DataError::invalid(&list, "no image ids in this list"));
        }
        Ok(Self {
            root: root.to_path_buf(),
            ids,
        })
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    pub fn ids(&self) -> &[String] {
        &self.ids
    }

    /// Image `index` with one object per instance index (ascending), classes from the class PNG.
    pub fn record(&self, index: usize) -> Result<ImageRecord, DataError> {
        check_index(index, self.len())?;
        let id = &self.ids[index];
        let image = image::load(&self.root.join("JPEGImages").join(format!("{id}.jpg")))?;
        let obj_path = self
            .root
            .join("SegmentationObject")
            .join(format!("{id}.png"));
        let cls_path = self
            .root
            .join("SegmentationClass")
            .join(format!("{id}.png"));
        let (oh, ow, obj) = read_palette_indices(&obj_path)?;
        let (ch, cw, cls) = read_palette_indices(&cls_path)?;
        for (p, (h, w)) in [(&obj_path, (oh, ow)), (&cls_path, (ch, cw))] {
            if (h, w) != (image.height, image.width) {
                return Err(DataError::invalid(
                    p,
                    format!(
                        "label map is {h}x{w} but the image is {}x{}",
                        image.height, image.width
                    ),
                ));
            }
        }
        let (h, w) = (oh, ow);
        let ignore = Mask {
            height: h,
            width: w,
            data: obj
                .iter()
                .zip(&cls)
                .map(|(&o, &c)| (o == VOID || c == VOID) as u8)
                .collect(),
        };
        let mut present = [false; 256];
        for &o in &obj {
            present[o as usize] = true;
        }
        let mut masks = Vec::new();
        let mut class_ids = Vec::new();
        let mut names = Vec::new();
        for inst in (1..VOID as usize).filter(|&v| present[v]) {
            let inst = inst as u8;
            // The class of an instance is the most frequent real class under it; VOC's two maps
            // agree pixel for pixel, so this only matters for hand-edited files.
            let mut votes = [0usize; 256];
            for (&o, &c) in obj.iter().zip(&cls) {
                if o == inst && c != VOID && c != 0 {
                    votes[c as usize] += 1;
                }
            }
            let (class, n) = votes
                .iter()
                .enumerate()
                .max_by_key(|&(c, &n)| (n, std::cmp::Reverse(c)))
                .expect("256 entries");
            if *n == 0 {
                return Err(DataError::invalid(
                    &cls_path,
                    format!("instance {inst} of {obj_path:?} has no class here"),
                ));
            }
            let name = VOC_CLASSES.get(class).ok_or_else(|| {
                DataError::invalid(
                    &cls_path,
                    format!("class index {class} is not a VOC class (1..=20)"),
                )
            })?;
            masks.push(Mask {
                height: h,
                width: w,
                data: obj.iter().map(|&o| (o == inst) as u8).collect(),
            });
            class_ids.push(class as u32);
            names.push(name.to_string());
        }
        Ok(ImageRecord {
            id: id.clone(),
            image,
            masks,
            class_ids,
            names,
            ignore,
        })
    }
}

/// The raw sample values of a palette (or greyscale) PNG of bit depth ≤ 8: the label indices, not the
/// colours the palette maps them to (which `image` would return).
pub fn read_palette_indices(path: &Path) -> Result<(usize, usize, Vec<u8>), DataError> {
    let bad = |m: String| DataError::invalid(path, m);
    let f = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut dec = png::Decoder::new(BufReader::new(f));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info().map_err(|e| bad(format!("PNG: {e}")))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("PNG too large".into()))?;
    let mut buf = vec![0u8; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("PNG: {e}")))?;
    if !matches!(
        info.color_type,
        png::ColorType::Indexed | png::ColorType::Grayscale
    ) {
        return Err(bad(format!(
            "expected a palette PNG of label indices, got {:?}",
            info.color_type
        )));
    }
    let bits = info.bit_depth as usize;
    if bits > 8 {
        return Err(bad(format!("{bits}-bit labels; VOC label maps are 8-bit")));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let mut out = Vec::with_capacity(w * h);
    for row in buf[..info.buffer_size()].chunks_exact(info.line_size) {
        // Sub-byte depths pack pixels from the most significant bits.
        for x in 0..w {
            let bit = x * bits;
            let byte = row[bit / 8];
            let shift = 8 - bits - bit % 8;
            out.push((byte >> shift) & ((1u16 << bits) - 1) as u8);
        }
    }
    Ok((h, w, out))
}
