//! Object discovery with a trained STORM module (paper §IV-A, Table I): run the module over a
//! dataset, score its masks with the OCLF metric engine, and draw overlays.
//!
//! Protocol (OCLF `metrics_coco_ccrop.yaml` / `metrics_voc2012_masks_ccrop.yaml`,
//! docs/stage1.md#resolution): the image is resized (short side) to the module's input size and
//! centre-cropped; the GT masks are resized with nearest-exact so that their short side is 320 and
//! centre-cropped to 320 × 320; the soft masks `(K, g, g)` are upsampled bilinearly to that size
//! inside the metric. `Protocol::Full` instead squashes the image to the input size and scores at
//! the GT's original resolution. Masks are the decoder's alpha masks by default (what DINOSAUR and
//! CTRL-O report); the slot-attention masks are selectable. Slots are conditioned on the image's
//! nouns where the dataset names its objects (CTRL-O's selection, seeded), unconditioned otherwise.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use super::masks::{GtMasks, SoftMasks, Upsampler};
use super::metrics::{MetricAccumulator, MetricConfig};
use crate::backbones::preprocess::{Preprocess, Resize};
use crate::data::image::RgbImage;
use crate::data::nouns_select::select_nouns;
use crate::data::{ImageRecord, Mask};
use crate::nn::interp::{self, nearest_exact_indices, Filter};
use crate::pipeline::{FrozenModels, Result};
use crate::slots::{noun_rng, SlotInit, SlotOutput, StormModule};
use crate::util::rng::Rng;

