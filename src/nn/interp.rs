//! Resampling as matrices: bicubic interpolation exactly as PyTorch's `F.interpolate` computes it,
//! with and without `antialias`, and bilinear (`align_corners = false`).
//!
//! A separable resize of a `(C, H, W)` tensor is `Mh · X · Mwᵀ`, with `Mh` of shape `(H', H)` and
//! `Mw` of shape `(W', W)`: two matmuls, computed once per size. This one implementation serves the
//! DINOv2 / CLIP position-embedding interpolation (at most a 37×37 grid), the image preprocessing
//! (PIL's antialiased bicubic is the same filter as torch's `antialias=True`) and mask upsampling.
//!
//! References: `aten/src/ATen/native/UpSample.h` (`area_pixel_compute_source_index`,
//! `cubic_convolution1/2`, A = −0.75, indices clamped at the border) and
//! `aten/src/ATen/native/cpu/UpSampleKernel.cpp` (`_compute_indices_weights_aa`: support scaled by
//! the downsampling factor, Keys' A = −0.5 as in Pillow's `Resample.c`, weights normalised).

use candle_core::{Device, Result, Tensor};

/// The cubic-convolution kernel with parameter `a` (Keys 1981), evaluated at distance `x`.
fn cubic(x: f64, a: f64) -> f64 {
    let x = x.abs();
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

/// How output coordinates map to input coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// `F.interpolate(size=…)`: the scale is `in / out`.
    FromSizes,
    /// `F.interpolate(scale_factor=f)`: torch maps coordinates with `1 / f` itself, not with the
    /// ratio of the sizes (this is what the original DINOv2 `+0.1` offset relies on).
    Factor(f64),
}

impl Scale {
    fn ratio(self, n_in: usize, n_out: usize) -> f64 {
        match self {
            Scale::FromSizes => n_in as f64 / n_out as f64,
            Scale::Factor(f) => 1.0 / f,
        }
    }
}

/// Row-major `(n_out, n_in)` weights of torch's bicubic interpolation (`antialias=False`,
/// `align_corners=False`): taps `i0-1 … i0+2`, A = −0.75, indices clamped to the border.
pub fn bicubic_weights(n_in: usize, n_out: usize, scale: Scale) -> Vec<f32> {
    const A: f64 = -0.75;
    let s = scale.ratio(n_in, n_out);
    let mut m = vec![0f64; n_out * n_in];
    for o in 0..n_out {
        let src = (o as f64 + 0.5) * s - 0.5;
        let i0 = src.floor();
        let t = src - i0;
        let taps = [
            cubic(t + 1.0, A),
            cubic(t, A),
            cubic(1.0 - t, A),
            cubic(2.0 - t, A),
        ];
        for (j, w) in taps.iter().enumerate() {
            let idx = (i0 as i64 - 1 + j as i64).clamp(0, n_in as i64 - 1) as usize;
            m[o * n_in + idx] += w;
        }
    }
    m.into_iter().map(|v| v as f32).collect()
}

/// Row-major `(n_out, n_in)` weights of torch's `antialias=True` bicubic (and Pillow's BICUBIC):
/// when shrinking, the kernel is stretched by the factor so that every input pixel contributes.
pub fn bicubic_aa_weights(n_in: usize, n_out: usize) -> Vec<f32> {
    const A: f64 = -0.5;
    let scale = n_in as f64 / n_out as f64;
    let (support, inv) = if scale >= 1.0 {
        (2.0 * scale, 1.0 / scale)
    } else {
        (2.0, 1.0)
    };
    let mut m = vec![0f64; n_out * n_in];
    for o in 0..n_out {
        let center = scale * (o as f64 + 0.5);
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(n_in as i64) as usize;
        let mut total = 0.0;
        for x in xmin..xmax {
            let w = cubic((x as f64 - center + 0.5) * inv, A);
            m[o * n_in + x] = w;
            total += w;
        }
        if total != 0.0 {
            for x in xmin..xmax {
                m[o * n_in + x] /= total;
            }
        }
    }
    m.into_iter().map(|v| v as f32).collect()
}

