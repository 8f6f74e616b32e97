//! Object-discovery metrics as OCLF computes them (`ocl/metrics/masks.py`, `ocl/metrics/utils.py`;
//! docs/stage1.md#how-discovery-is-scored): pure per-image functions over a [`Contingency`] table,
//! and the [`MetricAccumulator`] (OCLF's `update` / `compute` over float64 state) that scores
//! batches of soft masks.
//!
//! Every metric here reads the same per-image table: `counts[g][k]`, the number of kept pixels
//! of GT mask `g` that the argmax gave to slot `k`, and `pred_sizes[k]`, the number of kept
//! pixels (GT-covered or not) given to slot `k`. Which pixels are kept differs per metric family:
//!
//! | metric | GT masks | pixels dropped |
//! |---|---|---|
//! | FG-ARI | instances | void, overlaps; pixels without GT contribute nothing |
//! | mBO^i, CorLoc, binding hits | instances | void, overlaps |
//! | mBO^c | class masks | void only (class masks are exclusive by construction) |

use candle_core::{DType, Tensor};

use super::masks::{GtMasks, ImageTargets, SoftMasks, Upsampler, NO_INSTANCE, OVERLAP};
use super::MetricError;

/// Pixel counts of GT masks (rows) against predicted slots (columns) in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Contingency {
    pub rows: usize,
    pub cols: usize,
    /// Row-major `(rows, cols)`: kept pixels of GT mask `g` labelled with slot `k`.
    pub counts: Vec<u64>,
    /// Per slot: every kept pixel labelled with it, GT-covered or not (the |prediction| of IoU).
    pub pred_sizes: Vec<u64>,
}

impl Contingency {
    pub fn new(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            counts: vec![0; rows * cols],
            pred_sizes: vec![0; cols],
        }
    }

    fn reset(&mut self, rows: usize, cols: usize) {
        self.rows = rows;
        self.cols = cols;
        self.counts.clear();
        self.counts.resize(rows * cols, 0);
        self.pred_sizes.clear();
        self.pred_sizes.resize(cols, 0);
    }

    /// Build from per-point labels: `pred[i]` is a slot in `0..n_pred`, `truth[i]` a GT cluster
    /// in `0..n_true` or `None` for a point without GT (background: kept for IoU, not for ARI).
    pub fn from_labels(
        pred: &[usize],
        truth: &[Option<usize>],
        n_pred: usize,
        n_true: usize,
    ) -> Self {
        assert_eq!(pred.len(), truth.len());
        let mut t = Self::new(n_true, n_pred);
        for (&p, &g) in pred.iter().zip(truth) {
            t.pred_sizes[p] += 1;
            if let Some(g) = g {
                t.counts[g * n_pred + p] += 1;
            }
        }
        t
    }

    pub fn row(&self, g: usize) -> &[u64] {
        &self.counts[g * self.cols..(g + 1) * self.cols]
    }

    /// Kept pixels of GT mask `g`.
    pub fn gt_size(&self, g: usize) -> u64 {
        self.row(g).iter().sum()
    }

    /// GT masks with at least one kept pixel (OCLF drops the others as padding).
    pub fn non_empty_rows(&self) -> usize {
        (0..self.rows).filter(|&g| self.gt_size(g) > 0).count()
    }
}

/// Adjusted Rand index over the GT-covered pixels of `t` (OCLF `adjusted_rand_index`, float64).
/// Returns 1 when the denominator is not positive: both sides one cluster, every cluster at
/// most one point, or no GT pixel at all (an empty image counts as 1.0 in OCLF).
pub fn adjusted_rand_index(t: &Contingency) -> f64 {
    let mut rindex = 0.0;
    let mut aindex = 0.0;
    let mut col = vec![0f64; t.cols];
    for g in 0..t.rows {
        let mut a = 0.0;
        for (k, &n) in t.row(g).iter().enumerate() {
            let n = n as f64;
            rindex += n * (n - 1.0);
            a += n;
            col[k] += n;
        }
        aindex += a * (a - 1.0);
    }
    let n_points: f64 = col.iter().sum();
    let bindex: f64 = col.iter().map(|b| b * (b - 1.0)).sum();
    // Same operations in the same order as OCLF, so the rare non-integer steps round alike.
    let expected = aindex * bindex / (n_points * (n_points - 1.0)).max(1.0);
    let max = (aindex + bindex) / 2.0;
    let denominator = max - expected;
    if denominator > 0.0 {
        (rindex - expected) / denominator
    } else {
        1.0
    }
}