mod run;
pub use run::{
    run, Discoverer, DiscoveryError, DiscoveryReport, EpisodesEntry, EpisodesReport, Method,
    MethodEntry, ProtocolEntry, RunOptions, Source,
};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MaskSource {
    /// The decoder's alpha masks (DINOSAUR / CTRL-O reporting).
    #[default]
    Decoder,
    /// The last slot-attention iteration's masks `m_k`.
    SlotAttention,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// Centre crops: image short side → input size + crop; GT short side → `gt_size` + crop.
    #[default]
    CenterCrop,
    /// Image squashed to the input size; GT at its original resolution.
    Full,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiscoveryConfig {
    pub masks: MaskSource,
    pub protocol: Protocol,
    /// GT side for the centre-crop protocol (OCLF: 320).
    pub gt_size: usize,
    /// Condition slots on the image's nouns when it has any.
    pub condition: bool,
    /// Seed of the noun sampling (images with more nouns than slots).
    pub seed: u64,
    #[serde(skip)]
    pub metric: MetricConfig,
}

impl Default for DiscoveryConfig {
    fn default() -> Self {
        Self {
            masks: MaskSource::Decoder,
            protocol: Protocol::CenterCrop,
            gt_size: 320,
            condition: true,
            seed: 0,
            metric: MetricConfig::default(),
        }
    }
}

impl DiscoveryConfig {
    /// The paper's Table I protocol (§IV-A): "masks are extracted from the attention maps within
    /// the Slot-Attention module and resized to the original image dimensions".
    pub fn paper() -> Self {
        Self {
            masks: MaskSource::SlotAttention,
            protocol: Protocol::Full,
            ..Self::default()
        }
    }

    /// One sentence naming the protocol, for the tables that report it.
    pub fn describe(&self) -> String {
        let masks = match self.masks {
            MaskSource::Decoder => "the decoder's alpha masks",
            MaskSource::SlotAttention => "the slot-attention maps (last iteration)",
        };
        let grid = match self.protocol {
            Protocol::CenterCrop => format!(
                "image resized (short side) and centre-cropped to the module's input; GT resized \
                 (short side, nearest-exact) and centre-cropped to {0} x {0}; masks upsampled \
                 bilinearly to it (OCLF's protocol)",
                self.gt_size
            ),
            Protocol::Full => "image resized to the module's input; masks upsampled bilinearly \
                 to each image's original size and scored against the GT there"
                .to_string(),
        };
        let paper = (self.masks, self.protocol) == (MaskSource::SlotAttention, Protocol::Full);
        format!(
            "Protocol: masks = {masks}; {grid}{}.",
            if paper {
                " (the paper's Table I protocol)"
            } else {
                ""
            }
        )
    }
}

/// One image's ground truth on the evaluation grid.
#[derive(Debug, Clone, PartialEq)]
pub struct GtImage {
    pub height: usize,
    pub width: usize,
    /// `(C, H, W)` 0/1.
    pub instances: Vec<u8>,
    pub classes: Vec<i64>,
    /// `(H, W)` 1 = not scored.
    pub ignore: Vec<u8>,
}

/// Resize a label mask with nearest-exact to `(out_h, out_w)`, then keep the centred `crop`
/// window (`crop = (h, w)`).
fn resize_crop_mask(m: &Mask, out: (usize, usize), crop: (usize, usize)) -> Vec<u8> {
    let rows = nearest_exact_indices(m.height, out.0);
    let cols = nearest_exact_indices(m.width, out.1);
    let top = (out.0 - crop.0) / 2;
    let left = (out.1 - crop.1) / 2;
    let mut v = Vec::with_capacity(crop.0 * crop.1);
    for &r in &rows[top..top + crop.0] {
        for &c in &cols[left..left + crop.1] {
            v.push(m.data[r * m.width + c]);
        }
    }
    v
}

/// The short-side resize size, as transformers and torchvision compute it.
fn short_side(h: usize, w: usize, s: usize) -> (usize, usize) {
    if h <= w {
        (s, (s as f64 * w as f64 / h as f64) as usize)
    } else {
        ((s as f64 * h as f64 / w as f64) as usize, s)
    }
}

/// The GT of `rec` on the protocol's grid.
pub fn gt_image(rec: &ImageRecord, protocol: Protocol, gt_size: usize) -> GtImage {
    let (h, w) = (rec.image.height, rec.image.width);
    let (out, crop) = match protocol {
        Protocol::CenterCrop => (short_side(h, w, gt_size), (gt_size, gt_size)),
        Protocol::Full => ((h, w), (h, w)),
    };
    let mut instances = Vec::with_capacity(rec.masks.len() * crop.0 * crop.1);
    for m in &rec.masks {
        instances.extend(resize_crop_mask(m, out, crop));
    }
    GtImage {
        height: crop.0,
        width: crop.1,
        instances,
        classes: rec.class_ids.iter().map(|&c| c as i64).collect(),
        ignore: resize_crop_mask(&rec.ignore, out, crop),
    }
}

/// The module's input preprocessing under `protocol`.
pub fn input_preprocess(
    models: &FrozenModels,
    protocol: Protocol,
    image_size: usize,
) -> Preprocess {
    match protocol {
        Protocol::CenterCrop => models.dinov2_pre.clone(),
        Protocol::Full => Preprocess {
            resize: Resize::Exact {
                h: image_size,
                w: image_size,
            },
            ..models.dinov2_pre.clone()
        },
    }
}

/// Slot initialisation for `records`: the nouns CTRL-O would select (seeded per image index),
/// and the GT instance each conditioned slot is bound to (CTRL-O's `selected_indices`).
pub fn conditioning(
    models: &FrozenModels,
    records: &[&ImageRecord],
    k: usize,
    condition: bool,
    seed: u64,
    first_index: usize,
    device: &Device,
) -> Result<(SlotInit, Vec<Vec<i64>>)> {
    let mut nouns = Vec::with_capacity(records.len());
    let mut selected = Vec::with_capacity(records.len());
    for (i, rec) in records.iter().enumerate() {
        let mut rng = noun_rng(seed, (first_index + i) as u64);
        let sel = select_nouns(&rec.names, if condition { k } else { 0 }, &mut rng);
        let mut s = sel.selected_indices();
        s.resize(k, -1);
        selected.push(s);
        nouns.push(sel.names);
    }
    let init = models.noun_init(&nouns, k, device)?;
    Ok((init, selected))
}

/// The chosen masks of `out` as `(B, K, g_h, g_w)` f32 values.
pub fn soft_masks(
    out: &SlotOutput,
    source: MaskSource,
    grid: (usize, usize),
) -> Result<(Vec<f32>, Vec<usize>)> {
    let m = match source {
        MaskSource::Decoder => &out.decoder_masks,
        MaskSource::SlotAttention => &out.attn_masks,
    };
    let (b, k, _) = m.dims3()?;
    Ok((
        m.flatten_all()?.to_vec1::<f32>()?,
        vec![b, k, grid.0, grid.1],
    ))
}

/// Score one batch: `features` `(B, N, F)` of `records`' images (under the protocol's input
/// preprocessing). Returns the soft masks for overlays.
#[allow(clippy::too_many_arguments)]
pub fn score_batch(
    module: &StormModule,
    models: &FrozenModels,
    features: &Tensor,
    records: &[&ImageRecord],
    first_index: usize,
    cfg: &DiscoveryConfig,
    acc: &mut MetricAccumulator,
    device: &Device,
) -> Result<(Vec<f32>, Vec<usize>)> {
    let k = module.cfg.num_slots;
    let (init, selected) = conditioning(
        models,
        records,
        k,
        cfg.condition,
        cfg.seed,
        first_index,
        device,
    )?;
    let (data, shape) = predict_masks(module, models, features, &init, cfg)?;
    let selected = cfg.condition.then_some(selected.as_slice());
    score_masks(&data, &shape, records, selected, cfg, acc)?;
    Ok((data, shape))
}

/// The module's soft masks `(B, K, g_h, g_w)` on `features` with slots initialised by `init`.
pub fn predict_masks(
    module: &StormModule,
    models: &FrozenModels,
    features: &Tensor,
    init: &SlotInit,
    cfg: &DiscoveryConfig,
) -> Result<(Vec<f32>, Vec<usize>)> {
    let mut noise = Rng::stream(cfg.seed, "discovery-noise");
    let out = module.forward(features, init, &mut noise)?;
    soft_masks(&out, cfg.masks, models.grid)
}

/// Score soft masks `data` of `shape` `(B, K, g_h, g_w)` against `records`' ground truth.
/// `selected[i][k]` is the GT instance slot k of image i was conditioned on (-1: none), for
/// binding hits; `None` scores without them.
pub fn score_masks(
    data: &[f32],
    shape: &[usize],
    records: &[&ImageRecord],
    selected: Option<&[Vec<i64>]>,
    cfg: &DiscoveryConfig,
    acc: &mut MetricAccumulator,
) -> Result<()> {
    let per = shape[1] * shape[2] * shape[3];
    // GT sizes differ between images under the full protocol, so each image is its own batch;
    // the accumulator's result does not depend on how images are batched.
    for (i, rec) in records.iter().enumerate() {
        let gt = gt_image(rec, cfg.protocol, cfg.gt_size);
        let c = gt.classes.len();
        let masks = SoftMasks::new(
            "pred_masks",
            &data[i * per..(i + 1) * per],
            &[1, shape[1], shape[2], shape[3]],
        )?;
        let ignore_shape = [1, 1, gt.height, gt.width];
        let g = GtMasks::new(
            &gt.instances,
            &[1, c, gt.height, gt.width],
            &gt.classes,
            &[1, c],
            Some((&gt.ignore, &ignore_shape)),
        )?;
        let g = match selected {
            Some(sel) => g.with_selected(&sel[i], &[1, sel[i].len()])?,
            None => g,
        };
        acc.update(&masks, &g)?;
    }
    Ok(())
}

/// Lower case, `_` as a space: body names (`coffee_machine`) and nouns compare as words.
fn normalise(s: &str) -> String {
    s.trim().to_lowercase().replace('_', " ")
}

/// Bind each noun to the GT instance it names (index into `names`, -1 if none): the same words,
/// or else the same head word (the last: "red bin" names "bin", "black bowl" names LIBERO's
/// "akita black bowl"). An instance is bound to one noun at most, the first that names it.
pub fn bind_nouns(nouns: &[String], names: &[String]) -> Vec<i64> {
    let head = |s: &str| s.rsplit(' ').next().unwrap_or("").to_string();
    let names: Vec<String> = names.iter().map(|n| normalise(n)).collect();
    let heads: Vec<String> = names.iter().map(|n| head(n)).collect();
    let mut taken = vec![false; names.len()];
    nouns
        .iter()
        .map(|noun| {
            let noun = normalise(noun);
            let h = head(&noun);
            let hit = (0..names.len())
                .find(|&j| !taken[j] && names[j] == noun)
                .or_else(|| (0..names.len()).find(|&j| !taken[j] && heads[j] == h));
            match hit {
                Some(j) => {
                    taken[j] = true;
                    j as i64
                }
                None => -1,
            }
        })
        .collect()
}

pub(crate) const PALETTE: [[u8; 3]; 12] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
    [210, 245, 60],
    [250, 190, 212],
    [0, 128, 128],
    [170, 110, 40],
];

