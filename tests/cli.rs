//! The real `storm` binary on the fixture checkpoints: outputs, tensor names, and error messages.

mod common;

use common::{assert_close, fixture, load, storm, tmp_dir};

fn s(p: &std::path::Path) -> String {
    p.display().to_string()
}

#[test]
fn features_from_pixel_tensor_match_goldens() {
    let dir = tmp_dir("cli-features");
    let golden = fixture("dinov2-tiny/golden.safetensors");
    let out = dir.join("dino.safetensors");
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &s(&fixture("dinov2-tiny")),
        "--kind",
        "dinov2",
        "--input",
        &s(&golden),
        "--key",
        "pixel_values_224x224",
        "--layer",
        "1",
        "--out",
        &s(&out),
    ]);
    assert!(ok, "{err}");
    let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    let g = load("dinov2-tiny/golden.safetensors");
    assert_close(
        &got["last_hidden_state"],
        &g["last_hidden_state_224x224"],
        1e-4,
        "last_hidden_state",
    );
    assert_close(
        &got["last_block"],
        &g["last_block_224x224"],
        1e-4,
        "last_block",
    );
    assert_close(
        &got["hidden_state_1"],
        &g["hidden_state_1_224x224"],
        1e-4,
        "hidden_state_1",
    );

    let cg = fixture("clip-tiny/golden.safetensors");
    for (kind, names) in [
        (
            "clip-vision",
            vec![
                (
                    "vision_last_hidden_state",
                    "vision_last_hidden_state_224x224",
                ),
                ("image_embeds", "image_embeds_224x224"),
            ],
        ),
        (
            "clip-dense",
            vec![
                ("dense_value", "dense_value_224x224"),
                ("dense_maskclip", "dense_maskclip_224x224"),
            ],
        ),
    ] {
        let out = dir.join(format!("{kind}.safetensors"));
        let (ok, _, err) = storm(&[
            "features",
            "--model",
            &s(&fixture("clip-tiny")),
            "--kind",
            kind,
            "--input",
            &s(&cg),
            "--key",
            "pixel_values_224x224",
            "--out",
            &s(&out),
        ]);
        assert!(ok, "{kind}: {err}");
        let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
        let g = load("clip-tiny/golden.safetensors");
        for (mine, theirs) in names {
            assert_close(&got[mine], &g[theirs], 1e-4, mine);
        }
    }
}

#[test]
fn features_of_an_image_folder_are_batched_and_sized() {
    let dir = tmp_dir("cli-folder");
    let out = dir.join("f.safetensors");
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &s(&fixture("dinov2-tiny")),
        "--kind",
        "dinov2",
        "--input",
        &s(&fixture("coco-mini/images")),
        "--batch",
        "3",
        "--out",
        &s(&out),
    ]);
    assert!(ok, "{err}");
    let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    // 8 images, short side 256 then centre crop 224 → 16×16 patches + CLS.
    assert_eq!(got["last_block"].dims(), &[8, 257, 64]);
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &s(&fixture("dinov2-tiny")),
        "--kind",
        "dinov2",
        "--input",
        &s(&fixture("coco-mini/images/000000000002.png")),
        "--size",
        "112x140",
        "--out",
        &s(&out),
    ]);
    assert!(ok, "{err}");
    let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    assert_eq!(got["last_block"].dims(), &[1, 1 + 8 * 10, 64]);
}

#[test]
fn embed_text_writes_ids_and_embeddings() {
    let dir = tmp_dir("cli-text");
    let out = dir.join("t.safetensors");
    let (ok, _, err) = storm(&[
        "embed-text",
        "--model",
        &s(&fixture("clip-tiny")),
        "--tokenizer",
        &s(&fixture("clip-tokenizer")),
        "--out",
        &s(&out),
        "robot arm",
        "drawer",
    ]);
    assert!(ok, "{err}");
    let got = candle_core::safetensors::load(&out, &candle_core::Device::Cpu).unwrap();
    let g = load("clip-tiny/golden.safetensors");
    // The goldens' texts 1 and 2 are "robot arm" and "drawer".
    assert_close(
        &got["text_embeds"],
        &g["text_embeds"].narrow(0, 1, 2).unwrap(),
        1e-4,
        "text_embeds",
    );
    assert_eq!(got["input_ids"].dtype(), candle_core::DType::I64);
    assert_eq!(got["input_ids"].dims(), &[2, 77]);
}

#[test]
fn cli_errors_are_clear() {
    let dir = tmp_dir("cli-errors");
    let out = dir.join("x.safetensors");
    let golden = s(&fixture("dinov2-tiny/golden.safetensors"));
    let model = s(&fixture("dinov2-tiny"));
    // Unknown --kind: clap lists the valid ones.
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &model,
        "--kind",
        "resnet",
        "--input",
        &golden,
        "--out",
        &s(&out),
    ]);
    assert!(
        !ok && err.contains("dinov2") && err.contains("clip-dense"),
        "{err}"
    );
    // Missing tensor in the input.
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &model,
        "--kind",
        "dinov2",
        "--input",
        &golden,
        "--key",
        "nope",
        "--out",
        &s(&out),
    ]);
    assert!(
        !ok && err.contains("no tensor `nope`") && err.contains("golden.safetensors"),
        "{err}"
    );
    // Input size not a multiple of the patch.
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        &model,
        "--kind",
        "dinov2",
        "--input",
        &s(&fixture("coco-mini/images/000000000001.png")),
        "--size",
        "100",
        "--out",
        &s(&out),
    ]);
    assert!(
        !ok && err.contains("not a multiple of the patch size 14"),
        "{err}"
    );
    // A model that does not exist: the paths tried are listed.
    let (ok, _, err) = storm(&[
        "features",
        "--model",
        "nobody/nothing",
        "--kind",
        "dinov2",
        "--input",
        &golden,
        "--out",
        &s(&out),
    ]);
    assert!(!ok && err.contains("models--nobody--nothing"), "{err}");
    // Nothing was written by any failed run.
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
}
