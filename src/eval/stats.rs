//! Success-rate statistics: the Wilson score interval (Wilson 1927), the interval robot-learning
//! papers should put next to a success rate over 50 rollouts. Unlike the normal approximation
//! p ± z·sqrt(p(1-p)/n) it stays inside [0, 1] and is not zero-width at 0/n or n/n, which are
//! common outcomes here.

use serde::{Deserialize, Serialize};

/// z for a two-sided 95% interval (the 0.975 quantile of the standard normal).
pub const Z95: f64 = 1.959_963_984_540_054;

/// A success rate over `n` binary outcomes with its Wilson 95% interval (fractions in [0, 1]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub successes: usize,
    pub n: usize,
    /// `successes / n`; `None` when `n == 0`.
    pub rate: Option<f64>,
    pub lo: Option<f64>,
    pub hi: Option<f64>,
}

impl Rate {
    pub fn new(successes: usize, n: usize) -> Self {
        assert!(successes <= n, "{successes} successes out of {n}");
        let (lo, hi) = match wilson(successes, n, Z95) {
            Some((lo, hi)) => (Some(lo), Some(hi)),
            None => (None, None),
        };
        Self {
            successes,
            n,
            rate: (n > 0).then(|| successes as f64 / n as f64),
            lo,
            hi,
        }
    }

    /// Whether two rates' 95% intervals overlap: then the data cannot tell them apart at this n
    /// (a conservative test; a difference with disjoint intervals is certainly resolved).
    pub fn overlaps(&self, other: &Rate) -> bool {
        match (self.lo, self.hi, other.lo, other.hi) {
            (Some(a0), Some(a1), Some(b0), Some(b1)) => a0 <= b1 && b0 <= a1,
            _ => true,
        }
    }
}

/// The Wilson score interval of `successes` out of `n` at quantile `z`; `None` for `n == 0`.
///
/// centre = (p + z²/2n) / (1 + z²/n), half-width = z/(1 + z²/n) · sqrt(p(1−p)/n + z²/4n²).
pub fn wilson(successes: usize, n: usize, z: f64) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    let n_f = n as f64;
    let p = successes as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z / denom * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt();
    // At 0/n the lower bound is 0 and at n/n the upper is 1 exactly (centre = half there);
    // rounding would put them a hair off, and a table would show 99.99… as "100.0" anyway.
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if successes == n {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    Some((lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 5e-5, "{a} vs {b}");
    }

    #[test]
    fn wilson_matches_hand_computed_values() {
        // 37/50 by hand: p = 0.74, z² = 3.841459, z²/n = 0.0768292;
        // centre = (0.74 + 0.0384146) / 1.0768292 = 0.722877;
        // half = 1.959964 / 1.0768292 · sqrt(0.74·0.26/50 + 3.841459/10000)
        //      = 1.820125 · sqrt(0.003848 + 0.000384146) = 1.820125 · 0.0650550 = 0.118408;
        // interval [0.604468, 0.841285].
        let (lo, hi) = wilson(37, 50, Z95).unwrap();
        close(lo, 0.604468);
        close(hi, 0.841285);
        // 0/10: centre = half = (z²/20)/(1 + z²/10) = 0.192073/1.384146 = 0.138767 → [0, 0.277533].
        let (lo, hi) = wilson(0, 10, Z95).unwrap();
        assert_eq!(lo, 0.0);
        close(hi, 0.277533);
        // n/n mirrors 0/n.
        let (lo, hi) = wilson(10, 10, Z95).unwrap();
        close(lo, 1.0 - 0.277533);
        assert_eq!(hi, 1.0);
        assert!(wilson(0, 0, Z95).is_none());
    }

    #[test]
    fn overlap_tells_resolved_from_unresolved_differences() {
        // 45/50 vs 40/50: [0.786, 0.957] and [0.670, 0.888] overlap → not resolved.
        assert!(Rate::new(45, 50).overlaps(&Rate::new(40, 50)));
        // 45/50 vs 20/50: [0.786, 0.957] and [0.276, 0.538] do not.
        assert!(!Rate::new(45, 50).overlaps(&Rate::new(20, 50)));
        let r = Rate::new(0, 0);
        assert_eq!(r.rate, None);
        assert!(r.overlaps(&Rate::new(5, 5)));
    }
}
