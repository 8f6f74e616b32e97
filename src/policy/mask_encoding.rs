//! What a slot's mask tells the policy about where its object is (paper §III-C, Table IV): the
//! mask's centre of mass (`center`, the paper's default), its bounding box (`bbox`), a shallow CNN
//! over the mask itself (`mask`), or nothing (`none`). The code is concatenated to the slot vector.
//!
//! Coordinates are patch centres in [-1, 1] (x right, y down). `bbox` keeps the patches whose
//! mass is at least half the slot's peak, so a diffuse tail does not stretch the box to the
//! frame.

use candle_core::{Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MaskEncoding {
    None,
    #[default]
    Center,
    Bbox,
    Mask,
}

/// Channels of the `mask` CNN's output.
const CNN_OUT: usize = 16;

impl MaskEncoding {
    pub fn dim(self) -> usize {
        match self {
            MaskEncoding::None => 0,
            MaskEncoding::Center => 2,
            MaskEncoding::Bbox => 4,
            MaskEncoding::Mask => CNN_OUT,
        }
    }
}

/// Patch-centre coordinates `(N,)` for x and y of an `h × w` grid, row-major.
fn grid_coords(h: usize, w: usize, device: &Device) -> Result<(Tensor, Tensor)> {
    let c = |i: usize, n: usize| ((i as f32 + 0.5) / n as f32) * 2.0 - 1.0;
    let xs: Vec<f32> = (0..h * w).map(|p| c(p % w, w)).collect();
    let ys: Vec<f32> = (0..h * w).map(|p| c(p / w, h)).collect();
    Ok((
        Tensor::from_vec(xs, h * w, device)?,
        Tensor::from_vec(ys, h * w, device)?,
    ))
}

#[derive(Debug, Clone)]
struct MaskCnn {
    w1: Tensor,
    b1: Tensor,
    w2: Tensor,
    b2: Tensor,
}

#[derive(Debug, Clone)]
pub struct MaskEncoder {
    kind: MaskEncoding,
    grid: (usize, usize),
    cnn: Option<MaskCnn>,
}

impl MaskEncoder {
    pub fn new(kind: MaskEncoding, grid: (usize, usize), vb: VarBuilder) -> Result<Self> {
        let cnn = if kind == MaskEncoding::Mask {
            let init = |fan_in: usize| crate::nn::init::linear_weight(fan_in);
            Some(MaskCnn {
                w1: vb.get_with_hints((8, 1, 3, 3), "cnn.conv1.weight", init(9))?,
                b1: vb.get_with_hints(8, "cnn.conv1.bias", candle_nn::Init::Const(0.0))?,
                w2: vb.get_with_hints((CNN_OUT, 8, 3, 3), "cnn.conv2.weight", init(72))?,
                b2: vb.get_with_hints(CNN_OUT, "cnn.conv2.bias", candle_nn::Init::Const(0.0))?,
            })
        } else {
            None
        };
        Ok(Self { kind, grid, cnn })
    }

    /// `masks` `(B, K, N)` (each slot's soft mask over the N = h·w patches) → `(B, K, dim)`.
    pub fn forward(&self, masks: &Tensor) -> Result<Tensor> {
        let (b, k, n) = masks.dims3()?;
        let (h, w) = self.grid;
        if n != h * w {
            candle_core::bail!("masks over {n} patches, the encoder expects a {h}x{w} grid");
        }
        let dev = masks.device();
        match self.kind {
            MaskEncoding::None => Tensor::zeros((b, k, 0), masks.dtype(), dev),
            MaskEncoding::Center => {
                let (xs, ys) = grid_coords(h, w, dev)?;
                let mass = (masks.sum_keepdim(D::Minus1)? + 1e-8)?;
                let wgt = masks.broadcast_div(&mass)?;
                let cx = wgt.broadcast_mul(&xs)?.sum_keepdim(D::Minus1)?;
                let cy = wgt.broadcast_mul(&ys)?.sum_keepdim(D::Minus1)?;
                Tensor::cat(&[cx, cy], D::Minus1)
            }
            MaskEncoding::Bbox => {
                let (xs, ys) = grid_coords(h, w, dev)?;
                let peak = masks.max_keepdim(D::Minus1)?;
                let inside = masks.broadcast_ge(&(peak * 0.5)?)?;
                let big = Tensor::full(2f32, (b, k, n), dev)?;
                let pick = |c: &Tensor, sign: f64| -> Result<Tensor> {
                    // min of sign·c over inside patches, then sign back: min for +1, max for −1.
                    let v = (c.broadcast_as((b, k, n))? * sign)?;
                    inside.where_cond(&v, &big)?.min_keepdim(D::Minus1)? * sign
                };
                Tensor::cat(
                    &[
                        pick(&xs, 1.0)?,
                        pick(&ys, 1.0)?,
                        pick(&xs, -1.0)?,
                        pick(&ys, -1.0)?,
                    ],
                    D::Minus1,
                )
            }
            MaskEncoding::Mask => {
                let c = self.cnn.as_ref().expect("built with a CNN");
                let x = masks.reshape((b * k, 1, h, w))?;
                let x = x
                    .conv2d(&c.w1, 1, 1, 1, 1)?
                    .broadcast_add(&c.b1.reshape((1, 8, 1, 1))?)?
                    .relu()?;
                let x = x
                    .conv2d(&c.w2, 1, 2, 1, 1)?
                    .broadcast_add(&c.b2.reshape((1, CNN_OUT, 1, 1))?)?
                    .relu()?;
                x.mean(D::Minus1)?.mean(D::Minus1)?.reshape((b, k, CNN_OUT))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn one_hot_masks() -> Tensor {
        // 1 image, 2 slots over a 2×4 grid: slot 0 on patch (row 0, col 1), slot 1 on the
        // right column (patches 3 and 7).
        let mut m = vec![0f32; 16];
        m[1] = 1.0;
        m[8 + 3] = 0.5;
        m[8 + 7] = 0.5;
        Tensor::from_vec(m, (1, 2, 8), &Device::Cpu).unwrap()
    }

    fn encoder(kind: MaskEncoding) -> MaskEncoder {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, candle_core::DType::F32, &Device::Cpu);
        MaskEncoder::new(kind, (2, 4), vb).unwrap()
    }

    #[test]
    fn center_is_the_centre_of_mass_in_minus_one_to_one() {
        let c = encoder(MaskEncoding::Center)
            .forward(&one_hot_masks())
            .unwrap();
        let v: Vec<f32> = c.flatten_all().unwrap().to_vec1().unwrap();
        // col 1 of 4 → x = (1.5/4)·2 − 1 = −0.25; row 0 of 2 → y = −0.5.
        let want = [-0.25, -0.5, 0.75, 0.0];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }

    #[test]
    fn bbox_spans_the_patches_at_half_the_peak() {
        let c = encoder(MaskEncoding::Bbox)
            .forward(&one_hot_masks())
            .unwrap();
        let v: Vec<f32> = c.flatten_all().unwrap().to_vec1().unwrap();
        let want = [-0.25, -0.5, -0.25, -0.5, 0.75, -0.5, 0.75, 0.5];
        for (a, b) in v.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
    }

    #[test]
    fn mask_cnn_gives_its_width_per_slot() {
        let c = encoder(MaskEncoding::Mask)
            .forward(&one_hot_masks())
            .unwrap();
        assert_eq!(c.dims(), &[1, 2, CNN_OUT]);
        let e = encoder(MaskEncoding::None)
            .forward(&one_hot_masks())
            .unwrap();
        assert_eq!(e.dims(), &[1, 2, 0]);
    }
}
