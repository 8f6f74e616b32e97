//! The k-means baseline of object discovery: each image's frozen DINOv2 patch tokens clustered
//! into K groups (K = the module's slot count), k-means++ seeding from a seeded generator, then
//! Lloyd's iterations to a fixed point. A cluster's one-hot map over the patch grid stands where a
//! slot's soft mask would, so it is upsampled and scored by exactly the same code
//! ([`super::discovery::score_masks`]). No learning, no conditioning: what the frozen features
//! already separate.

use candle_core::{DType, Tensor};

use crate::util::rng::Rng;

/// Lloyd's iterations at most (a 256-token image converges in far fewer).
pub const MAX_ITERS: usize = 100;

/// Squared Euclidean distance.
fn dist2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Cluster the `n` rows of `points` (`n × f`, row-major) into `k` clusters; returns each row's
/// cluster. Seeding is k-means++ (the first centre uniform, each next one drawn with probability
/// proportional to the squared distance to the nearest centre so far); then assignment and mean
/// updates alternate until no assignment changes or `max_iters`. A cluster that empties keeps its
/// centre (its mask is then empty, as an unused slot's is). Ties go to the lower cluster index.
pub fn kmeans(
    points: &[f32],
    n: usize,
    f: usize,
    k: usize,
    max_iters: usize,
    rng: &mut Rng,
) -> Vec<usize> {
    assert_eq!(points.len(), n * f, "points are n × f");
    assert!(k > 0 && n > 0, "k-means needs points and clusters");
    let row = |i: usize| &points[i * f..(i + 1) * f];
    let mut centres: Vec<f32> = Vec::with_capacity(k * f);
    let first = (rng.uniform() * n as f64) as usize;
    centres.extend_from_slice(row(first.min(n - 1)));
    let mut nearest: Vec<f32> = (0..n).map(|i| dist2(row(i), &centres[..f])).collect();
    for _ in 1..k {
        let total: f64 = nearest.iter().map(|&d| d as f64).sum();
        let pick = if total > 0.0 {
            let mut u = rng.uniform() * total;
            let mut j = n - 1;
            for (i, &d) in nearest.iter().enumerate() {
                u -= d as f64;
                if u < 0.0 {
                    j = i;
                    break;
                }
            }
            j
        } else {
            // Fewer distinct points than clusters: the extra centres duplicate one and stay empty.
            0
        };
        centres.extend_from_slice(row(pick));
        let c = centres.len() / f - 1;
        for (i, d) in nearest.iter_mut().enumerate() {
            *d = d.min(dist2(row(i), &centres[c * f..(c + 1) * f]));
        }
    }
    let mut labels = vec![usize::MAX; n];
    for _ in 0..max_iters.max(1) {
        let mut changed = false;
        for (i, l) in labels.iter_mut().enumerate() {
            let mut best = (f32::INFINITY, 0);
            for c in 0..k {
                let d = dist2(row(i), &centres[c * f..(c + 1) * f]);
                if d < best.0 {
                    best = (d, c);
                }
            }
            if *l != best.1 {
                *l = best.1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        let mut sums = vec![0f64; k * f];
        let mut counts = vec![0usize; k];
        for (i, &l) in labels.iter().enumerate() {
            counts[l] += 1;
            for (s, &x) in sums[l * f..(l + 1) * f].iter_mut().zip(row(i)) {
                *s += x as f64;
            }
        }
        for c in 0..k {
            if counts[c] > 0 {
                for j in 0..f {
                    centres[c * f + j] = (sums[c * f + j] / counts[c] as f64) as f32;
                }
            }
        }
    }
    labels
}

/// Per-image k-means masks of `features` `(B, N, F)` on a `grid` of N patches: `(B, K, g_h, g_w)`
/// one-hot values and that shape, as [`super::discovery::predict_masks`] returns slot masks.
/// Image i's generator is seeded by (`seed`, `first_index + i`), so a result does not depend on
/// how images are batched.
pub fn kmeans_masks(
    features: &Tensor,
    grid: (usize, usize),
    k: usize,
    seed: u64,
    first_index: usize,
) -> candle_core::Result<(Vec<f32>, Vec<usize>)> {
    let (b, n, f) = features.dims3()?;
    if n != grid.0 * grid.1 {
        candle_core::bail!("k-means: {n} tokens per image, the grid is {grid:?}");
    }
    let all: Vec<f32> = features.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let mut out = vec![0f32; b * k * n];
    for i in 0..b {
        let mut rng = Rng::stream(
            seed ^ ((first_index + i) as u64).wrapping_mul(0x9E37_79B9),
            "kmeans",
        );
        let labels = kmeans(
            &all[i * n * f..(i + 1) * n * f],
            n,
            f,
            k,
            MAX_ITERS,
            &mut rng,
        );
        for (p, &c) in labels.iter().enumerate() {
            out[(i * k + c) * n + p] = 1.0;
        }
    }
    Ok((out, vec![b, k, grid.0, grid.1]))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two objects on a background, in features that separate them: the left 4 columns of an
    /// 8 × 8 grid near one vector, a 2 × 2 square near another, the rest near a third. k-means
    /// with K = 3 must return exactly these three regions, whatever the seed.
    #[test]
    fn recovers_three_separated_regions_exactly() {
        let (g, f) = (8usize, 6usize);
        let protos = [
            [1.0f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 3.0, 0.0, 1.0, 0.0],
            [0.0, -2.0, 0.0, 0.0, 0.0, 2.0],
        ];
        let region = |y: usize, x: usize| {
            if x < 4 {
                0
            } else if (2..4).contains(&y) && (5..7).contains(&x) {
                1
            } else {
                2
            }
        };
        let mut noise = Rng::new(7);
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        for y in 0..g {
            for x in 0..g {
                let r = region(y, x);
                truth.push(r);
                for &v in &protos[r] {
                    pts.push(v + 0.05 * noise.normal() as f32);
                }
            }
        }
        for seed in 0..10 {
            let labels = kmeans(&pts, g * g, f, 3, MAX_ITERS, &mut Rng::new(seed));
            // Same partition up to the clusters' numbering.
            let mut map = [usize::MAX; 3];
            for (&l, &t) in labels.iter().zip(&truth) {
                if map[t] == usize::MAX {
                    map[t] = l;
                }
                assert_eq!(map[t], l, "seed {seed}: region {t} split");
            }
            assert!(map[0] != map[1] && map[1] != map[2] && map[0] != map[2]);
        }
        // Through the mask path: one-hot, every patch in exactly one mask, same partition.
        let feats = Tensor::from_slice(&pts, (1, g * g, f), &candle_core::Device::Cpu).unwrap();
        let (m, shape) = kmeans_masks(&feats, (g, g), 3, 0, 0).unwrap();
        assert_eq!(shape, vec![1, 3, g, g]);
        for p in 0..g * g {
            let on: Vec<usize> = (0..3).filter(|&c| m[c * g * g + p] == 1.0).collect();
            assert_eq!(on.len(), 1);
        }
        assert_eq!(m.iter().filter(|&&v| v == 1.0).count(), g * g);
    }

    #[test]
    fn more_clusters_than_distinct_points_leaves_clusters_empty() {
        let pts = vec![1.0f32, 1.0, 1.0, 1.0, 5.0, 5.0];
        let labels = kmeans(&pts, 3, 2, 4, MAX_ITERS, &mut Rng::new(0));
        assert_eq!(labels[0], labels[1]);
        assert_ne!(labels[0], labels[2]);
        assert!(labels.iter().all(|&l| l < 4));
    }

    #[test]
    fn same_seed_same_labels() {
        let mut r = Rng::new(3);
        let pts: Vec<f32> = (0..50 * 4).map(|_| r.normal() as f32).collect();
        let a = kmeans(&pts, 50, 4, 5, MAX_ITERS, &mut Rng::new(11));
        let b = kmeans(&pts, 50, 4, 5, MAX_ITERS, &mut Rng::new(11));
        assert_eq!(a, b);
    }
}
