//! Automatic mask generation as segment-anything's `SamAutomaticMaskGenerator` does it on the
//! full image (`crop_n_layers = 0`, its default), which is also what transformers'
//! `mask-generation` pipeline computes with `SamImageProcessor.generate_crop_boxes`,
//! `filter_masks` and `post_process_for_mask_generation`:
//!
//! 1. a regular grid of `points_per_side²` single-point foreground prompts, at the centres of
//!    the grid cells of the original image, run through the decoder `points_per_batch` at a time
//!    with multimask output (3 masks per point);
//! 2. the low-resolution logits upsampled to the original image (bilinear to the padded input,
//!    crop the padding, bilinear to the original size);
//! 3. masks kept when their predicted IoU exceeds `pred_iou_thresh`, then when their stability
//!    score (IoU of the masks thresholded at `mask_threshold ± stability_score_offset`) reaches
//!    `stability_score_thresh`;
//! 4. the survivors binarised at `mask_threshold`, boxed, and thinned by box non-maximum
//!    suppression at `box_nms_thresh` in order of predicted IoU;
//! 5. optionally (`min_mask_region_area > 0`), disconnected islands and holes smaller than that
//!    area removed (8-connectivity) and a second NMS that prefers unchanged masks.
//!
//! The two bilinear resizes of step 2 are composed into one pair of matrices (the crop is a row
//! selection): one matmul pair per mask instead of two, exact up to f32 rounding.

use candle_core::{Device, Result, Tensor};
use serde::{Deserialize, Serialize};

use super::{Prompts, Sam};
use crate::nn::interp;

/// The generator's settings; the defaults are `SamAutomaticMaskGenerator`'s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AmgConfig {
    /// Grid points along each side of the image (32 → 1024 prompts).
    pub points_per_side: usize,
    /// Prompts per decoder call (a memory/speed trade-off only).
    pub points_per_batch: usize,
    /// Keep masks whose predicted IoU is above this (0.88).
    pub pred_iou_thresh: f32,
    /// Keep masks whose stability score is at least this (0.95).
    pub stability_score_thresh: f32,
    /// The logit offset of the stability score (1.0).
    pub stability_score_offset: f32,
    /// Box IoU above which the lower-scored mask is suppressed (0.7).
    pub box_nms_thresh: f32,
    /// The logit threshold of a mask pixel (0.0).
    pub mask_threshold: f32,
    /// Remove islands and fill holes smaller than this many pixels; 0 = off (the default).
    pub min_mask_region_area: usize,
}

impl Default for AmgConfig {
    fn default() -> Self {
        Self {
            points_per_side: 32,
            points_per_batch: 64,
            pred_iou_thresh: 0.88,
            stability_score_thresh: 0.95,
            stability_score_offset: 1.0,
            box_nms_thresh: 0.7,
            mask_threshold: 0.0,
            min_mask_region_area: 0,
        }
    }
}

/// One generated mask at the original image size.
#[derive(Debug, Clone, PartialEq)]
pub struct GeneratedMask {
    /// Row-major `h × w` binary mask.
    pub mask: Vec<bool>,
    /// The decoder's predicted IoU.
    pub predicted_iou: f32,
    /// The stability score (before any small-region removal).
    pub stability_score: f32,
    /// `(x0, y0, x1, y1)`, inclusive pixel bounds (`batched_mask_to_box`); zeros when empty.
    pub bbox: [f32; 4],
    /// The prompt point `(x, y)` in original-image pixels.
    pub point: [f32; 2],
    /// Number of pixels in the mask.
    pub area: usize,
}

/// `build_point_grid(n)`: cell centres of an `n × n` grid of `[0, 1]²`, x varying fastest.
pub fn point_grid(n: usize) -> Vec<[f32; 2]> {
    let offset = 1.0 / (2.0 * n as f64);
    let side: Vec<f64> = (0..n)
        .map(|i| {
            if n == 1 {
                offset
            } else {
                offset + (1.0 - 2.0 * offset) * i as f64 / (n - 1) as f64
            }
        })
        .collect();
    let mut pts = Vec::with_capacity(n * n);
    for y in &side {
        for x in &side {
            pts.push([*x as f32, *y as f32]);
        }
    }
    pts
}

