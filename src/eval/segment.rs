//! SAM's automatic masks as pictures and as object-discovery predictions: the overlay that
//! `storm segment` writes, and the conversion of a frame's masks into the soft-mask layout the
//! OCLF metric engine scores (FG-ARI, mBO, binding), so SAM is scored exactly as the slot
//! modules are.

use crate::backbones::sam::amg::GeneratedMask;
use crate::data::image::RgbImage;

use super::discovery::PALETTE;

/// Two panels side by side: the image, and the image with every mask tinted in its own colour
/// (masks drawn largest first, so small ones stay visible; the colour follows the mask's rank in
/// the list, i.e. its predicted IoU).
pub fn overlay(image: &RgbImage, masks: &[GeneratedMask]) -> RgbImage {
    let (h, w) = (image.height, image.width);
    let mut data = vec![255u8; 2 * w * h * 3];
    let mut label: Vec<Option<usize>> = vec![None; h * w];
    let mut order: Vec<usize> = (0..masks.len()).collect();
    order.sort_by(|&a, &b| masks[b].area.cmp(&masks[a].area).then(a.cmp(&b)));
    for &i in &order {
        if masks[i].mask.len() != h * w {
            continue;
        }
        for (l, &m) in label.iter_mut().zip(&masks[i].mask) {
            if m {
                *l = Some(i);
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let v = &image.data[p * 3..p * 3 + 3];
            let left = (y * 2 * w + x) * 3;
            data[left..left + 3].copy_from_slice(v);
            let right = (y * 2 * w + w + x) * 3;
            for c in 0..3 {
                data[right + c] = match label[p] {
                    Some(i) => {
                        let col = PALETTE[i % PALETTE.len()][c] as f32;
                        (0.4 * v[c] as f32 + 0.6 * col) as u8
                    }
                    None => (0.35 * v[c] as f32) as u8,
                };
            }
        }
    }
    RgbImage {
        width: 2 * w,
        height: h,
        data,
    }
}

/// A frame's masks as `(K, h·w)` soft masks for the metric engine, one hard mask per row; a pixel
/// covered by several masks belongs to the first (highest predicted IoU), and pixels no mask
/// covers go to an extra last row, the "background" prediction that every method's argmax has.
/// Returns the data and `K + 1`.
pub fn as_soft_masks(masks: &[GeneratedMask], (h, w): (usize, usize)) -> (Vec<f32>, usize) {
    let k = masks.len() + 1;
    let mut out = vec![0f32; k * h * w];
    for p in 0..h * w {
        let owner = masks
            .iter()
            .position(|m| m.mask.get(p).copied().unwrap_or(false))
            .unwrap_or(k - 1);
        out[owner * h * w + p] = 1.0;
    }
    (out, k)
}

/// Score one frame's SAM masks against its ground truth with the discovery metrics, as
/// [`super::discovery::score_masks`] scores slot masks. SAM runs on the whole frame, so under the
/// centre-crop protocol the masks are first cut to the frame's central square (what the
/// short-side resize + centre crop of the image keeps). No noun conditioning: no binding hits.
pub fn score_generated(
    masks: &[GeneratedMask],
    (h, w): (usize, usize),
    rec: &crate::data::ImageRecord,
    cfg: &super::discovery::DiscoveryConfig,
    acc: &mut super::MetricAccumulator,
) -> crate::pipeline::Result<()> {
    let (data, k) = as_soft_masks(masks, (h, w));
    let (data, h2, w2) = match cfg.protocol {
        super::discovery::Protocol::Full => (data, h, w),
        super::discovery::Protocol::CenterCrop => {
            let s = h.min(w);
            let (oy, ox) = ((h - s) / 2, (w - s) / 2);
            let mut out = Vec::with_capacity(k * s * s);
            for j in 0..k {
                for y in oy..oy + s {
                    let row = j * h * w + y * w + ox;
                    out.extend_from_slice(&data[row..row + s]);
                }
            }
            (out, s, s)
        }
    };
    super::discovery::score_masks(&data, &[1, k, h2, w2], &[rec], None, cfg, acc)
}
