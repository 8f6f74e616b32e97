//! Paired statistics of `storm report`: two evaluations that played the same episodes (same task,
//! setting and episode seed: the simulator's initial state and the shift's draw are functions of
//! these) are paired, and a paired test sees far smaller differences than two independent
//! intervals can.
//!
//! - [`mcnemar_exact`]: McNemar's exact test, the two-sided binomial test of the discordant pairs
//!   b (this model succeeded, the baseline failed) and c (the reverse) against p = 1/2; the value
//!   of `scipy.stats.binomtest(min(b, c), b + c).pvalue` and of statsmodels'
//!   `mcnemar(table, exact=True)`, with p = 1 for b = c = 0.
//! - [`SeedClusters`]: a mean over settings of a mean over tasks of a mean over episodes (the ID
//!   and OOD means of [`super::results`]), with a percentile bootstrap that resamples episode
//!   seeds, each seed with all of its tasks and settings: one seed under three shifts is one
//!   draw of the initial states, not three independent episodes.
//! - [`compare`]: the pairs of two sets of outcomes, their McNemar test and the bootstrapped
//!   paired difference.
//!
//! Every bootstrap draws [`RESAMPLES`] resamples from a generator seeded with
//! [`BOOTSTRAP_SEED`], so a report is reproducible to the digit.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use serde::{Deserialize, Serialize};

use crate::envs::Shift;
use crate::util::rng::Rng;

/// Bootstrap resamples behind every interval of the report.
pub const RESAMPLES: usize = 2000;
/// The bootstrap generator's seed (fixed, so that the same records give the same intervals).
pub const BOOTSTRAP_SEED: u64 = 0x5707_2025;

/// One episode's outcome, keyed as pairs are matched: `success` is `None` for a lost episode
/// (every attempt crashed or raised), which pairs with nothing.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Outcome {
    pub task: String,
    pub shift: Shift,
    pub seed: u64,
    pub success: Option<bool>,
}

impl Outcome {
    fn key(&self) -> (&str, Shift, u64) {
        (&self.task, self.shift, self.seed)
    }
}

/// `P(X <= k) · 2`, capped at 1, for X ~ Binomial(n, 1/2): the two-sided p-value of `k`
/// successes when `k <= n / 2` (the distribution is symmetric, so scipy's "outcomes at most as
/// likely as the observed one" are the two tails `<= k` and `>= n - k`). `n = 0` gives 1.
pub fn binomial_two_sided_half(k: usize, n: usize) -> f64 {
    assert!(k <= n, "{k} successes out of {n}");
    let k = k.min(n - k);
    // k = n/2, or k = (n − 1)/2 for odd n: the two tails cover every outcome, p = 1 exactly.
    if 2 * k + 1 >= n {
        return 1.0;
    }
    // Terms relative to the largest one, pmf(k) (k < n/2, so the pmf rises up to k), summed from
    // the smallest; pmf(k) itself through its logarithm so that large n does not underflow.
    let mut ln_pmf_k = -(n as f64) * std::f64::consts::LN_2;
    for j in 0..k {
        ln_pmf_k += ((n - j) as f64 / (j + 1) as f64).ln();
    }
    let mut ratios = Vec::with_capacity(k + 1);
    let mut r = 1.0f64;
    ratios.push(r);
    for j in (1..=k).rev() {
        // pmf(j − 1) / pmf(j) = j / (n − j + 1)
        r *= j as f64 / (n - j + 1) as f64;
        if r < 1e-300 {
            break;
        }
        ratios.push(r);
    }
    let sum: f64 = ratios.iter().rev().sum();
    (2.0 * ln_pmf_k.exp() * sum).min(1.0)
}

/// McNemar's exact test on the discordant counts `b` and `c` (two-sided).
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    binomial_two_sided_half(b.min(c), b + c)
}

/// The `q` quantile of sorted values by linear interpolation between order statistics (numpy's
/// default, "type 7").
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    assert!(!sorted.is_empty(), "quantile of nothing");
    let h = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// A (task, setting) cell, keyed (setting name, task) so that cells sort by setting.
type CellKey<'a> = (String, &'a str);

/// Values observed per (task, setting, episode seed), for the statistic "mean over settings of
/// the mean over tasks of the mean over the cell's episodes" (cells without episodes and
/// settings without cells are left out of their means, as the results tables do).
#[derive(Debug, Clone)]
pub struct SeedClusters {
    /// Setting index of each (task, setting) cell.
    cell_setting: Vec<usize>,
    settings: usize,
    /// Per episode seed (ascending): (cell, value) of each of its episodes.
    seeds: Vec<Vec<(usize, f64)>>,
}

