//! LayerNorm over the last dimension, with the checkpoint's epsilon (never candle's default).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
            eps,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let trained = x.track_op() || self.weight.track_op() || self.bias.track_op();
        if trained {
            // The fused kernel has no backward pass in candle 0.11; this composite does.
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
        } else {
            let x = x.contiguous()?;
            candle_nn::ops::layer_norm(&x, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn fast_and_differentiable_paths_agree_and_grad_flows() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (3, 5, 8), &dev).unwrap();
        let w = Tensor::randn(1f32, 0.1, 8, &dev).unwrap();
        let b = Tensor::randn(0f32, 0.1, 8, &dev).unwrap();
        let ln = LayerNorm {
            weight: w.clone(),
            bias: b.clone(),
            eps: 1e-6,
        };
        let fast = ln.forward(&x).unwrap();
        let wv = Var::from_tensor(&w).unwrap();
        let ln2 = LayerNorm {
            weight: wv.as_tensor().clone(),
            bias: b,
            eps: 1e-6,
        };
        let slow = ln2.forward(&x).unwrap();
        let diff = (fast - &slow).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
        let grads = slow.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(wv.as_tensor()).expect("weight gets a gradient");
        assert_eq!(g.dtype(), DType::F32);
    }
}