/// One output sample of torch's linear interpolation: `x[i0] · w0 + x[i1] · w1`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinearTap {
    pub i0: usize,
    pub i1: usize,
    pub w0: f32,
    pub w1: f32,
}

/// The taps of torch's bilinear interpolation with `align_corners=False` along one axis
/// (`F.interpolate(size=…, mode="bilinear")`), computed in f32 exactly as ATen does for f32 input
/// (`area_pixel_compute_source_index`, `guard_index_and_lambda` and
/// `compute_source_index_and_lambda` in `UpSample.h`): negative source coordinates clamp to 0, the
/// second tap repeats the last pixel at the border, and equal sizes copy. Keeping the two taps
/// separate (rather than summing them into a matrix) lets the mask metrics reproduce torch's
/// rounding, which decides near-ties of the per-pixel argmax.
pub fn bilinear_taps(n_in: usize, n_out: usize) -> Vec<LinearTap> {
    assert!(n_in > 0, "bilinear_taps: empty input axis");
    if n_in == n_out {
        let copy = |o| LinearTap {
            i0: o,
            i1: o,
            w0: 1.0,
            w1: 0.0,
        };
        return (0..n_out).map(copy).collect();
    }
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|o| {
            let src = (scale * (o as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n_in - 1);
            let w1 = (src - i0 as f32).clamp(0.0, 1.0);
            let i1 = if i0 < n_in - 1 { i0 + 1 } else { i0 };
            LinearTap {
                i0,
                i1,
                w0: 1.0 - w1,
                w1,
            }
        })
        .collect()
}

/// Row-major `(n_out, n_in)` weights of bilinear interpolation with `align_corners=False`
/// (`F.interpolate(mode="bilinear")`): the [`bilinear_taps`] summed into a matrix.
pub fn bilinear_weights(n_in: usize, n_out: usize) -> Vec<f32> {
    let mut m = vec![0f32; n_out * n_in];
    for (o, t) in bilinear_taps(n_in, n_out).iter().enumerate() {
        m[o * n_in + t.i0] += t.w0;
        m[o * n_in + t.i1] += t.w1;
    }
    m
}

/// Source index of each output index for torch's `nearest-exact` (torchvision `NEAREST_EXACT`):
/// `floor((o + 0.5) · n_in / n_out)`, clamped. Used to resize label masks, which must not blend.
pub fn nearest_exact_indices(n_in: usize, n_out: usize) -> Vec<usize> {
    let s = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|o| (((o as f64 + 0.5) * s).floor() as usize).min(n_in - 1))
        .collect()
}

/// The resampling filter for [`resize`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Filter {
    /// torch bicubic, `antialias=False`, with the given coordinate scale.
    Bicubic(Scale),
    /// torch / Pillow bicubic with `antialias=True`.
    BicubicAntialias,
    /// torch bilinear, `align_corners=False`.
    Bilinear,
}

/// The `(n_out, n_in)` resampling matrix of `filter` as a tensor.
pub fn matrix(filter: Filter, n_in: usize, n_out: usize, device: &Device) -> Result<Tensor> {
    let w = match filter {
        Filter::Bicubic(scale) => bicubic_weights(n_in, n_out, scale),
        Filter::BicubicAntialias => bicubic_aa_weights(n_in, n_out),
        Filter::Bilinear => bilinear_weights(n_in, n_out),
    };
    Tensor::from_vec(w, (n_out, n_in), device)
}