impl SeedClusters {
    /// From `(task, setting, seed, value)` observations in any order: cells, settings and seeds
    /// are put in a canonical order, so the same observations give the same numbers.
    pub fn new<'a>(obs: impl IntoIterator<Item = (&'a str, Shift, u64, f64)>) -> Self {
        let mut by_seed: BTreeMap<u64, Vec<(CellKey<'a>, f64)>> = BTreeMap::new();
        for (task, shift, seed, v) in obs {
            by_seed
                .entry(seed)
                .or_default()
                .push(((shift.to_string(), task), v));
        }
        let cells: BTreeSet<CellKey> = by_seed.values().flatten().map(|(c, _)| c.clone()).collect();
        let cell_index: HashMap<CellKey, usize> = cells
            .iter()
            .cloned()
            .enumerate()
            .map(|(i, c)| (c, i))
            .collect();
        let settings: BTreeSet<&String> = cells.iter().map(|(s, _)| s).collect();
        let setting_index: HashMap<&String, usize> =
            settings.iter().enumerate().map(|(i, s)| (*s, i)).collect();
        let cell_setting = cells.iter().map(|(s, _)| setting_index[s]).collect();
        let seeds = by_seed
            .values()
            .map(|v| {
                let mut e: Vec<(usize, f64)> = v.iter().map(|(c, x)| (cell_index[c], *x)).collect();
                e.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
                e
            })
            .collect();
        Self {
            cell_setting,
            settings: settings.len(),
            seeds,
        }
    }

    /// Episode seeds observed.
    pub fn seeds(&self) -> usize {
        self.seeds.len()
    }

    /// The statistic with seed `i` counted `weight[i]` times; `None` without observations.
    fn statistic(&self, weight: &[u32]) -> Option<f64> {
        let cells = self.cell_setting.len();
        let (mut sum, mut n) = (vec![0.0f64; cells], vec![0u32; cells]);
        for (episodes, &w) in self.seeds.iter().zip(weight) {
            if w == 0 {
                continue;
            }
            for &(c, v) in episodes {
                sum[c] += w as f64 * v;
                n[c] += w;
            }
        }
        let (mut s_sum, mut s_n) = (vec![0.0f64; self.settings], vec![0u32; self.settings]);
        for ((&s, &k), &setting) in sum.iter().zip(&n).zip(&self.cell_setting) {
            if k > 0 {
                s_sum[setting] += s / k as f64;
                s_n[setting] += 1;
            }
        }
        let means: Vec<f64> = s_sum
            .iter()
            .zip(&s_n)
            .filter(|(_, k)| **k > 0)
            .map(|(s, &k)| s / k as f64)
            .collect();
        (!means.is_empty()).then(|| means.iter().sum::<f64>() / means.len() as f64)
    }

    /// The statistic on the observations as they are.
    pub fn estimate(&self) -> Option<f64> {
        self.statistic(&vec![1; self.seeds.len()])
    }

    /// The percentile bootstrap 95% interval: `resamples` times, draw as many seeds as observed
    /// with replacement (each bringing all its episodes), and take the 2.5% and 97.5% quantiles
    /// of the statistic. `None` without observations.
    pub fn interval(&self, resamples: usize, seed: u64) -> Option<[f64; 2]> {
        let n = self.seeds.len();
        if n == 0 || resamples == 0 {
            return None;
        }
        let mut rng = Rng::stream(seed, "seed-bootstrap");
        let mut weight = vec![0u32; n];
        let mut stats = Vec::with_capacity(resamples);
        for _ in 0..resamples {
            weight.iter_mut().for_each(|w| *w = 0);
            for _ in 0..n {
                weight[((rng.uniform() * n as f64) as usize).min(n - 1)] += 1;
            }
            if let Some(s) = self.statistic(&weight) {
                stats.push(s);
            }
        }
        stats.sort_by(f64::total_cmp);
        (!stats.is_empty()).then(|| [quantile(&stats, 0.025), quantile(&stats, 0.975)])
    }

    /// [`Self::interval`] with the report's resamples and seed.
    pub fn report_interval(&self) -> Option<[f64; 2]> {
        self.interval(RESAMPLES, BOOTSTRAP_SEED)
    }
}

/// The seed-bootstrap interval of the mean success over the settings `keep` selects, pooling the
/// given sets of outcomes (several training seeds of one model); lost episodes are left out.
pub fn success_interval(runs: &[&[Outcome]], keep: impl Fn(Shift) -> bool) -> Option<[f64; 2]> {
    SeedClusters::new(
        runs.iter()
            .flat_map(|r| r.iter())
            .filter(|o| keep(o.shift))
            .filter_map(|o| Some((o.task.as_str(), o.shift, o.seed, o.success? as u8 as f64))),
    )
    .report_interval()
}

