//! `torch.nn.GRUCell` with torch's gate equations and parameter layout:
//! `r = σ(W_ir x + b_ir + W_hr h + b_hr)`, `z = σ(W_iz x + b_iz + W_hz h + b_hz)`,
//! `n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`;
//! `weight_ih` `(3H, I)` and `weight_hh` `(3H, H)` stack the (r, z, n) rows. Init U(−1/√H, 1/√H).

use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::matmul;

#[derive(Debug, Clone)]
pub struct GruCell {
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    hidden: usize,
}

impl GruCell {
    pub fn new(input: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let b = 1.0 / (hidden as f64).sqrt();
        let init = Init::Uniform { lo: -b, up: b };
        Ok(Self {
            weight_ih: vb.get_with_hints((3 * hidden, input), "weight_ih", init)?,
            weight_hh: vb.get_with_hints((3 * hidden, hidden), "weight_hh", init)?,
            bias_ih: vb.get_with_hints(3 * hidden, "bias_ih", init)?,
            bias_hh: vb.get_with_hints(3 * hidden, "bias_hh", init)?,
            hidden,
        })
    }

    /// One step on `x` `(…, I)` and `h` `(…, H)`.
    pub fn forward(&self, x: &Tensor, h: &Tensor) -> Result<Tensor> {
        let gi = matmul(x, &self.weight_ih.t()?)?.broadcast_add(&self.bias_ih)?;
        let gh = matmul(h, &self.weight_hh.t()?)?.broadcast_add(&self.bias_hh)?;
        let hs = self.hidden;
        let part = |t: &Tensor, i: usize| t.narrow(D::Minus1, i * hs, hs);
        let r = candle_nn::ops::sigmoid(&(part(&gi, 0)? + part(&gh, 0)?)?)?;
        let z = candle_nn::ops::sigmoid(&(part(&gi, 1)? + part(&gh, 1)?)?)?;
        let n = (part(&gi, 2)? + (r * part(&gh, 2)?)?)?.tanh()?;
        // h' = (1 - z) n + z h = n + z (h - n)
        &n + (z * (h - &n)?)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    #[test]
    fn matches_hand_computed_scalar_gru() {
        // I = H = 1 with chosen weights: r = σ(0.5·1 + 0.1 + 0.2·2 + 0) = σ(1.0),
        // z = σ(-0.3 + 0 + 0.4·2 + 0.1) = σ(0.6), n = tanh(0.7 + 0.05 + r·(0.1·2 − 0.1)),
        // h' = (1 − z) n + 2 z.
        let dev = Device::Cpu;
        let mut m = HashMap::new();
        m.insert(
            "weight_ih".to_string(),
            Tensor::new(&[[0.5f32], [-0.3], [0.7]], &dev).unwrap(),
        );
        m.insert(
            "weight_hh".to_string(),
            Tensor::new(&[[0.2f32], [0.4], [0.1]], &dev).unwrap(),
        );
        m.insert(
            "bias_ih".to_string(),
            Tensor::new(&[0.1f32, 0.0, 0.05], &dev).unwrap(),
        );
        m.insert(
            "bias_hh".to_string(),
            Tensor::new(&[0.0f32, 0.1, -0.1], &dev).unwrap(),
        );
        let gru = GruCell::new(1, 1, VarBuilder::from_tensors(m, DType::F32, &dev)).unwrap();
        let x = Tensor::new(&[[1f32]], &dev).unwrap();
        let h = Tensor::new(&[[2f32]], &dev).unwrap();
        let got: f32 = gru
            .forward(&x, &h)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
        let z = sig(0.6);
        let n = (0.75 + sig(1.0) * 0.1).tanh();
        let want = (1.0 - z) * n + 2.0 * z;
        assert!((got as f64 - want).abs() < 1e-6, "{got} vs {want}");
    }
}
