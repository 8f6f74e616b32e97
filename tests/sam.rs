//! SAM against transformers 5.27 on the tiny random-weight checkpoint of
//! tests/fixtures/sam-tiny (made by scripts/make-sam-fixture.py): image embeddings, mask logits
//! and IoU for point / box prompts, the automatic mask generator's post-processing, and the
//! SAM + DINOv2 region tokens.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{assert_close, fixture, load, storm, tmp_dir};
use storm::backbones::sam::amg::{self, AmgConfig, GeneratedMask};
use storm::backbones::sam::regions::{mask_to_patch_grid, region_tokens, select_top_k};
use storm::backbones::sam::{self, Prompts, Sam};
use storm::backbones::Weights;

const TOL: f32 = 1e-4;

fn model() -> Sam {
    let w = Weights::from_path(&fixture("sam-tiny")).unwrap();
    Sam::load(&w, DType::F32, &Device::Cpu).unwrap()
}

#[test]
fn image_embeddings_match_transformers() {
    let g = load("sam-tiny/golden.safetensors");
    let emb = model().image_embeddings(&g["pixel_values"]).unwrap();
    assert_close(&emb, &g["image_embeddings"], TOL, "image_embeddings");
}

#[test]
fn masks_and_iou_match_transformers_for_points_and_boxes() {
    let sam = model();
    let g = load("sam-tiny/golden.safetensors");
    let emb = &g["image_embeddings"];
    for case in ["points", "boxes", "points_boxes"] {
        let points = g.get(&format!("{case}_input_points")).map(|p| {
            (
                p.clone(),
                g[&format!("{case}_input_labels")]
                    .to_dtype(DType::F32)
                    .unwrap(),
            )
        });
        let prompts = Prompts {
            points,
            boxes: g.get(&format!("{case}_input_boxes")).cloned(),
        };
        for (mm, tag) in [(true, "mm1"), (false, "mm0")] {
            let out = sam.predict(emb, &prompts, mm).unwrap();
            assert_close(
                &out.pred_masks,
                &g[&format!("{case}_pred_masks_{tag}")],
                TOL,
                &format!("{case} pred_masks {tag}"),
            );
            assert_close(
                &out.iou_scores,
                &g[&format!("{case}_iou_scores_{tag}")],
                TOL,
                &format!("{case} iou_scores {tag}"),
            );
        }
    }
}

fn amg_image() -> storm::data::image::RgbImage {
    storm::data::image::load(&fixture("sam-tiny/amg-image.png")).unwrap()
}

#[test]
fn preprocessing_matches_the_image_processor_to_its_rounding() {
    let g = load("sam-tiny/golden.safetensors");
    let im = amg_image();
    let px = sam::preprocess(&im.data, im.height, im.width, 64, &Device::Cpu).unwrap();
    // Pillow resizes in 8 bits: up to one grey level (1 / 255 / 0.225 ≈ 0.017) apart.
    assert_close(
        &px.unsqueeze(0).unwrap(),
        &g["amg_pixel_values"],
        0.02,
        "pixel_values",
    );
}

