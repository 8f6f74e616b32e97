//! Parity of the frozen backbones with transformers 5.27 on the tiny random-weight checkpoints
//! (goldens in tests/fixtures/{dinov2-tiny,clip-tiny}), tokenizer ids, batching, and errors.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{assert_close, fixture, load};
use storm::backbones::clip::{ClipDense, ClipText, ClipVision, DenseMode};
use storm::backbones::dinov2::{Dinov2, PosInterp};
use storm::backbones::tokenizer::ClipTokenizer;
use storm::backbones::{Backbone, Weights};

const TOL: f32 = 1e-4;

fn dinov2() -> Dinov2 {
    let w = Weights::from_path(&fixture("dinov2-tiny")).unwrap();
    Dinov2::load(&w, PosInterp::Transformers, DType::F32, &Device::Cpu).unwrap()
}

fn clip_weights() -> Weights {
    Weights::from_path(&fixture("clip-tiny")).unwrap()
}

#[test]
fn dinov2_matches_transformers_at_every_size() {
    let model = dinov2();
    let g = load("dinov2-tiny/golden.safetensors");
    for size in ["224x224", "518x518"] {
        let px = &g[&format!("pixel_values_{size}")];
        let states = model.hidden_states(px, &[1, 2]).unwrap();
        assert_close(
            &states[0],
            &g[&format!("hidden_state_1_{size}")],
            TOL,
            &format!("hidden_state_1 {size}"),
        );
        assert_close(
            &states[1],
            &g[&format!("last_block_{size}")],
            TOL,
            &format!("last_block {size}"),
        );
        let lhs = model.final_norm(&states[1]).unwrap();
        assert_close(
            &lhs,
            &g[&format!("last_hidden_state_{size}")],
            TOL,
            &format!("last_hidden_state {size}"),
        );
        // STORM's target: the last block without the final norm, prefix dropped.
        let patches = model.patch_features(px).unwrap();
        let n = patches.dim(1).unwrap();
        let want = g[&format!("last_block_{size}")].narrow(1, 1, n).unwrap();
        assert_close(&patches, &want, TOL, &format!("patch features {size}"));
    }
}

#[test]
fn dinov2_original_interpolation_differs_but_keeps_shape() {
    let w = Weights::from_path(&fixture("dinov2-tiny")).unwrap();
    let orig = Dinov2::load(&w, PosInterp::Original, DType::F32, &Device::Cpu).unwrap();
    let g = load("dinov2-tiny/golden.safetensors");
    let px = &g["pixel_values_224x224"];
    let a = orig.patch_features(px).unwrap();
    let b = dinov2().patch_features(px).unwrap();
    assert_eq!(a.dims(), b.dims());
    // The +0.1 offset maps coordinates differently, so the features must move.
    assert!(common::max_abs_diff(&a, &b) > 1e-3);
    // At the pre-training size no interpolation happens in either variant.
    let px518 = &g["pixel_values_518x518"];
    assert_close(
        &orig.patch_features(px518).unwrap(),
        &dinov2().patch_features(px518).unwrap(),
        0.0,
        "518",
    );
}

#[test]
fn dinov2_batch_equals_single_and_non_square_runs() {
    let model = dinov2();
    let g = load("dinov2-tiny/golden.safetensors");
    let px = &g["pixel_values_224x224"];
    let flipped = px.flip(&[3]).unwrap_or_else(|_| px.clone());
    let batch = Tensor::cat(&[px, &flipped], 0).unwrap();
    let both = model.patch_features(&batch).unwrap();
    let one = model.patch_features(px).unwrap();
    let two = model.patch_features(&flipped).unwrap();
    assert_close(&both.narrow(0, 0, 1).unwrap(), &one, 1e-5, "batch row 0");
    assert_close(&both.narrow(0, 1, 1).unwrap(), &two, 1e-5, "batch row 1");
    // 224×280: a 16×20 grid.
    let wide = Tensor::randn(0f32, 1.0, (2, 3, 224, 280), &Device::Cpu).unwrap();
    assert_eq!(model.patch_features(&wide).unwrap().dims(), &[2, 320, 64]);
}

