//! Normalisation of actions and proprioception from dataset statistics, stored with the policy
//! so that training and deployment map values the same way (LeRobot's `Normalize` /
//! `Unnormalize`). `min_max` maps each feature's demo range to [-1, 1] (what the GMM head's tanh
//! means need); `mean_std` z-scores; `identity` leaves values as they are. A feature that never
//! varies in the demos (e.g. MetaWorld's unused dims) gets a unit scale instead of a division by
//! zero.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    #[default]
    MinMax,
    MeanStd,
    Identity,
}

/// Per-feature statistics of one quantity over every demo step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub min: Vec<f32>,
    pub max: Vec<f32>,
}

impl Stats {
    /// Statistics of `rows` (each of the same width; at least one row).
    pub fn of<'a>(rows: impl IntoIterator<Item = &'a [f32]>) -> Option<Self> {
        let mut n = 0f64;
        let mut sum: Vec<f64> = Vec::new();
        let mut sq: Vec<f64> = Vec::new();
        let mut min: Vec<f32> = Vec::new();
        let mut max: Vec<f32> = Vec::new();
        for r in rows {
            if sum.is_empty() {
                sum = vec![0.0; r.len()];
                sq = vec![0.0; r.len()];
                min = vec![f32::INFINITY; r.len()];
                max = vec![f32::NEG_INFINITY; r.len()];
            }
            for (i, &v) in r.iter().enumerate() {
                sum[i] += v as f64;
                sq[i] += (v as f64) * (v as f64);
                min[i] = min[i].min(v);
                max[i] = max[i].max(v);
            }
            n += 1.0;
        }
        if n == 0.0 {
            return None;
        }
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sum
            .iter()
            .zip(&sq)
            .map(|(s, q)| ((q / n - (s / n).powi(2)).max(0.0)).sqrt() as f32)
            .collect();
        Some(Self {
            mean,
            std,
            min,
            max,
        })
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

/// A feature that varies by less than this is treated as constant.
const EPS: f32 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mode: NormMode,
    pub stats: Stats,
}

impl Normalizer {
    pub fn new(mode: NormMode, stats: Stats) -> Self {
        Self { mode, stats }
    }

    /// (offset, scale) of feature i: `normalised = (x − offset) / scale`.
    fn affine(&self, i: usize) -> (f32, f32) {
        let s = &self.stats;
        match self.mode {
            NormMode::Identity => (0.0, 1.0),
            NormMode::MeanStd => (s.mean[i], if s.std[i] > EPS { s.std[i] } else { 1.0 }),
            NormMode::MinMax => {
                let half = (s.max[i] - s.min[i]) / 2.0;
                (
                    (s.max[i] + s.min[i]) / 2.0,
                    if half > EPS { half } else { 1.0 },
                )
            }
        }
    }

    pub fn normalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (o, s) = self.affine(i);
                (v - o) / s
            })
            .collect()
    }

    pub fn unnormalize(&self, x: &[f32]) -> Vec<f32> {
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let (o, s) = self.affine(i % self.stats.dim());
                v * s + o
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows() -> Vec<Vec<f32>> {
        vec![
            vec![0.0, 5.0, 2.0],
            vec![1.0, 5.0, -2.0],
            vec![3.0, 5.0, 0.0],
        ]
    }

    #[test]
    fn stats_by_hand() {
        let r = rows();
        let s = Stats::of(r.iter().map(Vec::as_slice)).unwrap();
        assert_eq!(s.min, vec![0.0, 5.0, -2.0]);
        assert_eq!(s.max, vec![3.0, 5.0, 2.0]);
        assert!((s.mean[0] - 4.0 / 3.0).abs() < 1e-6);
        // population std of (0, 1, 3): sqrt(14/9)
        assert!((s.std[0] - (14.0f32 / 9.0).sqrt()).abs() < 1e-6);
        assert_eq!(s.std[1], 0.0);
    }

    #[test]
    fn every_mode_round_trips_and_min_max_spans_minus_one_to_one() {
        let r = rows();
        let s = Stats::of(r.iter().map(Vec::as_slice)).unwrap();
        for mode in [NormMode::MinMax, NormMode::MeanStd, NormMode::Identity] {
            let n = Normalizer::new(mode, s.clone());
            for row in &r {
                let back = n.unnormalize(&n.normalize(row));
                for (a, b) in back.iter().zip(row) {
                    assert!((a - b).abs() < 1e-5, "{mode:?}: {back:?} vs {row:?}");
                }
            }
        }
        let n = Normalizer::new(NormMode::MinMax, s);
        assert_eq!(n.normalize(&[0.0, 5.0, -2.0]), vec![-1.0, 0.0, -1.0]);
        assert_eq!(n.normalize(&[3.0, 5.0, 2.0]), vec![1.0, 0.0, 1.0]);
    }
}