/// A paired comparison of a model with the baseline on the episodes both finished.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Paired {
    /// Matched (task, setting, episode seed) pairs.
    pub pairs: usize,
    /// Distinct episode seeds among them (the bootstrap's units).
    pub seeds: usize,
    /// b: pairs the model solved and the baseline did not.
    pub only_this: usize,
    /// c: pairs the baseline solved and the model did not.
    pub only_base: usize,
    /// McNemar's exact two-sided p-value of (b, c).
    pub p_value: f64,
    /// Model minus baseline, as a fraction: the ID/OOD statistic of the per-pair differences
    /// (with every episode finished, the difference of the two means).
    pub difference: f64,
    /// Its seed-bootstrap 95% interval.
    pub interval: Option<[f64; 2]>,
}

/// Pair the episodes of `this` with those of `base` on (task, setting, episode seed), over the
/// settings `keep` selects: every set of `this` with every set of `base` (the sets are training
/// seeds of one model; a single baseline run is paired with each of the model's runs). `None`
/// when no episode pairs (the evaluations share no seed, task or setting): no test then, rather
/// than one on unmatched episodes.
pub fn compare(
    this: &[&[Outcome]],
    base: &[&[Outcome]],
    keep: impl Fn(Shift) -> bool,
) -> Option<Paired> {
    let mut obs: Vec<(&str, Shift, u64, f64)> = Vec::new();
    let (mut b, mut c) = (0, 0);
    for t in this {
        for s in base {
            let base_by: HashMap<(&str, Shift, u64), bool> = s
                .iter()
                .filter(|o| keep(o.shift))
                .filter_map(|o| Some((o.key(), o.success?)))
                .collect();
            for o in t.iter().filter(|o| keep(o.shift)) {
                let (Some(x), Some(&y)) = (o.success, base_by.get(&o.key())) else {
                    continue;
                };
                b += (x && !y) as usize;
                c += (!x && y) as usize;
                obs.push((
                    o.task.as_str(),
                    o.shift,
                    o.seed,
                    x as u8 as f64 - y as u8 as f64,
                ));
            }
        }
    }
    if obs.is_empty() {
        return None;
    }
    let pairs = obs.len();
    let clusters = SeedClusters::new(obs);
    Some(Paired {
        pairs,
        seeds: clusters.seeds(),
        only_this: b,
        only_base: c,
        p_value: mcnemar_exact(b, c),
        difference: clusters.estimate().expect("pairs were observed"),
        interval: clusters.report_interval(),
    })
}

/// The mean and the sample standard deviation (n − 1) of the per-training-seed values; the
/// deviation is `None` for fewer than two values.
pub fn mean_and_spread(values: &[f64]) -> Option<(f64, Option<f64>)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.len() > 1)
        .then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    Some((mean, sd))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mcnemar_by_hand() {
        // b = 0, c = 5: 2 · (1/2)^5 = 0.0625.
        assert!((mcnemar_exact(0, 5) - 0.0625).abs() < 1e-15);
        // b = 1, c = 9: 2 · (1 + 10) / 1024 = 0.021484375.
        assert!((mcnemar_exact(9, 1) - 0.021_484_375).abs() < 1e-15);
        // Ties and the empty table: nothing to tell apart.
        assert_eq!(mcnemar_exact(4, 4), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // b = 2, c = 3: 2 · (1 + 5 + 10) / 32 = 1.
        assert_eq!(mcnemar_exact(2, 3), 1.0);
    }

    #[test]
    fn quantile_interpolates_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 4.0);
        // h = 0.5 · 3 = 1.5 → 2.5
        assert_eq!(quantile(&v, 0.5), 2.5);
    }

    #[test]
    fn the_statistic_is_the_mean_over_settings_of_the_mean_over_tasks() {
        // none: a 1/2, b 1/1 → 0.75; texture: a 0/1 → 0; mean over settings 0.375.
        let obs = [
            ("a", Shift::None, 0, 1.0),
            ("a", Shift::None, 1, 0.0),
            ("b", Shift::None, 0, 1.0),
            ("a", Shift::Texture, 0, 0.0),
        ];
        let c = SeedClusters::new(obs);
        assert_eq!(c.seeds(), 2);
        assert_eq!(c.estimate(), Some(0.375));
        // Seed 1 drawn twice, seed 0 not: only cell a/none has episodes → 0.
        assert_eq!(c.statistic(&[0, 2]), Some(0.0));
        assert_eq!(SeedClusters::new([]).estimate(), None);
    }
}
