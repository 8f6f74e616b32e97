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

/// The coco-mini fixture through the real COCO reader (8 images; the last 2 held out).
fn scenes() -> Vec<Scene> {
    let ds =
        storm::data::Dataset::open(storm::data::Format::Coco, &fixture("coco-mini"), None).unwrap();
    ds.iter().collect::<Result<Vec<_>, _>>().unwrap()
}

fn losses(run: &std::path::Path) -> Vec<(u64, String)> {
    common::read_jsonl(&run.join("metrics.jsonl"))
        .into_iter()
        .filter_map(|v| {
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
    // A recording asked of a build without rerun says how to rebuild, before training starts.
    #[cfg(not(feature = "rerun"))]
    {
        let opts = PretrainOptions {
            rerun: Some(root.join("x.rrd")),
            quiet: true,
            ..Default::default()
        };
        let err = pretrain::train(
            &cfg,
            &frozen,
            &train,
            &val,
            &RunDir::new(&root.join("viz")),
            &opts,
            &dev,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("--features rerun"), "{err}");
    }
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

fn last_json(path: &std::path::Path, key: &str) -> serde_json::Value {
    common::read_jsonl(path)
        .into_iter()
        .rev()
        .find(|v| v.get(key).is_some())
        .unwrap_or_else(|| panic!("no `{key}` in {}", path.display()))
}

/// configs/pretrain-cpu.toml on `storm synth` scenes with the tiny fixture backbones, through
/// the real binary: the reconstruction loss falls and held-out FG-ARI beats the untrained module.
/// Measured on this 2-core machine (README): held-out FG-ARI 0.7 untrained vs 9.9 after 600
/// steps; the assertion asks for a 3-point margin. Random-weight backbones carry little object information,
/// so absolute values stay low.
#[test]
fn cpu_config_learns_on_synth_scenes() {
    let root = tmp_dir("pretrain-learns");
    let s = |p: &std::path::Path| p.display().to_string();
    let data = root.join("synth");
    let (ok, _, err) = common::storm(&[
        "synth",
        "--out",
        &s(&data),
        "--images",
        "200",
        "--size",
        "128",
    ]);
    assert!(ok, "{err}");
    let run = |out: &std::path::Path, steps: Option<&str>| {
        let (data_s, out_s) = (s(&data), s(out));
        let mut args = vec![
            "pretrain",
            "--config",
            "configs/pretrain-cpu.toml",
            "--data",
            &data_s,
            "--quiet",
        ];
        args.extend(["--out", &out_s]);
        if let Some(st) = steps {
            args.extend(["--steps", st]);
        }
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
            .args(&args)
            .env("STORM_CACHE", root.join("cache"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    // `storm cache` builds the cache explicitly; a second run finds everything there.
    for want in ["200 images (200 computed now", "200 images (0 computed now"] {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_storm"))
            .args([
                "cache",
                "--config",
                "configs/pretrain-cpu.toml",
                "--data",
                &s(&data),
                "--quiet",
            ])
            .env("STORM_CACHE", root.join("cache"))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains(want), "{out}");
    }
    run(&root.join("untrained"), Some("0"));
    run(&root.join("trained"), None);
    let untrained = last_json(&root.join("untrained/metrics.jsonl"), "val_fg_ari");
    let trained = last_json(&root.join("trained/metrics.jsonl"), "val_fg_ari");
    let recs: Vec<f64> = common::read_jsonl(&root.join("trained/metrics.jsonl"))
        .iter()
        .filter_map(|v| v.get("l_rec").and_then(|x| x.as_f64()))
        .collect();
    assert_eq!(recs.len(), 600);
    let head: f64 = recs[..20].iter().sum::<f64>() / 20.0;
    let tail: f64 = recs[recs.len() - 20..].iter().sum::<f64>() / 20.0;
    assert!(tail < 0.5 * head, "l_rec {head} → {tail}");
    let (a, b) = (
        untrained["val_fg_ari"].as_f64().unwrap(),
        trained["val_fg_ari"].as_f64().unwrap(),
    );
    eprintln!(
        "held-out FG-ARI untrained {a:.4} trained {b:.4}; mBO^i {} → {}",
        untrained["val_mbo_instance"], trained["val_mbo_instance"]
    );
    assert!(b > a + 0.03, "FG-ARI untrained {a} trained {b}");
    // The exported module scores through `storm discover` too.
    let (ok, out, err) = common::storm(&[
        "discover",
        "--checkpoint",
        &s(&root.join("trained")),
        "--dataset",
        "coco",
        "--root",
        &s(&data),
        "--out",
        &s(&root.join("disc.json")),
        "--limit",
        "24",
        "--overlays",
        "2",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("FG-ARI"), "{out}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("disc.json")).unwrap()).unwrap();
    assert!(
        report["fg_ari"].as_f64().is_some() && report["binding_hits"].as_f64().is_some(),
        "{report}"
    );
    assert_eq!(
        std::fs::read_dir(root.join("disc-overlays"))
            .unwrap()
            .count(),
        2
    );
    assert_eq!(report["discovery"]["masks"], "decoder");
    assert!(
        out.contains("Protocol: masks = the decoder's alpha masks"),
        "{out}"
    );
    // The paper's Table I protocol by name, stated in the table and the JSON.
    let (ok, out, err) = common::storm(&[
        "discover",
        "--checkpoint",
        &s(&root.join("trained")),
        "--dataset",
        "coco",
        "--root",
        &s(&data),
        "--out",
        &s(&root.join("paper.json")),
        "--limit",
        "8",
        "--overlays",
        "0",
        "--preset",
        "paper",
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("the paper's Table I protocol"), "{out}");
    let paper: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("paper.json")).unwrap()).unwrap();
    assert_eq!(paper["discovery"]["masks"], "slot-attention");
    assert_eq!(paper["discovery"]["protocol"], "full");
    assert!(paper["fg_ari"].as_f64().is_some(), "{paper}");
}