/// Resize the last two dimensions of `x` (`(…, H, W)`, f32) to `(out_h, out_w)`.
pub fn resize(x: &Tensor, out_h: usize, out_w: usize, filter: Filter) -> Result<Tensor> {
    let dims = x.dims();
    let (h, w) = (dims[dims.len() - 2], dims[dims.len() - 1]);
    if (h, w) == (out_h, out_w) && !matches!(filter, Filter::Bicubic(Scale::Factor(_))) {
        return Ok(x.clone());
    }
    let mh = matrix(filter, h, out_h, x.device())?;
    let mw = matrix(filter, w, out_w, x.device())?;
    // (…, H, W) · (W, W') → (…, H, W'), then (H', H) · that → (…, H', W').
    let xw = x.broadcast_matmul(&mw.t()?)?;
    mh.broadcast_matmul(&xw)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows_sum_to_one(m: &[f32], n_in: usize) {
        for row in m.chunks(n_in) {
            let s: f32 = row.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "row sums to {s}");
        }
    }

    #[test]
    fn identity_size_is_identity() {
        let m = bicubic_weights(5, 5, Scale::FromSizes);
        for o in 0..5 {
            for i in 0..5 {
                let want = if o == i { 1.0 } else { 0.0 };
                assert!((m[o * 5 + i] - want).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn weights_are_partitions_of_unity() {
        rows_sum_to_one(&bicubic_weights(37, 16, Scale::FromSizes), 37);
        rows_sum_to_one(&bicubic_weights(37, 16, Scale::Factor(16.1 / 37.0)), 37);
        rows_sum_to_one(&bicubic_aa_weights(37, 16), 37);
        rows_sum_to_one(&bicubic_aa_weights(16, 37), 16);
        rows_sum_to_one(&bilinear_weights(8, 32), 8);
    }

    #[test]
    fn bicubic_two_to_four_matches_hand_values() {
        // Upsampling [0, 1] to 4 samples by hand: o = 0 has src = -0.25, so the clamped taps put
        // c2(1.25) = -0.10546875 on the 1; o = 1 has src = 0.25 and c1(0.75) + c2(1.75) = 0.2265625.
        // The end-point overshoot is what clamped bicubic does.
        let m = bicubic_weights(2, 4, Scale::FromSizes);
        let out: Vec<f32> = m.chunks(2).map(|r| r[1]).collect();
        #[allow(clippy::excessive_precision)]
        let want = [-0.10546875f32, 0.2265625, 0.7734375, 1.10546875];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
    }

    #[test]
    fn nearest_exact_matches_torch_rule() {
        // floor((o + 0.5) · 4/6) = floor(0.33, 1, 1.67, 2.33, 3, 3.67) → [0, 1, 1, 2, 3, 3].
        assert_eq!(nearest_exact_indices(4, 6), vec![0, 1, 1, 2, 3, 3]);
        assert_eq!(nearest_exact_indices(6, 3), vec![1, 3, 5]);
    }

    #[test]
    fn bilinear_four_from_two() {
        // F.interpolate([0, 1], size=4, mode="bilinear", align_corners=False) → [0, .25, .75, 1].
        let m = bilinear_weights(2, 4);
        let out: Vec<f32> = m.chunks(2).map(|r| r[1]).collect();
        assert_eq!(out, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn bilinear_taps_clamp_and_copy() {
        // 2 → 4: src = -0.25 (clamped to 0), 0.25, 0.75, 1.25; the last one sits past the final
        // pixel, so torch repeats it (i1 = i0 = 1) with lambda 0.25.
        let t = bilinear_taps(2, 4);
        assert_eq!((t[0].i0, t[0].i1, t[0].w1), (0, 1, 0.0));
        assert_eq!((t[1].i0, t[1].i1, t[1].w1), (0, 1, 0.25));
        assert_eq!((t[3].i0, t[3].i1, t[3].w0, t[3].w1), (1, 1, 0.75, 0.25));
        // Equal sizes copy, as torch's `output_size == input_size` branch does.
        let same = bilinear_taps(3, 3);
        assert!(same
            .iter()
            .enumerate()
            .all(|(o, t)| t.i0 == o && t.w0 == 1.0));
        // Downsampling 4 → 2: src = 0.5, 2.5.
        let d = bilinear_taps(4, 2);
        assert_eq!((d[0].i0, d[0].i1, d[0].w1), (0, 1, 0.5));
        assert_eq!((d[1].i0, d[1].i1, d[1].w1), (2, 3, 0.5));
    }
}