fn scalars(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// Masks, scores and boxes of `got` against the goldens `<prefix>_{masks,scores,boxes}`.
fn assert_masks_match(
    got: &[GeneratedMask],
    g: &std::collections::HashMap<String, Tensor>,
    prefix: &str,
) {
    let want_masks = &g[&format!("{prefix}_masks")];
    let (k, h, w) = want_masks.dims3().unwrap();
    assert_eq!(got.len(), k, "{prefix}: number of masks");
    let want_scores = scalars(&g[&format!("{prefix}_scores")]);
    let want_boxes = scalars(&g[&format!("{prefix}_boxes")]);
    let want_px: Vec<u8> = want_masks.flatten_all().unwrap().to_vec1().unwrap();
    for (i, m) in got.iter().enumerate() {
        assert!(
            (m.predicted_iou - want_scores[i]).abs() < TOL,
            "{prefix} mask {i}: score"
        );
        assert_eq!(
            m.bbox.to_vec(),
            want_boxes[i * 4..i * 4 + 4].to_vec(),
            "{prefix} mask {i}: box"
        );
        let differ = m
            .mask
            .iter()
            .zip(&want_px[i * h * w..(i + 1) * h * w])
            .filter(|(a, b)| **a != (**b != 0))
            .count();
        assert_eq!(differ, 0, "{prefix} mask {i}: {differ} pixels differ");
    }
}

#[test]
fn mask_generation_matches_transformers_on_the_tiny_model() {
    let sam = model();
    let g = load("sam-tiny/golden.safetensors");
    let c = scalars(&g["amg_config"]);
    let cfg = AmgConfig {
        points_per_side: c[0] as usize,
        points_per_batch: c[1] as usize,
        pred_iou_thresh: c[2],
        stability_score_thresh: c[3],
        stability_score_offset: c[4],
        box_nms_thresh: c[5],
        ..AmgConfig::default()
    };
    let im = amg_image();
    let size = (im.height, im.width);
    let emb = sam.image_embeddings(&g["amg_pixel_values"]).unwrap();
    assert_close(
        &emb,
        &g["amg_image_embeddings"],
        TOL,
        "amg image embeddings",
    );

    let grid: Vec<f32> = amg::grid_prompts(cfg.points_per_side, 64, size)
        .iter()
        .flat_map(|(p, _)| *p)
        .collect();
    let want = scalars(&g["amg_points"]);
    assert_eq!(grid.len(), want.len());
    assert!(
        grid.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-4),
        "grid points"
    );

    // The first four points' logits, upsampled to the image.
    let pts = Tensor::from_vec(grid[..8].to_vec(), (1, 4, 1, 2), &Device::Cpu).unwrap();
    let prompts = Prompts {
        points: Some((
            pts,
            Tensor::ones((1, 4, 1), DType::F32, &Device::Cpu).unwrap(),
        )),
        boxes: None,
    };
    let out = sam.predict(&emb, &prompts, true).unwrap();
    let low = out.pred_masks.reshape((12, 32, 32)).unwrap();
    let up = amg::upsample_logits(&low, 64, size).unwrap();
    let want_up = g["amg_logits_0"].reshape((12, size.0, size.1)).unwrap();
    assert_close(&up, &want_up, TOL, "upsampled logits");

    let found = amg::candidates(&sam, &emb, size, &cfg).unwrap();
    assert_eq!(
        found.len() as f32,
        scalars(&g["amg_filtered_count"])[0],
        "masks passing the filters"
    );
    let kept = amg::postprocess(found, size, &cfg);
    assert_masks_match(&kept, &g, "amg");
}

#[test]
fn default_filters_and_nms_match_transformers_on_fixed_logits() {
    let g = load("sam-tiny/golden.safetensors");
    let cfg = AmgConfig::default();
    let size = (40, 48);
    let low = g["fixed_low_res"].reshape((24, 32, 32)).unwrap();
    let up: Vec<f32> = scalars(&amg::upsample_logits(&low, 64, size).unwrap());
    let ious = scalars(&g["fixed_iou"]);
    let points = vec![[0.0, 0.0]; 24];
    let found = amg::filter_masks(&up, &ious, &points, size, &cfg);
    assert_eq!(found.len() as f32, scalars(&g["fixed_filtered_count"])[0]);
    let kept = amg::postprocess(found, size, &cfg);
    assert!(
        kept.len() < 8,
        "the fixture has near-duplicates for NMS to drop"
    );
    assert_masks_match(&kept, &g, "fixed");
}

#[test]
fn small_regions_are_removed_and_holes_filled() {
    // 6 × 6: a 3 × 3 block with a one-pixel hole at its centre, plus a lone island pixel.
    let (h, w) = (6, 6);
    let mut m = vec![false; h * w];
    for y in 1..4 {
        for x in 1..4 {
            m[y * w + x] = true;
        }
    }
    m[2 * w + 2] = false;
    m[5 * w + 5] = true;
    let mut holes = m.clone();
    assert!(amg::remove_small_regions(&mut holes, h, w, 2, true));
    assert!(holes[2 * w + 2], "the hole is filled");
    assert!(holes[5 * w + 5], "islands untouched in holes mode");
    let mut islands = holes.clone();
    assert!(amg::remove_small_regions(&mut islands, h, w, 2, false));
    assert!(!islands[5 * w + 5], "the lone pixel goes");
    assert_eq!(islands.iter().filter(|&&v| v).count(), 9);
    // Nothing below the threshold: unchanged.
    let mut same = islands.clone();
    assert!(!amg::remove_small_regions(&mut same, h, w, 2, false));
    assert_eq!(same, islands);
}

