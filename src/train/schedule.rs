//! Learning-rate schedules, pure functions of the step.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleConfig {
    /// Peak learning rate (paper: 4e-4).
    pub lr: f64,
    /// Linear warmup steps (paper: 10,000).
    pub warmup_steps: u64,
    /// Learning rate at the end of the cosine decay.
    #[serde(default)]
    pub min_lr: f64,
}

/// Linear warmup to `lr` over `warmup_steps` (the first step already moves: `(s+1)/warmup`),
/// then cosine decay to `min_lr` at `total_steps`.
pub fn warmup_cosine(cfg: &ScheduleConfig, step: u64, total_steps: u64) -> f64 {
    if step < cfg.warmup_steps {
        return cfg.lr * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let span = total_steps.saturating_sub(cfg.warmup_steps).max(1) as f64;
    let p = ((step - cfg.warmup_steps) as f64 / span).min(1.0);
    cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + (std::f64::consts::PI * p).cos())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine() {
        let c = ScheduleConfig {
            lr: 4e-4,
            warmup_steps: 10,
            min_lr: 0.0,
        };
        assert!((warmup_cosine(&c, 0, 110) - 4e-5).abs() < 1e-12);
        assert!((warmup_cosine(&c, 9, 110) - 4e-4).abs() < 1e-12);
        assert!((warmup_cosine(&c, 10, 110) - 4e-4).abs() < 1e-12);
        assert!((warmup_cosine(&c, 60, 110) - 2e-4).abs() < 1e-12);
        assert!(warmup_cosine(&c, 110, 110).abs() < 1e-12);
        assert!(warmup_cosine(&c, 500, 110).abs() < 1e-12);
    }
}