/// IoU of GT mask `g` with slot `k`: intersection / union in float64, 0 when the union is empty
/// (OCLF `unsupervised_mask_iou`, `iou_empty = 0`).
pub fn iou(t: &Contingency, g: usize, k: usize) -> f64 {
    let inter = t.counts[g * t.cols + k];
    let union = t.pred_sizes[k] + t.gt_size(g) - inter;
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// For every non-empty GT mask, the best IoU over all slots (slots may be reused: the
/// `best_overlap` matching of OCLF's `AverageBestOverlapMetric`); empty masks are left out.
pub fn best_overlaps(t: &Contingency) -> Vec<f64> {
    (0..t.rows)
        .filter(|&g| t.gt_size(g) > 0)
        .map(|g| {
            (0..t.cols)
                .map(|k| iou(t, g, k))
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .collect()
}

/// Mean of the best overlaps, `None` when the image has no non-empty GT mask (OCLF skips it).
pub fn mean_best_overlap(t: &Contingency) -> Option<f64> {
    let best = best_overlaps(t);
    (!best.is_empty()).then(|| best.iter().sum::<f64>() / best.len() as f64)
}

/// CorLoc of one image: whether some GT mask has a best IoU above `threshold` (OCLF
/// `MaskCorLocMetric`), `None` when the image has no GT mask.
pub fn correct_localization(t: &Contingency, threshold: f64) -> Option<bool> {
    let best = best_overlaps(t);
    (!best.is_empty()).then(|| best.iter().any(|&v| v > threshold))
}

/// Hungarian matching, the exact algorithm of scipy's `linear_sum_assignment`
/// (`scipy/optimize/rectangular_lsap/rectangular_lsap.cpp`: Crouse's shortest augmenting path,
/// LAPJV-style), so that ties between equal IoUs (zeros against padding channels, say) are
/// broken the same way. `cost` is row-major `(nr, nc)`; returns the `(row, col)` pairs sorted
/// by row, `min(nr, nc)` of them.
pub fn linear_sum_assignment(
    cost: &[f64],
    nr: usize,
    nc: usize,
    maximize: bool,
) -> Vec<(usize, usize)> {
    assert_eq!(cost.len(), nr * nc);
    if nr == 0 || nc == 0 {
        return Vec::new();
    }
    // A tall matrix is solved transposed, as scipy does.
    let transpose = nc < nr;
    let (nr, nc) = if transpose { (nc, nr) } else { (nr, nc) };
    let mut c = vec![0f64; nr * nc];
    for i in 0..nr {
        for j in 0..nc {
            let v = if transpose {
                cost[j * nr + i]
            } else {
                cost[i * nc + j]
            };
            c[i * nc + j] = if maximize { -v } else { v };
        }
    }
    let mut u = vec![0f64; nr];
    let mut v = vec![0f64; nc];
    let mut shortest = vec![f64::INFINITY; nc];
    let mut path = vec![usize::MAX; nc];
    let mut col4row = vec![usize::MAX; nr];
    let mut row4col = vec![usize::MAX; nc];
    let mut sr = vec![false; nr];
    let mut sc = vec![false; nc];
    let mut remaining = vec![0usize; nc];

    for cur_row in 0..nr {
        // augmenting_path()
        let mut min_val = 0.0;
        let mut num_remaining = nc;
        for (it, r) in remaining.iter_mut().enumerate() {
            // Filled in reverse so that a constant matrix gives the identity (scipy #11602).
            *r = nc - it - 1;
        }
        sr.fill(false);
        sc.fill(false);
        shortest.fill(f64::INFINITY);
        let mut i = cur_row;
        let sink = loop {
            let mut index = usize::MAX;
            let mut lowest = f64::INFINITY;
            sr[i] = true;
            for (it, &j) in remaining[..num_remaining].iter().enumerate() {
                let r = min_val + c[i * nc + j] - u[i] - v[j];
                if r < shortest[j] {
                    path[j] = i;
                    shortest[j] = r;
                }
                if shortest[j] < lowest || (shortest[j] == lowest && row4col[j] == usize::MAX) {
                    lowest = shortest[j];
                    index = it;
                }
            }
            min_val = lowest;
            // IoU matrices are finite, so the problem is always feasible.
            let j = remaining[index];
            sc[j] = true;
            num_remaining -= 1;
            remaining[index] = remaining[num_remaining];
            if row4col[j] == usize::MAX {
                break j;
            }
            i = row4col[j];
        };
        // Dual update.
        u[cur_row] += min_val;
        for r in 0..nr {
            if sr[r] && r != cur_row {
                u[r] += min_val - shortest[col4row[r]];
            }
        }
        for j in 0..nc {
            if sc[j] {
                v[j] -= min_val - shortest[j];
            }
        }
        // Augment.
        let mut j = sink;
        loop {
            let r = path[j];
            row4col[j] = r;
            std::mem::swap(&mut col4row[r], &mut j);
            if r == cur_row {
                break;
            }
        }
    }
    let mut pairs: Vec<(usize, usize)> = if transpose {
        col4row.iter().enumerate().map(|(i, &j)| (j, i)).collect()
    } else {
        col4row.iter().enumerate().map(|(i, &j)| (i, j)).collect()
    };
    pairs.sort_unstable();
    pairs
}

/// CTRL-O's binding hits for one image (`ocl/metrics/masks.py::BindingHits`): Hungarian-match
/// slots to **all** GT channels (padding included, as CTRL-O does) by IoU, then for each
/// `i < min(#matches, S)` with `selected[i] != -1` count a hit when the i-th match (by slot
/// order) went to GT channel `selected[i]`. Returns `(hits, conditioned)`.
pub fn binding_hits(t: &Contingency, selected: &[i64]) -> (u64, u64) {
    if t.rows == 0 {
        return (0, 0);
    }
    let mut m = vec![0f64; t.cols * t.rows];
    for k in 0..t.cols {
        for g in 0..t.rows {
            m[k * t.rows + g] = iou(t, g, k);
        }
    }
    let pairs = linear_sum_assignment(&m, t.cols, t.rows, true);
    let (mut hits, mut total) = (0, 0);
    for (i, &s) in selected.iter().enumerate().take(pairs.len()) {
        if s != -1 {
            total += 1;
            if pairs[i].1 as i64 == s {
                hits += 1;
            }
        }
    }
    (hits, total)
}

/// Protocol switches. The default reproduces OCLF's paper evaluation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MetricConfig {
    /// FG-ARI counts only images with at least this many GT objects (kept pixels). 0 = every
    /// image, empty ones scoring 1.0 (OCLF); 2 = CTRL-O's `instance_ari_min2`
    /// (`min_true_classes = 2`), which drops the trivial 0- and 1-object images.
    pub ari_min_objects: usize,
    /// CorLoc's IoU threshold (OCLF `discovery_threshold`).
    pub corloc_threshold: f64,
    /// Worker threads for [`MetricAccumulator::update`]; 0 = all available cores.
    #[serde(skip)]
    pub threads: usize,
}

impl Default for MetricConfig {
    fn default() -> Self {
        Self {
            ari_min_objects: 0,
            corloc_threshold: 0.5,
            threads: 0,
        }
    }
}

/// The metrics of one image; `None` where the image does not count for that metric.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ImageScores {
    pub fg_ari: Option<f64>,
    pub mbo_instance: Option<f64>,
    pub mbo_class: Option<f64>,
    pub corloc: Option<bool>,
    /// `(hits, conditioned slots)` when the GT carries `selected_indices`.
    pub binding: Option<(u64, u64)>,
    /// GT instances with at least one kept pixel.
    pub n_objects: usize,
}

/// Per-thread scratch: one image's labels, targets and tables.
#[derive(Debug, Default)]
struct Scratch {
    up: Upsampler,
    targets: ImageTargets,
    labels: Vec<u16>,
    inst: Option<Contingency>,
    class: Option<Contingency>,
}

/// Score image `b` of the batch.
fn score_image(
    pred: &SoftMasks,
    gt: &GtMasks,
    b: usize,
    cfg: &MetricConfig,
    s: &mut Scratch,
) -> ImageScores {
    let (hh, ww) = (gt.height, gt.width);
    let k = pred.slots;
    s.labels.resize(hh * ww, 0);
    s.up.argmax(
        pred.image(b),
        k,
        (pred.height, pred.width),
        (hh, ww),
        &mut s.labels,
    );
    s.targets.build(gt, b);
    let inst = s.inst.get_or_insert_with(|| Contingency::new(0, 0));
    let class = s.class.get_or_insert_with(|| Contingency::new(0, 0));
    inst.reset(gt.channels, k);
    class.reset(s.targets.class_ids.len(), k);
    let ignore = gt.ignore_of(b);
    for p in 0..hh * ww {
        if ignore.is_some_and(|m| m[p] != 0) {
            continue;
        }
        let lab = s.labels[p] as usize;
        class.pred_sizes[lab] += 1;
        let c = s.targets.class[p];
        if c > 0 {
            class.counts[(c as usize - 1) * k + lab] += 1;
        }
        match s.targets.instance[p] {
            OVERLAP => {}
            NO_INSTANCE => inst.pred_sizes[lab] += 1,
            g => {
                inst.pred_sizes[lab] += 1;
                inst.counts[g as usize * k + lab] += 1;
            }
        }
    }
    let n_objects = inst.non_empty_rows();
    ImageScores {
        fg_ari: (n_objects >= cfg.ari_min_objects).then(|| adjusted_rand_index(inst)),
        mbo_instance: mean_best_overlap(inst),
        mbo_class: mean_best_overlap(class),
        corloc: correct_localization(inst, cfg.corloc_threshold),
        binding: gt.selected_of(b).map(|sel| binding_hits(inst, sel)),
        n_objects,
    }
}

/// Dataset values: means over the images that count for each metric (`None` when none does).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MetricSummary {
    pub fg_ari: Option<f64>,
    pub mbo_instance: Option<f64>,
    pub mbo_class: Option<f64>,
    pub corloc: Option<f64>,
    /// Pooled over the dataset: hits / conditioned slots (CTRL-O), when scored.
    pub binding_hits: Option<f64>,
    pub images: usize,
    pub images_fg_ari: usize,
    pub images_mbo_instance: usize,
    pub images_mbo_class: usize,
    pub conditioned_slots: u64,
}