fn gm(iou: f32, area_rows: std::ops::Range<usize>, (h, w): (usize, usize)) -> GeneratedMask {
    let mut mask = vec![false; h * w];
    for y in area_rows {
        for x in 0..w {
            mask[y * w + x] = true;
        }
    }
    let area = mask.iter().filter(|&&v| v).count();
    GeneratedMask {
        bbox: amg::mask_to_box(&mask, h, w),
        mask,
        predicted_iou: iou,
        stability_score: 1.0,
        point: [0.0, 0.0],
        area,
    }
}

#[test]
fn top_k_orders_by_iou_then_area_and_pads() {
    let s = (4, 4);
    let masks = vec![gm(0.9, 0..1, s), gm(0.95, 0..1, s), gm(0.9, 0..3, s)];
    assert_eq!(select_top_k(&masks, 2), vec![1, 2]);
    assert_eq!(select_top_k(&masks, 5), vec![1, 2, 0]);
}

#[test]
fn patch_weights_are_exact_area_fractions() {
    // A 5 × 5 frame on a 2 × 2 grid: cells are 2.5 pixels wide. The top-left pixel covers
    // 1 / 6.25 of cell (0, 0); the middle pixel (2, 2) a quarter of its area in each cell.
    let mut m = vec![false; 25];
    m[0] = true;
    let a = mask_to_patch_grid(&m, (5, 5), (2, 2));
    assert!(
        (a[0] - 1.0 / 6.25).abs() < 1e-6 && a[1..].iter().all(|&v| v == 0.0),
        "{a:?}"
    );
    let mut c = vec![false; 25];
    c[12] = true;
    let a = mask_to_patch_grid(&c, (5, 5), (2, 2));
    assert!(a.iter().all(|&v| (v - 0.25 / 6.25).abs() < 1e-6), "{a:?}");
    // The full frame covers every cell.
    let a = mask_to_patch_grid(&[true; 25], (5, 5), (2, 2));
    assert!(a.iter().all(|&v| (v - 1.0).abs() < 1e-6));
}

#[test]
fn region_tokens_average_patches_inside_each_mask() {
    let dev = Device::Cpu;
    // A 4 × 4 frame, 2 × 2 grid; patch tokens (4, 2) = [[0,0],[1,10],[2,20],[3,30]].
    let patches = Tensor::new(&[[0f32, 0.], [1., 10.], [2., 20.], [3., 30.]], &dev).unwrap();
    let s = (4, 4);
    // Mask A: the top half (patches 0, 1); mask B: rows 0..3 (patches 0,1 fully, 2,3 half).
    let masks = vec![gm(0.8, 0..2, s), gm(0.9, 0..3, s)];
    let r = region_tokens(&patches, (2, 2), &masks, s, 3).unwrap();
    assert_eq!(r.chosen, vec![1, 0]);
    let t: Vec<Vec<f32>> = r.tokens.to_vec2().unwrap();
    // B: weights (1, 1, .5, .5) → (0 + 1 + 1 + 1.5) / 3 = 1.1667, ×10 for the second channel.
    assert!(
        (t[0][0] - 3.5 / 3.0).abs() < 1e-5 && (t[0][1] - 35.0 / 3.0).abs() < 1e-4,
        "{t:?}"
    );
    assert!(
        (t[1][0] - 0.5).abs() < 1e-6 && (t[1][1] - 5.0).abs() < 1e-6,
        "{t:?}"
    );
    assert_eq!(t[2], vec![0.0, 0.0], "padding row");
    assert_eq!(r.valid.to_vec1::<f32>().unwrap(), vec![1.0, 1.0, 0.0]);
    let w: Vec<Vec<f32>> = r.masks.to_vec2().unwrap();
    assert_eq!(w[0], vec![1.0, 1.0, 0.5, 0.5]);
    assert_eq!(w[2], vec![0.0; 4]);
    // The mask codes read these weights as they read slot masks.
    let enc = storm::policy::mask_encoding::MaskEncoder::new(
        storm::policy::mask_encoding::MaskEncoding::Center,
        (2, 2),
        candle_nn::VarBuilder::zeros(DType::F32, &dev),
    )
    .unwrap();
    let codes = enc.forward(&r.masks.unsqueeze(0).unwrap()).unwrap();
    assert_eq!(codes.dims(), &[1, 3, 2]);
}

