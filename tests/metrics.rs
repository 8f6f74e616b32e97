//! Object-discovery metrics against the golden values of OCLF's own metric classes
//! (`tests/fixtures/metrics-golden.json`, made from `metrics-cases.safetensors`), an independent
//! brute-force reference on non-square grids, and the `storm eval-masks` binary.

use std::path::{Path, PathBuf};
use std::process::Command;

use storm::eval::io::TensorFile;
use storm::eval::{GtMasks, MetricAccumulator, MetricConfig, MetricsReport, SoftMasks};
use storm::nn::interp::bilinear_taps;

const TOL: f64 = 1e-6;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

struct Cases {
    pred: Vec<f32>,
    pred_shape: Vec<usize>,
    inst: Vec<u8>,
    inst_shape: Vec<usize>,
    classes: Vec<i64>,
    classes_shape: Vec<usize>,
    ignore: Vec<u8>,
    ignore_shape: Vec<usize>,
}

fn cases() -> Cases {
    let f = TensorFile::open(&fixture("metrics-cases.safetensors")).unwrap();
    let shape = |n: &str| f.require(n).unwrap().1;
    let b = shape("pred_masks")[0];
    Cases {
        pred: f.read_f32("pred_masks", 0, b).unwrap(),
        pred_shape: shape("pred_masks"),
        inst: f.read_mask("gt_instances", 0, b).unwrap(),
        inst_shape: shape("gt_instances"),
        classes: f.read_i64("gt_classes", 0, b).unwrap(),
        classes_shape: shape("gt_classes"),
        ignore: f.read_mask("ignore", 0, b).unwrap(),
        ignore_shape: shape("ignore"),
    }
}

