//! From soft slot masks and GT instance masks to the per-pixel labels the metrics count.
//!
//! Prediction side (OCLF `ocl/utils/resizing.py::Resize` + the metrics' `argmax`): soft masks
//! `(K, h, w)` are bilinearly upsampled to the GT size with `align_corners = false`, then each
//! pixel takes the slot with the largest value, ties going to the lowest index (`torch.argmax`).
//! Both steps are fused in [`Upsampler::argmax`], so the `(K, H, W)` upsampled tensor is never
//! materialised: a 320×320 image with K = 7 costs one pass over 716,800 interpolated values.
//!
//! GT side ([`ImageTargets`]): per pixel, the one instance that covers it, or a marker that it is
//! covered by none or by several (overlap pixels are dropped from the instance metrics,
//! `ignore_overlaps = true`); and the class mask value, the highest class id over the covering
//! instances (OCLF `AddSegmentationMaskFromInstanceMask`: `instance_mask.max(axis=0)`), where
//! class 0 means padding / no object. Void pixels (`ignore`) are applied by the metrics.

use crate::nn::interp::{bilinear_taps, LinearTap};

use super::MetricError;

/// Slot labels are stored as `u16`.
pub const MAX_SLOTS: usize = u16::MAX as usize;
/// [`ImageTargets::instance`] value of a pixel that no GT instance covers.
pub const NO_INSTANCE: u16 = u16::MAX;
/// [`ImageTargets::instance`] value of a pixel that several GT instances cover.
pub const OVERLAP: u16 = u16::MAX - 1;
/// GT channels are stored as `u16` below the two markers.
pub const MAX_CHANNELS: usize = (u16::MAX - 2) as usize;

/// A batch of soft slot masks `(B, K, h, w)`, row-major f32. Values must be finite; they need not
/// be normalised (only their per-pixel order matters after interpolation).
#[derive(Debug, Clone, Copy)]
pub struct SoftMasks<'a> {
    pub data: &'a [f32],
    pub batch: usize,
    pub slots: usize,
    pub height: usize,
    pub width: usize,
}

impl<'a> SoftMasks<'a> {
    /// Check the shape against the data and reject K = 0, empty grids and NaN / ±inf values
    /// (a NaN would silently win or lose every argmax it meets, depending on the kernel).
    pub fn new(tensor: &str, data: &'a [f32], shape: &[usize]) -> Result<Self, MetricError> {
        let &[batch, slots, height, width] = shape else {
            return Err(MetricError::Shape {
                tensor: tensor.into(),
                expected: "(B, K, h, w)".into(),
                actual: shape.to_vec(),
            });
        };
        if slots == 0 {
            return Err(MetricError::NoSlots {
                tensor: tensor.into(),
            });
        }
        if slots > MAX_SLOTS {
            return Err(MetricError::TooManySlots {
                tensor: tensor.into(),
                k: slots,
                max: MAX_SLOTS,
            });
        }
        if height == 0 || width == 0 {
            return Err(MetricError::EmptyGrid {
                tensor: tensor.into(),
                height,
                width,
            });
        }
        let want = batch * slots * height * width;
        if data.len() != want {
            return Err(MetricError::Mismatch {
                tensor: tensor.into(),
                a: format!("shape {shape:?}"),
                a_len: want,
                b: "number of values".into(),
                b_len: data.len(),
            });
        }
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            let per_image = slots * height * width;
            return Err(MetricError::NonFinite {
                tensor: tensor.into(),
                image: i / per_image,
                slot: (i % per_image) / (height * width),
                pixel: i % (height * width),
                value: data[i],
            });
        }
        Ok(Self {
            data,
            batch,
            slots,
            height,
            width,
        })
    }

    /// The `(K, h, w)` values of image `b`.
    pub fn image(&self, b: usize) -> &'a [f32] {
        let n = self.slots * self.height * self.width;
        &self.data[b * n..(b + 1) * n]
    }
}

/// A batch of ground truth: instance masks `(B, C, H, W)` (a pixel belongs to instance `c` when
/// its value is > 0; all-zero channels are padding), their class ids `(B, C)` (0 = padding), an
/// optional void mask `(B, 1, H, W)` (non-zero = ignored in every metric), and optionally CTRL-O's
/// `selected_indices` `(B, S)` (for slot `i < S`, the GT channel it was conditioned on, or −1).
#[derive(Debug, Clone, Copy)]
pub struct GtMasks<'a> {
    pub instances: &'a [u8],
    pub classes: &'a [i64],
    pub ignore: Option<&'a [u8]>,
    pub selected: Option<&'a [i64]>,
    pub selected_len: usize,
    pub batch: usize,
    pub channels: usize,
    pub height: usize,
    pub width: usize,
}