#[test]
fn dinov2_rejects_size_not_multiple_of_patch() {
    let model = dinov2();
    let px = Tensor::zeros((1, 3, 225, 224), DType::F32, &Device::Cpu).unwrap();
    let err = model.patch_features(&px).unwrap_err().to_string();
    assert!(
        err.contains("225x224") && err.contains("patch size 14"),
        "{err}"
    );
}

#[test]
fn dinov2_accepts_transformers5_names_and_half_precision() {
    // Re-save the fixture with transformers-5 attention names and in f16 / bf16.
    let src = load("dinov2-tiny/model.safetensors");
    let g = load("dinov2-tiny/golden.safetensors");
    for dtype in [DType::F16, DType::BF16] {
        let dir = common::tmp_dir(&format!("dinov2-v5-{dtype:?}"));
        std::fs::copy(fixture("dinov2-tiny/config.json"), dir.join("config.json")).unwrap();
        let renamed: std::collections::HashMap<String, Tensor> = src
            .iter()
            .map(|(k, v)| {
                let k = k
                    .replace("attention.attention.query", "attention.q_proj")
                    .replace("attention.attention.key", "attention.k_proj")
                    .replace("attention.attention.value", "attention.v_proj")
                    .replace("attention.output.dense", "attention.o_proj");
                (k, v.to_dtype(dtype).unwrap())
            })
            .collect();
        storm::util::fs::save_safetensors(&dir.join("model.safetensors"), &renamed).unwrap();
        let w = Weights::from_path(&dir).unwrap();
        let model = Dinov2::load(&w, PosInterp::Transformers, DType::F32, &Device::Cpu).unwrap();
        let got = model
            .hidden_states(&g["pixel_values_224x224"], &[2])
            .unwrap()
            .remove(0);
        // Rounding the weights to 16 bits moves the outputs by far more than 1e-4; the check
        // is that every tensor was found and used.
        let d = common::max_abs_diff(&got, &g["last_block_224x224"]);
        assert!(d < 0.1, "{dtype:?}: max |Δ| = {d}");
    }
}

#[test]
fn dinov2_sharded_checkpoint_loads() {
    let src = load("dinov2-tiny/model.safetensors");
    let dir = common::tmp_dir("dinov2-sharded");
    std::fs::copy(fixture("dinov2-tiny/config.json"), dir.join("config.json")).unwrap();
    let mut a = std::collections::HashMap::new();
    let mut b = std::collections::HashMap::new();
    let mut map = serde_json::Map::new();
    for (k, v) in src {
        let file = if k.contains("layer.1") {
            "model-00002-of-00002.safetensors"
        } else {
            "model-00001-of-00002.safetensors"
        };
        map.insert(k.clone(), file.into());
        if file.starts_with("model-00002") {
            b.insert(k, v)
        } else {
            a.insert(k, v)
        };
    }
    storm::util::fs::save_safetensors(&dir.join("model-00001-of-00002.safetensors"), &a).unwrap();
    storm::util::fs::save_safetensors(&dir.join("model-00002-of-00002.safetensors"), &b).unwrap();
    let index = serde_json::json!({"metadata": {}, "weight_map": map});
    std::fs::write(dir.join("model.safetensors.index.json"), index.to_string()).unwrap();
    let w = Weights::from_path(&dir).unwrap();
    assert_eq!(w.files.len(), 2);
    let model = Dinov2::load(&w, PosInterp::Transformers, DType::F32, &Device::Cpu).unwrap();
    let g = load("dinov2-tiny/golden.safetensors");
    let got = model
        .hidden_states(&g["pixel_values_518x518"], &[2])
        .unwrap()
        .remove(0);
    assert_close(&got, &g["last_block_518x518"], TOL, "sharded");
}