/// OCLF-style accumulator: float64 sums and counts updated in image order, plus every image's
/// scores. Feed it batches with [`Self::update`]; read the result with [`Self::summary`].
#[derive(Debug, Default)]
pub struct MetricAccumulator {
    cfg: MetricConfig,
    images: Vec<ImageScores>,
    sum_ari: f64,
    n_ari: usize,
    sum_mbo_i: f64,
    n_mbo_i: usize,
    sum_mbo_c: f64,
    n_mbo_c: usize,
    corloc_hits: usize,
    hits: u64,
    conditioned: u64,
}

impl MetricAccumulator {
    pub fn new(cfg: MetricConfig) -> Self {
        Self {
            cfg,
            ..Self::default()
        }
    }

    pub fn config(&self) -> &MetricConfig {
        &self.cfg
    }

    /// Score a batch: `pred` `(B, K, h, w)` soft masks (any grid, square or not), `gt` at its own
    /// resolution `(H, W)`. Images are split over the worker threads; the sums are folded in
    /// image order, so the result does not depend on the thread count.
    pub fn update(&mut self, pred: &SoftMasks, gt: &GtMasks) -> Result<(), MetricError> {
        if pred.batch != gt.batch {
            return Err(MetricError::Mismatch {
                tensor: "pred_masks".into(),
                a: "batch of pred_masks".into(),
                a_len: pred.batch,
                b: "batch of gt_instances".into(),
                b_len: gt.batch,
            });
        }
        let threads = match self.cfg.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
        .min(pred.batch.max(1));
        let cfg = self.cfg;
        let scores: Vec<ImageScores> = if threads <= 1 {
            let mut s = Scratch::default();
            (0..pred.batch)
                .map(|b| score_image(pred, gt, b, &cfg, &mut s))
                .collect()
        } else {
            let chunk = pred.batch.div_ceil(threads);
            std::thread::scope(|scope| {
                let handles: Vec<_> = (0..pred.batch)
                    .step_by(chunk)
                    .map(|start| {
                        let end = (start + chunk).min(pred.batch);
                        scope.spawn(move || {
                            let mut s = Scratch::default();
                            (start..end)
                                .map(|b| score_image(pred, gt, b, &cfg, &mut s))
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .flat_map(|h| h.join().expect("metric worker panicked"))
                    .collect()
            })
        };
        for s in scores {
            self.push(s);
        }
        Ok(())
    }

    /// [`Self::update`] from a candle tensor `(B, K, h, w)` of any float dtype and device.
    pub fn update_tensor(&mut self, pred: &Tensor, gt: &GtMasks) -> Result<(), MetricError> {
        let shape = pred.dims().to_vec();
        let data = pred.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let masks = SoftMasks::new("pred_masks", &data, &shape)?;
        self.update(&masks, gt)
    }

    fn push(&mut self, s: ImageScores) {
        if let Some(v) = s.fg_ari {
            self.sum_ari += v;
            self.n_ari += 1;
        }
        if let Some(v) = s.mbo_instance {
            self.sum_mbo_i += v;
            self.n_mbo_i += 1;
        }
        if let Some(v) = s.mbo_class {
            self.sum_mbo_c += v;
            self.n_mbo_c += 1;
        }
        if s.corloc == Some(true) {
            self.corloc_hits += 1;
        }
        if let Some((h, t)) = s.binding {
            self.hits += h;
            self.conditioned += t;
        }
        self.images.push(s);
    }

    /// Every scored image, in the order they were fed.
    pub fn images(&self) -> &[ImageScores] {
        &self.images
    }

    pub fn summary(&self) -> MetricSummary {
        let mean = |sum: f64, n: usize| (n > 0).then(|| sum / n as f64);
        let has_binding = self.images.iter().any(|s| s.binding.is_some());
        MetricSummary {
            fg_ari: mean(self.sum_ari, self.n_ari),
            mbo_instance: mean(self.sum_mbo_i, self.n_mbo_i),
            mbo_class: mean(self.sum_mbo_c, self.n_mbo_c),
            // CorLoc counts the same images as mBO^i (those with a GT instance).
            corloc: mean(self.corloc_hits as f64, self.n_mbo_i),
            // CTRL-O returns 0 when nothing was conditioned; we say "none" instead.
            binding_hits: (has_binding && self.conditioned > 0)
                .then(|| self.hits as f64 / self.conditioned as f64),
            images: self.images.len(),
            images_fg_ari: self.n_ari,
            images_mbo_instance: self.n_mbo_i,
            images_mbo_class: self.n_mbo_c,
            conditioned_slots: self.conditioned,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ari_labels(pred: &[usize], truth: &[usize]) -> f64 {
        let np = pred.iter().max().unwrap() + 1;
        let nt = truth.iter().max().unwrap() + 1;
        let truth: Vec<_> = truth.iter().map(|&t| Some(t)).collect();
        adjusted_rand_index(&Contingency::from_labels(pred, &truth, np, nt))
    }

    // OCLF tests/test_metrics.py vectors (docs/stage1.md#fg-ari).
    #[test]
    fn ari_reference_vectors() {
        let v = ari_labels(&[0, 0, 1, 1, 2, 2], &[0, 0, 0, 1, 1, 1]);
        // Hand: n_ij = [[2,1,0],[0,1,2]]: RI = 2+2 = 4; A = 6+6 = 12; B = 2+2+2 = 6;
        // E = 72/30 = 2.4; M = 9; ARI = 1.6/6.6 = 0.242424...
        assert!((v - 1.6 / 6.6).abs() < 1e-12, "{v}");
        assert!((v - 0.24242424).abs() < 1e-8);
        assert_eq!(ari_labels(&[0, 1, 2, 3], &[0, 0, 0, 0]), 0.0);
        assert_eq!(ari_labels(&[0], &[0]), 1.0);
        assert_eq!(ari_labels(&[0, 1], &[1, 0]), 1.0);
    }

    #[test]
    fn fg_ari_ignores_background_points() {
        // OCLF: pred [2,2,1,1] vs true [0,0,2,2] with background cluster 0 → 1.0.
        let truth = [None, None, Some(1), Some(1)];
        let t = Contingency::from_labels(&[2, 2, 1, 1], &truth, 3, 2);
        assert_eq!(adjusted_rand_index(&t), 1.0);
    }

    #[test]
    fn ari_edge_cases_of_the_protocol() {
        // No GT pixel at all: denominator 0 → 1.0 (and no NaN).
        let t = Contingency::from_labels(&[0, 1, 1], &[None, None, None], 2, 1);
        assert_eq!(adjusted_rand_index(&t), 1.0);
        // One object: 1 if it lies in one slot, else exactly 0.
        let one = [Some(0); 4];
        assert_eq!(
            adjusted_rand_index(&Contingency::from_labels(&[1, 1, 1, 1], &one, 2, 1)),
            1.0
        );
        assert_eq!(
            adjusted_rand_index(&Contingency::from_labels(&[1, 0, 1, 1], &one, 2, 1)),
            0.0
        );
    }

    // OCLF tests/test_metrics.py vectors (docs/stage1.md#mbo).
    #[test]
    fn best_overlap_reference_vectors() {
        // Prediction all slot 0; GT halves {0,1} and {2,3}: each IoU = 2/4.
        let t =
            Contingency::from_labels(&[0, 0, 0, 0], &[Some(0), Some(0), Some(1), Some(1)], 4, 2);
        assert_eq!(best_overlaps(&t), [0.5, 0.5]);
        // Hungarian gives slot 0 to one half only: [0.5, 0.0].
        let m: Vec<f64> = (0..4)
            .flat_map(|k| (0..2).map(move |g| (k, g)))
            .map(|(k, g)| iou(&t, g, k))
            .collect();
        let pairs = linear_sum_assignment(&m, 4, 2, true);
        let mut per_gt = [0.0; 2];
        for (k, g) in pairs {
            per_gt[g] = iou(&t, g, k);
        }
        assert_eq!(per_gt, [0.5, 0.0]);
        // Four slots over one 4-pixel object: 0.25.
        let t = Contingency::from_labels(&[0, 1, 2, 3], &[Some(0); 4], 4, 1);
        assert_eq!(mean_best_overlap(&t), Some(0.25));
    }

    #[test]
    fn iou_counts_background_pixels_of_the_slot() {
        // Slot 0 covers the object (2 px) and 2 background px: IoU = 2/4; slot 1 has none.
        let t = Contingency::from_labels(
            &[0, 0, 0, 0, 1],
            &[Some(0), Some(0), None, None, None],
            2,
            1,
        );
        assert_eq!(iou(&t, 0, 0), 0.5);
        assert_eq!(iou(&t, 0, 1), 0.0);
        assert_eq!(correct_localization(&t, 0.5), Some(false));
        assert_eq!(correct_localization(&t, 0.4), Some(true));
        // No GT: mBO and CorLoc skip the image.
        let e = Contingency::from_labels(&[0, 1], &[None, None], 2, 3);
        assert_eq!(mean_best_overlap(&e), None);
        assert_eq!(correct_localization(&e, 0.5), None);
    }

    #[test]
    fn hungarian_matches_scipy_on_small_cases() {
        // scipy.optimize.linear_sum_assignment([[4,1,3],[2,0,5],[3,2,2]]) → rows [0,1,2],
        // cols [1,0,2], cost 5 (the scipy docs example).
        let c = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        assert_eq!(
            linear_sum_assignment(&c, 3, 3, false),
            [(0, 1), (1, 0), (2, 2)]
        );
        // A constant matrix gives the identity (scipy #11602).
        assert_eq!(
            linear_sum_assignment(&[1.0; 9], 3, 3, true),
            [(0, 0), (1, 1), (2, 2)]
        );
        // Tall: 3 rows, 2 cols, maximise → rows 0 and 2 win ([[.9,.1],[.5,.5],[.2,.8]]).
        let c = [0.9, 0.1, 0.5, 0.5, 0.2, 0.8];
        assert_eq!(linear_sum_assignment(&c, 3, 2, true), [(0, 0), (2, 1)]);
    }

    #[test]
    fn binding_hits_follow_ctrlo() {
        // Slot 0 covers GT 1, slot 1 covers GT 0; GT 2 is padding. Slot 0 was conditioned on
        // GT 1 (hit), slot 1 on GT 2 (miss), slot 2 free.
        let truth = [Some(1), Some(1), Some(0), Some(0), None];
        let t = Contingency::from_labels(&[0, 0, 1, 1, 2], &truth, 3, 3);
        assert_eq!(binding_hits(&t, &[1, 2, -1]), (1, 2));
        assert_eq!(binding_hits(&t, &[1, 0, -1]), (2, 2));
    }

    #[test]
    fn accumulator_means_per_image_and_min_objects_switch() {
        // Two 1x4 images, K = 2, soft masks at GT size (no upsampling).
        // Image 0: GT instances {0,1} and {2,3}; prediction slot 0 on px 0-1, slot 1 on 2-3.
        // Image 1: one GT instance {0,1,2,3}; prediction splits it 2/2.
        let pred = [
            1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, // image 0
            1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, // image 1
        ];
        let inst = [1, 1, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0];
        let classes = [3, 7, 3, 0];
        let p = SoftMasks::new("pred_masks", &pred, &[2, 2, 1, 4]).unwrap();
        let g = GtMasks::new(&inst, &[2, 2, 1, 4], &classes, &[2, 2], None).unwrap();
        let mut acc = MetricAccumulator::new(MetricConfig::default());
        acc.update(&p, &g).unwrap();
        let s = acc.summary();
        // Image 0 perfect (ARI 1, mBO 1); image 1: ARI 0 (one object split), mBO 0.5.
        assert_eq!(acc.images()[1].fg_ari, Some(0.0));
        assert_eq!(s.fg_ari, Some(0.5));
        assert_eq!(s.mbo_instance, Some(0.75));
        assert_eq!(s.mbo_class, Some(0.75));
        assert_eq!(s.corloc, Some(0.5)); // image 1's best IoU is 0.5, not above it
        assert_eq!(s.binding_hits, None);
        // CTRL-O's variant drops image 1 (one object) from FG-ARI only.
        let cfg = MetricConfig {
            ari_min_objects: 2,
            threads: 2,
            ..MetricConfig::default()
        };
        let mut acc = MetricAccumulator::new(cfg);
        acc.update(&p, &g).unwrap();
        let s = acc.summary();
        assert_eq!((s.fg_ari, s.images_fg_ari), (Some(1.0), 1));
        assert_eq!(s.mbo_instance, Some(0.75));
    }

    #[test]
    fn batch_mismatch_is_an_error() {
        let pred = [0.0f32; 8];
        let p = SoftMasks::new("pred_masks", &pred, &[2, 1, 1, 4]).unwrap();
        let g = GtMasks::new(&[0; 4], &[1, 1, 1, 4], &[0], &[1, 1], None).unwrap();
        let e = MetricAccumulator::new(MetricConfig::default())
            .update(&p, &g)
            .unwrap_err();
        assert!(e.to_string().contains("batch"), "{e}");
    }
}