impl<'a> GtMasks<'a> {
    /// Check every shape against `instances_shape` `(B, C, H, W)`. C = 0 is allowed (images
    /// without any object); negative class ids are rejected.
    pub fn new(
        instances: &'a [u8],
        instances_shape: &[usize],
        classes: &'a [i64],
        classes_shape: &[usize],
        ignore: Option<(&'a [u8], &[usize])>,
    ) -> Result<Self, MetricError> {
        let &[batch, channels, height, width] = instances_shape else {
            return Err(MetricError::Shape {
                tensor: "gt_instances".into(),
                expected: "(B, C, H, W)".into(),
                actual: instances_shape.to_vec(),
            });
        };
        if height == 0 || width == 0 {
            return Err(MetricError::EmptyGrid {
                tensor: "gt_instances".into(),
                height,
                width,
            });
        }
        if channels > MAX_CHANNELS {
            return Err(MetricError::Shape {
                tensor: "gt_instances".into(),
                expected: format!("at most {MAX_CHANNELS} channels"),
                actual: instances_shape.to_vec(),
            });
        }
        check_len("gt_instances", instances_shape, instances.len())?;
        if classes_shape != [batch, channels] {
            return Err(MetricError::Shape {
                tensor: "gt_classes".into(),
                expected: format!("(B, C) = ({batch}, {channels}) as gt_instances"),
                actual: classes_shape.to_vec(),
            });
        }
        check_len("gt_classes", classes_shape, classes.len())?;
        if let Some(i) = classes.iter().position(|&c| c < 0) {
            return Err(MetricError::NegativeClass {
                tensor: "gt_classes".into(),
                image: i / channels.max(1),
                channel: i % channels.max(1),
                value: classes[i],
            });
        }
        let ignore = match ignore {
            None => None,
            Some((data, shape)) => {
                if shape != [batch, 1, height, width] {
                    return Err(MetricError::Shape {
                        tensor: "ignore".into(),
                        expected: format!("(B, 1, H, W) = ({batch}, 1, {height}, {width})"),
                        actual: shape.to_vec(),
                    });
                }
                check_len("ignore", shape, data.len())?;
                Some(data)
            }
        };
        Ok(Self {
            instances,
            classes,
            ignore,
            selected: None,
            selected_len: 0,
            batch,
            channels,
            height,
            width,
        })
    }

    /// Attach CTRL-O's `selected_indices` `(B, S)` for the binding-hits metric.
    pub fn with_selected(
        mut self,
        selected: &'a [i64],
        shape: &[usize],
    ) -> Result<Self, MetricError> {
        let &[b, s] = shape else {
            return Err(MetricError::Shape {
                tensor: "selected_indices".into(),
                expected: "(B, S)".into(),
                actual: shape.to_vec(),
            });
        };
        if b != self.batch {
            return Err(MetricError::Mismatch {
                tensor: "selected_indices".into(),
                a: "batch of selected_indices".into(),
                a_len: b,
                b: "batch of gt_instances".into(),
                b_len: self.batch,
            });
        }
        check_len("selected_indices", shape, selected.len())?;
        self.selected = Some(selected);
        self.selected_len = s;
        Ok(self)
    }

    /// The `(C, H, W)` instance masks of image `b`.
    pub fn instances_of(&self, b: usize) -> &'a [u8] {
        let n = self.channels * self.height * self.width;
        &self.instances[b * n..(b + 1) * n]
    }

    pub fn classes_of(&self, b: usize) -> &'a [i64] {
        &self.classes[b * self.channels..(b + 1) * self.channels]
    }

    pub fn ignore_of(&self, b: usize) -> Option<&'a [u8]> {
        let n = self.height * self.width;
        self.ignore.map(|d| &d[b * n..(b + 1) * n])
    }

    pub fn selected_of(&self, b: usize) -> Option<&'a [i64]> {
        let s = self.selected_len;
        self.selected.map(|d| &d[b * s..(b + 1) * s])
    }
}