/// The size an `h × w` image takes when its longest side is resized to `target`
/// (`ResizeLongestSide.get_preprocess_shape`: `int(side · scale + 0.5)`).
pub fn resized_size(h: usize, w: usize, target: usize) -> (usize, usize) {
    let scale = target as f64 / h.max(w) as f64;
    (
        (h as f64 * scale + 0.5) as usize,
        (w as f64 * scale + 0.5) as usize,
    )
}

/// The `(out, low)` matrix that takes one axis of the low-resolution logits to the original
/// image: bilinear `low → padded`, keep the first `resized` rows, bilinear `resized → out`.
pub fn upsample_matrix(
    low: usize,
    padded: usize,
    resized: usize,
    out: usize,
    device: &Device,
) -> Result<Tensor> {
    let a = interp::matrix(interp::Filter::Bilinear, low, padded, device)?.narrow(0, 0, resized)?;
    let b = interp::matrix(interp::Filter::Bilinear, resized, out, device)?;
    b.matmul(&a.contiguous()?)
}

/// `calculate_stability_score` of one mask's logits: `|x > t + o| / |x > t − o|` (1 when both
/// are empty, as 0/0 never happens in segment-anything because the union is counted first).
pub fn stability_score(logits: &[f32], threshold: f32, offset: f32) -> f32 {
    let hi = threshold + offset;
    let lo = threshold - offset;
    let (mut inter, mut union) = (0usize, 0usize);
    for &v in logits {
        inter += usize::from(v > hi);
        union += usize::from(v > lo);
    }
    if union == 0 {
        // torch divides 0 by 0 → NaN, which fails every `>=` filter.
        return f32::NAN;
    }
    inter as f32 / union as f32
}

/// `batched_mask_to_box` for one row-major `h × w` mask: inclusive bounds, zeros when empty.
pub fn mask_to_box(mask: &[bool], h: usize, w: usize) -> [f32; 4] {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for y in 0..h {
        for x in 0..w {
            if mask[y * w + x] {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
    }
    if x0 == usize::MAX {
        return [0.0; 4];
    }
    [x0 as f32, y0 as f32, x1 as f32, y1 as f32]
}

fn box_iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    // torchvision's box_iou: areas (x1 − x0)(y1 − y0), no +1.
    let area = |r: &[f32; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    inter / (area(a) + area(b) - inter)
}

/// torchvision's `nms`: indices kept, in decreasing score order; a box is dropped when its IoU
/// with an already kept one is above `thresh`. Ties keep the earlier index first.
pub fn nms(boxes: &[[f32; 4]], scores: &[f32], thresh: f32) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut keep: Vec<usize> = Vec::new();
    for i in order {
        if keep
            .iter()
            .all(|&k| box_iou(&boxes[k], &boxes[i]) <= thresh)
        {
            keep.push(i);
        }
    }
    keep
}

/// Label the 8-connected components of `fg` (`h × w`); returns labels (0 = not `fg`) and sizes
/// indexed by label − 1.
fn components(fg: &[bool], h: usize, w: usize) -> (Vec<u32>, Vec<usize>) {
    let mut labels = vec![0u32; h * w];
    let mut sizes = Vec::new();
    let mut stack = Vec::new();
    for start in 0..h * w {
        if !fg[start] || labels[start] != 0 {
            continue;
        }
        let id = sizes.len() as u32 + 1;
        let mut size = 0;
        labels[start] = id;
        stack.push(start);
        while let Some(p) = stack.pop() {
            size += 1;
            let (y, x) = ((p / w) as isize, (p % w) as isize);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (ny, nx) = (y + dy, x + dx);
                    if ny < 0 || nx < 0 || ny >= h as isize || nx >= w as isize {
                        continue;
                    }
                    let q = ny as usize * w + nx as usize;
                    if fg[q] && labels[q] == 0 {
                        labels[q] = id;
                        stack.push(q);
                    }
                }
            }
        }
        sizes.push(size);
    }
    (labels, sizes)
}

