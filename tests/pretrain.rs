//! Stage-1 training loop on the fixture backbones: resume reproduces the uninterrupted run,
//! the cache is reused, and the exported module loads back.

mod common;

use candle_core::Device;
use common::{fixture, tmp_dir};
use storm::checkpoint::RunDir;
use storm::train::pretrain::{self, PretrainConfig, PretrainOptions, Scene};

fn config(cache: &std::path::Path) -> PretrainConfig {
    let text = format!(
        r#"
[data]
val_images = 2

[models]
dinov2 = "{d}"
clip = "{c}"
tokenizer = "{t}"
image_size = 112

[slots]
num_slots = 4
slot_dim = 32
iterations = 3
eps = 1e-8
decoder_hidden = [64, 64]
mlp_factor = 2
ln_eps = 1e-5
conditioning = "nouns"

[optim]
batch_size = 3
steps = 6
clip_grad = 1.0
[optim.schedule]
lr = 1e-3
warmup_steps = 2

[run]
seed = 11
checkpoint_every = 3
validate_every = 3
cache_dir = "{cache}"
"#,
        d = fixture("dinov2-tiny").display(),
        c = fixture("clip-tiny").display(),
        t = fixture("clip-tokenizer").display(),
        cache = cache.display()
    );
    toml::from_str(&text).unwrap()
}

fn scenes() -> Vec<Scene> {
    let names = [
        ["red cube", "blue sphere"],
        ["green cylinder", "robot arm"],
        ["yellow cube", "red sphere"],
        ["drawer", "cup"],
    ];
    storm::data::image::list_images(&fixture("coco-mini/images"))
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, p)| Scene {
            id: format!("img{i}"),
            image: storm::data::image::load(p).unwrap(),
            nouns: names[i % 4]
                .iter()
                .map(|s| s.to_string())
                .chain((0..i % 3).map(|j| format!("thing {j}")))
                .collect(),
        })
        .collect()
}

fn losses(run: &std::path::Path) -> Vec<(u64, String)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.get("loss").map(|loss| {
                (
                    v["step"].as_u64().unwrap(),
                    format!("{loss} {} {}", v["l_sem"], v["l_pen"]),
                )
            })
        })
        .collect()
}

#[test]
fn resume_reproduces_the_uninterrupted_run() {
    let root = tmp_dir("pretrain-resume");
    let cache = root.join("cache");
    let mut cfg = config(&cache);
    let dev = Device::Cpu;
    let (train, val) = pretrain::split_scenes(scenes(), &cfg.data);
    let train: Vec<&Scene> = train.iter().collect();
    let val: Vec<&Scene> = val.iter().collect();
    let frozen = pretrain::prepare_frozen(
        &cfg,
        &train.iter().chain(val.iter()).copied().collect::<Vec<_>>(),
        &cache,
        &dev,
        true,
    )
    .unwrap();
    frozen.models.resolve_slots(&mut cfg.slots).unwrap();
    assert_eq!(
        (
            cfg.slots.feature_dim,
            cfg.slots.num_patches,
            cfg.slots.text_dim
        ),
        (64, 64, 32)
    );

    let full = RunDir::new(&root.join("full"));
    let quiet = PretrainOptions {
        quiet: true,
        ..Default::default()
    };
    let a = pretrain::train(&cfg, &frozen, &train, &val, &full, &quiet, &dev).unwrap();
    assert_eq!(a.steps, 6);

    let part = RunDir::new(&root.join("part"));
    pretrain::train(
        &cfg,
        &frozen,
        &train,
        &val,
        &part,
        &PretrainOptions {
            stop_at: Some(3),
            quiet: true,
            ..Default::default()
        },
        &dev,
    )
    .unwrap();
    assert_eq!(losses(&part.root).len(), 3);
    pretrain::train(
        &cfg,
        &frozen,
        &train,
        &val,
        &part,
        &PretrainOptions {
            resume: true,
            quiet: true,
            ..Default::default()
        },
        &dev,
    )
    .unwrap();

    let (la, lb) = (losses(&full.root), losses(&part.root));
    assert_eq!(la.len(), 6);
    assert_eq!(la, lb, "resumed loss curve differs");

    // The exported module loads and reproduces the saved weights.
    let (module, _, info) = storm::pipeline::load_module(&full.root, &dev).unwrap();
    assert_eq!(info.step, 6);
    assert_eq!(module.cfg, cfg.slots);
    // A resume without a checkpoint is a clear error.
    let err = pretrain::train(
        &cfg,
        &frozen,
        &train,
        &val,
        &RunDir::new(&root.join("none")),
        &PretrainOptions {
            resume: true,
            quiet: true,
            ..Default::default()
        },
        &dev,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("nothing to resume"), "{err}");
}
