//! Trainable variables created from a seeded generator, so that a run's initial weights are a
//! function of its seed (candle's CPU sampler cannot be seeded).
//!
//! [`trainable`] returns a `VarBuilder` over a `VarMap`: every tensor a constructor asks for is
//! created once from its `Init` hint (constant, normal, uniform) using our [`Rng`], registered in
//! the map, and returned as a `Var` that receives gradients. The same constructors load frozen
//! checkpoints, where the hints are ignored.

use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use crate::util::rng::Rng;

struct Seeded {
    map: VarMap,
    rng: Mutex<Rng>,
}

impl SimpleBackend for Seeded {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.map.data().lock().expect("varmap lock");
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!(
                    "variable {name}: asked for shape {s:?}, exists as {:?}",
                    v.shape()
                );
            }
            return Ok(v.as_tensor().clone());
        }
        let n = s.elem_count();
        let mut rng = self.rng.lock().expect("rng lock");
        let values: Vec<f32> = match h {
            Init::Const(c) => vec![c as f32; n],
            Init::Randn { mean, stdev } => rng.normal_vec(n, mean, stdev),
            Init::Uniform { lo, up } => rng.uniform_vec(n, lo, up),
            Init::Kaiming { .. } => {
                candle_core::bail!(
                    "variable {name}: give an explicit Uniform/Randn init (torch's rule)"
                )
            }
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        match self.map.data().lock().expect("varmap lock").get(name) {
            Some(v) => Ok(v.as_tensor().clone()),
            None => candle_core::bail!("variable {name} does not exist"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.map
            .data()
            .lock()
            .expect("varmap lock")
            .contains_key(name)
    }
}

/// A `VarBuilder` that creates seeded trainable variables in `map` (f32).
pub fn trainable(map: &VarMap, rng: Rng, device: &Device) -> VarBuilder<'static> {
    let backend: Box<dyn SimpleBackend> = Box::new(Seeded {
        map: map.clone(),
        rng: Mutex::new(rng),
    });
    VarBuilder::from_backend(backend, DType::F32, device.clone())
}

/// torch's default `nn.Linear` weight init: U(−1/√fan_in, 1/√fan_in).
pub fn linear_weight(fan_in: usize) -> Init {
    let b = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}

/// `xavier_uniform_` for a tensor whose fans are both `fan`.
pub fn xavier_uniform(fan_in: usize, fan_out: usize) -> Init {
    let b = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -b, up: b }
}
