//! The MLPs of DINOSAUR (OCLF `build_mlp` / `build_two_layer_mlp`): an optional initial LayerNorm,
//! Linear layers with ReLU between them and none after the last, zero-initialised biases, and an
//! optional residual connection (`x + f(x)`, OCLF `wrappers.Residual`).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::norm::LayerNorm;
use super::Linear;

#[derive(Debug, Clone)]
pub struct Mlp {
    norm: Option<LayerNorm>,
    layers: Vec<Linear>,
    residual: bool,
}

impl Mlp {
    /// `dims` = [in, hidden…, out]. Variables are named `norm`, `layers.0`, `layers.1`, ….
    pub fn new(
        dims: &[usize],
        initial_norm: bool,
        residual: bool,
        ln_eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        if dims.len() < 2 {
            candle_core::bail!("an MLP needs at least input and output widths, got {dims:?}");
        }
        if residual && dims[0] != dims[dims.len() - 1] {
            candle_core::bail!("a residual MLP must keep its width, got {dims:?}");
        }
        let norm = if initial_norm {
            Some(LayerNorm::new(dims[0], ln_eps, vb.pp("norm"))?)
        } else {
            None
        };
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| Linear::new(w[0], w[1], true, vb.pp(format!("layers.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            norm,
            layers,
            residual,
        })
    }

    /// The Linear layers in order (ReLU between consecutive ones, none after the last).
    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Layers `from..` applied to `h`, which must already be the activated output of layer
    /// `from - 1` (or the input when `from == 0`, skipping the initial norm and the residual):
    /// lets a caller compute the first layer more cheaply (the decoder's `W·slot + W·pos`).
    pub fn forward_from(&self, from: usize, h: &Tensor) -> Result<Tensor> {
        let last = self.layers.len() - 1;
        let mut h = h.clone();
        for (i, l) in self.layers.iter().enumerate().skip(from) {
            h = l.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = match &self.norm {
            Some(n) => n.forward(x)?,
            None => x.clone(),
        };
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        if self.residual {
            x + h
        } else {
            Ok(h)
        }
    }
}