#[test]
fn wrong_input_size_and_wrong_checkpoint_are_named() {
    let sam = model();
    let px = Tensor::zeros((1, 3, 32, 32), DType::F32, &Device::Cpu).unwrap();
    let e = sam.image_embeddings(&px).unwrap_err().to_string();
    assert!(e.contains("32x32") && e.contains("64x64"), "{e}");
    let w = Weights::from_path(&fixture("dinov2-tiny")).unwrap();
    let e = Sam::load(&w, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("config.json"), "{e}");
}

#[test]
fn features_and_segment_commands_write_their_outputs() {
    let dir = tmp_dir("sam-cli");
    let model = fixture("sam-tiny");
    let img = fixture("sam-tiny/amg-image.png");
    let out = dir.join("emb.safetensors");
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        model.to_str().unwrap(),
        "--kind",
        "sam",
        "--input",
        img.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let t = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    assert_eq!(t["image_embeddings"].dims(), &[1, 32, 8, 8]);

    let masks = dir.join("masks.safetensors");
    let (ok, stdout, err) = storm(&[
        "segment",
        "--model",
        model.to_str().unwrap(),
        "--input",
        img.to_str().unwrap(),
        "--out",
        masks.to_str().unwrap(),
        "--points-per-side",
        "8",
        "--pred-iou-thresh",
        "0.05",
        "--stability-score-thresh",
        "0.7",
    ]);
    assert!(ok, "{err}");
    let t = candle_core::safetensors::load(&masks, &Device::Cpu).unwrap();
    let k = t["predicted_iou"].dim(0).unwrap();
    assert!(k >= 1, "{stdout}");
    assert_eq!(t["masks"].dims(), &[k, 40, 48]);
    assert_eq!(t["boxes"].dims(), &[k, 4]);
    assert!(
        dir.join("masks.png").is_file(),
        "overlay written next to the masks"
    );
}

/// Per-frame cost (docs/sam.md): one image embedding and one decoder call of `prompts` point
/// prompts, on the tiny fixture and on a random-weight model of `facebook/sam-vit-base`'s size at
/// 1024². Run with `cargo test --test sam -- --ignored --nocapture cost`.
#[test]
#[ignore]
fn cost_of_one_frame() {
    let dev = Device::Cpu;
    let time = |name: &str, sam: &Sam, reps: usize, prompts: usize| {
        let s = sam.image_size();
        let px = Tensor::randn(0f32, 1.0, (1, 3, s, s), &dev).unwrap();
        let t0 = std::time::Instant::now();
        let mut emb = None;
        for _ in 0..reps {
            emb = Some(sam.image_embeddings(&px).unwrap());
        }
        let enc = t0.elapsed().as_secs_f64() / reps as f64;
        println!("{name}: encoder {:.4} s", enc);
        let emb = emb.unwrap();
        let pts = (
            Tensor::rand(0f32, s as f32, (1, prompts, 1, 2), &dev).unwrap(),
            Tensor::ones((1, prompts, 1), DType::F32, &dev).unwrap(),
        );
        let prompts_t = Prompts {
            points: Some(pts),
            boxes: None,
        };
        let t0 = std::time::Instant::now();
        for _ in 0..reps {
            sam.predict(&emb, &prompts_t, true).unwrap();
        }
        let dec = t0.elapsed().as_secs_f64() / reps as f64;
        println!(
            "{name}: decoder, {prompts} prompts {:.4} s ({:.2} ms per prompt)",
            dec,
            dec * 1e3 / prompts as f64
        );
    };
    time("sam-tiny 64x64", &model(), 20, 64);
    let cfg = sam::SamConfig::preset("base").unwrap();
    let map = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&map, DType::F32, &dev);
    Sam::new(&cfg, vb).unwrap();
    // Frozen copies: a model on `Var`s would record the autograd graph and keep every
    // intermediate tensor alive (14 GB at 1024²).
    let frozen: std::collections::HashMap<String, Tensor> = map
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_detached_tensor()))
        .collect();
    let params: usize = frozen.values().map(|t| t.elem_count()).sum();
    let base = Sam::new(
        &cfg,
        candle_nn::VarBuilder::from_tensors(frozen, DType::F32, &dev),
    )
    .unwrap();
    println!(
        "sam-vit-base-sized: {:.1} M parameters",
        params as f64 / 1e6
    );
    time("sam-vit-base-sized 1024x1024", &base, 1, 16);
}