/// segment-anything's `remove_small_regions`: in `holes` mode fill background components
/// smaller than `area`, else drop foreground islands smaller than `area` (keeping the largest
/// when all are small). Returns whether anything changed.
pub fn remove_small_regions(
    mask: &mut [bool],
    h: usize,
    w: usize,
    area: usize,
    holes: bool,
) -> bool {
    let working: Vec<bool> = mask.iter().map(|&m| m ^ holes).collect();
    let (labels, sizes) = components(&working, h, w);
    let small: Vec<bool> = sizes.iter().map(|&s| s < area).collect();
    if !small.iter().any(|&s| s) {
        return false;
    }
    if holes {
        for (m, &l) in mask.iter_mut().zip(&labels) {
            // Label 0 is the mask itself; small background components join it.
            *m = l == 0 || small[l as usize - 1];
        }
    } else {
        let mut keep: Vec<bool> = small.iter().map(|&s| !s).collect();
        if !keep.iter().any(|&k| k) {
            let largest = (0..sizes.len()).max_by_key(|&i| (sizes[i], usize::MAX - i));
            keep[largest.expect("some region is small, so one exists")] = true;
        }
        for (m, &l) in mask.iter_mut().zip(&labels) {
            *m = l != 0 && keep[l as usize - 1];
        }
    }
    true
}

/// Filter and binarise one batch of upsampled logits `(n, h, w)` with their IoUs and points.
pub fn filter_masks(
    logits: &[f32],
    ious: &[f32],
    points: &[[f32; 2]],
    (h, w): (usize, usize),
    cfg: &AmgConfig,
) -> Vec<GeneratedMask> {
    let mut out = Vec::new();
    for (i, (&iou, point)) in ious.iter().zip(points).enumerate() {
        if cfg.pred_iou_thresh > 0.0 && iou <= cfg.pred_iou_thresh {
            continue;
        }
        let l = &logits[i * h * w..(i + 1) * h * w];
        let stability = stability_score(l, cfg.mask_threshold, cfg.stability_score_offset);
        // NaN (no pixel above the lower threshold) fails the filter, as torch's comparison does.
        if cfg.stability_score_thresh > 0.0
            && (stability.is_nan() || stability < cfg.stability_score_thresh)
        {
            continue;
        }
        let mask: Vec<bool> = l.iter().map(|&v| v > cfg.mask_threshold).collect();
        let area = mask.iter().filter(|&&m| m).count();
        out.push(GeneratedMask {
            bbox: mask_to_box(&mask, h, w),
            mask,
            predicted_iou: iou,
            stability_score: stability,
            point: *point,
            area,
        });
    }
    out
}

/// Box NMS over generated masks by predicted IoU, then the optional small-region clean-up.
pub fn postprocess(
    masks: Vec<GeneratedMask>,
    (h, w): (usize, usize),
    cfg: &AmgConfig,
) -> Vec<GeneratedMask> {
    let boxes: Vec<[f32; 4]> = masks.iter().map(|m| m.bbox).collect();
    let scores: Vec<f32> = masks.iter().map(|m| m.predicted_iou).collect();
    let keep = nms(&boxes, &scores, cfg.box_nms_thresh);
    let mut slots: Vec<Option<GeneratedMask>> = masks.into_iter().map(Some).collect();
    let kept: Vec<GeneratedMask> = keep
        .iter()
        .map(|&i| slots[i].take().expect("kept once"))
        .collect();
    if cfg.min_mask_region_area == 0 {
        return kept;
    }
    let mut cleaned = Vec::with_capacity(kept.len());
    let mut scores = Vec::with_capacity(kept.len());
    for mut m in kept {
        let a = remove_small_regions(&mut m.mask, h, w, cfg.min_mask_region_area, true);
        let b = remove_small_regions(&mut m.mask, h, w, cfg.min_mask_region_area, false);
        // Unchanged masks win the second NMS (score 1 against 0).
        scores.push(if a || b { 0.0 } else { 1.0 });
        m.bbox = mask_to_box(&m.mask, h, w);
        m.area = m.mask.iter().filter(|&&v| v).count();
        cleaned.push(m);
    }
    let boxes: Vec<[f32; 4]> = cleaned.iter().map(|m| m.bbox).collect();
    let keep = nms(&boxes, &scores, cfg.box_nms_thresh);
    let mut slots: Vec<Option<GeneratedMask>> = cleaned.into_iter().map(Some).collect();
    keep.iter()
        .map(|&i| slots[i].take().expect("kept once"))
        .collect()
}