/// What an overlay's legend says about each slot: the noun it was conditioned on (`None`: a free
/// slot) and the GT instance it is bound to.
#[derive(Debug, Clone, PartialEq)]
pub struct SlotLegend {
    pub nouns: Vec<Option<String>>,
    pub bound: Vec<Option<usize>>,
}

/// The legend of image `index` of a discovery run: the selection [`conditioning`] makes for it
/// (the same seeded stream, so the nouns shown are the ones the slots got).
pub fn slot_legend(rec: &ImageRecord, k: usize, cfg: &DiscoveryConfig, index: usize) -> SlotLegend {
    let mut rng = noun_rng(cfg.seed, index as u64);
    let sel = select_nouns(&rec.names, if cfg.condition { k } else { 0 }, &mut rng);
    SlotLegend {
        nouns: (0..k).map(|j| sel.names.get(j).cloned()).collect(),
        bound: (0..k).map(|j| sel.instances.get(j).copied()).collect(),
    }
}

/// Three panels of `size`² — the image (short-side resize + centre crop), its GT instances, the
/// argmax slot of each pixel — with titles above and a legend below: one line per slot with its
/// colour and noun. A GT instance takes the colour of the slot bound to it, so a conditioned
/// slot and its object match; unbound instances are grey.
#[allow(clippy::too_many_arguments)]
pub fn overlay(
    image: &RgbImage,
    gt: &[Mask],
    legend: &SlotLegend,
    masks: &[f32],
    k: usize,
    grid: (usize, usize),
    size: usize,
    device: &Device,
) -> Result<RgbImage> {
    use crate::util::font::{draw_text, GLYPH_H};
    let (rh, rw) = short_side(image.height, image.width, size);
    let x = Tensor::from_slice(&image.data, (image.height, image.width, 3), device)?
        .to_dtype(DType::F32)?
        .permute((2, 0, 1))?
        .contiguous()?;
    let x = interp::resize(&x, rh, rw, Filter::BicubicAntialias)?;
    let (oy, ox) = ((rh - size) / 2, (rw - size) / 2);
    let x = x.narrow(1, oy, size)?.narrow(2, ox, size)?;
    let px: Vec<f32> = x
        .clamp(0f32, 255f32)?
        .permute((1, 2, 0))?
        .flatten_all()?
        .to_vec1()?;
    let mut labels = vec![0u16; size * size];
    Upsampler::new().argmax(masks, k, grid, (size, size), &mut labels);
    // GT instance of each output pixel: nearest source pixel of the same resize + crop; the
    // last mask wins overlaps.
    let gt_colour = |i: usize| {
        legend
            .bound
            .iter()
            .position(|b| *b == Some(i))
            .map_or([150, 150, 150], |j| PALETTE[j % PALETTE.len()])
    };
    let gt_at = |y: usize, xq: usize| -> Option<usize> {
        let sy = ((y + oy) * image.height / rh).min(image.height - 1);
        let sx = ((xq + ox) * image.width / rw).min(image.width - 1);
        gt.iter().rposition(|m| {
            (m.height, m.width) == (image.height, image.width) && m.data[sy * m.width + sx] != 0
        })
    };
    let (title_h, line_h) = (GLYPH_H + 4, GLYPH_H + 3);
    let width = 3 * size;
    let height = title_h + size + 2 + k * line_h + 2;
    let mut data = vec![255u8; width * height * 3];
    let put = |data: &mut [u8], x: usize, y: usize, c: [f32; 3]| {
        for ch in 0..3 {
            data[(y * width + x) * 3 + ch] = c[ch].clamp(0.0, 255.0) as u8;
        }
    };
    for y in 0..size {
        for xq in 0..size {
            let p = y * size + xq;
            let v = [px[p * 3], px[p * 3 + 1], px[p * 3 + 2]];
            let mix = |col: [u8; 3]| [0, 1, 2].map(|c| 0.5 * v[c] + 0.5 * col[c] as f32);
            let row = title_h + y;
            put(&mut data, xq, row, v);
            let g = match gt_at(y, xq) {
                // Mostly colour: a half blend of, say, a purple object and a green slot colour
                // reads as grey.
                Some(i) => {
                    let col = gt_colour(i);
                    [0, 1, 2].map(|c| 0.25 * v[c] + 0.75 * col[c] as f32)
                }
                None => [0, 1, 2].map(|c| 0.35 * v[c]),
            };
            put(&mut data, size + xq, row, g);
            put(
                &mut data,
                2 * size + xq,
                row,
                mix(PALETTE[labels[p] as usize % PALETTE.len()]),
            );
        }
    }
    let dims = (width, height);
    for (i, title) in ["IMAGE", "GROUND TRUTH", "SLOTS"].iter().enumerate() {
        draw_text(&mut data, dims, (i * size + 2, 2), title, [0, 0, 0]);
    }
    for j in 0..k {
        let y = title_h + size + 2 + j * line_h;
        let col = PALETTE[j % PALETTE.len()];
        for dy in 0..GLYPH_H {
            for dx in 0..GLYPH_H {
                put(&mut data, 2 + dx, y + dy, col.map(f32::from));
            }
        }
        let text = match legend.nouns.get(j).cloned().flatten() {
            Some(noun) => format!("SLOT {j}: {noun}"),
            None => format!("SLOT {j}: FREE"),
        };
        draw_text(&mut data, dims, (GLYPH_H + 6, y), &text, [0, 0, 0]);
    }
    Ok(RgbImage {
        width,
        height,
        data,
    })
}

