//! Global-norm gradient clipping on a `GradStore`, as `torch.nn.utils.clip_grad_norm_`:
//! scale every gradient by `min(1, max_norm / (‖g‖ + 1e-6))`.

use candle_core::backprop::GradStore;
use candle_core::{Result, Var};

/// Clip in place; returns the norm before clipping.
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl Iterator<Item = &'a Var> + Clone,
    max_norm: f64,
) -> Result<f64> {
    let mut sq = 0f64;
    for v in vars.clone() {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .sqr()?
                .sum_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_scalar::<f64>()?;
        }
    }
    let norm = sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * coef)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn clips_to_max_norm_and_reports_the_norm() {
        let a = Var::new(&[3f32], &Device::Cpu).unwrap();
        let b = Var::new(&[4f32], &Device::Cpu).unwrap();
        // loss = a²/2·… chosen so that the gradients are (3, 4): norm 5.
        let loss = ((a.as_tensor().sqr().unwrap() * 0.5).unwrap()
            + (b.as_tensor().sqr().unwrap() * 0.5).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
        let mut g = loss.backward().unwrap();
        let vars = [a.clone(), b.clone()];
        let n = clip_grad_norm(&mut g, vars.iter(), 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-6);
        let ga: f32 = g.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        let gb: f32 = g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(((ga * ga + gb * gb).sqrt() - 1.0).abs() < 1e-5);
    }
}