fn golden() -> serde_json::Value {
    let text = std::fs::read_to_string(fixture("metrics-golden.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn score(c: &Cases, cfg: MetricConfig) -> MetricAccumulator {
    let p = SoftMasks::new("pred_masks", &c.pred, &c.pred_shape).unwrap();
    let g = GtMasks::new(
        &c.inst,
        &c.inst_shape,
        &c.classes,
        &c.classes_shape,
        Some((&c.ignore, &c.ignore_shape)),
    )
    .unwrap();
    let mut acc = MetricAccumulator::new(cfg);
    acc.update(&p, &g).unwrap();
    acc
}

fn assert_opt_close(got: Option<f64>, want: &serde_json::Value, what: &str) {
    match (got, want.as_f64()) {
        (Some(g), Some(w)) => assert!((g - w).abs() < TOL, "{what}: got {g}, want {w}"),
        (None, None) => assert!(want.is_null(), "{what}: want {want}"),
        _ => panic!("{what}: got {got:?}, want {want}"),
    }
}

#[test]
fn every_golden_value_matches_oclf() {
    let gold = golden();
    let acc = score(&cases(), MetricConfig::default());
    let per = &gold["per_image"];
    assert_eq!(acc.images().len(), per["fg_ari"].as_array().unwrap().len());
    for (i, s) in acc.images().iter().enumerate() {
        let kind = gold["kinds"][i].as_str().unwrap();
        assert_opt_close(
            s.fg_ari,
            &per["fg_ari"][i],
            &format!("fg_ari[{i}] ({kind})"),
        );
        assert_opt_close(
            s.mbo_instance,
            &per["mbo_instance"][i],
            &format!("mbo_instance[{i}] ({kind})"),
        );
        assert_opt_close(
            s.mbo_class,
            &per["mbo_class"][i],
            &format!("mbo_class[{i}] ({kind})"),
        );
    }
    let sum = acc.summary();
    let d = &gold["dataset"];
    assert_opt_close(sum.fg_ari, &d["fg_ari"], "dataset fg_ari");
    assert_opt_close(sum.mbo_instance, &d["mbo_instance"], "dataset mbo_instance");
    assert_opt_close(sum.mbo_class, &d["mbo_class"], "dataset mbo_class");
    // The golden set has empty images: they count 1.0 for FG-ARI and are skipped by mBO.
    let empties = per["mbo_instance"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|v| v.is_null())
        .count();
    assert!(empties > 0);
    assert_eq!(sum.images_fg_ari, sum.images);
    assert_eq!(sum.images_mbo_instance, sum.images - empties);
}

#[test]
fn thread_count_and_chunking_do_not_change_results() {
    let c = cases();
    let one = score(
        &c,
        MetricConfig {
            threads: 1,
            ..MetricConfig::default()
        },
    );
    let three = score(
        &c,
        MetricConfig {
            threads: 3,
            ..MetricConfig::default()
        },
    );
    assert_eq!(one.images(), three.images());
    assert_eq!(one.summary(), three.summary());
    // Feeding the 16 images as 5 + 11 gives the same sums.
    let (b, rest) = (c.pred_shape[0], &c.pred_shape[1..]);
    let per_p: usize = rest.iter().product();
    let hw = c.inst_shape[2] * c.inst_shape[3];
    let ch = c.inst_shape[1];
    let mut acc = MetricAccumulator::new(MetricConfig::default());
    for (s, e) in [(0, 5), (5, b)] {
        let n = e - s;
        let p = SoftMasks::new(
            "pred_masks",
            &c.pred[s * per_p..e * per_p],
            &[n, rest[0], rest[1], rest[2]],
        )
        .unwrap();
        let g = GtMasks::new(
            &c.inst[s * ch * hw..e * ch * hw],
            &[n, ch, c.inst_shape[2], c.inst_shape[3]],
            &c.classes[s * ch..e * ch],
            &[n, ch],
            Some((
                &c.ignore[s * hw..e * hw],
                &[n, 1, c.inst_shape[2], c.inst_shape[3]],
            )),
        )
        .unwrap();
        acc.update(&p, &g).unwrap();
    }
    assert_eq!(acc.images(), one.images());
}

#[test]
fn candle_tensor_input_matches_slice_input() {
    let c = cases();
    let t = candle_core::Tensor::from_vec(
        c.pred.clone(),
        c.pred_shape.clone(),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let g = GtMasks::new(
        &c.inst,
        &c.inst_shape,
        &c.classes,
        &c.classes_shape,
        Some((&c.ignore, &c.ignore_shape)),
    )
    .unwrap();
    let mut acc = MetricAccumulator::new(MetricConfig::default());
    acc.update_tensor(&t, &g).unwrap();
    assert_eq!(acc.images(), score(&c, MetricConfig::default()).images());
}

/// Number of GT instances of image `b` with a pixel that is neither void nor an overlap,
/// counted straight from the fixture (CTRL-O's `num_true_classes`).
fn objects(c: &Cases, b: usize) -> usize {
    let (ch, hw) = (c.inst_shape[1], c.inst_shape[2] * c.inst_shape[3]);
    let m = |k: usize, p: usize| c.inst[(b * ch + k) * hw + p] > 0;
    (0..ch)
        .filter(|&k| {
            (0..hw).any(|p| {
                m(k, p) && c.ignore[b * hw + p] == 0 && (0..ch).filter(|&j| m(j, p)).count() == 1
            })
        })
        .count()
}

#[test]
fn ctrlo_min_two_objects_variant_drops_only_small_images_from_fg_ari() {
    let c = cases();
    let gold = golden();
    let per = gold["per_image"]["fg_ari"].as_array().unwrap();
    let keep: Vec<usize> = (0..per.len()).filter(|&b| objects(&c, b) >= 2).collect();
    assert!(keep.len() < per.len() && !keep.is_empty());
    let want = keep.iter().map(|&b| per[b].as_f64().unwrap()).sum::<f64>() / keep.len() as f64;
    let acc = score(
        &c,
        MetricConfig {
            ari_min_objects: 2,
            ..MetricConfig::default()
        },
    );
    let s = acc.summary();
    assert!(
        (s.fg_ari.unwrap() - want).abs() < TOL,
        "{:?} vs {want}",
        s.fg_ari
    );
    assert_eq!(s.images_fg_ari, keep.len());
    assert_opt_close(
        s.mbo_instance,
        &gold["dataset"]["mbo_instance"],
        "mbo unchanged",
    );
}

// ---- independent brute-force reference on a non-square grid -------------------------------

/// Upsample + argmax per pixel, written directly from torch's formula.
fn brute_labels(
    pred: &[f32],
    k: usize,
    (h, w): (usize, usize),
    (oh, ow): (usize, usize),
) -> Vec<usize> {
    let (rows, cols) = (bilinear_taps(h, oh), bilinear_taps(w, ow));
    let mut out = vec![0; oh * ow];
    for (y, r) in rows.iter().enumerate() {
        for (x, c) in cols.iter().enumerate() {
            let val = |s: usize| {
                let at = |i: usize, j: usize| pred[(s * h + i) * w + j];
                let t0 = at(r.i0, c.i0) * c.w0 + at(r.i0, c.i1) * c.w1;
                let t1 = at(r.i1, c.i0) * c.w0 + at(r.i1, c.i1) * c.w1;
                t0 * r.w0 + t1 * r.w1
            };
            let mut best = 0;
            for s in 1..k {
                if val(s) > val(best) {
                    best = s;
                }
            }
            out[y * ow + x] = best;
        }
    }
    out
}

/// ARI by counting pixel pairs (the definition), over pixels with exactly one GT label.
fn brute_ari(pred: &[usize], truth: &[Option<usize>]) -> f64 {
    let pts: Vec<(usize, usize)> = pred
        .iter()
        .zip(truth)
        .filter_map(|(&p, t)| t.map(|t| (p, t)))
        .collect();
    let (mut both, mut same_t, mut same_p) = (0f64, 0f64, 0f64);
    for i in 0..pts.len() {
        for j in i + 1..pts.len() {
            let st = pts[i].1 == pts[j].1;
            let sp = pts[i].0 == pts[j].0;
            both += (st && sp) as u8 as f64;
            same_t += st as u8 as f64;
            same_p += sp as u8 as f64;
        }
    }
    let n = pts.len() as f64;
    let pairs = (n * (n - 1.0) / 2.0).max(1.0);
    let expected = same_t * same_p / pairs;
    let max = (same_t + same_p) / 2.0;
    if max - expected > 0.0 {
        (both - expected) / (max - expected)
    } else {
        1.0
    }
}

/// Mean best IoU of explicit boolean masks.
fn brute_mbo(pred: &[usize], k: usize, gts: &[Vec<bool>], keep: &[bool]) -> Option<f64> {
    let mut scores = vec![];
    for g in gts {
        let g: Vec<bool> = g.iter().zip(keep).map(|(&a, &b)| a && b).collect();
        if !g.iter().any(|&v| v) {
            continue;
        }
        let mut best = 0f64;
        for s in 0..k {
            let p: Vec<bool> = pred
                .iter()
                .zip(keep)
                .map(|(&l, &kp)| l == s && kp)
                .collect();
            let inter = p.iter().zip(&g).filter(|(a, b)| **a && **b).count() as f64;
            let union = p.iter().zip(&g).filter(|(a, b)| **a || **b).count() as f64;
            if union > 0.0 {
                best = best.max(inter / union);
            }
        }
        scores.push(best);
    }
    (!scores.is_empty()).then(|| scores.iter().sum::<f64>() / scores.len() as f64)
}

#[test]
fn non_square_grids_match_a_brute_force_reference() {
    // Patch grid 3x5, GT 9x13 (neither square nor a multiple), K = 4, 3 overlapping instances
    // with classes [2, 2, 1] and a void column. Values from a fixed LCG.
    let (k, h, w, oh, ow, ch) = (4, 3, 5, 9, 13, 3);
    let mut state = 12345u64;
    let mut rnd = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let pred: Vec<f32> = (0..k * h * w).map(|_| rnd()).collect();
    let mut inst = vec![0u8; ch * oh * ow];
    for y in 0..oh {
        for x in 0..ow {
            let p = y * ow + x;
            inst[p] = (x < 6) as u8;
            inst[oh * ow + p] = (x >= 5 && y < 5) as u8;
            inst[2 * oh * ow + p] = (y >= 6 && x >= 3) as u8;
        }
    }
    let ignore: Vec<u8> = (0..oh * ow).map(|p| (p % ow == 12) as u8).collect();
    let classes = [2i64, 2, 1];

    let p = SoftMasks::new("pred_masks", &pred, &[1, k, h, w]).unwrap();
    let g = GtMasks::new(
        &inst,
        &[1, ch, oh, ow],
        &classes,
        &[1, ch],
        Some((&ignore, &[1, 1, oh, ow])),
    )
    .unwrap();
    let mut acc = MetricAccumulator::new(MetricConfig::default());
    acc.update(&p, &g).unwrap();
    let s = acc.images()[0];

    let labels = brute_labels(&pred, k, (h, w), (oh, ow));
    assert!(
        labels.iter().any(|&l| l != labels[0]),
        "test needs more than one slot"
    );
    let gt = |c: usize| -> Vec<bool> { (0..oh * ow).map(|p| inst[c * oh * ow + p] > 0).collect() };
    let cover: Vec<usize> = (0..oh * ow)
        .map(|p| (0..ch).filter(|&c| inst[c * oh * ow + p] > 0).count())
        .collect();
    assert!(cover.iter().any(|&n| n > 1), "test needs overlaps");
    let keep_inst: Vec<bool> = (0..oh * ow)
        .map(|p| ignore[p] == 0 && cover[p] <= 1)
        .collect();
    let truth: Vec<Option<usize>> = (0..oh * ow)
        .map(|p| {
            (keep_inst[p] && cover[p] == 1)
                .then(|| (0..ch).find(|&c| inst[c * oh * ow + p] > 0).unwrap())
        })
        .collect();
    let gts: Vec<Vec<bool>> = (0..ch).map(gt).collect();
    let want_ari = brute_ari(&labels, &truth);
    let want_mbo_i = brute_mbo(&labels, k, &gts, &keep_inst).unwrap();
    // Class masks: the higher class id wins overlaps, so class 2 (instances 0 ∪ 1) keeps every
    // pixel it covers and class 1 (instance 2) only the rest.
    let cls2: Vec<bool> = (0..oh * ow).map(|p| gts[0][p] || gts[1][p]).collect();
    let cls1: Vec<bool> = (0..oh * ow).map(|p| gts[2][p] && !cls2[p]).collect();
    let keep_cls: Vec<bool> = ignore.iter().map(|&v| v == 0).collect();
    let want_mbo_c = brute_mbo(&labels, k, &[cls1, cls2], &keep_cls).unwrap();

    assert!(
        (s.fg_ari.unwrap() - want_ari).abs() < 1e-12,
        "{:?} vs {want_ari}",
        s.fg_ari
    );
    assert!((s.mbo_instance.unwrap() - want_mbo_i).abs() < 1e-12);
    assert!((s.mbo_class.unwrap() - want_mbo_c).abs() < 1e-12);
    assert_eq!(s.n_objects, 3);
}

// ---- the binary ----------------------------------------------------------------------------

fn storm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_storm"))
}

fn tmp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("storm-metrics-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn eval_masks_binary_writes_the_golden_numbers() {
    let dir = tmp_dir("ok");
    let out = dir.join("r.json");
    let cases = fixture("metrics-cases.safetensors");
    let run = storm()
        .args(["eval-masks", "--pred"])
        .arg(&cases)
        .arg("--gt")
        .arg(&cases)
        .arg("--out")
        .arg(&out)
        .args(["--chunk", "5", "--name", "golden"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("| Model | mBO^i | mBO^c | FG-ARI | CorLoc |"),
        "{stdout}"
    );
    let gold = golden();
    let row = format!(
        "| golden | {:.1} | {:.1} | {:.1} |",
        100.0 * gold["dataset"]["mbo_instance"].as_f64().unwrap(),
        100.0 * gold["dataset"]["mbo_class"].as_f64().unwrap(),
        100.0 * gold["dataset"]["fg_ari"].as_f64().unwrap()
    );
    assert!(stdout.contains(&row), "{stdout} lacks {row}");

    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for key in ["fg_ari", "mbo_instance", "mbo_class"] {
        assert_opt_close(r[key].as_f64(), &gold["dataset"][key], key);
        let got = r["per_image"][key].as_array().unwrap();
        let want = gold["per_image"][key].as_array().unwrap();
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert_opt_close(g.as_f64(), w, &format!("{key}[{i}]"));
        }
    }
    assert!(r["corloc"]
        .as_f64()
        .is_some_and(|v| (0.0..=1.0).contains(&v)));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_masks_binary_reports_malformed_inputs() {
    let dir = tmp_dir("bad");
    // A file without the GT tensors: the error names the file and the missing tensor.
    let only_pred = dir.join("pred.safetensors");
    let t = candle_core::Tensor::zeros(
        (2, 3, 4, 4),
        candle_core::DType::F32,
        &candle_core::Device::Cpu,
    )
    .unwrap();
    candle_core::safetensors::save(
        &std::collections::HashMap::from([("pred_masks".to_string(), t)]),
        &only_pred,
    )
    .unwrap();
    let run = storm()
        .args(["eval-masks", "--pred"])
        .arg(&only_pred)
        .arg("--gt")
        .arg(&only_pred)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(
        err.contains("gt_instances") && err.contains("pred.safetensors"),
        "{err}"
    );

    // NaN in the masks, K = 0, and a batch mismatch against the golden GT.
    let gt = fixture("metrics-cases.safetensors");
    let mut nan = vec![0.5f32; 16 * 5 * 8 * 8];
    nan[5 * 64 + 3] = f32::NAN;
    let bad = [
        (
            "nan",
            candle_core::Tensor::from_vec(nan, (16, 5, 8, 8), &candle_core::Device::Cpu).unwrap(),
            "non-finite",
        ),
        (
            "k0",
            candle_core::Tensor::zeros(
                (16, 0, 8, 8),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap(),
            "K = 0",
        ),
        (
            "b3",
            candle_core::Tensor::zeros(
                (3, 5, 8, 8),
                candle_core::DType::F32,
                &candle_core::Device::Cpu,
            )
            .unwrap(),
            "has 3 images",
        ),
    ];
    for (tag, t, msg) in bad {
        let p = dir.join(format!("{tag}.safetensors"));
        candle_core::safetensors::save(
            &std::collections::HashMap::from([("pred_masks".to_string(), t)]),
            &p,
        )
        .unwrap();
        let out = dir.join(format!("{tag}.json"));
        let run = storm()
            .args(["eval-masks", "--pred"])
            .arg(&p)
            .arg("--gt")
            .arg(&gt)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success(), "{tag} should fail");
        assert!(err.contains(msg), "{tag}: {err}");
        assert!(!out.exists(), "{tag}: no report on failure");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn report_json_has_the_documented_keys() {
    let acc = score(&cases(), MetricConfig::default());
    let v: serde_json::Value = serde_json::from_str(&MetricsReport::new(&acc).to_json()).unwrap();
    for key in [
        "fg_ari",
        "mbo_instance",
        "mbo_class",
        "corloc",
        "per_image",
        "counts",
        "config",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["per_image"]["corloc"].as_array().unwrap().len(), 16);
}

#[test]
fn eval_masks_binary_scores_binding_hits_from_selected_indices() {
    // Two 1x4 images, K = 2, GT channels {px 0-1} and {px 2-3}, padded with an empty third.
    // Slot 0 covers px 2-3 (GT 1), slot 1 covers px 0-1 (GT 0) in both images.
    // Image 0 conditions slot 0 on GT 1 and slot 1 on GT 0: 2 hits of 2.
    // Image 1 conditions slot 0 on GT 0 (a miss) and leaves slot 1 free: 0 of 1.
    // CTRL-O pools over slots: 2 / 3.
    use candle_core::{Device, Tensor};
    let dev = &Device::Cpu;
    let pred: Vec<f32> = [0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0].repeat(2);
    let inst: Vec<u8> = [1, 1, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0].repeat(2);
    let tensors = std::collections::HashMap::from([
        (
            "pred_masks".to_string(),
            Tensor::from_vec(pred, (2, 2, 1, 4), dev).unwrap(),
        ),
        (
            "gt_instances".to_string(),
            Tensor::from_vec(inst, (2, 3, 1, 4), dev).unwrap(),
        ),
        (
            "gt_classes".to_string(),
            Tensor::from_vec(vec![1i64, 2, 0, 1, 2, 0], (2, 3), dev).unwrap(),
        ),
        (
            "selected_indices".to_string(),
            Tensor::from_vec(vec![1i64, 0, 0, -1], (2, 2), dev).unwrap(),
        ),
    ]);
    let dir = tmp_dir("binding");
    let file = dir.join("both.safetensors");
    candle_core::safetensors::save(&tensors, &file).unwrap();
    let out = dir.join("r.json");
    let run = storm()
        .args(["eval-masks", "--pred"])
        .arg(&file)
        .arg("--gt")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(String::from_utf8_lossy(&run.stdout).contains("Binding hits"));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert!(
        (r["binding_hits"].as_f64().unwrap() - 2.0 / 3.0).abs() < 1e-12,
        "{r}"
    );
    assert_eq!(r["per_image"]["binding_hits"][1], serde_json::json!([0, 1]));
    // Both images are perfectly segmented.
    assert_eq!(r["fg_ari"], 1.0);
    assert_eq!(r["mbo_instance"], 1.0);
    std::fs::remove_dir_all(&dir).unwrap();
}