/// Write `overlay` PNGs as `dir/<index>-<id>.png`.
pub fn save_overlay(dir: &Path, index: usize, id: &str, img: &RgbImage) -> Result<()> {
    let safe: String = id
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    crate::data::image::save_png(&dir.join(format!("{index:05}-{safe}.png")), img)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nouns_bind_to_the_instances_they_name() {
        let strings = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let names = strings(&[
            "table",
            "robot arm",
            "coffee_machine",
            "bin",
            "bin",
            "akita black bowl",
        ]);
        let nouns = strings(&[
            "coffee machine",
            "red bin",
            "blue bin",
            "goal",
            "black bowl",
            "robot arm",
        ]);
        assert_eq!(bind_nouns(&nouns, &names), vec![2, 3, 4, -1, 5, 1]);
        assert_eq!(bind_nouns(&nouns, &[]), vec![-1; 6]);
        // "arm" alone is the robot arm's head word, but not after "robot arm" took it.
        assert_eq!(
            bind_nouns(&strings(&["robot arm", "arm"]), &names),
            vec![1, -1]
        );
    }

    #[test]
    fn gt_center_crop_geometry() {
        // A 4×8 image whose right half is an object: short side 2 → 2×4, crop 2×2 keeps the
        // middle columns 1..3 of the resized mask, i.e. source columns 2 and 4.
        let mut data = vec![0u8; 32];
        for y in 0..4 {
            for x in 4..8 {
                data[y * 8 + x] = 1;
            }
        }
        let rec = ImageRecord {
            id: "a".into(),
            image: RgbImage {
                width: 8,
                height: 4,
                data: vec![0; 96],
            },
            masks: vec![Mask {
                height: 4,
                width: 8,
                data,
            }],
            class_ids: vec![3],
            names: vec!["cube".into()],
            ignore: Mask::zeros(4, 8),
        };
        let gt = gt_image(&rec, Protocol::CenterCrop, 2);
        assert_eq!((gt.height, gt.width), (2, 2));
        assert_eq!(gt.instances, vec![0, 1, 0, 1]);
        assert_eq!(gt.classes, vec![3]);
        let full = gt_image(&rec, Protocol::Full, 2);
        assert_eq!((full.height, full.width), (4, 8));
    }
}