fn check_len(tensor: &str, shape: &[usize], len: usize) -> Result<(), MetricError> {
    let want: usize = shape.iter().product();
    if want != len {
        return Err(MetricError::Mismatch {
            tensor: tensor.into(),
            a: format!("shape {shape:?}"),
            a_len: want,
            b: "number of values".into(),
            b_len: len,
        });
    }
    Ok(())
}

/// Bilinear upsampling (torch, `align_corners = false`) fused with the argmax over slots.
/// Holds the interpolation taps of the last size seen and its scratch buffers, so one instance
/// per thread serves a whole dataset without allocating.
#[derive(Debug, Default)]
pub struct Upsampler {
    size: (usize, usize, usize, usize),
    rows: Vec<LinearTap>,
    cols: Vec<LinearTap>,
    /// `(K, h, W)`: every input row already interpolated along the width.
    tmp: Vec<f32>,
    /// Running maximum of one output row, and its slot.
    best: Vec<f32>,
    row_labels: Vec<u32>,
}

impl Upsampler {
    pub fn new() -> Self {
        Self::default()
    }

    /// Label each pixel of the `(out_h, out_w)` grid with the argmax slot of `image` `(K, h, w)`
    /// after bilinear upsampling; `labels` has `out_h · out_w` entries.
    ///
    /// The arithmetic is ATen's generic separable CPU kernel for f32 (`UpSampleKernel.cpp`,
    /// `Interpolate<2>` over `Interpolate<1>`): first `x[i, j0]·w0 + x[i, j1]·w1` along the width,
    /// then the same along the height on those row values, in f32, without fused multiply-adds
    /// (Rust never contracts them). Computing the width pass once per input row gives exactly the
    /// values torch computes per output pixel, at a fraction of the cost. (For small outputs,
    /// `H + W <= 128`, ATen switches to its channels-last kernel, which sums four products
    /// `x·(wh·ww)` instead; the two differ by an ulp at most, which can only move the argmax of a
    /// pixel whose two best slots agree to ~1e-7.)
    pub fn argmax(
        &mut self,
        image: &[f32],
        slots: usize,
        (h, w): (usize, usize),
        (out_h, out_w): (usize, usize),
        labels: &mut [u16],
    ) {
        assert_eq!(image.len(), slots * h * w, "Upsampler::argmax: image size");
        assert_eq!(
            labels.len(),
            out_h * out_w,
            "Upsampler::argmax: labels size"
        );
        assert!(slots > 0 && slots <= MAX_SLOTS);
        if self.size != (h, w, out_h, out_w) {
            self.rows = bilinear_taps(h, out_h);
            self.cols = bilinear_taps(w, out_w);
            self.size = (h, w, out_h, out_w);
        }
        self.tmp.resize(slots * h * out_w, 0.0);
        self.best.resize(out_w, 0.0);
        self.row_labels.resize(out_w, 0);

        let tmp = &mut self.tmp[..slots * h * out_w];
        for (src, dst) in image.chunks_exact(w).zip(tmp.chunks_exact_mut(out_w)) {
            for (d, t) in dst.iter_mut().zip(&self.cols) {
                *d = src[t.i0] * t.w0 + src[t.i1] * t.w1;
            }
        }

        let best = &mut self.best[..];
        let row_lab = &mut self.row_labels[..];
        for (t, lab) in self.rows.iter().zip(labels.chunks_exact_mut(out_w)) {
            for k in 0..slots {
                let a = &self.tmp[(k * h + t.i0) * out_w..][..out_w];
                let b = &self.tmp[(k * h + t.i1) * out_w..][..out_w];
                // Zipped iterators (no index bounds checks) and a 32-bit label lane next to the
                // f32 one let the compiler turn this into SIMD compares and blends.
                let lanes = best.iter_mut().zip(row_lab.iter_mut()).zip(a.iter().zip(b));
                if k == 0 {
                    for ((m, l), (&x, &y)) in lanes {
                        *m = x * t.w0 + y * t.w1;
                        *l = 0;
                    }
                } else {
                    let kk = k as u32;
                    for ((m, l), (&x, &y)) in lanes {
                        let v = x * t.w0 + y * t.w1;
                        // Strictly greater: on a tie the lower slot index keeps the pixel.
                        let take = v > *m;
                        // `max` rather than a select: LLVM keeps it in SIMD registers instead
                        // of a masked scalar store; equal to the select as NaNs were rejected.
                        *m = m.max(v);
                        *l = if take { kk } else { *l };
                    }
                }
            }
            for (o, &l) in lab.iter_mut().zip(row_lab.iter()) {
                *o = l as u16;
            }
        }
    }
}