/// Upsample low-resolution logits `(n, lh, lw)` of an `h × w` image, whose longest side was
/// resized to the model's `image_size` input and padded, to `(n, h, w)` (`post_process_masks`).
pub fn upsample_logits(low: &Tensor, image_size: usize, (h, w): (usize, usize)) -> Result<Tensor> {
    let (rh, rw) = resized_size(h, w, image_size);
    let (_, lh, lw) = low.dims3()?;
    let dev = low.device();
    let mh = upsample_matrix(lh, image_size, rh, h, dev)?;
    let mw = upsample_matrix(lw, image_size, rw, w, dev)?;
    mh.broadcast_matmul(&low.broadcast_matmul(&mw.t()?)?)
}

/// The grid prompts of an `h × w` image in the model's input frame (`_normalize_coordinates`),
/// with the same points in original pixels.
pub fn grid_prompts(
    points_per_side: usize,
    image_size: usize,
    (h, w): (usize, usize),
) -> Vec<([f32; 2], [f32; 2])> {
    let (rh, rw) = resized_size(h, w, image_size);
    point_grid(points_per_side)
        .into_iter()
        .map(|[x, y]| {
            let orig = [x * w as f32, y * h as f32];
            (
                [
                    orig[0] * (rw as f32 / w as f32),
                    orig[1] * (rh as f32 / h as f32),
                ],
                orig,
            )
        })
        .collect()
}

/// Every mask of the point grid that passes the IoU and stability filters, before NMS, for one
/// image whose image embedding `(1, C, g, g)` is given, the image being `h × w` before the
/// longest-side resize.
pub fn candidates(
    sam: &Sam,
    image_embeddings: &Tensor,
    (h, w): (usize, usize),
    cfg: &AmgConfig,
) -> Result<Vec<GeneratedMask>> {
    if cfg.points_per_side == 0 || cfg.points_per_batch == 0 {
        candle_core::bail!("sam mask generator: points_per_side and points_per_batch must be > 0");
    }
    let dev = image_embeddings.device();
    let grid = grid_prompts(cfg.points_per_side, sam.image_size(), (h, w));
    let mut found = Vec::new();
    for chunk in grid.chunks(cfg.points_per_batch) {
        let n = chunk.len();
        let coords: Vec<f32> = chunk.iter().flat_map(|(p, _)| *p).collect();
        let prompts = Prompts {
            points: Some((
                Tensor::from_vec(coords, (1, n, 1, 2), dev)?,
                Tensor::ones((1, n, 1), candle_core::DType::F32, dev)?,
            )),
            boxes: None,
        };
        let out = sam.predict(image_embeddings, &prompts, true)?;
        let (_, _, m, lh, lw) = out.pred_masks.dims5()?;
        let low = out.pred_masks.reshape((n * m, lh, lw))?;
        let logits: Vec<f32> = upsample_logits(&low, sam.image_size(), (h, w))?
            .flatten_all()?
            .to_vec1()?;
        let ious: Vec<f32> = out.iou_scores.flatten_all()?.to_vec1()?;
        let points: Vec<[f32; 2]> = chunk
            .iter()
            .flat_map(|(_, orig)| std::iter::repeat_n(*orig, m))
            .collect();
        found.extend(filter_masks(&logits, &ious, &points, (h, w), cfg));
    }
    Ok(found)
}

/// Automatic masks of one image: [`candidates`] then [`postprocess`] (NMS, optional clean-up),
/// in decreasing predicted IoU.
pub fn generate(
    sam: &Sam,
    image_embeddings: &Tensor,
    size: (usize, usize),
    cfg: &AmgConfig,
) -> Result<Vec<GeneratedMask>> {
    Ok(postprocess(
        candidates(sam, image_embeddings, size, cfg)?,
        size,
        cfg,
    ))
}
