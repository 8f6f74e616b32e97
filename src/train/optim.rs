//! AdamW with decoupled weight decay, as `torch.optim.AdamW` computes it, with a state (moments
//! and step) that can be saved and restored so a resumed run continues bit for bit.
//!
//! `θ ← θ(1 − lr·wd)`, `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
//! `θ ← θ − (lr / (1−β₁ᵗ)) · m / (√v / √(1−β₂ᵗ) + ε)`. Variables without a gradient are skipped,
//! as torch skips parameters whose `.grad` is `None`.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// torch's defaults.
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

pub struct AdamW {
    cfg: AdamWConfig,
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: u64,
}

impl AdamW {
    /// Over every variable of `map`, in name order (so the state layout is stable).
    pub fn new(map: &VarMap, cfg: AdamWConfig) -> Result<Self> {
        let mut vars: Vec<(String, Var)> = map
            .data()
            .lock()
            .expect("varmap lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            vars,
            m,
            v,
            step: 0,
        })
    }

    pub fn vars(&self) -> impl Iterator<Item = &Var> + Clone {
        self.vars.iter().map(|(_, v)| v)
    }

    pub fn apply(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.cfg.beta1, self.cfg.beta2);
        let bc1 = 1.0 - b1.powi(t);
        let bc2 = 1.0 - b2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let m = ((&self.m[i] * b1)? + (g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let theta = (var.as_tensor() * (1.0 - lr * self.cfg.weight_decay))?;
            let denom = ((v.sqrt()? / bc2.sqrt())? + self.cfg.eps)?;
            let update = ((&m / denom)? * (lr / bc1))?;
            var.set(&(theta - update)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<var>`, `v.<var>`).
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out
    }

    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, step: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            for (which, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{which}.{name}");
                let Some(t) = tensors.get(&key) else {
                    candle_core::bail!("optimizer state lacks `{key}`");
                };
                if t.dims() != var.dims() {
                    candle_core::bail!(
                        "optimizer state `{key}` has shape {:?}, the variable {:?}",
                        t.dims(),
                        var.dims()
                    );
                }
                *slot = t.to_device(var.device())?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_torch_adamw_on_a_scalar() {
        // torch: p = tensor([1.0]); AdamW([p], lr=0.1, weight_decay=0.01); loss = p², two steps.
        // Step 1: g = 2, p ← 1·(1 − 0.001) − 0.1·sign = 0.899.
        // Step 2: g = 1.798, m = 0.1·(0.9·2 + 1.798)…, computed below in f64 exactly as torch does.
        let map = VarMap::new();
        let p = Var::new(&[1f32], &Device::Cpu).unwrap();
        map.data().lock().unwrap().insert("p".into(), p.clone());
        let mut opt = AdamW::new(&map, AdamWConfig::default()).unwrap();
        let (lr, wd, b1, b2, eps) = (0.1f64, 0.01, 0.9, 0.999, 1e-8);
        let (mut th, mut m, mut v) = (1f64, 0f64, 0f64);
        for t in 1..=2 {
            let loss = p.as_tensor().sqr().unwrap().sum_all().unwrap();
            let grads = loss.backward().unwrap();
            opt.apply(&grads, lr).unwrap();
            let g = 2.0 * th;
            th *= 1.0 - lr * wd;
            m = b1 * m + (1.0 - b1) * g;
            v = b2 * v + (1.0 - b2) * g * g;
            let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
            th -= lr / bc1 * m / (v.sqrt() / bc2.sqrt() + eps);
        }
        let got = p.as_tensor().to_vec1::<f32>().unwrap()[0] as f64;
        assert!((got - th).abs() < 1e-6, "{got} vs {th}");
        assert!(
            (th - 0.899).abs() > 0.05,
            "two steps moved further than one"
        );
    }
}