/// Per-pixel GT targets of one image (see the module doc), reusable across images.
#[derive(Debug, Default, Clone)]
pub struct ImageTargets {
    /// Per pixel: the covering instance channel, [`NO_INSTANCE`] or [`OVERLAP`].
    pub instance: Vec<u16>,
    /// Per pixel: 0 for no class, else 1 + the index into [`Self::class_ids`] of the pixel's
    /// class (the highest class id among the instances covering it).
    pub class: Vec<u16>,
    /// The distinct non-zero class ids of the image's instance channels, ascending. Because the
    /// list is sorted, the highest class id is also the highest index, so "max class id" can be
    /// taken on the indices.
    pub class_ids: Vec<i64>,
    /// Number of GT instance channels (padding included).
    pub channels: usize,
}

impl ImageTargets {
    pub fn new() -> Self {
        Self::default()
    }

    /// Fill the targets of image `b` of `gt`.
    pub fn build(&mut self, gt: &GtMasks, b: usize) {
        let hw = gt.height * gt.width;
        let classes = gt.classes_of(b);
        self.channels = gt.channels;
        self.class_ids.clear();
        self.class_ids
            .extend(classes.iter().copied().filter(|&c| c > 0));
        self.class_ids.sort_unstable();
        self.class_ids.dedup();
        self.instance.clear();
        self.instance.resize(hw, NO_INSTANCE);
        self.class.clear();
        self.class.resize(hw, 0);
        let ranks: Vec<u16> = classes
            .iter()
            .map(|c| match self.class_ids.binary_search(c) {
                Ok(i) => (i + 1) as u16,
                Err(_) => 0, // class 0: the channel takes part in the instance metrics only
            })
            .collect();
        for (c, mask) in gt.instances_of(b).chunks_exact(hw).enumerate() {
            let (rank, c) = (ranks[c], c as u16);
            let mark = |p: usize, inst: &mut [u16], class: &mut [u16]| {
                inst[p] = if inst[p] == NO_INSTANCE { c } else { OVERLAP };
                class[p] = class[p].max(rank);
            };
            // Instance masks are mostly zero: skip them eight bytes at a time and visit only
            // the covered pixels (a branchy per-pixel loop is cheaper than a branch-free one
            // here, since the branch is as predictable as the mask's runs are long).
            let words = mask.chunks_exact(8);
            let tail = words.remainder();
            for (w, bytes) in words.enumerate() {
                if u64::from_ne_bytes(bytes.try_into().expect("8 bytes")) == 0 {
                    continue;
                }
                for (j, &v) in bytes.iter().enumerate() {
                    if v > 0 {
                        mark(w * 8 + j, &mut self.instance, &mut self.class);
                    }
                }
            }
            let base = hw - tail.len();
            for (j, &v) in tail.iter().enumerate() {
                if v > 0 {
                    mark(base + j, &mut self.instance, &mut self.class);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn torch_bilinear_reference(x: &[f32], h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
        // Direct per-output-pixel form of ATen's generic kernel, to check the separable one.
        let rows = bilinear_taps(h, oh);
        let cols = bilinear_taps(w, ow);
        let mut out = Vec::with_capacity(oh * ow);
        for r in &rows {
            for c in &cols {
                let t0 = x[r.i0 * w + c.i0] * c.w0 + x[r.i0 * w + c.i1] * c.w1;
                let t1 = x[r.i1 * w + c.i0] * c.w0 + x[r.i1 * w + c.i1] * c.w1;
                out.push(t0 * r.w0 + t1 * r.w1);
            }
        }
        out
    }

    #[test]
    fn argmax_of_a_two_by_two_ramp() {
        // Slot 0 = [[1, 0], [0, 0]], slot 1 = 0.5 everywhere, upsampled to 4x4. Slot 0's
        // bilinear values by hand (rows/cols weights (1,0), (.75,.25), (.25,.75), (0,1)):
        // row 0: 1, .75, .25, 0; row 1: .75, .5625, .1875, 0. Where slot 0 equals 0.5 exactly
        // there is none; it wins where > 0.5: (0,0), (0,1), (1,0), (1,1).
        let mut img = vec![1.0, 0.0, 0.0, 0.0];
        img.extend([0.5; 4]);
        let mut labels = vec![9u16; 16];
        Upsampler::new().argmax(&img, 2, (2, 2), (4, 4), &mut labels);
        let want = [0, 0, 1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1];
        assert_eq!(labels, want);
    }

    #[test]
    fn ties_go_to_the_lowest_slot() {
        let img = vec![0.25f32; 3 * 2 * 3];
        let mut labels = vec![9u16; 5 * 7];
        Upsampler::new().argmax(&img, 3, (2, 3), (5, 7), &mut labels);
        assert!(labels.iter().all(|&l| l == 0));
        // Slots 1 and 2 equal and above slot 0: slot 1 wins.
        let mut img = vec![0.1f32; 6];
        img.extend([0.7; 12]);
        Upsampler::new().argmax(&img, 3, (2, 3), (5, 7), &mut labels);
        assert!(labels.iter().all(|&l| l == 1));
    }

    #[test]
    fn separable_pass_matches_per_pixel_kernel_on_non_square_grids() {
        // A 3x5 grid of distinct values per slot to 7x11, checked against the direct form.
        let (h, w, oh, ow, k) = (3, 5, 7, 11, 3);
        let img: Vec<f32> = (0..k * h * w)
            .map(|i| ((i * 37) % 23) as f32 / 23.0)
            .collect();
        let mut labels = vec![0u16; oh * ow];
        Upsampler::new().argmax(&img, k, (h, w), (oh, ow), &mut labels);
        let up: Vec<Vec<f32>> = (0..k)
            .map(|s| torch_bilinear_reference(&img[s * h * w..(s + 1) * h * w], h, w, oh, ow))
            .collect();
        for p in 0..oh * ow {
            let mut best = 0;
            for s in 1..k {
                if up[s][p] > up[best][p] {
                    best = s;
                }
            }
            assert_eq!(labels[p] as usize, best, "pixel {p}");
        }
    }

    #[test]
    fn same_size_is_a_plain_argmax() {
        let img = vec![0.0, 2.0, 1.0, 3.0, 1.0, 0.0];
        let mut labels = vec![0u16; 3];
        Upsampler::new().argmax(&img, 2, (1, 3), (1, 3), &mut labels);
        assert_eq!(labels, [1, 0, 0]);
    }

    #[test]
    fn targets_mark_overlaps_and_take_the_highest_class() {
        // 1x4 image, three channels: A covers px 0-1 (class 5), B covers px 1-2 (class 2),
        // C is padding (class 0, empty). px 1 is an overlap with class max(5, 2) = 5.
        let inst = [1, 1, 0, 0, 0, 1, 1, 0, 0, 0, 0, 0];
        let classes = [5, 2, 0];
        let gt = GtMasks::new(&inst, &[1, 3, 1, 4], &classes, &[1, 3], None).unwrap();
        let mut t = ImageTargets::new();
        t.build(&gt, 0);
        assert_eq!(t.instance, [0, OVERLAP, 1, NO_INSTANCE]);
        assert_eq!(t.class_ids, [2, 5]);
        assert_eq!(t.class, [2, 2, 1, 0]);
    }

    #[test]
    fn malformed_inputs_are_named() {
        let e = SoftMasks::new("pred_masks", &[], &[2, 0, 4, 4]).unwrap_err();
        assert!(e.to_string().contains("K = 0"), "{e}");
        let e = SoftMasks::new("pred_masks", &[0.0; 8], &[1, 2, 2, 3]).unwrap_err();
        assert!(e.to_string().contains("12"), "{e}");
        let mut d = vec![0.0f32; 8];
        d[5] = f32::NAN;
        let e = SoftMasks::new("pred_masks", &d, &[1, 2, 2, 2]).unwrap_err();
        assert!(
            matches!(
                e,
                MetricError::NonFinite {
                    image: 0,
                    slot: 1,
                    pixel: 1,
                    ..
                }
            ),
            "{e}"
        );
        let e = GtMasks::new(&[0; 4], &[1, 1, 2, 2], &[1, 2], &[1, 2], None).unwrap_err();
        assert!(e.to_string().contains("gt_classes"), "{e}");
        let e = GtMasks::new(
            &[0; 4],
            &[1, 1, 2, 2],
            &[1],
            &[1, 1],
            Some((&[0; 4], &[1, 1, 4, 1])),
        )
        .unwrap_err();
        assert!(e.to_string().contains("ignore"), "{e}");
    }
}
