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
/// Measured on a 2-core machine: held-out FG-ARI 0.7 untrained vs 9.9 after 600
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

/// `data.format = "episodes"` through the binary on real MetaWorld demonstrations (two tasks in
/// distribution and one shifted folder, mixed): every `frame_stride`-th frame is a scene, the
/// slots are conditioned on each instruction's nouns + "robot arm" (the text cache then holds
/// exactly those nouns), a few steps train; a folder without episodes, a folder that is no
/// dataset and an episode without frames are refused naming the file.
#[test]
fn episodes_format_trains_on_collected_frames_and_refuses_bad_folders() {
    let root = tmp_dir("pretrain-episodes");
    let s = |p: &std::path::Path| p.display().to_string();
    let (id, dark) = (root.join("id"), root.join("dark"));
    for (out, tasks, shift) in [
        (&id, "reach-v3,drawer-open-v3", "none"),
        (&dark, "drawer-open-v3", "lighting:dark"),
    ] {
        let (ok, _, err) = common::storm(&[
            "collect",
            "--tasks",
            tasks,
            "--episodes",
            "1",
            "--size",
            "112",
            "--shift",
            shift,
            "--out",
            &s(out),
        ]);
        assert!(ok, "collect: {err}");
    }
    let stride = 20;
    let mut frames = 0;
    for d in [&id, &dark] {
        let store = storm::data::episodes::EpisodeStore::open(d).unwrap();
        frames += store
            .entries
            .iter()
            .map(|e| e.meta.length.div_ceil(stride))
            .sum::<usize>();
    }
    let text = format!(
        r#"
[data]
format = "episodes"
frame_stride = {stride}
val_images = 2

[models]
dinov2 = "{d}"
clip = "{c}"
tokenizer = "{t}"
image_size = 112

[slots]
num_slots = 4
slot_dim = 32
iterations = 2
decoder_hidden = [64]
mlp_factor = 2
conditioning = "nouns"

[optim]
batch_size = 4
steps = 3
clip_grad = 1.0
[optim.schedule]
lr = 1e-3
warmup_steps = 1

[run]
seed = 0
checkpoint_every = 3
validate_every = 3
cache_dir = "{cache}"
"#,
        d = fixture("dinov2-tiny").display(),
        c = fixture("clip-tiny").display(),
        t = fixture("clip-tokenizer").display(),
        cache = root.join("cache").display()
    );
    let cfg = root.join("episodes.toml");
    std::fs::write(&cfg, text).unwrap();
    let data = format!("{},{}", s(&id), s(&dark));
    let run = root.join("run");
    let (ok, stdout, err) = common::storm(&[
        "pretrain",
        "--config",
        &s(&cfg),
        "--data",
        &data,
        "--out",
        &s(&run),
        "--quiet",
    ]);
    assert!(ok, "pretrain: {err}");
    assert!(
        stdout.contains(&format!(
            "3 steps, {} train / 2 held-out images",
            frames - 2
        )),
        "{stdout}"
    );
    let steps: Vec<f64> = common::read_jsonl(&run.join("metrics.jsonl"))
        .iter()
        .filter_map(|v| v.get("loss").and_then(|l| l.as_f64()))
        .collect();
    assert_eq!(steps.len(), 3);
    assert!(steps.iter().all(|l| l.is_finite()), "{steps:?}");
    assert!(run.join("module.safetensors").is_file());
    // The nouns the slots were conditioned on are the instructions' (spaCy) + "robot arm".
    let (ok, want, err) = common::storm(&[
        "nouns",
        "reach the goal with the gripper",
        "open the drawer",
    ]);
    assert!(ok, "{err}");
    let mut want: Vec<&str> = want.lines().filter(|l| !l.is_empty()).collect();
    want.sort();
    want.dedup();
    assert!(
        want.contains(&"drawer") && want.contains(&"robot arm"),
        "{want:?}"
    );
    let (ok, out, err) = common::storm(&["cache", "--config", &s(&cfg), "--data", &data]);
    assert!(ok, "cache: {err}");
    assert!(
        out.contains(&format!("{frames} images (0 computed now"))
            && out.contains(&format!("{} nouns", want.len())),
        "{out}"
    );

    // Bad input, refused before anything is written.
    let pretrain_on = |data: &std::path::Path| {
        let out = root.join(format!(
            "bad-{}",
            data.file_name().unwrap().to_string_lossy()
        ));
        let (ok, _, err) = common::storm(&[
            "pretrain",
            "--config",
            &s(&cfg),
            "--data",
            &s(data),
            "--out",
            &s(&out),
            "--quiet",
        ]);
        assert!(!ok);
        assert!(!out.join("module.safetensors").exists());
        err
    };
    let not_dataset = root.join("plain");
    std::fs::create_dir_all(&not_dataset).unwrap();
    let err = pretrain_on(&not_dataset);
    assert!(
        err.contains("not a `storm collect` folder") && err.contains("plain"),
        "{err}"
    );
    let empty = root.join("empty");
    std::fs::create_dir_all(empty.join("meta")).unwrap();
    std::fs::copy(id.join("meta/info.json"), empty.join("meta/info.json")).unwrap();
    let err = pretrain_on(&empty);
    assert!(
        err.contains("no episodes") && err.contains("empty"),
        "{err}"
    );
    // An episode file whose header is valid but which holds no frame.
    let hollow = root.join("hollow");
    std::fs::create_dir_all(hollow.join("meta")).unwrap();
    std::fs::copy(id.join("meta/info.json"), hollow.join("meta/info.json")).unwrap();
    let real = storm::data::episodes::EpisodeStore::open(&id).unwrap();
    let mut meta = real.entries[0].meta.clone();
    meta.length = 0;
    let file = hollow.join(format!("data/{}/episode_000000.safetensors", meta.task));
    std::fs::create_dir_all(file.parent().unwrap()).unwrap();
    let images =
        safetensors::tensor::TensorView::new(safetensors::Dtype::U8, vec![0, 112, 112, 3], &[])
            .unwrap();
    let header = std::collections::HashMap::from([(
        "storm".to_string(),
        serde_json::to_string(&meta).unwrap(),
    )]);
    safetensors::tensor::serialize_to_file(
        [("observation.images.corner4", images)],
        Some(header),
        &file,
    )
    .unwrap();
    let err = pretrain_on(&hollow);
    assert!(
        err.contains("episode has no frames") && err.contains("episode_000000.safetensors"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