#[test]
fn clip_text_matches_transformers() {
    let w = clip_weights();
    let tok = ClipTokenizer::load(&fixture("clip-tokenizer")).unwrap();
    let model = ClipText::load(&w, DType::F32, &Device::Cpu).unwrap();
    let g = load("clip-tiny/golden.safetensors");
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("clip-tiny/golden.json")).unwrap())
            .unwrap();
    let texts: Vec<&str> = golden["texts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let ids = tok.encode_batch(&texts).unwrap();
    let want_ids: Vec<Vec<i64>> = g["input_ids"].to_vec2().unwrap();
    let got_ids: Vec<Vec<i64>> = ids
        .iter()
        .map(|r| r.iter().map(|&v| v as i64).collect())
        .collect();
    assert_eq!(got_ids, want_ids);
    let o = model.forward(&ids).unwrap();
    assert_close(
        &o.last_hidden_state,
        &g["text_last_hidden_state"],
        TOL,
        "text_last_hidden_state",
    );
    assert_close(&o.pooled, &g["text_pooled"], TOL, "text_pooled");
    assert_close(&o.embeds, &g["text_embeds"], TOL, "text_embeds");
    // Batch vs single.
    let single = model.forward(&ids[2..3]).unwrap();
    assert_close(
        &single.embeds,
        &o.embeds.narrow(0, 2, 1).unwrap(),
        1e-5,
        "single text",
    );
}

#[test]
fn clip_vision_and_dense_match_transformers() {
    let w = clip_weights();
    let g = load("clip-tiny/golden.safetensors");
    let px = &g["pixel_values_224x224"];
    let vision = ClipVision::load(&w, DType::F32, &Device::Cpu).unwrap();
    let o = vision.forward_full(px).unwrap();
    assert_close(
        &o.last_hidden_state,
        &g["vision_last_hidden_state_224x224"],
        TOL,
        "vision_last_hidden_state",
    );
    assert_close(
        &o.image_embeds,
        &g["image_embeds_224x224"],
        TOL,
        "image_embeds",
    );
    let dense = ClipDense::new(vision, DenseMode::Value);
    let (modes, grid) = dense
        .dense_modes(px, &[DenseMode::Value, DenseMode::MaskClip])
        .unwrap();
    assert_eq!(grid, (14, 14));
    assert_close(&modes[0], &g["dense_value_224x224"], TOL, "dense_value");
    assert_close(
        &modes[1],
        &g["dense_maskclip_224x224"],
        TOL,
        "dense_maskclip",
    );
    // Other sizes interpolate the position embedding: 256×256 → a 16×16 grid.
    let big = Tensor::randn(0f32, 1.0, (2, 3, 256, 256), &Device::Cpu).unwrap();
    assert_eq!(dense.patch_features(&big).unwrap().dims(), &[2, 256, 32]);
}

#[test]
fn tokenizer_matches_golden_ids_for_every_text() {
    let tok = ClipTokenizer::load(&fixture("clip-tokenizer")).unwrap();
    let golden: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fixture("clip-tokenizer-golden.json")).unwrap(),
    )
    .unwrap();
    let texts = golden["texts"].as_array().unwrap();
    let ids = golden["input_ids"].as_array().unwrap();
    assert_eq!(texts.len(), ids.len());
    for (t, want) in texts.iter().zip(ids) {
        let want: Vec<u32> = want
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let got = tok.encode(t.as_str().unwrap()).unwrap();
        assert_eq!(got, want, "text {t}");
    }
}

