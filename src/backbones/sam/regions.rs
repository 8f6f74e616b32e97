//! The region tokens of the SAM + DINOv2 baseline (Shi et al. 2024, "segment then extract"): per
//! frame, the `K` best automatic masks, each turned into one token by average-pooling the DINOv2
//! patch tokens inside it, and each with a soft mask on the patch grid that the slot mask codes
//! (`policy::mask_encoding`: `center`, `bbox`, `mask`) consume exactly as they consume a slot's
//! attention mask.
//!
//! - **Selection**: masks sorted by predicted IoU, ties by area (larger first), the first `K`
//!   kept; fewer than `K` masks leave padding rows (zero token, zero mask) marked invalid.
//! - **Pooling**: a mask becomes patch weights by exact area averaging: weight `a_n` is the
//!   fraction of patch `n`'s cell covered by the mask, the cells tiling the frame (`h/gh × w/gw`
//!   pixels each, fractional when the sizes do not divide). The token is `Σ a_n f_n / Σ a_n`.
//!   Area weights rather than a threshold: a mask smaller than a patch still gets a token (a
//!   thresholded mask would vanish), and a patch half inside a mask counts half, which is what
//!   average-pooling the full-resolution mask over the features upsampled to it would give.

use candle_core::{DType, Result, Tensor};

use super::amg::GeneratedMask;

/// `K` region tokens of one frame.
#[derive(Debug, Clone)]
pub struct Regions {
    /// `(K, D)` pooled DINOv2 tokens; zero rows for padding.
    pub tokens: Tensor,
    /// `(K, N)` area weights on the `gh × gw` patch grid (row-major); zero rows for padding.
    pub masks: Tensor,
    /// `(K,)` 1 for a real region, 0 for padding (f32).
    pub valid: Tensor,
    /// Indices into the generated masks, in slot order.
    pub chosen: Vec<usize>,
}

/// Indices of the `k` masks kept: predicted IoU descending, then area descending, then index.
pub fn select_top_k(masks: &[GeneratedMask], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..masks.len()).collect();
    order.sort_by(|&a, &b| {
        masks[b]
            .predicted_iou
            .total_cmp(&masks[a].predicted_iou)
            .then(masks[b].area.cmp(&masks[a].area))
            .then(a.cmp(&b))
    });
    order.truncate(k);
    order
}

/// Overlap of pixel `[i, i+1)` with cell `[c·s, (c+1)·s)` along one axis, `s = n / cells`:
/// a `(cells, n)` row-major weight table.
fn axis_overlaps(n: usize, cells: usize) -> Vec<f64> {
    let s = n as f64 / cells as f64;
    let mut w = vec![0.0; cells * n];
    for c in 0..cells {
        let (lo, hi) = (c as f64 * s, (c + 1) as f64 * s);
        let first = lo.floor() as usize;
        let last = (hi.ceil() as usize).min(n);
        for i in first..last {
            let o = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
            w[c * n + i] = o;
        }
    }
    w
}

/// A row-major `h × w` binary mask → the fraction of each of the `gh × gw` cells it covers.
pub fn mask_to_patch_grid(
    mask: &[bool],
    (h, w): (usize, usize),
    (gh, gw): (usize, usize),
) -> Vec<f32> {
    let wy = axis_overlaps(h, gh);
    let wx = axis_overlaps(w, gw);
    let cell = (h as f64 / gh as f64) * (w as f64 / gw as f64);
    // Row sums per cell column first: rows[y][cx] = Σ_x wx[cx][x] m[y][x].
    let mut rows = vec![0.0f64; h * gw];
    for y in 0..h {
        for cx in 0..gw {
            let mut s = 0.0;
            for x in 0..w {
                if mask[y * w + x] {
                    s += wx[cx * w + x];
                }
            }
            rows[y * gw + cx] = s;
        }
    }
    let mut out = vec![0f32; gh * gw];
    for cy in 0..gh {
        for cx in 0..gw {
            let s: f64 = (0..h).map(|y| wy[cy * h + y] * rows[y * gw + cx]).sum();
            out[cy * gw + cx] = (s / cell) as f32;
        }
    }
    out
}

/// The `k` region tokens of a frame: `patches` `(N, D)` DINOv2 tokens on `grid`, `masks` the
/// frame's generated masks at `frame` size.
pub fn region_tokens(
    patches: &Tensor,
    grid: (usize, usize),
    masks: &[GeneratedMask],
    frame: (usize, usize),
    k: usize,
) -> Result<Regions> {
    let (n, d) = patches.dims2()?;
    if n != grid.0 * grid.1 {
        candle_core::bail!(
            "sam regions: {n} patch tokens for a {}x{} grid",
            grid.0,
            grid.1
        );
    }
    if let Some(bad) = masks.iter().find(|m| m.mask.len() != frame.0 * frame.1) {
        candle_core::bail!(
            "sam regions: a mask of {} pixels for a {}x{} frame",
            bad.mask.len(),
            frame.0,
            frame.1
        );
    }
    let chosen = select_top_k(masks, k);
    let mut weights = vec![0f32; k * n];
    let mut valid = vec![0f32; k];
    for (slot, &i) in chosen.iter().enumerate() {
        weights[slot * n..(slot + 1) * n].copy_from_slice(&mask_to_patch_grid(
            &masks[i].mask,
            frame,
            grid,
        ));
        valid[slot] = 1.0;
    }
    let dev = patches.device();
    let w = Tensor::from_vec(weights, (k, n), dev)?;
    let mass = w.sum_keepdim(1)?;
    // Padding rows (and an empty mask) have zero mass: divide by 1 there, giving a zero token.
    let denom = mass
        .eq(0.0)?
        .where_cond(&Tensor::ones_like(&mass)?, &mass)?;
    let tokens = w
        .matmul(&patches.to_dtype(DType::F32)?)?
        .broadcast_div(&denom)?;
    debug_assert_eq!(tokens.dims(), &[k, d]);
    Ok(Regions {
        tokens,
        masks: w,
        valid: Tensor::from_vec(valid, k, dev)?,
        chosen,
    })
}