#[test]
fn sam_masks_are_scored_like_slot_masks() {
    use storm::data::{ImageRecord, Mask};
    use storm::eval::discovery::{DiscoveryConfig, Protocol};
    use storm::eval::{MetricAccumulator, MetricConfig};
    // A 8 × 8 frame with two objects (left and right halves of the middle rows); SAM finds both
    // exactly, so FG-ARI and mBO are 1; a wrong split (top / bottom) scores lower.
    let (h, w) = (8, 8);
    let obj = |x0: usize, x1: usize| {
        let mut d = vec![0u8; h * w];
        for y in 2..6 {
            for x in x0..x1 {
                d[y * w + x] = 1;
            }
        }
        Mask {
            height: h,
            width: w,
            data: d,
        }
    };
    let rec = ImageRecord {
        id: "toy".into(),
        image: storm::data::image::RgbImage {
            width: w,
            height: h,
            data: vec![0; h * w * 3],
        },
        masks: vec![obj(0, 4), obj(4, 8)],
        class_ids: vec![1, 2],
        names: vec!["a".into(), "b".into()],
        ignore: Mask::zeros(h, w),
    };
    let as_gm = |m: &Mask| {
        let mask: Vec<bool> = m.data.iter().map(|&v| v != 0).collect();
        GeneratedMask {
            bbox: amg::mask_to_box(&mask, h, w),
            area: mask.iter().filter(|&&v| v).count(),
            mask,
            predicted_iou: 0.9,
            stability_score: 1.0,
            point: [0.0, 0.0],
        }
    };
    let cfg = DiscoveryConfig {
        protocol: Protocol::Full,
        ..DiscoveryConfig::default()
    };
    let score = |masks: &[GeneratedMask]| {
        let mut acc = MetricAccumulator::new(MetricConfig::default());
        storm::eval::segment::score_generated(masks, (h, w), &rec, &cfg, &mut acc).unwrap();
        acc.summary()
    };
    let good = score(&[as_gm(&rec.masks[0]), as_gm(&rec.masks[1])]);
    assert!((good.fg_ari.unwrap() - 1.0).abs() < 1e-9, "{good:?}");
    assert!((good.mbo_instance.unwrap() - 1.0).abs() < 1e-9, "{good:?}");
    let mut top = vec![false; h * w];
    top[..4 * w].iter_mut().for_each(|v| *v = true);
    let split = GeneratedMask {
        mask: top,
        ..as_gm(&rec.masks[0])
    };
    let bad = score(&[split]);
    assert!(
        bad.fg_ari.unwrap() < 0.5 && bad.mbo_instance.unwrap() < 0.6,
        "{bad:?}"
    );
}

#[test]
fn discover_scores_sam_masks_on_a_dataset() {
    let dir = tmp_dir("sam-discover");
    let out = dir.join("disc.json");
    let (ok, stdout, err) = storm(&[
        "discover",
        "--method",
        "sam",
        "--sam-model",
        fixture("sam-tiny").to_str().unwrap(),
        "--dataset",
        "coco",
        "--root",
        fixture("coco-mini").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--limit",
        "2",
        "--overlays",
        "1",
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("SAM ("), "{stdout}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(j["counts"]["images"], 2, "{j}");
    assert_eq!(
        j["discovery"]["method"]["sam"]["generator"]["points_per_side"],
        32
    );
    assert_eq!(
        std::fs::read_dir(dir.join("disc-overlays"))
            .unwrap()
            .count(),
        1
    );
    // Without a SAM checkpoint the method is refused with the flag to add.
    let (ok, _, err) = storm(&[
        "discover",
        "--method",
        "sam",
        "--checkpoint",
        "x",
        "--dataset",
        "coco",
        "--root",
        "x",
        "--out",
        "y",
    ]);
    assert!(!ok && err.contains("--sam-model"), "{err}");
}