#[test]
fn load_errors_name_the_file_and_problem() {
    // Missing file.
    let err = Weights::resolve("/nonexistent/dinov2")
        .unwrap_err()
        .to_string();
    assert!(err.contains("/nonexistent/dinov2"), "{err}");
    // A directory without weights.
    let empty = common::tmp_dir("empty-model");
    let err = Weights::from_path(&empty).unwrap_err().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
    // Corrupt safetensors.
    let bad = common::tmp_dir("corrupt-model");
    std::fs::copy(fixture("dinov2-tiny/config.json"), bad.join("config.json")).unwrap();
    std::fs::write(
        bad.join("model.safetensors"),
        b"\x10\x00\x00\x00\x00\x00\x00\x00{not json",
    )
    .unwrap();
    let w = Weights::from_path(&bad).unwrap();
    let err = Dinov2::load(&w, PosInterp::Transformers, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.safetensors") && err.contains("not a valid safetensors"),
        "{err}"
    );
    // Missing tensor and wrong shape.
    let src = load("dinov2-tiny/model.safetensors");
    for (name, tweak) in [("missing", 0), ("shape", 1)] {
        let dir = common::tmp_dir(&format!("dinov2-{name}"));
        std::fs::copy(fixture("dinov2-tiny/config.json"), dir.join("config.json")).unwrap();
        let mut m = src.clone();
        if tweak == 0 {
            m.remove("encoder.layer.1.mlp.fc2.weight");
        } else {
            m.insert(
                "encoder.layer.1.mlp.fc2.weight".into(),
                Tensor::zeros((64, 128), DType::F32, &Device::Cpu).unwrap(),
            );
        }
        storm::util::fs::save_safetensors(&dir.join("model.safetensors"), &m).unwrap();
        let w = Weights::from_path(&dir).unwrap();
        let err = Dinov2::load(&w, PosInterp::Transformers, DType::F32, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        assert!(err.contains("encoder.layer.1.mlp.fc2.weight"), "{err}");
    }
    // A CLIP checkpoint without config.json.
    let noconf = common::tmp_dir("clip-noconf");
    std::fs::copy(
        fixture("clip-tiny/model.safetensors"),
        noconf.join("model.safetensors"),
    )
    .unwrap();
    let w = Weights::from_path(&noconf).unwrap();
    let err = ClipText::load(&w, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(err.contains("config.json"), "{err}");
}

/// The frozen backbones run without an autograd graph: loaded weights are plain tensors, so every
/// op takes candle's fused inference kernels (LayerNorm, softmax; see `src/nn/mod.rs`) and nothing
/// keeps the forward's intermediates alive for a backward that never comes. A weight loaded as a
/// variable, or a composite that re-enters the graph, would make these outputs track ops.
#[test]
fn frozen_backbones_build_no_autograd_graph() {
    let g = load("dinov2-tiny/golden.safetensors");
    let px = &g["pixel_values_224x224"];
    let d = dinov2();
    assert!(
        !d.patch_features(px).unwrap().track_op(),
        "dinov2 patch features"
    );
    let states = d.hidden_states(px, &[1, 2]).unwrap();
    assert!(states.iter().all(|s| !s.track_op()), "dinov2 hidden states");
    let w = clip_weights();
    let gc = load("clip-tiny/golden.safetensors");
    let pxc = &gc["pixel_values_224x224"];
    let vision = ClipVision::load(&w, DType::F32, &Device::Cpu).unwrap();
    let o = vision.forward_full(pxc).unwrap();
    assert!(
        !o.last_hidden_state.track_op() && !o.image_embeds.track_op(),
        "clip vision"
    );
    let dense = ClipDense::new(vision, DenseMode::MaskClip);
    assert!(!dense.patch_features(pxc).unwrap().track_op(), "clip dense");
    let tok = ClipTokenizer::load(&fixture("clip-tokenizer")).unwrap();
    let text = ClipText::load(&w, DType::F32, &Device::Cpu).unwrap();
    let t = text
        .forward(&tok.encode_batch(&["a red cube"]).unwrap())
        .unwrap();
    assert!(
        !t.last_hidden_state.track_op() && !t.embeds.track_op(),
        "clip text"
    );
}
